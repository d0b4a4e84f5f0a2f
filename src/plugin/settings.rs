//! The plugin's settings: backend, precision, sleep, and [`EfgSettings`] as a whole.

use super::*;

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
    /// Where a slow frame runs several fixed steps after a tool ([`crate::plugin::CuttingTool`],
    /// [`crate::plugin::Grasper`]) moved, move it a share a step (the step over the fixed time
    /// the frame still runs) instead of the whole way in the first (on by default; off: the
    /// jump). The body is then cut as it deforms rather than all at once; the blade cuts once it
    /// has travelled half a cell since its last cut, or at the frame's last step. A blade driven
    /// by hand at ~1 frame a second otherwise sweeps a frame's motion (3.75 cm) in one step, and
    /// the cut leaves render triangles across the pieces (32-39 in `tumor_resection` driven in
    /// CI's window, not drawn; none with this on: 13 of 13 runs). At one step a frame it changes
    /// nothing but a lag of under a step's motion; a tool whose transform moves between the
    /// fixed steps of one frame (driven in `FixedUpdate`) is followed the whole way each step.
    pub spread_tool_motion: bool,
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
            spread_tool_motion: true,
        }
    }
}
