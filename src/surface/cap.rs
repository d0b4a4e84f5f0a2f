//! The cut faces: each loop of new boundary edges a split makes is closed by a cap. The cap is a
//! constrained Delaunay triangulation (spade) of the loop and of interior points lying on the
//! swept cut sheet, so that the face is made of well-shaped triangles that follow the sheet and
//! carry what is inside the body there (a region's colour shows in the face); where that
//! triangulation cannot be made (a loop whose projection is not simple, a diagonal that is
//! already a mesh edge) the loop is ear-clipped, and where even that fails it takes a fan.

use glam::{DVec2, DVec3};
use spade::{ConstrainedDelaunayTriangulation, Point2, Triangulation};

/// A refined cap: triangles of indices into the loop (`0..n`) and into its interior points
/// (`n..`), oriented as the loop runs, and the interior points (rest positions on the sheet).
pub(super) type RefinedCap = (Vec<[usize; 3]>, Vec<DVec3>);

/// The region a refined cap depends on besides its loop: the interior points are found on the
/// cut sheet within this box (its corners; axis-aligned, the lifting segments run along an axis),
/// so a cap whose loop did not change and that no new cut triangle meets in it is what it was.
/// (A ball round the box, as it was, holds a flat cap's thin slab many times over: in a long
/// session, strokes passing near a large cap, not through it, re-triangulated it each frame.)
pub(super) type CapReach = (DVec3, DVec3);

/// Most interior points one cap takes (a blade far larger than the body makes no more).
const MAX_INTERIOR: usize = 4096;

/// The Newell normal of a closed polygon (its area vector, twice): the direction it turns about.
pub(super) fn newell(poly: &[DVec3]) -> DVec3 {
    let n = poly.len();
    let mut normal = DVec3::ZERO;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        normal += DVec3::new((a.y - b.y) * (a.z + b.z), (a.z - b.z) * (a.x + b.x), (a.x - b.x) * (a.y + b.y));
    }
    normal
}

/// Triangulates the loop `poly` (3D points in order) with interior points: the points of a
/// lattice of spacing `spacing` (anchored at `anchor`, so that the same sheet gives the same
/// points in every split) in the plane across the axis the loop's normal is closest to, inside
/// the loop's projection there and at least half a spacing from its edges, each lifted along that
/// axis onto the cut sheet by `lift` (the parameter along a segment where it crosses the sheet,
/// the one nearest the middle; `None`: no crossing, no point). A constrained Delaunay
/// triangulation of the loop's edges and those points, the triangles inside the loop kept.
///
/// `None` where the result would not close the loop exactly: two loop points on one spot, a loop
/// edge that another vertex lies on, a diagonal between loop points that `forbidden` names (it is
/// already a mesh edge), or a projection that is not simple. Every loop edge is then used by
/// exactly one triangle, the same way round as the loop runs.
///
/// `reach` is set to the box every lifting segment lies in once the lattice is looked at (the
/// result, `None` included, then depends on the sheet there); it stays `None` where the loop
/// alone decides.
pub(super) fn refine_cap(
    poly: &[DVec3],
    spacing: f64,
    anchor: DVec3,
    lift: impl Fn(DVec3, DVec3) -> Option<f64>,
    mut forbidden: impl FnMut(usize, usize) -> bool,
    reach: &mut Option<CapReach>,
) -> Option<RefinedCap> {
    let n = poly.len();
    if n < 3 || !(spacing > 0.0 && spacing.is_finite()) {
        return None;
    }
    let normal = newell(poly);
    if !(normal.length() > 0.0 && normal.is_finite()) {
        return None;
    }
    // project across the dominant axis
    let k = normal.abs().max_position();
    let (iu, iv) = ((k + 1) % 3, (k + 2) % 3);
    let flat = |p: DVec3| DVec2::new(p[iu], p[iv]);
    let p: Vec<DVec2> = poly.iter().map(|&q| flat(q)).collect();
    let area2: f64 = (0..n).map(|i| p[i].perp_dot(p[(i + 1) % n])).sum();
    let (lo, hi) = p.iter().fold((p[0], p[0]), |(lo, hi), q| (lo.min(*q), hi.max(*q)));
    if !(area2.abs() > 1e-12 * (hi - lo).length_squared()) {
        return None;
    }
    let sign = area2.signum();
    // Which lattice points lie inside the loop and half a spacing clear of it. Asked of every
    // edge for every point, this was most of a long session's cap time (loops of 1-2.7k points,
    // thousands of lattice points): the crossings of each lattice row are found once (the same
    // even-odd rule and intercepts as a point-by-point test, so the same answers), and the edges
    // are bucketed by lattice cell, each in every cell its bounds grown by the clearance touch.
    let crossings_at = |y: f64| -> Vec<f64> {
        let mut xs: Vec<f64> = (0..n)
            .filter_map(|i| {
                let (a, b) = (p[i], p[(i + 1) % n]);
                ((a.y > y) != (b.y > y)).then(|| a.x + (y - a.y) / (b.y - a.y) * (b.x - a.x))
            })
            .collect();
        xs.sort_by(f64::total_cmp);
        xs
    };
    // inside: an odd number of the row's intercepts lie to the right of x
    let inside = |x: DVec2, row: &[f64]| (row.len() - row.partition_point(|&v| v <= x.x)) % 2 == 1;
    let edge_near = |i: usize, x: DVec2, r: f64| {
        let (a, b) = (p[i], p[(i + 1) % n]);
        let d = b - a;
        let s = if d.length_squared() > 0.0 { ((x - a).dot(d) / d.length_squared()).clamp(0.0, 1.0) } else { 0.0 };
        (a + d * s).distance_squared(x) < r * r
    };
    // the loop's plane, along the axis: where to look for the sheet, and how far
    let centre = poly.iter().sum::<DVec3>() / n as f64;
    let nk = normal / normal[k];
    let height = |x: DVec2| centre[k] - nk[iu] * (x.x - centre[iu]) - nk[iv] * (x.y - centre[iv]);
    let spread = poly.iter().map(|q| (q[k] - height(flat(*q))).abs()).fold(0.0, f64::max);
    let along = spread + 2.0 * spacing;
    // the segments: over the lattice's box, along the axis within `along` of the plane, whose
    // height over points inside the loop lies between its heights at the loop's points
    let (hlo, hhi) = poly
        .iter()
        .map(|q| height(flat(*q)))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), h| (a.min(h), b.max(h)));
    let (mut blo, mut bhi) = (DVec3::ZERO, DVec3::ZERO);
    (blo[iu], blo[iv], blo[k]) = (lo.x, lo.y, hlo - along);
    (bhi[iu], bhi[iv], bhi[k]) = (hi.x, hi.y, hhi + along);
    let pad = DVec3::splat((bhi - blo).length() * 1e-9 + 1e-12);
    *reach = Some((blo - pad, bhi + pad));
    let a0 = flat(anchor);
    let first = ((lo - a0) / spacing).ceil();
    let last = ((hi - a0) / spacing).floor();
    if !(first.is_finite() && last.is_finite()) {
        return None;
    }
    let count = ((last - first + DVec2::ONE).max(DVec2::ZERO)).element_product();
    if count > 16.0 * MAX_INTERIOR as f64 {
        return None;
    }
    let clear = 0.5 * spacing;
    let bucket = |x: DVec2| {
        let c = ((x - a0) / spacing).floor();
        (c.x as i64, c.y as i64)
    };
    let mut edges: foldhash::HashMap<(i64, i64), Vec<usize>> = foldhash::HashMap::default();
    let mut long_edges: Vec<usize> = Vec::new();
    for i in 0..n {
        let (a, b) = (p[i], p[(i + 1) % n]);
        let (c0, c1) = (bucket(a.min(b) - DVec2::splat(clear)), bucket(a.max(b) + DVec2::splat(clear)));
        if (c1.0 - c0.0 + 1) * (c1.1 - c0.1 + 1) > 64 {
            long_edges.push(i); // asked of every point
            continue;
        }
        for cy in c0.1..=c1.1 {
            for cx in c0.0..=c1.0 {
                edges.entry((cx, cy)).or_default().push(i);
            }
        }
    }
    let near_edge = |x: DVec2| {
        long_edges.iter().any(|&i| edge_near(i, x, clear))
            || edges.get(&bucket(x)).is_some_and(|list| list.iter().any(|&i| edge_near(i, x, clear)))
    };
    let mut interior: Vec<(DVec2, DVec3)> = Vec::new();
    let mut j = first.y;
    while j <= last.y && interior.len() < MAX_INTERIOR {
        let row = crossings_at(a0.y + j * spacing);
        let mut i = first.x;
        while i <= last.x && interior.len() < MAX_INTERIOR {
            let x = a0 + DVec2::new(i, j) * spacing;
            i += 1.0;
            if !inside(x, &row) || near_edge(x) {
                continue;
            }
            let h = height(x);
            let mut a = DVec3::ZERO;
            a[iu] = x.x;
            a[iv] = x.y;
            let mut b = a;
            a[k] = h - along;
            b[k] = h + along;
            if let Some(t) = lift(a, b) {
                interior.push((x, a.lerp(b, t)));
            }
        }
        j += 1.0;
    }
    // the constrained Delaunay triangulation
    let mut cdt: ConstrainedDelaunayTriangulation<Point2<f64>> = ConstrainedDelaunayTriangulation::new();
    let mut local: Vec<usize> = Vec::new(); // spade's vertex index -> ours
    let mut handles = Vec::with_capacity(n);
    for (i, q) in p.iter().enumerate() {
        let h = cdt.insert(Point2::new(q.x, q.y)).ok()?;
        if h.index() < local.len() {
            return None; // two loop points on one spot
        }
        local.push(i);
        handles.push(h);
    }
    let mut kept: Vec<DVec3> = Vec::new();
    for (x, lifted) in &interior {
        let h = cdt.insert(Point2::new(x.x, x.y)).ok()?;
        if h.index() < local.len() {
            continue;
        }
        local.push(n + kept.len());
        kept.push(*lifted);
    }
    for i in 0..n {
        let (a, b) = (handles[i], handles[(i + 1) % n]);
        if !cdt.exists_constraint(a, b) {
            if !cdt.can_add_constraint(a, b) {
                return None;
            }
            cdt.add_constraint(a, b);
            if !cdt.exists_constraint(a, b) {
                return None; // split by a vertex lying on it
            }
        }
    }
    // the faces inside the loop: those left of its edges (right, for a clockwise projection),
    // and every face reached from them without crossing a constraint (a face of the outside
    // reached so means the loop does not enclose them: refused)
    let mut inside_face = vec![false; cdt.num_all_faces()];
    let mut stack = Vec::with_capacity(n);
    for i in 0..n {
        let e = cdt.get_edge_from_neighbors(handles[i], handles[(i + 1) % n])?;
        let f = if sign > 0.0 { e.face() } else { e.rev().face() };
        stack.push(f.as_inner()?.fix());
    }
    let mut tris: Vec<[usize; 3]> = Vec::with_capacity(n + 2 * kept.len());
    while let Some(f) = stack.pop() {
        if std::mem::replace(&mut inside_face[f.index()], true) {
            continue;
        }
        let face = cdt.face(f);
        for e in face.adjacent_edges() {
            if !e.is_constraint_edge() {
                stack.push(e.rev().face().as_inner()?.fix());
            }
        }
        // spade's faces run counter-clockwise: the loop's way round when it does too
        let mut t = face.vertices().map(|h| local[h.fix().index()]);
        if sign < 0.0 {
            t.swap(1, 2);
        }
        tris.push(t);
    }
    // exactly a closed cap: each loop edge once, as the loop runs, no diagonal that is already an
    // edge, and the count of a triangulated polygon with these interior points
    if tris.len() != n - 2 + 2 * kept.len() {
        return None;
    }
    let mut loop_edges = 0;
    for t in &tris {
        for e in 0..3 {
            let (a, b) = (t[e], t[(e + 1) % 3]);
            if a < n && b < n {
                if b == (a + 1) % n {
                    loop_edges += 1;
                } else if a == (b + 1) % n || (a < b && forbidden(a, b)) || (b < a && forbidden(b, a)) {
                    return None;
                }
            }
        }
    }
    (loop_edges == n).then_some((tris, kept))
}

/// Triangulates the polygon `poly` (3D points in order, roughly planar) by ear clipping in the
/// plane of its Newell normal: triangles of indices into `poly`, oriented as `poly` runs. Among
/// up to six valid ears after the last one clipped, the best shaped (largest smallest angle) is
/// taken; an ear whose new diagonal `forbidden` names is not. `None` when the projection is not
/// a simple polygon (no ear left) or is degenerate.
pub(super) fn ear_clip(poly: &[DVec3], mut forbidden: impl FnMut(usize, usize) -> bool) -> Option<Vec<[usize; 3]>> {
    let n = poly.len();
    if n < 3 {
        return None;
    }
    let normal = newell(poly);
    let len = normal.length();
    if !(len > 0.0 && len.is_finite()) {
        return None;
    }
    let normal = normal / len;
    let e1 = normal.any_orthonormal_vector();
    let e2 = normal.cross(e1);
    // counter-clockwise in (e1, e2): the Newell normal is the one the polygon turns about
    let p: Vec<DVec2> = poly.iter().map(|q| DVec2::new(q.dot(e1), q.dot(e2))).collect();
    let (lo, hi) = p.iter().fold((p[0], p[0]), |(lo, hi), q| (lo.min(*q), hi.max(*q)));
    let eps = 1e-12 * (hi - lo).length_squared();
    let cross = |o: DVec2, a: DVec2, b: DVec2| (a - o).perp_dot(b - o);
    let min_angle = |a: DVec2, b: DVec2, c: DVec2| {
        let ang = |o: DVec2, x: DVec2, y: DVec2| (x - o).angle_to(y - o).abs();
        ang(a, b, c).min(ang(b, c, a)).min(ang(c, a, b))
    };
    // a simple polygon turns once round (exterior angles summing to 2 pi): one that does not
    // cannot be clipped, and finding that out by clipping costs its size squared
    // (over consecutive distinct points: a zero-length edge, such as the two copies of a vertex
    // lying on the cut, has no direction)
    let mut q: Vec<DVec2> = Vec::with_capacity(n);
    for x in &p {
        if q.last().is_none_or(|l| (*x - *l).length_squared() > eps) {
            q.push(*x);
        }
    }
    while q.len() > 1 && (q[0] - q[q.len() - 1]).length_squared() <= eps {
        q.pop();
    }
    let m = q.len();
    if m < 3 {
        return None;
    }
    let turning: f64 = (0..m)
        .map(|i| {
            let (a, b, c) = (q[(i + m - 1) % m], q[i], q[(i + 1) % m]);
            (b - a).angle_to(c - b)
        })
        .sum();
    if (turning - std::f64::consts::TAU).abs() > 1.0 {
        return None;
    }
    // the ring as a linked list; only vertices that are not strictly convex can lie in an ear
    // (the ear-clipping lemma for simple polygons), and clipping never makes one of those
    let (mut prev, mut next): (Vec<usize>, Vec<usize>) =
        ((0..n).map(|i| (i + n - 1) % n).collect(), (0..n).map(|i| (i + 1) % n).collect());
    let convex = |prev: &[usize], next: &[usize], b: usize| cross(p[prev[b]], p[b], p[next[b]]) > eps;
    let mut alive = vec![true; n];
    let mut reflex: Vec<usize> = (0..n).filter(|&b| !convex(&prev, &next, b)).collect();
    let mut out = Vec::with_capacity(n - 2);
    let (mut left, mut start) = (n, 0);
    while left > 3 {
        let mut best: Option<(usize, f64)> = None;
        let mut found = 0;
        let mut b = start;
        for _ in 0..left {
            let (a, c) = (prev[b], next[b]);
            let candidate = b;
            b = c;
            if !convex(&prev, &next, candidate) || forbidden(a, c) {
                continue; // reflex or flat, or its diagonal is already an edge
            }
            let blocked = reflex.iter().any(|&j| {
                alive[j]
                    && j != a
                    && j != candidate
                    && j != c
                    && cross(p[a], p[candidate], p[j]) >= -eps
                    && cross(p[candidate], p[c], p[j]) >= -eps
                    && cross(p[c], p[a], p[j]) >= -eps
            });
            if blocked {
                continue;
            }
            let q = min_angle(p[a], p[candidate], p[c]);
            if best.is_none_or(|(_, bq)| q > bq) {
                best = Some((candidate, q));
            }
            found += 1;
            if found >= 6 {
                break;
            }
        }
        let (b, _) = best?;
        let (a, c) = (prev[b], next[b]);
        out.push([a, b, c]);
        alive[b] = false;
        next[a] = c;
        prev[c] = a;
        left -= 1;
        start = c;
        for v in [a, c] {
            if !convex(&prev, &next, v) && !reflex.contains(&v) {
                reflex.push(v);
            }
        }
        reflex.retain(|&j| alive[j] && !convex(&prev, &next, j));
    }
    let a = start;
    let (b, c) = (next[a], next[next[a]]);
    if cross(p[a], p[b], p[c]) <= eps {
        return None;
    }
    out.push([a, b, c]);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The C of `tests/surface.rs` (0.1 m square with a 7 x 4 cm notch open to +x), its edges
    /// subdivided every centimetre, counter-clockwise seen from +z, at height z.
    fn c_loop(z: f64) -> Vec<DVec3> {
        let c = [[0.0, 0.0], [0.1, 0.0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.07], [0.1, 0.07], [0.1, 0.1], [0.0, 0.1]];
        let mut out = Vec::new();
        for k in 0..c.len() {
            let (a, b) = (DVec2::from(c[k]), DVec2::from(c[(k + 1) % c.len()]));
            let n = ((b - a).length() / 0.01).round().max(1.0) as usize;
            for i in 0..n {
                let p = a.lerp(b, i as f64 / n as f64);
                out.push(DVec3::new(p.x, p.y, z));
            }
        }
        out
    }

    fn smallest_angle(p: &[DVec3], t: &[[usize; 3]]) -> f64 {
        let ang = |o: DVec3, a: DVec3, b: DVec3| (a - o).angle_between(b - o);
        t.iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| p[i]);
                ang(a, b, c).min(ang(b, c, a)).min(ang(c, a, b))
            })
            .fold(f64::MAX, f64::min)
    }

    /// Invariant: the refined cap of the C closes its loop exactly (each loop edge once, the
    /// way the loop runs), every triangle faces the loop's normal (+z: none folds), the
    /// triangles tile the C's area (0.0072 m^2, to 1e-12: round-off of ~100 small triangles), its
    /// interior points lie on the sheet the lift finds (z = 0.05), and its smallest angle is no
    /// smaller than the ear clipping's (a Delaunay triangulation maximises the smallest angle
    /// over triangulations of the same points; with interior points it is at least 25 degrees
    /// here, measured 26.6 = atan(1/2) from the lattice's half-spacing margin).
    #[test]
    fn a_refined_cap_closes_its_loop_with_well_shaped_triangles() {
        let poly = c_loop(0.05);
        let n = poly.len();
        let lift = |a: DVec3, b: DVec3| Some((0.05 - a.z) / (b.z - a.z));
        let (tris, inner) =
            refine_cap(&poly, 0.01, DVec3::splat(-0.005), lift, |_, _| false, &mut None).expect("refined");
        assert!(!inner.is_empty(), "interior points");
        assert!(inner.iter().all(|p| (p.z - 0.05).abs() < 1e-12));
        let all: Vec<DVec3> = poly.iter().chain(&inner).copied().collect();
        let mut area = 0.0;
        let mut loop_edges = 0;
        for t in &tris {
            let [a, b, c] = t.map(|i| all[i]);
            let nrm = (b - a).cross(c - a);
            assert!(nrm.z > 0.0, "triangle {t:?} faces {nrm:?}");
            area += 0.5 * nrm.z;
            for e in 0..3 {
                let (u, v) = (t[e], t[(e + 1) % 3]);
                if u < n && v < n {
                    assert_ne!(u, (v + 1) % n, "a loop edge used against the loop");
                    loop_edges += usize::from(v == (u + 1) % n);
                }
            }
        }
        assert_eq!(loop_edges, n);
        assert!((area - 0.0072).abs() < 1e-12, "area {area}");
        let clipped = ear_clip(&poly, |_, _| false).expect("ear clipped");
        let (refined, ear) = (smallest_angle(&all, &tris).to_degrees(), smallest_angle(&poly, &clipped).to_degrees());
        println!(
            "C: {} triangles, {} interior points; smallest angle {refined:.1} (ear clipping {ear:.1}) degrees",
            tris.len(),
            inner.len()
        );
        assert!(refined >= ear - 1e-9 && refined > 25.0, "{refined} against {ear}");
    }

    /// Invariant: every segment the refinement lifts along lies in the box it reports as
    /// `reach` (what the split's cap cache relies on: a cap is taken again only while no new cut
    /// triangle meets that box, so every answer the lift gave is still the sheet's). Checked on
    /// a tilted, warped C (its points up to 4 mm off their plane, so the segments reach beyond
    /// the loop's own bounds along the axis); exact (the box is padded by 1e-9 of its size).
    #[test]
    fn every_lifting_segment_lies_in_the_reported_reach() {
        let sheet = |x: f64, y: f64| 0.05 + 0.2 * x + 0.1 * y;
        let poly: Vec<DVec3> = c_loop(0.0)
            .into_iter()
            .map(|p| DVec3::new(p.x, p.y, sheet(p.x, p.y) + 0.004 * (40.0 * p.x).sin()))
            .collect();
        let asked = std::cell::RefCell::new(Vec::new());
        let lift = |a: DVec3, b: DVec3| {
            asked.borrow_mut().push((a, b));
            Some((sheet(a.x, a.y) - a.z) / (b.z - a.z))
        };
        let mut reach = None;
        let (_, inner) =
            refine_cap(&poly, 0.01, DVec3::splat(-0.005), lift, |_, _| false, &mut reach).expect("refined");
        let (blo, bhi) = reach.expect("the lattice was looked at: a reach");
        let asked = asked.into_inner();
        assert!(asked.len() >= inner.len() && !inner.is_empty(), "{} segments, {} points", asked.len(), inner.len());
        let ends: Vec<DVec3> = asked.iter().flat_map(|(a, b)| [*a, *b]).collect();
        let out = ends.iter().filter(|p| p.cmplt(blo).any() || p.cmpgt(bhi).any()).count();
        println!("{} lifting segments; {out} ends outside the reach {blo} - {bhi}", asked.len());
        assert_eq!(out, 0, "segment ends outside the reach");
        // and the test tells: a reach that were the loop's own bounds (the lifting segments'
        // length along the axis left out) would miss segment ends
        let (lo, hi) = poly.iter().fold((poly[0], poly[0]), |(lo, hi), q| (lo.min(*q), hi.max(*q)));
        let outside = ends.iter().filter(|p| p.cmplt(lo).any() || p.cmpgt(hi).any()).count();
        println!("{outside} segment ends outside the loop's bounds");
        assert!(outside > 0, "every segment end lies in the loop's bounds: the test could not tell");
    }

    /// Invariant: a loop the refinement cannot close exactly is refused, not patched: two loop
    /// points on one spot, and a diagonal the caller forbids (one a fresh triangulation of the
    /// square needs: both of a square's diagonals forbidden leaves none).
    #[test]
    fn a_cap_that_cannot_close_exactly_is_refused() {
        let sq = [DVec3::ZERO, DVec3::X, DVec3::new(1.0, 1.0, 0.0), DVec3::Y];
        let none = |_: DVec3, _: DVec3| None;
        assert!(refine_cap(&sq, 10.0, DVec3::ZERO, none, |_, _| false, &mut None).is_some());
        assert!(refine_cap(&sq, 10.0, DVec3::ZERO, none, |_, _| true, &mut None).is_none());
        let dup = [DVec3::ZERO, DVec3::X, DVec3::X, DVec3::new(1.0, 1.0, 0.0), DVec3::Y];
        assert!(refine_cap(&dup, 10.0, DVec3::ZERO, none, |_, _| false, &mut None).is_none());
    }
}
