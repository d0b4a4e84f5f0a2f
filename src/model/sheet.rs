//! The persistent cut surface: every swept triangle, hashed by the background cells it can
//! touch (those of its bounds within half a cell diagonal of its plane), so that "does this
//! segment cross the cut?" looks at a few triangles only, in the cells the segment can pass
//! through (those of its bounds within half a cell diagonal of it). Both filters are
//! conservative: a triangle that meets a cell is listed there, and a segment crossing a
//! triangle crosses it in a cell on both lists.

use foldhash::HashMap;

use glam::DVec3;

use super::BackgroundGrid;

/// All triangles a blade has swept inside the body, with a cell hash.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CutSurface {
    triangles: Vec<[DVec3; 3]>,
    cells: HashMap<[i64; 3], Vec<u32>>,
    /// The triangles' bounds (low, high corner); `None` while there are none.
    bounds: Option<(DVec3, DVec3)>,
    /// The bounds of each run of [`RUN`] consecutive triangles (a swept blade's triangles come
    /// as strips): a wide ball about a small sheet, which asks every triangle, passes over the
    /// runs it misses.
    runs: Vec<(DVec3, DVec3)>,
}

/// Triangles a run of [`CutSurface`]'s bounds covers.
const RUN: usize = 8;

/// The squared distance from `x` to the box `[lo, hi]`.
fn box_distance2(x: DVec3, (lo, hi): (DVec3, DVec3)) -> f64 {
    (lo - x).max(x - hi).max(DVec3::ZERO).length_squared()
}

impl CutSurface {
    /// The triangles, in the order they were cut.
    pub fn triangles(&self) -> &[[DVec3; 3]] {
        &self.triangles
    }

    /// Whether there is no cut yet.
    pub fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// The grid cell of `x`, clamped to the grid (one cell of margin): cells outside are never
    /// looked up, so a blade far longer than the body costs no more than the grid.
    fn cell(x: DVec3, g: &BackgroundGrid) -> [i64; 3] {
        let c = (x - DVec3::from(g.origin)) / g.cell_size;
        let clamp = |v: f64, k: usize| if v.is_finite() { (v.floor() as i64).clamp(-1, g.dims[k] as i64) } else { -1 };
        [clamp(c.x, 0), clamp(c.y, 1), clamp(c.z, 2)]
    }

    /// Whether cell `c` is a clamped one (outside the grid: it stands for all space beyond).
    fn clamped(c: [i64; 3], g: &BackgroundGrid) -> bool {
        (0..3).any(|k| c[k] < 0 || c[k] >= g.dims[k] as i64)
    }

    /// The centre of (unclamped) cell `c` and half its diagonal, with a margin for round-off.
    fn centre(c: [i64; 3], g: &BackgroundGrid) -> (DVec3, f64) {
        let h = g.cell_size;
        let x = DVec3::from(g.origin) + (DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) + 0.5) * h;
        (x, 0.5 * 3f64.sqrt() * h * (1.0 + 1e-9) + 1e-12)
    }

    pub(crate) fn extend(&mut self, tris: &[[DVec3; 3]], g: &BackgroundGrid) {
        for t in tris {
            let id = self.triangles.len() as u32;
            self.triangles.push(*t);
            let (tlo, thi) = (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]));
            self.bounds = Some(self.bounds.map_or((tlo, thi), |(a, b)| (a.min(tlo), b.max(thi))));
            if (id as usize).is_multiple_of(RUN) {
                self.runs.push((tlo, thi));
            } else if let Some(run) = self.runs.last_mut() {
                *run = (run.0.min(tlo), run.1.max(thi));
            }
            // Listed in the cells its bounds grown by 1e-6 of a cell touch: `segment_crosses`
            // counts a segment's end within 1e-9 of its length of a triangle as lying on it, and
            // that end (a viewer on the cut, cut off from what lies behind) can lie just across
            // a cell face from the triangle; the segment's own cells then list it (for segments
            // up to 500 cells long). A lookup grown instead would ask more cells at every query.
            let delta = 1e-6 * g.cell_size;
            let lo = Self::cell(tlo - DVec3::splat(delta), g);
            let hi = Self::cell(thi + DVec3::splat(delta), g);
            // the plane of the triangle (a degenerate one keeps all of its bounds' cells)
            let n = (t[1] - t[0]).cross(t[2] - t[0]);
            let plane = (n.length() > 0.0).then(|| n.normalize());
            for k in lo[2]..=hi[2] {
                for j in lo[1]..=hi[1] {
                    for i in lo[0]..=hi[0] {
                        let c = [i, j, k];
                        if let Some(n) = plane
                            && !Self::clamped(c, g)
                        {
                            let (x, r) = Self::centre(c, g);
                            if (x - t[0]).dot(n).abs() > r + delta {
                                continue; // the plane misses the cell, so does the triangle
                            }
                        }
                        self.cells.entry(c).or_default().push(id);
                    }
                }
            }
        }
    }

    /// The ids of the triangles whose run's bounds lie within `r` of `x` (a superset of those
    /// within `r`), ascending.
    fn ids_by_runs(&self, x: DVec3, r: f64, ids: &mut Vec<u32>) {
        let r2 = r * r;
        for (k, run) in self.runs.iter().enumerate() {
            if box_distance2(x, *run) <= r2 {
                let a = k * RUN;
                ids.extend(a as u32..(a + RUN).min(self.triangles.len()) as u32);
            }
        }
    }

    /// Whether the segment `a`-`b` can pass through cell `c` (always, for a clamped cell).
    fn near_segment(c: [i64; 3], a: DVec3, b: DVec3, g: &BackgroundGrid) -> bool {
        if Self::clamped(c, g) {
            return true;
        }
        let (x, r) = Self::centre(c, g);
        let d = b - a;
        let len2 = d.length_squared();
        let s = if len2 > 0.0 { ((x - a).dot(d) / len2).clamp(0.0, 1.0) } else { 0.0 };
        (a + d * s).distance_squared(x) <= r * r
    }

    /// How far from the segment `a`-`b` a crossing `segment_crosses` counts may lie: it counts an
    /// end within 1e-9 of the segment's length of a triangle as lying on it (the viewer on the
    /// cut belongs to the side the triangle faces), so that point can lie outside the segment's
    /// bounds.
    fn end_margin(a: DVec3, b: DVec3) -> f64 {
        2e-9 * a.distance(b) + 1e-15
    }

    /// Whether the segment `a`-`b` crosses any cut triangle.
    pub fn blocks(&self, a: DVec3, b: DVec3, g: &BackgroundGrid) -> bool {
        if self.triangles.is_empty() {
            return false;
        }
        self.visit_segment_cells(a, b, g, |_, ids| {
            ids.iter().any(|&t| segment_crosses(a, b, &self.triangles[t as usize]))
        })
    }

    /// Calls `f` with each listed cell the segment `a`-`b` may meet (those of its bounds whose
    /// ball it passes through, the clamped ones always) and its triangles, until `f` returns
    /// true; says whether it did. (Plain nested loops: `blocks`, on the cut's per-frame path,
    /// measured 7-9% slower (cut + surface at 22k) through an iterator of `flat_map`s.)
    fn visit_segment_cells<'s>(
        &'s self,
        a: DVec3,
        b: DVec3,
        g: &BackgroundGrid,
        mut f: impl FnMut([i64; 3], &'s [u32]) -> bool,
    ) -> bool {
        let (lo, hi) = (Self::cell(a.min(b), g), Self::cell(a.max(b), g));
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if let Some(list) = self.cells.get(&[i, j, k])
                        && Self::near_segment([i, j, k], a, b, g)
                        && f([i, j, k], list)
                    {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Where the segment `a`-`b` crosses the cut: the segment parameters in (0, 1), ascending,
    /// each crossing once (a segment through the shared edge of two cut triangles counts once).
    pub fn crossings(&self, a: DVec3, b: DVec3, g: &BackgroundGrid) -> Vec<f64> {
        self.crossings_by(a, b, g, segment_parameter)
    }

    /// The crossing of the segment `a`-`b` nearest its midpoint: the one of
    /// [`CutSurface::crossings`] with the least `|t - 0.5|` (the smaller `t` on a tie), found
    /// by visiting the segment's cells from the midpoint outwards and stopping once no cell
    /// left can hold a nearer one. What lifting a cap's interior point onto the sheet asks: in a
    /// body cut hundreds of times the cells along the segment list the triangles of many cuts,
    /// and the nearest crossing (the cap's own sheet, near the middle) is found in the first
    /// cell or two. A crossing at `t` lies in the triangle, so in a cell listing it whose ball
    /// meets the segment at `t`: no cell whose ball lies farther from the middle along the
    /// segment than the best found (plus 1e-6, beyond which `crossings`' merging of values
    /// within 1e-9 cannot reach) can change the answer.
    pub(crate) fn crossing_nearest_middle(&self, a: DVec3, b: DVec3, g: &BackgroundGrid) -> Option<f64> {
        if self.triangles.is_empty() {
            return None;
        }
        let d = b - a;
        let len2 = d.length_squared();
        let mut cells: Vec<(f64, &[u32])> = Vec::new();
        self.visit_segment_cells(a, b, g, |c, list| {
            // how far from the middle the segment's stretch inside the cell's ball begins
            let from_middle = if Self::clamped(c, g) || len2 == 0.0 {
                0.0
            } else {
                let (x, r) = Self::centre(c, g);
                let s = (x - a).dot(d) / len2;
                let half = ((r * r - (a + d * s).distance_squared(x)).max(0.0) / len2).sqrt();
                ((s - half) - 0.5).max(0.5 - (s + half)).max(0.0)
            };
            cells.push((from_middle, list));
            false
        });
        cells.sort_by(|x, y| x.0.total_cmp(&y.0));
        let mut ts: Vec<f64> = Vec::new();
        let mut best = f64::INFINITY;
        for (from_middle, list) in cells {
            if from_middle > best + 1e-6 {
                break;
            }
            for &t in list {
                if let Some(tt) = segment_parameter(a, b, &self.triangles[t as usize]) {
                    best = best.min((tt - 0.5).abs());
                    ts.push(tt);
                }
            }
        }
        // as `crossings` sorts and merges them
        ts.sort_by(f64::total_cmp);
        ts.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
        ts.into_iter().min_by(|x, y| (x - 0.5).abs().total_cmp(&(y - 0.5).abs()))
    }

    /// [`CutSurface::crossings`] with an end on the cut counted as `segment_crosses`
    /// counts it (0 or 1 where the other end is behind the triangle): what splitting a render
    /// edge needs, so that a vertex lying exactly on the cut is split too.
    pub(crate) fn sided_crossings(&self, a: DVec3, b: DVec3, g: &BackgroundGrid) -> Vec<f64> {
        self.crossings_by(a, b, g, sided_parameter)
    }

    fn crossings_by(
        &self,
        a: DVec3,
        b: DVec3,
        g: &BackgroundGrid,
        parameter: fn(DVec3, DVec3, &[DVec3; 3]) -> Option<f64>,
    ) -> Vec<f64> {
        if self.triangles.is_empty() {
            return Vec::new();
        }
        let mut ids: Vec<u32> = Vec::new();
        self.visit_segment_cells(a, b, g, |_, c| {
            ids.extend_from_slice(c);
            false
        });
        ids.sort_unstable();
        ids.dedup();
        let mut ts: Vec<f64> = ids.iter().filter_map(|&t| parameter(a, b, &self.triangles[t as usize])).collect();
        ts.sort_by(f64::total_cmp);
        ts.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
        ts
    }
    /// The cut triangles within `r` of `x`, with their planes, for asking many segments from
    /// `x` (a point's or a render vertex's to its nodes) in place of [`CutSurface::blocks`] for
    /// each: one walk of the cells instead of one a segment, and most triangles turned away by
    /// the side of their plane the segment's far end lies on. Every triangle that crosses a
    /// segment from `x` no longer than `r` is among them (its point on the segment is within `r`,
    /// so its nearest point to `x` lies in a cell of the ball's bounds, and a triangle is listed
    /// in every cell it meets).
    pub(crate) fn near(&self, x: DVec3, r: f64, g: &BackgroundGrid) -> NearTriangles {
        let mut out = NearTriangles { from: x, triangles: Vec::new() };
        let Some((blo, bhi)) = self.bounds else { return out };
        if (blo - x).max(x - bhi).max(DVec3::ZERO).length() > r {
            return out;
        }
        let lo = Self::cell(x - DVec3::splat(r), g);
        let hi = Self::cell(x + DVec3::splat(r), g);
        let cells: i64 = (0..3).map(|k| hi[k] - lo[k] + 1).product();
        let mut ids: Vec<u32> = Vec::with_capacity(self.triangles.len().min(256));
        if cells as usize > self.triangles.len() {
            self.ids_by_runs(x, r, &mut ids);
        } else {
            for k in lo[2]..=hi[2] {
                for j in lo[1]..=hi[1] {
                    for i in lo[0]..=hi[0] {
                        if let Some(list) = self.cells.get(&[i, j, k]) {
                            ids.extend_from_slice(list);
                        }
                    }
                }
            }
            ids.sort_unstable();
            ids.dedup();
        }
        out.triangles.reserve(ids.len());
        for t in ids {
            let tri = self.triangles[t as usize];
            let (lo, hi) = (tri[0].min(tri[1]).min(tri[2]), tri[0].max(tri[1]).max(tri[2]));
            // the bounds first: no nearer than the triangle, and cheap
            if box_distance2(x, (lo, hi)) <= r * r && point_triangle_distance(x, &tri) <= r {
                let n = (tri[1] - tri[0]).cross(tri[2] - tri[0]);
                // a margin above the rounding of `segment_hit`'s coordinates even for a segment
                // grazing the plane at its parallel threshold (1e-14 of the scale: errors up to
                // ~1% of the triangle and of the distance to it)
                let pad = DVec3::splat(0.02 * ((hi - lo).length() + x.distance(lo)));
                out.triangles.push(NearTriangle {
                    triangle: tri,
                    normal: n,
                    from_side: n.dot(x - tri[0]),
                    lo: lo - pad,
                    hi: hi + pad,
                });
            }
        }
        out
    }

    /// The triangles that can stand between `x` and a node of `row`: those within the row's
    /// farthest node (a segment meets only triangles within its length of its start).
    pub(crate) fn near_row(
        &self,
        x: DVec3,
        row: &[u32],
        node: impl Fn(u32) -> DVec3,
        g: &BackgroundGrid,
    ) -> NearTriangles {
        let reach = row.iter().map(|&n| node(n).distance(x)).fold(0.0, f64::max) * (1.0 + 1e-9) + 1e-12;
        self.near(x, reach, g)
    }

    /// What the nodes of a row seen from `x` (a point's, a render vertex's, a finer node's)
    /// answer now, when every one of them was visible before this sheet of new triangles was
    /// cut: a node is hidden now only by one of these triangles (a cut only hides), or dropped.
    /// `None` where none is hidden or dropped (the row stands, and nothing is built); else each
    /// undropped node's answer (`true`: still seen), for `EfgModel::visible_shape_asking` to
    /// start from, so that recomputing the row asks the whole cut only about other nodes.
    pub(crate) fn row_answers(
        &self,
        x: DVec3,
        row: &[u32],
        node: impl Fn(u32) -> DVec3,
        dropped: impl Fn(u32) -> bool,
        g: &BackgroundGrid,
    ) -> Option<HashMap<u32, bool>> {
        let any_dropped = row.iter().any(|&n| dropped(n));
        let near = self.near_row(x, row, &node, g);
        if !any_dropped && near.is_empty() {
            return None;
        }
        let hidden: Vec<bool> = row.iter().map(|&n| near.blocks(node(n))).collect();
        if !any_dropped && !hidden.contains(&true) {
            return None;
        }
        Some(row.iter().zip(hidden).filter(|&(&n, _)| !dropped(n)).map(|(&n, hidden)| (n, !hidden)).collect())
    }

    /// Whether any cut triangle may meet the axis-aligned box `[lo, hi]`: its bounds overlap the
    /// box and its plane passes through it (conservative: a triangle that meets the box is
    /// reported; one that passes beside a corner may be too).
    pub(crate) fn any_in_box(&self, lo: DVec3, hi: DVec3, g: &BackgroundGrid) -> bool {
        let Some((blo, bhi)) = self.bounds else { return false };
        if blo.cmpgt(hi).any() || bhi.cmplt(lo).any() {
            return false;
        }
        let meets = |t: &[DVec3; 3]| meets_box(t, lo, hi);
        let (clo, chi) = (Self::cell(lo, g), Self::cell(hi, g));
        let cells: i64 = (0..3).map(|k| chi[k] - clo[k] + 1).product();
        if cells as usize > self.triangles.len() {
            return self.triangles.iter().any(meets);
        }
        self.any_listed(clo, chi, meets)
    }

    /// Whether a triangle listed in one of the cells `lo..=hi` satisfies `pred`.
    fn any_listed(&self, lo: [i64; 3], hi: [i64; 3], pred: impl Fn(&[DVec3; 3]) -> bool) -> bool {
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if let Some(ids) = self.cells.get(&[i, j, k])
                        && ids.iter().any(|&t| pred(&self.triangles[t as usize]))
                    {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// A summed-volume table of the cells that list a triangle, for [`Occupancy::any_near`]: a
    /// frame's new triangles asked about by every split vertex (most far from them) answer in
    /// constant time where none is near. `None` where the cells' bounds hold more than 2^24
    /// cells (the caller asks [`CutSurface::any_within`] alone).
    pub(crate) fn occupancy(&self, g: &BackgroundGrid) -> Option<Occupancy> {
        let mut keys = self.cells.keys();
        let first = *keys.next()?;
        let (mut lo, mut hi) = (first, first);
        for c in keys {
            for k in 0..3 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
            }
        }
        let n = [0, 1, 2].map(|k| (hi[k] - lo[k] + 2) as usize);
        if n[0].saturating_mul(n[1]).saturating_mul(n[2]) > 1 << 24 {
            return None;
        }
        // sums[i, j, k] = occupied cells in [lo, lo + (i, j, k) - 1]
        let mut sums = vec![0u32; n[0] * n[1] * n[2]];
        let at = |i: usize, j: usize, k: usize| (k * n[1] + j) * n[0] + i;
        for (c, list) in &self.cells {
            if !list.is_empty() {
                sums[at((c[0] - lo[0]) as usize + 1, (c[1] - lo[1]) as usize + 1, (c[2] - lo[2]) as usize + 1)] = 1;
            }
        }
        for k in 1..n[2] {
            for j in 1..n[1] {
                for i in 1..n[0] {
                    sums[at(i, j, k)] =
                        sums[at(i, j, k)] + sums[at(i - 1, j, k)] + sums[at(i, j - 1, k)] + sums[at(i, j, k - 1)]
                            - sums[at(i - 1, j - 1, k)]
                            - sums[at(i - 1, j, k - 1)]
                            - sums[at(i, j - 1, k - 1)]
                            + sums[at(i - 1, j - 1, k - 1)];
                }
            }
        }
        Some(Occupancy { lo, n, sums, grid: *g })
    }

    /// Whether any cut triangle lies within `r` of `x`. Conservative in the same way as
    /// [`CutSurface::blocks`]: the triangle's nearest point to `x` lies in a cell of the ball's
    /// bounds, and a triangle is listed in every cell it meets.
    pub(crate) fn any_within(&self, x: DVec3, r: f64, g: &BackgroundGrid) -> bool {
        let Some((blo, bhi)) = self.bounds else { return false };
        if (blo - x).max(x - bhi).max(DVec3::ZERO).length() > r {
            return false;
        }
        let close = |t: &[DVec3; 3]| {
            let (a, b) = (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]));
            box_distance2(x, (a, b)) <= r * r && point_triangle_distance(x, t) <= r
        };
        let lo = Self::cell(x - DVec3::splat(r), g);
        let hi = Self::cell(x + DVec3::splat(r), g);
        let cells: i64 = (0..3).map(|k| hi[k] - lo[k] + 1).product();
        if cells as usize > self.triangles.len() {
            // a wide ball about a small sheet
            let mut ids = Vec::new();
            self.ids_by_runs(x, r, &mut ids);
            return ids.into_iter().any(|t| close(&self.triangles[t as usize]));
        }
        self.any_listed(lo, hi, close)
    }
}

/// One cut triangle near a point, with its plane's normal (unnormalised) and the side of it the
/// point lies on (`normal . (point - corner)`, relative to a corner as `segment_hit` computes, so
/// a body far from the origin loses no digits to it).
#[derive(Debug, Clone, Copy)]
struct NearTriangle {
    triangle: [DVec3; 3],
    normal: DVec3,
    from_side: f64,
    /// The triangle's bounds, padded: a segment whose bounds miss them cannot cross it.
    lo: DVec3,
    hi: DVec3,
}

/// The cut triangles near a point (see [`CutSurface::near`]).
#[derive(Debug, Clone)]
pub(crate) struct NearTriangles {
    from: DVec3,
    triangles: Vec<NearTriangle>,
}

impl NearTriangles {
    /// Whether no cut triangle is near.
    pub(crate) fn is_empty(&self) -> bool {
        self.triangles.is_empty()
    }

    /// Whether the segment from the point to `b` crosses a cut triangle: what
    /// [`CutSurface::blocks`] answers for it. A triangle whose plane has both ends strictly on
    /// one side (neither within 2e-9 of the other's distance from it, where `segment_crosses`
    /// counts an end lying on the triangle) cannot be crossed and is not asked, nor one whose
    /// (padded) bounds the segment's bounds miss.
    pub(crate) fn blocks(&self, b: DVec3) -> bool {
        // the segment's bounds, grown by the 1e-9 of its length within which `segment_crosses`
        // counts an end lying on the triangle (such a hit can lie just outside the segment)
        let e = DVec3::splat(CutSurface::end_margin(self.from, b));
        let (lo, hi) = (self.from.min(b) - e, self.from.max(b) + e);
        self.triangles.iter().any(|t| {
            if hi.cmplt(t.lo).any() || lo.cmpgt(t.hi).any() {
                return false;
            }
            let to_side = t.normal.dot(b - t.triangle[0]);
            let (near, far) = (t.from_side.abs().min(to_side.abs()), t.from_side.abs().max(to_side.abs()));
            if t.from_side * to_side > 0.0 && near > 2e-9 * far {
                return false;
            }
            segment_crosses(self.from, b, &t.triangle)
        })
    }
}

/// Whether triangle `t` may meet the axis-aligned box `[lo, hi]`: its bounds overlap the box and
/// its plane passes through it (conservative).
fn meets_box(t: &[DVec3; 3], lo: DVec3, hi: DVec3) -> bool {
    let (a, b) = (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2]));
    if a.cmpgt(hi).any() || b.cmplt(lo).any() {
        return false;
    }
    let n = (t[1] - t[0]).cross(t[2] - t[0]);
    // the box's extent along the normal about its centre, against the plane's offset
    let (c, half) = ((lo + hi) * 0.5, (hi - lo) * 0.5);
    n.dot(c - t[0]).abs() <= n.abs().dot(half) * (1.0 + 1e-9) + 1e-300
}

/// Which cells of a cut sheet list a triangle, as a summed-volume table (see
/// [`CutSurface::occupancy`]).
pub(crate) struct Occupancy {
    lo: [i64; 3],
    n: [usize; 3],
    sums: Vec<u32>,
    grid: BackgroundGrid,
}

impl Occupancy {
    /// Whether some cell [`CutSurface::any_within`] would look in for `x` and `r` lists a
    /// triangle: where not, no triangle lies within `r` of `x` (a triangle's nearest point to
    /// `x` lies in one of those cells, and a triangle is listed in every cell it meets).
    pub(crate) fn any_near(&self, x: DVec3, r: f64) -> bool {
        let (a, b) =
            (CutSurface::cell(x - DVec3::splat(r), &self.grid), CutSurface::cell(x + DVec3::splat(r), &self.grid));
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for k in 0..3 {
            let (l, h) = ((a[k] - self.lo[k]).max(0), (b[k] - self.lo[k] + 1).min(self.n[k] as i64 - 1));
            if l >= h {
                return false;
            }
            (lo[k], hi[k]) = (l as usize, h as usize);
        }
        let s = |i: usize, j: usize, k: usize| self.sums[(k * self.n[1] + j) * self.n[0] + i] as i64;
        let total = s(hi[0], hi[1], hi[2]) - s(lo[0], hi[1], hi[2]) - s(hi[0], lo[1], hi[2]) - s(hi[0], hi[1], lo[2])
            + s(lo[0], lo[1], hi[2])
            + s(lo[0], hi[1], lo[2])
            + s(hi[0], lo[1], lo[2])
            - s(lo[0], lo[1], lo[2]);
        total > 0
    }
}

/// The distance from `p` to the triangle `t` (closest point by Voronoi regions, Ericson's
/// Real-Time Collision Detection 5.1.5).
pub(crate) fn point_triangle_distance(p: DVec3, t: &[DVec3; 3]) -> f64 {
    let (a, b, c) = (t[0], t[1], t[2]);
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return p.distance(a);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return p.distance(b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return p.distance(a + ab * (d1 / (d1 - d3)));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return p.distance(c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return p.distance(a + ac * (d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return p.distance(b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let denom = va + vb + vc;
    if !(denom.abs() > 0.0) {
        return 0.0; // a degenerate (zero-area) triangle: counted as near, which is safe here
    }
    let (v, w) = (vb / denom, vc / denom);
    p.distance(a + ab * v + ac * w)
}

/// Whether a cut triangle `t` hides node `b` from viewer `a` (an integration point or a surface
/// vertex): the segment crosses `t` strictly inside (edges of the triangle included), or one end
/// lies on `t` and the other is behind it. A node (or viewer) on the cut thus belongs to the side
/// the triangle's normal faces (consistent along a sweep), so a cut passing exactly through nodes
/// still separates (were such a node visible from both sides, it would hold the pieces together).
pub(crate) fn segment_crosses(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> bool {
    match segment_hit(a, b, t) {
        Some(tt) if tt > 1e-12 && tt < 1.0 - 1e-12 => true,
        Some(tt) if (tt - 1.0).abs() <= 1e-9 => (a - t[0]).dot((t[1] - t[0]).cross(t[2] - t[0])) < 0.0,
        Some(tt) if tt.abs() <= 1e-9 => (b - t[0]).dot((t[1] - t[0]).cross(t[2] - t[0])) < 0.0,
        _ => false,
    }
}

/// Where segment `a`-`b` crosses triangle `t` strictly inside the segment, edges of the triangle
/// included: the parameter along the segment.
pub(crate) fn segment_parameter(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> Option<f64> {
    segment_hit(a, b, t).filter(|&tt| tt > 1e-12 && tt < 1.0 - 1e-12)
}

/// `segment_parameter` with the ends included as `segment_crosses` includes them: 0 where
/// `a` lies on `t` and `b` is behind it, 1 where `b` lies on `t` and `a` is behind it. A render
/// vertex lying exactly on the cut thus splits off the side behind it (it stays with the side
/// its own visibility gives it, the one the triangle faces).
pub(crate) fn sided_parameter(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> Option<f64> {
    let n = (t[1] - t[0]).cross(t[2] - t[0]);
    match segment_hit(a, b, t) {
        Some(tt) if tt > 1e-12 && tt < 1.0 - 1e-12 => Some(tt),
        Some(tt) if (tt - 1.0).abs() <= 1e-9 => ((a - t[0]).dot(n) < 0.0).then_some(1.0),
        Some(tt) if tt.abs() <= 1e-9 => ((b - t[0]).dot(n) < 0.0).then_some(0.0),
        _ => None,
    }
}

/// The parameter along the line through `a` and `b` where it meets triangle `t` (edges
/// included), anywhere on the line; `None` if it misses or is parallel.
fn segment_hit(a: DVec3, b: DVec3, t: &[DVec3; 3]) -> Option<f64> {
    let d = b - a;
    let e1 = t[1] - t[0];
    let e2 = t[2] - t[0];
    let p = d.cross(e2);
    let det = e1.dot(p);
    let scale = e1.length() * e2.length() * d.length();
    if det.abs() <= 1e-14 * scale {
        return None; // parallel (or degenerate): a coplanar segment does not cross
    }
    let inv = 1.0 / det;
    let s = a - t[0];
    let u = s.dot(p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(e1);
    let v = d.dot(q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    Some(e2.dot(q) * inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Random points in the cube of side `scale` about the origin, from a xorshift generator
    /// seeded with `seed` (the same points every run).
    fn random_points(mut seed: u64) -> impl FnMut(f64) -> DVec3 {
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        move |scale: f64| DVec3::new(rnd(), rnd(), rnd()) * scale
    }

    /// Invariant: the crossing nearest a segment's middle found from the middle outwards
    /// (`crossing_nearest_middle`) is the one `crossings` lists nearest it, bit for bit, for
    /// segments along an axis (as a cap's lift asks) and oblique ones, short and long beside the
    /// cells, over a dense sheet of many overlapping strips (as hundreds of strokes leave).
    #[test]
    fn the_crossing_nearest_the_middle_is_the_nearest_of_all_crossings() {
        let g = BackgroundGrid { origin: [-0.1, -0.1, -0.1], cell_size: 0.01, dims: [20, 20, 20] };
        let mut p = random_points(0x1157_ca95_0dd5_eed5u64);
        let mut tris: Vec<[DVec3; 3]> = Vec::new();
        for _ in 0..60 {
            let (c, u, v) = (p(0.12), p(0.2), p(0.2));
            tris.push([c - u - v, c + u - v, c + u + v]);
            tris.push([c - u - v, c + u + v, c - u + v]);
        }
        let mut cut = CutSurface::default();
        cut.extend(&tris, &g);
        let mut hits = 0;
        for k in 0..20_000 {
            let a = p(0.25);
            let b = if k % 2 == 0 {
                let mut b = a;
                b[k % 3] += [0.01, 0.04, 0.15][(k / 2) % 3] * if k % 4 < 2 { 1.0 } else { -1.0 };
                b
            } else {
                a + p(0.1)
            };
            let want = cut.crossings(a, b, &g).into_iter().min_by(|x, y| (x - 0.5).abs().total_cmp(&(y - 0.5).abs()));
            let got = cut.crossing_nearest_middle(a, b, &g);
            assert_eq!(got.map(f64::to_bits), want.map(f64::to_bits), "{a} {b}");
            hits += usize::from(want.is_some());
        }
        assert!(hits > 2_000, "too few segments crossed the sheet: {hits}");
    }

    /// Invariant: the triangles gathered about a point (`near`) are exactly those within the
    /// radius, and `any_within` says whether there is one, for balls small beside the cells
    /// (looked up by cell) and wide beside a small sheet (looked up by the runs' bounds); exact:
    /// both filters are conservative and the last test is the distance itself.
    #[test]
    fn the_triangles_near_a_point_are_those_within_its_radius() {
        let g = BackgroundGrid { origin: [-0.1, -0.1, -0.1], cell_size: 0.01, dims: [20, 20, 20] };
        let mut p = random_points(0x5eed_0fa1_17e5_7000u64);
        // a strip, as a blade sweeps, then scattered triangles (runs of unrelated bounds)
        let mut tris: Vec<[DVec3; 3]> = (0..24)
            .map(|k| {
                let x = -0.08 + 0.007 * k as f64;
                [DVec3::new(x, 0.0, -0.05), DVec3::new(x + 0.007, 0.0, -0.05), DVec3::new(x, 0.003, 0.05)]
            })
            .collect();
        tris.extend((0..21).map(|_| {
            let c = p(0.12);
            [c, c + p(0.03), c + p(0.03)]
        }));
        let mut cut = CutSurface::default();
        cut.extend(&tris, &g);
        let (mut found, mut wide) = (0, 0);
        for k in 0..20_000 {
            let x = p(0.3);
            let r = [0.004, 0.02, 0.06, 0.15][k % 4];
            let want: Vec<[DVec3; 3]> = tris.iter().copied().filter(|t| point_triangle_distance(x, t) <= r).collect();
            let got: Vec<[DVec3; 3]> = cut.near(x, r, &g).triangles.iter().map(|t| t.triangle).collect();
            assert_eq!(got, want, "{x} r {r}");
            assert_eq!(cut.any_within(x, r, &g), !want.is_empty(), "{x} r {r}");
            found += usize::from(!want.is_empty());
            let cells: i64 = {
                let (lo, hi) = (CutSurface::cell(x - DVec3::splat(r), &g), CutSurface::cell(x + DVec3::splat(r), &g));
                (0..3).map(|k| hi[k] - lo[k] + 1).product()
            };
            wide += usize::from(cells as usize > tris.len() && !want.is_empty());
        }
        println!("{found} balls with a triangle within, {wide} of them looked up by runs");
        assert!(found > 2000 && wide > 500, "{found} found, {wide} wide");
    }

    /// Invariant: the cell index is exact. Its two filters (a triangle listed only in the cells
    /// near its plane, a segment looking only in the cells near it) are conservative, so
    /// `blocks` and `crossings` give what testing every triangle gives, on large slanted
    /// triangles (each spanning many cells, as a blade's sweep does), triangles reaching outside
    /// the grid, and segments of every length, in and outside it; and the triangles gathered
    /// within a segment's length of its end (`near`) include every one it crosses.
    #[test]
    fn the_cell_index_finds_every_crossing() {
        let g = BackgroundGrid { origin: [-0.1, -0.1, -0.1], cell_size: 0.01, dims: [20, 20, 20] };
        let mut p = random_points(0x9e37_79b9_7f4a_7c15u64);
        let mut cut = CutSurface::default();
        let tris: Vec<[DVec3; 3]> = (0..60).map(|_| [p(0.3), p(0.3), p(0.3)]).collect();
        cut.extend(&tris, &g);
        let (mut hits, mut checked) = (0, 0);
        for k in 0..20_000 {
            let a = p(0.24);
            let len = [0.005, 0.02, 0.08, 0.3][k % 4];
            let b = a + p(2.0 * len);
            let brute = tris.iter().any(|t| segment_crosses(a, b, t));
            assert_eq!(cut.blocks(a, b, &g), brute, "segment {a} - {b}");
            let mut want: Vec<f64> = tris.iter().filter_map(|t| segment_parameter(a, b, t)).collect();
            want.sort_by(f64::total_cmp);
            want.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
            assert_eq!(cut.crossings(a, b, &g), want, "segment {a} - {b}");
            // the triangles gathered once about `a` (as a point's row asks them) answer alike
            let near = cut.near(a, a.distance(b) * (1.0 + 1e-9) + 1e-12, &g);
            assert_eq!(near.blocks(b), brute, "segment {a} - {b}, gathered about its end");
            hits += usize::from(brute);
            checked += 1;
        }
        assert!(hits > checked / 10, "the test crosses often enough: {hits} of {checked}");
        // and the index is smaller than the triangles' bounds: the plane filter drops cells
        let listed: usize = cut.cells.values().map(Vec::len).sum();
        let bounds: usize = tris
            .iter()
            .map(|t| {
                let lo = CutSurface::cell(t[0].min(t[1]).min(t[2]), &g);
                let hi = CutSurface::cell(t[0].max(t[1]).max(t[2]), &g);
                (0..3).map(|k| (hi[k] - lo[k] + 1) as usize).product::<usize>()
            })
            .sum();
        println!("cells listed {listed}, of {bounds} in the triangles' bounds; {hits} of {checked} segments cross");
        assert!(listed * 2 < bounds);
    }

    /// Invariant: the triangles gathered about a point answer as `segment_crosses` does where
    /// the point lies on a small triangle (within its 1e-9 end tolerance) and the other end is
    /// far behind it: the hit then lies just outside the segment, which the bounds test must not
    /// reject (a viewer on the cut belongs to the side the triangle faces). The sheet's own
    /// lookup missed the first case before a triangle was listed in the cells within 1e-6 of a
    /// cell of it: the viewer lies 5e-12 m below a cell face and the triangle on it, listed in
    /// the cell above only.
    #[test]
    fn a_viewer_on_a_small_triangle_is_cut_off_from_what_lies_behind_it() {
        let g = BackgroundGrid { origin: [-0.1, -0.1, -0.1], cell_size: 0.01, dims: [20, 20, 20] };
        let t = [DVec3::ZERO, DVec3::new(1e-5, 0.0, 0.0), DVec3::new(0.0, 1e-5, 0.0)];
        let mut cut = CutSurface::default();
        cut.extend(&[t], &g);
        for (x, b) in [
            (DVec3::new(2e-6, 2e-6, -5e-12), DVec3::new(2e-6, 2e-6, -0.01)),
            (DVec3::new(2e-6, 2e-6, 0.0), DVec3::new(2e-6, 2e-6, -0.01)),
            (DVec3::new(2e-6, 2e-6, 0.01), DVec3::new(2e-6, 2e-6, 5e-12)),
        ] {
            let want = segment_crosses(x, b, &t);
            let near = cut.near(x, x.distance(b) * (1.0 + 1e-9) + 1e-12, &g);
            assert_eq!(near.blocks(b), want, "{x} - {b}");
            assert_eq!(cut.blocks(x, b, &g), want, "{x} - {b}");
        }
        // the first viewer lies on the triangle (within the tolerance) and sees past its back
        assert!(segment_crosses(DVec3::new(2e-6, 2e-6, -5e-12), DVec3::new(2e-6, 2e-6, -0.01), &t));
    }

    /// Invariant: the occupancy table never says "none near" where a triangle lies within the
    /// radius (what the split's row cache relies on to skip `any_within`), and it does say so
    /// for most balls away from a small sheet (else it saves nothing).
    #[test]
    fn the_occupancy_table_misses_no_near_triangle() {
        let g = BackgroundGrid { origin: [-0.1, -0.1, -0.1], cell_size: 0.01, dims: [20, 20, 20] };
        let mut p = random_points(0x0dd_ba11_cafe_f00du64);
        let tris: Vec<[DVec3; 3]> = (0..30)
            .map(|_| {
                let c = p(0.1);
                [c, c + p(0.03), c + p(0.03)]
            })
            .collect();
        let mut cut = CutSurface::default();
        cut.extend(&tris, &g);
        let occ = cut.occupancy(&g).expect("a small table");
        let (mut near, mut skipped) = (0, 0);
        for k in 0..20_000 {
            let x = p(0.3);
            let r = [0.002, 0.01, 0.03][k % 3];
            let within = cut.any_within(x, r, &g);
            if within {
                assert!(occ.any_near(x, r), "{x} r {r}: a triangle within, the table says none near");
                near += 1;
            } else if !occ.any_near(x, r) {
                skipped += 1;
            }
        }
        println!("{near} balls with a triangle within; {skipped} of the rest answered by the table");
        assert!(near > 100 && skipped > 10_000, "{near} near, {skipped} skipped");
    }

    /// Invariant: a box that some segment inside it crosses the cut in is reported as met by a
    /// triangle (what the cap cache relies on: a cap's lifts lie in its box), for boxes thin and
    /// thick, across the triangles of one random sheet.
    #[test]
    fn a_box_a_crossing_lies_in_is_met() {
        let g = BackgroundGrid { origin: [-0.1, -0.1, -0.1], cell_size: 0.01, dims: [20, 20, 20] };
        let mut p = random_points(0xfeed_5eed_dead_beefu64);
        let tris: Vec<[DVec3; 3]> = (0..40)
            .map(|_| {
                let c = p(0.12);
                [c, c + p(0.04), c + p(0.04)]
            })
            .collect();
        let mut cut = CutSurface::default();
        cut.extend(&tris, &g);
        let (mut crossed, mut empty) = (0, 0);
        for k in 0..3000 {
            let c = p(0.15);
            let half = DVec3::new(0.02, 0.02, [0.001, 0.005, 0.02][k % 3]);
            let (lo, hi) = (c - half, c + half);
            let met = cut.any_in_box(lo, hi, &g);
            for _ in 0..20 {
                let mut a = lo + (hi - lo) * (p(1.0) + DVec3::splat(0.5));
                let mut b = a;
                (a.z, b.z) = (lo.z, hi.z);
                if !cut.crossings(a, b, &g).is_empty() {
                    assert!(met, "a segment in {lo} - {hi} crosses the cut, the box is not met");
                    crossed += 1;
                }
            }
            empty += usize::from(!met);
        }
        assert!(crossed > 100 && empty > 100, "{crossed} crossing segments, {empty} boxes met by none");
    }
}
