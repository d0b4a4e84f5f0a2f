//! Removing a tumour: an organ (an ellipsoid from a Bevy mesh, soft tissue) lies on a rapier
//! table; a tumour ten times stiffer than the tissue around it sits in one end (the dark patch).
//! A scalpel cuts the end off through the tumour's edge (the firm, pale tumour shows in both cut
//! faces), forceps grasp the piece by the tumour, lift it away and let it fall onto the table.
//! Contact between soft bodies is on (`--no-soft-contact` turns it off): the piece touches the
//! organ it was cut from while it lies in its cavity and is lifted out. The check passes with
//! it and without, scripted on the CPU and the GPU backend and driven by hand in a window (CI's
//! real-input run).
//!
//! Window: `1` picks the scalpel, `2` the forceps; the active tool follows the mouse over the
//! table (where the cursor points at the organ's mid-height), `W`/`S` raise and lower it
//! straight up and down; hold the left button to cut (scalpel) or to grasp (forceps): point at
//! the organ's end, hold the button and `S` to cut it off; point at the tumour, lower the forceps
//! onto the table, hold the button and `W` to lift the piece. `P` plays the scripted resection;
//! right button orbits, wheel zooms, space pauses, `Esc` quits.
//! Headless (no display or `--headless`) the scripted resection runs for `--frames` frames
//! (default 400) and frames 60, 150, 300 and 390 are written as PNG into `--out`.
//!
//! ```text
//! cargo run --release --example tumor_resection
//! cargo run --release --example tumor_resection -- --headless
//! ```

#[path = "common/mod.rs"]
mod common;

use bevy::math::DVec3;
use bevy::prelude::*;
use bevy::window::PrimaryWindow;
use bevy_efg::Material;
use bevy_efg::plugin::*;
use bevy_efg::prelude::*;
use bevy_rapier3d::prelude::*;
use common::*;

/// The organ: centre and semi-axes (m).
const ORGAN_CENTER: Vec3 = Vec3::new(0.0, 0.07, 0.0);
const ORGAN_AXES: Vec3 = Vec3::new(0.16, 0.07, 0.11);
/// The tumour (world, at spawn).
const TUMOR_CENTER: Vec3 = Vec3::new(0.105, 0.095, 0.0);
const TUMOR_RADIUS: f32 = 0.028;
/// Where the script cuts (x, m): 1.5 cm short of the tumour's centre, through it.
const CUT_X: f32 = 0.09;
/// The height at which the cursor's ray places the active tool (m): the organ's mid-height.
const WORK_HEIGHT: f32 = 0.05;
/// The script's step at which the forceps let go of the lifted piece (over the table).
const RELEASE: u32 = 300;

#[derive(Component)]
struct Scalpel;

#[derive(Component)]
struct Forceps;

type ScalpelQ<'a> = (&'a mut CuttingTool, &'a mut Transform);
type ForcepsQ<'a> = (&'a mut Grasper, &'a mut Transform);

/// Which tool the mouse drives, and whether the script runs.
#[derive(Resource)]
struct Control {
    active: usize,
    script: bool,
    step: u32,
    /// Where the forceps close: just under the tissue's surface above the tumour, found when the
    /// approach starts (the organ has sagged by then).
    grasp_at: Option<Vec3>,
}

fn main() -> AppExit {
    let args = ExampleArgs::parse(400);
    let mut settings = args.settings();
    settings.sleep.enabled = false;
    // the resected piece touches the organ it was cut from (see the top)
    settings.soft_contact.enabled = args.soft_contact.unwrap_or(true);
    // the lifted piece turns: corotational elasticity keeps it from ballooning
    settings.solver = settings.solver.elastic_model(ElasticModel::Corotational);
    let cells = args.cells.unwrap_or(6_000);
    let mut app = example_app("bevy_efg: tumour resection", "tumor_resection", &args, vec![60, 150, 300, 390]);
    app.add_plugins(RapierPhysicsPlugin::<NoUserData>::default().in_fixed_schedule())
        .add_plugins(EfgPlugins::default().with_settings(settings))
        .insert_resource(Control { active: 0, script: args.headless, step: 0, grasp_at: None })
        .add_systems(
            Startup,
            move |mut commands: Commands,
                  mut meshes: ResMut<Assets<Mesh>>,
                  mut materials: ResMut<Assets<StandardMaterial>>| {
                setup(&mut commands, &mut meshes, &mut materials, cells)
            },
        )
        .add_systems(FixedUpdate, script.before(EfgSystems::Tools))
        .insert_resource(ScenarioCheck(Err("no cut yet".into())))
        .add_systems(Update, (drive_tools, report_events, judge));
    app.run()
}

fn setup(commands: &mut Commands, meshes: &mut Assets<Mesh>, materials: &mut Assets<StandardMaterial>, cells: usize) {
    let orbit = Orbit { target: Vec3::new(0.02, 0.06, 0.0), radius: 0.75, yaw: 0.5, pitch: 0.55 };
    spawn_stage(commands, meshes, materials, orbit, -0.45);

    // the table: a fixed rapier collider the organ rests on (top at y = 0)
    commands.spawn((
        RigidBody::Fixed,
        Collider::cuboid(0.35, 0.05, 0.25),
        Transform::from_xyz(0.0, -0.05, 0.0),
        Mesh3d(meshes.add(Cuboid::new(0.7, 0.1, 0.5))),
        tissue(materials, Color::srgb(0.72, 0.74, 0.76)),
    ));

    // the organ from a Bevy mesh: a unit icosphere (6,252 vertices), scaled into an ellipsoid at spawn; the
    // tumour shows as darker vertex colour
    let mut mesh = Sphere::new(1.0).mesh().ico(24).expect("icosphere");
    let colors: Vec<[f32; 4]> = match mesh.attribute(Mesh::ATTRIBUTE_POSITION) {
        Some(bevy::mesh::VertexAttributeValues::Float32x3(p)) => p
            .iter()
            .map(|&p| {
                let w = ORGAN_CENTER + Vec3::from(p) * ORGAN_AXES;
                if w.distance(TUMOR_CENTER) < TUMOR_RADIUS * 1.35 {
                    [0.42, 0.1, 0.16, 1.0]
                } else {
                    [0.86, 0.47, 0.45, 1.0]
                }
            })
            .collect(),
        _ => Vec::new(),
    };
    mesh.insert_attribute(Mesh::ATTRIBUTE_COLOR, colors);
    let tissue_material = Material::soft_tissue();
    let organ = SoftBody::from_mesh(meshes.add(mesh))
        .with_material(tissue_material)
        .with_cells(cells)
        .with_region(
            Region::Sphere { center: TUMOR_CENTER, radius: TUMOR_RADIUS },
            tissue_material.youngs_modulus * 10.0,
        )
        // inside, the tumour is firm and pale: it shows where a cut passes through it
        .with_region_color(Region::Sphere { center: TUMOR_CENTER, radius: TUMOR_RADIUS }, Color::srgb(0.93, 0.84, 0.52))
        .with_friction(0.6);
    commands.spawn((
        organ,
        MeshMaterial3d(materials.add(StandardMaterial { perceptual_roughness: 0.5, ..default() })),
        Transform::from_translation(ORGAN_CENTER).with_scale(ORGAN_AXES),
    ));

    // the scalpel: its cutting edge is the entity's z axis, 0.3 m long
    let blade = Blade::straight(DVec3::new(0.0, 0.0, -0.15), DVec3::new(0.0, 0.0, 0.15)).expect("a valid blade");
    let mut scalpel = CuttingTool::new(blade);
    scalpel.enabled = false;
    commands.spawn((scalpel, Scalpel, Transform::from_xyz(CUT_X, 0.22, 0.0), Visibility::default())).with_children(
        |c| {
            c.spawn((
                Mesh3d(meshes.add(Cuboid::new(0.003, 0.05, 0.3))),
                MeshMaterial3d(materials.add(StandardMaterial {
                    base_color: Color::srgb(0.82, 0.84, 0.88),
                    metallic: 0.9,
                    perceptual_roughness: 0.25,
                    ..default()
                })),
                Transform::from_xyz(0.0, 0.025, 0.0),
            ));
        },
    );

    // the forceps: nodes within 2 cm follow them while closed
    commands
        .spawn((Grasper::new(0.02), Forceps, Transform::from_xyz(0.2, 0.25, 0.1), Visibility::default()))
        .with_children(|c| {
            let jaw = meshes.add(Cuboid::new(0.006, 0.08, 0.012));
            let steel = materials.add(StandardMaterial {
                base_color: Color::srgb(0.6, 0.62, 0.66),
                metallic: 0.8,
                perceptual_roughness: 0.3,
                ..default()
            });
            for s in [-1.0f32, 1.0] {
                c.spawn((
                    Mesh3d(jaw.clone()),
                    MeshMaterial3d(steel.clone()),
                    Transform::from_xyz(0.012 * s, 0.045, 0.0).with_rotation(Quat::from_rotation_z(-0.15 * s)),
                ));
            }
        });
}

/// The scripted resection, one fixed step at a time: settle, cut the end off at `CUT_X`,
/// retract, grasp the tumour, lift it away, let go over the table.
fn script(
    mut control: ResMut<Control>,
    mut scalpel: Query<ScalpelQ, (With<Scalpel>, Without<Forceps>)>,
    mut forceps: Query<ForcepsQ, (With<Forceps>, Without<Scalpel>)>,
    organ: Query<&EfgBodyState>,
) {
    if !control.script {
        return;
    }
    if control.step == 150 || control.grasp_at.is_none() {
        // the highest surface point within 1.5 cm (horizontally) of the tumour's axis, now
        let top = organ
            .iter()
            .flat_map(|b| b.surface_positions().iter().map(|p| Vec3::from(*p)))
            .filter(|p| Vec2::new(p.x - TUMOR_CENTER.x, p.z - TUMOR_CENTER.z).length() < 0.015)
            .map(|p| p.y)
            .fold(f32::NEG_INFINITY, f32::max);
        if top.is_finite() {
            control.grasp_at = Some(Vec3::new(TUMOR_CENTER.x, top - 0.006, TUMOR_CENTER.z));
        }
    }
    control.step += 1;
    let k = control.step as f32;
    let ramp = |a: f32, b: f32| ((k - a) / (b - a)).clamp(0.0, 1.0);
    if let Ok((mut tool, mut t)) = scalpel.single_mut() {
        tool.enabled = (60.0..=150.0).contains(&k);
        let down = ramp(60.0, 150.0);
        let up = ramp(155.0, 180.0);
        t.translation = Vec3::new(CUT_X, 0.22 - 0.235 * down + 0.235 * up, 0.0);
    }
    if let Ok((mut g, mut t)) = forceps.single_mut() {
        let approach = ramp(150.0, 185.0);
        let top = control.grasp_at.unwrap_or(TUMOR_CENTER + Vec3::Y * 0.02);
        let start = Vec3::new(0.2, 0.25, 0.1);
        let mut p = start.lerp(top, approach);
        g.closed = k >= 190.0 && control.step < RELEASE;
        let lift = ramp(195.0, 280.0);
        p += Vec3::new(0.08, 0.1, 0.0) * lift;
        t.translation = p;
    }
}

/// Mouse and keyboard drive the active tool (when the script does not).
fn drive_tools(
    keys: Res<ButtonInput<KeyCode>>,
    buttons: Res<ButtonInput<MouseButton>>,
    time: Res<Time>,
    mut control: ResMut<Control>,
    windows: Query<&Window, With<PrimaryWindow>>,
    cameras: Query<(&Camera, &GlobalTransform)>,
    mut scalpel: Query<ScalpelQ, (With<Scalpel>, Without<Forceps>)>,
    mut forceps: Query<ForcepsQ, (With<Forceps>, Without<Scalpel>)>,
) {
    if keys.just_pressed(KeyCode::KeyP) {
        control.script = true;
        control.step = 0;
    }
    if keys.just_pressed(KeyCode::Digit1) {
        control.active = 0;
    }
    if keys.just_pressed(KeyCode::Digit2) {
        control.active = 1;
    }
    if control.script {
        return;
    }
    let (Ok(window), Ok((camera, cam_t))) = (windows.single(), cameras.single()) else { return };
    let dy =
        (keys.pressed(KeyCode::KeyW) as i32 - keys.pressed(KeyCode::KeyS) as i32) as f32 * 0.15 * time.delta_secs();
    let held = buttons.pressed(MouseButton::Left);
    // The tool goes where the cursor points at the organ's mid-height, whatever its own height:
    // lowering it with S goes straight down (a vertical cut below the point), it does not slide
    // along the view ray.
    let moved = |t: &mut Transform, lowest: f32| {
        t.translation.y = (t.translation.y + dy).clamp(lowest, 0.4);
        let Some(cursor) = window.cursor_position() else { return };
        let Ok(ray) = camera.viewport_to_world(cam_t, cursor) else { return };
        let plane = InfinitePlane3d::new(Vec3::Y);
        if let Some(d) = ray.intersect_plane(Vec3::new(0.0, WORK_HEIGHT, 0.0), plane) {
            let p = ray.get_point(d);
            t.translation.x = p.x.clamp(-0.35, 0.35);
            t.translation.z = p.z.clamp(-0.25, 0.25);
        }
    };
    if control.active == 0 {
        if let Ok((mut tool, mut t)) = scalpel.single_mut() {
            // the blade may go just below the table top, to cut through the bottom
            moved(&mut t, -0.02);
            tool.enabled = held;
        }
    } else if let Ok((mut g, mut t)) = forceps.single_mut() {
        // the forceps stop on the table top
        moved(&mut t, 0.005);
        g.closed = held;
    }
}

fn report_events(
    mut ready: MessageReader<BodyReady>,
    mut failed: MessageReader<BodySpawnFailed>,
    mut cuts: MessageReader<BodyCut>,
    mut separated: MessageReader<FragmentSeparated>,
    forceps: Query<&Grasper, With<Forceps>>,
    mut holding: Local<usize>,
) {
    for r in ready.read() {
        println!("organ ready: {} cells (h = {:.1} mm) on {:?}", r.cells, r.cell_size * 1e3, r.backend);
    }
    for f in failed.read() {
        eprintln!("organ refused: {}", f.error);
    }
    for c in cuts.read() {
        if c.pieces > 1 {
            println!("cut: {} triangles added, {} pieces", c.triangles_added, c.pieces);
        }
    }
    for s in separated.read() {
        println!("a piece came off: {:.1} g, {} nodes", s.mass * 1e3, s.nodes);
    }
    if let Ok(g) = forceps.single()
        && g.held_nodes() != *holding
    {
        *holding = g.held_nodes();
        println!("forceps hold {} nodes", *holding);
    }
}

/// What the scripted run measures after letting go of the piece: the released vertices (those
/// the forceps held), their mean height at the release and in the frames since, and the lowest
/// surface point since (m).
struct Released {
    vertices: Vec<usize>,
    height: Vec<f32>,
    lowest: f32,
}

/// The most a surface edge may stretch over its rest length ([`EfgBodyState::max_edge_stretch`]):
/// tissue pulled by forceps stretches 2-3x; the lifted piece's bottom caught on the table
/// stretched 9x.
const MAX_STRETCH: f32 = 4.0;

/// The scripted run's step after which the scalpel has left the organ.
const STROKE_END: u32 = 160;

/// How long the scripted run gives the released piece to fall and come to rest (steps).
const SETTLE: u32 = 80;

/// The scenario's verdict (`--check`): the organ was cut into pieces and the forceps lifted the
/// tissue they hold by at least 1 cm: the mean height of the surface vertices within the grasp
/// radius when the forceps closed, against their height then (the tissue's own positions, not
/// the tool's). The scripted run goes on: from the end of its stroke no edge of the surface
/// stretches more than [`MAX_STRETCH`] times its rest length, and [`SETTLE`] steps after
/// letting go over the table, the piece fell (the released vertices' mean height dropped by at
/// least 2 cm) and rests on the table: no surface point ever more than 5 mm below the table's
/// top (the contact's projection band; a piece falling through it would be tens of mm below),
/// the released vertices' mean height moving less than 1 mm over the last 10 frames.
#[allow(clippy::too_many_arguments)]
fn judge(
    control: Res<Control>,
    forceps: Query<(&Grasper, &GlobalTransform), With<Forceps>>,
    mut organ: Query<&mut EfgBodyState>,
    mut check: ResMut<ScenarioCheck>,
    mut stretch: Local<(f32, u32)>,
    mut grasped: Local<Option<(Vec<usize>, f32, usize)>>,
    mut best_rise: Local<f32>,
    mut most_pieces: Local<usize>,
    mut released: Local<Option<Released>>,
) {
    let Ok(mut body) = organ.single_mut() else { return };
    // from the end of the stroke on (the grasp, the lift, the fall)
    if control.script && control.step >= STROKE_END {
        let now = body.max_edge_stretch();
        if now > stretch.0 {
            *stretch = (now, control.step);
        }
    }
    let x = body.surface_positions();
    *most_pieces = (*most_pieces).max(body.stats().pieces);
    let mean_y = |vs: &[usize]| vs.iter().filter_map(|&v| x.get(v)).map(|p| p[1]).sum::<f32>() / vs.len().max(1) as f32;
    if let Ok((g, t)) = forceps.single() {
        // a cut renumbers the surface: start the measurement again
        if grasped.as_ref().is_some_and(|gr| gr.2 != x.len()) {
            *grasped = None;
        }
        match (&*grasped, g.held_nodes() > 0) {
            (None, true) => {
                let at = t.translation();
                let vs: Vec<usize> = (0..x.len()).filter(|&v| Vec3::from(x[v]).distance(at) < g.radius * 1.5).collect();
                if !vs.is_empty() {
                    let y0 = mean_y(&vs);
                    *grasped = Some((vs, y0, x.len()));
                }
            }
            (Some((vs, y0, _)), true) => *best_rise = best_rise.max(mean_y(vs) - y0),
            (Some((vs, _, _)), false) => {
                if *best_rise >= 0.01 && released.is_none() {
                    *released = Some(Released { vertices: vs.clone(), height: Vec::new(), lowest: f32::INFINITY });
                }
                *grasped = None;
            }
            (None, false) => {}
        }
    }
    if let Some(r) = released.as_mut() {
        r.height.push(mean_y(&r.vertices));
        r.lowest = x.iter().map(|p| p[1]).fold(r.lowest, f32::min);
    }
    let (pieces, rise) = (*most_pieces, *best_rise);
    let mut lifted = format!("cut into {pieces} pieces, the grasped tissue lifted {:.1} cm", rise * 100.0);
    if control.script && control.step >= STROKE_END {
        lifted += &format!(", the surface stretched {:.1}x at most after the stroke (step {})", stretch.0, stretch.1);
    }
    check.0 = if pieces < 2 || rise < 0.01 || stretch.0 > MAX_STRETCH {
        Err(format!("{lifted} (2 pieces, 1 cm and {MAX_STRETCH}x at most wanted)"))
    } else if !control.script || control.step < RELEASE + SETTLE {
        Ok(lifted)
    } else {
        match released.as_ref() {
            None => Err(format!("{lifted}, but the forceps never let go")),
            Some(r) => {
                let first = r.height.first().copied().unwrap_or(f32::NAN);
                let last = r.height.last().copied().unwrap_or(f32::NAN);
                let tail = &r.height[r.height.len().saturating_sub(11)..];
                let drift = tail.iter().fold(0.0f32, |m, &y| m.max((y - last).abs()));
                let what = format!(
                    "{lifted}; let go, it fell {:.1} cm, lowest surface point {:+.1} mm against the table's top, \
                     {:.2} mm of motion over the last 10 frames",
                    (first - last) * 100.0,
                    r.lowest * 1e3,
                    drift * 1e3
                );
                if first - last >= 0.02 && r.lowest >= -0.005 && drift < 0.001 {
                    Ok(what)
                } else {
                    Err(format!("{what} (a fall of 2 cm, nothing below -5 mm, under 1 mm of motion wanted)"))
                }
            }
        }
    };
}
