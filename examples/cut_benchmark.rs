//! Cutting benchmark: the paper's torus at ~20k and ~80k cells, cut by a straight blade along a
//! predetermined stroke (down through the tube over 60 frames at 60 Hz) while it deforms under
//! gravity. Prints, and writes to `docs/CUT_BENCHMARK.md`: per frame, the cut detection, the
//! topology update, the render-surface update (re-mapping the vertices near the cut and
//! computing the 50k-triangle surface's positions and normals) and the deformation step (f32,
//! 20 PCG iterations, 2 threads), medians and worst over the cutting frames, and the bytes a
//! batched upload (volume rows and surface rows) moves against a full one.
//!
//! And the same stroke on the path the plugin runs for a CPU body: `bevy_efg::sim::CpuSim` with
//! the plugin's default solver (converged to its tolerance), the cut made where the body is now
//! (`Simulation::cut`: `cut_deformed` plus the surface's split and re-mapping), then the step,
//! then the positions and normals the writeback copies into Bevy's mesh: per cutting frame, the
//! cut and surface together and the whole frame, each timed as one span (not a sum of medians).
//!
//! ```text
//! cargo run --release --example cut_benchmark [-- --quick] [--no-write]
//! ```

use std::fmt::Write as _;

use bevy_efg::cut::RestEdge;
use bevy_efg::prelude::*;
use bevy_efg::sim::{CpuSim, Simulation};
use glam::DVec3;

fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[v.len() - 1])
}

struct Row {
    cells: usize,
    detect: (f64, f64),
    topology: (f64, f64),
    step: (f64, f64),
    surface: (f64, f64),
    rows_per_frame: f64,
    batched: f64,
    full: usize,
    fragments: usize,
}

/// Frames of the stroke.
const FRAMES: usize = 60;

/// The paper's torus at cell size `h` resting on its lowest nodes, its render surface, and the
/// blade with its pose at frame `k` of the stroke (across the tube at x = 0.3, along z, 0.3 m
/// long, moving down from above it).
fn torus_and_stroke(h: f64) -> (EfgModel<f32>, TriMesh, Blade, impl Fn(usize) -> Pose) {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let mut m = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(h)).expect("build");
    m.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let mesh = TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100);
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.15), DVec3::new(0.0, 0.0, 0.15)).expect("blade");
    let pose = |k: usize| Pose::from_translation(DVec3::new(0.3, 0.12 - 0.2 * k as f64 / FRAMES as f64, 0.0));
    (m, mesh, blade, pose)
}

fn run(h: f64) -> Row {
    let (m, mesh, blade, pose) = torus_and_stroke(h);
    let cells = m.cell_count();
    let settings = SolverSettings::default().max_iterations(20).relative_tolerance(0.0).threads(2);
    let mut body = EfgBody::new(m, settings).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    let mut surface = SurfaceMapping::new(body.model(), mesh).expect("surface");
    let mut positions = Vec::new();
    body.model_mut().clear_dirty();
    surface.clear_dirty();
    let (mut detect, mut topology, mut step, mut surf, mut rows, mut batched) =
        (vec![], vec![], vec![], vec![], 0usize, 0usize);
    let mut full = 0;
    let mut fragments = 1;
    for k in 1..=FRAMES {
        let r = body.cut(&blade, &pose(k - 1), &pose(k), &CutSettings::default()).expect("cut");
        let s = body.step(1.0 / 60.0).expect("step");
        let t = std::time::Instant::now();
        surface.update_after_cut(body.model(), &r).expect("surface");
        surface.positions_into(body.displacements(), &mut positions).expect("positions");
        let normals = surface.normals(&positions).expect("normals");
        let surface_ms = t.elapsed().as_secs_f64() * 1e3;
        assert_eq!(normals.len(), positions.len());
        if r.points_changed > 0 {
            detect.push(r.detect_ms);
            topology.push(r.topology_ms);
            step.push(s.total_ms);
            surf.push(surface_ms);
            rows += r.points_changed;
            batched += r.upload.batched + surface.upload_bytes().batched;
            full = r.upload.full + surface.upload_bytes().full;
        }
        fragments = r.fragments.len();
        body.model_mut().clear_dirty();
        surface.clear_dirty();
    }
    let n = detect.len().max(1) as f64;
    Row {
        cells,
        detect: stats(detect),
        topology: stats(topology),
        step: stats(step),
        surface: stats(surf),
        rows_per_frame: rows as f64 / n,
        batched: batched as f64 / n,
        full,
        fragments,
    }
}

/// The stroke on the plugin's path (see the module docs).
struct PathRow {
    cells: usize,
    /// `Simulation::cut` (cut where the body is + surface split and re-mapping), ms: median, worst.
    cut: (f64, f64),
    /// Of it, the body's detection and topology update (the report's), ms: median.
    body: f64,
    /// The whole cutting frame: cut, step, positions and normals, ms: median, worst.
    frame: (f64, f64),
    /// The step's median CG iterations.
    iterations: usize,
    /// The preconditioner the plugin's automatic choice was running at the end.
    preconditioner: &'static str,
}

fn run_plugin_path(h: f64) -> PathRow {
    let (m, mesh, blade, pose) = torus_and_stroke(h);
    let cells = m.cell_count();
    let surface = SurfaceMapping::new(&m, mesh).expect("surface");
    let mut sim = CpuSim::new(EfgBody::new(m, SolverSettings::default().threads(2)).expect("body"), surface);
    let (mut edge, mut positions) = (RestEdge::default(), Vec::new());
    let (mut cut, mut body, mut frame, mut iterations) = (vec![], vec![], vec![], vec![]);
    for k in 1..=FRAMES {
        let t = std::time::Instant::now();
        let r = sim.cut(&blade, &pose(k - 1), &pose(k), &CutSettings::default(), &mut edge).expect("cut");
        let cut_ms = t.elapsed().as_secs_f64() * 1e3;
        let s = sim.step(1.0 / 60.0, [0.0, -9.81, 0.0]).expect("step");
        sim.vertex_positions(&mut positions).expect("positions");
        let normals = sim.vertex_normals(&positions).expect("normals");
        assert_eq!(normals.len(), positions.len());
        if r.points_changed > 0 {
            cut.push(cut_ms);
            body.push(r.detect_ms + r.topology_ms);
            frame.push(t.elapsed().as_secs_f64() * 1e3);
            iterations.push(s.iterations as f64);
        }
    }
    let preconditioner = if sim.body.multigrid_stats().is_some() { "multigrid" } else { "Jacobi" };
    PathRow {
        cells,
        cut: stats(cut),
        body: stats(body).0,
        frame: stats(frame),
        iterations: stats(iterations).0 as usize,
        preconditioner,
    }
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let sizes: &[f64] = if quick { &[0.0145] } else { &[0.0145, 0.0092] };
    let mut out = Vec::new();
    for &h in sizes {
        let r = run(h);
        println!(
            "{:>6} cells: detect {:.3} ms (worst {:.3}), topology {:.3} ms (worst {:.3}), surface {:.2} ms, step {:.2} ms; {:.0} rows/frame; upload {:.0} B batched vs {} B full ({:.2}% saved); {} fragments",
            r.cells,
            r.detect.0,
            r.detect.1,
            r.topology.0,
            r.topology.1,
            r.surface.0,
            r.step.0,
            r.rows_per_frame,
            r.batched,
            r.full,
            100.0 * (1.0 - r.batched / r.full as f64),
            r.fragments
        );
        out.push(r);
    }
    let mut paths = Vec::new();
    for &h in sizes {
        let r = run_plugin_path(h);
        println!(
            "{:>6} cells, the plugin's path: cut + surface {:.2} ms (worst {:.2}; the body's detection and topology {:.2} ms of it), the cutting frame {:.1} ms (worst {:.1}), {} CG iterations a step ({})",
            r.cells, r.cut.0, r.cut.1, r.body, r.frame.0, r.frame.1, r.iterations, r.preconditioner
        );
        paths.push(r);
    }
    if std::env::args().any(|a| a == "--no-write") {
        return;
    }
    let mut md = String::new();
    let _ = writeln!(md, "# Cutting benchmark\n");
    let _ = writeln!(
        md,
        "Generated by `cargo run --release --example cut_benchmark{}`. Every figure is measured by that run.\n",
        if quick { " -- --quick" } else { "" }
    );
    let _ = writeln!(
        md,
        "The paper's torus (R = 0.3 m, r = 0.1 m, soft tissue) resting on its lowest nodes, cut by a straight 0.3 m blade moving down through the tube at x = 0.3 m over 60 frames, one implicit step (f32, 20 PCG iterations, 2 threads) per frame, and a 50k-triangle render surface re-mapped near the cut, split along the whole cut surface (crossed triangles split with a vertex per side, each boundary loop capped; rebuilt from the uncut mesh every cut frame, with what the frame's blade did not touch kept from the split before) and recomputed (positions and normals) every frame: the surface update column includes the split. Medians (worst) over the frames in which the cut changed rows. Uploads count the volume rows and the surface rows.\n"
    );
    let _ = writeln!(
        md,
        "| cells | detect (ms) | topology (ms) | detect + topology (ms) | surface update (ms) | deformation step (ms) | rows rewritten / frame | batched upload (B/frame) | full upload (B) | saved | fragments after |"
    );
    let _ = writeln!(md, "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &out {
        let _ = writeln!(
            md,
            "| {} | {:.3} ({:.3}) | {:.3} ({:.3}) | {:.3} | {:.2} ({:.2}) | {:.2} ({:.2}) | {:.0} | {:.0} | {} | {:.2}% | {} |",
            r.cells,
            r.detect.0,
            r.detect.1,
            r.topology.0,
            r.topology.1,
            r.detect.0 + r.topology.0,
            r.surface.0,
            r.surface.1,
            r.step.0,
            r.step.1,
            r.rows_per_frame,
            r.batched,
            r.full,
            100.0 * (1.0 - r.batched / r.full as f64),
            r.fragments
        );
    }
    let _ = writeln!(
        md,
        "\n## The path users run\n\nThe same stroke on the path the plugin runs for a CPU body: `bevy_efg::sim::CpuSim` with the plugin's default solver (`SolverSettings::default()`, converged to its tolerance, 2 threads), the blade cutting the body where it is now (`Simulation::cut`: `cut_deformed`, then the render surface's split and re-mapping), then the step, then the positions and normals the writeback copies into Bevy's mesh (Bevy's own copy not timed). Each figure is one timed span per cutting frame (median, worst), not a sum of medians.\n"
    );
    let _ = writeln!(
        md,
        "| cells | cut + surface (ms) | of it the body's detection + topology (ms) | the cutting frame (ms) | CG iterations a step | preconditioner (automatic choice) |"
    );
    let _ = writeln!(md, "|---:|---:|---:|---:|---:|---|");
    for r in &paths {
        let _ = writeln!(
            md,
            "| {} | {:.2} ({:.2}) | {:.2} | {:.1} ({:.1}) | {} | {} |",
            r.cells, r.cut.0, r.cut.1, r.body, r.frame.0, r.frame.1, r.iterations, r.preconditioner
        );
    }
    let _ = writeln!(
        md,
        "\nWith the multigrid preconditioner on, a cut also updates its coarse levels (part of the cut + surface column); the automatic choice measures both preconditioners on the running body, so a run may end on either."
    );
    if let Err(e) = std::fs::create_dir_all("docs").and_then(|_| std::fs::write("docs/CUT_BENCHMARK.md", md)) {
        eprintln!("could not write docs/CUT_BENCHMARK.md: {e}");
    } else {
        println!("wrote docs/CUT_BENCHMARK.md");
    }
}
