//! Stability exactly where methods fail: the implicit step never gains energy, for any time step,
//! stiffness and Poisson ratio up to 0.49; the explicit baseline diverges just above the critical
//! step that power iteration measures.

use bevy_efg::prelude::*;

/// A 4x4x4-cell block (h = 1 cm) clamped at x = 0, started from a smooth deformed state at rest,
/// with no gravity and no damping: the only energy is the initial elastic energy, and fixed nodes
/// held at zero displacement do no work.
fn block(e: f64, nu: f64, model: ElasticModel, max_iterations: usize, tol: f64) -> EfgBody<f64> {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.04; 3] };
    let mut m = EfgModel::<f64>::build(&shape, Material::new(e, nu, 1000.0), &BuildSettings::new(0.01)).unwrap();
    m.fix_nodes_where(|p| p[0] < 1e-9);
    let u0: Vec<[f64; 3]> = m
        .node_positions()
        .iter()
        .map(|p| {
            let s = p[0] / 0.04;
            [2e-4 * s * (7.0 * p[1] / 0.04).sin(), 1e-3 * s * s, 5e-4 * s * (5.0 * p[2] / 0.04).cos() * s]
        })
        .collect();
    let settings = SolverSettings::default()
        .max_iterations(max_iterations)
        .relative_tolerance(tol)
        .elastic_model(model)
        .threads(1);
    let mut body = EfgBody::new(m, settings).unwrap();
    body.set_displacements(&u0).unwrap();
    body
}

/// Backward Euler on a linear model: `E_{n+1} <= E_n` for every step, 1,000 steps, dt from 1e-4
/// to 1/30 s, E from 1 kPa to 1 MPa, nu 0.3 and 0.49. CG is converged to 1e-10 relative (cap 2000,
/// far above the ~400 DOFs' worth it needs), so the solve error adds at most ~1e-10 of the
/// energy per step; the allowance is 1e-9 of the initial energy per step. No NaN anywhere.
#[test]
fn implicit_energy_never_grows() {
    let mut worst_ratio: f64 = 0.0;
    for &dt in &[1e-4, 1e-3, 1e-2, 1.0 / 30.0] {
        for &e in &[1e3, 1e4, 1e5, 1e6] {
            for &nu in &[0.3, 0.49] {
                let mut body = block(e, nu, ElasticModel::Linear, 2000, 1e-10);
                let e0 = body.energy().total();
                let mut prev = e0;
                for step in 0..1000 {
                    body.step(dt).unwrap_or_else(|err| panic!("dt {dt} E {e} nu {nu} step {step}: {err}"));
                    let en = body.energy().total();
                    assert!(en.is_finite(), "NaN energy at dt {dt} E {e} nu {nu} step {step}");
                    assert!(
                        en <= prev + 1e-9 * e0,
                        "energy grew at dt {dt} E {e} nu {nu} step {step}: {prev:e} -> {en:e}"
                    );
                    prev = en;
                }
                worst_ratio = worst_ratio.max(prev / e0);
                assert!(body.displacements().iter().flatten().all(|v| v.is_finite()));
            }
        }
    }
    println!("largest E_1000 / E_0 over the sweep: {worst_ratio:.3e}");
}

/// The real-time setting: CG capped at 20 iterations (not converged for the stiff cases), 1,000
/// steps at 60 Hz across the same stiffness range. The capped solve is not a descent guarantee,
/// so this checks what users rely on: the energy stays bounded by its initial value (within
/// 1e-6) and nothing becomes NaN.
#[test]
fn capped_cg_stays_bounded() {
    for &e in &[1e3, 1e4, 1e5, 1e6] {
        for &nu in &[0.3, 0.49] {
            let mut body = block(e, nu, ElasticModel::Linear, 20, 1e-3);
            let e0 = body.energy().total();
            let mut max_e: f64 = 0.0;
            for _ in 0..1000 {
                body.step(1.0 / 60.0).unwrap();
                max_e = max_e.max(body.energy().total());
            }
            println!("capped CG E {e} nu {nu}: max E / E0 = {:.3e}", max_e / e0);
            assert!(max_e.is_finite() && max_e <= e0 * (1.0 + 1e-6), "E {e} nu {nu}: {max_e:e} vs {e0:e}");
        }
    }
}

/// Corotational model: the rotations are frozen within a step, so backward Euler's guarantee is
/// approximate; over 1,000 steps at the extremes of the sweep the energy must stay within 1% of
/// its initial value at most, and decay overall.
#[test]
fn corotational_energy_is_bounded() {
    for &dt in &[1e-3, 1.0 / 30.0] {
        for &(e, nu) in &[(1e3, 0.3), (1e6, 0.49)] {
            let mut body = block(e, nu, ElasticModel::Corotational, 2000, 1e-10);
            let e0 = body.energy().total();
            let mut max_e: f64 = 0.0;
            for _ in 0..1000 {
                body.step(dt).unwrap();
                max_e = max_e.max(body.energy().total());
            }
            let end = body.energy().total();
            println!("corotational dt {dt} E {e} nu {nu}: max {:.4} E0, end {:.3e} E0", max_e / e0, end / e0);
            assert!(max_e <= 1.01 * e0 && end < e0);
        }
    }
}

/// The explicit (symplectic Euler) baseline against the critical step `dt_c = 2/sqrt(lambda_max)`
/// measured by power iteration. At 0.95 dt_c it is stable: symplectic Euler conserves a modified
/// energy, so the true energy oscillates (near the limit by up to `1/(1 - (omega dt/2)^2)` ~ 10x)
/// but does not grow: its maximum over steps 2000-3000 is within 10% of its maximum over steps
/// 0-1000. At 1.05 dt_c the top mode is amplified ~1.9x per step: the energy passes 1e6 x within
/// 3,000 steps. The measured dt_c is printed beside the estimate h / c.
#[test]
fn explicit_diverges_just_above_critical_step() {
    for &(e, nu) in &[(3e3, 0.45), (1e4, 0.49), (1e5, 0.45)] {
        let mut probe = block(e, nu, ElasticModel::Linear, 10, 1e-3);
        let dt_c = probe.critical_time_step(20_000);
        let c = Material::new(e, nu, 1000.0).wave_speed();
        println!("E {e} nu {nu}: dt_c = {:.4} ms (h/c = {:.4} ms)", dt_c * 1e3, 0.01 / c * 1e3);
        assert!(dt_c.is_finite() && dt_c > 0.0);
        for (factor, stable) in [(0.95, true), (1.05, false)] {
            let mut body = block(e, nu, ElasticModel::Linear, 10, 1e-3);
            let e0 = body.energy().total();
            let (mut early, mut late, mut max_ratio) = (0.0f64, 0.0f64, 0.0f64);
            for step in 0..3000 {
                body.step_explicit(factor * dt_c).unwrap();
                let r = body.energy().total() / e0;
                let r = if r.is_finite() { r } else { f64::INFINITY };
                max_ratio = max_ratio.max(r);
                if step < 1000 {
                    early = early.max(r);
                } else if step >= 2000 {
                    late = late.max(r);
                }
                if max_ratio > 1e6 {
                    break;
                }
            }
            println!(
                "  explicit at {factor} dt_c: max E/E0 = {max_ratio:.3e} (steps 0-1000 {early:.3}, 2000-3000 {late:.3})"
            );
            if stable {
                assert!(late <= 1.1 * early && max_ratio < 100.0, "explicit at {factor} dt_c grew: {early} -> {late}");
            } else {
                assert!(max_ratio > 1e6, "explicit at {factor} dt_c only reached {max_ratio}");
            }
        }
    }
}
