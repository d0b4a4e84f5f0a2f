//! Cutting: a blade (a polyline in its tool's frame) sweeps a surface between two poses; the
//! swept triangles join the body's persistent cut surface; every integration point near them
//! drops the nodes it can no longer see (the visibility criterion: the segment from the point to
//! the node crosses the cut); a point left without 4 well-placed nodes is refilled with the
//! nearest visible nodes (its support grows to reach them), or deactivated when none will do.
//! Rows are rewritten in place, their batches go dirty, nothing is reallocated. Pieces that no
//! longer connect are reported as fragments; dust too small to simulate is dropped.
//!
//! No Bevy imports here.

mod surface;

use std::time::Instant;

use glam::{DQuat, DVec3};
use rayon::prelude::*;

pub use surface::CutSurface;

use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::mls::shape_functions;
use crate::model::{EfgModel, NO_INDEX, UploadBytes};

/// A rigid pose: rotation then translation.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Translation (m).
    pub translation: DVec3,
    /// Rotation (unit quaternion).
    pub rotation: DQuat,
}

impl Pose {
    /// A pose from a translation and a rotation.
    #[must_use]
    pub fn new(translation: DVec3, rotation: DQuat) -> Self {
        Self { translation, rotation }
    }

    /// A pure translation.
    #[must_use]
    pub fn from_translation(translation: DVec3) -> Self {
        Self { translation, rotation: DQuat::IDENTITY }
    }

    /// Applies the pose to a point of the tool frame.
    pub fn apply(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Whether the pose is usable: finite, and its rotation a unit quaternion to within
    /// [`Pose::UNIT_TOLERANCE`] (a zero or unnormalised quaternion would scale the blade, and a
    /// zero one collapse it to a point).
    pub fn is_valid(&self) -> bool {
        self.translation.is_finite()
            && self.rotation.is_finite()
            && (self.rotation.length() - 1.0).abs() <= Self::UNIT_TOLERANCE
    }

    /// How far from 1 a pose's quaternion length may be (f32 transforms drift by ~1e-6; a
    /// quaternion built from angles is unit to round-off).
    pub const UNIT_TOLERANCE: f64 = 1e-3;

    fn lerp(&self, other: &Pose, s: f64) -> Pose {
        Pose {
            translation: self.translation.lerp(other.translation, s),
            rotation: self.rotation.slerp(other.rotation, s),
        }
    }
}

/// A cutting edge: a polyline in the tool's frame. Each of its segments sweeps a quad between two
/// poses.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, PartialEq)]
pub struct Blade {
    points: Vec<DVec3>,
}

impl Blade {
    /// A blade through `points` (at least 2, finite, not all the same).
    pub fn polyline(points: Vec<DVec3>) -> Result<Self> {
        if points.len() < 2 || points.iter().any(|p| !p.is_finite()) {
            return Err(EfgError::InvalidBlade(format!("a blade needs >= 2 finite points, got {points:?}")));
        }
        let length: f64 = points.windows(2).map(|w| w[0].distance(w[1])).sum();
        if !(length > 0.0) {
            return Err(EfgError::InvalidBlade("the blade has zero length".into()));
        }
        Ok(Self { points })
    }

    /// A straight blade from `a` to `b`.
    pub fn straight(a: DVec3, b: DVec3) -> Result<Self> {
        Self::polyline(vec![a, b])
    }

    /// The blade's points in the tool frame.
    pub fn points(&self) -> &[DVec3] {
        &self.points
    }
}

/// A piece of the body that is connected through integration points.
#[derive(Debug, Clone, PartialEq)]
pub struct Fragment {
    /// Its nodes, ascending (shared: reports of later cuts reuse the list while the piece is
    /// unchanged).
    pub nodes: std::sync::Arc<[u32]>,
    /// Its active integration points.
    pub points: usize,
    /// Its mass (kg).
    pub mass: f64,
    /// Its integrated volume (m^3).
    pub volume: f64,
}

/// What one cut did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CutReport {
    /// Swept triangles added to the cut surface.
    pub triangles_added: usize,
    /// Where they are in [`CutSurface::triangles`].
    pub triangle_range: std::ops::Range<usize>,
    /// Point-node connections the cut severed.
    pub connections_removed: usize,
    /// Rows rewritten.
    pub points_changed: usize,
    /// Rows that needed nodes added to stay well posed.
    pub points_refilled: usize,
    /// Points that could not be supported and were deactivated.
    pub points_deactivated: usize,
    /// Nodes dropped because nothing sees them any more (dust), this cut.
    pub nodes_dropped: usize,
    /// The connected pieces of the body after the cut, largest first.
    ///
    /// A piece that cannot be simulated is not listed: one with fewer than
    /// [`CutSettings::min_fragment_nodes`] nodes, or one too thin to carry a well-posed shape
    /// function (under about one cell: a slab holding a single plane of nodes). Its nodes are
    /// dropped as dust, counted in [`CutReport::nodes_dropped`] and held still; a bar sliced
    /// every cell can therefore report no fragments at all. The listed pieces' nodes plus every
    /// node dropped so far are all the body's nodes (`tests/cutting.rs`).
    pub fragments: Vec<Fragment>,
    /// Bytes a batched upload of the dirty rows moves, against a full upload.
    pub upload: UploadBytes,
    /// Sweep and visibility tests (ms).
    pub detect_ms: f64,
    /// Row rewrite, refill, adjacency, fragments (ms).
    pub topology_ms: f64,
    /// Nodes whose rows or adjacency changed (for the solver's preconditioner).
    pub(crate) touched_nodes: Vec<u32>,
    /// The nodes this cut dropped (dust): a solver holds them still ([`crate::EfgBody::cut`]
    /// does; with the GPU solver call [`crate::gpu::GpuSolver::hold_nodes`]).
    pub dropped_nodes: Vec<u32>,
}

/// Settings of the cut.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CutSettings {
    /// Largest blade displacement accepted between two poses, as a multiple of the body's
    /// bounding-box diagonal: a bigger jump is a teleport and is refused.
    pub max_jump: f64,
    /// Rotation per sweep sub-step (radians): a turning blade sweeps a curved surface, which is
    /// approximated by this many flat quads.
    pub max_angle_step: f64,
    /// How far a refill may look for visible nodes, as a multiple of the base support radius.
    pub refill_radius: f64,
    /// Fragments with fewer nodes than this are dropped as dust.
    pub min_fragment_nodes: usize,
}

impl Default for CutSettings {
    fn default() -> Self {
        Self { max_jump: 2.0, max_angle_step: 10f64.to_radians(), refill_radius: 2.0, min_fragment_nodes: 8 }
    }
}

/// The swept triangles of `blade` between poses `from` and `to`, in the world frame.
pub fn sweep(blade: &Blade, from: &Pose, to: &Pose, settings: &CutSettings) -> Vec<[DVec3; 3]> {
    let angle = from.rotation.angle_between(to.rotation);
    let steps = ((angle / settings.max_angle_step).ceil() as usize).clamp(1, 64);
    let mut out = Vec::new();
    for k in 0..steps {
        let a = from.lerp(to, k as f64 / steps as f64);
        let b = from.lerp(to, (k + 1) as f64 / steps as f64);
        for w in blade.points.windows(2) {
            push_quad(&mut out, a.apply(w[0]), a.apply(w[1]), b.apply(w[0]), b.apply(w[1]));
        }
    }
    out
}

/// The blade's points with its segments split to at most `max_edge`, and the number of sweep
/// sub-steps so that no point travels more than `max_edge` (nor turns more than
/// `max_angle_step`) in one.
fn refine(points: &[DVec3], from: &Pose, to: &Pose, settings: &CutSettings, max_edge: f64) -> (Vec<DVec3>, usize) {
    let angle = from.rotation.angle_between(to.rotation);
    let travel = points.iter().map(|p| from.apply(*p).distance(to.apply(*p))).fold(0.0, f64::max);
    let steps =
        ((angle / settings.max_angle_step).ceil() as usize).max((travel / max_edge).ceil() as usize).clamp(1, 256);
    let mut out = Vec::new();
    for w in points.windows(2) {
        let m = ((w[0].distance(w[1]) / max_edge).ceil() as usize).clamp(1, 1024);
        out.extend((0..m).map(|k| w[0].lerp(w[1], k as f64 / m as f64)));
    }
    out.extend(points.last().copied());
    (out, steps)
}

/// Two triangles of the quad `a0 a1 b1 b0`, leaving out degenerate ones.
fn push_quad(out: &mut Vec<[DVec3; 3]>, a0: DVec3, a1: DVec3, b0: DVec3, b1: DVec3) {
    for tri in [[a0, a1, b1], [a0, b1, b0]] {
        let area = (tri[1] - tri[0]).cross(tri[2] - tri[0]).length();
        let scale = (tri[1] - tri[0]).length_squared().max((tri[2] - tri[0]).length_squared());
        if area > 1e-12 * scale && scale > 0.0 {
            out.push(tri);
        }
    }
}

/// Where a blade's trailing edge lies in a body's rest shape after a cut of the deformed body
/// ([`EfgModel::cut_deformed`]): the next sweep starts from it, so consecutive sweeps join
/// without cracks although the body moved between them. Keep one per tool and body; a fresh
/// (default) one starts a new stroke.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RestEdge {
    points: Vec<DVec3>,
}

impl RestEdge {
    /// Forgets the edge: the next sweep starts a new stroke.
    pub fn clear(&mut self) {
        self.points.clear();
    }
}

/// Whether a cut triangle `t` hides node `b` from viewer `a` (an integration point or a surface
/// vertex): the segment crosses `t` strictly inside (edges of the triangle included), or one end
/// lies on `t` and the other is behind it. A node (or viewer) on the cut thus belongs to the side
/// the triangle's normal faces (consistent along a sweep), so a cut passing exactly through nodes
/// still separates (were such a node visible from both sides, it would hold the pieces together).
pub(crate) fn segment_crosses(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> bool {
    match segment_hit(a, b, t) {
        Some(tt) if tt > 1e-12 && tt < 1.0 - 1e-12 => true,
        Some(tt) if (tt - 1.0).abs() <= 1e-9 => (a - t[0]).dot((t[1] - t[0]).cross(t[2] - t[0])) < 0.0,
        Some(tt) if tt.abs() <= 1e-9 => (b - t[0]).dot((t[1] - t[0]).cross(t[2] - t[0])) < 0.0,
        _ => false,
    }
}

/// Where segment `a`-`b` crosses triangle `t` strictly inside the segment, edges of the triangle
/// included: the parameter along the segment.
pub(crate) fn segment_parameter(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> Option<f64> {
    segment_hit(a, b, t).filter(|&tt| tt > 1e-12 && tt < 1.0 - 1e-12)
}

/// `segment_parameter` with the ends included as `segment_crosses` includes them: 0 where
/// `a` lies on `t` and `b` is behind it, 1 where `b` lies on `t` and `a` is behind it. A render
/// vertex lying exactly on the cut thus splits off the side behind it (it stays with the side
/// its own visibility gives it, the one the triangle faces).
pub(crate) fn sided_parameter(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> Option<f64> {
    let n = (t[1] - t[0]).cross(t[2] - t[0]);
    match segment_hit(a, b, t) {
        Some(tt) if tt > 1e-12 && tt < 1.0 - 1e-12 => Some(tt),
        Some(tt) if (tt - 1.0).abs() <= 1e-9 => ((a - t[0]).dot(n) < 0.0).then_some(1.0),
        Some(tt) if tt.abs() <= 1e-9 => ((b - t[0]).dot(n) < 0.0).then_some(0.0),
        _ => None,
    }
}

/// The parameter along the line through `a` and `b` where it meets triangle `t` (edges
/// included), anywhere on the line; `None` if it misses or is parallel.
fn segment_hit(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> Option<f64> {
    let d = b - a;
    let e1 = t[1] - t[0];
    let e2 = t[2] - t[0];
    let p = d.cross(e2);
    let det = e1.dot(p);
    let scale = e1.length() * e2.length() * d.length();
    if det.abs() <= 1e-14 * scale {
        return None; // parallel (or degenerate): a coplanar segment does not cross
    }
    let inv = 1.0 / det;
    let s = a - t[0];
    let u = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = d.dot(q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    Some(e2.dot(q) * inv)
}

impl<T: Real> EfgModel<T> {
    /// Cuts the body with `blade` moving from pose `from` to pose `to` (see the module docs), the
    /// poses given in the rest shape's frame (for a body at rest, the world). A pose with NaN, or
    /// a blade jump larger than `max_jump` body diagonals, is refused and cuts nothing.
    pub fn cut(&mut self, blade: &Blade, from: &Pose, to: &Pose, settings: &CutSettings) -> Result<CutReport> {
        self.cut_mapped(blade, from, to, settings, None)
    }

    /// Cuts the body where it is now, deformed by the nodal displacements `u`: the blade sweeps
    /// the world, and each swept triangle (refined to the cell size) is mapped into the rest
    /// shape by [`EfgModel::rest_position`], so the tissue is cut where the blade meets it. A sagging
    /// organ cut with [`EfgModel::cut`] would be cut where it was at rest instead.
    ///
    /// `edge` carries the blade's trailing edge (in the rest shape) from one call to the next, so
    /// that the strokes of consecutive frames join although the body moved in between: keep one
    /// [`RestEdge`] per tool and body, and clear it when the stroke ends.
    pub fn cut_deformed(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        u: &[Vec3<T>],
        edge: &mut RestEdge,
    ) -> Result<CutReport> {
        if u.len() != self.node_count() {
            return Err(EfgError::InvalidSetting(format!("{} displacements for {} nodes", u.len(), self.node_count())));
        }
        self.cut_mapped(blade, from, to, settings, Some((u, edge)))
    }

    /// The sweep of a blade through the deformed body, mapped into the rest shape: a grid of
    /// blade points (refined to the cell size) by sub-steps, each mapped by
    /// [`EfgModel::rest_position`]; the first row is the previous sweep's last one when `edge`
    /// holds it.
    fn sweep_deformed(
        &self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        u: &[Vec3<T>],
        edge: &mut RestEdge,
    ) -> Vec<[DVec3; 3]> {
        let (points, steps) = refine(&blade.points, from, to, settings, self.grid.cell_size);
        let map =
            |pose: &Pose| -> Vec<DVec3> { points.iter().map(|p| self.rest_position(u, pose.apply(*p))).collect() };
        let mut prev = if edge.points.len() == points.len() && edge.points.iter().all(|p| p.is_finite()) {
            std::mem::take(&mut edge.points)
        } else {
            map(from)
        };
        let mut out = Vec::new();
        for k in 0..steps {
            let next = map(&from.lerp(to, (k + 1) as f64 / steps as f64));
            for j in 0..points.len().saturating_sub(1) {
                push_quad(&mut out, prev[j], prev[j + 1], next[j], next[j + 1]);
            }
            prev = next;
        }
        edge.points = prev;
        out
    }

    /// The rest position `X` whose deformed position `X + u(X)` is `x`: a fixed-point iteration
    /// on `X = x - u(X)`, with `u(X)` the displacements of the nodes within two cells of `X`
    /// averaged with weights `(1 - d/r)^2` (defined outside the body too, and across cuts; the
    /// radius doubles up to twice if no node is that near). Farther from every node it is `x`.
    pub fn rest_position(&self, u: &[Vec3<T>], x: DVec3) -> DVec3 {
        let h = self.grid.cell_size;
        let r = 2.0 * h;
        let disp = |p: DVec3| {
            // two cells, or wider until some node is found (a blade reaching past the body)
            for reach in [r, 2.0 * r, 4.0 * r] {
                let (mut sum, mut w) = (DVec3::ZERO, 0.0);
                for n in self.nodes_within(p.to_array(), reach) {
                    let d = DVec3::from(cast3::<T, f64>(self.node_rest[n as usize])).distance(p);
                    let wk = (1.0 - d / reach).max(0.0).powi(2);
                    if let Some(un) = u.get(n as usize) {
                        sum += DVec3::from(cast3::<T, f64>(*un)) * wk;
                        w += wk;
                    }
                }
                if w > 0.0 {
                    return sum / w;
                }
            }
            DVec3::ZERO
        };
        let mut p = x;
        for _ in 0..6 {
            let next = x - disp(p);
            let moved = next.distance(p);
            p = next;
            if moved < 1e-6 * r {
                break;
            }
        }
        p
    }

    fn cut_mapped(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        deformed: Option<(&[Vec3<T>], &mut RestEdge)>,
    ) -> Result<CutReport> {
        let t0 = Instant::now();
        if !from.is_valid() || !to.is_valid() {
            return Err(EfgError::NonFiniteInput(format!(
                "blade pose {from:?} -> {to:?} (a pose must be finite, its rotation a unit quaternion)"
            )));
        }
        let g = self.grid;
        let h = g.cell_size;
        let lo = DVec3::from(g.origin);
        let hi = lo + DVec3::new(g.dims[0] as f64, g.dims[1] as f64, g.dims[2] as f64) * h;
        let diagonal = (hi - lo).length();
        let jump = blade.points.iter().map(|p| from.apply(*p).distance(to.apply(*p))).fold(0.0, f64::max);
        if jump > settings.max_jump * diagonal {
            return Err(EfgError::BladeJump { distance: jump, limit: settings.max_jump * diagonal });
        }
        let base = self.support;
        let reach = self.max_point_support.max(base);
        // Keep only the swept triangles that come near the body.
        let margin = DVec3::splat(reach);
        let swept = match deformed {
            None => sweep(blade, from, to, settings),
            Some((u, edge)) => self.sweep_deformed(blade, from, to, settings, u, edge),
        };
        let new: Vec<[DVec3; 3]> = swept
            .into_iter()
            .filter(|t| {
                let (tl, th) = tri_bounds(t);
                tl.cmple(hi + margin).all() && th.cmpge(lo - margin).all()
            })
            .collect();
        self.cut_with_triangles(new, settings, t0)
    }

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
        let g = self.grid;
        let base = self.support;
        let reach = self.max_point_support.max(base);
        let margin = DVec3::splat(reach);
        let first = self.cut.triangles().len();
        let mut report =
            CutReport { triangles_added: new.len(), triangle_range: first..first + new.len(), ..Default::default() };
        if new.is_empty() {
            report.upload = self.upload_bytes();
            report.fragments = self.fragment_cache.clone();
            report.detect_ms = t0.elapsed().as_secs_f64() * 1e3;
            return Ok(report);
        }
        // Candidate points: those in cells within `reach` of a new triangle.
        let mut candidates: Vec<u32> = Vec::new();
        for t in &new {
            let (tl, th) = tri_bounds(t);
            let (a, b) = (self.cell_range(tl - margin), self.cell_range(th + margin));
            for k in a[2]..=b[2] {
                for j in a[1]..=b[1] {
                    for i in a[0]..=b[0] {
                        let c = self.cell_of_grid[(k * g.dims[1] + j) * g.dims[0] + i];
                        if c != NO_INDEX {
                            candidates.extend(self.cell_points[c as usize]..self.cell_points[c as usize + 1]);
                        }
                    }
                }
            }
        }
        // Visibility against the new triangles, hashed by cell so that each point-node segment
        // meets only those near it (a frame of a deformed-body cut can sweep hundreds: asking
        // every one was half of the cut's time on the plugin's path).
        candidates.sort_unstable();
        candidates.dedup();
        let mut sheet = CutSurface::default();
        sheet.extend(&new, &g);
        let changed: Vec<(usize, Vec<u32>)> = candidates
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
            .collect();
        report.connections_removed +=
            changed.iter().map(|(p, kept)| self.point_nodes.len(*p) - kept.len()).sum::<usize>();
        self.cut.extend(&new, &g);
        let t1 = Instant::now();
        report.detect_ms = (t1 - t0).as_secs_f64() * 1e3;

        // Rewrite each changed row: MLS on what is left, refilled if that is not well posed.
        let mut touched: Vec<u32> = Vec::new();
        let mut old_rows: Vec<Vec<u32>> = Vec::new();
        let mut deactivated: Vec<(usize, Option<u32>, f64)> = Vec::new();
        for (p, kept) in changed {
            touched.extend_from_slice(self.point_nodes.row(p));
            old_rows.push(self.point_nodes.row(p).to_vec());
            let (nodes, support, refilled) = self.well_posed_row(p, kept, settings);
            report.points_changed += 1;
            report.points_refilled += usize::from(refilled);
            // Several points of one cut may pick the same refill node: a node whose adjacency
            // row has no room left is left out (the row must stay well posed without it).
            let nodes = nodes.and_then(|nodes| {
                let old = old_rows.last().map(Vec::as_slice).unwrap_or(&[]);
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
                    touched.extend_from_slice(&nodes);
                    self.rewrite_row(p, &nodes, support)?;
                }
                None => {
                    report.points_deactivated += 1;
                    deactivated.push((
                        p,
                        old_rows.last().and_then(|r| r.first().copied()),
                        self.point_volume[p].to_f64(),
                    ));
                    self.rewrite_row(p, &[], support)?;
                }
            }
        }
        // Fragments; dust is dropped. The full pass is needed only when some rewritten row's old
        // nodes may have stopped being connected to each other.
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
        report.upload = self.upload_bytes();
        report.topology_ms = t1.elapsed().as_secs_f64() * 1e3;
        Ok(report)
    }

    /// Grid cell indices (clamped) containing `x`.
    fn cell_range(&self, x: DVec3) -> [usize; 3] {
        let g = &self.grid;
        let mut out = [0; 3];
        for k in 0..3 {
            let c = ((x[k] - g.origin[k]) / g.cell_size).floor();
            out[k] = if c.is_finite() { c.clamp(0.0, (g.dims[k] - 1) as f64) as usize } else { 0 };
        }
        out
    }

    /// MLS of `nodes` at point `p` with support `support`; `None` if not well posed.
    fn try_mls(&self, p: usize, nodes: &[u32], support: f64) -> Option<(Vec<T>, Vec<Vec3<T>>)> {
        if nodes.len() < 4 || nodes.len() > self.point_nodes.capacity() {
            return None;
        }
        let pos: Vec<Vec3<T>> = nodes.iter().map(|&n| self.node_rest[n as usize]).collect();
        let mut phi = vec![T::ZERO; nodes.len()];
        let mut grad = vec![[T::ZERO; 3]; nodes.len()];
        shape_functions(
            self.point_pos[p],
            &pos,
            T::from_f64(support),
            self.settings.weight,
            self.settings.max_condition,
            &mut phi,
            &mut grad,
        )
        .ok()
        .map(|_| (phi, grad))
    }

    /// The support a row needs: the base support, or 1.1 x its farthest node.
    fn row_support(&self, p: usize, nodes: &[u32]) -> f64 {
        let x = cast3::<T, f64>(self.point_pos[p]);
        let far = nodes
            .iter()
            .map(|&n| {
                let xn = cast3::<T, f64>(self.node_rest[n as usize]);
                ((xn[0] - x[0]).powi(2) + (xn[1] - x[1]).powi(2) + (xn[2] - x[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max);
        self.support.max(1.1 * far)
    }

    /// The nodes point `p` should keep after a cut: `kept` if it is well posed; otherwise `kept`
    /// plus the nearest visible nodes, one at a time, until it is (within the row capacity and
    /// the nodes' adjacency capacity). Returns `(nodes or None, support, refilled)`.
    fn well_posed_row(&self, p: usize, mut kept: Vec<u32>, settings: &CutSettings) -> (Option<Vec<u32>>, f64, bool) {
        let s = self.row_support(p, &kept);
        if self.try_mls(p, &kept, s).is_some() {
            return (Some(kept), s, false);
        }
        let x = cast3::<T, f64>(self.point_pos[p]);
        let xv = DVec3::from(x);
        let radius = settings.refill_radius * self.support;
        let mut candidates: Vec<(f64, u32)> = self
            .nodes_within(x, radius)
            .into_iter()
            .filter(|n| !kept.contains(n) && !self.node_dropped[*n as usize])
            .filter(|&n| self.node_slots.len(n as usize) < self.node_slots.capacity())
            .map(|n| {
                let xn = cast3::<T, f64>(self.node_rest[n as usize]);
                (((xn[0] - x[0]).powi(2) + (xn[1] - x[1]).powi(2) + (xn[2] - x[2]).powi(2)).sqrt(), n)
            })
            .collect();
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (_, n) in candidates {
            if kept.len() >= self.point_nodes.capacity() {
                break;
            }
            // Visibility is checked lazily, nearest first: most rows are well posed again after
            // one to four nodes.
            if self.cut.blocks(xv, DVec3::from(cast3::<T, f64>(self.node_rest[n as usize])), &self.grid) {
                continue;
            }
            kept.push(n);
            kept.sort_unstable();
            let s = self.row_support(p, &kept);
            if self.try_mls(p, &kept, s).is_some() {
                return (Some(kept), s, true);
            }
        }
        (None, self.support, true)
    }

    /// Replaces point `p`'s row (nodes, values, gradients, inverse adjacency, penalty) in place.
    /// An empty `nodes` deactivates the point (its volume no longer counts).
    fn rewrite_row(&mut self, p: usize, nodes: &[u32], support: f64) -> Result<()> {
        let cap = self.point_nodes.capacity();
        // Everything that can fail is checked before anything changes.
        if nodes.len() > cap {
            return Err(EfgError::RowOverflow { row: p, needed: nodes.len(), capacity: cap });
        }
        let (phi, grad) = if nodes.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            self.try_mls(p, nodes, support).ok_or_else(|| EfgError::SingularMoment {
                point: p,
                reason: "a row rewritten by a cut is not well posed".into(),
            })?
        };
        let old: Vec<u32> = self.point_nodes.row(p).to_vec();
        if let Some(&n) =
            nodes.iter().find(|n| !old.contains(n) && self.node_slots.len(**n as usize) >= self.node_slots.capacity())
        {
            return Err(EfgError::RowOverflow {
                row: n as usize,
                needed: self.node_slots.capacity() + 1,
                capacity: self.node_slots.capacity(),
            });
        }
        // Remove the old row's entries from its nodes' adjacency.
        for (slot, &n) in old.iter().enumerate() {
            let flat = (p * cap + slot) as u32;
            if let Some(pos) = self.node_slots.row(n as usize).iter().position(|&s| s == flat) {
                self.node_slots.swap_remove(n as usize, pos);
            }
        }
        self.point_nodes.set_row(p, nodes)?;
        self.phi.set_row(p, &phi)?;
        self.grad.set_row(p, &grad)?;
        for (slot, &n) in nodes.iter().enumerate() {
            self.node_slots.push(n as usize, (p * cap + slot) as u32)?;
        }
        self.point_support[p] = T::from_f64(support);
        self.max_point_support = self.max_point_support.max(support);
        if nodes.is_empty() {
            self.point_volume[p] = T::ZERO;
        }
        self.point_stab[p] = T::from_f64(crate::model::build_stabilisation(self, p));
        self.point_symmetric[p] = crate::model::build_symmetric(self, p);
        Ok(())
    }

    /// Whether, for every group, all its nodes are still connected to each other through active
    /// points, found by a breadth-first search from each group's first node, bounded to
    /// `LOCAL_SEARCH` nodes a group. If so, no connected piece was split: every old path
    /// through a rewritten row can be rerouted. `false` means "not shown", and the caller runs
    /// the full pass.
    ///
    /// The searches also stop once, together, they have read half as many point rows as the
    /// full pass reads (every point once), so a cut costs at most 1.5 full passes here. Each
    /// search expands a point once (all its nodes are seen from it at once) and marks what it
    /// saw in stamp arrays, not hash sets: with a hash set per group and every point expanded
    /// from each of its nodes, this check cost 53 ms on a stroke through the 90k-node torus
    /// where the full pass costs 2.7 ms.
    fn rows_still_connected(&mut self, groups: &[Vec<u32>]) -> bool {
        const LOCAL_SEARCH: usize = 4096;
        if self.fragment_of.len() != self.node_count() {
            return false;
        }
        let groups: Vec<&Vec<u32>> = groups.iter().filter(|g| g.len() > 1).collect();
        if groups.is_empty() {
            return true;
        }
        let cap = self.point_nodes.capacity();
        let mut budget = self.point_count() / 2;
        // stamps: `node_seen[n] == s` / `point_seen[p] == s` while searching for group s - 1;
        // `member[n] == s` marks that group's nodes
        let mut node_seen = vec![0u32; self.node_count()];
        let mut member = vec![0u32; self.node_count()];
        let mut point_seen = vec![0u32; self.point_count()];
        let mut queue: std::collections::VecDeque<u32> = std::collections::VecDeque::new();
        for (g, group) in groups.iter().enumerate() {
            let stamp = g as u32 + 1;
            let start = group[0];
            member[start as usize] = stamp;
            let mut missing = 0usize;
            for &n in group.iter() {
                if member[n as usize] != stamp {
                    member[n as usize] = stamp;
                    missing += 1;
                }
            }
            queue.clear();
            node_seen[start as usize] = stamp;
            queue.push_back(start);
            let mut seen = 1usize;
            while missing > 0 {
                let Some(n) = queue.pop_front() else { return false };
                if seen > LOCAL_SEARCH {
                    return false;
                }
                for &slot in self.node_slots.row(n as usize) {
                    let p = slot as usize / cap;
                    if point_seen[p] == stamp {
                        continue;
                    }
                    point_seen[p] = stamp;
                    if budget == 0 {
                        return false;
                    }
                    budget -= 1;
                    for &m in self.point_nodes.row(p) {
                        if node_seen[m as usize] != stamp {
                            node_seen[m as usize] = stamp;
                            seen += 1;
                            missing -= usize::from(member[m as usize] == stamp);
                            queue.push_back(m);
                        }
                    }
                }
            }
        }
        true
    }

    /// Fragments from the node labels of the last full pass (the topology did not split since).
    fn fragments_from_labels(&self) -> Vec<Fragment> {
        let count = self.fragment_of.iter().filter(|&&l| l != NO_INDEX).map(|&l| l as usize + 1).max().unwrap_or(0);
        let mut nodes: Vec<Vec<u32>> = vec![Vec::new(); count];
        let mut mass = vec![0.0f64; count];
        let (mut points, mut volume) = (vec![0usize; count], vec![0.0f64; count]);
        for (n, &l) in self.fragment_of.iter().enumerate() {
            if l != NO_INDEX && !self.node_dropped[n] && self.node_slots.len(n) > 0 {
                nodes[l as usize].push(n as u32);
                mass[l as usize] += self.mass[n].to_f64();
            }
        }
        for p in 0..self.point_count() {
            if let Some(&first) = self.point_nodes.row(p).first() {
                let l = self.fragment_of[first as usize];
                if l != NO_INDEX {
                    points[l as usize] += 1;
                    volume[l as usize] += self.point_volume[p].to_f64();
                }
            }
        }
        nodes
            .into_iter()
            .enumerate()
            .filter(|(_, n)| !n.is_empty())
            .map(|(l, n)| Fragment { nodes: n.into(), points: points[l], mass: mass[l], volume: volume[l] })
            .collect()
    }

    /// The connected piece node `n` is in, as a label: two nodes with the same label are in the
    /// same piece (as of the last cut; a body never cut is one piece, label 0). `None` for a node
    /// that is dropped, used by no point, or out of range.
    pub fn fragment_label(&self, n: usize) -> Option<u32> {
        if n >= self.node_count() || self.node_dropped[n] || self.node_slots.len(n) == 0 {
            return None;
        }
        if self.fragment_of.len() != self.node_count() {
            return Some(0);
        }
        Some(self.fragment_of[n]).filter(|&l| l != NO_INDEX)
    }

    /// The connected pieces of the body (nodes joined through active points), largest first;
    /// dropped nodes are not in any. Also records each node's piece for the incremental check.
    pub fn fragments(&mut self) -> Vec<Fragment> {
        let nn = self.node_count();
        // Union-find by size with path halving, over flat arrays.
        let mut parent: Vec<u32> = (0..nn as u32).collect();
        let mut size = vec![1u32; nn];
        fn find(parent: &mut [u32], mut i: u32) -> u32 {
            while parent[i as usize] != i {
                let gp = parent[parent[i as usize] as usize];
                parent[i as usize] = gp;
                i = gp;
            }
            i
        }
        for p in 0..self.point_count() {
            let row = self.point_nodes.row(p);
            let Some(&first) = row.first() else { continue };
            let mut a = find(&mut parent, first);
            for &n in &row[1..] {
                let b = find(&mut parent, n);
                if a != b {
                    let (big, small) = if size[a as usize] >= size[b as usize] { (a, b) } else { (b, a) };
                    parent[small as usize] = big;
                    size[big as usize] += size[small as usize];
                    a = big;
                }
            }
        }
        // Order pieces by size (largest first), ties by smallest node: deterministic.
        let mut roots: Vec<(u32, u32)> = Vec::new(); // (root, smallest node)
        let mut label = vec![NO_INDEX; nn];
        for n in 0..nn {
            if self.node_dropped[n] || self.node_slots.len(n) == 0 {
                continue;
            }
            let r = find(&mut parent, n as u32) as usize;
            if label[r] == NO_INDEX {
                label[r] = roots.len() as u32;
                roots.push((r as u32, n as u32));
            }
        }
        let mut order: Vec<usize> = (0..roots.len()).collect();
        order.sort_by(|&a, &b| {
            size[roots[b].0 as usize].cmp(&size[roots[a].0 as usize]).then(roots[a].1.cmp(&roots[b].1))
        });
        let mut rank = vec![0u32; roots.len()];
        for (i, &o) in order.iter().enumerate() {
            rank[o] = i as u32;
        }
        self.fragment_of = (0..nn)
            .map(|n| {
                if self.node_dropped[n] || self.node_slots.len(n) == 0 {
                    NO_INDEX
                } else {
                    rank[label[find(&mut parent, n as u32) as usize] as usize]
                }
            })
            .collect();
        let out = self.fragments_from_labels();
        self.fragment_cache = out.clone();
        out
    }
}

fn tri_bounds(t: &[DVec3; 3]) -> (DVec3, DVec3) {
    (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]))
}
