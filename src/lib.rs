//! # bevy_efg
//!
//! Cuttable soft tissue for Bevy scenes: an Element-Free Galerkin (EFG) soft body with an
//! implicit solver (matrix-free conjugate gradient), after Magnoux & Ozell's GPU data structure
//! for cuttable meshless soft bodies.
//!
//! The engine-free core builds a body from a mesh or a primitive ([`model`]), keeps the
//! paper's padded rows with batched-upload accounting ([`rows`]), steps it in f32 or f64 on the
//! CPU ([`solver`]) or in WGSL on any wgpu device ([`gpu`]), cuts it ([`cut`]) and maps the
//! render surface onto its nodes ([`surface`]); nothing in these modules imports Bevy. The Bevy
//! plugin (`plugin`, feature `plugin`) is glue over them.
//!
//! | feature | default | turns on | what it adds |
//! |---|---|---|---|
//! | (core) | always | | [`model`], [`rows`], [`solver`], [`cut`], [`contact`], [`surface`], [`gpu`], [`math`], [`error`]: no Bevy |
//! | `plugin` | yes | | `plugin`: `EfgPlugins`, `SoftBody` components, cutting tools and forceps, system sets, mesh writeback, messages (Bevy with only app, ECS, asset, mesh, log) |
//! | `rapier` | yes | `plugin` | `EfgContactPlugin`: two-way contact between bevy_rapier3d colliders and bodies (impulses to dynamic rigid bodies, `ContactForce` on each collider) |
//! | `render` | yes | `plugin` | Bevy's renderer, PBR, windows (X11), gizmos: bodies draw, the GPU backend steps on Bevy's `RenderDevice`, `FrameCapture` renders headless to PNG |
//! | `ui` | yes | `render` | `EfgUiPlugin`: the egui panel (settings live, timings and CG iterations plotted, debug views) |
//!
//! A headless simulation (a server, a CI test) builds far faster with
//! `default-features = false, features = ["plugin", "rapier"]`.
//!
//! ```
//! use bevy_efg::prelude::*;
//!
//! # fn main() -> Result<(), EfgError> {
//! let shape = Shape::Cuboid { min: [0.0, 0.0, 0.0], max: [0.2, 0.04, 0.04] };
//! let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01))?;
//! model.fix_nodes_where(|p| p[0] < 1e-6); // clamp the x = 0 face
//! let mut body = EfgBody::new(model, SolverSettings::default())?;
//! body.set_gravity([0.0, -9.81, 0.0])?;
//! for _ in 0..10 {
//!     let stats = body.step(1.0 / 60.0)?;
//!     assert!(stats.converged); // to a relative residual of 1e-3, within the cap of 200
//! }
//! # Ok(())
//! # }
//! ```
//!
//! | module | what it holds |
//! |---|---|
//! | [`model`] | [`Material`], [`Shape`] / [`TriMesh`], [`BuildSettings`], [`EfgModel`], MLS shape functions |
//! | [`rows`] | [`PaddedRows`]: fixed-capacity rows, row lengths, dirty batches, upload byte counts |
//! | [`solver`] | [`EfgBody`]: implicit step, static solve, explicit baseline, energy, critical step |
//! | [`contact`] | [`SoftContact`](contact::SoftContact): soft bodies touching each other and themselves (parry BVH, projection, Coulomb friction, exact momentum exchange) |
//! | [`cut`] | [`Blade`](cut::Blade), [`Pose`](cut::Pose), the swept cut surface, visibility update, refill, fragments |
//! | [`surface`] | [`SurfaceMapping`](surface::SurfaceMapping): render mesh -> node weights in padded rows |
//! | [`gpu`] | [`GpuSolver`](gpu::GpuSolver), [`GpuStiffness`](gpu::GpuStiffness), [`GpuSurface`](gpu::GpuSurface): WGSL kernels on any `wgpu::Device` |
//! | [`sim`] | [`Simulation`](sim::Simulation): one simulated body (model, surface mapping, stepper) on the CPU ([`CpuSim`](sim::CpuSim)) or the GPU ([`GpuSim`](sim::GpuSim)), what the plugin drives |
//! | [`math`] | the [`Real`] scalar trait (f32 / f64) and small vector helpers |
//! | [`error`] | [`EfgError`] and [`Result`] |
//! | `plugin` | (feature `plugin`) the Bevy plugin group, components, resources, messages; rapier contact, rendering and the panel behind their features |
#![warn(missing_docs)]

pub mod contact;
pub mod cut;
pub mod error;
pub mod gpu;
pub mod math;
pub mod model;
#[cfg(feature = "plugin")]
pub mod plugin;
pub mod rows;
pub mod sim;
pub mod solver;
pub mod surface;

pub use error::{EfgError, Result};
pub use math::Real;
pub use model::{BuildSettings, EfgModel, Material, Quadrature, Shape, TriMesh, WeightFunction};
pub use rows::PaddedRows;
pub use solver::{
    AUTO_MULTIGRID_ITERATIONS, AccuracyEstimate, BudgetEstimate, EfgBody, ElasticModel, Energy, MultigridStats,
    Preconditioner, PreconditionerInUse, SolverSettings, StepStats, cell_size_for_accuracy, cell_size_for_budget,
    static_compliance,
};

/// The types most users need.
pub mod prelude {
    pub use crate::cut::{Blade, CutReport, CutSettings, Fragment, Pose};
    pub use crate::error::EfgError;
    pub use crate::math::Real;
    pub use crate::model::{
        BuildSettings, EfgModel, Material, MeshDefects, OpenMeshPolicy, Quadrature, Shape, TriMesh, WeightFunction,
    };
    pub use crate::rows::PaddedRows;
    pub use crate::solver::{EfgBody, ElasticModel, Energy, Preconditioner, SolverSettings, StepStats};
    pub use crate::surface::SurfaceMapping;
}

/// The README's examples, compiled and run as doctests so they stay true.
#[doc = include_str!("../README.md")]
#[cfg(doctest)]
pub struct ReadmeDoctests;
