//! Two-way contact between rapier colliders and the bodies' render surfaces.
//!
//! After each step, every surface vertex found inside a collider is pushed back onto the
//! collider's surface and its velocity relative to the collider loses its approaching normal part
//! and, by Coulomb's law, up to `mu` times that much of its tangential part. A vertex correction
//! is spread over the vertex's nodes by its mapping weights (the least-norm nodal change that
//! moves the vertex by exactly the correction), a few Gauss-Seidel sweeps over all contacts.
//! This is a projection, not a penalty: it adds no stiffness, so it cannot make the step unstable
//! whatever the time step or the collider's speed.
//!
//! The momentum the correction gives the body is taken from the collider: a dynamic rigid body
//! receives the opposite impulse at the contact point ([`ExternalImpulse`]), so momentum is
//! conserved. Every collider that touched a body gets [`ContactForce`]: the force and torque the
//! soft bodies applied to it over the last step (what a haptic device renders for a tool).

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
    /// Surface vertices in contact.
    pub vertices: usize,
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
    let list: Vec<_> = colliders
        .iter()
        .map(|(e, c, l, g, child, fr, rb, vel, mp)| (e, c, world_transform(l, g, child), fr, rb, vel, mp))
        .collect();
    let mut momentum = vec![(DVec3::ZERO, DVec3::ZERO, 0usize); list.len()];
    for (e, mut b) in &mut bodies {
        let b = &mut *b;
        let t0 = Instant::now();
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
            b.stats.contacts = 0;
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
        for &i in &near {
            let (_, c, t, fr, rb, vel, mp) = &list[i];
            let (_, rot, tr) = t.to_scale_rotation_translation();
            let a = c.raw.compute_local_aabb();
            let centre = t.transform_point((a.mins + a.maxs) * 0.5).as_dvec3();
            let r = ((a.maxs - a.mins).length() * 0.5 * t.scale().max_element()) as f64;
            let com = mp.map(|m| t.transform_point(m.get().local_center_of_mass)).unwrap_or(tr);
            let moving = matches!(rb, Some(RigidBody::Dynamic) | Some(RigidBody::KinematicVelocityBased));
            let mu = (mu_body + fr.map(|f| f.coefficient as f64).unwrap_or(0.5)) * 0.5;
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
        b.stats.contacts = touching;
        if touching == 0 {
            b.stats.contact_ms = t0.elapsed().as_secs_f64() * 1e3;
            continue;
        }
        b.wake = true;
        if let Err(err) = b.sim.get().correct(&du, &dv) {
            error!("EFG body {e}: contact: {err}");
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
