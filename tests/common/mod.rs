//! Shared set-ups of the accuracy tests: the Timoshenko cantilever and rapier's sagging beam.
#![allow(dead_code)]

use bevy_efg::prelude::*;

/// Timoshenko cantilever constants (REFERENCES.md): L = 48, D = 12, P = 1000, E = 3e7, nu = 0.
pub const L: f64 = 48.0;
/// Depth.
pub const D: f64 = 12.0;
/// Load per unit thickness.
pub const P: f64 = 1000.0;
/// Young's modulus.
pub const E: f64 = 3.0e7;
/// Second moment of area per unit thickness.
pub const I: f64 = D * D * D / 12.0;

/// The exact displacement field (nu = 0 makes it exact in 3D with free side faces).
pub fn exact(x: f64, y: f64, nu: f64) -> [f64; 3] {
    let c = P / (6.0 * E * I);
    let ux = -c * y * ((6.0 * L - 3.0 * x) * x + (2.0 + nu) * (y * y - D * D / 4.0));
    let uy = c * (3.0 * nu * y * y * (L - x) + (4.0 + 5.0 * nu) * D * D * x / 4.0 + (3.0 * L - x) * x * x);
    [ux, uy, 0.0]
}

/// Result of one cantilever solve.
#[derive(Debug, Clone, Copy)]
pub struct CantileverResult {
    /// Cells in the model.
    pub cells: usize,
    /// Nodes.
    pub nodes: usize,
    /// Tip deflection u_y(L, 0).
    pub tip: f64,
    /// Relative L2 error of the displacement over the integration points.
    pub l2: f64,
    /// CG iterations of the static solve.
    pub iterations: usize,
}

/// Solves the cantilever at cell size `h` (thickness `thickness`) with exact displacements
/// imposed on the nodes of x = 0 and the parabolic shear traction (from the exact stress,
/// `t_y = P/(2I) (D^2/4 - y^2)`) integrated with 3x3 Gauss points per face patch at x = L.
pub fn cantilever(h: f64, thickness: f64, quadrature: Quadrature) -> CantileverResult {
    let shape = Shape::Cuboid { min: [0.0, -D / 2.0, 0.0], max: [L, D / 2.0, thickness] };
    let settings = BuildSettings::new(h).quadrature(quadrature);
    let mut model = EfgModel::<f64>::build(&shape, Material::new(E, 0.0, 1.0), &settings).expect("build");
    for i in model.nodes_where(|p| p[0].abs() < 1e-9) {
        let p = model.node_positions()[i];
        model.prescribe(i, exact(p[0], p[1], 0.0)).unwrap();
    }
    let mut forces = vec![[0.0; 3]; model.node_count()];
    let g = [-(0.6f64).sqrt(), 0.0, (0.6f64).sqrt()];
    let w = [5.0 / 9.0, 8.0 / 9.0, 5.0 / 9.0];
    let (ny, nz) = ((D / h).round() as usize, (thickness / h).round() as usize);
    for j in 0..ny {
        for k in 0..nz {
            for a in 0..3 {
                for b in 0..3 {
                    let y = -D / 2.0 + (j as f64 + 0.5 + 0.5 * g[a]) * h;
                    let z = (k as f64 + 0.5 + 0.5 * g[b]) * h;
                    let ty = P / (2.0 * I) * (D * D / 4.0 - y * y);
                    let wt = w[a] * w[b] * h * h / 4.0;
                    model.distribute_point_force([L, y, z], [0.0, ty * wt, 0.0], &mut forces).unwrap();
                }
            }
        }
    }
    let cells = model.cell_count();
    let nodes = model.node_count();
    let mut body = EfgBody::new(model, SolverSettings::default()).unwrap();
    body.external_forces_mut().copy_from_slice(&forces);
    let stats = body.solve_static(50_000, 1e-11).expect("static solve");
    assert!(stats.converged, "static solve did not converge: {stats:?}");
    let m = body.model();
    let u = body.displacements();
    let tip = m.interpolate(u, [L, 0.0, thickness / 2.0]).unwrap()[1];
    let (mut num, mut den) = (0.0, 0.0);
    for p in 0..m.point_count() {
        let x = m.point_positions()[p];
        let ex = exact(x[0], x[1], 0.0);
        let mut uh = [0.0; 3];
        for (&n, &phi) in m.point_nodes().row(p).iter().zip(m.shape_values().row(p)) {
            for a in 0..3 {
                uh[a] += phi * u[n as usize][a];
            }
        }
        let v = m.point_volumes()[p];
        num += v * (0..3).map(|a| (uh[a] - ex[a]).powi(2)).sum::<f64>();
        den += v * (0..3).map(|a| ex[a].powi(2)).sum::<f64>();
    }
    CantileverResult { cells, nodes, tip, l2: (num / den).sqrt(), iterations: stats.iterations }
}

/// Least-squares slope of `log y` against `log x`.
pub fn fitted_rate(x: &[f64], y: &[f64]) -> f64 {
    let lx: Vec<f64> = x.iter().map(|v| v.ln()).collect();
    let ly: Vec<f64> = y.iter().map(|v| v.ln()).collect();
    let n = lx.len() as f64;
    let (mx, my) = (lx.iter().sum::<f64>() / n, ly.iter().sum::<f64>() / n);
    let sxy: f64 = lx.iter().zip(&ly).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = lx.iter().map(|a| (a - mx).powi(2)).sum();
    sxy / sxx
}

/// rapier's soft-body bench beam: L = 2, 0.2 x 0.2, E = 1.2e7, nu = 0, 8 kg (rho = 100).
pub fn sag_beam_model(h: f64, quadrature: Quadrature) -> EfgModel<f64> {
    let shape = Shape::Cuboid { min: [0.0, 0.0, 0.0], max: [2.0, 0.2, 0.2] };
    let mut m =
        EfgModel::<f64>::build(&shape, Material::new(1.2e7, 0.0, 100.0), &BuildSettings::new(h).quadrature(quadrature))
            .expect("build");
    m.fix_nodes_where(|p| p[0] < 1e-9);
    m
}

/// Euler-Bernoulli plus shear deflection of the sag beam: `q L^4/(8EI) + q L^2/(2 kappa G A)`.
pub fn sag_beam_reference() -> f64 {
    let (l, a, e) = (2.0f64, 0.04f64, 1.2e7f64);
    let i = 0.2f64.powi(4) / 12.0;
    let q = 100.0 * 9.81 * a;
    let g = e / 2.0;
    q * l.powi(4) / (8.0 * e * i) + q * l * l / (2.0 * 5.0 / 6.0 * g * a)
}
