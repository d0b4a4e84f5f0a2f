//! Patch test: a linear displacement field imposed on the boundary nodes of a box must be
//! reproduced by the interior nodes.
//!
//! Boundary condition: the nodal parameters of the surface-layer nodes are fixed to the linear
//! field (exact for a linear field, since MLS reproduces linear functions).
//!
//! One point on a regular lattice: every row is the 8 symmetric corners of its cell, so the
//! integration constraint `sum_e V_e grad phi_I(x_e) = 0` holds exactly for interior nodes and the
//! interior error is round-off plus the CG tolerance (1e-13): asserted below 1e-9 of the field.
//!
//! Everywhere else the quadrature does not integrate the rational MLS derivatives exactly and the
//! patch test fails by an amount that depends on the quadrature (Chen et al. 2001): Gauss 2x2x2
//! on the regular lattice (rows of ~17 nodes whose supports do not align with the cells), and
//! both rules on a lattice jittered by 20% of a cell. Those errors are recorded (printed, and in
//! the issue note) and bounded only loosely, as regression guards: 1e-3 for Gauss on the regular
//! lattice, 0.2 jittered (measured: 2.9e-5; jittered 8.4e-2 one point, 4.2e-2 Gauss).

use bevy_efg::prelude::*;

fn linear_field(p: [f64; 3]) -> [f64; 3] {
    [
        1e-3 + 2e-2 * p[0] - 1e-2 * p[1] + 3e-3 * p[2],
        -2e-3 + 1e-2 * p[0] + 3e-2 * p[1] - 2e-2 * p[2],
        5e-4 - 4e-3 * p[0] + 2e-2 * p[1] + 1e-2 * p[2],
    ]
}

fn patch_error(q: Quadrature, jitter: f64) -> f64 {
    let h = 0.25;
    let shape = Shape::Cuboid { min: [0.0; 3], max: [1.0; 3] };
    let settings = BuildSettings::new(h).quadrature(q).jitter(jitter, 5);
    let mut m = EfgModel::<f64>::build(&shape, Material::new(1e4, 0.3, 1000.0), &settings).unwrap();
    let on_surface = |p: [f64; 3]| p.iter().any(|&c| c < 0.3 * h || c > 1.0 - 0.3 * h);
    for i in m.nodes_where(on_surface) {
        let p = m.node_positions()[i];
        m.prescribe(i, linear_field(p)).unwrap();
    }
    let interior = m.nodes_where(|p| !on_surface(p));
    assert!(interior.len() >= 27, "a 4^3 box has 27 interior nodes");
    let mut body = EfgBody::new(m, SolverSettings::default()).unwrap();
    let s = body.solve_static(10_000, 1e-13).unwrap();
    assert!(s.converged);
    let u = body.displacements();
    let mut worst: f64 = 0.0;
    for &i in &interior {
        let ex = linear_field(body.model().node_positions()[i]);
        for a in 0..3 {
            worst = worst.max((u[i][a] - ex[a]).abs());
        }
    }
    worst / 0.05 // relative to the field's magnitude (~5e-2 over the unit box)
}

/// Regular lattice: one point reproduces the field to round-off; Gauss is recorded.
#[test]
fn patch_test_regular_lattice() {
    let e1 = patch_error(Quadrature::OnePoint, 0.0);
    let e8 = patch_error(Quadrature::Gauss2, 0.0);
    println!("regular lattice: one point {e1:.2e}, gauss 2x2x2 {e8:.2e}");
    assert!(e1 < 1e-9, "one point: {e1:e}");
    assert!(e8 < 1e-3, "gauss: {e8:e}");
}

/// Jittered lattice (nodes moved by up to 20% of a cell): error recorded per quadrature.
#[test]
fn patch_test_jittered_records_quadrature_error() {
    for q in [Quadrature::OnePoint, Quadrature::Gauss2] {
        let e = patch_error(q, 0.2);
        println!("jittered {q:?}: relative interior error {e:.2e}");
        assert!(e.is_finite() && e < 0.2, "{q:?}: {e:e}");
    }
}
