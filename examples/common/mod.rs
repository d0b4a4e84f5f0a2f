//! What the Bevy examples share: a windowed or a headless app (headless where there is no
//! display, or with `--headless`: Bevy renders into an image on whatever adapter it finds, Mesa's
//! software Vulkan in CI, and a few frames are written as PNG), an orbit camera, light and floor,
//! timings printed every half second and a summary at the end.
//!
//! Where nothing can render (no graphics adapter at all, or the renderer fails on the one
//! there is: the plugin's `tolerant_render_errors`), the simulation still runs, prints its timings and says in one line why there are
//! no frames and what to install; `--require-frames` (CI) makes that an error. A frame that was
//! written and is blank always is.
//!
//! Windowed, `Esc` quits; `--seconds S` quits after S seconds; `--screenshot` saves the window
//! (through Bevy's screenshot API) as `{out}/{prefix}_window.png` when quitting and fails on a
//! blank one; `--check` fails unless the example's own scenario check passed (the resection:
//! a cut and a piece lifted).

#![allow(dead_code)]

use std::path::PathBuf;
use std::time::Duration;

use bevy::app::{AppExit, ScheduleRunnerPlugin};
use bevy::diagnostic::FrameCount;
use bevy::input::mouse::AccumulatedMouseScroll;
use bevy::log::LogPlugin;
use bevy::prelude::*;
use bevy::render::RenderPlugin;
use bevy::render::settings::{RenderCreation, WgpuSettings};
use bevy::render::view::screenshot::{Screenshot, ScreenshotCaptured};
use bevy::time::TimeUpdateStrategy;
use bevy::window::{ExitCondition, PrimaryWindow};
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
    /// Windowed: quit after this many seconds.
    pub seconds: Option<f32>,
    /// Windowed: save a screenshot of the window when quitting; fail if it is blank.
    pub screenshot: bool,
    /// Fail when no frames could be rendered (instead of simulating without them).
    pub require_frames: bool,
    /// Fail unless the example's scenario check ([`ScenarioCheck`]) passed at the end.
    pub check: bool,
    /// GPU bodies map their surface on the CPU and Bevy uploads it (the path before the
    /// device wrote the vertex buffers; for comparison).
    pub cpu_surface: bool,
    /// `--soft-contact` / `--no-soft-contact`: contact between soft bodies (pieces of one body
    /// against each other included) on or off; `None`: the example's own default.
    pub soft_contact: Option<bool>,
    /// `--spread-tool-motion` / `--no-spread-tool-motion`: a slow frame's tool motion spread
    /// over its fixed steps ([`EfgSettings::spread_tool_motion`]); `None`: the plugin's default.
    pub spread_tool_motion: Option<bool>,
}

fn arg<T: std::str::FromStr>(a: &[String], name: &str) -> Option<T> {
    a.iter().position(|x| x == name).and_then(|i| a.get(i + 1)).and_then(|v| v.parse().ok())
}

impl ExampleArgs {
    /// Parses `--headless --frames N --out DIR --cpu --gpu --cells N --size WxH --cpu-surface
    /// --[no-]soft-contact --[no-]spread-tool-motion`.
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
            seconds: arg(&a, "--seconds"),
            screenshot: a.iter().any(|x| x == "--screenshot"),
            require_frames: a.iter().any(|x| x == "--require-frames"),
            check: a.iter().any(|x| x == "--check"),
            cpu_surface: a.iter().any(|x| x == "--cpu-surface"),
            soft_contact: if a.iter().any(|x| x == "--no-soft-contact") {
                Some(false)
            } else {
                a.iter().any(|x| x == "--soft-contact").then_some(true)
            },
            spread_tool_motion: if a.iter().any(|x| x == "--no-spread-tool-motion") {
                Some(false)
            } else {
                a.iter().any(|x| x == "--spread-tool-motion").then_some(true)
            },
        }
    }

    /// The simulation settings these options ask for.
    pub fn settings(&self) -> EfgSettings {
        let mut settings = EfgSettings {
            backend: if self.cpu {
                Backend::Cpu
            } else if self.gpu {
                Backend::Gpu
            } else {
                Backend::Auto
            },
            allow_software_gpu: self.gpu,
            surface_on_device: !self.cpu_surface,
            ..Default::default()
        };
        if let Some(on) = self.soft_contact {
            settings.soft_contact.enabled = on;
        }
        if let Some(on) = self.spread_tool_motion {
            settings.spread_tool_motion = on;
        }
        settings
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

/// An example's own verdict on what happened (a resource it keeps up to date): `Ok` with what
/// passed, `Err` with what did not. `--check` fails the run on `Err`.
#[derive(Resource, Debug, Clone)]
pub struct ScenarioCheck(pub Result<String, String>);

/// What to install to render, for the one line printed when nothing can.
const INSTALL_HINT: &str = "to render, install a Vulkan driver (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers`; \
     any GPU driver with Vulkan, Metal or DX12 will do)";

/// Log filter of the examples: Bevy's default, without the driver chatter a software adapter
/// produces on every start (GL shader translation dumps, loader messages, the "software
/// rendering is slow" note, render-feature notes). Render errors are not lost: the examples'
/// own error handler reports the ones that matter (and `RUST_LOG` overrides all of this).
const LOG_FILTER: &str = "wgpu=off,wgpu_hal=off,wgpu_core=off,naga=off,bevy_render::error_handler=off,\
     bevy_render=warn,bevy_render::renderer=error,bevy_pbr=warn,bevy_egui=error,bevy_winit=warn,winit=error,\
     offset_allocator=error";

/// The adapter Bevy will render with, or why there is none (probed before the app is built:
/// Bevy panics without one).
pub fn probe_renderer() -> Result<String, String> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        force_fallback_adapter: false,
        compatible_surface: None,
    }))
    .map_err(|e| {
        // wgpu lists every backend it did not try; keep what it found wrong
        let e = e.to_string();
        let said: Vec<&str> =
            e.split("; ").flat_map(|p| p.split(", ")).filter(|p| !p.contains("not requested")).collect();
        format!("no graphics adapter ({})", said.join("; "))
    })?;
    let i = adapter.get_info();
    Ok(format!("{} ({:?}, {:?})", i.name, i.backend, i.device_type))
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
    /// Wall time between consecutive frames (ms): the whole frame, the renderer's share included.
    frame_wall_ms: Vec<f64>,
    /// Mesh bytes the writeback handed Bevy to upload.
    mesh_upload: u64,
    /// Contact between soft bodies per step (ms), where it is on.
    soft_contact_ms: Vec<f64>,
    /// Body steps whose CG stopped short of the relative tolerance, and the worst residual.
    short_steps: usize,
    body_steps: usize,
    worst_residual: f64,
}

/// A Bevy app for an example: a window with the panel, or headless rendering `args.frames`
/// frames and writing those in `capture` as `{prefix}_NNNN.png`. Exits non-zero if a written
/// frame is blank.
pub fn example_app(title: &str, prefix: &str, args: &ExampleArgs, capture: Vec<u32>) -> App {
    let mut app = App::new();
    let renderer = probe_renderer();
    // without a device, Bevy's render plugins each say that they have nothing to do
    let quiet = if renderer.is_err() {
        ",bevy_render=error,bevy_render::extract_resource=off,bevy_gizmos_render=error"
    } else {
        ""
    };
    let log = LogPlugin { filter: format!("{LOG_FILTER}{quiet}"), ..default() };
    let headless = args.headless || renderer.is_err();
    match &renderer {
        Ok(adapter) if headless => println!(
            "{title}: rendering headless on {adapter}; frames {:?} go to {}",
            capture.iter().filter(|&&f| f <= args.frames).collect::<Vec<_>>(),
            args.out.display()
        ),
        Ok(adapter) => println!("{title}: a window, rendering on {adapter}"),
        Err(why) => println!("{title}: {why}: the simulation runs without frames; {INSTALL_HINT}"),
    }
    if headless {
        let frames: Vec<u32> = capture.into_iter().filter(|&f| f <= args.frames).collect();
        let render = match &renderer {
            Ok(_) => RenderPlugin { synchronous_pipeline_compilation: true, ..default() },
            // Bevy's plugins stay (meshes, materials, cameras exist), but no device is opened
            Err(_) => RenderPlugin {
                render_creation: RenderCreation::from(WgpuSettings { backends: None, ..default() }),
                ..default()
            },
        };
        app.add_plugins(
            DefaultPlugins
                .set(WindowPlugin { primary_window: None, exit_condition: ExitCondition::DontExit, ..default() })
                .set(render)
                .set(log)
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
        if let Err(why) = &renderer {
            app.insert_resource(RenderStopped(why.clone()));
        }
    } else {
        app.add_plugins(
            DefaultPlugins
                .set(WindowPlugin {
                    primary_window: Some(Window {
                        title: title.to_string(),
                        resolution: (1280u32, 720u32).into(),
                        ..default()
                    }),
                    ..default()
                })
                .set(log),
        )
        .insert_resource(WindowRun { prefix: prefix.to_string(), ..default() })
        .add_systems(Last, finish_windowed);
    }
    app.insert_resource(tolerant_render_errors())
        .insert_resource(Time::<Fixed>::from_hz(60.0))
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

/// Right button orbits, by the cursor's movement in the window (window events, so it works
/// wherever the cursor does: remote desktops, touchpads, X servers without raw input), wheel
/// zooms.
fn orbit(
    buttons: Res<ButtonInput<MouseButton>>,
    scroll: Res<AccumulatedMouseScroll>,
    windows: Query<&Window, With<PrimaryWindow>>,
    mut last_cursor: Local<Option<Vec2>>,
    mut cams: Query<(&mut Orbit, &mut Transform)>,
) {
    let cursor = windows.single().ok().and_then(|w| w.cursor_position());
    let delta = match (cursor, *last_cursor) {
        (Some(c), Some(l)) => c - l,
        _ => Vec2::ZERO,
    };
    *last_cursor = cursor;
    for (mut o, mut t) in &mut cams {
        if buttons.pressed(MouseButton::Right) {
            o.yaw -= delta.x * 0.005;
            o.pitch = (o.pitch + delta.y * 0.005).clamp(-1.4, 1.4);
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

#[allow(clippy::too_many_arguments)]
fn report(
    frame: Res<FrameCount>,
    stats: Res<EfgFrameStats>,
    settings: Res<EfgSettings>,
    bodies: Query<&EfgBodyState>,
    mut summary: ResMut<Summary>,
    mut last_step: Local<f64>,
    mut last_frame: Local<Option<std::time::Instant>>,
) {
    summary.frames += 1;
    let now = std::time::Instant::now();
    if let Some(t) = last_frame.replace(now) {
        summary.frame_wall_ms.push((now - t).as_secs_f64() * 1e3);
    }
    // a frame without a fixed step leaves the last step's figures in place
    if stats.bodies > 0 && stats.step_ms != *last_step {
        *last_step = stats.step_ms;
        summary.steps += 1;
        summary.step_ms += stats.step_ms;
        summary.cut_ms += stats.cut_ms;
        summary.contact_ms += stats.contact_ms;
        if stats.soft_contact_ms > 0.0 {
            summary.soft_contact_ms.push(stats.soft_contact_ms);
        }
        summary.worst_step_ms = summary.worst_step_ms.max(stats.step_ms);
        summary.iterations += stats.iterations;
        summary.uploaded += stats.uploaded_bytes;
        let tolerance = settings.solver.relative_tolerance;
        for b in &bodies {
            let r = b.stats().step.relative_residual;
            summary.body_steps += 1;
            if tolerance > 0.0 && r > tolerance {
                summary.short_steps += 1;
            }
            if r.is_finite() {
                summary.worst_residual = summary.worst_residual.max(r);
            } else {
                summary.worst_residual = f64::INFINITY;
            }
        }
    }
    let wb: f64 = bodies.iter().map(|b| b.stats().writeback_ms + b.stats().surface_ms).sum();
    summary.writeback_ms += wb;
    summary.mesh_upload += bodies.iter().map(|b| b.stats().mesh_upload_bytes).sum::<u64>();
    if frame.0.is_multiple_of(30) && frame.0 > 0 {
        let pieces: usize = bodies.iter().map(|b| b.stats().pieces).sum();
        println!(
            "frame {:4}: step {:.2} ms ({} CG it), cut {:.2} ms, contact {:.2} ms, soft contact {:.2} ms, surface + writeback {:.2} ms, {} B up, {} B of mesh to Bevy; {} bodies, {} piece(s)",
            frame.0,
            stats.step_ms,
            stats.iterations,
            stats.cut_ms,
            stats.contact_ms,
            stats.soft_contact_ms,
            wb,
            stats.uploaded_bytes,
            bodies.iter().map(|b| b.stats().mesh_upload_bytes).sum::<u64>(),
            stats.bodies,
            pieces
        );
    }
}

/// The timings of the run and the bodies, printed at the end.
fn print_summary(s: &Summary, bodies: &Query<&EfgBodyState>, gpu: &EfgGpu) {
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
    println!(
        "steps short of the CG tolerance: {} of {} body steps (worst relative residual {:.1e})",
        s.short_steps, s.body_steps, s.worst_residual
    );
    if !s.soft_contact_ms.is_empty() {
        let mut soft = s.soft_contact_ms.clone();
        soft.sort_by(f64::total_cmp);
        println!(
            "soft contact: median {:.2} ms a step (p90 {:.2}, worst {:.2}) over {} steps",
            soft[soft.len() / 2],
            soft[soft.len() * 9 / 10],
            soft[soft.len() - 1],
            soft.len()
        );
    }
    let mut wall = s.frame_wall_ms.clone();
    wall.sort_by(f64::total_cmp);
    if !wall.is_empty() {
        println!(
            "frame wall time: median {:.2} ms (p90 {:.2}) over {} frames; mesh data handed to Bevy to upload: {} B ({} B a frame)",
            wall[wall.len() / 2],
            wall[wall.len() * 9 / 10],
            wall.len(),
            s.mesh_upload,
            s.mesh_upload / s.frames.max(1) as u64
        );
    }
    for b in bodies {
        let st = b.stats();
        println!(
            "body: {:?}, {} cells, {} nodes, {} vertices, {} piece(s), {} render triangles across two pieces not drawn, a surface vertex moved at most {:.1} mm in a step (GPU: {})",
            b.backend(),
            st.cells,
            st.nodes,
            st.vertices,
            st.pieces,
            st.straddling_triangles,
            st.largest_vertex_step * 1e3,
            gpu.note
        );
    }
}

/// `--check`: the scenario's verdict, printed; whether it passed (true without `--check`).
fn scenario_passed(args: &ExampleArgs, check: Option<&ScenarioCheck>) -> bool {
    match check.map(|c| &c.0) {
        Some(Ok(what)) => {
            println!("check passed: {what}");
            true
        }
        Some(Err(what)) => {
            println!("check {}: {what}", if args.check { "FAILED" } else { "not met" });
            !args.check
        }
        None if args.check => {
            println!("check FAILED: this example has no scenario check");
            false
        }
        None => true,
    }
}

fn finish_headless(
    frame: Res<FrameCount>,
    args: Res<ExampleArgs>,
    capture: Res<FrameCapture>,
    captured: Res<CapturedFrames>,
    summary: Res<Summary>,
    gpu: Res<EfgGpu>,
    no_frames: Option<Res<RenderStopped>>,
    check: Option<Res<ScenarioCheck>>,
    bodies: Query<&EfgBodyState>,
    mut exit: MessageWriter<AppExit>,
) {
    let all = captured.frames.len() >= capture.frames.len();
    let over = frame.0 >= args.frames && (all || no_frames.is_some() || frame.0 > args.frames + 120);
    if !over {
        return;
    }
    print_summary(&summary, &bodies, &gpu);
    let passed = scenario_passed(&args, check.as_deref());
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
    if let Some(why) = no_frames.filter(|_| captured.frames.is_empty()) {
        println!("no frames: {}; {INSTALL_HINT}", why.0);
        let code = if args.require_frames || !passed { AppExit::error() } else { AppExit::Success };
        exit.write(code);
        return;
    }
    let ok = all && blank.is_empty() && passed;
    if !all || !blank.is_empty() {
        eprintln!(
            "error: {} of {} frames arrived; blank or unwritten: {blank:?}",
            captured.frames.len(),
            capture.frames.len()
        );
    }
    // The verdict is final and every frame is written: end the process here. Tearing down the
    // renderer afterwards once aborted a finished, passing run on Mesa's GL llvmpipe ("double
    // free or corruption" after the last frame was written; seen in CI, 2026-12-15), which would
    // turn the verdict into a crash.
    use std::io::Write;
    let _ = std::io::stdout().flush();
    let _ = std::io::stderr().flush();
    std::process::exit(if ok { 0 } else { 1 });
}

/// A windowed run's end: `Esc` or `--seconds` asks to quit; with `--screenshot` the window is
/// captured first.
#[derive(Resource, Debug, Default)]
struct WindowRun {
    prefix: String,
    quitting: bool,
    requested: bool,
    shot: Option<FrameStats>,
    waited: u32,
}

fn finish_windowed(
    keys: Res<ButtonInput<KeyCode>>,
    time: Res<Time<Real>>,
    args: Res<ExampleArgs>,
    summary: Res<Summary>,
    gpu: Res<EfgGpu>,
    frame: Res<FrameCount>,
    no_frames: Option<Res<RenderStopped>>,
    check: Option<Res<ScenarioCheck>>,
    bodies: Query<&EfgBodyState>,
    mut run: ResMut<WindowRun>,
    mut commands: Commands,
    mut exit: MessageWriter<AppExit>,
) {
    if keys.just_pressed(KeyCode::Escape) || args.seconds.is_some_and(|s| time.elapsed_secs() >= s) {
        run.quitting = true;
    }
    if !run.quitting {
        return;
    }
    if args.screenshot && run.shot.is_none() && no_frames.is_none() {
        if !run.requested {
            run.requested = true;
            let path = args.out.join(format!("{}_window.png", run.prefix));
            if let Err(e) = std::fs::create_dir_all(&args.out) {
                eprintln!("cannot create {}: {e}", args.out.display());
            }
            let f = frame.0;
            commands.spawn(Screenshot::primary_window()).observe(
                move |shot: On<ScreenshotCaptured>, mut run: ResMut<WindowRun>| {
                    run.shot = Some(measure_and_save(&shot.image, f, &path));
                },
            );
        }
        // the screenshot arrives a few frames later; give up after 300
        run.waited += 1;
        if run.waited < 300 {
            return;
        }
    }
    print_summary(&summary, &bodies, &gpu);
    let mut ok = scenario_passed(&args, check.as_deref());
    if let Some(why) = &no_frames {
        println!("no frames: {}; {INSTALL_HINT}", why.0);
        ok &= !args.require_frames && !args.screenshot;
    }
    if args.screenshot && no_frames.is_none() {
        match &run.shot {
            Some(f) => {
                println!(
                    "window screenshot -> {}: luminance mean {:.1}, stddev {:.1}, {:.1}% of pixels differ from the background",
                    f.path.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "(not written)".into()),
                    f.mean,
                    f.stddev,
                    f.covered * 100.0
                );
                if f.is_blank() || f.path.is_none() {
                    eprintln!("error: the window screenshot is blank or unwritten");
                    ok = false;
                }
            }
            None => {
                eprintln!("error: the window screenshot never arrived");
                ok = false;
            }
        }
    }
    exit.write(if ok { AppExit::Success } else { AppExit::error() });
}
