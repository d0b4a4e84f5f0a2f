//! The render surface: a triangle mesh independent of the volume resolution (as in the paper),
//! each vertex mapped to the nodes that support it, with MLS weights stored in padded rows:
//! `x_v = X_v + sum_i w_vi u_i`. After a cut, the vertices near the new cut triangles are
//! re-mapped to the nodes visible from them, so each side of a cut follows its own side.
//!
//! Not built yet (see the cutting issue): splitting the surface triangles a cut crosses and
//! closing each piece with faces from the cut surface.

use std::collections::HashMap;

use glam::DVec3;
use rayon::prelude::*;

use crate::cut::CutReport;
use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::mls::shape_functions;
use crate::model::{EfgModel, NO_INDEX, TriMesh, UploadBytes};
use crate::rows::PaddedRows;

/// A closed render mesh embedded in an EFG body.
#[derive(Debug, Clone)]
pub struct SurfaceMapping<T: Real> {
    mesh: TriMesh,
    rest: Vec<Vec3<T>>,
    vertex_nodes: PaddedRows<u32>,
    weights: PaddedRows<T>,
    cells: HashMap<[i64; 3], Vec<u32>>,
    node_count: usize,
}

/// Row capacity of a vertex (nodes it may be mapped to).
const VERTEX_CAPACITY: usize = 24;

impl<T: Real> SurfaceMapping<T> {
    /// Maps every vertex of `mesh` (validated: closed and oriented) to the nodes of `model`
    /// whose support covers it, widening the support (up to 3x) for a vertex that the regular
    /// supports leave with fewer than 4 non-coplanar nodes.
    ///
    /// The vertices are renumbered in Morton order of their background cell (the triangles
    /// follow), so that the vertices a cut touches share few upload batches: read
    /// [`SurfaceMapping::mesh`] for the numbering in use.
    pub fn new(model: &EfgModel<T>, mesh: TriMesh) -> Result<Self> {
        mesh.validate()?;
        let mesh = morton_order(mesh, model);
        let n = mesh.positions.len();
        let batch = model.settings().batch_rows;
        let mut vertex_nodes = PaddedRows::new(n, VERTEX_CAPACITY, batch, NO_INDEX)?;
        let mut weights = PaddedRows::new(n, VERTEX_CAPACITY, batch, T::ZERO)?;
        let rows: Vec<Result<(Vec<u32>, Vec<T>)>> =
            mesh.positions.par_iter().enumerate().map(|(v, x)| map_vertex(model, v, *x)).collect();
        for (v, r) in rows.into_iter().enumerate() {
            let (nodes, w) = r?;
            vertex_nodes.set_row(v, &nodes)?;
            weights.set_row(v, &w)?;
        }
        let h = model.grid().cell_size;
        let origin = DVec3::from(model.grid().origin);
        let mut cells: HashMap<[i64; 3], Vec<u32>> = HashMap::new();
        for (v, x) in mesh.positions.iter().enumerate() {
            let c = (DVec3::from(*x) - origin) / h;
            cells.entry([c.x.floor() as i64, c.y.floor() as i64, c.z.floor() as i64]).or_default().push(v as u32);
        }
        let rest = mesh.positions.iter().map(|p| cast3(*p)).collect();
        Ok(Self { mesh, rest, vertex_nodes, weights, cells, node_count: model.node_count() })
    }

    /// The mesh (rest positions and triangles).
    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// Vertex -> nodes rows.
    pub fn vertex_nodes(&self) -> &PaddedRows<u32> {
        &self.vertex_nodes
    }

    /// Vertex -> weights rows, aligned with [`SurfaceMapping::vertex_nodes`].
    pub fn weights(&self) -> &PaddedRows<T> {
        &self.weights
    }

    /// Deformed vertex positions for nodal displacements `u` (one per node of the body the
    /// mapping was built on), written into `out`.
    pub fn positions_into(&self, u: &[Vec3<T>], out: &mut Vec<Vec3<T>>) -> Result<()> {
        if u.len() != self.node_count {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} nodal values, got {}",
                self.node_count,
                u.len()
            )));
        }
        out.resize(self.rest.len(), [T::ZERO; 3]);
        out.par_iter_mut().with_min_len(1024).enumerate().for_each(|(v, o)| {
            let mut x = self.rest[v];
            for (&n, &w) in self.vertex_nodes.row(v).iter().zip(self.weights.row(v)) {
                let un = u[n as usize];
                x[0] += w * un[0];
                x[1] += w * un[1];
                x[2] += w * un[2];
            }
            *o = x;
        });
        Ok(())
    }

    /// Area-weighted vertex normals of the deformed positions `x` (one per vertex), unit length.
    pub fn normals(&self, x: &[Vec3<T>]) -> Result<Vec<Vec3<T>>> {
        if x.len() != self.rest.len() {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} vertex positions, got {}",
                self.rest.len(),
                x.len()
            )));
        }
        let mut acc = vec![DVec3::ZERO; x.len()];
        for t in &self.mesh.triangles {
            let p = t.map(|i| DVec3::from(cast3::<T, f64>(x[i as usize])));
            let n = (p[1] - p[0]).cross(p[2] - p[0]);
            for &i in t {
                acc[i as usize] += n;
            }
        }
        Ok(acc.into_iter().map(|n| cast3(n.normalize_or_zero().to_array())).collect())
    }

    /// Re-maps the vertices near the triangles a cut added (see [`CutReport::triangle_range`]) to
    /// the nodes visible from them; their batches go dirty. Returns how many vertices changed.
    pub fn update_after_cut(&mut self, model: &EfgModel<T>, report: &CutReport) -> Result<usize> {
        let tris = &model.cut_surface().triangles()[report.triangle_range.clone()];
        if tris.is_empty() {
            return Ok(0);
        }
        let h = model.grid().cell_size;
        let origin = DVec3::from(model.grid().origin);
        let reach = 3.0 * model.support_radius();
        let mut affected: Vec<u32> = Vec::new();
        for t in tris {
            // Clamped to the grid: vertices outside it were never hashed.
            let dims =
                DVec3::new(model.grid().dims[0] as f64, model.grid().dims[1] as f64, model.grid().dims[2] as f64);
            let lo =
                ((t[0].min(t[1]).min(t[2]) - DVec3::splat(reach) - origin) / h).floor().clamp(DVec3::splat(-1.0), dims);
            let hi =
                ((t[0].max(t[1]).max(t[2]) + DVec3::splat(reach) - origin) / h).floor().clamp(DVec3::splat(-1.0), dims);
            for k in lo.z as i64..=hi.z as i64 {
                for j in lo.y as i64..=hi.y as i64 {
                    for i in lo.x as i64..=hi.x as i64 {
                        if let Some(vs) = self.cells.get(&[i, j, k]) {
                            affected.extend_from_slice(vs);
                        }
                    }
                }
            }
        }
        affected.sort_unstable();
        affected.dedup();
        // Only vertices that can no longer see one of their nodes through the new triangles are
        // re-mapped (a cut only ever removes visibility).
        let affected: Vec<u32> = affected
            .into_par_iter()
            .filter(|&v| {
                let x = DVec3::from(self.mesh.positions[v as usize]);
                self.vertex_nodes.row(v as usize).iter().any(|&n| {
                    let xn = DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize]));
                    model.is_dropped(n as usize) || tris.iter().any(|t| crate::cut::segment_crosses(x, xn, t))
                })
            })
            .collect();
        // Compute every new row first, then commit: a vertex the cut leaves without a
        // well-posed visible support follows its nearest visible node (or stays at rest if it
        // sees none), so the update never stops halfway.
        let rows: Vec<(u32, Vec<u32>, Vec<T>)> = affected
            .into_par_iter()
            .map(|v| {
                let x = self.mesh.positions[v as usize];
                let (nodes, w) = map_vertex(model, v as usize, x).unwrap_or_else(|_| nearest_visible(model, x));
                (v, nodes, w)
            })
            .collect();
        let mut changed = 0;
        for (v, nodes, w) in rows {
            if nodes.as_slice() != self.vertex_nodes.row(v as usize) {
                self.vertex_nodes.set_row(v as usize, &nodes)?;
                self.weights.set_row(v as usize, &w)?;
                changed += 1;
            }
        }
        Ok(changed)
    }

    /// Bytes of the mapping a batched and a full upload move (the weights share the node rows'
    /// lengths).
    pub fn upload_bytes(&self) -> UploadBytes {
        UploadBytes {
            batched: self.vertex_nodes.dirty_upload_bytes() + self.weights.dirty_data_bytes(),
            full: self.vertex_nodes.full_upload_bytes() + self.weights.full_data_bytes(),
        }
    }

    /// Clears the dirty marks (after an upload).
    pub fn clear_dirty(&mut self) {
        self.vertex_nodes.clear_dirty();
        self.weights.clear_dirty();
    }
}

/// The nearest node visible from `x` within 3 supports, with weight 1; none if there is none.
fn nearest_visible<T: Real>(model: &EfgModel<T>, x: [f64; 3]) -> (Vec<u32>, Vec<T>) {
    let xv = DVec3::from(x);
    model
        .nodes_within(x, 3.0 * model.support_radius())
        .into_iter()
        .filter(|&n| !model.is_dropped(n as usize))
        .map(|n| (DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize])), n))
        .filter(|(xn, _)| !model.cut_surface().blocks(xv, *xn, model.grid()))
        .min_by(|a, b| a.0.distance(xv).total_cmp(&b.0.distance(xv)).then(a.1.cmp(&b.1)))
        .map_or((Vec::new(), Vec::new()), |(_, n)| (vec![n], vec![T::ONE]))
}

/// Interleaves the low 21 bits of three cell coordinates.
fn morton(c: [u64; 3]) -> u64 {
    fn spread(mut x: u64) -> u64 {
        x &= 0x1f_ffff;
        x = (x | x << 32) & 0x1f_0000_0000_ffff;
        x = (x | x << 16) & 0x1f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        (x | x << 2) & 0x1249_2492_4924_9249
    }
    spread(c[0]) | spread(c[1]) << 1 | spread(c[2]) << 2
}

/// The mesh with its vertices renumbered in Morton order of their background cell.
fn morton_order<T: Real>(mesh: TriMesh, model: &EfgModel<T>) -> TriMesh {
    let g = model.grid();
    let key = |p: &[f64; 3]| {
        let c = [0, 1, 2].map(|a| ((p[a] - g.origin[a]) / g.cell_size).floor().max(0.0) as u64);
        morton(c)
    };
    let mut order: Vec<u32> = (0..mesh.positions.len() as u32).collect();
    order.sort_by_key(|&v| (key(&mesh.positions[v as usize]), v));
    let mut new_index = vec![0u32; order.len()];
    for (new, &old) in order.iter().enumerate() {
        new_index[old as usize] = new as u32;
    }
    TriMesh {
        positions: order.iter().map(|&v| mesh.positions[v as usize]).collect(),
        triangles: mesh.triangles.iter().map(|t| t.map(|v| new_index[v as usize])).collect(),
    }
}

/// The nodes visible from vertex `x` within its support (widened up to 3x until the moment
/// matrix is well posed), and their MLS values.
fn map_vertex<T: Real>(model: &EfgModel<T>, v: usize, x: [f64; 3]) -> Result<(Vec<u32>, Vec<T>)> {
    let xv = DVec3::from(x);
    let base = model.support_radius();
    for widen in [1.0, 1.5, 2.0, 3.0] {
        let d = base * widen;
        let mut nodes: Vec<(f64, u32)> = model
            .nodes_within(x, d)
            .into_iter()
            .filter(|&n| !model.is_dropped(n as usize))
            .map(|n| (DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize])), n))
            .filter(|(xn, _)| !model.cut_surface().blocks(xv, *xn, model.grid()))
            .map(|(xn, n)| (xn.distance(xv), n))
            .collect();
        // Keep the nearest nodes if there are more than a row holds.
        nodes.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        nodes.truncate(VERTEX_CAPACITY);
        let mut ids: Vec<u32> = nodes.iter().map(|(_, n)| *n).collect();
        ids.sort_unstable();
        if ids.len() < 4 {
            continue;
        }
        let pos: Vec<Vec3<T>> = ids.iter().map(|&n| model.node_positions()[n as usize]).collect();
        let mut phi = vec![T::ZERO; ids.len()];
        let mut grad = vec![[T::ZERO; 3]; ids.len()];
        let far = nodes.iter().map(|(r, _)| *r).fold(0.0, f64::max);
        let support = d.max(1.05 * far);
        if shape_functions(
            cast3(x),
            &pos,
            T::from_f64(support),
            model.settings().weight,
            model.settings().max_condition,
            &mut phi,
            &mut grad,
        )
        .is_ok()
        {
            return Ok((ids, phi));
        }
    }
    Err(EfgError::SingularMoment { point: v, reason: "surface vertex: too few visible nodes within 3 supports".into() })
}
