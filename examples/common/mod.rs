//! What the Bevy examples share: a windowed or a headless app (headless where there is no
//! display, or with `--headless`: Bevy renders into an image on whatever adapter it finds, Mesa's
//! software Vulkan in CI, and a few frames are written as PNG), an orbit camera, light and floor,
//! timings printed every half second and a summary at the end.

#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;

use bevy::app::{AppExit, ScheduleRunnerPlugin};
use bevy::diagnostic::FrameCount;
use bevy::input::mouse::{AccumulatedMouseMotion, AccumulatedMouseScroll};
use bevy::prelude::*;
use bevy::render::RenderPlugin;
use bevy::time::TimeUpdateStrategy;
use bevy::window::ExitCondition;
use bevy::winit::WinitPlugin;
use bevy_efg::plugin::*;

/// Command-line options every example takes.
#[derive(Debug, Clone, Resource)]
pub struct ExampleArgs {
    /// No window: render to PNG frames.
    pub headless: bool,
    /// Frames to run headless.
    pub frames: u32,
    /// Where the PNG frames go.
    pub out: PathBuf,
    /// Force the CPU backend.
    pub cpu: bool,
    /// Use the GPU even if it is a software adapter.
    pub gpu: bool,
    /// Cells per body (approximately), if given.
    pub cells: Option<usize>,
    /// Headless image size (`--size 1280x720`).
    pub size: UVec2,
}

fn arg<T: std::str::FromStr>(a: &[String], name: &str) -> Option<T> {
    a.iter().position(|x| x == name).and_then(|i| a.get(i + 1)).and_then(|v| v.parse().ok())
}

impl ExampleArgs {
    /// Parses `--headless --frames N --out DIR --cpu --gpu --cells N --size WxH`.
    pub fn parse(default_frames: u32) -> Self {
        let a: Vec<String> = std::env::args().collect();
        let display = std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some();
        Self {
            headless: a.iter().any(|x| x == "--headless") || !display,
            frames: arg(&a, "--frames").unwrap_or(default_frames),
            out: arg::<String>(&a, "--out").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("target/frames")),
            cpu: a.iter().any(|x| x == "--cpu"),
            gpu: a.iter().any(|x| x == "--gpu"),
            cells: arg(&a, "--cells"),
            size: arg::<String>(&a, "--size")
                .and_then(|s| {
                    let (w, h) = s.split_once('x')?;
                    Some(UVec2::new(w.parse().ok()?, h.parse().ok()?))
                })
                .unwrap_or(UVec2::new(1280, 720)),
        }
    }

    /// The simulation settings these options ask for.
    pub fn settings(&self) -> EfgSettings {
        EfgSettings {
            backend: if self.cpu {
                Backend::Cpu
            } else if self.gpu {
                Backend::Gpu
            } else {
                Backend::Auto
            },
            allow_software_gpu: self.gpu,
            ..Default::default()
        }
    }
}

/// A camera that orbits its target with the right mouse button and zooms with the wheel.
#[derive(Component, Debug, Clone, Copy)]
pub struct Orbit {
    /// What it looks at.
    pub target: Vec3,
    /// Distance.
    pub radius: f32,
    /// Around y (rad).
    pub yaw: f32,
    /// Above the horizon (rad).
    pub pitch: f32,
}

/// The frames a headless run writes, and what it measured.
#[derive(Resource, Debug, Default)]
struct Summary {
    frames: u32,
    steps: u32,
    step_ms: f64,
    cut_ms: f64,
    contact_ms: f64,
    writeback_ms: f64,
    iterations: usize,
    worst_step_ms: f64,
    uploaded: u64,
}

/// A Bevy app for an example: a window with the panel, or headless rendering `args.frames`
/// frames and writing those in `capture` as `{prefix}_NNNN.png`. Exits non-zero if a written
/// frame is blank.
pub fn example_app(title: &str, prefix: &str, args: &ExampleArgs, capture: Vec<u32>) -> App {
    let mut app = App::new();
    if args.headless {
        let frames: Vec<u32> = capture.into_iter().filter(|&f| f <= args.frames).collect();
        app.add_plugins(
            DefaultPlugins
                .set(WindowPlugin { primary_window: None, exit_condition: ExitCondition::DontExit, ..default() })
                .set(RenderPlugin { synchronous_pipeline_compilation: true, ..default() })
                .disable::<WinitPlugin>(),
        )
        .add_plugins(ScheduleRunnerPlugin::run_loop(Duration::ZERO))
        // one fixed step per frame, whatever the frame costs
        .insert_resource(TimeUpdateStrategy::ManualDuration(Duration::from_nanos(1_000_000_000 / 60)))
        .add_plugins(FrameCapture {
            size: args.size,
            frames,
            dir: args.out.clone(),
            prefix: prefix.to_string(),
            exit_when_done: false,
        })
        .add_systems(Last, finish_headless);
    } else {
        app.add_plugins(DefaultPlugins.set(WindowPlugin {
            primary_window: Some(Window {
                title: title.to_string(),
                resolution: (1280u32, 720u32).into(),
                ..default()
            }),
            ..default()
        }));
    }
    app.insert_resource(Time::<Fixed>::from_hz(60.0))
        .insert_resource(args.clone())
        .insert_resource(ClearColor(Color::srgb(0.09, 0.1, 0.12)))
        .init_resource::<Summary>()
        .add_systems(Update, (orbit, pause_key))
        .add_systems(PostUpdate, report.after(EfgSystems::Writeback));
    app
}

/// Light, a floor at height `floor_y`, and an orbiting camera (the one headless frames capture).
pub fn spawn_stage(
    commands: &mut Commands,
    meshes: &mut Assets<Mesh>,
    materials: &mut Assets<StandardMaterial>,
    orbit: Orbit,
    floor_y: f32,
) {
    commands.spawn((
        DirectionalLight { illuminance: 9_000.0, shadow_maps_enabled: true, ..default() },
        Transform::from_xyz(0.6, 1.6, 0.9).looking_at(Vec3::ZERO, Vec3::Y),
    ));
    commands.insert_resource(GlobalAmbientLight { brightness: 400.0, ..default() });
    commands.spawn((
        Mesh3d(meshes.add(Plane3d::default().mesh().size(3.0, 3.0))),
        MeshMaterial3d(materials.add(StandardMaterial {
            base_color: Color::srgb(0.32, 0.34, 0.38),
            perceptual_roughness: 0.9,
            ..default()
        })),
        Transform::from_xyz(0.0, floor_y, 0.0),
    ));
    let mut t = Transform::default();
    place(&orbit, &mut t);
    commands.spawn((Camera3d::default(), t, orbit, CaptureCamera));
}

/// Soft tissue pink.
pub fn tissue(materials: &mut Assets<StandardMaterial>, color: Color) -> MeshMaterial3d<StandardMaterial> {
    MeshMaterial3d(materials.add(StandardMaterial { base_color: color, perceptual_roughness: 0.55, ..default() }))
}

fn place(o: &Orbit, t: &mut Transform) {
    let dir = Vec3::new(o.yaw.sin() * o.pitch.cos(), o.pitch.sin(), o.yaw.cos() * o.pitch.cos());
    *t = Transform::from_translation(o.target + dir * o.radius).looking_at(o.target, Vec3::Y);
}

fn orbit(
    buttons: Res<ButtonInput<MouseButton>>,
    motion: Res<AccumulatedMouseMotion>,
    scroll: Res<AccumulatedMouseScroll>,
    mut cams: Query<(&mut Orbit, &mut Transform)>,
) {
    for (mut o, mut t) in &mut cams {
        if buttons.pressed(MouseButton::Right) {
            o.yaw -= motion.delta.x * 0.005;
            o.pitch = (o.pitch + motion.delta.y * 0.005).clamp(-1.4, 1.4);
        }
        if scroll.delta.y != 0.0 {
            o.radius = (o.radius * (1.0 - 0.1 * scroll.delta.y.signum())).clamp(0.1, 10.0);
        }
        place(&o, &mut t);
    }
}

fn pause_key(keys: Res<ButtonInput<KeyCode>>, mut settings: ResMut<EfgSettings>) {
    if keys.just_pressed(KeyCode::Space) {
        settings.paused = !settings.paused;
    }
}

fn report(
    frame: Res<FrameCount>,
    stats: Res<EfgFrameStats>,
    bodies: Query<&EfgBodyState>,
    mut summary: ResMut<Summary>,
    mut last_step: Local<f64>,
) {
    summary.frames += 1;
    // a frame without a fixed step leaves the last step's figures in place
    if stats.bodies > 0 && stats.step_ms != *last_step {
        *last_step = stats.step_ms;
        summary.steps += 1;
        summary.step_ms += stats.step_ms;
        summary.cut_ms += stats.cut_ms;
        summary.contact_ms += stats.contact_ms;
        summary.worst_step_ms = summary.worst_step_ms.max(stats.step_ms);
        summary.iterations += stats.iterations;
        summary.uploaded += stats.uploaded_bytes;
    }
    let wb: f64 = bodies.iter().map(|b| b.stats().writeback_ms + b.stats().surface_ms).sum();
    summary.writeback_ms += wb;
    if frame.0.is_multiple_of(30) && frame.0 > 0 {
        let pieces: usize = bodies.iter().map(|b| b.stats().pieces).sum();
        println!(
            "frame {:4}: step {:.2} ms ({} CG it), cut {:.2} ms, contact {:.2} ms, surface + writeback {:.2} ms, {} B up; {} bodies, {} piece(s)",
            frame.0,
            stats.step_ms,
            stats.iterations,
            stats.cut_ms,
            stats.contact_ms,
            wb,
            stats.uploaded_bytes,
            stats.bodies,
            pieces
        );
    }
}

fn finish_headless(
    frame: Res<FrameCount>,
    args: Res<ExampleArgs>,
    capture: Res<FrameCapture>,
    captured: Res<CapturedFrames>,
    summary: Res<Summary>,
    gpu: Res<EfgGpu>,
    bodies: Query<&EfgBodyState>,
    mut exit: MessageWriter<AppExit>,
) {
    let all = captured.frames.len() >= capture.frames.len();
    let over = frame.0 >= args.frames && (all || frame.0 > args.frames + 120);
    if !over {
        return;
    }
    let s = &*summary;
    let n = s.steps.max(1) as f64;
    println!(
        "{} frames, {} steps: mean step {:.2} ms (worst {:.2}), cut {:.2} ms, contact {:.2} ms, surface + writeback {:.2} ms per frame, {:.1} CG iterations; {} B uploaded",
        s.frames,
        s.steps,
        s.step_ms / n,
        s.worst_step_ms,
        s.cut_ms / n,
        s.contact_ms / n,
        s.writeback_ms / s.frames.max(1) as f64,
        s.iterations as f64 / n,
        s.uploaded
    );
    for b in &bodies {
        let st = b.stats();
        println!(
            "body: {:?}, {} cells, {} nodes, {} vertices, {} piece(s) (GPU: {})",
            b.backend(),
            st.cells,
            st.nodes,
            st.vertices,
            st.pieces,
            gpu.note
        );
    }
    let blank: Vec<u32> =
        captured.frames.iter().filter(|f| f.is_blank() || f.path.is_none()).map(|f| f.frame).collect();
    for f in &captured.frames {
        println!(
            "frame {} -> {}: luminance mean {:.1}, stddev {:.1}, {:.1}% of pixels differ from the background",
            f.frame,
            f.path.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "(not written)".into()),
            f.mean,
            f.stddev,
            f.covered * 100.0
        );
    }
    if !all || !blank.is_empty() {
        eprintln!(
            "error: {} of {} frames arrived; blank or unwritten: {blank:?}",
            captured.frames.len(),
            capture.frames.len()
        );
        exit.write(AppExit::error());
    } else {
        exit.write(AppExit::Success);
    }
}
