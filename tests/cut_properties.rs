//! Property test over random bodies and 1,000 random cut sequences: no panic, no NaN, no row
//! overflow, no singular or ill-conditioned moment matrix in use, a consistent inverse
//! adjacency, results identical on 1 and 2 threads, and a render surface that stays closed and
//! consistently oriented however the cuts split it.

use bevy_efg::prelude::*;
use glam::{DQuat, DVec3};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Cases, and cases in which the strokes severed at least one connection (printed, and asserted
/// below: a property test whose strokes all missed would prove nothing).
static CASES: AtomicUsize = AtomicUsize::new(0);
static CUTTING: AtomicUsize = AtomicUsize::new(0);
static SPLIT: AtomicUsize = AtomicUsize::new(0);
/// Cases whose render surface was checked closed and oriented after every cut, and cuts that
/// split it (added vertices).
static SURFACES: AtomicUsize = AtomicUsize::new(0);
static SURFACE_SPLITS: AtomicUsize = AtomicUsize::new(0);

/// The RNG seed: `PROPTEST_RNG_SEED` if set, else a fixed one.
fn seed() -> RngSeed {
    std::env::var("PROPTEST_RNG_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .map(RngSeed::Fixed)
        .unwrap_or(RngSeed::Fixed(0x5eed_efc0))
}

#[derive(Debug, Clone)]
struct Stroke {
    blade: Vec<[f64; 3]>,
    from: ([f64; 3], [f64; 3]),
    to: ([f64; 3], [f64; 3]),
}

fn shape_strategy() -> impl Strategy<Value = (Shape, f64)> {
    prop_oneof![
        (0.04..0.1f64, 0.02..0.05f64, 0.02..0.05f64)
            .prop_map(|(a, b, c)| (Shape::Cuboid { min: [0.0; 3], max: [a, b, c] }, 0.01)),
        (0.025..0.05f64).prop_map(|r| (Shape::Sphere { center: [0.03, 0.02, 0.02], radius: r }, 0.01)),
        (0.035..0.05f64, 0.012..0.02f64)
            .prop_map(|(big, small)| (Shape::Torus { center: [0.0; 3], major: big, minor: small }, 0.008)),
    ]
}

fn stroke_strategy() -> impl Strategy<Value = Stroke> {
    let p = || prop::array::uniform3(-0.08..0.12f64);
    let rot = || prop::array::uniform3(-1.5..1.5f64);
    (prop::collection::vec(prop::array::uniform3(-0.06..0.06f64), 2..4), p(), rot(), p(), rot())
        .prop_map(|(blade, t0, r0, t1, r1)| Stroke { blade, from: (t0, r0), to: (t1, r1) })
}

fn pose(t: [f64; 3], r: [f64; 3]) -> Pose {
    Pose::new(DVec3::from(t), DQuat::from_scaled_axis(DVec3::from(r)))
}

fn run(
    shape: &Shape,
    h: f64,
    strokes: &[Stroke],
    threads: usize,
    quadrature: Quadrature,
) -> Result<Outcome, TestCaseError> {
    run_with(shape, BuildSettings::new(h).quadrature(quadrature), strokes, threads)
}

/// The final displacements, and whether the strokes cut and split the body.
#[derive(Debug, PartialEq)]
struct Outcome {
    u: Vec<[f64; 3]>,
    cut: bool,
    split: bool,
}

fn run_with(
    shape: &Shape,
    settings: BuildSettings,
    strokes: &[Stroke],
    threads: usize,
) -> Result<Outcome, TestCaseError> {
    let quadrature = settings.quadrature;
    let m = EfgModel::<f64>::build(shape, Material::new(2e4, 0.4, 1000.0), &settings).expect("valid random body");
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(30).threads(threads)).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    let mut removed = 0;
    let mut pieces = 1;
    // the render surface (a slightly smaller copy of the shape's, so every vertex is inside)
    let mut mesh = shape.surface(24);
    let (lo, hi) = mesh.bounds();
    let c = (lo + hi) * 0.5;
    for p in &mut mesh.positions {
        *p = (c + (DVec3::from(*p) - c) * 0.98).to_array();
    }
    let mut surface = SurfaceMapping::new(body.model(), mesh).ok();
    if surface.is_some() && threads == 1 {
        SURFACES.fetch_add(1, Ordering::Relaxed);
    }
    for s in strokes {
        let points: Vec<DVec3> = s.blade.iter().map(|p| DVec3::from(*p)).collect();
        let Ok(blade) = Blade::polyline(points) else { continue };
        match body.cut(&blade, &pose(s.from.0, s.from.1), &pose(s.to.0, s.to.1), &CutSettings::default()) {
            Ok(r) => {
                removed += r.connections_removed;
                pieces = r.fragments.len();
                if let Some(surface) = &mut surface {
                    let before = surface.mesh().positions.len();
                    surface
                        .update_after_cut(body.model(), &r)
                        .map_err(|e| TestCaseError::fail(format!("surface: {e}")))?;
                    prop_assert_eq!(surface.splits_skipped(), 0, "a split did not fit the reserved rows");
                    if let Err(e) = surface.mesh().validate() {
                        return Err(TestCaseError::fail(format!("surface not closed after a cut: {e}")));
                    }
                    if surface.mesh().positions.len() > before && threads == 1 {
                        SURFACE_SPLITS.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Err(EfgError::BladeJump { .. }) => {}
            Err(e) => return Err(TestCaseError::fail(format!("cut failed: {e}"))),
        }
        for _ in 0..2 {
            body.step(1.0 / 60.0).map_err(|e| TestCaseError::fail(format!("step failed: {e}")))?;
        }
        check_rows(body.model())?;
    }
    let _ = quadrature;
    let u = body.displacements().to_vec();
    if let Some(surface) = &surface {
        let mut x = Vec::new();
        surface.positions_into(&u, &mut x).unwrap();
        prop_assert!(x.iter().flatten().all(|v| v.is_finite()), "NaN on the surface");
    }
    prop_assert!(u.iter().flatten().all(|v| v.is_finite()), "NaN in the state");
    Ok(Outcome { u, cut: removed > 0, split: pieces > 1 })
}

/// Rows within capacity, every active row at least 4 nodes and consistent shape functions
/// (partition of unity and linear reproduction to 1e-9, which a moment matrix past the 1e7
/// condition guard would not give), and the inverse adjacency listing exactly the rows' slots.
fn check_rows(m: &EfgModel<f64>) -> Result<(), TestCaseError> {
    let rows = m.point_nodes();
    let cap = rows.capacity();
    let mut listed = 0usize;
    for n in 0..m.node_count() {
        for &s in m.node_slots().row(n) {
            let (p, slot) = (s as usize / cap, s as usize % cap);
            prop_assert!(slot < rows.len(p) && rows.row(p)[slot] as usize == n, "stale adjacency entry");
            listed += 1;
        }
    }
    let mut total = 0usize;
    for p in 0..m.point_count() {
        let len = rows.len(p);
        total += len;
        prop_assert!(len <= cap);
        if len == 0 {
            continue;
        }
        prop_assert!(len >= 4, "point {p} has {len} nodes");
        let x = m.point_positions()[p];
        let (mut sum, mut lin) = (0.0, [0.0f64; 3]);
        for (&n, &ph) in rows.row(p).iter().zip(m.shape_values().row(p)) {
            sum += ph;
            for a in 0..3 {
                lin[a] += ph * (m.node_positions()[n as usize][a] - x[a]);
            }
        }
        prop_assert!((sum - 1.0).abs() < 1e-9, "point {p}: sum phi {sum}");
        prop_assert!(lin.iter().all(|v| v.abs() < 1e-9 * m.point_support(p)), "point {p}: {lin:?}");
    }
    prop_assert_eq!(listed, total, "adjacency and rows disagree");
    Ok(())
}

proptest! {
    // A fixed seed: CI runs the same 1,000 sequences every time (PROPTEST_RNG_SEED overrides).
    #![proptest_config(ProptestConfig { cases: 1000, failure_persistence: None, rng_seed: seed(), ..ProptestConfig::default() })]

    /// 1,000 random bodies, each cut by 1-3 random strokes (2-3 point blades, rotating poses),
    /// stepped twice after each: every invariant holds, and 1 and 2 threads agree bit for bit.
    #[test]
    fn random_cuts_keep_the_body_sound((shape, h) in shape_strategy(), strokes in prop::collection::vec(stroke_strategy(), 1..4)) {
        let one = run(&shape, h, &strokes, 1, Quadrature::OnePoint)?;
        let two = run(&shape, h, &strokes, 2, Quadrature::OnePoint)?;
        CASES.fetch_add(1, Ordering::Relaxed);
        CUTTING.fetch_add(usize::from(one.cut), Ordering::Relaxed);
        SPLIT.fetch_add(usize::from(one.split), Ordering::Relaxed);
        prop_assert_eq!(one, two);
        let (n, c, s) = (CASES.load(Ordering::Relaxed), CUTTING.load(Ordering::Relaxed), SPLIT.load(Ordering::Relaxed));
        if n == 1000 {
            let (sc, ss) = (SURFACES.load(Ordering::Relaxed), SURFACE_SPLITS.load(Ordering::Relaxed));
            println!("{n} cases: {c} cut the body, {s} split it; {sc} surfaces checked closed after every cut, {ss} cuts split them");
            prop_assert!(c >= 300, "only {c} of {n} random sequences cut anything");
            prop_assert!(sc >= 900 && ss >= 300, "surfaces checked {sc}, split {ss}");
        }
    }
}

/// f32 corotational bodies (100 cases) and Gauss 2x2x2 bodies (100 cases, the coarser shapes
/// only, at 8x the rows) under random strokes: no panic, no NaN, no
/// overflow, f32 state finite, Gauss rows well posed, and 1 and 2 threads agree.
mod other_precisions_and_quadratures {
    use super::*;

    fn run_f32(shape: &Shape, h: f64, strokes: &[Stroke], threads: usize) -> Result<Vec<[f32; 3]>, TestCaseError> {
        let m = EfgModel::<f32>::build(shape, Material::new(2e4, 0.4, 1000.0), &BuildSettings::new(h))
            .expect("valid random body");
        let mut body = EfgBody::new(
            m,
            SolverSettings::default().max_iterations(30).threads(threads).elastic_model(ElasticModel::Corotational),
        )
        .unwrap();
        body.set_gravity([0.0, -9.81, 0.0]).unwrap();
        for s in strokes {
            let points: Vec<DVec3> = s.blade.iter().map(|p| DVec3::from(*p)).collect();
            let Ok(blade) = Blade::polyline(points) else { continue };
            match body.cut(&blade, &pose(s.from.0, s.from.1), &pose(s.to.0, s.to.1), &CutSettings::default()) {
                Ok(_) | Err(EfgError::BladeJump { .. }) => {}
                Err(e) => return Err(TestCaseError::fail(format!("cut failed: {e}"))),
            }
            body.step(1.0 / 60.0).map_err(|e| TestCaseError::fail(format!("step failed: {e}")))?;
            let m = body.model();
            for p in 0..m.point_count() {
                let n = m.point_nodes().len(p);
                prop_assert!(n == 0 || (4..=m.point_nodes().capacity()).contains(&n));
            }
        }
        let u = body.displacements().to_vec();
        prop_assert!(u.iter().flatten().all(|v| v.is_finite()));
        Ok(u)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 100, failure_persistence: None, rng_seed: seed(), ..ProptestConfig::default() })]

        #[test]
        fn f32_corotational_random_cuts((shape, h) in shape_strategy(), strokes in prop::collection::vec(stroke_strategy(), 1..4)) {
            prop_assert_eq!(run_f32(&shape, h, &strokes, 1)?, run_f32(&shape, h, &strokes, 2)?);
        }

        /// Node adjacency rows at exactly the capacity the build needs (8 on the one-point
        /// lattice): refills compete for the few nodes with room, and a node that runs out of room
        /// within one cut is left out rather than overflowing.
        #[test]
        fn full_adjacency_random_cuts((shape, h) in shape_strategy(), strokes in prop::collection::vec(stroke_strategy(), 1..4)) {
            let settings = BuildSettings { node_row_capacity: Some(8), ..BuildSettings::new(h) };
            let one = run_with(&shape, settings, &strokes, 1)?;
            let two = run_with(&shape, settings, &strokes, 2)?;
            prop_assert_eq!(one, two);
        }

        #[test]
        fn gauss_random_cuts((shape, h) in shape_strategy(), strokes in prop::collection::vec(stroke_strategy(), 1..3)) {
            let h = h * 1.5;
            let one = run(&shape, h, &strokes, 1, Quadrature::Gauss2)?;
            let two = run(&shape, h, &strokes, 2, Quadrature::Gauss2)?;
            prop_assert_eq!(one, two);
        }
    }
}

/// Invariant: with the multigrid preconditioner on (bodies at half the cell size, so that they
/// have a coarse level), random strokes never make CG break down (`p^T A p > 0`: the V-cycle
/// stays SPD on every cut body), the CG energy `1/2 x^T A x - b^T x` never rises from one
/// iterate to the next (monotone in the energy norm: what CG guarantees with an SPD
/// preconditioner, checked directly), every step converges to the default 1e-3 within a cap of
/// 2,000, and the state stays finite; 1,000 cases. The most iterations any step needed is printed: some
/// cut bodies need far more than the uncut ones (a weakness of the coarse levels on fragments,
/// open in the multigrid issue), which is why the cap is not the uncut body's count.
fn run_multigrid(shape: &Shape, h: f64, strokes: &[Stroke]) -> Result<usize, TestCaseError> {
    let m = EfgModel::<f64>::build(shape, Material::new(2e4, 0.4, 1000.0), &BuildSettings::new(h / 2.0))
        .expect("valid random body");
    let settings = SolverSettings::default().max_iterations(2000).preconditioner(Preconditioner::Multigrid);
    let Ok(mut body) = EfgBody::new(m, settings) else {
        return Ok(0); // too small for a coarse level
    };
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    body.record_cg_energy(true);
    let mut cuts = 0;
    for s in strokes {
        let points: Vec<DVec3> = s.blade.iter().map(|p| DVec3::from(*p)).collect();
        let Ok(blade) = Blade::polyline(points) else { continue };
        match body.cut(&blade, &pose(s.from.0, s.from.1), &pose(s.to.0, s.to.1), &CutSettings::default()) {
            Ok(r) => cuts += usize::from(r.connections_removed > 0),
            Err(EfgError::BladeJump { .. }) => {}
            Err(e) => return Err(TestCaseError::fail(format!("cut failed: {e}"))),
        }
        for _ in 0..2 {
            let st = body.step(1.0 / 60.0).map_err(|e| TestCaseError::fail(format!("step failed: {e}")))?;
            prop_assert!(st.converged, "not converged: {st:?}");
            MG_WORST.fetch_max(st.iterations, Ordering::Relaxed);
            let e = body.cg_energy_trace();
            prop_assert_eq!(e.len(), st.iterations + 1, "one energy per iterate");
            // f64 dot products over a few thousand DOFs round to ~1e-13 of the energy's scale;
            // 1e-9 leaves room for the recurrence residual's drift and fails on any real rise
            let scale = e.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for k in 1..e.len() {
                prop_assert!(e[k] <= e[k - 1] + 1e-9 * scale, "energy rose at iteration {k}: {} -> {}", e[k - 1], e[k]);
            }
        }
    }
    prop_assert!(body.displacements().iter().flatten().all(|v| v.is_finite()), "NaN in the state");
    Ok(cuts)
}

static MG_CUTS: AtomicUsize = AtomicUsize::new(0);
static MG_WORST: AtomicUsize = AtomicUsize::new(0);

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, failure_persistence: None, rng_seed: seed(), ..ProptestConfig::default() })]

    #[test]
    fn random_cuts_with_multigrid_never_break_cg((shape, h) in shape_strategy(), strokes in prop::collection::vec(stroke_strategy(), 1..4)) {
        let c = run_multigrid(&shape, h, &strokes)?;
        if MG_CUTS.fetch_add(c, Ordering::Relaxed).is_multiple_of(50) {
            println!(
                "multigrid random cuts: {} strokes cut so far, at most {} iterations in a step",
                MG_CUTS.load(Ordering::Relaxed),
                MG_WORST.load(Ordering::Relaxed)
            );
        }
    }
}
