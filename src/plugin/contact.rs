//! Two-way contact between rapier colliders and the bodies' nodes.
//!
//! After each step, every free node (not fixed, with mass) found inside a collider is pushed back
//! along the direction to the collider's nearest surface point, by its depth less its offset: a
//! node lying outside the rest surface (the offset, along the nearest surface vertex's normal)
//! may sink that far, so the rendered surface, not the node lattice, touches the collider. Its
//! velocity relative to the collider then loses its approaching normal part and, by Coulomb's
//! law, up to `mu` times that much of its tangential part (`mu` the mean of the body's friction
//! and the collider's [`Friction`] coefficient, taken as 0.5 where it has none). The corrections
//! are nodal: one pass over the nearby colliders, each seeing the corrections of those before it,
//! then added to the nodes' displacements and velocities at once. This is a projection, not a
//! penalty: it adds no stiffness, so it cannot make the step unstable whatever the time step or
//! the collider's speed.
//!
//! The momentum the velocity correction gives the body is taken from the collider: a dynamic
//! rigid body receives the opposite impulse at the contact point ([`ExternalImpulse`]), so
//! momentum is conserved. Every collider that touched a body gets [`ContactForce`]: the force and
//! torque the soft bodies applied to it over the last step (what a haptic device renders for a
//! tool).
//!
//! **Resting on static colliders.** A correction after the implicit step alone cannot carry a
//! resting body: the step does not see the collider, so the touching node layer is stopped after
//! each step while the layers above go on falling, and the layers pile up at the collider one
//! after another (a 4 cm block with 1 cm cells dropped 1 mm onto a rapier table ended with its
//! top 14 mm low, for E = 30 kPa and 300 kPa alike). So a node that touches a
//! static collider (no rigid body, or `RigidBody::Fixed`) is also *held* where the correction put
//! it through the next step: the implicit step then sees the support, and the tissue above rests
//! on it as its stiffness says (the same block's top within 0.04 mm of its static sag; the table
//! carries its weight to 0.1%). After the step a held node stays held while the force it puts on
//! the collider (its weight and the tissue's elastic force, quasi-static) presses into the
//! collider within the friction cone, and is released where the tissue pulls it off or drags it
//! harder than friction allows; the force of the held nodes is what the collider's
//! [`ContactForce`] reports for them. The GPU backend measures those forces on the CPU from the
//! step's readback (linear stiffness, over the points touching held nodes only) and uploads
//! only the holds that changed; both backends rest the block at the same height.

use std::time::Instant;

use bevy::math::DVec3;
use bevy::prelude::*;
use bevy_rapier3d::prelude::*;

use super::*;

/// The force and torque (about the collider's position) that soft bodies applied to this
/// collider during the last step; zero when nothing touched it.
#[derive(Component, Debug, Clone, Copy, PartialEq, Default, Reflect)]
#[reflect(Component)]
pub struct ContactForce {
    /// Force (N), world frame.
    pub force: Vec3,
    /// Torque (N m) about the collider's position.
    pub torque: Vec3,
    /// Body nodes that put a force on this collider in the last step (the field is named for the
    /// surface vertices an earlier version projected).
    pub vertices: usize,
}

/// A node resting on a static collider, held where it touches it through the next step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ContactHold {
    node: u32,
    collider: Entity,
    /// The collider's outward normal where the node touches it.
    normal: DVec3,
    /// Where it touches (world), for the torque.
    point: DVec3,
    /// The force the node put on the collider when last measured (N).
    force: DVec3,
}

/// Colliders with this component pass through soft bodies (a cutting tool's blade has it
/// implicitly).
#[derive(Component, Debug, Clone, Copy, Default, Reflect)]
#[reflect(Component)]
pub struct NoSoftContact;

/// Contact between bodies and rapier colliders.
pub struct EfgContactPlugin;

impl Plugin for EfgContactPlugin {
    fn build(&self, app: &mut App) {
        let s = app.world().get_resource::<EfgSchedule>().map(|s| s.0).unwrap_or_else(|| FixedUpdate.intern());
        // before rapier reads the impulses (rapier resets them after its step)
        app.register_type::<ContactForce>()
            .register_type::<NoSoftContact>()
            .configure_sets(s, EfgSystems::Contact.before(PhysicsSet::SyncBackend))
            .add_systems(s, contact.in_set(EfgSystems::Contact));
    }
}

type ColliderQuery<'a> = (
    Entity,
    &'a Collider,
    &'a Transform,
    &'a GlobalTransform,
    Has<ChildOf>,
    Option<&'a Friction>,
    Option<&'a RigidBody>,
    Option<&'a Velocity>,
    Option<&'a ReadMassProperties>,
);
/// A collider as the contact sees it: entity, shape, world transform, friction, rigid body,
/// velocity, mass properties.
type Near<'a> = (
    Entity,
    &'a Collider,
    GlobalTransform,
    Option<&'a Friction>,
    Option<&'a RigidBody>,
    Option<&'a Velocity>,
    Option<&'a ReadMassProperties>,
);
type ColliderFilter = (Without<Sensor>, Without<NoSoftContact>, Without<CuttingTool>, Without<EfgBodyState>);

#[allow(clippy::type_complexity)]
fn contact(
    time: Res<Time>,
    settings: Res<EfgSettings>,
    mut commands: Commands,
    colliders: Query<ColliderQuery, ColliderFilter>,
    mut impulses: Query<&mut ExternalImpulse>,
    mut forces: Query<&mut ContactForce>,
    mut bodies: Query<(Entity, &mut EfgBodyState)>,
    mut frame: ResMut<EfgFrameStats>,
) {
    let dt = time.delta_secs().min(settings.max_dt) as f64;
    if settings.paused || dt <= 0.0 {
        return;
    }
    let list: Vec<Near> = colliders
        .iter()
        .map(|(e, c, l, g, child, fr, rb, vel, mp)| (e, c, world_transform(l, g, child), fr, rb, vel, mp))
        .collect();
    let mut momentum = vec![(DVec3::ZERO, DVec3::ZERO, 0usize); list.len()];
    let gravity = settings.gravity.as_dvec3().to_array();
    for (e, mut b) in &mut bodies {
        let b = &mut *b;
        let t0 = Instant::now();
        // the nodes held on static colliders through this step: kept while the tissue presses
        // them onto the collider within the friction cone, released otherwise
        let mut released =
            if b.contact_holds.is_empty() { Vec::new() } else { keep_holds(e, b, &list, gravity, dt, &mut momentum) };
        let (lo, hi) = b.bounds();
        let margin = Vec3::splat(b.cell_size as f32);
        // colliders whose bounding sphere meets the body's bounds
        let near: Vec<usize> = (0..list.len())
            .filter(|&i| {
                let (_, c, t, ..) = &list[i];
                let a = c.raw.compute_local_aabb();
                let centre = t.transform_point((a.mins + a.maxs) * 0.5);
                let r = (a.maxs - a.mins).length() * 0.5 * t.scale().max_element();
                let closest = centre.clamp(lo - margin, hi + margin);
                closest.distance(centre) <= r
            })
            .collect();
        if near.is_empty() {
            b.stats.contacts = b.contact_holds.len();
            b.stats.contact_ms = t0.elapsed().as_secs_f64() * 1e3;
            continue;
        }
        let (x_nodes, v_nodes) = match b.sim.get().node_state() {
            Ok(s) => s,
            Err(err) => {
                error!("EFG body {e}: contact: {err}");
                continue;
            }
        };
        if b.node_offset.len() != x_nodes.len() {
            b.node_offset = node_offsets(b);
        }
        let masses = b.sim.get().masses();
        let n = x_nodes.len();
        let mut du = vec![[0.0f64; 3]; n];
        let mut dv = vec![[0.0f64; 3]; n];
        let mut touching = 0;
        let mu_body = b.friction as f64;
        // nodes that touch a static collider are held there through the next step (every
        // backend measures the force a held node puts on its holder: `held_forces`)
        let mut new_holds: Vec<ContactHold> = Vec::new();
        // A node the tissue just pulled off its collider still lies where it was held, in the
        // collider by its offset up to round-off: holding it again there would keep it forever
        // (the lifted piece's bottom nodes stayed on the table, stretched into spikes). It gets
        // a step to move away first. (A node released for slipping is held again where it is, as
        // before: releasing it for a step too made the holds at the rim of a resting body
        // alternate frame by frame, and the solve took twice the iterations.)
        // (sorted for the lookup; usually empty: no per-node flags allocated each frame)
        released.sort_unstable();
        for &i in &near {
            let (_, c, t, fr, rb, vel, mp) = &list[i];
            let (_, rot, tr) = t.to_scale_rotation_translation();
            let a = c.raw.compute_local_aabb();
            let centre = t.transform_point((a.mins + a.maxs) * 0.5).as_dvec3();
            let r = ((a.maxs - a.mins).length() * 0.5 * t.scale().max_element()) as f64;
            let com = mp.map(|m| t.transform_point(m.get().local_center_of_mass)).unwrap_or(tr);
            let moving = matches!(rb, Some(RigidBody::Dynamic) | Some(RigidBody::KinematicVelocityBased));
            let still = is_static(*rb);
            let mu = pair_friction(mu_body, *fr);
            for k in 0..n {
                if masses[k] <= 0.0 || b.sim.get().is_fixed(k) {
                    continue;
                }
                let x = DVec3::from(x_nodes[k]) + DVec3::from(du[k]);
                if x.distance_squared(centre) > r * r {
                    continue;
                }
                let p = c.project_point(tr, rot, x.as_vec3(), false);
                if !p.is_inside {
                    continue;
                }
                let d = p.point.as_dvec3() - x;
                let depth = d.length();
                if !(depth > 0.0) || !depth.is_finite() {
                    continue;
                }
                let normal = d / depth;
                // a node outside the surface by `offset` may sink that far: the surface just touches
                let excess = depth - b.node_offset[k] as f64;
                if excess <= 0.0 {
                    continue;
                }
                touching += 1;
                for a in 0..3 {
                    du[k][a] += normal[a] * excess;
                }
                if still
                    && released.binary_search(&(k as u32)).is_err()
                    && !new_holds.iter().any(|h| h.node == k as u32)
                {
                    let point = p.point.as_dvec3();
                    new_holds.push(ContactHold {
                        node: k as u32,
                        collider: list[i].0,
                        normal,
                        point,
                        force: DVec3::ZERO,
                    });
                }
                let vc = match (vel, moving) {
                    (Some(v), true) => (v.linear + v.angular.cross(p.point - com)).as_dvec3(),
                    _ => DVec3::ZERO,
                };
                let rel = DVec3::from(v_nodes[k]) + DVec3::from(dv[k]) - vc;
                let vn = rel.dot(normal);
                if vn >= 0.0 {
                    continue;
                }
                let vt = rel - normal * vn;
                let vt_len = vt.length();
                let mut delta = -normal * vn;
                if vt_len > 1e-12 {
                    delta -= vt * (mu * -vn / vt_len).min(1.0);
                }
                for a in 0..3 {
                    dv[k][a] += delta[a];
                }
                let j = delta * masses[k]; // momentum given to the body
                let slot = &mut momentum[i];
                slot.0 += j;
                slot.1 += (p.point.as_dvec3() - tr.as_dvec3()).cross(-j);
                slot.2 += 1;
            }
        }
        b.stats.contacts = touching + b.contact_holds.len();
        if touching == 0 {
            b.stats.contact_ms = t0.elapsed().as_secs_f64() * 1e3;
            continue;
        }
        b.wake = true;
        if let Err(err) = b.sim.get().correct(&du, &dv) {
            error!("EFG body {e}: contact: {err}");
        }
        for h in new_holds {
            let k = h.node as usize;
            let rest = DVec3::from(b.sim.get().rest_node(k));
            let at = DVec3::from(x_nodes[k]) + DVec3::from(du[k]) - rest;
            match b.sim.get().hold(k, Some(at.to_array())) {
                Ok(()) => b.contact_holds.push(h),
                Err(err) => error!("EFG body {e}: contact: {err}"),
            }
        }
        if let Err(err) = b.sim.get().vertex_positions(&mut b.positions) {
            error!("EFG body {e}: {err}");
        }
        b.moved = true;
        b.stats.contact_ms = t0.elapsed().as_secs_f64() * 1e3;
    }
    frame.contact_ms = bodies.iter().map(|(_, b)| b.stats.contact_ms).sum();
    // the reaction: on the colliders (the force report) and on dynamic rigid bodies (impulse)
    for (i, (entity, _, t, _, rb, _, mp)) in list.iter().enumerate() {
        let (j, torque_j, count) = momentum[i];
        let force = ContactForce { force: (-j / dt).as_vec3(), torque: (torque_j / dt).as_vec3(), vertices: count };
        match forces.get_mut(*entity) {
            Ok(mut f) => {
                if *f != force {
                    *f = force;
                }
            }
            Err(_) if count > 0 => {
                commands.entity(*entity).insert(force);
            }
            Err(_) => {}
        }
        if count == 0 || !matches!(rb, Some(RigidBody::Dynamic)) {
            continue;
        }
        // torque about the centre of mass: shift from the collider's position
        let com = mp.map(|m| t.transform_point(m.get().local_center_of_mass)).unwrap_or(t.translation()).as_dvec3();
        let shift = (t.translation().as_dvec3() - com).cross(-j);
        let imp = ExternalImpulse { impulse: (-j).as_vec3(), torque_impulse: (torque_j + shift).as_vec3() };
        match impulses.get_mut(*entity) {
            Ok(mut x) => *x += imp,
            Err(_) => {
                commands.entity(*entity).insert(imp);
            }
        }
    }
}

/// A collider that does not move: no rigid body, or a fixed one (its nodes may be held on it).
fn is_static(rb: Option<&RigidBody>) -> bool {
    matches!(rb, None | Some(RigidBody::Fixed))
}

/// Coulomb's coefficient between a body and a collider: the mean of the two (0.5 for a collider
/// without [`Friction`]).
fn pair_friction(body: f64, collider: Option<&Friction>) -> f64 {
    (body + collider.map_or(0.5, |f| f.coefficient as f64)) * 0.5
}

/// The holds of the last step: a held node stays held while the force it puts on its collider
/// (its weight and the tissue's elastic force, quasi-static) presses into the collider within
/// the friction cone; it is released where the tissue pulls it off or drags it along harder
/// than friction allows, or where its collider went or is no longer static. The force of the
/// kept ones is reported on their colliders. A sleeping body keeps its holds and their last
/// forces. Returns the nodes released because the tissue pulls them off the collider.
fn keep_holds(
    e: Entity,
    b: &mut EfgBodyState,
    list: &[Near],
    gravity: [f64; 3],
    dt: f64,
    momentum: &mut [(DVec3, DVec3, usize)],
) -> Vec<u32> {
    let asleep = b.stats.sleeping && !b.wake;
    let mut released = Vec::new();
    let holds = std::mem::take(&mut b.contact_holds);
    let forces = if asleep {
        None
    } else {
        let nodes: Vec<u32> = holds.iter().map(|h| h.node).collect();
        b.sim.get().held_forces(&nodes, gravity)
    };
    for (i, mut h) in holds.into_iter().enumerate() {
        let slot = list.iter().position(|c| c.0 == h.collider);
        let mut pulled_off = false;
        let keep = match (slot, &forces) {
            (Some(ci), _) if !is_static(list[ci].4) => None,
            (Some(ci), _) if asleep => Some(ci),
            (Some(ci), Some(f)) => {
                let f = DVec3::from(f[i]);
                let pressing = f.dot(h.normal);
                let slip = (f - h.normal * pressing).length();
                let mu = pair_friction(b.friction as f64, list[ci].3);
                h.force = f;
                pulled_off = pressing >= 0.0;
                (pressing < 0.0 && slip <= mu * -pressing).then_some(ci)
            }
            _ => None,
        };
        match keep {
            Some(ci) => {
                let slot = &mut momentum[ci];
                let j = -h.force * dt; // momentum given to the body
                let tr = list[ci].2.translation().as_dvec3();
                slot.0 += j;
                slot.1 += (h.point - tr).cross(-j);
                slot.2 += 1;
                b.contact_holds.push(h);
            }
            None => {
                if let Err(err) = b.sim.get().hold(h.node as usize, None) {
                    error!("EFG body {e}: contact release: {err}");
                }
                if pulled_off {
                    released.push(h.node);
                }
                b.wake = true;
            }
        }
    }
    released
}

/// How far each node lies outside the rest surface along the nearest surface vertex's normal
/// (0 for nodes inside): a node may sink that deep into a collider before the surface it carries
/// touches it. Nearest vertex from a hash of the surface by cell; nodes more than a cell from the
/// surface count as inside.
fn node_offsets(b: &mut EfgBodyState) -> Vec<f32> {
    let h = b.cell_size;
    let sim = b.sim.get();
    let rest: Vec<[f32; 3]> = sim.rest_mesh().positions.iter().map(|p| p.map(|c| c as f32)).collect();
    let normals = sim.vertex_normals(&rest).unwrap_or_default();
    let cell = |x: DVec3| (x / h).floor().as_ivec3();
    let mut grid: std::collections::HashMap<IVec3, Vec<u32>> = std::collections::HashMap::new();
    for (v, p) in rest.iter().enumerate() {
        grid.entry(cell(Vec3::from(*p).as_dvec3())).or_default().push(v as u32);
    }
    (0..sim.node_count())
        .map(|k| {
            let x = DVec3::from(sim.rest_node(k));
            let c = cell(x);
            let mut best = (f64::INFINITY, 0.0f64);
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let Some(vs) = grid.get(&(c + IVec3::new(dx, dy, dz))) else { continue };
                        for &v in vs {
                            let p = Vec3::from(rest[v as usize]).as_dvec3();
                            let d2 = p.distance_squared(x);
                            if d2 < best.0 {
                                let nv =
                                    normals.get(v as usize).map(|n| Vec3::from(*n).as_dvec3()).unwrap_or(DVec3::ZERO);
                                best = (d2, (x - p).dot(nv));
                            }
                        }
                    }
                }
            }
            best.1.max(0.0) as f32
        })
        .collect()
}
