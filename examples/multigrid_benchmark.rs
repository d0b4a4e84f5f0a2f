//! The implicit step converged to a relative residual of 1e-3: Jacobi-preconditioned CG against
//! the geometric multigrid V-cycle (CPU, f32, the machine's threads), on the paper's torus of
//! soft tissue resting on its lowest nodes, dynamic steps of 1/60 s under gravity. Prints, per
//! size: iterations and ms per step (medians over the measured steps), the multigrid's levels
//! and set-up time, and the same after a stroke severs the tube. Then rapier's stiff beam
//! (L = 2 m, 0.2 x 0.2 m, E = 1.2e7 Pa, nu = 0, rho = 100, clamped, f64) at 640 and 5,120 cells
//! and 60 Hz from rest: the tip after 2 s against the body's own static solution, for Jacobi
//! capped at 20 iterations (today's plugin default), Jacobi converged and multigrid converged
//! (relative residual 1e-5).
//!
//! ```text
//! cargo run --release --no-default-features --example multigrid_benchmark            # 1.5k .. 80k cells
//! cargo run --release --no-default-features --example multigrid_benchmark -- --quick  # 1.5k .. 20k
//! cargo run --release --no-default-features --example multigrid_benchmark -- --beam   # the beam only
//! cargo run --release --no-default-features --example multigrid_benchmark -- --chart  # dynamic accuracy against ms
//! ```

use std::time::Instant;

#[path = "torus_common/mod.rs"]
mod torus_common;

use bevy_efg::prelude::*;
use glam::DVec3;
use torus_common::{cell_size_for, median, stiff_beam_material, stiff_beam_shape, stiff_beam_theory_tip, torus};

struct Run {
    cells: usize,
    iterations: f64,
    ms: f64,
    residual: f64,
    cut_iterations: f64,
    cut_ms: f64,
    levels: Option<Vec<usize>>,
    /// Multigrid on at the end (after the severed body's steps).
    multigrid_after: bool,
    setup_ms: f64,
    /// Per cutting frame of the stroke (medians): the whole `cut` call, and within it the
    /// multigrid's update of its levels.
    frame_cut_ms: f64,
    frame_cut_max_ms: f64,
    frame_mg_ms: f64,
    /// The steps during the stroke (median ms, median and largest iteration count).
    stroke_step_ms: f64,
    stroke_iterations: f64,
    stroke_max_iterations: usize,
}

fn run(h: f64, pre: Preconditioner, steps: usize) -> Run {
    let mut model = EfgModel::<f32>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("build");
    model.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let cells = model.cell_count();
    let settings = SolverSettings::default().max_iterations(2000).relative_tolerance(1e-3).preconditioner(pre);
    let t = Instant::now();
    let mut body = EfgBody::new(model, settings).expect("body");
    let setup_ms = if pre == Preconditioner::Multigrid { t.elapsed().as_secs_f64() * 1e3 } else { 0.0 };
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    let measure = |body: &mut EfgBody<f32>| {
        let (mut its, mut ms, mut res) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..steps + 2 {
            let s = body.step(1.0 / 60.0).expect("step");
            if k >= 2 {
                its.push(s.iterations as f64);
                ms.push(s.total_ms);
                res.push(s.relative_residual);
            }
        }
        (median(its), median(ms), median(res))
    };
    if pre == Preconditioner::Auto {
        // long enough for the automatic choice to observe Jacobi and try multigrid (so its
        // row is measured later, on a body nearer rest, than the others')
        for _ in 0..20 {
            body.step(1.0 / 60.0).expect("step");
        }
    }
    let levels = body.multigrid_levels();
    let (iterations, ms, residual) = measure(&mut body);
    // a stroke down across the tube at x = 0.3 severs it, over six frames (one cut and one step
    // a frame, as the plugin runs it)
    let blade = Blade::straight(DVec3::new(0.3, 0.0, -0.15), DVec3::new(0.3, 0.0, 0.15)).expect("blade");
    let y = |k: usize| 0.12 - 0.26 * k as f64 / 6.0;
    let (mut cut_ms, mut mg_ms, mut step_ms, mut step_its) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 0..6 {
        let from = Pose::from_translation(DVec3::new(0.0, y(k), 0.0));
        let to = Pose::from_translation(DVec3::new(0.0, y(k + 1), 0.0));
        let t = Instant::now();
        let report = body.cut(&blade, &from, &to, &CutSettings::default()).expect("cut");
        if report.triangles_added > 0 {
            cut_ms.push(t.elapsed().as_secs_f64() * 1e3);
            mg_ms.push(body.multigrid_setup_ms().unwrap_or(0.0));
        }
        let s = body.step(1.0 / 60.0).expect("step");
        step_ms.push(s.total_ms);
        step_its.push(s.iterations as f64);
    }
    let stroke_max_iterations = step_its.iter().copied().fold(0.0, f64::max) as usize;
    let frame_cut_max_ms = cut_ms.iter().copied().fold(0.0, f64::max);
    let (cut_iterations, cut_ms_after, _) = measure(&mut body);
    let multigrid_after = body.multigrid_levels().is_some();
    Run {
        multigrid_after,
        cells,
        iterations,
        ms,
        residual,
        cut_iterations,
        cut_ms: cut_ms_after,
        levels,
        setup_ms,
        frame_cut_ms: median(cut_ms),
        frame_cut_max_ms,
        frame_mg_ms: median(mg_ms),
        stroke_step_ms: median(step_ms),
        stroke_iterations: median(step_its),
        stroke_max_iterations,
    }
}

/// Rapier's bench beam at cell size `h`, clamped at x = 0.
fn beam(h: f64, settings: SolverSettings) -> EfgBody<f64> {
    let mut model =
        EfgModel::<f64>::build(&stiff_beam_shape(), stiff_beam_material(), &BuildSettings::new(h)).expect("beam");
    model.fix_nodes_where(|p| p[0] < 1e-9);
    let mut body = EfgBody::new(model, settings).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    body
}

/// Mean vertical displacement of the nodes at the free end.
fn tip(body: &EfgBody<f64>) -> f64 {
    let x = body.model().node_positions();
    let end: Vec<usize> = (0..x.len()).filter(|&i| x[i][0] > 2.0 - 1e-9).collect();
    end.iter().map(|&i| body.displacements()[i][1]).sum::<f64>() / end.len() as f64
}

fn stiff_beam() {
    println!();
    println!("rapier's stiff beam, 60 Hz from rest, tip after 2 s against the static solution:");
    println!("| cells | solver | iterations (median) | ms / step | tip error after 2 s |");
    println!("|---:|---|---:|---:|---:|");
    for h in [0.05, 0.025] {
        let mut stat = beam(h, SolverSettings::default());
        stat.solve_static(20_000, 1e-10).expect("static");
        let reference = tip(&stat);
        let jacobi = SolverSettings::default().preconditioner(Preconditioner::Jacobi);
        for (name, settings) in [
            ("Jacobi, 20 iterations", jacobi.max_iterations(20).relative_tolerance(0.0)),
            ("Jacobi, converged", jacobi.max_iterations(20_000).relative_tolerance(1e-5)),
            (
                "multigrid, converged",
                jacobi.max_iterations(20_000).relative_tolerance(1e-5).preconditioner(Preconditioner::Multigrid),
            ),
            (
                "automatic, converged",
                jacobi.max_iterations(20_000).relative_tolerance(1e-5).preconditioner(Preconditioner::Auto),
            ),
        ] {
            let mut b = beam(h, settings);
            let (mut its, mut ms) = (Vec::new(), Vec::new());
            for _ in 0..120 {
                let s = b.step(1.0 / 60.0).expect("step");
                its.push(s.iterations as f64);
                ms.push(s.total_ms);
            }
            println!(
                "| {} | {name} | {:.0} | {:.2} | {:+.2}% |",
                b.model().cell_count(),
                median(its),
                median(ms),
                (tip(&b) / reference - 1.0) * 100.0
            );
            if let Some(note) = b.preconditioner_note() {
                println!("|  | (automatic: {note}) | | | |");
            }
        }
    }
}

/// The honest chart: the stiff beam released from rest at 60 Hz under each solver setting, its
/// dynamic state after 1 s and 5 s against the converged trajectory (multigrid to 1e-10) and its
/// tip against beam theory, beside the median ms per step.
fn chart() {
    println!();
    println!(
        "rapier's stiff beam released from rest, 60 Hz, f64, 2 threads: the dynamic state after 1 s and 5 s against the \
         converged trajectory (multigrid to 1e-10; the field error is the largest nodal difference over the largest \
         displacement) and the tip against beam theory ({:.5} m, Euler-Bernoulli plus shear), against ms per step:",
        stiff_beam_theory_tip()
    );
    println!(
        "| cells | solver | iterations (median, max) | ms / step | field error 1 s | 5 s | tip vs theory 1 s | 5 s | reference tip vs theory 5 s |"
    );
    println!("|---:|---|---:|---:|---:|---:|---:|---:|---:|");
    let jacobi = SolverSettings::default().threads(2).preconditioner(Preconditioner::Jacobi);
    for h in [0.05, 0.025] {
        let reference = SolverSettings::default()
            .threads(2)
            .max_iterations(20_000)
            .relative_tolerance(1e-10)
            .preconditioner(Preconditioner::Multigrid);
        let run = |settings: SolverSettings| {
            let mut b = beam(h, settings);
            let (mut its, mut ms, mut states) = (Vec::new(), Vec::new(), Vec::new());
            for k in 1..=300 {
                let s = b.step(1.0 / 60.0).expect("step");
                its.push(s.iterations as f64);
                ms.push(s.total_ms);
                if k == 60 || k == 300 {
                    states.push((b.displacements().to_vec(), tip(&b)));
                }
            }
            let worst = its.iter().copied().fold(0.0, f64::max);
            (median(its), worst, median(ms), states, b.model().cell_count())
        };
        let (_, _, _, ref_states, _) = run(reference);
        let theory = -stiff_beam_theory_tip();
        let settings = [
            ("Jacobi, cap 10", jacobi.max_iterations(10)),
            ("Jacobi, cap 20 (rapier's and our old default)", jacobi.max_iterations(20)),
            ("Jacobi, cap 50", jacobi.max_iterations(50)),
            ("Jacobi, converged (1e-3)", jacobi.max_iterations(20_000)),
            ("multigrid, converged (1e-3)", jacobi.max_iterations(20_000).preconditioner(Preconditioner::Multigrid)),
            (
                "automatic, converged (1e-3; the default)",
                jacobi.max_iterations(20_000).preconditioner(Preconditioner::Auto),
            ),
        ];
        for (name, s) in settings {
            let (its, worst, ms, states, cells) = run(s);
            let field = |k: usize| {
                let (u, r) = (&states[k].0, &ref_states[k].0);
                let big = r.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
                let d = u
                    .iter()
                    .zip(r)
                    .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max))
                    .fold(0.0, f64::max);
                d / big
            };
            let vs = |k: usize| (states[k].1 / theory - 1.0) * 100.0;
            println!(
                "| {cells} | {name} | {its:.0} ({worst:.0}) | {ms:.2} | {:.1e} | {:.1e} | {:+.2}% | {:+.2}% | {:+.2}% |",
                field(0),
                field(1),
                vs(0),
                vs(1),
                (ref_states[1].1 / theory - 1.0) * 100.0
            );
        }
    }
}

fn main() {
    if std::env::args().any(|a| a == "--beam") {
        return stiff_beam();
    }
    if std::env::args().any(|a| a == "--chart") {
        return chart();
    }
    let quick = std::env::args().any(|a| a == "--quick");
    let sizes: &[usize] = if quick { &[1500, 5000, 20000] } else { &[1500, 5000, 20000, 80000] };
    println!(
        "| cells | preconditioner | iterations | ms / step | residual | stroke: cut ms / frame (max) | of it multigrid levels | step ms | iterations (max) | severed: iterations | ms / step | levels (nodes) | set-up ms |"
    );
    println!("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|");
    for &n in sizes {
        let h = cell_size_for(n);
        let steps = if quick { 5 } else { 9 };
        for pre in [Preconditioner::Jacobi, Preconditioner::Multigrid, Preconditioner::Auto] {
            let r = run(h, pre, steps);
            println!(
                "| {} | {} | {:.0} | {:.1} | {:.1e} | {:.1} ({:.1}) | {:.1} | {:.1} | {:.0} ({}) | {:.0} | {:.1} | {} | {:.0} |",
                r.cells,
                match (pre, r.levels.is_some(), r.multigrid_after) {
                    (Preconditioner::Jacobi, ..) => "Jacobi",
                    (Preconditioner::Multigrid, ..) => "multigrid",
                    (_, true, _) => "automatic (multigrid)",
                    (_, false, true) => "automatic (Jacobi; multigrid once severed)",
                    (_, false, false) => "automatic (Jacobi)",
                },
                r.iterations,
                r.ms,
                r.residual,
                r.frame_cut_ms,
                r.frame_cut_max_ms,
                r.frame_mg_ms,
                r.stroke_step_ms,
                r.stroke_iterations,
                r.stroke_max_iterations,
                r.cut_iterations,
                r.cut_ms,
                r.levels.map(|l| format!("{l:?}")).unwrap_or_default(),
                r.setup_ms,
            );
        }
    }
    stiff_beam();
}
