//! The benchmark report: speed against accuracy, stability where methods fail, precision and
//! elasticity model where they matter. Regenerates `docs/BENCHMARKS.md` and its charts
//! (`docs/bench/*.png`) on whatever machine it runs, and says which machine that is at the top.
//! Every figure is measured by the run.
//!
//! ```text
//! cargo run --release --example benchmark            # the full sweeps (tens of minutes)
//! cargo run --release --example benchmark -- --quick # a few minutes: smaller sizes, fewer steps
//! (add --no-write to print only)
//! ```

use std::fmt::Write as _;
use std::time::Instant;

use bevy_efg::gpu::{GpuContext, GpuSolver};
use bevy_efg::prelude::*;
use bevy_efg::{cell_size_for_accuracy, static_compliance};
use glam::{DQuat, DVec3};
use plotters::prelude::*;

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn progress(msg: &str) {
    eprintln!("[benchmark] {msg}");
}

/// One line series of a chart.
struct Series {
    name: String,
    points: Vec<(f64, f64)>,
    dashed: bool,
    /// Markers only, no line.
    scatter: bool,
}

/// The step budgets drawn on the speed charts: 1 ms, and a 60 Hz frame.
const BUDGET_LINES: [(f64, &str); 2] = [(1.0, "1 ms"), (16.7, "16.7 ms (60 Hz)")];

/// One marker per `(name, ms, error)` (errors floored at 1e-5 for the log axis).
fn scatter(points: &[(String, f64, f64)]) -> Vec<Series> {
    points
        .iter()
        .map(|(n, ms, err)| Series {
            name: n.clone(),
            points: vec![(*ms, err.max(1e-5))],
            dashed: false,
            scatter: true,
        })
        .collect()
}

fn series(name: impl Into<String>, points: Vec<(f64, f64)>) -> Series {
    Series { name: name.into(), points, dashed: false, scatter: false }
}

const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
    RGBColor(127, 127, 127),
];

/// A log-log (or log-x) chart of line series with markers, horizontal reference lines, saved as
/// PNG.
fn chart(
    path: &str,
    title: &str,
    (xl, yl): (&str, &str),
    log_y: bool,
    data: &[Series],
    hlines: &[(f64, &str)],
    vlines: &[(f64, &str)],
) -> Result<(), Box<dyn std::error::Error>> {
    let pts: Vec<(f64, f64)> = data.iter().flat_map(|s| s.points.iter().copied()).filter(|p| p.0 > 0.0).collect();
    if pts.is_empty() {
        return Ok(());
    }
    let xs = pts.iter().map(|p| p.0).chain(vlines.iter().map(|v| v.0));
    let (mut x0, mut x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |a, x| (a.0.min(x), a.1.max(x)));
    let ys = pts.iter().map(|p| p.1).chain(hlines.iter().map(|h| h.0)).filter(|y| !log_y || *y > 0.0);
    let (mut y0, mut y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |a, y| (a.0.min(y), a.1.max(y)));
    x0 /= 1.3;
    x1 *= 1.3;
    if log_y {
        y0 /= 2.0;
        y1 *= 2.0;
    } else {
        let pad = (y1 - y0).abs().max(1e-12) * 0.1;
        y0 -= pad;
        y1 += pad;
    }
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut b = ChartBuilder::on(&root);
    b.caption(title, ("sans-serif", 22)).margin(12).x_label_area_size(45).y_label_area_size(70);
    macro_rules! draw {
        ($c:expr) => {{
            let mut c = $c;
            c.configure_mesh()
                .x_desc(xl)
                .y_desc(yl)
                .x_label_formatter(&log_label)
                .y_label_formatter(&|v: &f64| if log_y { log_label(v) } else { plain_label(*v) })
                .label_style(("sans-serif", 15))
                .draw()?;
            for (k, s) in data.iter().enumerate() {
                let col = COLOURS[k % COLOURS.len()];
                let p: Vec<(f64, f64)> =
                    s.points.iter().copied().filter(|p| p.0 > 0.0 && (!log_y || p.1 > 0.0)).collect();
                let style = if s.dashed { col.stroke_width(1) } else { col.stroke_width(2) };
                if s.scatter {
                    c.draw_series(p.iter().map(|&q| Cross::new(q, 6, col.stroke_width(2))))?
                        .label(s.name.as_str())
                        .legend(move |(x, y)| Cross::new((x + 9, y), 5, col.stroke_width(2)));
                } else {
                    c.draw_series(LineSeries::new(p.clone(), style))?
                        .label(s.name.as_str())
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2)));
                    c.draw_series(p.iter().map(|&q| Circle::new(q, 4, col.filled())))?;
                }
            }
            for (k, (y, name)) in hlines.iter().enumerate() {
                let col = RGBColor(90, 90, 90);
                let _ = k;
                c.draw_series(LineSeries::new(vec![(x0, *y), (x1, *y)], col.stroke_width(1)))?
                    .label(*name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(1)));
            }
            for (k, (x, name)) in vlines.iter().enumerate() {
                let col = if k == 0 { RGBColor(170, 170, 170) } else { RGBColor(70, 70, 70) };
                c.draw_series(LineSeries::new(vec![(*x, y0), (*x, y1)], col.stroke_width(2)))?
                    .label(*name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2)));
            }
            c.configure_series_labels()
                .position(legend_corner(&pts, (x0, x1), (y0, y1), log_y))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 14))
                .draw()?;
        }};
    }
    if log_y {
        draw!(b.build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?);
    } else {
        draw!(b.build_cartesian_2d((x0..x1).log_scale(), y0..y1)?);
    }
    root.present()?;
    Ok(())
}

/// The corner of the plot the legend hides fewest points in (each corner's box: 45% of the
/// width, 40% of the height, in the axes' scales).
fn legend_corner(pts: &[(f64, f64)], (x0, x1): (f64, f64), (y0, y1): (f64, f64), log_y: bool) -> SeriesLabelPosition {
    let fx = |x: f64| (x.ln() - x0.ln()) / (x1.ln() - x0.ln());
    let fy = |y: f64| if log_y { (y.ln() - y0.ln()) / (y1.ln() - y0.ln()) } else { (y - y0) / (y1 - y0) };
    let corners = [
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::UpperLeft, false, true),
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::LowerLeft, false, false),
    ];
    let hidden = |right: bool, upper: bool| {
        pts.iter()
            .filter(|p| p.0 > 0.0 && (!log_y || p.1 > 0.0))
            .filter(|p| {
                let (x, y) = (fx(p.0), fy(p.1));
                (if right { x > 0.55 } else { x < 0.45 }) && (if upper { y > 0.6 } else { y < 0.4 })
            })
            .count()
    };
    corners.into_iter().min_by_key(|&(_, r, u)| hidden(r, u)).map_or(SeriesLabelPosition::UpperRight, |c| c.0)
}

/// A linear axis's tick label: up to 4 decimals, trailing zeros dropped; exponent form for very
/// small or large values.
fn plain_label(v: f64) -> String {
    if v != 0.0 && (v.abs() < 1e-3 || v.abs() >= 1e5) {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// A log axis's tick label: 1, 2 and 5 times a power of ten only (the others crowd).
fn log_label(v: &f64) -> String {
    let mantissa = v / 10f64.powf(v.log10().floor());
    if [1.0, 2.0, 5.0, 10.0].iter().any(|m| (mantissa - m).abs() < 0.02 * m) { plain_label(*v) } else { String::new() }
}

/// "software" for a CPU adapter (lavapipe, WARP), else "hardware".
fn gpu_kind(c: &GpuContext) -> &'static str {
    if c.adapter.device_type == wgpu::DeviceType::Cpu { "software" } else { "hardware" }
}

fn machine(gpu: &Option<GpuContext>) -> String {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let adapter = match gpu {
        Some(c) => format!("{} ({:?}, {})", c.adapter.name, c.adapter.backend, gpu_kind(c)),
        None => "none".into(),
    };
    format!("{cores} cores ({cpu}); GPU adapter: {adapter}")
}

fn torus() -> Shape {
    Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 }
}

fn torus_h(cells: usize) -> f64 {
    (2.0 * std::f64::consts::PI.powi(2) * 0.3 * 0.01 / cells as f64).cbrt() * 1.05
}

/// Per-frame times (ms, medians over the cutting frames) of the torus being cut: each phase, and
/// the whole frame timed as one span (not a sum of the phases' medians).
#[derive(Default, Clone, Copy)]
struct Frame {
    cells: usize,
    detect: f64,
    topology: f64,
    upload: f64,
    step: f64,
    surface: f64,
    whole: f64,
}

impl Frame {
    fn total(&self) -> f64 {
        self.whole
    }
}

fn blade_pose(k: usize, frames: usize) -> Pose {
    let s = k as f64 / frames as f64;
    Pose::from_translation(DVec3::new(0.3, 0.12 - 0.26 * s, 0.0))
}

/// The torus cut on its fixed stroke for `frames` frames on the CPU in `T`.
fn frame_cpu<T: Real>(cells: usize, frames: usize, mesh: &TriMesh) -> Frame {
    let h = torus_h(cells);
    let mut m = EfgModel::<T>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("torus");
    m.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let cells = m.cell_count();
    let mut surface = SurfaceMapping::new(&m, mesh.clone()).expect("surface");
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(20)).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.15), DVec3::new(0.0, 0.0, 0.15)).expect("blade");
    let (mut d, mut t, mut st, mut sf, mut wh) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut x = Vec::new();
    for k in 0..frames {
        let f0 = Instant::now();
        let r =
            body.cut(&blade, &blade_pose(k, frames), &blade_pose(k + 1, frames), &CutSettings::default()).expect("cut");
        let t0 = Instant::now();
        surface.update_after_cut(body.model(), &r).expect("surface");
        let s = body.step(1.0 / 60.0).expect("step");
        body.model_mut().clear_dirty();
        let t1 = Instant::now();
        surface.positions_into(body.displacements(), &mut x).expect("positions");
        let _ = surface.normals(&x).expect("normals");
        surface.clear_dirty();
        let surf = (t1 - t0).as_secs_f64() * 1e3 - s.total_ms + t1.elapsed().as_secs_f64() * 1e3;
        if r.points_changed > 0 {
            wh.push(f0.elapsed().as_secs_f64() * 1e3);
            d.push(r.detect_ms);
            t.push(r.topology_ms);
            sf.push(surf);
            st.push(s.total_ms);
        }
    }
    Frame {
        cells,
        detect: median(d),
        topology: median(t),
        upload: 0.0,
        step: median(st),
        surface: median(sf),
        whole: median(wh),
    }
}

/// The same on the GPU (f32): the model is cut on the CPU, dirty rows uploaded, the step run on
/// the device, the surface mapped on the CPU from the read-back displacements.
fn frame_gpu(ctx: &GpuContext, cells: usize, frames: usize, mesh: &TriMesh) -> Option<Frame> {
    let h = torus_h(cells);
    let mut m = EfgModel::<f32>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).ok()?;
    m.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let cells = m.cell_count();
    let mut surface = SurfaceMapping::new(&m, mesh.clone()).ok()?;
    let mut gpu = GpuSolver::new(ctx, &mut m, SolverSettings::default().max_iterations(20)).ok()?;
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.15), DVec3::new(0.0, 0.0, 0.15)).ok()?;
    let (mut d, mut t, mut up, mut st, mut sf) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut wh = Vec::new();
    let (mut u, mut x) = (Vec::new(), Vec::new());
    for k in 0..frames {
        let f0 = Instant::now();
        let r = m.cut(&blade, &blade_pose(k, frames), &blade_pose(k + 1, frames), &CutSettings::default()).ok()?;
        let t0 = Instant::now();
        surface.update_after_cut(&m, &r).ok()?;
        let t1 = Instant::now();
        gpu.upload(ctx, &mut m);
        if !r.dropped_nodes.is_empty() && !u.is_empty() {
            gpu.hold_nodes(ctx, &r.dropped_nodes, &u).ok()?;
        }
        let t2 = Instant::now();
        gpu.step(ctx, &m, 1.0 / 60.0, [0.0, -9.81, 0.0], &mut u).ok()?;
        let t3 = Instant::now();
        surface.positions_into(&u, &mut x).ok()?;
        let _ = surface.normals(&x).ok()?;
        surface.clear_dirty();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        if r.points_changed > 0 {
            wh.push(f0.elapsed().as_secs_f64() * 1e3);
            d.push(r.detect_ms);
            t.push(r.topology_ms);
            up.push(ms(t1, t2));
            sf.push(ms(t0, t1) + t3.elapsed().as_secs_f64() * 1e3);
            st.push(ms(t2, t3));
        }
    }
    Some(Frame {
        cells,
        detect: median(d),
        topology: median(t),
        upload: median(up),
        step: median(st),
        surface: median(sf),
        whole: median(wh),
    })
}

/// rapier's sag beam (L = 2, 0.2 x 0.2, E = 1.2e7, nu = 0, 8 kg) at cell size `h`, clamped at x = 0.
fn beam_model<T: Real>(h: f64, q: Quadrature) -> Result<EfgModel<T>, EfgError> {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [2.0, 0.2, 0.2] };
    let mut m = EfgModel::<T>::build(&shape, Material::new(1.2e7, 0.0, 100.0), &BuildSettings::new(h).quadrature(q))?;
    m.fix_nodes_where(|p| p[0] < 1e-9);
    Ok(m)
}

/// rapier's sag beam (L = 2, 0.2 x 0.2, E = 1.2e7, nu = 0, 8 kg) at cell size `h`, clamped at
/// x = 0: the tip error of its static solution against beam theory (the discretisation's
/// accuracy), and the median time of `steps` dynamic steps of 1/60 s at iteration cap `cap` (its
/// cost); returns (error, ms per step, cells).
fn sag_beam<T: Real>(h: f64, q: Quadrature, cap: usize, steps: usize) -> (f64, f64, usize) {
    let m = beam_model::<T>(h, q).expect("beam");
    let cells = m.cell_count();
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(cap)).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    let mut ms = Vec::new();
    for _ in 0..steps {
        ms.push(body.step(1.0 / 60.0).expect("step").total_ms);
    }
    let tol = if T::NAME == "f64" { 1e-10 } else { 1e-6 };
    let _ = body.solve_static(50_000, tol);
    let tip = -body.model().interpolate(body.displacements(), [2.0, 0.1, 0.1]).expect("tip")[1];
    ((tip / sag_reference() - 1.0).abs(), median(ms), cells)
}

/// The tip deflection of rapier's sag beam in Euler-Bernoulli plus Timoshenko shear (m).
fn sag_reference() -> f64 {
    let (l, a, e) = (2.0f64, 0.04f64, 1.2e7f64);
    let i = 0.2f64.powi(4) / 12.0;
    let qd = 100.0 * 9.81 * a;
    qd * l.powi(4) / (8.0 * e * i) + qd * l * l / (2.0 * 5.0 / 6.0 * e / 2.0 * a)
}

/// Implicit steps of 1 s [`gpu_sag_beam`] takes towards the static state, and how many of the
/// first it discards.
const LONG_STEPS: usize = 30;
const LONG_BURN_IN: usize = 10;

/// [`sag_beam`] (one point per cell, f32) on the GPU backend: the cost is the median of `steps`
/// dynamic steps of 1/60 s at `cap` PCG iterations, readback included; the accuracy is that of
/// the static state the GPU itself reaches by implicit steps of 1 s at 400 iterations (backward
/// Euler with a long step is a static solve): the mean tip over the steps after
/// [`LONG_BURN_IN`], whose half-range is returned too (in f32 the state wanders about the static
/// one, by 0.2% at 5k cells). Returns (error, half-range relative to the reference, ms per
/// step, cells); `None` if a step fails.
fn gpu_sag_beam(ctx: &GpuContext, h: f64, cap: usize, steps: usize) -> Option<(f64, f64, f64, usize)> {
    let mut m = beam_model::<f32>(h, Quadrature::OnePoint).ok()?;
    let cells = m.cell_count();
    let g = [0.0, -9.81, 0.0];
    let mut u = Vec::new();
    let mut gpu = GpuSolver::new(ctx, &mut m, SolverSettings::default().max_iterations(cap)).ok()?;
    let mut ms = Vec::new();
    for _ in 0..steps {
        ms.push(gpu.step(ctx, &m, 1.0 / 60.0, g, &mut u).ok()?.total_ms);
    }
    let mut gpu = GpuSolver::new(ctx, &mut m, SolverSettings::default().max_iterations(400)).ok()?;
    let mut tips = Vec::new();
    for k in 0..LONG_STEPS {
        gpu.step(ctx, &m, 1.0, g, &mut u).ok()?;
        if k >= LONG_BURN_IN {
            tips.push(-m.interpolate(&u, [2.0, 0.1, 0.1]).ok()?[1]);
        }
    }
    let mean = tips.iter().sum::<f64>() / tips.len() as f64;
    let (lo, hi) = tips.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, &t| (a.0.min(t), a.1.max(t)));
    let reference = sag_reference();
    Some(((mean / reference - 1.0).abs(), 0.5 * (hi - lo) / reference, median(ms), cells))
}

/// The sag beam released from rest for `steps` steps at iteration cap `cap`: the displacement
/// field's relative error against a converged-CG run of the same model, and ms per step.
fn truncation<T: Real>(h: f64, cap: usize, steps: usize) -> (f64, f64) {
    let run = |cap: usize, tol: f64| {
        let m = beam_model::<T>(h, Quadrature::OnePoint).expect("beam");
        let s = SolverSettings::default().max_iterations(cap).relative_tolerance(tol);
        let mut body = EfgBody::new(m, s).expect("body");
        body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
        let mut ms = Vec::new();
        for _ in 0..steps {
            ms.push(body.step(1.0 / 60.0).expect("step").total_ms);
        }
        (body.displacements().iter().map(|u| u.map(|c| c.to_f64())).collect::<Vec<_>>(), median(ms))
    };
    let (reference, _) = run(5000, 1e-12);
    let (u, ms) = run(cap, 1e-12);
    let num: f64 = u.iter().zip(&reference).map(|(a, b)| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>()).sum();
    let den: f64 = reference.iter().map(|b| b.iter().map(|c| c * c).sum::<f64>()).sum();
    ((num / den).sqrt(), ms)
}

/// A 5 cm cube of (E, nu) sagging from rest on its fixed base: whether the implicit and the
/// explicit step stay bounded at `dt` over 0.2 s of simulated time (bounded: finite and every
/// displacement below the cube's size), and the critical explicit step by power iteration.
/// (implicit bounded, explicit bounded, critical dt, implicit energy curve, explicit energy curve)
type StabilityRun = (bool, bool, f64, Vec<(f64, f64)>, Vec<(f64, f64)>);

fn stability(e: f64, nu: f64, dt: f64) -> StabilityRun {
    let shape = Shape::Cuboid { min: [0.0; 3], max: [0.05; 3] };
    let mut m =
        EfgModel::<f64>::build(&shape, Material::new(e, nu, 1000.0), &BuildSettings::new(0.0063)).expect("cube");
    m.fix_nodes_where(|p| p[1] < 1e-9);
    let mut imp = EfgBody::new(m.clone(), SolverSettings::default().max_iterations(200)).expect("body");
    let mut exp = EfgBody::new(m, SolverSettings::default()).expect("body");
    imp.set_gravity([0.0, -9.81, 0.0]).expect("g");
    exp.set_gravity([0.0, -9.81, 0.0]).expect("g");
    let critical = exp.critical_time_step(300);
    let steps = ((0.2 / dt).ceil() as usize).clamp(10, 4000);
    let bounded = |b: &EfgBody<f64>| b.displacements().iter().flatten().all(|v| v.is_finite() && v.abs() < 0.05);
    let (mut e_imp, mut e_exp) = (Vec::new(), Vec::new());
    let (mut ok_imp, mut ok_exp) = (true, true);
    for k in 0..steps {
        if ok_imp {
            ok_imp = imp.step(dt).is_ok() && bounded(&imp);
        }
        if ok_exp {
            ok_exp = exp.step_explicit(dt).is_ok() && bounded(&exp);
        }
        if k % (steps / 40).max(1) == 0 {
            let t = (k + 1) as f64 * dt;
            if ok_imp {
                e_imp.push((t, imp.energy().total()));
            }
            if ok_exp {
                e_exp.push((t, exp.energy().total()));
            }
        }
        if !ok_imp && !ok_exp {
            break;
        }
    }
    (ok_imp, ok_exp, critical, e_imp, e_exp)
}

/// The same torus in f32 and f64 for `steps` steps: (step, max |x32 - x64| / max |u64|,
/// relative energy difference).
fn precision_drift(cells: usize, steps: usize) -> Vec<(f64, f64, f64)> {
    let h = torus_h(cells);
    let build = |()| {
        let mut m = EfgModel::<f64>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("torus");
        m.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
        m
    };
    let m64 = build(());
    let mut m32 = EfgModel::<f32>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("torus");
    m32.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    let s = SolverSettings::default().max_iterations(20);
    let mut b64 = EfgBody::new(m64, s).expect("body");
    let mut b32 = EfgBody::new(m32, s).expect("body");
    b64.set_gravity([0.0, -9.81, 0.0]).expect("g");
    b32.set_gravity([0.0, -9.81, 0.0]).expect("g");
    let mut out = Vec::new();
    for k in 1..=steps {
        b64.step(1.0 / 60.0).expect("step");
        b32.step(1.0 / 60.0).expect("step");
        if k % (steps / 50).max(1) == 0 || k == steps {
            let umax = b64.displacements().iter().flatten().fold(0.0f64, |a, v| a.max(v.abs())).max(1e-30);
            let d = b64
                .displacements()
                .iter()
                .zip(b32.displacements())
                .flat_map(|(a, b)| (0..3).map(move |c| (a[c] - b[c] as f64).abs()))
                .fold(0.0, f64::max);
            let (e64, e32) = (b64.energy().total(), b32.energy().total());
            out.push((k as f64, d / umax, ((e32 - e64) / e64.abs().max(1e-30)).abs()));
        }
    }
    out
}

/// A 10 x 2 x 2 cm bar whose x = 0 end is turned rigidly about z to `angle` (started on the
/// rigid motion, relaxed by 60 heavily damped steps, no gravity): elastic energy (zero for a rigid motion, so any is a ghost force's) and the
/// relative volume change of its render surface, linear and corotational.
fn rotation(angle: f64, model: ElasticModel) -> (f64, f64) {
    let shape = Shape::Cuboid { min: [0.0, -0.01, -0.01], max: [0.1, 0.01, 0.01] };
    let mat = Material::new(5e4, 0.45, 1000.0).with_damping(30.0, 0.0);
    let mut m = EfgModel::<f64>::build(&shape, mat, &BuildSettings::new(0.004)).expect("bar");
    let mesh = TriMesh::cuboid_subdivided([0.0005, -0.0095, -0.0095], [0.0995, 0.0095, 0.0095], 10);
    let v0 = mesh.signed_volume();
    let surface = SurfaceMapping::new(&m, mesh).expect("surface");
    let q = DQuat::from_rotation_z(angle);
    let fixed = m.nodes_where(|p| p[0] < 1e-9);
    for &i in &fixed {
        let p = DVec3::from(m.node_positions()[i]);
        m.prescribe(i, (q * p - p).to_array()).expect("prescribe");
    }
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(200).elastic_model(model)).expect("body");
    // the bar starts on the rigid motion; heavily damped steps relax what the model disagrees with
    let u: Vec<[f64; 3]> =
        body.model().node_positions().iter().map(|p| (q * DVec3::from(*p) - DVec3::from(*p)).to_array()).collect();
    body.set_displacements(&u).expect("u");
    for _ in 0..60 {
        body.step(1.0 / 60.0).expect("step");
    }
    let mut x = Vec::new();
    surface.positions_into(body.displacements(), &mut x).expect("positions");
    let deformed = TriMesh::new(x, surface.mesh().triangles.clone());
    (body.energy().elastic, deformed.signed_volume() / v0 - 1.0)
}

/// rapier 0.36's own soft body on rapier's clamped beam (its `fem_bench` set-up: an `n` particle
/// cuboid, corotational cells, E = 1.2e7, nu = 0, elastic damping ratio 1, 8 kg, pinned at
/// x = 0) in a world with `substeps` solver iterations: (world, handle, particle positions).
fn rapier_beam_world(
    solver: rapier3d_036::prelude::SoftBodySolver,
    substeps: usize,
    n: [usize; 3],
) -> (rapier3d_036::prelude::PhysicsWorld, rapier3d_036::prelude::SoftBodyHandle, Vec<[f64; 3]>) {
    use rapier3d_036::prelude::*;
    let mut world = PhysicsWorld::new();
    world.integration_parameters.num_solver_iterations = substeps;
    let builder = SoftBodyBuilder::cuboid(Vector::new(1.0, 0.0, 0.0), Vector::new(1.0, 0.1, 0.1), n[0], n[1], n[2])
        .cell_model(SoftBodyCellModel::Corotational)
        .material(SoftBodyMaterial {
            young_modulus: 1.2e7,
            poisson_ratio: 0.0,
            elastic_damping_ratio: 1.0,
            ..Default::default()
        })
        .solver(solver)
        .mass(8.0)
        .no_surface_collider()
        .can_sleep(false);
    let positions: Vec<[f64; 3]> =
        builder.particle_positions().iter().map(|p| [p.x as f64, p.y as f64, p.z as f64]).collect();
    let pinned: Vec<u32> = positions.iter().enumerate().filter(|(_, p)| p[0] < 1.0e-4).map(|(i, _)| i as u32).collect();
    let handle = world.insert_soft_body(builder.pinned_particles(pinned));
    (world, handle, positions)
}

/// rapier's bench beam (its bench uses 9 x 3 x 3 particles) in rapier 0.36, `steps` steps at
/// rapier's default 1/60 s: (median ms per step, mean tip deflection, particles).
fn rapier_beam(
    solver: rapier3d_036::prelude::SoftBodySolver,
    substeps: usize,
    n: [usize; 3],
    steps: usize,
) -> (f64, f64, usize) {
    let (mut world, handle, positions) = rapier_beam_world(solver, substeps, n);
    let tip: Vec<usize> = (0..positions.len()).filter(|&i| positions[i][0] > 2.0 - 1.0e-4).collect();
    let mut ms = Vec::new();
    for _ in 0..steps {
        let t = Instant::now();
        world.step();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let sb = &world.soft_bodies[handle];
    let deflection = tip.iter().map(|&i| sb.particle_position(i).y as f64).sum::<f64>() / tip.len() as f64;
    (median(ms[steps / 10..].to_vec()), -deflection, positions.len())
}

/// Ours on rapier's beam, clamped at x = 0 (f32, one point per cell, 20 PCG iterations, mass
/// damping 4/s, gravity).
fn our_beam_body(h: f64) -> EfgBody<f32> {
    let shape = Shape::Cuboid { min: [0.0, -0.1, -0.1], max: [2.0, 0.1, 0.1] };
    let mat = Material::new(1.2e7, 0.0, 100.0).with_damping(4.0, 0.0);
    let mut m = EfgModel::<f32>::build(&shape, mat, &BuildSettings::new(h)).expect("beam");
    m.fix_nodes_where(|p| p[0] < 1e-9);
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(20)).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    body
}

/// Ours on the same beam, stepped the same way: (median ms per step, tip deflection at the
/// beam's centre line, cells).
fn our_beam(h: f64, steps: usize) -> (f64, f64, usize) {
    let mut body = our_beam_body(h);
    let mut ms = Vec::new();
    for _ in 0..steps {
        ms.push(body.step(1.0 / 60.0).expect("step").total_ms);
    }
    let tip = -body.model().interpolate(body.displacements(), [2.0, 0.0, 0.0]).expect("tip")[1];
    (median(ms[steps / 10..].to_vec()), tip, body.model().cell_count())
}

/// Where the blade cuts rapier's beam (m from the clamp): between the particle layers of both
/// rapier resolutions and the node planes of both of ours, so that no engine's cut is degenerate.
const CUT_X: f64 = 1.03;
/// Where both engines' deflection is read after the cut: a particle layer of rapier's cuboids.
const READ_X: f64 = 1.0;
/// Frames the blade takes through the beam.
const CUT_FRAMES: usize = 10;

/// The blade's height at frame `k` of a stroke through a beam whose centre line at the cut is at
/// `yc`: from 0.25 m above it to 0.25 m below (3 m/s at 60 Hz), the same stroke relative to the
/// tissue in both engines (rapier's beams sag differently).
fn blade_y(yc: f64, k: usize) -> f64 {
    yc + 0.25 - 0.5 * k as f64 / CUT_FRAMES as f64
}

/// The clamped stub after the cut: a cantilever of length `CUT_X` under its own weight, its
/// deflection at `x` (Euler-Bernoulli plus Timoshenko shear, 5/6).
fn stub_deflection(x: f64) -> f64 {
    let (l, a, e) = (CUT_X, 0.04f64, 1.2e7f64);
    let (i2, q, kga) = (0.2f64.powi(4) / 12.0, 100.0 * 9.81 * a, 5.0 / 6.0 * e / 2.0 * a);
    q * x * x * (6.0 * l * l - 4.0 * l * x + x * x) / (24.0 * e * i2) + q * (l * x - x * x / 2.0) / kga
}

/// One engine's cut through the beam: the beam settles for `settle` steps, the blade crosses it
/// at `CUT_X` in `CUT_FRAMES` frames (a cut, then a step, each frame), and it settles again.
struct BeamCut {
    /// Median ms of the cut alone, per cut frame.
    cut_ms: f64,
    /// Median ms of a step during the cut frames.
    step_ms: f64,
    /// Median ms of a step after the cut.
    after_ms: f64,
    /// Pieces after the cut.
    pieces: usize,
    /// Mass left on the clamp (kg).
    stub_mass: f64,
    /// Deflection at `READ_X` after settling (m).
    deflection: f64,
}

/// rapier 0.36 cutting its beam of `n` particles: each frame the blade's swept quad (two
/// triangles) is passed to `PhysicsWorld::cut_soft_body` on every body (pieces included).
fn rapier_cut(solver: rapier3d_036::prelude::SoftBodySolver, n: [usize; 3], settle: usize) -> BeamCut {
    use rapier3d_036::prelude::*;
    let (mut world, handle, _) = rapier_beam_world(solver, 4, n);
    for _ in 0..settle {
        world.step();
    }
    // The beam's centre line at the cut: the particle layer nearest it.
    let sb = &world.soft_bodies[handle];
    let gap = |p: &SoftBodyParticle| (p.position().x as f64 - CUT_X).abs();
    let nearest = sb.particles().iter().map(gap).fold(f64::MAX, f64::min);
    let layer: Vec<f64> =
        sb.particles().iter().filter(|p| gap(p) < nearest + 1e-3).map(|p| p.position().y as f64).collect();
    let yc = layer.iter().sum::<f64>() / layer.len() as f64;
    let (mut cut_ms, mut step_ms, mut after_ms) = (Vec::new(), Vec::new(), Vec::new());
    let x = CUT_X as f32;
    for k in 0..CUT_FRAMES {
        let (y0, y1) = (blade_y(yc, k) as f32, blade_y(yc, k + 1) as f32);
        let (a0, b0) = (Vector::new(x, y0, -0.2), Vector::new(x, y0, 0.2));
        let (a1, b1) = (Vector::new(x, y1, -0.2), Vector::new(x, y1, 0.2));
        let t = Instant::now();
        let bodies: Vec<SoftBodyHandle> = world.soft_bodies.iter().map(|(h, _)| h).collect();
        for h in bodies {
            for tri in [[a0, b0, a1], [b0, b1, a1]] {
                let _ = world.cut_soft_body(h, &tri);
            }
        }
        cut_ms.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        world.step();
        step_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    for _ in 0..settle {
        let t = Instant::now();
        world.step();
        after_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let pieces = world.soft_bodies.len();
    let (_, stub) =
        world.soft_bodies.iter().find(|(_, sb)| sb.particles().iter().any(|p| p.is_pinned())).expect("stub");
    // Rest x from the clamp: rest positions are relative to the rest centre of mass, and the
    // pinned particles are at x = 0.
    let clamp = stub.particles().iter().find(|p| p.is_pinned()).map_or(0.0, |p| p.initial_rest_position().x);
    let rest_x = |p: &SoftBodyParticle| (p.initial_rest_position().x - clamp) as f64;
    let read: Vec<f64> =
        stub.particles().iter().filter(|p| (rest_x(p) - READ_X).abs() < 1e-3).map(|p| p.position().y as f64).collect();
    BeamCut {
        cut_ms: median(cut_ms),
        step_ms: median(step_ms),
        after_ms: median(after_ms),
        pieces,
        stub_mass: stub.mass() as f64,
        deflection: -read.iter().sum::<f64>() / read.len().max(1) as f64,
    }
}

/// Ours cutting the same beam at cell size `h` with the same stroke (`EfgBody::cut_deformed`:
/// the blade meets the beam where it sags).
fn our_cut(h: f64, settle: usize) -> BeamCut {
    let mut body = our_beam_body(h);
    let dt = 1.0 / 60.0;
    for _ in 0..settle {
        body.step(dt).expect("step");
    }
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.2), DVec3::new(0.0, 0.0, 0.2)).expect("blade");
    let yc = body.model().interpolate(body.displacements(), [CUT_X, 0.0, 0.0]).expect("centre")[1];
    let pose = |k: usize| Pose::from_translation(DVec3::new(CUT_X, blade_y(yc, k), 0.0));
    let mut edge = bevy_efg::cut::RestEdge::default();
    let (mut cut_ms, mut step_ms, mut after_ms) = (Vec::new(), Vec::new(), Vec::new());
    let mut fragments = Vec::new();
    for k in 0..CUT_FRAMES {
        let t = Instant::now();
        let r = body.cut_deformed(&blade, &pose(k), &pose(k + 1), &CutSettings::default(), &mut edge).expect("cut");
        cut_ms.push(t.elapsed().as_secs_f64() * 1e3);
        fragments = r.fragments;
        step_ms.push(body.step(dt).expect("step").total_ms);
    }
    for _ in 0..settle {
        after_ms.push(body.step(dt).expect("step").total_ms);
    }
    let m = body.model();
    let stub = fragments.iter().find(|f| f.nodes.iter().any(|&n| m.is_fixed(n as usize))).expect("stub");
    BeamCut {
        cut_ms: median(cut_ms),
        step_ms: median(step_ms),
        after_ms: median(after_ms),
        pieces: fragments.len(),
        stub_mass: stub.mass,
        deflection: -m.interpolate(body.displacements(), [READ_X, 0.0, 0.0]).expect("deflection")[1],
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let quick = std::env::args().any(|a| a == "--quick");
    let write = !std::env::args().any(|a| a == "--no-write");
    plotters::style::register_font("sans-serif", FontStyle::Normal, include_bytes!("../assets/fonts/DejaVuSans.ttf"))
        .map_err(|_| "font")?;
    let gpu = GpuContext::headless().ok();
    let mut md = String::new();
    writeln!(md, "# Benchmarks\n")?;
    writeln!(
        md,
        "Generated by `cargo run --release --example benchmark{}`; every figure below is measured by that run, on: {}.\n",
        if quick { " -- --quick" } else { "" },
        machine(&gpu)
    )?;
    writeln!(
        md,
        "The host is shared: read ratios within one run rather than absolute times across runs. Medians throughout.\n"
    )?;
    let dir = "docs/bench";
    if write {
        std::fs::create_dir_all(dir)?;
    }
    let png = |name: &str| if write { format!("{dir}/{name}.png") } else { format!("/tmp/{name}.png") };

    // 1. Update time against cells, and the split of a frame
    let sizes: &[usize] = if quick { &[1_500, 5_000, 10_000] } else { &[1_500, 5_000, 10_000, 20_000, 40_000, 80_000] };
    let frames = if quick { 20 } else { 40 };
    let mesh = TriMesh::torus([0.0; 3], 0.3, 0.099, 250, 100);
    let mut rows: Vec<(usize, Frame, Frame, Option<Frame>)> = Vec::new();
    for &n in sizes {
        progress(&format!("1/6 torus being cut at ~{n} cells"));
        let f64r = frame_cpu::<f64>(n, frames, &mesh);
        let f32r = frame_cpu::<f32>(n, frames, &mesh);
        let g = gpu.as_ref().and_then(|c| frame_gpu(c, n, frames, &mesh));
        rows.push((f64r.cells, f64r, f32r, g));
    }
    let gpu_name = gpu.as_ref().map(|c| {
        format!("GPU f32 ({})", if c.adapter.device_type == wgpu::DeviceType::Cpu { "software" } else { "hardware" })
    });
    let mut s1 = vec![
        series("CPU f64", rows.iter().map(|r| (r.0 as f64, r.1.total())).collect()),
        series("CPU f32", rows.iter().map(|r| (r.0 as f64, r.2.total())).collect()),
    ];
    if let Some(name) = &gpu_name {
        s1.push(series(name.clone(), rows.iter().filter_map(|r| r.3.map(|g| (r.0 as f64, g.total()))).collect()));
    }
    chart(
        &png("1_update_time"),
        "Frame time, torus being cut (50k-triangle surface)",
        ("cells", "ms per frame"),
        true,
        &s1,
        &[(16.7, "60 Hz")],
        &[],
    )?;
    writeln!(md, "## 1. Update time against cells\n")?;
    writeln!(
        md,
        "The paper's torus resting on its lowest nodes, cut by a straight blade moving down through the tube over {frames} frames, one implicit step per frame (20 PCG iterations, 2 threads on the CPU), a 50k-triangle surface split, mapped and given normals every frame. As the paper's Fig. 5 and 7. Every figure is a median over the frames in which the cut changed rows (the split and re-mapping happen only then): each phase, and the frame itself timed as one span from the cut to the normals (so it is not the sum of the phases' medians, which are taken over the same frames but need not come from one frame).\n"
    )?;
    writeln!(md, "![update time](bench/1_update_time.png)\n")?;
    writeln!(md, "| cells | backend | detect | topology | upload | deformation | surface | frame (ms) |")?;
    writeln!(md, "|---:|---|---:|---:|---:|---:|---:|---:|")?;
    for (cells, a, b, g) in &rows {
        for (name, f) in [("CPU f64", Some(*a)), ("CPU f32", Some(*b)), (gpu_name.as_deref().unwrap_or("GPU"), *g)] {
            if let Some(f) = f {
                writeln!(
                    md,
                    "| {cells} | {name} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
                    f.detect,
                    f.topology,
                    f.upload,
                    f.step,
                    f.surface,
                    f.total()
                )?;
            }
        }
    }
    if let (Some(last), true) = (rows.last(), rows.len() > 1) {
        writeln!(
            md,
            "\nAt {} cells the f32 frame takes {:.2}x the f64 one{}.\n",
            last.0,
            last.2.total() / last.1.total(),
            match &last.3 {
                Some(g) => format!(", the GPU frame {:.2}x the CPU f32 one", g.total() / last.2.total()),
                None => String::new(),
            }
        )?;
    }

    // 2. Speed against accuracy
    writeln!(md, "## 2. Speed against accuracy\n")?;
    let hs: &[f64] = if quick { &[0.1, 0.05] } else { &[0.1, 0.05, 0.025] };
    let settle = if quick { 10 } else { 30 };
    let mut acc: Vec<Series> = Vec::new();
    let mut table = String::new();
    for (q, qn) in [(Quadrature::OnePoint, "one point"), (Quadrature::Gauss2, "Gauss 2x2x2")] {
        for prec in ["f64", "f32"] {
            let mut pts = Vec::new();
            for &h in hs {
                if q == Quadrature::Gauss2 && h < 0.05 {
                    continue;
                }
                progress(&format!("2/6 sag beam h = {h}, {qn}, {prec}"));
                let (err, ms, cells) =
                    if prec == "f64" { sag_beam::<f64>(h, q, 20, settle) } else { sag_beam::<f32>(h, q, 20, settle) };
                writeln!(table, "| {h} | {cells} | {qn} | {prec} | 20 | {:.3}% | {ms:.3} |", err * 100.0)?;
                pts.push((ms, err.max(1e-6)));
            }
            let torus = if q == Quadrature::OnePoint && prec == "f32" { " (torus_cut's settings)" } else { "" };
            acc.push(series(format!("{qn}, {prec}, CPU{torus}"), pts));
        }
    }
    if let Some(ctx) = &gpu {
        let mut pts = Vec::new();
        for &h in hs {
            progress(&format!("2/6 sag beam h = {h}, one point, f32, GPU"));
            if let Some((err, spread, ms, cells)) = gpu_sag_beam(ctx, h, 20, settle) {
                pts.push((ms, err.max(1e-6)));
                writeln!(
                    table,
                    "| {h} | {cells} | one point | f32, GPU | 20 | {:.3}% (+-{:.3}%) | {ms:.3} |",
                    err * 100.0,
                    spread * 100.0
                )?;
            }
        }
        acc.push(series(format!("one point, f32, GPU ({})", gpu_kind(ctx)), pts));
    }
    chart(
        &png("2_speed_accuracy"),
        "Sag beam: tip error against beam theory vs step time",
        ("ms per step", "relative tip error"),
        true,
        &acc,
        &[],
        &BUDGET_LINES,
    )?;
    writeln!(
        md,
        "rapier's sag beam (L = 2 m, 0.2 x 0.2 m, E = 1.2e7, nu = 0, 8 kg) clamped at one end: the tip deflection of the discrete static solution against Euler-Bernoulli plus shear (accuracy), against the median time of {settle} dynamic steps of 1/60 s at 20 PCG iterations (cost); one curve per quadrature, precision and backend (the GPU's accuracy is that of the static state it reaches itself by implicit steps of 1 s at 400 iterations: the mean tip of steps {LONG_BURN_IN}..{LONG_STEPS}, +- half their range, as f32 wanders about it), points at h = {hs:?} m; lines at 1 ms and 16.7 ms (60 Hz).\n"
    )?;
    writeln!(md, "![speed against accuracy](bench/2_speed_accuracy.png)\n")?;
    writeln!(
        md,
        "| h (m) | cells | quadrature | precision | CG cap | tip error | ms per step |\n|---:|---:|---|---|---:|---:|---:|\n{table}"
    )?;
    let caps = [3usize, 5, 10, 20, 40];
    let mut tr = Vec::new();
    let mut ttable = String::new();
    for prec in ["f64", "f32"] {
        let mut pts = Vec::new();
        for &cap in &caps {
            progress(&format!("2/6 truncation, cap {cap}, {prec}"));
            let (err, ms) =
                if prec == "f64" { truncation::<f64>(0.05, cap, 30) } else { truncation::<f32>(0.05, cap, 30) };
            writeln!(ttable, "| {cap} | {prec} | {err:.2e} | {ms:.3} |")?;
            pts.push((ms, err.max(1e-9)));
        }
        tr.push(series(format!("CG cap 3..40, {prec}"), pts));
    }
    chart(
        &png("2b_truncation"),
        "Sag beam released from rest: field error after 0.5 s vs converged CG",
        ("ms per step", "relative L2 error"),
        true,
        &tr,
        &[],
        &BUDGET_LINES,
    )?;
    writeln!(
        md,
        "The iteration cap's cost: the same beam (h = 0.05) released from rest, 30 steps; the displacement field against the same model stepped with converged CG (1e-12). A capped solve lags the converged one in phase as the beam swings, so the error at one instant is not monotone in the cap:\n"
    )?;
    writeln!(md, "![truncation](bench/2b_truncation.png)\n")?;
    writeln!(md, "| CG cap | precision | field error | ms per step |\n|---:|---|---:|---:|\n{ttable}")?;
    writeln!(
        md,
        "`torus_cut` uses one point per cell, f32 and the default solve: converged to 1e-3, the preconditioner chosen by measurement. This section times steps at a fixed cap; what a cap does to the *dynamic* state, and what a converged step costs with Jacobi and with multigrid, is charted in [MULTIGRID.md](MULTIGRID.md) (`multigrid_benchmark --chart`): on this beam a cap of 20 leaves the tip 25-73% off after 1 s, a converged step 2.5% (still swinging) and -0.04% after 5 s.\n"
    )?;

    // 3. Batched against full upload
    writeln!(md, "## 3. Batched against full upload\n")?;
    if let Some(ctx) = &gpu {
        let mut t = String::new();
        for &n in sizes.iter().filter(|&&n| n >= 5_000) {
            progress(&format!("3/6 uploads at ~{n} cells"));
            let h = torus_h(n);
            let mut m = EfgModel::<f32>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h))?;
            let mut g = GpuSolver::new(ctx, &mut m, SolverSettings::default().max_iterations(20))?;
            let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.15), DVec3::new(0.0, 0.0, 0.15))?;
            let (mut bb, mut bf, mut tb, mut tf) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for k in 10..20 {
                let _ = m.cut(&blade, &blade_pose(k, 40), &blade_pose(k + 1, 40), &CutSettings::default())?;
                let t0 = Instant::now();
                let b = g.upload(ctx, &mut m);
                let _ = ctx.device.poll(wgpu::PollType::wait_indefinitely());
                tb.push(t0.elapsed().as_secs_f64() * 1e3);
                m.mark_all_dirty();
                let t1 = Instant::now();
                let f = g.upload(ctx, &mut m);
                let _ = ctx.device.poll(wgpu::PollType::wait_indefinitely());
                tf.push(t1.elapsed().as_secs_f64() * 1e3);
                bb.push(b as f64);
                bf.push(f as f64);
            }
            let (b, f) = (median(bb), median(bf));
            writeln!(
                t,
                "| {} | {b:.0} | {f:.0} | {:.1}% | {:.3} | {:.3} | {:.1}% |",
                m.cell_count(),
                100.0 * (1.0 - b / f),
                median(tb.clone()),
                median(tf.clone()),
                100.0 * (1.0 - median(tb) / median(tf))
            )?;
        }
        writeln!(
            md,
            "Per cutting frame of the torus stroke, the bytes `GpuSolver::upload` moves for the dirty batches against all rows (marked dirty, same path), and the time of each including the queue's completion. The paper saw 80-90% fewer bytes and 7-11% less time.\n"
        )?;
        writeln!(
            md,
            "| cells | batched (B) | full (B) | bytes saved | batched (ms) | full (ms) | time saved |\n|---:|---:|---:|---:|---:|---:|---:|\n{t}"
        )?;
    } else {
        writeln!(md, "No GPU adapter on this machine: not measured.\n")?;
    }

    // 4. Stability map
    writeln!(md, "## 4. Stability: time step against stiffness\n")?;
    let es: &[f64] = if quick { &[1e3, 1e5] } else { &[1e3, 1e4, 1e5, 1e6] };
    let nus: &[f64] = if quick { &[0.3, 0.49] } else { &[0.3, 0.45, 0.49] };
    let dts: &[f64] = if quick { &[1e-4, 1e-3, 1e-2, 3e-2] } else { &[1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1] };
    let mut st = String::new();
    let mut crit_series = Vec::new();
    let mut energy_series = Vec::new();
    let (mut exp_ok, mut exp_bad, mut imp_bad) = (Vec::new(), Vec::new(), Vec::new());
    // runs, implicit bounded, explicit runs above / diverged, below / bounded
    let mut tally = (0usize, 0usize, 0usize, 0usize, 0usize, 0usize);
    for &nu in nus {
        let mut crit = Vec::new();
        for &e in es {
            let mut row = format!("| {e:.0e} | {nu} |");
            let mut critical = 0.0;
            for &dt in dts {
                progress(&format!("4/6 stability E = {e:.0e}, nu = {nu}, dt = {dt:.0e}"));
                let (imp, exp, c, ei, ee) = stability(e, nu, dt);
                tally.0 += 1;
                tally.1 += usize::from(imp);
                if dt > c {
                    tally.2 += 1;
                    tally.3 += usize::from(!exp);
                } else {
                    tally.4 += 1;
                    tally.5 += usize::from(exp);
                }
                critical = c;
                if nu == nus[0] {
                    if exp {
                        exp_ok.push((dt, e))
                    } else {
                        exp_bad.push((dt, e))
                    }
                    if !imp {
                        imp_bad.push((dt, e));
                    }
                }
                row += &format!(" {}{} |", if imp { "I" } else { "i!" }, if exp { "E" } else { "-" });
                if nu == nus[0] && e == es[es.len() / 2] && energy_series.len() < 4 && (dt >= c * 0.5 && dt <= c * 4.0)
                {
                    energy_series.push(series(format!("implicit dt = {dt:.0e}"), ei));
                    let mut s = series(format!("explicit dt = {dt:.0e}"), ee);
                    s.dashed = true;
                    energy_series.push(s);
                }
            }
            row += &format!(" {critical:.2e} |");
            writeln!(st, "{row}")?;
            crit.push((critical, e));
        }
        crit_series.push(series(format!("explicit critical dt, nu = {nu}"), crit));
    }
    let mut marks = vec![
        Series { name: format!("explicit bounded, nu = {}", nus[0]), points: exp_ok, dashed: false, scatter: true },
        Series { name: format!("explicit diverged, nu = {}", nus[0]), points: exp_bad, dashed: false, scatter: true },
    ];
    if !imp_bad.is_empty() {
        marks.push(Series { name: "implicit diverged".into(), points: imp_bad, dashed: false, scatter: true });
    }
    crit_series.extend(marks);
    chart(
        &png("4_stability"),
        "Stability map: explicit runs against the critical step (implicit: bounded everywhere)",
        ("dt (s)", "Young's modulus (Pa)"),
        true,
        &crit_series,
        &[],
        &[],
    )?;
    if !energy_series.is_empty() {
        chart(
            &png("4b_energy"),
            "Total energy over time near the explicit limit",
            ("t (s)", "energy (J)"),
            false,
            &energy_series,
            &[],
            &[],
        )?;
    }
    writeln!(
        md,
        "A 5 cm cube (1000 kg/m^3) sagging from rest on its fixed base for 0.2 s. Each cell: `I` the implicit step stayed bounded, `E` the explicit (symplectic Euler) baseline did, `-` it diverged; the last column is the explicit critical step from power iteration on M^-1 K. The chart draws the critical step and the explicit runs (nu = the first value).\n"
    )?;
    writeln!(
        md,
        "Of {} runs, the implicit step stayed bounded in {}; of the {} explicit runs above the critical step {} diverged, and of the {} at or below it {} stayed bounded.\n",
        tally.0, tally.1, tally.2, tally.3, tally.4, tally.5
    )?;
    writeln!(md, "![stability](bench/4_stability.png)\n")?;
    if !energy_series.is_empty() {
        writeln!(md, "![energy](bench/4b_energy.png)\n")?;
    }
    let head: String = dts.iter().map(|d| format!(" dt {d:.0e} |")).collect();
    writeln!(md, "| E (Pa) | nu |{head} critical dt (s) |\n|---:|---:|{}---:|\n{st}", "---|".repeat(dts.len()))?;

    // 5. f32 against f64
    writeln!(md, "## 5. f32 against f64\n")?;
    let (dc, ds) = if quick { (5_000, 200) } else { (80_000, 1_000) };
    progress(&format!("5/6 f32 vs f64 drift, {dc} cells, {ds} steps"));
    let drift = precision_drift(dc, ds);
    chart(
        &png("5_precision"),
        "f32 against f64: the same torus, same steps",
        ("step", "relative difference"),
        true,
        &[
            series("max |u32 - u64| / max |u64|", drift.iter().map(|d| (d.0, d.1.max(1e-12))).collect()),
            series("|E32 - E64| / |E64|", drift.iter().map(|d| (d.0, d.2.max(1e-12))).collect()),
        ],
        &[],
        &[],
    )?;
    let last = drift.last().copied().unwrap_or_default();
    writeln!(
        md,
        "The torus (~{dc} cells) sagging under gravity for {ds} steps in both precisions (20 PCG iterations): after the last step the positions differ by {:.2e} of the largest displacement and the energies by {:.2e} relative.\n",
        last.1, last.2
    )?;
    writeln!(md, "![precision](bench/5_precision.png)\n")?;

    // 6. Linear against corotational
    writeln!(md, "## 6. Linear against corotational under large rotation\n")?;
    let angles: Vec<f64> = (1..=6).map(|k| k as f64 * 15f64.to_radians()).collect();
    let mut lin = Vec::new();
    let mut cor = Vec::new();
    let mut rt = String::new();
    for &a in &angles {
        progress(&format!("6/6 rotation {:.0} degrees", a.to_degrees()));
        let (el, vl) = rotation(a, ElasticModel::Linear);
        let (ec, vc) = rotation(a, ElasticModel::Corotational);
        writeln!(rt, "| {:.0} | {el:.3e} | {:+.2}% | {ec:.3e} | {:+.2}% |", a.to_degrees(), vl * 100.0, vc * 100.0)?;
        lin.push((a.to_degrees(), el.max(1e-12)));
        cor.push((a.to_degrees(), ec.max(1e-12)));
    }
    chart(
        &png("6_rotation"),
        "Ghost energy of a rigidly turned bar",
        ("rotation (degrees)", "elastic energy (J)"),
        true,
        &[series("linear", lin), series("corotational", cor)],
        &[],
        &[],
    )?;
    writeln!(
        md,
        "A 10 x 2 x 2 cm bar whose end is turned rigidly about z, started on the rigid motion and relaxed by 60 damped implicit steps: a rigid motion stores no energy, so whatever the model stores is a ghost force's; the render surface's volume change likewise.\n"
    )?;
    writeln!(md, "![rotation](bench/6_rotation.png)\n")?;
    writeln!(
        md,
        "| rotation (deg) | linear energy (J) | linear volume change | corotational energy (J) | corotational volume change |\n|---:|---:|---:|---:|---:|\n{rt}"
    )?;

    // 8. Resolution picked for a budget
    writeln!(md, "## 8. Resolution picked for a frame budget or an accuracy target\n")?;
    let budgets: &[f64] = if quick { &[2.0, 8.0] } else { &[2.0, 4.0, 8.0, 16.0] };
    let mut bt = String::new();
    for &budget in budgets {
        progress(&format!("8 budget {budget} ms"));
        // the plugin's rule: time a ~1,500-cell probe, scale linearly in cells
        let probe = frame_cpu::<f32>(1_500, 6, &TriMesh::torus([0.0; 3], 0.3, 0.099, 60, 24));
        let target = (budget / (probe.step / probe.cells as f64)).clamp(300.0, 1e6) as usize;
        let got = frame_cpu::<f32>(target, 10, &TriMesh::torus([0.0; 3], 0.3, 0.099, 60, 24));
        writeln!(bt, "| {budget} | {} | {:.3} | {} | {:.2} |", probe.cells, probe.step, got.cells, got.step)?;
    }
    writeln!(
        md,
        "The plugin's `SoftBody::with_frame_budget_ms`: the step time of a ~1,500-cell probe of the torus, scaled linearly in cells, picks the resolution; then that resolution's measured step:\n"
    )?;
    writeln!(
        md,
        "| budget (ms) | probe cells | probe step (ms) | cells chosen | measured step (ms) |\n|---:|---:|---:|---:|---:|\n{bt}"
    )?;
    // 8b. Resolution picked for an accuracy target
    writeln!(md, "### Resolution picked for an accuracy target\n")?;
    let beam_model = |h: f64| beam_model::<f64>(h, Quadrature::OnePoint);
    let g = [0.0, -9.81, 0.0];
    // the reference: Richardson extrapolation (h^2) of two fine static solves
    let (ha, hb) = (0.025f64, 0.025 / 2f64.sqrt());
    progress("8b reference");
    let (wa, wb) = (static_compliance(beam_model(ha)?, g)?, static_compliance(beam_model(hb)?, g)?);
    let w_ref = wb - (wa - wb) / (ha * ha - hb * hb) * hb * hb;
    let targets: &[f64] = if quick { &[0.05, 0.02] } else { &[0.1, 0.05, 0.02, 0.01] };
    let mut at = String::new();
    for &target in targets {
        progress(&format!("8b accuracy target {target}"));
        let t = Instant::now();
        let est = cell_size_for_accuracy(beam_model, 0.08, g, target)?;
        let pick_ms = t.elapsed().as_secs_f64() * 1e3;
        let model = beam_model(est.cell_size)?;
        let cells = model.cell_count();
        let realised = (static_compliance(model, g)? / w_ref - 1.0).abs();
        writeln!(
            at,
            "| {:.1}% | {:.1} | {cells} | {:.2}% | {:.2}% | {pick_ms:.0} |",
            target * 100.0,
            est.cell_size * 1e3,
            est.predicted_error(est.cell_size) * 100.0,
            realised * 100.0
        )?;
    }
    writeln!(
        md,
        "The plugin's `SoftBody::with_accuracy_target` (`cell_size_for_accuracy`) on rapier's clamped beam: two static probes (~800 and ~3,200 cells) fit `W(h) = W* + C h^2` to the compliance of the sag, the target gives `h`; then that resolution's realised compliance error against a Richardson reference from h = {:.1} and {:.1} mm ({w_ref:.5e} J):\n",
        ha * 1e3,
        hb * 1e3
    )?;
    writeln!(
        md,
        "| target | h chosen (mm) | cells | predicted error | realised error | time to pick (ms) |\n|---:|---:|---:|---:|---:|---:|\n{at}"
    )?;
    // 7. rapier side by side
    writeln!(md, "## 7. rapier 0.36 side by side\n")?;
    let steps = if quick { 300 } else { 1500 };
    let (l, a, e) = (2.0f64, 0.04f64, 1.2e7f64);
    let i2 = 0.2f64.powi(4) / 12.0;
    let qd = 100.0 * 9.81 * a;
    let eb = qd * l.powi(4) / (8.0 * e * i2);
    let reference = eb + qd * l * l / (2.0 * 5.0 / 6.0 * e / 2.0 * a);
    let mut rt = String::new();
    let mut side = Vec::new();
    for (solver, name) in [
        (rapier3d_036::prelude::SoftBodySolver::Constraints, "rapier constraints"),
        (rapier3d_036::prelude::SoftBodySolver::Fem, "rapier FEM"),
    ] {
        for (substeps, n) in [(1usize, [9usize, 3, 3]), (4, [9, 3, 3]), (4, [17, 5, 5])] {
            progress(&format!("7 {name}, {substeps} solver iterations, {n:?} particles"));
            let (ms, tip, count) = rapier_beam(solver, substeps, n, steps);
            let err = tip / reference - 1.0;
            writeln!(
                rt,
                "| {name} ({substeps} solver iterations) | {count} particles ({}x{}x{}) | {ms:.3} | {tip:.5} | {:+.1}% |",
                n[0],
                n[1],
                n[2],
                100.0 * err
            )?;
            side.push((format!("{name} x{substeps} {}x{}x{}", n[0], n[1], n[2]), ms, err.abs()));
        }
    }
    for h in [0.1, 0.05] {
        progress(&format!("7 ours, h = {h}"));
        let (ms, tip, cells) = our_beam(h, steps);
        let err = tip / reference - 1.0;
        writeln!(
            rt,
            "| bevy_efg, implicit EFG, f32, 20 PCG iterations | {cells} cells (h = {h} m) | {ms:.3} | {tip:.5} | {:+.1}% |",
            100.0 * err
        )?;
        side.push((format!("bevy_efg h = {h}"), ms, err.abs()));
    }
    let pts = scatter(&side);
    chart(
        &png("7_rapier"),
        "Clamped beam after settling: deflection error vs step time",
        ("ms per step", "relative tip error"),
        true,
        &pts,
        &[],
        &BUDGET_LINES,
    )?;
    writeln!(
        md,
        "rapier's own soft-body bench beam (L = 2 m, 0.2 x 0.2 m, E = 1.2e7, nu = 0, 8 kg, clamped) in rapier3d 0.36's soft bodies (its FEM solver and its constraint solver, set up as in its `fem_bench` example: 9 x 3 x 3 particles, corotational cells, elastic damping ratio 1; also at 17 x 5 x 5) and in ours (mass damping 4/s), in the same run: {steps} steps of 1/60 s each, then the tip deflection against Euler-Bernoulli plus shear ({reference:.5} m; Euler-Bernoulli alone {eb:.5} m).\n"
    )?;
    writeln!(md, "![rapier](bench/7_rapier.png)\n")?;
    writeln!(
        md,
        "| engine | resolution | ms per step | tip deflection (m) | error |\n|---|---:|---:|---:|---:|\n{rt}"
    )?;
    // 7b. the same beam cut through
    let settle = steps;
    let mut ct = String::new();
    let mut cut_pts = Vec::new();
    let (stub_exact, reference) = (8.0 * CUT_X / 2.0, stub_deflection(READ_X));
    let mut row = |name: &str, size: String, r: BeamCut| -> Result<(), std::fmt::Error> {
        let err = r.deflection / reference - 1.0;
        writeln!(
            ct,
            "| {name} | {size} | {:.3} | {:.3} | {:.3} | {} | {:.3} ({:+.1}%) | {:.5} | {:+.1}% |",
            r.cut_ms,
            r.step_ms,
            r.after_ms,
            r.pieces,
            r.stub_mass,
            100.0 * (r.stub_mass / stub_exact - 1.0),
            r.deflection,
            100.0 * err
        )?;
        cut_pts.push((name.to_string(), r.cut_ms + r.step_ms, err.abs()));
        Ok(())
    };
    for (solver, name) in [
        (rapier3d_036::prelude::SoftBodySolver::Constraints, "rapier constraints"),
        (rapier3d_036::prelude::SoftBodySolver::Fem, "rapier FEM"),
    ] {
        for n in [[9usize, 3, 3], [17, 5, 5]] {
            progress(&format!("7 {name} cutting the beam, {n:?} particles"));
            let r = rapier_cut(solver, n, settle);
            row(&format!("{name} {}x{}x{}", n[0], n[1], n[2]), format!("{} particles", n[0] * n[1] * n[2]), r)?;
        }
    }
    for h in [0.1, 0.05] {
        progress(&format!("7 ours cutting the beam, h = {h}"));
        let r = our_cut(h, settle);
        let cells = our_beam_body(h).model().cell_count();
        row(&format!("bevy_efg h = {h}"), format!("{cells} cells"), r)?;
    }
    let pts = scatter(&cut_pts);
    chart(
        &png("7_rapier_cut"),
        "Beam cut through at x = 1.03 m: stub deflection error vs cut frame time",
        ("ms per cut frame (cut + step)", "relative deflection error"),
        true,
        &pts,
        &[],
        &BUDGET_LINES,
    )?;
    writeln!(
        md,
        "\nThe same beam cut through at x = {CUT_X} m, in the same run: {settle} steps to settle, then a straight blade 0.4 m wide crosses it top to bottom in {CUT_FRAMES} frames (from 0.25 m above the beam's sagging centre line to 0.25 m below, 3 m/s; a cut, then a step, each frame), then {settle} steps more. rapier 0.36 cuts with `PhysicsWorld::cut_soft_body`, the frame's swept quad as two triangles, on every body (its solver iterations 4); ours with `EfgBody::cut_deformed` (the body where it is now) and 20 PCG iterations, f32. The stub left on the clamp is a cantilever of {CUT_X} m under its own weight: its mass against the exact {stub_exact:.2} kg, and its deflection at x = {READ_X} m (a particle layer of both rapier cuboids) against Euler-Bernoulli plus shear ({reference:.5} m). Pieces counts every body (rapier) or connected fragment (ours) after the cut.\n"
    )?;
    writeln!(md, "![rapier cut](bench/7_rapier_cut.png)\n")?;
    writeln!(
        md,
        "| engine | resolution | cut ms per frame | step ms during the cut | step ms after | pieces | stub mass (kg) | deflection at x = {READ_X} (m) | error |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n{ct}"
    )?;

    print!("{md}");
    if write {
        std::fs::write("docs/BENCHMARKS.md", &md)?;
        eprintln!("wrote docs/BENCHMARKS.md and docs/bench/*.png");
    }
    Ok(())
}
