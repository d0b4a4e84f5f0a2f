//! A cut of the body where it is now: the blade sweeps the world and each swept triangle is
//! mapped into the rest shape.

use std::time::Instant;

use glam::DVec3;

use super::sweep::{push_quad, refine, sweep};
use super::{Blade, CutReport, CutSettings, Pose, RestEdge, tri_bounds};
use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::EfgModel;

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
    pub(super) fn sweep_deformed(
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

    pub(super) fn cut_mapped(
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
}
