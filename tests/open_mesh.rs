//! Meshes as users bring them: unwelded exports, small holes, cracks, flipped triangles, and a
//! mesh too open to fill. The core welds coincident vertices, repairs small defects (winding
//! numbers decide inside where a line's crossings are inconsistent) and refuses a sheet.

use bevy_efg::prelude::*;

/// An organ-sized ball (r = 0.1 m) as a 48 x 24 UV sphere, at about 30 cells across.
fn ball() -> TriMesh {
    TriMesh::uv_sphere([0.0, 0.0, 0.0], 0.1, 48, 24)
}

const H: f64 = 0.2 / 30.0;

fn build(m: TriMesh) -> Result<EfgModel<f64>, EfgError> {
    EfgModel::<f64>::build(&Shape::Mesh(m), Material::soft_tissue(), &BuildSettings::new(H))
}

/// Invariant: an export with a vertex per triangle corner (as OBJ and STL writers often produce)
/// welds into the closed mesh and builds the same body: same cells, same volume to round-off;
/// nothing is reported as repaired.
#[test]
fn an_unwelded_export_builds_like_the_welded_mesh() {
    let m = ball();
    let mut soup = TriMesh::default();
    for t in &m.triangles {
        let base = soup.positions.len() as u32;
        soup.positions.extend(t.map(|i| m.positions[i as usize]));
        soup.triangles.push([base, base + 1, base + 2]);
    }
    assert!(soup.validate().is_err(), "the soup itself is not closed");
    let a = build(m).unwrap();
    let b = build(soup).unwrap();
    assert_eq!(a.cell_count(), b.cell_count());
    assert!((a.volume() - b.volume()).abs() < 1e-12 * a.volume());
    assert_eq!(b.mesh_defects(), None);
}

/// The ball with the six triangles around one vertex removed: a hole on the -x side of the
/// equator, where lines of samples along x enter the body (vertex 553: ring 12, longitude pi).
fn holed_ball() -> TriMesh {
    let mut m = ball();
    m.triangles.retain(|t| !t.contains(&553));
    m
}

/// The ball with a crack: the seam at longitude pi between rings 8 and 16 opened 0.5 mm in y
/// (the triangles on one side use copies of the seam's vertices), so welding cannot close it.
fn cracked_ball() -> TriMesh {
    let closed = ball();
    let mut m = closed.clone();
    let segments = 48u32;
    let mut copy = std::collections::HashMap::new();
    for r in 8..=16u32 {
        let v = 1 + (r - 1) * segments + 24;
        let mut p = m.positions[v as usize];
        p[1] -= 5e-4;
        m.positions.push(p);
        copy.insert(v, m.positions.len() as u32 - 1);
    }
    for t in m.triangles.iter_mut() {
        // triangles on the seam's -y side take the copies (longitude pi has y = 0, x < 0)
        let y: f64 = t.iter().map(|&i| closed.positions[i as usize][1]).sum::<f64>() / 3.0;
        if y < 0.0 && t.iter().any(|i| copy.contains_key(i)) {
            for i in t.iter_mut() {
                if let Some(&j) = copy.get(i) {
                    *i = j;
                }
            }
        }
    }
    m
}

/// Invariant: a ball with a hole (six triangles around a vertex removed) or with a crack (a
/// seam of 8 edges opened 0.5 mm) builds, reports its defects, and gives the closed ball's
/// body: cells within 0.2% and volume within 0.5%. Where the tolerance comes from: winding
/// numbers only hesitate within about a hole's width of the hole, a region under 0.1% of the
/// ball here. Without the repair (crossing parity alone) the lines of samples entering through
/// the hole lose their whole chord: measured so, the hole gave -1.9% cells and -2.4% volume,
/// which this test catches.
#[test]
fn small_holes_and_cracks_build_with_a_warning() {
    let closed = build(ball()).unwrap();
    let v0 = closed.volume();
    let c0 = closed.cell_count() as f64;
    for (name, mesh) in [("a hole", holed_ball()), ("a crack", cracked_ball())] {
        let d = mesh.defects().unwrap();
        println!("{name}: {d}");
        assert!(d.boundary_edges >= 6 && d.holes == 1, "{name}: {d}");
        let m = build(mesh).unwrap();
        let rep = m.mesh_defects().expect("the defects are reported");
        assert_eq!(rep, d);
        let rel = m.volume() / v0 - 1.0;
        let cells = m.cell_count() as f64 / c0 - 1.0;
        println!(
            "{name}: {} cells ({:+.3}% of the closed ball's), volume {:+.3}%",
            m.cell_count(),
            cells * 100.0,
            rel * 100.0
        );
        assert!(rel.abs() < 5e-3, "{name}: volume {rel}");
        assert!(cells.abs() < 2e-3, "{name}: cells {cells}");
    }
}

/// Invariant: flipped triangles are turned back before the inside test: a ball with 20 of its
/// triangles flipped builds the closed ball's body exactly (same cells, same volume).
#[test]
fn flipped_triangles_are_reoriented() {
    let closed = build(ball()).unwrap();
    let mut m = ball();
    for t in m.triangles.iter_mut().step_by(57).take(20) {
        t.swap(1, 2);
    }
    let d = m.defects().unwrap();
    assert!(d.misoriented_edges >= 20 && d.boundary_edges == 0, "{d}");
    let b = build(m).unwrap();
    assert_eq!(b.cell_count(), closed.cell_count());
    assert!((b.volume() - closed.volume()).abs() < 1e-9 * closed.volume());
}

/// Invariant: a mostly open mesh is refused with a clear error: a single square sheet (holes
/// 100% of its area) and a hemispherical bowl (50%); and with `OpenMeshPolicy::Refuse` even a
/// small hole is refused as `OpenMesh`.
#[test]
fn mostly_open_meshes_are_refused() {
    let mut sheet = TriMesh::cuboid_subdivided([0.0; 3], [0.2, 0.2, 0.2], 8);
    // keep the z = 0 face only
    sheet.triangles.retain(|t| t.iter().all(|&i| sheet.positions[i as usize][2] == 0.0));
    let mut bowl = ball();
    bowl.triangles.retain(|t| t.iter().all(|&i| bowl.positions[i as usize][2] <= 1e-12));
    for (name, m) in [("sheet", sheet), ("bowl", bowl)] {
        let d = m.defects().unwrap();
        match build(m) {
            Err(e @ EfgError::MeshTooOpen { .. }) => println!("{name}: {e}"),
            other => panic!("{name} ({d}): {other:?}"),
        }
    }
    let holed = holed_ball();
    let strict = BuildSettings::new(H).open_mesh(OpenMeshPolicy::Refuse);
    let r = EfgModel::<f64>::build(&Shape::Mesh(holed), Material::soft_tissue(), &strict);
    assert!(matches!(r, Err(EfgError::OpenMesh { .. })), "{r:?}");
}

/// Invariant: a repaired body steps and cuts like any other: the ball with a hole, its
/// render surface mapped as it is (with its hole), steps 30 times under gravity with finite
/// positions and is severed by a stroke through its middle into two pieces.
#[test]
fn a_repaired_body_steps_and_cuts() {
    let holed = holed_ball();
    let mut model =
        EfgModel::<f32>::build(&Shape::Mesh(holed.clone()), Material::soft_tissue(), &BuildSettings::new(H)).unwrap();
    model.fix_nodes_where(|p| p[1] < -0.09);
    let mut surface = SurfaceMapping::new(&model, holed).unwrap();
    let mut body = EfgBody::new(model, SolverSettings::default()).unwrap();
    body.set_gravity([0.0, -9.81, 0.0]).unwrap();
    for _ in 0..30 {
        body.step(1.0 / 60.0).unwrap();
    }
    let blade = Blade::straight(glam::DVec3::new(0.0, 0.0, -0.2), glam::DVec3::new(0.0, 0.0, 0.2)).unwrap();
    let from = Pose::from_translation(glam::DVec3::new(0.0, 0.2, 0.0));
    let to = Pose::from_translation(glam::DVec3::new(0.0, -0.2, 0.0));
    let report = body.cut(&blade, &from, &to, &CutSettings::default()).unwrap();
    surface.update_after_cut(body.model(), &report).unwrap();
    assert_eq!(report.fragments.len(), 2, "{:?}", report.fragments.len());
    for _ in 0..10 {
        body.step(1.0 / 60.0).unwrap();
    }
    let mut x = Vec::new();
    surface.positions_into(body.displacements(), &mut x).unwrap();
    assert!(x.iter().all(|p| p.iter().all(|c| c.is_finite())));
}

/// Invariant: the volume of a mesh with its holes capped does not depend on where the origin is
/// (the plain signed volume of an open mesh does), and for the ball with a hole it is the closed
/// ball's to within the flat cap's sag over the hole: 2e-3 relative (the hole is 0.4% of the
/// surface; a spherical cap that wide holds far less).
#[test]
fn a_holed_mesh_volume_is_capped_and_origin_free() {
    let closed = ball().signed_volume();
    let holed = holed_ball();
    let mut moved = holed.clone();
    moved.positions.iter_mut().for_each(|p| {
        p[0] += 1.0;
        p[1] += 2.0;
        p[2] -= 3.0;
    });
    let (a, b) = (holed.capped_volume(), moved.capped_volume());
    println!(
        "closed {closed:.6e}, holed capped {a:.6e}, moved {b:.6e}; plain {:.6e} vs {:.6e}",
        holed.signed_volume(),
        moved.signed_volume()
    );
    assert!((a - b).abs() < 1e-12 * closed.abs().max(1.0) + 1e-12);
    assert!((a / closed - 1.0).abs() < 2e-3, "{a} vs {closed}");
    assert!((holed.signed_volume() - moved.signed_volume()).abs() > 1e-4, "the plain one moves");
}
