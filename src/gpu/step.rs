//! The implicit step on the GPU: the same backward-Euler PCG as the CPU path (linear or
//! corotational; preconditioned by Jacobi or by the multigrid V-cycle of `multigrid.rs`),
//! with every vector resident on the device, no readback inside the loop (a convergence latch on
//! the GPU turns the remaining iterations of a fixed budget into no-ops), and one readback of
//! the displacements (plus the solve's scalars) per step.

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use super::multigrid::{FinerSide, GpuMultigrid};
use super::{Dispatch, GpuContext, GpuStiffness, PCG_WGSL};
use crate::error::{EfgError, Result};
use crate::math::Vec3;
use crate::model::EfgModel;
use crate::solver::{AutoAction, AutoChoice, Preconditioner, SolverSettings};

/// Passes of the caller's encoded into a step's submission after the step's own (see
/// [`GpuSolver::step_then`]).
pub type EncodeAfter<'a> = dyn Fn(&mut wgpu::CommandEncoder) -> Result<()> + 'a;

// Vector slots of the state buffer (see shaders/pcg.wgsl).
const U: u32 = 0;
const V: u32 = 1;
const X: u32 = 2;
const R: u32 = 3;
const Z: u32 = 4;
const P: u32 = 5;
const AP: u32 = 6;
const B: u32 = 7;
const TMP: u32 = 8;
const EXT: u32 = 9;
const PRESC: u32 = 10;
const KD: u32 = 11;
const F: u32 = 13;
const MASS: u32 = 14;
const FIXED: u32 = 15;
/// The multigrid's coarse correction before it is rotated into the fine frame (corotational).
const MGC: u32 = 16;
const VECTORS: u64 = 17;
// Scalar slots.
const S_D: u32 = 1;
const S_RHO_NEW: u32 = 4;
const S_RR: u32 = 5;
const S_BB: u32 = 6;
const S_FAIL_D: usize = 10;
const S_OMEGA: u64 = 12;
const S_PARTIAL: u64 = 16;
const CHUNK: u32 = 256;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, PartialEq)]
struct Params {
    n: u32,
    node_cap: u32,
    src: u32,
    dst: u32,
    mode: u32,
    va: u32,
    vb: u32,
    slot: u32,
    dt: f32,
    cm: f32,
    ck: f32,
    lead: f32,
    alpha_m: f32,
    tol2: f32,
    gx: f32,
    gy: f32,
    gz: f32,
    curv_tol: f32,
    _pad: [f32; 2],
}

/// One 3-vector per node or vertex (displacements, velocities, positions, normals), f32.
pub type NodalField = Vec<Vec3<f32>>;

/// What one GPU step did (read back with the displacements).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GpuStepStats {
    /// CG iterations that changed the solution (the budget's rest were no-ops).
    pub iterations: usize,
    /// Final `|r| / |b|`.
    pub relative_residual: f64,
    /// Wall time of the step, readback included (ms).
    pub total_ms: f64,
    /// Solves the step took: 1, or more where the learned iteration budget ran out before the
    /// tolerance and the blocking [`GpuSolver::step`] solved it again from the step's start
    /// with the budget doubled (each one more submission and readback).
    pub attempts: usize,
}

struct Pending {
    done: std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>,
    started: std::time::Instant,
}

struct Pass {
    pipeline: wgpu::ComputePipeline,
    group: wgpu::BindGroup,
    groups: u32,
    uniform: wgpu::Buffer,
    /// The pass's own fields (vectors, mode, scalar slot); the step's common fields are added.
    template: Params,
}

/// Every pass of the step, built once.
struct Passes {
    prepare: Pass,
    gather_f: Pass,
    rhs: Pass,
    dinv: Pass,
    gather_az: Pass,
    mg_smooth_first: Pass,
    mg_smooth: Pass,
    mg_residual: Pass,
    copy_zp: Pass,
    mg_rotate_in: Pass,
    mg_zero_c: Pass,
    mg_rotate_out: Pass,
    gather_ax: Pass,
    init_r: Pass,
    dot_rz: (Pass, Pass),
    dot_rr: (Pass, Pass),
    dot_bb: (Pass, Pass),
    dot_pap: (Pass, Pass),
    start: Pass,
    gather_ap: Pass,
    alpha: Pass,
    update_xr: Pass,
    beta: Pass,
    update_p: Pass,
    finish: Pass,
}

impl Passes {
    fn all(&self) -> Vec<&Pass> {
        vec![
            &self.prepare,
            &self.gather_f,
            &self.rhs,
            &self.dinv,
            &self.gather_az,
            &self.mg_smooth_first,
            &self.mg_smooth,
            &self.mg_residual,
            &self.copy_zp,
            &self.mg_rotate_in,
            &self.mg_zero_c,
            &self.mg_rotate_out,
            &self.gather_ax,
            &self.init_r,
            &self.dot_rz.0,
            &self.dot_rz.1,
            &self.dot_rr.0,
            &self.dot_rr.1,
            &self.dot_bb.0,
            &self.dot_bb.1,
            &self.dot_pap.0,
            &self.dot_pap.1,
            &self.start,
            &self.gather_ap,
            &self.alpha,
            &self.update_xr,
            &self.beta,
            &self.update_p,
            &self.finish,
        ]
    }
}

/// The GPU copy of a body's state and the pipelines of its implicit step.
pub struct GpuSolver {
    stiffness: GpuStiffness,
    /// Point pass bind groups: the stiffness product, and the force at u (rest term).
    points_kp: wgpu::BindGroup,
    points_force: wgpu::BindGroup,
    rotations: Option<(wgpu::ComputePipeline, wgpu::BindGroup)>,
    state: wgpu::Buffer,
    scalars: wgpu::Buffer,
    staging: wgpu::Buffer,
    /// u and v at the start of the step in flight, restored if it fails.
    backup: wgpu::Buffer,
    /// A submitted step whose readback has not been collected yet.
    pending: Option<Pending>,
    /// The step-wide uniform values last written (a step with the same ones writes none).
    last_common: Option<Params>,
    passes: Option<Passes>,
    n: u32,
    node_cap: u32,
    settings: SolverSettings,
    /// CG iterations the next step dispatches (see [`GpuSolver::iteration_budget`]).
    budget: usize,
    /// Within [`GpuSolver::step_then`]: the automatic choice sees the step once, when solved.
    defer_observe: bool,
    /// The multigrid V-cycle, where the settings ask for it.
    mg: Option<GpuMultigrid>,
    /// Why the V-cycle was turned off after a cut (see [`GpuSolver::upload`]).
    mg_error: Option<EfgError>,
    /// The fine stiffness diagonal (the multigrid's CPU set-up reads it).
    kdiag: Vec<Vec3<f32>>,
    /// [`Preconditioner::Auto`]'s measurements (the CPU body's rule, on the GPU's step times).
    auto: AutoChoice,
    /// Auto asked for multigrid: built at the next submission (which has the model).
    auto_build: bool,
    /// The CG loop's gate, where the device runs indirect dispatches.
    gate: Option<Gate>,
    /// The velocities the last collected step read back (with its displacements).
    velocities: NodalField,
    /// Per node: the integration point whose corotational frame rotates the multigrid's coarse
    /// correction (written when the V-cycle is built).
    node_point: wgpu::Buffer,
    /// The V-cycle's rigid-mode term for free pieces.
    rigid: Option<RigidTerm>,
}

/// The free pieces' rigid-mode term of the V-cycle on the device (`shaders/rigid.wgsl`), mirroring
/// the CPU hierarchy's set-up of it.
struct RigidTerm {
    project: wgpu::ComputePipeline,
    add: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    group: wgpu::BindGroup,
    uniform: wgpu::Buffer,
    order: wgpu::Buffer,
    offsets: wgpu::Buffer,
    data: wgpu::Buffer,
    node_piece: wgpu::Buffer,
    /// Pieces the buffers hold room for.
    capacity: usize,
    pieces: u32,
    generation: u64,
}

/// The CG loop's indirect dispatch arguments and the pass that sets them (`shaders/gate.wgsl`).
struct Gate {
    pipeline: wgpu::ComputePipeline,
    group: wgpu::BindGroup,
    args: wgpu::Buffer,
    /// The workgroup count each 12-byte entry of `args` stands for.
    sizes: Vec<u32>,
}

/// The first steps' iteration budget when a tolerance is set.
const FIRST_BUDGET: usize = 32;
/// How long a blocking step waits, once the device has finished it, for its readback's map
/// callback (which another thread polling the device may be about to call).
const READBACK_GRACE: std::time::Duration = std::time::Duration::from_secs(5);
/// The multigrid's coarsest level has at most about this many nodes (as on the CPU).
const COARSEST_NODES: usize = 400;

impl GpuSolver {
    /// CG iterations the next step dispatches: the step runs in one submission with no readback
    /// inside the loop, so it cannot stop dispatching when it converges (the latch makes the
    /// rest no-ops, which still cost their dispatches). The budget is learned from the steps
    /// before: 1.25 times the last step's count plus 4, at most `max_iterations`; a step whose
    /// need outgrew it ends above the tolerance (its stats say so) and the next has twice the
    /// budget. With a tolerance of 0 it is `max_iterations` throughout.
    pub fn iteration_budget(&self) -> usize {
        self.budget
    }

    /// The next budget after a step that used `used` of `self.budget` iterations.
    fn learn_budget(&mut self, used: usize, converged: bool) {
        let cap = self.settings.max_iterations.max(1);
        self.budget = if self.settings.relative_tolerance <= 0.0 {
            cap
        } else if !converged && used >= self.budget {
            (self.budget * 2).min(cap)
        } else {
            (used + used / 4 + 4).clamp(1, cap)
        };
    }

    /// The device buffer of the step's state: its first `12 * n` bytes are the nodal
    /// displacements (3 f32 a node, node order) after each step, which a
    /// [`super::GpuSurface`] can map in place ([`super::GpuSurface::bind_displacements`]).
    pub fn state_buffer(&self) -> &wgpu::Buffer {
        &self.state
    }

    /// The settings its passes were built with.
    pub fn settings(&self) -> &SolverSettings {
        &self.settings
    }

    /// Uploads `model` (rows, masses, fixed nodes, stiffness diagonal) and a zero state.
    pub fn new(ctx: &GpuContext, model: &mut EfgModel<f32>, settings: SolverSettings) -> Result<Self> {
        let stiffness = GpuStiffness::new(ctx, model)?;
        let d = &ctx.device;
        let n = model.node_count() as u32;
        let state_bytes = VECTORS * n as u64 * 12;
        if state_bytes > d.limits().max_storage_buffer_binding_size {
            return Err(EfgError::NoGpu(format!(
                "state needs {state_bytes} bytes, device allows {}",
                d.limits().max_storage_buffer_binding_size
            )));
        }
        let state = super::storage(d, "pcg_state", state_bytes);
        let backup = super::storage(d, "pcg_backup", 2 * n as u64 * 12);
        let chunks = n.div_ceil(CHUNK) as u64;
        let scalars = super::storage(d, "pcg_scalars", (S_PARTIAL + chunks) * 4);
        let staging = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("pcg_staging"),
            size: (2 * n as u64 * 12).max(16) + 64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let storage_entry = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = d.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("pcg"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                storage_entry(1, true),
                storage_entry(2, true),
                storage_entry(3, true),
                storage_entry(4, false),
                storage_entry(5, false),
                storage_entry(6, true),
                storage_entry(7, true),
            ],
        });
        let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("pcg"),
            source: wgpu::ShaderSource::Wgsl(PCG_WGSL.into()),
        });
        let node_cap = stiffness.node_cap as u32;
        let corot = settings.elastic_model == crate::solver::ElasticModel::Corotational;
        let points_group = |rest: bool| {
            let pp = super::PointParams {
                corot: u32::from(corot),
                rest: if rest && corot { 1.0 } else { 0.0 },
                ..stiffness.point_params
            };
            let ubuf = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("point_params"),
                contents: bytemuck::bytes_of(&pp),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let s = &stiffness;
            (
                d.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("points"),
                    layout: &s.points_pipeline.get_bind_group_layout(0),
                    entries: &super::entries(&[
                        &ubuf,
                        &s.point_nodes,
                        &s.rot,
                        &s.phi,
                        &s.grad,
                        &s.point_info,
                        &s.node_rest,
                        &s.u,
                        &s.slots,
                    ]),
                }),
                ubuf,
            )
        };
        let (points_kp, kp_params) = points_group(false);
        let (points_force, _) = points_group(true);
        let rotations = corot.then(|| {
            let pipeline = super::compute_pipeline(d, "WgRotations", super::KP_POINTS_WGSL, "rotations", None);
            let s = &stiffness;
            let l = pipeline.get_bind_group_layout(0);
            fn e(binding: u32, b: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
                wgpu::BindGroupEntry { binding, resource: b.as_entire_binding() }
            }
            let group = d.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("rotations"),
                layout: &l,
                entries: &[
                    e(0, &kp_params),
                    e(1, &s.point_nodes),
                    e(2, &s.rot),
                    e(4, &s.grad),
                    e(5, &s.point_info),
                    e(7, &s.u),
                ],
            });
            (pipeline, group)
        });
        let mut me = Self {
            stiffness,
            points_kp,
            points_force,
            rotations,
            state,
            scalars,
            staging,
            backup,
            pending: None,
            last_common: None,
            passes: None,
            n,
            node_cap,
            settings,
            budget: if settings.relative_tolerance > 0.0 {
                settings.max_iterations.clamp(1, FIRST_BUDGET)
            } else {
                settings.max_iterations.max(1)
            },
            defer_observe: false,
            mg: None,
            mg_error: None,
            kdiag: Vec::new(),
            auto: AutoChoice::default(),
            auto_build: false,
            gate: None,
            velocities: Vec::new(),
            node_point: super::storage(d, "node_point", n as u64 * 4),
            rigid: None,
        };
        me.passes = Some(me.build_passes(ctx, &layout, &module));
        // Masses, fixed flags, prescribed displacements, stiffness diagonal.
        let write_vec = |me: &Self, k: u32, data: &[Vec3<f32>]| {
            ctx.queue.write_buffer(&me.state, k as u64 * n as u64 * 12, bytemuck::cast_slice(data))
        };
        let zeros = vec![[0.0f32; 3]; n as usize];
        for k in 0..VECTORS as u32 {
            write_vec(&me, k, &zeros);
        }
        let mass: Vec<Vec3<f32>> = model.masses().iter().map(|&m| [m; 3]).collect();
        write_vec(&me, MASS, &mass);
        me.sync_constraints(ctx, model);
        let kd = crate::solver::kernels::stiffness_diagonal(model);
        write_vec(&me, KD, &kd);
        if settings.preconditioner == Preconditioner::Multigrid {
            me.enable_multigrid(ctx, model)?;
        }
        Ok(me)
    }

    /// Builds the multigrid hierarchy for `model` (on the CPU) and its device mirror.
    fn enable_multigrid(&mut self, ctx: &GpuContext, model: &EfgModel<f32>) -> Result<()> {
        let shape = model
            .source_shape()
            .cloned()
            .ok_or_else(|| EfgError::InvalidSetting("multigrid needs the shape the model was built from".into()))?;
        let cpu = crate::solver::multigrid::Multigrid::new(model, &shape, COARSEST_NODES)?;
        ctx.queue.write_buffer(&self.node_point, 0, bytemuck::cast_slice(&cpu.node_point));
        let mg = GpuMultigrid::new(ctx, cpu, model, self.fine_side())?;
        self.kdiag = crate::solver::kernels::stiffness_diagonal(model);
        self.mg = Some(mg);
        // a new hierarchy counts its rigid set-ups from zero again: the device's copy of an
        // earlier one's could carry the same generation and different pieces
        self.rigid = None;
        // a budget learned on Jacobi would dispatch far too many V-cycles
        self.budget = self.budget.min(FIRST_BUDGET);
        Ok(())
    }

    /// What [`Preconditioner::Auto`] measured and chose, once it has (as
    /// [`crate::EfgBody::preconditioner_note`]).
    pub fn preconditioner_note(&self) -> Option<&str> {
        self.auto.note.as_deref()
    }

    /// Where the multigrid's level 0 meets the fine level: the PCG state's residual copy (TMP),
    /// the preconditioned vector (Z) and the fixed flags.
    fn fine_side(&self) -> FinerSide<'_> {
        // corotational: the correction is prolonged into MGC and rotated into Z (`encode_vcycle`)
        let solution = if self.corotational() { MGC } else { Z };
        FinerSide { state: &self.state, n: self.n, residual: TMP, solution, fixed: FIXED }
    }

    fn corotational(&self) -> bool {
        self.settings.elastic_model == crate::solver::ElasticModel::Corotational
    }

    /// The multigrid's coarse levels' node counts, finest first, when the V-cycle runs.
    pub fn multigrid_levels(&self) -> Option<Vec<usize>> {
        self.mg.as_ref().map(GpuMultigrid::level_nodes)
    }

    /// Bytes the multigrid has uploaded so far (its levels' rows, transfer rows, per-node
    /// constants and the coarsest inverse), when the V-cycle runs.
    pub fn multigrid_uploaded_bytes(&self) -> Option<u64> {
        self.mg.as_ref().map(|m| m.uploaded_bytes)
    }

    /// Re-uploads fixed flags and prescribed displacements (after the caller changed them).
    pub fn sync_constraints(&mut self, ctx: &GpuContext, model: &EfgModel<f32>) {
        let fixed: Vec<Vec3<f32>> = model.fixed().iter().map(|&f| [if f { 1.0 } else { 0.0 }; 3]).collect();
        self.write(ctx, FIXED, &fixed);
        self.write(ctx, PRESC, model.prescribed());
    }

    /// Re-uploads the fixed flags and prescribed displacements of `nodes` only (ascending, no
    /// repeats), a write per run of consecutive nodes per array: what a few new or released
    /// holds need instead of [`GpuSolver::sync_constraints`]. Returns the bytes written.
    pub fn sync_constraint_nodes(&mut self, ctx: &GpuContext, model: &EfgModel<f32>, nodes: &[u32]) -> Result<u64> {
        let n = self.n as usize;
        if model.node_count() != n || !ascending_within(nodes, n) {
            return Err(EfgError::InvalidSetting("sync_constraint_nodes: nodes must ascend and exist".into()));
        }
        let mut bytes = 0;
        for (s, e) in runs(nodes) {
            let fixed: Vec<Vec3<f32>> = model.fixed()[s..e].iter().map(|&f| [if f { 1.0 } else { 0.0 }; 3]).collect();
            let at = |vec: u32| (vec as u64 * self.n as u64 + s as u64) * 12;
            ctx.queue.write_buffer(&self.state, at(FIXED), bytemuck::cast_slice(&fixed));
            ctx.queue.write_buffer(&self.state, at(PRESC), bytemuck::cast_slice(&model.prescribed()[s..e]));
            bytes += 2 * (e - s) as u64 * 12;
        }
        Ok(bytes)
    }

    fn write(&self, ctx: &GpuContext, k: u32, data: &[Vec3<f32>]) {
        ctx.queue.write_buffer(&self.state, k as u64 * self.n as u64 * 12, bytemuck::cast_slice(data));
    }

    /// Sets displacements and velocities on the device.
    pub fn set_state(&mut self, ctx: &GpuContext, u: &[Vec3<f32>], v: &[Vec3<f32>]) -> Result<()> {
        if u.len() != self.n as usize || v.len() != self.n as usize {
            return Err(EfgError::InvalidSetting(format!("expected {} nodal values", self.n)));
        }
        self.write(ctx, U, u);
        self.write(ctx, V, v);
        Ok(())
    }

    /// Sets the external nodal forces (finite, one per node).
    pub fn set_external(&mut self, ctx: &GpuContext, f: &[Vec3<f32>]) -> Result<()> {
        if f.len() != self.n as usize {
            return Err(EfgError::InvalidSetting(format!("expected {} nodal values, got {}", self.n, f.len())));
        }
        if !f.iter().flatten().all(|v| v.is_finite()) {
            return Err(EfgError::NonFiniteInput("external nodal forces".into()));
        }
        self.write(ctx, EXT, f);
        Ok(())
    }

    /// Sets the external forces of `nodes` only (ascending, existing), from `f` (one value per
    /// node of the body; the other nodes' forces stay as they are on the device), in runs of
    /// consecutive nodes like [`GpuSolver::set_nodes`]; returns the bytes moved. What a load
    /// that changes on a few nodes (soft contact's, relaxing towards its target) uploads.
    pub fn set_external_nodes(&mut self, ctx: &GpuContext, nodes: &[u32], f: &[Vec3<f32>]) -> Result<u64> {
        let n = self.n as usize;
        if f.len() != n {
            return Err(EfgError::InvalidSetting(format!("expected {n} nodal values, got {}", f.len())));
        }
        if !ascending_within(nodes, n) {
            return Err(EfgError::InvalidSetting("set_external_nodes: nodes must ascend and exist".into()));
        }
        if !nodes.iter().all(|&i| f[i as usize].iter().all(|x| x.is_finite())) {
            return Err(EfgError::NonFiniteInput("external nodal forces".into()));
        }
        let mut bytes = 0;
        for (s, e) in runs(nodes) {
            let at = (EXT as u64 * self.n as u64 + s as u64) * 12;
            ctx.queue.write_buffer(&self.state, at, bytemuck::cast_slice(&f[s..e]));
            bytes += (e - s) as u64 * 12;
        }
        Ok(bytes)
    }

    /// After a cut: uploads the dirty row batches and the stiffness diagonal of the nodes in
    /// dirty adjacency batches; returns the bytes moved. Nothing is reallocated.
    /// With the multigrid V-cycle, the cut reaches its levels too (the CPU hierarchy's local
    /// update, then the dirty batches); an error there leaves the V-cycle out (Jacobi from then
    /// on) rather than fail the body, and is returned by [`GpuSolver::take_multigrid_error`].
    pub fn upload(&mut self, ctx: &GpuContext, model: &mut EfgModel<f32>) -> u64 {
        let ranges = model.node_slots().dirty_row_ranges();
        let mut bytes = 0;
        for (s, e) in ranges {
            let kd: Vec<Vec3<f32>> = (s..e).map(|i| crate::solver::kernels::node_diagonal(model, i)).collect();
            ctx.queue.write_buffer(&self.state, (KD as u64 * self.n as u64 + s as u64) * 12, bytemuck::cast_slice(&kd));
            bytes += (kd.len() * 12) as u64;
            if self.mg.is_some() {
                self.kdiag[s..e].copy_from_slice(&kd);
            }
        }
        bytes += self.stiffness.upload(ctx, model);
        if let Some(mut mg) = self.mg.take() {
            match mg.after_cut(ctx, model, self.fine_side()) {
                Ok(b) => {
                    bytes += b;
                    self.mg = Some(mg);
                }
                Err(e) => {
                    // for good: the automatic choice does not build it again
                    self.auto.refused(&e);
                    self.mg_error = Some(e);
                }
            }
        }
        bytes
    }

    /// The error that turned the multigrid V-cycle off after a cut, if one did (the steps run
    /// Jacobi since); taking it clears it.
    pub fn take_multigrid_error(&mut self) -> Option<EfgError> {
        self.mg_error.take()
    }

    fn pass(
        &self,
        ctx: &GpuContext,
        layout: &wgpu::BindGroupLayout,
        module: &wgpu::ShaderModule,
        entry: &str,
        template: Params,
        groups: u32,
    ) -> Pass {
        let d = &ctx.device;
        let pl = d.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(entry),
            bind_group_layouts: &[Some(layout)],
            immediate_size: 0,
        });
        let pipeline = d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(entry),
            layout: Some(&pl),
            module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions::default(),
            cache: None,
        });
        let uniform = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(entry),
            contents: bytemuck::bytes_of(&template),
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        });
        let s = &self.stiffness;
        let group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout,
            entries: &super::entries(&[
                &uniform,
                &s.node_slots,
                &s.node_lens,
                &s.slots,
                &self.state,
                &self.scalars,
                &s.rot,
                &self.node_point,
            ]),
        });
        Pass { pipeline, group, groups, uniform, template }
    }

    fn build_passes(&self, ctx: &GpuContext, layout: &wgpu::BindGroupLayout, module: &wgpu::ShaderModule) -> Passes {
        let base = Params { n: self.n, node_cap: self.node_cap, ..Params::default() };
        let ng = self.n.div_ceil(64).max(1);
        let dot_groups = self.n.div_ceil(CHUNK).div_ceil(64).max(1);
        let mk = |entry: &str, p: Params, g: u32| self.pass(ctx, layout, module, entry, p, g);
        let dot = |va: u32, vb: u32, slot: u32| {
            let p = Params { va, vb, slot, ..base };
            (mk("dot_partial", p, dot_groups), mk("dot_final", p, 1))
        };
        Passes {
            prepare: mk("prepare", base, ng),
            gather_f: mk("gather", Params { mode: 1, dst: F, ..base }, ng),
            rhs: mk("rhs", base, ng),
            dinv: mk("dinv", base, ng),
            gather_az: mk("gather", Params { mode: 0, src: Z, dst: AP, ..base }, ng),
            mg_smooth_first: mk("mg_smooth_first", base, ng),
            mg_smooth: mk("mg_smooth", base, ng),
            mg_residual: mk("mg_residual", base, ng),
            copy_zp: mk("copy_zp", base, ng),
            mg_rotate_in: mk("mg_rotate_in", base, ng),
            mg_zero_c: mk("mg_zero_c", base, ng),
            mg_rotate_out: mk("mg_rotate_out", base, ng),
            gather_ax: mk("gather", Params { mode: 0, src: X, dst: AP, ..base }, ng),
            init_r: mk("init_r", base, ng),
            dot_rz: dot(R, Z, S_RHO_NEW),
            dot_rr: dot(R, R, S_RR),
            dot_bb: dot(B, B, S_BB),
            dot_pap: dot(P, AP, S_D),
            start: mk("start", base, 1),
            gather_ap: mk("gather", Params { mode: 0, src: P, dst: AP, ..base }, ng),
            alpha: mk("alpha", base, 1),
            update_xr: mk("update_xr", base, ng),
            beta: mk("beta", base, 1),
            update_p: mk("update_p", base, ng),
            finish: mk("finish", base, ng),
        }
    }

    /// One implicit step of `dt` on the device (the settings' elastic model, `max_iterations` PCG
    /// iterations at most, stopping early on the relative tolerance through the latch), then reads
    /// back the displacements into `u_out`, blocking. [`GpuSolver::submit_step`] and
    /// [`GpuSolver::try_collect`] do the same without blocking.
    pub fn step(
        &mut self,
        ctx: &GpuContext,
        model: &EfgModel<f32>,
        dt: f64,
        gravity: [f64; 3],
        u_out: &mut Vec<Vec3<f32>>,
    ) -> Result<GpuStepStats> {
        self.step_then(ctx, model, dt, gravity, u_out, None)
    }

    /// [`GpuSolver::step`], with `then` encoding passes of the caller's into the step's own
    /// submission after the step's last pass and before its readback (a [`super::GpuSurface`]
    /// mapping the new displacements from [`GpuSolver::state_buffer`], say): they run on the
    /// step's result with no second submission or round trip. If the step fails, the state is
    /// restored but what `then` wrote is not: encode it again.
    ///
    /// The device's loop runs a budget of iterations learned from the last steps (it cannot stop
    /// the dispatches early, only turn them into no-ops). Where that budget runs out before the
    /// relative tolerance (a grasp or a cut changed the system since), the step is solved again
    /// from its start with the budget doubled, up to `max_iterations`: a step that stops short
    /// of its tolerance because of the budget is never handed on (what such steps did to a
    /// grasped surface: `docs/BENCHMARKS.md` §9). Each retry is one more submission and readback ([`GpuStepStats::attempts`]).
    pub fn step_then(
        &mut self,
        ctx: &GpuContext,
        model: &EfgModel<f32>,
        dt: f64,
        gravity: [f64; 3],
        u_out: &mut Vec<Vec3<f32>>,
        then: Option<&EncodeAfter<'_>>,
    ) -> Result<GpuStepStats> {
        let t0 = std::time::Instant::now();
        self.check_step(dt, gravity)?;
        self.set_up_step(ctx, model, dt, gravity)?;
        self.defer_observe = true;
        let mut attempts = 0;
        let result = loop {
            let budget = self.budget;
            attempts += 1;
            let stats = match self.solve_once(ctx, u_out, then) {
                Ok(s) => s,
                Err(e) => break Err(e),
            };
            let tol = self.settings.relative_tolerance;
            let short = tol > 0.0 && !(stats.relative_residual <= tol);
            if short && stats.iterations >= budget && self.budget > budget {
                // the budget ran out (learn_budget doubled it): solve the step again
                self.restore(ctx);
                continue;
            }
            break Ok(GpuStepStats { total_ms: t0.elapsed().as_secs_f64() * 1e3, attempts, ..stats });
        };
        self.defer_observe = false;
        if let Ok(stats) = &result {
            self.observe_auto(stats.iterations, stats.total_ms);
        }
        result
    }

    /// One submission of the set-up step and its blocking collection.
    fn solve_once(
        &mut self,
        ctx: &GpuContext,
        u_out: &mut Vec<Vec3<f32>>,
        then: Option<&EncodeAfter<'_>>,
    ) -> Result<GpuStepStats> {
        self.encode_step(ctx, then, std::time::Instant::now())?;
        ctx.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| EfgError::NoGpu(format!("device lost: {e}")))?;
        // The submission is done, but its map callback may not have fired yet: another thread
        // polling the same device (Bevy's renderer, on the device the plugin shares with it)
        // can have taken it from the device and not yet called it. It fires within moments.
        let deadline = std::time::Instant::now() + READBACK_GRACE;
        loop {
            if let Some(stats) = self.try_collect(ctx, u_out)? {
                return Ok(stats);
            }
            if std::time::Instant::now() > deadline {
                // never left half-collected: the next step starts afresh
                self.pending = None;
                self.staging.unmap();
                return Err(EfgError::NoGpu(format!(
                    "the step's readback did not arrive within {READBACK_GRACE:?} of the device finishing it"
                )));
            }
            std::thread::yield_now();
        }
    }

    /// Writes the passes' step-wide uniforms (they change only with dt, gravity, damping or
    /// tolerances) and, with the V-cycle, runs its CPU set-up for this operator and uploads
    /// what it changed.
    fn write_common(&mut self, ctx: &GpuContext, model: &EfgModel<f32>, dt: f64, gravity: [f64; 3]) -> Result<()> {
        let mat = model.material();
        let ck = dt * dt + dt * mat.stiffness_damping;
        let common = Params {
            dt: dt as f32,
            cm: (1.0 + dt * mat.mass_damping) as f32,
            ck: ck as f32,
            lead: (ck / dt) as f32,
            alpha_m: mat.mass_damping as f32,
            tol2: (self.settings.relative_tolerance * self.settings.relative_tolerance) as f32,
            gx: gravity[0] as f32,
            gy: gravity[1] as f32,
            gz: gravity[2] as f32,
            curv_tol: self.settings.curvature_tolerance as f32,
            ..Params::default()
        };
        let passes = self.passes.as_ref().expect("built in new");
        if self.last_common.as_ref() != Some(&common) {
            for p in passes.all() {
                let params = Params {
                    n: p.template.n,
                    node_cap: p.template.node_cap,
                    src: p.template.src,
                    dst: p.template.dst,
                    mode: p.template.mode,
                    va: p.template.va,
                    vb: p.template.vb,
                    slot: p.template.slot,
                    ..common
                };
                ctx.queue.write_buffer(&p.uniform, 0, bytemuck::bytes_of(&params));
            }
            self.last_common = Some(common);
        }
        if let Some(mg) = self.mg.as_mut() {
            // the CPU hierarchy's operator is the f32 one the device applies
            let (omega, changed) = mg.prepare(ctx, model, &self.kdiag, common.cm, common.ck)?;
            if changed {
                ctx.queue.write_buffer(&self.scalars, S_OMEGA * 4, bytemuck::bytes_of(&omega));
            }
            if self.rigid.as_ref().map(|r| r.generation) != Some(mg.cpu.rigid_generation()) {
                self.sync_rigid(ctx);
            }
        }
        Ok(())
    }

    /// Uploads the free pieces' rigid-mode term the CPU set-up made (reallocating its per-piece
    /// buffers only when the pieces outgrow them).
    fn sync_rigid(&mut self, ctx: &GpuContext) {
        let Some(mg) = self.mg.as_ref() else { return };
        let crate::solver::multigrid::RigidDeviceData { generation, node_piece, order, offsets, data } =
            mg.cpu.rigid_device_data();
        let pieces = offsets.len() - 1;
        let d = &ctx.device;
        let n = self.n as u64;
        if self.rigid.as_ref().is_none_or(|r| r.capacity < pieces.max(1)) {
            let capacity = pieces.max(1).next_power_of_two();
            let layout = self.rigid.take().map(|r| r.layout).unwrap_or_else(|| {
                let e = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
                    binding,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
                    count: None,
                };
                let ro = wgpu::BufferBindingType::Storage { read_only: true };
                let rw = wgpu::BufferBindingType::Storage { read_only: false };
                d.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                    label: Some("rigid"),
                    entries: &[
                        e(0, wgpu::BufferBindingType::Uniform),
                        e(1, rw),
                        e(2, ro),
                        e(3, ro),
                        e(4, ro),
                        e(5, ro),
                        e(6, rw),
                        e(7, ro),
                    ],
                })
            });
            let pl = d.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("rigid"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("rigid"),
                source: wgpu::ShaderSource::Wgsl(super::RIGID_WGSL.into()),
            });
            let pipe = |entry: &str| {
                d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: Some(&pl),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions::default(),
                    cache: None,
                })
            };
            let uniform = d.create_buffer(&wgpu::BufferDescriptor {
                label: Some("rigid_params"),
                size: 16,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let order_buf = super::storage(d, "rigid_order", n * 4);
            let offsets_buf = super::storage(d, "rigid_offsets", (capacity as u64 + 1) * 4);
            let data_buf = super::storage(d, "rigid_data", capacity as u64 * 160);
            // the coefficients live only on the device (the bind group keeps the buffer)
            let coeffs = super::storage(d, "rigid_coeffs", capacity as u64 * 24);
            let node_piece_buf = super::storage(d, "rigid_node_piece", n * 4);
            let group = d.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("rigid"),
                layout: &layout,
                entries: &super::entries(&[
                    &uniform,
                    &self.state,
                    &self.stiffness.node_rest,
                    &order_buf,
                    &offsets_buf,
                    &data_buf,
                    &coeffs,
                    &node_piece_buf,
                ]),
            });
            self.rigid = Some(RigidTerm {
                project: pipe("rigid_project"),
                add: pipe("rigid_add"),
                layout,
                group,
                uniform,
                order: order_buf,
                offsets: offsets_buf,
                data: data_buf,
                node_piece: node_piece_buf,
                capacity,
                pieces: 0,
                generation: 0,
            });
        }
        let r = self.rigid.as_mut().expect("made above");
        let q = &ctx.queue;
        q.write_buffer(&r.uniform, 0, bytemuck::cast_slice(&[self.n, pieces as u32, 0, 0]));
        if !order.is_empty() {
            q.write_buffer(&r.order, 0, bytemuck::cast_slice(&order));
        }
        q.write_buffer(&r.offsets, 0, bytemuck::cast_slice(&offsets));
        if !data.is_empty() {
            q.write_buffer(&r.data, 0, bytemuck::cast_slice(&data));
        }
        q.write_buffer(&r.node_piece, 0, bytemuck::cast_slice(&node_piece));
        r.pieces = pieces as u32;
        r.generation = generation;
    }

    /// Encodes one V-cycle, `Z = B R` (the fine smoothing here, the coarse levels in
    /// `multigrid.rs`). AP and TMP are its scratch.
    fn encode_vcycle(&self, enc: &mut wgpu::CommandEncoder, mg: &GpuMultigrid, d: Dispatch<'_>) {
        let passes = self.passes.as_ref().expect("built in new");
        let corot = self.corotational();
        self.encode_passes(enc, &[&passes.mg_smooth_first], d);
        self.encode_points(enc, Z, &self.points_kp, d);
        self.encode_passes(enc, &[&passes.gather_az, &passes.mg_residual], d);
        if corot {
            // the coarse correction in the nodes' unrotated frames (as `Multigrid::apply`)
            self.encode_passes(enc, &[&passes.mg_rotate_in, &passes.mg_zero_c], d);
        }
        mg.encode_coarse(enc, d);
        if corot {
            self.encode_passes(enc, &[&passes.mg_rotate_out], d);
        }
        self.encode_points(enc, Z, &self.points_kp, d);
        self.encode_passes(enc, &[&passes.gather_az, &passes.mg_smooth], d);
        if let Some(r) = self.rigid.as_ref().filter(|r| r.pieces > 0) {
            // the free pieces' rigid modes (as `Rigid::apply` on the CPU)
            let mut cp =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("rigid"), timestamp_writes: None });
            cp.set_bind_group(0, &r.group, &[]);
            cp.set_pipeline(&r.project);
            d.go(&mut cp, r.pieces);
            cp.set_pipeline(&r.add);
            d.go(&mut cp, self.n.div_ceil(64).max(1));
        }
    }

    fn encode_passes(&self, enc: &mut wgpu::CommandEncoder, passes: &[&Pass], d: Dispatch<'_>) {
        let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
        for p in passes {
            cp.set_pipeline(&p.pipeline);
            cp.set_bind_group(0, &p.group, &[]);
            d.go(&mut cp, p.groups);
        }
    }

    /// The point pass of `K` applied to state vector `src`.
    fn encode_points(&self, enc: &mut wgpu::CommandEncoder, src: u32, group: &wgpu::BindGroup, d: Dispatch<'_>) {
        let s = &self.stiffness;
        let vec_bytes = self.n as u64 * 12;
        enc.copy_buffer_to_buffer(&self.state, src as u64 * vec_bytes, &s.u, 0, vec_bytes);
        let mut cp =
            enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("points"), timestamp_writes: None });
        cp.set_pipeline(&s.points_pipeline);
        cp.set_bind_group(0, group, &[]);
        d.go(&mut cp, s.point_count.div_ceil(64).max(1));
    }

    /// The workgroup counts the CG loop dispatches (fine passes and the V-cycle's).
    fn loop_sizes(&self) -> Vec<u32> {
        let mut v: Vec<u32> =
            self.passes.as_ref().map(|p| p.all().iter().map(|p| p.groups).collect()).unwrap_or_default();
        v.push(self.stiffness.point_count.div_ceil(64).max(1));
        if let Some(mg) = &self.mg {
            v.extend(mg.dispatch_sizes());
        }
        if let Some(r) = self.rigid.as_ref().filter(|r| r.pieces > 0) {
            v.push(r.pieces);
        }
        v.sort_unstable();
        v.dedup();
        v
    }

    /// The gate for the loop's current dispatch sizes (rebuilt when they changed: multigrid
    /// turned on, or a new coarsest factor size), where the device runs indirect dispatches.
    fn ensure_gate(&mut self, ctx: &GpuContext) {
        if !ctx.indirect_dispatch {
            return;
        }
        let sizes = self.loop_sizes();
        if self.gate.as_ref().is_some_and(|g| g.sizes == sizes) {
            return;
        }
        let d = &ctx.device;
        let sizes_buf = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("gate_sizes"),
            contents: bytemuck::cast_slice(&sizes),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let args = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("gate_args"),
            size: (sizes.len() as u64 * 12).max(16),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::INDIRECT,
            mapped_at_creation: false,
        });
        let pipeline = super::compute_pipeline(d, "gate", super::GATE_WGSL, "gate", None);
        let group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("gate"),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &super::entries(&[&self.scalars, &sizes_buf, &args]),
        });
        self.gate = Some(Gate { pipeline, group, args, sizes });
    }

    /// One V-cycle of the multigrid preconditioner on the device, `z = B r`, for the operator of
    /// a step of `dt` (linear stiffness, or the corotated one with the last step's frames),
    /// read back blocking: a diagnostic to compare with the CPU V-cycle
    /// ([`crate::EfgBody::precondition`]). An error when the solver runs Jacobi.
    pub fn precondition(
        &mut self,
        ctx: &GpuContext,
        model: &EfgModel<f32>,
        dt: f64,
        r: &[Vec3<f32>],
    ) -> Result<NodalField> {
        if r.len() != self.n as usize {
            return Err(EfgError::InvalidSetting(format!("expected {} nodal values, got {}", self.n, r.len())));
        }
        if self.mg.is_none() {
            return Err(EfgError::InvalidSetting("the GPU solver runs Jacobi: no V-cycle to apply".into()));
        }
        if !(dt.is_finite() && dt > 0.0) {
            return Err(EfgError::NonFiniteInput(format!("time step {dt}")));
        }
        self.write_common(ctx, model, dt, [0.0; 3])?;
        self.write(ctx, R, r);
        let mut enc =
            ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("precondition") });
        let passes = self.passes.as_ref().expect("built in new");
        self.encode_passes(&mut enc, &[&passes.dinv], Dispatch::default());
        let mg = self.mg.as_ref().expect("checked above");
        mg.encode_setup(&mut enc);
        self.encode_vcycle(&mut enc, mg, Dispatch::default());
        let bytes = self.n as u64 * 12;
        enc.copy_buffer_to_buffer(&self.state, Z as u64 * bytes, &self.backup, 0, bytes);
        let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("precondition_readback"),
            size: bytes.max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let raw = super::read_back(ctx, &self.backup, &staging, bytes, enc)?;
        Ok(bytemuck::cast_slice::<u8, [f32; 3]>(&raw[..bytes as usize]).to_vec())
    }

    /// Encodes and submits one step and starts the asynchronous readback of the displacements;
    /// returns at once. Collect it with [`GpuSolver::try_collect`] (a frame later, typically).
    /// A step submitted while another is uncollected is refused.
    pub fn submit_step(&mut self, ctx: &GpuContext, model: &EfgModel<f32>, dt: f64, gravity: [f64; 3]) -> Result<()> {
        self.submit_step_then(ctx, model, dt, gravity, None)
    }

    /// [`GpuSolver::submit_step`] with the caller's passes after the step's (see
    /// [`GpuSolver::step_then`]).
    pub fn submit_step_then(
        &mut self,
        ctx: &GpuContext,
        model: &EfgModel<f32>,
        dt: f64,
        gravity: [f64; 3],
        then: Option<&EncodeAfter<'_>>,
    ) -> Result<()> {
        self.check_step(dt, gravity)?;
        let t0 = std::time::Instant::now();
        self.set_up_step(ctx, model, dt, gravity)?;
        self.encode_step(ctx, then, t0)
    }

    /// Refuses a step while another is uncollected, and a non-finite or non-positive time step
    /// or gravity.
    fn check_step(&self, dt: f64, gravity: [f64; 3]) -> Result<()> {
        if self.pending.is_some() {
            return Err(EfgError::InvalidSetting("the previous GPU step has not been collected".into()));
        }
        if !(dt.is_finite() && dt > 0.0 && gravity.iter().all(|g| g.is_finite())) {
            return Err(EfgError::NonFiniteInput(format!("time step {dt}, gravity {gravity:?}")));
        }
        Ok(())
    }

    /// The step's CPU side before its passes are encoded: the V-cycle built where it was asked
    /// for, the uniforms and the V-cycle's set-up for this operator. Once a step: a second solve
    /// of the same step (after its budget ran out) has nothing new to set up, and running it
    /// again would count one step twice in the coarse levels' cadence.
    fn set_up_step(&mut self, ctx: &GpuContext, model: &EfgModel<f32>, dt: f64, gravity: [f64; 3]) -> Result<()> {
        if std::mem::take(&mut self.auto_build)
            && let Err(e) = self.enable_multigrid(ctx, model)
        {
            self.auto.refused(&e);
        }
        self.write_common(ctx, model, dt, gravity)
    }

    /// Encodes the step's passes (and `then`) and submits them with the readback.
    fn encode_step(&mut self, ctx: &GpuContext, then: Option<&EncodeAfter<'_>>, t0: std::time::Instant) -> Result<()> {
        self.ensure_gate(ctx);
        let passes = self.passes.as_ref().expect("built in new");
        let Passes {
            prepare,
            gather_f,
            rhs,
            dinv,
            copy_zp,
            gather_ax,
            init_r,
            dot_rz,
            dot_rr,
            dot_bb,
            dot_pap,
            start,
            gather_ap,
            alpha,
            update_xr,
            beta,
            update_p,
            finish,
            ..
        } = passes;
        let s = &self.stiffness;
        let vec_bytes = self.n as u64 * 12;
        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("gpu_step") });
        // Keep u and v (vectors 0 and 1, contiguous) to restore them if the step fails.
        enc.copy_buffer_to_buffer(&self.state, 0, &self.backup, 0, 2 * vec_bytes);
        let direct = Dispatch::default();
        let run = |enc: &mut wgpu::CommandEncoder, passes: &[&Pass]| self.encode_passes(enc, passes, direct);
        let points = |enc: &mut wgpu::CommandEncoder, src: u32, group: &wgpu::BindGroup| {
            self.encode_points(enc, src, group, direct)
        };
        if let Some((pipeline, group)) = &self.rotations {
            // The corotational frames from u at the start of the step (as the CPU does).
            enc.copy_buffer_to_buffer(&self.state, U as u64 * vec_bytes, &s.u, 0, vec_bytes);
            let mut cp = enc
                .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("rotations"), timestamp_writes: None });
            cp.set_pipeline(pipeline);
            cp.set_bind_group(0, group, &[]);
            cp.dispatch_workgroups(s.point_count.div_ceil(64).max(1), 1, 1);
        }
        run(&mut enc, &[prepare]);
        points(&mut enc, TMP, &self.points_force);
        run(&mut enc, &[gather_f, rhs, dinv]);
        points(&mut enc, X, &self.points_kp);
        run(&mut enc, &[gather_ax, init_r]);
        if let Some(mg) = &self.mg {
            mg.encode_setup(&mut enc);
            self.encode_vcycle(&mut enc, mg, direct);
            run(&mut enc, &[copy_zp]);
        }
        run(&mut enc, &[&dot_rz.0, &dot_rz.1, &dot_rr.0, &dot_rr.1, &dot_bb.0, &dot_bb.1, start]);
        // inside the loop every dispatch goes through the gate, which turns a converged
        // solve's remaining iterations into empty dispatches
        let gated = self.gate.as_ref().map_or(direct, |g| Dispatch::gated(&g.args, &g.sizes));
        for _ in 0..self.budget {
            if let Some(g) = &self.gate {
                let mut cp = enc
                    .begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("gate"), timestamp_writes: None });
                cp.set_pipeline(&g.pipeline);
                cp.set_bind_group(0, &g.group, &[]);
                cp.dispatch_workgroups((g.sizes.len() as u32).div_ceil(64).max(1), 1, 1);
            }
            self.encode_points(&mut enc, P, &self.points_kp, gated);
            self.encode_passes(&mut enc, &[gather_ap, &dot_pap.0, &dot_pap.1, alpha, update_xr], gated);
            if let Some(mg) = &self.mg {
                self.encode_vcycle(&mut enc, mg, gated);
            }
            self.encode_passes(&mut enc, &[&dot_rz.0, &dot_rz.1, &dot_rr.0, &dot_rr.1, beta, update_p], gated);
        }
        run(&mut enc, &[finish]);
        if let Some(then) = then {
            then(&mut enc)?;
        }
        // One readback: u and v (vectors 0 and 1, contiguous), then the first 16 scalars.
        enc.copy_buffer_to_buffer(&self.state, U as u64 * vec_bytes, &self.staging, 0, 2 * vec_bytes);
        let staging_scalars = 2 * vec_bytes;
        enc.copy_buffer_to_buffer(&self.scalars, 0, &self.staging, staging_scalars, 64);
        ctx.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        self.staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.pending = Some(Pending { done: rx, started: t0 });
        Ok(())
    }

    /// The submitted step's result if its readback has arrived (`Ok(None)` if not yet): polls the
    /// device without blocking, copies the displacements into `u_out` and returns the solve's
    /// figures. Reports a CG breakdown or non-finite state as an error.
    pub fn try_collect(&mut self, ctx: &GpuContext, u_out: &mut Vec<Vec3<f32>>) -> Result<Option<GpuStepStats>> {
        let Some(pending) = &self.pending else {
            return Err(EfgError::InvalidSetting("no GPU step was submitted".into()));
        };
        ctx.device.poll(wgpu::PollType::Poll).map_err(|e| EfgError::NoGpu(format!("device lost: {e}")))?;
        match pending.done.try_recv() {
            Err(std::sync::mpsc::TryRecvError::Empty) => return Ok(None),
            Err(e) => {
                self.pending = None;
                return Err(EfgError::NoGpu(format!("readback: {e}")));
            }
            Ok(Err(e)) => {
                self.pending = None;
                return Err(EfgError::NoGpu(format!("readback: {e}")));
            }
            Ok(Ok(())) => {}
        }
        let started = pending.started;
        self.pending = None;
        let vec_bytes = self.n as u64 * 12;
        let staging_scalars = 2 * vec_bytes;
        let (u, v, sc) = {
            let view = self.staging.slice(..).get_mapped_range();
            let u = bytemuck::cast_slice::<u8, [f32; 3]>(&view[..vec_bytes as usize]).to_vec();
            let v = bytemuck::cast_slice::<u8, [f32; 3]>(&view[vec_bytes as usize..2 * vec_bytes as usize]).to_vec();
            let sc = bytemuck::cast_slice::<u8, f32>(&view[staging_scalars as usize..staging_scalars as usize + 64])
                .to_vec();
            (u, v, sc)
        };
        self.staging.unmap();
        if sc[9] != 0.0 {
            self.restore(ctx);
            return Err(EfgError::NotPositiveDefinite { iteration: sc[8] as usize, curvature: sc[S_FAIL_D] as f64 });
        }
        if !u.iter().chain(&v).flatten().all(|x| x.is_finite()) {
            self.restore(ctx);
            return Err(EfgError::Diverged);
        }
        *u_out = u;
        self.velocities = v;
        let bb = sc[S_BB as usize] as f64;
        let rr = sc[S_RR as usize] as f64;
        let stats = GpuStepStats {
            iterations: sc[8] as usize,
            relative_residual: if bb > 0.0 { (rr / bb).sqrt() } else { rr.sqrt() },
            total_ms: started.elapsed().as_secs_f64() * 1e3,
            attempts: 1,
        };
        self.learn_budget(stats.iterations, stats.relative_residual <= self.settings.relative_tolerance);
        if !self.defer_observe {
            self.observe_auto(stats.iterations, stats.total_ms);
        }
        Ok(Some(stats))
    }

    /// The automatic preconditioner choice sees a step's iterations and time.
    fn observe_auto(&mut self, iterations: usize, ms: f64) {
        if self.settings.preconditioner == Preconditioner::Auto {
            match self.auto.observe(self.mg.is_some(), iterations, ms) {
                AutoAction::Keep => {}
                AutoAction::TryMultigrid => self.auto_build = true,
                AutoAction::BackToJacobi => {
                    self.mg = None;
                    // a budget learned on multigrid would stop Jacobi's first steps short (and
                    // time them as cheaper than they are); it is learned again from the cap
                    self.budget = self.settings.max_iterations;
                }
            }
        }
    }

    /// Puts back u and v as they were before the step that failed.
    fn restore(&self, ctx: &GpuContext) {
        let vec_bytes = self.n as u64 * 12;
        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("restore") });
        enc.copy_buffer_to_buffer(&self.backup, 0, &self.state, 0, 2 * vec_bytes);
        ctx.queue.submit([enc.finish()]);
    }

    /// Holds `nodes` still at the displacements `u` (one per node; typically the last step's):
    /// what a cut's dust ([`crate::cut::CutReport::dropped_nodes`]) needs, as
    /// [`crate::EfgBody::cut`] does on the CPU.
    pub fn hold_nodes(&mut self, ctx: &GpuContext, nodes: &[u32], u: &[Vec3<f32>]) -> Result<()> {
        if u.len() != self.n as usize || nodes.iter().any(|&i| i >= self.n) {
            return Err(EfgError::InvalidSetting(format!("hold_nodes: {} nodes, {} displacements", self.n, u.len())));
        }
        let at = |k: u32, i: u32| (k as u64 * self.n as u64 + i as u64) * 12;
        for &i in nodes {
            ctx.queue.write_buffer(&self.state, at(FIXED, i), bytemuck::cast_slice(&[[1.0f32; 3]]));
            ctx.queue.write_buffer(&self.state, at(PRESC, i), bytemuck::cast_slice(&[u[i as usize]]));
            ctx.queue.write_buffer(&self.state, at(V, i), bytemuck::cast_slice(&[[0.0f32; 3]]));
        }
        Ok(())
    }

    /// The velocities the last collected step read back: each step reads back its displacements
    /// (into `u_out`) and velocities together, in one copy, so contact needs no second
    /// readback. Empty before the first step; stale after [`GpuSolver::set_state`] or
    /// [`GpuSolver::set_nodes`] (the caller then holds what it wrote).
    pub fn velocities(&self) -> &[Vec3<f32>] {
        &self.velocities
    }

    /// Bytes one step reads back: the displacements, the velocities and the solve's scalars.
    pub fn readback_bytes(&self) -> u64 {
        2 * self.n as u64 * 12 + 64
    }

    /// Writes the displacements and velocities of `nodes` only (ascending, no repeats; `u` and `v`
    /// one per node of the body, the rest ignored), each run of consecutive nodes in one write
    /// per vector: what a contact correction moving a few nodes uploads instead of the whole
    /// state. Returns the bytes written.
    pub fn set_nodes(&mut self, ctx: &GpuContext, nodes: &[u32], u: &[Vec3<f32>], v: &[Vec3<f32>]) -> Result<u64> {
        let n = self.n as usize;
        if u.len() != n || v.len() != n {
            return Err(EfgError::InvalidSetting(format!("expected {n} nodal values")));
        }
        if !ascending_within(nodes, n) {
            return Err(EfgError::InvalidSetting("set_nodes: nodes must ascend and exist".into()));
        }
        if !nodes.iter().all(|&i| u[i as usize].iter().chain(&v[i as usize]).all(|x| x.is_finite())) {
            return Err(EfgError::NonFiniteInput("set_nodes: displacements or velocities".into()));
        }
        let mut bytes = 0;
        for (s, e) in runs(nodes) {
            let at = |vec: u32| (vec as u64 * self.n as u64 + s as u64) * 12;
            ctx.queue.write_buffer(&self.state, at(U), bytemuck::cast_slice(&u[s..e]));
            ctx.queue.write_buffer(&self.state, at(V), bytemuck::cast_slice(&v[s..e]));
            bytes += 2 * (e - s) as u64 * 12;
        }
        Ok(bytes)
    }

    /// Displacements and velocities as they are on the device, read back blocking: what a caller
    /// hands to [`crate::EfgBody::set_displacements`] / [`crate::EfgBody::set_velocities`] to go on
    /// on the CPU with the state intact.
    pub fn read_state(&self, ctx: &GpuContext) -> Result<(NodalField, NodalField)> {
        let bytes = self.n as u64 * 12;
        let staging = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("state_readback"),
            size: (2 * bytes).max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        // U and V are vectors 0 and 1: contiguous at the start of the state buffer.
        let enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("state_readback") });
        let raw = super::read_back(ctx, &self.state, &staging, 2 * bytes, enc)?;
        let all = bytemuck::cast_slice::<u8, [f32; 3]>(&raw);
        let n = self.n as usize;
        Ok((all[..n].to_vec(), all[n..2 * n].to_vec()))
    }
}

/// Whether `nodes` ascend strictly and all lie below `n`.
fn ascending_within(nodes: &[u32], n: usize) -> bool {
    nodes.windows(2).all(|w| w[0] < w[1]) && nodes.last().is_none_or(|&i| (i as usize) < n)
}

/// The runs of consecutive indices in ascending `nodes`, as half-open ranges (one write each).
fn runs(nodes: &[u32]) -> impl Iterator<Item = (usize, usize)> + '_ {
    let mut k = 0;
    std::iter::from_fn(move || {
        let s = *nodes.get(k)? as usize;
        let mut e = s + 1;
        k += 1;
        while k < nodes.len() && nodes[k] as usize == e {
            e += 1;
            k += 1;
        }
        Some((s, e))
    })
}
