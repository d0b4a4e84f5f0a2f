//! Building bodies: volumes and masses, the padded rows' invariants, and the memory budget.

use bevy_efg::prelude::*;

/// The discretised volume (sum of integration weights) equals the shape's: exactly for a box
/// aligned with the grid; for curved shapes within the sub-sampling error, bounded by the
/// boundary cells' share of the volume divided by the 4 samples per edge (measured ~0.3-1%,
/// bounded at 3%). Mass is rho V to round-off (the lumping spreads each point's mass exactly).
#[test]
fn volume_and_mass() {
    let mat = Material::new(1e4, 0.4, 1000.0);
    let cases = [
        (Shape::Cuboid { min: [0.0; 3], max: [0.1, 0.05, 0.04] }, 0.01, 1e-12),
        (Shape::Sphere { center: [0.0; 3], radius: 0.05 }, 0.008, 0.03),
        (Shape::Torus { center: [0.0; 3], major: 0.06, minor: 0.02 }, 0.005, 0.03),
        (Shape::Mesh(TriMesh::torus([0.0; 3], 0.06, 0.02, 96, 48)), 0.005, 0.03),
    ];
    for (shape, h, tol) in cases {
        let m = EfgModel::<f64>::build(&shape, mat, &BuildSettings::new(h)).unwrap();
        let rel = m.volume() / m.shape_volume() - 1.0;
        println!("{}: {} cells, volume error {:+.3}%", name(&shape), m.cell_count(), rel * 100.0);
        assert!(rel.abs() < tol, "{shape:?}: {rel}");
        assert!((m.total_mass() / (1000.0 * m.volume()) - 1.0).abs() < 1e-12);
        assert!(m.masses().iter().all(|&x| x > 0.0));
    }
}

fn name(s: &Shape) -> &'static str {
    match s {
        Shape::Cuboid { .. } => "box",
        Shape::Sphere { .. } => "sphere",
        Shape::Torus { .. } => "torus",
        Shape::Mesh(_) => "mesh torus",
    }
}

/// The analytic torus and the same torus as a 96 x 48 triangle mesh voxelise to nearly the same
/// body: cell counts within 2% (the tessellation is 0.1% smaller in volume, which shifts a few
/// boundary cells across the min-fraction threshold).
#[test]
fn mesh_and_analytic_agree() {
    let mat = Material::soft_tissue();
    let s = BuildSettings::new(0.005);
    let a = EfgModel::<f32>::build(&Shape::Torus { center: [0.0; 3], major: 0.06, minor: 0.02 }, mat, &s).unwrap();
    let b = EfgModel::<f32>::build(&Shape::Mesh(TriMesh::torus([0.0; 3], 0.06, 0.02, 96, 48)), mat, &s).unwrap();
    let r = b.cell_count() as f64 / a.cell_count() as f64;
    assert!((r - 1.0).abs() < 0.02, "{} vs {}", a.cell_count(), b.cell_count());
}

/// Padded rows: every length within capacity, padding filled with the sentinel, and the inverse
/// adjacency lists every (point, slot) pair exactly once, under the right node.
#[test]
fn rows_and_inverse_adjacency_agree() {
    for q in [Quadrature::OnePoint, Quadrature::Gauss2] {
        let shape = Shape::Sphere { center: [0.0; 3], radius: 0.04 };
        let m =
            EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01).quadrature(q)).unwrap();
        let rows = m.point_nodes();
        let cap = rows.capacity();
        let mut seen = vec![0u8; m.point_count() * cap];
        for n in 0..m.node_count() {
            for &s in m.node_slots().row(n) {
                let (p, slot) = (s as usize / cap, s as usize % cap);
                assert!(slot < rows.len(p));
                assert_eq!(rows.row(p)[slot] as usize, n);
                seen[s as usize] += 1;
            }
        }
        for p in 0..m.point_count() {
            assert!(rows.len(p) >= 4 && rows.len(p) <= cap);
            for s in 0..cap {
                let expect = u8::from(s < rows.len(p));
                assert_eq!(seen[p * cap + s], expect, "point {p} slot {s}");
                if s >= rows.len(p) {
                    assert_eq!(rows.data()[p * cap + s], u32::MAX);
                }
            }
        }
        if q == Quadrature::OnePoint {
            assert!((0..m.point_count()).all(|p| rows.len(p) == 8), "a cell centre sees exactly its 8 corners");
        }
    }
}

/// Memory: the whole f32 body (padded rows, node state, CG vectors, per-point rotations and force
/// slots) stays under 1 KiB per cell on the 20k-cell torus of the benchmark.
#[test]
fn f32_body_is_under_one_kib_per_cell() {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let m = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.0145)).unwrap();
    let cells = m.cell_count();
    let body = EfgBody::new(m, SolverSettings::default()).unwrap();
    let per_cell = body.memory_bytes() as f64 / cells as f64;
    println!("{cells} cells: {per_cell:.0} bytes per cell");
    assert!(per_cell < 1024.0, "{per_cell}");
}

/// Upload accounting: a fresh model is all dirty (batched = full), a cleared one uploads nothing.
#[test]
fn upload_bytes_start_full_and_clear() {
    let mut m = EfgModel::<f32>::build(
        &Shape::Sphere { center: [0.0; 3], radius: 0.04 },
        Material::soft_tissue(),
        &BuildSettings::new(0.01),
    )
    .unwrap();
    let b = m.upload_bytes();
    assert_eq!(b.batched, b.full);
    m.clear_dirty();
    assert_eq!(m.upload_bytes().batched, 0);
}
