//! Every way a user can hand us bad input gets its own typed error, never a panic.

use bevy_efg::prelude::*;

fn cube() -> Shape {
    Shape::Cuboid { min: [0.0; 3], max: [0.1; 3] }
}

fn build(shape: &Shape, mat: Material, s: BuildSettings) -> Result<EfgModel<f64>, EfgError> {
    EfgModel::<f64>::build(shape, mat, &s)
}

/// Material: E <= 0 or NaN, nu outside [0, 0.5) (0.5 included), rho <= 0, negative damping.
#[test]
fn invalid_materials() {
    let s = BuildSettings::new(0.02);
    let ok = Material::soft_tissue();
    for e in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        assert!(matches!(
            build(&cube(), Material { youngs_modulus: e, ..ok }, s),
            Err(EfgError::InvalidYoungsModulus(_))
        ));
    }
    for nu in [0.5, 0.7, -0.1, f64::NAN] {
        assert!(matches!(
            build(&cube(), Material { poisson_ratio: nu, ..ok }, s),
            Err(EfgError::InvalidPoissonRatio(_))
        ));
    }
    for rho in [0.0, -5.0, f64::NAN] {
        assert!(matches!(build(&cube(), Material { density: rho, ..ok }, s), Err(EfgError::InvalidDensity(_))));
    }
    assert!(matches!(build(&cube(), ok.with_damping(-1.0, 0.0), s), Err(EfgError::InvalidDamping { .. })));
    assert!(matches!(build(&cube(), ok.with_damping(0.0, f64::NAN), s), Err(EfgError::InvalidDamping { .. })));
    assert!(build(&cube(), Material { poisson_ratio: 0.499, ..ok }, s).is_ok());
}

/// Meshes: empty, open, inconsistently oriented, NaN vertex, index out of range, zero volume.
/// A box missing one of its 12 triangles has a hole of 1/12 of its surface, more than the
/// default repair accepts (5%): refused as too open; under `OpenMeshPolicy::Refuse` it and a
/// box with a flipped triangle are refused as open (by default the flip is repaired).
#[test]
fn invalid_meshes() {
    let s = BuildSettings::new(0.02);
    let strict = s.open_mesh(OpenMeshPolicy::Refuse);
    let mat = Material::soft_tissue();
    assert_eq!(build(&Shape::Mesh(TriMesh::default()), mat, s).err(), Some(EfgError::EmptyMesh));
    let mut open = TriMesh::cuboid([0.0; 3], [0.1; 3]);
    open.triangles.remove(3);
    assert!(matches!(build(&Shape::Mesh(open.clone()), mat, s), Err(EfgError::MeshTooOpen { .. })));
    assert!(matches!(build(&Shape::Mesh(open), mat, strict), Err(EfgError::OpenMesh { .. })));
    let mut flipped = TriMesh::cuboid([0.0; 3], [0.1; 3]);
    flipped.triangles[5].swap(0, 1);
    assert!(matches!(build(&Shape::Mesh(flipped.clone()), mat, strict), Err(EfgError::OpenMesh { .. })));
    let repaired = build(&Shape::Mesh(flipped), mat, s).expect("a flipped triangle is repaired");
    assert_eq!(repaired.mesh_defects().map(|d| d.misoriented_edges), Some(3));
    let mut nan = TriMesh::cuboid([0.0; 3], [0.1; 3]);
    nan.positions[2][1] = f64::NAN;
    assert_eq!(build(&Shape::Mesh(nan), mat, s).err(), Some(EfgError::NonFiniteVertex(2)));
    let mut oob = TriMesh::cuboid([0.0; 3], [0.1; 3]);
    oob.triangles[0][2] = 99;
    assert!(matches!(build(&Shape::Mesh(oob), mat, s), Err(EfgError::IndexOutOfRange { index: 99, .. })));
    // Two back-to-back triangles: closed and oriented, but enclosing nothing.
    let flat = TriMesh::new(vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], vec![[0, 1, 2], [0, 2, 1]]);
    assert!(matches!(build(&Shape::Mesh(flat), mat, s), Err(EfgError::ZeroVolume(_))));
}

/// Primitives with bad parameters.
#[test]
fn invalid_primitives() {
    let s = BuildSettings::new(0.02);
    let mat = Material::soft_tissue();
    for shape in [
        Shape::Sphere { center: [0.0; 3], radius: -1.0 },
        Shape::Sphere { center: [f64::NAN, 0.0, 0.0], radius: 1.0 },
        Shape::Cuboid { min: [0.0; 3], max: [0.1, 0.0, 0.1] },
        Shape::Torus { center: [0.0; 3], major: 0.1, minor: 0.2 },
    ] {
        assert!(matches!(build(&shape, mat, s), Err(EfgError::InvalidShape(_))), "{shape:?}");
    }
}

/// Cell sizes: zero, negative, NaN, larger than the body, or so small the grid explodes.
#[test]
fn invalid_cell_sizes() {
    let mat = Material::soft_tissue();
    for h in [0.0, -0.01, f64::NAN, f64::INFINITY] {
        assert!(matches!(build(&cube(), mat, BuildSettings::new(h)), Err(EfgError::InvalidCellSize(_))), "{h}");
    }
    assert!(matches!(build(&cube(), mat, BuildSettings::new(0.5)), Err(EfgError::CellSizeTooLarge { .. })));
    assert!(matches!(build(&cube(), mat, BuildSettings::new(1e-5)), Err(EfgError::CellSizeTooSmall { .. })));
}

/// Settings that cannot give a well-posed model: a support too small for 4 nodes (singular
/// moment matrix, reported per point), a row capacity below what the supports need (overflow
/// reported, nothing written out of bounds), and out-of-range knobs.
#[test]
fn invalid_discretisations() {
    let mat = Material::soft_tissue();
    let r = build(&cube(), mat, BuildSettings::new(0.02).support_factor(0.8));
    assert!(matches!(r, Err(EfgError::SingularMoment { .. })), "{r:?}");
    let r = build(&cube(), mat, BuildSettings::new(0.02).support_factor(2.5).row_capacity(16));
    assert!(matches!(r, Err(EfgError::RowOverflow { capacity: 16, .. })), "{r:?}");
    // A thin plate: no cell is more than 10% inside, so none passes a 50% threshold.
    let plate = Shape::Cuboid { min: [0.0, 0.0, 0.0], max: [0.1, 0.1, 0.001] };
    let r = build(&plate, mat, BuildSettings { min_volume_fraction: 0.5, ..BuildSettings::new(0.02) });
    assert_eq!(r.err(), Some(EfgError::NoCells));
    for s in [
        BuildSettings::new(0.02).support_factor(f64::NAN),
        BuildSettings::new(0.02).jitter(0.9, 1),
        BuildSettings::new(0.02).hourglass(-1.0),
        BuildSettings::new(0.02).row_capacity(1000),
        BuildSettings { volume_samples: 3, ..BuildSettings::new(0.02) },
    ] {
        assert!(matches!(build(&cube(), mat, s), Err(EfgError::InvalidSetting(_))), "{s:?}");
    }
}

/// Run-time input: NaN time step, gravity, forces, displacements; unknown nodes; zero iterations.
#[test]
fn invalid_runtime_input() {
    let mut m = build(&cube(), Material::soft_tissue(), BuildSettings::new(0.02)).unwrap();
    let n = m.node_count();
    assert!(matches!(m.prescribe(n, [0.0; 3]), Err(EfgError::NodeOutOfRange { .. })));
    assert!(matches!(m.prescribe(0, [f64::NAN, 0.0, 0.0]), Err(EfgError::NonFiniteInput(_))));
    assert!(matches!(m.free(n + 3), Err(EfgError::NodeOutOfRange { .. })));
    let mut f = vec![[0.0; 3]; n];
    assert!(matches!(m.distribute_point_force([0.05; 3], [f64::NAN; 3], &mut f), Err(EfgError::NonFiniteInput(_))));
    assert!(matches!(m.shape_at([5.0; 3]), Err(EfgError::SingularMoment { .. })), "far outside the body");
    assert!(EfgBody::new(m.clone(), SolverSettings::default().max_iterations(0)).is_err());
    let mut body = EfgBody::new(m, SolverSettings::default()).unwrap();
    for dt in [0.0, -1.0, f64::NAN] {
        assert!(matches!(body.step(dt), Err(EfgError::NonFiniteInput(_))));
        assert!(matches!(body.step_explicit(dt), Err(EfgError::NonFiniteInput(_))));
    }
    assert!(matches!(body.set_gravity([0.0, f64::NAN, 0.0]), Err(EfgError::NonFiniteInput(_))));
    assert!(body.set_displacements(&vec![[f64::INFINITY; 3]; n]).is_err());
    assert!(body.set_velocities(&vec![[0.0; 3]; n + 1]).is_err());
    // A NaN external force is named as such, in the step and in the static solve.
    body.external_forces_mut()[0] = [f32::NAN as f64, 0.0, 0.0];
    assert!(matches!(body.step(1.0 / 60.0), Err(EfgError::NonFiniteInput(_))));
    assert!(matches!(body.solve_static(10, 1e-6), Err(EfgError::NonFiniteInput(_))));
    body.clear_external_forces();
    // the body is untouched and still steps
    assert!(body.step(1.0 / 60.0).is_ok());
    assert!(body.displacements().iter().flatten().all(|v| v.is_finite()));
}
