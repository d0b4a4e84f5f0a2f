//! A clamped beam sagging under its own weight beside its analytic shape: rapier's soft-body
//! bench beam (L = 2 m, 0.2 x 0.2 m, E = 1.2e7 Pa, nu = 0, 100 kg/m^3) clamped at x = 0, damped
//! (4/s) so that it settles. The green wireframe beside it is Euler-Bernoulli beam theory plus
//! the shear term, `w(x) = q x^2 (6L^2 - 4Lx + x^2) / (24 EI) + q (Lx - x^2/2) / (kappa G A)`,
//! kappa = 5/6 (0.049442 m at the tip); the red line through the simulated beam is that curve
//! drawn onto it. The tip error is printed twice a second (and shown in the panel).
//!
//! ```text
//! cargo run --release --example beam_accuracy                     # window, or headless without a display
//! cargo run --release --example beam_accuracy -- --headless --frames 300
//! cargo run --release --example beam_accuracy -- --cells 5000     # finer
//! cargo run --release --example beam_accuracy -- --loose          # CG capped at 20 iterations
//! ```
//!
//! Headless it writes frames 30, 150 and 300 as PNG into `--out` (default `target/frames`).
//! Measured here (CPU f64, h = 5 cm, 640 cells): the tip settles at 0.04942 m, -0.04% from
//! theory, after ~3 s (mean 163 CG iterations, 12.8 ms per step); with `--loose` (20 iterations,
//! 1.9 ms per step) the truncated solve removes little energy and the tip still swings +-70%
//! after 5 s: speed against accuracy, in one flag.

#[path = "common/mod.rs"]
mod common;

use bevy::prelude::*;
use bevy_efg::Material;
use bevy_efg::plugin::*;
use bevy_efg::prelude::*;
use common::*;

const L: f64 = 2.0;
const DEPTH: f64 = 0.2;
const E: f64 = 1.2e7;
const RHO: f64 = 100.0;

/// Beam theory's deflection at `x` (m, downwards).
fn deflection(x: f64) -> f64 {
    let a = DEPTH * DEPTH;
    let i = DEPTH.powi(4) / 12.0;
    let q = RHO * 9.81 * a;
    let g = E / 2.0; // nu = 0
    let kappa = 5.0 / 6.0;
    q * x * x * (6.0 * L * L - 4.0 * L * x + x * x) / (24.0 * E * i) + q * (L * x - x * x / 2.0) / (kappa * g * a)
}

/// The surface vertices of the free end, found at rest; the tip deflection is their mean sag.
#[derive(Resource, Default)]
struct Tip {
    vertices: Vec<usize>,
    rest_y: f64,
    error: f64,
    deflection: f64,
}

fn main() -> AppExit {
    let args = ExampleArgs::parse(300);
    let mut settings = args.settings();
    settings.precision = Precision::F64;
    // a converged solve (relative residual 1e-6, up to 500 iterations); `--loose` caps it at 20
    // iterations, as a frame budget would (try it with the panel's sliders too)
    let cap = if std::env::args().any(|a| a == "--loose") { 20 } else { 500 };
    settings.solver = SolverSettings::default().max_iterations(cap).relative_tolerance(1e-6).exact_momentum(true);
    settings.sleep.enabled = false;
    let cells = args.cells;
    let mut app = example_app("bevy_efg: beam accuracy", "beam_accuracy", &args, vec![30, 150, 300]);
    app.add_plugins(EfgPlugins::default().with_settings(settings))
        .init_resource::<Tip>()
        .add_systems(
            Startup,
            move |mut commands: Commands,
                  mut meshes: ResMut<Assets<Mesh>>,
                  mut materials: ResMut<Assets<StandardMaterial>>| {
                let orbit = Orbit { target: Vec3::new(1.0, 0.0, 0.2), radius: 2.8, yaw: 0.45, pitch: 0.25 };
                spawn_stage(&mut commands, &mut meshes, &mut materials, orbit, -0.6);
                let mut material = Material::new(E, 0.0, RHO);
                material.mass_damping = 4.0;
                let beam = SoftBody::from_shape(Shape::Cuboid { min: [0.0; 3], max: [L, DEPTH, DEPTH] })
                    .with_material(material)
                    .with_cell_size(0.05)
                    .fixed_in_box(Vec3::splat(-1.0), Vec3::new(1e-6, 1.0, 1.0));
                // h = 5 cm (640 cells, 4 through the depth) unless --cells asks otherwise
                let beam = match cells {
                    Some(n) => beam.with_cells(n),
                    None => beam,
                };
                commands.spawn((beam, tissue(&mut materials, Color::srgb(0.55, 0.6, 0.85)), Transform::IDENTITY));
                // the clamp
                commands.spawn((
                    Mesh3d(meshes.add(Cuboid::new(0.1, 0.5, 0.8))),
                    tissue(&mut materials, Color::srgb(0.25, 0.25, 0.28)),
                    Transform::from_xyz(-0.05, 0.1, 0.25),
                ));
            },
        )
        .add_systems(PostUpdate, (measure_tip, draw_reference).chain().after(EfgSystems::Writeback));
    #[cfg(feature = "ui")]
    app.add_systems(bevy_egui::EguiPrimaryContextPass, tip_window);
    app.run()
}

fn measure_tip(mut bodies: Query<&mut EfgBodyState>, mut tip: ResMut<Tip>, frame: Res<bevy::diagnostic::FrameCount>) {
    let Ok(mut b) = bodies.single_mut() else { return };
    if tip.vertices.is_empty() {
        let rest = b.rest_surface_positions();
        tip.vertices = (0..rest.len()).filter(|&v| rest[v][0] > L - 1e-6).collect();
        tip.rest_y = tip.vertices.iter().map(|&v| rest[v][1]).sum::<f64>() / tip.vertices.len().max(1) as f64;
    }
    let x = b.surface_positions();
    let y = tip.vertices.iter().filter_map(|&v| x.get(v)).map(|p| p[1] as f64).sum::<f64>()
        / tip.vertices.len().max(1) as f64;
    tip.deflection = tip.rest_y - y;
    let reference = deflection(L);
    tip.error = tip.deflection / reference - 1.0;
    if frame.0.is_multiple_of(30) {
        println!(
            "t = {:.1} s: tip deflection {:.5} m, beam theory {:.5} m, error {:+.2}% ({} cells)",
            frame.0 as f64 / 60.0,
            tip.deflection,
            reference,
            tip.error * 100.0,
            b.stats().cells
        );
    }
}

fn draw_reference(mut gizmos: Gizmos) {
    let n = 40;
    let green = Color::srgb(0.3, 1.0, 0.4);
    let beside = 0.35f32; // z offset of the analytic beam
    let at = |x: f64, y: f64, z: f64| Vec3::new(x as f32, (y - deflection(x)) as f32, z as f32);
    for (y, z) in [(0.0, 0.0), (DEPTH, 0.0), (0.0, DEPTH), (DEPTH, DEPTH)] {
        gizmos.linestrip((0..=n).map(|k| at(L * k as f64 / n as f64, y, z) + Vec3::Z * beside), green);
    }
    for k in [0, n / 4, n / 2, 3 * n / 4, n] {
        let x = L * k as f64 / n as f64;
        let c = [at(x, 0.0, 0.0), at(x, DEPTH, 0.0), at(x, DEPTH, DEPTH), at(x, 0.0, DEPTH), at(x, 0.0, 0.0)];
        gizmos.linestrip(c.map(|p| p + Vec3::Z * beside), green);
    }
    // the analytic centre line drawn onto the simulated beam's side
    let red = Color::srgb(1.0, 0.25, 0.2);
    gizmos.linestrip((0..=n).map(|k| at(L * k as f64 / n as f64, DEPTH / 2.0, DEPTH + 0.002)), red);
}

#[cfg(feature = "ui")]
fn tip_window(mut contexts: bevy_egui::EguiContexts, tip: Res<Tip>) -> Result {
    use bevy_egui::egui;
    egui::Window::new("beam vs theory").anchor(egui::Align2::RIGHT_TOP, [-10.0, 10.0]).show(
        contexts.ctx_mut()?,
        |ui| {
            ui.label(format!("tip deflection {:.5} m", tip.deflection));
            ui.label(format!("beam theory    {:.5} m", deflection(L)));
            ui.label(format!("error {:+.2}%", tip.error * 100.0));
        },
    );
    Ok(())
}
