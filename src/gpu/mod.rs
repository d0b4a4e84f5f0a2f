//! The wgpu backend. [`GpuStiffness`] is a buffer set mirroring the model's padded rows, filled
//! by batched uploads of the dirty rows only, with the matrix-free `K p` product as two WGSL
//! compute passes without float atomics: a point pass writing each point's force on each slot, a
//! node pass gathering them over the inverse adjacency. [`GpuSolver`] runs the whole implicit
//! step on the device (PCG preconditioned by Jacobi or by the multigrid V-cycle, linear or
//! corotational, the corotational frames updated by a kernel of their own), with no readback
//! inside the loop and one per step: blocking
//! ([`GpuSolver::step`]) or collected a frame later ([`GpuSolver::submit_step`] /
//! [`GpuSolver::try_collect`]). [`GpuSurface`] maps the render surface (deformed vertex positions
//! and vertex normals, the skin's and the cut faces' apart) on the device, and follows the split
//! surface through cuts ([`GpuSurface::sync`]: the runs a cut changed, in buffers sized for the
//! mapping's reserve). It all runs on any `wgpu::Device`: one this crate creates
//! headless ([`GpuContext::headless`]) or one the caller owns ([`GpuContext::from_device`]; the
//! plugin passes Bevy's `RenderDevice` when Bevy renders). Each kernel mirrors a CPU reference
//! (`solver::kernels`, the CPU step, `SurfaceMapping`) and `tests/gpu.rs` compares them.
//!
//! The multigrid V-cycle runs on the device where `SolverSettings::preconditioner` is
//! `Multigrid` (its set-up on the CPU, its levels, transfers and coarsest inverse uploaded in
//! batches; `Auto` measures and chooses as on the CPU). Not on the GPU:
//! `SolverSettings::exact_momentum` (ignored). The
//! plugin, where the GPU backend shares Bevy's render device, maps a GPU body's surface with
//! [`GpuSurface`] bound to the solver's displacements, in the step's own submission
//! ([`GpuSolver::step_then`]), and its render world writes the result into the mesh's vertex
//! buffers (`shaders/surface_vertices.wgsl`). It steps with the blocking [`GpuSolver::step`]
//! (one readback a step, which contact works from), not the asynchronous one.

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use crate::error::{EfgError, Result};
use crate::math::Vec3;
use crate::model::EfgModel;

/// The point pass's WGSL source.
pub const KP_POINTS_WGSL: &str = include_str!("../../shaders/kp_points.wgsl");
/// The node gather's WGSL source.
pub const KP_GATHER_WGSL: &str = include_str!("../../shaders/kp_gather.wgsl");
/// The PCG loop's WGSL source.
pub const PCG_WGSL: &str = include_str!("../../shaders/pcg.wgsl");
/// The surface mapping's WGSL source.
pub const SURFACE_MAP_WGSL: &str = include_str!("../../shaders/surface_map.wgsl");
/// The surface normals' WGSL source.
pub const SURFACE_NORMALS_WGSL: &str = include_str!("../../shaders/surface_normals.wgsl");
/// The multigrid coarse levels' WGSL source (smoothing, residual, products' gather).
pub const MULTIGRID_WGSL: &str = include_str!("../../shaders/multigrid.wgsl");
/// The multigrid transfers' WGSL source (restriction and prolongation as row gathers).
pub const TRANSFER_WGSL: &str = include_str!("../../shaders/transfer.wgsl");
/// The multigrid coarsest level's WGSL source (a dense inverse times the right-hand side).
pub const DIRECT_WGSL: &str = include_str!("../../shaders/direct.wgsl");
/// The multigrid's rigid-mode term for free pieces WGSL source.
pub const RIGID_WGSL: &str = include_str!("../../shaders/rigid.wgsl");
/// The CG loop's gate (indirect dispatch arguments, zero once converged) WGSL source.
pub const GATE_WGSL: &str = include_str!("../../shaders/gate.wgsl");

mod multigrid;
mod step;
mod surface;
pub use step::{EncodeAfter, GpuSolver, GpuStepStats, NodalField};
pub use surface::GpuSurface;

const WORKGROUP: u32 = 64;
/// Invocations one 1D dispatch reaches with the default limit of 65,535 workgroups.
pub(crate) const MAX_INVOCATIONS: usize = 65_535 * WORKGROUP as usize;

/// Whether the environment demands that GPU tests really run (`EFG_REQUIRE_GPU=1`).
pub fn gpu_required() -> bool {
    std::env::var("EFG_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

/// A device and queue, with what the adapter said about itself.
pub struct GpuContext {
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter name, backend and type (a software adapter says so here).
    pub adapter: wgpu::AdapterInfo,
    /// Whether the device runs indirect dispatches (`DownlevelFlags::INDIRECT_EXECUTION`; all
    /// but WebGL2, GLES 3.0 and the oldest Apple GPUs). With it, the CG iterations of a step's
    /// budget left after convergence dispatch zero workgroups; without, they run as no-ops.
    pub indirect_dispatch: bool,
}

/// How an encoder dispatches: directly, or (inside the CG loop, where the device runs indirect
/// dispatches) through the gate's arguments, which the solve sets to zero workgroups once it
/// has converged, so the rest of a step's iteration budget costs only its dispatch calls.
#[derive(Clone, Copy, Default)]
pub(crate) struct Dispatch<'a> {
    /// The arguments buffer and the workgroup count each 12-byte entry stands for.
    gate: Option<(&'a wgpu::Buffer, &'a [u32])>,
}

impl<'a> Dispatch<'a> {
    /// Through the gate's arguments in `args`, entry `k` standing for `sizes[k]` workgroups.
    pub(crate) fn gated(args: &'a wgpu::Buffer, sizes: &'a [u32]) -> Self {
        Self { gate: Some((args, sizes)) }
    }

    /// Dispatches `groups` workgroups (gated where the gate has an entry for that count).
    pub(crate) fn go(&self, cp: &mut wgpu::ComputePass<'_>, groups: u32) {
        match self.gate.and_then(|(b, sizes)| sizes.iter().position(|&s| s == groups).map(|k| (b, k))) {
            Some((b, k)) => cp.dispatch_workgroups_indirect(b, k as u64 * 12),
            None => cp.dispatch_workgroups(groups, 1, 1),
        }
    }
}

impl GpuContext {
    /// A context on a device the caller owns (Bevy's `RenderDevice` and `RenderQueue` wrap
    /// these), so the kernels run beside the renderer's work. Refused if the device offers fewer
    /// than 8 storage buffers per shader stage.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, adapter: wgpu::AdapterInfo) -> Result<Self> {
        if device.limits().max_storage_buffers_per_shader_stage < 8 {
            return Err(EfgError::NoGpu(format!(
                "device {} offers fewer than 8 storage buffers per stage",
                adapter.name
            )));
        }
        Ok(Self { device, queue, adapter, indirect_dispatch: false })
    }

    /// Says whether the device runs indirect dispatches (from the adapter's downlevel
    /// capabilities; [`GpuContext::from_device`] assumes not, as it has no adapter to ask).
    pub fn with_indirect_dispatch(mut self, supported: bool) -> Self {
        self.indirect_dispatch = supported;
        self
    }

    /// A headless device on whatever adapter wgpu finds (a software one too). No adapter, or one
    /// below the default limits (8 storage buffers per stage), is an [`EfgError::NoGpu`].
    pub fn headless() -> Result<Self> {
        Self::headless_with_limits(None)
    }

    /// [`GpuContext::headless`] with a cap on the storage-buffer binding size (tests of the
    /// too-large-body path, or budgeting device memory).
    pub fn headless_with_limits(max_storage_binding: Option<u64>) -> Result<Self> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
        }))
        .map_err(|e| EfgError::NoGpu(format!("no adapter: {e}")))?;
        let info = adapter.get_info();
        let indirect_dispatch =
            adapter.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::INDIRECT_EXECUTION);
        let limits = adapter.limits();
        if limits.max_storage_buffers_per_shader_stage < 8 {
            return Err(EfgError::NoGpu(format!(
                "adapter {} offers {} storage buffers per stage, 8 needed",
                info.name, limits.max_storage_buffers_per_shader_stage
            )));
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("bevy_efg"),
            required_features: wgpu::Features::empty(),
            required_limits: {
                let mut l =
                    wgpu::Limits { max_storage_buffers_per_shader_stage: 8, ..wgpu::Limits::downlevel_defaults() }
                        .using_resolution(limits.clone());
                l.max_storage_buffer_binding_size = max_storage_binding
                    .unwrap_or(limits.max_storage_buffer_binding_size)
                    .min(limits.max_storage_buffer_binding_size);
                l
            },
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| EfgError::NoGpu(format!("device request failed on {}: {e}", info.name)))?;
        Ok(Self { device, queue, adapter: info, indirect_dispatch })
    }

    /// The context for a GPU test: `Some` with a device, or `None` after printing why there is
    /// none. Panics instead where `EFG_REQUIRE_GPU=1`, so that CI cannot pass silently.
    pub fn for_tests() -> Option<Self> {
        match Self::headless() {
            Ok(c) => {
                println!("GPU: {} ({:?}, {:?})", c.adapter.name, c.adapter.backend, c.adapter.device_type);
                Some(c)
            }
            Err(e) if gpu_required() => panic!("EFG_REQUIRE_GPU=1 but {e}"),
            Err(e) => {
                println!("GPU test skipped (set EFG_REQUIRE_GPU=1 to make this fail): {e}");
                None
            }
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct PointParams {
    pub(crate) point_count: u32,
    pub(crate) cap: u32,
    pub(crate) node_count: u32,
    pub(crate) corot: u32,
    pub(crate) lambda: f32,
    pub(crate) mu: f32,
    pub(crate) two_h2: f32,
    pub(crate) rest: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GatherParams {
    point_count: u32,
    cap: u32,
    node_count: u32,
    pub(crate) node_cap: u32,
}

/// The GPU copy of a body's padded rows and the `K p` pipelines. Buffers are created once, sized
/// from the model, and never recreated; cuts reach them through [`GpuStiffness::upload`].
pub struct GpuStiffness {
    pub(crate) point_nodes: wgpu::Buffer,
    pub(crate) rot: wgpu::Buffer,
    pub(crate) point_params: PointParams,
    pub(crate) phi: wgpu::Buffer,
    pub(crate) grad: wgpu::Buffer,
    pub(crate) point_info: wgpu::Buffer,
    pub(crate) node_rest: wgpu::Buffer,
    pub(crate) node_slots: wgpu::Buffer,
    pub(crate) node_lens: wgpu::Buffer,
    pub(crate) u: wgpu::Buffer,
    pub(crate) out: wgpu::Buffer,
    pub(crate) readback: wgpu::Buffer,
    pub(crate) slots: wgpu::Buffer,
    pub(crate) points_pipeline: wgpu::ComputePipeline,
    pub(crate) gather_pipeline: wgpu::ComputePipeline,
    pub(crate) points_group: wgpu::BindGroup,
    pub(crate) gather_group: wgpu::BindGroup,
    point_count: u32,
    node_count: u32,
    cap: usize,
    node_cap: usize,
    pub(crate) buffers_created: usize,
    pub(crate) uploaded_bytes: u64,
}

pub(crate) fn storage(device: &wgpu::Device, label: &str, bytes: u64) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(16).next_multiple_of(4),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    })
}

impl GpuStiffness {
    /// Allocates every buffer for `model` (f32), builds the pipelines and uploads every row (also
    /// for a model another solver already uploaded, e.g. when a body's solver is rebuilt). Fails
    /// with [`EfgError::NoGpu`] if a buffer would exceed the device's limits: the caller then
    /// keeps the CPU path.
    pub fn new(ctx: &GpuContext, model: &mut EfgModel<f32>) -> Result<Self> {
        let d = &ctx.device;
        let limits = d.limits();
        let np = model.point_count();
        let nn = model.node_count();
        let cap = model.point_nodes().capacity();
        let node_cap = model.node_slots().capacity();
        if np.max(nn) > MAX_INVOCATIONS {
            return Err(EfgError::NoGpu(format!("{} points / {nn} nodes exceed one dispatch ({MAX_INVOCATIONS})", np)));
        }
        let largest = (np * cap * 12).max(nn * node_cap * 4) as u64;
        if largest > limits.max_storage_buffer_binding_size || largest > limits.max_buffer_size {
            return Err(EfgError::NoGpu(format!(
                "body needs a {largest}-byte buffer, device allows {}",
                limits.max_storage_buffer_binding_size
            )));
        }
        let b = |label: &str, bytes: usize| storage(d, label, bytes as u64);
        let point_nodes = b("point_nodes", np * cap * 4);
        let rot = b("rotations", np * 36);
        let phi = b("phi", np * cap * 4);
        let grad = b("grad", np * cap * 12);
        let point_info = b("point_info", np * 32);
        let node_rest = b("node_rest", nn * 12);
        let node_slots = b("node_slots", nn * node_cap * 4);
        let node_lens = b("node_lens", nn * 4);
        let u = b("u", nn * 12);
        let out = b("kp", nn * 12);
        let slots = b("slot_forces", np * cap * 12);
        let readback = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("kp_readback"),
            size: ((nn * 12) as u64).max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let (lambda, mu) = model.lame();
        let h = model.grid().cell_size;
        let pp = PointParams {
            point_count: np as u32,
            cap: cap as u32,
            node_count: nn as u32,
            corot: 0,
            lambda,
            mu,
            two_h2: (2.0 * h * h) as f32,
            rest: 0.0,
        };
        let gp =
            GatherParams { point_count: np as u32, cap: cap as u32, node_count: nn as u32, node_cap: node_cap as u32 };
        let point_params = uniform(d, "point_params", &pp, false);
        let gather_params = uniform(d, "gather_params", &gp, false);
        let points_pipeline = compute_pipeline(d, "WgKpPoints", KP_POINTS_WGSL, "main", None);
        let gather_pipeline = compute_pipeline(d, "WgKpGather", KP_GATHER_WGSL, "main", None);
        fn entries<'a>(bufs: &[&'a wgpu::Buffer]) -> Vec<wgpu::BindGroupEntry<'a>> {
            bufs.iter()
                .enumerate()
                .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
                .collect()
        }
        let points_group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("kp_points"),
            layout: &points_pipeline.get_bind_group_layout(0),
            entries: &entries(&[&point_params, &point_nodes, &rot, &phi, &grad, &point_info, &node_rest, &u, &slots]),
        });
        let gather_group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("kp_gather"),
            layout: &gather_pipeline.get_bind_group_layout(0),
            entries: &entries(&[&gather_params, &node_slots, &node_lens, &slots, &out]),
        });
        let mut me = Self {
            point_nodes,
            rot,
            point_params: pp,
            phi,
            grad,
            point_info,
            node_rest,
            node_slots,
            node_lens,
            u,
            out,
            readback,
            slots,
            points_pipeline,
            gather_pipeline,
            points_group,
            gather_group,
            point_count: np as u32,
            node_count: nn as u32,
            cap,
            node_cap,
            buffers_created: 14,
            uploaded_bytes: 0,
        };
        let identity: Vec<f32> = (0..np).flat_map(|_| [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).collect();
        ctx.queue.write_buffer(&me.rot, 0, bytemuck::cast_slice(&identity));
        let rest: Vec<f32> = model.node_positions().iter().flatten().copied().collect();
        ctx.queue.write_buffer(&me.node_rest, 0, bytemuck::cast_slice(&rest));
        me.uploaded_bytes += (rest.len() * 4) as u64;
        // Fresh buffers need every row, whatever an earlier upload (another solver on this
        // model) already cleared.
        model.mark_all_dirty();
        me.upload(ctx, model);
        Ok(me)
    }

    /// Uploads the dirty batches of the model's padded rows (coalesced into one write per range
    /// of adjacent dirty batches, per array) and clears the dirty marks. Returns the bytes moved.
    pub fn upload(&mut self, ctx: &GpuContext, model: &mut EfgModel<f32>) -> u64 {
        let q = &ctx.queue;
        let mut bytes = 0u64;
        let cap = self.cap;
        let mut write = |buf: &wgpu::Buffer, offset: usize, data: &[u8]| {
            q.write_buffer(buf, offset as u64, data);
            bytes += data.len() as u64;
        };
        for (s, e) in model.point_nodes().dirty_row_ranges() {
            write(&self.point_nodes, s * cap * 4, bytemuck::cast_slice(&model.point_nodes().data()[s * cap..e * cap]));
            let info: Vec<[u32; 8]> = (s..e).map(|p| model.gpu_point_info(p)).collect();
            write(&self.point_info, s * 32, bytemuck::cast_slice(&info));
        }
        for (s, e) in model.shape_values().dirty_row_ranges() {
            write(&self.phi, s * cap * 4, bytemuck::cast_slice(&model.shape_values().data()[s * cap..e * cap]));
        }
        for (s, e) in model.shape_gradients().dirty_row_ranges() {
            let g: &[[f32; 3]] = &model.shape_gradients().data()[s * cap..e * cap];
            write(&self.grad, s * cap * 12, bytemuck::cast_slice(g));
        }
        let nc = self.node_cap;
        for (s, e) in model.node_slots().dirty_row_ranges() {
            write(&self.node_slots, s * nc * 4, bytemuck::cast_slice(&model.node_slots().data()[s * nc..e * nc]));
            write(&self.node_lens, s * 4, bytemuck::cast_slice(&model.node_slots().lens()[s..e]));
        }
        model.clear_dirty();
        self.uploaded_bytes += bytes;
        bytes
    }

    /// `K p` on the GPU (linear stiffness with the hourglass penalty, fixed nodes included, as
    /// [`crate::EfgBody::apply_stiffness`] on the CPU), read back synchronously.
    pub fn apply(&self, ctx: &GpuContext, p: &[Vec3<f32>]) -> Result<Vec<Vec3<f32>>> {
        if p.len() != self.node_count as usize {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} nodal values, got {}",
                self.node_count,
                p.len()
            )));
        }
        ctx.queue.write_buffer(&self.u, 0, bytemuck::cast_slice(p));
        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("kp") });
        {
            let mut pass =
                enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("kp"), timestamp_writes: None });
            pass.set_pipeline(&self.points_pipeline);
            pass.set_bind_group(0, &self.points_group, &[]);
            pass.dispatch_workgroups(self.point_count.div_ceil(WORKGROUP).max(1), 1, 1);
            pass.set_pipeline(&self.gather_pipeline);
            pass.set_bind_group(0, &self.gather_group, &[]);
            pass.dispatch_workgroups(self.node_count.div_ceil(WORKGROUP).max(1), 1, 1);
        }
        let bytes = (self.node_count as u64 * 12).max(16);
        let raw = read_back(ctx, &self.out, &self.readback, bytes, enc)?;
        Ok(bytemuck::cast_slice::<u8, [f32; 3]>(&raw[..self.node_count as usize * 12]).to_vec())
    }

    /// Buffers this set created (it never creates more after [`GpuStiffness::new`]).
    pub fn buffers_created(&self) -> usize {
        self.buffers_created
    }

    /// Bytes uploaded so far, initial upload included.
    pub fn uploaded_bytes(&self) -> u64 {
        self.uploaded_bytes
    }
}

/// A compute pipeline for entry point `entry` of the WGSL `src`, with the given layout or one
/// derived from the shader.
pub(crate) fn compute_pipeline(
    d: &wgpu::Device,
    label: &str,
    src: &str,
    entry: &str,
    layout: Option<&wgpu::PipelineLayout>,
) -> wgpu::ComputePipeline {
    let module = d.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout,
        module: &module,
        entry_point: Some(entry),
        compilation_options: wgpu::PipelineCompilationOptions::default(),
        cache: None,
    })
}

/// A uniform buffer holding `value` (rewritable when `writable`).
pub(crate) fn uniform<P: Pod>(d: &wgpu::Device, label: &str, value: &P, writable: bool) -> wgpu::Buffer {
    let usage =
        if writable { wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST } else { wgpu::BufferUsages::UNIFORM };
    d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: bytemuck::bytes_of(value),
        usage,
    })
}

/// Bind group entries 0, 1, 2, ... for `bufs`.
pub(crate) fn entries<'a>(bufs: &[&'a wgpu::Buffer]) -> Vec<wgpu::BindGroupEntry<'a>> {
    bufs.iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
        .collect()
}

/// Copies `bytes` of `src` to a mappable buffer and reads them back, blocking.
pub(crate) fn read_back(
    ctx: &GpuContext,
    src: &wgpu::Buffer,
    staging: &wgpu::Buffer,
    bytes: u64,
    mut enc: wgpu::CommandEncoder,
) -> Result<Vec<u8>> {
    enc.copy_buffer_to_buffer(src, 0, staging, 0, bytes);
    map_read(ctx, staging, bytes, enc)
}

/// Submits `enc` (which has copied what is to be read into `staging`) and reads the first
/// `bytes` of `staging` back, blocking.
pub(crate) fn map_read(
    ctx: &GpuContext,
    staging: &wgpu::Buffer,
    bytes: u64,
    enc: wgpu::CommandEncoder,
) -> Result<Vec<u8>> {
    ctx.queue.submit([enc.finish()]);
    let slice = staging.slice(..bytes);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| EfgError::NoGpu(format!("device lost: {e}")))?;
    rx.recv()
        .map_err(|e| EfgError::NoGpu(format!("readback: {e}")))?
        .map_err(|e| EfgError::NoGpu(format!("readback: {e}")))?;
    let out = slice.get_mapped_range().to_vec();
    staging.unmap();
    Ok(out)
}

impl EfgModel<f32> {
    /// Point `p`'s constants as the GPU reads them, in 32-bit words:
    /// `[x, y, z, volume x stiffness scale, k]` as f32 bits, then `symmetric (0/1), row length, 0` as integers.
    fn gpu_point_info(&self, p: usize) -> [u32; 8] {
        let x = self.point_pos[p];
        [
            x[0].to_bits(),
            x[1].to_bits(),
            x[2].to_bits(),
            (self.point_volume[p] * self.point_scale[p]).to_bits(),
            self.point_stab[p].to_bits(),
            u32::from(self.point_symmetric[p]),
            self.point_nodes.len(p) as u32,
            0,
        ]
    }
}
