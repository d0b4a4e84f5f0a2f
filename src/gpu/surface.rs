//! The surface mapping on the GPU: a buffer set mirroring [`SurfaceMapping`]'s padded rows,
//! batched uploads, and one kernel computing the deformed vertex positions.

use bytemuck::{Pod, Zeroable};

use super::{
    GpuContext, NodalField, SURFACE_MAP_WGSL, SURFACE_NORMALS_WGSL, compute_pipeline, entries, read_back, storage,
    uniform,
};
use crate::error::Result;
use crate::math::Vec3;
use crate::surface::SurfaceMapping;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    vertex_count: u32,
    cap: u32,
    _pad: [u32; 2],
}

/// The GPU copy of a render surface's mapping, and the mapping kernel.
pub struct GpuSurface {
    vertex_nodes: wgpu::Buffer,
    vertex_lens: wgpu::Buffer,
    weights: wgpu::Buffer,
    u: wgpu::Buffer,
    positions: wgpu::Buffer,
    readback: wgpu::Buffer,
    pipeline: wgpu::ComputePipeline,
    group: wgpu::BindGroup,
    normals: wgpu::Buffer,
    normals_pipeline: wgpu::ComputePipeline,
    normals_group: wgpu::BindGroup,
    vertex_count: u32,
    triangle_count: usize,
    node_count: usize,
    cap: usize,
    /// Vertex rows the buffers hold (the mapping's rows grow in a long cutting session).
    rows: usize,
}

impl GpuSurface {
    /// Allocates the buffers for `surface` on a body of `node_count` nodes and uploads it.
    pub fn new(ctx: &GpuContext, surface: &mut SurfaceMapping<f32>, node_count: usize) -> Result<Self> {
        let d = &ctx.device;
        let nv = surface.mesh().positions.len();
        if nv > super::MAX_INVOCATIONS {
            return Err(crate::error::EfgError::NoGpu(format!("{nv} vertices exceed one dispatch")));
        }
        let cap = surface.vertex_nodes().capacity();
        // the rows include those reserved for the vertices a cut's split adds
        let rows = surface.vertex_nodes().rows();
        let b = |label: &str, bytes: usize| storage(d, label, bytes as u64);
        let vertex_nodes = b("vertex_nodes", rows * cap * 4);
        let vertex_lens = b("vertex_lens", rows * 4);
        let weights = b("weights", rows * cap * 4);
        let rest = b("surface_rest", nv * 12);
        let u = b("surface_u", node_count * 12);
        let positions = b("surface_positions", nv * 12);
        let readback = d.create_buffer(&wgpu::BufferDescriptor {
            label: Some("surface_readback"),
            size: ((nv * 12) as u64).max(16),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let params =
            uniform(d, "surface_params", &Params { vertex_count: nv as u32, cap: cap as u32, _pad: [0; 2] }, false);
        let pipeline = compute_pipeline(d, "WgSurfaceMap", SURFACE_MAP_WGSL, "main", None);
        let group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("surface_map"),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries(&[&params, &vertex_nodes, &vertex_lens, &weights, &rest, &u, &positions]),
        });
        // Normals: vertex -> triangle adjacency as padded rows (capacity = the largest valence),
        // of the mesh as it is now: a cut that splits the surface afterwards adds vertices and
        // triangles this set does not compute (see `is_current`).
        let mesh = surface.mesh();
        let mut valence = vec![0usize; nv];
        for t in &mesh.triangles {
            for &i in t {
                valence[i as usize] += 1;
            }
        }
        let tcap = valence.iter().copied().max().unwrap_or(1).max(1);
        let mut vertex_tris = crate::rows::PaddedRows::new(nv, tcap, 64, u32::MAX)?;
        for (t, tri) in mesh.triangles.iter().enumerate() {
            for &i in tri {
                vertex_tris.push(i as usize, t as u32)?;
            }
        }
        let vt = b("vertex_tris", nv * tcap * 4);
        let vt_lens = b("vertex_tri_lens", nv * 4);
        let tris = b("triangles", mesh.triangles.len() * 12);
        let normals = b("surface_normals", nv * 12);
        ctx.queue.write_buffer(&vt, 0, bytemuck::cast_slice(vertex_tris.data()));
        ctx.queue.write_buffer(&vt_lens, 0, bytemuck::cast_slice(vertex_tris.lens()));
        ctx.queue.write_buffer(&tris, 0, bytemuck::cast_slice(&mesh.triangles));
        let nparams =
            uniform(d, "normal_params", &Params { vertex_count: nv as u32, cap: tcap as u32, _pad: [0; 2] }, false);
        let normals_pipeline = compute_pipeline(d, "WgSurfaceNormals", SURFACE_NORMALS_WGSL, "main", None);
        let normals_group = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("surface_normals"),
            layout: &normals_pipeline.get_bind_group_layout(0),
            entries: &entries(&[&nparams, &vt, &vt_lens, &tris, &positions, &normals]),
        });
        let rest_data: Vec<f32> = surface.mesh().positions.iter().flatten().map(|v| *v as f32).collect();
        ctx.queue.write_buffer(&rest, 0, bytemuck::cast_slice(&rest_data));
        let mut me = Self {
            vertex_nodes,
            vertex_lens,
            weights,
            u,
            positions,
            readback,
            pipeline,
            group,
            normals,
            normals_pipeline,
            normals_group,
            vertex_count: nv as u32,
            triangle_count: mesh.triangles.len(),
            node_count,
            cap,
            rows,
        };
        me.upload(ctx, surface);
        Ok(me)
    }

    /// Whether this buffer set still covers `surface`: false once a cut has split it (new
    /// vertices and triangles); build a new one then.
    pub fn is_current(&self, surface: &SurfaceMapping<f32>) -> bool {
        surface.mesh().positions.len() == self.vertex_count as usize
            && surface.mesh().triangles.len() == self.triangle_count
            && surface.vertex_nodes().rows() == self.rows
    }

    /// Uploads the dirty batches of the mapping and clears its dirty marks; returns the bytes.
    pub fn upload(&mut self, ctx: &GpuContext, surface: &mut SurfaceMapping<f32>) -> u64 {
        let mut bytes = 0u64;
        let cap = self.cap;
        for (s, e) in surface.vertex_nodes().dirty_row_ranges() {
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
            let w: &[f32] = &surface.weights().data()[s * cap..e * cap];
            ctx.queue.write_buffer(&self.weights, (s * cap * 4) as u64, bytemuck::cast_slice(w));
            bytes += (w.len() * 4) as u64;
        }
        surface.clear_dirty();
        bytes
    }

    /// The buffer the mapping kernel writes the deformed positions into (3 f32 per vertex, in
    /// the numbering of [`SurfaceMapping::mesh`]): a renderer can read its vertices from it
    /// without a round trip through the CPU.
    pub fn positions_buffer(&self) -> &wgpu::Buffer {
        &self.positions
    }

    /// The buffer the normals kernel writes (3 f32 per vertex), for a renderer.
    pub fn normals_buffer(&self) -> &wgpu::Buffer {
        &self.normals
    }

    /// Positions and unit vertex normals for nodal displacements `u`, both computed on the GPU,
    /// read back (normals) together with the positions.
    pub fn positions_and_normals(&self, ctx: &GpuContext, u: &[Vec3<f32>]) -> Result<(NodalField, NodalField)> {
        let x = self.positions(ctx, u)?;
        let mut enc =
            ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("surface_normals") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("surface_normals"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.normals_pipeline);
            pass.set_bind_group(0, &self.normals_group, &[]);
            pass.dispatch_workgroups(self.vertex_count.div_ceil(64).max(1), 1, 1);
        }
        let bytes = (self.vertex_count as u64 * 12).max(16);
        let raw = read_back(ctx, &self.normals, &self.readback, bytes, enc)?;
        Ok((x, bytemuck::cast_slice::<u8, [f32; 3]>(&raw[..self.vertex_count as usize * 12]).to_vec()))
    }

    /// Deformed vertex positions for nodal displacements `u`, computed on the GPU and read back.
    pub fn positions(&self, ctx: &GpuContext, u: &[Vec3<f32>]) -> Result<Vec<Vec3<f32>>> {
        if u.len() != self.node_count {
            return Err(crate::error::EfgError::InvalidSetting(format!(
                "expected {} nodal values, got {}",
                self.node_count,
                u.len()
            )));
        }
        ctx.queue.write_buffer(&self.u, 0, bytemuck::cast_slice(u));
        let mut enc = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("surface_map") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("surface_map"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &self.group, &[]);
            pass.dispatch_workgroups(self.vertex_count.div_ceil(64).max(1), 1, 1);
        }
        let bytes = (self.vertex_count as u64 * 12).max(16);
        let raw = read_back(ctx, &self.positions, &self.readback, bytes, enc)?;
        Ok(bytemuck::cast_slice::<u8, [f32; 3]>(&raw[..self.vertex_count as usize * 12]).to_vec())
    }
}
