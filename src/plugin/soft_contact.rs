//! Soft bodies touching each other: the plugin's glue over [`crate::contact`].
//!
//! After every step, each body's deformed surface is tested against every other body's and
//! against its own other pieces (a piece a cut separated rests on the organ it came from);
//! bodies with [`SoftBody::self_contact`] also against distant parts of the same piece. Bodies
//! with a contact read their nodal state (one readback on the GPU backend, shared with the rapier
//! contact that follows), and so does a body on the frame after a cut, contact or not: its
//! surface's vertices were re-laid, so its motion is measured from its nodes' speeds (one read
//! a frame, reused by its contact). Two sleeping bodies are not compared; a sleeping body that an
//! awake one touches wakes. [`EfgSoftContacts`] reports the force per pair of pieces.
//!
//! **Resting.** A projection after the step stops the touching surface but not the body above
//! it, which goes on falling through the step and sinks in (a block on a block sank through in
//! a few steps). So where a vertex rests on another body's surface or another piece's of its own
//! body (shallow, the normal within
//! 60 degrees of up), its heaviest free node is *held* where the projection put it through the
//! next step, as a node on a static rapier collider is, following the point it rests on as that
//! surface moves; it stays held while its force on the surface (quasi-static: weight and
//! elastic force) presses in within the friction cone. That force loads the body beneath as
//! nodal forces in its next step (a step late), bounded by the momentum the support really took
//! out of the piece (a strained piece just after a fall would otherwise pass its strain on and
//! blow up). Two blocks stacked on a table: the table carries both weights and the lower block
//! the upper one's (0.1% off in the test, which allows 10%; CPU and GPU). The bound counts any
//! impulse the piece took between the records, a rapier collider's or forceps' too (the momentum
//! is recorded before the rapier contact of the frame runs). The same holds a piece resting on
//! its own body: a fragment on the organ it came from (tested), or (with self contact) a fold on
//! the surface beneath it (not yet tested: the fold's test is ignored). The load follows its
//! measured value by half the change each step (see `LOAD_RELAXATION`): a
//! piece on the cut body it came from rang up without it. While a stroke runs, the upper face of
//! the slit is held on the lower one too, but a step at a time and without loading it: every
//! cutting frame renumbers the surface, which releases the holds on it before they are measured.

use std::collections::{HashMap, HashSet};
use std::time::Instant;

use bevy::math::DVec3;
use bevy::prelude::*;

use super::*;
use crate::contact::{ContactNodes, ContactRows, ContactSurface, NO_PIECE, SoftContact};
use crate::sim::{Nodal64, Simulation};

/// The force between two soft pieces in contact over the last step.
#[derive(Debug, Clone, Copy, PartialEq, Reflect)]
pub struct SoftContactPair {
    /// One piece: a body's entity (its largest piece) or a fragment's.
    pub a: Entity,
    /// The other (the same entity for self contact within one piece).
    pub b: Entity,
    /// The force `b` applied to `a` (N), world frame; `a` applied the opposite to `b`.
    pub force_on_a: Vec3,
    /// Surface vertices in contact. (A node held resting on the other piece counts as one. A
    /// piece that is also fixed, on a static collider or in forceps makes no such holds on
    /// other pieces: its weight goes to that support, and its contact here is the projection's.)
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
    crate::sim::vertex_labels(sim, |n| sim.node_piece(n as usize))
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

/// A piece of one of the frame's bodies: (the body's index in the frame's list, the piece's label).
type PieceKey = (usize, u32);

/// Whether a hold joining `holder` to the piece beneath loads that piece: on its own piece
/// always; on another piece not from a grounded piece (`grounded`: the holder body's pieces
/// with a node fixed or held by anything but a soft hold) and not where the piece beneath also
/// rests on the holder (`linked`: every join of the frame). Why: the comment on `grounded` in
/// [`soft_contact`].
fn loads_beneath(
    (holder, beneath): (PieceKey, PieceKey),
    grounded: &HashSet<u32>,
    linked: &HashSet<(PieceKey, PieceKey)>,
) -> bool {
    holder == beneath || (!grounded.contains(&holder.1) && !linked.contains(&(beneath, holder)))
}

/// The piece label of body `b`'s surface vertex `v` (0 for a body that was never cut: its
/// labels are empty; [`NO_PIECE`] for a vertex past them).
fn surface_piece(b: &EfgBodyState, v: u32) -> u32 {
    let labels = &b.vertex_piece.1;
    if labels.is_empty() { 0 } else { labels.get(v as usize).copied().unwrap_or(NO_PIECE) }
}

/// The factor a piece's holds' loads on one body beneath are scaled by: at most the support
/// the piece's momentum says it had through the step, along the holds' mean normal `n` (unit,
/// pointing out of the surface beneath). `p0`, `p1`: the piece's momentum entering and leaving
/// the step, `mass` its mass, `force` the holds' summed quasi-static force (into the surface
/// beneath: `-force . n` presses). The support is the momentum change less gravity's impulse,
/// `((p1 - p0) / dt - m g) . n`, none where the piece was accelerated away; a piece pressing
/// harder than that has its loads scaled down to it, one pressing less keeps them whole.
fn load_scale(p0: DVec3, p1: DVec3, mass: f64, dt: f64, gravity: DVec3, force: DVec3, n: DVec3) -> f64 {
    let support = ((p1 - p0) / dt - gravity * mass).dot(n).max(0.0);
    let pressing = -force.dot(n);
    if pressing > support { support / pressing } else { 1.0 }
}

/// The pieces of a body that are grounded: those with a node fixed or held by anything but a
/// soft hold (a table's hold, a grasp, a fixed region).
fn grounded_pieces(b: &mut EfgBodyState) -> HashSet<u32> {
    let soft: HashSet<u32> = b.soft_holds.iter().map(|h| h.node).collect();
    let sim = b.sim.get();
    (0..sim.node_count())
        .filter(|&k| sim.is_fixed(k) && !soft.contains(&(k as u32)))
        .filter_map(|k| sim.node_piece(k))
        .collect()
}

/// A node of one piece resting on another soft surface (above it, against gravity), held where
/// it touches through the next step so that the implicit step sees the support, as a node on a
/// static rapier collider is (a correction after the step alone stops the touching layer but
/// not the body above it, which sinks through). The node follows the point it rests on as that
/// surface moves, and the force it puts on the surface, measured after each step, loads the
/// body beneath as nodal forces in its next step.
#[derive(Debug, Clone, Copy)]
pub(crate) struct SoftHold {
    node: u32,
    /// The body whose surface the node rests on, and its topology generation then.
    on: Entity,
    topology: u64,
    /// The surface vertices of the triangle it rests on, and the point on it (barycentric).
    corners: [u32; 3],
    barycentric: [f64; 3],
    /// The node's position less that point when the hold was made: the node follows the point.
    offset: DVec3,
    /// The force the node put on the surface over the last step (N).
    force: DVec3,
}

/// The point `bary` of the triangle `corners` and the triangle's outward unit normal, on a
/// deformed surface; `None` where a corner is missing or the triangle is degenerate.
fn point_on(positions: &[[f32; 3]], corners: [u32; 3], bary: [f64; 3]) -> Option<(DVec3, DVec3)> {
    let mut q = [DVec3::ZERO; 3];
    for (k, &v) in corners.iter().enumerate() {
        q[k] = Vec3::from(*positions.get(v as usize)?).as_dvec3();
    }
    let n = (q[1] - q[0]).cross(q[2] - q[0]).normalize_or_zero();
    let p = q[0] * bary[0] + q[1] * bary[1] + q[2] * bary[2];
    (n != DVec3::ZERO && p.is_finite()).then_some((p, n))
}

/// The body a hold rests on (its index in `list`), and the point it rests on and the surface's
/// normal there now; `None` where that body is gone or a cut changed its surface under it
/// (the holds a cut's renumbering carries were carried before: [`follow_corners`]).
fn support_of(
    h: &SoftHold,
    list: &[(Entity, Mut<EfgBodyState>)],
    index: &HashMap<Entity, usize>,
) -> Option<(usize, DVec3, DVec3)> {
    let &j = index.get(&h.on)?;
    let s = &list[j].1;
    if s.topology_generation != h.topology {
        return None;
    }
    let (p, n) = point_on(&s.positions, h.corners, h.barycentric)?;
    Some((j, p, n))
}

/// A hold carried across a cut's renumbering: the topology generation and the corners now.
type Carried = Option<(u64, [u32; 3])>;

/// A hold's triangle corners on a surface cuts renumbered: where `renumbering` (`None`: the
/// numbering did not change) put them, if it kept all three and the cut left them in one
/// piece (`labels`: the surface's piece labels now); `None` if not (the hold is released).
/// A split keeps the base mesh's vertices and finds its other vertices again by their identity
/// ([`crate::surface::SurfaceMapping::take_renumbering`]), so a point blended of the same three
/// vertices is the same point of the tissue.
fn follow_corners(corners: [u32; 3], renumbering: Option<&[u32]>, labels: &[u32]) -> Option<[u32; 3]> {
    let mut out = corners;
    for c in out.iter_mut() {
        if let Some(map) = renumbering {
            *c = *map.get(*c as usize)?;
        }
        if *c == crate::model::NO_INDEX {
            return None;
        }
    }
    let piece = |v: u32| if labels.is_empty() { Some(0) } else { labels.get(v as usize).copied() };
    let p = piece(out[0])?;
    (p != NO_PIECE && out.iter().all(|&v| piece(v) == Some(p))).then_some(out)
}

/// Releases every soft hold of a body and removes the nodal forces soft holds put on it.
fn release_all(e: Entity, b: &mut EfgBodyState) {
    for h in std::mem::take(&mut b.soft_holds) {
        if let Err(err) = b.sim.get().hold(h.node as usize, None) {
            error!("EFG body {e}: soft contact release: {err}");
        }
    }
    set_load(e, b, Vec::new());
}

/// Sets the nodal forces soft holds put on a body (empty: none), uploading them only when they
/// changed (a sleeping stack keeps its loads frame after frame); a body whose load is taken off
/// is woken to spring back.
fn set_load(e: Entity, b: &mut EfgBodyState, f: Vec<[f64; 3]>) {
    if f == b.soft_load {
        return;
    }
    let zeros;
    let up = if f.is_empty() {
        zeros = vec![[0.0; 3]; b.sim.get().node_count()];
        &zeros
    } else {
        &f
    };
    match b.sim.get().set_external_forces(up) {
        Ok(()) => {
            if f.is_empty() {
                b.wake = true;
            }
            b.soft_load = f;
        }
        Err(err) => error!("EFG body {e}: soft contact: {err}"),
    }
}

/// The share of a change in a body's soft-contact load that is applied at once: the rest
/// follows over the next steps (1 - 0.5^n of it after n).
///
/// The hold and the load are a partitioned coupling: the piece above is held where the surface
/// beneath is (a Dirichlet condition), the body beneath feels the piece's force a step late (a
/// Neumann one). Where the surface beneath is the more compliant of the two, that loop gains
/// more than one each step and rings up: a fragment cut off the top of a block and lying on it
/// (the block's top under the cut hangs on the extrapolated rows of the nodes below the cut,
/// its edge nodes half-supported) had per-node forces swing from +-0.4 N to +-1 N of a 1.53 N
/// weight within three steps, the block's cut edge was flung 13-50 mm a step and the piece
/// fell through by the 15th; with the whole change applied but no load on the block, the same
/// piece rested, its holds' forces settling to its weight. Relaxing the load by half (the
/// classic interface under-relaxation of Dirichlet-Neumann coupling; an oscillating loop stays
/// stable while its gain is under 3) keeps the steady load exact and lets it rest (measured with 0.3 and 0.5;
/// `tests/plugin.rs::a_piece_cut_off_the_top_rests_on_its_block`).
const LOAD_RELAXATION: f64 = 0.5;

/// A change in a load smaller than this (N, per node and axis) is applied whole: the relaxed load
/// reaches its target and stops changing (a sleeping stack is not re-uploaded every frame).
const LOAD_SNAP: f64 = 1e-6;

/// Moves `target`, the load measured for the next step, only part of the way from `applied`, the
/// load of the last step (see [`LOAD_RELAXATION`]). A load put on where there was none, or taken
/// off (`target` empty), is taken whole: relaxing those too (from and to zero) left the stacked
/// organ of `organ_stack` resting 0.90 mm into the slab instead of 0.05 mm (measured when a
/// node's hold went to its first contact; with [`HoldChoice`] it rests 0.34 mm in). (A body's node
/// count never changes with a cut: cut nodes are marked dropped, so the lengths differ only then.)
fn relax_load(target: &mut [[f64; 3]], applied: &[[f64; 3]]) {
    if target.len() != applied.len() {
        return;
    }
    for (t, a) in target.iter_mut().zip(applied) {
        for k in 0..3 {
            let change = t[k] - a[k];
            if change.abs() > LOAD_SNAP {
                t[k] = a[k] + LOAD_RELAXATION * change;
            }
        }
    }
}

/// A node's force on the surface beneath (N), at the point `barycentric` of the triangle of
/// surface vertices `corners`.
type Load = ([u32; 3], [f64; 3], DVec3);

/// A new hold: body `holder`'s node `node` held at displacement `at`, resting on body `on`.
struct NewHold {
    holder: usize,
    at: [f64; 3],
    hold: SoftHold,
}

/// The holds made from a step's contacts: of the contacts that would hold one node, the one
/// whose probe weighs the node most, ties to the shallower (equal in both: the first offered).
/// So which contact holds a node does not follow the order the contacts come in, which is the
/// surface's triangle order: with the first contact taking the node, a fragment on its block
/// fell through once its surface's triangles were numbered otherwise (same triangles).
#[derive(Default)]
struct HoldChoice {
    chosen: HashMap<(usize, u32), (f64, f64, NewHold)>,
}

impl HoldChoice {
    /// Whether a contact weighing body `key.0`'s node `key.1` by `w`, `depth` deep, would be
    /// taken over what was offered so far.
    fn would_take(&self, key: (usize, u32), w: f64, depth: f64) -> bool {
        self.chosen.get(&key).is_none_or(|&(cw, cd, _)| w > cw || (w == cw && depth < cd))
    }

    /// Offers a hold (taken where [`HoldChoice::would_take`] says so).
    fn offer(&mut self, w: f64, depth: f64, hold: NewHold) {
        let key = (hold.holder, hold.hold.node);
        if self.would_take(key, w, depth) {
            self.chosen.insert(key, (w, depth, hold));
        }
    }

    /// The chosen holds, by body and node.
    fn into_holds(self) -> Vec<NewHold> {
        let mut chosen: Vec<_> = self.chosen.into_iter().collect();
        chosen.sort_unstable_by_key(|(key, _)| *key);
        chosen.into_iter().map(|(_, (_, _, hold))| hold).collect()
    }
}

/// Detects and resolves contact between all soft bodies after the step.
///
/// In order: the soft holds of the last step are measured and kept or released (a held node
/// stays held while the force it puts on the surface beneath presses into it within the
/// friction cone); contact is detected on the surfaces as the step left them and resolved
/// (projection and Coulomb impulses); vertices that rest on a surface beneath them (the
/// contact's normal within 60 degrees of up) get their heaviest free node held there for the
/// next step; kept holds follow the surface they rest on; and each held node's force loads the
/// body beneath as nodal forces.
#[allow(clippy::too_many_arguments)]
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
        for (e, b) in list.iter_mut() {
            if !b.soft_holds.is_empty() || !b.soft_load.is_empty() {
                release_all(*e, b);
            }
        }
        if !report.pairs.is_empty() {
            report.pairs.clear();
        }
        return;
    }
    let gravity = settings.gravity.as_dvec3();
    let up = (-gravity).normalize_or_zero();
    let index: HashMap<Entity, usize> = list.iter().enumerate().map(|(i, (e, _))| (*e, i)).collect();
    // piece labels after cuts; how far each surface moved in the step
    let mut state: Vec<Option<(Nodal64, Nodal64)>> = (0..list.len()).map(|_| None).collect();
    let mut motion = Vec::with_capacity(list.len());
    let mut asleep = Vec::with_capacity(list.len());
    for (i, (e, b)) in list.iter_mut().enumerate() {
        let b = &mut **b;
        let cut = b.topology_generation > 0 && b.vertex_piece.0 != b.topology_generation;
        if cut {
            b.vertex_piece = (b.topology_generation, vertex_pieces(&**b.sim.get()));
        }
        b.stats.soft_contacts = 0;
        // A cut since the last frame re-laid the surface's vertices (a split vertex's row can
        // hold another vertex than before), so comparing them by index measures jumps, not
        // motion (after the cut that freed a piece, the radius grew past the piece's thickness,
        // and vertices outside it found its far side as the nearest facing triangle: thousands
        // of false contacts tens of mm deep). Then the nodes' speeds give it: a vertex moves by
        // a blend of its nodes' steps (u' = u + dt v' in the implicit step), with a margin for
        // the MLS weights' overshoot; the state read is the one contact uses below.
        let m = if cut {
            match b.sim.get().node_state() {
                Ok(st) => {
                    let fastest = st.1.iter().map(|v| DVec3::from(*v).length()).fold(0.0, f64::max);
                    state[i] = Some(st);
                    1.25 * fastest * dt
                }
                Err(err) => {
                    error!("EFG body {e}: soft contact: {err}");
                    b.cell_size
                }
            }
        } else if b.positions.len() == b.previous.len() {
            // The farthest vertex, but beyond a band only as far as a piece moved as a whole
            // (its vertices' mean step): the capture radius grows with the motion, and a
            // vertex's own motion with what the contact pushed it, so the two fed each other.
            // In `tumor_resection` driven by hand with the tools' motion spread over a slow
            // frame's steps, the lift's contact then found ever more and deeper contacts:
            // vertices moved 62-82 mm a step (a cut face's vertex pushed 4 cm up and pulled
            // 6 cm down, every step) and soft contact took up to 0.7 s a step; capped, at most
            // 39 mm (the forceps' own jump when unspread: 35 mm) and 56 ms. A falling piece's
            // whole motion still counts, so that it cannot pass through in one step.
            let labels = &b.vertex_piece.1;
            let mut farthest = 0.0f64;
            let mut pieces: Vec<(DVec3, usize)> = Vec::new();
            for (k, (a, p)) in b.positions.iter().zip(&b.previous).enumerate() {
                let d = (Vec3::from(*a) - Vec3::from(*p)).as_dvec3();
                farthest = farthest.max(d.length());
                let piece = labels.get(k).copied().unwrap_or(0);
                if piece == NO_PIECE || piece as usize >= b.positions.len() || !d.is_finite() {
                    continue;
                }
                if pieces.len() <= piece as usize {
                    pieces.resize(piece as usize + 1, (DVec3::ZERO, 0));
                }
                pieces[piece as usize].0 += d;
                pieces[piece as usize].1 += 1;
            }
            let whole = pieces.iter().filter(|p| p.1 > 0).map(|p| p.0.length() / p.1 as f64).fold(0.0, f64::max);
            farthest.min(b.cell_size.max(whole))
        } else {
            b.cell_size
        };
        motion.push(if m.is_finite() { m } else { 0.0 });
        asleep.push(b.stats.sleeping && !b.wake);
    }
    let friction: Vec<f64> = list.iter().map(|(_, b)| b.friction as f64).collect();
    // Holds resting on a surface cuts renumbered since the last frame follow their corners
    // (`follow_corners`). Every cutting frame on a body used to release every hold resting on
    // it: a piece lying on the block it was cut from dropped out of its holds, and the block
    // carried nothing, in each cutting frame of a stroke elsewhere on the block.
    let renumbered: Vec<Option<Vec<u32>>> =
        list.iter_mut().map(|(_, b)| b.sim.get().take_vertex_renumbering()).collect();
    // (only where a hold rests on a surface whose topology changed: most frames change none)
    let stale = |h: &SoftHold| index.get(&h.on).is_some_and(|&j| list[j].1.topology_generation != h.topology);
    let changed = list.iter().any(|(_, b)| b.soft_holds.iter().any(stale));
    let carried: Vec<Vec<Carried>> = if !changed {
        Vec::new()
    } else {
        list.iter()
            .map(|(_, b)| {
                let carry = |h: &SoftHold| {
                    let &j = index.get(&h.on)?;
                    let s = &list[j].1;
                    if s.topology_generation == h.topology {
                        return None;
                    }
                    let corners = follow_corners(h.corners, renumbered[j].as_deref(), &s.vertex_piece.1)?;
                    Some((s.topology_generation, corners))
                };
                b.soft_holds.iter().map(carry).collect()
            })
            .collect()
    };
    for ((_, b), carried) in list.iter_mut().zip(carried) {
        for (h, c) in b.soft_holds.iter_mut().zip(carried) {
            if let Some((topology, corners)) = c {
                (h.topology, h.corners) = (topology, corners);
            }
        }
    }

    // 1. the holds of the last step: each node's force on the surface beneath (quasi-static:
    // its weight and the elastic force the tissue pulls it with, as the table's holds measure
    // it; a version that added the node's inertia, the implicit step's exact reaction, fed back
    // through the lagged load on the body beneath and blew up), kept while it presses in within
    // the friction cone
    let supports: Vec<Vec<Option<(usize, DVec3, DVec3)>>> =
        list.iter().map(|(_, b)| b.soft_holds.iter().map(|h| support_of(h, &list, &index)).collect()).collect();
    // The pieces each hold joins: (holder body, its piece) rests on (body beneath, its piece).
    // A hold loads another piece beneath only where its holder rests on soft surfaces alone;
    // the others keep their node where it rests and load nothing:
    // - a hold of a grounded piece (one with a node fixed or held by anything but a soft hold:
    //   the organ on its table, a piece in forceps): its weight goes to that support, and the
    //   piece's momentum bound below is then its whole weight, no bound at all. The organ's rim
    //   resting on the piece lying in the cavity it was cut from loaded that piece with the
    //   organ's weight, a step late, and nothing carried it on;
    // - a hold between two pieces that each rest on the other: each load is the other's
    //   reaction a step late, a loop with no static meaning.
    // In `tumor_resection` with soft contact on, such loads pressed the 0.7 kg piece with up to
    // 450 N and flung it metres a step (`docs/BENCHMARKS.md` §9). A hold on its own piece (the
    // upper face of a slit on the lower, a fold with self contact) loads it as before: hold and
    // load are one internal pair, and without the load the hold would carry the flap's weight
    // out of the piece.
    // Only bodies that hold (here) or probe a contact (step 4) need theirs: walking every
    // node of every body each frame cost a sleeping scene its fixed nodes' scan for nothing.
    let mut grounded: Vec<Option<HashSet<u32>>> = vec![None; list.len()];
    let mut holders: Vec<Vec<u32>> = Vec::with_capacity(list.len());
    for (i, (_, b)) in list.iter_mut().enumerate() {
        let b = &mut **b;
        if !b.soft_holds.is_empty() {
            grounded[i] = Some(grounded_pieces(b));
        }
        let sim = b.sim.get();
        holders.push(b.soft_holds.iter().map(|h| sim.node_piece(h.node as usize).unwrap_or(NO_PIECE)).collect());
    }
    let no_pieces = HashSet::new();
    let joins: Vec<Vec<Option<(PieceKey, PieceKey)>>> = list
        .iter()
        .enumerate()
        .map(|(i, (_, b))| {
            let holds = b.soft_holds.iter().zip(&supports[i]).zip(&holders[i]);
            holds
                .map(|((h, s), &hp)| {
                    let beneath = |j: usize| surface_piece(&list[j].1, h.corners[0]);
                    s.map(|(j, ..)| ((i, hp), (j, beneath(j))))
                })
                .collect()
        })
        .collect();
    let linked: HashSet<(PieceKey, PieceKey)> = joins.iter().flatten().flatten().copied().collect();
    let unloaded = |i: usize, k: usize| {
        joins[i][k].is_some_and(|join| !loads_beneath(join, grounded[i].as_ref().unwrap_or(&no_pieces), &linked))
    };
    // per body beneath: the nodes resting on it
    let mut loads: Vec<Vec<Load>> = vec![Vec::new(); list.len()];
    // (holder, node, body beneath, a corner, force) of each hold that pressed on the surface
    // beneath through the step (kept or not), for the report
    let mut held_pairs: Vec<(usize, u32, usize, u32, DVec3)> = Vec::new();
    for (i, (e, b)) in list.iter_mut().enumerate() {
        if b.soft_holds.is_empty() {
            continue;
        }
        let b = &mut **b;
        let holds = std::mem::take(&mut b.soft_holds);
        let measured = if asleep[i] {
            None
        } else {
            let nodes: Vec<u32> = holds.iter().map(|h| h.node).collect();
            let sim = b.sim.get();
            let f = sim.held_forces(&nodes, gravity.to_array());
            // a cut body's state was read above for its motion: one read a frame (on the GPU
            // each is a readback)
            let st = match state[i].take() {
                Some(st) => Ok(st),
                None => sim.node_state(),
            };
            match (f, st) {
                (Some(f), Ok(st)) => {
                    state[i] = Some(st);
                    Some(f)
                }
                (None, Ok(st)) => {
                    state[i] = Some(st);
                    None
                }
                (_, Err(err)) => {
                    error!("EFG body {e}: soft contact: {err}");
                    None
                }
            }
        };
        // Each hold is judged by its own force, as the table's holds are: kept while it presses
        // into the surface within the friction cone. (Judging a piece's holds together, on
        // their sum, kept nodes in tension glued on, and the stacked block blew up.)
        let sim = b.sim.get();
        let pieces = &holders[i];
        let mut measured_holds: Vec<(SoftHold, Option<(usize, DVec3)>)> = Vec::with_capacity(holds.len());
        // per (piece, body beneath): total force, summed normals
        let mut sums: HashMap<(u32, usize), (DVec3, DVec3)> = HashMap::new();
        let internal: Vec<bool> = (0..holds.len()).map(|k| unloaded(i, k)).collect();
        for (k, mut h) in holds.into_iter().enumerate() {
            let on = match (supports[i][k], &measured) {
                (Some((j, _, n)), Some(f)) => {
                    let force = DVec3::from(f[k]);
                    h.force = if force.is_finite() { force } else { DVec3::ZERO };
                    if internal[k] {
                        measured_holds.push((h, Some((j, n))));
                        continue;
                    }
                    let e = sums.entry((pieces[k], j)).or_insert((DVec3::ZERO, DVec3::ZERO));
                    e.0 += h.force;
                    e.1 += n;
                    Some((j, n))
                }
                (Some((j, _, n)), None) if asleep[i] => Some((j, n)),
                _ => None,
            };
            measured_holds.push((h, on));
        }
        // The quasi-static force overstates the support where the tissue is strained out of
        // balance (just after a projection, or a hold made after a fall): its free nodes are
        // accelerating, not resting on the held ones, and passing that strain on to the body
        // beneath (which lags a step behind) blows up. The load on the body beneath is bounded
        // by the momentum the support really took out of the piece in the step: the piece's
        // change of momentum less gravity's impulse, along the mean normal.
        let mut scale: HashMap<(u32, usize), f64> = HashMap::new();
        if let Some(Some((_, v))) = state.get(i)
            && !sums.is_empty()
        {
            let masses = sim.masses();
            let mut momentum: HashMap<u32, (DVec3, f64)> = HashMap::new();
            for &(piece, _) in sums.keys() {
                momentum.insert(piece, (DVec3::ZERO, 0.0));
            }
            for (k, (&m, v)) in masses.iter().zip(v).enumerate() {
                if let Some(p) = sim.node_piece(k).and_then(|p| momentum.get_mut(&p)) {
                    p.0 += DVec3::from(*v) * m;
                    p.1 += m;
                }
            }
            for (&(piece, j), &(f, n)) in &sums {
                let n = n.normalize_or_zero();
                let (p1, mass) = momentum[&piece];
                // entering the step, as recorded under a node of the piece (labels can change)
                let p0 = b
                    .soft_momentum
                    .iter()
                    .find(|(anchor, _)| sim.node_piece(*anchor as usize) == Some(piece))
                    .map_or(p1, |(_, p)| *p);
                scale.insert((piece, j), load_scale(p0, p1, mass, dt, gravity, f, n));
            }
        }
        for (k, (mut h, on)) in measured_holds.into_iter().enumerate() {
            // a node a cut turned into dust: the body holds it still itself (releasing it here
            // would free it), and it rests on nothing
            if pieces[k] == NO_PIECE {
                continue;
            }
            let keep = match on {
                Some((j, n)) => {
                    let p = h.force.dot(n);
                    let slip = (h.force - n * p).length();
                    let keep = asleep[i] || (p < 0.0 && slip <= (friction[i] + friction[j]) * 0.5 * -p);
                    // the support it had through the step loads the body beneath whether or not
                    // the hold is kept for the next one, a node pulling away too: its hold pulled
                    // it down through the step, and leaving that out overloads the body beneath
                    // (the stacked organ then carried 4.6 N of a 2.1 N weight)
                    if !internal[k] {
                        h.force *= scale.get(&(pieces[k], j)).copied().unwrap_or(1.0);
                        loads[j].push((h.corners, h.barycentric, h.force));
                        held_pairs.push((i, h.node, j, h.corners[0], h.force));
                    }
                    keep
                }
                None => false,
            };
            if keep {
                b.soft_holds.push(h);
            } else {
                if let Err(err) = b.sim.get().hold(h.node as usize, None) {
                    error!("EFG body {e}: soft contact release: {err}");
                }
                b.wake = true;
            }
        }
        b.stats.soft_contacts += b.soft_holds.len();
    }

    // 2. detection on the surfaces as the step left them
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
        if skipped.straddling_triangles > 0 {
            debug!("soft contact: {} triangles across two pieces left out", skipped.straddling_triangles);
        }
        involved
    };

    // 3. the response, from the nodal state of the bodies in contact
    let mut pairs: Vec<SoftContactPair> = Vec::new();
    let mut new_holds: Vec<NewHold> = Vec::new();
    // the response's velocity corrections, per body (empty where none)
    let mut dvs: Vec<Vec<[f64; 3]>> = vec![Vec::new(); list.len()];
    if involved.contains(&true) {
        let mut nodal: Vec<Option<NodalState>> = Vec::with_capacity(list.len());
        for (i, (e, b)) in list.iter_mut().enumerate() {
            if !involved[i] {
                nodal.push(None);
                continue;
            }
            let sim = b.sim.get();
            if state[i].is_none() {
                match sim.node_state() {
                    Ok(st) => state[i] = Some(st),
                    Err(err) => error!("EFG body {e}: soft contact: {err}"),
                }
            }
            match &state[i] {
                Some((_, v)) if v.iter().all(|v| v.iter().all(|c| c.is_finite())) => {
                    let im = sim
                        .masses()
                        .iter()
                        .enumerate()
                        .map(|(k, &m)| if m > 0.0 && !sim.is_fixed(k) { 1.0 / m } else { 0.0 })
                        .collect();
                    nodal.push(Some((v.clone(), im)));
                }
                Some(_) => {
                    warn!("EFG body {e}: a non-finite velocity; left out of soft contact");
                    nodal.push(None);
                }
                None => nodal.push(None),
            }
        }
        let resolution = {
            let (surf, sims) = surfaces(&mut list, &motion);
            let rows: Vec<SimRows> = sims.iter().map(|s| SimRows(*s)).collect();
            let rows: Vec<&dyn ContactRows> = rows.iter().map(|r| r as &dyn ContactRows).collect();
            let nodes: Vec<Option<ContactNodes>> = nodal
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
        // 4. vertices resting on a surface beneath them: their heaviest free node is held where
        // the correction left it, following the point it rests on
        if up != DVec3::ZERO {
            for c in world.contacts() {
                let i = c.probe_body as usize;
                if let (Some(None), Some((_, b))) = (grounded.get(i), list.get_mut(i)) {
                    grounded[i] = Some(grounded_pieces(b));
                }
            }
            let (surf, sims) = surfaces(&mut list, &motion);
            let (mut nodes, mut weights) = (Vec::new(), Vec::new());
            // per (body, node), the contact whose probe weighs the node most (see HoldChoice)
            let mut choice = HoldChoice::default();
            for c in world.contacts() {
                let (i, j) = (c.probe_body as usize, c.triangle_body as usize);
                // resting: beneath (the normal within 60 degrees of up) and shallow (a deep
                // contact is a fall or a false one, for the projection alone)
                if DVec3::from(c.normal).dot(up) < 0.5 || c.depth > 0.5 * surf[i].band {
                    continue;
                }
                // i == j too: a piece resting on its own body (a fragment on the organ it came
                // from; the upper face of a slit on the lower while the stroke runs). What made
                // that unstable was the lagged load, not the hold (see `relax_load`).
                let (Some(Some((x, _))), Some(Some((_, im)))) = (state.get(i), nodal.get(i)) else { continue };
                // the probe's heaviest free node
                let mut best: Option<(u32, f64)> = None;
                for (corner, &pv) in c.probe.iter().enumerate() {
                    let wc = c.probe_barycentric[corner];
                    if wc == 0.0 {
                        continue;
                    }
                    sims[i].vertex_row(pv as usize, &mut nodes, &mut weights);
                    for (&k, &w) in nodes.iter().zip(&weights) {
                        let w = w * wc;
                        let free = im.get(k as usize).is_some_and(|&m| m > 0.0);
                        if free && best.is_none_or(|(_, bw)| w > bw) {
                            best = Some((k, w));
                        }
                    }
                }
                let Some((k, wk)) = best else { continue };
                // A grounded piece (see `grounded` above) rests on its support, not on another
                // piece: the projection alone keeps it out of the other. (The organ's rim resting
                // on the piece in its cavity followed that piece up when the forceps lifted it.)
                // Within its own piece it holds (the slit's faces).
                if grounded[i].as_ref().is_some_and(|g| g.contains(&c.probe_piece))
                    && !(i == j && c.probe_piece == c.triangle_piece)
                {
                    continue;
                }
                if !choice.would_take((i, k), wk, c.depth) {
                    continue;
                }
                let corners = surf[j].triangles[c.triangle as usize];
                // Within one body the surface beneath can move with the held node itself: while a
                // stroke runs, the lower face of the slit has the held node in its vertices' rows
                // in most holds (near the sheet's front the faces still share nodes). Leaving those
                // out let the upper face sag through the slit again (the piece then fell through
                // the block), so they stay: the node follows a point it moves a little itself.
                let Some((p, _)) = point_on(surf[j].positions, corners, c.barycentric) else { continue };
                let du = resolution.du[i].get(k as usize).copied().unwrap_or([0.0; 3]);
                let xk = DVec3::from(x[k as usize]) + DVec3::from(du);
                let at = xk - DVec3::from(sims[i].rest_node(k as usize));
                if !at.is_finite() {
                    continue;
                }
                let hold = NewHold {
                    holder: i,
                    at: at.to_array(),
                    hold: SoftHold {
                        node: k,
                        on: list_entity(&surf, j),
                        topology: surf[j].topology,
                        corners,
                        barycentric: c.barycentric,
                        offset: xk - p,
                        force: DVec3::ZERO,
                    },
                };
                choice.offer(wk, c.depth, hold);
            }
            new_holds.extend(choice.into_holds());
        }
        // the force per pair of pieces, by entity
        for p in &resolution.pairs {
            let a = entity_of(p.a.0, p.a.1, &mut list);
            let b = entity_of(p.b.0, p.b.1, &mut list);
            add_pair(&mut pairs, a, b, Vec3::from(p.impulse_on_a.map(|c| c as f32)) / dt as f32, p.contacts);
        }
        dvs = resolution.dv;
    }

    // 5. kept holds follow the point they rest on (as the surfaces are now); new holds are made
    let targets: Vec<Vec<Option<DVec3>>> = list
        .iter()
        .map(|(_, b)| b.soft_holds.iter().map(|h| support_of(h, &list, &index).map(|(_, p, _)| p + h.offset)).collect())
        .collect();
    for (i, (e, b)) in list.iter_mut().enumerate() {
        let b = &mut **b;
        for (k, h) in b.soft_holds.iter().enumerate() {
            let Some(target) = targets[i][k] else { continue };
            let sim = b.sim.get();
            let at = target - DVec3::from(sim.rest_node(h.node as usize));
            let now = DVec3::from(sim.displacement(h.node as usize));
            if at.distance(now) < 1e-9 || !at.is_finite() {
                continue;
            }
            if let Err(err) = sim.hold(h.node as usize, Some(at.to_array())) {
                error!("EFG body {e}: soft contact: {err}");
            }
            if at.distance(now) > 1e-4 {
                b.wake = true;
            }
        }
    }
    for h in new_holds {
        let (e, b) = &mut list[h.holder];
        let b = &mut **b;
        if b.sim.get().is_fixed(h.hold.node as usize) {
            continue;
        }
        match b.sim.get().hold(h.hold.node as usize, Some(h.at)) {
            Ok(()) => b.soft_holds.push(h.hold),
            Err(err) => error!("EFG body {e}: soft contact: {err}"),
        }
    }

    // each holding piece's momentum entering the next step (the bound on its next load)
    for (i, (_, b)) in list.iter_mut().enumerate() {
        let b = &mut **b;
        b.soft_momentum.clear();
        let Some((_, v)) = &state[i] else { continue };
        if b.soft_holds.is_empty() {
            continue;
        }
        let sim = b.sim.get();
        // (label, a held node of the piece, momentum)
        let mut pieces: Vec<(u32, u32, DVec3)> =
            b.soft_holds.iter().filter_map(|h| Some((sim.node_piece(h.node as usize)?, h.node, DVec3::ZERO))).collect();
        pieces.sort_by_key(|p| p.0);
        pieces.dedup_by_key(|p| p.0);
        for (k, (m, v)) in sim.masses().iter().zip(v).enumerate() {
            let Some(p) = sim.node_piece(k) else { continue };
            if let Ok(slot) = pieces.binary_search_by_key(&p, |q| q.0) {
                let dv = dvs[i].get(k).copied().unwrap_or([0.0; 3]);
                pieces[slot].2 += (DVec3::from(*v) + DVec3::from(dv)) * *m;
            }
        }
        b.soft_momentum = pieces.into_iter().map(|(_, anchor, p)| (anchor, p)).collect();
    }

    // 6. the held nodes' forces load the bodies beneath in their next step
    for (j, (e, b)) in list.iter_mut().enumerate() {
        let b = &mut **b;
        if loads[j].is_empty() {
            // taken off as it was put on, half the rest a step (a hold that comes and goes would
            // otherwise switch the whole load on and off), then whole
            let mut f = vec![[0.0f64; 3]; b.soft_load.len()];
            relax_load(&mut f, &b.soft_load);
            let gone = f.iter().flatten().all(|&x| x == 0.0);
            set_load(*e, b, if gone { Vec::new() } else { f });
            continue;
        }
        if renumbered[j].is_some() {
            // Cut this frame: the body keeps the nodal load of the frame before (its nodes do
            // not renumber; the piece resting on it is held where it was). Re-mapping the
            // load through the rows the cut had just re-laid set off, on the GPU backend, an
            // oscillation of a piece lying on the block it was cut from that grew over some 30
            // frames until it fell through (the CPU backend stayed at rest; why the device
            // body amplifies it is not established): the stroke's last frames ran past the
            // freed piece's edge.
            continue;
        }
        let sim = b.sim.get();
        let mut f = vec![[0.0f64; 3]; sim.node_count()];
        let (mut nodes, mut weights) = (Vec::new(), Vec::new());
        for (corners, bary, force) in &loads[j] {
            for (c, &v) in corners.iter().enumerate() {
                sim.vertex_row(v as usize, &mut nodes, &mut weights);
                for (&k, &w) in nodes.iter().zip(&weights) {
                    if let Some(fk) = f.get_mut(k as usize) {
                        for a in 0..3 {
                            fk[a] += force[a] * bary[c] * w;
                        }
                    }
                }
            }
        }
        relax_load(&mut f, &b.soft_load);
        set_load(*e, b, f);
    }

    // the report: the response's impulses and the held nodes' forces, per pair of pieces
    for (i, node, j, corner, force) in held_pairs {
        let pa = list[i].1.sim.get().node_piece(node as usize).unwrap_or(0);
        let pb = surface_piece(&list[j].1, corner);
        let a = entity_of(i as u32, pa, &mut list);
        let b = entity_of(j as u32, pb, &mut list);
        // the surface beneath pushes the held node back: -force on the holder's piece
        add_pair(&mut pairs, a, b, -force.as_vec3(), 1);
    }
    pairs.sort_by_key(|p| (p.a, p.b));
    report.pairs = pairs;
    frame.soft_contact_ms = t0.elapsed().as_secs_f64() * 1e3;
}

/// The entity of body `i` among the surfaces (their key is the entity's bits).
fn list_entity(surf: &[ContactSurface], i: usize) -> Entity {
    Entity::from_bits(surf[i].key)
}

/// Adds `force_on_a` (N) between pieces `a` and `b` to the report, merged with the pair's entry.
fn add_pair(pairs: &mut Vec<SoftContactPair>, a: Entity, b: Entity, force_on_a: Vec3, contacts: usize) {
    if let Some(p) = pairs.iter_mut().find(|p| p.a == a && p.b == b) {
        p.force_on_a += force_on_a;
        p.contacts += contacts;
    } else if let Some(p) = pairs.iter_mut().find(|p| p.a == b && p.b == a) {
        p.force_on_a -= force_on_a;
        p.contacts += contacts;
    } else {
        pairs.push(SoftContactPair { a, b, force_on_a, contacts });
    }
}

/// The entity that shows piece `piece` of body `body` (a fragment's, or the body's own).
fn entity_of(body: u32, piece: u32, list: &mut [(Entity, Mut<EfgBodyState>)]) -> Entity {
    let (e, b) = &mut list[body as usize];
    let b = &mut **b;
    let anchors: Vec<(u32, Entity)> = b.pieces.iter().map(|p| (p.anchor, p.entity)).collect();
    let sim = b.sim.get();
    anchors.into_iter().find(|(a, _)| sim.node_piece(*a as usize) == Some(piece)).map(|(_, pe)| pe).unwrap_or(*e)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Invariant: a hold's corners follow a renumbering where it kept all three and the cut
    /// left them in one piece, and are dropped otherwise; without a renumbering they stay (a
    /// cut that changed only other vertices' pieces). Exact (indices).
    #[test]
    fn a_holds_corners_follow_a_renumbering_only_whole_and_in_one_piece() {
        use crate::model::NO_INDEX;
        let map = [0, 1, 2, 7, NO_INDEX, 5, 9];
        let one_piece = [];
        let labels = [0, 0, 0, 0, 0, 0, 0, 1, 0, 0];
        assert_eq!(follow_corners([0, 3, 6], Some(&map), &one_piece), Some([0, 7, 9]));
        assert_eq!(follow_corners([0, 4, 6], Some(&map), &one_piece), None, "a corner is gone");
        assert_eq!(follow_corners([0, 3, 8], Some(&map), &one_piece), None, "a corner past the old numbering");
        assert_eq!(follow_corners([0, 3, 6], Some(&map), &labels), None, "7 is in another piece");
        assert_eq!(follow_corners([0, 5, 6], Some(&map), &labels), Some([0, 5, 9]));
        assert_eq!(follow_corners([1, 2, 3], None, &labels), Some([1, 2, 3]), "not renumbered");
        let dust = [0, NO_PIECE, 0, 0];
        assert_eq!(follow_corners([0, 1, 2], None, &dust), None, "a corner on dust");
    }

    /// Invariant: the loads a piece passes to the body beneath are bounded by the support its
    /// momentum shows it had: a piece at rest on the surface (no momentum change) had its
    /// weight's support, so holds pressing with its weight pass it whole and holds pressing with
    /// ten times its weight (tissue strained out of balance) are scaled to a tenth; a piece
    /// that fell freely through the step (its momentum grew by gravity's impulse) or was
    /// pushed down faster had no support and passes nothing; a piece rising or stopped from
    /// falling had its weight plus the momentum it gained upwards. (The bound takes every
    /// change of momentum for the support's: a piece lifted by forceps shows more than it had,
    /// which is why a grounded piece's holds load nothing, `loads_beneath`.) Tolerance 1e-12 (a
    /// few f64 operations on figures of order 1-100).
    #[test]
    fn the_loads_are_bounded_by_the_support_the_pieces_momentum_shows() {
        let (m, dt) = (0.7, 1.0 / 60.0);
        let g = DVec3::new(0.0, -9.81, 0.0);
        let up = DVec3::Y;
        let weight = -g * m; // the holds' force on the surface beneath is m g (downwards)
        let rest = DVec3::ZERO;
        let scale = |p0: DVec3, p1: DVec3, f: DVec3| load_scale(p0, p1, m, dt, g, f, up);
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        assert!(close(scale(rest, rest, -weight), 1.0), "resting, pressing its weight");
        assert!(close(scale(rest, rest, -weight * 0.5), 1.0), "pressing less than the support");
        assert!(close(scale(rest, rest, -weight * 10.0), 0.1), "ten times its weight: a tenth");
        let fell = g * m * dt;
        assert!(close(scale(rest, fell, -weight), 0.0), "falling freely: no support");
        let pushed_down = up * (-m * 9.81 * dt * 2.0);
        assert!(close(scale(rest, pushed_down, -weight), 0.0), "accelerated down faster than gravity");
        // accelerated up at half g: the momentum says 1.5 weights of support
        let rising = up * (m * 9.81 * dt * 0.5);
        assert!(close(scale(rest, rising, -weight * 3.0), 0.5), "a support of 1.5 weights, pressed with 3");
        // stopped from falling at 1 m/s within the step: its weight plus m (1 m/s) / dt
        let stopped = scale(-up * m, rest, -weight * 100.0);
        assert!(close(stopped, (m * 9.81 + m / dt) / (100.0 * m * 9.81)), "stopped: {stopped}");
        // a pull away from the surface presses nothing: kept whole (there is nothing to scale)
        assert!(close(scale(rest, rest, weight), 1.0), "a hold pulling away");
    }

    /// Invariant: a hold loads another piece beneath only from a piece resting on soft surfaces
    /// alone: a piece on another body or on another piece of its own body does, and a hold on
    /// its own piece always does; one from a grounded piece and either of two pieces resting on
    /// each other do not. Exact (a rule).
    #[test]
    fn only_a_piece_resting_on_soft_surfaces_alone_loads_the_piece_beneath() {
        let (fragment, organ, other) = ((0, 1), (0, 0), (1, 0));
        let none = HashSet::new();
        let linked: HashSet<_> = [(fragment, organ)].into_iter().collect();
        assert!(loads_beneath((fragment, organ), &none, &linked));
        assert!(loads_beneath((fragment, other), &none, &linked));
        let grounded: HashSet<u32> = [1].into_iter().collect();
        assert!(!loads_beneath((fragment, organ), &grounded, &linked), "a grounded piece");
        let own: HashSet<_> = [(organ, organ)].into_iter().collect();
        assert!(loads_beneath((organ, organ), &grounded, &own), "its own piece, grounded or not");
        assert!(loads_beneath((fragment, fragment), &grounded, &own), "its own piece, grounded or not");
        let both: HashSet<_> = [(fragment, organ), (organ, fragment)].into_iter().collect();
        assert!(!loads_beneath((fragment, organ), &none, &both), "resting on each other");
        assert!(!loads_beneath((organ, fragment), &none, &both), "resting on each other");
    }

    /// Invariant: the holds made from a step's contacts do not depend on the order the contacts
    /// come in (the surface's triangle order): every order of the same offers gives the same
    /// holds, each node by the contact that weighs it most, ties to the shallower, listed by
    /// body and node. Exact (a choice, no arithmetic).
    #[test]
    fn the_holds_made_do_not_follow_the_order_of_the_contacts() {
        let hold = |holder: usize, node: u32, tag: f64| NewHold {
            holder,
            at: [tag; 3],
            hold: SoftHold {
                node,
                on: Entity::PLACEHOLDER,
                topology: 0,
                corners: [0, 1, 2],
                barycentric: [tag, 0.0, 1.0 - tag],
                offset: DVec3::ZERO,
                force: DVec3::ZERO,
            },
        };
        // (weight, depth, holder, node, tag): node 7 of body 0 by three contacts, the heaviest
        // (0.6) twice at different depths; node 3 of body 1 by one
        let offers = [(0.4, 1e-4, 0, 7, 0.1), (0.6, 2e-4, 0, 7, 0.2), (0.6, 1e-4, 0, 7, 0.3), (0.5, 1e-4, 1, 3, 0.4)];
        let result = |order: &[usize]| -> Vec<(usize, u32, f64)> {
            let mut choice = HoldChoice::default();
            for &k in order {
                let (w, d, i, n, tag) = offers[k];
                choice.offer(w, d, hold(i, n, tag));
            }
            choice.into_holds().iter().map(|h| (h.holder, h.hold.node, h.at[0])).collect()
        };
        let want = vec![(0, 7, 0.3), (1, 3, 0.4)];
        for order in [[0, 1, 2, 3], [3, 2, 1, 0], [1, 3, 0, 2], [2, 0, 3, 1]] {
            assert_eq!(result(&order), want, "order {order:?}");
        }
    }

    /// Invariant: the relaxed load moves half the change each step and reaches its target
    /// exactly once within [`LOAD_SNAP`] (then it stops changing, so nothing is re-uploaded); a
    /// load put on where there was none, or taken off, is taken whole.
    /// Tolerance: exact (halving and the snap are exact in binary floating point here).
    #[test]
    fn a_load_moves_half_way_each_step_then_snaps_to_its_target() {
        let target = [[0.0, -1.0, 0.25]];
        let mut applied = vec![[0.0; 3]];
        let mut steps = 0;
        loop {
            let mut next = target.to_vec();
            relax_load(&mut next, &applied);
            if steps == 0 {
                assert_eq!(next, vec![[0.0, -0.5, 0.125]]);
            }
            if next[0] == applied[0] {
                break;
            }
            applied = next.to_vec();
            steps += 1;
            assert!(steps < 64, "never reached its target: {applied:?}");
        }
        assert_eq!(applied, target.to_vec());
        // 1 N halved down to within a micronewton: 20 halvings, then the snap
        assert_eq!(steps, 21);
        // put on where there was none, or taken off: whole
        let mut fresh = target.to_vec();
        relax_load(&mut fresh, &[]);
        assert_eq!(fresh, target.to_vec(), "a new load is taken whole");
        let mut off: Vec<[f64; 3]> = Vec::new();
        relax_load(&mut off, &target);
        assert!(off.is_empty(), "a load taken off is taken off whole");
    }
}
