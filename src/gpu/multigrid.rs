//! The multigrid V-cycle on the device: the CPU hierarchy's coarse levels (`solver::multigrid`)
//! mirrored in buffers. Each coarse level is a [`GpuStiffness`] (its padded rows, its matrix-free
//! `K p`) plus one state buffer of its vectors; the transfers between levels are its padded
//! restriction and prolongation rows, run as gathers (`transfer.wgsl`); the coarsest level is
//! solved by a dense inverse of its factored operator (`direct.wgsl`). The set-up (smoother
//! weights, the coarsest factor, the cut's local row updates) stays on the CPU, where it is
//! made once per operator change; what it changed goes up in batches: the dirty batches of each
//! level's rows and transfer rows, the runs of nodes whose diagonal, mass or held flag moved, and
//! the inverse when the factor was refreshed. Nothing is read back.
//!
//! The free pieces' rigid-mode term (the CPU V-cycle's second, additive coarse space) runs on the
//! device too, from the fine level's state (`step.rs`, `shaders/rigid.wgsl`).

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

use super::{DIRECT_WGSL, Dispatch, GpuContext, GpuStiffness, MULTIGRID_WGSL, TRANSFER_WGSL};
use crate::error::{EfgError, Result};
use crate::math::Vec3;
use crate::model::EfgModel;
use crate::solver::multigrid::{Multigrid, Packed};

// Level vectors (see shaders/multigrid.wgsl).
const B: u32 = 0;
const X: u32 = 1;
const T: u32 = 3;
const KD: u32 = 5;
const MASS: u32 = 6;
const FIXED: u32 = 7;
const LEVEL_VECTORS: u64 = 8;
/// Nodes a batch of the per-node uploads (diagonal, mass, held flag) covers.
const NODE_BATCH: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default, PartialEq)]
struct LevelParams {
    n: u32,
    node_cap: u32,
    _a: u32,
    _b: u32,
    cm: f32,
    ck: f32,
    omega: f32,
    _c: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct TransferParams {
    rows: u32,
    cap: u32,
    src_n: u32,
    dst_n: u32,
    src_vec: u32,
    dst_vec: u32,
    dst_fixed: u32,
    _pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct DirectParams {
    dofs: u32,
    n: u32,
    b_vec: u32,
    x_vec: u32,
}

/// Where a level's transfers read and write on the finer side: the fine level's vectors live in
/// the PCG state (`step.rs`), the coarse levels' in their own.
#[derive(Clone, Copy)]
pub(crate) struct FinerSide<'a> {
    pub(crate) state: &'a wgpu::Buffer,
    pub(crate) n: u32,
    /// The vector restricted (the finer residual).
    pub(crate) residual: u32,
    /// The vector the correction is added to.
    pub(crate) solution: u32,
    pub(crate) fixed: u32,
}

/// A padded row array on the device.
struct RowBuffers {
    nodes: wgpu::Buffer,
    weights: wgpu::Buffer,
    lens: wgpu::Buffer,
    rows: usize,
    cap: usize,
}

impl RowBuffers {
    fn new(d: &wgpu::Device, label: &str, p: &Packed<f32>) -> Self {
        let (rows, cap) = (p.nodes.rows(), p.nodes.capacity());
        Self {
            nodes: super::storage(d, label, (rows * cap * 4) as u64),
            weights: super::storage(d, label, (rows * cap * 4) as u64),
            lens: super::storage(d, label, (rows * 4) as u64),
            rows,
            cap,
        }
    }

    fn fits(&self, p: &Packed<f32>) -> bool {
        self.rows == p.nodes.rows() && self.cap == p.nodes.capacity()
    }

    /// Writes the dirty batches of `p` and clears its marks; returns the bytes.
    fn upload(&self, q: &wgpu::Queue, p: &mut Packed<f32>) -> u64 {
        let cap = self.cap;
        let mut bytes = 0u64;
        for (s, e) in p.nodes.dirty_row_ranges() {
            let nodes: &[u32] = &p.nodes.data()[s * cap..e * cap];
            q.write_buffer(&self.nodes, (s * cap * 4) as u64, bytemuck::cast_slice(nodes));
            q.write_buffer(&self.lens, (s * 4) as u64, bytemuck::cast_slice(&p.nodes.lens()[s..e]));
            bytes += (nodes.len() * 4 + (e - s) * 4) as u64;
        }
        for (s, e) in p.weights.dirty_row_ranges() {
            let w: &[f32] = &p.weights.data()[s * cap..e * cap];
            q.write_buffer(&self.weights, (s * cap * 4) as u64, bytemuck::cast_slice(w));
            bytes += (w.len() * 4) as u64;
        }
        p.nodes.clear_dirty();
        p.weights.clear_dirty();
        bytes
    }
}

/// A transfer direction's pass: its uniform and bind group.
struct TransferPass {
    group: wgpu::BindGroup,
    groups: u32,
}

/// One coarse level on the device.
struct GpuLevel {
    stiffness: GpuStiffness,
    state: wgpu::Buffer,
    n: u32,
    params: wgpu::Buffer,
    last_params: Option<LevelParams>,
    group: wgpu::BindGroup,
    restr: RowBuffers,
    prol: RowBuffers,
    restrict: TransferPass,
    prolong: TransferPass,
    /// Per node: diagonal, mass, held flag as last uploaded (only changed runs go up).
    sent: Vec<[Vec3<f32>; 3]>,
}

struct Pipelines {
    dinv: wgpu::ComputePipeline,
    ax: wgpu::ComputePipeline,
    smooth_first: wgpu::ComputePipeline,
    smooth: wgpu::ComputePipeline,
    residual: wgpu::ComputePipeline,
    zero_x: wgpu::ComputePipeline,
    restrict: wgpu::ComputePipeline,
    prolong: wgpu::ComputePipeline,
    direct: wgpu::ComputePipeline,
    level_layout: wgpu::BindGroupLayout,
    transfer_layout: wgpu::BindGroupLayout,
    direct_layout: wgpu::BindGroupLayout,
}

/// The coarsest level's dense inverse on the device.
struct Direct {
    inverse: wgpu::Buffer,
    dofs: wgpu::Buffer,
    group: wgpu::BindGroup,
    count: u32,
    generation: u64,
}

/// The device mirror of a body's multigrid hierarchy (see the module docs).
pub(crate) struct GpuMultigrid {
    pub(crate) cpu: Multigrid<f32>,
    levels: Vec<GpuLevel>,
    pipes: Pipelines,
    direct: Option<Direct>,
    /// Cut triangles of the fine model the hierarchy has applied.
    applied: usize,
    /// Bytes uploaded so far (levels, transfers, inverse).
    pub(crate) uploaded_bytes: u64,
    /// Transfer row sets reallocated because a repack changed their shape.
    pub(crate) reallocations: usize,
}

fn layout(d: &wgpu::Device, label: &str, storage: &[bool]) -> wgpu::BindGroupLayout {
    let mut entries = vec![wgpu::BindGroupLayoutEntry {
        binding: 0,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }];
    for (k, &read_only) in storage.iter().enumerate() {
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: k as u32 + 1,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        });
    }
    d.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(label), entries: &entries })
}

fn pipeline(
    d: &wgpu::Device,
    module: &wgpu::ShaderModule,
    l: &wgpu::BindGroupLayout,
    entry: &str,
) -> wgpu::ComputePipeline {
    let pl = d.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(entry),
        bind_group_layouts: &[Some(l)],
        immediate_size: 0,
    });
    d.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: Some(&pl),
        module,
        entry_point: Some(entry),
        compilation_options: wgpu::PipelineCompilationOptions::default(),
        cache: None,
    })
}

fn module(d: &wgpu::Device, label: &str, src: &str) -> wgpu::ShaderModule {
    d.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    })
}

fn groups(n: usize) -> u32 {
    (n as u32).div_ceil(super::WORKGROUP).max(1)
}

impl Pipelines {
    fn new(d: &wgpu::Device) -> Self {
        let level_layout = layout(d, "mg_level", &[true, true, true, false]);
        let transfer_layout = layout(d, "mg_transfer", &[true, true, true, true, false]);
        let direct_layout = layout(d, "mg_direct", &[true, true, false]);
        let m = module(d, "multigrid", MULTIGRID_WGSL);
        let t = module(d, "transfer", TRANSFER_WGSL);
        let x = module(d, "direct", DIRECT_WGSL);
        Self {
            dinv: pipeline(d, &m, &level_layout, "level_dinv"),
            ax: pipeline(d, &m, &level_layout, "level_ax"),
            smooth_first: pipeline(d, &m, &level_layout, "smooth_first"),
            smooth: pipeline(d, &m, &level_layout, "smooth_next"),
            residual: pipeline(d, &m, &level_layout, "residual"),
            zero_x: pipeline(d, &m, &level_layout, "zero_x"),
            restrict: pipeline(d, &t, &transfer_layout, "restrict_rows"),
            prolong: pipeline(d, &t, &transfer_layout, "prolong_rows"),
            direct: pipeline(d, &x, &direct_layout, "direct"),
            level_layout,
            transfer_layout,
            direct_layout,
        }
    }
}

fn group(d: &wgpu::Device, l: &wgpu::BindGroupLayout, bufs: &[&wgpu::Buffer]) -> wgpu::BindGroup {
    d.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: l, entries: &super::entries(bufs) })
}

/// Writes the runs of `batch`-node blocks where `new` differs from `sent` (vector `k` of a state
/// of `n` nodes) and updates `sent`; returns the bytes.
fn upload_changed(
    q: &wgpu::Queue,
    state: &wgpu::Buffer,
    n: usize,
    k: u32,
    sent: &mut [[Vec3<f32>; 3]],
    slot: usize,
    new: &[Vec3<f32>],
) -> u64 {
    let mut bytes = 0;
    let blocks = n.div_ceil(NODE_BATCH);
    let mut b = 0;
    while b < blocks {
        let changed = |b: usize| {
            let (s, e) = (b * NODE_BATCH, ((b + 1) * NODE_BATCH).min(n));
            (s..e).any(|i| sent[i][slot] != new[i])
        };
        if !changed(b) {
            b += 1;
            continue;
        }
        let mut e = b + 1;
        while e < blocks && changed(e) {
            e += 1;
        }
        let (s, end) = (b * NODE_BATCH, (e * NODE_BATCH).min(n));
        q.write_buffer(state, ((k as usize * n + s) * 12) as u64, bytemuck::cast_slice(&new[s..end]));
        bytes += ((end - s) * 12) as u64;
        for i in s..end {
            sent[i][slot] = new[i];
        }
        b = e;
    }
    bytes
}

impl GpuLevel {
    /// The transfer passes of this level against its finer side.
    fn transfer_passes(
        d: &wgpu::Device,
        pipes: &Pipelines,
        restr: &RowBuffers,
        prol: &RowBuffers,
        state: &wgpu::Buffer,
        n: u32,
        finer: FinerSide<'_>,
    ) -> (TransferPass, TransferPass) {
        let rp = TransferParams {
            rows: restr.rows as u32,
            cap: restr.cap as u32,
            src_n: finer.n,
            dst_n: n,
            src_vec: finer.residual,
            dst_vec: B,
            dst_fixed: FIXED,
            _pad: 0,
        };
        let pp = TransferParams {
            rows: prol.rows as u32,
            cap: prol.cap as u32,
            src_n: n,
            dst_n: finer.n,
            src_vec: X,
            dst_vec: finer.solution,
            dst_fixed: finer.fixed,
            _pad: 0,
        };
        let ru = super::uniform(d, "mg_restrict", &rp, false);
        let pu = super::uniform(d, "mg_prolong", &pp, false);
        let restrict = TransferPass {
            group: group(
                d,
                &pipes.transfer_layout,
                &[&ru, &restr.nodes, &restr.weights, &restr.lens, finer.state, state],
            ),
            groups: groups(restr.rows),
        };
        let prolong = TransferPass {
            group: group(d, &pipes.transfer_layout, &[&pu, &prol.nodes, &prol.weights, &prol.lens, state, finer.state]),
            groups: groups(prol.rows),
        };
        (restrict, prolong)
    }
}

impl GpuMultigrid {
    /// Mirrors `cpu` (built for `fine`) on the device; `fine_side` is where level 0's transfers
    /// meet the fine level. Uploads every level whole.
    pub(crate) fn new(
        ctx: &GpuContext,
        mut cpu: Multigrid<f32>,
        fine: &EfgModel<f32>,
        fine_side: FinerSide<'_>,
    ) -> Result<Self> {
        let d = &ctx.device;
        let pipes = Pipelines::new(d);
        let mut levels = Vec::with_capacity(cpu.levels.len());
        let mut uploaded = 0;
        for k in 0..cpu.levels.len() {
            let level = &mut cpu.levels[k];
            let stiffness = GpuStiffness::new(ctx, &mut level.model)?;
            let n = level.model.node_count() as u32;
            let bytes = LEVEL_VECTORS * n as u64 * 12;
            if bytes > d.limits().max_storage_buffer_binding_size {
                return Err(EfgError::NoGpu(format!("a coarse level needs {bytes} bytes, device allows less")));
            }
            let state = super::storage(d, "mg_level_state", bytes);
            ctx.queue.write_buffer(&state, 0, &vec![0u8; bytes as usize]);
            let lp = LevelParams { n, node_cap: level.model.node_slots().capacity() as u32, ..LevelParams::default() };
            let params = d.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("mg_level_params"),
                contents: bytemuck::bytes_of(&lp),
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            });
            let group = group(
                d,
                &pipes.level_layout,
                &[&params, &stiffness.node_slots, &stiffness.node_lens, &stiffness.slots, &state],
            );
            let restr = RowBuffers::new(d, "mg_restr", &level.restr);
            let prol = RowBuffers::new(d, "mg_prol", &level.prol);
            uploaded += restr.upload(&ctx.queue, &mut level.restr) + prol.upload(&ctx.queue, &mut level.prol);
            levels.push((stiffness, state, n, params, group, restr, prol));
        }
        let mut out = Vec::with_capacity(levels.len());
        for (stiffness, state, n, params, group, restr, prol) in levels {
            let finer = match out.last() {
                None => fine_side,
                Some(l) => level_side(l),
            };
            let (restrict, prolong) = GpuLevel::transfer_passes(d, &pipes, &restr, &prol, &state, n, finer);
            let nn = n as usize;
            out.push(GpuLevel {
                stiffness,
                state,
                n,
                params,
                last_params: None,
                group,
                restr,
                prol,
                restrict,
                prolong,
                sent: vec![[[f32::NAN; 3]; 3]; nn],
            });
        }
        let mut me = Self {
            cpu,
            levels: out,
            pipes,
            direct: None,
            applied: fine.cut_surface().triangles().len(),
            uploaded_bytes: uploaded,
            reallocations: 0,
        };
        me.uploaded_bytes += me.sync_nodes(ctx);
        Ok(me)
    }

    /// Node counts of the coarse levels, finest first.
    pub(crate) fn level_nodes(&self) -> Vec<usize> {
        self.cpu.level_nodes()
    }

    /// Uploads each level's diagonal, masses and held flags where they changed.
    fn sync_nodes(&mut self, ctx: &GpuContext) -> u64 {
        let mut bytes = 0;
        for (g, c) in self.levels.iter_mut().zip(&self.cpu.levels) {
            let n = g.n as usize;
            let mass: Vec<Vec3<f32>> = c.model.masses().iter().map(|&m| [m; 3]).collect();
            let fixed: Vec<Vec3<f32>> = c.model.fixed().iter().map(|&f| [if f { 1.0 } else { 0.0 }; 3]).collect();
            bytes += upload_changed(&ctx.queue, &g.state, n, KD, &mut g.sent, 0, &c.kdiag);
            bytes += upload_changed(&ctx.queue, &g.state, n, MASS, &mut g.sent, 1, &mass);
            bytes += upload_changed(&ctx.queue, &g.state, n, FIXED, &mut g.sent, 2, &fixed);
        }
        bytes
    }

    /// After the fine model was cut (its cut triangles past those already applied): the CPU
    /// hierarchy applies the cut to every level and rewrites the transfer rows it can change;
    /// the dirty batches go up. Returns the bytes moved.
    pub(crate) fn after_cut(
        &mut self,
        ctx: &GpuContext,
        fine: &EfgModel<f32>,
        fine_side: FinerSide<'_>,
    ) -> Result<u64> {
        let total = fine.cut_surface().triangles().len();
        if total <= self.applied {
            return Ok(0);
        }
        self.cpu.after_cut(fine, self.applied..total)?;
        self.applied = total;
        let d = &ctx.device;
        let mut bytes = 0;
        for k in 0..self.levels.len() {
            let c = &mut self.cpu.levels[k];
            bytes += self.levels[k].stiffness.upload(ctx, &mut c.model);
            let refit = !self.levels[k].restr.fits(&c.restr) || !self.levels[k].prol.fits(&c.prol);
            if refit {
                // a repack changed a row set's shape: new buffers for this level's transfers
                let g = &mut self.levels[k];
                g.restr = RowBuffers::new(d, "mg_restr", &c.restr);
                g.prol = RowBuffers::new(d, "mg_prol", &c.prol);
                c.restr.nodes.mark_all_dirty();
                c.restr.weights.mark_all_dirty();
                c.prol.nodes.mark_all_dirty();
                c.prol.weights.mark_all_dirty();
                self.reallocations += 1;
            }
            let g = &self.levels[k];
            bytes += g.restr.upload(&ctx.queue, &mut c.restr) + g.prol.upload(&ctx.queue, &mut c.prol);
            if refit {
                let finer = if k == 0 { fine_side } else { level_side(&self.levels[k - 1]) };
                let g = &self.levels[k];
                let (r, p) = GpuLevel::transfer_passes(d, &self.pipes, &g.restr, &g.prol, &g.state, g.n, finer);
                self.levels[k].restrict = r;
                self.levels[k].prolong = p;
            }
        }
        bytes += self.sync_nodes(ctx);
        self.uploaded_bytes += bytes;
        Ok(bytes)
    }

    /// Before a step with `A = cm M + ck K`: the CPU set-up where the operator changed, and its
    /// results uploaded (smoother weights, the coarsest inverse when refactored). `fine_kdiag`
    /// is the fine level's stiffness diagonal. Returns the fine smoothing weight and whether it
    /// changed.
    pub(crate) fn prepare(
        &mut self,
        ctx: &GpuContext,
        fine: &EfgModel<f32>,
        fine_kdiag: &[Vec3<f32>],
        cm: f32,
        ck: f32,
    ) -> Result<(f32, bool)> {
        self.cpu.begin_step();
        let changed = self.cpu.prepare(fine, fine_kdiag, cm, ck)?;
        for (g, c) in self.levels.iter_mut().zip(&self.cpu.levels) {
            let lp = LevelParams {
                cm,
                ck,
                omega: c.omega,
                ..LevelParams { n: g.n, node_cap: c.model.node_slots().capacity() as u32, ..LevelParams::default() }
            };
            if g.last_params != Some(lp) {
                ctx.queue.write_buffer(&g.params, 0, bytemuck::bytes_of(&lp));
                g.last_params = Some(lp);
            }
        }
        if self.direct.as_ref().map(|d| d.generation) != Some(self.cpu.factor_generation) {
            self.upload_direct(ctx)?;
        }
        Ok((self.cpu.fine_omega, changed))
    }

    fn upload_direct(&mut self, ctx: &GpuContext) -> Result<()> {
        let Some((dofs, inverse)) = self.cpu.direct_inverse() else {
            self.direct = None;
            return Ok(());
        };
        let d = &ctx.device;
        let count = dofs.len() as u32;
        let bytes = (inverse.len() * 4) as u64;
        if bytes > d.limits().max_storage_buffer_binding_size {
            return Err(EfgError::NoGpu(format!("the coarsest inverse needs {bytes} bytes, device allows less")));
        }
        let reuse = self.direct.as_ref().is_some_and(|x| x.count == count);
        if !reuse {
            let last = self.levels.last().expect("at least one level");
            let inv = super::storage(d, "mg_inverse", bytes);
            let dof_buf = super::storage(d, "mg_dofs", (dofs.len() * 4) as u64);
            let dp = DirectParams { dofs: count, n: last.n, b_vec: B, x_vec: X };
            let u = super::uniform(d, "mg_direct", &dp, false);
            let group = group(d, &self.pipes.direct_layout, &[&u, &inv, &dof_buf, &last.state]);
            self.direct = Some(Direct { inverse: inv, dofs: dof_buf, group, count, generation: 0 });
        }
        let x = self.direct.as_mut().expect("set above");
        ctx.queue.write_buffer(&x.inverse, 0, bytemuck::cast_slice(&inverse));
        ctx.queue.write_buffer(&x.dofs, 0, bytemuck::cast_slice(&dofs));
        x.generation = self.cpu.factor_generation;
        self.uploaded_bytes += bytes + (dofs.len() * 4) as u64;
        Ok(())
    }

    /// Encodes the levels' Jacobi preconditioners (once a step, after [`GpuMultigrid::prepare`]).
    pub(crate) fn encode_setup(&self, enc: &mut wgpu::CommandEncoder) {
        let mut cp =
            enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("mg_dinv"), timestamp_writes: None });
        cp.set_pipeline(&self.pipes.dinv);
        for g in &self.levels {
            cp.set_bind_group(0, &g.group, &[]);
            cp.dispatch_workgroups(groups(g.n as usize), 1, 1);
        }
    }

    /// The workgroup counts the V-cycle dispatches (the gate needs an entry for each).
    pub(crate) fn dispatch_sizes(&self) -> Vec<u32> {
        let mut v = Vec::new();
        for g in &self.levels {
            v.push(groups(g.n as usize));
            v.push(g.stiffness.point_count.div_ceil(super::WORKGROUP).max(1));
            v.push(g.restrict.groups);
            v.push(g.prolong.groups);
        }
        if let Some(d) = &self.direct {
            v.push(groups(d.count as usize));
        }
        v
    }

    /// Encodes the coarse part of one V-cycle: restrict the fine residual (the fine side's
    /// `residual` vector) into level 0, cycle down and up, and add the prolonged correction to
    /// the fine side's `solution` vector (the smoothing before and after is the caller's).
    pub(crate) fn encode_coarse(&self, enc: &mut wgpu::CommandEncoder, d: Dispatch<'_>) {
        run(enc, |cp| {
            cp.set_pipeline(&self.pipes.restrict);
            cp.set_bind_group(0, &self.levels[0].restrict.group, &[]);
            d.go(cp, self.levels[0].restrict.groups);
        });
        self.cycle(enc, 0, d);
        run(enc, |cp| {
            cp.set_pipeline(&self.pipes.prolong);
            cp.set_bind_group(0, &self.levels[0].prolong.group, &[]);
            d.go(cp, self.levels[0].prolong.groups);
        });
    }

    /// `AX = A X` on level `k`: its point pass from X, then the level gather.
    fn product(&self, enc: &mut wgpu::CommandEncoder, k: usize, d: Dispatch<'_>) {
        let g = &self.levels[k];
        let s = &g.stiffness;
        let vec_bytes = g.n as u64 * 12;
        enc.copy_buffer_to_buffer(&g.state, X as u64 * vec_bytes, &s.u, 0, vec_bytes);
        run(enc, |cp| {
            cp.set_pipeline(&s.points_pipeline);
            cp.set_bind_group(0, &s.points_group, &[]);
            d.go(cp, s.point_count.div_ceil(super::WORKGROUP).max(1));
            cp.set_pipeline(&self.pipes.ax);
            cp.set_bind_group(0, &g.group, &[]);
            d.go(cp, groups(g.n as usize));
        });
    }

    fn level_pass(&self, cp: &mut wgpu::ComputePass<'_>, pipe: &wgpu::ComputePipeline, k: usize, d: Dispatch<'_>) {
        let g = &self.levels[k];
        cp.set_pipeline(pipe);
        cp.set_bind_group(0, &g.group, &[]);
        d.go(cp, groups(g.n as usize));
    }

    fn cycle(&self, enc: &mut wgpu::CommandEncoder, k: usize, d: Dispatch<'_>) {
        let last = self.levels.len() - 1;
        if k == last {
            run(enc, |cp| {
                self.level_pass(cp, &self.pipes.zero_x, k, d);
                if let Some(x) = &self.direct {
                    cp.set_pipeline(&self.pipes.direct);
                    cp.set_bind_group(0, &x.group, &[]);
                    d.go(cp, groups(x.count as usize));
                }
            });
            return;
        }
        run(enc, |cp| self.level_pass(cp, &self.pipes.smooth_first, k, d));
        self.product(enc, k, d);
        let next = &self.levels[k + 1];
        run(enc, |cp| {
            self.level_pass(cp, &self.pipes.residual, k, d);
            cp.set_pipeline(&self.pipes.restrict);
            cp.set_bind_group(0, &next.restrict.group, &[]);
            d.go(cp, next.restrict.groups);
        });
        self.cycle(enc, k + 1, d);
        run(enc, |cp| {
            cp.set_pipeline(&self.pipes.prolong);
            cp.set_bind_group(0, &next.prolong.group, &[]);
            d.go(cp, next.prolong.groups);
        });
        self.product(enc, k, d);
        run(enc, |cp| self.level_pass(cp, &self.pipes.smooth, k, d));
    }
}

/// One compute pass on `enc`.
fn run(enc: &mut wgpu::CommandEncoder, f: impl FnOnce(&mut wgpu::ComputePass<'_>)) {
    let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("mg"), timestamp_writes: None });
    f(&mut cp);
}

/// Level `l` as the finer side of the next level's transfers.
fn level_side(l: &GpuLevel) -> FinerSide<'_> {
    FinerSide { state: &l.state, n: l.n, residual: T, solution: X, fixed: FIXED }
}
