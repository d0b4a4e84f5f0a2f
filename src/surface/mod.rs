//! The render surface: a triangle mesh independent of the volume resolution (as in the paper),
//! each vertex mapped to the nodes that support it, with MLS weights stored in padded rows:
//! `x_v = X_v + sum_i w_vi u_i`. After a cut, the vertices near the new cut triangles are
//! re-mapped to the nodes visible from them, so each side of a cut follows its own side.
//!
//! A cut splits the surface: every mesh edge the cut surface crosses an odd number of times (or
//! an even number where it severed the edge's ends, see `Crossing`) gets a vertex on each side
//! at the crossing, the triangles it crosses are split along the cut,
//! and each loop of new boundary edges is closed by a cap: a constrained Delaunay triangulation
//! of the loop and of points on the cut sheet inside it (see `cap`), so that the face follows
//! the sheet in well-shaped triangles whose vertices know what is inside the body there.
//! Every piece's surface stays closed and consistently oriented by construction: each
//! boundary edge gets exactly one cap triangle using it the other way round. A cut that ends
//! inside a triangle opens it as far as its far vertex (the crack tip). The split is rebuilt from
//! the uncut mesh after every cut (its first `base` vertices never change numbering), but what
//! costs is kept from the split before and redone only where the frame's new triangles reach:
//! the base edges' crossings (looked at again only near the new triangles, and the edges
//! crossed an even number of times at every split), the caps' ear clipping (a loop that is the
//! same, with the same answers to its diagonal questions, takes its triangulation again) and the
//! split vertices' rows (kept while the new triangles hide none of the nodes they see). So a
//! cut's surface work follows what its blade touched, not the cuts before it (but for the edges
//! crossed an even number of times so far, asked again at each split: 27 in a hand-driven
//! resection); a unit test checks that the result is the from-scratch split's, bit for bit. The
//! new vertices live in rows reserved at creation (half the mesh plus 1,024). When a long
//! session's cuts need more, the rows grow by half at once ([`SurfaceMapping::storage_grows`]
//! counts it; the next upload is a full one): a split is never skipped for lack of room.

use foldhash::{HashMap, HashMapExt, HashSet, HashSetExt};

use glam::DVec3;
use rayon::prelude::*;

use crate::cut::{CutReport, CutSurface};
use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::{EfgModel, NO_INDEX, TriMesh, UploadBytes, union_of_cell_boxes};
use crate::rows::PaddedRows;

mod cap;
use cap::{CapReach, ear_clip, newell, refine_cap};

/// Per surface vertex (positions `x`), the unit area-weighted normals of the skin's triangles
/// and of the cut faces' (`caps`, see [`SurfaceMapping::cap_triangles`]) apart, so that a
/// renderer that gives a cut face's rim its own vertices keeps the rim sharp; a vertex on no
/// triangle of a kind gets `(0, 1, 0)` there. [`crate::gpu::GpuSurface`] computes the same on
/// the device. A vertex past `x` is read as the origin (and gets no normal).
pub fn split_normals(
    x: &[[f32; 3]],
    tris: &[[u32; 3]],
    caps: std::ops::Range<usize>,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    use glam::Vec3;
    let mut skin = vec![Vec3::ZERO; x.len()];
    let mut cap = vec![Vec3::ZERO; x.len()];
    for (t, tri) in tris.iter().enumerate() {
        let [a, b, c] = tri.map(|v| Vec3::from(x.get(v as usize).copied().unwrap_or_default()));
        let n = (b - a).cross(c - a);
        let acc = if caps.contains(&t) { &mut cap } else { &mut skin };
        for &v in tri {
            if let Some(s) = acc.get_mut(v as usize) {
                *s += n;
            }
        }
    }
    let unit = |v: Vec<Vec3>| v.into_iter().map(|n| n.normalize_or(Vec3::Y).to_array()).collect();
    (unit(skin), unit(cap))
}

/// A closed render mesh embedded in an EFG body.
#[derive(Debug, Clone)]
pub struct SurfaceMapping<T: Real> {
    mesh: TriMesh,
    /// The mesh as mapped at creation (Morton order): what every split starts from.
    base: TriMesh,
    /// Base vertex -> the base triangles using it.
    base_vertex_tris: Vec<Vec<u32>>,
    /// Splits that could not be installed (the previous split was kept): none since the rows
    /// grow; kept so that callers can assert it.
    splits_skipped: usize,
    /// Times the vertex rows grew past the reserve.
    storage_grows: usize,
    /// The rows of the last split's edge vertices, by (crossed edge, side): where the vertex
    /// was mapped and its nodes and weights. The split is rebuilt from the base mesh after every
    /// cut, but a vertex whose edge, crossing and neighbourhood the new cut did not change keeps
    /// its row, so a cut's surface work follows what it touched, not the cut so far.
    row_cache: HashMap<RowKey, CachedRow<T>>,
    /// The base edges the cut crosses, and where (see [`Crossing`]). Kept from split to split: a
    /// cut changes the crossings of the edges its own triangles come near only (and whether an
    /// edge crossed an even number of times is severed, asked again at every split).
    crossings: HashMap<(u32, u32), Crossing>,
    /// The base edges the cut crosses an even number of times (severed or not), with where and
    /// their ends' nearest visible nodes: whether one is severed is asked again at every split
    /// (see [`Crossing`]), from these nodes' pieces.
    even_edges: HashMap<(u32, u32), EvenEdge>,
    /// How many of the cut's triangles `crossings` accounts for.
    crossings_upto: usize,
    /// The longest base edge: an edge a triangle crosses has both ends within it of the triangle.
    edge_reach: f64,
    /// The last split's cap triangulations, by loop (see [`CapEntry`]).
    cap_cache: CapCache,
    /// Split vertices the last update mapped afresh, and reused from the cache.
    mapped_last: (usize, usize),
    /// What the last split asked the cut (see [`SurfaceMapping::split_edges_asked`]).
    asked_last: usize,
    /// The cap triangles of the split (the last ones of the mesh's triangles).
    caps: std::ops::Range<usize>,
    /// Per triangle before the caps, its stable slot (empty: each its own number).
    triangle_slots: Vec<u32>,
    /// Per vertex past the base ones: the base vertex it was made from (its side's end of the
    /// crossed edge; for a cap centre, a vertex of its loop's).
    origin: Vec<u32>,
    rest: Vec<Vec3<T>>,
    vertex_nodes: PaddedRows<u32>,
    weights: PaddedRows<T>,
    /// The base vertices by background cell.
    cells: VertexCells,
    node_count: usize,
    /// Per vertex past the base ones, its row identity in the last split (`None`: a cap centre).
    vertex_keys: Vec<Option<RowKey>>,
    /// Where each vertex of the numbering at the last [`SurfaceMapping::take_renumbering`] is
    /// now, if a split renumbered them since.
    renumbering: Option<Vec<u32>>,
    /// Whether splits record their renumbering ([`SurfaceMapping::track_renumbering`]).
    tracking: bool,
}

/// A split vertex's identity: the base edge it lies on (ascending) and the side (the edge's
/// end) it belongs to.
type SplitKey = ((u32, u32), u32);

/// A split vertex's row identity across splits: an edge vertex, or a cap's interior point by the
/// bits of the point it is mapped from (its place on the cut sheet, nudged into its piece: the
/// two faces of one cut share the sheet, not the nudge).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum RowKey {
    Edge(SplitKey),
    Inside([u64; 3]),
}

/// A loop vertex's identity across splits: a base vertex `(v, NO_INDEX, v, 0)`, or a split
/// vertex `(edge.0, edge.1, side, crossing parameter's bits)` (its rest position follows).
type LoopVertex = (u32, u32, u32, u64);

/// The caps' triangulations by loop, kept from one split to the next.
type CapCache = HashMap<Vec<LoopVertex>, CapEntry>;

/// A cap loop's triangulation, as the last split made it: the answers the triangulation got to
/// "is this diagonal already an edge?", and its result (`None`: the loop took a fan; indices from
/// the loop's length on are its interior points). The same loop with the same answers, and no
/// cut triangle added within `reach` (where its interior points were looked for on the sheet),
/// triangulates the same way, so only then is the entry used.
#[derive(Debug, Clone)]
struct CapEntry {
    asked: Vec<(u32, u32, bool)>,
    triangles: Option<Vec<[usize; 3]>>,
    interior: Vec<DVec3>,
    reach: Option<CapReach>,
}

/// A split vertex's mapping, as the last split made it.
#[derive(Debug, Clone)]
struct CachedRow<T> {
    at: [f64; 3],
    nodes: Vec<u32>,
    weights: Vec<T>,
    /// The radius the row depends on.
    reach: f64,
    /// The nodes whose visibility its mapping asked, and the answers (`None` for a cap
    /// centre's row, set from its loop).
    asked: Option<Vec<(u32, bool)>>,
}

/// Row capacity of a vertex (nodes it may be mapped to).
const VERTEX_CAPACITY: usize = 24;

impl<T: Real> SurfaceMapping<T> {
    /// Maps every vertex of `mesh` (non-empty, finite; a mesh with holes is mapped as it is) to
    /// the nodes of `model`
    /// whose support covers it, widening the support (up to 3x) for a vertex that the regular
    /// supports leave with fewer than 4 non-coplanar nodes.
    ///
    /// The vertices are renumbered in Morton order of their background cell (the triangles
    /// follow), so that the vertices a cut touches share few upload batches: read
    /// [`SurfaceMapping::mesh`] for the numbering in use.
    pub fn new(model: &EfgModel<T>, mesh: TriMesh) -> Result<Self> {
        mesh.check_basic()?;
        let mesh = morton_order(mesh, model);
        let n = mesh.positions.len();
        let batch = model.settings().batch_rows;
        // rows for the vertices cuts add (two per crossed edge, one per cap)
        let rows_total = n + n / 2 + 1024;
        let mut vertex_nodes = PaddedRows::new(rows_total, VERTEX_CAPACITY, batch, NO_INDEX)?;
        let mut weights = PaddedRows::new(rows_total, VERTEX_CAPACITY, batch, T::ZERO)?;
        let rows: Vec<Result<(Vec<u32>, Vec<T>)>> =
            mesh.positions.par_iter().enumerate().map(|(v, x)| map_vertex(model, v, *x)).collect();
        for (v, r) in rows.into_iter().enumerate() {
            let (nodes, w) = r?;
            vertex_nodes.set_row(v, &nodes)?;
            weights.set_row(v, &w)?;
        }
        let h = model.grid().cell_size;
        let origin = DVec3::from(model.grid().origin);
        let cells = VertexCells::new(&mesh.positions, origin, h, model.grid().dims);
        let rest = mesh.positions.iter().map(|p| cast3(*p)).collect();
        let edge_reach = mesh
            .triangles
            .iter()
            .flat_map(|t| (0..3).map(move |k| (t[k], t[(k + 1) % 3])))
            .map(|(a, b)| DVec3::from(mesh.positions[a as usize]).distance(DVec3::from(mesh.positions[b as usize])))
            .fold(0.0, f64::max);
        let mut base_vertex_tris = vec![Vec::new(); n];
        for (t, tri) in mesh.triangles.iter().enumerate() {
            for &v in tri {
                base_vertex_tris[v as usize].push(t as u32);
            }
        }
        Ok(Self {
            base: mesh.clone(),
            mesh,
            base_vertex_tris,
            splits_skipped: 0,
            storage_grows: 0,
            row_cache: HashMap::new(),
            crossings: HashMap::new(),
            even_edges: HashMap::new(),
            crossings_upto: 0,
            edge_reach,
            cap_cache: HashMap::new(),
            mapped_last: (0, 0),
            asked_last: 0,
            caps: 0..0,
            triangle_slots: Vec::new(),
            origin: Vec::new(),
            rest,
            vertex_nodes,
            weights,
            cells,
            node_count: model.node_count(),
            vertex_keys: Vec::new(),
            renumbering: None,
            tracking: false,
        })
    }

    /// Where each vertex of the surface's numbering at the last call (or when tracking began:
    /// [`SurfaceMapping::track_renumbering`]) is now, if cuts renumbered the surface since
    /// (`None`: they did not, or nothing tracks them): [`crate::model::NO_INDEX`] for a vertex
    /// that is gone. A split keeps the base mesh's vertices at their index and lays out the vertices
    /// past them anew; one of those is found again where the new split has a vertex of the same
    /// identity (the same crossed edge and side, or a cap's interior point mapped from the same
    /// place). Cap centres are not followed. For what refers to vertices across frames, such as
    /// a contact resting on a triangle of this surface.
    pub fn take_renumbering(&mut self) -> Option<Vec<u32>> {
        self.renumbering.take()
    }

    /// From now on each split records where the vertices went, for
    /// [`SurfaceMapping::take_renumbering`] (off by default: finding the vertices again costs
    /// every cut two hash maps of the split vertices).
    pub fn track_renumbering(&mut self) {
        self.tracking = true;
    }

    /// Records where the vertices of the numbering before a split are after it (`keys`: the new
    /// split's identities of the vertices past the base, `old_total` the vertices before it).
    fn record_renumbering(&mut self, keys: &[Option<RowKey>], old_total: usize) {
        if !self.tracking {
            // the identities are kept: tracking started later follows from this split on
            self.vertex_keys = keys.to_vec();
            return;
        }
        let n0 = self.base.positions.len();
        // an identity two vertices share (on either side) is not followed
        let unique = |keys: &[Option<RowKey>]| {
            let mut at: HashMap<RowKey, Option<u32>> = HashMap::new();
            for (k, key) in keys.iter().enumerate() {
                if let Some(key) = key {
                    at.entry(*key).and_modify(|v| *v = None).or_insert(Some((n0 + k) as u32));
                }
            }
            at
        };
        let now = unique(keys);
        let before = unique(&self.vertex_keys);
        let step: Vec<u32> = (0..old_total)
            .map(|v| {
                if v < n0 {
                    return v as u32;
                }
                let key = self.vertex_keys.get(v - n0).copied().flatten();
                key.filter(|k| before.get(k).copied().flatten() == Some(v as u32))
                    .and_then(|k| now.get(&k).copied().flatten())
                    .unwrap_or(NO_INDEX)
            })
            .collect();
        self.renumbering = Some(match self.renumbering.take() {
            None => step,
            Some(prev) => prev.iter().map(|&v| step.get(v as usize).copied().unwrap_or(NO_INDEX)).collect(),
        });
        self.vertex_keys = keys.to_vec();
    }

    /// The mesh (rest positions and triangles), split along the cuts so far.
    pub fn mesh(&self) -> &TriMesh {
        &self.mesh
    }

    /// The mesh as it was before any cut; its vertices are the first ones of [`Self::mesh`].
    pub fn base_mesh(&self) -> &TriMesh {
        &self.base
    }

    /// The base vertex whose attributes (UVs, colours) vertex `v` should copy: `v` itself for a
    /// base vertex, the vertex it was split from for one a cut added.
    pub fn vertex_origin(&self, v: usize) -> u32 {
        let n0 = self.base.positions.len();
        if v < n0 { v as u32 } else { self.origin.get(v - n0).copied().unwrap_or(0) }
    }

    /// Splits that were skipped, keeping the previous split: 0, since a split that needs more
    /// vertex rows than reserved grows them instead (see [`SurfaceMapping::storage_grows`]).
    pub fn splits_skipped(&self) -> usize {
        self.splits_skipped
    }

    /// Times a split needed more vertex rows than there were and the rows grew (by half, at
    /// least to what the split needs plus a quarter of the base mesh): each is one reallocation
    /// and one full upload of the mapping, amortised over the cuts after it.
    pub fn storage_grows(&self) -> usize {
        self.storage_grows
    }

    /// The triangles of [`Self::mesh`] that cap the cut faces (the rest is the skin): what a
    /// renderer shades apart, with the cut sheet's own normals and the interior's colour.
    pub fn cap_triangles(&self) -> std::ops::Range<usize> {
        self.caps.clone()
    }

    /// The last update's split vertices on cut edges: how many were mapped afresh (their edge,
    /// crossing or neighbourhood changed), and how many kept their row from the split before.
    pub fn split_rows_mapped(&self) -> (usize, usize) {
        self.mapped_last
    }

    /// The last update's questions to the cut surface (0 where the cut added no triangle): the
    /// base edges whose crossings its split computed (those near the frame's new triangles)
    /// and the ends of edges crossed an even number of times whose nearest visible node it had
    /// to ask (new, or hidden since). They follow what the frame's blade touched, not the cuts
    /// before it (a session's regression test counts them). Not counted: the pass over the
    /// kept even edges that asks their ends' pieces, and whether the new triangles hide a
    /// kept end farther than the reach (one segment test each).
    pub fn split_edges_asked(&self) -> usize {
        self.asked_last
    }

    /// Vertex -> nodes rows.
    pub fn vertex_nodes(&self) -> &PaddedRows<u32> {
        &self.vertex_nodes
    }

    /// Vertex `v`'s nodes and weights (in f64), into `nodes` and `weights` (cleared first).
    pub fn vertex_row_into(&self, v: usize, nodes: &mut Vec<u32>, weights: &mut Vec<f64>) {
        nodes.clear();
        weights.clear();
        nodes.extend_from_slice(self.vertex_nodes.row(v));
        weights.extend(self.weights.row(v).iter().map(|w| w.to_f64()));
    }

    /// Triangle `t`'s slot (of [`SurfaceMapping::mesh`]'s triangles): a permutation of the
    /// triangles' numbers in which every base triangle no cut touched keeps its place from cut
    /// to cut. A base triangle's slot is its number in the uncut mesh (a split triangle's first
    /// piece takes it), the further pieces of split triangles follow the base triangles in the
    /// base triangles' order, and the caps' slots are their own numbers (so those can move
    /// when a cut splits more). The mesh keeps each split triangle's pieces in its place (what
    /// the contact's and the plugin's passes see); a copy indexed by slot, such as
    /// [`crate::gpu::GpuSurface`]'s, changes in the pieces, the caps and nowhere else.
    pub fn triangle_slot(&self, t: usize) -> usize {
        self.triangle_slots.get(t).map_or(t, |&s| s as usize)
    }

    /// Vertex -> weights rows, aligned with [`SurfaceMapping::vertex_nodes`].
    pub fn weights(&self) -> &PaddedRows<T> {
        &self.weights
    }

    /// Deformed vertex positions for nodal displacements `u` (one per node of the body the
    /// mapping was built on), written into `out`.
    pub fn positions_into(&self, u: &[Vec3<T>], out: &mut Vec<Vec3<T>>) -> Result<()> {
        if u.len() != self.node_count {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} nodal values, got {}",
                self.node_count,
                u.len()
            )));
        }
        out.resize(self.rest.len(), [T::ZERO; 3]);
        out.par_iter_mut().with_min_len(1024).enumerate().for_each(|(v, o)| {
            let mut x = self.rest[v];
            for (&n, &w) in self.vertex_nodes.row(v).iter().zip(self.weights.row(v)) {
                let un = u[n as usize];
                x[0] += w * un[0];
                x[1] += w * un[1];
                x[2] += w * un[2];
            }
            *o = x;
        });
        Ok(())
    }

    /// Area-weighted vertex normals of the deformed positions `x` (one per vertex), unit length.
    pub fn normals(&self, x: &[Vec3<T>]) -> Result<Vec<Vec3<T>>> {
        if x.len() != self.rest.len() {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} vertex positions, got {}",
                self.rest.len(),
                x.len()
            )));
        }
        let mut acc = vec![DVec3::ZERO; x.len()];
        for t in &self.mesh.triangles {
            let p = t.map(|i| DVec3::from(cast3::<T, f64>(x[i as usize])));
            let n = (p[1] - p[0]).cross(p[2] - p[0]);
            for &i in t {
                acc[i as usize] += n;
            }
        }
        Ok(acc.into_iter().map(|n| cast3(n.normalize_or_zero().to_array())).collect())
    }

    /// Re-maps the vertices near the triangles a cut added (see [`CutReport::triangle_range`]) to
    /// the nodes visible from them; their batches go dirty. Returns how many vertices changed.
    /// Then rebuilds the split of the mesh along the whole cut surface (see the module docs).
    pub fn update_after_cut(&mut self, model: &EfgModel<T>, report: &CutReport) -> Result<usize> {
        let tris = &model.cut_surface().triangles()[report.triangle_range.clone()];
        if tris.is_empty() {
            self.asked_last = 0;
            return Ok(0);
        }
        let affected = self.vertices_near(model, tris, 3.0 * model.support_radius());
        // Only vertices that can no longer see one of their nodes through the new triangles are
        // re-mapped (a cut only ever removes visibility). The new triangles hashed by cell, so
        // each vertex-node segment meets only those near it (a frame of a deformed-body cut
        // can sweep hundreds).
        let mut new_sheet = CutSurface::default();
        new_sheet.extend(tris, model.grid());
        // What each of a vertex's nodes answers now: it was visible, so it is hidden now only by
        // a new triangle or dropped. `None` where none is (the row stands): most vertices near
        // the new triangles, asked without building their answers.
        let answers = |v: u32| -> Option<HashMap<u32, bool>> {
            let x = DVec3::from(self.mesh.positions[v as usize]);
            let node = |n: u32| DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize]));
            new_sheet.row_answers(
                x,
                self.vertex_nodes.row(v as usize),
                node,
                |n| model.is_dropped(n as usize),
                model.grid(),
            )
        };
        let affected: Vec<(u32, HashMap<u32, bool>)> =
            affected.into_par_iter().filter_map(|v| answers(v).map(|seen| (v, seen))).collect();
        // Compute every new row first, then commit: a vertex the cut leaves without a
        // well-posed visible support follows its nearest visible node (or stays at rest if it
        // sees none), so the update never stops halfway. Each starts from its nodes' answers
        // (the whole cut is asked only about the others).
        let rows: Vec<(u32, Vec<u32>, Vec<T>)> = affected
            .into_par_iter()
            .map(|(v, mut seen)| {
                let x = self.mesh.positions[v as usize];
                let (nodes, w) = match model.visible_shape_asking(x, VERTEX_CAPACITY, &mut seen) {
                    Some(((nodes, phi, _), _)) => (nodes, phi),
                    None => nearest_visible(model, x, &mut seen),
                };
                (v, nodes, w)
            })
            .collect();
        let mut changed = 0;
        for (v, nodes, w) in rows {
            if nodes.as_slice() != self.vertex_nodes.row(v as usize) {
                self.vertex_nodes.set_row(v as usize, &nodes)?;
                self.weights.set_row(v as usize, &w)?;
                changed += 1;
            }
        }
        changed += self.split(model, &new_sheet)?;
        Ok(changed)
    }

    /// The vertices hashed in the cells within `margin` of any of `tris` (ascending, once each).
    /// Clamped to the grid and one layer round it, where a vertex farther out is hashed (see
    /// [`VertexCells`]): such a vertex is listed whenever the cells reach that layer.
    fn vertices_near(&self, model: &EfgModel<T>, tris: &[[DVec3; 3]], margin: f64) -> Vec<u32> {
        let g = model.grid();
        let (h, origin) = (g.cell_size, DVec3::from(g.origin));
        let dims = DVec3::new(g.dims[0] as f64, g.dims[1] as f64, g.dims[2] as f64);
        let cell = |p: DVec3| ((p - origin) / h).floor().clamp(DVec3::splat(-1.0), dims).as_i64vec3().to_array();
        let boxes: Vec<([i64; 3], [i64; 3])> = tris
            .iter()
            .map(|t| {
                (
                    cell(t[0].min(t[1]).min(t[2]) - DVec3::splat(margin)),
                    cell(t[0].max(t[1]).max(t[2]) + DVec3::splat(margin)),
                )
            })
            .collect();
        // each vertex is hashed in one cell, and each cell is visited once
        let mut out: Vec<u32> = Vec::new();
        for c in union_of_cell_boxes(&boxes) {
            out.extend_from_slice(self.cells.get(c));
        }
        out.sort_unstable();
        out
    }

    /// Rebuilds the split of the base mesh along the cut surface; returns the vertices it
    /// (re)mapped. `new_sheet` holds the triangles cut since the last split (the rows near them
    /// are mapped afresh). The phases: the crossed edges ([`SurfaceMapping::update_crossings`]),
    /// the consistent ones ([`SurfaceMapping::drop_even_crossings_where_strokes_cross`],
    /// [`SurfaceMapping::drop_fully_crossed`]), the split triangles
    /// ([`SurfaceMapping::split_triangles`]), their boundary loops ([`boundary_loops`]) and the
    /// caps closing them ([`SurfaceMapping::cap_loops`]).
    fn split(&mut self, model: &EfgModel<T>, new_sheet: &CutSurface) -> Result<usize> {
        if model.cut_surface().is_empty() {
            self.asked_last = 0;
            return Ok(0);
        }
        let n0 = self.base.positions.len();
        self.update_crossings(model);
        let mut crossed = self.crossings.clone();
        if crossed.is_empty() {
            self.origin.clear();
            self.caps = 0..0;
            self.triangle_slots.clear();
            return self.commit_split(
                model,
                Vec::new(),
                Vec::new(),
                Vec::new(),
                &[],
                self.base.triangles.clone(),
                new_sheet,
            );
        }
        self.drop_even_crossings_where_strokes_cross(&mut crossed);
        self.drop_fully_crossed(&mut crossed);
        let (mut verts, subs) = self.split_triangles(&crossed);
        let loops = boundary_loops(&subs, n0);
        let cap_start = verts.triangles.len();
        let old_caps = std::mem::take(&mut self.cap_cache);
        let (centres, caps_cache) = self.cap_loops(model, new_sheet, &crossed, loops, old_caps, &mut verts);
        self.cap_cache = caps_cache;
        let skipped = self.splits_skipped;
        let caps = cap_start..verts.triangles.len();
        let Split { extra, at, origin, keys, triangles, slots } = verts;
        self.commit_split(model, extra, at, keys, &centres, triangles, new_sheet)?;
        if self.splits_skipped == skipped {
            self.origin = origin;
            self.caps = caps;
            self.triangle_slots = slots;
        }
        Ok(self.mesh.positions.len() - n0)
    }

    /// The base edges the cut crosses, and where: kept from the last split,
    /// the edges near the triangles cut since then looked at again (against the whole cut
    /// surface, so each answer is what a fresh look gives).
    fn update_crossings(&mut self, model: &EfgModel<T>) {
        let cut = model.cut_surface();
        let g = model.grid();
        let pos = |v: u32| DVec3::from(self.base.positions[v as usize]);
        if cut.triangles().len() < self.crossings_upto {
            self.crossings.clear();
            self.even_edges.clear();
            self.crossings_upto = 0;
        }
        let fresh = &cut.triangles()[self.crossings_upto..];
        // no new triangle comes within `margin` of a vertex left out of `near`
        let margin = self.edge_reach.max(g.cell_size);
        let near = self.vertices_near(model, fresh, margin);
        let mut edges: Vec<(u32, u32)> = Vec::new();
        for &v in &near {
            for &t in &self.base_vertex_tris[v as usize] {
                let tri = self.base.triangles[t as usize];
                for k in 0..3 {
                    let (a, b) = (tri[k], tri[(k + 1) % 3]);
                    edges.push((a.min(b), a.max(b)));
                }
            }
        }
        edges.sort_unstable();
        edges.dedup();
        // An end's nearest visible node stands while it is undropped and no new triangle hides
        // it (a cut only ever hides: nodes nearer were hidden or dropped already and stay so,
        // and an end that saw none sees none); where no new triangle comes within `margin` of
        // the end (`far`), none can hide a node within it.
        let mut new_sheet = CutSurface::default();
        if !self.even_edges.is_empty() {
            new_sheet.extend(fresh, g);
        }
        let stands = |v: u32, end: Option<(u32, f64)>, far: bool| match end {
            None => true,
            Some((n, d)) => {
                !model.is_dropped(n as usize)
                    && ((far && d < margin * (1.0 - 1e-6))
                        || !new_sheet.blocks(
                            pos(v),
                            DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize])),
                            g,
                        ))
            }
        };
        // each end's nearest visible node, kept from `old` where it stands; and how many were asked
        let ends = |e: (u32, u32), old: Option<&EvenEdge>, far: bool| -> ([Option<(u32, f64)>; 2], usize) {
            let mut asked = 0;
            let ends = [e.0, e.1].map(|v| {
                let k = usize::from(v == e.1);
                match old {
                    Some(old) if stands(v, old.ends[k], far) => old.ends[k],
                    _ => {
                        asked += 1;
                        nearest_visible_node(model, self.base.positions[v as usize], &mut HashMap::new())
                    }
                }
            });
            (ends, asked)
        };
        let hits: Vec<(Option<Crossing>, Option<EvenEdge>, usize)> = edges
            .par_iter()
            .map(|&(a, b)| {
                let ts = cut.sided_crossings(pos(a), pos(b), g);
                if ts.len() % 2 == 1 {
                    let t = ts[ts.len() / 2];
                    return (Some(Crossing { first: t, last: t, even: false }), None, 0);
                }
                if ts.is_empty() {
                    return (None, None, 0);
                }
                // crossed an even number of times: both ends lie on one side of the sheet, and
                // the edge stays whole unless the cut severed them (see `Crossing`)
                let (ends, asked) = ends((a, b), self.even_edges.get(&(a, b)), false);
                let even = EvenEdge { first: ts[0], last: ts[ts.len() - 1], ends };
                (even.severed(model).then_some(even.crossing()), Some(even), asked)
            })
            .collect();
        // The even edges the new triangles do not come near: their crossings are what they were
        // and their ends' nodes stand as above. Whether the nodes' pieces differ is asked again
        // (see `Crossing`).
        let again: Vec<((u32, u32), EvenEdge, usize)> = self
            .even_edges
            .par_iter()
            .filter(|(e, _)| edges.binary_search(e).is_err())
            .map(|(&e, even)| {
                let (ends, asked) = ends(e, Some(even), true);
                (e, EvenEdge { ends, ..*even }, asked)
            })
            .collect();
        self.asked_last =
            edges.len() + hits.iter().map(|h| h.2).sum::<usize>() + again.iter().map(|a| a.2).sum::<usize>();
        for (e, (t, even, _)) in edges.iter().zip(hits) {
            match t {
                Some(t) => self.crossings.insert(*e, t),
                None => self.crossings.remove(e),
            };
            match even {
                Some(even) => self.even_edges.insert(*e, even),
                None => self.even_edges.remove(e),
            };
        }
        for (e, even, _) in again {
            if even.severed(model) {
                self.crossings.insert(e, even.crossing());
            } else {
                self.crossings.remove(&e);
            }
            self.even_edges.insert(e, even);
        }
        self.crossings_upto = cut.triangles().len();
    }

    /// An edge crossed an even number of times stays whole where a triangle of it has its other
    /// two edges crossed as well (see [`Crossing`]).
    fn drop_even_crossings_where_strokes_cross(&self, crossed: &mut HashMap<(u32, u32), Crossing>) {
        let key = |a: u32, b: u32| (a.min(b), a.max(b));
        let even: Vec<(u32, u32)> = crossed.iter().filter(|(_, c)| c.even).map(|(e, _)| *e).collect();
        let full = |crossed: &HashMap<(u32, u32), Crossing>, t: u32| {
            let tri = self.base.triangles[t as usize];
            (0..3).all(|k| crossed.contains_key(&key(tri[k], tri[(k + 1) % 3])))
        };
        let drop: Vec<(u32, u32)> = even
            .into_iter()
            .filter(|e| {
                self.base_vertex_tris[e.0 as usize]
                    .iter()
                    .filter(|&&t| self.base.triangles[t as usize].contains(&e.1))
                    .any(|&t| full(crossed, t))
            })
            .collect();
        for e in drop {
            crossed.remove(&e);
        }
    }

    /// A triangle with all three edges crossed has no consistent sides: its edges stay whole
    /// (and their other triangles see them uncrossed), until none is left.
    fn drop_fully_crossed(&self, crossed: &mut HashMap<(u32, u32), Crossing>) {
        let key = |a: u32, b: u32| (a.min(b), a.max(b));
        let mut tris: Vec<u32> = Vec::new();
        for e in crossed.keys() {
            tris.extend_from_slice(&self.base_vertex_tris[e.0 as usize]);
        }
        tris.sort_unstable();
        tris.dedup();
        loop {
            let mut removed = false;
            for &t in &tris {
                let tri = self.base.triangles[t as usize];
                if (0..3).all(|k| crossed.contains_key(&key(tri[k], tri[(k + 1) % 3]))) {
                    for k in 0..3 {
                        crossed.remove(&key(tri[k], tri[(k + 1) % 3]));
                    }
                    removed = true;
                }
            }
            if !removed {
                break;
            }
        }
    }

    /// The split: a vertex per crossed edge and side, shared by the edge's two triangles. Returns
    /// the new vertices with the mesh's triangles (the untouched ones and the split ones) and,
    /// of those, the triangles the split made.
    fn split_triangles(&self, crossed: &HashMap<(u32, u32), Crossing>) -> (Split, Vec<[u32; 3]>) {
        let n0 = self.base.positions.len();
        let pos = |v: u32| DVec3::from(self.base.positions[v as usize]);
        let key = |a: u32, b: u32| (a.min(b), a.max(b));
        let mut verts = Split::default();
        let mut copies: HashMap<SplitKey, u32> = HashMap::new();
        let mut copy = |e: (u32, u32), side: u32, verts: &mut Split| -> u32 {
            *copies.entry((e, side)).or_insert_with(|| {
                let t = crossed[&e].toward(e, side);
                let p = pos(e.0).lerp(pos(e.1), t);
                verts.extra.push(p.to_array());
                verts.at.push(p.lerp(pos(side), 1e-3).to_array());
                verts.origin.push(side);
                verts.keys.push(Some(RowKey::Edge((e, side))));
                (n0 + verts.extra.len() - 1) as u32
            })
        };
        // only the triangles around crossed edges can change: the runs between them are copied
        // whole. Each triangle also gets a slot that stays the same from cut to cut: a base
        // triangle's is its number (a split one's first piece takes it), the further pieces'
        // follow the base triangles, the caps' are their own numbers (see `triangle_slots`)
        let mut touched: Vec<u32> =
            crossed.keys().flat_map(|e| self.base_vertex_tris[e.0 as usize].iter().copied()).collect();
        touched.sort_unstable();
        touched.dedup();
        let nb = self.base.triangles.len();
        let mut triangles: Vec<[u32; 3]> = Vec::with_capacity(nb + 2 * touched.len() + 64);
        let mut slots: Vec<u32> = Vec::with_capacity(nb + 2 * touched.len() + 64);
        let mut subs: Vec<[u32; 3]> = Vec::new(); // the triangles the split made
        let mut further = nb as u32; // the next slot of a piece after the first
        let mut next = 0;
        for &t in &touched {
            triangles.extend_from_slice(&self.base.triangles[next..t as usize]);
            slots.extend(next as u32..t);
            next = t as usize + 1;
            let tri = &self.base.triangles[t as usize];
            let c = [0, 1, 2].map(|k| crossed.contains_key(&key(tri[k], tri[(k + 1) % 3])));
            let before = triangles.len();
            match c.iter().filter(|&&x| x).count() {
                1 => {
                    // the crack tip: open the crossed edge as far as the opposite vertex
                    let r = c.iter().position(|&x| x).unwrap_or(0);
                    let [v0, v1, v2] = [tri[r], tri[(r + 1) % 3], tri[(r + 2) % 3]];
                    let e = key(v0, v1);
                    let p0 = copy(e, v0, &mut verts);
                    let p1 = copy(e, v1, &mut verts);
                    triangles.push([v0, p0, v2]);
                    triangles.push([p1, v1, v2]);
                }
                2 => {
                    // the lone vertex v0 is the one both crossed edges share
                    let r = (0..3).find(|&k| c[k] && c[(k + 2) % 3]).unwrap_or(0);
                    let [v0, v1, v2] = [tri[r], tri[(r + 1) % 3], tri[(r + 2) % 3]];
                    let (e0, e2) = (key(v0, v1), key(v2, v0));
                    let a0 = copy(e0, v0, &mut verts);
                    let a2 = copy(e2, v0, &mut verts);
                    let b0 = copy(e0, v1, &mut verts);
                    let b2 = copy(e2, v2, &mut verts);
                    triangles.push([v0, a0, a2]);
                    triangles.push([b0, v1, v2]);
                    triangles.push([b0, v2, b2]);
                }
                _ => triangles.push(*tri),
            }
            slots.push(t);
            for _ in before + 1..triangles.len() {
                slots.push(further);
                further += 1;
            }
            if triangles.len() > before + 1 {
                subs.extend_from_slice(&triangles[before..]);
            }
        }
        triangles.extend_from_slice(&self.base.triangles[next..]);
        slots.extend(next as u32..nb as u32);
        verts.slots = slots;
        verts.triangles = triangles;
        (verts, subs)
    }

    /// The caps: each boundary loop of the split is closed (see the loop's comment below), its
    /// triangles and interior points appended to `verts`. Returns the fan
    /// centres made (with their loops) and the triangulation cache for the next split.
    fn cap_loops(
        &self,
        model: &EfgModel<T>,
        new_sheet: &CutSurface,
        crossed: &HashMap<(u32, u32), Crossing>,
        loops: Vec<Vec<(u32, u32)>>,
        mut old_caps: CapCache,
        verts: &mut Split,
    ) -> (Vec<(usize, Vec<u32>)>, CapCache) {
        let cut = model.cut_surface();
        let g = model.grid();
        let n0 = self.base.positions.len();
        let pos = |v: u32| DVec3::from(self.base.positions[v as usize]);
        let all = |v: u32, extra: &[[f64; 3]]| -> DVec3 {
            if (v as usize) < n0 { pos(v) } else { DVec3::from(extra[v as usize - n0]) }
        };
        let mapped_at = |v: u32, at: &[[f64; 3]]| -> DVec3 {
            if (v as usize) < n0 { pos(v) } else { DVec3::from(at[v as usize - n0]) }
        };
        let mut centres: Vec<(usize, Vec<u32>)> = Vec::new();
        // a cap's diagonal must not be an edge the mesh already has (a loop that passes twice
        // by the same skin edge's ends): it would be used four times
        // (only edges between two loop vertices can be such a diagonal: a mask, not a hash of
        // every edge of the mesh, on this per-cut path)
        let mut on_loop = vec![false; n0 + verts.extra.len()];
        for e in loops.iter().flatten() {
            on_loop[e.0 as usize] = true;
            on_loop[e.1 as usize] = true;
        }
        let mut edge_set: HashSet<(u32, u32)> = HashSet::new();
        for t in verts.triangles.iter() {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if on_loop[a as usize] && on_loop[b as usize] {
                    edge_set.insert((a.min(b), a.max(b)));
                }
            }
        }
        // a loop's identity (what its rest positions follow from), for the triangulation cache
        // (loop vertices are base or edge vertices, all made before the caps)
        let edge_keys = verts.keys.clone();
        let identity = |v: u32| -> LoopVertex {
            if (v as usize) < n0 {
                return (v, NO_INDEX, v, 0);
            }
            match edge_keys.get(v as usize - n0).copied().flatten() {
                Some(RowKey::Edge((e, side))) => {
                    (e.0, e.1, side, crossed.get(&e).map_or(0, |c| c.toward(e, side).to_bits()))
                }
                _ => (v, NO_INDEX, NO_INDEX, 0),
            }
        };
        let mut caps_cache: CapCache = HashMap::new();
        // interior points of the caps: on a lattice of the cell size, anchored at the grid
        let spacing = g.cell_size;
        let anchor = DVec3::from(g.origin);
        let lift = |a: DVec3, b: DVec3| cut.crossing_nearest_middle(a, b, g);
        for lp in loops {
            // the cap runs against its loop (each boundary edge once the other way round): a
            // constrained Delaunay triangulation of the loop and of points on the cut sheet
            // inside it (`cap::refine_cap`), else the loop ear-clipped in its plane, so that a
            // non-convex cross-section never folds; a loop whose projection is not a simple
            // polygon gets a fan round its centre. The ring starts at its least identity, so
            // that the same loop triangulates the same way in every split, and a loop the last
            // split triangulated with the same answers to its diagonal questions, with no new
            // cut triangle near, takes that triangulation again.
            let mut ring: Vec<u32> = lp.iter().rev().map(|e| e.1).collect();
            let mut ids: Vec<LoopVertex> = ring.iter().map(|&v| identity(v)).collect();
            let first = (0..ids.len()).min_by_key(|&i| ids[i]).unwrap_or(0);
            ring.rotate_left(first);
            ids.rotate_left(first);
            let points: Vec<DVec3> = ring.iter().map(|&v| all(v, &verts.extra)).collect();
            let mut unique = ring.clone();
            unique.sort_unstable();
            unique.dedup();
            let ask = |a: usize, b: usize| edge_set.contains(&(ring[a].min(ring[b]), ring[a].max(ring[b])));
            let entry: Option<&CapEntry> = if unique.len() != ring.len() {
                None
            } else {
                let entry = match old_caps.remove(&ids) {
                    Some(e)
                        if e.asked.iter().all(|&(a, b, was)| ask(a as usize, b as usize) == was)
                            && e.reach.is_none_or(|(lo, hi)| !new_sheet.any_in_box(lo, hi, g)) =>
                    {
                        e
                    }
                    _ => {
                        let mut asked = Vec::new();
                        let mut record = |a: usize, b: usize| {
                            let is = ask(a, b);
                            asked.push((a as u32, b as u32, is));
                            is
                        };
                        // only a loop of split vertices bounds the part of the sheet inside the
                        // body: an incision's loop passes through the crack tips' far vertices,
                        // and the region it encloses reaches beyond the cut's front, where the
                        // sheet is not inside the body. The refinement is tried first; the ear
                        // clipping only where it cannot close the loop.
                        let cross_section = ring.iter().all(|&v| v as usize >= n0);
                        // (a refinement that looked at the sheet depends on it there too: `reach`)
                        let mut reach = None;
                        let refined = cross_section
                            .then(|| refine_cap(&points, spacing, anchor, lift, &mut record, &mut reach))
                            .flatten();
                        let (triangles, interior) = match refined {
                            Some((t, inner)) => (Some(t), inner),
                            None => (ear_clip(&points, &mut record), Vec::new()),
                        };
                        CapEntry { asked, triangles, interior, reach }
                    }
                };
                Some(caps_cache.entry(ids).insert_entry(entry).into_mut())
            };
            if let Some(CapEntry { triangles: Some(tris), interior: inner, .. }) = entry {
                // the interior points, each mapped just inside the piece this cap closes (the
                // cap's normal points out of it)
                let inward = -newell(&points).normalize_or_zero() * 1e-3 * spacing;
                let from = ring[0] as usize;
                let from = if from < n0 { from as u32 } else { verts.origin[from - n0] };
                let mut id: Vec<u32> = ring.clone();
                for x in inner {
                    verts.extra.push(x.to_array());
                    verts.at.push((*x + inward).to_array());
                    verts.origin.push(from);
                    // by where it is mapped: the two faces of one cut lie on the same sheet
                    verts.keys.push(Some(RowKey::Inside((*x + inward).to_array().map(f64::to_bits))));
                    id.push((n0 + verts.extra.len() - 1) as u32);
                }
                for t in tris {
                    let t = t.map(|k| id[k]);
                    for k in 0..3 {
                        edge_set.insert((t[k].min(t[(k + 1) % 3]), t[k].max(t[(k + 1) % 3])));
                    }
                    verts.triangles.push(t);
                }
                continue;
            }
            let centre = lp.iter().map(|e| all(e.0, &verts.extra)).sum::<DVec3>() / lp.len() as f64;
            let nudge =
                lp.iter().map(|e| mapped_at(e.0, &verts.at) - all(e.0, &verts.extra)).sum::<DVec3>() / lp.len() as f64;
            verts.extra.push(centre.to_array());
            verts.at.push((centre + nudge).to_array());
            verts.keys.push(None);
            let first = lp[0].0 as usize;
            let from = if first < n0 { first as u32 } else { verts.origin[first - n0] };
            verts.origin.push(from);
            let c = (n0 + verts.extra.len() - 1) as u32;
            for &(u, v) in &lp {
                verts.triangles.push([v, u, c]);
            }
            centres.push((c as usize, lp.iter().map(|e| e.0).collect()));
        }
        (centres, caps_cache)
    }

    /// Installs a split: new vertices (rest positions and where to map them) and triangles. A cap's
    /// centre (`centres`: the vertex and its loop) follows the average of its loop's vertices
    /// rather than the nodes around its own position: on a curved cut that position can lie in
    /// the piece across the cut, whose nodes would drag the cap after it.
    #[allow(clippy::too_many_arguments)]
    fn commit_split(
        &mut self,
        model: &EfgModel<T>,
        extra: Vec<[f64; 3]>,
        at: Vec<[f64; 3]>,
        keys: Vec<Option<RowKey>>,
        centres: &[(usize, Vec<u32>)],
        triangles: Vec<[u32; 3]>,
        new_sheet: &CutSurface,
    ) -> Result<usize> {
        let n0 = self.base.positions.len();
        let needed = n0 + extra.len();
        if needed > self.vertex_nodes.rows() {
            let rows = (self.vertex_nodes.rows() * 3 / 2).max(needed + n0 / 4 + 1024);
            self.vertex_nodes.grow_rows(rows);
            self.weights.grow_rows(rows);
            self.storage_grows += 1;
        }
        let old_total = self.mesh.positions.len();
        self.record_renumbering(&keys, old_total);
        // A vertex's row depends on the nodes, dropped nodes and cut triangles within the
        // radius it was found at: one with the same edge, side and position keeps its row (what
        // a fresh mapping would give, bit for bit) if no new triangle is that near, or if every
        // node its mapping found visible is still visible and undropped (a cut only hides
        // nodes; see `EfgModel::visible_shape_asking`). Cap centres are set from their loops
        // below.
        let g = model.grid();
        // whether a node x saw before the new triangles still counts as seen
        let sees = |x: DVec3, n: u32| {
            let xn = DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize]));
            !model.is_dropped(n as usize) && !new_sheet.blocks(x, xn, g)
        };
        // (most split vertices lie far from a frame's new triangles: the occupancy table tells
        // them so without asking the cells round each)
        let occupied = new_sheet.occupancy(g);
        let still = |x: DVec3, c: &CachedRow<T>| {
            let r = c.reach * 1.001 + 1e-12;
            if !occupied.as_ref().is_none_or(|o| o.any_near(x, r)) || !new_sheet.any_within(x, r, g) {
                return !c.nodes.iter().any(|&n| model.is_dropped(n as usize));
            }
            c.asked.as_ref().is_some_and(|asked| asked.iter().all(|&(n, was)| !was || sees(x, n)))
        };
        let mut is_centre = vec![false; at.len()];
        for (c, _) in centres {
            is_centre[*c - n0] = true;
        }
        let mut cache = std::mem::take(&mut self.row_cache);
        // each row mapped afresh, or `None` where the cached one is kept (moved out below, not
        // copied) or a cap centre's (set from its loop below)
        let fresh: Vec<Option<CachedRow<T>>> = at
            .par_iter()
            .enumerate()
            .map(|(k, x)| {
                if is_centre[k] {
                    return None;
                }
                let cached = keys[k].and_then(|key| cache.get(&key)).filter(|c| c.at == *x);
                if let Some(c) = cached
                    && still(DVec3::from(*x), c)
                {
                    return None;
                }
                // what the last mapping learnt, brought up to date by the new triangles
                let seen: HashMap<u32, bool> = cached
                    .and_then(|c| c.asked.as_ref())
                    .map(|asked| asked.iter().map(|&(n, was)| (n, was && sees(DVec3::from(*x), n))).collect())
                    .unwrap_or_default();
                Some(map_vertex_within(model, *x, seen))
            })
            .collect();
        let centre_count = centres.len();
        let reused = fresh.iter().filter(|r| r.is_none()).count() - centre_count;
        self.mapped_last = (extra.len() - centre_count - reused, reused);
        let mut rows: Vec<CachedRow<T>> = fresh
            .into_iter()
            .enumerate()
            .map(|(k, r)| {
                r.or_else(|| keys[k].and_then(|key| cache.remove(&key))).unwrap_or_else(|| {
                    if is_centre[k] {
                        CachedRow { at: at[k], nodes: Vec::new(), weights: Vec::new(), reach: 0.0, asked: None }
                    } else {
                        // two vertices of this split with one key (two overlapping caps of one
                        // side): the second is mapped afresh
                        map_vertex_within(model, at[k], HashMap::new())
                    }
                })
            })
            .collect();
        for (c, lp) in centres {
            let mut sum: HashMap<u32, f64> = HashMap::new();
            for &v in lp {
                let (nodes, w): (&[u32], &[T]) = if (v as usize) < n0 {
                    (self.vertex_nodes.row(v as usize), self.weights.row(v as usize))
                } else {
                    let r = &rows[v as usize - n0];
                    (&r.nodes, &r.weights)
                };
                for (&n, &wn) in nodes.iter().zip(w) {
                    *sum.entry(n).or_insert(0.0) += wn.to_f64() / lp.len() as f64;
                }
            }
            // the heaviest nodes a row holds, renormalised (the weights summed to 1)
            let mut heavy: Vec<(u32, f64)> = sum.into_iter().collect();
            heavy.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            heavy.truncate(VERTEX_CAPACITY);
            heavy.sort_by_key(|e| e.0);
            let total: f64 = heavy.iter().map(|e| e.1).sum();
            let row = &mut rows[*c - n0];
            (row.nodes, row.weights) = if total.abs() > 1e-12 {
                (heavy.iter().map(|e| e.0).collect(), heavy.iter().map(|e| T::from_f64(e.1 / total)).collect())
            } else {
                let x = at[*c - n0];
                map_vertex(model, *c, x).unwrap_or_else(|_| nearest_visible(model, x, &mut HashMap::new()))
            };
        }
        for (k, r) in rows.iter().enumerate() {
            if r.nodes.as_slice() != self.vertex_nodes.row(n0 + k) || r.weights.as_slice() != self.weights.row(n0 + k) {
                self.vertex_nodes.set_row(n0 + k, &r.nodes)?;
                self.weights.set_row(n0 + k, &r.weights)?;
            }
        }
        // the rows of this split's edge vertices are the next split's cache
        self.row_cache = keys.iter().zip(rows).filter_map(|(key, r)| key.map(|key| (key, r))).collect();
        for v in n0 + extra.len()..old_total {
            self.vertex_nodes.set_row(v, &[])?;
            self.weights.set_row(v, &[])?;
        }
        self.mesh.positions.truncate(n0);
        self.mesh.positions.extend_from_slice(&extra);
        self.mesh.triangles = triangles;
        self.rest.truncate(n0);
        self.rest.extend(extra.iter().map(|p| cast3::<f64, T>(*p)));
        Ok(extra.len())
    }

    /// Bytes of the mapping a batched and a full upload move (the weights share the node rows'
    /// lengths).
    pub fn upload_bytes(&self) -> UploadBytes {
        UploadBytes {
            batched: self.vertex_nodes.dirty_upload_bytes() + self.weights.dirty_data_bytes(),
            full: self.vertex_nodes.full_upload_bytes() + self.weights.full_data_bytes(),
        }
    }

    /// Clears the dirty marks (after an upload).
    pub fn clear_dirty(&mut self) {
        self.vertex_nodes.clear_dirty();
        self.weights.clear_dirty();
    }
}

/// Where the cut crosses a base edge `(a, b)` (`a < b`), as parameters along the edge from `a`:
/// side `a` ends at `first`, side `b` starts at `last`. An edge crossed an odd number of times
/// opens at its middle crossing (both the same). One crossed an even number of times has both
/// ends on one side of the sheet and stays whole, unless the cut severed them (their nearest
/// visible nodes lie in different pieces): then it opens at the crossing nearest each end. Such
/// edges come from a sheet folded over itself, as a stroke driven by hand leaves it in the rest
/// frame (the body deforms between its steps): `tumor_resection` in a window crossed 27 render
/// edges twice. Left whole, they joined the organ to the piece it lost, and their triangles
/// stretched across the gap as the pieces parted (pale strands in the window; soft contact found
/// them from centimetres away). An even edge of a triangle whose other two edges are crossed too
/// stays whole: there two strokes cross each other, and opening it left the triangle with all
/// three edges crossed, so whole, and the loops around it ran through whole vertices (after 12
/// random strokes through a sphere only 4 of 424 caps were refined on the sheet, against 280 of
/// 356). Whether an even edge is severed can change with a cut elsewhere (the pieces are the
/// whole body's), so every split asks each even edge again: its ends' nearest visible nodes are
/// kept ([`EvenEdge`]), and only their pieces are asked.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Crossing {
    first: f64,
    last: f64,
    /// Crossed an even number of times (and severed).
    even: bool,
}

/// A base edge the cut crosses an even number of times: its first and last crossing and each
/// end's nearest visible node with its distance (`None`: the end sees none).
#[derive(Debug, Clone, Copy, PartialEq)]
struct EvenEdge {
    first: f64,
    last: f64,
    ends: [Option<(u32, f64)>; 2],
}

impl EvenEdge {
    /// The cut severed the ends: their nearest visible nodes lie in different pieces.
    fn severed<T: Real>(&self, model: &EfgModel<T>) -> bool {
        let piece = |end: Option<(u32, f64)>| end.and_then(|(n, _)| model.fragment_label(n as usize));
        matches!((piece(self.ends[0]), piece(self.ends[1])), (Some(p), Some(q)) if p != q)
    }

    fn crossing(&self) -> Crossing {
        Crossing { first: self.first, last: self.last, even: true }
    }
}

impl Crossing {
    /// The parameter of the crossing nearest `side` (an end of `e`).
    fn toward(&self, e: (u32, u32), side: u32) -> f64 {
        if side == e.0 { self.first } else { self.last }
    }
}

/// The nearest node visible from `x` within 3 supports, with weight 1; none if there is none.
/// Nodes are asked nearest first, so only those nearer than the answer are asked at all, and
/// `seen` answers before the cut surface is asked (the answers asked are added to it).
fn nearest_visible<T: Real>(model: &EfgModel<T>, x: [f64; 3], seen: &mut HashMap<u32, bool>) -> (Vec<u32>, Vec<T>) {
    nearest_visible_node(model, x, seen).map_or((Vec::new(), Vec::new()), |(n, _)| (vec![n], vec![T::ONE]))
}

/// [`nearest_visible`]'s node and its distance from `x`. The nodes within a cell and a half are
/// asked first and, only where none of them is visible, those within 3 supports (answering from
/// `seen` the ones asked already): the same answer, without sorting the hundreds of nodes of 3
/// supports where a near one is visible.
fn nearest_visible_node<T: Real>(
    model: &EfgModel<T>,
    x: [f64; 3],
    seen: &mut HashMap<u32, bool>,
) -> Option<(u32, f64)> {
    let xv = DVec3::from(x);
    let reach = 3.0 * model.support_radius();
    let first = (1.5 * model.grid().cell_size).min(reach);
    for r in [first, reach] {
        let mut near: Vec<(f64, u32, DVec3)> = model
            .nodes_within(x, r)
            .into_iter()
            .filter(|&n| !model.is_dropped(n as usize))
            .map(|n| {
                let xn = DVec3::from(cast3::<T, f64>(model.node_positions()[n as usize]));
                (xn.distance(xv), n, xn)
            })
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let found = near
            .into_iter()
            .find(|&(_, n, xn)| *seen.entry(n).or_insert_with(|| !model.cut_surface().blocks(xv, xn, model.grid())));
        match found {
            // every node nearer than it is in the ball (a margin for the ball's own rounding)
            Some((d, n, _)) if r == reach || d < 0.99 * r => return Some((n, d)),
            _ if r == reach => return None,
            _ => {}
        }
    }
    None
}

/// Interleaves the low 21 bits of three cell coordinates.
fn morton(c: [u64; 3]) -> u64 {
    fn spread(mut x: u64) -> u64 {
        x &= 0x1f_ffff;
        x = (x | x << 32) & 0x1f_0000_0000_ffff;
        x = (x | x << 16) & 0x1f_0000_ff00_00ff;
        x = (x | x << 8) & 0x100f_00f0_0f00_f00f;
        x = (x | x << 4) & 0x10c3_0c30_c30c_30c3;
        (x | x << 2) & 0x1249_2492_4924_9249
    }
    spread(c[0]) | spread(c[1]) << 1 | spread(c[2]) << 2
}

/// The mesh with its vertices renumbered in Morton order of their background cell.
fn morton_order<T: Real>(mesh: TriMesh, model: &EfgModel<T>) -> TriMesh {
    let g = model.grid();
    let key = |p: &[f64; 3]| {
        let c = [0, 1, 2].map(|a| ((p[a] - g.origin[a]) / g.cell_size).floor().max(0.0) as u64);
        morton(c)
    };
    let mut order: Vec<u32> = (0..mesh.positions.len() as u32).collect();
    order.sort_by_key(|&v| (key(&mesh.positions[v as usize]), v));
    let mut new_index = vec![0u32; order.len()];
    for (new, &old) in order.iter().enumerate() {
        new_index[old as usize] = new as u32;
    }
    TriMesh {
        positions: order.iter().map(|&v| mesh.positions[v as usize]).collect(),
        triangles: mesh.triangles.iter().map(|t| t.map(|v| new_index[v as usize])).collect(),
    }
}

/// [`map_vertex`], or where that fails [`nearest_visible`], with the radius the row depends on
/// (nothing of the model farther from `x` can change it) and, for a mapped row, the nodes whose
/// visibility it asked and the answers (while every node it found visible stays visible and
/// undropped the row stays what it is: see [`EfgModel::visible_shape_asking`]). `seen` holds
/// answers already known to be true now (it saves asking the whole cut surface again).
fn map_vertex_within<T: Real>(model: &EfgModel<T>, x: [f64; 3], mut seen: HashMap<u32, bool>) -> CachedRow<T> {
    let (nodes, weights, reach) = match model.visible_shape_asking(x, VERTEX_CAPACITY, &mut seen) {
        Some(((nodes, phi, _), d)) => (nodes, phi, d),
        None => {
            // the fallback asks the same questions again (answered from `seen`) and maybe a
            // few more: its answers decide the row as well
            let (n, w) = nearest_visible(model, x, &mut seen);
            (n, w, 3.0 * model.support_radius())
        }
    };
    let mut asked: Vec<(u32, bool)> = seen.into_iter().collect();
    asked.sort_unstable();
    CachedRow { at: x, nodes, weights, reach, asked: Some(asked) }
}

fn map_vertex<T: Real>(model: &EfgModel<T>, v: usize, x: [f64; 3]) -> Result<(Vec<u32>, Vec<T>)> {
    model.visible_shape(x, VERTEX_CAPACITY).map(|(nodes, phi, _)| (nodes, phi)).ok_or_else(|| {
        EfgError::SingularMoment { point: v, reason: "surface vertex: too few visible nodes within 3 supports".into() }
    })
}

/// The new boundary edges of a split (`subs`: the triangles it made; vertices from `n0` on are
/// new), walked into simple cycles (a vertex where two loops touch is cut there). A boundary
/// edge has a new vertex and no reverse among the split's triangles (an edge between base
/// vertices is shared with an unsplit neighbour).
fn boundary_loops(subs: &[[u32; 3]], n0: usize) -> Vec<Vec<(u32, u32)>> {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in subs {
        for k in 0..3 {
            *directed.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
        }
    }
    let n0u = n0 as u32;
    let mut boundary: Vec<(u32, u32)> =
        directed.keys().filter(|&&(a, b)| (a >= n0u || b >= n0u) && !directed.contains_key(&(b, a))).copied().collect();
    boundary.sort_unstable();
    let mut out_of: HashMap<u32, Vec<u32>> = HashMap::new();
    for &(a, b) in &boundary {
        out_of.entry(a).or_default().push(b);
    }
    // walk the boundary into simple cycles (a vertex where two loops touch is cut there)
    let mut loops: Vec<Vec<(u32, u32)>> = Vec::new();
    for &(a0, _) in &boundary {
        let mut path: Vec<(u32, u32)> = Vec::new();
        let mut seen: HashMap<u32, usize> = HashMap::new();
        seen.insert(a0, 0);
        let mut cur = a0;
        while let Some(next) = out_of.get_mut(&cur).and_then(|o| o.pop()) {
            path.push((cur, next));
            if let Some(&i) = seen.get(&next) {
                let cycle: Vec<(u32, u32)> = path.drain(i..).collect();
                for e in &cycle {
                    seen.remove(&e.0);
                }
                loops.push(cycle);
            }
            seen.insert(next, path.len());
            cur = next;
        }
        if !path.is_empty() {
            loops.push(path); // cannot happen on a split closed mesh (in = out everywhere)
        }
    }
    loops
}

/// Vertices by background cell, in compressed rows over the grid's cells and one more layer
/// round it (a vertex farther out is listed in the outer layer's cell nearest to it).
#[derive(Debug, Clone)]
struct VertexCells {
    /// Cells along each axis (the grid's plus two).
    n: [usize; 3],
    /// Per cell, where its vertices start in `vertices` (one more entry at the end).
    start: Vec<u32>,
    vertices: Vec<u32>,
}

impl VertexCells {
    fn new(positions: &[[f64; 3]], origin: DVec3, h: f64, dims: [usize; 3]) -> Self {
        let n = dims.map(|d| d + 2);
        let cell_of = |x: &[f64; 3]| {
            let c = ((DVec3::from(*x) - origin) / h).floor();
            let c = [0, 1, 2]
                .map(|k| if c[k].is_finite() { (c[k] + 1.0).clamp(0.0, (n[k] - 1) as f64) as usize } else { 0 });
            (c[2] * n[1] + c[1]) * n[0] + c[0]
        };
        let cells: Vec<usize> = positions.iter().map(cell_of).collect();
        let mut start = vec![0u32; n[0] * n[1] * n[2] + 1];
        for &c in &cells {
            start[c + 1] += 1;
        }
        for c in 0..start.len() - 1 {
            start[c + 1] += start[c];
        }
        let mut fill = start.clone();
        let mut vertices = vec![0u32; positions.len()];
        for (v, &c) in cells.iter().enumerate() {
            vertices[fill[c] as usize] = v as u32;
            fill[c] += 1;
        }
        Self { n, start, vertices }
    }

    /// The vertices in cell `[i, j, k]` (grid cell indices, -1 ..= dims).
    fn get(&self, c: [i64; 3]) -> &[u32] {
        let c = [0, 1, 2].map(|k| c[k] + 1);
        if (0..3).any(|k| c[k] < 0 || c[k] >= self.n[k] as i64) {
            return &[];
        }
        let c = (c[2] as usize * self.n[1] + c[1] as usize) * self.n[0] + c[0] as usize;
        &self.vertices[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

/// What a split adds to the base mesh: its new vertices, and the triangles.
#[derive(Default)]
struct Split {
    /// Rest positions.
    extra: Vec<[f64; 3]>,
    /// Where each is mapped (nudged to its side).
    at: Vec<[f64; 3]>,
    /// The base vertex each copies.
    origin: Vec<u32>,
    /// Each one's row identity (`None`: a fan centre).
    keys: Vec<Option<RowKey>>,
    /// The mesh's triangles (the base's, split, then the caps).
    triangles: Vec<[u32; 3]>,
    /// The stable slot of each of the split's triangles before the caps (see
    /// [`SurfaceMapping::triangle_slots`]).
    slots: Vec<u32>,
}

#[cfg(test)]
mod tests {
    use glam::DVec3;

    use super::*;
    use crate::cut::{Blade, CutSettings, Pose};
    use crate::model::{BuildSettings, Material, Shape};

    /// Invariant: a split kept up incrementally is the split made from scratch. The crossings
    /// kept from split to split (only edges near a frame's new triangles looked at again, and
    /// for the edges crossed an even number of times, their ends' nearest visible nodes), the
    /// cap triangulations taken again for unchanged loops, and the rows kept for vertices whose
    /// edge, side and position are unchanged and whose visible nodes the new triangles do not
    /// hide, give exactly (bit for bit) the mesh and the rows that re-splitting with every cache
    /// emptied gives: checked in the middle of strokes (crack tips open) and at the end of 12
    /// strokes in random planes, each cut over three frames; and the caches did keep rows.
    #[test]
    fn an_incremental_split_equals_a_fresh_one() {
        let shape = Shape::Sphere { center: [0.0; 3], radius: 0.05 };
        let mut m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.008)).unwrap();
        let mut s = SurfaceMapping::new(&m, TriMesh::uv_sphere([0.0; 3], 0.0495, 48, 24)).unwrap();
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let rows = |s: &SurfaceMapping<f64>| -> Vec<(Vec<u32>, Vec<f64>)> {
            (0..s.mesh.positions.len()).map(|v| (s.vertex_nodes.row(v).to_vec(), s.weights.row(v).to_vec())).collect()
        };
        let check = |s: &SurfaceMapping<f64>, m: &EfgModel<f64>, when: &str| {
            let mut fresh = s.clone();
            fresh.row_cache.clear();
            fresh.crossings.clear();
            fresh.even_edges.clear();
            fresh.crossings_upto = 0;
            fresh.cap_cache.clear();
            fresh.split(m, &CutSurface::default()).unwrap();
            assert_eq!(fresh.split_rows_mapped().1, 0, "nothing kept with the caches emptied");
            assert_eq!(fresh.mesh.positions, s.mesh.positions, "{when}: the vertices differ from a fresh split's");
            assert_eq!(fresh.mesh.triangles, s.mesh.triangles, "{when}: the triangles differ from a fresh split's");
            assert!(fresh.even_edges == s.even_edges, "{when}: the even crossings (or their ends' nodes) differ");
            let (a, b) = (rows(s), rows(&fresh));
            assert_eq!(a.len(), b.len());
            for (v, (a, b)) in a.iter().zip(&b).enumerate() {
                assert!(a == b, "{when}: vertex {v}: kept row {a:?} differs from a fresh one {b:?}");
            }
        };
        let mut kept = 0;
        for k in 0..12 {
            let n = DVec3::new(rnd() - 0.5, rnd() - 0.5, rnd() - 0.5).normalize();
            let (t1, t2) = (n.any_orthonormal_vector(), n.cross(n.any_orthonormal_vector()));
            let c = n * (rnd() - 0.5) * 0.06;
            let blade = Blade::straight(c - 0.1 * t1, c + 0.1 * t1).unwrap();
            for f in 0..3 {
                let at = |f: usize| (0.08 - 0.16 * f as f64 / 3.0) * t2;
                let r = m
                    .cut(
                        &blade,
                        &Pose::from_translation(at(f)),
                        &Pose::from_translation(at(f + 1)),
                        &CutSettings::default(),
                    )
                    .unwrap();
                s.update_after_cut(&m, &r).unwrap();
                kept += s.split_rows_mapped().1;
                s.mesh.validate().unwrap_or_else(|e| panic!("stroke {k}, frame {f}: not closed: {e}"));
                if k % 4 == 1 && f == 1 {
                    check(&s, &m, &format!("stroke {k}, mid-stroke"));
                }
            }
        }
        assert!(kept > 0, "the cache kept no row");
        // strokes in random planes cross each other: edges crossed twice, their ends' nodes kept
        assert!(!s.even_edges.is_empty(), "no edge is crossed an even number of times");
        // the caps have interior points (on the sheet), so their rows and lifts were checked too;
        // and the even crossings where two strokes cross stayed whole: opening them too left no
        // cap with any (4 of 66 caps have them; none with `drop_even_crossings_where_strokes_cross`
        // switched off, checked by hand)
        let inside = s.row_cache.keys().filter(|k| matches!(k, RowKey::Inside(_))).count();
        assert!(inside > 0, "no cap has interior points");
        check(&s, &m, "after 12 strokes");
    }
}
