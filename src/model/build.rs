//! Voxelisation of a shape on the background grid, node and integration point placement, MLS
//! rows, inverse adjacency and mass lumping. Everything is computed in f64, in a deterministic
//! order, and rounded once to the model's precision.

use rayon::prelude::*;

use super::mls::shape_functions;
use super::shape::{InsideTester, Shape};
use super::{BackgroundGrid, BuildSettings, EfgModel, Material, NO_INDEX, Quadrature};
use crate::error::{EfgError, Result};
use crate::math::{Real, cast3};
use crate::rows::PaddedRows;

/// SplitMix64: a tiny deterministic generator for the node jitter.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit(seed: u64) -> f64 {
    (splitmix(seed) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

fn validate_settings(s: &BuildSettings) -> Result<()> {
    let bad = |m: String| Err(EfgError::InvalidSetting(m));
    if !(s.support_factor.is_finite() && s.support_factor > 0.5 && s.support_factor <= 4.0) {
        return bad(format!("support factor must be in (0.5, 4], got {}", s.support_factor));
    }
    if s.volume_samples < 2 || !s.volume_samples.is_multiple_of(2) || s.volume_samples > 16 {
        return bad(format!("volume samples must be even, in [2, 16], got {}", s.volume_samples));
    }
    if !(s.min_volume_fraction.is_finite() && (0.0..1.0).contains(&s.min_volume_fraction)) {
        return bad(format!("min volume fraction must be in [0, 1), got {}", s.min_volume_fraction));
    }
    if !(s.hourglass_alpha().is_finite() && s.hourglass_alpha() >= 0.0) {
        return bad(format!("hourglass coefficient must be finite and >= 0, got {}", s.hourglass_alpha()));
    }
    if !(s.jitter.is_finite() && (0.0..0.4).contains(&s.jitter)) {
        return bad(format!("jitter must be in [0, 0.4), got {}", s.jitter));
    }
    if !(s.max_condition.is_finite() && s.max_condition > 1.0) {
        return bad(format!("max condition must be finite and > 1, got {}", s.max_condition));
    }
    if s.batch_rows == 0 {
        return bad("batch rows must be > 0".into());
    }
    if let Some(c) = s.row_capacity
        && !(4..=64).contains(&c)
    {
        return bad(format!("row capacity must be in [4, 64], got {c}"));
    }
    Ok(())
}

pub(super) fn build<T: Real>(shape: &Shape, material: Material, settings: &BuildSettings) -> Result<EfgModel<T>> {
    material.validate()?;
    validate_settings(settings)?;
    // a mesh is welded and, where the policy allows, repaired
    let (prepared, shape_volume, mesh_defects) = shape.prepare(settings.open_mesh)?;
    let shape = &prepared;
    let h = settings.cell_size;
    if !(h.is_finite() && h > 0.0) {
        return Err(EfgError::InvalidCellSize(h));
    }
    let (lo, hi) = shape.bounds();
    let extent = hi - lo;
    let max_extent = extent.max_element();
    if h > max_extent {
        return Err(EfgError::CellSizeTooLarge { cell_size: h, extent: max_extent });
    }
    let dims_f = (extent / h - 1e-9).ceil().max(glam::DVec3::ONE);
    let cells = dims_f.x * dims_f.y * dims_f.z;
    if cells > settings.max_grid_cells as f64 {
        return Err(EfgError::CellSizeTooSmall {
            cell_size: h,
            cells: cells.min(u64::MAX as f64) as u64,
            limit: settings.max_grid_cells,
        });
    }
    let dims = [dims_f.x as usize, dims_f.y as usize, dims_f.z as usize];
    let grid = BackgroundGrid { origin: lo.to_array(), cell_size: h, dims };

    // --- Inside volume per cell and per octant, by s^3 sub-samples on lines along x. ---
    let s = settings.volume_samples;
    let half = s / 2;
    let tester = InsideTester::new(shape, [lo.y, lo.z], h, [dims[1], dims[2]], mesh_defects.is_some());
    // Tiny irrational offsets keep sample lines off mesh edges and vertices of axis-aligned input.
    let (oy, oz) = (h * 1e-7 * (2f64.sqrt() - 1.0), h * 1e-7 * (3f64.sqrt() - 1.0));
    let rows: Vec<Vec<[u16; 8]>> = (0..dims[1] * dims[2])
        .into_par_iter()
        .map(|row| {
            let (j, k) = (row % dims[1], row / dims[1]);
            let xs: Vec<f64> =
                (0..dims[0] * s).map(|q| lo.x + (q / s) as f64 * h + ((q % s) as f64 + 0.5) / s as f64 * h).collect();
            let mut inside = vec![false; xs.len()];
            let mut crossings = Vec::new();
            let mut counts = vec![[0u16; 8]; dims[0]];
            for sk in 0..s {
                for sj in 0..s {
                    let y = lo.y + (j as f64 + (sj as f64 + 0.5) / s as f64) * h + oy;
                    let z = lo.z + (k as f64 + (sk as f64 + 0.5) / s as f64) * h + oz;
                    tester.line(y, z, &xs, &mut inside, &mut crossings);
                    let oct_jk = (usize::from(sj >= half) << 1) | (usize::from(sk >= half) << 2);
                    for (q, &ins) in inside.iter().enumerate() {
                        if ins {
                            let oct = oct_jk | usize::from(q % s >= half);
                            counts[q / s][oct] += 1;
                        }
                    }
                }
            }
            counts
        })
        .collect();
    let samples_per_cell = (s * s * s) as f64;
    let cell_h3 = h * h * h;

    // --- Active cells, nodes at their corners (in grid-vertex order: deterministic). ---
    let mut vertex_node = vec![NO_INDEX; grid.vertex_count()];
    let mut active: Vec<([usize; 3], [u16; 8], f64)> = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            let row = &rows[k * dims[1] + j];
            for (i, c) in row.iter().enumerate() {
                let total: u32 = c.iter().map(|&v| v as u32).sum();
                let frac = total as f64 / samples_per_cell;
                if total > 0 && frac >= settings.min_volume_fraction {
                    active.push(([i, j, k], *c, frac));
                    for dk in 0..2 {
                        for dj in 0..2 {
                            for di in 0..2 {
                                vertex_node[grid.vertex_index(i + di, j + dj, k + dk)] = 0;
                            }
                        }
                    }
                }
            }
        }
    }
    drop(rows);
    if active.is_empty() {
        return Err(EfgError::NoCells);
    }
    let mut node_pos: Vec<[f64; 3]> = Vec::new();
    for k in 0..=dims[2] {
        for j in 0..=dims[1] {
            for i in 0..=dims[0] {
                let v = grid.vertex_index(i, j, k);
                if vertex_node[v] == 0 {
                    vertex_node[v] = node_pos.len() as u32;
                    let mut p = [lo.x + i as f64 * h, lo.y + j as f64 * h, lo.z + k as f64 * h];
                    if settings.jitter > 0.0 {
                        for (a, pa) in p.iter_mut().enumerate() {
                            *pa += settings.jitter * h * unit(settings.seed ^ ((v as u64) * 3 + a as u64) << 1);
                        }
                    }
                    node_pos.push(p);
                }
            }
        }
    }
    if node_pos.len() >= NO_INDEX as usize {
        return Err(EfgError::InvalidSetting("too many nodes for 32-bit indices".into()));
    }

    // --- Integration points. ---
    let g = 0.5 / 3f64.sqrt();
    let mut point_pos: Vec<[f64; 3]> = Vec::new();
    let mut point_vol: Vec<f64> = Vec::new();
    let mut point_cell: Vec<u32> = Vec::new();
    for (ci, (ijk, counts, frac)) in active.iter().enumerate() {
        let c = [lo.x + (ijk[0] as f64 + 0.5) * h, lo.y + (ijk[1] as f64 + 0.5) * h, lo.z + (ijk[2] as f64 + 0.5) * h];
        match settings.quadrature {
            Quadrature::OnePoint => {
                point_pos.push(c);
                point_vol.push(frac * cell_h3);
                point_cell.push(ci as u32);
            }
            Quadrature::Gauss2 => {
                for (oct, &n) in counts.iter().enumerate() {
                    if n == 0 {
                        continue;
                    }
                    let sg = |bit: usize| if oct & bit != 0 { g } else { -g };
                    point_pos.push([c[0] + sg(1) * h, c[1] + sg(2) * h, c[2] + sg(4) * h]);
                    point_vol.push(n as f64 / samples_per_cell * cell_h3);
                    point_cell.push(ci as u32);
                }
            }
        }
    }
    let np = point_pos.len();
    let nn = node_pos.len();
    let cap = settings.row_capacity.unwrap_or(match settings.quadrature {
        Quadrature::OnePoint => 16,
        Quadrature::Gauss2 => 32,
    });
    let support = settings.support_factor * h;

    // A provisional model to answer support queries in f64.
    let mut model = EfgModel::<f64> {
        material,
        settings: *settings,
        grid,
        support,
        node_rest: node_pos,
        vertex_node,
        mass: Vec::new(),
        point_pos,
        point_scale: vec![1.0; point_vol.len()],
        point_volume: point_vol,
        point_cell,
        point_stab: Vec::new(),
        point_symmetric: Vec::new(),
        point_nodes: PaddedRows::new(np, cap, settings.batch_rows, NO_INDEX)?,
        phi: PaddedRows::new(np, cap, settings.batch_rows, 0.0)?,
        grad: PaddedRows::new(np, cap, settings.batch_rows, [0.0; 3])?,
        node_slots: PaddedRows::new(0, 1, 1, NO_INDEX)?,
        fixed: vec![false; nn],
        prescribed: vec![[0.0; 3]; nn],
        lambda: 0.0,
        mu: 0.0,
        shape_volume,
        mesh_defects,
        active_cells: active.len(),
        cell_of_grid: Vec::new(),
        cell_points: Vec::new(),
        point_support: vec![support; np],
        node_dropped: Vec::new(),
        cut: super::CutSurface::default(),
        fragment_of: Vec::new(),
        fragment_cache: Vec::new(),
        max_point_support: support,
        source: Some(std::sync::Arc::new(shape.clone())),
    };
    let mut cell_of_grid = vec![NO_INDEX; dims[0] * dims[1] * dims[2]];
    for (ci, (ijk, _, _)) in active.iter().enumerate() {
        cell_of_grid[(ijk[2] * dims[1] + ijk[1]) * dims[0] + ijk[0]] = ci as u32;
    }
    model.cell_of_grid = cell_of_grid;
    let mut cell_points = vec![0u32; active.len() + 1];
    for &c in &model.point_cell {
        cell_points[c as usize + 1] += 1;
    }
    for c in 0..active.len() {
        cell_points[c + 1] += cell_points[c];
    }
    model.cell_points = cell_points;

    // --- MLS rows, in parallel, each row independent. ---
    type Row = (Vec<u32>, Vec<f64>, Vec<[f64; 3]>);
    let computed: Vec<Result<Row>> = (0..np)
        .into_par_iter()
        .map(|p| {
            let x = model.point_pos[p];
            let nodes = model.support_nodes(x);
            if nodes.len() > cap {
                return Err(EfgError::RowOverflow { row: p, needed: nodes.len(), capacity: cap });
            }
            let pos: Vec<[f64; 3]> = nodes.iter().map(|&n| model.node_rest[n as usize]).collect();
            let mut phi = vec![0.0; nodes.len()];
            let mut grad = vec![[0.0; 3]; nodes.len()];
            shape_functions(x, &pos, support, settings.weight, settings.max_condition, &mut phi, &mut grad)
                .map_err(|e| EfgError::SingularMoment { point: p, reason: e.to_string() })?;
            Ok((nodes, phi, grad))
        })
        .collect();
    let mut rows: Vec<Row> = computed.into_iter().collect::<Result<_>>()?;
    // Drop nodes no integration point sees (a jittered corner past every point's support):
    // they would carry no mass and no stiffness. Re-indexing is monotone, so rows stay sorted.
    let mut used = vec![false; nn];
    for (nodes, _, _) in &rows {
        for &n in nodes {
            used[n as usize] = true;
        }
    }
    let nn = if used.iter().all(|u| *u) {
        nn
    } else {
        let mut remap = vec![NO_INDEX; nn];
        let mut kept = Vec::new();
        for (i, u) in used.iter().enumerate() {
            if *u {
                remap[i] = kept.len() as u32;
                kept.push(model.node_rest[i]);
            }
        }
        for v in model.vertex_node.iter_mut().filter(|v| **v != NO_INDEX) {
            *v = remap[*v as usize];
        }
        for (nodes, _, _) in rows.iter_mut() {
            nodes.iter_mut().for_each(|n| *n = remap[*n as usize]);
        }
        model.node_rest = kept;
        model.fixed = vec![false; model.node_rest.len()];
        model.prescribed = vec![[0.0; 3]; model.node_rest.len()];
        model.node_rest.len()
    };
    for (p, (nodes, phi, grad)) in rows.into_iter().enumerate() {
        model.point_nodes.set_row(p, &nodes)?;
        model.phi.set_row(p, &phi)?;
        model.grad.set_row(p, &grad)?;
    }

    // --- Inverse adjacency: node -> flat slots, in point order. ---
    let mut counts = vec![0usize; nn];
    for p in 0..np {
        for &n in model.point_nodes.row(p) {
            counts[n as usize] += 1;
        }
    }
    let max_adj = counts.iter().copied().max().unwrap_or(0);
    let node_cap = match settings.node_row_capacity {
        Some(c) => {
            if c < max_adj {
                return Err(EfgError::RowOverflow { row: 0, needed: max_adj, capacity: c });
            }
            c
        }
        None => (max_adj + (max_adj / 2).max(8)).next_multiple_of(8),
    };
    let mut node_slots = PaddedRows::new(nn, node_cap, settings.batch_rows, NO_INDEX)?;
    for p in 0..np {
        for (slot, &n) in model.point_nodes.row(p).iter().enumerate() {
            node_slots.push(n as usize, (p * cap + slot) as u32)?;
        }
    }
    model.node_slots = node_slots;

    // --- Lumped mass: each point's rho V spread over its row in proportion to |phi| (exactly
    // the row-sum lumping where all phi >= 0, as on a regular lattice; never a negative mass, and
    // the total is rho V exactly). ---
    let mut mass = vec![0.0f64; nn];
    for p in 0..np {
        let phi = model.phi.row(p);
        let abs_sum: f64 = phi.iter().map(|v| v.abs()).sum();
        let m = material.density * model.point_volume[p];
        for (&n, &v) in model.point_nodes.row(p).iter().zip(phi) {
            mass[n as usize] += m * v.abs() / abs_sum;
        }
    }
    if let Some(i) = mass.iter().position(|m| !(*m > 0.0)) {
        return Err(EfgError::ZeroMass(i));
    }
    model.mass = mass;
    model.node_dropped = vec![false; nn];
    let (lambda, mu) = material.lame();
    model.lambda = lambda;
    model.mu = mu;
    model.point_stab = (0..np).map(|p| stabilisation(&model, p)).collect();
    model.point_symmetric = (0..np).map(|p| symmetric_row(&model, p)).collect();
    let mut model = convert::<T>(model)?;
    // Label the connected pieces once, so that cuts can check connectivity incrementally.
    let _ = model.fragments();
    Ok(model)
}

/// The hourglass penalty of point `p`: `alpha E V / h^2`, scaled by `8 / row length` so that the
/// penalty of a full row matches a cube's exact pure-bending energy at alpha = 1/6.
pub(crate) fn stabilisation<T: Real>(model: &EfgModel<T>, p: usize) -> f64 {
    let len = model.point_nodes.len(p).max(1) as f64;
    let h = model.grid.cell_size;
    let scale = model.point_scale.get(p).map_or(1.0, |s| s.to_f64());
    model.settings.hourglass_alpha() * model.material.youngs_modulus * scale * model.point_volume[p].to_f64() / (h * h)
        * 8.0
        / len
}

/// Whether point `p`'s row is the 8 corners of the cube of edge `h` centred on it, with equal
/// shape values (each to 1e-12 relative). For such a row the MLS gradient is exactly the
/// least-squares slope `grad phi_n = dx_n / (2 h^2)` (the only gradient proportional to `dx_n` that
/// reproduces linear fields), so the residual of the linear fit is orthogonal to `1` and to `dx`:
/// `S0 = sum r = 0`, `S1 = sum r dx^T = 0`, and `dx_n = 2 h^2 grad phi_n` needs no node positions.
pub(crate) fn symmetric_row<T: Real>(model: &EfgModel<T>, p: usize) -> bool {
    let nodes = model.point_nodes.row(p);
    if nodes.len() != 8 || model.point_stab[p] <= T::ZERO {
        return false;
    }
    let x = cast3::<T, f64>(model.point_pos[p]);
    let h = model.grid.cell_size;
    let h2 = h * h;
    // f64 models are checked to 1e-12; f32 ones to what their storage holds.
    let tol = if std::mem::size_of::<T>() == 4 { 1e-6 } else { 1e-12 };
    let mut s1 = [0.0; 3];
    let mut s2 = [[0.0; 3]; 3];
    for &n in nodes {
        let xn = cast3::<T, f64>(model.node_rest[n as usize]);
        let d = [xn[0] - x[0], xn[1] - x[1], xn[2] - x[2]];
        if (0..3).any(|a| (d[a].abs() - 0.5 * h).abs() > tol * h) {
            return false;
        }
        for a in 0..3 {
            s1[a] += d[a];
            for b in 0..3 {
                s2[a][b] += d[a] * d[b];
            }
        }
    }
    // the cube's corners: sum dx = 0, sum dx dx^T = 2 h^2 I, all phi = 1/8
    s1.iter().all(|v| v.abs() <= tol * h)
        && (0..3).all(|a| (0..3).all(|b| (s2[a][b] - if a == b { 2.0 * h2 } else { 0.0 }).abs() <= tol * h2))
        && model.phi.row(p).iter().all(|v| (v.to_f64() - 0.125).abs() <= tol)
}

fn convert_rows<T: Real>(r: PaddedRows<f64>) -> Result<PaddedRows<T>> {
    let mut out = PaddedRows::new(r.rows(), r.capacity(), r.batch_rows(), T::ZERO)?;
    for i in 0..r.rows() {
        let row: Vec<T> = r.row(i).iter().map(|v| T::from_f64(*v)).collect();
        out.set_row(i, &row)?;
    }
    Ok(out)
}

fn convert_rows3<T: Real>(r: PaddedRows<[f64; 3]>) -> Result<PaddedRows<[T; 3]>> {
    let mut out = PaddedRows::new(r.rows(), r.capacity(), r.batch_rows(), [T::ZERO; 3])?;
    for i in 0..r.rows() {
        let row: Vec<[T; 3]> = r.row(i).iter().map(|v| cast3(*v)).collect();
        out.set_row(i, &row)?;
    }
    Ok(out)
}

fn convert<T: Real>(m: EfgModel<f64>) -> Result<EfgModel<T>> {
    Ok(EfgModel {
        material: m.material,
        settings: m.settings,
        grid: m.grid,
        support: m.support,
        node_rest: m.node_rest.iter().map(|p| cast3(*p)).collect(),
        vertex_node: m.vertex_node,
        mass: m.mass.iter().map(|v| T::from_f64(*v)).collect(),
        point_pos: m.point_pos.iter().map(|p| cast3(*p)).collect(),
        point_volume: m.point_volume.iter().map(|v| T::from_f64(*v)).collect(),
        point_scale: m.point_scale.iter().map(|v| T::from_f64(*v)).collect(),
        point_cell: m.point_cell,
        point_stab: m.point_stab.iter().map(|v| T::from_f64(*v)).collect(),
        point_symmetric: m.point_symmetric,
        point_nodes: m.point_nodes,
        phi: convert_rows(m.phi)?,
        grad: convert_rows3(m.grad)?,
        node_slots: m.node_slots,
        fixed: m.fixed,
        prescribed: m.prescribed.iter().map(|p| cast3(*p)).collect(),
        lambda: T::from_f64(m.lambda),
        mu: T::from_f64(m.mu),
        shape_volume: m.shape_volume,
        mesh_defects: m.mesh_defects,
        active_cells: m.active_cells,
        cell_of_grid: m.cell_of_grid,
        cell_points: m.cell_points,
        point_support: m.point_support.iter().map(|v| T::from_f64(*v)).collect(),
        node_dropped: m.node_dropped,
        cut: m.cut,
        fragment_of: m.fragment_of,
        fragment_cache: m.fragment_cache,
        max_point_support: m.max_point_support,
        source: m.source,
    })
}
