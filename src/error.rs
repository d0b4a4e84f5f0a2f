//! The crate's typed errors.

use thiserror::Error;

/// Everything that can go wrong building or stepping a body.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EfgError {
    /// Young's modulus must be finite and positive.
    #[error("Young's modulus must be finite and > 0, got {0}")]
    InvalidYoungsModulus(f64),
    /// Poisson's ratio must lie in `[0, 0.5)`; 0.5 (incompressible) makes lambda infinite.
    #[error("Poisson ratio must be finite and in [0, 0.5), got {0}")]
    InvalidPoissonRatio(f64),
    /// Density must be finite and positive.
    #[error("density must be finite and > 0, got {0}")]
    InvalidDensity(f64),
    /// Damping coefficients must be finite and non-negative.
    #[error("damping coefficients must be finite and >= 0, got mass {mass}, stiffness {stiffness}")]
    InvalidDamping {
        /// Mass-proportional coefficient (1/s).
        mass: f64,
        /// Stiffness-proportional coefficient (s).
        stiffness: f64,
    },
    /// The mesh has no triangles or no vertices.
    #[error("the mesh is empty")]
    EmptyMesh,
    /// A triangle names a vertex that does not exist.
    #[error("triangle {triangle} refers to vertex {index}, but the mesh has {vertex_count} vertices")]
    IndexOutOfRange {
        /// The triangle.
        triangle: usize,
        /// The offending index.
        index: u32,
        /// The number of vertices.
        vertex_count: usize,
    },
    /// A vertex position is NaN or infinite.
    #[error("vertex {0} has a non-finite position")]
    NonFiniteVertex(usize),
    /// The mesh is not closed: some edges are not shared by exactly two triangles of opposite
    /// orientation.
    #[error("the mesh is not closed and consistently oriented: {bad_edges} bad edges (first: {first:?})")]
    OpenMesh {
        /// Number of edges used by other than one triangle each way.
        bad_edges: usize,
        /// One of them, as vertex indices.
        first: (u32, u32),
    },
    /// The mesh is too open to repair: its holes cover more of its surface than the limit of
    /// [`crate::model::OpenMeshPolicy::Repair`] (a single sheet, a bowl).
    #[error("the mesh is too open to fill: {defects} (limit {:.1}%)", limit * 100.0)]
    MeshTooOpen {
        /// What is wrong with it.
        defects: crate::model::MeshDefects,
        /// The limit on the holes' area, as a fraction of the surface.
        limit: f64,
    },
    /// The mesh encloses no volume.
    #[error("the mesh encloses no volume (signed volume {0})")]
    ZeroVolume(f64),
    /// A shape parameter is invalid (negative radius, inverted box, NaN).
    #[error("invalid shape: {0}")]
    InvalidShape(String),
    /// The cell size is zero, negative or not finite.
    #[error("cell size must be finite and > 0, got {0}")]
    InvalidCellSize(f64),
    /// The cell size is so large that the body is not resolved.
    #[error("cell size {cell_size} is larger than the body's largest extent {extent}")]
    CellSizeTooLarge {
        /// The requested cell size.
        cell_size: f64,
        /// The body's largest bounding-box extent.
        extent: f64,
    },
    /// The cell size is so small that the background grid would be too large.
    #[error("cell size {cell_size} makes a background grid of {cells} cells (limit {limit})")]
    CellSizeTooSmall {
        /// The requested cell size.
        cell_size: f64,
        /// Grid cells it would need.
        cells: u64,
        /// The limit.
        limit: u64,
    },
    /// An invalid build or solver setting.
    #[error("invalid setting: {0}")]
    InvalidSetting(String),
    /// The voxelisation left no integration cell inside the body.
    #[error("no integration cell lies inside the body")]
    NoCells,
    /// A padded row would exceed its capacity.
    #[error("row {row} would hold {needed} entries, capacity is {capacity}")]
    RowOverflow {
        /// The row.
        row: usize,
        /// Entries it would need.
        needed: usize,
        /// The row capacity.
        capacity: usize,
    },
    /// An integration point has too few supporting nodes, or they are coplanar: its MLS moment
    /// matrix is singular or too badly conditioned to invert.
    #[error("integration point {point}: MLS moment matrix {reason}")]
    SingularMoment {
        /// The integration point (or `usize::MAX` for a free evaluation point).
        point: usize,
        /// What is wrong (too few nodes, condition number).
        reason: String,
    },
    /// A node receives no mass (no integration point sees it).
    #[error("node {0} has no positive mass")]
    ZeroMass(usize),
    /// A node index is out of range.
    #[error("node {index} does not exist (the body has {count} nodes)")]
    NodeOutOfRange {
        /// The index.
        index: usize,
        /// Node count.
        count: usize,
    },
    /// A non-finite value was given as input (a force, a displacement, a time step).
    #[error("non-finite input: {0}")]
    NonFiniteInput(String),
    /// Conjugate gradient met `p^T A p <= 0`: A is not positive definite (a bug or a massless
    /// node). The step is abandoned and the state is left as it was.
    #[error("CG breakdown at iteration {iteration}: p^T A p = {curvature}")]
    NotPositiveDefinite {
        /// CG iteration.
        iteration: usize,
        /// The offending `p^T A p`.
        curvature: f64,
    },
    /// A blade needs at least two finite, distinct points.
    #[error("invalid blade: {0}")]
    InvalidBlade(String),
    /// The blade moved farther between two poses than the limit: a teleport, not a cut.
    #[error("the blade jumped {distance} m between poses (limit {limit} m)")]
    BladeJump {
        /// Largest displacement of a blade point.
        distance: f64,
        /// The limit.
        limit: f64,
    },
    /// No usable GPU: no adapter, limits too low, a buffer too large, or the device was lost.
    /// The CPU path is unaffected and can take over with the state intact.
    #[error("GPU unavailable: {0}")]
    NoGpu(String),
    /// The state became non-finite during a step; the state is restored to the start of the step.
    #[error("the step produced non-finite values; state restored")]
    Diverged,
}

/// Shorthand for results of this crate.
pub type Result<T, E = EfgError> = std::result::Result<T, E>;
