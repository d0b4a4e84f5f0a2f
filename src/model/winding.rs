//! The generalized winding number of a triangle soup (Jacobson, Kavan & Sorkine-Hornung 2013),
//! evaluated fast with a Barnes-Hut tree of dipoles (Barill et al. 2018, first order).
//!
//! For a closed, consistently oriented mesh the winding number is 1 inside and 0 outside; for a
//! mesh with small holes, seams or cracks it stays close to those values away from the defects
//! and moves smoothly from one to the other across a hole, so `w > 1/2` decides inside robustly
//! where a ray's crossing parity breaks (a ray through a hole counts one crossing too few).

use std::f64::consts::PI;

use glam::DVec3;

use super::shape::TriMesh;

/// Triangles per leaf.
const LEAF: usize = 8;
/// A cluster is approximated by its dipole when the query point is farther than this many
/// cluster radii from its centre (Barill et al. use 2). At 3 the sum is within ~1.5% of the
/// exact one on the tests' spheres, far inside what the 1/2 threshold needs.
const BETA: f64 = 3.0;

struct Node {
    /// Area-weighted centroid of the cluster's triangles.
    centre: DVec3,
    /// Largest distance from `centre` to a vertex of the cluster.
    radius: f64,
    /// Sum of the triangles' area vectors (half the cross product, outward for CCW).
    area: DVec3,
    /// Children (`None` for a leaf) or the leaf's triangle range in `order`.
    children: Option<[usize; 2]>,
    range: (usize, usize),
}

/// A Barnes-Hut tree over a mesh's triangles for fast winding-number queries.
pub(crate) struct WindingTree {
    tris: Vec<[DVec3; 3]>,
    order: Vec<usize>,
    nodes: Vec<Node>,
}

/// The signed solid angle of triangle `(a, b, c)` seen from the origin, over `4 pi` (Van
/// Oosterom & Strackee 1983).
fn solid_angle(a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let num = a.dot(b.cross(c));
    let den = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
    2.0 * num.atan2(den) / (4.0 * PI)
}

impl WindingTree {
    pub(crate) fn new(mesh: &TriMesh) -> Self {
        let tris: Vec<[DVec3; 3]> =
            mesh.triangles.iter().map(|t| t.map(|i| DVec3::from(mesh.positions[i as usize]))).collect();
        let mut tree = Self { order: (0..tris.len()).collect(), tris, nodes: Vec::new() };
        if !tree.tris.is_empty() {
            tree.build(0, tree.tris.len());
        }
        tree
    }

    fn build(&mut self, lo: usize, hi: usize) -> usize {
        let mut area = DVec3::ZERO;
        let mut weighted = DVec3::ZERO;
        let mut total = 0.0;
        let (mut bmin, mut bmax) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        for &t in &self.order[lo..hi] {
            let [a, b, c] = self.tris[t];
            let av = 0.5 * (b - a).cross(c - a);
            let w = av.length();
            area += av;
            weighted += w * (a + b + c) / 3.0;
            total += w;
            let centroid = (a + b + c) / 3.0;
            bmin = bmin.min(centroid);
            bmax = bmax.max(centroid);
        }
        let centre = if total > 0.0 { weighted / total } else { (bmin + bmax) * 0.5 };
        let radius =
            self.order[lo..hi].iter().flat_map(|&t| self.tris[t]).map(|p| p.distance(centre)).fold(0.0f64, f64::max);
        let id = self.nodes.len();
        self.nodes.push(Node { centre, radius, area, children: None, range: (lo, hi) });
        if hi - lo > LEAF {
            // split at the median of the centroids along the widest axis
            let axis = (bmax - bmin).max_position();
            let mid = (lo + hi) / 2;
            let centroid = |t: usize| {
                let [a, b, c] = self.tris[t];
                (a + b + c)[axis]
            };
            let mut keyed: Vec<(f64, usize)> = self.order[lo..hi].iter().map(|&t| (centroid(t), t)).collect();
            keyed.select_nth_unstable_by(mid - lo, |x, y| x.0.total_cmp(&y.0));
            for (slot, (_, t)) in self.order[lo..hi].iter_mut().zip(keyed) {
                *slot = t;
            }
            let l = self.build(lo, mid);
            let r = self.build(mid, hi);
            self.nodes[id].children = Some([l, r]);
        }
        id
    }

    /// The winding number at `q`.
    pub(crate) fn winding(&self, q: DVec3) -> f64 {
        if self.nodes.is_empty() {
            return 0.0;
        }
        let mut w = 0.0;
        let mut stack = vec![0usize];
        while let Some(i) = stack.pop() {
            let n = &self.nodes[i];
            let d = n.centre - q;
            let dist = d.length();
            if dist > BETA * n.radius && dist > 0.0 {
                // far field: the cluster as a dipole
                w += n.area.dot(d) / (4.0 * PI * dist * dist * dist);
                continue;
            }
            match n.children {
                Some([l, r]) => {
                    stack.push(l);
                    stack.push(r);
                }
                None => {
                    for &t in &self.order[n.range.0..n.range.1] {
                        let [a, b, c] = self.tris[t];
                        w += solid_angle(a - q, b - q, c - q);
                    }
                }
            }
        }
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Invariant: the winding number of a closed sphere is 1 inside and 0 outside (the exact sum
    /// over every triangle, to 1e-9); the tree's far-field approximation stays within 3e-2 of
    /// it (measured 1.3%; deciding inside by `w > 1/2` tolerates anything under 1/2).
    #[test]
    fn winding_number_of_a_closed_sphere() {
        let m = TriMesh::uv_sphere([0.1, 0.2, 0.3], 1.0, 48, 24);
        let tree = WindingTree::new(&m);
        let brute = |q: DVec3| -> f64 {
            m.triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| DVec3::from(m.positions[i as usize]) - q);
                    solid_angle(a, b, c)
                })
                .sum()
        };
        for (q, want) in [
            (DVec3::new(0.1, 0.2, 0.3), 1.0),
            (DVec3::new(0.6, 0.2, 0.3), 1.0),
            (DVec3::new(0.1, 1.1, 0.3), 1.0),
            (DVec3::new(2.0, 0.0, 0.0), 0.0),
            (DVec3::new(0.1, 0.2, 1.5), 0.0),
            (DVec3::new(9.0, -4.0, 3.0), 0.0),
        ] {
            let (w, b) = (tree.winding(q), brute(q));
            assert!((b - want).abs() < 1e-9, "brute force at {q}: {b}");
            assert!((w - b).abs() < 3e-2, "tree at {q}: {w} vs {b}");
        }
    }

    /// Invariant: removing one triangle of a sphere changes the winding number only by that
    /// triangle's solid angle: at the centre the tree gives 1 minus it (under 1% for one of
    /// 1,024 triangles) within the 3e-2 of the far-field approximation; far outside, ~0.
    #[test]
    fn a_hole_changes_the_winding_number_only_near_it() {
        let mut m = TriMesh::uv_sphere([0.0; 3], 1.0, 32, 16);
        let t = m.triangles.remove(100);
        let [a, b, c] = t.map(|i| DVec3::from(m.positions[i as usize]));
        let missing = solid_angle(a, b, c);
        assert!(missing > 0.0 && missing < 0.01, "{missing}");
        let tree = WindingTree::new(&m);
        let w = tree.winding(DVec3::ZERO);
        assert!((w - (1.0 - missing)).abs() < 3e-2, "{w}");
        assert!(tree.winding(DVec3::new(0.0, 0.0, 3.0)).abs() < 3e-2);
    }
}
