//! The new cut triangles applied to the body: the integration points near them drop the nodes
//! they can no longer see, their rows are rewritten (refilled where needed) in place, and the
//! pieces are updated.

use std::time::Instant;

use glam::DVec3;
use rayon::prelude::*;

use super::{CutReport, CutSettings, CutSurface, tri_bounds};
use crate::error::Result;
use crate::math::{Real, cast3};
use crate::model::{EfgModel, NO_INDEX, union_of_cell_boxes};

/// What rewriting a cut's rows left for the pieces' update.
#[derive(Default)]
struct Rewritten {
    /// Nodes of the old and new rows.
    touched: Vec<u32>,
    /// Each rewritten row's nodes before the cut.
    old_rows: Vec<Vec<u32>>,
    /// Deactivated points: (point, a node of its old row, its volume).
    deactivated: Vec<(usize, Option<u32>, f64)>,
}

impl<T: Real> EfgModel<T> {
    /// Adds rest-frame cut triangles (already swept) to the cut surface and updates visibility,
    /// refill and fragments: what [`EfgModel::cut`] does after the sweep. Coarser models of the
    /// same body (a multigrid hierarchy) take the fine model's new triangles through it, so every
    /// level is cut by the same surface.
    pub(crate) fn cut_with_triangles(
        &mut self,
        new: Vec<[DVec3; 3]>,
        settings: &CutSettings,
        t0: Instant,
    ) -> Result<CutReport> {
        let first = self.cut.triangles().len();
        let mut report =
            CutReport { triangles_added: new.len(), triangle_range: first..first + new.len(), ..Default::default() };
        if new.is_empty() {
            report.upload = self.upload_bytes();
            report.fragments = self.fragment_cache.clone();
            report.detect_ms = t0.elapsed().as_secs_f64() * 1e3;
            return Ok(report);
        }
        let changed = self.rows_crossed(&new);
        report.connections_removed +=
            changed.iter().map(|(p, kept)| self.point_nodes.len(*p) - kept.len()).sum::<usize>();
        self.cut.extend(&new, &self.grid);
        let t1 = Instant::now();
        report.detect_ms = (t1 - t0).as_secs_f64() * 1e3;
        let rewritten = self.rewrite_rows(changed, settings, &mut report)?;
        self.update_pieces(rewritten, settings, &mut report)?;
        report.upload = self.upload_bytes();
        report.topology_ms = t1.elapsed().as_secs_f64() * 1e3;
        Ok(report)
    }

    /// The integration points whose rows the new triangles cut, with the nodes each still sees.
    fn rows_crossed(&self, new: &[[DVec3; 3]]) -> Vec<(usize, Vec<u32>)> {
        let g = self.grid;
        let reach = self.max_point_support.max(self.support);
        let margin = DVec3::splat(reach);
        // Candidate points: those in cells within `reach` of a new triangle.
        let boxes: Vec<([i64; 3], [i64; 3])> = new
            .iter()
            .map(|t| {
                let (tl, th) = tri_bounds(t);
                (self.cell_range(tl - margin).map(|c| c as i64), self.cell_range(th + margin).map(|c| c as i64))
            })
            .collect();
        let mut candidates: Vec<u32> = Vec::new();
        for [i, j, k] in union_of_cell_boxes(&boxes).into_iter().map(|c| c.map(|c| c as usize)) {
            let c = self.cell_of_grid[(k * g.dims[1] + j) * g.dims[0] + i];
            if c != NO_INDEX {
                candidates.extend(self.cell_points[c as usize]..self.cell_points[c as usize + 1]);
            }
        }
        // Visibility against the new triangles, hashed by cell so that each point-node segment
        // meets only those near it (a frame of a deformed-body cut can sweep hundreds: asking
        // every one was half of the cut's time on the plugin's path).
        candidates.sort_unstable();
        let mut sheet = CutSurface::default();
        sheet.extend(new, &g);
        candidates
            .into_par_iter()
            .with_min_len(64)
            .filter_map(|p| {
                let p = p as usize;
                let x = DVec3::from(cast3::<T, f64>(self.point_pos[p]));
                let row = self.point_nodes.row(p);
                let node = |n: u32| DVec3::from(cast3::<T, f64>(self.node_rest[n as usize]));
                let near = sheet.near_row(x, row, node, &g);
                if near.is_empty() {
                    return None;
                }
                let kept: Vec<u32> = row.iter().copied().filter(|&n| !near.blocks(node(n))).collect();
                (kept.len() != row.len()).then_some((p, kept))
            })
            .collect()
    }

    /// Rewrites each changed row: MLS on what is left, refilled if that is not well posed,
    /// deactivated if nothing will do.
    fn rewrite_rows(
        &mut self,
        changed: Vec<(usize, Vec<u32>)>,
        settings: &CutSettings,
        report: &mut CutReport,
    ) -> Result<Rewritten> {
        let mut out = Rewritten::default();
        for (p, kept) in changed {
            out.touched.extend_from_slice(self.point_nodes.row(p));
            out.old_rows.push(self.point_nodes.row(p).to_vec());
            let (nodes, support, refilled) = self.well_posed_row(p, kept, settings);
            report.points_changed += 1;
            report.points_refilled += usize::from(refilled);
            // Several points of one cut may pick the same refill node: a node whose adjacency
            // row has no room left is left out (the row must stay well posed without it).
            let nodes = nodes.and_then(|nodes| {
                let old = out.old_rows.last().map(Vec::as_slice).unwrap_or(&[]);
                let full = |n: &u32| !old.contains(n) && self.node_slots.len(*n as usize) >= self.node_slots.capacity();
                if !nodes.iter().any(full) {
                    return Some(nodes);
                }
                let kept: Vec<u32> = nodes.into_iter().filter(|n| !full(n)).collect();
                let s = self.row_support(p, &kept);
                self.try_mls(p, &kept, s).map(|_| kept)
            });
            let support = nodes.as_ref().map_or(support, |n| self.row_support(p, n));
            match nodes {
                Some(nodes) => {
                    out.touched.extend_from_slice(&nodes);
                    self.rewrite_row(p, &nodes, support)?;
                }
                None => {
                    report.points_deactivated += 1;
                    out.deactivated.push((
                        p,
                        out.old_rows.last().and_then(|r| r.first().copied()),
                        self.point_volume[p].to_f64(),
                    ));
                    self.rewrite_row(p, &[], support)?;
                }
            }
        }
        Ok(out)
    }

    /// The pieces after the rows were rewritten (the full labelling pass only where some
    /// rewritten row's old nodes may have stopped being connected to each other); dust is
    /// dropped, and the nodes that lost their last point too.
    fn update_pieces(&mut self, rewritten: Rewritten, settings: &CutSettings, report: &mut CutReport) -> Result<()> {
        let Rewritten { mut touched, old_rows, deactivated } = rewritten;
        let mut fragments = if self.rows_still_connected(&old_rows) && !self.fragment_cache.is_empty() {
            // Nothing split: the cached pieces stand, less the volume of deactivated points.
            let mut f = self.fragment_cache.clone();
            for &(_, node, volume) in &deactivated {
                if let Some(l) = node.map(|n| self.fragment_of[n as usize]).filter(|&l| l != NO_INDEX) {
                    f[l as usize].points -= 1;
                    f[l as usize].volume -= volume;
                }
            }
            f
        } else {
            self.fragments()
        };
        // Only a node of a rewritten row can have lost its last point.
        touched.sort_unstable();
        touched.dedup();
        let mut dropped: Vec<u32> = Vec::new();
        for &n in &touched {
            if self.node_slots.len(n as usize) == 0 && !self.node_dropped[n as usize] {
                self.node_dropped[n as usize] = true;
                dropped.push(n);
            }
        }
        fragments.retain(|f| {
            if f.nodes.len() >= settings.min_fragment_nodes {
                return true;
            }
            for &n in f.nodes.iter() {
                if !self.node_dropped[n as usize] {
                    self.node_dropped[n as usize] = true;
                    dropped.push(n);
                }
            }
            false
        });
        // Points of dropped fragments no longer count (only dust needs the scan).
        let any_new_drop = !dropped.is_empty();
        for p in (0..self.point_count()).filter(|_| any_new_drop) {
            if self.point_nodes.len(p) > 0 && self.point_nodes.row(p).iter().all(|&n| self.node_dropped[n as usize]) {
                touched.extend_from_slice(self.point_nodes.row(p));
                let s = self.point_support[p].to_f64();
                self.rewrite_row(p, &[], s)?;
                report.points_deactivated += 1;
            }
        }
        report.nodes_dropped = dropped.len();
        report.dropped_nodes = dropped;
        if report.nodes_dropped > 0 {
            // Dust left the body: relabel what remains.
            fragments = self.fragments();
        }
        self.fragment_cache = fragments.clone();
        report.fragments = fragments;
        touched.sort_unstable();
        touched.dedup();
        report.touched_nodes = touched;
        Ok(())
    }

    /// Grid cell indices (clamped) containing `x`.
    pub(super) fn cell_range(&self, x: DVec3) -> [usize; 3] {
        let g = &self.grid;
        let mut out = [0; 3];
        for k in 0..3 {
            let c = ((x[k] - g.origin[k]) / g.cell_size).floor();
            out[k] = if c.is_finite() { c.clamp(0.0, (g.dims[k] - 1) as f64) as usize } else { 0 };
        }
        out
    }
}
