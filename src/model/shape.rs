//! What a body is made from: a closed triangle mesh or an analytic primitive, and the
//! inside test the background-grid voxelisation runs along lines of samples.

use std::collections::HashMap;
use std::f64::consts::PI;

use glam::DVec3;

use super::winding::WindingTree;
use crate::error::{EfgError, Result};

/// A triangle mesh: positions and counter-clockwise (outward-facing) triangles.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<[f64; 3]>,
    /// Triangles as vertex indices.
    pub triangles: Vec<[u32; 3]>,
}

/// What keeps a triangle mesh from being a closed, consistently oriented surface
/// ([`TriMesh::defects`]).
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MeshDefects {
    /// Undirected edges in the mesh.
    pub edges: usize,
    /// Edges used by one triangle only (the rims of holes and cracks).
    pub boundary_edges: usize,
    /// Edges used by three or more triangles.
    pub non_manifold_edges: usize,
    /// Edges whose two triangles use them in the same direction (one of them is flipped).
    pub misoriented_edges: usize,
    /// Loops of boundary edges (holes).
    pub holes: usize,
    /// The holes' area (each loop's vector area) over the surface's area: 0 for a closed mesh,
    /// the fraction of one triangle for a mesh missing one, 1 for a flat sheet.
    pub open_area_fraction: f64,
}

impl MeshDefects {
    /// Edges that are not shared by exactly two triangles of opposite orientation.
    pub fn bad_edges(&self) -> usize {
        self.boundary_edges + self.non_manifold_edges + self.misoriented_edges
    }

    /// Whether the mesh is closed and consistently oriented.
    pub fn is_closed(&self) -> bool {
        self.bad_edges() == 0
    }
}

impl std::fmt::Display for MeshDefects {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} of {} edges bad ({} on the rims of {} hole(s), {} non-manifold, {} misoriented); holes {:.3}% of the surface",
            self.bad_edges(),
            self.edges,
            self.boundary_edges,
            self.holes,
            self.non_manifold_edges,
            self.misoriented_edges,
            self.open_area_fraction * 100.0
        )
    }
}

/// How a build treats a mesh that is not closed and consistently oriented (small holes, seams,
/// cracks and non-manifold edges are common in meshes from segmentation and from artists).
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OpenMeshPolicy {
    /// Refuse it with [`EfgError::OpenMesh`].
    Refuse,
    /// Orient its triangles consistently where they can be, and decide which cells are inside
    /// by the generalized winding number (Jacobson et al. 2013) wherever a line's crossings
    /// are inconsistent; the render surface is mapped as it is. A mesh whose holes exceed
    /// `max_open_fraction` of its surface (a sheet, a bowl) is refused with
    /// [`EfgError::MeshTooOpen`]. The model records what it repaired
    /// ([`crate::model::EfgModel::mesh_defects`]; the plugin logs it as a warning).
    Repair {
        /// Largest hole area accepted, as a fraction of the surface's area.
        max_open_fraction: f64,
    },
}

impl Default for OpenMeshPolicy {
    /// Repair, for holes up to 5% of the surface.
    fn default() -> Self {
        OpenMeshPolicy::Repair { max_open_fraction: 0.05 }
    }
}

impl TriMesh {
    /// A mesh from positions and triangles (not validated yet: see [`TriMesh::validate`]).
    pub fn new(positions: Vec<[f64; 3]>, triangles: Vec<[u32; 3]>) -> Self {
        Self { positions, triangles }
    }

    /// Checks that the mesh is non-empty, finite, and closed with a consistent orientation (every
    /// directed edge appears once and its reverse once), and returns its enclosed volume.
    pub fn validate(&self) -> Result<f64> {
        self.check_basic()?;
        let mut edges: HashMap<(u32, u32), i32> = HashMap::with_capacity(self.triangles.len() * 3);
        for tri in &self.triangles {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                // +1 for a->b with a<b, -1 for the reverse: a closed oriented mesh sums to 0 with
                // exactly one use each way.
                let (key, s) = if a < b { ((a, b), 1) } else { ((b, a), -1) };
                let e = edges.entry(key).or_insert(0);
                *e += s * 16 + 1;
            }
        }
        // Each undirected edge must be used exactly twice (count 2) in opposite directions (sum 0).
        let mut bad = edges.iter().filter(|(_, v)| **v != 2).map(|(k, _)| *k).collect::<Vec<_>>();
        if !bad.is_empty() {
            bad.sort_unstable();
            return Err(EfgError::OpenMesh { bad_edges: bad.len(), first: bad[0] });
        }
        let vol = self.signed_volume();
        if !(vol.abs() > 0.0) {
            return Err(EfgError::ZeroVolume(vol));
        }
        Ok(vol.abs())
    }

    /// The mesh with coincident vertices welded: vertices with exactly the same position become
    /// one (exporters write a vertex per triangle, or split vertices at UV and normal seams: the
    /// surface they describe is still closed), and triangles that collapse to an edge or a point
    /// are dropped. Returns the welded mesh and, per input vertex, its welded vertex.
    #[must_use]
    pub fn welded(&self) -> (TriMesh, Vec<u32>) {
        let mut index: HashMap<[u64; 3], u32> = HashMap::with_capacity(self.positions.len());
        let mut positions = Vec::new();
        let map: Vec<u32> = self
            .positions
            .iter()
            .map(|p| {
                // + 0.0 turns -0.0 into 0.0, so both weld
                *index.entry(p.map(|c| (c + 0.0).to_bits())).or_insert_with(|| {
                    positions.push(*p);
                    (positions.len() - 1) as u32
                })
            })
            .collect();
        let triangles = self
            .triangles
            .iter()
            .filter(|t| t.iter().all(|&i| (i as usize) < map.len()))
            .map(|t| t.map(|i| map[i as usize]))
            .filter(|t| t[0] != t[1] && t[1] != t[2] && t[0] != t[2])
            .collect();
        (TriMesh { positions, triangles }, map)
    }

    /// Checks what [`TriMesh::validate`] needs before closedness (non-empty, finite, indices in
    /// range).
    pub(crate) fn check_basic(&self) -> Result<()> {
        if self.triangles.is_empty() || self.positions.is_empty() {
            return Err(EfgError::EmptyMesh);
        }
        for (i, p) in self.positions.iter().enumerate() {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(EfgError::NonFiniteVertex(i));
            }
        }
        let n = self.positions.len();
        for (t, tri) in self.triangles.iter().enumerate() {
            for &index in tri {
                if index as usize >= n {
                    return Err(EfgError::IndexOutOfRange { triangle: t, index, vertex_count: n });
                }
            }
        }
        Ok(())
    }

    /// What keeps the mesh from being closed and consistently oriented, edge by edge, and how
    /// much of it is open: the area of its holes (each loop of boundary edges, by its vector
    /// area) over the surface's area. Errors only for what no repair can fix (empty, non-finite,
    /// an index out of range).
    pub fn defects(&self) -> Result<MeshDefects> {
        self.check_basic()?;
        // per undirected edge: uses a->b (a < b) and b->a
        let mut edges: HashMap<(u32, u32), (u32, u32)> = HashMap::with_capacity(self.triangles.len() * 3);
        for tri in &self.triangles {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                let e = edges.entry((a.min(b), a.max(b))).or_insert((0, 0));
                if a < b {
                    e.0 += 1;
                } else {
                    e.1 += 1;
                }
            }
        }
        let mut d = MeshDefects { edges: edges.len(), ..MeshDefects::default() };
        // boundary edges, directed as their one triangle uses them
        let mut next: HashMap<u32, Vec<u32>> = HashMap::new();
        for (&(a, b), &(fwd, back)) in &edges {
            match fwd + back {
                1 => {
                    d.boundary_edges += 1;
                    let (from, to) = if fwd == 1 { (a, b) } else { (b, a) };
                    next.entry(from).or_default().push(to);
                }
                2 if fwd == 1 => {}
                2 => d.misoriented_edges += 1,
                _ => d.non_manifold_edges += 1,
            }
        }
        let p = |v: u32| DVec3::from(self.positions[v as usize]);
        let surface: f64 =
            self.triangles.iter().map(|t| 0.5 * (p(t[1]) - p(t[0])).cross(p(t[2]) - p(t[0])).length()).sum();
        // each loop of boundary edges bounds a hole of its vector area
        let mut holes = 0.0;
        for lp in walk_loops(next, edges.len()) {
            let area: DVec3 = (0..lp.len()).map(|i| p(lp[i]).cross(p(lp[(i + 1) % lp.len()]))).sum();
            holes += 0.5 * area.length();
            d.holes += 1;
        }
        d.open_area_fraction = if surface > 0.0 { holes / surface } else { 1.0 };
        Ok(d)
    }

    /// Flips triangles so that neighbours across every two-triangle edge agree in orientation,
    /// each connected piece enclosing positive volume. Returns how many triangles were flipped.
    /// A mesh that is already consistent is left as it is.
    pub fn orient_consistently(&mut self) -> usize {
        let nt = self.triangles.len();
        let mut by_edge: HashMap<(u32, u32), Vec<u32>> = HashMap::with_capacity(nt * 3);
        for (t, tri) in self.triangles.iter().enumerate() {
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                by_edge.entry((a.min(b), a.max(b))).or_default().push(t as u32);
            }
        }
        let uses = |tri: &[u32; 3], a: u32, b: u32| (0..3).any(|k| tri[k] == a && tri[(k + 1) % 3] == b);
        let mut flip = vec![false; nt];
        let mut seen = vec![false; nt];
        let mut flipped = 0;
        for seed in 0..nt {
            if seen[seed] {
                continue;
            }
            seen[seed] = true;
            let mut component = vec![seed];
            let mut queue = std::collections::VecDeque::from([seed]);
            while let Some(t) = queue.pop_front() {
                let mut tri = self.triangles[t];
                if flip[t] {
                    tri.swap(1, 2);
                }
                for k in 0..3 {
                    let (a, b) = (tri[k], tri[(k + 1) % 3]);
                    let Some(others) = by_edge.get(&(a.min(b), a.max(b))) else { continue };
                    if others.len() != 2 {
                        continue; // a boundary or non-manifold edge says nothing
                    }
                    for &o in others {
                        let o = o as usize;
                        if o == t || seen[o] {
                            continue;
                        }
                        seen[o] = true;
                        // a consistent neighbour uses the shared edge the other way
                        flip[o] = uses(&self.triangles[o], a, b);
                        component.push(o);
                        queue.push_back(o);
                    }
                }
            }
            let p = |v: u32| DVec3::from(self.positions[v as usize]);
            let volume: f64 = component
                .iter()
                .map(|&t| {
                    let mut tri = self.triangles[t];
                    if flip[t] {
                        tri.swap(1, 2);
                    }
                    p(tri[0]).dot(p(tri[1]).cross(p(tri[2])))
                })
                .sum();
            if volume < 0.0 {
                component.iter().for_each(|&t| flip[t] = !flip[t]);
            }
        }
        for (t, f) in flip.iter().enumerate() {
            if *f {
                self.triangles[t].swap(1, 2);
                flipped += 1;
            }
        }
        flipped
    }

    /// Signed enclosed volume (divergence theorem); positive for outward-facing triangles.
    pub fn signed_volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let a = DVec3::from(self.positions[t[0] as usize]);
                let b = DVec3::from(self.positions[t[1] as usize]);
                let c = DVec3::from(self.positions[t[2] as usize]);
                a.dot(b.cross(c)) / 6.0
            })
            .sum()
    }

    /// Signed volume with every hole closed by a fan around its loop's centroid: what a mesh
    /// with small holes encloses (the plain [`TriMesh::signed_volume`] of an open mesh depends on
    /// where the origin is). Equal to it for a closed mesh.
    pub fn capped_volume(&self) -> f64 {
        let mut next: HashMap<u32, Vec<u32>> = HashMap::new();
        let mut uses: HashMap<(u32, u32), i32> = HashMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                *uses.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
            }
        }
        // a directed edge without its reverse is on a hole's rim
        for (&(a, b), _) in uses.iter().filter(|(e, _)| !uses.contains_key(&(e.1, e.0))) {
            next.entry(a).or_default().push(b);
        }
        let p = |v: u32| DVec3::from(self.positions[v as usize]);
        let mut v = self.signed_volume();
        for lp in walk_loops(next, uses.len()) {
            let c = lp.iter().map(|&i| p(i)).sum::<DVec3>() / lp.len() as f64;
            for i in 0..lp.len() {
                // the cap runs against the rim's direction
                let (a, b) = (p(lp[i]), p(lp[(i + 1) % lp.len()]));
                v += b.dot(a.cross(c)) / 6.0;
            }
        }
        v
    }

    /// Axis-aligned bounds `(min, max)`.
    pub fn bounds(&self) -> (DVec3, DVec3) {
        let mut lo = DVec3::splat(f64::INFINITY);
        let mut hi = DVec3::splat(f64::NEG_INFINITY);
        for p in &self.positions {
            lo = lo.min(DVec3::from(*p));
            hi = hi.max(DVec3::from(*p));
        }
        (lo, hi)
    }

    /// An axis-aligned box.
    pub fn cuboid(min: [f64; 3], max: [f64; 3]) -> Self {
        let p = |i: usize| {
            [
                if i & 1 == 0 { min[0] } else { max[0] },
                if i & 2 == 0 { min[1] } else { max[1] },
                if i & 4 == 0 { min[2] } else { max[2] },
            ]
        };
        let positions = (0..8).map(p).collect();
        let quads: [[u32; 4]; 6] = [[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]];
        let mut triangles = Vec::new();
        for q in quads {
            triangles.push([q[0], q[1], q[2]]);
            triangles.push([q[0], q[2], q[3]]);
        }
        Self { positions, triangles }
    }

    /// A box surface with each face split into `n` x `n` quads (a cut needs vertices to move
    /// apart), outward oriented, shared edges welded.
    pub fn cuboid_subdivided(min: [f64; 3], max: [f64; 3], n: u32) -> TriMesh {
        let n = n.max(1);
        let mut positions: Vec<[f64; 3]> = Vec::new();
        let mut index: HashMap<[u64; 3], u32> = HashMap::new();
        let mut triangles = Vec::new();
        let (lo, hi) = (DVec3::from(min), DVec3::from(max));
        let mut vertex = |p: DVec3| -> u32 {
            let a = p.to_array();
            *index.entry(a.map(f64::to_bits)).or_insert_with(|| {
                positions.push(a);
                (positions.len() - 1) as u32
            })
        };
        // For each axis and side: two in-face axes (u, v) with u x v along the outward normal.
        for axis in 0..3 {
            let (ua, va) = ((axis + 1) % 3, (axis + 2) % 3);
            for side in [0, 1] {
                let mut grid = vec![0u32; ((n + 1) * (n + 1)) as usize];
                for j in 0..=n {
                    for i in 0..=n {
                        let mut p = if side == 0 { lo } else { hi };
                        p[ua] = lo[ua] + (hi[ua] - lo[ua]) * i as f64 / n as f64;
                        p[va] = lo[va] + (hi[va] - lo[va]) * j as f64 / n as f64;
                        grid[(j * (n + 1) + i) as usize] = vertex(p);
                    }
                }
                for j in 0..n {
                    for i in 0..n {
                        let g = |i: u32, j: u32| grid[(j * (n + 1) + i) as usize];
                        let (a, b, c, d) = (g(i, j), g(i + 1, j), g(i + 1, j + 1), g(i, j + 1));
                        if side == 1 {
                            triangles.push([a, b, c]);
                            triangles.push([a, c, d]);
                        } else {
                            triangles.push([a, c, b]);
                            triangles.push([a, d, c]);
                        }
                    }
                }
            }
        }
        TriMesh::new(positions, triangles)
    }

    /// A UV sphere with `segments` around and `rings` from pole to pole.
    pub fn uv_sphere(center: [f64; 3], radius: f64, segments: u32, rings: u32) -> Self {
        let (segments, rings) = (segments.max(3), rings.max(2));
        let c = DVec3::from(center);
        let mut positions = vec![(c + DVec3::Z * radius).to_array()];
        for r in 1..rings {
            let th = PI * r as f64 / rings as f64;
            for s in 0..segments {
                let ph = 2.0 * PI * s as f64 / segments as f64;
                let d = DVec3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos());
                positions.push((c + d * radius).to_array());
            }
        }
        positions.push((c - DVec3::Z * radius).to_array());
        let south = positions.len() as u32 - 1;
        let ring = |r: u32, s: u32| 1 + (r - 1) * segments + (s % segments);
        let mut triangles = Vec::new();
        for s in 0..segments {
            triangles.push([0, ring(1, s), ring(1, s + 1)]);
            triangles.push([south, ring(rings - 1, s + 1), ring(rings - 1, s)]);
        }
        for r in 1..rings - 1 {
            for s in 0..segments {
                let (a, b, cc, d) = (ring(r, s), ring(r, s + 1), ring(r + 1, s), ring(r + 1, s + 1));
                triangles.push([a, cc, d]);
                triangles.push([a, d, b]);
            }
        }
        Self { positions, triangles }
    }

    /// A torus around the y axis (the ring lies in the x-z plane).
    pub fn torus(center: [f64; 3], major: f64, minor: f64, major_segments: u32, minor_segments: u32) -> Self {
        let (nu, nv) = (major_segments.max(3), minor_segments.max(3));
        let c = DVec3::from(center);
        let mut positions = Vec::with_capacity((nu * nv) as usize);
        for i in 0..nu {
            let u = 2.0 * PI * i as f64 / nu as f64;
            for j in 0..nv {
                let v = 2.0 * PI * j as f64 / nv as f64;
                let rr = major + minor * v.cos();
                positions.push((c + DVec3::new(rr * u.cos(), minor * v.sin(), rr * u.sin())).to_array());
            }
        }
        let id = |i: u32, j: u32| (i % nu) * nv + (j % nv);
        let mut triangles = Vec::new();
        for i in 0..nu {
            for j in 0..nv {
                let (a, b, cc, d) = (id(i, j), id(i + 1, j), id(i, j + 1), id(i + 1, j + 1));
                triangles.push([a, cc, d]);
                triangles.push([a, d, b]);
            }
        }
        let mut m = Self { positions, triangles };
        if m.signed_volume() < 0.0 {
            m.triangles.iter_mut().for_each(|t| t.swap(1, 2));
        }
        m
    }
}

/// Walks directed boundary edges (`next[a]` holds every `b` of an edge `a -> b`) into loops of
/// vertices; a chain that does not close (a non-manifold tangle) is returned as it is, its
/// closing edge implied. `limit` bounds a walk.
fn walk_loops(mut next: HashMap<u32, Vec<u32>>, limit: usize) -> Vec<Vec<u32>> {
    let mut starts: Vec<u32> = next.keys().copied().collect();
    starts.sort_unstable();
    let mut loops = Vec::new();
    for s in starts {
        while let Some(first) = next.get_mut(&s).and_then(|o| o.pop()) {
            let mut lp = vec![s];
            let mut cur = first;
            while cur != s && lp.len() <= limit {
                lp.push(cur);
                let Some(n) = next.get_mut(&cur).and_then(|o| o.pop()) else { break };
                cur = n;
            }
            loops.push(lp);
        }
    }
    loops
}

/// What a body is built from.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// An axis-aligned box.
    Cuboid {
        /// Lower corner.
        min: [f64; 3],
        /// Upper corner.
        max: [f64; 3],
    },
    /// A ball.
    Sphere {
        /// Centre.
        center: [f64; 3],
        /// Radius.
        radius: f64,
    },
    /// A torus around the y axis.
    Torus {
        /// Centre.
        center: [f64; 3],
        /// Distance from the centre to the tube's centre line.
        major: f64,
        /// Tube radius.
        minor: f64,
    },
    /// A closed triangle mesh (an organ).
    Mesh(TriMesh),
}

impl Shape {
    /// Validates the shape; returns its exact (analytic or mesh) volume.
    pub fn validate(&self) -> Result<f64> {
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        match self {
            Shape::Cuboid { min, max } => {
                if !finite(min) || !finite(max) || (0..3).any(|k| max[k] <= min[k]) {
                    return Err(EfgError::InvalidShape(format!("cuboid needs finite min < max, got {min:?} {max:?}")));
                }
                Ok((0..3).map(|k| max[k] - min[k]).product())
            }
            Shape::Sphere { center, radius } => {
                if !finite(center) || !radius.is_finite() || *radius <= 0.0 {
                    return Err(EfgError::InvalidShape(format!("sphere needs a finite radius > 0, got {radius}")));
                }
                Ok(4.0 / 3.0 * PI * radius.powi(3))
            }
            Shape::Torus { center, major, minor } => {
                if !finite(center) || !major.is_finite() || !minor.is_finite() || *minor <= 0.0 || *major <= *minor {
                    return Err(EfgError::InvalidShape(format!(
                        "torus needs finite 0 < minor < major, got major {major}, minor {minor}"
                    )));
                }
                Ok(2.0 * PI * PI * major * minor * minor)
            }
            Shape::Mesh(m) => m.validate(),
        }
    }

    /// The shape as a build uses it: a mesh welded and, as `policy` allows, repaired
    /// ([`OpenMeshPolicy`]); its volume (a repaired mesh's, with its holes, is approximate); and
    /// the defects that were repaired (`None` for a closed mesh or a primitive).
    pub fn prepare(&self, policy: OpenMeshPolicy) -> Result<(Shape, f64, Option<MeshDefects>)> {
        let Shape::Mesh(m) = self else {
            let v = self.validate()?;
            return Ok((self.clone(), v, None));
        };
        m.check_basic()?;
        let (mut w, _) = m.welded();
        let d = w.defects()?;
        if d.is_closed() {
            let v = w.validate()?;
            return Ok((Shape::Mesh(w), v, None));
        }
        match policy {
            OpenMeshPolicy::Refuse => {
                w.validate()?;
                Err(EfgError::OpenMesh { bad_edges: d.bad_edges(), first: (0, 0) })
            }
            OpenMeshPolicy::Repair { max_open_fraction } => {
                if !(max_open_fraction.is_finite() && max_open_fraction >= 0.0) {
                    return Err(EfgError::InvalidSetting(format!(
                        "the open-mesh limit must be finite and >= 0, got {max_open_fraction}"
                    )));
                }
                if !(d.open_area_fraction <= max_open_fraction) {
                    return Err(EfgError::MeshTooOpen { defects: d, limit: max_open_fraction });
                }
                w.orient_consistently();
                let v = w.capped_volume();
                if !(v > 0.0) {
                    return Err(EfgError::ZeroVolume(v));
                }
                Ok((Shape::Mesh(w), v, Some(d)))
            }
        }
    }

    /// Axis-aligned bounds.
    pub fn bounds(&self) -> (DVec3, DVec3) {
        match self {
            Shape::Cuboid { min, max } => (DVec3::from(*min), DVec3::from(*max)),
            Shape::Sphere { center, radius } => {
                (DVec3::from(*center) - DVec3::splat(*radius), DVec3::from(*center) + DVec3::splat(*radius))
            }
            Shape::Torus { center, major, minor } => {
                let e = DVec3::new(major + minor, *minor, major + minor);
                (DVec3::from(*center) - e, DVec3::from(*center) + e)
            }
            Shape::Mesh(m) => m.bounds(),
        }
    }

    /// A surface mesh of the shape (the render surface of later stages), at roughly `segments`
    /// subdivisions around; a mesh's own surface with coincident vertices welded.
    pub fn surface(&self, segments: u32) -> TriMesh {
        match self {
            Shape::Cuboid { min, max } => TriMesh::cuboid(*min, *max),
            Shape::Sphere { center, radius } => TriMesh::uv_sphere(*center, *radius, segments, segments / 2),
            Shape::Torus { center, major, minor } => TriMesh::torus(*center, *major, *minor, segments, segments / 2),
            Shape::Mesh(m) => m.welded().0,
        }
    }
}

/// Answers "inside?" for all samples of a line parallel to x, fast: the mesh is binned once by
/// its triangles' y-z bounds.
pub(crate) struct InsideTester<'a> {
    shape: &'a Shape,
    /// For a repaired mesh: winding numbers decide the lines whose crossings are inconsistent.
    winding: Option<WindingTree>,
    bins: Vec<Vec<u32>>,
    bin_origin: [f64; 2],
    bin_size: f64,
    bin_dims: [usize; 2],
}

impl<'a> InsideTester<'a> {
    /// `robust`: the mesh was repaired (not closed), so a line whose crossings do not alternate
    /// in and out is decided by winding numbers.
    pub(crate) fn new(
        shape: &'a Shape,
        bin_origin: [f64; 2],
        bin_size: f64,
        bin_dims: [usize; 2],
        robust: bool,
    ) -> Self {
        let mut bins = Vec::new();
        if let Shape::Mesh(m) = shape {
            bins = vec![Vec::new(); bin_dims[0] * bin_dims[1]];
            for (t, tri) in m.triangles.iter().enumerate() {
                let ps = tri.map(|i| m.positions[i as usize]);
                let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for p in ps {
                    for k in 0..2 {
                        lo[k] = lo[k].min(p[k + 1]);
                        hi[k] = hi[k].max(p[k + 1]);
                    }
                }
                let cell = |v: f64, k: usize| ((v - bin_origin[k]) / bin_size).floor();
                let (j0, j1) = (cell(lo[0], 0).max(0.0) as usize, cell(hi[0], 0).max(0.0) as usize);
                let (k0, k1) = (cell(lo[1], 1).max(0.0) as usize, cell(hi[1], 1).max(0.0) as usize);
                for k in k0..=k1.min(bin_dims[1].saturating_sub(1)) {
                    for j in j0..=j1.min(bin_dims[0].saturating_sub(1)) {
                        bins[k * bin_dims[0] + j].push(t as u32);
                    }
                }
            }
        }
        let winding = match shape {
            Shape::Mesh(m) if robust => Some(WindingTree::new(m)),
            _ => None,
        };
        Self { shape, winding, bins, bin_origin, bin_size, bin_dims }
    }

    /// Fills `out[i] = inside(xs[i], y, z)`; `xs` ascending.
    pub(crate) fn line(&self, y: f64, z: f64, xs: &[f64], out: &mut [bool], crossings: &mut Vec<(f64, i8)>) {
        match self.shape {
            Shape::Cuboid { min, max } => {
                let yz = y > min[1] && y < max[1] && z > min[2] && z < max[2];
                for (o, &x) in out.iter_mut().zip(xs) {
                    *o = yz && x > min[0] && x < max[0];
                }
            }
            Shape::Sphere { center, radius } => {
                let r2 = radius * radius - (y - center[1]).powi(2) - (z - center[2]).powi(2);
                for (o, &x) in out.iter_mut().zip(xs) {
                    *o = (x - center[0]).powi(2) < r2;
                }
            }
            Shape::Torus { center, major, minor } => {
                for (o, &x) in out.iter_mut().zip(xs) {
                    let (dx, dy, dz) = (x - center[0], y - center[1], z - center[2]);
                    let q = (dx * dx + dz * dz).sqrt() - major;
                    *o = q * q + dy * dy < minor * minor;
                }
            }
            Shape::Mesh(m) => {
                crossings.clear();
                let j = ((y - self.bin_origin[0]) / self.bin_size).floor();
                let k = ((z - self.bin_origin[1]) / self.bin_size).floor();
                if j >= 0.0 && k >= 0.0 && (j as usize) < self.bin_dims[0] && (k as usize) < self.bin_dims[1] {
                    for &t in &self.bins[k as usize * self.bin_dims[0] + j as usize] {
                        let tri = m.triangles[t as usize];
                        let [a, b, c] = tri.map(|i| m.positions[i as usize]);
                        // 2D edge functions in the y-z plane.
                        let e = |p: [f64; 3], q: [f64; 3]| (q[1] - p[1]) * (z - p[2]) - (q[2] - p[2]) * (y - p[1]);
                        let (w0, w1, w2) = (e(b, c), e(c, a), e(a, b));
                        let pos = w0 > 0.0 && w1 > 0.0 && w2 > 0.0;
                        let neg = w0 < 0.0 && w1 < 0.0 && w2 < 0.0;
                        if pos || neg {
                            let s = w0 + w1 + w2;
                            // the outward normal's x is positive for `pos`: moving along +x
                            // the line leaves the body there
                            crossings.push(((w0 * a[0] + w1 * b[0] + w2 * c[0]) / s, if pos { -1 } else { 1 }));
                        }
                    }
                }
                crossings.sort_by(|a, b| a.0.total_cmp(&b.0));
                if let Some(tree) = &self.winding {
                    // in, out, in, out...: a line that meets a hole, a flipped or a doubled
                    // triangle breaks the pattern and is decided by winding numbers instead
                    let mut depth = 0i32;
                    let consistent = crossings.iter().all(|&(_, s)| {
                        depth += s as i32;
                        depth == 0 || depth == 1
                    }) && depth == 0;
                    if !consistent {
                        for (o, &x) in out.iter_mut().zip(xs) {
                            *o = tree.winding(DVec3::new(x, y, z)) > 0.5;
                        }
                        return;
                    }
                }
                let mut next = 0usize;
                for (o, &x) in out.iter_mut().zip(xs) {
                    while next < crossings.len() && crossings[next].0 < x {
                        next += 1;
                    }
                    *o = next % 2 == 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Generated primitives are closed, consistently oriented and enclose (close to) the analytic
    /// volume: the tessellation error of a 64-segment sphere is ~0.5%.
    #[test]
    fn primitive_meshes_are_closed() {
        let b = TriMesh::cuboid([0.0; 3], [1.0, 2.0, 3.0]);
        assert!((b.validate().unwrap() - 6.0).abs() < 1e-12);
        let s = TriMesh::uv_sphere([0.0; 3], 1.0, 64, 32);
        let v = s.validate().unwrap();
        assert!((v / (4.0 / 3.0 * PI) - 1.0).abs() < 0.01, "{v}");
        let t = TriMesh::torus([0.0; 3], 1.0, 0.3, 64, 32);
        let v = t.validate().unwrap();
        assert!((v / (2.0 * PI * PI * 0.09) - 1.0).abs() < 0.01, "{v}");
    }

    /// A box with one triangle missing is open; one with a flipped triangle is not consistently
    /// oriented: both are refused.
    #[test]
    fn open_and_flipped_meshes_are_refused() {
        let mut m = TriMesh::cuboid([0.0; 3], [1.0; 3]);
        m.triangles.pop();
        assert!(matches!(m.validate(), Err(EfgError::OpenMesh { .. })));
        let mut m = TriMesh::cuboid([0.0; 3], [1.0; 3]);
        m.triangles[0].swap(1, 2);
        assert!(matches!(m.validate(), Err(EfgError::OpenMesh { .. })));
        assert_eq!(TriMesh::default().validate(), Err(EfgError::EmptyMesh));
    }
}
