//! Two soft organs stacked on a rapier table: a kidney-shaped body (an ellipsoid from a Bevy
//! mesh) is dropped from 1 cm onto a slab of tissue lying on the table, and comes to rest on it.
//! Contact between soft bodies is on (`EfgSettings::soft_contact`, off by default): the upper
//! organ's resting nodes are held on the lower organ's surface through each step, and its weight
//! loads the lower organ, which the table carries.
//!
//! Every half second it prints the force between the two organs against the upper one's weight
//! and how deep the upper organ lies in the lower; `--check` fails the run unless, over the last
//! second, the upper organ rests on the lower one (its lowest vertex no more than 3 mm below the
//! slab's top beneath it) and the lower one carries its weight within 15%. Right button orbits,
//! wheel zooms, space pauses, `Esc` quits. Headless (no display or `--headless`) it runs
//! `--frames` frames (default 240) and writes frames 60 and 240 as PNG into `--out`.
//!
//! At the end it prints what soft contact cost over the last second (medians) against the
//! simulation's other work and the frame; `--cells N` sets the lower organ's cells,
//! `--upper-cells N` the upper's (half the lower's by default), `--no-sleep` keeps both awake,
//! `--no-soft-contact` turns soft contact off (the kidney then sinks into the slab, and
//! `--check` fails, as it should).
//!
//! ```text
//! cargo run --release --example organ_stack
//! cargo run --release --example organ_stack -- --headless --check
//! cargo run --release --example organ_stack -- --headless --check --cells 10000 --upper-cells 10000 --no-sleep
//! ```

#[path = "common/mod.rs"]
mod common;

use bevy::prelude::*;
use bevy_efg::Material;
use bevy_efg::plugin::*;
use bevy_efg::prelude::*;
use bevy_rapier3d::prelude::*;
use common::*;

/// The slab: 20 x 5 x 14 cm, on the table (top at y = 0).
const SLAB: ([f64; 3], [f64; 3]) = ([-0.1, 0.0005, -0.07], [0.1, 0.0505, 0.07]);
/// The upper organ: an ellipsoid with these half axes, 1 cm above the slab.
const KIDNEY_AXES: Vec3 = Vec3::new(0.055, 0.025, 0.035);
const KIDNEY_CENTER: Vec3 = Vec3::new(0.01, 0.0505 + 0.01 + 0.025, 0.0);

#[derive(Component)]
struct Lower;

#[derive(Component)]
struct Upper;

fn main() -> AppExit {
    let args = ExampleArgs::parse(240);
    let mut settings = args.settings();
    settings.soft_contact.enabled = args.soft_contact.unwrap_or(true);
    // `--no-sleep`: the bodies stay awake (to measure contact while both are stepped)
    settings.sleep.enabled &= !std::env::args().any(|a| a == "--no-sleep");
    let cells = args.cells.unwrap_or(2_500);
    // the upper organ's cells: half the lower's unless `--upper-cells N` says
    let a: Vec<String> = std::env::args().collect();
    let upper_cells =
        match a.iter().position(|x| x == "--upper-cells").map(|i| a.get(i + 1).and_then(|v| v.parse().ok())) {
            None => cells / 2,
            Some(Some(n)) => n,
            Some(None) => {
                eprintln!("--upper-cells wants a number of cells; using {}", cells / 2);
                cells / 2
            }
        };
    let mut app = example_app("bevy_efg: organs stacked", "organ_stack", &args, vec![60, 240]);
    app.add_plugins(RapierPhysicsPlugin::<NoUserData>::default().in_fixed_schedule())
        .add_plugins(EfgPlugins::default().with_settings(settings))
        .insert_resource(ScenarioCheck(Err("not at rest yet".into())))
        .add_systems(
            Startup,
            move |mut commands: Commands,
                  mut meshes: ResMut<Assets<Mesh>>,
                  mut materials: ResMut<Assets<StandardMaterial>>| {
                setup(&mut commands, &mut meshes, &mut materials, cells, upper_cells)
            },
        )
        .add_systems(FixedUpdate, judge.after(EfgSystems::Contact));
    app.run()
}

fn setup(
    commands: &mut Commands,
    meshes: &mut Assets<Mesh>,
    materials: &mut Assets<StandardMaterial>,
    cells: usize,
    upper_cells: usize,
) {
    let orbit = Orbit { target: Vec3::new(-0.1, 0.07, 0.0), radius: 0.6, yaw: 0.6, pitch: 0.5 };
    spawn_stage(commands, meshes, materials, orbit, -0.45);
    commands.spawn((
        RigidBody::Fixed,
        Collider::cuboid(0.3, 0.05, 0.2),
        Transform::from_xyz(0.0, -0.05, 0.0),
        Mesh3d(meshes.add(Cuboid::new(0.6, 0.1, 0.4))),
        tissue(materials, Color::srgb(0.72, 0.74, 0.76)),
    ));
    // soft tissue, damped enough to settle within the run
    let tissue_material = Material::new(3.0e4, 0.4, 1000.0).with_damping(8.0, 0.0);
    commands.spawn((
        SoftBody::from_shape(Shape::Cuboid { min: SLAB.0, max: SLAB.1 })
            .with_material(tissue_material)
            .with_cells(cells)
            .with_friction(0.6),
        Lower,
        tissue(materials, Color::srgb(0.62, 0.24, 0.22)),
    ));
    commands.spawn((
        SoftBody::from_mesh(meshes.add(Sphere::new(1.0).mesh().ico(12).expect("icosphere")))
            .with_material(Material { youngs_modulus: 6.0e4, density: 1050.0, ..tissue_material })
            .with_cells(upper_cells)
            .with_friction(0.6),
        Upper,
        tissue(materials, Color::srgb(0.55, 0.2, 0.32)),
        Transform::from_translation(KIDNEY_CENTER).with_scale(KIDNEY_AXES),
    ));
}

/// One frame's simulation times (ms): soft contact, the steps, the rapier contact and cuts, and
/// the whole frame's wall time since the last one.
type FrameTimes = [f64; 4];

/// The median of each column of `rows`.
fn medians(rows: &[FrameTimes]) -> FrameTimes {
    std::array::from_fn(|k| {
        let mut v: Vec<f64> = rows.iter().map(|r| r[k]).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    })
}

/// Over the last second: the upper organ rests on the lower one, which carries its weight; and
/// what soft contact cost of the frame then (medians), printed at the end.
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn judge(
    args: Res<ExampleArgs>,
    stats: Res<EfgFrameStats>,
    mut times: Local<(Option<std::time::Instant>, Vec<FrameTimes>, bool)>,
    contacts: Res<EfgSoftContacts>,
    mut lower: Query<&mut EfgBodyState, (With<Lower>, Without<Upper>)>,
    mut upper: Query<(Entity, &mut EfgBodyState), With<Upper>>,
    mut check: ResMut<ScenarioCheck>,
    mut frame: Local<u32>,
    mut window: Local<Vec<(f32, f32)>>,
) {
    let (Ok(mut low), Ok((up_e, mut up))) = (lower.single_mut(), upper.single_mut()) else { return };
    *frame += 1;
    let weight = up.total_mass() as f32 * 9.81;
    let force = contacts.force_on(up_e).y;
    // how deep the upper organ's lowest vertex lies below the slab's top beneath it
    let x = up.surface_positions();
    let Some(lowest) = x.iter().copied().min_by(|a, b| a[1].total_cmp(&b[1])) else { return };
    let top = low
        .surface_positions()
        .iter()
        .filter(|p| (p[0] - lowest[0]).abs() < 0.01 && (p[2] - lowest[2]).abs() < 0.01)
        .map(|p| p[1])
        .fold(f32::NEG_INFINITY, f32::max);
    let depth = if top.is_finite() { top - lowest[1] } else { 0.0 };
    if (*frame).is_multiple_of(30) {
        println!(
            "t = {:.1} s: the lower organ carries {force:.3} N of the upper one's {weight:.3} N; the upper lies \
             {:.2} mm into it",
            *frame as f32 / 60.0,
            depth * 1e3
        );
    }
    let last = 60.min(args.frames as usize);
    window.push((force, depth));
    if window.len() > last {
        window.remove(0);
    }
    let now = std::time::Instant::now();
    let wall = times.0.map_or(f64::NAN, |t| (now - t).as_secs_f64() * 1e3);
    times.0 = Some(now);
    if *frame + last as u32 >= args.frames {
        times.1.push([stats.soft_contact_ms, stats.step_ms, stats.contact_ms + stats.cut_ms, wall]);
    }
    if window.len() < last || *frame + 1 < args.frames {
        return;
    }
    let [soft, step, other, wall] = medians(&times.1);
    if !std::mem::replace(&mut times.2, true) {
        println!(
            "cells {} + {}; medians over the last {} frames: soft contact {soft:.2} ms, steps {step:.2} ms, rapier \
         contact and cuts {other:.2} ms; soft contact {:.1}% of these three ({:.2} ms, a sum of medians), {:.1}% \
         of the time between frames' fixed updates, {wall:.2} ms",
            low.stats().cells,
            up.stats().cells,
            times.1.len(),
            100.0 * soft / (soft + step + other),
            soft + step + other,
            100.0 * soft / wall
        );
        for (name, b) in [("lower", &mut low), ("upper", &mut up)] {
            let st = b.stats().step;
            println!(
                "{name} organ: {}, its last step {} CG iterations to a relative residual of {:.1e}",
                b.preconditioner(),
                st.iterations,
                st.relative_residual
            );
        }
    }
    let mean = window.iter().map(|w| w.0).sum::<f32>() / window.len() as f32;
    let deepest = window.iter().map(|w| w.1).fold(f32::NEG_INFINITY, f32::max);
    check.0 = if (mean - weight).abs() <= 0.15 * weight && deepest <= 0.003 {
        Ok(format!("the upper organ rests: carried {mean:.3} N of {weight:.3} N, at most {:.2} mm in", deepest * 1e3))
    } else {
        Err(format!(
            "the lower organ carries {mean:.3} N of {weight:.3} N (15% allowed); the upper lies up to {:.2} mm in (3 \
             allowed)",
            deepest * 1e3
        ))
    };
}
