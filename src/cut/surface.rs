//! The persistent cut surface: every swept triangle, hashed by the background cells its bounds
//! overlap, so that "does this segment cross the cut?" looks at a few triangles only.

use std::collections::HashMap;

use glam::DVec3;

use super::segment_crosses;
use crate::model::BackgroundGrid;

/// All triangles a blade has swept inside the body, with a cell hash.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CutSurface {
    triangles: Vec<[DVec3; 3]>,
    cells: HashMap<[i64; 3], Vec<u32>>,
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

    pub(crate) fn extend(&mut self, tris: &[[DVec3; 3]], g: &BackgroundGrid) {
        for t in tris {
            let id = self.triangles.len() as u32;
            self.triangles.push(*t);
            let lo = Self::cell(t[0].min(t[1]).min(t[2]), g);
            let hi = Self::cell(t[0].max(t[1]).max(t[2]), g);
            for k in lo[2]..=hi[2] {
                for j in lo[1]..=hi[1] {
                    for i in lo[0]..=hi[0] {
                        self.cells.entry([i, j, k]).or_default().push(id);
                    }
                }
            }
        }
    }

    /// Whether the segment `a`-`b` crosses any cut triangle.
    pub fn blocks(&self, a: DVec3, b: DVec3, g: &BackgroundGrid) -> bool {
        if self.triangles.is_empty() {
            return false;
        }
        let lo = Self::cell(a.min(b), g);
        let hi = Self::cell(a.max(b), g);
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if let Some(ids) = self.cells.get(&[i, j, k])
                        && ids.iter().any(|&t| segment_crosses(a, b, &self.triangles[t as usize]))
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
        let mut ids: Vec<u32> = Vec::new();
        if self.triangles.is_empty() {
            return Vec::new();
        }
        let lo = Self::cell(a.min(b), g);
        let hi = Self::cell(a.max(b), g);
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    if let Some(c) = self.cells.get(&[i, j, k]) {
                        ids.extend_from_slice(c);
                    }
                }
            }
        }
        ids.sort_unstable();
        ids.dedup();
        let mut ts: Vec<f64> =
            ids.iter().filter_map(|&t| super::segment_parameter(a, b, &self.triangles[t as usize])).collect();
        ts.sort_by(f64::total_cmp);
        ts.dedup_by(|x, y| (*x - *y).abs() < 1e-9);
        ts
    }
}
