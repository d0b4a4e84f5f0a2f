//! The simulated body in the core (`bevy_efg::sim`): the CPU and GPU backends behind one
//! interface, compared whole frame by whole frame without a Bevy App. Runs on whatever adapter
//! wgpu finds (lavapipe in CI); with none it says so and returns, unless `EFG_REQUIRE_GPU=1`.

use std::sync::Arc;

use bevy_efg::cut::RestEdge;
use bevy_efg::gpu::GpuContext;
use bevy_efg::prelude::*;
use bevy_efg::sim::{BackendKind, CpuSim, GpuSim, Simulation};
use glam::DVec3;

const DT: f64 = 1.0 / 60.0;
const G: [f64; 3] = [0.0, -9.81, 0.0];

/// A clamped soft cantilever (0.2 x 0.04 x 0.04 m, 1 cm cells) with a subdivided box as its
/// render surface, on the CPU (f32) and on the GPU, the same settings.
fn pair(ctx: GpuContext, pre: Preconditioner) -> (CpuSim<f32>, GpuSim) {
    let (min, max) = ([0.0, -0.02, -0.02], [0.2, 0.02, 0.02]);
    let shape = Shape::Cuboid { min, max };
    let material = Material::soft_tissue().with_damping(4.0, 0.0);
    let mut model = EfgModel::<f32>::build(&shape, material, &BuildSettings::new(0.01)).unwrap();
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let mesh = TriMesh::cuboid_subdivided(min, max, 8);
    let settings = SolverSettings::default().max_iterations(400).relative_tolerance(1e-5).preconditioner(pre);
    let cpu =
        CpuSim::new(EfgBody::new(model.clone(), settings).unwrap(), SurfaceMapping::new(&model, mesh.clone()).unwrap());
    let mapping = SurfaceMapping::new(&model, mesh).unwrap();
    let gpu = GpuSim::with_surface(Arc::new(ctx), &mut model, settings, mapping).unwrap();
    (cpu, gpu)
}

/// Largest distance between the two surfaces, and the largest displacement of the first.
fn gap(a: &dyn Simulation, b: &dyn Simulation) -> (f64, f64) {
    let (mut xa, mut xb) = (Vec::new(), Vec::new());
    a.vertex_positions(&mut xa).unwrap();
    b.vertex_positions(&mut xb).unwrap();
    assert_eq!(xa.len(), xb.len(), "the same split surface");
    let rest = &a.rest_mesh().positions;
    let d = xa.iter().zip(&xb).map(|(p, q)| (0..3).map(|k| (p[k] - q[k]) as f64).map(|v| v * v).sum::<f64>().sqrt());
    let u = xa.iter().zip(rest).map(|(p, r)| (0..3).map(|k| p[k] as f64 - r[k]).map(|v| v * v).sum::<f64>().sqrt());
    (d.fold(0.0, f64::max), u.fold(0.0, f64::max))
}

/// A contact correction as the plugin's rapier contact makes one: nodes below a floor at
/// y = -0.03 are projected onto it and their downward velocity removed, from the body's own
/// state (each backend from its own).
fn floor(sim: &mut dyn Simulation) -> usize {
    let (x, v) = sim.node_state().unwrap();
    let n = x.len();
    let (mut du, mut dv) = (vec![[0.0; 3]; n], vec![[0.0; 3]; n]);
    let mut touching = 0;
    for k in 0..n {
        if x[k][1] < -0.03 && !sim.is_fixed(k) {
            du[k][1] = -0.03 - x[k][1];
            dv[k][1] = (-v[k][1]).max(0.0);
            touching += 1;
        }
    }
    sim.correct(&du, &dv).unwrap();
    touching
}

/// Invariant: whole frames agree on the two backends through everything a frame does: steps,
/// a grasp that lifts the tip and lets go (`hold`), contact corrections against a floor
/// (`node_state` / `correct`: on the GPU from the step's own readback, uploaded node by node),
/// and a cut across the bar with the tool where the body is now (`cut`, the surface split and
/// re-mapped on both). Bound: the surfaces within 1% of the largest displacement over frames
/// 8-89, the bound of the plugin's App-level parity test (f32 on both, different summation
/// orders, each step solved to 1e-5). The GPU dispatches an iteration budget learned from the
/// steps before, so its first steps and a step after a sudden change (the grasp taking hold or
/// letting go) may run out of it (each says so; at most 6 of 90), and the bound holds through
/// them. With Jacobi and with the multigrid V-cycle.
#[test]
fn cpu_and_gpu_bodies_agree_frame_by_frame() {
    for pre in [Preconditioner::Jacobi, Preconditioner::Multigrid] {
        let Some(ctx) = GpuContext::for_tests() else { return };
        let (mut cpu, mut gpu) = pair(ctx, pre);
        assert_eq!((cpu.kind(), gpu.kind()), (BackendKind::CpuF32, BackendKind::Gpu));
        let tip: Vec<u32> = cpu.nodes_within([0.2, 0.0, 0.0], 0.025);
        assert!(!tip.is_empty());
        let blade = Blade::straight(DVec3::new(0.1, 0.0, -0.05), DVec3::new(0.1, 0.0, 0.05)).unwrap();
        let (mut cpu_edge, mut gpu_edge) = (RestEdge::default(), RestEdge::default());
        let (mut worst, mut touched, mut cut_pieces) = (0.0f64, 0, 0);
        let mut unconverged = Vec::new();
        for frame in 0..90 {
            let sims: [&mut dyn Simulation; 2] = [&mut cpu, &mut gpu];
            for sim in sims {
                match frame {
                    // the grasp: the tip held where it is, lifted 2 mm a frame, then let go
                    10..=29 => {
                        for &k in &tip {
                            let d = sim.displacement(k as usize);
                            sim.hold(k as usize, Some([d[0], d[1] + 0.002, d[2]])).unwrap();
                        }
                    }
                    30 => {
                        for &k in &tip {
                            sim.hold(k as usize, None).unwrap();
                        }
                    }
                    _ => {}
                }
                let s = sim.step(DT, G).unwrap();
                if s.relative_residual > 1e-5 {
                    // the GPU's first steps learn its iteration budget; one that runs out says so
                    assert_eq!(sim.kind(), BackendKind::Gpu, "frame {frame}: the CPU step converges");
                    unconverged.push(frame);
                }
                if (40..70).contains(&frame) {
                    touched += floor(sim);
                }
            }
            if (50..56).contains(&frame) {
                // the blade down through the top half of the bar over six frames
                let y = |k: i32| 0.05 - 0.011 * k as f64;
                let k = frame - 50;
                let (a, b) = (
                    Pose::from_translation(DVec3::new(0.0, y(k), 0.0)),
                    Pose::from_translation(DVec3::new(0.0, y(k + 1), 0.0)),
                );
                let rc = cpu.cut(&blade, &a, &b, &CutSettings::default(), &mut cpu_edge).unwrap();
                let rg = gpu.cut(&blade, &a, &b, &CutSettings::default(), &mut gpu_edge).unwrap();
                assert_eq!(rc.triangles_added, rg.triangles_added, "frame {frame}: the same cut");
                cut_pieces = cut_pieces.max(rc.triangles_added);
            }
            if frame < 8 {
                continue; // the budget is being learned
            }
            let (d, u) = gap(&cpu, &gpu);
            worst = worst.max(d / u.max(1e-9));
            assert!(
                d <= 0.01 * u.max(1e-3),
                "{pre:?}, frame {frame}: surfaces {d:.3e} m apart, largest displacement {u:.3e} m"
            );
        }
        // the budget is learned from the steps before: a sudden change (the grasp taking hold
        // or letting go) costs one step that runs out of it, and the next has twice as many
        assert!(unconverged.len() <= 6, "{pre:?}: GPU steps that ran out of budget: {unconverged:?}");
        assert!(touched > 0, "the floor was touched");
        assert!(cut_pieces > 0, "the blade cut");
        println!(
            "{pre:?}: worst surface gap over frames 8-89 {:.2e} of the largest displacement; GPU steps out of budget {unconverged:?}; {} node contacts; preconditioners: cpu {}, gpu {}",
            worst,
            touched,
            cpu.preconditioner(),
            gpu.preconditioner()
        );
    }
}

/// Invariant: on the GPU a load that changes on a few nodes uploads those nodes only (soft
/// contact's load relaxes towards its target a step at a time, on the nodes beneath the piece),
/// and the device's other nodes keep their forces. Exact byte counts: 12 bytes per node whose
/// force changed, nothing for a field set again unchanged, the whole field (12 bytes per node)
/// where more than a quarter of the nodes changed, the nodes that had a force when the field
/// is taken off (and again from none when it is put back); a plain step of this body uploads
/// nothing else (asserted). A second GPU body gets the same loads always whole (each preceded by a
/// field on every node): the two end bit for bit alike (the same kernels on the same data), so
/// what the batched uploads left on the device is the whole field.
#[test]
fn a_load_changed_on_a_few_nodes_uploads_those_nodes_only() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let Some(other_ctx) = GpuContext::for_tests() else { return };
    let (_, mut gpu) = pair(ctx, Preconditioner::Jacobi);
    let (_, mut whole) = pair(other_ctx, Preconditioner::Jacobi);
    let n = gpu.node_count();
    let tip = gpu.nodes_within([0.2, 0.0, 0.0], 0.025);
    assert!(!tip.is_empty() && tip.len() < n / 8, "the tip is a few nodes: {} of {n}", tip.len());
    for sim in [&mut gpu, &mut whole] {
        sim.step(DT, [0.0; 3]).unwrap();
        assert_eq!(sim.step(DT, [0.0; 3]).unwrap().uploaded_bytes, 0, "a plain step uploads nothing");
    }
    let mut f = vec![[0.0f64; 3]; n];
    for &k in &tip {
        f[k as usize][1] = -0.05 / tip.len() as f64;
    }
    // (the field, the bytes it must upload): the load put on, half of it relaxed, the same
    // again, a field on every node, the tip's alone again (every node changed), taken off, and
    // put back
    let half: Vec<u32> = tip.iter().copied().step_by(2).collect();
    let mut relaxed = f.clone();
    for &k in &half {
        relaxed[k as usize][1] *= 0.5;
    }
    let everywhere = vec![[0.0, -0.02 / n as f64, 0.0]; n];
    let twelve = |k: usize| 12 * k as u64;
    let sequence = [
        (f.clone(), twelve(tip.len())),
        (relaxed.clone(), twelve(half.len())),
        (relaxed, 0),
        (everywhere, twelve(n)),
        (f.clone(), twelve(n)),
        (vec![[0.0; 3]; n], twelve(tip.len())),
        (f, twelve(tip.len())),
    ];
    let other = vec![[1e-3, 0.0, 0.0]; n];
    for (load, bytes) in sequence {
        gpu.set_external_forces(&load).unwrap();
        assert_eq!(gpu.step(DT, [0.0; 3]).unwrap().uploaded_bytes, bytes, "bytes uploaded for the load");
        whole.set_external_forces(&other).unwrap();
        whole.set_external_forces(&load).unwrap();
        assert_eq!(whole.step(DT, [0.0; 3]).unwrap().uploaded_bytes, twelve(2 * n), "two whole fields");
        for _ in 0..11 {
            gpu.step(DT, [0.0; 3]).unwrap();
            whole.step(DT, [0.0; 3]).unwrap();
        }
    }
    let (d, u) = gap(&gpu, &whole);
    println!("after the loads: batched and whole uploads end {d:.2e} m apart of {u:.2e} m");
    assert!(u > 1e-4, "the loads moved the bar: {u:.3e} m");
    assert_eq!(d, 0.0, "the batched uploads left the whole field on the device");
}

/// Invariant: external nodal forces (what soft contact puts on a body that another rests on)
/// load both backends alike and stay until set again. The clamped cantilever, without gravity,
/// gets 0.05 N down spread over its tip nodes for 60 steps: both tips sag, their surfaces within
/// 1% of the largest displacement of each other (the frame-by-frame tolerance above: f32 with
/// different reduction orders); zeros then take the load off and the tip springs back above
/// half its sag within 60 steps (damped, so not all the way). A wrong count or a non-finite
/// force is refused with an error.
#[test]
fn external_forces_load_both_backends_alike() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let (mut cpu, mut gpu) = pair(ctx, Preconditioner::Jacobi);
    let tip = cpu.nodes_within([0.2, 0.0, 0.0], 0.025);
    let n = cpu.node_count();
    let mut f = vec![[0.0f64; 3]; n];
    for &k in &tip {
        f[k as usize][1] = -0.05 / tip.len() as f64;
    }
    let sag =
        |sim: &dyn Simulation| tip.iter().map(|&k| sim.displacement(k as usize)[1]).sum::<f64>() / tip.len() as f64;
    for sim in [&mut cpu as &mut dyn Simulation, &mut gpu] {
        assert!(sim.set_external_forces(&f[..n - 1]).is_err(), "a wrong count is refused");
        let mut bad = f.clone();
        bad[tip[0] as usize][0] = f64::NAN;
        assert!(sim.set_external_forces(&bad).is_err(), "a NaN force is refused");
        sim.set_external_forces(&f).unwrap();
        for _ in 0..60 {
            sim.step(DT, [0.0; 3]).unwrap();
        }
    }
    let (d, u) = gap(&cpu, &gpu);
    let (sc, sg) = (sag(&cpu), sag(&gpu));
    println!("tip sag: CPU {:.3} mm, GPU {:.3} mm; surfaces {d:.2e} m apart of {u:.2e} m", sc * 1e3, sg * 1e3);
    assert!(sc < -1e-4 && sg < -1e-4, "the load bends both down: {sc} {sg}");
    assert!(d <= 0.01 * u.max(1e-3), "surfaces {d:.3e} m apart, largest displacement {u:.3e} m");
    for sim in [&mut cpu as &mut dyn Simulation, &mut gpu] {
        sim.set_external_forces(&vec![[0.0; 3]; n]).unwrap();
        for _ in 0..60 {
            sim.step(DT, [0.0; 3]).unwrap();
        }
    }
    let (rc, rg) = (sag(&cpu), sag(&gpu));
    println!("after unloading: CPU {:.3} mm, GPU {:.3} mm", rc * 1e3, rg * 1e3);
    assert!(rc > 0.5 * sc && rg > 0.5 * sg, "the tips spring back: {rc} of {sc}, {rg} of {sg}");
}

/// Invariant: the force a held node's neighbourhood puts on it (`held_forces`: what the
/// contact's release test and the soft holds' loads read) of a corotational body turned
/// rigidly by 60 degrees is its weight alone, on the GPU as on the CPU: a rigid turn strains
/// nothing. Bound: within 5% of the node's weight on each backend (the corotated strain of a
/// rigid turn is zero up to f32 round-off of `E * 1e-7`, ~1e-3 N/m^2 here; the MLS fit
/// reproduces the linear field, so the hourglass term is round-off too), and the two backends
/// within 5% of the weight of each other. The test discriminates: a linear body turned the same
/// way puts more than ten times its weight on the same nodes (the turn's spurious strain). The
/// GPU body once evaluated its held nodes linearly whatever its model: in `tumor_resection`
/// the forceps tilted the lifted piece and its bottom's holds on the table never let go.
#[test]
fn a_turned_corotational_body_holds_only_its_weight_on_both_backends() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let ctx = Arc::new(ctx);
    let (min, max) = ([0.0, -0.02, -0.02], [0.1, 0.02, 0.02]);
    let shape = Shape::Cuboid { min, max };
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
    let mesh = TriMesh::cuboid_subdivided(min, max, 4);
    let (c, s) = (60f64.to_radians().cos(), 60f64.to_radians().sin());
    let turn = |x: [f64; 3]| [c * x[0] - s * x[1] - x[0], s * x[0] + c * x[1] - x[1], 0.0];
    let mut forces = Vec::new();
    for elastic in [ElasticModel::Corotational, ElasticModel::Linear] {
        let settings = SolverSettings::default().elastic_model(elastic);
        let cpu = CpuSim::new(
            EfgBody::new(model.clone(), settings).unwrap(),
            SurfaceMapping::new(&model, mesh.clone()).unwrap(),
        );
        let mapping = SurfaceMapping::new(&model, mesh.clone()).unwrap();
        let gpu = GpuSim::with_surface(ctx.clone(), &mut model, settings, mapping).unwrap();
        let mut pair: [Box<dyn Simulation>; 2] = [Box::new(cpu), Box::new(gpu)];
        let n = pair[0].node_count();
        let du: Vec<[f64; 3]> = (0..n).map(|k| turn(pair[0].rest_node(k))).collect();
        let bottom: Vec<u32> = (0..n as u32).filter(|&k| pair[0].rest_node(k as usize)[1] < -0.015).collect();
        assert!(bottom.len() >= 8, "the bottom face's nodes: {}", bottom.len());
        let weight: Vec<f64> = bottom.iter().map(|&k| pair[0].masses()[k as usize] * 9.81).collect();
        let mut per = Vec::new();
        for sim in pair.iter_mut() {
            sim.correct(&du, &vec![[0.0; 3]; n]).unwrap();
            let f = sim.held_forces(&bottom, G).expect("forces of the held nodes");
            // the elastic part, over the node's weight
            let excess: Vec<f64> =
                f.iter().zip(&weight).map(|(f, w)| DVec3::new(f[0], f[1] + w, f[2]).length() / w).collect();
            per.push((f, excess));
        }
        let worst = |e: &[f64]| e.iter().copied().fold(0.0, f64::max);
        println!(
            "{elastic:?}: elastic force over weight, worst of {} nodes: CPU {:.3}, GPU {:.3}",
            bottom.len(),
            worst(&per[0].1),
            worst(&per[1].1)
        );
        forces.push(per);
    }
    let (rot, lin) = (&forces[0], &forces[1]);
    for (name, (_, excess)) in ["CPU", "GPU"].iter().zip(rot) {
        let w = excess.iter().copied().fold(0.0, f64::max);
        assert!(w < 0.05, "{name}: a corotational body turned rigidly holds more than its weight: {w:.3} of it");
    }
    for (k, (fc, fg)) in rot[0].0.iter().zip(&rot[1].0).enumerate() {
        let d = DVec3::from(*fc).distance(DVec3::from(*fg));
        assert!(d < 0.05 * DVec3::from(*fc).length(), "node {k}: CPU {fc:?}, GPU {fg:?}");
    }
    for (name, (_, excess)) in ["CPU", "GPU"].iter().zip(lin) {
        let w = excess.iter().copied().fold(0.0, f64::max);
        assert!(w > 10.0, "{name}: the linear body's spurious force should be large: {w:.3} of its weight");
    }
}

/// Invariant: a GPU body that maps its render surface on the device
/// (`Simulation::map_surface_on_device`) leaves in `device_surface`'s buffers, after every
/// step and every contact correction (read after the frame's correction, against a floor the
/// sagging bar reaches), the surface the CPU maps from the same displacements:
/// positions to 1e-6 m (f32 round-off on coordinates of ~0.2 m, should the device sum the
/// weighted rows in another order; measured 0: the same order) and the skin's and the cut faces' normals to 1e-4 of
/// `surface::split_normals` (unit vectors summed from the same triangles; measured ~1e-7),
/// with the split vertices of an incision through the bar's top four fifths (the surface
/// synced in the next step; between the cut and that step `device_surface` is `None`).
/// Mapping on the device changes nothing the solver computes: a second GPU body without it
/// ends bit for bit the same. A step without a cut uploads nothing for the surface.
#[test]
fn a_gpu_body_maps_its_render_surface_on_the_device_through_cuts_and_contact() {
    let Some(ctx) = GpuContext::for_tests() else { return };
    let Some(ctx2) = GpuContext::for_tests() else { return };
    let (_, mut gpu) = pair(ctx, Preconditioner::Jacobi);
    let (_, mut plain) = pair(ctx2, Preconditioner::Jacobi);
    assert!(gpu.map_surface_on_device().unwrap());
    assert!(gpu.device_surface().is_some() && plain.device_surface().is_none());
    let uncut_vertices = gpu.vertex_count();
    let blade = Blade::straight(DVec3::new(0.1, 0.0, -0.05), DVec3::new(0.1, 0.0, 0.05)).unwrap();
    let (mut edge, mut plain_edge) = (RestEdge::default(), RestEdge::default());
    let (mut worst_x, mut worst_n, mut checked) = (0.0f32, 0.0f32, 0);
    let mut quiet_up = Vec::new();
    let mut touched = 0;
    for frame in 0..40 {
        let cut_frame = (10..16).contains(&frame);
        if cut_frame {
            let y = |k: i32| 0.05 - 0.011 * k as f64;
            let k = frame - 10;
            let (a, b) = (
                Pose::from_translation(DVec3::new(0.0, y(k), 0.0)),
                Pose::from_translation(DVec3::new(0.0, y(k + 1), 0.0)),
            );
            gpu.cut(&blade, &a, &b, &CutSettings::default(), &mut edge).unwrap();
            plain.cut(&blade, &a, &b, &CutSettings::default(), &mut plain_edge).unwrap();
            assert!(gpu.device_surface().is_none(), "frame {frame}: stale until the next step");
        }
        let s = gpu.step(DT, G).unwrap();
        plain.step(DT, G).unwrap();
        if frame > 20 && frame < 25 {
            quiet_up.push(s.uploaded_bytes);
        }
        if (25..35).contains(&frame) {
            touched += floor(&mut gpu);
            floor(&mut plain);
        }
        let (x, skin, cap) = gpu.read_device_surface().unwrap().expect("mapped on the device");
        let mut cpu_x = Vec::new();
        gpu.vertex_positions(&mut cpu_x).unwrap();
        assert_eq!(x.len(), cpu_x.len(), "frame {frame}: the device maps the split surface");
        let (cpu_skin, cpu_cap) =
            bevy_efg::surface::split_normals(&cpu_x, &gpu.rest_mesh().triangles, gpu.cap_triangles());
        let d = |a: &[[f32; 3]], b: &[[f32; 3]]| {
            a.iter().zip(b).flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs())).fold(0.0f32, f32::max)
        };
        worst_x = worst_x.max(d(&x, &cpu_x));
        worst_n = worst_n.max(d(&skin, &cpu_skin)).max(d(&cap, &cpu_cap));
        checked += 1;
    }
    let caps = gpu.cap_triangles();
    println!(
        "device surface vs CPU mapping over {checked} frames: positions {worst_x:.2e} m, normals {worst_n:.2e}; \
         {uncut_vertices} -> {} vertices, {} cap triangles; uploads of quiet steps {quiet_up:?}",
        gpu.vertex_count(),
        caps.len()
    );
    assert!(gpu.vertex_count() > uncut_vertices && !caps.is_empty(), "the blade split the surface");
    assert!(touched > 0, "the floor corrected some nodes");
    assert!(worst_x <= 1e-6, "positions {worst_x}");
    assert!(worst_n <= 1e-4, "normals {worst_n}");
    assert!(quiet_up.iter().all(|&b| b == 0), "a step without a cut uploads nothing: {quiet_up:?}");
    let (mut a, mut b) = (Vec::new(), Vec::new());
    gpu.node_positions(&mut a);
    plain.node_positions(&mut b);
    assert!(a.iter().zip(&b).all(|(p, q)| p.map(f32::to_bits) == q.map(f32::to_bits)), "the solver is unchanged");
}
