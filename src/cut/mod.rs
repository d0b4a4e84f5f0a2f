//! Cutting: a blade (a polyline in its tool's frame) sweeps a surface between two poses; the
//! swept triangles join the body's persistent cut surface; every integration point near them
//! drops the nodes it can no longer see (the visibility criterion: the segment from the point to
//! the node crosses the cut); a point left without 4 well-placed nodes is refilled with the
//! nearest visible nodes (its support grows to reach them), or deactivated when none will do.
//! Rows are rewritten in place, their batches go dirty, nothing is reallocated. Pieces that no
//! longer connect are reported as fragments; dust too small to simulate is dropped.
//!
//! No Bevy imports here.
//!
//! One topic a file: [`sweep`](sweep()) (the blade's swept triangles), `deformed` (a cut where the
//! body is now, mapped into the rest shape), `visibility` (the new triangles applied to the
//! integration points' rows), `refill` (a row left ill-posed), `fragments` (the connected
//! pieces). The cut sheet itself, [`CutSurface`], is part of the model's state
//! (`model/sheet.rs`): the model asks it whether a segment is cut, and this module grows it.

mod deformed;
mod fragments;
mod refill;
mod sweep;
mod visibility;

use glam::{DQuat, DVec3};

use crate::error::{EfgError, Result};
use crate::model::UploadBytes;

pub use crate::model::{CutSurface, Fragment};
pub use sweep::{RestEdge, sweep};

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

    /// The pose a share `s` of the way to `other` (translation linear, rotation slerped).
    pub(crate) fn lerp(&self, other: &Pose, s: f64) -> Pose {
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

/// A triangle's bounding box.
fn tri_bounds(t: &[DVec3; 3]) -> (DVec3, DVec3) {
    (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]))
}
