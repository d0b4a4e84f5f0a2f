//! The plugin where Bevy renders (feature `render`), headless: Bevy's `RenderPlugin` on whatever
//! adapter there is (Mesa's lavapipe in CI), no window, frames captured from an image target.
//! Without an adapter these tests say so and pass, unless `EFG_REQUIRE_GPU=1`.
#![cfg(all(feature = "render", feature = "rapier"))]

use std::time::Duration;

use bevy::app::PluginsState;
use bevy::mesh::MeshPlugin;
use bevy::prelude::*;
use bevy::render::RenderPlugin;
use bevy::time::TimeUpdateStrategy;
use bevy::transform::TransformPlugin;
use bevy::window::ExitCondition;
use bevy::winit::WinitPlugin;
use bevy_efg::plugin::*;
use bevy_efg::prelude::*;

const STEP: Duration = Duration::from_micros(16_667);

/// Whether there is an adapter to render with (panics under `EFG_REQUIRE_GPU=1` if not).
fn adapter() -> bool {
    bevy_efg::gpu::GpuContext::for_tests().is_some()
}

/// A headless rendering app: Bevy's plugins without windows, pipelines compiled synchronously,
/// exactly one fixed step of 1/60 s per update; `capture` frames saved under `dir`.
fn render_app(settings: EfgSettings, capture: Vec<u32>, dir: &str) -> App {
    let mut app = App::new();
    app.add_plugins(
        DefaultPlugins
            .set(WindowPlugin { primary_window: None, exit_condition: ExitCondition::DontExit, ..default() })
            .set(RenderPlugin { synchronous_pipeline_compilation: true, ..default() })
            .disable::<WinitPlugin>()
            .disable::<bevy::log::LogPlugin>(),
    )
    // the panel would draw into the frames; these tests look at the scene alone
    .add_plugins(EfgPlugins::default().with_settings(settings).build().disable::<EfgUiPlugin>())
    .add_plugins(FrameCapture {
        size: UVec2::new(320, 240),
        frames: capture,
        dir: std::env::temp_dir().join(dir),
        prefix: "frame".into(),
        exit_when_done: false,
    })
    .insert_resource(TimeUpdateStrategy::ManualDuration(STEP))
    .insert_resource(Time::<Fixed>::from_duration(STEP))
    // GL llvmpipe (a machine without a Vulkan driver) cannot build Bevy's ambient-occlusion
    // pipeline; the scene does not use it
    .insert_resource(tolerant_render_errors());
    // what `App::run` does before the first update
    while app.plugins_state() == PluginsState::Adding {
        bevy::tasks::tick_global_task_pools_on_main_thread();
    }
    app.finish();
    app.cleanup();
    app.update(); // startup; the first frame has no elapsed time
    app
}

fn beam() -> SoftBody {
    SoftBody::from_shape(Shape::Cuboid { min: [0.0, -0.02, -0.02], max: [0.2, 0.02, 0.02] })
        .with_cell_size(0.01)
        .fixed_in_box(Vec3::splat(-1.0), Vec3::new(0.001, 1.0, 1.0))
}

/// Invariant: with Bevy rendering, the GPU backend runs on the renderer's own device (the
/// resource says so) and the beam it steps for 31 steps agrees with the CPU backend in an app
/// without a renderer to 1% of the sag, every frame stepping the body on both: both run the same
/// f32 algorithm but for the GPU's first steps, which run on a learned iteration budget (32, then
/// 64 iterations where the CPU's solve takes 83 and 75) and end above the tolerance, and the order
/// of floating-point sums on the device: 5.9e-4 m apart measured on lavapipe (0.04% of the
/// beam's 1.42 m linear-elastic sag). A step whose readback another thread's poll (the
/// renderer's) took once made the GPU body freeze: 0.46 m apart.
#[test]
fn gpu_backend_steps_on_bevys_render_device_and_agrees_with_the_cpu() {
    if !adapter() {
        return;
    }
    let mut settings = EfgSettings { backend: Backend::Gpu, allow_software_gpu: true, ..default() };
    settings.sleep.enabled = false;
    // the GPU runs Jacobi: the CPU too, so both run the same algorithm (the automatic choice
    // would switch this slow-converging beam to multigrid, whose 1e-3 answer is another one)
    settings.solver.preconditioner = Preconditioner::Jacobi;
    let mut app = render_app(settings.clone(), vec![], "efg_render_gpu");
    let note = app.world().resource::<EfgGpu>().note.clone();
    println!("GPU: {note}");
    assert!(note.contains("RenderDevice"), "the solver should share Bevy's device: {note}");
    let body = app.world_mut().spawn(beam()).id();
    let stepped = |app: &App| app.world().resource::<EfgFrameStats>().bodies;
    let mut steps = 0;
    for _ in 0..31 {
        app.update();
        steps += stepped(&app);
    }
    let s = app.world().get::<EfgBodyState>(body).expect("built");
    assert_eq!(s.backend(), BackendKind::Gpu);
    let xg = s.surface_positions().to_vec();

    let mut cpu = App::new();
    cpu.add_plugins((MinimalPlugins, AssetPlugin::default(), MeshPlugin, TransformPlugin))
        .add_plugins(EfgPlugins::default().with_settings(EfgSettings { backend: Backend::Cpu, ..settings }))
        .insert_resource(TimeUpdateStrategy::ManualDuration(STEP))
        .insert_resource(Time::<Fixed>::from_duration(STEP));
    cpu.update();
    let body = cpu.world_mut().spawn(beam()).id();
    let mut cpu_steps = 0;
    for _ in 0..31 {
        cpu.update();
        cpu_steps += stepped(&cpu);
    }
    assert_eq!(steps, cpu_steps, "frames that stepped the body: GPU {steps}, CPU {cpu_steps}");
    let xc = cpu.world().get::<EfgBodyState>(body).expect("built").surface_positions().to_vec();
    assert_eq!(xg.len(), xc.len());
    let diff = xg.iter().zip(&xc).map(|(a, b)| Vec3::from(*a).distance(Vec3::from(*b))).fold(0.0f32, f32::max);
    let sag = xc.iter().map(|p| -p[1] - 0.02).fold(0.0f32, f32::max);
    println!("GPU (Bevy's device) vs CPU after {steps} steps: max difference {diff:.2e} m, tip sag {sag:.2e} m");
    assert!(sag > 1e-4, "the beam should sag: {sag}");
    assert!(diff < 0.01 * sag, "difference {diff} m");
}

fn scene(app: &mut App, with_body: bool) {
    let w = app.world_mut();
    w.spawn((
        Camera3d::default(),
        Transform::from_xyz(0.1, 0.15, 0.35).looking_at(Vec3::new(0.1, 0.0, 0.0), Vec3::Y),
        CaptureCamera,
    ));
    w.spawn((DirectionalLight::default(), Transform::from_xyz(0.3, 1.0, 0.5).looking_at(Vec3::ZERO, Vec3::Y)));
    if with_body {
        let m = w.resource_mut::<Assets<StandardMaterial>>().add(StandardMaterial::from(Color::srgb(0.9, 0.4, 0.4)));
        w.spawn((beam(), MeshMaterial3d(m)));
    }
}

/// Invariant: a body rendered headless shows in the captured frame: the frame's luminance varies
/// and more than 2% of its pixels differ from the background; the same scene without the body
/// is blank by the same measure (so the measure can fail). The 2% is far below the ~10% of the
/// frame the beam covers from this camera and far above what noise in an empty frame gives (0).
#[test]
fn a_body_rendered_headless_is_not_blank() {
    if !adapter() {
        return;
    }
    let settings = EfgSettings { backend: Backend::Cpu, ..default() };
    let mut frames = Vec::new();
    for with_body in [true, false] {
        let mut app =
            render_app(settings.clone(), vec![12], if with_body { "efg_render_body" } else { "efg_render_empty" });
        scene(&mut app, with_body);
        for _ in 0..40 {
            app.update();
            if !app.world().resource::<CapturedFrames>().frames.is_empty() {
                break;
            }
        }
        let got = app.world().resource::<CapturedFrames>().frames.clone();
        assert_eq!(got.len(), 1, "the frame should have been captured (with body: {with_body})");
        println!(
            "with body: {with_body}: mean {:.1}, stddev {:.1}, {:.2}% covered -> {:?}",
            got[0].mean,
            got[0].stddev,
            got[0].covered * 100.0,
            got[0].path
        );
        frames.push(got[0].clone());
    }
    assert!(!frames[0].is_blank() && frames[0].covered > 0.02, "{:?}", frames[0]);
    assert!(frames[1].is_blank(), "{:?}", frames[1]);
    assert!(frames[0].path.as_ref().is_some_and(|p| p.exists()));
}

/// Pixels of a saved frame that are clearly green (the green channel 60 levels above both others):
/// the colour the cut-face test gives its region and nothing else in its scene has.
fn green_fraction(path: &std::path::Path) -> f64 {
    let bytes = std::fs::read(path).expect("the frame was written");
    let img = Image::from_buffer(
        &bytes,
        bevy::image::ImageType::Extension("png"),
        bevy::image::CompressedImageFormats::NONE,
        true,
        bevy::image::ImageSampler::Default,
        bevy::asset::RenderAssetUsages::default(),
    )
    .expect("a PNG");
    let rgb = img.try_into_dynamic().expect("an RGBA image").to_rgb8();
    let px: Vec<[u8; 3]> = rgb.pixels().map(|p| p.0).collect();
    let green = px.iter().filter(|p| p[1] as i32 > p[0] as i32 + 60 && p[1] as i32 > p[2] as i32 + 60).count();
    green as f64 / px.len().max(1) as f64
}

/// Invariant: where a cut passes through a region given its own colour, the region shows in the
/// rendered cut face. A block held on its left is cut through at x = 3 cm, through a ball
/// (radius 3 cm, centred on the cut plane) coloured green; the piece on the right falls away and
/// a camera looks at the face left behind. The ball's disc is about a quarter of the 10 x 10 cm
/// face, which covers roughly a fifth of the frame from this camera: more than 1% of the
/// pixels are green. The same scene without the region's colour (a control) has no green pixel
/// above 0.05% (none measured), so the measure can fail.
#[test]
fn a_coloured_region_shows_in_the_rendered_cut_face() {
    if !adapter() {
        return;
    }
    let mut settings = EfgSettings { backend: Backend::Cpu, ..default() };
    settings.sleep.enabled = false;
    let mut fractions = Vec::new();
    for coloured in [true, false] {
        let dir = if coloured { "efg_render_region" } else { "efg_render_region_control" };
        let mut app = render_app(settings.clone(), vec![70], dir);
        let w = app.world_mut();
        w.spawn((
            Camera3d::default(),
            Transform::from_xyz(0.3, 0.06, 0.12).looking_at(Vec3::new(0.03, 0.0, 0.0), Vec3::Y),
            CaptureCamera,
        ));
        w.spawn((DirectionalLight::default(), Transform::from_xyz(1.0, 0.4, 0.3).looking_at(Vec3::ZERO, Vec3::Y)));
        let m = w.resource_mut::<Assets<StandardMaterial>>().add(StandardMaterial::from(Color::WHITE));
        let ball = Region::Sphere { center: Vec3::new(0.03, 0.0, 0.0), radius: 0.03 };
        let mut body = SoftBody::from_shape(Shape::Cuboid { min: [-0.1, -0.05, -0.05], max: [0.1, 0.05, 0.05] })
            .with_cell_size(0.0125)
            .fixed_in_box(Vec3::new(-0.2, -0.2, -0.2), Vec3::new(-0.08, 0.2, 0.2))
            .with_interior_color(Color::srgb(0.7, 0.2, 0.2));
        if coloured {
            body = body.with_region_color(ball, Color::srgb(0.0, 1.0, 0.0));
        }
        w.spawn((body, MeshMaterial3d(m)));
        app.update();
        let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
        let tool = app.world_mut().spawn((CuttingTool::new(blade), Transform::from_xyz(0.03, 0.1, 0.0))).id();
        for k in 0..100 {
            if k < 30 {
                app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.1 - 0.2 * (k as f32 + 1.0) / 30.0;
            }
            app.update();
            if !app.world().resource::<CapturedFrames>().frames.is_empty() {
                break;
            }
        }
        let got = app.world().resource::<CapturedFrames>().frames.clone();
        assert_eq!(got.len(), 1, "the frame should have been captured (coloured: {coloured})");
        let path = got[0].path.clone().expect("written");
        let f = green_fraction(&path);
        println!("region coloured: {coloured}: {:.2}% green pixels -> {}", f * 100.0, path.display());
        fractions.push(f);
    }
    assert!(fractions[0] > 0.01, "the region should show in the cut face: {:.3}%", fractions[0] * 100.0);
    assert!(fractions[1] < 0.0005, "the control has green: {:.3}%", fractions[1] * 100.0);
}
