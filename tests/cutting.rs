//! Cutting: a blade that really separates the body, incisions that open, well-posed rows after
//! any stroke, and batched uploads that move only what a cut touched.

use bevy_efg::prelude::*;
use glam::{DQuat, DVec3};

const L: f64 = 0.1;
const D: f64 = 0.02;

fn bar(h: f64) -> EfgModel<f64> {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [L, D, D] };
    EfgModel::<f64>::build(&shape, Material::new(5e4, 0.3, 1000.0), &BuildSettings::new(h)).unwrap()
}

/// A vertical blade (along z, in the plane x = `x`) swept from above the bar to `y_end`.
fn vertical_stroke(x: f64, y_end: f64) -> (Blade, Pose, Pose) {
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.01), DVec3::new(0.0, 0.0, D + 0.01)).unwrap();
    (blade, Pose::from_translation(DVec3::new(x, D + 0.01, 0.0)), Pose::from_translation(DVec3::new(x, y_end, 0.0)))
}

fn mean_y(body: &EfgBody<f64>, nodes: &[usize]) -> f64 {
    nodes.iter().map(|&i| body.displacements()[i][1]).sum::<f64>() / nodes.len() as f64
}

/// A bar clamped at both ends, cut clean through at mid-span: two fragments, each on its own
/// side; mass and volume conserved to round-off (1e-12 relative: the cut moves no mass and
/// deactivates no point here). Afterwards each half is a cantilever: both cut faces fall
/// (static solve) by more than 1.5x the uncut mid-span sag (beam theory: clamped-clamped
/// qL^4/384EI = 1.5 mm against 4.6 mm at the tip of a half-length cantilever, ~3 mm at the right
/// face, 4.5 cm from its clamp), and the faces rotate apart: the gap between their bottom edges
/// grows by more than 20%.
#[test]
fn clean_cut_separates_into_two_falling_pieces() {
    let h = 0.005;
    let mut m = bar(h);
    let (mass0, vol0) = (m.total_mass(), m.volume());
    m.fix_nodes_where(|p| p[0] < 1e-9 || p[0] > L - 1e-9);
    let left_face = m.nodes_where(|p| (p[0] - 0.05).abs() < 1e-9);
    let right_face = m.nodes_where(|p| (p[0] - 0.055).abs() < 1e-9);
    let bottom = |nodes: &[usize], m: &EfgModel<f64>| {
        nodes.iter().copied().filter(|&i| m.node_positions()[i][1] < 1e-9).collect::<Vec<_>>()
    };
    let (lt, rt) = (bottom(&left_face, &m), bottom(&right_face, &m));
    let mut body = EfgBody::new(m, SolverSettings::default()).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    body.solve_static(20_000, 1e-10).unwrap();
    let sag_before = -mean_y(&body, &left_face);
    let gap = |b: &EfgBody<f64>| {
        let p = b.positions();
        let c = |ns: &[usize]| ns.iter().map(|&i| DVec3::from(p[i])).sum::<DVec3>() / ns.len() as f64;
        c(&lt).distance(c(&rt))
    };
    let gap_before = gap(&body);

    let e = 1e-4; // the render surface just inside the body
    let mut surface =
        SurfaceMapping::new(body.model(), TriMesh::cuboid_subdivided([e; 3], [L - e, D - e, D - e], 20)).unwrap();
    let surface_volume = surface.mesh().signed_volume();
    let (blade, from, to) = vertical_stroke(0.0512, -0.01);
    let report = body.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
    // both pieces' surfaces closed, and together they enclose what the uncut one did (the two
    // caps cancel exactly)
    surface.update_after_cut(body.model(), &report).unwrap();
    surface.mesh().validate().expect("closed, oriented surfaces");
    let split_volume = surface.mesh().signed_volume();
    assert!((split_volume / surface_volume - 1.0).abs() < 1e-12, "{split_volume} vs {surface_volume}");
    assert!(surface.mesh().positions.len() > surface.base_mesh().positions.len());
    println!(
        "cut: {} triangles, {} connections removed, {} rows changed ({} refilled, {} deactivated), {} fragments",
        report.triangles_added,
        report.connections_removed,
        report.points_changed,
        report.points_refilled,
        report.points_deactivated,
        report.fragments.len()
    );
    assert_eq!(report.fragments.len(), 2, "{:?}", report.fragments.iter().map(|f| f.nodes.len()).collect::<Vec<_>>());
    assert_eq!(report.points_deactivated, 0);
    let mass: f64 = report.fragments.iter().map(|f| f.mass).sum();
    let vol: f64 = report.fragments.iter().map(|f| f.volume).sum();
    assert!((mass / mass0 - 1.0).abs() < 1e-12, "{mass} vs {mass0}");
    assert!((vol / vol0 - 1.0).abs() < 1e-12, "{vol} vs {vol0}");
    for f in &report.fragments {
        let xs: Vec<f64> = f.nodes.iter().map(|&n| body.model().node_positions()[n as usize][0]).collect();
        let left = xs.iter().all(|&x| x <= 0.0512);
        let right = xs.iter().all(|&x| x >= 0.0512);
        assert!(left || right, "a fragment straddles the cut");
    }
    body.solve_static(20_000, 1e-10).unwrap();
    let (sag_l, sag_r) = (-mean_y(&body, &left_face), -mean_y(&body, &right_face));
    let gap_after = gap(&body);
    println!(
        "face sag {sag_before:.3e} -> {sag_l:.3e} / {sag_r:.3e} m; bottom gap {gap_before:.4e} -> {gap_after:.4e} m"
    );
    assert!(sag_l > 1.5 * sag_before && sag_r > 1.5 * sag_before);
    assert!(gap_after > gap_before * 1.2);
    // And it keeps stepping.
    for _ in 0..30 {
        body.step(1.0 / 60.0).unwrap();
    }
    assert!(body.displacements().iter().flatten().all(|v| v.is_finite()));
}

/// A cantilever under its own weight with an incision from the top to mid-depth at mid-span:
/// still one piece, and the incision opens: the top edges on either side of it move apart by
/// more than 3x what the same two nodes do without the incision.
#[test]
fn incision_opens_without_separating() {
    let h = 0.0025;
    let opening = |cut: bool| {
        let mut m = bar(h);
        m.fix_nodes_where(|p| p[0] < 1e-9);
        let a = m.nodes_where(|p| (p[0] - 0.05).abs() < 1e-9 && p[1] > D - 1e-9);
        let b = m.nodes_where(|p| (p[0] - 0.0525).abs() < 1e-9 && p[1] > D - 1e-9);
        let mut body = EfgBody::new(m, SolverSettings::default()).unwrap();
        if cut {
            let (blade, from, to) = vertical_stroke(0.0512, D / 2.0);
            let r = body.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
            assert_eq!(r.fragments.len(), 1, "an incision separates nothing");
            assert!(r.connections_removed > 0);
        }
        body.set_gravity([0.0, -9.81, 0.0]).unwrap();
        body.solve_static(50_000, 1e-10).unwrap();
        let u = body.displacements();
        let mean_x = |ns: &[usize]| ns.iter().map(|&i| u[i][0]).sum::<f64>() / ns.len() as f64;
        mean_x(&b) - mean_x(&a)
    };
    let (plain, incised) = (opening(false), opening(true));
    println!("top opening across x = 0.0512: uncut {plain:.3e} m, incised {incised:.3e} m");
    assert!(incised > 3.0 * plain.abs() && incised > 0.0);
}

/// After a curved, rotating stroke through a torus every active row still has at least 4 nodes
/// whose moment matrix passes the condition bound, no row exceeds its capacity, the body
/// steps without NaN, and the render surface, split along the stroke after every step, has no
/// dangling triangle: it stays closed and consistently oriented (every edge used once each way).
#[test]
fn curved_rotating_stroke_keeps_rows_well_posed() {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.06, minor: 0.025 };
    let m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.006)).unwrap();
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(30)).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    let blade =
        Blade::polyline(vec![DVec3::new(0.0, -0.04, 0.0), DVec3::new(0.0, 0.0, 0.004), DVec3::new(0.0, 0.04, 0.0)])
            .unwrap();
    let mut surface = SurfaceMapping::new(body.model(), TriMesh::torus([0.0; 3], 0.06, 0.0245, 96, 32)).unwrap();
    let n0 = surface.mesh().positions.len();
    let mut total = 0;
    let mut prev = Pose::new(DVec3::new(-0.09, 0.0, 0.03), DQuat::IDENTITY);
    for k in 1..=20 {
        let s = k as f64 / 20.0;
        let pose = Pose::new(DVec3::new(-0.09 + 0.12 * s, 0.0, 0.03 - 0.05 * s * s), DQuat::from_rotation_y(1.2 * s));
        let r = body.cut(&blade, &prev, &pose, &CutSettings::default()).unwrap();
        surface.update_after_cut(body.model(), &r).unwrap();
        surface.mesh().validate().unwrap_or_else(|e| panic!("step {k}: surface open: {e}"));
        total += r.connections_removed;
        prev = pose;
        body.step(1.0 / 60.0).unwrap();
    }
    println!(
        "curved stroke: {total} connections removed; surface {n0} -> {} vertices, closed",
        surface.mesh().positions.len()
    );
    assert!(total > 0);
    assert!(surface.mesh().positions.len() > n0, "the stroke split the surface");
    assert_eq!(surface.splits_skipped(), 0);
    let mut x = Vec::new();
    surface.positions_into(body.displacements(), &mut x).unwrap();
    assert!(x.iter().flatten().all(|v| v.is_finite()));
    let m = body.model();
    for p in (0..m.point_count()).filter(|&p| m.is_point_active(p)) {
        let n = m.point_nodes().len(p);
        assert!(n >= 4 && n <= m.point_nodes().capacity());
    }
    assert_well_posed(m);
    assert!(body.displacements().iter().flatten().all(|v| v.is_finite()));
}

/// Every active row's stored shape functions satisfy partition of unity and linear
/// reproduction (to 1e-9: f64, conditioning bounded by the 1e7 guard): a row in use is never
/// singular or near-singular.
fn assert_well_posed(m: &EfgModel<f64>) {
    for p in (0..m.point_count()).filter(|&p| m.is_point_active(p)) {
        let x = m.point_positions()[p];
        let mut s = 0.0;
        let mut lin = [0.0; 3];
        for (&n, &ph) in m.point_nodes().row(p).iter().zip(m.shape_values().row(p)) {
            s += ph;
            for a in 0..3 {
                lin[a] += ph * (m.node_positions()[n as usize][a] - x[a]);
            }
        }
        assert!((s - 1.0).abs() < 1e-9, "point {p}: sum phi = {s}");
        assert!(lin.iter().all(|v| v.abs() < 1e-9 * m.point_support(p)), "point {p}: {lin:?}");
    }
}

/// Bad strokes are refused and cut nothing: NaN poses, a zero or unnormalised rotation
/// quaternion (which would collapse or scale the blade), a teleport, a degenerate blade.
#[test]
fn bad_strokes_are_refused() {
    let mut body = EfgBody::new(bar(0.005), SolverSettings::default()).unwrap();
    let before = body.model().point_nodes().clone();
    let (blade, from, to) = vertical_stroke(0.05, 0.0);
    let nan = Pose::from_translation(DVec3::new(f64::NAN, 0.0, 0.0));
    assert!(matches!(body.cut(&blade, &from, &nan, &CutSettings::default()), Err(EfgError::NonFiniteInput(_))));
    for q in [
        DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0),
        DQuat::from_xyzw(0.0, 0.0, 0.0, 2.0),
        DQuat::from_xyzw(0.0, 0.0, 0.1, 1.0),
    ] {
        let bad = Pose::new(to.translation, q);
        assert!(!bad.is_valid());
        let r = body.cut(&blade, &from, &bad, &CutSettings::default());
        assert!(matches!(r, Err(EfgError::NonFiniteInput(_))), "{q:?}: {r:?}");
    }
    // a rotation unit to f32 round-off is a valid pose
    let drift = DQuat::from_xyzw(0.0, 0.0, 0.0, 1.0 + 1e-6);
    assert!(Pose::new(to.translation, drift).is_valid());
    let far = Pose::from_translation(DVec3::new(50.0, 0.0, 0.0));
    assert!(matches!(body.cut(&blade, &from, &far, &CutSettings::default()), Err(EfgError::BladeJump { .. })));
    assert_eq!(body.model().point_nodes(), &before);
    assert!(body.model().cut_surface().is_empty());
    assert!(matches!(Blade::straight(DVec3::ONE, DVec3::ONE), Err(EfgError::InvalidBlade(_))));
    assert!(matches!(Blade::polyline(vec![DVec3::ZERO]), Err(EfgError::InvalidBlade(_))));
    // A blade that stays still, or passes outside the body, cuts nothing.
    let r = body.cut(&blade, &from, &from, &CutSettings::default()).unwrap();
    assert_eq!((r.triangles_added, r.connections_removed), (0, 0));
    let outside = Pose::from_translation(DVec3::new(0.5, 0.0, 0.0));
    let r = body
        .cut(&blade, &outside, &Pose::from_translation(DVec3::new(0.5, -0.05, 0.0)), &CutSettings::default())
        .unwrap();
    assert_eq!(r.connections_removed, 0);
}

/// A small cut on the 80k-cell torus dirties few batches: the batched upload moves at least 90%
/// fewer bytes than a full upload of the same arrays (the paper saw 80-90%). Padded rows are
/// never reallocated.
#[test]
fn small_cut_uploads_few_batches() {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let mut m = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.0092)).unwrap();
    println!("torus: {} cells", m.cell_count());
    assert!(m.cell_count() > 75_000);
    m.clear_dirty();
    let ptr = m.point_nodes().data_ptr();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.01), DVec3::new(0.0, 0.0, 0.01)).unwrap();
    let from = Pose::from_translation(DVec3::new(0.3, 0.1 + 0.005, 0.0));
    let to = Pose::from_translation(DVec3::new(0.3, 0.06, 0.0));
    let r = m.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
    let saving = 1.0 - r.upload.batched as f64 / r.upload.full as f64;
    println!(
        "cut: {} rows changed; batched {} B vs full {} B: {:.2}% saved; detect {:.2} ms, topology {:.2} ms",
        r.points_changed,
        r.upload.batched,
        r.upload.full,
        saving * 100.0,
        r.detect_ms,
        r.topology_ms
    );
    assert!(r.points_changed > 0);
    assert!(saving >= 0.9, "{saving}");
    assert_eq!(m.point_nodes().data_ptr(), ptr);
}

/// A fast tool (the whole stroke in one frame) cuts exactly what the same stroke does in ten
/// frames: the same rows, node for node. A blade that stops halfway through leaves the rest of
/// the body connected (one piece), and entering and leaving (a stroke that passes through and
/// out) separates it.
#[test]
fn fast_tool_cuts_like_a_slow_one() {
    let rows_after = |frames: usize, y_end: f64| {
        let mut m = bar(0.005);
        let (blade, from, to) = vertical_stroke(0.0312, y_end);
        let mut pieces = 0;
        for k in 0..frames {
            let a = Pose::from_translation(from.translation.lerp(to.translation, k as f64 / frames as f64));
            let b = Pose::from_translation(from.translation.lerp(to.translation, (k + 1) as f64 / frames as f64));
            pieces = m.cut(&blade, &a, &b, &CutSettings::default()).unwrap().fragments.len();
        }
        ((0..m.point_count()).map(|p| m.point_nodes().row(p).to_vec()).collect::<Vec<_>>(), pieces)
    };
    let (one, pieces_one) = rows_after(1, -0.01);
    let (ten, pieces_ten) = rows_after(10, -0.01);
    assert_eq!(one, ten);
    assert_eq!((pieces_one, pieces_ten), (2, 2));
    let (_, halfway) = rows_after(5, D / 2.0);
    assert_eq!(halfway, 1);
}

/// A blade far longer than the body (2 km) cuts like a short one and does not blow up the cut
/// surface's hash (cells are clamped to the grid): the same rows as a 4 cm blade, in well under
/// a second.
#[test]
fn very_long_blade_is_harmless() {
    let cut_with = |half: f64| {
        let mut m = bar(0.005);
        let blade = Blade::straight(DVec3::new(0.0, 0.0, -half), DVec3::new(0.0, 0.0, half)).unwrap();
        let t = std::time::Instant::now();
        let r = m
            .cut(
                &blade,
                &Pose::from_translation(DVec3::new(0.0312, D + 0.01, 0.0)),
                &Pose::from_translation(DVec3::new(0.0312, -0.01, 0.0)),
                &CutSettings::default(),
            )
            .unwrap();
        (
            r.connections_removed,
            (0..m.point_count()).map(|p| m.point_nodes().row(p).to_vec()).collect::<Vec<_>>(),
            t.elapsed(),
        )
    };
    let (short_removed, short_rows, _) = cut_with(0.02);
    let (long_removed, long_rows, took) = cut_with(1000.0);
    println!("2 km blade: {long_removed} connections removed in {took:?}");
    assert_eq!((short_removed, &short_rows), (long_removed, &long_rows));
    assert!(took.as_secs_f64() < 1.0);
}

/// Invariant: cutting a deformed body follows it. A bar displaced rigidly by `t` (every node by
/// the same vector) and cut by a stroke at world positions shifted by `t` is cut exactly as the
/// bar at rest by the unshifted stroke: the same nodes lose the same points (the mapping into the
/// rest shape of a uniform displacement is exact: the fixed-point iteration is done in one step)
/// and it separates into the same two pieces. Without the mapping (`cut` with the shifted
/// stroke) the bar is cut 13 mm from there, into other pieces (the control).
#[test]
fn cut_deformed_follows_a_displaced_body() {
    let t = DVec3::new(0.013, 0.007, -0.004);
    let (blade, from, to) = vertical_stroke(0.0512, -0.01);
    let shift = |p: &Pose| Pose::new(p.translation + t, p.rotation);
    let mut rest = bar(0.005);
    let r0 = rest.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
    let mut moved = bar(0.005);
    let u = vec![t.to_array(); moved.node_count()];
    let mut edge = bevy_efg::cut::RestEdge::default();
    let r1 = moved.cut_deformed(&blade, &shift(&from), &shift(&to), &CutSettings::default(), &u, &mut edge).unwrap();
    let mut unmapped = bar(0.005);
    let r2 = unmapped.cut(&blade, &shift(&from), &shift(&to), &CutSettings::default()).unwrap();
    println!(
        "rest cut: {} connections removed, {} pieces; displaced, mapped: {}, {}; displaced, unmapped: {}, {}",
        r0.connections_removed,
        r0.fragments.len(),
        r1.connections_removed,
        r1.fragments.len(),
        r2.connections_removed,
        r2.fragments.len()
    );
    assert_eq!(r0.fragments.len(), 2);
    assert_eq!(r1.fragments.len(), 2);
    assert_eq!(r1.connections_removed, r0.connections_removed);
    let nodes = |r: &CutReport| r.fragments.iter().map(|f| f.nodes.to_vec()).collect::<Vec<_>>();
    assert_eq!(nodes(&r1), nodes(&r0));
    assert_ne!(nodes(&r2), nodes(&r0), "the control: a stroke 13 mm off the rest cut plane");
}

/// After a cut, a field read or a force applied at a point beside the cut sees only its own side
/// (the visibility criterion the integration points use): on a bar cut clean through at
/// x = 0.0512, the shape functions 1 mm left of the cut take no node of the right piece (before
/// the cut they took some), still sum to 1 (partition of unity, to 1e-12), and reproduce a
/// linear field exactly (MLS with a linear basis, to 1e-12 relative); a point force applied there
/// puts nothing on the right piece's nodes and all of itself on the left piece's.
#[test]
fn shape_functions_beside_a_cut_see_only_their_side() {
    let (blade, from, to) = vertical_stroke(0.0512, -0.01);
    let mut m = bar(0.005);
    let x = [0.0502, 0.5 * D, 0.5 * D];
    let right = |m: &EfgModel<f64>, n: u32| m.node_positions()[n as usize][0] > 0.0512;
    let before = m.shape_at(x).unwrap();
    assert!(before.iter().any(|&(n, _, _)| right(&m, n)), "the uncut support reaches across x = 0.0512");
    let r = m.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
    assert_eq!(r.fragments.len(), 2);
    let after = m.shape_at(x).unwrap();
    assert!(after.len() >= 4);
    assert!(after.iter().all(|&(n, _, _)| !right(&m, n)), "a node across the cut: {after:?}");
    let sum: f64 = after.iter().map(|&(_, p, _)| p).sum();
    assert!((sum - 1.0).abs() < 1e-12, "partition of unity: {sum}");
    let field: Vec<[f64; 3]> = m.node_positions().iter().map(|p| [2.0 * p[0] - p[1], p[2], 1.0 + p[0]]).collect();
    let v = m.interpolate(&field, x).unwrap();
    let exact = [2.0 * x[0] - x[1], x[2], 1.0 + x[0]];
    for k in 0..3 {
        assert!((v[k] - exact[k]).abs() < 1e-12 * (1.0 + exact[k].abs()), "linear field {v:?} against {exact:?}");
    }
    let mut f = vec![[0.0; 3]; m.node_count()];
    m.distribute_point_force(x, [0.0, -1.0, 0.0], &mut f).unwrap();
    let (mut left_sum, mut right_sum) = (0.0, 0.0);
    for (n, fi) in f.iter().enumerate() {
        if right(&m, n as u32) { right_sum += fi[1].abs() } else { left_sum += fi[1] }
    }
    assert_eq!(right_sum, 0.0);
    assert!((left_sum + 1.0).abs() < 1e-12, "the force on the left piece: {left_sum}");
}

/// A cut exactly through a plane of nodes separates too: the bar (h = 5 mm, nodes every 5 mm
/// from x = 0) cut at x = 0.05, through a node plane, comes apart in two pieces whose masses add
/// up to the bar's (1e-12 relative) and whose nodes lie each on one side (the nodes on the plane
/// go with one of them). Before, a node on the cut was visible from both sides and held the
/// pieces together: one piece.
#[test]
fn a_cut_through_a_plane_of_nodes_separates() {
    let mut m = bar(0.005);
    let on_plane = m.node_positions().iter().filter(|p| (p[0] - 0.05).abs() < 1e-12).count();
    assert!(on_plane > 0, "the grid has nodes at x = 0.05");
    let mass = m.total_mass();
    let (blade, from, to) = vertical_stroke(0.05, -0.01);
    let r = m.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
    println!(
        "{on_plane} nodes on the cut plane; {} pieces, masses {:?}",
        r.fragments.len(),
        r.fragments.iter().map(|f| f.mass).collect::<Vec<_>>()
    );
    assert_eq!(r.fragments.len(), 2);
    let total: f64 = r.fragments.iter().map(|f| f.mass).sum();
    assert!((total - mass).abs() < 1e-12 * mass, "mass {total} vs {mass}");
    for f in &r.fragments {
        let xs: Vec<f64> = f.nodes.iter().map(|&n| m.node_positions()[n as usize][0]).collect();
        let left = xs.iter().all(|&x| x <= 0.05 + 1e-12);
        let right = xs.iter().all(|&x| x >= 0.05 - 1e-12);
        assert!(left || right, "a piece on both sides of the cut");
    }
}

/// Every report accounts for every node: a bar 0.3 m long at 1 cm cells, clamped at x = 0,
/// sliced top to bottom by parallel strokes at x = 0.0051 + s k (1 mm past a node plane). After
/// each slice the report's fragments plus the nodes dropped as dust so far are all the body's
/// nodes, none in two pieces. Slices 2 cm apart leave slabs two node planes thick: all 15 are
/// listed, and the clamped end (x = 0 to 5.1 mm, one node plane, 25 nodes) is dust. Slices 1 cm apart (the 30) leave slabs one node plane thick, which carry
/// no well-posed shape function: each becomes dust, dropped and counted in `nodes_dropped`
/// (what the issue saw as "0 fragments"; `CutReport::fragments` documents it).
#[test]
fn parallel_slices_account_for_every_node() {
    let slice = |spacing: f64, count: usize| {
        let shape = Shape::Cuboid { min: [0.0; 3], max: [0.3, 0.04, 0.04] };
        let mut model =
            EfgModel::<f64>::build(&shape, Material::new(5e4, 0.3, 1000.0), &BuildSettings::new(0.01)).unwrap();
        model.fix_nodes_where(|p| p[0] < 1e-9);
        let nodes = model.node_count();
        let mut body = EfgBody::new(model, SolverSettings::default()).unwrap();
        let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.01), DVec3::new(0.0, 0.0, 0.05)).unwrap();
        let mut dust = 0;
        let mut last = Vec::new();
        for k in 0..count {
            let x = 0.0051 + spacing * k as f64;
            let from = Pose::from_translation(DVec3::new(x, 0.06, 0.0));
            let to = Pose::from_translation(DVec3::new(x, -0.02, 0.0));
            let r = body.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
            dust += r.nodes_dropped;
            let in_pieces: usize = r.fragments.iter().map(|f| f.nodes.len()).sum();
            let mut seen = vec![false; nodes];
            for f in &r.fragments {
                for &n in f.nodes.iter() {
                    assert!(!seen[n as usize], "slice {k}: node {n} in two pieces");
                    seen[n as usize] = true;
                }
            }
            assert_eq!(
                in_pieces + dust,
                nodes,
                "slice {k}: {} pieces, {in_pieces} nodes, {dust} dropped",
                r.fragments.len()
            );
            last = r.fragments;
        }
        println!("{count} slices {spacing} m apart: {} pieces, {dust} of {nodes} nodes dropped as dust", last.len());
        (last.len(), dust, nodes)
    };
    let (pieces, dust, _) = slice(0.02, 15);
    assert_eq!((pieces, dust), (15, 25), "slabs two node planes thick are all listed");
    let (pieces, dust, nodes) = slice(0.01, 30);
    assert_eq!((pieces, dust), (0, nodes), "slabs one node plane thick are all dust");
}
