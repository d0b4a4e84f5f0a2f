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
    render_app_with(settings, capture, dir, |_| {})
}

/// [`render_app`], `setup` called before the plugins finish (while the render sub-app can still
/// be reached: pipelined rendering moves it to its own thread).
fn render_app_with(settings: EfgSettings, capture: Vec<u32>, dir: &str, setup: impl FnOnce(&mut App)) -> App {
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
    setup(&mut app);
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
    let (_, px) = load_rgb(path);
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

/// Shared with the render world (on its own thread): which mesh's vertex buffer to read back
/// after the frame is rendered, what it held (position and normal of each vertex), and the
/// device path's write count.
#[derive(Resource, Clone, Default)]
struct Probe {
    want: std::sync::Arc<std::sync::Mutex<Option<AssetId<Mesh>>>>,
    out: std::sync::Arc<std::sync::Mutex<Option<Vec<[f32; 6]>>>>,
    written: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

fn read_vertices(
    probe: Res<Probe>,
    writes: Option<Res<DeviceMeshWrites>>,
    allocator: Res<bevy::render::mesh::allocator::MeshAllocator>,
    meshes: Res<bevy::render::render_asset::RenderAssets<bevy::render::mesh::RenderMesh>>,
    device: Res<bevy::render::renderer::RenderDevice>,
    queue: Res<bevy::render::renderer::RenderQueue>,
) {
    if let Some(w) = writes {
        probe.written.store(w.total, std::sync::atomic::Ordering::Relaxed);
    }
    let Some(id) = *probe.want.lock().unwrap() else { return };
    let (Some(slice), Some(mesh)) = (allocator.mesh_vertex_slice(&id), meshes.get(id)) else { return };
    let layout = &mesh.layout.0;
    let at = |id| {
        let i = layout.attribute_ids().iter().position(|a| *a == id).expect("attribute");
        layout.layout().attributes[i].offset as usize
    };
    let (p, n) = (at(Mesh::ATTRIBUTE_POSITION.id), at(Mesh::ATTRIBUTE_NORMAL.id));
    let stride = layout.layout().array_stride;
    let bytes = slice.range.len() as u64 * stride;
    let d = device.wgpu_device();
    let staging = d.create_buffer(&wgpu::BufferDescriptor {
        label: Some("test_vertices"),
        size: bytes,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut enc = d.create_command_encoder(&Default::default());
    enc.copy_buffer_to_buffer(slice.buffer, slice.range.start as u64 * stride, &staging, 0, bytes);
    queue.submit([enc.finish()]);
    staging.slice(..).map_async(wgpu::MapMode::Read, |_| {});
    d.poll(wgpu::PollType::wait_indefinitely()).expect("poll");
    let raw = staging.slice(..).get_mapped_range().to_vec();
    let f = |o: usize| f32::from_le_bytes(raw[o..o + 4].try_into().unwrap());
    let v = (0..slice.range.len())
        .map(|i| {
            let o = i * stride as usize;
            [f(o + p), f(o + p + 4), f(o + p + 8), f(o + n), f(o + n + 4), f(o + n + 8)]
        })
        .collect();
    *probe.out.lock().unwrap() = Some(v);
}

/// A saved PNG frame: its size and its pixels' RGB, row by row.
fn load_rgb(path: &std::path::Path) -> ((u32, u32), Vec<[u8; 3]>) {
    let bytes = std::fs::read(path).expect("the frame was written");
    let rgb = Image::from_buffer(
        &bytes,
        bevy::image::ImageType::Extension("png"),
        bevy::image::CompressedImageFormats::NONE,
        true,
        bevy::image::ImageSampler::Default,
        bevy::asset::RenderAssetUsages::default(),
    )
    .expect("a PNG")
    .try_into_dynamic()
    .expect("an RGBA image")
    .to_rgb8();
    (rgb.dimensions(), rgb.pixels().map(|p| p.0).collect())
}

/// Per-pixel difference of two saved frames: the mean over all channels (levels of 255) and the
/// fraction of pixels where some channel differs by more than 8 levels.
fn frame_difference(a: &std::path::Path, b: &std::path::Path) -> (f64, f64) {
    let ((size_a, a), (size_b, b)) = (load_rgb(a), load_rgb(b));
    assert_eq!(size_a, size_b);
    let (mut sum, mut off, mut n) = (0.0f64, 0usize, 0usize);
    for (p, q) in a.iter().zip(&b) {
        let d: Vec<i32> = (0..3).map(|k| (p[k] as i32 - q[k] as i32).abs()).collect();
        sum += d.iter().sum::<i32>() as f64;
        off += usize::from(d.iter().any(|&x| x > 8));
        n += 1;
    }
    (sum / (3 * n).max(1) as f64, off as f64 / n.max(1) as f64)
}

/// Invariant: on the GPU backend the surface mapped on the device and written by the render world
/// straight into Bevy's vertex buffer (`EfgSettings::surface_on_device`, the default) draws what
/// the CPU path draws (the surface mapped on the CPU from the step's readback and uploaded by
/// Bevy): the same cut scene (a block cut through, the piece falling away, then paused so both
/// hold one state, and cut again while paused, which the device path must draw through the CPU
/// since no step syncs the device) rendered both ways on lavapipe gives frames with a mean difference under 0.5
/// of 255 levels and under 0.5% of pixels off by more than 8 levels (normals computed in another
/// order shade alike; measured: identical frames), and the vertex buffers Bevy draws from agree:
/// positions to 1e-6 m (f32 round-off of ~0.1 m coordinates; the same weighted sums, measured
/// 0) and normals to 1e-4 (unit vectors summed from the same triangles in another order). The
/// device path wrote the meshes every frame and handed Bevy no mesh data in a frame that cut
/// nothing; the CPU path never wrote them on the device and handed Bevy the moved vertices.
#[test]
fn the_device_mapped_surface_draws_what_the_cpu_path_draws() {
    if !adapter() {
        return;
    }
    let mut results = Vec::new();
    for on_device in [true, false] {
        let mut settings =
            EfgSettings { backend: Backend::Gpu, allow_software_gpu: true, surface_on_device: on_device, ..default() };
        settings.sleep.enabled = false;
        settings.solver.preconditioner = Preconditioner::Jacobi;
        let dir = if on_device { "efg_render_device_surface" } else { "efg_render_cpu_surface" };
        let probe = Probe::default();
        let p = probe.clone();
        let mut app = render_app_with(settings, vec![50], dir, move |app| {
            app.sub_app_mut(bevy::render::RenderApp)
                .insert_resource(p)
                .add_systems(bevy::render::Render, read_vertices.in_set(bevy::render::RenderSystems::Cleanup));
        });
        assert!(app.world().resource::<EfgGpu>().shares_renderer);
        let w = app.world_mut();
        w.spawn((
            Camera3d::default(),
            Transform::from_xyz(0.25, 0.15, 0.25).looking_at(Vec3::new(0.0, -0.02, 0.0), Vec3::Y),
            CaptureCamera,
        ));
        w.spawn((DirectionalLight::default(), Transform::from_xyz(1.0, 0.4, 0.3).looking_at(Vec3::ZERO, Vec3::Y)));
        let m = w.resource_mut::<Assets<StandardMaterial>>().add(StandardMaterial::from(Color::srgb(0.9, 0.5, 0.4)));
        let body = SoftBody::from_shape(Shape::Cuboid { min: [-0.1, -0.05, -0.05], max: [0.1, 0.05, 0.05] })
            .with_cell_size(0.0125)
            .fixed_in_box(Vec3::new(-0.2, -0.2, -0.2), Vec3::new(-0.08, 0.2, 0.2))
            .with_interior_color(Color::srgb(0.7, 0.2, 0.2));
        let body = w.spawn((body, MeshMaterial3d(m))).id();
        app.update();
        let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
        let tool = app.world_mut().spawn((CuttingTool::new(blade), Transform::from_xyz(0.03, 0.1, 0.0))).id();
        let mut mesh_bytes = 0;
        let mut second = None;
        for k in 0..60 {
            if k < 20 {
                app.world_mut().get_mut::<Transform>(tool).unwrap().translation.y = 0.1 - 0.2 * (k as f32 + 1.0) / 20.0;
            }
            if k == 40 {
                app.world_mut().resource_mut::<EfgSettings>().paused = true;
            }
            // a second stroke while paused: no step follows it, so the device surface is not
            // synced with the new split and the CPU path must draw it
            if k == 41 {
                let blade = Blade::straight([0.0, 0.0, -0.1].into(), [0.0, 0.0, 0.1].into()).unwrap();
                second =
                    Some(app.world_mut().spawn((CuttingTool::new(blade), Transform::from_xyz(-0.03, 0.1, 0.0))).id());
            }
            if let Some(t) = second.filter(|_| (42..48).contains(&k)) {
                app.world_mut().get_mut::<Transform>(t).unwrap().translation.y = 0.1 - 0.2 * (k - 41) as f32 / 6.0;
            }
            if k == 55 {
                *probe.want.lock().unwrap() = Some(app.world().get::<EfgBodyState>(body).unwrap().mesh().id());
            }
            app.update();
            if k == 35 {
                // a frame that moves the body and cuts nothing
                mesh_bytes = app.world().get::<EfgBodyState>(body).unwrap().stats().mesh_upload_bytes;
            }
        }
        let written = probe.written.load(std::sync::atomic::Ordering::Relaxed);
        let frames = app.world().resource::<CapturedFrames>().frames.clone();
        assert_eq!(frames.len(), 1, "the frame should have been captured (device: {on_device})");
        let s = app.world().get::<EfgBodyState>(body).unwrap();
        assert!(s.stats().pieces >= 2, "the blade should have cut the block in two: {:?}", s.stats().pieces);
        let vertices = probe.out.lock().unwrap().take().expect("the vertex buffer was read");
        println!(
            "device: {on_device}: {} vertices drawn, device writes {written}, mesh bytes to Bevy in a frame without a cut \
             {mesh_bytes}, frame {:?}",
            vertices.len(),
            frames[0].path
        );
        if on_device {
            assert!(written >= 40, "the render world wrote the vertex buffers every frame: {written}");
            assert_eq!(mesh_bytes, 0, "the device path hands Bevy no mesh data in a frame without a cut");
        } else {
            assert_eq!(written, 0, "the CPU path writes no vertex buffer on the device");
            assert!(mesh_bytes > 0, "the CPU path hands Bevy the moved vertices");
        }
        results.push((frames[0].path.clone().expect("written"), vertices));
    }
    let (dp, dv) = &results[0];
    let (cp, cv) = &results[1];
    assert_eq!(dv.len(), cv.len(), "the same mesh");
    let worst = |r: std::ops::Range<usize>| {
        dv.iter().zip(cv).flat_map(|(a, b)| r.clone().map(move |k| (a[k] - b[k]).abs())).fold(0.0f32, f32::max)
    };
    let (dx, dn) = (worst(0..3), worst(3..6));
    let (mean, off) = frame_difference(dp, cp);
    println!(
        "device path vs CPU path: positions {dx:.2e} m, normals {dn:.2e}; frames: mean difference {mean:.3} levels, \
         {:.3}% of pixels off by more than 8",
        off * 100.0
    );
    assert!(dx <= 1e-6, "positions {dx}");
    assert!(dn <= 1e-4, "normals {dn}");
    assert!(mean < 0.5 && off < 0.005, "frames differ: mean {mean}, {off} of pixels");
}
