//! CPU benchmark of the EFG step on the paper's test case, a torus, from 1.5k to 80k cells.
//!
//! Prints, and writes to `docs/CPU_BENCHMARK.md`: ms per implicit step at 20 PCG iterations in f64
//! and f32 on 1 and 2 threads, the effective bandwidth of the matrix-free `K p` product beside
//! the machine's own bandwidth measured in the same run (a STREAM-like triad), and bytes per cell
//! of the whole body. Every figure is measured by this run.
//!
//! ```text
//! cargo run --release --example cpu_benchmark            # full sweep (a few minutes)
//! cargo run --release --example cpu_benchmark -- --quick # up to 20k cells, fewer steps
//! (add --no-write to print only)
//! ```

use std::fmt::Write as _;
use std::time::Instant;

#[path = "torus_common/mod.rs"]
mod torus_common;

use bevy_efg::prelude::*;
use rayon::prelude::*;
use torus_common::{cell_size_for, median, torus};

/// STREAM-like triad `a = b + s c` over 3 x 64 MiB of f64, best of 7 runs, in GB/s.
fn triad(threads: usize) -> f64 {
    let n = 8 << 20;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
    let b = vec![1.0f64; n];
    let c = vec![2.0f64; n];
    let mut a = vec![0.0f64; n];
    let mut best = f64::INFINITY;
    for _ in 0..7 {
        let t = Instant::now();
        pool.install(|| {
            a.par_chunks_mut(1 << 16).zip(b.par_chunks(1 << 16)).zip(c.par_chunks(1 << 16)).for_each(|((a, b), c)| {
                for i in 0..a.len() {
                    a[i] = b[i] + 3.0 * c[i];
                }
            })
        });
        best = best.min(t.elapsed().as_secs_f64());
    }
    assert!(a[n / 2] == 7.0);
    (3 * 8 * n) as f64 / best / 1e9
}

struct Row {
    cells: usize,
    nodes: usize,
    ms: [[f64; 2]; 2],     // [precision f64, f32][threads 1, 2]
    kp_ms: [[f64; 2]; 2],  // K*p time
    kp_gbs: [[f64; 2]; 2], // effective bandwidth
    bytes_per_cell: [f64; 2],
}

fn measure<T: Real>(h: f64, threads: usize, steps: usize) -> (usize, usize, f64, f64, f64, f64) {
    let mut model = EfgModel::<T>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("build");
    // Rest the torus on its lowest nodes, as on a table.
    model.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let cells = model.cell_count();
    let nodes = model.node_count();
    let settings = SolverSettings::default().max_iterations(20).relative_tolerance(0.0).threads(threads);
    let mut body = EfgBody::new(model, settings).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    for _ in 0..2 {
        body.step(1.0 / 60.0).expect("step");
    }
    let mut times = Vec::new();
    for _ in 0..steps {
        let s = body.step(1.0 / 60.0).expect("step");
        assert_eq!(s.iterations, 20);
        times.push(s.total_ms);
    }
    let p: Vec<[T; 3]> = body.velocities().to_vec();
    let mut out = vec![[T::ZERO; 3]; nodes];
    let mut kp = Vec::new();
    for _ in 0..(steps * 4).max(10) {
        let t = Instant::now();
        body.apply_stiffness(&p, &mut out).expect("K p");
        kp.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let kp_ms = median(kp);
    let gbs = body.stiffness_product_bytes() as f64 / (kp_ms * 1e-3) / 1e9;
    let bpc = body.memory_bytes() as f64 / cells as f64;
    (cells, nodes, median(times), kp_ms, gbs, bpc)
}

fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let targets: &[usize] = if quick { &[1500, 5000, 20000] } else { &[1500, 5000, 10000, 20000, 40000, 80000] };
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("bevy_efg CPU benchmark on {} ({cores} cores){}", cpu_name(), if quick { ", quick" } else { "" });
    let bw = [triad(1), triad(2)];
    println!("triad bandwidth: {:.2} GB/s (1 thread), {:.2} GB/s (2 threads)", bw[0], bw[1]);
    let mut rows = Vec::new();
    for &target in targets {
        let h = cell_size_for(target);
        let steps = if quick { 5 } else { (200_000 / target).clamp(5, 40) };
        let mut row = Row {
            cells: 0,
            nodes: 0,
            ms: [[0.0; 2]; 2],
            kp_ms: [[0.0; 2]; 2],
            kp_gbs: [[0.0; 2]; 2],
            bytes_per_cell: [0.0; 2],
        };
        for (ti, threads) in [1usize, 2].into_iter().enumerate() {
            for (pi, m) in
                [measure::<f64>(h, threads, steps), measure::<f32>(h, threads, steps)].into_iter().enumerate()
            {
                (row.cells, row.nodes) = (m.0, m.1);
                row.ms[pi][ti] = m.2;
                row.kp_ms[pi][ti] = m.3;
                row.kp_gbs[pi][ti] = m.4;
                row.bytes_per_cell[pi] = m.5;
            }
        }
        println!(
            "{:>6} cells ({:>6} nodes): step f64 {:>7.2} / {:>7.2} ms, f32 {:>7.2} / {:>7.2} ms (1 / 2 threads); K*p f32 2T {:.3} ms = {:.2} GB/s; {:.0} B/cell f32",
            row.cells,
            row.nodes,
            row.ms[0][0],
            row.ms[0][1],
            row.ms[1][0],
            row.ms[1][1],
            row.kp_ms[1][1],
            row.kp_gbs[1][1],
            row.bytes_per_cell[1]
        );
        rows.push(row);
    }
    let mut md = String::new();
    let _ = writeln!(md, "# CPU benchmark\n");
    let _ = writeln!(
        md,
        "Generated by `cargo run --release --example cpu_benchmark{}` on {} ({cores} cores). Every figure below is measured by that run.\n",
        if quick { " -- --quick" } else { "" },
        cpu_name()
    );
    let _ = writeln!(
        md,
        "Scene: the paper's torus (R = 0.3 m, r = 0.1 m), soft tissue (E = 10 kPa, nu = 0.45), resting on its lowest nodes under gravity; one-point quadrature with hourglass control, implicit step at 1/60 s with exactly 20 Jacobi-PCG iterations. Times are medians over the steps.\n"
    );
    let _ = writeln!(
        md,
        "Machine bandwidth (STREAM-like triad, same run): **{:.2} GB/s** on 1 thread, **{:.2} GB/s** on 2.\n",
        bw[0], bw[1]
    );
    let _ = writeln!(
        md,
        "| cells | nodes | f64 1T (ms) | f64 2T (ms) | f32 1T (ms) | f32 2T (ms) | K*p f32 2T (ms) | K*p f32 2T (GB/s) | of triad | K*p f64 2T (GB/s) | bytes/cell f32 | bytes/cell f64 |"
    );
    let _ = writeln!(md, "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        let _ = writeln!(
            md,
            "| {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.2} | {:.0}% | {:.2} | {:.0} | {:.0} |",
            r.cells,
            r.nodes,
            r.ms[0][0],
            r.ms[0][1],
            r.ms[1][0],
            r.ms[1][1],
            r.kp_ms[1][1],
            r.kp_gbs[1][1],
            100.0 * r.kp_gbs[1][1] / bw[1],
            r.kp_gbs[0][1],
            r.bytes_per_cell[1],
            r.bytes_per_cell[0]
        );
    }
    let _ = writeln!(
        md,
        "\nTarget cell counts: {:?}. \"K*p\" is one matrix-free stiffness product (`EfgBody::apply_stiffness`); its bandwidth counts the bytes it must move at the least (`EfgBody::stiffness_product_bytes`). Bytes per cell cover the whole body: padded rows, inverse adjacency, node state, CG vectors, per-point rotations and the per-slot force buffer.",
        targets
    );
    let _ = writeln!(md, "\nA 60 Hz frame is 16.7 ms.");
    if std::env::args().any(|a| a == "--no-write") {
        return;
    }
    if let Err(e) = std::fs::create_dir_all("docs").and_then(|_| std::fs::write("docs/CPU_BENCHMARK.md", md)) {
        eprintln!("could not write docs/CPU_BENCHMARK.md: {e}");
    } else {
        println!("wrote docs/CPU_BENCHMARK.md");
    }
}
