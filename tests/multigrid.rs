//! The multigrid preconditioner (CPU): a converged step equals Jacobi's converged step, its
//! iteration count barely grows when the cell size halves (Jacobi's grows about as 1/h), and it
//! survives cuts.

use bevy_efg::prelude::*;
use glam::DVec3;

/// A clamped soft-tissue cantilever, 0.2 x 0.04 x 0.04 m, at cell size `h`.
fn beam_shape() -> Shape {
    Shape::Cuboid { min: [0.0, -0.02, -0.02], max: [0.2, 0.02, 0.02] }
}

fn beam(h: f64, multigrid: bool, tol: f64) -> EfgBody<f64> {
    let mut model = EfgModel::<f64>::build(&beam_shape(), Material::soft_tissue(), &BuildSettings::new(h)).unwrap();
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let pre = if multigrid { Preconditioner::Multigrid } else { Preconditioner::Jacobi };
    let settings = SolverSettings::default().max_iterations(5000).relative_tolerance(tol).preconditioner(pre);
    let mut body = EfgBody::new(model, settings).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    assert_eq!(body.multigrid_levels().is_some_and(|l| !l.is_empty()), multigrid);
    body
}

/// Iterations of the second dynamic step (1/60 s) to a relative residual of `tol`.
fn iterations(h: f64, multigrid: bool, tol: f64) -> usize {
    let mut b = beam(h, multigrid, tol);
    b.step(1.0 / 60.0).unwrap();
    let s = b.step(1.0 / 60.0).unwrap();
    assert!(s.converged, "h = {h}, multigrid {multigrid}: {s:?}");
    s.iterations
}

/// Invariant: with multigrid, the iterations to 1e-6 at h and h/2 differ by at most 3 (the
/// issue's bound: a multilevel method's count does not grow with resolution), while Jacobi's
/// grow by more than 3 (so the bound discriminates).
#[test]
fn iterations_do_not_grow_with_resolution() {
    let (h, tol) = (0.01, 1e-6);
    let (m1, m2) = (iterations(h, true, tol), iterations(h / 2.0, true, tol));
    let (j1, j2) = (iterations(h, false, tol), iterations(h / 2.0, false, tol));
    println!("to 1e-6: multigrid {m1} -> {m2}, Jacobi {j1} -> {j2} (h = {h} -> {})", h / 2.0);
    assert!(m2 <= m1 + 3, "multigrid {m1} -> {m2}");
    assert!(j2 > j1 + 3, "Jacobi {j1} -> {j2}: the control should grow");
    assert!(m2 < j2);
}

/// Invariant: multigrid only changes how CG gets there: both preconditioners converged to 1e-8
/// give the same displacements after 5 steps, to 1e-6 of the largest (the residual tolerance
/// bounds the difference of the solutions by about cond(A) tol, far below this here).
#[test]
fn a_converged_step_equals_jacobis() {
    let (mut a, mut b) = (beam(0.01, false, 1e-8), beam(0.01, true, 1e-8));
    for _ in 0..5 {
        a.step(1.0 / 60.0).unwrap();
        b.step(1.0 / 60.0).unwrap();
    }
    let big = a.displacements().iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = a
        .displacements()
        .iter()
        .flatten()
        .zip(b.displacements().iter().flatten())
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    println!("largest displacement {big:.3e}, difference {diff:.3e}");
    assert!(big > 1e-4);
    assert!(diff <= 1e-6 * big, "{diff} vs {big}");
}

/// Invariant: cuts reach every level: after strokes through the beam (one severing it, one
/// partial), the multigrid steps converge (to 1e-7, CG never breaking down) to what Jacobi's
/// converged steps give for the same cuts: displacements within 1e-5 of the largest (the
/// severed tip has fallen ~0.7 m by then; the tolerance bounds the difference of two solves
/// converged to 1e-7 over 20 steps).
#[test]
fn multigrid_survives_cuts() {
    let mut bodies = [beam(0.01, false, 1e-7), beam(0.01, true, 1e-7)];
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.05), DVec3::new(0.0, 0.0, 0.05)).unwrap();
    let mut its = [Vec::new(), Vec::new()];
    for (k, b) in bodies.iter_mut().enumerate() {
        for _ in 0..3 {
            its[k].push(b.step(1.0 / 60.0).unwrap().iterations);
        }
        for (x, y_end) in [(0.1234, -0.05), (0.0567, 0.0)] {
            let from = Pose::from_translation(DVec3::new(x, 0.05, 0.0));
            let to = Pose::from_translation(DVec3::new(x, y_end, 0.0));
            let r = b.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
            assert!(r.triangles_added > 0);
            for _ in 0..10 {
                let s = b.step(1.0 / 60.0).unwrap();
                assert!(s.converged, "{s:?}");
                its[k].push(s.iterations);
            }
        }
    }
    println!("iterations per step, Jacobi: {:?}", its[0]);
    println!("iterations per step, multigrid: {:?}", its[1]);
    let (a, b) = (bodies[0].displacements(), bodies[1].displacements());
    let big = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = a.iter().flatten().zip(b.iter().flatten()).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
    println!("largest displacement {big:.3} m, multigrid vs Jacobi {diff:.2e} m");
    assert!(big > 0.3, "the severed tip falls: {big}");
    assert!(diff <= 1e-5 * big, "{diff}");
}

fn auto_beam(h: f64, tol: f64) -> EfgBody<f64> {
    let mut model = EfgModel::<f64>::build(&beam_shape(), Material::soft_tissue(), &BuildSettings::new(h)).unwrap();
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let settings = SolverSettings::default().max_iterations(5000).relative_tolerance(tol);
    assert_eq!(settings.preconditioner, Preconditioner::Auto, "the default");
    let mut body = EfgBody::new(model, settings).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    body
}

/// Invariant: the automatic choice tries multigrid exactly where Jacobi needs more than
/// `AUTO_MULTIGRID_ITERATIONS` iterations (here ~200 to 1e-6 at h = 5 mm), reaches a measured
/// verdict after its trial, and every step converges whichever runs; where Jacobi converges in
/// a few iterations (a compact block on its base, 1e-3) it never builds multigrid. Which preconditioner wins
/// the trial is a timing and is not asserted (the benchmark reports it).
#[test]
fn auto_tries_multigrid_only_where_jacobi_is_slow() {
    let mut slow = auto_beam(0.005, 1e-6);
    let mut tried = false;
    for _ in 0..24 {
        let s = slow.step(1.0 / 60.0).unwrap();
        assert!(s.converged, "{s:?}");
        tried |= slow.preconditioner_in_use() == bevy_efg::PreconditionerInUse::Multigrid;
    }
    let note = slow.preconditioner_note().expect("a verdict after 8 observed and 10 trial steps");
    println!("slow body: {note}");
    assert!(tried, "multigrid was tried");
    assert!(note.contains("Jacobi") && note.contains("ms"), "{note}");

    // a compact block resting on its base: Jacobi converges in a few iterations
    let cube = Shape::Cuboid { min: [0.0; 3], max: [0.1; 3] };
    let mut model = EfgModel::<f64>::build(&cube, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    model.fix_nodes_where(|p| p[1] < 1e-9);
    let mut fast = EfgBody::new(model, SolverSettings::default()).unwrap();
    fast.set_gravity([0.0, -9.81, 0.0]).unwrap();
    let mut its = Vec::new();
    for _ in 0..24 {
        let s = fast.step(1.0 / 60.0).unwrap();
        assert!(s.converged);
        its.push(s.iterations);
        assert_eq!(fast.preconditioner_in_use(), bevy_efg::PreconditionerInUse::Jacobi);
    }
    its.sort_unstable();
    assert!(its[its.len() / 2] <= bevy_efg::AUTO_MULTIGRID_ITERATIONS, "the control: Jacobi is fast here ({its:?})");
    assert!(fast.preconditioner_note().is_none());
}

/// Bad input: multigrid asked of a body too small for a coarse level is a typed error, from
/// `EfgBody::new` and from `set_settings` (which then leaves the settings as they were).
#[test]
fn multigrid_on_a_tiny_body_is_an_error() {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.03; 3] };
    let model = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    let mg = SolverSettings::default().preconditioner(Preconditioner::Multigrid);
    assert!(matches!(EfgBody::new(model.clone(), mg), Err(EfgError::InvalidSetting(_))));
    let mut body = EfgBody::new(model, SolverSettings::default()).unwrap();
    assert!(matches!(body.set_settings(mg), Err(EfgError::InvalidSetting(_))));
    assert_eq!(body.settings().preconditioner, Preconditioner::Auto);
    body.step(1.0 / 60.0).unwrap();
}
