//! Conservation and frame invariants: momentum of a free body, rigid rotation under the
//! corotational and linear models, and independence from the thread count.

use bevy_efg::prelude::*;

fn free_block<T: Real>(model: ElasticModel, threads: usize, iterations: usize) -> EfgBody<T> {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.05, minor: 0.02 };
    let m = EfgModel::<T>::build(&shape, Material::new(2e4, 0.45, 1000.0), &BuildSettings::new(0.008)).unwrap();
    let settings = SolverSettings::default()
        .max_iterations(iterations)
        .relative_tolerance(1e-12)
        .elastic_model(model)
        .threads(threads);
    let mut body = EfgBody::new(m, settings).unwrap();
    let v: Vec<[T; 3]> = body
        .model()
        .node_positions()
        .iter()
        .map(|p| [p[1] * T::from_f64(30.0), -p[0] * T::from_f64(20.0), (p[0] * p[2]) * T::from_f64(300.0)])
        .collect();
    body.set_velocities(&v).unwrap();
    body
}

/// Sets the displacements of a rigid rotation by `deg` degrees about z.
fn rotate_rigidly(body: &mut EfgBody<f64>, deg: f64) {
    let (s, c) = deg.to_radians().sin_cos();
    let u: Vec<[f64; 3]> = body
        .model()
        .node_positions()
        .iter()
        .map(|p| [c * p[0] - s * p[1] - p[0], s * p[0] + c * p[1] - p[1], 0.0])
        .collect();
    body.set_displacements(&u).unwrap();
}

/// A free body with no external force: because the rows of K sum to zero, one step changes the
/// momentum by exactly minus the sum of the CG residual. With CG capped at 5 iterations (far
/// from converged) the residual is large, and `|dP + sum r|` must still be round-off: below
/// 1e-10 of the momentum scale `sum m |v|` (f64 unit roundoff times the number of accumulated
/// terms). The bound `|dP| <= |sum r|` follows.
#[test]
fn momentum_change_is_the_residual_sum() {
    let mut body = free_block::<f64>(ElasticModel::Linear, 2, 5);
    let scale: f64 = body
        .velocities()
        .iter()
        .zip(body.model().masses())
        .map(|(v, m)| m * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
        .sum();
    for _ in 0..10 {
        let p0 = body.momentum();
        let s = body.step(1.0 / 60.0).unwrap();
        let p1 = body.momentum();
        let mut gap: f64 = 0.0;
        let (mut dp2, mut r2) = (0.0, 0.0);
        for a in 0..3 {
            let dp = p1[a] - p0[a];
            gap = gap.max((dp + s.residual_sum[a]).abs());
            dp2 += dp * dp;
            r2 += s.residual_sum[a] * s.residual_sum[a];
        }
        assert!(!s.converged);
        assert!(gap <= 1e-10 * scale, "dP + sum r = {gap:e} (scale {scale:e})");
        assert!(dp2.sqrt() <= r2.sqrt() + 1e-10 * scale);
    }
}

/// Under a rigid rotation of 30 degrees the corotational model produces no internal force (to
/// 1e-9 of the linear model's force, f64 round-off of the polar decomposition), while the linear
/// model's spurious force is large.
#[test]
fn corotational_rotation_is_force_free() {
    for deg in [5.0f64, 30.0, 90.0] {
        let mut norms = Vec::new();
        for model in [ElasticModel::Linear, ElasticModel::Corotational] {
            let mut body = free_block::<f64>(model, 2, 10);
            rotate_rigidly(&mut body, deg);
            let f = body.elastic_forces();
            norms.push(f.iter().flatten().map(|v| v * v).sum::<f64>().sqrt());
        }
        println!("{deg} deg: |f| linear {:.3e}, corotational {:.3e}", norms[0], norms[1]);
        assert!(norms[0] > 1e-3);
        assert!(norms[1] <= 1e-9 * norms[0], "{norms:?}");
    }
}

/// The linear model's spurious strain energy under a rigid rotation: `1 - cos(theta)` of stretch
/// in the rotation plane (REFERENCES.md: 0.4% at 5 degrees, 13.4% at 30): the energy ratio of 30
/// to 5 degrees is `((1 - cos 30)/(1 - cos 5))^2` to 1e-6 (the field is exactly linear, so the
/// discretisation reproduces it exactly).
#[test]
fn linear_rotation_energy_scales_as_one_minus_cos() {
    let energy = |deg: f64| {
        let mut body = free_block::<f64>(ElasticModel::Linear, 2, 10);
        body.set_velocities(&vec![[0.0; 3]; body.model().node_count()]).unwrap();
        rotate_rigidly(&mut body, deg);
        body.energy().elastic
    };
    let ratio = energy(30.0) / energy(5.0);
    let expect = ((1.0 - 30f64.to_radians().cos()) / (1.0 - 5f64.to_radians().cos())).powi(2);
    assert!((ratio / expect - 1.0).abs() < 1e-6, "{ratio} vs {expect}");
}

fn run<T: Real>(threads: usize, model: ElasticModel) -> Vec<[T; 3]> {
    let mut body = free_block::<T>(model, threads, 20);
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    for _ in 0..5 {
        body.step(1.0 / 60.0).unwrap();
    }
    body.displacements().to_vec()
}

/// The same steps on 1 and 2 threads give bit-identical displacements, in f32 and f64, linear and
/// corotational: forces are gathered per node in a fixed order and dot products are summed over
/// fixed chunks.
#[test]
fn results_do_not_depend_on_thread_count() {
    for model in [ElasticModel::Linear, ElasticModel::Corotational] {
        assert_eq!(run::<f64>(1, model), run::<f64>(2, model), "{model:?} f64");
        assert_eq!(run::<f32>(1, model), run::<f32>(2, model), "{model:?} f32");
    }
}

/// f32 and f64 run the same algorithm: after 5 steps their displacements agree to 1e-3 of the
/// largest displacement (f32 roundoff amplified by the CG's ~20 iterations and kappa ~ 1e2).
#[test]
fn f32_tracks_f64() {
    let a = run::<f64>(2, ElasticModel::Linear);
    let b = run::<f32>(2, ElasticModel::Linear);
    let umax = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = a.iter().zip(&b).flat_map(|(x, y)| (0..3).map(move |k| (x[k] - y[k] as f64).abs())).fold(0.0, f64::max);
    println!("max |u| {umax:.3e}, max |u64 - u32| {diff:.3e}");
    assert!(diff <= 1e-3 * umax);
}

/// Invariant: with `exact_momentum`, a free body's momentum change over a step is exactly the
/// impulse of gravity (less the mass damping's share), however few CG iterations it is given:
/// after 30 steps capped at 2 iterations the momentum matches the exact recursion
/// `p' = (p + dt M g) / (1 + dt alpha)` to 1e-9 relative (f64 round-off over 30 steps). Without
/// it, the same capped solve falls short (asserted, so the test shows what the option fixes);
/// solved to the default tolerance instead, it needs no correction (within 1e-3).
#[test]
fn exact_momentum_makes_a_capped_solve_fall_at_the_right_rate() {
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.05 };
    let mat = Material::soft_tissue();
    let run = |exact: bool, cap: usize| {
        let m = EfgModel::<f64>::build(&shape, mat, &BuildSettings::new(0.01)).unwrap();
        let total = m.total_mass();
        let s = SolverSettings::default().max_iterations(cap).exact_momentum(exact);
        let mut b = EfgBody::new(m, s).unwrap();
        b.set_gravity([0.0, -9.81, 0.0]).unwrap();
        // a squeezed start, so that the elastic forces are far from zero (they sum to zero)
        let u: Vec<[f64; 3]> = b.model().node_positions().iter().map(|p| [-0.2 * p[0], 0.1 * p[1], 0.0]).collect();
        b.set_displacements(&u).unwrap();
        let dt = 1.0 / 60.0;
        let mut p = 0.0;
        for _ in 0..30 {
            b.step(dt).unwrap();
            p = (p + dt * total * -9.81) / (1.0 + dt * mat.mass_damping);
        }
        (b.momentum()[1], p)
    };
    let (got, want) = run(true, 2);
    println!("exact momentum: {got:.9e} against {want:.9e}");
    assert!((got / want - 1.0).abs() < 1e-9, "{got} vs {want}");
    let (short, _) = run(false, 2);
    println!("without: {short:.6e} ({:.1}% of the exact)", 100.0 * short / want);
    assert!((short / want - 1.0).abs() > 1e-3, "the capped solve alone was already exact: {short}");
    let (converged, _) = run(false, 200);
    let off = converged / want - 1.0;
    println!("converged to 1e-3, without: {converged:.9e} ({off:+.2e} off the exact)");
    // a converged solve needs no correction: what is left is the residual's share of the
    // impulse, below the tolerance (the question the multigrid issue asked of exact_momentum)
    assert!(off.abs() < 1e-3, "{converged} vs {want}");
}

/// Invariant: stiffness regions. Scaling every point's stiffness by 2 scales K by exactly 2, so
/// the static sag under the same load halves (to 1e-9: the static solve's tolerance); a stiff
/// region (a 10x core, a tumour) sags less than the uniform body and more than the 10x one.
#[test]
fn stiffness_regions_scale_k() {
    let shape = Shape::Cuboid { min: [0.0, -0.01, -0.01], max: [0.1, 0.01, 0.01] };
    let sag = |scale: &dyn Fn(&mut EfgModel<f64>)| {
        let mut m =
            EfgModel::<f64>::build(&shape, Material::new(1e5, 0.3, 1000.0), &BuildSettings::new(0.005)).unwrap();
        m.fix_nodes_where(|p| p[0] < 1e-9);
        scale(&mut m);
        let mut b = EfgBody::new(m, SolverSettings::default()).unwrap();
        b.set_gravity([0.0, -9.81, 0.0]).unwrap();
        b.solve_static(20_000, 1e-12).unwrap();
        -b.model().interpolate(b.displacements(), [0.1, 0.0, 0.0]).unwrap()[1]
    };
    let base = sag(&|_| {});
    let double = sag(&|m| {
        assert_eq!(m.scale_stiffness_where(|_| true, 2.0).unwrap(), m.point_count());
    });
    let ten = sag(&|m| {
        m.scale_stiffness_where(|_| true, 10.0).unwrap();
    });
    let core = sag(&|m| {
        m.scale_stiffness_where(|p| p[0] < 0.05, 10.0).unwrap();
    });
    println!("tip sag: uniform {base:.4e}, 2x {double:.4e}, stiff root half {core:.4e}, 10x {ten:.4e}");
    assert!((double * 2.0 / base - 1.0).abs() < 1e-9, "{double} vs {base}");
    assert!(core < base && core > ten);
    let mut m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.005)).unwrap();
    assert!(m.scale_stiffness_where(|_| true, f64::NAN).is_err());
    assert!(m.scale_stiffness_where(|_| true, 0.0).is_err());
}
