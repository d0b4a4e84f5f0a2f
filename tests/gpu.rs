//! The GPU backend against its CPU reference. Shader validation needs no GPU; the rest runs on
//! whatever adapter wgpu finds (lavapipe in CI), prints why it did not run when there is none,
//! and fails instead where `EFG_REQUIRE_GPU=1`.

use bevy_efg::gpu::{
    DIRECT_WGSL, GATE_WGSL, GpuContext, GpuStiffness, KP_GATHER_WGSL, KP_POINTS_WGSL, MULTIGRID_WGSL, PCG_WGSL,
    RIGID_WGSL, SURFACE_MAP_WGSL, SURFACE_NORMALS_WGSL, TRANSFER_WGSL,
};
use bevy_efg::prelude::*;
use glam::DVec3;

/// Every WGSL file parses and validates with naga, on any machine.
#[test]
fn shaders_validate_without_a_gpu() {
    for (name, src) in [
        ("kp_points", KP_POINTS_WGSL),
        ("kp_gather", KP_GATHER_WGSL),
        ("surface_map", SURFACE_MAP_WGSL),
        ("pcg", PCG_WGSL),
        ("surface_normals", SURFACE_NORMALS_WGSL),
        ("multigrid", MULTIGRID_WGSL),
        ("transfer", TRANSFER_WGSL),
        ("direct", DIRECT_WGSL),
        ("gate", GATE_WGSL),
        ("rigid", RIGID_WGSL),
    ] {
        let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    }
}

fn field(m: &EfgModel<f32>) -> Vec<[f32; 3]> {
    m.node_positions()
        .iter()
        .map(|x| [x[1] * x[2] * 40.0 + 1e-3, x[0] * x[0] * 30.0, (x[2] * 20.0).sin() * 0.01])
        .collect()
}

/// Largest |gpu - cpu| relative to the largest |cpu| entry.
fn compare(ctx: &GpuContext, gpu: &GpuStiffness, model: &EfgModel<f32>) -> f64 {
    let p = field(model);
    let got = gpu.apply(ctx, &p).unwrap();
    let mut body = EfgBody::new(model.clone(), SolverSettings::default()).unwrap();
    let mut want = vec![[0.0f32; 3]; p.len()];
    body.apply_stiffness(&p, &mut want).unwrap();
    let scale = want.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs() as f64));
    let diff =
        got.iter().zip(&want).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs() as f64)).fold(0.0, f64::max);
    diff / scale
}

/// K p on the GPU equals the CPU f32 product on bodies whose point and node counts are not
/// multiples of the workgroup size: a regular box (symmetric rows, fast path), a jittered sphere
/// (general rows), a sphere with a stiffer core (per-point stiffness), and a torus after a cut
/// (refilled rows). Tolerance 1e-5 of the largest entry:
/// both run the same f32 formulas in the same order (the gather sums slots in adjacency order on
/// both), so they differ only where the shader compiler fuses multiply-adds: about 20 roundings
/// of 6e-8 per slot force.
#[test]
fn stiffness_product_matches_cpu() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let cases: Vec<(&str, EfgModel<f32>)> = vec![
        (
            "box",
            EfgModel::build(
                &Shape::Cuboid { min: [0.0; 3], max: [0.13, 0.05, 0.07] },
                Material::soft_tissue(),
                &BuildSettings::new(0.01),
            )
            .unwrap(),
        ),
        (
            "jittered sphere",
            EfgModel::build(
                &Shape::Sphere { center: [0.0; 3], radius: 0.05 },
                Material::soft_tissue(),
                &BuildSettings::new(0.009).jitter(0.2, 4),
            )
            .unwrap(),
        ),
        ("sphere with a 10x stiffer core", {
            let mut m = EfgModel::build(
                &Shape::Sphere { center: [0.0; 3], radius: 0.05 },
                Material::soft_tissue(),
                &BuildSettings::new(0.009),
            )
            .unwrap();
            let n =
                m.scale_stiffness_where(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2] < 0.02f64.powi(2), 10.0).unwrap();
            assert!(n > 0);
            m
        }),
    ];
    for (name, mut model) in cases {
        assert!(model.point_count() % 64 != 0 && model.node_count() % 64 != 0, "{name}: pick an awkward size");
        let gpu = GpuStiffness::new(&ctx, &mut model).unwrap();
        let err = compare(&ctx, &gpu, &model);
        println!("{name}: {} points, {} nodes, relative error {err:.2e}", model.point_count(), model.node_count());
        assert!(err < 1e-5, "{name}: {err:e}");
    }
}

/// After a cut only the dirty batches are uploaded (the byte count equals the model's batched
/// count exactly), no buffer is recreated, and the product still matches the CPU.
#[test]
fn cut_uploads_only_dirty_batches() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Torus { center: [0.0; 3], major: 0.08, minor: 0.03 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.006)).unwrap();
    let mut gpu = GpuStiffness::new(&ctx, &mut model).unwrap();
    let created = gpu.buffers_created();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.02), DVec3::new(0.0, 0.0, 0.02)).unwrap();
    let r = model
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.08, 0.04, 0.0)),
            &Pose::from_translation(DVec3::new(0.08, 0.0, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    assert!(r.points_changed > 0);
    let expected_rows = model.upload_bytes();
    let moved = gpu.upload(&ctx, &mut model);
    println!("cut: {} rows changed; uploaded {moved} B (full rows {} B)", r.points_changed, expected_rows.full);
    assert_eq!(moved as usize, expected_rows.batched);
    assert!((moved as usize) < expected_rows.full / 4);
    assert_eq!(gpu.buffers_created(), created);
    assert_eq!(model.upload_bytes().batched, 0, "upload clears the dirty marks");
    let err = compare(&ctx, &gpu, &model);
    println!("after the cut: relative error {err:.2e}");
    assert!(err < 1e-5, "{err:e}");
}

/// The surface mapping kernel equals the CPU mapping on a 50k-triangle torus surface (25,000
/// vertices, not a multiple of 64), before and after a cut re-maps some vertices: to 1e-6 m
/// (f32 positions of ~0.4 m carry 2.4e-8 m of rounding; the weighted sums add a few roundings of
/// the displacement).
#[test]
fn surface_mapping_matches_cpu() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.02)).unwrap();
    let mut surface = SurfaceMapping::new(&model, TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100)).unwrap();
    let mut gpu = bevy_efg::gpu::GpuSurface::new(&ctx, &mut surface, model.node_count()).unwrap();
    let check = |gpu: &bevy_efg::gpu::GpuSurface, surface: &SurfaceMapping<f32>, model: &EfgModel<f32>| {
        let u = field(model);
        let got = gpu.positions(&ctx, &u).unwrap();
        let mut want = Vec::new();
        surface.positions_into(&u, &mut want).unwrap();
        got.iter().zip(&want).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs())).fold(0.0f32, f32::max)
    };
    let before = check(&gpu, &surface, &model);
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.05), DVec3::new(0.0, 0.0, 0.05)).unwrap();
    let r = model
        .cut(
            &blade,
            &Pose::from_translation(DVec3::new(0.3, 0.12, 0.0)),
            &Pose::from_translation(DVec3::new(0.3, 0.0, 0.0)),
            &CutSettings::default(),
        )
        .unwrap();
    let changed = surface.update_after_cut(&model, &r).unwrap();
    let moved = gpu.upload(&ctx, &mut surface);
    let after = check(&gpu, &surface, &model);
    println!(
        "surface: max |gpu - cpu| {before:.2e} m, after a cut ({changed} vertices re-mapped, {moved} B uploaded) {after:.2e} m"
    );
    assert!(changed > 0 && moved > 0);
    assert!(before < 1e-6 && after < 1e-6);
}

/// The GPU surface follows the split surface through cuts: after each of three strokes through
/// the 50k-triangle torus surface (part way through the tube, through it whole, and part way
/// at another place) the device maps every vertex of the split surface, the new ones and the
/// caps' included, as the CPU does, to 1e-6 m (the bound of the uncut test above: f32 sums of a
/// few roundings), and gives the skin's and the cut faces' normals apart as
/// `surface::split_normals` does on the CPU, to 5e-5 per component (the normals test's bound)
/// wherever the CPU's sum is not tiny (a vertex whose own triangles nearly cancel, e.g. a cap
/// vertex on a fold, turns its unit normal with round-off; such vertices are counted and must
/// be few). A sync moves what the cut changed, not the whole set: under a tenth of its full
/// bytes (0.9-4.3% measured: an untouched triangle keeps its slot through the split, so only
/// the split's own triangles, the caps and their vertices' rows go up), and the buffers are not
/// made again (the reserve holds). Before a sync the GPU surface says it is not current, after
/// it that it is.
#[test]
fn gpu_surface_follows_the_split_surface_through_cuts() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.02)).unwrap();
    let mut surface = SurfaceMapping::new(&model, TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100)).unwrap();
    let mut gpu = bevy_efg::gpu::GpuSurface::new(&ctx, &mut surface, model.node_count()).unwrap();
    assert!(gpu.is_current(&surface));
    let strokes = [
        // (blade from, to, start, end)
        ([0.0, 0.0, -0.05], [0.0, 0.0, 0.05], [0.3, 0.12, 0.0], [0.3, 0.0, 0.0]),
        ([0.0, 0.0, -0.15], [0.0, 0.0, 0.15], [-0.3, 0.12, 0.0], [-0.3, -0.12, 0.0]),
        ([-0.15, 0.0, 0.0], [0.15, 0.0, 0.0], [0.0, 0.12, 0.3], [0.0, -0.02, 0.3]),
    ];
    for (k, (a, b, from, to)) in strokes.into_iter().enumerate() {
        let blade = Blade::straight(DVec3::from(a), DVec3::from(b)).unwrap();
        let r = model
            .cut(
                &blade,
                &Pose::from_translation(DVec3::from(from)),
                &Pose::from_translation(DVec3::from(to)),
                &CutSettings::default(),
            )
            .unwrap();
        let nv_before = gpu.vertex_count();
        surface.update_after_cut(&model, &r).unwrap();
        assert!(!gpu.is_current(&surface), "stroke {k}: the split changed the surface");
        let moved = gpu.sync(&ctx, &mut surface).unwrap();
        assert!(gpu.is_current(&surface), "stroke {k}: synced");
        let nv = surface.mesh().positions.len();
        assert_eq!(gpu.vertex_count(), nv);
        let u = field(&model);
        let (x, skin, cap) = gpu.positions_and_split_normals(&ctx, &u).unwrap();
        let mut want = Vec::new();
        surface.positions_into(&u, &mut want).unwrap();
        let dx = x.iter().zip(&want).flat_map(|(a, b)| (0..3).map(move |i| (a[i] - b[i]).abs())).fold(0.0f32, f32::max);
        let caps = surface.cap_triangles();
        let (want_skin, want_cap) = bevy_efg::surface::split_normals(&want, &surface.mesh().triangles, caps.clone());
        // the CPU's unnormalised sums, to leave out the vertices whose direction is round-off
        let mut sums = vec![[DVec3::ZERO; 2]; nv];
        for (t, tri) in surface.mesh().triangles.iter().enumerate() {
            let [p, q, o] = tri.map(|v| DVec3::from(want[v as usize].map(f64::from)));
            let n = (q - p).cross(o - p);
            for &v in tri {
                sums[v as usize][usize::from(caps.contains(&t))] += n;
            }
        }
        let (mut dn, mut tiny) = (0.0f32, 0usize);
        for v in 0..nv {
            for (kind, (got, want)) in [(&skin, &want_skin), (&cap, &want_cap)].into_iter().enumerate() {
                let s = sums[v][kind].length();
                if s == 0.0 {
                    assert_eq!(got[v], [0.0, 1.0, 0.0], "a vertex on no such triangle gets +y");
                } else if s < 1e-9 {
                    tiny += 1;
                } else {
                    dn = dn.max((0..3).map(|i| (got[v][i] - want[v][i]).abs()).fold(0.0, f32::max));
                }
            }
        }
        println!(
            "stroke {k}: {nv_before} -> {nv} vertices, {} cap triangles; sync {moved} B of {} B full; \
             |gpu - cpu| positions {dx:.2e} m, normals {dn:.2e} ({tiny} tiny sums left out); {} overflow rows",
            caps.len(),
            gpu.full_bytes(),
            gpu.overflow_rows_used()
        );
        assert!(nv > nv_before, "stroke {k} adds vertices");
        // the first stroke's cap is a fan of 58 triangles round one vertex: overflow rows
        assert!(gpu.overflow_rows_used() > 0, "stroke {k}: a vertex with more triangles than a row holds");
        assert!(!caps.is_empty(), "stroke {k}: the cut is capped");
        assert!(dx < 1e-6, "stroke {k}: positions {dx:e}");
        assert!(dn < 5e-5, "stroke {k}: normals {dn:e}");
        assert!(tiny < 10, "stroke {k}: {tiny} vertices with a tiny normal sum");
        assert!(moved > 0 && moved < gpu.full_bytes() / 10, "stroke {k}: {moved} B of {}", gpu.full_bytes());
        assert_eq!(gpu.rebuilds(), 0, "the reserve holds three strokes");
    }
}

/// The whole implicit step on the GPU against the CPU f32 step, 20 PCG iterations, gravity, a
/// torus resting on fixed nodes: after 1 step, 30 steps, and 100 steps with a cut every 10
/// steps, the displacements agree to 2e-3 of the largest displacement. Both run the same f32
/// formulas; they differ in the order of the dot products' sums (chunks of 256 nodes on the GPU,
/// 2048 on the CPU) and in multiply-add fusion, which perturbs CG's scalars at ~1e-6 relative per
/// iteration; over 100 steps of a damped, converging system that stays well below the bound.
#[test]
fn gpu_step_matches_cpu_step() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Torus { center: [0.0; 3], major: 0.08, minor: 0.03 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.007)).unwrap();
    model.fix_nodes_where(|p| p[1] < -0.03 + 0.004);
    let settings = SolverSettings::default().max_iterations(20).relative_tolerance(1e-4);
    let mut cpu = EfgBody::new(model.clone(), settings).unwrap();
    cpu.set_gravity([0.0, -9.81, 0.0]).unwrap();
    let mut gpu_model = model.clone();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut gpu_model, settings).unwrap();
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.02), DVec3::new(0.0, 0.0, 0.02)).unwrap();
    let mut u_gpu = Vec::new();
    let mut worst: f64 = 0.0;
    for step in 1..=100 {
        if step > 30 && step % 10 == 1 {
            let k = (step / 10) as f64;
            let a = Pose::from_translation(DVec3::new(0.08, 0.05 - 0.006 * (k - 3.0), 0.0));
            let b = Pose::from_translation(DVec3::new(0.08, 0.05 - 0.006 * (k - 2.0), 0.0));
            cpu.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
            let r = gpu_model.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
            gpu.upload(&ctx, &mut gpu_model);
            if !r.dropped_nodes.is_empty() {
                gpu.hold_nodes(&ctx, &r.dropped_nodes, &u_gpu).unwrap();
            }
        }
        let s_cpu = cpu.step(1.0 / 60.0).unwrap();
        let s_gpu = gpu.step(&ctx, &gpu_model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u_gpu).unwrap();
        let u_cpu = cpu.displacements();
        let umax = u_cpu.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs() as f64));
        let diff = u_cpu
            .iter()
            .zip(&u_gpu)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs() as f64))
            .fold(0.0, f64::max);
        let rel = diff / umax;
        worst = worst.max(rel);
        if step == 1 || step == 30 || step == 100 {
            println!(
                "step {step}: max |u| {umax:.3e} m, max |u_gpu - u_cpu| {diff:.3e} m ({rel:.2e}); iterations cpu {} gpu {}",
                s_cpu.iterations, s_gpu.iterations
            );
        }
        assert!(rel < 2e-3, "step {step}: {rel:e}");
    }
    println!("worst relative difference over 100 steps: {worst:.2e}");
}

/// The corotational step on the GPU against the CPU one under large rotation: the fixed nodes of
/// a block are turned rigidly by 60 degrees over 60 steps, dragging the body round. The GPU's
/// polar decomposition runs in f32 (the CPU's in f64); displacements agree to 2e-3 of the
/// largest, with Jacobi and with the multigrid V-cycle (whose coarse levels are linear: the
/// coarse correction is made in each node's unrotated frame; the device takes the fine weight
/// from the unrotated operator), and the V-cycle converges every step within the cap of 30. The linear model, run alongside
/// on the CPU, differs by far more (its spurious strain under rotation), which shows the
/// rotations matter here.
#[test]
fn gpu_corotational_step_matches_cpu() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    for pre in [Preconditioner::Jacobi, Preconditioner::Multigrid] {
        corotational_case(&ctx, pre);
    }
}

fn corotational_case(ctx: &GpuContext, pre: Preconditioner) {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.12, 0.03, 0.03] };
    let mut model = EfgModel::<f32>::build(
        &shape,
        Material::new(2e4, 0.4, 1000.0).with_damping(2.0, 0.0),
        &BuildSettings::new(0.0075),
    )
    .unwrap();
    let fixed = model.nodes_where(|p| p[0] < 1e-6);
    for &i in &fixed {
        model.prescribe(i, [0.0; 3]).unwrap();
    }
    let settings = SolverSettings::default()
        .max_iterations(30)
        .relative_tolerance(1e-5)
        .elastic_model(ElasticModel::Corotational)
        .preconditioner(pre);
    let mut cpu = EfgBody::new(model.clone(), settings).unwrap();
    let mut linear = EfgBody::new(model.clone(), settings.elastic_model(ElasticModel::Linear)).unwrap();
    let mut gpu_model = model.clone();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(ctx, &mut gpu_model, settings).unwrap();
    assert_eq!(gpu.multigrid_levels().is_some(), pre == Preconditioner::Multigrid);
    let mut u_gpu = Vec::new();
    let (mut worst, mut linear_gap): (f64, f64) = (0.0, 0.0);
    let mut its = Vec::new();
    let mut gpu_converged = 0;
    for step in 1..=60 {
        let th = (60.0f64 * step as f64 / 60.0).to_radians();
        let (s, c) = th.sin_cos();
        for &i in &fixed {
            let p = model.node_positions()[i].map(|v| v as f64);
            let d = [c * p[0] - s * p[1] - p[0], s * p[0] + c * p[1] - p[1], 0.0];
            cpu.model_mut().prescribe(i, d).unwrap();
            linear.model_mut().prescribe(i, d).unwrap();
            gpu_model.prescribe(i, d).unwrap();
        }
        gpu.sync_constraints(ctx, &gpu_model);
        let c = cpu.step(1.0 / 60.0).unwrap();
        linear.step(1.0 / 60.0).unwrap();
        let g = gpu.step(ctx, &gpu_model, 1.0 / 60.0, [0.0; 3], &mut u_gpu).unwrap();
        its.push((c.iterations, g.iterations));
        if pre == Preconditioner::Multigrid {
            // the coarse correction is rotated into each node's frame: every CPU step converges
            // within the cap of 30 (with the unrotated coarse correction the steps past ~30
            // degrees ran into it); a GPU step may run out of its learned budget (below the cap)
            // when the count grows, and the next has twice the budget
            assert!(c.converged, "{pre:?}, step {step}: cpu {c:?}");
            gpu_converged += usize::from(g.relative_residual <= 1e-5);
        }
        let u = cpu.displacements();
        let umax = u.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs() as f64));
        let gap = |w: &[[f32; 3]]| {
            u.iter().zip(w).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs() as f64)).fold(0.0, f64::max)
                / umax
        };
        worst = worst.max(gap(&u_gpu));
        linear_gap = linear_gap.max(gap(linear.displacements()));
        assert!(worst < 2e-3, "{pre:?}, step {step}: {worst:e}");
    }
    println!(
        "{pre:?}: corotational, 60 degrees: GPU vs CPU worst {worst:.2e} of max |u|; linear vs corotational {linear_gap:.2e}; iterations (cpu, gpu) at steps 1, 30, 60: {:?} {:?} {:?}",
        its[0], its[29], its[59]
    );
    assert!(linear_gap > 50.0 * worst.max(1e-6));
    if pre == Preconditioner::Multigrid {
        assert!(gpu_converged >= 55, "{gpu_converged} of 60 GPU steps converged");
    }
}

/// The asynchronous path gives the same result as the blocking one (submit, poll until the
/// readback lands, collect), a second submit before collecting is refused, and the state read
/// back from the device lets the CPU path go on exactly where the GPU left off: one more step
/// on either agrees to 2e-3 of the largest displacement (the parity bound above).
#[test]
fn async_readback_and_cpu_fallback() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.04 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.008)).unwrap();
    model.fix_nodes_where(|p| p[1] < -0.035);
    let settings = SolverSettings::default().max_iterations(20).relative_tolerance(1e-5);
    let mut a = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model.clone(), settings).unwrap();
    let mut b = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model.clone(), settings).unwrap();
    let (mut ua, mut ub) = (Vec::new(), Vec::new());
    for _ in 0..10 {
        a.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut ua).unwrap();
        b.submit_step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0]).unwrap();
        assert!(b.submit_step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0]).is_err(), "one step in flight at a time");
        let mut polls = 0;
        while b.try_collect(&ctx, &mut ub).unwrap().is_none() {
            polls += 1;
            assert!(polls < 1_000_000, "the readback never arrived");
            std::thread::yield_now();
        }
        assert_eq!(ua, ub);
    }
    // Fall back to the CPU with the device's state.
    let (u, v) = b.read_state(&ctx).unwrap();
    assert_eq!(u, ub);
    let mut cpu = EfgBody::new(model.clone(), settings).unwrap();
    cpu.set_gravity([0.0, -9.81, 0.0]).unwrap();
    cpu.set_displacements(&u).unwrap();
    cpu.set_velocities(&v).unwrap();
    cpu.step(1.0 / 60.0).unwrap();
    b.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut ub).unwrap();
    let umax = ub.iter().flatten().fold(0.0f32, |m, x| m.max(x.abs()));
    let diff = cpu
        .displacements()
        .iter()
        .zip(&ub)
        .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
        .fold(0.0f32, f32::max);
    println!("fallback: one more step, CPU vs GPU {:.2e} of max |u|", diff / umax);
    assert!(diff <= 2e-3 * umax);
}

/// A body larger than the device's buffer limits is a clear `NoGpu` error at set-up (the caller
/// keeps the CPU path), not a crash: a device capped at 256 KiB per storage binding refuses a
/// 20k-cell torus, and the CPU body built from the same model still steps.
#[test]
fn body_too_large_for_the_device_is_refused() {
    let Some(_) = GpuContext::for_tests() else { return };
    let ctx = GpuContext::headless_with_limits(Some(256 << 10)).unwrap();
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.0145)).unwrap();
    let r = GpuStiffness::new(&ctx, &mut model);
    assert!(matches!(r, Err(EfgError::NoGpu(_))), "{:?}", r.err());
    let r = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, SolverSettings::default());
    assert!(matches!(r, Err(EfgError::NoGpu(_))));
    let mut cpu = EfgBody::new(model, SolverSettings::default().max_iterations(5)).unwrap();
    assert!(cpu.step(1.0 / 60.0).is_ok());
}

/// Vertex normals on the GPU equal the CPU's (area-weighted, unit) on the deformed 50k-triangle
/// torus surface, to 5e-5 per component: both sum the same cross products, the CPU in f64 over
/// f32 positions, the GPU in f32; edges of ~1 cm at ~0.4 m from the origin carry a relative
/// rounding of ~2e-6, which a unit normal sees amplified a few times at most.
#[test]
fn surface_normals_match_cpu() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.02)).unwrap();
    let mut surface = SurfaceMapping::new(&model, TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100)).unwrap();
    let gpu = bevy_efg::gpu::GpuSurface::new(&ctx, &mut surface, model.node_count()).unwrap();
    let u = field(&model);
    let (x, n) = gpu.positions_and_normals(&ctx, &u).unwrap();
    let want = surface.normals(&x).unwrap();
    let worst = n.iter().zip(&want).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs())).fold(0.0f32, f32::max);
    println!("normals: max |gpu - cpu| {worst:.2e}");
    assert!(worst < 5e-5, "{worst:e}");
}

/// A lost device (destroyed under the solver) is an error from the step, not a panic or a hang,
/// and the CPU path can take over from the last state the GPU returned.
#[test]
fn lost_device_is_an_error() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.04 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, SolverSettings::default()).unwrap();
    let mut u = Vec::new();
    gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).unwrap();
    assert!(matches!(
        gpu.set_external(&ctx, &vec![[f32::NAN, 0.0, 0.0]; model.node_count()]),
        Err(EfgError::NonFiniteInput(_))
    ));
    assert!(gpu.set_external(&ctx, &[[0.0; 3]]).is_err());
    ctx.device.destroy();
    let r = gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u);
    println!("after destroy: {r:?}");
    assert!(matches!(r, Err(EfgError::NoGpu(_))), "{r:?}");
    let mut cpu = EfgBody::new(model, SolverSettings::default()).unwrap();
    cpu.set_displacements(&u).unwrap();
    assert!(cpu.step(1.0 / 60.0).is_ok());
}

/// A step that fails on the device (a displacement of 3e38 overflows the forces to infinity)
/// reports an error and leaves u and v as they were before it, as the CPU step does.
#[test]
fn failed_gpu_step_leaves_the_state_unchanged() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.04 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, SolverSettings::default()).unwrap();
    let n = model.node_count();
    let mut u0 = vec![[0.0f32; 3]; n];
    u0[n / 2] = [3e38, 0.0, 0.0];
    let v0 = vec![[0.5f32, 0.0, 0.0]; n];
    gpu.set_state(&ctx, &u0, &v0).unwrap();
    let mut u = Vec::new();
    let r = gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u);
    println!("overflowing step: {r:?}");
    assert!(matches!(r, Err(EfgError::Diverged) | Err(EfgError::NotPositiveDefinite { .. })), "{r:?}");
    let (u1, v1) = gpu.read_state(&ctx).unwrap();
    assert_eq!((u1, v1), (u0, v0));
}

/// The paper's second threshold (stop when p^T A p falls below a fraction of its first value)
/// stops the GPU solve where it stops the CPU one: with only that threshold active (relative
/// tolerance 0), the iteration counts agree to one (f32 rounding can move the crossing by one
/// iteration) and both stop well before the cap.
#[test]
fn curvature_threshold_stops_gpu_like_cpu() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Sphere { center: [0.0; 3], radius: 0.04 };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.008)).unwrap();
    model.fix_nodes_where(|p| p[1] < -0.035);
    let settings = SolverSettings {
        curvature_tolerance: 1e-2,
        ..SolverSettings::default().max_iterations(200).relative_tolerance(0.0)
    };
    let mut cpu = EfgBody::new(model.clone(), settings).unwrap();
    cpu.set_gravity([0.0, -9.81, 0.0]).unwrap();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model.clone(), settings).unwrap();
    let mut u = Vec::new();
    for _ in 0..3 {
        let c = cpu.step(1.0 / 60.0).unwrap();
        let g = gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).unwrap();
        println!("curvature threshold: cpu {} iterations, gpu {}", c.iterations, g.iterations);
        assert!(c.iterations < 200 && g.iterations < 200);
        assert!((c.iterations as i64 - g.iterations as i64).abs() <= 1);
    }
}

/// A second solver on a model a first one already uploaded (what rebuilding a body's solver
/// does: new settings, a new stiffness scale) steps exactly like the first: the same 20 steps of
/// a sagging block from rest give bit-identical displacements (same buffers, same passes). It
/// used to upload only the rows still marked dirty, i.e. none: no stiffness, and the block fell
/// freely (0.5 g t^2 = 54 cm in 20 steps; measured 53.9 cm, against a sag of 1.1 mm).
#[test]
fn a_rebuilt_solver_uploads_the_whole_model() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.05, 0.05, 0.05] };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    model.fix_nodes_where(|p| p[1] < 1e-9);
    let settings = SolverSettings::default().max_iterations(20);
    let run = |model: &mut EfgModel<f32>| {
        let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, model, settings).unwrap();
        let mut u = Vec::new();
        for _ in 0..20 {
            gpu.step(&ctx, model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).unwrap();
        }
        u
    };
    let first = run(&mut model);
    let second = run(&mut model);
    let sag = |u: &[[f32; 3]]| u.iter().map(|d| -d[1]).fold(0.0f32, f32::max);
    println!("largest sag: first solver {:.3e} m, second {:.3e} m", sag(&first), sag(&second));
    assert!(sag(&first) > 0.0 && sag(&first) < 5e-3, "the block sags {} m", sag(&first));
    assert_eq!(first, second);
}

/// Invariant: the GPU's learned iteration budget. Its loop has no readback, so it dispatches a
/// budget of iterations rather than the whole cap: a soft cantilever solved to 1e-5 (a few
/// hundred Jacobi iterations) starts at 32. The blocking step never hands on a step its budget
/// stopped short: it solves it again from the step's start with the budget doubled, so every
/// step converges, the first in more than one attempt and the steps after the budget is learned
/// in one; the budget never exceeds the cap, and once learned stays within 1.25x + 4 of what
/// the steps use. The asynchronous path (`submit_step` / `try_collect`) has no second try: a
/// step that runs out reports itself unconverged, having used its whole budget, and the next
/// budget doubles.
#[test]
fn the_gpu_learns_its_iteration_budget() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let shape = Shape::Cuboid { min: [0.0, -0.02, -0.02], max: [0.2, 0.02, 0.02] };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let settings = SolverSettings::default().max_iterations(400).relative_tolerance(1e-5);
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, settings).unwrap();
    assert_eq!(gpu.iteration_budget(), 32);
    let mut u = Vec::new();
    let mut log = Vec::new();
    for _ in 0..16 {
        let budget = gpu.iteration_budget();
        let s = gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).unwrap();
        log.push((budget, s.iterations, s.attempts));
        assert!(s.relative_residual <= 1e-5, "a blocking step converges: {}", s.relative_residual);
        assert!(gpu.iteration_budget() <= 400);
        assert!(gpu.iteration_budget() <= s.iterations + s.iterations / 4 + 4);
    }
    println!("(budget, iterations, attempts) per step: {log:?}");
    assert!(log[0].2 > 1, "the first step needs more than 32 iterations");
    assert!(log[12..].iter().all(|l| l.2 == 1), "the last steps converge within their budget");

    // the asynchronous path: one submission, one result
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, settings).unwrap();
    gpu.submit_step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0]).unwrap();
    let s = loop {
        if let Some(s) = gpu.try_collect(&ctx, &mut u).unwrap() {
            break s;
        }
        std::thread::yield_now();
    };
    assert!(s.relative_residual > 1e-5 && s.iterations == 32 && s.attempts == 1, "{s:?}");
    assert_eq!(gpu.iteration_budget(), 64, "the next budget doubles");
}

/// A clamped soft-tissue cantilever, 0.24 x 0.04 x 0.04 m at cell size `h` (1 cm: one coarse
/// level; 5 mm: two), f32, linear elasticity, with the multigrid preconditioner or Jacobi.
fn mg_beam(h: f64, pre: Preconditioner, tol: f64) -> (EfgModel<f32>, SolverSettings) {
    let shape = Shape::Cuboid { min: [0.0, -0.02, -0.02], max: [0.24, 0.02, 0.02] };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(h)).unwrap();
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let settings = SolverSettings::default().max_iterations(400).relative_tolerance(tol).preconditioner(pre);
    (model, settings)
}

/// Largest |a - b| relative to the largest |b| entry.
fn rel_diff(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let scale = b.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs() as f64));
    let diff = a.iter().zip(b).flat_map(|(x, y)| (0..3).map(move |k| (x[k] - y[k]).abs() as f64)).fold(0.0, f64::max);
    diff / scale
}

/// Invariant: the device V-cycle equals the CPU one (`EfgBody::precondition`) applied to the
/// same residual, before and after a cut that crosses the bar (the levels, their transfer rows
/// and the coarsest inverse updated by the cut's batches), and after a second cut sets the
/// bar's end free (the free piece's rigid-mode term, `shaders/rigid.wgsl`). Both run the same f32 smoothing,
/// products and gathers in the same order; they differ in multiply-add fusion (about 1e-7 per
/// operation, as the `K p` parity test) and in the coarsest solve, which the CPU does by a
/// Cholesky solve in f64 and the device by the f32 rounding of the inverse times an f32 vector
/// (error about cond(A_coarsest) x 6e-8, with cond ~ 1e2 here). Tolerance: 2e-5 of the largest
/// entry, above both (measured on lavapipe: 6e-7 uncut, 5e-7 after the cut).
#[test]
fn gpu_vcycle_equals_cpu_vcycle() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let (model, settings) = mg_beam(0.005, Preconditioner::Multigrid, 1e-3);
    let mut cpu = EfgBody::new(model.clone(), settings).unwrap();
    let mut gpu_model = model.clone();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut gpu_model, settings).unwrap();
    let levels = gpu.multigrid_levels().expect("the GPU runs the V-cycle");
    assert_eq!(Some(levels.clone()), cpu.multigrid_levels(), "the same hierarchy");
    assert!(levels.len() >= 2, "two coarse levels at least: {levels:?}");
    let dt = 1.0 / 60.0;
    let check = |cpu: &mut EfgBody<f32>, gpu: &mut bevy_efg::gpu::GpuSolver, m: &EfgModel<f32>, what: &str| {
        let r = field(m);
        let want = cpu.precondition(dt, &r).unwrap();
        let got = gpu.precondition(&ctx, m, dt, &r).unwrap();
        let d = rel_diff(&got, &want);
        println!("{what}: levels {levels:?}, max |z_gpu - z_cpu| / max |z_cpu| = {d:.2e}");
        assert!(d < 2e-5, "{what}: {d:e}");
        // and it is not Jacobi: D^-1 r differs from the V-cycle by far more than the tolerance
        let mut jacobi = EfgBody::new(m.clone(), settings.preconditioner(Preconditioner::Jacobi)).unwrap();
        let dr = jacobi.precondition(dt, &r).unwrap();
        assert!(rel_diff(&dr, &want) > 1e-2, "{what}: the V-cycle is not just the diagonal");
    };
    check(&mut cpu, &mut gpu, &gpu_model, "uncut");
    let blade = Blade::straight(DVec3::new(0.12, 0.0, -0.05), DVec3::new(0.12, 0.0, 0.05)).unwrap();
    let (a, b) =
        (Pose::from_translation(DVec3::new(0.0, 0.05, 0.0)), Pose::from_translation(DVec3::new(0.0, -0.005, 0.0)));
    cpu.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
    let r = gpu_model.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
    assert!(r.triangles_added > 0);
    let up = gpu.upload(&ctx, &mut gpu_model);
    assert!(gpu.take_multigrid_error().is_none());
    println!("the cut uploaded {up} bytes (fine rows and the levels' batches)");
    check(&mut cpu, &mut gpu, &gpu_model, "after a cut through 5/6 of the bar");
    // sever the bar's end: a free piece, whose rigid modes both V-cycles add
    let blade = Blade::straight(DVec3::new(0.2, 0.0, -0.05), DVec3::new(0.2, 0.0, 0.05)).unwrap();
    let (a, b) =
        (Pose::from_translation(DVec3::new(0.0, 0.05, 0.0)), Pose::from_translation(DVec3::new(0.0, -0.05, 0.0)));
    let rc = cpu.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
    let rg = gpu_model.cut(&blade, &a, &b, &CutSettings::default()).unwrap();
    assert!(
        rc.fragments.len() >= 2 && rg.fragments.len() == rc.fragments.len(),
        "a piece came off: {:?}",
        rc.fragments
    );
    gpu.upload(&ctx, &mut gpu_model);
    assert!(gpu.take_multigrid_error().is_none());
    check(&mut cpu, &mut gpu, &gpu_model, "with a free piece (its rigid modes in the V-cycle)");
}

/// Invariant: the GPU step with the V-cycle converges as the CPU one does (iteration counts
/// within 2 of each other, each step to 1e-5) and in far fewer iterations than the GPU's Jacobi
/// (under half), and its displacements equal the CPU multigrid step's to 2e-3 of the largest
/// (the bound of the Jacobi parity test, `gpu_step_matches_cpu_step`: both solve to the same
/// tolerance, so they differ by the solve's error, ~1e-5, plus f32 round-off).
#[test]
fn gpu_multigrid_step_converges_like_the_cpu() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let (model, settings) = mg_beam(0.01, Preconditioner::Multigrid, 1e-5);
    let mut cpu = EfgBody::new(model.clone(), settings).unwrap();
    cpu.set_gravity([0.0, -9.81, 0.0]).unwrap();
    let mut m_mg = model.clone();
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut m_mg, settings).unwrap();
    let mut m_j = model.clone();
    let mut jac =
        bevy_efg::gpu::GpuSolver::new(&ctx, &mut m_j, settings.preconditioner(Preconditioner::Jacobi)).unwrap();
    assert!(jac.multigrid_levels().is_none());
    let (mut u, mut uj) = (Vec::new(), Vec::new());
    let mut log = Vec::new();
    for step in 0..12 {
        let c = cpu.step(1.0 / 60.0).unwrap();
        let g = gpu.step(&ctx, &m_mg, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).unwrap();
        let j = jac.step(&ctx, &m_j, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut uj).unwrap();
        log.push((c.iterations, g.iterations, j.iterations));
        // the first steps learn the GPU's iteration budget (an unconverged step doubles it)
        if step >= 6 {
            assert!(g.relative_residual <= 1e-5, "step {step}: {g:?}");
            assert!(c.iterations.abs_diff(g.iterations) <= 2, "step {step}: cpu {c:?} gpu {g:?}");
            assert!(2 * g.iterations < j.iterations, "step {step}: multigrid {g:?}, Jacobi {j:?}");
            let d = rel_diff(&u, cpu.displacements());
            assert!(d < 2e-3, "step {step}: {d:e}");
        }
    }
    println!("iterations (cpu multigrid, gpu multigrid, gpu Jacobi) per step: {log:?}");
}

/// Invariant: `Preconditioner::Auto` on the GPU follows the CPU body's rule: on a body where
/// Jacobi needs more than `AUTO_MULTIGRID_ITERATIONS` (a soft cantilever to 1e-5: ~80), it
/// builds the V-cycle after 8 steps, times it over the next 10 and reaches a verdict it reports;
/// on a body where Jacobi is cheap (the same bar to 1e-1) it never builds it.
#[test]
fn gpu_auto_tries_multigrid_only_where_jacobi_is_slow() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    for (tol, slow) in [(1e-5, true), (1e-1, false)] {
        let (mut model, settings) = mg_beam(0.01, Preconditioner::Auto, tol);
        let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, settings).unwrap();
        let mut u = Vec::new();
        let mut tried = false;
        let mut its = Vec::new();
        for _ in 0..24 {
            let s = gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).unwrap();
            its.push(s.iterations);
            tried |= gpu.multigrid_levels().is_some();
        }
        println!("tolerance {tol}: iterations {its:?}; verdict {:?}", gpu.preconditioner_note());
        assert_eq!(tried, slow, "tolerance {tol}");
        assert_eq!(gpu.preconditioner_note().is_some(), slow, "tolerance {tol}");
    }
}

/// Invariant: a blocking GPU step returns its readback even when other threads poll the same
/// device (Bevy's renderer does, on the device the plugin shares with it): such a poll can take
/// the step's map callback from the device and call it a moment later, and the step must wait
/// for it rather than report the readback missing (which left the step uncollected and refused
/// every later one: a GPU body in a rendered app froze, seen once in CI as a 0.46 m difference
/// in `tests/render.rs`). 3,000 steps of a small beam while three threads poll the device in a
/// loop; every step must succeed. Before the mend, 3 of 11 runs of this test failed on lavapipe
/// (at steps 1,620 and 1,679, say); after it, none of 8.
#[test]
fn a_step_returns_its_readback_while_another_thread_polls_the_device() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let ctx = std::sync::Arc::new(ctx);
    let shape = Shape::Cuboid { min: [0.0, -0.02, -0.02], max: [0.2, 0.02, 0.02] };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.02)).unwrap();
    model.fix_nodes_where(|p| p[0] < 0.001);
    let settings = SolverSettings::default().max_iterations(4).relative_tolerance(0.0);
    let mut gpu = bevy_efg::gpu::GpuSolver::new(&ctx, &mut model, settings).unwrap();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let pollers: Vec<_> = (0..3)
        .map(|_| {
            let (ctx, stop) = (ctx.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut polls = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let _ = ctx.device.poll(wgpu::PollType::Poll);
                    polls += 1;
                }
                polls
            })
        })
        .collect();
    let mut u = Vec::new();
    let mut failed = Vec::new();
    for k in 0..3000 {
        if let Err(e) = gpu.step(&ctx, &model, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u) {
            failed.push((k, e.to_string()));
            break;
        }
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let polls: u64 = pollers.into_iter().map(|p| p.join().unwrap()).sum();
    println!("{polls} polls on the other thread; failed: {failed:?}");
    assert!(failed.is_empty(), "{failed:?}");
}
