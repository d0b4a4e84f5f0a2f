//! Soft bodies touching each other: the plugin's glue over [`crate::contact`].
//!
//! After every step, each body's deformed surface is tested against every other body's and
//! against its own other pieces (a piece a cut separated rests on the organ it came from);
//! bodies with [`SoftBody::self_contact`] also against distant parts of the same piece. Only
//! bodies with a contact read their nodal state (one readback on the GPU backend, shared with the
//! rapier contact that follows). Two sleeping bodies are not compared; a sleeping body that an
//! awake one touches wakes. [`EfgSoftContacts`] reports the force per pair of pieces.

use std::time::Instant;

use bevy::prelude::*;

use super::*;
use crate::contact::{ContactNodes, ContactRows, ContactSurface, NO_PIECE, SoftContact};
use crate::sim::Simulation;

/// The force between two soft pieces in contact over the last step.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub struct SoftContactPair {
    /// One piece: a body's entity (its largest piece) or a fragment's.
    pub a: Entity,
    /// The other (the same entity for self contact within one piece).
    pub b: Entity,
    /// The force `b` applied to `a` (N), world frame; `a` applied the opposite to `b`.
    pub force_on_a: Vec3,
    /// Surface vertices in contact.
    pub contacts: usize,
}

/// Every pair of soft pieces in contact in the last step (a resource).
#[derive(Resource, Debug, Clone, Default, Reflect)]
#[reflect(Resource)]
pub struct EfgSoftContacts {
    /// Pairs in contact.
    pub pairs: Vec<SoftContactPair>,
}

impl EfgSoftContacts {
    /// The total force on piece `e` from the soft pieces it touches (N).
    pub fn force_on(&self, e: Entity) -> Vec3 {
        self.pairs
            .iter()
            .map(|p| {
                if p.a == e && p.b == e {
                    Vec3::ZERO
                } else if p.a == e {
                    p.force_on_a
                } else if p.b == e {
                    -p.force_on_a
                } else {
                    Vec3::ZERO
                }
            })
            .sum()
    }
}

/// Velocities and inverse masses of one body's nodes.
type NodalState = (Vec<[f64; 3]>, Vec<f64>);

struct SimRows<'a>(&'a dyn Simulation);

impl ContactRows for SimRows<'_> {
    fn vertex_row(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>) {
        self.0.vertex_row(v, nodes, weights);
    }
}

/// The piece label of every surface vertex: its heaviest node's (dust: [`NO_PIECE`]).
fn vertex_pieces(sim: &dyn Simulation) -> Vec<u32> {
    let (mut nodes, mut weights) = (Vec::new(), Vec::new());
    (0..sim.vertex_count())
        .map(|v| {
            sim.vertex_row(v, &mut nodes, &mut weights);
            let mut best = (NO_PIECE, f64::NEG_INFINITY);
            for (&n, &w) in nodes.iter().zip(&weights) {
                if let Some(p) = sim.node_piece(n as usize)
                    && w > best.1
                {
                    best = (p, w);
                }
            }
            best.0
        })
        .collect()
}

fn surfaces<'a>(
    list: &'a mut [(Entity, Mut<EfgBodyState>)],
    motion: &[f64],
) -> (Vec<ContactSurface<'a>>, Vec<&'a dyn Simulation>) {
    let mut out = Vec::with_capacity(list.len());
    let mut sims = Vec::with_capacity(list.len());
    for (i, (e, b)) in list.iter_mut().enumerate() {
        let EfgBodyState {
            sim, positions, vertex_piece, topology_generation, cell_size, friction, self_contact, ..
        } = &mut **b;
        let sim: &dyn Simulation = &**sim.get();
        let mesh = sim.rest_mesh();
        out.push(ContactSurface {
            key: e.to_bits(),
            topology: *topology_generation,
            positions,
            rest_positions: &mesh.positions,
            cap_triangles: (sim.cap_triangles().start, sim.cap_triangles().end),
            triangles: &mesh.triangles,
            vertex_piece: &vertex_piece.1,
            band: *cell_size,
            motion: motion[i],
            friction: *friction as f64,
            self_contact: *self_contact,
        });
        sims.push(sim);
    }
    (out, sims)
}

/// Detects and resolves contact between all soft bodies after the step.
pub(crate) fn soft_contact(
    time: Res<Time>,
    settings: Res<EfgSettings>,
    mut world: Local<SoftContact>,
    mut bodies: Query<(Entity, &mut EfgBodyState)>,
    mut report: ResMut<EfgSoftContacts>,
    mut frame: ResMut<EfgFrameStats>,
) {
    let dt = time.delta_secs().min(settings.max_dt) as f64;
    if settings.paused || dt <= 0.0 {
        return;
    }
    let t0 = Instant::now();
    let mut list: Vec<(Entity, Mut<EfgBodyState>)> = bodies.iter_mut().collect();
    if !settings.soft_contact.enabled || list.is_empty() {
        if !report.pairs.is_empty() {
            report.pairs.clear();
        }
        return;
    }
    // piece labels after cuts; how far each surface moved in the step
    let mut motion = Vec::with_capacity(list.len());
    let mut asleep = Vec::with_capacity(list.len());
    for (_, b) in list.iter_mut() {
        let b = &mut **b;
        if b.topology_generation > 0 && b.vertex_piece.0 != b.topology_generation {
            b.vertex_piece = (b.topology_generation, vertex_pieces(&**b.sim.get()));
        }
        b.stats.soft_contacts = 0;
        let m = if b.positions.len() == b.previous.len() {
            b.positions
                .iter()
                .zip(&b.previous)
                .map(|(a, p)| Vec3::from(*a).distance(Vec3::from(*p)) as f64)
                .fold(0.0, f64::max)
        } else {
            b.cell_size
        };
        motion.push(if m.is_finite() { m } else { 0.0 });
        asleep.push(b.stats.sleeping && !b.wake);
    }
    // detection on the surfaces as the step left them
    let involved = {
        let (surf, sims) = surfaces(&mut list, &motion);
        let rows: Vec<SimRows> = sims.iter().map(|s| SimRows(*s)).collect();
        let rows: Vec<&dyn ContactRows> = rows.iter().map(|r| r as &dyn ContactRows).collect();
        let contacts = world.detect(&surf, &rows, &asleep, &settings.soft_contact);
        let mut involved = vec![false; surf.len()];
        for c in contacts {
            involved[c.probe_body as usize] = true;
            involved[c.triangle_body as usize] = true;
        }
        let skipped = world.skipped();
        for &i in &skipped.non_finite_bodies {
            warn!("EFG body {}: a non-finite surface position; left out of soft contact", list[i as usize].0);
        }
        if skipped.degenerate_triangles > 0 {
            debug!("soft contact: {} degenerate triangles left out", skipped.degenerate_triangles);
        }
        involved
    };
    if !involved.contains(&true) {
        if !report.pairs.is_empty() {
            report.pairs.clear();
        }
        frame.soft_contact_ms = t0.elapsed().as_secs_f64() * 1e3;
        return;
    }
    // the nodal state of the bodies in contact
    let mut state: Vec<Option<NodalState>> = Vec::with_capacity(list.len());
    for (i, (e, b)) in list.iter_mut().enumerate() {
        if !involved[i] {
            state.push(None);
            continue;
        }
        let sim = b.sim.get();
        match sim.node_state() {
            Ok((_, v)) if v.iter().all(|v| v.iter().all(|c| c.is_finite())) => {
                let im = sim
                    .masses()
                    .iter()
                    .enumerate()
                    .map(|(k, &m)| if m > 0.0 && !sim.is_fixed(k) { 1.0 / m } else { 0.0 })
                    .collect();
                state.push(Some((v, im)));
            }
            Ok(_) => {
                warn!("EFG body {e}: a non-finite velocity; left out of soft contact");
                state.push(None);
            }
            Err(err) => {
                error!("EFG body {e}: soft contact: {err}");
                state.push(None);
            }
        }
    }
    let resolution = {
        let (surf, sims) = surfaces(&mut list, &motion);
        let rows: Vec<SimRows> = sims.iter().map(|s| SimRows(*s)).collect();
        let rows: Vec<&dyn ContactRows> = rows.iter().map(|r| r as &dyn ContactRows).collect();
        let nodes: Vec<Option<ContactNodes>> = state
            .iter()
            .map(|s| s.as_ref().map(|(v, im)| ContactNodes { velocities: v, inverse_masses: im }))
            .collect();
        world.resolve(&surf, &rows, &nodes, &settings.soft_contact)
    };
    for c in world.contacts() {
        if let Some((_, b)) = list.get_mut(c.probe_body as usize) {
            b.stats.soft_contacts += 1;
        }
    }
    // the corrections
    for (i, (e, b)) in list.iter_mut().enumerate() {
        if resolution.du[i].is_empty() {
            continue;
        }
        let b = &mut **b;
        if let Err(err) = b.sim.get().correct(&resolution.du[i], &resolution.dv[i]) {
            error!("EFG body {e}: soft contact: {err}");
            continue;
        }
        if let Err(err) = b.sim.get().vertex_positions(&mut b.positions) {
            error!("EFG body {e}: {err}");
        }
        b.wake = true;
        b.moved = true;
    }
    // the force per pair of pieces, by entity
    let entity_of = |body: u32, piece: u32, list: &mut [(Entity, Mut<EfgBodyState>)]| -> Entity {
        let (e, b) = &mut list[body as usize];
        let b = &mut **b;
        let anchors: Vec<(u32, Entity)> = b.pieces.iter().map(|p| (p.anchor, p.entity)).collect();
        let sim = b.sim.get();
        anchors.into_iter().find(|(a, _)| sim.node_piece(*a as usize) == Some(piece)).map(|(_, pe)| pe).unwrap_or(*e)
    };
    let pairs: Vec<SoftContactPair> = resolution
        .pairs
        .iter()
        .map(|p| SoftContactPair {
            a: entity_of(p.a.0, p.a.1, &mut list),
            b: entity_of(p.b.0, p.b.1, &mut list),
            force_on_a: (Vec3::from(p.impulse_on_a.map(|c| c as f32))) / dt as f32,
            contacts: p.contacts,
        })
        .collect();
    report.pairs = pairs;
    frame.soft_contact_ms = t0.elapsed().as_secs_f64() * 1e3;
}
