//! What the plugin does when Bevy renders (feature `render`): the GPU backend adopts Bevy's own
//! `RenderDevice`, bodies and their fragments draw with the body's material and are never
//! frustum-culled on a stale bounding box, and [`FrameCapture`] renders a scene headless to PNG
//! frames (what our examples and a user's CI use to look at a scene without a display).

use std::path::PathBuf;
use std::sync::Arc;

use bevy::app::AppExit;
use bevy::camera::RenderTarget;
use bevy::camera::visibility::NoFrustumCulling;
use bevy::diagnostic::FrameCount;
use bevy::image::Image;
use bevy::prelude::*;
use bevy::render::error_handler::{RenderErrorHandler, RenderErrorPolicy};
use bevy::render::render_resource::TextureFormat;
use bevy::render::renderer::{RenderAdapter, RenderAdapterInfo, RenderDevice, RenderQueue};
use bevy::render::view::screenshot::{Screenshot, ScreenshotCaptured};

use super::{Backend, EfgBodyState, EfgFragment, EfgGpu, EfgSettings};
use crate::gpu::GpuContext;

/// Called from the core plugin's `finish`, after Bevy's `RenderPlugin` finished: the GPU backend
/// runs on the renderer's device and queue (one device for both, so the kernels share the
/// renderer's memory and no second device is opened). Without a `RenderDevice` (no adapter, or
/// no `RenderPlugin`) the crate's own headless device is opened instead.
pub(crate) fn adopt_render_device(app: &mut App) -> Option<EfgGpu> {
    let backend = app.world().get_resource::<EfgSettings>().map(|s| s.backend)?;
    if backend == Backend::Cpu {
        return None;
    }
    let w = app.world();
    let (Some(device), Some(queue), Some(info)) =
        (w.get_resource::<RenderDevice>(), w.get_resource::<RenderQueue>(), w.get_resource::<RenderAdapterInfo>())
    else {
        return None;
    };
    let info: wgpu::AdapterInfo = (*info.0).clone();
    let queue: wgpu::Queue = (**queue.0).clone();
    // the CG loop skips its converged iterations by indirect dispatch where the adapter runs it
    let indirect = w
        .get_resource::<RenderAdapter>()
        .is_some_and(|a| a.0.get_downlevel_capabilities().flags.contains(wgpu::DownlevelFlags::INDIRECT_EXECUTION));
    match GpuContext::from_device(device.wgpu_device().clone(), queue, info).map(|c| c.with_indirect_dispatch(indirect))
    {
        Ok(ctx) => {
            let note = format!(
                "{} ({:?}, {:?}), Bevy's RenderDevice",
                ctx.adapter.name, ctx.adapter.backend, ctx.adapter.device_type
            );
            info!("EFG: the GPU backend shares the renderer's device: {note}");
            Some(EfgGpu { context: Some(Arc::new(ctx)), note, shares_renderer: true, device_meshes: false })
        }
        Err(e) => {
            warn!("EFG: Bevy's RenderDevice cannot run the solver ({e}); trying a device of our own");
            None
        }
    }
}

/// Why the renderer stopped (a resource, inserted by [`tolerant_render_errors`]'s handler): the
/// app goes on simulating without frames.
#[derive(Resource, Debug, Clone, PartialEq, Eq)]
pub struct RenderStopped(pub String);

/// Pipelines Bevy's plugins build at start-up whether a scene uses them or not, and that some
/// adapters cannot compile: screen-space ambient occlusion's (`textureGatherOffset` on a shadow
/// sampler) on Mesa's GL llvmpipe, the adapter a Linux machine without a Vulkan driver has.
const UNUSED_EFFECT_PIPELINES: &[&str] = &["ssao", "textureGatherOffset"];

/// A render error handler for scenes that must run wherever they are started (a user's first
/// run, a CI machine with a software adapter). Bevy's default quits the app on any render
/// error. This one ignores the failure to build a pipeline of an effect the scene does not use
/// (ambient occlusion on GL llvmpipe: nothing ever draws with it; logged once), and on any other
/// error stops rendering but lets the app run on, logging the error and recording it in
/// [`RenderStopped`], so a simulation still runs and reports. A camera that does enable
/// ambient occlusion on such an adapter draws without it.
///
/// `app.insert_resource(bevy_efg::plugin::tolerant_render_errors())` after Bevy's plugins.
pub fn tolerant_render_errors() -> RenderErrorHandler {
    RenderErrorHandler(|error, main_world, _render_world| {
        static NOTED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
        let text = format!("{} {:?}", error.description, error.source);
        if UNUSED_EFFECT_PIPELINES.iter().any(|p| text.contains(p)) {
            if !NOTED.swap(true, std::sync::atomic::Ordering::Relaxed) {
                info!("EFG: this adapter cannot build Bevy's ambient-occlusion pipeline (unused here); ignored");
            }
            return RenderErrorPolicy::Ignore;
        }
        let first: String = error.description.lines().next().unwrap_or("").chars().take(200).collect();
        let why = format!("the renderer stopped on a {:?} error ({first})", error.ty);
        error!("EFG: {why}; the app goes on without frames ({:?})", error.source);
        main_world.insert_resource(RenderStopped(why));
        RenderErrorPolicy::StopRendering
    })
}

/// Bodies and fragments deform every frame, so the bounding box Bevy computed when their mesh was
/// added goes stale: they are drawn without frustum culling. A fragment draws with its body's
/// [`StandardMaterial`] (a scene with another material type copies it in its own system on
/// [`super::FragmentSeparated`]).
type NewFragments<'a> = (Entity, &'a EfgFragment, Has<MeshMaterial3d<StandardMaterial>>);

pub(crate) fn prepare_drawables(
    mut commands: Commands,
    bodies: Query<Entity, (Added<EfgBodyState>, Without<NoFrustumCulling>)>,
    fragments: Query<NewFragments, Added<EfgFragment>>,
    materials: Query<&MeshMaterial3d<StandardMaterial>>,
) {
    for e in &bodies {
        commands.entity(e).insert(NoFrustumCulling);
    }
    for (e, f, has_material) in &fragments {
        let mut ec = commands.entity(e);
        ec.insert(NoFrustumCulling);
        if !has_material && let Ok(m) = materials.get(f.body) {
            ec.insert(m.clone());
        }
    }
}

/// Headless rendering to PNG: the camera marked [`CaptureCamera`] renders into an image of `size`
/// instead of a window, and at each frame in `frames` that image is saved as
/// `dir/{prefix}_{frame}.png` and measured ([`CapturedFrames`]). With `exit_when_done` the app
/// exits once the last frame is saved. Use it with Bevy's plugins minus the window system, e.g.
/// `DefaultPlugins.set(WindowPlugin { primary_window: None, .. }).disable::<WinitPlugin>()` and a
/// `ScheduleRunnerPlugin`; pipelines compile during the first frames (or at once with
/// `RenderPlugin::synchronous_pipeline_compilation`), so capture after a few.
#[derive(Resource, Debug, Clone, Reflect)]
#[reflect(Resource)]
pub struct FrameCapture {
    /// Image size (pixels).
    pub size: UVec2,
    /// Frames (Bevy's `FrameCount`) to save.
    pub frames: Vec<u32>,
    /// Where the PNGs go (created if missing).
    pub dir: PathBuf,
    /// File name prefix.
    pub prefix: String,
    /// Exit the app after the last frame was saved.
    pub exit_when_done: bool,
}

impl Plugin for FrameCapture {
    fn build(&self, app: &mut App) {
        app.register_type::<FrameCapture>()
            .register_type::<CaptureCamera>()
            .insert_resource(self.clone())
            .init_resource::<CapturedFrames>()
            .add_systems(PostStartup, setup_capture_target)
            .add_systems(Update, (retarget_capture_cameras, request_captures, exit_when_captured).chain());
    }
}

/// Marks the camera [`FrameCapture`] renders from.
#[derive(Component, Debug, Clone, Copy, Default, Reflect)]
#[reflect(Component)]
pub struct CaptureCamera;

/// The image the capture camera renders into.
#[derive(Resource, Debug, Clone)]
pub struct CaptureTarget(pub Handle<Image>);

/// What one saved frame looked like: enough to tell a rendered scene from a blank image.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameStats {
    /// The frame.
    pub frame: u32,
    /// Where it was written (`None` if writing failed).
    pub path: Option<PathBuf>,
    /// Mean luminance, 0-255.
    pub mean: f64,
    /// Standard deviation of the luminance, 0-255 (a uniform image has 0).
    pub stddev: f64,
    /// Fraction of pixels that differ from the top-left pixel (the background) by more than 8
    /// levels in some channel.
    pub covered: f64,
}

impl FrameStats {
    /// Whether the frame shows something: luminance varies and at least 1% of the pixels differ
    /// from the background.
    pub fn is_blank(&self) -> bool {
        !(self.stddev > 2.0 && self.covered > 0.01)
    }
}

/// The frames saved so far (a resource).
#[derive(Resource, Debug, Clone, Default)]
pub struct CapturedFrames {
    /// In the order they arrived.
    pub frames: Vec<FrameStats>,
    requested: Vec<u32>,
}

fn setup_capture_target(mut commands: Commands, capture: Res<FrameCapture>, mut images: ResMut<Assets<Image>>) {
    let img =
        Image::new_target_texture(capture.size.x.max(1), capture.size.y.max(1), TextureFormat::Rgba8UnormSrgb, None);
    commands.insert_resource(CaptureTarget(images.add(img)));
    if let Err(e) = std::fs::create_dir_all(&capture.dir) {
        error!("EFG capture: cannot create {}: {e}", capture.dir.display());
    }
}

fn retarget_capture_cameras(
    mut commands: Commands,
    target: Option<Res<CaptureTarget>>,
    cameras: Query<(Entity, Option<&RenderTarget>), With<CaptureCamera>>,
) {
    let Some(target) = target else { return };
    for (e, current) in &cameras {
        let wanted = RenderTarget::Image(target.0.clone().into());
        let already = matches!(current, Some(RenderTarget::Image(i)) if i.handle == target.0);
        if !already {
            commands.entity(e).insert(wanted);
        }
    }
}

fn request_captures(
    mut commands: Commands,
    frame: Res<FrameCount>,
    capture: Res<FrameCapture>,
    target: Option<Res<CaptureTarget>>,
    mut captured: ResMut<CapturedFrames>,
) {
    let Some(target) = target else { return };
    let f = frame.0;
    if !capture.frames.contains(&f) || captured.requested.contains(&f) {
        return;
    }
    captured.requested.push(f);
    let path = capture.dir.join(format!("{}_{f:04}.png", capture.prefix));
    commands.spawn(Screenshot::image(target.0.clone())).observe(
        move |shot: On<ScreenshotCaptured>, mut captured: ResMut<CapturedFrames>| {
            let stats = measure_and_save(&shot.image, f, &path);
            info!(
                "EFG capture: frame {f}: mean {:.1}, stddev {:.1}, {:.1}% covered{}",
                stats.mean,
                stats.stddev,
                stats.covered * 100.0,
                stats.path.as_ref().map(|p| format!(" -> {}", p.display())).unwrap_or_default()
            );
            captured.frames.push(stats);
        },
    );
}

/// Measures a captured image (luminance mean and spread, coverage against the top-left pixel)
/// and writes it as PNG to `path`: what [`FrameCapture`] does with each frame, for a caller's own
/// screenshots (e.g. of a window, through Bevy's `Screenshot::primary_window()`).
pub fn measure_and_save(image: &Image, frame: u32, path: &std::path::Path) -> FrameStats {
    let mut stats = FrameStats { frame, path: None, mean: 0.0, stddev: 0.0, covered: 0.0 };
    let rgb = match image.clone().try_into_dynamic() {
        Ok(d) => d.to_rgb8(),
        Err(e) => {
            error!("EFG capture: frame {frame}: {e}");
            return stats;
        }
    };
    let px: Vec<[u8; 3]> = rgb.pixels().map(|p| p.0).collect();
    if px.is_empty() {
        return stats;
    }
    let lum = |p: &[u8; 3]| 0.2126 * p[0] as f64 + 0.7152 * p[1] as f64 + 0.0722 * p[2] as f64;
    let n = px.len() as f64;
    let mean = px.iter().map(lum).sum::<f64>() / n;
    let var = px.iter().map(|p| (lum(p) - mean).powi(2)).sum::<f64>() / n;
    let bg = px[0];
    let covered = px.iter().filter(|p| (0..3).any(|c| (p[c] as i32 - bg[c] as i32).abs() > 8)).count() as f64 / n;
    stats.mean = mean;
    stats.stddev = var.sqrt();
    stats.covered = covered;
    match rgb.save(path) {
        Ok(()) => stats.path = Some(path.to_path_buf()),
        Err(e) => error!("EFG capture: cannot write {}: {e}", path.display()),
    }
    stats
}

fn exit_when_captured(
    capture: Res<FrameCapture>,
    captured: Res<CapturedFrames>,
    frame: Res<FrameCount>,
    mut exit: MessageWriter<AppExit>,
) {
    if !capture.exit_when_done {
        return;
    }
    let last = capture.frames.iter().copied().max().unwrap_or(0);
    let all = captured.frames.len() >= capture.frames.len();
    // screenshots arrive a few frames after they are asked for; give up 120 frames later
    if (all && frame.0 > last) || frame.0 > last + 120 {
        if !all {
            error!("EFG capture: only {} of {} frames arrived", captured.frames.len(), capture.frames.len());
        }
        exit.write(AppExit::Success);
    }
}

/// A GPU body whose render surface the device maps in its step (see
/// [`crate::sim::Simulation::map_surface_on_device`]): what the render world needs to write it
/// into its meshes' vertex buffers, kept current by the writeback. The main world's mesh assets
/// then change only when a cut changes their triangles.
#[derive(Component, Clone, Default)]
pub(crate) struct DeviceMesh {
    /// The meshes showing the body (its own and its pieces'), each with every surface vertex.
    pub(crate) meshes: Vec<AssetId<Mesh>>,
    /// The buffers the step maps the surface into.
    pub(crate) surface: Option<crate::sim::DeviceSurface>,
    /// Bevy vertex -> surface vertex (the body's `vertex_map`), on the device.
    pub(crate) map: Option<wgpu::Buffer>,
    /// Bevy vertices (the map's length).
    pub(crate) vertices: u32,
    /// Bevy vertices from this one on show a cut face (its normals).
    pub(crate) cap_from: u32,
    /// Whether the device surface holds the split surface the map names (not so between a cut
    /// and the step that syncs it, e.g. while paused).
    pub(crate) ready: bool,
    /// The body's `map_generation` the map was uploaded for.
    pub(crate) map_generation: u64,
    /// The `map_generation` whose map named vertices past the surface (said once).
    pub(crate) map_refused: Option<u64>,
}

/// The surface-to-vertex-buffer kernel's WGSL source.
const SURFACE_VERTICES_WGSL: &str = include_str!("../../shaders/surface_vertices.wgsl");

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct VertexParams {
    count: u32,
    cap_from: u32,
    base: u32,
    stride: u32,
    position_at: u32,
    normal_at: u32,
    surface_vertices: u32,
    _pad: u32,
}

/// The render world's copy of this frame's [`DeviceMesh`]es.
#[derive(Resource, Default)]
struct DeviceMeshes(Vec<DeviceMesh>);

/// The kernel, made at the first frame that needs it.
#[derive(Resource)]
struct VertexWriter {
    pipeline: wgpu::ComputePipeline,
    /// Each mesh's uniform and bind group, kept while what they bind is unchanged (Bevy's slab
    /// slice, the device surface's buffers, the vertex map, the parameters): remade only after
    /// a cut or when the allocator moves the mesh.
    groups: std::collections::HashMap<AssetId<Mesh>, CachedGroup>,
}

/// What one mesh's bind group binds, and the group.
struct CachedGroup {
    key: GroupKey,
    group: wgpu::BindGroup,
    /// Whether the mesh was written this frame (the others are dropped).
    used: bool,
}

/// The slab, the bound range's offset and size, the surface's positions, normals and cap
/// normals, the vertex map, and the parameters' bytes.
#[derive(PartialEq)]
struct GroupKey {
    slab: wgpu::Buffer,
    offset: u64,
    size: u64,
    buffers: [wgpu::Buffer; 4],
    params: [u32; 8],
}

/// What the render world's writes did (a render-world resource, for tests): meshes written in
/// the last frame, and meshes skipped because Bevy had not allocated them (again, after a cut)
/// yet or their layout has no `Float32x3` position and normal.
#[derive(Resource, Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceMeshWrites {
    /// Meshes whose vertex buffer the device wrote in the last frame.
    pub written: usize,
    /// Meshes it could not write in the last frame.
    pub skipped: usize,
    /// Meshes written since the app started.
    pub total: u64,
}

/// Sets the render world up to write device-mapped surfaces into Bevy's vertex buffers: vertex
/// buffers made with `STORAGE` usage too (so a kernel can write them), the extraction and the
/// write. Called from the core plugin's `finish` once the GPU backend shares Bevy's device.
pub(crate) fn enable_device_meshes(app: &mut App) {
    use bevy::render::{ExtractSchedule, Render, RenderApp, RenderSystems};
    let Some(render_app) = app.get_sub_app_mut(RenderApp) else { return };
    if let Some(mut s) =
        render_app.world_mut().get_resource_mut::<bevy::render::mesh::allocator::MeshAllocatorSettings>()
    {
        s.extra_buffer_usages |= wgpu::BufferUsages::STORAGE;
    }
    render_app
        .init_resource::<DeviceMeshes>()
        .init_resource::<DeviceMeshWrites>()
        .add_systems(ExtractSchedule, extract_device_meshes)
        .add_systems(Render, write_device_meshes.in_set(RenderSystems::PrepareResources));
}

fn extract_device_meshes(mut jobs: ResMut<DeviceMeshes>, bodies: bevy::render::Extract<Query<&DeviceMesh>>) {
    jobs.0.clear();
    jobs.0.extend(bodies.iter().filter(|d| d.ready).cloned());
}

/// Where in a mesh's interleaved vertex layout its position and normal are (in words), and its
/// stride (in words); `None` unless both are `Float32x3` at word offsets.
fn position_and_normal(layout: &bevy::mesh::MeshVertexBufferLayout) -> Option<(u32, u32, u32)> {
    let l = layout.layout();
    let at = |id: bevy::mesh::MeshVertexAttributeId| -> Option<u32> {
        let i = layout.attribute_ids().iter().position(|a| *a == id)?;
        let a = l.attributes.get(i)?;
        (a.format == wgpu::VertexFormat::Float32x3 && a.offset % 4 == 0).then_some((a.offset / 4) as u32)
    };
    let stride = l.array_stride;
    stride.is_multiple_of(4).then_some(())?;
    Some((at(Mesh::ATTRIBUTE_POSITION.id)?, at(Mesh::ATTRIBUTE_NORMAL.id)?, (stride / 4) as u32))
}

#[allow(clippy::too_many_arguments)]
fn write_device_meshes(
    jobs: Res<DeviceMeshes>,
    allocator: Res<bevy::render::mesh::allocator::MeshAllocator>,
    render_meshes: Res<bevy::render::render_asset::RenderAssets<bevy::render::mesh::RenderMesh>>,
    device: Res<RenderDevice>,
    queue: Res<RenderQueue>,
    mut writer: Local<Option<VertexWriter>>,
    mut writes: ResMut<DeviceMeshWrites>,
) {
    writes.written = 0;
    writes.skipped = 0;
    if jobs.0.is_empty() {
        // nothing to write: let go of the last bodies' buffers
        if let Some(w) = writer.as_mut() {
            w.groups.clear();
        }
        return;
    }
    let d = device.wgpu_device();
    let writer = writer.get_or_insert_with(|| VertexWriter {
        pipeline: crate::gpu::compute_pipeline(d, "WgSurfaceVertices", SURFACE_VERTICES_WGSL, "main", None),
        groups: Default::default(),
    });
    for g in writer.groups.values_mut() {
        g.used = false;
    }
    let align = d.limits().min_storage_buffer_offset_alignment as u64;
    let max_binding = d.limits().max_storage_buffer_binding_size;
    let mut enc = d.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("efg_surface_vertices") });
    for job in &jobs.0 {
        let (Some(surface), Some(map)) = (&job.surface, &job.map) else { continue };
        for id in &job.meshes {
            let (Some(slice), Some(mesh)) = (allocator.mesh_vertex_slice(id), render_meshes.get(*id)) else {
                writes.skipped += 1;
                continue;
            };
            let Some((position_at, normal_at, stride)) = position_and_normal(&mesh.layout.0) else {
                writes.skipped += 1;
                continue;
            };
            if mesh.vertex_count != job.vertices || slice.range.len() < job.vertices as usize {
                writes.skipped += 1; // a mesh Bevy has not re-uploaded since the cut
                continue;
            }
            // the mesh's vertices within the slab: bound from an aligned offset below them
            let start = slice.range.start as u64 * stride as u64 * 4;
            let end = start + job.vertices as u64 * stride as u64 * 4;
            let offset = start / align * align;
            if end - offset > max_binding {
                writes.skipped += 1; // a mesh larger than one storage binding
                continue;
            }
            let params = VertexParams {
                count: job.vertices,
                cap_from: job.cap_from,
                base: ((start - offset) / 4) as u32,
                stride,
                position_at,
                normal_at,
                surface_vertices: surface.vertices,
                _pad: 0,
            };
            let key = GroupKey {
                slab: wgpu::Buffer::clone(slice.buffer),
                offset,
                size: end - offset,
                buffers: [surface.positions.clone(), surface.normals.clone(), surface.cap_normals.clone(), map.clone()],
                params: bytemuck::cast(params),
            };
            let cached = writer.groups.get(id).filter(|g| g.key == key);
            let group = match cached {
                Some(g) => g.group.clone(),
                None => {
                    let uniform = crate::gpu::uniform(d, "efg_vertex_params", &params, false);
                    d.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: Some("efg_surface_vertices"),
                        layout: &writer.pipeline.get_bind_group_layout(0),
                        entries: &[
                            whole(0, &uniform),
                            whole(1, &surface.positions),
                            whole(2, &surface.normals),
                            whole(3, &surface.cap_normals),
                            whole(4, map),
                            wgpu::BindGroupEntry {
                                binding: 5,
                                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                                    buffer: slice.buffer,
                                    offset,
                                    size: wgpu::BufferSize::new(end - offset),
                                }),
                            },
                        ],
                    })
                }
            };
            writer.groups.insert(*id, CachedGroup { key, group: group.clone(), used: true });
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("efg_surface_vertices"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&writer.pipeline);
            pass.set_bind_group(0, &group, &[]);
            pass.dispatch_workgroups(job.vertices.div_ceil(64).max(1), 1, 1);
            writes.written += 1;
        }
    }
    writer.groups.retain(|_, g| g.used);
    writes.total += writes.written as u64;
    queue.submit([enc.finish()]);
}

fn whole(binding: u32, buffer: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
    wgpu::BindGroupEntry { binding, resource: buffer.as_entire_binding() }
}
