//! The render surface mapped onto the nodes: linear fields reproduced, normals right, and after a
//! cut each side of the surface mapped only to the nodes on its side.

use bevy_efg::model::NO_INDEX;
use bevy_efg::prelude::*;
use glam::DVec3;

fn sphere_body() -> (EfgModel<f64>, TriMesh) {
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.05 };
    let m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.008)).unwrap();
    (m, TriMesh::uv_sphere([0.0; 3], 0.0495, 48, 24))
}

/// MLS reproduces linear fields, so a linear displacement of the nodes moves every surface
/// vertex exactly by that field: to 1e-12 of the field's size (f64 round-off).
#[test]
fn linear_field_moves_the_surface_exactly() {
    let (m, mesh) = sphere_body();
    let s = SurfaceMapping::new(&m, mesh).unwrap();
    let field = |p: [f64; 3]| [0.1 * p[0] + 0.02 * p[1] + 1e-3, -0.05 * p[2] + 2e-3, 0.03 * p[0] - 0.04 * p[1]];
    let u: Vec<[f64; 3]> = m.node_positions().iter().map(|p| field(*p)).collect();
    let mut x = Vec::new();
    s.positions_into(&u, &mut x).unwrap();
    for (v, p) in s.mesh().positions.iter().enumerate() {
        let f = field(*p);
        for a in 0..3 {
            assert!((x[v][a] - (p[a] + f[a])).abs() < 1e-12 * 0.01, "vertex {v}");
        }
    }
    let n = s.normals(&x).unwrap();
    let radial = s
        .mesh()
        .positions
        .iter()
        .zip(&n)
        .map(|(p, n)| DVec3::from(*p).normalize().dot(DVec3::from(*n)))
        .fold(1.0, f64::min);
    // (the field stretches the sphere by at most 10%, so normals stay within ~6 degrees of radial)
    assert!(radial > 0.99, "{radial}");
}

/// A 50k-triangle torus surface maps onto a 20k-cell torus body, every row within capacity; a
/// small cut re-maps a few vertices, and the batched upload of the mapping moves at least 90%
/// fewer bytes than a full one (vertices are in Morton order, so the touched ones share batches).
#[test]
fn fifty_thousand_triangle_surface_maps() {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let mut m = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.0145)).unwrap();
    let mesh = TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100);
    assert_eq!(mesh.triangles.len(), 50_000);
    let t = std::time::Instant::now();
    let s = SurfaceMapping::new(&m, mesh).unwrap();
    println!("mapped 50k triangles onto {} cells in {:.0} ms", m.cell_count(), t.elapsed().as_secs_f64() * 1e3);
    let rows = s.vertex_nodes();
    assert!((0..s.mesh().positions.len()).all(|v| rows.len(v) >= 4 && rows.len(v) <= rows.capacity()));
    let mut s = s;
    s.clear_dirty();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.01), DVec3::new(0.0, 0.0, 0.01)).unwrap();
    let r = m
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.3, 0.105, 0.0)),
            &Pose::from_translation(DVec3::new(0.3, 0.07, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    let changed = s.update_after_cut(&m, &r).unwrap();
    let up = s.upload_bytes();
    let saving = 1.0 - up.batched as f64 / up.full as f64;
    println!(
        "small cut: {changed} vertices re-mapped, surface upload {} B vs {} B ({:.1}% saved)",
        up.batched,
        up.full,
        saving * 100.0
    );
    assert!(changed > 0 && saving >= 0.9, "{saving}");
}

/// After a clean cut through the sphere at x = 0.0013, every vertex left of the cut is mapped
/// only to nodes left of it (or on it) and vice versa.
#[test]
fn each_side_follows_its_own_nodes_after_a_cut() {
    let (mut m, mesh) = sphere_body();
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    s.clear_dirty();
    let plane = 0.0013;
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.06), DVec3::new(0.0, 0.0, 0.06)).unwrap();
    let r = m
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(plane, 0.07, 0.0)),
            &Pose::from_translation(DVec3::new(plane, -0.07, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    assert_eq!(r.fragments.len(), 2);
    let changed = s.update_after_cut(&m, &r).unwrap();
    println!("{changed} vertices re-mapped");
    assert!(changed > 0);
    for (v, p) in s.mesh().positions.iter().enumerate() {
        for &n in s.vertex_nodes().row(v) {
            let xn = m.node_positions()[n as usize][0];
            if p[0] < plane - 1e-9 {
                assert!(xn <= plane, "vertex {v} at x = {} sees node at x = {xn}", p[0]);
            } else if p[0] > plane + 1e-9 {
                assert!(xn >= plane, "vertex {v} at x = {} sees node at x = {xn}", p[0]);
            }
        }
    }
}

/// The connected pieces of a mesh (triangles sharing a vertex), each as its own mesh.
fn pieces(m: &TriMesh) -> Vec<TriMesh> {
    let n = m.positions.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    for t in &m.triangles {
        let a = find(&mut parent, t[0] as usize);
        for &v in &t[1..] {
            let b = find(&mut parent, v as usize);
            parent[b] = a;
        }
    }
    let mut groups: std::collections::BTreeMap<usize, Vec<[u32; 3]>> = Default::default();
    for t in &m.triangles {
        let r = find(&mut parent, t[0] as usize);
        groups.entry(r).or_default().push(*t);
    }
    groups.into_values().map(|tris| TriMesh::new(m.positions.clone(), tris)).collect()
}

/// Invariant: a blade swept clean through the sphere splits its render surface into two pieces,
/// each closed and consistently oriented (every edge used once each way), and the volume they
/// enclose together equals the uncut surface's to 1e-9 relative: the two caps are the same
/// triangles with opposite orientations, so they cancel up to f64 round-off. Each cap vertex
/// follows its own side: pulling the two halves apart opens a gap between the caps.
#[test]
fn a_cut_through_splits_the_surface_into_closed_pieces() {
    let (mut m, mesh) = sphere_body();
    let v0 = mesh.signed_volume();
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.1), DVec3::new(0.0, 0.0, 0.1)).unwrap();
    let r = m
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.003, 0.08, 0.0)),
            &Pose::from_translation(DVec3::new(0.003, -0.08, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    assert_eq!(r.fragments.len(), 2);
    s.update_after_cut(&m, &r).unwrap();
    assert_eq!(s.splits_skipped(), 0);
    let split = s.mesh();
    split.validate().expect("closed and oriented after the cut");
    let p = pieces(split);
    assert_eq!(p.len(), 2, "two pieces");
    for piece in &p {
        piece.validate().expect("each piece closed");
    }
    let v1: f64 = p.iter().map(|q| q.signed_volume()).sum();
    println!(
        "cut through: {} -> {} vertices, {} -> {} triangles; piece volumes {:.4e} + {:.4e} = {:.6e} (uncut {v0:.6e})",
        s.base_mesh().positions.len(),
        split.positions.len(),
        s.base_mesh().triangles.len(),
        split.triangles.len(),
        p[0].signed_volume(),
        p[1].signed_volume(),
        v1
    );
    assert!((v1 - v0).abs() < 1e-9 * v0, "volume {v1} vs {v0}");
    // pull the halves apart: nodes right of the cut move +x by 1 cm, left ones -x
    let u: Vec<[f64; 3]> =
        m.node_positions().iter().map(|p| [if p[0] > 0.003 { 0.01 } else { -0.01 }, 0.0, 0.0]).collect();
    let mut x = Vec::new();
    s.positions_into(&u, &mut x).unwrap();
    let opened = p.iter().map(|q| TriMesh::new(x.clone(), q.triangles.clone()));
    let xs: Vec<(f64, f64)> = opened
        .map(|q| {
            let used: Vec<f64> = q.triangles.iter().flatten().map(|&v| q.positions[v as usize][0]).collect();
            (used.iter().cloned().fold(f64::INFINITY, f64::min), used.iter().cloned().fold(f64::NEG_INFINITY, f64::max))
        })
        .collect();
    let gap = (xs[0].0 - xs[1].1).max(xs[1].0 - xs[0].1);
    println!("pieces span x {:?}: gap {gap:.4} m", xs);
    assert!(gap > 0.015, "the caps separate with their sides: gap {gap}");
}

/// Invariant: a render vertex lying exactly on a cut is split too. A box whose surface has a
/// ring of vertices exactly on the plane x = 0 is cut clean through along that plane: its
/// surface falls into two pieces, each closed and consistently oriented, and pulling the halves
/// of the body 2 cm apart opens a gap of (nearly) 2 cm between them: every vertex follows its own
/// side (before, the vertices on the cut were split from neither side, so the two sides stayed
/// one surface joined at them).
#[test]
fn a_vertex_exactly_on_the_cut_is_split_too() {
    let (min, max) = ([-0.04, -0.02, -0.02], [0.04, 0.02, 0.02]);
    let mut m =
        EfgModel::<f64>::build(&Shape::Cuboid { min, max }, Material::soft_tissue(), &BuildSettings::new(0.008))
            .unwrap();
    let mesh = TriMesh::cuboid_subdivided(min, max, 8);
    let on_cut = mesh.positions.iter().filter(|p| p[0] == 0.0).count();
    assert!(on_cut >= 8, "the mesh has vertices exactly on x = 0 ({on_cut})");
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.1), DVec3::new(0.0, 0.0, 0.1)).unwrap();
    let r = m
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.0, 0.08, 0.0)),
            &Pose::from_translation(DVec3::new(0.0, -0.08, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    s.update_after_cut(&m, &r).unwrap();
    let split = s.mesh();
    split.validate().expect("closed and oriented after the cut");
    let p = pieces(split);
    println!(
        "{on_cut} vertices on the cut; {} fragments of the body, {} pieces of the surface",
        r.fragments.len(),
        p.len()
    );
    assert_eq!(p.len(), 2, "two pieces of surface");
    for piece in &p {
        piece.validate().expect("each piece closed");
    }
    // pull the halves apart, each node with its piece of the body (nodes on x = 0 belong to
    // the side the sheet faces): no triangle may span the gap
    let far =
        (0..m.node_count()).max_by(|&a, &b| m.node_positions()[a][0].total_cmp(&m.node_positions()[b][0])).unwrap();
    let plus = m.fragment_label(far);
    let u: Vec<[f64; 3]> =
        (0..m.node_count()).map(|i| [if m.fragment_label(i) == plus { 0.01 } else { -0.01 }, 0.0, 0.0]).collect();
    let mut x = Vec::new();
    s.positions_into(&u, &mut x).unwrap();
    let span = |q: &TriMesh| {
        let xs: Vec<f64> = q.triangles.iter().flatten().map(|&v| x[v as usize][0]).collect();
        (xs.iter().cloned().fold(f64::INFINITY, f64::min), xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max))
    };
    let (a, b) = (span(&p[0]), span(&p[1]));
    let gap = (a.0 - b.1).max(b.0 - a.1);
    println!("pieces span x {a:?} and {b:?}: gap {gap:.4} m");
    assert!(gap > 0.015, "the pieces separate with their sides: gap {gap} m");
}

/// Invariant: a cut that stops halfway (an incision) leaves the surface closed, oriented and in
/// one piece.
#[test]
fn an_incision_keeps_the_surface_closed_and_whole() {
    let (mut m, mesh) = sphere_body();
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.1), DVec3::new(0.0, 0.0, 0.1)).unwrap();
    let r = m
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.003, 0.08, 0.0)),
            &Pose::from_translation(DVec3::new(0.003, 0.01, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    assert_eq!(r.fragments.len(), 1);
    s.update_after_cut(&m, &r).unwrap();
    s.mesh().validate().expect("closed and oriented");
    assert!(s.mesh().positions.len() > s.base_mesh().positions.len(), "the incision split triangles");
    assert_eq!(pieces(s.mesh()).len(), 1);
}

/// Invariant: the triangles' slots (`SurfaceMapping::triangle_slot`, what a GPU copy of the
/// triangles is indexed by) are a permutation of their numbers after every cut, and every base
/// triangle no cut touched keeps its own number as its slot through later cuts: after two
/// incisions into the sphere, each slot is taken once, a slot below the base's triangle count
/// holds either its base triangle unchanged or a piece of it (a triangle with a split vertex),
/// and the base triangles kept whole are all but the few the cuts split. Exact (indices).
#[test]
fn untouched_triangles_keep_their_slot_through_cuts() {
    let (mut m, mesh) = sphere_body();
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.1), DVec3::new(0.0, 0.0, 0.1)).unwrap();
    for x in [0.003, -0.021] {
        let r = m
            .cut(
                &blade,
                &Pose::from_translation(DVec3::new(x, 0.08, 0.0)),
                &Pose::from_translation(DVec3::new(x, 0.01, 0.0)),
                &CutSettings::default(),
            )
            .unwrap();
        s.update_after_cut(&m, &r).unwrap();
        let (base, now) = (s.base_mesh(), s.mesh());
        let (nb, n0, nt) = (base.triangles.len(), base.positions.len() as u32, now.triangles.len());
        let mut taken = vec![false; nt];
        let mut kept = 0;
        for (t, tri) in now.triangles.iter().enumerate() {
            let slot = s.triangle_slot(t);
            assert!(slot < nt && !std::mem::replace(&mut taken[slot], true), "slot {slot} of triangle {t}");
            if slot < nb {
                let whole = *tri == base.triangles[slot];
                assert!(whole || tri.iter().any(|&v| v >= n0), "slot {slot}: neither its base triangle nor a piece");
                kept += usize::from(whole);
            }
        }
        let split = nb - kept;
        println!("cut at x = {x}: {nt} triangles, {kept} of {nb} base triangles whole in their slots, {split} split");
        assert!(split > 0 && split < nb / 20, "{split} of {nb} base triangles split");
    }
}

/// Invariant: a split's renumbering (`SurfaceMapping::take_renumbering`, once tracked) says where each vertex
/// of the last numbering is now: after a second incision far from the first, every vertex the
/// first made (but its caps' centres) is found again at a vertex with the very same rest
/// position (exact: the first cut's crossings do not change), the base vertices stay where
/// they are, and no two old vertices land on one new one; a vertex is `NO_INDEX` only if no
/// vertex of the new split has its identity. Taking it clears it; nothing before the first
/// cut. Exact (indices and positions).
#[test]
fn a_split_says_where_each_vertex_went() {
    let (mut m, mesh) = sphere_body();
    let mut untracked = SurfaceMapping::new(&m, mesh.clone()).unwrap();
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    s.track_renumbering();
    assert!(s.take_renumbering().is_none(), "nothing cut yet");
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.1), DVec3::new(0.0, 0.0, 0.1)).unwrap();
    let n0 = s.base_mesh().positions.len();
    let mut before: Vec<[f64; 3]> = s.mesh().positions.clone();
    for (k, x) in [0.021, -0.021].into_iter().enumerate() {
        let r = m
            .cut(
                &blade,
                &Pose::from_translation(DVec3::new(x, 0.08, 0.0)),
                &Pose::from_translation(DVec3::new(x, 0.02, 0.0)),
                &CutSettings::default(),
            )
            .unwrap();
        s.update_after_cut(&m, &r).unwrap();
        untracked.update_after_cut(&m, &r).unwrap();
        assert!(untracked.take_renumbering().is_none(), "recorded only where tracked");
        assert_eq!(untracked.mesh().positions, s.mesh().positions, "tracking changes no split");
        let map = s.take_renumbering().expect("a split renumbers");
        assert!(s.take_renumbering().is_none(), "taking it clears it");
        assert_eq!(map.len(), before.len(), "one entry per vertex of the last numbering");
        let now = &s.mesh().positions;
        let mut hit = vec![false; now.len()];
        let (mut found, mut lost) = (0, 0);
        for (v, &w) in map.iter().enumerate() {
            if v < n0 {
                assert_eq!(w as usize, v, "a base vertex keeps its index");
                continue;
            }
            if w == NO_INDEX {
                lost += 1;
                continue;
            }
            found += 1;
            assert!(!std::mem::replace(&mut hit[w as usize], true), "two vertices went to {w}");
            assert_eq!(now[w as usize], before[v], "vertex {v} -> {w}: another point");
        }
        let caps = s.mesh().triangles[s.cap_triangles()].len();
        println!("cut {k}: {found} split vertices followed, {lost} not ({caps} cap triangles now)");
        if k == 1 {
            assert!(found > 0, "the first incision's vertices are followed");
            // only cap centres are not followed (one per cap loop of the first incision)
            assert!(lost <= 4, "{lost} of the first incision's vertices lost");
        }
        before = now.clone();
    }
}

/// Invariant: after a curved cut that separates a body, no render vertex is mapped to nodes of
/// two pieces. A vertical blade swept along a semicircle (radius 4 cm, from the slab's front
/// face round to it again) cuts a half disc out of a 10 x 2 x 10 cm slab; the outer piece's cut
/// face is concave towards the half disc, so the centre of its cap lies inside the half disc
/// (it used to be mapped there: pulling the half disc 5 cm away stretched the outer piece's cap
/// from 4.6 to 7.5 cm). Every vertex's nodes must share one piece, and pulling the pieces apart
/// no edge may grow by more than 5 mm (measured: none grows).
#[test]
fn a_curved_cut_leaves_no_vertex_between_two_pieces() {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.1, 0.02, 0.1] };
    let mut m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.005)).unwrap();
    let mut s = SurfaceMapping::new(&m, TriMesh::cuboid_subdivided([0.0; 3], [0.1, 0.02, 0.1], 20)).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, -0.01, 0.0), DVec3::new(0.0, 0.03, 0.0)).unwrap();
    // off the lattice: a render vertex lying exactly on the cut is not split (the caps of the
    // two sides then join through it)
    let (c, r) = (DVec3::new(0.0513, 0.0, -0.0041), 0.0407);
    let pose = |k: usize| {
        let a = std::f64::consts::PI * k as f64 / 36.0;
        Pose::from_translation(c + DVec3::new(-r * a.cos(), 0.0, r * a.sin()))
    };
    let mut pieces = 0;
    for k in 0..36 {
        let rep = m.cut(&blade, &pose(k), &pose(k + 1), &CutSettings::default()).unwrap();
        s.update_after_cut(&m, &rep).unwrap();
        pieces = rep.fragments.len();
    }
    assert_eq!(pieces, 2, "the half disc came off");
    assert_eq!(s.splits_skipped(), 0);
    let mut mixed = 0;
    for v in 0..s.mesh().positions.len() {
        let labels: std::collections::BTreeSet<u32> =
            s.vertex_nodes().row(v).iter().filter_map(|&n| m.fragment_label(n as usize)).collect();
        if labels.len() > 1 {
            mixed += 1;
        }
    }
    println!("{} vertices, {mixed} mapped to two pieces", s.mesh().positions.len());
    assert_eq!(mixed, 0);
    // pull the half disc 5 cm down: no edge of the rendered surface may then be longer than the
    // longest uncut one (a sheet across the gap would be ~5 cm)
    let centre =
        m.node_positions().iter().position(|p| (DVec3::from(*p) - DVec3::new(0.05, 0.01, 0.01)).length() < 0.004);
    let disc = centre.and_then(|n| m.fragment_label(n)).expect("a node in the half disc");
    let u: Vec<[f64; 3]> = (0..m.node_count())
        .map(|n| if m.fragment_label(n) == Some(disc) { [0.0, -0.05, 0.0] } else { [0.0; 3] })
        .collect();
    let mut x = Vec::new();
    s.positions_into(&u, &mut x).unwrap();
    let (rest, pulled) = (longest_edge(s.mesh(), &s.mesh().positions), longest_edge(s.mesh(), &x));
    println!("longest edge at rest {rest:.4} m, pulled apart {pulled:.4} m");
    assert!(pulled < rest + 0.005, "a triangle stretches across the gap: {pulled} m");
}

/// Invariant: an edge the cut crosses twice is split too, so no triangle joins two pieces. A
/// stroke driven by hand leaves the sheet folded over itself in the rest frame (the body deforms
/// between its steps, and each step's strip is mapped back from where the body was then): in
/// `tumor_resection` driven in a window, 27 render edges were crossed twice and 4 three times.
/// Those with an even count used to stay whole, though no node at either end sees across either
/// layer: the organ and the piece it lost stayed joined by their triangles, which stretched
/// across the gap as the pieces parted (pale strands in the window; soft contact found them from
/// centimetres away and flung the pieces apart). Here two strokes 2.5 mm apart, each right
/// through a 10 x 2 x 10 cm slab between two columns of its render vertices (5 mm apart), cross
/// those edges twice: the slab comes apart in two, no vertex is mapped to nodes of both, no
/// triangle has corners in both, and pulling one piece 5 cm away no edge grows by more than 5 mm.
#[test]
fn an_edge_crossed_twice_is_split() {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.1, 0.02, 0.1] };
    let mut m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.005)).unwrap();
    let mut s = SurfaceMapping::new(&m, TriMesh::cuboid_subdivided([0.0; 3], [0.1, 0.02, 0.1], 20)).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, -0.01, 0.0), DVec3::new(0.0, 0.03, 0.0)).unwrap();
    let mut pieces = 0;
    for x in [0.0512, 0.0537] {
        let pose = |k: usize| Pose::from_translation(DVec3::new(x, 0.0, -0.01 + 0.01 * k as f64));
        for k in 0..12 {
            let rep = m.cut(&blade, &pose(k), &pose(k + 1), &CutSettings::default()).unwrap();
            s.update_after_cut(&m, &rep).unwrap();
            pieces = rep.fragments.len();
        }
    }
    assert_eq!(pieces, 2, "the slab came apart in two");
    assert_eq!(s.splits_skipped(), 0);
    let label = |v: usize| -> std::collections::BTreeSet<u32> {
        s.vertex_nodes().row(v).iter().filter_map(|&n| m.fragment_label(n as usize)).collect()
    };
    let mixed = (0..s.mesh().positions.len()).filter(|&v| label(v).len() > 1).count();
    let across = s
        .mesh()
        .triangles
        .iter()
        .filter(|t| t.iter().flat_map(|&v| label(v as usize)).collect::<std::collections::BTreeSet<u32>>().len() > 1)
        .count();
    println!("{} vertices, {mixed} mapped to two pieces, {across} triangles across them", s.mesh().positions.len());
    assert_eq!(mixed, 0);
    assert_eq!(across, 0, "triangles join the two pieces");
    // pull the right piece 5 cm away along +x
    let right = m.node_positions().iter().position(|p| p[0] > 0.09).and_then(|n| m.fragment_label(n)).unwrap();
    let u: Vec<[f64; 3]> = (0..m.node_count())
        .map(|n| if m.fragment_label(n) == Some(right) { [0.05, 0.0, 0.0] } else { [0.0; 3] })
        .collect();
    let mut x = Vec::new();
    s.positions_into(&u, &mut x).unwrap();
    let (rest, pulled) = (longest_edge(s.mesh(), &s.mesh().positions), longest_edge(s.mesh(), &x));
    println!("longest edge at rest {rest:.4} m, pulled apart {pulled:.4} m");
    assert!(pulled < rest + 0.005, "a triangle stretches across the gap: {pulled} m");
}

/// Invariant: a long cutting session never runs the render surface out of room, and its work
/// does not grow with it. Forty strokes through the sphere in random planes (a fixed-seed
/// generator), each over six frames followed by `update_after_cut`: no split is ever skipped,
/// the vertex rows grow past the reserve (so the growth is exercised: half the mesh plus 1,024
/// rows are used up after a few strokes), after every stroke the split surface is closed and
/// consistently oriented, and the split's questions to the cut
/// (`SurfaceMapping::split_edges_asked`, a count, not a timing) over the last ten strokes are
/// within 1.35x of the first ten's.
#[test]
fn a_long_session_never_runs_out_of_vertex_rows() {
    let (mut m, mesh) = sphere_body();
    let reserve = mesh.positions.len() / 2 + 1024;
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut added = 0;
    let (mut ms, mut asked) = (Vec::new(), Vec::new());
    let (mut fresh_total, mut kept_total) = (0, 0);
    for k in 0..40 {
        // a random plane through the sphere: normal n, offset d; the blade spans it along t1
        // and sweeps along t2
        let n = DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize();
        let t1 = n.any_orthonormal_vector();
        let t2 = n.cross(t1);
        let c = n * (rnd() - 0.5) * 0.04;
        let blade = Blade::straight(c - 0.1 * t1, c + 0.1 * t1).unwrap();
        // over six frames, as a hand sweeps it
        let at = |f: usize| (0.08 - 0.16 * f as f64 / 6.0) * t2;
        let (mut stroke_asked, mut stroke_ms) = (0, 0.0);
        for f in 0..6 {
            let (a, b) = (Pose::from_translation(at(f)), Pose::from_translation(at(f + 1)));
            let r = m.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
            let t = std::time::Instant::now();
            added = s.update_after_cut(&m, &r).unwrap().max(added);
            stroke_ms += t.elapsed().as_secs_f64() * 1e3;
            stroke_asked += s.split_edges_asked();
        }
        ms.push(stroke_ms);
        asked.push(stroke_asked as f64);
        let (fresh, kept) = s.split_rows_mapped();
        fresh_total += fresh;
        kept_total += kept;
        assert_eq!(s.splits_skipped(), 0, "stroke {k}");
        s.mesh().validate().unwrap_or_else(|e| panic!("stroke {k}: the split surface is not closed: {e}"));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "surface update per stroke: first 10 {:.1} ms, last 10 {:.1} ms (printed, not asserted); split vertices mapped afresh {fresh_total}, kept {kept_total}",
        mean(&ms[..10]),
        mean(&ms[30..])
    );
    // the split's questions to the cut follow what each frame's blade touched, not the strokes
    // before (measured: 1.08x; asking every edge crossed twice again at each split, as one
    // version did, made it 1.71x and the session's cutting frames 2-4x slower by stroke 25)
    let (first, last) = (mean(&asked[..10]), mean(&asked[30..]));
    println!("questions to the cut per stroke: first 10 {first:.0}, last 10 {last:.0} ({:.2}x)", last / first);
    assert!(last < 1.35 * first, "the split's work grows with the session: {first:.0} -> {last:.0} questions a stroke");
    println!(
        "40 strokes: {} vertices ({} base, reserve {reserve}), rows grew {} times to {}",
        s.mesh().positions.len(),
        s.base_mesh().positions.len(),
        s.storage_grows(),
        s.vertex_nodes().rows()
    );
    assert!(s.storage_grows() >= 1, "the session should outgrow the reserve ({} vertices)", s.mesh().positions.len());
}

/// A prism of C-shaped cross-section (0.1 m square with a notch 7 x 4 cm open to +x), 0.1 m
/// tall in z, its walls subdivided every 2.5 cm.
fn c_prism() -> TriMesh {
    let c = [[0.0, 0.0], [0.1, 0.0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.07], [0.1, 0.07], [0.1, 0.1], [0.0, 0.1]];
    // the C triangulated by hand (counter-clockwise seen from +z)
    let face = [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 7], [4, 5, 6], [4, 6, 7]];
    let layers = 4;
    let mut positions = Vec::new();
    for l in 0..=layers {
        let z = 0.1 * l as f64 / layers as f64;
        positions.extend(c.iter().map(|p| [p[0], p[1], z]));
    }
    let id = |l: usize, k: usize| (l * 8 + k % 8) as u32;
    let mut triangles = Vec::new();
    for t in face {
        triangles.push([id(0, t[0]), id(0, t[2]), id(0, t[1])]); // bottom, facing -z
        triangles.push([id(layers, t[0]), id(layers, t[1]), id(layers, t[2])]); // top, +z
    }
    for l in 0..layers {
        for k in 0..8 {
            let (a, b, c2, d) = (id(l, k), id(l, k + 1), id(l + 1, k + 1), id(l + 1, k));
            triangles.push([a, b, c2]);
            triangles.push([a, c2, d]);
        }
    }
    TriMesh::new(positions, triangles)
}

/// Invariant: the cap of a non-convex cross-section does not fold. The C-shaped prism cut
/// across at z = 0.0512 (off its wall vertices' layers): every cap triangle of the lower piece faces +z and every one of the upper
/// piece -z (the cut sheet's normal, outward), and the caps tile the C's area exactly on each
/// side (0.0072 m^2, to 1e-9). A fan round the loop's centre, the caps before, folds here: the
/// C's centroid (4.4, 5.0) cm lies in the notch, outside the section. The smallest angle of the
/// cap triangles is at least 2 degrees (measured 2.7): the loop itself has segments of 1-5 mm
/// beside each wall's corner (where a wall's diagonal crosses the cut, 4.8% of the way along it)
/// next to ones of centimetres, so the thin triangles there are the loop's own; the refined cap's
/// interior is checked in `surface::cap`'s unit test (at least 25 degrees).
#[test]
fn a_c_shaped_cross_section_caps_without_folding() {
    let mesh = c_prism();
    mesh.validate().expect("the test prism is closed");
    let shape = Shape::Mesh(mesh.clone());
    let mut m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    let mut s = SurfaceMapping::new(&m, mesh).unwrap();
    let blade = Blade::straight(DVec3::new(-0.05, 0.0, 0.0512), DVec3::new(0.15, 0.0, 0.0512)).unwrap();
    let r = m
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.0, 0.15, 0.0)),
            &Pose::from_translation(DVec3::new(0.0, -0.05, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    s.update_after_cut(&m, &r).unwrap();
    s.mesh().validate().expect("closed after the cut");
    let caps = s.cap_triangles();
    assert!(!caps.is_empty(), "the cut made caps");
    let x = &s.mesh().positions;
    let (mut area_lo, mut area_hi, mut min_angle) = (0.0, 0.0, f64::MAX);
    for t in &s.mesh().triangles[caps.clone()] {
        let [a, b, c] = t.map(|v| DVec3::from(x[v as usize]));
        let n = (b - a).cross(c - a);
        let below = s.vertex_origin(t[0] as usize);
        let lower = s.mesh().positions[below as usize][2] < 0.0512;
        let facing = if lower { n.z } else { -n.z };
        assert!(facing > 0.0, "cap triangle {t:?} ({} piece) faces {n:?}", if lower { "lower" } else { "upper" });
        if lower {
            area_lo += 0.5 * n.length();
        } else {
            area_hi += 0.5 * n.length();
        }
        let ang = |o: DVec3, p: DVec3, q: DVec3| (p - o).angle_between(q - o);
        min_angle = min_angle.min(ang(a, b, c)).min(ang(b, c, a)).min(ang(c, a, b));
    }
    println!(
        "C section: {} cap triangles, areas {area_lo:.6} / {area_hi:.6} m^2 (exact 0.0072), smallest angle {:.1} degrees",
        caps.len(),
        min_angle.to_degrees()
    );
    assert!((area_lo - 0.0072).abs() < 1e-9 && (area_hi - 0.0072).abs() < 1e-9, "{area_lo} {area_hi}");
    assert!(min_angle.to_degrees() > 2.0, "smallest cap angle {} degrees", min_angle.to_degrees());
}

/// The longest edge of `mesh`'s triangles with its vertices at `positions`.
fn longest_edge(mesh: &TriMesh, positions: &[[f64; 3]]) -> f64 {
    mesh.triangles
        .iter()
        .flat_map(|t| (0..3).map(move |k| (t[k], t[(k + 1) % 3])))
        .map(|(a, b)| DVec3::from(positions[a as usize]).distance(DVec3::from(positions[b as usize])))
        .fold(0.0, f64::max)
}
