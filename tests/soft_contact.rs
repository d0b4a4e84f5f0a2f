//! Contact between soft bodies in the core (no App): `bevy_efg::contact` between two bodies
//! stepped by `EfgBody` with their surfaces mapped by `SurfaceMapping`.

use bevy_efg::contact::{ContactNodes, ContactRows, ContactSurface, SoftContact, SoftContactSettings, inverse_masses};
use bevy_efg::prelude::*;

struct Piece {
    body: EfgBody<f64>,
    surface: SurfaceMapping<f64>,
    positions: Vec<[f32; 3]>,
    previous: Vec<[f32; 3]>,
}

fn block(min: [f64; 3], max: [f64; 3], h: f64, material: Material) -> Piece {
    let model = EfgModel::<f64>::build(&Shape::Cuboid { min, max }, material, &BuildSettings::new(h)).unwrap();
    let surface = SurfaceMapping::new(&model, TriMesh::cuboid_subdivided(min, max, 8)).unwrap();
    let body = EfgBody::new(model, SolverSettings::default().exact_momentum(true).relative_tolerance(1e-8)).unwrap();
    let mut p = Piece { body, surface, positions: Vec::new(), previous: Vec::new() };
    p.refresh();
    p.previous = p.positions.clone();
    p
}

/// A surface of one piece (or of the pieces `vertex_piece` gives) with no rest positions and no
/// cut faces, as the tests that build their own triangles hand it to detection.
fn bare_surface<'a>(
    key: u64,
    positions: &'a [[f32; 3]],
    triangles: &'a [[u32; 3]],
    vertex_piece: &'a [u32],
    band: f64,
    motion: f64,
) -> ContactSurface<'a> {
    ContactSurface {
        key,
        topology: 0,
        positions,
        rest_positions: &[],
        cap_triangles: (0, 0),
        triangles,
        vertex_piece,
        band,
        motion,
        friction: 0.5,
        self_contact: false,
    }
}

impl Piece {
    /// The block's surface as contact sees it (body `i`, one piece, capture band `h`).
    fn contact_surface(&self, i: usize, h: f64, motion: f64, friction: f64) -> ContactSurface<'_> {
        ContactSurface {
            key: i as u64,
            topology: 0,
            positions: &self.positions,
            rest_positions: &self.surface.mesh().positions,
            cap_triangles: (0, 0),
            triangles: &self.surface.mesh().triangles,
            vertex_piece: &[],
            band: h,
            motion,
            friction,
            self_contact: false,
        }
    }
    fn refresh(&mut self) {
        let mut x = Vec::new();
        self.surface.positions_into(self.body.displacements(), &mut x).unwrap();
        self.positions = x.iter().map(|p| p.map(|c| c as f32)).collect();
    }
    fn motion(&self) -> f64 {
        self.positions
            .iter()
            .zip(&self.previous)
            .map(|(a, b)| (0..3).map(|k| ((a[k] - b[k]) as f64).powi(2)).sum::<f64>().sqrt())
            .fold(0.0, f64::max)
    }
}

/// Steps every piece, then contact: detection on the new surfaces, response, corrections applied.
/// Returns the contacts found.
fn step(world: &mut [Piece], contact: &mut SoftContact, dt: f64, h: f64) -> usize {
    for p in world.iter_mut() {
        p.body.step(dt).unwrap();
        p.previous = std::mem::take(&mut p.positions);
        p.refresh();
    }
    let settings = SoftContactSettings::default();
    let surfaces: Vec<ContactSurface> =
        world.iter().enumerate().map(|(i, p)| p.contact_surface(i, h, p.motion(), 0.5)).collect();
    let rows: Vec<&dyn ContactRows> = world.iter().map(|p| &p.surface as &dyn ContactRows).collect();
    let found = contact.detect(&surfaces, &rows, &[], &settings).len();
    let v: Vec<Vec<[f64; 3]>> = world.iter().map(|p| p.body.velocities().to_vec()).collect();
    let im: Vec<Vec<f64>> = world.iter().map(|p| inverse_masses(p.body.model())).collect();
    let nodes: Vec<Option<ContactNodes>> =
        v.iter().zip(&im).map(|(v, im)| Some(ContactNodes { velocities: v, inverse_masses: im })).collect();
    let r = contact.resolve(&surfaces, &rows, &nodes, &settings);
    drop(surfaces);
    for (i, p) in world.iter_mut().enumerate() {
        if r.du[i].is_empty() {
            continue;
        }
        let u: Vec<[f64; 3]> =
            p.body.displacements().iter().zip(&r.du[i]).map(|(u, d)| std::array::from_fn(|a| u[a] + d[a])).collect();
        let v: Vec<[f64; 3]> =
            p.body.velocities().iter().zip(&r.dv[i]).map(|(v, d)| std::array::from_fn(|a| v[a] + d[a])).collect();
        p.body.set_displacements(&u).unwrap();
        p.body.set_velocities(&v).unwrap();
        p.refresh();
    }
    found
}

fn total_momentum(world: &[Piece]) -> [f64; 3] {
    let mut m = [0.0; 3];
    for p in world {
        let q = p.body.momentum();
        for a in 0..3 {
            m[a] += q[a];
        }
    }
    m
}

/// Deepest a vertex of one block lies inside the other (axis-aligned boxes of their deformed
/// surfaces along x: the blocks meet face to face).
fn overlap_x(a: &Piece, b: &Piece) -> f64 {
    let amax = a.positions.iter().map(|p| p[0]).fold(f32::MIN, f32::max);
    let bmin = b.positions.iter().map(|p| p[0]).fold(f32::MAX, f32::min);
    (amax - bmin) as f64
}

#[test]
fn two_free_blocks_collide_exchange_momentum_exactly_and_do_not_pass_through() {
    // Two 4 cm blocks, no gravity, no damping; the left one moves at 0.5 m/s towards the other.
    let h = 0.01;
    let material = Material::new(5.0e4, 0.3, 1000.0);
    let mut world = vec![
        block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, material),
        block([0.045, 0.0, 0.0], [0.085, 0.04, 0.04], h, material),
    ];
    let n = world[0].body.model().node_count();
    world[0].body.set_velocities(&vec![[0.5, 0.0, 0.0]; n]).unwrap();
    let p0 = total_momentum(&world);
    let mut contact = SoftContact::new();
    let dt = 1.0 / 240.0;
    let (mut touched, mut worst) = (0, f64::NEG_INFINITY);
    for _ in 0..240 {
        touched += step(&mut world, &mut contact, dt, h);
        worst = worst.max(overlap_x(&world[0], &world[1]));
    }
    let p1 = total_momentum(&world);
    let (q0, q1) = (world[0].body.momentum(), world[1].body.momentum());
    println!(
        "contacts {touched}; momentum before {p0:?}, after {p1:?} (left {q0:?}, right {q1:?}); deepest overlap {worst:.2e} m"
    );
    assert!(touched > 0, "the blocks never touched");
    // Invariant: no external force, so the total momentum is kept. The contact's own exchange is
    // exact to round-off; the solve (to 1e-8, momentum projected exactly) keeps each body's. The
    // tolerance is 1e-6 of the initial momentum: f32 surface positions feed only the gaps.
    let scale = p0[0].abs();
    for a in 0..3 {
        assert!((p1[a] - p0[a]).abs() <= 1e-6 * scale, "axis {a}: {} vs {}", p1[a], p0[a]);
    }
    // The collision happened: the right block carries most of the momentum now (an inelastic
    // contact between equal masses would leave half; the elastic rebound gives it more).
    assert!(q1[0] > 0.4 * p0[0], "the right block got {} of {}", q1[0], p0[0]);
    // They never passed through: at most one step's approach (0.5 m/s * dt = 2 mm) plus a
    // millimetre of the deformed faces' bulge inside each other at any step.
    assert!(worst < 0.5 * dt + 1e-3, "overlap {worst} m");
}

#[test]
fn one_resolution_exchanges_momentum_exactly() {
    // Two blocks overlapping by 2 mm, approaching each other: one resolve's corrections carry
    // no net momentum (sum m dv = 0) and no net mass-weighted shift (sum m du = 0), to f64
    // round-off (1e-12 relative to the larger body's momentum), since every term is a partition
    // of unity split between the two sides.
    let h = 0.01;
    let material = Material::new(5.0e4, 0.3, 1000.0);
    let mut world = [
        block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, material),
        block([0.038, 0.005, 0.0], [0.078, 0.045, 0.04], h, material),
    ];
    for (i, p) in world.iter_mut().enumerate() {
        let n = p.body.model().node_count();
        let s = if i == 0 { 0.3 } else { -0.3 };
        p.body.set_velocities(&vec![[s, 0.1 * s, 0.0]; n]).unwrap();
    }
    let settings = SoftContactSettings::default();
    let surfaces: Vec<ContactSurface> =
        world.iter().enumerate().map(|(i, p)| p.contact_surface(i, h, 0.0, 0.8)).collect();
    let mut contact = SoftContact::new();
    let rows: Vec<&dyn ContactRows> = world.iter().map(|p| &p.surface as &dyn ContactRows).collect();
    let found = contact.detect(&surfaces, &rows, &[], &settings).len();
    assert!(found > 10, "{found} contacts");
    let v: Vec<Vec<[f64; 3]>> = world.iter().map(|p| p.body.velocities().to_vec()).collect();
    let m: Vec<Vec<f64>> = world.iter().map(|p| p.body.model().masses().to_vec()).collect();
    let im: Vec<Vec<f64>> = m.iter().map(|m| m.iter().map(|&m| 1.0 / m).collect()).collect();
    let nodes: Vec<Option<ContactNodes>> =
        v.iter().zip(&im).map(|(v, im)| Some(ContactNodes { velocities: v, inverse_masses: im })).collect();
    let r = contact.resolve(&surfaces, &rows, &nodes, &settings);
    let (mut dp, mut dx) = ([0.0f64; 3], [0.0f64; 3]);
    for b in 0..2 {
        for (k, (du, dv)) in r.du[b].iter().zip(&r.dv[b]).enumerate() {
            for a in 0..3 {
                dp[a] += m[b][k] * dv[a];
                dx[a] += m[b][k] * du[a];
            }
        }
    }
    let pa: f64 = (0..r.dv[0].len()).map(|k| m[0][k] * r.dv[0][k][0]).sum();
    let p_scale = world[0].body.model().total_mass() * 0.3;
    println!("{found} contacts; net momentum {dp:?}, net mass shift {dx:?}; left body's change {pa:.3e}");
    assert!(pa < -0.01 * p_scale, "the approach was not stopped: {pa}");
    for a in 0..3 {
        assert!(dp[a].abs() <= 1e-12 * p_scale, "momentum {dp:?}");
        assert!(dx[a].abs() <= 1e-12 * world[0].body.model().total_mass() * 0.002, "shift {dx:?}");
    }
    // the pair's reported impulse is what the left body received
    assert_eq!(r.pairs.len(), 1);
    let j = r.pairs[0].impulse_on_a;
    assert!((j[0] - pa).abs() <= 1e-9 * p_scale, "{j:?} vs {pa}");
}

#[test]
fn a_non_finite_body_and_a_degenerate_triangle_are_skipped_not_fatal() {
    // Bad input: one body's surface has a NaN vertex, another has a zero-area triangle. The NaN
    // body is left out (and named in `skipped`), the degenerate triangle is counted and left out,
    // and the remaining overlapping pair is still detected.
    let h = 0.01;
    let material = Material::new(5.0e4, 0.3, 1000.0);
    let world = [
        block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, material),
        block([0.038, 0.0, 0.0], [0.078, 0.04, 0.04], h, material),
        block([0.0, 0.05, 0.0], [0.04, 0.09, 0.04], h, material),
    ];
    let mut bad = world[2].positions.clone();
    bad[3][1] = f32::NAN;
    let mut tris = world[1].surface.mesh().triangles.clone();
    tris.push([0, 0, 1]); // zero area
    let surface = |i: usize, positions: &'static [[f32; 3]], triangles: &'static [[u32; 3]]| {
        bare_surface(i as u64, positions, triangles, &[], h, 0.0)
    };
    let leak = |v: Vec<[f32; 3]>| -> &'static [[f32; 3]] { Box::leak(v.into_boxed_slice()) };
    let leak_t = |v: Vec<[u32; 3]>| -> &'static [[u32; 3]] { Box::leak(v.into_boxed_slice()) };
    let surfaces = [
        surface(0, leak(world[0].positions.clone()), leak_t(world[0].surface.mesh().triangles.clone())),
        surface(1, leak(world[1].positions.clone()), leak_t(tris)),
        surface(2, leak(bad), leak_t(world[2].surface.mesh().triangles.clone())),
    ];
    let rows: Vec<&dyn ContactRows> = world.iter().map(|p| &p.surface as &dyn ContactRows).collect();
    let mut contact = SoftContact::new();
    let found = contact.detect(&surfaces, &rows, &[], &SoftContactSettings::default()).to_vec();
    let skipped = contact.skipped().clone();
    println!("{} contacts; skipped {skipped:?}", found.len());
    assert_eq!(skipped.non_finite_bodies, vec![2]);
    assert_eq!(skipped.degenerate_triangles, 1);
    assert!(!found.is_empty() && found.iter().all(|c| c.probe_body != 2 && c.triangle_body != 2));
}

/// Invariant: a vertex outside a thin piece is not inside it, however wide the capture radius.
/// A 1 cm slab rests 3 mm above a 4 cm block, not touching; with a capture radius of 5 cm (a
/// body that moved fast, or a frame after a cut) the block's bottom vertices, whose normals point
/// away from the slab, find the slab's top as the nearest triangle facing them, behind which they
/// lie: before detection asked whether a nearer triangle of the slab (its bottom) was there, each
/// was a contact 4-5 cm deep (what a piece cut off a block met, thousands a frame). No vertex of
/// either body is inside the other here, so the count must be zero; and the same pair overlapping
/// by 2 mm is found (the check does not hide real contact).
#[test]
fn a_wide_capture_radius_finds_no_contact_behind_a_thin_piece() {
    let h = 0.01;
    let material = Material::new(5.0e4, 0.3, 1000.0);
    for (gap, expect_contact) in [(0.003, false), (-0.002, true)] {
        let world = [
            block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, material),
            block([0.0, 0.04 + gap, 0.0], [0.04, 0.05 + gap, 0.04], h, material),
        ];
        let surfaces: Vec<ContactSurface> =
            world.iter().enumerate().map(|(i, p)| p.contact_surface(i, h, 0.025, 0.5)).collect();
        let rows: Vec<&dyn ContactRows> = world.iter().map(|p| &p.surface as &dyn ContactRows).collect();
        let mut contact = SoftContact::new();
        let found = contact.detect(&surfaces, &rows, &[], &SoftContactSettings::default());
        let deepest = found.iter().map(|c| c.depth).fold(0.0, f64::max);
        println!("gap {gap} m: {} contacts, deepest {deepest:.4} m", found.len());
        if expect_contact {
            assert!(!found.is_empty(), "a 2 mm overlap was not found");
            assert!(deepest < 0.005, "a contact {deepest} m deep where the pieces overlap 2 mm");
        } else {
            assert!(found.is_empty(), "{} false contacts, the deepest {deepest} m", found.len());
        }
    }
}

/// Invariant: the check above does not drop a deep contact at another body's edge. A block sunk
/// 7 mm (more than half the 1 cm band) into a block of the same width: every vertex of its
/// bottom face is inside the lower block, its rim vertices on the lower block's side planes
/// (nearer to those sides than to the top they entered through). All of them must be found,
/// none deeper than the overlap plus round-off.
#[test]
fn a_deep_contact_at_the_edge_of_the_body_beneath_is_kept() {
    let h = 0.01;
    let material = Material::new(5.0e4, 0.3, 1000.0);
    let sink = 0.007;
    let world = [
        block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, material),
        block([0.0, 0.04 - sink, 0.0], [0.04, 0.08 - sink, 0.04], h, material),
    ];
    let surfaces: Vec<ContactSurface> =
        world.iter().enumerate().map(|(i, p)| p.contact_surface(i, h, 0.0, 0.5)).collect();
    let rows: Vec<&dyn ContactRows> = world.iter().map(|p| &p.surface as &dyn ContactRows).collect();
    let mut contact = SoftContact::new();
    let found = contact.detect(&surfaces, &rows, &[], &SoftContactSettings::default());
    let bottom: Vec<usize> = (0..world[1].positions.len())
        .filter(|&v| (world[1].positions[v][1] as f64 - (0.04 - sink)).abs() < 1e-6)
        .collect();
    let mut hit: Vec<usize> = found
        .iter()
        .filter(|c| c.probe_body == 1 && c.probe_barycentric[0] == 1.0)
        .map(|c| c.probe[0] as usize)
        .collect();
    hit.sort_unstable();
    hit.dedup();
    let missing: Vec<usize> = bottom.iter().copied().filter(|v| hit.binary_search(v).is_err()).collect();
    let deepest = found.iter().map(|c| c.depth).fold(0.0, f64::max);
    println!("{} of {} bottom vertices in contact, deepest {deepest:.4} m", bottom.len() - missing.len(), bottom.len());
    assert!(!bottom.is_empty());
    assert!(missing.is_empty(), "bottom vertices not found in contact: {missing:?}");
    assert!(deepest < sink + 1e-4, "a contact {deepest} m deep where the blocks overlap {sink} m");
}

/// Rows for a bare triangle soup (detection between two bodies never asks for them).
struct NoRows;

impl ContactRows for NoRows {
    fn vertex_row(&self, _v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>) {
        nodes.clear();
        weights.clear();
    }
}

/// A downward-facing triangle at height `y` over the square `[x0, x0 + 0.1]` in x and z (its
/// corners at `x0`, `x0 + 0.1` and `z0 + 0.1`).
fn flat_triangle(x0: f32, y: f32) -> [[f32; 3]; 3] {
    [[x0, y, -0.01], [x0 + 0.1, y, -0.01], [x0, y, 0.09]]
}

/// Invariant: a triangle whose corners lie in different pieces is the surface of neither and
/// is left out (counted in `Skipped::straddling_triangles`). Where a cut severs a body but its
/// render surface stays joined, such a triangle stretches across the gap as the pieces part: in
/// `tumor_resection` driven by hand (CI's windowed run) with soft contact on, the organ's
/// vertices found them up to 5 cm "deep" the frame the piece came off, and their projection
/// flung both pieces (soft contact then took 2-3 s a step). Here one body has two pieces: a 4 cm
/// block (piece 0) and a triangle 5 mm under its top face, facing down (piece 1): the block's
/// top vertices are 5 mm behind it. Labelled all piece 1, the triangle is found (the control: it
/// would be a contact); with one corner labelled piece 0 it is left out and nothing is found.
#[test]
fn a_triangle_across_two_pieces_is_no_contact_surface() {
    let h = 0.01;
    let block = block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, Material::new(5.0e4, 0.3, 1000.0));
    let n = block.positions.len() as u32;
    let mut positions = block.positions.clone();
    positions.extend(flat_triangle(-0.01, 0.035));
    let mut triangles = block.surface.mesh().triangles.clone();
    triangles.push([n, n + 1, n + 2]);
    for (corner_piece, expect) in [(1u32, true), (0, false)] {
        let mut vertex_piece = vec![0u32; n as usize];
        vertex_piece.extend([1, 1, corner_piece]);
        let surface = bare_surface(0, &positions, &triangles, &vertex_piece, h, 0.0);
        let mut contact = SoftContact::new();
        let found =
            contact.detect(&[surface], &[&block.surface as &dyn ContactRows], &[], &SoftContactSettings::default());
        let across = found.iter().filter(|c| c.probe_piece != c.triangle_piece).count();
        let skipped = contact.skipped().clone();
        println!("third corner in piece {corner_piece}: {across} contacts across the pieces; skipped {skipped:?}");
        if expect {
            assert!(across > 0, "the control found no contact: the test would not see the triangle");
            assert_eq!(skipped.straddling_triangles, 0);
        } else {
            assert_eq!(across, 0, "a triangle across two pieces was taken as a surface");
            assert_eq!(skipped.straddling_triangles, 1);
        }
    }
}

/// Invariant: a vertex is inside a body only over the triangle it is nearest to, not under the
/// plane of a far one. A 4 cm block and a separate body, one triangle facing down 1 cm under the
/// block's top: over the block (the control) its top vertices are 1 cm deep; moved 6 cm to the
/// side, with the other body's motion of 10 cm a step widening the capture radius to 11 cm, the
/// top vertices are still under its plane but 6-10 cm beside it, and no contact may be found
/// (before, each was a contact 1 cm deep: in the hand-driven `tumor_resection` the organ's bottom
/// found a triangle of the lifted piece 16 cm away, 7 cm "deep").
#[test]
fn a_vertex_under_a_far_triangles_plane_is_not_inside_it() {
    let h = 0.01;
    let block = block([0.0, 0.0, 0.0], [0.04, 0.04, 0.04], h, Material::new(5.0e4, 0.3, 1000.0));
    for (x0, expect) in [(-0.01f32, true), (0.10, false)] {
        let positions = flat_triangle(x0, 0.03).to_vec();
        let triangles = [[0u32, 1, 2]];
        let other = bare_surface(1, &positions, &triangles, &[], h, 0.1);
        let surfaces = [block.contact_surface(0, h, 0.0, 0.5), other];
        let rows: [&dyn ContactRows; 2] = [&block.surface, &NoRows];
        let mut contact = SoftContact::new();
        let found = contact.detect(&surfaces, &rows, &[], &SoftContactSettings::default());
        let deepest = found.iter().map(|c| c.depth).fold(0.0, f64::max);
        println!("triangle from x = {x0}: {} contacts, deepest {deepest:.4} m", found.len());
        if expect {
            assert!(!found.is_empty(), "the control found no contact");
            assert!(deepest < 0.01 + 1e-4, "a contact {deepest} m deep where the overlap is 1 cm");
        } else {
            assert!(found.is_empty(), "{} contacts under a triangle 6 cm to the side", found.len());
        }
    }
}
