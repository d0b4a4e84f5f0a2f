//! The blade's swept triangles between two poses, and the trailing edge that joins the sweeps
//! of consecutive frames.

use glam::DVec3;

use super::{Blade, CutSettings, Pose};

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
pub(super) fn refine(
    points: &[DVec3],
    from: &Pose,
    to: &Pose,
    settings: &CutSettings,
    max_edge: f64,
) -> (Vec<DVec3>, usize) {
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
pub(super) fn push_quad(out: &mut Vec<[DVec3; 3]>, a0: DVec3, a1: DVec3, b0: DVec3, b1: DVec3) {
    for tri in [[a0, a1, b1], [a0, b1, b0]] {
        let area = (tri[1] - tri[0]).cross(tri[2] - tri[0]).length();
        let scale = (tri[1] - tri[0]).length_squared().max((tri[2] - tri[0]).length_squared());
        if area > 1e-12 * scale && scale > 0.0 {
            out.push(tri);
        }
    }
}

/// Where a blade's trailing edge lies in a body's rest shape after a cut of the deformed body
/// ([`EfgModel::cut_deformed`](crate::model::EfgModel::cut_deformed)): the next sweep starts from it, so consecutive sweeps join
/// without cracks although the body moved between them. Keep one per tool and body; a fresh
/// (default) one starts a new stroke.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RestEdge {
    pub(super) points: Vec<DVec3>,
}

impl RestEdge {
    /// Forgets the edge: the next sweep starts a new stroke.
    pub fn clear(&mut self) {
        self.points.clear();
    }
}
