//! A long cutting session on the path the plugin runs: random rotating strokes through a soft
//! sphere, each over six frames at 60 Hz, driven through `bevy_efg::sim::CpuSim` (the object the
//! plugin's systems drive) exactly as the plugin does a frame: the cut where the body is now
//! (`Simulation::cut`: `cut_deformed` plus the render surface's split and re-mapping), the
//! implicit step (the default converged solve, f32, 2 threads), then the surface's positions and
//! normals (what the writeback copies into Bevy's mesh; that copy is not timed). Prints, per
//! window of strokes, the median cost of a cutting frame (cut + surface) and of its step, and
//! checks after every stroke that no split was skipped and the split surface is closed.
//!
//! ```text
//! cargo run --release --no-default-features --example session_benchmark [-- --strokes N] [--cells N] [--torus]
//! ```

use bevy_efg::cut::RestEdge;
use bevy_efg::prelude::*;
use bevy_efg::sim::{CpuSim, Simulation};
use glam::DVec3;

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let strokes = arg("--strokes", 200);
    let cells = arg("--cells", 5000);
    let torus = std::env::args().any(|a| a == "--torus");
    // the body spans about 2 * radius; a torus of major radius 0.035 m and tube 0.015 m lies
    // round the y axis
    let radius = 0.05;
    let (shape, volume, bottom) = if torus {
        let (major, minor) = (0.035, 0.015);
        let volume = 2.0 * std::f64::consts::PI.powi(2) * major * minor * minor;
        (Shape::Torus { center: [0.0; 3], major, minor }, volume, -minor)
    } else {
        (Shape::Sphere { center: [0.0; 3], radius }, 4.0 / 3.0 * std::f64::consts::PI * radius.powi(3), -radius)
    };
    let h = (volume / cells as f64).cbrt();
    let mut model = EfgModel::<f32>::build(&shape, Material::soft_tissue(), &BuildSettings::new(h)).expect("build");
    model.fix_nodes_where(|p| p[1] < bottom + 0.6 * h);
    let mass0 = model.total_mass();
    let mesh = if torus {
        TriMesh::torus([0.0; 3], 0.035, 0.015 * 0.99, 128, 32)
    } else {
        TriMesh::uv_sphere([0.0; 3], radius * 0.99, 96, 48)
    };
    let settings = SolverSettings::default().threads(2).elastic_model(ElasticModel::Corotational);
    let surface = SurfaceMapping::new(&model, mesh).expect("surface");
    let mut sim = CpuSim::new(EfgBody::new(model, settings).expect("body"), surface);
    println!(
        "{}, {} cells, {} nodes, {} surface vertices; {strokes} strokes of 6 frames",
        if torus { "torus R = 0.035 m, r = 0.015 m".to_string() } else { format!("sphere r = {radius} m") },
        sim.body.model().cell_count(),
        sim.node_count(),
        sim.vertex_count()
    );
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut positions, mut per_stroke) = (Vec::new(), Vec::new());
    let g = [0.0, -9.81, 0.0];
    for k in 0..strokes {
        // a random plane through the sphere: the blade spans it along t1 and sweeps along t2
        let n = DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize();
        let t1 = n.any_orthonormal_vector();
        let t2 = n.cross(t1);
        let c = n * (rnd() - 0.5) * 0.6 * radius;
        let blade = Blade::straight(c - 2.0 * radius * t1, c + 2.0 * radius * t1).expect("blade");
        let mut edge = RestEdge::default();
        let (mut cut_ms, mut step_ms, mut body_ms, mut mg_ms) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for f in 0..6 {
            let s = |f: usize| 1.6 * radius * (1.0 - f as f64 / 3.0);
            let (a, b) = (Pose::from_translation(s(f) * t2), Pose::from_translation(s(f + 1) * t2));
            let t = std::time::Instant::now();
            let r = sim.cut(&blade, &a, &b, &CutSettings::default(), &mut edge).expect("cut");
            let cut = t.elapsed().as_secs_f64() * 1e3;
            body_ms.push(r.detect_ms + r.topology_ms);
            mg_ms.push(sim.body.multigrid_stats().map_or(0.0, |m| m.setup_ms));
            let st = sim.step(1.0 / 60.0, g).expect("step");
            let t = std::time::Instant::now();
            sim.vertex_positions(&mut positions).expect("positions");
            let normals = sim.vertex_normals(&positions).expect("normals");
            assert_eq!(normals.len(), positions.len());
            cut_ms.push(cut + t.elapsed().as_secs_f64() * 1e3);
            step_ms.push(st.ms);
        }
        assert_eq!(sim.surface.splits_skipped(), 0, "stroke {k}: a split was skipped");
        if let Err(e) = sim.surface.mesh().validate() {
            panic!("stroke {k}: the split surface is not closed: {e}");
        }
        per_stroke.push((median(cut_ms), median(step_ms), median(body_ms), median(mg_ms)));
        if (k + 1) % 25 == 0 {
            println!(
                "after {:>4} strokes: cut + surface {:.1} ms a cutting frame (the body's detection and topology {:.1} ms of it, its multigrid levels {:.1} ms), step {:.1} ms (medians of strokes {}-{}); {} surface vertices, rows grown {} times",
                k + 1,
                median(per_stroke[k + 1 - 25..].iter().map(|p| p.0).collect()),
                median(per_stroke[k + 1 - 25..].iter().map(|p| p.2).collect()),
                median(per_stroke[k + 1 - 25..].iter().map(|p| p.3).collect()),
                median(per_stroke[k + 1 - 25..].iter().map(|p| p.1).collect()),
                k + 2 - 25,
                k + 1,
                sim.vertex_count(),
                sim.surface.storage_grows()
            );
        }
    }
    let w = (strokes / 4).clamp(1, 50);
    let first = median(per_stroke[..w].iter().map(|p| p.0).collect());
    let last = median(per_stroke[strokes - w..].iter().map(|p| p.0).collect());
    let mass = sim.body.model().total_mass();
    println!(
        "cut + surface per cutting frame: first {w} strokes {first:.1} ms, last {w} {last:.1} ms ({:.2}x); splits skipped 0; surface closed after every stroke; total mass {:.6} kg -> {:.6} kg ({:+.2e} relative)",
        last / first,
        mass0,
        mass,
        mass / mass0 - 1.0
    );
}
