//! The messages a scene reads: a body built or refused, a cut, a piece come off.

use super::*;

/// A body was built.
#[derive(Message, Debug, Clone)]
pub struct BodyReady {
    /// Its entity.
    pub entity: Entity,
    /// What runs it.
    pub backend: BackendKind,
    /// Cells.
    pub cells: usize,
    /// Cell size (m).
    pub cell_size: f64,
    /// Surface vertices.
    pub vertices: usize,
}

/// A body could not be built from its input; the entity stays, without simulation.
#[derive(Message, Debug, Clone)]
pub struct BodySpawnFailed {
    /// Its entity.
    pub entity: Entity,
    /// Why.
    pub error: crate::EfgError,
}

/// A tool cut a body.
#[derive(Message, Debug, Clone)]
pub struct BodyCut {
    /// The body.
    pub body: Entity,
    /// The tool.
    pub tool: Entity,
    /// Cut-surface triangles added.
    pub triangles_added: usize,
    /// Connected pieces after the cut.
    pub pieces: usize,
}

/// A piece came off a body and became its own entity.
#[derive(Message, Debug, Clone)]
pub struct FragmentSeparated {
    /// The body.
    pub body: Entity,
    /// The new piece's entity ([`EfgFragment`], [`Mesh3d`]).
    pub fragment: Entity,
    /// Its mass (kg).
    pub mass: f64,
    /// Its nodes.
    pub nodes: usize,
}
