//! The control panel (feature `ui`): an egui window with the bodies and their material, the
//! solver settings (live), backend and precision, per-phase timings and CG iterations as live
//! plots, the bytes uploaded, and debug views drawn with gizmos (nodes, integration points, the
//! cut surface, the tools).

use std::collections::VecDeque;

use bevy::prelude::*;
use bevy_egui::{EguiContexts, EguiPlugin, EguiPrimaryContextPass, egui};
use egui_plot::{Legend, Line, Plot, PlotPoints};

use super::{
    Backend, CuttingTool, EfgBodyState, EfgFrameStats, EfgGpu, EfgSettings, EfgSystems, Grasper, Precision, SoftBody,
};
use crate::solver::{ElasticModel, Preconditioner};

/// The panel and the debug views. Added by [`super::EfgPlugins`] with feature `ui`; without
/// Bevy's renderer it adds nothing but [`EfgDebugView`].
pub struct EfgUiPlugin;

impl Plugin for EfgUiPlugin {
    fn build(&self, app: &mut App) {
        app.register_type::<EfgDebugView>().init_resource::<EfgDebugView>();
        // no renderer, or one without a device (`WgpuSettings { backends: None }`): no panel
        if !app.is_plugin_added::<bevy::render::RenderPlugin>() || app.get_sub_app(bevy::render::RenderApp).is_none() {
            debug!("EFG: no renderer, no panel");
            return;
        }
        if !app.is_plugin_added::<EguiPlugin>() {
            app.add_plugins(EguiPlugin::default());
        }
        app.init_resource::<History>()
            .add_systems(PostUpdate, record_history.after(EfgSystems::Writeback))
            .add_systems(EguiPrimaryContextPass, panel)
            .add_systems(PostUpdate, draw_debug.after(EfgSystems::Writeback));
    }
}

/// What the panel shows and which debug views are drawn (a resource).
#[derive(Resource, Debug, Clone, PartialEq, Reflect)]
#[reflect(Resource)]
pub struct EfgDebugView {
    /// Show the panel.
    pub panel: bool,
    /// Nodes, at their current positions.
    pub nodes: bool,
    /// Integration points (one per background cell with one-point quadrature), rest shape.
    pub cells: bool,
    /// The cut surface inside the body, rest shape.
    pub cut_surface: bool,
    /// Blades and grasp radii.
    pub tools: bool,
}

impl Default for EfgDebugView {
    fn default() -> Self {
        Self { panel: true, nodes: false, cells: false, cut_surface: false, tools: true }
    }
}

const HISTORY: usize = 300;

#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    step_ms: f64,
    cut_ms: f64,
    contact_ms: f64,
    writeback_ms: f64,
    iterations: f64,
    uploaded: f64,
    downloaded: f64,
}

#[derive(Resource, Default)]
struct History {
    samples: VecDeque<Sample>,
    frame: u64,
}

fn record_history(frame: Res<EfgFrameStats>, bodies: Query<&EfgBodyState>, mut history: ResMut<History>) {
    let s = Sample {
        step_ms: frame.step_ms,
        cut_ms: frame.cut_ms,
        contact_ms: frame.contact_ms,
        writeback_ms: bodies.iter().map(|b| b.stats().writeback_ms + b.stats().surface_ms).sum(),
        iterations: frame.iterations as f64,
        uploaded: frame.uploaded_bytes as f64,
        downloaded: frame.downloaded_bytes as f64,
    };
    history.frame += 1;
    history.samples.push_back(s);
    while history.samples.len() > HISTORY {
        history.samples.pop_front();
    }
}

fn series(h: &History, f: impl Fn(&Sample) -> f64) -> PlotPoints<'static> {
    let start = h.frame.saturating_sub(h.samples.len() as u64);
    PlotPoints::from_iter(h.samples.iter().enumerate().map(|(i, s)| [(start + i as u64) as f64, f(s)]))
}

fn panel(
    mut contexts: EguiContexts,
    mut settings: ResMut<EfgSettings>,
    mut view: ResMut<EfgDebugView>,
    gpu: Res<EfgGpu>,
    history: Res<History>,
    mut bodies: Query<(Entity, &SoftBody, &mut EfgBodyState)>,
    graspers: Query<(Entity, &Grasper)>,
) -> Result {
    if !view.panel {
        return Ok(());
    }
    let ctx = contexts.ctx_mut()?;
    egui::Window::new("bevy_efg").default_pos([10.0, 10.0]).default_width(340.0).vscroll(true).show(ctx, |ui| {
        ui.heading("bevy_efg");
        ui.label(format!("GPU: {}", gpu.note));
        ui.separator();

        egui::CollapsingHeader::new("Bodies").default_open(true).show(ui, |ui| {
            for (e, body, mut state) in &mut bodies {
                let st = *state.stats();
                ui.label(format!(
                    "{e}: {:?}, {} cells, {} nodes, {} vertices, {} piece(s){}{}",
                    st.backend.unwrap_or(super::BackendKind::CpuF32),
                    st.cells,
                    st.nodes,
                    st.vertices,
                    st.pieces,
                    if state.surface_on_device() { ", surface mapped on the device" } else { "" },
                    if st.sleeping { ", asleep" } else { "" }
                ));
                let e0 = body.material.youngs_modulus;
                let mut kpa = e0 * state.stiffness_scale() / 1e3;
                let changed = ui
                    .add(
                        egui::Slider::new(&mut kpa, e0 * 1e-5..=e0 * 0.1)
                            .logarithmic(true)
                            .text("Young's modulus (kPa)"),
                    )
                    .changed();
                if changed && let Err(err) = state.set_stiffness_scale(kpa * 1e3 / e0) {
                    error!("EFG body {e}: {err}");
                }
                ui.label(format!(
                    "Poisson ratio {:.3}, density {:.0} kg/m^3 (fixed at spawn)",
                    body.material.poisson_ratio, body.material.density
                ));
                ui.label(format!(
                    "last step: {} CG iterations, residual {:.1e}, {:.2} ms",
                    st.step.iterations, st.step.relative_residual, st.step.ms
                ));
                ui.label(format!("preconditioner: {}", state.preconditioner()));
                ui.label(format!(
                    "mesh data to Bevy this frame: {} B ({})",
                    st.mesh_upload_bytes,
                    if state.surface_on_device() {
                        "the device writes the vertex buffers"
                    } else {
                        "mapped on the CPU"
                    }
                ));
                if st.upload_full > 0 {
                    ui.label(format!(
                        "last cut uploaded {} B batched ({} B full, {:.1}% saved)",
                        st.upload_batched,
                        st.upload_full,
                        100.0 * (1.0 - st.upload_batched as f64 / st.upload_full as f64)
                    ));
                }
                if st.straddling_triangles > 0 {
                    ui.label(format!(
                        "{} render triangles across two pieces not drawn (the cut left the surface joined there)",
                        st.straddling_triangles
                    ));
                }
                ui.separator();
            }
        });

        if !graspers.is_empty() {
            ui.collapsing("Forceps", |ui| {
                for (e, g) in &graspers {
                    let force = match g.force {
                        Some(f) => format!("{:.3} N ({:.3}, {:.3}, {:.3})", f.length(), f.x, f.y, f.z),
                        None => "not reported by this backend".into(),
                    };
                    ui.label(format!(
                        "{e}: {}, {} nodes held, force on them {force}",
                        if g.closed { "closed" } else { "open" },
                        g.held_nodes()
                    ));
                }
            });
        }

        ui.collapsing("Solver", |ui| {
            let mut s = settings.solver;
            ui.add(egui::Slider::new(&mut s.max_iterations, 1..=500).text("max CG iterations"));
            ui.add(egui::Slider::new(&mut s.relative_tolerance, 1e-8..=1e-1).logarithmic(true).text("tolerance"));
            let mut corot = s.elastic_model == ElasticModel::Corotational;
            ui.checkbox(&mut corot, "corotational (large rotations)");
            s.elastic_model = if corot { ElasticModel::Corotational } else { ElasticModel::Linear };
            ui.checkbox(&mut s.exact_momentum, "exact momentum per piece (CPU)");
            ui.horizontal(|ui| {
                ui.label("preconditioner");
                ui.radio_value(&mut s.preconditioner, Preconditioner::Auto, "automatic");
                ui.radio_value(&mut s.preconditioner, Preconditioner::Jacobi, "Jacobi");
                ui.radio_value(&mut s.preconditioner, Preconditioner::Multigrid, "multigrid");
            });
            if s != settings.solver {
                settings.solver = s;
            }
            let mut paused = settings.paused;
            if ui.checkbox(&mut paused, "paused").changed() {
                settings.paused = paused;
            }
            let mut g = settings.gravity.y;
            if ui.add(egui::Slider::new(&mut g, -20.0..=0.0).text("gravity y (m/s^2)")).changed() {
                settings.gravity.y = g;
            }
            let mut sleep = settings.sleep.enabled;
            if ui.checkbox(&mut sleep, "bodies at rest sleep").changed() {
                settings.sleep.enabled = sleep;
            }
            ui.label("New bodies:");
            let (mut backend, mut precision) = (settings.backend, settings.precision);
            egui::ComboBox::from_label("backend").selected_text(format!("{backend:?}")).show_ui(ui, |ui| {
                for b in [Backend::Auto, Backend::Cpu, Backend::Gpu] {
                    ui.selectable_value(&mut backend, b, format!("{b:?}"));
                }
            });
            egui::ComboBox::from_label("CPU precision").selected_text(format!("{precision:?}")).show_ui(ui, |ui| {
                for p in [Precision::F32, Precision::F64] {
                    ui.selectable_value(&mut precision, p, format!("{p:?}"));
                }
            });
            if backend != settings.backend || precision != settings.precision {
                settings.backend = backend;
                settings.precision = precision;
            }
        });

        egui::CollapsingHeader::new("Timings").default_open(true).show(ui, |ui| {
            if let Some(last) = history.samples.back() {
                ui.label(format!(
                    "step {:.2} ms, cut {:.2} ms, contact {:.2} ms, surface + writeback {:.2} ms; {} B up, {} B down",
                    last.step_ms,
                    last.cut_ms,
                    last.contact_ms,
                    last.writeback_ms,
                    last.uploaded as u64,
                    last.downloaded as u64
                ));
            }
            Plot::new("efg_ms").height(140.0).legend(Legend::default()).allow_scroll(false).show(ui, |p| {
                p.line(Line::new("step ms", series(&history, |s| s.step_ms)));
                p.line(Line::new("cut ms", series(&history, |s| s.cut_ms)));
                p.line(Line::new("contact ms", series(&history, |s| s.contact_ms)));
                p.line(Line::new("surface + writeback ms", series(&history, |s| s.writeback_ms)));
            });
            Plot::new("efg_it").height(100.0).legend(Legend::default()).allow_scroll(false).show(ui, |p| {
                p.line(Line::new("CG iterations", series(&history, |s| s.iterations)));
            });
            Plot::new("efg_bytes").height(80.0).legend(Legend::default()).allow_scroll(false).show(ui, |p| {
                p.line(Line::new("bytes uploaded", series(&history, |s| s.uploaded)));
                p.line(Line::new("bytes read back", series(&history, |s| s.downloaded)));
            });
        });

        ui.collapsing("Debug views", |ui| {
            let mut v = view.clone();
            ui.checkbox(&mut v.nodes, "nodes");
            ui.checkbox(&mut v.cells, "integration points (rest)");
            ui.checkbox(&mut v.cut_surface, "cut surface (rest)");
            ui.checkbox(&mut v.tools, "tools");
            if v != *view {
                *view = v;
            }
        });
    });
    Ok(())
}

/// At most this many markers per body and view (gizmos are immediate-mode lines).
const MAX_MARKERS: usize = 20_000;

fn draw_debug(
    view: Res<EfgDebugView>,
    mut gizmos: Gizmos,
    mut bodies: Query<&mut EfgBodyState>,
    tools: Query<(&CuttingTool, &GlobalTransform)>,
    graspers: Query<(&Grasper, &GlobalTransform)>,
    mut scratch: Local<Vec<[f32; 3]>>,
) {
    let cross = |g: &mut Gizmos, p: Vec3, r: f32, c: Color| {
        for a in [Vec3::X, Vec3::Y, Vec3::Z] {
            g.line(p - a * r, p + a * r, c);
        }
    };
    for mut b in &mut bodies {
        let r = (b.cell_size() * 0.15) as f32;
        if view.nodes {
            b.node_positions(&mut scratch);
            let stride = scratch.len().div_ceil(MAX_MARKERS).max(1);
            for p in scratch.iter().step_by(stride) {
                cross(&mut gizmos, Vec3::from(*p), r, Color::srgb(1.0, 0.9, 0.2));
            }
        }
        if view.cells {
            let pts = b.point_positions();
            let stride = pts.len().div_ceil(MAX_MARKERS).max(1);
            for p in pts.iter().step_by(stride) {
                cross(&mut gizmos, Vec3::from(*p), r * 0.6, Color::srgb(0.3, 0.8, 1.0));
            }
        }
        if view.cut_surface {
            for t in b.cut_triangles() {
                let [a, bb, c] = t.map(Vec3::from);
                gizmos.linestrip([a, bb, c, a], Color::srgb(1.0, 0.2, 0.6));
            }
        }
    }
    if view.tools {
        for (tool, t) in &tools {
            let pts: Vec<Vec3> = tool.blade.points().iter().map(|p| t.transform_point(p.as_vec3())).collect();
            let c = if tool.enabled { Color::srgb(1.0, 0.3, 0.2) } else { Color::srgb(0.5, 0.5, 0.5) };
            gizmos.linestrip(pts, c);
        }
        for (g, t) in &graspers {
            let c = if g.closed { Color::srgb(0.2, 1.0, 0.3) } else { Color::srgb(0.6, 0.6, 0.6) };
            gizmos.sphere(Isometry3d::from_translation(t.translation()), g.radius, c);
        }
    }
}
