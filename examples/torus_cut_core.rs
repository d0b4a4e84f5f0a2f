//! The paper's test case without Bevy, timing the core alone: a soft torus resting on its lowest
//! nodes deforms under gravity while a blade on a predetermined trajectory cuts down through its
//! tube; a 50k-triangle render surface follows. Runs the implicit step on the GPU when wgpu finds
//! a hardware adapter (and says which), on the CPU otherwise: a software adapter (Mesa's
//! lavapipe) is slower than the CPU path, so it is used only with `--gpu`; `--cpu` forces the
//! CPU. Prints per-phase timings every half second and a summary, then exits. The same scene in
//! Bevy, rendered, is `examples/torus_cut.rs`.
//!
//! ```text
//! cargo run --release --no-default-features --example torus_cut_core                  # ~20k cells, GPU if any
//! cargo run --release --no-default-features --example torus_cut_core -- --cpu --cells 5000
//! cargo run --release --no-default-features --example torus_cut_core -- --gpu          # even on a software adapter
//! ```

use std::time::Instant;

use bevy_efg::gpu::{GpuContext, GpuSolver};
use bevy_efg::prelude::*;
use glam::DVec3;

fn arg<T: std::str::FromStr>(name: &str) -> Option<T> {
    let a: Vec<String> = std::env::args().collect();
    a.iter().position(|x| x == name).and_then(|i| a.get(i + 1)).and_then(|v| v.parse().ok())
}

fn main() {
    if let Err(e) = run() {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), EfgError> {
    let cells: usize = arg("--cells").unwrap_or(20_000);
    let frames: usize = arg("--frames").unwrap_or(180);
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    // boundary cells add ~15% at 20k: aim a little coarser than volume / cells
    let h = (shape.validate()? / cells as f64).cbrt() * 1.05;
    let t = Instant::now();
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(h))?;
    model.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let mut surface = SurfaceMapping::new(&model, TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100))?;
    println!(
        "torus: {} cells, {} nodes, h = {:.1} mm, surface {} triangles; built in {:.0} ms",
        model.cell_count(),
        model.node_count(),
        h * 1e3,
        surface.mesh().triangles.len(),
        t.elapsed().as_secs_f64() * 1e3
    );
    let settings = SolverSettings::default().max_iterations(20).elastic_model(ElasticModel::Corotational);
    let mut cpu = EfgBody::new(model.clone(), settings)?;
    cpu.set_gravity([0.0, -9.81, 0.0])?;
    let mut gpu = None;
    if !std::env::args().any(|a| a == "--cpu") {
        match GpuContext::headless() {
            Ok(ctx) if ctx.adapter.device_type == wgpu::DeviceType::Cpu && !std::env::args().any(|a| a == "--gpu") => {
                println!(
                    "backend: CPU (the only adapter, {}, is a software one; --gpu uses it anyway)",
                    ctx.adapter.name
                );
            }
            Ok(ctx) => {
                println!(
                    "backend: GPU, {} ({:?}, {:?})",
                    ctx.adapter.name, ctx.adapter.backend, ctx.adapter.device_type
                );
                let solver = GpuSolver::new(&ctx, &mut model, settings)?;
                gpu = Some((ctx, solver));
            }
            Err(e) => println!("backend: CPU ({e})"),
        }
    } else {
        println!("backend: CPU (--cpu)");
    }
    // The blade: 0.3 m along z, moving down through the tube at x = 0.3 m during frames 30-120.
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.15), DVec3::new(0.0, 0.0, 0.15))?;
    let pose = |k: usize| {
        let s = (k.clamp(30, 120) - 30) as f64 / 90.0;
        Pose::from_translation(DVec3::new(0.3, 0.12 - 0.26 * s, 0.0))
    };
    let dt = 1.0 / 60.0;
    let (mut u, mut x) = (Vec::new(), Vec::new());
    let mut totals = [0.0f64; 4]; // cut, step, surface, frame
    let mut worst = 0.0f64;
    let mut bytes = (0usize, 0usize);
    let mut pieces = 1;
    let mut dust: Vec<u32> = Vec::new();
    for frame in 1..=frames {
        let t0 = Instant::now();
        let (detect_topology, upload) = if (31..=120).contains(&frame) {
            let r = match &mut gpu {
                Some(_) => model.cut(&blade, &pose(frame - 1), &pose(frame), &CutSettings::default())?,
                None => cpu.cut(&blade, &pose(frame - 1), &pose(frame), &CutSettings::default())?,
            };
            surface.update_after_cut(if gpu.is_some() { &model } else { cpu.model() }, &r)?;
            pieces = r.fragments.len();
            dust.extend_from_slice(&r.dropped_nodes);
            let up = r.upload;
            let s = surface.upload_bytes();
            (r.detect_ms + r.topology_ms, (up.batched + s.batched, up.full + s.full))
        } else {
            (0.0, (0, 0))
        };
        let t1 = Instant::now();
        let (iterations, step_ms) = match &mut gpu {
            Some((ctx, solver)) => {
                solver.upload(ctx, &mut model);
                if !dust.is_empty() {
                    // Nodes a cut left as dust are held where they are, as the CPU body does.
                    solver.hold_nodes(ctx, &dust, &u)?;
                    dust.clear();
                }
                let s = solver.step(ctx, &model, dt, [0.0, -9.81, 0.0], &mut u)?;
                (s.iterations, s.total_ms)
            }
            None => {
                let s = cpu.step(dt)?;
                u.clear();
                u.extend_from_slice(cpu.displacements());
                cpu.model_mut().clear_dirty();
                (s.iterations, s.total_ms)
            }
        };
        let t2 = Instant::now();
        surface.positions_into(&u, &mut x)?;
        let _normals = surface.normals(&x)?;
        surface.clear_dirty();
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let frame_ms = ms(t0, t3);
        totals[0] += detect_topology;
        totals[1] += step_ms;
        totals[2] += ms(t2, t3);
        totals[3] += frame_ms;
        worst = worst.max(frame_ms);
        bytes.0 += upload.0;
        bytes.1 += upload.1;
        if frame % 30 == 0 {
            let sag = x.iter().map(|p| p[1] as f64).fold(f64::INFINITY, f64::min);
            println!(
                "t = {:.1} s: cut {:.2} ms, step {:.2} ms ({iterations} it), surface {:.2} ms, frame {:.2} ms; {pieces} piece(s); lowest vertex y = {:.4} m",
                frame as f64 * dt,
                detect_topology,
                step_ms,
                ms(t2, t3),
                frame_ms,
                sag
            );
            let _ = t1;
        }
    }
    let n = frames as f64;
    println!(
        "mean per frame: cut {:.2} ms, step {:.2} ms, surface {:.2} ms, total {:.2} ms ({:.0} fps); worst frame {:.2} ms",
        totals[0] / n,
        totals[1] / n,
        totals[2] / n,
        totals[3] / n,
        1e3 * n / totals[3],
        worst
    );
    if bytes.1 > 0 {
        println!(
            "uploads during the cut: {} B batched against {} B full ({:.1}% saved)",
            bytes.0,
            bytes.1,
            100.0 * (1.0 - bytes.0 as f64 / bytes.1 as f64)
        );
    }
    Ok(())
}
