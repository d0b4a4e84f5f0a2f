//! Contact between soft bodies: two bodies, two pieces of one cut body, or two distant parts of
//! one piece (self contact), on their deformed render surfaces.
//!
//! **Detection.** Every piece's deformed triangles sit in a [parry](parry3d) BVH that is refitted
//! each frame and rebuilt only when a cut changed the triangles. A surface vertex of one piece
//! that lies inside another piece's surface, by the side of the nearest triangle within the
//! capture radius (the bodies' band plus how far both moved in the last step), is a contact:
//! the triangle's outward normal, the barycentric point on it and the depth.
//!
//! **Response.** The same projection and Coulomb friction as the contact with rapier colliders,
//! but between two sets of nodes: the gap along the normal is a linear function of the nodal
//! displacements, `g = n . (sum_i phi_i x_i - sum_j psi_j x_j)` (`phi` the vertex's mapping
//! weights, `psi` the triangle's barycentric blend of its vertices' weights). An impulse `J`
//! along it is spread over each side's free nodes in proportion to weight times mass,
//! `dv_k = phi_k J / sum_j phi_j m_j` (so each side gains exactly `J` of momentum, and a light
//! node at the body's edge is not flung as a least-kinetic-energy split would fling it), with
//! `J` chosen so that the vertex's gap (positions) or approach (velocities) closes exactly.
//! Tangential slip is reduced by at most `mu` times the normal impulse (accumulated and clamped
//! per contact: sequential impulses), a few Gauss-Seidel sweeps over all contacts. Since the two
//! sides' impulses are opposite, the momentum one body gains the other loses, exactly up to
//! round-off; fixed or held nodes take no share. Nothing here adds stiffness, so contact cannot
//! make a step unstable.
//!
//! Nothing in this module imports Bevy; the plugin's `soft_contact` system is glue over it.

use std::collections::HashMap;

use glam::{DVec3, Vec3};
use parry3d::bounding_volume::{Aabb, BoundingVolume};
use parry3d::partitioning::{Bvh, BvhBuildStrategy, BvhWorkspace};
use parry3d::query::PointQuery;

/// A vertex that belongs to no piece (dust, or not in any triangle).
pub const NO_PIECE: u32 = u32::MAX;

/// How contact between soft bodies behaves.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
pub struct SoftContactSettings {
    /// Whether soft bodies touch each other at all.
    pub enabled: bool,
    /// Gauss-Seidel sweeps over all contacts per step.
    pub sweeps: usize,
    /// A vertex touches a triangle only where they face each other: the vertex's normal and the
    /// triangle's make a cosine below minus this. Without it a side face's vertices that sank
    /// into a face across would all be pushed onto that face's plane and crumple the side.
    pub facing: f64,
}

impl Default for SoftContactSettings {
    fn default() -> Self {
        Self { enabled: true, sweeps: 8, facing: 0.2 }
    }
}

/// A body's render surface as contact sees it: deformed positions, rest positions (for self
/// contact), triangles and the piece of each vertex.
#[derive(Debug, Clone, Copy)]
pub struct ContactSurface<'a> {
    /// Stable key of the body (its BVHs are kept under it from frame to frame).
    pub key: u64,
    /// Changes whenever the triangles or the pieces change (a cut): the BVHs are rebuilt.
    pub topology: u64,
    /// Deformed vertex positions, world frame.
    pub positions: &'a [[f32; 3]],
    /// Rest vertex positions, the same numbering (contact within one piece).
    pub rest_positions: &'a [[f64; 3]],
    /// The triangles `[start, end)` that cap cut faces: within one piece, the two faces of a
    /// slit touch even without self contact (a half-cut flap does not sag through the cut).
    pub cap_triangles: (usize, usize),
    /// Triangles (outward by the right-hand rule).
    pub triangles: &'a [[u32; 3]],
    /// Piece label per vertex ([`NO_PIECE`]: none); empty when the body is one piece.
    pub vertex_piece: &'a [u32],
    /// Depth a vertex may sink before it is no longer caught (m): about a cell.
    pub band: f64,
    /// How far any vertex moved in the last step (m): added to the capture radius.
    pub motion: f64,
    /// Coulomb friction coefficient (a pair uses the mean of its two).
    pub friction: f64,
    /// Whether distant parts of one piece touch (a flap folded onto its own surface). Within a
    /// piece, a vertex and a triangle touch only where no node moves both (material joins what
    /// shares nodes) and the vertex did not lie behind the triangle at rest (the far side of
    /// the body is not contact).
    pub self_contact: bool,
}

/// Where a surface vertex gets its motion from: its nodes and weights.
pub trait ContactRows {
    /// Vertex `v`'s nodes and their weights (a partition of unity).
    fn vertex_row(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>);
}

impl<T: crate::Real> ContactRows for crate::surface::SurfaceMapping<T> {
    fn vertex_row(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>) {
        self.vertex_row_into(v, nodes, weights);
    }
}

/// One detected contact: a probe point of body `probe_body` lies `depth` inside triangle
/// `triangle` of body `triangle_body`. Probes are the surface vertices and, on triangles larger
/// than the band (a cut face's, a coarse mesh's), points spread over the triangle, so that
/// a large face cannot sink into another between its corners.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Body (index into the surfaces given to [`SoftContact::detect`]) of the probe.
    pub probe_body: u32,
    /// The probe's surface vertices: a vertex `v` is `[v, v, v]`.
    pub probe: [u32; 3],
    /// The probe's weights on them (barycentric; `[1, 0, 0]` for a vertex).
    pub probe_barycentric: [f64; 3],
    /// Its piece.
    pub probe_piece: u32,
    /// Body of the triangle.
    pub triangle_body: u32,
    /// The triangle.
    pub triangle: u32,
    /// Its piece.
    pub triangle_piece: u32,
    /// The nearest point on the triangle, barycentric.
    pub barycentric: [f64; 3],
    /// The triangle's outward unit normal (pushes the vertex out).
    pub normal: [f64; 3],
    /// How deep the vertex is inside (m, > 0).
    pub depth: f64,
}

/// What detection skipped, and why (nothing is skipped silently). Fields may be added: build one
/// with `Skipped::default()`.
#[derive(Debug, Clone, Default, PartialEq)]
#[non_exhaustive]
pub struct Skipped {
    /// Bodies with a non-finite vertex position (left out entirely).
    pub non_finite_bodies: Vec<u32>,
    /// Degenerate (zero-area) triangles left out.
    pub degenerate_triangles: usize,
    /// Triangles whose corners lie in different pieces, left out: where a cut severed the body
    /// but left its render surface joined, such a triangle stretches across the gap as the
    /// pieces part and is the surface of neither (it faced the other piece's vertices from up
    /// to 5 cm away, and their projection flung the pieces apart: `tumor_resection` driven by
    /// hand with soft contact on).
    pub straddling_triangles: usize,
}

/// [`ContactNodes::inverse_masses`] of a model's nodes: `1/m`, or 0 for fixed (held) or massless
/// nodes, which take no share of an impulse.
pub fn inverse_masses<T: crate::Real>(model: &crate::model::EfgModel<T>) -> Vec<f64> {
    model
        .masses()
        .iter()
        .enumerate()
        .map(|(k, m)| {
            let m = m.to_f64();
            if model.is_fixed(k) || m <= 0.0 { 0.0 } else { 1.0 / m }
        })
        .collect()
}

/// A body's nodal state for the response.
#[derive(Debug, Clone, Copy)]
pub struct ContactNodes<'a> {
    /// Node velocities (m/s).
    pub velocities: &'a [[f64; 3]],
    /// Node inverse masses (1/kg); 0 for fixed or held nodes.
    pub inverse_masses: &'a [f64],
}

/// The impulse between two pieces over the step: what piece `a` received (piece `b` received
/// the opposite).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairImpulse {
    /// (body, piece) of one side.
    pub a: (u32, u32),
    /// (body, piece) of the other.
    pub b: (u32, u32),
    /// Impulse on `a` (N s), world frame.
    pub impulse_on_a: [f64; 3],
    /// Contacts between them.
    pub contacts: usize,
}

/// The response: per body the nodal corrections (empty where nothing touched it), and the
/// impulse per touching pair.
#[derive(Debug, Clone, Default)]
pub struct Resolution {
    /// Per body: displacement corrections (m), one per node, or empty.
    pub du: Vec<Vec<[f64; 3]>>,
    /// Per body: velocity corrections (m/s), one per node, or empty.
    pub dv: Vec<Vec<[f64; 3]>>,
    /// Per pair of pieces in contact.
    pub pairs: Vec<PairImpulse>,
}

/// (body, piece) of each side of a pair.
type PairKey = ((u32, u32), (u32, u32));

struct PieceTree {
    piece: u32,
    /// Triangles of the piece (body numbering); BVH leaf `i` is `triangles[i]`.
    triangles: Vec<u32>,
    bvh: Bvh,
    aabb: Aabb,
}

#[derive(Default)]
struct BodyCache {
    topology: Option<u64>,
    pieces: Vec<PieceTree>,
    /// Area-weighted vertex normals of the deformed surface.
    normals: Vec<Vec3>,
    /// Per vertex: whether it is on a cut face (within a piece without self contact only these
    /// touch, and only cut faces).
    caps: Vec<bool>,
    /// Per triangle: its corners lie in different pieces (see [`Skipped::straddling_triangles`]).
    straddling: Vec<bool>,
    /// How many of `straddling` are set (counted when the topology changes, not every frame).
    straddling_count: usize,
    used: bool,
}

/// Contact between soft bodies, with its broad phase kept from frame to frame.
#[derive(Default)]
pub struct SoftContact {
    caches: HashMap<u64, BodyCache>,
    workspace: BvhWorkspace,
    contacts: Vec<Contact>,
    skipped: Skipped,
}

impl std::fmt::Debug for SoftContact {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SoftContact")
            .field("bodies", &self.caches.len())
            .field("contacts", &self.contacts.len())
            .finish()
    }
}

fn piece_of(s: &ContactSurface, v: u32) -> u32 {
    if s.vertex_piece.is_empty() { 0 } else { s.vertex_piece.get(v as usize).copied().unwrap_or(NO_PIECE) }
}

fn vec(p: [f32; 3]) -> DVec3 {
    Vec3::from(p).as_dvec3()
}

impl SoftContact {
    /// An empty contact world.
    pub fn new() -> Self {
        Self::default()
    }

    /// The contacts the last [`SoftContact::detect`] found.
    pub fn contacts(&self) -> &[Contact] {
        &self.contacts
    }

    /// What the last detection skipped.
    pub fn skipped(&self) -> &Skipped {
        &self.skipped
    }

    /// Finds every surface vertex inside another piece's surface, inside the other face of a
    /// slit in its own piece, or (with self contact) inside a distant part of its own piece.
    /// `rows[i]` maps body `i`'s vertices onto its nodes. Bodies with a non-finite position are
    /// skipped (see [`SoftContact::skipped`]); `asleep[i]` bodies are compared only with awake
    /// ones.
    pub fn detect(
        &mut self,
        surfaces: &[ContactSurface],
        rows: &[&dyn ContactRows],
        asleep: &[bool],
        settings: &SoftContactSettings,
    ) -> &[Contact] {
        self.contacts.clear();
        self.skipped = Skipped::default();
        for c in self.caches.values_mut() {
            c.used = false;
        }
        if !settings.enabled {
            return &self.contacts;
        }
        let mut ok = vec![true; surfaces.len()];
        for (i, s) in surfaces.iter().enumerate() {
            if s.positions.iter().any(|p| !p.iter().all(|c| c.is_finite()))
                || !(s.band.is_finite() && s.motion.is_finite())
            {
                ok[i] = false;
                self.skipped.non_finite_bodies.push(i as u32);
                continue;
            }
            let cache = self.caches.entry(s.key).or_default();
            cache.used = true;
            self.skipped.degenerate_triangles += refresh(cache, s, &mut self.workspace);
            self.skipped.straddling_triangles += cache.straddling_count;
        }
        self.caches.retain(|_, c| c.used);

        // every pair of pieces whose boxes, grown by the capture radius, meet
        for i in 0..surfaces.len() {
            if !ok[i] {
                continue;
            }
            for j in i..surfaces.len() {
                if !ok[j] || (asleep.get(i) == Some(&true) && asleep.get(j) == Some(&true)) {
                    continue;
                }
                let (si, sj) = (&surfaces[i], &surfaces[j]);
                let radius = si.band.max(sj.band) + si.motion + sj.motion;
                let (ci, cj) = (&self.caches[&si.key], &self.caches[&sj.key]);
                for (pa, a) in ci.pieces.iter().enumerate() {
                    for (pb, b) in cj.pieces.iter().enumerate() {
                        if i == j && pb < pa {
                            continue;
                        }
                        let same = i == j && pa == pb;
                        if same && !si.self_contact && !ci.caps.contains(&true) {
                            continue;
                        }
                        if !a.aabb.loosened(radius as f32).intersects(&b.aabb) {
                            continue;
                        }
                        let f = settings.facing;
                        let within = same.then_some(rows[i]);
                        collide(&mut self.contacts, (i, si, a, ci), (j, sj, b, cj), radius, within, f);
                        if !same {
                            collide(&mut self.contacts, (j, sj, b, cj), (i, si, a, ci), radius, None, f);
                        }
                    }
                }
            }
        }
        &self.contacts
    }

    /// Resolves the last detection's contacts: positions projected apart, approach and slip
    /// removed by impulses. `nodes[i]` is `None` for a body with no contact (it gets no
    /// correction); `rows[i]` maps body `i`'s vertices onto its nodes.
    pub fn resolve(
        &self,
        surfaces: &[ContactSurface],
        rows: &[&dyn ContactRows],
        nodes: &[Option<ContactNodes>],
        settings: &SoftContactSettings,
    ) -> Resolution {
        let n = surfaces.len();
        let mut out = Resolution { du: vec![Vec::new(); n], dv: vec![Vec::new(); n], pairs: Vec::new() };
        // Per contact, the merged terms (body, node, gap coefficient c, response coefficient a):
        // the gap's gradient is c (the vertex's weights, minus the triangle point's), and an
        // impulse J changes node k's velocity by a_k J, where each side's impulse is spread over
        // its free nodes in proportion to weight times mass (a_k = phi_k / sum_j phi_j m_j): the
        // side gains exactly J of momentum, and a light node at the body's edge is not flung
        // (the least-kinetic-energy split would move it by depth / phi_k).
        let mut terms: Vec<Term> = Vec::new();
        let mut ranges = Vec::with_capacity(self.contacts.len());
        let mut w_inv = Vec::with_capacity(self.contacts.len());
        let (mut rn, mut rw) = (Vec::new(), Vec::new());
        let mut side: Vec<(u32, f64)> = Vec::new();
        for c in &self.contacts {
            let start = terms.len();
            let (vb, tb) = (c.probe_body as usize, c.triangle_body as usize);
            let (Some(Some(na)), Some(Some(nb))) = (nodes.get(vb), nodes.get(tb)) else {
                ranges.push(start..start);
                w_inv.push(0.0);
                continue;
            };
            for (body, state, sign) in [(vb, na, 1.0), (tb, nb, -1.0)] {
                side.clear();
                let (tri, bary) = if sign > 0.0 {
                    (c.probe, c.probe_barycentric)
                } else {
                    (surfaces[tb].triangles[c.triangle as usize], c.barycentric)
                };
                for (corner, &v) in tri.iter().enumerate() {
                    if bary[corner] == 0.0 {
                        continue;
                    }
                    rows[body].vertex_row(v as usize, &mut rn, &mut rw);
                    for (&k, &w) in rn.iter().zip(&rw) {
                        let w = w * bary[corner];
                        match side.iter_mut().find(|e| e.0 == k) {
                            Some(e) => e.1 += w,
                            None => side.push((k, w)),
                        }
                    }
                }
                let im = |k: u32| state.inverse_masses.get(k as usize).copied().unwrap_or(0.0);
                let moving: f64 = side.iter().filter(|e| im(e.0) > 0.0).map(|&(k, w)| w / im(k)).sum();
                for &(k, w) in &side {
                    let a = if im(k) > 0.0 && moving > 0.0 { w / moving } else { 0.0 };
                    let t = Term { body: body as u32, node: k, c: sign * w, a: sign * a };
                    match terms[start..].iter_mut().find(|e| e.body == t.body && e.node == t.node) {
                        Some(e) => {
                            e.c += t.c;
                            e.a += t.a;
                        }
                        None => terms.push(t),
                    }
                }
            }
            // the gap's change per unit impulse; no node moves by more than twice the gap it
            // closes (a vertex held almost only by fixed nodes would fling its free ones)
            let w: f64 = terms[start..].iter().map(|t| t.c * t.a).sum();
            let a_max = terms[start..].iter().map(|t| t.a.abs()).fold(0.0, f64::max);
            ranges.push(start..terms.len());
            w_inv.push(w.max(0.5 * a_max));
            for b in [vb, tb] {
                if out.du[b].is_empty() {
                    let len = nodes[b].map_or(0, |s| s.velocities.len());
                    out.du[b] = vec![[0.0; 3]; len];
                    out.dv[b] = vec![[0.0; 3]; len];
                }
            }
        }
        let velocity = |b: u32, k: u32| {
            nodes[b as usize]
                .and_then(|s| s.velocities.get(k as usize).copied())
                .map(DVec3::from)
                .unwrap_or(DVec3::ZERO)
        };
        let mut normal_impulse = vec![0.0f64; self.contacts.len()];
        let mut slip_impulse = vec![DVec3::ZERO; self.contacts.len()];
        // Many probes share each node (a face's probes outnumber its nodes): each contact's step
        // is relaxed by the number of contacts on its busiest node, so that the sweep averages
        // them instead of piling every one's full correction onto the shared nodes (which
        // overshoots and diverges); both sides keep opposite impulses, so momentum stays exact.
        let mut load: Vec<Vec<f64>> = out.du.iter().map(|d| vec![0.0; d.len()]).collect();
        let a_max: Vec<f64> =
            ranges.iter().map(|r| terms[r.clone()].iter().map(|t| t.a.abs()).fold(0.0, f64::max)).collect();
        for (ci, r) in ranges.iter().enumerate() {
            for t in &terms[r.clone()] {
                if a_max[ci] > 0.0 {
                    load[t.body as usize][t.node as usize] += t.a.abs() / a_max[ci];
                }
            }
        }
        let relax: Vec<f64> = ranges
            .iter()
            .map(|r| 1.0 / terms[r.clone()].iter().map(|t| load[t.body as usize][t.node as usize]).fold(1.0, f64::max))
            .collect();
        for _ in 0..settings.sweeps.max(1) {
            for (ci, c) in self.contacts.iter().enumerate() {
                let w = w_inv[ci] / relax[ci];
                if !(w > 0.0) {
                    continue;
                }
                let r = ranges[ci].clone();
                let nrm = DVec3::from(c.normal);
                // positions: close the remaining gap
                let mut gap = -c.depth;
                for t in &terms[r.clone()] {
                    gap += t.c * nrm.dot(DVec3::from(out.du[t.body as usize][t.node as usize]));
                }
                if gap < 0.0 {
                    let p = -gap / w;
                    for t in &terms[r.clone()] {
                        let du = &mut out.du[t.body as usize][t.node as usize];
                        *du = (DVec3::from(*du) + nrm * (t.a * p)).to_array();
                    }
                }
                // velocities: no approach, Coulomb slip (accumulated impulses, clamped)
                let mut rel = DVec3::ZERO;
                for t in &terms[r.clone()] {
                    rel += (velocity(t.body, t.node) + DVec3::from(out.dv[t.body as usize][t.node as usize])) * t.c;
                }
                let vn = rel.dot(nrm);
                let new_normal = (normal_impulse[ci] - vn / w).max(0.0);
                let dn = new_normal - normal_impulse[ci];
                normal_impulse[ci] = new_normal;
                let vt = rel - nrm * vn;
                let mu = (surfaces[c.probe_body as usize].friction + surfaces[c.triangle_body as usize].friction) * 0.5;
                let mut slip = slip_impulse[ci] - vt / w;
                let limit = mu * new_normal;
                if slip.length() > limit {
                    slip *= limit / slip.length();
                }
                let dt = slip - slip_impulse[ci];
                slip_impulse[ci] = slip;
                let j = nrm * dn + dt;
                if j == DVec3::ZERO {
                    continue;
                }
                for t in &terms[r.clone()] {
                    let dv = &mut out.dv[t.body as usize][t.node as usize];
                    *dv = (DVec3::from(*dv) + j * t.a).to_array();
                }
            }
        }
        // the impulse per pair of pieces
        let mut pairs: HashMap<PairKey, (DVec3, usize)> = HashMap::new();
        for (ci, c) in self.contacts.iter().enumerate() {
            if !(w_inv[ci] > 0.0) {
                continue;
            }
            let j = DVec3::from(c.normal) * normal_impulse[ci] + slip_impulse[ci];
            let (va, tb) = ((c.probe_body, c.probe_piece), (c.triangle_body, c.triangle_piece));
            let (key, sign) = if va <= tb { ((va, tb), 1.0) } else { ((tb, va), -1.0) };
            let e = pairs.entry(key).or_insert((DVec3::ZERO, 0));
            e.0 += j * sign;
            e.1 += 1;
        }
        out.pairs = pairs
            .into_iter()
            .map(|((a, b), (j, n))| PairImpulse { a, b, impulse_on_a: j.to_array(), contacts: n })
            .collect();
        out.pairs.sort_by_key(|p| (p.a, p.b));
        out
    }
}

/// One node's part in a contact.
#[derive(Debug, Clone, Copy)]
struct Term {
    body: u32,
    node: u32,
    /// Its coefficient in the gap (and the relative velocity).
    c: f64,
    /// Its velocity change per unit impulse.
    a: f64,
}

fn triangle_aabb(s: &ContactSurface, t: [u32; 3]) -> Aabb {
    let p = t.map(|v| Vec3::from(s.positions[v as usize]));
    Aabb::new(p[0].min(p[1]).min(p[2]), p[0].max(p[1]).max(p[2]))
}

/// Brings a body's BVHs up to date: rebuilt when its topology changed, else leaves updated and
/// refitted. Returns the degenerate triangles left out.
fn refresh(cache: &mut BodyCache, s: &ContactSurface, workspace: &mut BvhWorkspace) -> usize {
    let mut degenerate = 0;
    let area = |t: [u32; 3]| {
        let p = t.map(|v| vec(s.positions[v as usize]));
        (p[1] - p[0]).cross(p[2] - p[0]).length()
    };
    if cache.topology != Some(s.topology) {
        cache.topology = Some(s.topology);
        cache.caps = vec![false; s.positions.len()];
        for t in s.triangles.get(s.cap_triangles.0..s.cap_triangles.1).unwrap_or(&[]) {
            for &v in t {
                if let Some(c) = cache.caps.get_mut(v as usize) {
                    *c = true;
                }
            }
        }
        let mut by_piece: HashMap<u32, Vec<u32>> = HashMap::new();
        cache.straddling = vec![false; s.triangles.len()];
        for (ti, t) in s.triangles.iter().enumerate() {
            if t.iter().any(|&v| v as usize >= s.positions.len()) {
                degenerate += 1;
                continue;
            }
            let p = piece_of(s, t[0]);
            if t[1..].iter().any(|&v| piece_of(s, v) != p) {
                cache.straddling[ti] = true;
                continue;
            }
            if p != NO_PIECE {
                by_piece.entry(p).or_default().push(ti as u32);
            }
        }
        cache.straddling_count = cache.straddling.iter().filter(|&&x| x).count();
        let mut pieces: Vec<_> = by_piece.into_iter().collect();
        pieces.sort_by_key(|(p, _)| *p);
        cache.pieces = pieces
            .into_iter()
            .map(|(piece, triangles)| {
                let leaves: Vec<Aabb> = triangles.iter().map(|&t| triangle_aabb(s, s.triangles[t as usize])).collect();
                let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &leaves);
                let aabb = bvh.root_aabb();
                PieceTree { piece, triangles, bvh, aabb }
            })
            .collect();
    } else {
        for p in &mut cache.pieces {
            for (leaf, &t) in p.triangles.iter().enumerate() {
                let aabb = triangle_aabb(s, s.triangles[t as usize]);
                p.bvh.update_partially_if_present(aabb, leaf as u32, 0.0);
            }
            p.bvh.refit(workspace);
            p.aabb = p.bvh.root_aabb();
        }
    }
    cache.normals.clear();
    cache.normals.resize(s.positions.len(), Vec3::ZERO);
    for (ti, t) in s.triangles.iter().enumerate() {
        // a straddling triangle's area grows as the pieces part: it would turn its corners'
        // normals toward the gap
        if t.iter().any(|&v| v as usize >= s.positions.len()) || cache.straddling.get(ti) == Some(&true) {
            continue;
        }
        let p = t.map(|v| Vec3::from(s.positions[v as usize]));
        let n = (p[1] - p[0]).cross(p[2] - p[0]);
        for v in t {
            cache.normals[*v as usize] += n;
        }
    }
    for n in &mut cache.normals {
        *n = n.normalize_or_zero();
    }
    for p in &cache.pieces {
        degenerate += p.triangles.iter().filter(|&&t| !(area(s.triangles[t as usize]) > 0.0)).count();
    }
    degenerate
}

/// The probes of piece `a` (body `ia`) inside piece `b` (body `ib`); `within` (the body's rows)
/// when the two are one piece.
fn collide(
    out: &mut Vec<Contact>,
    (ia, sa, a, ca): (usize, &ContactSurface, &PieceTree, &BodyCache),
    (ib, sb, b, _cb): (usize, &ContactSurface, &PieceTree, &BodyCache),
    radius: f64,
    within: Option<&dyn ContactRows>,
    facing: f64,
) {
    let zone = b.aabb.loosened(radius as f32);
    let mut seen = vec![false; sa.positions.len()];
    let caps_only = within.is_some() && !sa.self_contact;
    let spacing = sa.band;
    let (mut own, mut w, mut probes) = (Vec::new(), Vec::new(), Vec::new());
    let buffer = std::cell::RefCell::new((Vec::new(), Vec::new()));
    let cap_range = sb.cap_triangles.0..sb.cap_triangles.1;
    for &t in &a.triangles {
        let tri = sa.triangles[t as usize];
        let is_cap = (sa.cap_triangles.0..sa.cap_triangles.1).contains(&(t as usize));
        if caps_only && !is_cap {
            continue;
        }
        let p = tri.map(|v| vec(sa.positions[v as usize]));
        let face = (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero();
        let r = tri.map(|v| DVec3::from(sa.rest_positions.get(v as usize).copied().unwrap_or([0.0; 3])));
        let rest_face = (r[1] - r[0]).cross(r[2] - r[0]).normalize_or_zero();
        // the probes of this triangle: its corners not yet seen, and points inside a large one
        probes.clear();
        for (k, &v) in tri.iter().enumerate() {
            if !std::mem::replace(&mut seen[v as usize], true) && piece_of(sa, v) == a.piece {
                let nv = ca.normals.get(v as usize).copied().unwrap_or(Vec3::ZERO).as_dvec3();
                probes.push(([v; 3], [1.0, 0.0, 0.0], p[k], nv));
            }
        }
        let longest = (p[1] - p[0]).length().max((p[2] - p[1]).length()).max((p[0] - p[2]).length());
        let n = (longest / spacing).ceil().min(6.0) as usize;
        if n >= 2 {
            for i in 0..=n {
                for j in 0..=(n - i) {
                    let k = n - i - j;
                    if i == n || j == n || k == n {
                        continue; // a corner
                    }
                    let bary = [i as f64 / n as f64, j as f64 / n as f64, k as f64 / n as f64];
                    probes.push((tri, bary, p[0] * bary[0] + p[1] * bary[1] + p[2] * bary[2], face));
                }
            }
        }
        for &(pv, pb, xd, nv) in &probes {
            let x = xd.as_vec3();
            if !zone.contains_local_point(x) {
                continue;
            }
            let rest = (0..3)
                .map(|k| DVec3::from(sa.rest_positions.get(pv[k] as usize).copied().unwrap_or([f64::NAN; 3])) * pb[k])
                .sum::<DVec3>();
            if let Some(rows) = within {
                own.clear();
                let mut nodes = Vec::new();
                for k in 0..3 {
                    if pb[k] != 0.0 {
                        rows.vertex_row(pv[k] as usize, &mut nodes, &mut w);
                        own.extend_from_slice(&nodes);
                    }
                }
                own.sort_unstable();
                own.dedup();
            }
            let nearest = |reach: f32, facing_only: bool, off_plane: f64| {
                b.bvh.find_best(
                    reach,
                    |node, _| node.aabb().distance_to_local_point(x, true),
                    |leaf, _| {
                        let ti = b.triangles[leaf as usize];
                        let tri = sb.triangles[ti as usize];
                        if let Some(rows) = within {
                            // One piece: the two faces of a slit (cut faces that faced each other at
                            // rest), or with self contact parts that share no node; never what lay
                            // behind the triangle at rest (the far side of the body).
                            let on_cap = cap_range.contains(&(ti as usize));
                            if (caps_only && !on_cap) || tri.iter().any(|u| pv.contains(u)) {
                                return None;
                            }
                            let r = tri
                                .map(|u| DVec3::from(sb.rest_positions.get(u as usize).copied().unwrap_or([0.0; 3])));
                            let rn = (r[1] - r[0]).cross(r[2] - r[0]).normalize_or_zero();
                            if (rest - r[0]).dot(rn) < -0.5 * sa.band {
                                return None;
                            }
                            let slit = is_cap && on_cap && rest_face.dot(rn) < -0.9;
                            if !slit {
                                if caps_only {
                                    return None;
                                }
                                let mut buf = buffer.borrow_mut();
                                let (nodes, weights) = &mut *buf;
                                for &u in &tri {
                                    rows.vertex_row(u as usize, nodes, weights);
                                    if nodes.iter().any(|n| own.binary_search(n).is_ok()) {
                                        return None;
                                    }
                                }
                            }
                        }
                        let q3 = tri.map(|u| vec(sb.positions[u as usize]));
                        let (q, bary) = closest_on_triangle(xd, &q3);
                        let nrm = (q3[1] - q3[0]).cross(q3[2] - q3[0]);
                        let len = nrm.length();
                        if !(len > 0.0) || (facing_only && nv.dot(nrm / len) > -facing) {
                            return None;
                        }
                        let signed = (xd - q).dot(nrm / len);
                        if !(signed.abs() > off_plane) {
                            return None;
                        }
                        Some((q.distance(xd) as f32, (ti, bary, nrm / len, signed)))
                    },
                )
            };
            let Some((_, (d_facing, (ti, bary, nrm, signed)))) = nearest(radius as f32, true, f64::NEG_INFINITY) else {
                continue;
            };
            let half = 0.5 * sa.band;
            // A probe inside the piece lies over the triangle it is nearest to: with a capture
            // radius grown by the step's motion, a probe under a far triangle's plane, tens of
            // mm to its side, is not inside it (after a lift in `tumor_resection` driven by
            // hand, the organ's bottom found a triangle of the lifted piece 16 cm away, 7 cm
            // "deep").
            // (Asked first: it is one square root, the thin-piece query below a BVH walk.)
            let lateral = ((d_facing as f64).powi(2) - signed * signed).max(0.0).sqrt();
            if signed < 0.0 && lateral > -signed + half {
                continue;
            }
            // The nearest facing triangle can be the far side of a thin piece: a probe outside
            // it whose near side faces away, or a probe at its edge inside it by a little through
            // a side that does not face the probe, came out "inside" by the piece's thickness.
            // So a contact stands only if no triangle of the piece nearer than the facing one by
            // half a band has the probe off its plane (in front of it: outside; behind it: the
            // penetration is through that one). (Found so after a cut freed a 2 cm piece:
            // thousands of false contacts tens of mm deep. Picking the nearest triangle of all
            // and asking it to face let block edges through instead: the colliding blocks' test
            // overlapped 3.2 mm. A probe on the plane of a nearer side, such as the rim of a
            // block deep in the block below, stays a contact: "off" means by a thousandth of a
            // band.)
            if signed < 0.0 && d_facing as f64 > half {
                let closer = d_facing - half as f32;
                if nearest(closer, false, 1e-3 * sa.band).is_some_and(|(_, (d, _))| d < closer) {
                    continue;
                }
            }
            if signed < 0.0 {
                out.push(Contact {
                    probe_body: ia as u32,
                    probe: pv,
                    probe_barycentric: pb,
                    probe_piece: a.piece,
                    triangle_body: ib as u32,
                    triangle: ti,
                    triangle_piece: b.piece,
                    barycentric: bary,
                    normal: nrm.to_array(),
                    depth: -signed,
                });
            }
        }
    }
}

/// The point of triangle `t` nearest `p` and its barycentric coordinates (Ericson, Real-Time
/// Collision Detection 5.1.5).
pub fn closest_on_triangle(p: DVec3, t: &[DVec3; 3]) -> (DVec3, [f64; 3]) {
    let (a, b, c) = (t[0], t[1], t[2]);
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return (a, [1.0, 0.0, 0.0]);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return (b, [0.0, 1.0, 0.0]);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (a + ab * v, [1.0 - v, v, 0.0]);
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return (c, [0.0, 0.0, 1.0]);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (a + ac * w, [1.0 - w, 0.0, w]);
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (b + (c - b) * w, [0.0, 1.0 - w, w]);
    }
    let denom = va + vb + vc;
    if !(denom.abs() > 0.0) {
        return (a, [1.0, 0.0, 0.0]); // degenerate: its corner
    }
    let (v, w) = (vb / denom, vc / denom);
    (a + ab * v + ac * w, [1.0 - v - w, v, w])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_point_of_a_triangle_is_its_barycentric_blend() {
        // invariant: q = sum b_i t_i and the b_i sum to 1; tolerance: f64 round-off
        let t = [DVec3::ZERO, DVec3::X, DVec3::Y];
        for p in [
            DVec3::new(0.2, 0.2, 1.0),
            DVec3::new(2.0, 0.1, -1.0),
            DVec3::new(-1.0, -1.0, 0.0),
            DVec3::new(0.7, 0.7, 0.3),
        ] {
            let (q, b) = closest_on_triangle(p, &t);
            let blend = t[0] * b[0] + t[1] * b[1] + t[2] * b[2];
            assert!((blend - q).length() < 1e-12, "{p}: {q} vs {blend}");
            assert!((b.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(b.iter().all(|&x| x >= -1e-12));
        }
    }
}
