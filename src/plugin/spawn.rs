//! Building bodies from their [`SoftBody`] description: mesh welding, resolution, backend.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use bevy::asset::RenderAssetUsages;
use bevy::math::{DMat3, DMat4, DVec3};
use bevy::mesh::{Indices, PrimitiveTopology, VertexAttributeValues};
use bevy::prelude::*;

use super::*;
use crate::error::{EfgError, Result};
use crate::gpu::GpuContext;
use crate::math::Real;
use crate::model::{BuildSettings, EfgModel, TriMesh};
use crate::sim::{CpuSim, GpuSim, Simulation};
use crate::solver::EfgBody;
use crate::surface::SurfaceMapping;

/// Marks a body whose input was refused, so it is not retried every step.
#[derive(Component)]
pub(crate) struct SpawnRefused;

type Unbuilt = (Without<EfgBodyState>, Without<SpawnRefused>);

pub(crate) fn spawn_bodies(
    mut commands: Commands,
    mut bodies: Query<(Entity, &SoftBody, &mut Transform, Has<ChildOf>), Unbuilt>,
    mut meshes: ResMut<Assets<Mesh>>,
    settings: Res<EfgSettings>,
    gpu: Res<EfgGpu>,
    mut ready: MessageWriter<BodyReady>,
    mut refused: MessageWriter<BodySpawnFailed>,
) {
    for (entity, body, mut transform, has_parent) in &mut bodies {
        let source_mesh = match &body.source {
            BodySource::Mesh(h) => match meshes.get(h) {
                Some(m) => Some(m.clone()),
                None => continue, // not loaded yet
            },
            BodySource::Shape(_) => None,
        };
        if has_parent {
            warn!("EFG body {entity}: it has a parent; bodies simulate in world space from their own Transform");
        }
        let t0 = Instant::now();
        match build(body, &transform, source_mesh, &settings, &gpu) {
            Ok(built) => {
                let all_indices = super::systems::indices_of(&built.mesh);
                let nv = built.sim.vertex_count();
                let uv = per_surface_vertex(&built.mesh, Mesh::ATTRIBUTE_UV_0, &built.vertex_map, nv, [0.0; 2]);
                let colors = per_surface_vertex(&built.mesh, Mesh::ATTRIBUTE_COLOR, &built.vertex_map, nv, [1.0; 4]);
                let base_vertices = built.sim.vertex_count();
                let handle = meshes.add(built.mesh);
                #[allow(unused_mut)]
                let mut sim = built.sim;
                // a GPU body on the renderer's device maps its surface on the device, and the
                // render world writes it into the mesh's vertex buffer
                #[cfg(feature = "render")]
                let device_mesh = (gpu.device_meshes && settings.surface_on_device)
                    .then(|| sim.map_surface_on_device())
                    .and_then(|r| match r {
                        Ok(on) => on.then(super::render::DeviceMesh::default),
                        Err(e) => {
                            warn!("EFG body {entity}: its surface stays mapped on the CPU ({e})");
                            None
                        }
                    });
                #[cfg(not(feature = "render"))]
                let device_mesh: Option<()> = None;
                let on_device = device_mesh.is_some();
                let stats = BodyStats {
                    backend: Some(sim.kind()),
                    cells: built.cells,
                    nodes: sim.node_count(),
                    vertices: sim.vertex_count(),
                    pieces: 1,
                    ..default()
                };
                info!(
                    "EFG body {entity}: {} cells (h = {:.1} mm), {} nodes, {} surface vertices on {:?}{}; built in {:.0} ms",
                    built.cells,
                    built.cell_size * 1e3,
                    stats.nodes,
                    stats.vertices,
                    sim.kind(),
                    built.backend_note,
                    t0.elapsed().as_secs_f64() * 1e3
                );
                ready.write(BodyReady {
                    entity,
                    backend: sim.kind(),
                    cells: built.cells,
                    cell_size: built.cell_size,
                    vertices: stats.vertices,
                });
                let mut positions = Vec::new();
                if let Err(e) = sim.vertex_positions(&mut positions) {
                    error!("EFG body {entity}: {e}");
                }
                *transform = Transform::IDENTITY;
                commands.entity(entity).insert((
                    Mesh3d(handle.clone()),
                    EfgBodyState {
                        kind: sim.kind(),
                        total_mass: sim.total_mass(),
                        sim: bevy::platform::cell::SyncCell::new(sim),
                        mesh: handle,
                        vertex_map: built.vertex_map,
                        previous: positions.clone(),
                        positions,
                        pieces: Vec::new(),
                        fragments: Vec::new(),
                        all_indices,
                        base_vertices,
                        generated: false,
                        uv,
                        colors,
                        topology_changed: false,
                        moved: true,
                        still_steps: 0,
                        wake: false,
                        friction: body.friction,
                        cell_size: built.cell_size,
                        interior_color: body.interior_color,
                        interior_uv_scale: body.interior_uv_scale,
                        region_colors: body.region_colors.clone(),
                        cap_from: usize::MAX,
                        node_offset: Vec::new(),
                        contact_holds: Vec::new(),
                        soft_holds: Vec::new(),
                        soft_load: Vec::new(),
                        soft_momentum: Vec::new(),
                        stiffness_scale: 1.0,
                        self_contact: body.self_contact,
                        topology_generation: 0,
                        vertex_piece: (0, Vec::new()),
                        on_device,
                        map_generation: 0,
                        stats,
                    },
                ));
                #[cfg(feature = "render")]
                if let Some(d) = device_mesh {
                    commands.entity(entity).insert(d);
                }
            }
            Err(error) => {
                error!("EFG body {entity} was not built: {error}");
                refused.write(BodySpawnFailed { entity, error });
                commands.entity(entity).insert(SpawnRefused);
            }
        }
    }
}

pub(crate) struct Built {
    pub sim: Box<dyn Simulation>,
    pub mesh: Mesh,
    pub vertex_map: Vec<u32>,
    pub cells: usize,
    pub cell_size: f64,
    pub backend_note: String,
}

/// A float attribute of the source mesh re-indexed by surface vertex (`vertex_map`: Bevy vertex
/// -> surface vertex), `fill` where no Bevy vertex maps; `None` if the mesh lacks it.
fn per_surface_vertex<const N: usize>(
    mesh: &Mesh,
    attribute: bevy::mesh::MeshVertexAttribute,
    vertex_map: &[u32],
    vertices: usize,
    fill: [f32; N],
) -> Option<Vec<[f32; N]>> {
    let values: &[[f32; N]] = match (N, mesh.try_attribute(attribute).ok()?) {
        (2, VertexAttributeValues::Float32x2(t)) => bytemuck::cast_slice(t),
        (4, VertexAttributeValues::Float32x4(t)) => bytemuck::cast_slice(t),
        _ => return None,
    };
    let mut out = vec![fill; vertices];
    for (i, &v) in vertex_map.iter().enumerate() {
        out[v as usize] = *values.get(i)?;
    }
    Some(out)
}

/// Builds one body (no ECS access: testable and reusable).
pub(crate) fn build(
    body: &SoftBody,
    transform: &Transform,
    source_mesh: Option<Mesh>,
    settings: &EfgSettings,
    gpu: &EfgGpu,
) -> Result<Built> {
    body.material.validate()?;
    if !(body.interior_uv_scale.is_finite() && body.interior_uv_scale > 0.0) {
        return Err(EfgError::InvalidSetting(format!(
            "interior UV scale {} (metres of cut face per UV unit: finite and positive)",
            body.interior_uv_scale
        )));
    }
    let m = transform.to_matrix().as_dmat4();
    if !m.is_finite() {
        return Err(EfgError::NonFiniteInput(format!("the body's transform {transform:?}")));
    }
    let flip = m.determinant() < 0.0;
    if m.determinant().abs() < 1e-12 {
        return Err(EfgError::InvalidShape("the body's transform has zero scale".into()));
    }
    // The surface in world coordinates, the Bevy mesh template and Bevy vertex -> welded vertex.
    let (surface, mut template, weld) = match (&body.source, source_mesh) {
        (BodySource::Mesh(_), Some(mesh)) => {
            let (tri, weld) = weld_mesh(&mesh, &m, flip)?;
            let mut template = mesh;
            let world: Vec<[f32; 3]> = weld.iter().map(|&w| tri.positions[w as usize].map(|c| c as f32)).collect();
            template
                .try_insert_attribute(Mesh::ATTRIBUTE_POSITION, world)
                .map_err(|e| EfgError::InvalidShape(format!("mesh: {e}")))?;
            if flip {
                flip_indices(&mut template)?;
            }
            (tri, template, weld)
        }
        (BodySource::Shape(shape), _) => {
            shape.validate()?;
            let local = match shape {
                Shape::Cuboid { min, max } => TriMesh::cuboid_subdivided(*min, *max, body.surface_segments.max(4) / 4),
                other => other.surface(body.surface_segments.max(8)),
            };
            let mut tri = local;
            for p in &mut tri.positions {
                *p = m.transform_point3(DVec3::from(*p)).to_array();
            }
            if flip {
                tri.triangles.iter_mut().for_each(|t| t.swap(1, 2));
            }
            let n = tri.positions.len() as u32;
            let mesh = Mesh::new(PrimitiveTopology::TriangleList, RenderAssetUsages::default())
                .with_inserted_attribute(
                    Mesh::ATTRIBUTE_POSITION,
                    tri.positions.iter().map(|p| p.map(|c| c as f32)).collect::<Vec<_>>(),
                )
                .with_inserted_attribute(Mesh::ATTRIBUTE_NORMAL, vec![[0.0f32, 1.0, 0.0]; n as usize])
                .with_inserted_indices(Indices::U32(tri.triangles.iter().flatten().copied().collect()));
            (tri, mesh, (0..n).collect())
        }
        (BodySource::Mesh(_), None) => return Err(EfgError::InvalidShape("the mesh is not loaded".into())),
    };
    // The volume: an axis-aligned primitive moved only by a translation stays analytic (exact
    // volume); everything else is voxelised from the world-space surface.
    let shape = match &body.source {
        BodySource::Shape(s) if is_translation(&m) && !matches!(s, Shape::Mesh(_)) => translate(s, m.w_axis.truncate()),
        _ => Shape::Mesh(surface.clone()),
    };
    let (_, volume, defects) = shape.prepare(body.open_mesh)?;
    if let Some(d) = defects {
        warn!(
            "EFG: the mesh is not closed ({d}); built with its inside decided by winding numbers. \
             Check the surface near its holes, or refuse such meshes with OpenMeshPolicy::Refuse"
        );
    }
    let use_gpu = choose_gpu(settings, gpu)?;
    let note = match (&use_gpu, settings.backend) {
        (Some(_), _) => format!(" ({})", gpu.note),
        (None, Backend::Cpu) => String::new(),
        (None, _) if gpu.context.is_some() => " (the adapter is a software one)".to_string(),
        (None, _) => format!(" (no GPU: {})", gpu.note),
    };
    let h = match body.resolution {
        Resolution::CellSize(h) if h.is_finite() && h > 0.0 => h,
        Resolution::CellSize(h) => return Err(EfgError::InvalidSetting(format!("cell size {h}"))),
        Resolution::Cells(n) if n > 0 => (volume / n as f64).cbrt() * 1.05,
        Resolution::Cells(_) => return Err(EfgError::InvalidSetting("zero cells".into())),
        Resolution::FrameBudgetMs(ms) if ms.is_finite() && ms > 0.0 => {
            budget_cell_size(&shape, body, settings, use_gpu.as_ref(), volume, ms)?
        }
        Resolution::FrameBudgetMs(ms) => return Err(EfgError::InvalidSetting(format!("frame budget {ms} ms"))),
        Resolution::AccuracyTarget(e) if e.is_finite() && e > 0.0 && e < 1.0 => {
            accuracy_cell_size(&shape, body, settings, volume, e)?
        }
        Resolution::AccuracyTarget(e) => {
            return Err(EfgError::InvalidSetting(format!("accuracy target {e} (a relative error in (0, 1))")));
        }
    };
    let (sim, cells): (Box<dyn Simulation>, usize) = match (use_gpu, settings.precision) {
        (Some(ctx), _) => {
            let mut model = build_model::<f32>(&shape, body, h)?;
            let mapping = SurfaceMapping::new(&model, surface.clone())?;
            let cells = model.cell_count();
            (Box::new(GpuSim::with_surface(ctx, &mut model, settings.solver, mapping)?), cells)
        }
        (None, Precision::F32) => cpu::<f32>(&shape, body, h, settings, &surface)?,
        (None, Precision::F64) => cpu::<f64>(&shape, body, h, settings, &surface)?,
    };
    // welded vertex -> the mapping's (Morton) numbering, by position (welded positions are unique)
    let key = |p: &[f64; 3]| p.map(f64::to_bits);
    let morton: HashMap<[u64; 3], u32> =
        sim.rest_mesh().positions.iter().enumerate().map(|(i, p)| (key(p), i as u32)).collect();
    let mut to_morton = Vec::with_capacity(surface.positions.len());
    for p in &surface.positions {
        to_morton.push(*morton.get(&key(p)).ok_or_else(|| EfgError::InvalidShape("surface renumbering".into()))?);
    }
    let vertex_map: Vec<u32> = weld.iter().map(|&w| to_morton[w as usize]).collect();
    // normals of the rest shape
    let mut x = Vec::new();
    sim.vertex_positions(&mut x)?;
    let normals = sim.vertex_normals(&x)?;
    let bevy_normals: Vec<[f32; 3]> = vertex_map.iter().map(|&v| normals[v as usize]).collect();
    template
        .try_insert_attribute(Mesh::ATTRIBUTE_NORMAL, bevy_normals)
        .map_err(|e| EfgError::InvalidShape(format!("mesh: {e}")))?;
    Ok(Built { sim, mesh: template, vertex_map, cells, cell_size: h, backend_note: note })
}

fn cpu<T: Real>(
    shape: &Shape,
    body: &SoftBody,
    h: f64,
    settings: &EfgSettings,
    surface: &TriMesh,
) -> Result<(Box<dyn Simulation>, usize)> {
    let model = build_model::<T>(shape, body, h)?;
    let mapping = SurfaceMapping::new(&model, surface.clone())?;
    let cells = model.cell_count();
    Ok((Box::new(CpuSim::new(EfgBody::new(model, settings.solver)?, mapping)), cells))
}

fn build_model<T: Real>(shape: &Shape, body: &SoftBody, h: f64) -> Result<EfgModel<T>> {
    let mut model = EfgModel::<T>::build(
        shape,
        body.material,
        &BuildSettings::new(h).quadrature(body.quadrature).open_mesh(body.open_mesh),
    )?;
    for (region, e) in &body.regions {
        let factor = e / body.material.youngs_modulus;
        model.scale_stiffness_where(|p| region.contains(p), factor)?;
    }
    for region in &body.fixed {
        match *region {
            FixedRegion::Below(y) => model.fix_nodes_where(|p| p[1] < y as f64),
            FixedRegion::Box { min, max } => {
                model.fix_nodes_where(|p| (0..3).all(|k| p[k] >= min[k] as f64 && p[k] <= max[k] as f64))
            }
        };
    }
    Ok(model)
}

/// The GPU context a new body should use, if any.
fn choose_gpu(settings: &EfgSettings, gpu: &EfgGpu) -> Result<Option<Arc<GpuContext>>> {
    Ok(match (settings.backend, &gpu.context) {
        (Backend::Cpu, _) => None,
        (Backend::Gpu, Some(ctx)) => Some(ctx.clone()),
        (Backend::Gpu, None) => {
            if crate::gpu::gpu_required() {
                return Err(EfgError::NoGpu(format!("backend Gpu and EFG_REQUIRE_GPU=1: {}", gpu.note)));
            }
            error!("EFG: backend Gpu but no GPU ({}); falling back to the CPU", gpu.note);
            None
        }
        (Backend::Auto, Some(ctx)) => {
            let software = ctx.adapter.device_type == wgpu::DeviceType::Cpu;
            if software && !settings.allow_software_gpu {
                info!(
                    "EFG: the only adapter, {}, is a software one (slower than the CPU path): using the CPU \
                     (EfgSettings::allow_software_gpu uses it anyway)",
                    ctx.adapter.name
                );
                None
            } else {
                Some(ctx.clone())
            }
        }
        (Backend::Auto, None) => None,
    })
}

/// The cell size whose step fits `budget_ms` on the backend that will run the body
/// ([`crate::solver::cell_size_for_budget`]: a ~1,500-cell probe of the same body timed), logged.
fn budget_cell_size(
    shape: &Shape,
    body: &SoftBody,
    settings: &EfgSettings,
    gpu: Option<&Arc<GpuContext>>,
    volume: f64,
    budget_ms: f64,
) -> Result<f64> {
    let g = settings.gravity.as_dvec3().to_array();
    let e = crate::solver::cell_size_for_budget(
        |h| build_model::<f32>(shape, body, h),
        volume,
        settings.solver,
        g,
        gpu.map(|c| &**c),
        budget_ms,
    )?;
    info!(
        "EFG: frame budget {budget_ms} ms: probe {} cells took {:.3} ms per step ({} iterations{}) -> about {:.0} cells",
        e.probe_cells,
        e.probe_ms,
        e.probe_iterations,
        if e.capped { ", at the cap" } else { "" },
        e.target_cells
    );
    Ok(e.cell_size)
}

/// The cell size an accuracy target asks for (see [`Resolution::AccuracyTarget`]).
fn accuracy_cell_size(shape: &Shape, body: &SoftBody, settings: &EfgSettings, volume: f64, target: f64) -> Result<f64> {
    let t0 = Instant::now();
    let g = settings.gravity.as_dvec3().to_array();
    let est = crate::solver::cell_size_for_accuracy(|h| build_model::<f64>(shape, body, h), volume, g, target)?;
    info!(
        "EFG: accuracy target {:.2}%: probes {} / {} cells (compliance {:.4e} / {:.4e} J, limit {:.4e} J, error {:.2}% / \
         {:.2}%) -> h = {:.1} mm, about {:.0} cells; {:.0} ms",
        target * 100.0,
        est.probe_cells[0],
        est.probe_cells[1],
        est.probe_compliance[0],
        est.probe_compliance[1],
        est.limit,
        100.0 * est.predicted_error(est.probe_cell_size[0]),
        100.0 * est.predicted_error(est.probe_cell_size[1]),
        est.cell_size * 1e3,
        volume / est.cell_size.powi(3),
        t0.elapsed().as_secs_f64() * 1e3
    );
    Ok(est.cell_size)
}

fn is_translation(m: &DMat4) -> bool {
    let r = DMat3::from_mat4(*m);
    (r - DMat3::IDENTITY).to_cols_array().iter().all(|c| c.abs() < 1e-12)
}

fn translate(s: &Shape, t: DVec3) -> Shape {
    let add = |p: [f64; 3]| (DVec3::from(p) + t).to_array();
    match s {
        Shape::Cuboid { min, max } => Shape::Cuboid { min: add(*min), max: add(*max) },
        Shape::Sphere { center, radius } => Shape::Sphere { center: add(*center), radius: *radius },
        Shape::Torus { center, major, minor } => Shape::Torus { center: add(*center), major: *major, minor: *minor },
        Shape::Mesh(m) => Shape::Mesh(TriMesh::new(m.positions.iter().map(|p| add(*p)).collect(), m.triangles.clone())),
    }
}

/// The triangles of a Bevy mesh with coincident vertices welded (UV seams split vertices that a
/// closed surface shares), positions transformed by `m`. Returns the welded mesh and, per Bevy
/// vertex, its welded vertex.
pub(crate) fn weld_mesh(mesh: &Mesh, m: &DMat4, flip: bool) -> Result<(TriMesh, Vec<u32>)> {
    if mesh.primitive_topology() != PrimitiveTopology::TriangleList {
        return Err(EfgError::InvalidShape(format!(
            "the mesh must be a triangle list, not {:?}",
            mesh.primitive_topology()
        )));
    }
    let positions = match mesh.try_attribute(Mesh::ATTRIBUTE_POSITION) {
        Ok(VertexAttributeValues::Float32x3(p)) => p,
        Ok(_) => return Err(EfgError::InvalidShape("mesh positions must be Float32x3".into())),
        Err(e) => return Err(EfgError::InvalidShape(format!("mesh positions: {e}"))),
    };
    let indices: Vec<u32> = match mesh.try_indices_option() {
        Ok(Some(Indices::U16(i))) => i.iter().map(|&i| i as u32).collect(),
        Ok(Some(Indices::U32(i))) => i.clone(),
        Ok(None) => (0..positions.len() as u32).collect(),
        Err(e) => return Err(EfgError::InvalidShape(format!("mesh indices: {e}"))),
    };
    if !indices.len().is_multiple_of(3) || indices.iter().any(|&i| i as usize >= positions.len()) {
        return Err(EfgError::InvalidShape("mesh indices are not whole triangles of its vertices".into()));
    }
    if positions.iter().flatten().any(|c| !c.is_finite()) {
        return Err(EfgError::NonFiniteInput("mesh vertex positions".into()));
    }
    // Seams duplicate positions exactly: the core's weld (on the transformed positions, which
    // are equal wherever the input's are) gives the surface and each Bevy vertex's welded vertex.
    let world = positions.iter().map(|p| m.transform_point3(Vec3::from(*p).as_dvec3()).to_array()).collect();
    let tris = indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect();
    let (mut tri, weld) = TriMesh::new(world, tris).welded();
    if flip {
        tri.triangles.iter_mut().for_each(|t| t.swap(1, 2));
    }
    // closed or not: the build decides what an open mesh gets (SoftBody::open_mesh)
    tri.defects()?;
    Ok((tri, weld))
}

fn flip_indices(mesh: &mut Mesh) -> Result<()> {
    let err = |e| EfgError::InvalidShape(format!("mesh indices: {e}"));
    match mesh.try_indices_mut_option().map_err(err)? {
        Some(Indices::U16(i)) => i.chunks_exact_mut(3).for_each(|t| t.swap(1, 2)),
        Some(Indices::U32(i)) => i.chunks_exact_mut(3).for_each(|t| t.swap(1, 2)),
        None => {
            let n = mesh.count_vertices() as u32;
            let mut i: Vec<u32> = (0..n).collect();
            i.chunks_exact_mut(3).for_each(|t| t.swap(1, 2));
            mesh.try_insert_indices(Indices::U32(i)).map_err(err)?;
        }
    }
    Ok(())
}
