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

#[cfg(feature = "rapier")]
mod contact;
#[cfg(feature = "render")]
mod render;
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
#[cfg(feature = "rapier")]
pub use contact::{ContactForce, EfgContactPlugin, NoSoftContact};
#[cfg(feature = "render")]
pub use render::{
    CaptureCamera, CaptureTarget, CapturedFrames, DeviceMeshWrites, FrameCapture, FrameStats, RenderStopped,
    measure_and_save, tolerant_render_errors,
};
pub use soft_contact::{EfgSoftContacts, SoftContactPair};
#[cfg(feature = "ui")]
pub use ui::{EfgDebugView, EfgUiPlugin};

pub use crate::contact::SoftContactSettings;
use crate::cut::{Blade, CutSettings, Pose};
use crate::gpu::GpuContext;
use crate::model::{Material, OpenMeshPolicy, Quadrature, Shape};
use crate::solver::SolverSettings;

/// Where a body runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Reflect)]
pub enum Backend {
    /// The GPU when wgpu finds a hardware adapter (a software one only with
    /// [`EfgSettings::allow_software_gpu`]), the CPU otherwise; the log says which and why.
    #[default]
    Auto,
    /// Always the CPU.
    Cpu,
    /// The GPU; without one the body falls back to the CPU and an error is logged.
    Gpu,
}

/// Floating-point precision of the CPU path (the GPU path is always f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Reflect)]
pub enum Precision {
    /// Single precision: half the memory traffic, the GPU's precision.
    #[default]
    F32,
    /// Double precision.
    F64,
}

/// When a body at rest stops costing anything.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub struct SleepSettings {
    /// Whether bodies may sleep at all.
    pub enabled: bool,
    /// Below this surface speed (m/s) a body counts as still.
    pub speed: f32,
    /// Consecutive still steps before it sleeps.
    pub steps: u32,
}

impl Default for SleepSettings {
    fn default() -> Self {
        Self { enabled: true, speed: 1e-3, steps: 60 }
    }
}

/// Global simulation settings (a resource; change it at run time and the bodies follow).
#[derive(Resource, Debug, Clone, Reflect)]
#[reflect(Resource)]
pub struct EfgSettings {
    /// Where new bodies run.
    pub backend: Backend,
    /// CPU precision of new bodies.
    pub precision: Precision,
    /// Let [`Backend::Auto`] use a software adapter (e.g. lavapipe), usually slower than the CPU.
    pub allow_software_gpu: bool,
    /// PCG iterations, tolerance, linear or corotational elasticity, threads.
    pub solver: SolverSettings,
    /// Gravity (m/s^2), world frame.
    pub gravity: Vec3,
    /// Longest time step taken at once (s): a longer frame is clamped to it.
    pub max_dt: f32,
    /// Stops every body (the scene still renders).
    pub paused: bool,
    /// Sleeping bodies.
    pub sleep: SleepSettings,
    /// Contact between soft bodies (and between the pieces of a cut body). **Experimental and off
    /// by default**: bodies that collide are pushed apart with their momentum exchanged exactly,
    /// and a body resting on another (a stack) is held on it through the step, its weight
    /// loading the body beneath, and so is a piece cut off resting on the body it came from.
    /// Turn it on with `soft_contact.enabled = true`.
    pub soft_contact: SoftContactSettings,
    /// With Bevy's renderer and the GPU backend on its device (feature `render`): a GPU body's
    /// render surface is mapped on the device in the step's own submission, and the render
    /// world writes its positions and normals straight into the body's mesh vertex buffers,
    /// so no normals are computed on the CPU and no vertex data is uploaded per frame (the
    /// mesh assets change only when a cut changes their triangles; their positions in the main
    /// world are those of the last cut then; [`EfgBodyState::surface_positions`] stays
    /// current). On by default. Read when the app starts (the render world's writer is set up
    /// then, see [`EfgGpu::device_meshes`]) and at each body's spawn.
    pub surface_on_device: bool,
}

impl Default for EfgSettings {
    fn default() -> Self {
        Self {
            backend: Backend::Auto,
            precision: Precision::F32,
            allow_software_gpu: false,
            solver: SolverSettings::default().exact_momentum(true),
            gravity: Vec3::new(0.0, -9.81, 0.0),
            max_dt: 1.0 / 30.0,
            paused: false,
            sleep: SleepSettings::default(),
            // experimental and off: a fold onto its own piece does not hold yet (#15)
            soft_contact: SoftContactSettings { enabled: false, ..SoftContactSettings::default() },
            surface_on_device: true,
        }
    }
}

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

/// Cutting bodies with [`CuttingTool`]s.
pub struct EfgCutPlugin;

impl Plugin for EfgCutPlugin {
    fn build(&self, app: &mut App) {
        let s = app.world().get_resource::<EfgSchedule>().map(|s| s.0).unwrap_or_else(|| FixedUpdate.intern());
        app.register_type::<CuttingTool>().add_systems(s, systems::cut_bodies.in_set(EfgSystems::Cut));
    }
}

/// An entity's world transform as of now: its `Transform` for a top-level entity (its
/// `GlobalTransform` is only propagated in `PostUpdate`, after the simulation ran), its
/// `GlobalTransform` for a child.
pub(crate) fn world_transform(local: &Transform, global: &GlobalTransform, is_child: bool) -> GlobalTransform {
    if is_child { *global } else { GlobalTransform::from(*local) }
}

/// How finely a body is resolved.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub enum Resolution {
    /// Background cell size (m).
    CellSize(f64),
    /// About this many cells.
    Cells(usize),
    /// The finest resolution whose step fits this many milliseconds, from a step timed on a
    /// coarse probe of the same body on the same backend (the step's cost is linear in cells).
    FrameBudgetMs(f64),
    /// A resolution whose discretisation error is estimated to stay below this relative error
    /// (e.g. 0.01), the coarsest by that estimate: measured on the body's static sag under
    /// gravity. Two coarse probes (about 800 and 3,200 cells) are solved statically in f64; their
    /// compliance (the work of gravity, `sum m g . u`) taken as `W* + C h^2` (the rate
    /// `tests/cantilever.rs` measures) gives `C`, the limit `W*`, and the cell size where
    /// `|C| h^2 / |W*|` meets the target. The estimate errs on the fine side: the realised error
    /// comes out below the target (measured on rapier's clamped beam: docs/BENCHMARKS.md §8;
    /// `tests/plugin.rs` holds a 2% target there to 2.5%). The body must be held by fixed nodes
    /// (a free body has no static sag).
    AccuracyTarget(f64),
}

/// Nodes held fixed, world frame at spawn.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub enum FixedRegion {
    /// Nodes below this height (m).
    Below(f32),
    /// Nodes inside this box.
    Box {
        /// Lower corner.
        min: Vec3,
        /// Upper corner.
        max: Vec3,
    },
}

/// A region of a body, world frame at spawn.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub enum Region {
    /// A box.
    Box {
        /// Lower corner.
        min: Vec3,
        /// Upper corner.
        max: Vec3,
    },
    /// A ball.
    Sphere {
        /// Centre.
        center: Vec3,
        /// Radius.
        radius: f32,
    },
}

impl Region {
    /// Whether `p` is inside.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let p = DVec3::from(p);
        match *self {
            Region::Box { min, max } => p.cmpge(min.as_dvec3()).all() && p.cmple(max.as_dvec3()).all(),
            Region::Sphere { center, radius } => p.distance(center.as_dvec3()) <= radius as f64,
        }
    }
}

/// What a body is made from.
#[derive(Debug, Clone, Reflect)]
pub enum BodySource {
    /// A closed triangle mesh (vertices that share a position are welded); its attributes
    /// (UVs, colours) are kept in the body's own copy of the mesh.
    Mesh(Handle<Mesh>),
    /// A primitive; its render surface is generated.
    Shape(Shape),
}

/// A cuttable soft body: add it to an entity (with a [`Transform`]) and it is built at the next
/// step. Its mesh goes into the entity's [`Mesh3d`] (replaced by the body's own copy). A source
/// mesh's UVs and vertex colours are kept, through cuts too (a vertex a cut adds copies the
/// attributes of the uncut vertex it came from).
#[derive(Component, Debug, Clone, Reflect)]
#[reflect(Component)]
#[require(Transform)]
pub struct SoftBody {
    /// What it is made from.
    pub source: BodySource,
    /// Its material.
    pub material: Material,
    /// Its resolution.
    pub resolution: Resolution,
    /// One point per cell (fast) or 2x2x2 Gauss points (accurate).
    pub quadrature: Quadrature,
    /// Regions held fixed.
    pub fixed: Vec<FixedRegion>,
    /// Regions with their own Young's modulus (Pa; the Poisson ratio and density stay the
    /// body's): a stiffer tumour inside an organ.
    pub regions: Vec<(Region, f64)>,
    /// Friction coefficient against colliders (combined with the collider's by averaging).
    pub friction: f32,
    /// Triangles of the generated surface per full turn (primitive sources).
    pub surface_segments: u32,
    /// What to do with a mesh that is not closed (default: repair small holes, seams and
    /// flipped triangles, with a warning in the log; refuse a mostly open one).
    pub open_mesh: OpenMeshPolicy,
    /// The colour of the cut faces (linear RGBA, multiplying the material's base colour as
    /// vertex colours do): the tissue's inside. The faces are shaded apart from the skin, with
    /// the cut sheet's own normals.
    pub interior_color: [f32; 4],
    /// Regions whose inside shows in their own colour where a cut passes through them (linear
    /// RGBA, as [`SoftBody::interior_color`]; the last region containing a point wins): a
    /// tumour shows in the cut face.
    pub region_colors: Vec<(Region, [f32; 4])>,
    /// Metres of a cut face per UV unit, where the source mesh has UVs (default
    /// [`DEFAULT_INTERIOR_UV_SCALE`]): the cut faces' UVs are their rest positions projected on
    /// the cut's plane, so a texture of the tissue's inside tiles every this many metres.
    pub interior_uv_scale: f32,
    /// Whether distant parts of the body touch each other (a flap folded onto its own surface;
    /// off by default: it costs a query per surface vertex each step). Other bodies and the
    /// pieces a cut separates touch whatever this says.
    pub self_contact: bool,
}

impl SoftBody {
    fn with_source(source: BodySource) -> Self {
        Self {
            source,
            material: Material::soft_tissue(),
            resolution: Resolution::Cells(5_000),
            quadrature: Quadrature::OnePoint,
            fixed: Vec::new(),
            regions: Vec::new(),
            friction: 0.5,
            self_contact: false,
            surface_segments: 64,
            open_mesh: OpenMeshPolicy::default(),
            interior_color: DEFAULT_INTERIOR_COLOR,
            region_colors: Vec::new(),
            interior_uv_scale: DEFAULT_INTERIOR_UV_SCALE,
        }
    }

    /// Metres of a cut face per UV unit (see [`SoftBody::interior_uv_scale`]).
    #[must_use]
    pub fn with_interior_uv_scale(mut self, metres: f32) -> Self {
        self.interior_uv_scale = metres;
        self
    }

    /// The colour of the cut faces, the tissue's inside (see [`SoftBody::interior_color`]).
    #[must_use]
    pub fn with_interior_color(mut self, color: Color) -> Self {
        self.interior_color = color.to_linear().to_f32_array();
        self
    }

    /// What to do with a mesh that is not closed ([`OpenMeshPolicy::Refuse`] to insist on a
    /// watertight one).
    #[must_use]
    pub fn with_open_mesh(mut self, policy: OpenMeshPolicy) -> Self {
        self.open_mesh = policy;
        self
    }

    /// A body from a closed mesh.
    pub fn from_mesh(mesh: Handle<Mesh>) -> Self {
        Self::with_source(BodySource::Mesh(mesh))
    }

    /// A body from a primitive.
    pub fn from_shape(shape: Shape) -> Self {
        Self::with_source(BodySource::Shape(shape))
    }

    /// Its material.
    #[must_use]
    pub fn with_material(mut self, material: Material) -> Self {
        self.material = material;
        self
    }

    /// Background cell size (m).
    #[must_use]
    pub fn with_cell_size(mut self, h: f64) -> Self {
        self.resolution = Resolution::CellSize(h);
        self
    }

    /// About `n` cells.
    #[must_use]
    pub fn with_cells(mut self, n: usize) -> Self {
        self.resolution = Resolution::Cells(n);
        self
    }

    /// The finest resolution whose step fits `ms` (see [`Resolution::FrameBudgetMs`]).
    #[must_use]
    pub fn with_frame_budget_ms(mut self, ms: f64) -> Self {
        self.resolution = Resolution::FrameBudgetMs(ms);
        self
    }

    /// A resolution whose static-sag error is estimated to stay below `relative_error` (see
    /// [`Resolution::AccuracyTarget`]).
    #[must_use]
    pub fn with_accuracy_target(mut self, relative_error: f64) -> Self {
        self.resolution = Resolution::AccuracyTarget(relative_error);
        self
    }

    /// Holds the nodes below height `y` (world, at spawn).
    #[must_use]
    pub fn fixed_below(mut self, y: f32) -> Self {
        self.fixed.push(FixedRegion::Below(y));
        self
    }

    /// Holds the nodes inside a box (world, at spawn).
    #[must_use]
    pub fn fixed_in_box(mut self, min: Vec3, max: Vec3) -> Self {
        self.fixed.push(FixedRegion::Box { min, max });
        self
    }

    /// A region with its own Young's modulus (Pa), e.g. a tumour ten times stiffer than the
    /// organ around it.
    #[must_use]
    pub fn with_region(mut self, region: Region, youngs_modulus: f64) -> Self {
        self.regions.push((region, youngs_modulus));
        self
    }

    /// The colour a region's inside shows in a cut face (see [`SoftBody::region_colors`]); its
    /// stiffness is [`SoftBody::with_region`]'s.
    #[must_use]
    pub fn with_region_color(mut self, region: Region, color: Color) -> Self {
        self.region_colors.push((region, color.to_linear().to_f32_array()));
        self
    }

    /// Quadrature.
    #[must_use]
    pub fn with_quadrature(mut self, q: Quadrature) -> Self {
        self.quadrature = q;
        self
    }

    /// Lets distant parts of the body touch each other (see [`SoftBody::self_contact`]).
    #[must_use]
    pub fn with_self_contact(mut self, on: bool) -> Self {
        self.self_contact = on;
        self
    }

    /// Friction against colliders and other soft bodies.
    #[must_use]
    pub fn with_friction(mut self, mu: f32) -> Self {
        self.friction = mu;
        self
    }
}

/// The cut faces' default colour (linear RGBA): a deeper red than most tissue's skin, so that a
/// cut shows.
pub const DEFAULT_INTERIOR_COLOR: [f32; 4] = [0.55, 0.12, 0.12, 1.0];

/// The default [`SoftBody::interior_uv_scale`]: a UV unit per 5 cm of cut face.
pub const DEFAULT_INTERIOR_UV_SCALE: f32 = 0.05;

/// Per-body measurements of the last step.
#[derive(Debug, Clone, Copy, PartialEq, Default, Reflect)]
pub struct BodyStats {
    /// What runs the body.
    pub backend: Option<BackendKind>,
    /// Cells (integration points / quadrature points per cell).
    pub cells: usize,
    /// Nodes.
    pub nodes: usize,
    /// Surface vertices.
    pub vertices: usize,
    /// The last step.
    pub step: StepInfo,
    /// Cut detection and topology update in the last step (ms).
    pub cut_ms: f64,
    /// Contact in the last step (ms).
    pub contact_ms: f64,
    /// Surface vertex positions from the nodes after the last step (ms; on the GPU backend from
    /// the displacements the step read back).
    pub surface_ms: f64,
    /// Writeback in the last frame: normals and the mesh's attributes (ms).
    pub writeback_ms: f64,
    /// Bytes a batched upload of the last cut that changed rows moved, and what a full upload
    /// would have.
    pub upload_batched: usize,
    /// See `upload_batched`.
    pub upload_full: usize,
    /// Connected pieces.
    pub pieces: usize,
    /// Whether the body sleeps.
    pub sleeping: bool,
    /// Nodes pushed out of rapier colliders in the last step (counted once per collider), and
    /// nodes held on static colliders.
    pub contacts: usize,
    /// Surface vertices inside another soft body or piece (or, with self contact, a distant
    /// part of their own) in the last step.
    pub soft_contacts: usize,
    /// Vertex and index bytes the last writeback handed Bevy to upload for the body's meshes
    /// (a mesh asset written is uploaded whole): every frame the body moved on the CPU path,
    /// only after a cut where the device writes the vertex buffers
    /// ([`EfgSettings::surface_on_device`]).
    pub mesh_upload_bytes: u64,
}

/// Totals over all bodies for the last step (a resource, e.g. for a panel).
#[derive(Resource, Debug, Clone, Copy, PartialEq, Default, Reflect)]
#[reflect(Resource)]
pub struct EfgFrameStats {
    /// Bodies simulated.
    pub bodies: usize,
    /// Sum of step times (ms).
    pub step_ms: f64,
    /// Sum of cut times (ms).
    pub cut_ms: f64,
    /// Sum of contact times (ms).
    pub contact_ms: f64,
    /// Contact between soft bodies, all bodies together (ms).
    pub soft_contact_ms: f64,
    /// Most PCG iterations of any body.
    pub iterations: usize,
    /// Bytes uploaded to the GPU (see [`StepInfo::uploaded_bytes`]).
    pub uploaded_bytes: u64,
    /// Bytes read back from the GPU (see [`StepInfo::downloaded_bytes`]).
    pub downloaded_bytes: u64,
}

/// A piece of a body separated by a cut (the body's entity keeps the largest piece).
#[derive(Component, Debug, Clone, Copy, PartialEq, Eq, Reflect)]
#[reflect(Component)]
pub struct EfgFragment {
    /// The body it came from (which simulates it).
    pub body: Entity,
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

/// A blade: its segments (in the entity's frame) cut every body they sweep through between two
/// steps. Put it on any entity with a transform (a rapier kinematic body, typically).
#[derive(Component, Debug, Clone, Reflect)]
#[reflect(Component)]
#[require(Transform)]
pub struct CuttingTool {
    /// The cutting edge, in the entity's frame.
    pub blade: Blade,
    /// Cuts only while enabled.
    pub enabled: bool,
    /// Sweep limits and fragment size.
    pub settings: CutSettings,
    #[reflect(ignore)]
    last: Option<Pose>,
    /// Per body: the blade's trailing edge in its rest shape, so that the frames of one stroke
    /// join (cleared when the tool is disabled or jumps).
    #[reflect(ignore)]
    edges: std::collections::HashMap<Entity, crate::cut::RestEdge>,
}

impl CuttingTool {
    /// An enabled tool with the default cut settings.
    pub fn new(blade: Blade) -> Self {
        Self { blade, enabled: true, settings: CutSettings::default(), last: None, edges: Default::default() }
    }
}

/// Forceps: while `closed`, the body nodes that were within `radius` of the entity when it
/// closed follow it rigidly; opening releases them.
#[derive(Component, Debug, Clone, Default, Reflect)]
#[reflect(Component)]
#[require(Transform)]
pub struct Grasper {
    /// Grasp radius (m).
    pub radius: f32,
    /// Closed (holding) or open.
    pub closed: bool,
    /// The force the held tissue puts on the forceps in the last step (N, world frame): the
    /// held nodes' weight and the tissue's pull on them, what a haptic device renders. Zero
    /// while open; `None` while holding a body whose backend cannot tell (the GPU backend).
    pub force: Option<Vec3>,
    #[reflect(ignore)]
    held: Vec<(Entity, Vec<(u32, Vec3)>)>,
}

impl Grasper {
    /// Open forceps grasping within `radius`.
    pub fn new(radius: f32) -> Self {
        Self { radius, closed: false, force: Some(Vec3::ZERO), held: Vec::new() }
    }

    /// How many nodes it holds.
    pub fn held_nodes(&self) -> usize {
        self.held.iter().map(|(_, n)| n.len()).sum()
    }
}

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
