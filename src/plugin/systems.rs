//! The per-step systems: settings, grasping, cutting, stepping, sleeping, writeback, fragments.

use std::time::Instant;

use bevy::math::DVec3;
use bevy::mesh::Indices;
use bevy::prelude::*;

use super::*;
use crate::cut::Pose;

/// A piece of a body: which entity shows it (the body's own for piece 0) and a node of it, to
/// follow the piece through later cuts (which renumber pieces, largest first).
#[derive(Debug, Clone)]
pub(crate) struct Piece {
    pub(crate) entity: Entity,
    mesh: Handle<Mesh>,
    /// A node of the piece (follows it through renumbering).
    pub(crate) anchor: u32,
}

fn pose_of(t: &GlobalTransform) -> Pose {
    let (_, r, tr) = t.to_scale_rotation_translation();
    Pose::new(tr.as_dvec3(), r.as_dquat())
}

/// The share of the way from where a tool was at the last step to where its transform puts it
/// that this step moves it ([`EfgSettings::spread_tool_motion`]; off: the whole way), and
/// whether this is the last fixed step the frame runs. In [`FixedUpdate`] (the default
/// schedule) a slow frame runs several fixed steps after one transform update: each then moves
/// the tool by the step over the fixed time the frame has still to run, so the motion is spread
/// over the frame's steps (the last leaves what is under a step's worth for the next frame); one
/// step a frame moves it the whole way, as does any other schedule. `tumor_resection` with its
/// scripted blade moved only every 5th step (the motion of a slow frame jumped in its first
/// step) left 10 render triangles across the two pieces and surface edges stretched 112x across
/// the slit, against none and 2.6x with the blade moving every step.
pub(crate) fn step_share(settings: &EfgSettings, schedule: Option<&EfgSchedule>, fixed: &Time<Fixed>) -> StepShare {
    let whole = StepShare { share: 1.0, last_of_frame: true };
    if !settings.spread_tool_motion || schedule.is_some_and(|s| s.0 != FixedUpdate.intern()) {
        return whole;
    }
    // the fixed clock has already advanced over this step: what it has still to run is its
    // overstep, and it runs another step while that holds a whole one (`Duration`s, exact)
    let (step, left) = (fixed.timestep(), fixed.overstep());
    if step.is_zero() || left.is_zero() {
        return whole;
    }
    let (s, l) = (step.as_secs_f64(), left.as_secs_f64());
    StepShare { share: s / (s + l), last_of_frame: left < step }
}

/// How a tool follows its transform over a frame's fixed steps: [`step_share`] assumes the
/// transform moves once a frame (in `Update`, by hand or by a rapier body); a tool whose
/// transform moves between two fixed steps of one frame is driven in the fixed loop itself, and
/// from then on follows it the whole way every step (spread, it would chase a moving target and
/// jump at the frame's last step: 2.28 steps' motion there in a frame of five).
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct ToolFollow {
    /// The tool's transform at the last step.
    seen: Option<Pose>,
    /// Its transform has moved between two steps of one frame.
    in_fixed_loop: bool,
}

impl ToolFollow {
    /// This step's share for a tool whose transform puts it at `target`; `mid_frame`: the last
    /// step was not its frame's last.
    pub(crate) fn share(&mut self, target: Pose, frame: StepShare, mid_frame: bool) -> StepShare {
        if mid_frame && self.seen.is_some_and(|s| s != target) {
            self.in_fixed_loop = true;
        }
        self.seen = Some(target);
        if self.in_fixed_loop { StepShare { share: 1.0, last_of_frame: true } } else { frame }
    }
}

/// What [`step_share`] says of a fixed step.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StepShare {
    /// The share of the way to the tool's transform this step moves it (1: the whole way).
    pub share: f64,
    /// No further fixed step runs before the next transform update.
    pub last_of_frame: bool,
}

/// A tool's pose this step: a share ([`step_share`]) of the way from where it was at the last
/// step (`at`) to `target`.
fn toward(at: Option<Pose>, target: Pose, share: f64) -> Pose {
    match at {
        Some(l) if l.is_valid() && share < 1.0 => l.lerp(&target, share),
        _ => target,
    }
}

/// Pushes live settings changes (solver) into the bodies.
pub(crate) fn apply_settings(settings: Res<EfgSettings>, mut bodies: Query<(Entity, &mut EfgBodyState)>) {
    if !settings.is_changed() || settings.is_added() {
        return;
    }
    for (e, mut b) in &mut bodies {
        if let Err(err) = b.sim.get().set_solver(settings.solver) {
            error!("EFG body {e}: solver settings refused: {err}");
        }
        b.wake = true;
    }
}

/// Closes and opens graspers; held nodes follow their grasper; the force on each grasper.
pub(crate) fn grasp(
    settings: Res<EfgSettings>,
    schedule: Option<Res<EfgSchedule>>,
    fixed: Res<Time<Fixed>>,
    mut graspers: Query<(&mut Grasper, &Transform, &GlobalTransform, Has<ChildOf>)>,
    mut bodies: Query<(Entity, &mut EfgBodyState)>,
    mut mid_frame: Local<bool>,
) {
    let gravity = settings.gravity.as_dvec3().to_array();
    let frame = step_share(&settings, schedule.as_deref(), &fixed);
    let was_mid_frame = std::mem::replace(&mut *mid_frame, !frame.last_of_frame);
    for (mut g, l, t, child) in &mut graspers {
        // the force from the state the last step left (before the nodes move again)
        let mut force = Some(DVec3::ZERO);
        for (e, nodes) in &g.held {
            let Ok((_, mut b)) = bodies.get_mut(*e) else { continue };
            let ids: Vec<u32> = nodes.iter().map(|(n, _)| *n).collect();
            force = match (force, b.sim.get().held_force(&ids, gravity)) {
                (Some(f), Some(h)) => Some(f + DVec3::from(h)),
                _ => None,
            };
        }
        g.force = force.map(|f| f.as_vec3());
        let target = pose_of(&world_transform(l, t, child));
        if !target.is_valid() {
            g.at = None;
            continue;
        }
        let share = g.follow.share(target, frame, was_mid_frame).share;
        let pose = toward(g.at, target, share);
        g.at = Some(pose);
        if g.closed && g.held.is_empty() {
            let r = g.radius.max(0.0) as f64;
            for (e, mut b) in &mut bodies {
                let c = pose.translation.to_array();
                // the nodes' current positions within r (rest within r + the largest displacement)
                let reach = r + b.cell_size * 4.0;
                let sim = b.sim.get();
                let mut near: Vec<(f64, u32, DVec3)> = Vec::new();
                for n in sim.nodes_within(c, reach) {
                    if sim.is_fixed(n as usize) {
                        continue;
                    }
                    let x = DVec3::from(sim.rest_node(n as usize)) + DVec3::from(sim.displacement(n as usize));
                    let d = x.distance(pose.translation);
                    if d <= r {
                        near.push((d, n, x));
                    }
                }
                // The jaws close on one piece: that of the node nearest their centre (a piece cut
                // off beside it is not dragged along, nor is the body across a kerf).
                let piece =
                    near.iter().min_by(|a, b| a.0.total_cmp(&b.0)).and_then(|&(_, n, _)| sim.node_piece(n as usize));
                let held: Vec<(u32, Vec3)> = near
                    .into_iter()
                    .filter(|&(_, n, _)| piece.is_some() && sim.node_piece(n as usize) == piece)
                    .map(|(_, n, x)| (n, (pose.rotation.inverse() * (x - pose.translation)).as_vec3()))
                    .collect();
                if !held.is_empty() {
                    b.wake = true;
                    g.held.push((e, held));
                }
            }
        } else if !g.closed && !g.held.is_empty() {
            for (e, nodes) in std::mem::take(&mut g.held) {
                if let Ok((_, mut b)) = bodies.get_mut(e) {
                    for (n, _) in nodes {
                        if let Err(err) = b.sim.get().hold(n as usize, None) {
                            error!("EFG body {e}: release: {err}");
                        }
                    }
                    b.wake = true;
                }
            }
        }
        for (e, nodes) in &g.held {
            let Ok((_, mut b)) = bodies.get_mut(*e) else { continue };
            for &(n, local) in nodes {
                let x = pose.translation + pose.rotation * local.as_dvec3();
                let d = x - DVec3::from(b.sim.get().rest_node(n as usize));
                if let Err(err) = b.sim.get().hold(n as usize, Some(d.to_array())) {
                    error!("EFG body {e}: grasp: {err}");
                }
            }
            b.wake = true;
        }
    }
}

/// Cuts every body a tool's blade swept through since its last cut.
pub(crate) fn cut_bodies(
    settings: Res<EfgSettings>,
    schedule: Option<Res<EfgSchedule>>,
    fixed: Res<Time<Fixed>>,
    mut tools: Query<(Entity, &mut CuttingTool, &Transform, &GlobalTransform, Has<ChildOf>)>,
    mut bodies: Query<(Entity, &mut EfgBodyState)>,
    mut cuts: MessageWriter<BodyCut>,
    mut mid_frame: Local<bool>,
) {
    let frame = step_share(&settings, schedule.as_deref(), &fixed);
    let was_mid_frame = std::mem::replace(&mut *mid_frame, !frame.last_of_frame);
    for (tool, mut ct, l, t, child) in &mut tools {
        let target = pose_of(&world_transform(l, t, child));
        let StepShare { share, last_of_frame } = ct.follow.share(target, frame, was_mid_frame);
        // a disabled tool is where its transform is: a stroke starts there
        let before = ct.at;
        let pose = if ct.enabled { toward(ct.at, target, share) } else { target };
        ct.at = Some(pose);
        // the sweep this step: from the last cut to here; once disabled, the sweep a spread
        // blade had deferred (up to half a cell) is cut first, then the stroke ends
        let (from, pose, ending) = if ct.enabled {
            let Some(from) = ct.last else {
                ct.last = Some(pose);
                ct.edges.clear();
                continue;
            };
            (from, pose, false)
        } else {
            match (ct.last, before) {
                (Some(l), Some(b)) if l != b && l.is_valid() && b.is_valid() => (l, b, true),
                _ => {
                    ct.last = Some(pose);
                    ct.edges.clear(); // a new stroke when it is enabled again
                    continue;
                }
            }
        };
        // the sweep's bounds
        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        let mut travel = 0.0f64;
        for p in ct.blade.points() {
            let (a, b) = (from.apply(*p), pose.apply(*p));
            travel = travel.max(a.distance(b));
            for q in [a, b] {
                lo = lo.min(q);
                hi = hi.max(q);
            }
        }
        if !lo.is_finite() || !hi.is_finite() {
            warn!("EFG tool {tool}: non-finite pose; not cutting");
            ct.last = None;
            ct.at = None;
            ct.edges.clear();
            continue;
        }
        let near = |b: &EfgBodyState| {
            let (blo, bhi) = b.bounds();
            let m = b.cell_size;
            !(0..3).any(|k| lo[k] > bhi[k] as f64 + m || hi[k] < blo[k] as f64 - m)
        };
        // Spread over a slow frame's steps, the blade cuts once it has travelled half a cell of
        // the finest body it nears since its last cut, or at the frame's last step: a share a
        // step of 2.5 mm against 12.6 mm cells had cut strips of 5:1 (`cut::sweep::refine` cuts
        // at least one row of quads a call), each mapped at its own step's deformation.
        if !ending && share < 1.0 && !last_of_frame {
            let finest = bodies.iter().filter(|(_, b)| near(b)).map(|(_, b)| b.cell_size).fold(f64::INFINITY, f64::min);
            if finest.is_finite() && travel < 0.5 * finest {
                continue; // the sweep goes on from `ct.last` next step
            }
        }
        ct.last = Some(if ending { target } else { pose });
        for (body, mut b) in &mut bodies {
            if !near(&b) {
                ct.edges.remove(&body);
                continue;
            }
            let t0 = Instant::now();
            let ct = &mut *ct;
            let edge = ct.edges.entry(body).or_default();
            match b.sim.get().cut(&ct.blade, &from, &pose, &ct.settings, edge) {
                Ok(r) => {
                    let ms = t0.elapsed().as_secs_f64() * 1e3;
                    b.stats.cut_ms += ms;
                    if r.triangles_added > 0 {
                        let up = b.sim.get().upload_bytes();
                        if up.batched > 0 {
                            // the last cut that changed rows (a sweep past the tissue changes none)
                            b.stats.upload_batched = up.batched;
                            b.stats.upload_full = up.full;
                        }
                        b.wake = true;
                        // the surface is split anew with every cut triangle: its mesh follows
                        b.topology_changed = true;
                        b.topology_generation += 1;
                        b.stats.pieces = r.fragments.len();
                        b.fragments = r.fragments.clone();
                        cuts.write(BodyCut {
                            body,
                            tool,
                            triangles_added: r.triangles_added,
                            pieces: r.fragments.len(),
                        });
                    }
                }
                Err(err) => {
                    edge.clear();
                    warn!("EFG tool {tool} on body {body}: cut refused: {err}");
                    // start afresh from the current pose next step
                }
            }
        }
        if ending {
            ct.edges.clear(); // a new stroke when it is enabled again
        }
    }
}

/// Advances every awake body by the schedule's time step.
pub(crate) fn step_bodies(
    time: Res<Time>,
    settings: Res<EfgSettings>,
    mut frame: ResMut<EfgFrameStats>,
    mut bodies: Query<(Entity, &mut EfgBodyState)>,
) {
    let dt = (time.delta_secs()).min(settings.max_dt) as f64;
    *frame = EfgFrameStats::default();
    if settings.paused || dt <= 0.0 {
        return;
    }
    let g = settings.gravity.as_dvec3().to_array();
    for (e, mut b) in &mut bodies {
        let b = &mut *b;
        if b.stats.sleeping && !b.wake {
            continue;
        }
        if b.wake {
            b.stats.sleeping = false;
            b.still_steps = 0;
            b.wake = false;
        }
        match b.sim.get().step(dt, g) {
            Ok(s) => {
                b.stats.step = s;
                frame.bodies += 1;
                frame.step_ms += s.ms;
                frame.cut_ms += b.stats.cut_ms;
                frame.iterations = frame.iterations.max(s.iterations);
                frame.uploaded_bytes += s.uploaded_bytes;
                frame.downloaded_bytes += s.downloaded_bytes;
            }
            Err(err) => {
                error!("EFG body {e}: step failed: {err}");
                continue;
            }
        }
        std::mem::swap(&mut b.previous, &mut b.positions);
        let t_surface = Instant::now();
        if let Err(err) = b.sim.get().vertex_positions(&mut b.positions) {
            error!("EFG body {e}: {err}");
        }
        b.stats.surface_ms = t_surface.elapsed().as_secs_f64() * 1e3;
        b.moved = true;
        // sleep: the surface moved less than `speed * dt` everywhere for `steps` steps
        let limit = settings.sleep.speed as f64 * dt;
        // (a NaN is the farthest of all: such a body is not still)
        let farthest_sq = b
            .positions
            .iter()
            .zip(&b.previous)
            .map(|(a, p)| Vec3::from(*a).distance_squared(Vec3::from(*p)))
            .fold(0.0f32, |m, d| if d.is_nan() { f32::INFINITY } else { m.max(d) });
        let still = farthest_sq as f64 <= limit * limit;
        if !b.topology_changed && b.positions.len() == b.previous.len() {
            b.stats.largest_vertex_step = b.stats.largest_vertex_step.max(farthest_sq.sqrt());
        }
        b.still_steps = if still { b.still_steps + 1 } else { 0 };
        if settings.sleep.enabled && b.still_steps >= settings.sleep.steps {
            b.stats.sleeping = true;
        }
        b.stats.cut_ms = 0.0;
    }
}

/// Writes positions and normals into the meshes of bodies that moved; rebuilds indices (and the
/// fragment entities) after a cut changed the topology.
pub(crate) fn writeback(
    mut commands: Commands,
    mut bodies: Query<(Entity, &mut EfgBodyState)>,
    mut meshes: ResMut<Assets<Mesh>>,
    mut separated: MessageWriter<FragmentSeparated>,
) {
    for (e, mut b) in &mut bodies {
        let b = &mut *b;
        b.stats.mesh_upload_bytes = 0;
        if !b.moved && !b.topology_changed {
            continue;
        }
        let t0 = Instant::now();
        if b.positions.len() != b.sim.get().vertex_count() {
            // a cut changed the surface since the last step (paused, say)
            if let Err(err) = b.sim.get().vertex_positions(&mut b.positions) {
                error!("EFG body {e}: {err}");
                continue;
            }
        }
        let recut = b.topology_changed;
        if recut {
            b.topology_changed = false;
            repartition(&mut commands, e, b, &mut meshes, &mut separated);
        }
        b.moved = false;
        if b.on_device && b.sim.get().device_surface().is_some() {
            // the render world writes positions and normals on the device (not so between a
            // cut and the step that syncs the device, e.g. while paused: then the CPU path)
            b.stats.writeback_ms = t0.elapsed().as_secs_f64() * 1e3;
            continue;
        }
        let pos: Vec<[f32; 3]> = b.vertex_map.iter().map(|&v| b.positions[v as usize]).collect();
        let nor: Vec<[f32; 3]> = if b.cap_from < b.vertex_map.len() {
            // a sharp rim: the skin's normals from the skin alone, the caps' from the caps
            let sim = b.sim.get();
            let (skin, cap) =
                crate::surface::split_normals(&b.positions, &sim.rest_mesh().triangles, sim.cap_triangles());
            b.vertex_map
                .iter()
                .enumerate()
                .map(|(i, &v)| if i < b.cap_from { skin[v as usize] } else { cap[v as usize] })
                .collect()
        } else {
            let normals = match b.sim.get().vertex_normals(&b.positions) {
                Ok(n) => n,
                Err(err) => {
                    error!("EFG body {e}: {err}");
                    continue;
                }
            };
            b.vertex_map.iter().map(|&v| normals[v as usize]).collect()
        };
        let handles = std::iter::once(b.mesh.clone()).chain(b.pieces.iter().skip(1).map(|p| p.mesh.clone()));
        for h in handles {
            if let Some(mut m) = meshes.get_mut(&h) {
                let ok = m.try_insert_attribute(Mesh::ATTRIBUTE_POSITION, pos.clone()).is_ok()
                    && m.try_insert_attribute(Mesh::ATTRIBUTE_NORMAL, nor.clone()).is_ok();
                if ok {
                    if !recut {
                        // (after a cut the mesh was replaced this frame, and counted then)
                        b.stats.mesh_upload_bytes += mesh_bytes(&m);
                    }
                } else {
                    warn!("EFG body {e}: its mesh data is not in the main world (RenderAssetUsages); not updated");
                }
            }
        }
        b.stats.writeback_ms = t0.elapsed().as_secs_f64() * 1e3;
    }
}

/// After a cut: which piece each triangle belongs to; piece 0 stays on the body's entity, the
/// others get (or keep) their own entity and mesh; dust (nodes the cut dropped) is hidden.
fn repartition(
    commands: &mut Commands,
    body: Entity,
    b: &mut EfgBodyState,
    meshes: &mut Assets<Mesh>,
    separated: &mut MessageWriter<FragmentSeparated>,
) {
    const NONE: u32 = crate::sim::NO_LABEL;
    // the pieces the last cut reported (the cut already labelled them)
    let fragments = b.fragments.clone(); // node lists are shared (`Arc`), so this is cheap
    if fragments.is_empty() {
        return;
    }
    let mut node_piece = vec![NONE; b.sim.get().node_count()];
    for (k, f) in fragments.iter().enumerate() {
        for &n in f.nodes.iter() {
            node_piece[n as usize] = k as u32;
        }
    }
    // a vertex belongs to the piece of its heaviest node
    let vertex_piece =
        crate::sim::vertex_labels(&**b.sim.get(), |n| Some(node_piece[n as usize]).filter(|&p| p != NONE));
    if b.generated || b.sim.get().vertex_count() != b.base_vertices {
        regenerate(b, meshes);
    }
    let Some(base) = meshes.get(&b.mesh).cloned() else { return };
    // Whole connected components of the surface go to one piece each (the majority of their
    // vertices' pieces), so that every piece's mesh is closed when the surface is.
    let all = &b.all_indices;
    let sv = |i: u32| b.vertex_map[i as usize];
    let tris: Vec<[u32; 3]> = all.chunks_exact(3).map(|t| [sv(t[0]), sv(t[1]), sv(t[2])]).collect();
    let tri_piece = crate::sim::triangle_pieces(&tris, &vertex_piece);
    // a triangle across two pieces is drawn by neither (it would stretch across the gap)
    let straddling = tris.iter().filter(|t| crate::sim::straddles(t, &vertex_piece)).count();
    if straddling > 0 && straddling != b.stats.straddling_triangles {
        debug!("EFG body {body}: {straddling} render triangles across two pieces left out of the pieces' meshes");
    }
    b.stats.straddling_triangles = straddling;
    let mut per_piece: Vec<Vec<u32>> = vec![Vec::new(); fragments.len().max(1)];
    for (t, &piece) in all.chunks_exact(3).zip(&tri_piece) {
        if piece != NONE {
            per_piece[piece as usize].extend_from_slice(t);
        }
    }
    // follow existing pieces through the renumbering by their anchor node
    let old = std::mem::take(&mut b.pieces);
    let mut new_pieces: Vec<Piece> = Vec::with_capacity(per_piece.len());
    for (k, idx) in per_piece.into_iter().enumerate() {
        let anchor = fragments.get(k).and_then(|f| f.nodes.first().copied()).unwrap_or(0);
        let existing = if k == 0 {
            Some(Piece { entity: body, mesh: b.mesh.clone(), anchor })
        } else {
            old.iter()
                .skip(1)
                .find(|p| node_piece.get(p.anchor as usize) == Some(&(k as u32)))
                .filter(|p| !new_pieces.iter().any(|q| q.entity == p.entity))
                .cloned()
        };
        let piece = match existing {
            Some(p) => p,
            None => {
                let mut m = base.clone();
                m.insert_indices(Indices::U32(Vec::new()));
                b.stats.mesh_upload_bytes += mesh_bytes(&m);
                let mesh = meshes.add(m);
                let entity = commands.spawn((Mesh3d(mesh.clone()), Transform::IDENTITY, EfgFragment { body })).id();
                let f = &fragments[k];
                separated.write(FragmentSeparated { body, fragment: entity, mass: f.mass, nodes: f.nodes.len() });
                Piece { entity, mesh, anchor }
            }
        };
        if let Some(mut m) = meshes.get_mut(&piece.mesh) {
            m.insert_indices(Indices::U32(idx));
        }
        new_pieces.push(Piece { anchor, ..piece });
    }
    // pieces that vanished (became dust)
    for p in old.iter().skip(1) {
        if !new_pieces.iter().any(|q| q.entity == p.entity) {
            commands.entity(p.entity).despawn();
        }
    }
    b.pieces = new_pieces;
}

/// UVs of the cut faces' own vertices (`copy_of`: surface vertex -> its copy's index, `first`
/// to `first + count`): each vertex's rest position projected on the
/// plane of the cut sheet there (the area-weighted rest normal of its cap triangles), one UV
/// unit per `scale` metres, the plane's axes chosen once per face (cap triangles joined by
/// their vertices). On a flat face the map keeps lengths and areas (a texture of the tissue's
/// inside shows undistorted); a curved sheet is mapped vertex by vertex, each in its own plane,
/// so it stretches the texture where the sheet bends.
fn cap_uvs(
    mesh: &crate::model::TriMesh,
    caps: std::ops::Range<usize>,
    copy_of: &std::collections::HashMap<u32, u32>,
    first: usize,
    count: usize,
    scale: f32,
) -> Vec<[f32; 2]> {
    let at = |v: u32| bevy::math::DVec3::from(mesh.positions.get(v as usize).copied().unwrap_or_default());
    let mut normal = vec![bevy::math::DVec3::ZERO; count];
    let mut rest = vec![bevy::math::DVec3::ZERO; count];
    // the faces: cap triangles joined through their shared vertices
    let mut faces = crate::math::UnionFind::new(count);
    let slot = |v: u32| copy_of.get(&v).and_then(|&i| (i as usize).checked_sub(first)).filter(|&k| k < count);
    for tri in mesh.triangles.get(caps).unwrap_or_default() {
        let [a, b, c] = tri.map(at);
        let n = (b - a).cross(c - a);
        let ks: Vec<usize> = tri.iter().filter_map(|&v| slot(v)).collect();
        for &v in tri {
            if let Some(k) = slot(v) {
                normal[k] += n;
                rest[k] = at(v);
            }
        }
        for w in ks.windows(2) {
            faces.union(w[0] as u32, w[1] as u32);
        }
    }
    let mut face_normal = vec![bevy::math::DVec3::ZERO; count];
    for k in 0..count {
        let root = faces.find(k as u32) as usize;
        face_normal[root] += normal[k];
    }
    let scale = f64::from(scale);
    (0..count)
        .map(|k| {
            let face = face_normal[faces.find(k as u32) as usize].normalize_or(bevy::math::DVec3::Z);
            // a vertex where the face's normals cancel (a crack tip's loop) takes the face's
            let n = normal[k].try_normalize().filter(|n| n.dot(face) > 0.0).unwrap_or(face);
            // the first UV axis: a world axis chosen once per face by its normal's dominant
            // component (per vertex, two near-tied components would flip it across a flat
            // face), turned into the vertex's plane
            let a = face.abs();
            let axis = if a.x >= a.y && a.x >= a.z { bevy::math::DVec3::Z } else { bevy::math::DVec3::X };
            let t = (axis - n * axis.dot(n)).normalize_or(bevy::math::DVec3::Y);
            let s = n.cross(t);
            let x = rest[k];
            [(x.dot(t) / scale) as f32, (x.dot(s) / scale) as f32]
        })
        .collect()
}

/// Once a cut has split the surface, the body's mesh is generated from the surface itself (its
/// vertices, the cut's new ones included, and its triangles); UVs follow each vertex's origin.
/// The cut faces get their own copies of their vertices (after the surface's: `cap_from`), so
/// they are shaded with their own normals, take the colour of what is inside the body there
/// (a coloured region's, else the interior colour) and UVs of their own ([`cap_uvs`]).
fn regenerate(b: &mut EfgBodyState, meshes: &mut Assets<Mesh>) {
    let sim = b.sim.get();
    let nv = sim.vertex_count();
    let caps = sim.cap_triangles();
    let mut copy_of: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
    let mut cap_src: Vec<u32> = Vec::new();
    let mut all: Vec<u32> = Vec::with_capacity(sim.rest_mesh().triangles.len() * 3);
    for (t, tri) in sim.rest_mesh().triangles.iter().enumerate() {
        if caps.contains(&t) {
            for &v in tri {
                let i = *copy_of.entry(v).or_insert_with(|| {
                    cap_src.push(v);
                    (nv + cap_src.len() - 1) as u32
                });
                all.push(i);
            }
        } else {
            all.extend_from_slice(tri);
        }
    }
    let vertex_map: Vec<u32> = (0..nv as u32).chain(cap_src.iter().copied()).collect();
    let mut m = Mesh::new(bevy::mesh::PrimitiveTopology::TriangleList, bevy::asset::RenderAssetUsages::default());
    let pos: Vec<[f32; 3]> =
        vertex_map.iter().map(|&v| b.positions.get(v as usize).copied().unwrap_or_default()).collect();
    m.insert_attribute(Mesh::ATTRIBUTE_POSITION, pos);
    m.insert_attribute(Mesh::ATTRIBUTE_NORMAL, vec![[0.0f32, 1.0, 0.0]; vertex_map.len()]);
    // each vertex copies the attributes of the uncut vertex it came from
    let by_origin = |base: &[[f32; 2]]| -> Vec<[f32; 2]> {
        vertex_map
            .iter()
            .map(|&v| base.get(sim.vertex_origin(v as usize) as usize).copied().unwrap_or([0.0; 2]))
            .collect()
    };
    if let Some(uv) = &b.uv {
        let mut uvs = by_origin(uv);
        // the cut faces: their own UVs, not their origins' (which would stretch one skin texel
        // over the face)
        let cap_uv = cap_uvs(sim.rest_mesh(), caps.clone(), &copy_of, nv, cap_src.len(), b.interior_uv_scale);
        uvs[nv..].copy_from_slice(&cap_uv);
        m.insert_attribute(Mesh::ATTRIBUTE_UV_0, uvs);
    }
    // the skin keeps its colours (white where the source had none: the material shows), the cut
    // faces take the interior's
    let colors: Vec<[f32; 4]> = vertex_map
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            if i >= nv {
                // what is inside the body there: a region's colour, or the tissue's
                let x = sim.rest_mesh().positions.get(v as usize).copied().unwrap_or_default();
                b.region_colors.iter().rev().find(|(r, _)| r.contains(x)).map_or(b.interior_color, |(_, c)| *c)
            } else {
                b.colors
                    .as_ref()
                    .and_then(|c| c.get(sim.vertex_origin(v as usize) as usize).copied())
                    .unwrap_or([1.0; 4])
            }
        })
        .collect();
    m.insert_attribute(Mesh::ATTRIBUTE_COLOR, colors);
    m.insert_indices(Indices::U32(all.clone()));
    for h in std::iter::once(b.mesh.clone()).chain(b.pieces.iter().skip(1).map(|p| p.mesh.clone())) {
        if let Some(mut slot) = meshes.get_mut(&h) {
            *slot = m.clone();
            b.stats.mesh_upload_bytes += mesh_bytes(&m);
        }
    }
    b.all_indices = all;
    b.cap_from = if cap_src.is_empty() { usize::MAX } else { nv };
    b.vertex_map = vertex_map;
    b.map_generation += 1;
    b.generated = true;
}

/// Keeps each device-mapped body's [`super::render::DeviceMesh`] current for the render world:
/// the surface's device buffers (made again when a long session outgrows them), the meshes
/// showing the body, and the Bevy vertex -> surface vertex map on the device, uploaded again
/// only after a cut changed it.
#[cfg(feature = "render")]
pub(crate) fn update_device_meshes(
    mut bodies: Query<(Entity, &mut EfgBodyState, &mut super::render::DeviceMesh)>,
    gpu: Res<super::EfgGpu>,
) {
    use wgpu::util::DeviceExt;
    let Some(ctx) = &gpu.context else { return };
    for (e, mut b, mut d) in &mut bodies {
        let b = &mut *b;
        let sim = b.sim.get();
        d.surface = sim.device_surface();
        let vertices = sim.vertex_count();
        if d.map.is_none() || d.map_generation != b.map_generation {
            if b.vertex_map.iter().any(|&v| v as usize >= vertices) {
                if d.map_refused != Some(b.map_generation) {
                    error!("EFG body {e}: its mesh names a surface vertex past the surface; not drawn from the device");
                    d.map_refused = Some(b.map_generation);
                }
                d.map = None;
                d.ready = false;
                continue;
            }
            let map: &[u32] = if b.vertex_map.is_empty() { &[0] } else { &b.vertex_map };
            d.map = Some(ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("efg_vertex_map"),
                contents: bytemuck::cast_slice(map),
                usage: wgpu::BufferUsages::STORAGE,
            }));
            d.vertices = b.vertex_map.len() as u32;
            d.cap_from = b.cap_from.min(u32::MAX as usize) as u32;
            d.map_generation = b.map_generation;
        }
        d.ready = d.surface.as_ref().is_some_and(|s| s.vertices as usize == vertices);
        d.meshes.clear();
        d.meshes.push(b.mesh.id());
        d.meshes.extend(b.pieces.iter().skip(1).map(|p| p.mesh.id()));
    }
}

/// The bytes Bevy uploads for `m` when the asset changed: its interleaved vertices and its
/// indices (the renderer re-uploads a changed mesh whole). The mesh's data must be in the main
/// world.
fn mesh_bytes(m: &Mesh) -> u64 {
    let indices = match m.try_indices_option() {
        Ok(Some(Indices::U16(i))) => i.len() * 2,
        Ok(Some(Indices::U32(i))) => i.len() * 4,
        _ => 0,
    };
    let vertices = m.count_vertices() * m.get_vertex_size() as usize;
    (vertices + indices) as u64
}

/// A mesh's triangle indices as u32 (a list without indices counts its vertices in order).
pub(crate) fn indices_of(m: &Mesh) -> Vec<u32> {
    match m.try_indices_option() {
        Ok(Some(Indices::U16(i))) => i.iter().map(|&i| i as u32).collect(),
        Ok(Some(Indices::U32(i))) => i.clone(),
        _ => (0..m.count_vertices() as u32).collect(),
    }
}
