//! The Bevy plugin: cuttable soft bodies as components, simulated every fixed step.
//!
//! ```no_run
//! use bevy::prelude::*;
//! use bevy_efg::plugin::*;
//! use bevy_efg::prelude::*;
//! // Bevy's prelude has a `Material` trait too: name ours explicitly
//! use bevy_efg::Material;
//!
//! App::new()
//!     .add_plugins((MinimalPlugins, AssetPlugin::default(), bevy::mesh::MeshPlugin))
//!     .add_plugins(EfgPlugins::default())
//!     .add_systems(Startup, |mut commands: Commands| {
//!         // a soft cube sitting on its lowest nodes, cut by a blade that moves through it
//!         commands.spawn(
//!             SoftBody::from_shape(Shape::Cuboid { min: [-0.1; 3], max: [0.1; 3] })
//!                 .with_material(Material::soft_tissue())
//!                 .with_cell_size(0.02)
//!                 .fixed_below(-0.09),
//!         );
//!         let blade = Blade::straight([0.0, 0.0, -0.2].into(), [0.0, 0.0, 0.2].into()).unwrap();
//!         commands.spawn((CuttingTool::new(blade), Transform::from_xyz(0.0, 0.3, 0.0)));
//!     })
//!     .run();
//! ```
//!
//! # Phases
//!
//! Each fixed step (the schedule is [`FixedUpdate`] unless [`EfgPlugins::in_schedule`] says
//! otherwise) runs the sets of [`EfgSystems`] in order: `Spawn` builds the bodies added since the
//! last step, `Tools` reads the tools' poses and grasps, `Cut` cuts, `Step` advances every body by
//! the schedule's time step, `SoftContact` resolves contact between soft bodies (experimental,
//! off by default: [`EfgSettings::soft_contact`]), `Contact` pushes the bodies' nodes out of
//! rapier colliders and hands the reaction to dynamic bodies (feature `rapier`). `Writeback` runs
//! in [`PostUpdate`]: it writes positions and normals into the body's mesh, and new indices when
//! a cut split it.
//!
//! # Frames
//!
//! A body is simulated in world coordinates: at spawn its entity's [`GlobalTransform`] is baked
//! into the rest shape and its [`Transform`] reset to identity, so the mesh it renders holds world
//! positions. Spawn bodies at the top level of the hierarchy.
//!
//! # What a scene learns
//!
//! [`BodyReady`] when a body is built (with the backend and resolution it got), [`BodySpawnFailed`]
//! when its input was wrong (the rest of the app goes on), [`BodyCut`] when a tool cut it, and
//! [`FragmentSeparated`] when a piece came off: the piece is its own entity ([`EfgFragment`]) with
//! its own mesh, still simulated by its body.

mod body;
#[cfg(feature = "rapier")]
mod contact;
mod cut;
mod grasp;
mod messages;
#[cfg(feature = "render")]
mod render;
mod settings;
mod soft_contact;
mod spawn;
mod systems;
#[cfg(feature = "ui")]
mod ui;

use std::sync::Arc;

use bevy::app::{PluginGroupBuilder, PostUpdate};
use bevy::ecs::intern::Interned;
use bevy::ecs::schedule::ScheduleLabel;
use bevy::math::DVec3;
use bevy::prelude::*;

pub use crate::sim::{BackendKind, StepInfo};
pub use body::*;
#[cfg(feature = "rapier")]
pub use contact::{ContactForce, EfgContactPlugin, NoSoftContact};
pub use cut::*;
pub use grasp::*;
pub use messages::*;
#[cfg(feature = "render")]
pub use render::{
    CaptureCamera, CaptureTarget, CapturedFrames, DeviceMeshWrites, FrameCapture, FrameStats, RenderStopped,
    measure_and_save, tolerant_render_errors,
};
pub use settings::*;
pub use soft_contact::{EfgSoftContacts, SoftContactPair};
#[cfg(feature = "ui")]
pub use ui::{EfgDebugView, EfgUiPlugin};

pub use crate::contact::SoftContactSettings;
use crate::cut::{Blade, CutSettings, Pose};
use crate::gpu::GpuContext;
use crate::model::{Material, OpenMeshPolicy, Quadrature, Shape};
use crate::solver::SolverSettings;

/// The phases of one simulation step, in order (see the [module docs](self)).
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EfgSystems {
    /// Builds bodies whose [`SoftBody`] was added.
    Spawn,
    /// Reads tool poses; grasps and releases.
    Tools,
    /// Cuts bodies with the tools' swept blades.
    Cut,
    /// Advances every awake body by the time step.
    Step,
    /// Contact between soft bodies, the pieces of a cut body, and (opted in) distant parts of
    /// one piece.
    SoftContact,
    /// Contact with rapier colliders (feature `rapier`).
    Contact,
    /// Writes positions, normals and indices into the meshes (in [`PostUpdate`]).
    Writeback,
}

/// The schedule the simulation runs in (a resource the sub-plugins read).
#[derive(Resource, Debug, Clone, Copy)]
pub struct EfgSchedule(pub Interned<dyn ScheduleLabel>);

/// The device the GPU backend uses, if one was found (a resource).
#[derive(Resource, Clone, Default)]
pub struct EfgGpu {
    /// The context; `None` when no adapter was found or none was asked for.
    pub context: Option<Arc<GpuContext>>,
    /// Why there is no context, or which adapter it is.
    pub note: String,
    /// The context is Bevy's own render device (so GPU bodies can write their meshes' vertex
    /// buffers on it; see [`EfgSettings::surface_on_device`]).
    pub shares_renderer: bool,
    /// The render world writes device-mapped surfaces into Bevy's vertex buffers (set up when
    /// the app starts, where [`EfgSettings::surface_on_device`] is on and a body may run on
    /// the renderer's device); GPU bodies spawned while it is true map their surface there.
    pub device_meshes: bool,
}

/// Everything the crate adds to an app: the core (spawn, step, writeback, tools), cutting, with
/// feature `rapier` contact, with feature `ui` the panel ([`EfgUiPlugin`]). Disable a part with
/// Bevy's usual `EfgPlugins::default().build().disable::<EfgCutPlugin>()`; the GPU backend is
/// turned off with [`Backend::Cpu`]. Add it after Bevy's `DefaultPlugins`: where Bevy renders,
/// the GPU backend then steps on the renderer's own device.
pub struct EfgPlugins {
    schedule: Interned<dyn ScheduleLabel>,
    settings: EfgSettings,
}

impl Default for EfgPlugins {
    fn default() -> Self {
        Self { schedule: FixedUpdate.intern(), settings: EfgSettings::default() }
    }
}

impl EfgPlugins {
    /// Runs the simulation in `schedule` instead of [`FixedUpdate`] (its `Time` delta is the step).
    pub fn in_schedule(mut self, schedule: impl ScheduleLabel) -> Self {
        self.schedule = schedule.intern();
        self
    }

    /// All settings at once.
    pub fn with_settings(mut self, settings: EfgSettings) -> Self {
        self.settings = settings;
        self
    }

    /// Where bodies run.
    pub fn with_backend(mut self, backend: Backend) -> Self {
        self.settings.backend = backend;
        self
    }

    /// CPU precision.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.settings.precision = precision;
        self
    }

    /// Solver iterations, tolerance and elasticity model.
    pub fn with_solver(mut self, solver: SolverSettings) -> Self {
        self.settings.solver = solver;
        self
    }

    /// Gravity, world frame.
    pub fn with_gravity(mut self, gravity: Vec3) -> Self {
        self.settings.gravity = gravity;
        self
    }
}

impl PluginGroup for EfgPlugins {
    fn build(self) -> PluginGroupBuilder {
        let g = PluginGroupBuilder::start::<Self>()
            .add(EfgCorePlugin { schedule: self.schedule, settings: self.settings })
            .add(EfgCutPlugin);
        #[cfg(feature = "rapier")]
        let g = g.add(EfgContactPlugin);
        #[cfg(feature = "ui")]
        let g = g.add(EfgUiPlugin);
        g
    }
}

/// Spawning, stepping, tools (grasping), writeback, messages.
pub struct EfgCorePlugin {
    /// The schedule the simulation runs in.
    pub schedule: Interned<dyn ScheduleLabel>,
    /// Initial settings.
    pub settings: EfgSettings,
}

impl Plugin for EfgCorePlugin {
    fn build(&self, app: &mut App) {
        let s = self.schedule;
        #[cfg(feature = "render")]
        let renders = app.is_plugin_added::<bevy::render::RenderPlugin>();
        #[cfg(not(feature = "render"))]
        let renders = false;
        let gpu = match self.settings.backend {
            Backend::Cpu => {
                EfgGpu { context: None, note: "backend Cpu".into(), shares_renderer: false, device_meshes: false }
            }
            // the renderer's device arrives in `finish`
            Backend::Auto | Backend::Gpu if renders => {
                app.insert_resource(AwaitRenderDevice);
                EfgGpu {
                    context: None,
                    note: "waiting for the renderer".into(),
                    shares_renderer: false,
                    device_meshes: false,
                }
            }
            Backend::Auto | Backend::Gpu => headless_gpu(),
        };
        app.register_type::<EfgSettings>()
            .register_type::<EfgFrameStats>()
            .register_type::<SoftBody>()
            .register_type::<EfgFragment>()
            .register_type::<Grasper>()
            .register_type::<BodyStats>()
            .insert_resource(self.settings.clone())
            .insert_resource(gpu)
            .insert_resource(EfgSchedule(s))
            .init_resource::<EfgFrameStats>()
            .init_resource::<EfgSoftContacts>()
            .register_type::<EfgSoftContacts>()
            .add_message::<BodyReady>()
            .add_message::<BodySpawnFailed>()
            .add_message::<BodyCut>()
            .add_message::<FragmentSeparated>()
            .configure_sets(
                s,
                (
                    EfgSystems::Spawn,
                    EfgSystems::Tools,
                    EfgSystems::Cut,
                    EfgSystems::Step,
                    EfgSystems::SoftContact,
                    EfgSystems::Contact,
                )
                    .chain(),
            )
            .add_systems(s, spawn::spawn_bodies.in_set(EfgSystems::Spawn))
            .add_systems(s, (systems::apply_settings, systems::grasp).chain().in_set(EfgSystems::Tools))
            .add_systems(s, systems::step_bodies.in_set(EfgSystems::Step))
            .add_systems(s, soft_contact::soft_contact.in_set(EfgSystems::SoftContact))
            .add_systems(PostUpdate, systems::writeback.in_set(EfgSystems::Writeback));
        #[cfg(feature = "render")]
        app.add_systems(
            PostUpdate,
            (render::prepare_drawables, systems::update_device_meshes).after(EfgSystems::Writeback),
        );
    }

    fn finish(&self, app: &mut App) {
        // Bevy's RenderPlugin (added before us) has its device by now.
        if app.world_mut().remove_resource::<AwaitRenderDevice>().is_none() {
            return;
        }
        #[cfg(feature = "render")]
        let mut gpu = render::adopt_render_device(app).unwrap_or_else(headless_gpu);
        #[cfg(feature = "render")]
        if let (Some(settings), Some(ctx)) = (app.world().get_resource::<EfgSettings>(), &gpu.context) {
            // only where a body can run on the device: Bevy's vertex buffers then get the
            // usage the write needs
            let bodies_may_run_there = settings.backend == Backend::Gpu
                || settings.allow_software_gpu
                || ctx.adapter.device_type != wgpu::DeviceType::Cpu;
            if gpu.shares_renderer && settings.surface_on_device && bodies_may_run_there {
                render::enable_device_meshes(app);
                gpu.device_meshes = true;
            }
        }
        #[cfg(not(feature = "render"))]
        let gpu = headless_gpu();
        app.insert_resource(gpu);
    }
}

/// Present between `build` and `finish` when the GPU context is to come from Bevy's renderer.
#[derive(Resource)]
struct AwaitRenderDevice;

/// The crate's own headless device, or why there is none.
fn headless_gpu() -> EfgGpu {
    match GpuContext::headless() {
        Ok(ctx) => {
            let note = format!("{} ({:?}, {:?})", ctx.adapter.name, ctx.adapter.backend, ctx.adapter.device_type);
            EfgGpu { context: Some(Arc::new(ctx)), note, shares_renderer: false, device_meshes: false }
        }
        Err(e) => EfgGpu { context: None, note: e.to_string(), shares_renderer: false, device_meshes: false },
    }
}

/// An entity's world transform as of now: its `Transform` for a top-level entity (its
/// `GlobalTransform` is only propagated in `PostUpdate`, after the simulation ran), its
/// `GlobalTransform` for a child.
pub(crate) fn world_transform(local: &Transform, global: &GlobalTransform, is_child: bool) -> GlobalTransform {
    if is_child { *global } else { GlobalTransform::from(*local) }
}

/// The simulation state of a built body (added by the plugin next to [`SoftBody`]).
#[derive(Component)]
pub struct EfgBodyState {
    sim: bevy::platform::cell::SyncCell<Box<dyn crate::sim::Simulation>>,
    kind: BackendKind,
    total_mass: f64,
    mesh: Handle<Mesh>,
    /// Bevy vertex -> surface vertex.
    vertex_map: Vec<u32>,
    /// Surface vertex positions after the last step, world frame.
    positions: Vec<[f32; 3]>,
    /// Surface vertex positions one step earlier.
    previous: Vec<[f32; 3]>,
    pieces: Vec<systems::Piece>,
    /// The connected pieces the last cut reported, for the writeback's repartition.
    fragments: Vec<crate::cut::Fragment>,
    /// The mesh's triangles (Bevy numbering; the surface's once generated).
    all_indices: Vec<u32>,
    /// Surface vertices before any cut.
    base_vertices: usize,
    /// Whether the mesh is generated from the split surface (after the first splitting cut).
    generated: bool,
    /// UVs per uncut surface vertex, from the source mesh.
    uv: Option<Vec<[f32; 2]>>,
    /// Vertex colours per uncut surface vertex, from the source mesh.
    colors: Option<Vec<[f32; 4]>>,
    topology_changed: bool,
    moved: bool,
    still_steps: u32,
    wake: bool,
    friction: f32,
    cell_size: f64,
    /// The cut faces' colour.
    interior_color: [f32; 4],
    /// Metres of cut face per UV unit.
    interior_uv_scale: f32,
    /// Regions with their own colour in the cut faces (rest frame).
    region_colors: Vec<(Region, [f32; 4])>,
    /// Bevy vertices from this index on are the cut faces' own copies of their surface
    /// vertices (shaded with the caps' normals); `usize::MAX` while there are none.
    cap_from: usize,
    /// Per node: how far outside the rest surface it lies (contact), computed on first contact.
    node_offset: Vec<f32>,
    /// Nodes that rest on a static collider, held where they touch it through the next step.
    contact_holds: Vec<contact::ContactHold>,
    /// Nodes resting on another soft surface, held where they touch it through the next step.
    soft_holds: Vec<soft_contact::SoftHold>,
    /// The nodal forces soft holds put on this body (the weight of what rests on it), as last
    /// set; empty for none.
    soft_load: Vec<[f64; 3]>,
    /// Per piece holding on another surface: a held node of it and the piece's momentum after
    /// soft contact (before the rapier contact of the frame), kg m/s.
    soft_momentum: Vec<(u32, bevy::math::DVec3)>,
    /// Young's modulus relative to the material the body was spawned with.
    stiffness_scale: f64,
    /// Distant parts of the body touch each other.
    self_contact: bool,
    /// Counts the cuts that changed the surface (soft contact rebuilds its BVHs on a change).
    topology_generation: u64,
    /// The piece label of each surface vertex as of `topology_generation` (empty: one piece).
    vertex_piece: (u64, Vec<u32>),
    /// The device maps the render surface and writes the mesh's vertex buffers (see
    /// [`EfgSettings::surface_on_device`]): the writeback leaves positions and normals alone.
    on_device: bool,
    /// Counts the changes of `vertex_map` (the device's copy follows it).
    map_generation: u64,
    stats: BodyStats,
}

impl EfgBodyState {
    /// Whether the device maps this body's render surface and writes its meshes' vertex buffers
    /// (see [`EfgSettings::surface_on_device`]).
    pub fn surface_on_device(&self) -> bool {
        self.on_device
    }

    /// The last step's measurements.
    pub fn stats(&self) -> &BodyStats {
        &self.stats
    }

    /// What runs it.
    pub fn backend(&self) -> BackendKind {
        self.kind
    }

    /// Surface vertex positions (the body's surface numbering), world frame.
    pub fn surface_positions(&self) -> &[[f32; 3]] {
        &self.positions
    }

    /// Surface vertex positions at rest (the same numbering as
    /// [`EfgBodyState::surface_positions`]), world frame at spawn: displacement = now - rest.
    pub fn rest_surface_positions(&mut self) -> &[[f64; 3]] {
        &self.sim.get().rest_mesh().positions
    }

    /// The handle of the body's own mesh.
    pub fn mesh(&self) -> &Handle<Mesh> {
        &self.mesh
    }

    /// Total mass (kg).
    pub fn total_mass(&self) -> f64 {
        self.total_mass
    }

    /// Background cell size (m).
    pub fn cell_size(&self) -> f64 {
        self.cell_size
    }

    /// Wakes a sleeping body.
    pub fn wake(&mut self) {
        self.wake = true;
    }

    /// Which preconditioner the body's steps run, in words (Jacobi or the multigrid V-cycle, on
    /// the CPU or the GPU, and what [`crate::Preconditioner::Auto`] chose and why, once it has).
    pub fn preconditioner(&mut self) -> String {
        self.sim.get().preconditioner()
    }

    /// Young's modulus relative to the material the body was spawned with (1 until changed).
    pub fn stiffness_scale(&self) -> f64 {
        self.stiffness_scale
    }

    /// Changes the body's Young's modulus to `scale` times the spawned material's, live (the
    /// state is kept; the GPU body rebuilds its solver). A scale that is not finite and positive
    /// is refused and changes nothing.
    pub fn set_stiffness_scale(&mut self, scale: f64) -> crate::Result<()> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(crate::EfgError::InvalidSetting(format!("stiffness scale {scale}")));
        }
        let factor = scale / self.stiffness_scale;
        if factor != 1.0 {
            self.sim.get().scale_stiffness(factor)?;
            self.stiffness_scale = scale;
            self.wake = true;
        }
        Ok(())
    }

    /// Node positions now, world frame (the GPU body's as of its last step; no extra readback).
    pub fn node_positions(&mut self, out: &mut Vec<[f32; 3]>) {
        self.sim.get().node_positions(out);
    }

    /// Integration points, rest shape, world frame.
    pub fn point_positions(&mut self) -> Vec<[f32; 3]> {
        self.sim.get().point_positions()
    }

    /// The triangles cuts left inside the body, rest shape, world frame.
    pub fn cut_triangles(&mut self) -> Vec<[[f32; 3]; 3]> {
        self.sim.get().cut_triangles()
    }

    /// The largest stretch of the render surface: over every edge of its triangles, the edge's
    /// length now over its length at rest (1 at rest; soft tissue pulled hard by forceps
    /// reaches 2-3). Far more means the surface is stretched across something it should not
    /// be: a strip a blade left uncut between two pieces, or tissue caught on a collider. Edges
    /// under 0.1 mm at rest are skipped; NaN where the positions are not yet of the surface's
    /// numbering (after a cut, before the next step).
    pub fn max_edge_stretch(&mut self) -> f32 {
        let sim = self.sim.get();
        let mesh = sim.rest_mesh();
        let x = &self.positions;
        if x.len() != mesh.positions.len() {
            return f32::NAN; // positions of another numbering (a cut since the last step)
        }
        let mut worst = 0.0f64;
        for t in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (t[k] as usize, t[(k + 1) % 3] as usize);
                let (Some(pa), Some(pb)) = (x.get(a), x.get(b)) else { continue };
                let rest =
                    bevy::math::DVec3::from(mesh.positions[a]).distance(bevy::math::DVec3::from(mesh.positions[b]));
                if rest > 1e-4 {
                    worst = worst.max(Vec3::from(*pa).distance(Vec3::from(*pb)) as f64 / rest);
                }
            }
        }
        worst as f32
    }

    /// World axis-aligned bounds of the surface.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for p in &self.positions {
            lo = lo.min(Vec3::from(*p));
            hi = hi.max(Vec3::from(*p));
        }
        (lo, hi)
    }
}
