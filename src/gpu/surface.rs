//! The surface mapping on the GPU: a buffer set mirroring [`SurfaceMapping`]'s padded rows, the
//! split surface's triangles and vertex -> triangle rows, batched uploads, and two kernels: the
//! deformed vertex positions, and the vertex normals of the skin and of the cut faces apart.
//!
//! The buffers are sized at creation for the rows [`SurfaceMapping`] reserves for the vertices a
//! cut's split adds (and twice as many triangles, plus room), so a cut changes their contents,
//! not their sizes: [`GpuSurface::sync`] uploads what the cut changed, in runs (the mapping's
//! dirty row batches, and of the rest positions, triangles and vertex -> triangle rows the runs
//! that differ from what the device holds, kept in mirrors here). The device holds the
//! triangles by [`SurfaceMapping::triangle_slot`], in which every triangle the cuts did not
//! touch keeps its place, so those runs are the split's pieces, the caps and their vertices'
//! rows. Only when a long session
//! outgrows the reserve are the buffers made again, larger, in one full upload
//! ([`GpuSurface::rebuilds`] counts it).

use std::ops::Range;

use bytemuck::{Pod, Zeroable};

use super::{
    GpuContext, NodalField, SURFACE_MAP_WGSL, SURFACE_NORMALS_WGSL, compute_pipeline, entries, map_read, read_back,
    storage, uniform,
};
use crate::error::{EfgError, Result};
use crate::math::Vec3;
use crate::surface::SurfaceMapping;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, PartialEq)]
struct Params {
    vertex_count: u32,
    cap: u32,
    /// The cut faces' triangles, `[cap_start, cap_end)` (the normals kernel only).
    cap_start: u32,
    cap_end: u32,
}

/// Two runs closer than this many elements are written as one (fewer `write_buffer` calls for a
/// few bytes more).
const RUN_GAP: usize = 16;

/// The GPU copy of a render surface's mapping, and the mapping and normals kernels.
pub struct GpuSurface {
    vertex_nodes: wgpu::Buffer,
    vertex_lens: wgpu::Buffer,
    weights: wgpu::Buffer,
    rest: wgpu::Buffer,
    positions: wgpu::Buffer,
    normals: wgpu::Buffer,
    cap_normals: wgpu::Buffer,
    vertex_tris: wgpu::Buffer,
    vertex_tri_lens: wgpu::Buffer,
    triangles: wgpu::Buffer,
    params: wgpu::Buffer,
    normal_params: wgpu::Buffer,
    /// Made on first use: a surface bound to a solver's state never reads back or takes `u`
    /// from the CPU but in checks.
    readback: std::sync::OnceLock<wgpu::Buffer>,
    pipeline: wgpu::ComputePipeline,
    /// The CPU's `u` for [`GpuSurface::positions`] and its kin, and the mapping's bind group
    /// reading it; made on first use (a bound surface maps from the solver's buffer instead).
    unbound: std::sync::OnceLock<(wgpu::Buffer, wgpu::BindGroup)>,
    normals_pipeline: wgpu::ComputePipeline,
    normals_group: wgpu::BindGroup,
    node_count: usize,
    /// The mapping's row capacity (nodes per vertex).
    cap: usize,
    /// Vertex rows the buffers hold (the mapping's rows, reserve included).
    rows: usize,
    /// Triangles the buffers hold.
    triangle_rows: usize,
    /// Overflow rows of the vertex -> triangle rows (after the `rows` vertex rows).
    overflow_rows: usize,
    /// What the device holds now (the mirrors a sync compares against).
    vertex_count: u32,
    caps: Range<usize>,
    rest_mirror: Vec<[f32; 3]>,
    triangle_mirror: Vec<[u32; 3]>,
    vertex_tri_mirror: Vec<u32>,
    vertex_tri_len_mirror: Vec<u32>,
    rebuilds: usize,
    /// Overflow rows the vertex -> triangle rows use now.
    overflow_used: usize,
    /// A device buffer holding the nodal displacements (a solver's state; see
    /// [`GpuSurface::bind_displacements`]) and the mapping's bind group reading them.
    bound: Option<(wgpu::Buffer, wgpu::BindGroup)>,
}

/// Slots in a vertex -> triangle row. A vertex with more triangles (a cap's fan round one
/// vertex of its loop can hold dozens) continues in overflow rows: the row's last slot then
/// names the next row.
const TRI_SLOTS: usize = 16;

/// The split surface's vertex -> triangle rows over `rows + overflow` rows of [`TRI_SLOTS`]
/// slots (`u32::MAX` past a row's end): vertex `v`'s triangles in row `v`, continued where
/// they do not fit in overflow rows from `rows` on, assigned in vertex order (the last slot of
/// a full row names the next). Returns the rows, each vertex's triangle count, and the
/// overflow rows used; `None` when the overflow rows run out.
fn vertex_triangle_rows(
    nv: usize,
    triangles: &[[u32; 3]],
    rows: usize,
    overflow: usize,
) -> Option<(Vec<u32>, Vec<u32>, usize)> {
    const C: usize = TRI_SLOTS;
    // the triangles of each vertex, in triangle order (a counting sort)
    let mut start = vec![0usize; nv + 1];
    for &i in triangles.iter().flatten() {
        start[i as usize + 1] += 1;
    }
    for v in 0..nv {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut list = vec![0u32; start[nv]];
    for (t, tri) in triangles.iter().enumerate() {
        for &i in tri {
            list[fill[i as usize]] = t as u32;
            fill[i as usize] += 1;
        }
    }
    let mut data = vec![u32::MAX; (rows + overflow) * C];
    let mut lens = vec![0u32; nv];
    let mut next = rows;
    for v in 0..nv {
        let mut rest = &list[start[v]..start[v + 1]];
        lens[v] = rest.len() as u32;
        let mut row = v;
        while rest.len() > C {
            if next >= rows + overflow {
                return None;
            }
            data[row * C..row * C + C - 1].copy_from_slice(&rest[..C - 1]);
            data[row * C + C - 1] = next as u32;
            rest = &rest[C - 1..];
            row = next;
            next += 1;
        }
        data[row * C..row * C + rest.len()].copy_from_slice(rest);
    }
    Some((data, lens, next - rows))
}

/// The overflow rows the vertex -> triangle rows of `triangles` need (see
/// [`vertex_triangle_rows`]): a vertex with `l > TRI_SLOTS` triangles takes
/// `ceil((l - TRI_SLOTS) / (TRI_SLOTS - 1))`.
fn overflow_needed(nv: usize, triangles: &[[u32; 3]]) -> usize {
    let mut l = vec![0usize; nv];
    for &i in triangles.iter().flatten() {
        if let Some(c) = l.get_mut(i as usize) {
            *c += 1;
        }
    }
    l.into_iter().filter(|&l| l > TRI_SLOTS).map(|l| (l - TRI_SLOTS).div_ceil(TRI_SLOTS - 1)).sum()
}

/// The runs `[s, e)` of `0..n` where `changed` holds, runs closer than [`RUN_GAP`] merged.
fn changed_runs(n: usize, changed: impl Fn(usize) -> bool) -> Vec<(usize, usize)> {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    for i in (0..n).filter(|&i| changed(i)) {
        match runs.last_mut() {
            Some((_, e)) if i < *e + RUN_GAP => *e = i + 1,
            _ => runs.push((i, i + 1)),
        }
    }
    runs
}

impl GpuSurface {
    /// Allocates the buffers for `surface` on a body of `node_count` nodes and uploads it: room
    /// for every row the mapping reserves for a cut's split vertices, and for twice as many
    /// triangles (a closed mesh has about two per vertex) plus 1,024.
    pub fn new(ctx: &GpuContext, surface: &mut SurfaceMapping<f32>, node_count: usize) -> Result<Self> {
        let rows = surface.vertex_nodes().rows();
        let mesh = surface.mesh();
        let triangle_rows = (2 * rows + 1024).max(mesh.triangles.len());
        // room for the fans a cap puts round a vertex of its loop
        let overflow_rows = rows / 16 + 64;
        Self::with_room(ctx, surface, node_count, rows, triangle_rows, overflow_rows, 0)
    }

    fn with_room(
        ctx: &GpuContext,
        surface: &mut SurfaceMapping<f32>,
        node_count: usize,
        rows: usize,
        triangle_rows: usize,
        overflow_rows: usize,
        rebuilds: usize,
    ) -> Result<Self> {
        let d = &ctx.device;
        if rows > super::MAX_INVOCATIONS {
            return Err(EfgError::NoGpu(format!("{rows} vertex rows exceed one dispatch")));
        }
        let cap = surface.vertex_nodes().capacity();
        let limits = d.limits();
        let largest = (rows * cap * 4).max((rows + overflow_rows) * TRI_SLOTS * 4) as u64;
        if largest > limits.max_storage_buffer_binding_size || largest > limits.max_buffer_size {
            return Err(EfgError::NoGpu(format!("a surface buffer of {largest} bytes exceeds the device's limits")));
        }
        let b = |label: &str, bytes: usize| storage(d, label, bytes as u64);
        let vertex_nodes = b("vertex_nodes", rows * cap * 4);
        let vertex_lens = b("vertex_lens", rows * 4);
        let weights = b("weights", rows * cap * 4);
        let rest = b("surface_rest", rows * 12);
        let positions = b("surface_positions", rows * 12);
        let normals = b("surface_normals", rows * 12);
        let cap_normals = b("surface_cap_normals", rows * 12);
        let vertex_tris = b("vertex_tris", (rows + overflow_rows) * TRI_SLOTS * 4);
        let vertex_tri_lens = b("vertex_tri_lens", rows * 4);
        let triangles = b("triangles", triangle_rows * 12);
        let zero = Params { vertex_count: 0, cap: cap as u32, cap_start: 0, cap_end: 0 };
        let params = uniform(d, "surface_params", &zero, true);
        let normal_params = uniform(d, "normal_params", &Params { cap: TRI_SLOTS as u32, ..zero }, true);
        let pipeline = compute_pipeline(d, "WgSurfaceMap", SURFACE_MAP_WGSL, "main", None);
        let normals_pipeline = compute_pipeline(d, "WgSurfaceNormals", SURFACE_NORMALS_WGSL, "main", None);
        let normals_group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("surface_normals"),
            layout: &normals_pipeline.get_bind_group_layout(0),
            entries: &entries(&[
                &normal_params,
                &vertex_tris,
                &vertex_tri_lens,
                &triangles,
                &positions,
                &normals,
                &cap_normals,
            ]),
        });
        let mut me = Self {
            vertex_nodes,
            vertex_lens,
            weights,
            rest,
            positions,
            normals,
            cap_normals,
            vertex_tris,
            vertex_tri_lens,
            triangles,
            params,
            normal_params,
            readback: std::sync::OnceLock::new(),
            pipeline,
            unbound: std::sync::OnceLock::new(),
            normals_pipeline,
            normals_group,
            node_count,
            cap,
            rows,
            triangle_rows,
            overflow_rows,
            vertex_count: 0,
            caps: 0..0,
            rest_mirror: Vec::new(),
            triangle_mirror: Vec::new(),
            vertex_tri_mirror: Vec::new(),
            vertex_tri_len_mirror: Vec::new(),
            rebuilds,
            overflow_used: 0,
            bound: None,
        };
        // every mapping row, then the rest by the sync (the mirrors are empty: all of it)
        ctx.queue.write_buffer(&me.vertex_nodes, 0, bytemuck::cast_slice(surface.vertex_nodes().data()));
        ctx.queue.write_buffer(&me.vertex_lens, 0, bytemuck::cast_slice(surface.vertex_nodes().lens()));
        ctx.queue.write_buffer(&me.weights, 0, bytemuck::cast_slice(surface.weights().data()));
        surface.clear_dirty();
        if me.sync_contents(ctx, surface)?.is_none() {
            return Err(EfgError::NoGpu("the surface does not fit the room made for it".into()));
        }
        Ok(me)
    }

    /// Whether the device holds `surface` as it is now (false after a cut's split until
    /// [`GpuSurface::sync`]).
    pub fn is_current(&self, surface: &SurfaceMapping<f32>) -> bool {
        let mesh = surface.mesh();
        mesh.positions.len() == self.vertex_count as usize
            && mesh.positions.iter().zip(&self.rest_mirror).all(|(p, q)| p.map(|v| v as f32) == *q)
            && mesh.triangles.len() == self.triangle_mirror.len()
            && mesh
                .triangles
                .iter()
                .enumerate()
                .all(|(t, tri)| self.triangle_mirror.get(surface.triangle_slot(t)) == Some(tri))
            && surface.cap_triangles() == self.caps
            && surface.vertex_nodes().rows() == self.rows
            && surface.vertex_nodes().dirty_row_ranges().is_empty()
            && surface.weights().dirty_row_ranges().is_empty()
    }

    /// Times the buffers were made again, larger, because the split surface outgrew them (a
    /// full upload each).
    pub fn rebuilds(&self) -> usize {
        self.rebuilds
    }

    /// Overflow rows the vertex -> triangle rows use now (for vertices with more than 16
    /// triangles, such as the centre of a cap's fan).
    pub fn overflow_rows_used(&self) -> usize {
        self.overflow_used
    }

    /// Vertices the device maps now.
    pub fn vertex_count(&self) -> usize {
        self.vertex_count as usize
    }

    /// Brings the device up to `surface` after a cut (split, re-mapped, capped): uploads the
    /// mapping's dirty row batches, and the runs of rest positions, triangles and vertex ->
    /// triangle rows that differ from what the device holds; clears the mapping's dirty marks.
    /// Returns the bytes moved. Where the surface outgrew the buffers they are made again with
    /// half as much room again (a full upload, counted by [`GpuSurface::rebuilds`]).
    pub fn sync(&mut self, ctx: &GpuContext, surface: &mut SurfaceMapping<f32>) -> Result<u64> {
        if surface.vertex_nodes().capacity() == self.cap && surface.vertex_nodes().rows() <= self.rows {
            let mut bytes = self.upload(ctx, surface);
            if let Some(b) = self.sync_contents(ctx, surface)? {
                bytes += b;
                return Ok(bytes);
            }
        }
        // outgrown: everything again, with room
        let mesh = surface.mesh();
        let rows = surface.vertex_nodes().rows().max(self.rows);
        let triangle_rows = (mesh.triangles.len() + mesh.triangles.len() / 2).max(self.triangle_rows);
        let overflow_rows = (2 * self.overflow_rows)
            .max(rows / 16 + 64)
            .max(overflow_needed(mesh.positions.len(), &mesh.triangles) * 3 / 2);
        // made whole before it replaces this one (which stays as it was should that fail)
        let mut fresh =
            Self::with_room(ctx, surface, self.node_count, rows, triangle_rows, overflow_rows, self.rebuilds + 1)?;
        if let Some((buffer, _)) = &self.bound {
            fresh.bind_displacements(ctx, buffer)?;
        }
        *self = fresh;
        Ok(self.full_bytes())
    }

    /// Bytes a full upload of the buffer set moves (mapping rows, rest positions, triangles and
    /// vertex -> triangle rows, as sized now).
    pub fn full_bytes(&self) -> u64 {
        let rows = self.rows as u64;
        rows * self.cap as u64 * 8
            + rows * 4
            + rows * 12
            + self.triangle_rows as u64 * 12
            + (rows + self.overflow_rows as u64) * TRI_SLOTS as u64 * 4
            + rows * 4
    }

    /// Uploads what differs from the mirrors (rest positions, triangles, vertex -> triangle rows,
    /// the kernels' parameters) and returns the bytes; `None`, having written nothing, when the
    /// surface does not fit the buffers.
    fn sync_contents(&mut self, ctx: &GpuContext, surface: &SurfaceMapping<f32>) -> Result<Option<u64>> {
        let mesh = surface.mesh();
        let (nv, nt) = (mesh.positions.len(), mesh.triangles.len());
        if mesh.triangles.iter().flatten().any(|&i| i as usize >= nv) {
            return Err(EfgError::InvalidSetting("a surface triangle names a vertex past the mesh".into()));
        }
        if nv > self.rows || nt > self.triangle_rows {
            return Ok(None);
        }
        // the triangles by stable slot (see `SurfaceMapping::triangle_slot`): a cut moves only
        // the slots it changed; the caps' slots are their own numbers, so the cap range holds
        let mut by_slot = vec![[u32::MAX; 3]; nt];
        for (t, tri) in mesh.triangles.iter().enumerate() {
            match by_slot.get_mut(surface.triangle_slot(t)) {
                Some(slot) if slot[0] == u32::MAX => *slot = *tri,
                _ => return Err(EfgError::InvalidSetting("the surface's triangle slots are not a permutation".into())),
            }
        }
        let Some((vt, vt_lens, overflow_used)) = vertex_triangle_rows(nv, &by_slot, self.rows, self.overflow_rows)
        else {
            return Ok(None);
        };
        let q = &ctx.queue;
        let mut bytes = 0u64;
        // rest positions
        let rest: Vec<[f32; 3]> = mesh.positions.iter().map(|p| p.map(|v| v as f32)).collect();
        let old = &self.rest_mirror;
        for (s, e) in changed_runs(nv, |i| old.get(i) != Some(&rest[i])) {
            q.write_buffer(&self.rest, (s * 12) as u64, bytemuck::cast_slice(&rest[s..e]));
            bytes += ((e - s) * 12) as u64;
        }
        self.rest_mirror = rest;
        // triangles
        let old = &self.triangle_mirror;
        for (s, e) in changed_runs(nt, |t| old.get(t) != Some(&by_slot[t])) {
            q.write_buffer(&self.triangles, (s * 12) as u64, bytemuck::cast_slice(&by_slot[s..e]));
            bytes += ((e - s) * 12) as u64;
        }
        // vertex -> triangle rows (whole rows; the lengths where they changed)
        let c = TRI_SLOTS;
        let old = &self.vertex_tri_mirror;
        let row_changed = |r: usize| old.get(r * c..(r + 1) * c) != Some(&vt[r * c..(r + 1) * c]);
        for (s, e) in changed_runs(self.rows + self.overflow_rows, row_changed) {
            q.write_buffer(&self.vertex_tris, (s * c * 4) as u64, bytemuck::cast_slice(&vt[s * c..e * c]));
            bytes += ((e - s) * c * 4) as u64;
        }
        let old = &self.vertex_tri_len_mirror;
        for (s, e) in changed_runs(nv, |v| old.get(v) != Some(&vt_lens[v])) {
            q.write_buffer(&self.vertex_tri_lens, (s * 4) as u64, bytemuck::cast_slice(&vt_lens[s..e]));
            bytes += ((e - s) * 4) as u64;
        }
        self.vertex_tri_mirror = vt;
        self.vertex_tri_len_mirror = vt_lens;
        self.triangle_mirror = by_slot;
        self.overflow_used = overflow_used;
        // the kernels' parameters
        let caps = surface.cap_triangles();
        if nv as u32 != self.vertex_count || caps != self.caps {
            let p = Params { vertex_count: nv as u32, cap: self.cap as u32, cap_start: 0, cap_end: 0 };
            q.write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
            let np = Params { cap: TRI_SLOTS as u32, cap_start: caps.start as u32, cap_end: caps.end as u32, ..p };
            q.write_buffer(&self.normal_params, 0, bytemuck::bytes_of(&np));
            bytes += 32;
        }
        self.vertex_count = nv as u32;
        self.caps = caps;
        Ok(Some(bytes))
    }

    /// Uploads the dirty batches of the mapping's rows and clears its dirty marks; returns the
    /// bytes. (After a cut's split, [`GpuSurface::sync`] does this and the rest.)
    pub fn upload(&mut self, ctx: &GpuContext, surface: &mut SurfaceMapping<f32>) -> u64 {
        let mut bytes = 0u64;
        let cap = self.cap;
        let rows = self.rows;
        for (s, e) in surface.vertex_nodes().dirty_row_ranges() {
            let e = e.min(rows);
            if s >= e {
                continue;
            }
            let nodes: &[u32] = &surface.vertex_nodes().data()[s * cap..e * cap];
            ctx.queue.write_buffer(&self.vertex_nodes, (s * cap * 4) as u64, bytemuck::cast_slice(nodes));
            ctx.queue.write_buffer(
                &self.vertex_lens,
                (s * 4) as u64,
                bytemuck::cast_slice(&surface.vertex_nodes().lens()[s..e]),
            );
            bytes += (nodes.len() * 4 + (e - s) * 4) as u64;
        }
        for (s, e) in surface.weights().dirty_row_ranges() {
            let e = e.min(rows);
            if s >= e {
                continue;
            }
            let w: &[f32] = &surface.weights().data()[s * cap..e * cap];
            ctx.queue.write_buffer(&self.weights, (s * cap * 4) as u64, bytemuck::cast_slice(w));
            bytes += (w.len() * 4) as u64;
        }
        surface.clear_dirty();
        bytes
    }

    /// Makes the mapping read the nodal displacements from `buffer` on the device, its first
    /// `12 * node_count` bytes (3 f32 a node; a [`super::GpuSolver`]'s state buffer holds them
    /// there, [`super::GpuSolver::state_buffer`]), so [`GpuSurface::encode`] maps a solver's
    /// result without a round trip through the CPU. Kept through a rebuild by
    /// [`GpuSurface::sync`]; bind again when the solver is made again.
    pub fn bind_displacements(&mut self, ctx: &GpuContext, buffer: &wgpu::Buffer) -> Result<()> {
        let bytes = self.node_count as u64 * 12;
        if buffer.size() < bytes {
            return Err(EfgError::InvalidSetting(format!(
                "a displacement buffer of {} bytes for {} nodes",
                buffer.size(),
                self.node_count
            )));
        }
        let group = self.map_group(ctx, buffer, "surface_map_bound");
        self.bound = Some((buffer.clone(), group));
        Ok(())
    }

    /// Whether [`GpuSurface::bind_displacements`] gave the mapping a device buffer to read.
    pub fn is_bound(&self) -> bool {
        self.bound.is_some()
    }

    /// Encodes the mapping (from the buffer [`GpuSurface::bind_displacements`] bound) and the
    /// normals kernel into `enc`: after it runs, [`GpuSurface::positions_buffer`],
    /// [`GpuSurface::normals_buffer`] and [`GpuSurface::cap_normals_buffer`] hold the surface
    /// for the displacements the buffer held. Nothing is uploaded or read back.
    pub fn encode(&self, enc: &mut wgpu::CommandEncoder) -> Result<()> {
        let Some((_, group)) = &self.bound else {
            return Err(EfgError::InvalidSetting("the surface has no displacement buffer bound".into()));
        };
        self.encode_map(enc, group);
        self.encode_normals(enc);
        Ok(())
    }

    fn encode_map(&self, enc: &mut wgpu::CommandEncoder, group: &wgpu::BindGroup) {
        let mut pass =
            enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("surface_map"), timestamp_writes: None });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, group, &[]);
        pass.dispatch_workgroups(self.vertex_count.div_ceil(64).max(1), 1, 1);
    }

    fn encode_normals(&self, enc: &mut wgpu::CommandEncoder) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("surface_normals"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.normals_pipeline);
        pass.set_bind_group(0, &self.normals_group, &[]);
        pass.dispatch_workgroups(self.vertex_count.div_ceil(64).max(1), 1, 1);
    }

    /// Reads back what the last [`GpuSurface::encode`] (or any mapping) left on the device:
    /// positions, the skin's normals and the cut faces' normals (a check; a renderer reads the
    /// buffers in place).
    pub fn read_current(&self, ctx: &GpuContext) -> Result<(NodalField, NodalField, NodalField)> {
        let enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("surface_read") });
        let mut parts = self.copy_back(ctx, enc, &[&self.normals, &self.cap_normals])?;
        let cap = parts.pop().unwrap_or_default();
        let skin = parts.pop().unwrap_or_default();
        Ok((parts.pop().unwrap_or_default(), skin, cap))
    }

    /// The buffer the mapping kernel writes the deformed positions into (3 f32 per vertex, in
    /// the numbering of [`SurfaceMapping::mesh`]): a renderer can read its vertices from it
    /// without a round trip through the CPU.
    pub fn positions_buffer(&self) -> &wgpu::Buffer {
        &self.positions
    }

    /// The buffer the normals kernel writes the skin's normals into (3 f32 per vertex; on an
    /// uncut surface every triangle's), for a renderer.
    pub fn normals_buffer(&self) -> &wgpu::Buffer {
        &self.normals
    }

    /// The buffer the normals kernel writes the cut faces' normals into (3 f32 per vertex, from
    /// the cap triangles alone; `(0, 1, 0)` for a vertex on none), for a renderer that gives a
    /// cut face's rim its own vertices (a sharp rim).
    pub fn cap_normals_buffer(&self) -> &wgpu::Buffer {
        &self.cap_normals
    }

    /// Positions and unit vertex normals for nodal displacements `u`, both computed on the GPU
    /// and read back together; the normals are the skin's (see
    /// [`GpuSurface::positions_and_split_normals`]; on an uncut surface, every triangle's).
    pub fn positions_and_normals(&self, ctx: &GpuContext, u: &[Vec3<f32>]) -> Result<(NodalField, NodalField)> {
        let mut parts = self.read_mapped(ctx, u, &[&self.normals])?;
        let normals = parts.pop().unwrap_or_default();
        Ok((parts.pop().unwrap_or_default(), normals))
    }

    /// Positions, the skin's unit normals (from the triangles outside
    /// [`SurfaceMapping::cap_triangles`]) and the cut faces' (from the cap triangles), as
    /// [`crate::surface::split_normals`] computes them on the CPU, for nodal displacements `u`:
    /// computed on the GPU, read back in one copy.
    pub fn positions_and_split_normals(
        &self,
        ctx: &GpuContext,
        u: &[Vec3<f32>],
    ) -> Result<(NodalField, NodalField, NodalField)> {
        let mut parts = self.read_mapped(ctx, u, &[&self.normals, &self.cap_normals])?;
        let cap = parts.pop().unwrap_or_default();
        let skin = parts.pop().unwrap_or_default();
        Ok((parts.pop().unwrap_or_default(), skin, cap))
    }

    /// Maps the surface for `u`, runs the normals kernel, and reads back the positions and then
    /// each of `normals` (buffers the kernel writes) in one copy.
    fn read_mapped(&self, ctx: &GpuContext, u: &[Vec3<f32>], normals: &[&wgpu::Buffer]) -> Result<Vec<NodalField>> {
        let mut enc = self.map_pass(ctx, u)?;
        self.encode_normals(&mut enc);
        self.copy_back(ctx, enc, normals)
    }

    /// Copies the positions and then each of `normals` into the readback buffer after `enc`'s
    /// passes, submits, and reads them back.
    fn copy_back(
        &self,
        ctx: &GpuContext,
        mut enc: wgpu::CommandEncoder,
        normals: &[&wgpu::Buffer],
    ) -> Result<Vec<NodalField>> {
        let bytes = (self.vertex_count as u64 * 12).max(16);
        let sources: Vec<&wgpu::Buffer> = std::iter::once(&self.positions).chain(normals.iter().copied()).collect();
        for (k, src) in sources.iter().enumerate() {
            enc.copy_buffer_to_buffer(src, 0, self.readback(ctx), k as u64 * bytes, bytes);
        }
        let raw = map_read(ctx, self.readback(ctx), sources.len() as u64 * bytes, enc)?;
        let nv = self.vertex_count as usize;
        Ok((0..sources.len())
            .map(|k| {
                let at = k * bytes as usize;
                bytemuck::cast_slice::<u8, [f32; 3]>(&raw[at..at + nv * 12]).to_vec()
            })
            .collect())
    }

    /// Deformed vertex positions for nodal displacements `u`, computed on the GPU and read back.
    pub fn positions(&self, ctx: &GpuContext, u: &[Vec3<f32>]) -> Result<Vec<Vec3<f32>>> {
        let enc = self.map_pass(ctx, u)?;
        let bytes = (self.vertex_count as u64 * 12).max(16);
        let raw = read_back(ctx, &self.positions, self.readback(ctx), bytes, enc)?;
        Ok(bytemuck::cast_slice::<u8, [f32; 3]>(&raw[..self.vertex_count as usize * 12]).to_vec())
    }

    /// Uploads `u` and encodes the mapping kernel.
    fn map_pass(&self, ctx: &GpuContext, u: &[Vec3<f32>]) -> Result<wgpu::CommandEncoder> {
        if u.len() != self.node_count {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} nodal values, got {}",
                self.node_count,
                u.len()
            )));
        }
        if !u.iter().flatten().all(|v| v.is_finite()) {
            return Err(EfgError::NonFiniteInput("nodal displacements for the surface".into()));
        }
        let (buffer, group) = self.unbound.get_or_init(|| {
            let u = storage(&ctx.device, "surface_u", self.node_count as u64 * 12);
            let group = self.map_group(ctx, &u, "surface_map");
            (u, group)
        });
        ctx.queue.write_buffer(buffer, 0, bytemuck::cast_slice(u));
        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("surface_map") });
        self.encode_map(&mut enc, group);
        Ok(enc)
    }

    /// The mapping kernel's bind group, reading the nodal displacements from `u`.
    fn map_group(&self, ctx: &GpuContext, u: &wgpu::Buffer, label: &str) -> wgpu::BindGroup {
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &self.pipeline.get_bind_group_layout(0),
            entries: &entries(&[
                &self.params,
                &self.vertex_nodes,
                &self.vertex_lens,
                &self.weights,
                &self.rest,
                u,
                &self.positions,
            ]),
        })
    }

    /// The readback buffer (positions and both normals of every row), made on first use.
    fn readback(&self, ctx: &GpuContext) -> &wgpu::Buffer {
        self.readback.get_or_init(|| {
            ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("surface_readback"),
                size: ((3 * self.rows * 12) as u64).max(16),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Invariant: the runs cover exactly the changed elements, with gaps shorter than
    /// [`RUN_GAP`] bridged and longer ones not. Exact (indices).
    #[test]
    fn changed_runs_cover_the_changes_and_bridge_short_gaps() {
        let changed = [2usize, 3, 4, 10, 40, 41, 99];
        let runs = changed_runs(100, |i| changed.contains(&i));
        assert_eq!(runs, vec![(2, 11), (40, 42), (99, 100)]);
        assert!(changed_runs(5, |_| false).is_empty());
        assert_eq!(changed_runs(5, |_| true), vec![(0, 5)]);
    }

    /// Invariant: a surface that outgrows the buffers (here made with no room for one more
    /// triangle) is not skipped: the sync makes them again, larger, in one full upload, counts
    /// it, and the device then maps the split surface as the CPU does (to 1e-6 m, the bound of
    /// tests/gpu.rs' surface tests). A GPU test: skipped without an adapter unless
    /// `EFG_REQUIRE_GPU=1`.
    #[test]
    fn a_surface_that_outgrows_its_buffers_gets_larger_ones() {
        use crate::cut::{Blade, CutSettings, Pose};
        use crate::model::{BuildSettings, EfgModel, Material, Shape, TriMesh};
        use glam::DVec3;
        let Some(ctx) = GpuContext::for_tests() else { return };
        let (min, max) = ([0.0, 0.0, 0.0], [0.1, 0.04, 0.04]);
        let mut model =
            EfgModel::<f32>::build(&Shape::Cuboid { min, max }, Material::soft_tissue(), &BuildSettings::new(0.01))
                .unwrap();
        let mut surface = SurfaceMapping::new(&model, TriMesh::cuboid_subdivided(min, max, 8)).unwrap();
        let (rows, nt) = (surface.vertex_nodes().rows(), surface.mesh().triangles.len());
        let mut gpu = GpuSurface::with_room(&ctx, &mut surface, model.node_count(), rows, nt, 0, 0).unwrap();
        let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.05), DVec3::new(0.0, 0.0, 0.05)).unwrap();
        let r = model
            .cut(
                &blade,
                &Pose::from_translation(DVec3::new(0.05, 0.06, 0.02)),
                &Pose::from_translation(DVec3::new(0.05, -0.02, 0.02)),
                &CutSettings::default(),
            )
            .unwrap();
        surface.update_after_cut(&model, &r).unwrap();
        assert!(surface.mesh().triangles.len() > nt, "the cut adds triangles");
        let moved = gpu.sync(&ctx, &mut surface).unwrap();
        assert_eq!(gpu.rebuilds(), 1);
        assert_eq!(moved, gpu.full_bytes());
        assert!(gpu.is_current(&surface));
        let u: Vec<Vec3<f32>> = model.node_positions().iter().map(|x| [x[1] * 0.1, x[0] * x[0], 0.01 * x[2]]).collect();
        let got = gpu.positions(&ctx, &u).unwrap();
        let mut want = Vec::new();
        surface.positions_into(&u, &mut want).unwrap();
        assert_eq!(got.len(), want.len());
        let d =
            got.iter().zip(&want).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs())).fold(0.0f32, f32::max);
        assert!(d < 1e-6, "{d:e}");
    }

    /// Invariant: the vertex -> triangle rows list each triangle once under each of its
    /// vertices, in triangle order; a vertex with more than a row holds continues in overflow
    /// rows (the full row's last slot names the next), and when those run out it is said
    /// (None), not truncated. Exact.
    #[test]
    fn vertex_triangle_rows_list_each_triangle_under_its_vertices() {
        const C: usize = TRI_SLOTS;
        // a fan of 40 triangles round vertex 0 (vertices 1..=41 on its rim)
        let fan: Vec<[u32; 3]> = (1..=40).map(|k| [0, k, k + 1]).collect();
        let (rows, overflow) = (50, 4);
        let (data, lens, used) = vertex_triangle_rows(42, &fan, rows, overflow).unwrap();
        assert_eq!(lens[0], 40);
        assert_eq!((lens[1], lens[2], lens[41]), (1, 2, 1));
        // 40 = 15 + 15 + 10: two overflow rows, the first chained from row 0, the second from it
        assert_eq!(used, 2);
        assert_eq!(&data[..C - 1], &(0..15).collect::<Vec<u32>>()[..]);
        assert_eq!(data[C - 1], rows as u32);
        let first = rows * C;
        assert_eq!(&data[first..first + C - 1], &(15..30).collect::<Vec<u32>>()[..]);
        assert_eq!(data[first + C - 1], rows as u32 + 1);
        let second = (rows + 1) * C;
        assert_eq!(&data[second..second + 10], &(30..40).collect::<Vec<u32>>()[..]);
        assert_eq!(data[second + 10], u32::MAX);
        assert_eq!(&data[2 * C..2 * C + 3], &[0, 1, u32::MAX], "vertex 2 is on triangles 0 and 1");
        assert!(vertex_triangle_rows(42, &fan, rows, 1).is_none(), "two overflow rows needed, one there");
    }
}
