//! The clamped beam of rapier's soft-body bench (L = 2, 0.2 x 0.2, E = 1.2e7, nu = 0, 8 kg)
//! sagging under its own weight, against Euler-Bernoulli plus the shear term
//! (`q L^4/(8EI) + q L^2/(2 kappa G A)`, kappa = 5/6: 0.049442 m).
//!
//! Tolerance 2%: beam theory itself neglects the clamp's local 3D effect and the section's
//! warping, which for this slenderness (L/D = 10) are below 1%; the rest is discretisation error
//! at 4 cells through the depth.

mod common;
use bevy_efg::prelude::*;
use common::*;

fn tip(body: &EfgBody<f64>) -> f64 {
    -body.model().interpolate(body.displacements(), [2.0, 0.1, 0.1]).unwrap()[1]
}

/// Static deflection at h = 0.05 (640 cells) and h = 0.025 (5120 cells).
#[test]
fn static_sag_matches_beam_theory() {
    let reference = sag_beam_reference();
    for h in [0.05, 0.025] {
        let mut body = EfgBody::new(sag_beam_model(h, Quadrature::OnePoint), SolverSettings::default()).unwrap();
        body.set_gravity([0.0, -9.81, 0.0]).unwrap();
        let s = body.solve_static(20_000, 1e-11).unwrap();
        let d = tip(&body);
        println!(
            "h = {h}: {} cells, tip {d:.5} m vs {reference:.5} m ({:+.3}%)",
            body.model().cell_count(),
            (d / reference - 1.0) * 100.0
        );
        assert!(s.converged);
        assert!((d / reference - 1.0).abs() < 0.02, "tip {d}");
    }
}

/// The dynamic implicit step at 60 Hz with damping comes to rest at the static deflection: after
/// 5 s the tip is within 2% of beam theory and its velocity has died out.
#[test]
fn dynamic_sag_comes_to_rest() {
    let mut model = sag_beam_model(0.05, Quadrature::OnePoint);
    model = {
        let mat = model.material().with_damping(4.0, 0.0);
        let shape = Shape::Cuboid { min: [0.0; 3], max: [2.0, 0.2, 0.2] };
        let mut m = EfgModel::<f64>::build(&shape, mat, model.settings()).unwrap();
        m.fix_nodes_where(|p| p[0] < 1e-9);
        m
    };
    let mut body = EfgBody::new(model, SolverSettings::default().relative_tolerance(1e-6).max_iterations(500)).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    for _ in 0..300 {
        body.step(1.0 / 60.0).unwrap();
    }
    let d = tip(&body);
    let vmax = body.velocities().iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
    println!("after 5 s: tip {d:.5} m, max |v| {vmax:.2e} m/s");
    assert!((d / sag_beam_reference() - 1.0).abs() < 0.02);
    assert!(vmax < 1e-3);
}
