//! The paper's test case in a Bevy scene: a soft torus resting on its lowest nodes sags under
//! gravity while a blade on a predetermined trajectory cuts down across its tube (frames
//! 30-120), severing it; the render surface splits along the cut and is capped.
//!
//! With a display it opens a window with the panel (material and solver live, timings, CG
//! iterations, bytes uploaded, debug views; right mouse button orbits, wheel zooms, space
//! pauses). Without one, or with `--headless`, Bevy renders the same scene into an image for
//! `--frames` frames (default 180, one fixed step each), prints the timings and writes frames 60,
//! 90 and 150 as PNG into `--out` (default `target/frames`), and exits with an error if one of
//! them is blank.
//!
//! ```text
//! cargo run --release --example torus_cut                       # window, or headless without a display
//! cargo run --release --example torus_cut -- --headless --cells 8000
//! cargo run --release --example torus_cut -- --gpu             # GPU even on a software adapter
//! cargo run --release --example torus_cut -- --cpu
//! ```
//!
//! The backend is chosen as the plugin's `Backend::Auto` does: the GPU (Bevy's own render
//! device) when it is a hardware adapter, the CPU otherwise; the log says which. The same scene
//! without Bevy, for timing the core alone, is `examples/torus_cut_core.rs`.

#[path = "common/mod.rs"]
mod common;

use bevy::math::DVec3;
use bevy::prelude::*;
use bevy_efg::Material;
use bevy_efg::plugin::*;
use bevy_efg::prelude::*;
use common::*;

/// The blade's height at fixed step `k`: 0.4 m long, across the tube at x = 0.3 m, moving down
/// through it during steps 30-120 (the timing of `torus_cut_core`, whose blade runs along the
/// tube instead).
fn blade_height(k: u32) -> f32 {
    let s = (k.clamp(30, 120) - 30) as f32 / 90.0;
    0.12 - 0.26 * s
}

#[derive(Component)]
struct ScriptedBlade {
    step: u32,
}

fn main() -> AppExit {
    let args = ExampleArgs::parse(180);
    let mut settings = args.settings();
    // the plugin's default solve (to a relative residual of 1e-3, the preconditioner chosen by
    // measurement), corotational for the large rotations of the severed halves
    settings.solver = settings.solver.elastic_model(ElasticModel::Corotational);
    // the cut keeps it moving; a torus that fell asleep before the blade arrives would not cut
    settings.sleep.enabled = false;
    let cells = args.cells.unwrap_or(8_000);
    let mut app = example_app("bevy_efg: torus cut", "torus_cut", &args, vec![60, 90, 150]);
    app.add_plugins(EfgPlugins::default().with_settings(settings))
        .add_systems(
            Startup,
            move |mut commands: Commands,
                  mut meshes: ResMut<Assets<Mesh>>,
                  mut materials: ResMut<Assets<StandardMaterial>>| {
                setup(&mut commands, &mut meshes, &mut materials, cells)
            },
        )
        .add_systems(FixedUpdate, move_blade.before(EfgSystems::Tools))
        .run()
}

fn setup(commands: &mut Commands, meshes: &mut Assets<Mesh>, materials: &mut Assets<StandardMaterial>, cells: usize) {
    let orbit = Orbit { target: Vec3::new(0.25, -0.02, 0.0), radius: 0.6, yaw: 0.75, pitch: 0.45 };
    spawn_stage(commands, meshes, materials, orbit, -0.1);
    let mut torus = SoftBody::from_shape(Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 })
        .with_material(Material::soft_tissue())
        .with_cells(cells)
        .fixed_below(-0.088);
    torus.surface_segments = 160;
    commands.spawn((torus, tissue(materials, Color::srgb(0.86, 0.47, 0.45)), Transform::IDENTITY));

    // across the tube at z = 0 (x from 0.1 to 0.5 m): the stroke severs it. The tube spans x
    // 0.2-0.4 m at rest, but it sags and bulges outwards (to x = 0.48 m at the blade's depth); a
    // 0.3 m blade (to x = 0.45 m) left a 4 mm strip of the outer rim uncut, which the halves
    // stretched into a 20 cm sliver as they sagged apart.
    let blade = Blade::straight(DVec3::new(-0.2, 0.0, 0.0), DVec3::new(0.2, 0.0, 0.0)).expect("a valid blade");
    commands
        .spawn((
            CuttingTool::new(blade),
            ScriptedBlade { step: 0 },
            Transform::from_xyz(0.3, blade_height(0), 0.0),
            Visibility::default(),
        ))
        .with_children(|c| {
            // the blade's body above its cutting edge (the edge is the entity's x axis)
            c.spawn((
                Mesh3d(meshes.add(Cuboid::new(0.4, 0.25, 0.004))),
                MeshMaterial3d(materials.add(StandardMaterial {
                    base_color: Color::srgb(0.8, 0.82, 0.86),
                    metallic: 0.9,
                    perceptual_roughness: 0.25,
                    ..default()
                })),
                Transform::from_xyz(0.0, 0.125, 0.0),
            ));
        });
}

fn move_blade(mut blades: Query<(&mut ScriptedBlade, &mut Transform)>) {
    for (mut b, mut t) in &mut blades {
        b.step += 1;
        t.translation.y = blade_height(b.step);
    }
}
