//! The EFG model: simulation nodes on a background grid, integration points with their volumes,
//! MLS shape functions stored in padded rows, lumped masses, material and fixed nodes.
//!
//! Build one with [`EfgModel::build`] from a [`Shape`] (a closed mesh or a primitive), a
//! [`Material`] and [`BuildSettings`]. Nothing here imports Bevy.

mod build;
mod sheet;
pub(crate) use build::stabilisation;
pub(crate) use build::{stabilisation as build_stabilisation, symmetric_row as build_symmetric};
pub mod mls;
pub mod shape;
mod winding;

pub use mls::WeightFunction;
pub use shape::{MeshDefects, OpenMeshPolicy, Shape, TriMesh};
pub use sheet::CutSurface;

use foldhash::{HashMap, HashMapExt};

use glam::DVec3;

use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::rows::PaddedRows;

/// Bytes of one point's constants in an upload: position, volume, penalty, flags, row length,
/// as 8 four-byte words.
pub const POINT_CONSTANT_BYTES: usize = 32;

/// Marks an unused slot of a `u32` padded row.
pub const NO_INDEX: u32 = u32::MAX;

/// Linear elastic material with Rayleigh damping.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Young's modulus (Pa).
    pub youngs_modulus: f64,
    /// Poisson's ratio, in `[0, 0.5)`.
    pub poisson_ratio: f64,
    /// Density (kg/m^3).
    pub density: f64,
    /// Mass-proportional damping `alpha` of `C = alpha M + beta K` (1/s).
    pub mass_damping: f64,
    /// Stiffness-proportional damping `beta` of `C = alpha M + beta K` (s).
    pub stiffness_damping: f64,
}

impl Material {
    /// An undamped material.
    #[must_use]
    pub fn new(youngs_modulus: f64, poisson_ratio: f64, density: f64) -> Self {
        Self { youngs_modulus, poisson_ratio, density, mass_damping: 0.0, stiffness_damping: 0.0 }
    }

    /// Soft tissue: E = 10 kPa, nu = 0.45, rho = 1000 kg/m^3, light damping.
    #[must_use]
    pub fn soft_tissue() -> Self {
        Self::new(1.0e4, 0.45, 1000.0).with_damping(0.5, 0.002)
    }

    /// Sets Rayleigh damping.
    #[must_use]
    pub fn with_damping(mut self, mass: f64, stiffness: f64) -> Self {
        self.mass_damping = mass;
        self.stiffness_damping = stiffness;
        self
    }

    /// Checks every parameter; each problem has its own error.
    pub fn validate(&self) -> Result<()> {
        if !(self.youngs_modulus.is_finite() && self.youngs_modulus > 0.0) {
            return Err(EfgError::InvalidYoungsModulus(self.youngs_modulus));
        }
        if !(self.poisson_ratio.is_finite() && (0.0..0.5).contains(&self.poisson_ratio)) {
            return Err(EfgError::InvalidPoissonRatio(self.poisson_ratio));
        }
        if !(self.density.is_finite() && self.density > 0.0) {
            return Err(EfgError::InvalidDensity(self.density));
        }
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !ok(self.mass_damping) || !ok(self.stiffness_damping) {
            return Err(EfgError::InvalidDamping { mass: self.mass_damping, stiffness: self.stiffness_damping });
        }
        Ok(())
    }

    /// Lamé parameters `(lambda, mu)`.
    pub fn lame(&self) -> (f64, f64) {
        let (e, nu) = (self.youngs_modulus, self.poisson_ratio);
        (e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), e / (2.0 * (1.0 + nu)))
    }

    /// Dilatational wave speed `sqrt((lambda + 2 mu) / rho)`.
    pub fn wave_speed(&self) -> f64 {
        let (l, m) = self.lame();
        ((l + 2.0 * m) / self.density).sqrt()
    }
}

/// Where each background cell is integrated.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Quadrature {
    /// One point at the cell centre, with consistent hourglass stabilisation (see
    /// [`BuildSettings::hourglass`]): about 8 nodes per row, the fast default.
    #[default]
    OnePoint,
    /// 2x2x2 Gauss points per cell, each its own row (about 17 nodes each): accurate, 8x the work.
    Gauss2,
}

impl Quadrature {
    /// Points per full cell.
    pub fn points_per_cell(self) -> usize {
        match self {
            Quadrature::OnePoint => 1,
            Quadrature::Gauss2 => 8,
        }
    }
}

/// How a body is discretised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BuildSettings {
    /// Edge of a background-grid cell, which is also the node spacing (m).
    pub cell_size: f64,
    /// Support radius of every node as a multiple of the cell size (default 1.5: a cell centre
    /// then sees exactly its 8 corners).
    pub support_factor: f64,
    /// Integration rule.
    pub quadrature: Quadrature,
    /// MLS weight.
    pub weight: WeightFunction,
    /// Capacity of a point's row (nodes it may see, after cuts too); `None`: 16 for one point,
    /// 32 for Gauss.
    pub row_capacity: Option<usize>,
    /// Capacity of a node's (point, slot) row; `None`: what the build needs plus headroom.
    pub node_row_capacity: Option<usize>,
    /// Rows per upload batch.
    pub batch_rows: usize,
    /// Sub-samples per cell edge for the inside volume of cut boundary cells (even, >= 2).
    pub volume_samples: usize,
    /// Cells with less than this fraction of their volume inside are dropped.
    pub min_volume_fraction: f64,
    /// Hourglass stabilisation `alpha` (penalty `alpha E V / h^2` on the part of the nodal field
    /// a linear fit misses). `None`: 1/6 for one point (the value that gives a cube's pure
    /// bending its exact energy), 0 for Gauss.
    pub hourglass: Option<f64>,
    /// Largest 1-norm condition number accepted for a (scaled) moment matrix.
    pub max_condition: f64,
    /// Random displacement of every node, as a fraction of the cell size (tests of irregular
    /// node clouds; 0 for a regular lattice).
    pub jitter: f64,
    /// Seed of the jitter.
    pub seed: u64,
    /// Largest background grid accepted (cells).
    pub max_grid_cells: u64,
    /// What to do with a mesh that is not closed (default: repair small defects).
    pub open_mesh: OpenMeshPolicy,
}

impl BuildSettings {
    /// Defaults at a given cell size.
    #[must_use]
    pub fn new(cell_size: f64) -> Self {
        Self {
            cell_size,
            support_factor: 1.5,
            quadrature: Quadrature::OnePoint,
            weight: WeightFunction::CubicSpline,
            row_capacity: None,
            node_row_capacity: None,
            batch_rows: 64,
            volume_samples: 4,
            min_volume_fraction: 0.01,
            hourglass: None,
            max_condition: 1e7,
            jitter: 0.0,
            seed: 1,
            max_grid_cells: 50_000_000,
            open_mesh: OpenMeshPolicy::default(),
        }
    }

    /// Sets what a build does with a mesh that is not closed.
    #[must_use]
    pub fn open_mesh(mut self, policy: OpenMeshPolicy) -> Self {
        self.open_mesh = policy;
        self
    }

    /// Sets the quadrature.
    #[must_use]
    pub fn quadrature(mut self, q: Quadrature) -> Self {
        self.quadrature = q;
        self
    }

    /// Sets the weight function.
    #[must_use]
    pub fn weight(mut self, w: WeightFunction) -> Self {
        self.weight = w;
        self
    }

    /// Sets the support factor.
    #[must_use]
    pub fn support_factor(mut self, f: f64) -> Self {
        self.support_factor = f;
        self
    }

    /// Sets the node jitter (fraction of the cell size) and its seed.
    #[must_use]
    pub fn jitter(mut self, amount: f64, seed: u64) -> Self {
        self.jitter = amount;
        self.seed = seed;
        self
    }

    /// Sets the hourglass coefficient.
    #[must_use]
    pub fn hourglass(mut self, alpha: f64) -> Self {
        self.hourglass = Some(alpha);
        self
    }

    /// Sets the capacity of point rows.
    #[must_use]
    pub fn row_capacity(mut self, c: usize) -> Self {
        self.row_capacity = Some(c);
        self
    }

    /// The hourglass coefficient in force.
    pub fn hourglass_alpha(&self) -> f64 {
        self.hourglass.unwrap_or(match self.quadrature {
            Quadrature::OnePoint => 1.0 / 6.0,
            Quadrature::Gauss2 => 0.0,
        })
    }
}

/// The background grid the body was voxelised on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackgroundGrid {
    /// World position of grid vertex (0, 0, 0).
    pub origin: [f64; 3],
    /// Cell edge.
    pub cell_size: f64,
    /// Cells along x, y, z.
    pub dims: [usize; 3],
}

/// The cells of a union of cell boxes (each `[lo, hi]`, inclusive), once each, in (k, j, i)
/// order. A cut's new triangles come as hundreds of small boxes, each grown by a margin of
/// several cells, which overlap almost entirely: visiting each box's cells would ask each
/// cell of their union tens of times. The boxes are marked on a dense local grid instead
/// (where their bounds are not too large for one; else listed and deduplicated).
pub(crate) fn union_of_cell_boxes(boxes: &[([i64; 3], [i64; 3])]) -> Vec<[i64; 3]> {
    let boxes: Vec<([i64; 3], [i64; 3])> =
        boxes.iter().copied().filter(|(a, b)| (0..3).all(|k| a[k] <= b[k])).collect();
    let Some(first) = boxes.first() else { return Vec::new() };
    let (mut lo, mut hi) = *first;
    for (a, b) in &boxes {
        for k in 0..3 {
            lo[k] = lo[k].min(a[k]);
            hi[k] = hi[k].max(b[k]);
        }
    }
    let n = [0, 1, 2].map(|k| (hi[k] - lo[k] + 1) as usize);
    let total = n[0].saturating_mul(n[1]).saturating_mul(n[2]);
    let volumes: usize = boxes.iter().map(|(a, b)| (0..3).map(|k| (b[k] - a[k] + 1) as usize).product::<usize>()).sum();
    let mut out = Vec::new();
    // the dense grid where it is not much larger than the boxes themselves (a few small boxes
    // far apart are listed)
    if total > 1 << 23 || total > 8 * volumes + 4096 {
        for (a, b) in &boxes {
            for k in a[2]..=b[2] {
                for j in a[1]..=b[1] {
                    out.extend((a[0]..=b[0]).map(|i| [i, j, k]));
                }
            }
        }
        out.sort_unstable_by_key(|c| [c[2], c[1], c[0]]);
        out.dedup();
        return out;
    }
    let mut mark = vec![false; total];
    for (a, b) in &boxes {
        for k in a[2]..=b[2] {
            for j in a[1]..=b[1] {
                let row = ((k - lo[2]) as usize * n[1] + (j - lo[1]) as usize) * n[0];
                mark[row + (a[0] - lo[0]) as usize..=row + (b[0] - lo[0]) as usize].fill(true);
            }
        }
    }
    for (c, _) in mark.iter().enumerate().filter(|m| *m.1) {
        let (i, j, k) = (c % n[0], (c / n[0]) % n[1], c / (n[0] * n[1]));
        out.push([lo[0] + i as i64, lo[1] + j as i64, lo[2] + k as i64]);
    }
    out
}

impl BackgroundGrid {
    /// Linear index of grid vertex `(i, j, k)`.
    #[inline]
    pub fn vertex_index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * (self.dims[1] + 1) + j) * (self.dims[0] + 1) + i
    }

    /// Number of grid vertices.
    pub fn vertex_count(&self) -> usize {
        (self.dims[0] + 1) * (self.dims[1] + 1) * (self.dims[2] + 1)
    }
}

/// A piece of the body that is connected through integration points.
#[derive(Debug, Clone, PartialEq)]
pub struct Fragment {
    /// Its nodes, ascending (shared: reports of later cuts reuse the list while the piece is
    /// unchanged).
    pub nodes: std::sync::Arc<[u32]>,
    /// Its active integration points.
    pub points: usize,
    /// Its mass (kg).
    pub mass: f64,
    /// Its integrated volume (m^3).
    pub volume: f64,
}

/// An EFG body's discretisation (see the module docs). `T` is the precision the simulation runs
/// in; the build itself always computes in f64 and rounds once.
#[derive(Debug, Clone)]
pub struct EfgModel<T: Real> {
    pub(crate) material: Material,
    pub(crate) settings: BuildSettings,
    pub(crate) grid: BackgroundGrid,
    pub(crate) support: f64,
    pub(crate) node_rest: Vec<Vec3<T>>,
    pub(crate) vertex_node: Vec<u32>,
    pub(crate) mass: Vec<T>,
    pub(crate) point_pos: Vec<Vec3<T>>,
    pub(crate) point_volume: Vec<T>,
    /// Per point: its stiffness relative to the body's material (a stiffer region), 1 by default.
    pub(crate) point_scale: Vec<T>,
    pub(crate) point_cell: Vec<u32>,
    pub(crate) point_stab: Vec<T>,
    /// Whether the point's row is the 8 corners of the cube of edge `h` around it (see
    /// `build::symmetric_row`): the hourglass sums S0 and S1 then vanish identically and
    /// `dx = 2 h^2 grad phi`, which the kernel's fast path uses.
    pub(crate) point_symmetric: Vec<bool>,
    pub(crate) point_nodes: PaddedRows<u32>,
    pub(crate) phi: PaddedRows<T>,
    pub(crate) grad: PaddedRows<Vec3<T>>,
    pub(crate) node_slots: PaddedRows<u32>,
    pub(crate) fixed: Vec<bool>,
    pub(crate) prescribed: Vec<Vec3<T>>,
    pub(crate) lambda: T,
    pub(crate) mu: T,
    pub(crate) shape_volume: f64,
    pub(crate) mesh_defects: Option<MeshDefects>,
    pub(crate) active_cells: usize,
    /// Grid cell (linear index, x fastest) -> active cell, or [`NO_INDEX`].
    pub(crate) cell_of_grid: Vec<u32>,
    /// Points of active cell `c`: `cell_points[c]..cell_points[c + 1]` (points are in cell order).
    pub(crate) cell_points: Vec<u32>,
    /// Support radius each point's shape functions were computed with (grows when a cut refills
    /// a row with farther nodes).
    pub(crate) point_support: Vec<T>,
    /// Nodes no longer attached to any point (cut off as dust): held still, reported.
    pub(crate) node_dropped: Vec<bool>,
    /// The persistent cut surface.
    pub(crate) cut: CutSurface,
    /// Node -> fragment index from the last full connectivity pass (empty before the first).
    pub(crate) fragment_of: Vec<u32>,
    /// The pieces as of the last cut.
    pub(crate) fragment_cache: Vec<Fragment>,
    /// Largest point support radius (m).
    pub(crate) max_point_support: f64,
    /// The shape the body was built from (prepared: a mesh welded and repaired), shared by the
    /// clones: what the multigrid rebuilds its coarse levels from.
    pub(crate) source: Option<std::sync::Arc<Shape>>,
}

/// Bytes a batched and a full upload of the model's padded rows would move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct UploadBytes {
    /// Only the dirty batches.
    pub batched: usize,
    /// Everything.
    pub full: usize,
}

/// MLS shape functions at a point: the nodes (ascending), their values and gradients.
pub(crate) type Shape3<T> = (Vec<u32>, Vec<T>, Vec<Vec3<T>>);

impl<T: Real> EfgModel<T> {
    /// Builds a body: validates the material, settings and shape, voxelises the shape on a
    /// background grid, places nodes at the corners of the cells inside, integration points in
    /// them, computes MLS shape functions into padded rows and lumps the mass.
    pub fn build(shape: &Shape, material: Material, settings: &BuildSettings) -> Result<Self> {
        build::build(shape, material, settings)
    }

    /// The material.
    pub fn material(&self) -> &Material {
        &self.material
    }

    /// The build settings.
    pub fn settings(&self) -> &BuildSettings {
        &self.settings
    }

    /// The background grid.
    pub fn grid(&self) -> &BackgroundGrid {
        &self.grid
    }

    /// Support radius of the nodes (m).
    pub fn support_radius(&self) -> f64 {
        self.support
    }

    /// Number of simulation nodes.
    pub fn node_count(&self) -> usize {
        self.node_rest.len()
    }

    /// Number of integration points (rows of the point arrays).
    pub fn point_count(&self) -> usize {
        self.point_pos.len()
    }

    /// Number of background cells inside the body (the paper's "elements").
    pub fn cell_count(&self) -> usize {
        self.active_cells
    }

    /// Rest positions of the nodes.
    pub fn node_positions(&self) -> &[Vec3<T>] {
        &self.node_rest
    }

    /// Lumped nodal masses.
    pub fn masses(&self) -> &[T] {
        &self.mass
    }

    /// Integration point positions.
    pub fn point_positions(&self) -> &[Vec3<T>] {
        &self.point_pos
    }

    /// Integration point volumes (quadrature weights).
    pub fn point_volumes(&self) -> &[T] {
        &self.point_volume
    }

    /// Point -> nodes rows.
    pub fn point_nodes(&self) -> &PaddedRows<u32> {
        &self.point_nodes
    }

    /// Shape function values, one row per point, aligned with [`EfgModel::point_nodes`].
    pub fn shape_values(&self) -> &PaddedRows<T> {
        &self.phi
    }

    /// Shape function gradients, aligned with [`EfgModel::point_nodes`].
    pub fn shape_gradients(&self) -> &PaddedRows<Vec3<T>> {
        &self.grad
    }

    /// Node -> flat slot (`point * row_capacity + slot`) rows: the inverse adjacency the force
    /// gather runs over.
    pub fn node_slots(&self) -> &PaddedRows<u32> {
        &self.node_slots
    }

    /// The shape the body was built from, as the build used it (a mesh welded and, where the
    /// policy allowed, repaired).
    pub fn source_shape(&self) -> Option<&Shape> {
        self.source.as_deref()
    }

    /// Exact volume of the shape the body was built from.
    pub fn shape_volume(&self) -> f64 {
        self.shape_volume
    }

    /// What was repaired in the mesh the body was built from: `None` for a closed mesh or a
    /// primitive; otherwise its holes, seams and flipped triangles ([`OpenMeshPolicy::Repair`]),
    /// which a caller should report as a warning.
    pub fn mesh_defects(&self) -> Option<MeshDefects> {
        self.mesh_defects
    }

    /// Sum of the integration weights: the discretised volume.
    pub fn volume(&self) -> f64 {
        self.point_volume.iter().map(|v| v.to_f64()).sum()
    }

    /// Total mass.
    pub fn total_mass(&self) -> f64 {
        self.mass.iter().map(|v| v.to_f64()).sum()
    }

    /// Lamé parameters in the simulation precision.
    pub fn lame(&self) -> (T, T) {
        (self.lambda, self.mu)
    }

    /// The cut surface accumulated so far.
    pub fn cut_surface(&self) -> &CutSurface {
        &self.cut
    }

    /// Whether node `i` was dropped (no integration point sees it any more after a cut).
    pub fn is_dropped(&self, i: usize) -> bool {
        self.node_dropped[i]
    }

    /// Whether integration point `p` is active (a cut may deactivate a point it cannot support).
    pub fn is_point_active(&self, p: usize) -> bool {
        self.point_nodes.len(p) > 0
    }

    /// Support radius of point `p`'s shape functions.
    pub fn point_support(&self, p: usize) -> f64 {
        self.point_support[p].to_f64()
    }

    /// Whether node `i` is fixed.
    pub fn is_fixed(&self, i: usize) -> bool {
        self.fixed[i]
    }

    /// The fixed-node flags.
    pub fn fixed(&self) -> &[bool] {
        &self.fixed
    }

    /// Prescribed displacements (meaningful on fixed nodes).
    pub fn prescribed(&self) -> &[Vec3<T>] {
        &self.prescribed
    }

    /// Indices of the nodes whose rest position satisfies `pred`.
    pub fn nodes_where(&self, pred: impl Fn([f64; 3]) -> bool) -> Vec<usize> {
        (0..self.node_count()).filter(|&i| pred(cast3(self.node_rest[i]))).collect()
    }

    /// Fixes (Dirichlet, zero displacement) every node whose rest position satisfies `pred`;
    /// returns how many. Fixing nodal parameters is exact for linear fields and converges
    /// otherwise (MLS shape functions do not interpolate).
    pub fn fix_nodes_where(&mut self, pred: impl Fn([f64; 3]) -> bool) -> usize {
        let nodes = self.nodes_where(pred);
        for &i in &nodes {
            self.fixed[i] = true;
            self.prescribed[i] = [T::ZERO; 3];
        }
        nodes.len()
    }

    /// Fixes node `i` at prescribed displacement `disp`.
    pub fn prescribe(&mut self, i: usize, disp: [f64; 3]) -> Result<()> {
        if i >= self.node_count() {
            return Err(EfgError::NodeOutOfRange { index: i, count: self.node_count() });
        }
        if !disp.iter().all(|v| v.is_finite()) {
            return Err(EfgError::NonFiniteInput(format!("prescribed displacement {disp:?} of node {i}")));
        }
        self.fixed[i] = true;
        self.prescribed[i] = cast3(disp);
        Ok(())
    }

    /// Frees node `i`.
    pub fn free(&mut self, i: usize) -> Result<()> {
        if i >= self.node_count() {
            return Err(EfgError::NodeOutOfRange { index: i, count: self.node_count() });
        }
        self.fixed[i] = false;
        Ok(())
    }

    /// MLS shape functions at an arbitrary point `x` of the rest shape: `(node, phi, grad phi)`
    /// for the nodes whose support covers `x` and that `x` sees, i.e. that are not dropped and not
    /// behind the cut surface, so that a point beside a cut takes nothing from the piece across
    /// it (the visibility criterion the integration points and the surface use). Where fewer
    /// than 4 well-placed visible nodes are that near, the support is widened (up to 3x). Fails
    /// where even that is not well posed (far outside the body).
    pub fn shape_at(&self, x: [f64; 3]) -> Result<Vec<(u32, T, Vec3<T>)>> {
        let (nodes, phi, grad) = self.visible_shape(x, usize::MAX).ok_or_else(|| EfgError::SingularMoment {
            point: usize::MAX,
            reason: format!("no well-posed support at {x:?}"),
        })?;
        Ok(nodes.into_iter().zip(phi).zip(grad).map(|((n, p), g)| (n, p, g)).collect())
    }

    /// The MLS shape of `x` on its visible nodes (see [`EfgModel::shape_at`]), at most
    /// `max_nodes` of them (the nearest): `(nodes ascending, phi, grad phi)`, or `None` when no
    /// support up to 3x the base one is well posed.
    pub(crate) fn visible_shape(&self, x: [f64; 3], max_nodes: usize) -> Option<Shape3<T>> {
        self.visible_shape_within(x, max_nodes).map(|(s, _)| s)
    }

    /// [`EfgModel::visible_shape`] and the search radius it was found at (the row depends on
    /// the nodes, cut triangles and dropped nodes within that radius of `x` only; `None` when
    /// no radius up to three supports gives a well-posed row).
    pub(crate) fn visible_shape_within(&self, x: [f64; 3], max_nodes: usize) -> Option<(Shape3<T>, f64)> {
        self.visible_shape_asking(x, max_nodes, &mut HashMap::new())
    }

    /// [`EfgModel::visible_shape_within`], recording in `seen` the nodes whose visibility it
    /// asked and the answers. The result is a function of those answers (and of which nodes are
    /// dropped): while every node it found visible stays visible and undropped, it is the same
    /// (a cut only ever hides nodes, and a hidden node it asked about was skipped anyway).
    pub(crate) fn visible_shape_asking(
        &self,
        x: [f64; 3],
        max_nodes: usize,
        seen: &mut HashMap<u32, bool>,
    ) -> Option<(Shape3<T>, f64)> {
        let xv = DVec3::from(x);
        // Whether x sees a node, asked once per node over the widening radii: nodes are taken
        // nearest first and asked only until `max_nodes` visible ones are found (the same
        // nodes, in the same order, as asking all of them and keeping the nearest).
        for widen in [1.0, 1.5, 2.0, 3.0] {
            let d = self.support * widen;
            let mut candidates: Vec<(f64, u32)> = self
                .nodes_within(x, d)
                .into_iter()
                .filter(|&n| !self.node_dropped[n as usize])
                .map(|n| (DVec3::from(cast3::<T, f64>(self.node_rest[n as usize])).distance(xv), n))
                .collect();
            // a total order (ties by index): unstable is the same order
            candidates.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            seen.reserve(candidates.len().min(max_nodes.saturating_mul(2)));
            let mut near: Vec<(f64, u32)> = Vec::with_capacity(max_nodes.min(candidates.len()));
            for (r, n) in candidates {
                if near.len() == max_nodes {
                    break;
                }
                let visible = *seen.entry(n).or_insert_with(|| {
                    !self.cut.blocks(xv, DVec3::from(cast3::<T, f64>(self.node_rest[n as usize])), &self.grid)
                });
                if visible {
                    near.push((r, n));
                }
            }
            if near.len() < 4 {
                continue;
            }
            let far = near.iter().map(|(r, _)| *r).fold(0.0, f64::max);
            let mut nodes: Vec<u32> = near.into_iter().map(|(_, n)| n).collect();
            nodes.sort_unstable();
            let pos: Vec<Vec3<T>> = nodes.iter().map(|&n| self.node_rest[n as usize]).collect();
            let mut phi = vec![T::ZERO; nodes.len()];
            let mut grad = vec![[T::ZERO; 3]; nodes.len()];
            if mls::shape_functions(
                cast3(x),
                &pos,
                T::from_f64(d.max(1.05 * far)),
                self.settings.weight,
                self.settings.max_condition,
                &mut phi,
                &mut grad,
            )
            .is_ok()
            {
                return Some(((nodes, phi, grad), d));
            }
        }
        None
    }

    /// Interpolates a nodal field `u` at `x` (`sum_I phi_I(x) u_I`).
    pub fn interpolate(&self, u: &[Vec3<T>], x: [f64; 3]) -> Result<[f64; 3]> {
        let mut out = [0.0; 3];
        for (n, p, _) in self.shape_at(x)? {
            for k in 0..3 {
                out[k] += p.to_f64() * u[n as usize][k].to_f64();
            }
        }
        Ok(out)
    }

    /// Adds the nodal forces equivalent to a point force `f` at `x` (`f_I += phi_I(x) f`) into
    /// `forces`.
    pub fn distribute_point_force(&self, x: [f64; 3], f: [f64; 3], forces: &mut [Vec3<T>]) -> Result<()> {
        if !x.iter().chain(f.iter()).all(|v| v.is_finite()) {
            return Err(EfgError::NonFiniteInput(format!("point force {f:?} at {x:?}")));
        }
        for (n, p, _) in self.shape_at(x)? {
            for k in 0..3 {
                forces[n as usize][k] += p * T::from_f64(f[k]);
            }
        }
        Ok(())
    }

    /// Bytes a batched upload of the dirty batches, and a full upload, move: the point rows
    /// (node indices, shape values, gradients), the per-point constants
    /// ([`POINT_CONSTANT_BYTES`] per row: position, volume, penalty, flags and the row length,
    /// which the three point arrays share) and the inverse adjacency with its lengths. This is exactly what
    /// [`crate::gpu::GpuStiffness::upload`] writes for an f32 body.
    pub fn upload_bytes(&self) -> UploadBytes {
        UploadBytes {
            batched: self.point_nodes.dirty_data_bytes()
                + self.phi.dirty_data_bytes()
                + self.grad.dirty_data_bytes()
                + self.point_nodes.dirty_rows() * POINT_CONSTANT_BYTES
                + self.node_slots.dirty_upload_bytes(),
            full: self.point_nodes.full_data_bytes()
                + self.phi.full_data_bytes()
                + self.grad.full_data_bytes()
                + self.point_nodes.rows() * POINT_CONSTANT_BYTES
                + self.node_slots.full_upload_bytes(),
        }
    }

    /// Makes the material of the points where `pred(position)` holds `factor` times as stiff
    /// (Young's modulus; the Poisson ratio and the density stay the body's): a stiffer tumour in
    /// an organ. Call it before building a solver on the model (the preconditioner is computed
    /// then). Returns how many points changed; a factor that is not finite and positive is refused.
    pub fn scale_stiffness_where(&mut self, pred: impl Fn([f64; 3]) -> bool, factor: f64) -> Result<usize> {
        if !(factor.is_finite() && factor > 0.0) {
            return Err(EfgError::InvalidSetting(format!("stiffness factor {factor}")));
        }
        let mut n = 0;
        for p in 0..self.point_count() {
            if pred(crate::math::cast3(self.point_pos[p])) {
                self.point_scale[p] = T::from_f64(self.point_scale[p].to_f64() * factor);
                self.point_stab[p] = T::from_f64(build::stabilisation(self, p));
                self.point_nodes.mark_dirty(p);
                n += 1;
            }
        }
        Ok(n)
    }

    /// Point `p`'s stiffness relative to the body's material (see
    /// [`EfgModel::scale_stiffness_where`]).
    pub fn point_stiffness_scale(&self, p: usize) -> f64 {
        self.point_scale[p].to_f64()
    }

    /// Marks every row dirty, so that the next batched upload moves everything: a full upload
    /// through the same path (benchmarks compare the two; a new device needs it).
    pub fn mark_all_dirty(&mut self) {
        for p in 0..self.point_nodes.rows() {
            self.point_nodes.mark_dirty(p);
            self.phi.mark_dirty(p);
            self.grad.mark_dirty(p);
        }
        for n in 0..self.node_slots.rows() {
            self.node_slots.mark_dirty(n);
        }
    }

    /// Clears the dirty marks of every padded row (after an upload).
    pub fn clear_dirty(&mut self) {
        self.point_nodes.clear_dirty();
        self.phi.clear_dirty();
        self.grad.clear_dirty();
        self.node_slots.clear_dirty();
    }

    /// Bytes the model holds (padded rows, per-node and per-point arrays).
    pub fn memory_bytes(&self) -> usize {
        let t = std::mem::size_of::<T>();
        self.point_nodes.memory_bytes()
            + self.phi.memory_bytes()
            + self.grad.memory_bytes()
            + self.node_slots.memory_bytes()
            + self.node_rest.len() * (3 * t + t + 1 + 3 * t)
            + self.point_pos.len() * (3 * t + t + 4 + t)
            + self.vertex_node.len() * 4
    }

    /// Nodes whose support covers `x`, ascending.
    pub(crate) fn support_nodes(&self, x: [f64; 3]) -> Vec<u32> {
        self.nodes_within(x, self.support)
    }

    /// The integration point nearest `x` among those of the cell containing `x` and its
    /// neighbours; `None` if none of them is active.
    pub(crate) fn nearest_point(&self, x: [f64; 3]) -> Option<usize> {
        let g = &self.grid;
        let mut best: Option<(f64, usize)> = None;
        let c: Vec<i64> = (0..3).map(|k| ((x[k] - g.origin[k]) / g.cell_size).floor() as i64).collect();
        for dk in -1..=1i64 {
            for dj in -1..=1i64 {
                for di in -1..=1i64 {
                    let (i, j, k) = (c[0] + di, c[1] + dj, c[2] + dk);
                    if i < 0
                        || j < 0
                        || k < 0
                        || i >= g.dims[0] as i64
                        || j >= g.dims[1] as i64
                        || k >= g.dims[2] as i64
                    {
                        continue;
                    }
                    let cell = self.cell_of_grid[((k as usize) * g.dims[1] + j as usize) * g.dims[0] + i as usize];
                    if cell == NO_INDEX {
                        continue;
                    }
                    let (a, b) = (self.cell_points[cell as usize], self.cell_points[cell as usize + 1]);
                    for p in a..b {
                        let q = crate::math::cast3::<T, f64>(self.point_pos[p as usize]);
                        let d = (0..3).map(|k| (q[k] - x[k]).powi(2)).sum::<f64>();
                        if best.is_none_or(|(bd, _)| d < bd) {
                            best = Some((d, p as usize));
                        }
                    }
                }
            }
        }
        best.map(|(_, p)| p)
    }

    /// Nodes whose grid vertex lies within `margin` (plus the jitter) of one of the boxes
    /// `[lo, hi]` along every axis, once each, ascending: a superset of the nodes within
    /// `margin` of a box. The grid vertices of the boxes' union are visited once
    /// ([`union_of_cell_boxes`]), however much the boxes overlap.
    pub(crate) fn nodes_near_boxes(&self, boxes: &[(DVec3, DVec3)], margin: f64) -> Vec<u32> {
        let g = &self.grid;
        let h = g.cell_size;
        let m = margin + self.settings.jitter * h;
        let vertex = |v: f64, k: usize, up: bool| -> Option<i64> {
            let c = (v - g.origin[k]) / h;
            let c = if up { c.ceil() } else { c.floor() };
            c.is_finite().then(|| (c as i64).clamp(-1, g.dims[k] as i64 + 1))
        };
        let mut cells = Vec::with_capacity(boxes.len());
        for (lo, hi) in boxes {
            let (lo, hi) = ((*lo - DVec3::splat(m)).to_array(), (*hi + DVec3::splat(m)).to_array());
            let mut a = [0i64; 3];
            let mut b = [0i64; 3];
            let mut ok = true;
            for k in 0..3 {
                match (vertex(lo[k], k, false), vertex(hi[k], k, true)) {
                    (Some(l), Some(u)) => (a[k], b[k]) = (l.max(0), u.min(g.dims[k] as i64)),
                    _ => ok = false,
                }
            }
            if ok {
                cells.push((a, b));
            }
        }
        let mut out: Vec<u32> = union_of_cell_boxes(&cells)
            .into_iter()
            .map(|c| self.vertex_node[g.vertex_index(c[0] as usize, c[1] as usize, c[2] as usize)])
            .filter(|&n| n != NO_INDEX)
            .collect();
        out.sort_unstable();
        out
    }

    /// Nodes (at their actual, possibly jittered, positions) strictly within `radius` of `x`,
    /// ascending; none if `x` is off the grid by more than `radius`.
    pub(crate) fn nodes_within(&self, x: [f64; 3], radius: f64) -> Vec<u32> {
        let g = &self.grid;
        let h = g.cell_size;
        let reach = radius + self.settings.jitter * h;
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for k in 0..3 {
            let a = ((x[k] - reach - g.origin[k]) / h).floor();
            let b = ((x[k] + reach - g.origin[k]) / h).ceil();
            if !(a.is_finite() && b.is_finite()) || b < 0.0 || a > g.dims[k] as f64 {
                return Vec::new();
            }
            lo[k] = a.max(0.0) as usize;
            hi[k] = (b as usize).min(g.dims[k]);
        }
        let r2 = radius * radius;
        // the grid vertices of the ball, about (4/3) pi r^3 / h^3 of them
        let ball = 4.2 * (radius / h).powi(3) + 8.0;
        let mut out =
            Vec::with_capacity((ball as usize).min((hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1)));
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    let n = self.vertex_node[g.vertex_index(i, j, k)];
                    if n == NO_INDEX {
                        continue;
                    }
                    let p = self.node_rest[n as usize];
                    let d2: f64 = (0..3).map(|a| (p[a].to_f64() - x[a]).powi(2)).sum();
                    if d2 < r2 {
                        out.push(n);
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }
}

#[cfg(test)]
mod tests {
    use glam::DVec3;

    use super::{BuildSettings, EfgModel, Material, Shape, union_of_cell_boxes};

    /// Invariant: `nodes_near_boxes` returns every node (at its jittered position) within the
    /// margin of a box, once each, ascending, for boxes overlapping, far apart, reaching off the
    /// grid and wholly off it (exact for the superset: each node is tested by its distance).
    #[test]
    fn the_nodes_near_boxes_hold_every_node_within_the_margin() {
        let shape = Shape::Cuboid { min: [0.0, 0.0, 0.0], max: [0.2, 0.1, 0.1] };
        let settings = BuildSettings::new(0.02).jitter(0.2, 7);
        let model = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &settings).unwrap();
        let cases: [(Vec<(DVec3, DVec3)>, f64); 4] = [
            (vec![(DVec3::new(0.05, 0.05, 0.05), DVec3::new(0.06, 0.05, 0.07)); 3], 0.03),
            (
                vec![
                    (DVec3::new(0.01, 0.0, 0.0), DVec3::new(0.02, 0.01, 0.0)),
                    (DVec3::new(0.15, 0.08, 0.09), DVec3::new(0.15, 0.08, 0.09)),
                    (DVec3::new(0.1, 0.04, 0.02), DVec3::new(0.13, 0.05, 0.03)),
                ],
                0.025,
            ),
            (vec![(DVec3::new(-0.1, 0.02, 0.02), DVec3::new(0.03, 0.3, 0.04))], 0.01),
            (vec![(DVec3::new(1.0, 1.0, 1.0), DVec3::new(1.1, 1.0, 1.0))], 0.05),
        ];
        for (k, (boxes, margin)) in cases.iter().enumerate() {
            let got = model.nodes_near_boxes(boxes, *margin);
            assert!(got.windows(2).all(|w| w[0] < w[1]), "case {k}: ascending, once each");
            for n in 0..model.node_count() {
                let x = DVec3::from(model.node_rest[n]);
                let d = boxes
                    .iter()
                    .map(|(lo, hi)| (*lo - x).max(x - *hi).max(DVec3::ZERO).length())
                    .fold(f64::MAX, f64::min);
                if d <= *margin {
                    assert!(got.binary_search(&(n as u32)).is_ok(), "case {k}: node {n} at {d} of a box missing");
                }
            }
            println!("case {k}: {} nodes", got.len());
        }
        assert!(model.nodes_near_boxes(&cases[3].0, cases[3].1).is_empty(), "boxes off the grid hold no node");
    }

    /// Invariant: the union is every cell of every box, once each, in (k, j, i) order, on the
    /// dense path and the listing one alike (exact: integer cells, no tolerance).
    #[test]
    fn the_union_of_cell_boxes_is_every_cell_once() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut rnd = move |n: i64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % n as u64) as i64
        };
        for case in 0..200 {
            let boxes: Vec<([i64; 3], [i64; 3])> = (0..1 + case % 9)
                .map(|_| {
                    let a = [rnd(12) - 3, rnd(12) - 3, rnd(12) - 3];
                    // some empty boxes (lo > hi) among them: they hold no cell
                    (a, [a[0] + rnd(6) - 1, a[1] + rnd(6) - 1, a[2] + rnd(6) - 1])
                })
                .collect();
            let mut want: Vec<[i64; 3]> = Vec::new();
            for (a, b) in &boxes {
                for k in a[2]..=b[2] {
                    for j in a[1]..=b[1] {
                        want.extend((a[0]..=b[0]).map(|i| [i, j, k]));
                    }
                }
            }
            want.sort_unstable_by_key(|c| [c[2], c[1], c[0]]);
            want.dedup();
            assert_eq!(union_of_cell_boxes(&boxes), want, "boxes {boxes:?}");
        }
        // two far-apart boxes span more than the dense grid takes: listed instead
        let far = [([0, 0, 0], [1, 1, 1]), ([300, 300, 300], [300, 301, 300])];
        let got = union_of_cell_boxes(&far);
        assert_eq!(got.len(), 8 + 2);
        assert_eq!(got[0], [0, 0, 0]);
        assert_eq!(got[9], [300, 301, 300]);
    }
}
