//! Geometric multigrid preconditioner for the implicit step's CG, set up on the CPU, run on the CPU or the GPU.
//!
//! The body lives on a regular background grid, so its coarse levels are the same shape built
//! again at 2h, 4h, ... (rediscretisation: each level is an [`EfgModel`] with its own
//! matrix-free `K`, lumped mass and stiffness scale sampled from the fine model's points).
//! Prolongation from a coarse level to the next finer one is the coarse level's MLS shape
//! functions evaluated at the finer nodes' rest positions, through the nodes each sees
//! ([`EfgModel::shape_at`]: a finer node beside a cut takes nothing from the coarse nodes
//! across it); restriction is its transpose, stored as gather rows (no atomics). A coarse node is
//! held fixed where the finer nodes it interpolates are mostly fixed. Smoothing is damped Jacobi
//! (`omega = 4 / (3 lambda_max(D^-1 A))`, `lambda_max` by power iteration), the same number of
//! sweeps before and after, so the V-cycle is a symmetric positive definite preconditioner; the
//! coarsest level (a few hundred nodes) is solved directly by a dense Cholesky factor
//! (nalgebra), its matrix assembled point by point from the same kernel as the product.
//!
//! Cuts are applied to every level with the fine level's new rest-frame triangles. Only the
//! transfer rows the cut can change are rewritten, in place in their padded rows: a finer
//! node's row depends on the coarse level within the radius it was found at (kept per row), so
//! the rows recomputed are those of the nodes with a new triangle, or a coarse node the cut
//! dropped, within that radius; rows hold at most the first build's capacity (the nearest
//! nodes), so a rewritten row always fits. A unit test checks the result equals a full rebuild
//! bit for bit. After each cut the levels' Jacobi diagonals and the free pieces' rigid modes
//! are set up again; the smoothers' weights (power iteration warm started from the last
//! vector: four products of each level, at 80k cells 20 ms a cut, five times the rows' update)
//! and the coarsest factor are refreshed when the stroke ends or every [`REFACTOR_EVERY`]
//! cutting frames (the fine level's weight at the stroke's end only). In between the factor is stale but still SPD, and a weight stays safe while
//! the cut raises `lambda_max(D^-1 A)` by less than 65% (`omega = 4 / (3 * 1.1 lambda)`: damped
//! Jacobi converges while `omega lambda_max < 2`); the warm iterations after every cut did not
//! guard that either (a mode a cut creates is local, and four iterations from the last global
//! vector barely find it): over the benchmark's 60-frame stroke the per-cut estimates rose
//! steadily by 9.6% in all at 22k cells, the power iteration converging, not the operator
//! changing.
//!
//! The device runs the same V-cycle (`gpu::multigrid`), set up here ([`Multigrid::prepare`]):
//! its levels are this hierarchy's models and rows, uploaded in batches. Not here yet:
//! corotated coarse operators (the coarse levels are linear; the fine smoother sees the
//! rotations).

use std::time::Instant;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::{NODE_GRAIN, Operator, kernels};
use crate::cut::{CutSettings, CutSurface};
use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::{EfgModel, Shape};
use crate::rows::PaddedRows;

/// Cutting frames of one stroke after which the coarsest factor and the smoothers' weights are
/// refreshed even though the stroke goes on (see [`Multigrid::begin_step`]).
const REFACTOR_EVERY: usize = 8;
/// Power iterations for `lambda_max(D^-1 A)`.
const POWER_ITERATIONS: usize = 12;
/// Power iterations after a cut, warm-started from the last estimate's vector (the cut changes
/// the operator near the cut only).
const WARM_POWER_ITERATIONS: usize = 4;

/// Per node: the other level's nodes and weights (a transfer row).
type Rows<T> = Vec<Vec<(u32, T)>>;

/// Transfer rows packed as the paper's padded rows (one allocation, a row-length array): what a
/// GPU version uploads, and contiguous for the CPU's gathers.
pub(crate) struct Packed<T: Real> {
    pub(crate) nodes: PaddedRows<u32>,
    pub(crate) weights: PaddedRows<T>,
}

impl<T: Real> Packed<T> {
    /// Packs `rows`, the capacity being the longest row plus a quarter (room for the rows a cut
    /// rewrites in place; a row that outgrows it repacks the level, counted in `repacks`), in
    /// dirty batches of about 2 KB.
    fn new(rows: &Rows<T>, min_capacity: usize) -> Result<Self> {
        let cap = rows.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let cap = (cap + cap / 4 + 2).max(min_capacity);
        let n = rows.len().max(1);
        // batches of about 2 KB of an array: restriction rows are long (a coarse node's finer
        // nodes, ~150), and the nodes a cut touches lie spread over the index order, so 64-row
        // batches would make a cut's upload nearly the whole array
        let batch = (2048 / (4 * cap)).clamp(1, 64);
        let mut nodes = PaddedRows::new(n, cap, batch, u32::MAX)?;
        let mut weights = PaddedRows::new(n, cap, batch, T::ZERO)?;
        for (i, row) in rows.iter().enumerate() {
            let (a, b): (Vec<u32>, Vec<T>) = row.iter().copied().unzip();
            nodes.set_row(i, &a)?;
            weights.set_row(i, &b)?;
        }
        Ok(Self { nodes, weights })
    }
}

/// One coarse level.
pub(crate) struct Level<T: Real> {
    pub(crate) model: EfgModel<T>,
    /// Per node of the next finer level: this level's nodes and weights.
    pub(crate) prol: Packed<T>,
    /// Per node of the next finer level: the radius its `prol` row depends on.
    reach: Vec<f32>,
    /// Most coarse nodes a `prol` row holds (set by the first build; 0 before).
    row_cap: usize,
    /// The next finer level's held nodes when this level's held nodes were last decided: a
    /// finer node held since (a node a cut dropped, a grasp) re-decides the coarse nodes its
    /// row names.
    finer_fixed: Vec<bool>,
    /// Per node of this level: the finer nodes and weights (`prol` transposed).
    pub(crate) restr: Packed<T>,
    pub(crate) kdiag: Vec<Vec3<T>>,
    dinv: Vec<Vec3<T>>,
    pub(crate) omega: T,
    /// The last power-iteration vector (a warm start after a cut).
    eig: Vec<Vec3<T>>,
    slots: Vec<Vec3<T>>,
    /// Right-hand side, solution, scratch.
    b: Vec<Vec3<T>>,
    x: Vec<Vec3<T>>,
    ax: Vec<Vec3<T>>,
    t: Vec<Vec3<T>>,
}

/// The coarsest level's operator over its free DOFs, factored.
struct Direct {
    /// DOF `k` of the factor is node `dofs[k] / 3`, axis `dofs[k] % 3`.
    dofs: Vec<usize>,
    chol: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

/// A multigrid hierarchy for one body (see the module docs).
pub(crate) struct Multigrid<T: Real> {
    pub(crate) levels: Vec<Level<T>>,
    direct: Option<Direct>,
    /// Times the coarsest level was factored (a GPU mirror re-uploads its inverse when it moves).
    pub(crate) factor_generation: u64,
    /// Damped-Jacobi sweeps before and after each coarse correction.
    sweeps: usize,
    /// The `(cm, ck)` the smoothers are set up for (`None` after a cut).
    set_for: Option<(f64, f64)>,
    /// The `(cm, ck)` the coarsest factor was made for.
    factored_for: Option<(f64, f64)>,
    /// Refactor at the next set-up.
    refactor: bool,
    /// The `(cm, ck)` the fine smoother's weight was estimated for.
    fine_weight_for: Option<(f64, f64)>,
    /// The next set-up keeps the fine weight (a refresh within a stroke: see
    /// [`Multigrid::begin_step`]).
    keep_fine_weight: bool,
    /// Cuts since the coarsest level was last factored.
    cuts_since_factor: usize,
    /// A cut came since the last [`Multigrid::begin_step`].
    cut_since_step: bool,
    /// A cut came since the last set-up: the levels' Jacobi diagonals and the free pieces are
    /// set up again at the next one, the smoother weights only with the factor (see
    /// [`Multigrid::begin_step`]).
    cut_since_setup: bool,
    pub(crate) fine_omega: T,
    /// Fine-level scratch: `A z`, residual.
    ax: Vec<Vec3<T>>,
    t: Vec<Vec3<T>>,
    /// Time spent setting up (ms), last setup.
    pub(crate) setup_ms: f64,
    /// Times a cut's local transfer update found a row longer than its padded capacity and
    /// repacked the level's rows instead.
    pub(crate) repacks: usize,
    /// Transfer rows the last cut rewrote (all levels).
    pub(crate) rows_updated: usize,
    /// The fine level's last power-iteration vector (a warm start after a cut).
    fine_eig: Vec<Vec3<T>>,
    /// The free pieces' rigid-body modes, deflated in the V-cycle's result.
    rigid: Rigid,
    /// Per fine node: the nearest integration point, whose corotational frame the coarse
    /// correction is rotated by (see [`Multigrid::apply`]).
    pub(crate) node_point: Vec<u32>,
}

/// The rigid-body modes of the body's free pieces (those with no fixed node), added to the
/// V-cycle as a second, additive coarse space: `B' r = B r + Z (Z^T A Z)^-1 Z^T r`, six modes a
/// piece (three translations, three rotations about its centroid). A piece a cut sets free is
/// small and its near-rigid motion barely resolved by the coarse levels, whose nodes it may not
/// see at all; this term corrects exactly those modes. `Z^T A Z` is `cm Z^T M Z` (the stiffness
/// vanishes on rigid motions), a 6x6 per piece from the masses alone; each term is SPD, so the
/// sum stays a valid preconditioner.
#[derive(Default)]
struct Rigid {
    /// Set-ups that changed the pieces so far (a device mirror re-uploads when it moves).
    generation: u64,
    /// The mass coefficient the factors are for (`None` before the first set-up).
    cm: Option<f64>,
    /// Per node: its free piece, or `u32::MAX`.
    piece: Vec<u32>,
    /// Per free piece: its centroid (rest) and the factor of its 6x6 `Z^T A Z`.
    centre: Vec<[f64; 3]>,
    factor: Vec<Option<nalgebra::Cholesky<f64, nalgebra::U6>>>,
}

/// The free pieces' rigid-mode term as the device reads it.
pub(crate) struct RigidDeviceData {
    /// The set-up it comes from.
    pub(crate) generation: u64,
    /// Per node: its free piece, or `u32::MAX`.
    pub(crate) node_piece: Vec<u32>,
    /// The nodes ordered by piece.
    pub(crate) order: Vec<u32>,
    /// Each piece's start in `order` (`pieces + 1` entries).
    pub(crate) offsets: Vec<u32>,
    /// Per piece 40 floats: centroid, a pad, the inverse of its `Z^T A Z` (row-major).
    pub(crate) data: Vec<f32>,
}

/// Mode `k` (0-2 translations, 3-5 rotations about `c`) at rest position `x`.
fn rigid_mode(k: usize, x: [f64; 3], c: [f64; 3]) -> [f64; 3] {
    let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
    match k {
        0 => [1.0, 0.0, 0.0],
        1 => [0.0, 1.0, 0.0],
        2 => [0.0, 0.0, 1.0],
        3 => [0.0, -d[2], d[1]],
        4 => [d[2], 0.0, -d[0]],
        _ => [-d[1], d[0], 0.0],
    }
}

impl Rigid {
    /// The free pieces of the operator's model and the factors of their `Z^T A Z`.
    fn setup<T: Real>(&mut self, op: &Operator<'_, T>) {
        let model = op.model;
        let n = model.node_count();
        let mut label_piece: std::collections::HashMap<u32, u32> = std::collections::HashMap::new();
        let mut held: Vec<bool> = Vec::new();
        let mut sums: Vec<([f64; 3], f64)> = Vec::new();
        let mut piece = vec![u32::MAX; n];
        // neighbouring nodes mostly share a label: the last one is asked first
        let mut last: Option<(u32, u32)> = None;
        for (i, slot) in piece.iter_mut().enumerate() {
            let Some(l) = model.fragment_label(i) else { continue };
            let p = match last {
                Some((ll, lp)) if ll == l => lp,
                _ => {
                    let next = label_piece.len() as u32;
                    *label_piece.entry(l).or_insert(next)
                }
            };
            last = Some((l, p));
            if p as usize == held.len() {
                held.push(false);
                sums.push(([0.0; 3], 0.0));
            }
            held[p as usize] |= model.fixed[i];
            let m = model.mass[i].to_f64();
            let x = cast3::<T, f64>(model.node_rest[i]);
            for a in 0..3 {
                sums[p as usize].0[a] += m * x[a];
            }
            sums[p as usize].1 += m;
            *slot = p;
        }
        // only free pieces: renumber them densely
        let mut free_index = vec![u32::MAX; held.len()];
        let mut centre = Vec::new();
        for (p, h) in held.iter().enumerate() {
            if !h && sums[p].1 > 0.0 {
                free_index[p] = centre.len() as u32;
                centre.push(std::array::from_fn(|a| sums[p].0[a] / sums[p].1));
            }
        }
        for p in piece.iter_mut() {
            if *p != u32::MAX {
                *p = free_index[*p as usize];
            }
        }
        // the same free pieces of the same nodes (masses and rest positions never change) for
        // the same coefficient: the same factors (a cut that frees nothing, most of a stroke)
        let cm = op.cm.to_f64();
        if self.cm == Some(cm) && piece == self.piece {
            return;
        }
        self.cm = Some(cm);
        self.centre = centre;
        self.piece = piece;
        self.generation += 1;
        let pieces = self.centre.len();
        self.factor = vec![None; pieces];
        if pieces == 0 {
            return;
        }
        // Z^T A Z = cm Z^T M Z: the stiffness (and the hourglass penalty, zero on linear fields)
        // vanishes on rigid motions, so no product is needed; under corotation this is the
        // unrotated body's, an SPD approximation (all the preconditioner needs)
        let mut g = vec![[[0.0f64; 6]; 6]; pieces];
        for i in 0..n {
            let p = self.piece[i];
            if p == u32::MAX {
                continue;
            }
            let x = cast3::<T, f64>(model.node_rest[i]);
            let m = cm * model.mass[i].to_f64();
            let modes: [[f64; 3]; 6] = std::array::from_fn(|k| rigid_mode(k, x, self.centre[p as usize]));
            for j in 0..6 {
                for k in 0..6 {
                    g[p as usize][j][k] += m * (0..3).map(|a| modes[j][a] * modes[k][a]).sum::<f64>();
                }
            }
        }
        for (p, gp) in g.iter().enumerate() {
            let m = nalgebra::Matrix6::<f64>::from_fn(|r, c| 0.5 * (gp[r][c] + gp[c][r]));
            self.factor[p] = nalgebra::Cholesky::new(m);
        }
    }

    /// The free pieces as the device reads them: per node its piece (`u32::MAX`: none), the
    /// nodes ordered by piece with each piece's start (`pieces + 1` offsets), and per piece 40
    /// floats: its centroid, a pad, and the inverse of its `Z^T A Z` (6 x 6, row-major; zero
    /// where the factor failed, as [`Rigid::apply`] adds nothing there).
    fn device_data(&self) -> RigidDeviceData {
        let pieces = self.centre.len();
        let mut offsets = vec![0u32; pieces + 1];
        for &p in &self.piece {
            if p != u32::MAX {
                offsets[p as usize + 1] += 1;
            }
        }
        for k in 0..pieces {
            offsets[k + 1] += offsets[k];
        }
        let mut fill = offsets.clone();
        let mut order = vec![0u32; offsets[pieces] as usize];
        for (i, &p) in self.piece.iter().enumerate() {
            if p != u32::MAX {
                order[fill[p as usize] as usize] = i as u32;
                fill[p as usize] += 1;
            }
        }
        let mut data = Vec::with_capacity(40 * pieces);
        for (c, f) in self.centre.iter().zip(&self.factor) {
            data.extend([c[0] as f32, c[1] as f32, c[2] as f32, 0.0]);
            let inv = f.as_ref().map_or_else(nalgebra::Matrix6::zeros, |f| f.inverse());
            for r in 0..6 {
                data.extend((0..6).map(|k| inv[(r, k)] as f32));
            }
        }
        RigidDeviceData { generation: self.generation, node_piece: self.piece.clone(), order, offsets, data }
    }

    /// `z += Z (Z^T A Z)^-1 Z^T r` over the free pieces.
    fn apply<T: Real>(&self, model: &EfgModel<T>, r: &[Vec3<T>], z: &mut [Vec3<T>]) {
        let pieces = self.centre.len();
        if pieces == 0 || self.piece.len() != r.len() {
            return;
        }
        // each free node's piece and its six modes there
        let modes = |i: usize| -> Option<(usize, [[f64; 3]; 6])> {
            let p = self.piece[i];
            if p == u32::MAX || model.fixed[i] {
                return None;
            }
            let x = cast3::<T, f64>(model.node_rest[i]);
            Some((p as usize, std::array::from_fn(|k| rigid_mode(k, x, self.centre[p as usize]))))
        };
        let mut y = vec![nalgebra::Vector6::<f64>::zeros(); pieces];
        for i in 0..r.len() {
            if let Some((p, m)) = modes(i) {
                for k in 0..6 {
                    y[p][k] += (0..3).map(|a| m[k][a] * r[i][a].to_f64()).sum::<f64>();
                }
            }
        }
        for (p, yp) in y.iter_mut().enumerate() {
            *yp = self.factor[p].as_ref().map_or_else(nalgebra::Vector6::zeros, |f| f.solve(yp));
        }
        for (i, zi) in z.iter_mut().enumerate() {
            if let Some((p, m)) = modes(i) {
                for k in 0..6 {
                    for a in 0..3 {
                        zi[a] += T::from_f64(m[k][a] * y[p][k]);
                    }
                }
            }
        }
    }
}

fn zero<T: Real>(v: &mut [Vec3<T>]) {
    v.par_iter_mut().with_min_len(NODE_GRAIN).for_each(|x| *x = [T::ZERO; 3]);
}

/// `lambda_max(D^-1 A)` by power iteration, from `x` when it holds the last estimate's vector
/// (a warm start after a cut: [`WARM_POWER_ITERATIONS`]), else from a fixed, non-smooth start.
/// Leaves the last vector in `x`.
fn lambda_max<T: Real>(
    op: &Operator<'_, T>,
    dinv: &[Vec3<T>],
    slots: &mut [Vec3<T>],
    ax: &mut [Vec3<T>],
    x: &mut Vec<Vec3<T>>,
) -> f64 {
    let n = dinv.len();
    let warm = x.len() == n && x.iter().any(|v| v.iter().any(|c| *c != T::ZERO));
    if !warm {
        *x = (0..n)
            .map(|i| {
                let s = |k: usize| T::from_f64(1.0 + 0.5 * (((i * 7 + k * 3) % 11) as f64 / 11.0));
                [s(0), s(1), s(2)]
            })
            .collect();
    }
    let mut lambda = 1.0;
    for _ in 0..if warm { WARM_POWER_ITERATIONS } else { POWER_ITERATIONS } {
        op.apply(x, slots, ax);
        let mut norm = 0.0f64;
        let mut xn = 0.0f64;
        for i in 0..n {
            for a in 0..3 {
                let y = (ax[i][a] * dinv[i][a]).to_f64();
                norm += y * y;
                xn += x[i][a].to_f64() * x[i][a].to_f64();
                ax[i][a] = T::from_f64(y);
            }
        }
        if !(norm > 0.0) {
            return 1.0;
        }
        lambda = (norm / xn.max(f64::MIN_POSITIVE)).sqrt();
        let scale = 1.0 / norm.sqrt();
        for i in 0..n {
            for a in 0..3 {
                x[i][a] = T::from_f64(ax[i][a].to_f64() * scale);
            }
        }
    }
    // the power iteration approaches lambda_max from below: a 10% margin keeps omega safe
    lambda * 1.1
}

/// `x += omega D^-1 (b - A x)`, `sweeps` times; with `from_zero` the first sweep skips the
/// product (`x = omega D^-1 b`).
#[allow(clippy::too_many_arguments)]
fn jacobi<T: Real>(
    op: &Operator<'_, T>,
    dinv: &[Vec3<T>],
    omega: T,
    b: &[Vec3<T>],
    x: &mut [Vec3<T>],
    ax: &mut [Vec3<T>],
    slots: &mut [Vec3<T>],
    sweeps: usize,
    from_zero: bool,
) {
    for s in 0..sweeps {
        if s == 0 && from_zero {
            x.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, xi)| {
                for a in 0..3 {
                    xi[a] = omega * dinv[i][a] * b[i][a];
                }
            });
            continue;
        }
        op.apply(x, slots, ax);
        x.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, xi)| {
            for a in 0..3 {
                xi[a] += omega * dinv[i][a] * (b[i][a] - ax[i][a]);
            }
        });
    }
}

/// `out = b - A x`, zero at fixed nodes (A's fixed rows are zero already, and so is b there).
fn residual<T: Real>(
    op: &Operator<'_, T>,
    b: &[Vec3<T>],
    x: &[Vec3<T>],
    ax: &mut [Vec3<T>],
    slots: &mut [Vec3<T>],
    out: &mut [Vec3<T>],
) {
    op.apply(x, slots, ax);
    let fixed = &op.model.fixed;
    out.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, o)| {
        for a in 0..3 {
            o[a] = if fixed[i] { T::ZERO } else { b[i][a] - ax[i][a] };
        }
    });
}

/// One finer node's prolongation row and the radius it depends on.
type Row<T> = (Vec<(u32, T)>, f32);

/// Prolongation rows with, per finer node, the radius its row depends on.
type ProlRows<T> = (Rows<T>, Vec<f32>);

/// The coarse shape functions at finer node `i`'s rest position (visible coarse nodes only): its
/// prolongation row, and the search radius the row depends on (nothing of the coarse level
/// farther from the node can change it). Every finer node has one, fixed ones too (the V-cycle
/// skips them where it prolongs, and their residual is zero where it restricts), so a grasp
/// does not stale the rows.
fn prol_row<T: Real>(fine: &EfgModel<T>, coarse: &EfgModel<T>, i: usize, max_nodes: usize) -> Row<T> {
    prol_row_asking(fine, coarse, i, max_nodes, foldhash::HashMap::default())
}

/// [`prol_row`] with `seen` holding visibility answers already known to be true now.
fn prol_row_asking<T: Real>(
    fine: &EfgModel<T>,
    coarse: &EfgModel<T>,
    i: usize,
    max_nodes: usize,
    mut seen: foldhash::HashMap<u32, bool>,
) -> Row<T> {
    let x = cast3::<T, f64>(fine.node_rest[i]);
    match coarse.visible_shape_asking(x, max_nodes, &mut seen) {
        Some(((nodes, phi, _), d)) => (nodes.into_iter().zip(phi).collect(), d as f32),
        None => (Vec::new(), (3.0 * coarse.support) as f32),
    }
}

/// The transfer rows between a finer model and a coarser one: per finer node its prolongation
/// row (and the radius it depends on), and the transpose (per coarse node, the finer nodes in
/// ascending order). A row holds at most `max_nodes` coarse nodes (the nearest).
fn transfer<T: Real>(fine: &EfgModel<T>, coarse: &EfgModel<T>, max_nodes: usize) -> (ProlRows<T>, Rows<T>) {
    let (prol, reach): (Rows<T>, Vec<f32>) =
        (0..fine.node_count()).into_par_iter().map(|i| prol_row(fine, coarse, i, max_nodes)).unzip();
    let restr = transpose(prol.iter().map(|r| r.as_slice()), coarse.node_count());
    ((prol, reach), restr)
}

/// Per coarse node, the finer nodes (ascending) whose rows name it, and their weights.
fn transpose<'a, T: Real>(prol: impl Iterator<Item = &'a [(u32, T)]>, coarse_nodes: usize) -> Rows<T> {
    let mut restr = vec![Vec::new(); coarse_nodes];
    for (i, row) in prol.enumerate() {
        for &(j, w) in row {
            restr[j as usize].push((i as u32, w));
        }
    }
    restr
}

/// Whether coarse node `j` is held: the finer nodes it interpolates are mostly fixed (by
/// restriction weight), or none interpolates it at all (a node the cut dropped, or one every
/// finer node is cut off from: it has no part in the cycle).
fn coarse_held<T: Real>(restr: &Packed<T>, finer_fixed: &[bool], j: usize) -> bool {
    let (mut free, mut total) = (0.0f64, 0.0f64);
    for (&i, &w) in restr.nodes.row(j).iter().zip(restr.weights.row(j)) {
        let w = w.to_f64().abs();
        total += w;
        if !finer_fixed[i as usize] {
            free += w;
        }
    }
    total == 0.0 || (total - free) / total > 0.5
}

/// Finer nodes whose prolongation rows a cut can change, ascending: those with one of the new
/// triangles (`sheet`), or a coarse node the cut dropped, within the radius their row depends
/// on (`reach`). The grid vertices within the largest reach of the new triangles are visited
/// once ([`EfgModel::nodes_near_boxes`]; where each triangle asked the nodes in a ball round
/// it, a frame's hundreds of overlapping balls asked each node tens of times), and each asks a
/// summed-volume table of the triangles' cells first (`occupied`: constant time).
fn rows_near<T: Real>(
    model: &EfgModel<T>,
    reach: &[f32],
    sheet: &CutSurface,
    grid: &crate::model::BackgroundGrid,
    dropped: &[glam::DVec3],
    occupied: &(dyn Fn(glam::DVec3, f64) -> bool + Sync),
) -> Vec<u32> {
    let margin = reach.iter().copied().fold(0.0f32, f32::max) as f64 * 1.001 + 1e-9;
    let boxes: Vec<(glam::DVec3, glam::DVec3)> = sheet
        .triangles()
        .iter()
        .map(|t| (t[0].min(t[1]).min(t[2]), t[0].max(t[1]).max(t[2])))
        .chain(dropped.iter().map(|&x| (x, x)))
        .collect();
    let candidates = model.nodes_near_boxes(&boxes, margin);
    let near = |n: &u32| {
        let x = glam::DVec3::from(cast3::<T, f64>(model.node_rest[*n as usize]));
        let r = reach[*n as usize] as f64 * 1.001 + 1e-9;
        dropped.iter().any(|d| d.distance(x) <= r) || (occupied(x, r) && sheet.any_within(x, r, grid))
    };
    if candidates.len() < NODE_GRAIN {
        candidates.into_iter().filter(near).collect()
    } else {
        candidates.into_par_iter().filter(near).collect()
    }
}

/// What a cut changes in one level's transfer rows, found without changing anything (so the
/// levels are planned in parallel): per finer node whose row was recomputed, the radius it
/// depends on now, and its new row where that differs from the old one.
type Plan<T> = Vec<Planned<T>>;

/// One finer node's entry of a [`Plan`]: the node, its new row if it changed, its reach.
type Planned<T> = (u32, Option<Vec<(u32, T)>>, f32);

/// Level `level`'s transfer rows a cut changes (below `finer`, already cut): a finer node's
/// coarse shape functions depend on the coarse nodes within its `reach`, and a row none of
/// whose nodes the new triangles hide or the cut dropped is what recomputing it would give
/// (see `EfgModel::visible_shape_asking`).
fn plan_level<T: Real>(
    finer: &EfgModel<T>,
    level: &Level<T>,
    sheet: &CutSurface,
    occupied: &(dyn Fn(glam::DVec3, f64) -> bool + Sync),
    grid: &crate::model::BackgroundGrid,
    was_dropped: &[bool],
) -> Plan<T> {
    let c = &level.model;
    let newly_dropped: Vec<bool> =
        (0..c.node_count()).map(|j| c.node_dropped[j] && !was_dropped.get(j).copied().unwrap_or(false)).collect();
    let dropped: Vec<glam::DVec3> = (0..c.node_count())
        .filter(|&j| newly_dropped[j])
        .map(|j| glam::DVec3::from(cast3::<T, f64>(c.node_rest[j])))
        .collect();
    let near = rows_near(finer, &level.reach, sheet, grid, &dropped, occupied);
    let prol = &level.prol;
    // what each near row's nodes answer now (they were visible: hidden now only by a new
    // triangle, or dropped), asked against the new triangles within the row's reach (a frame
    // of a deformed-body cut sweeps hundreds); `None` where none is hidden or dropped: the row
    // stands. A stale row starts from these answers, so recomputing it asks the whole cut only
    // about other nodes.
    let cap = level.row_cap;
    let fresh = |i: u32| -> Option<Planned<T>> {
        let row = prol.nodes.row(i as usize);
        let x = glam::DVec3::from(cast3::<T, f64>(finer.node_rest[i as usize]));
        let node = |j: u32| glam::DVec3::from(cast3::<T, f64>(c.node_rest[j as usize]));
        let seen = if row.is_empty() {
            foldhash::HashMap::default() // no well-posed row: asked again
        } else {
            sheet.row_answers(x, row, node, |j| newly_dropped[j as usize], grid)?
        };
        let (new, reach) = prol_row_asking(finer, c, i as usize, cap, seen);
        let w = prol.weights.row(i as usize);
        let same =
            new.len() == row.len() && new.iter().zip(row.iter().zip(w)).all(|(a, (n, w))| a.0 == *n && a.1 == *w);
        Some((i, (!same).then_some(new), reach))
    };
    near.into_par_iter().filter_map(fresh).collect()
}

impl<T: Real> Multigrid<T> {
    /// Builds the levels below `fine` from `shape` (the shape `fine` was built from) at 2h, 4h,
    /// ... until a level has fewer than `coarsest_nodes` nodes (or 6 levels).
    pub(crate) fn new(fine: &EfgModel<T>, shape: &Shape, coarsest_nodes: usize) -> Result<Self> {
        let t0 = Instant::now();
        let mut levels: Vec<Level<T>> = Vec::new();
        let mut h = fine.grid.cell_size;
        while levels.len() < 6 {
            let finer = levels.last().map(|l| &l.model).unwrap_or(fine);
            if finer.node_count() <= coarsest_nodes {
                break;
            }
            h *= 2.0;
            let mut settings = fine.settings;
            settings.cell_size = h;
            settings.jitter = 0.0;
            let Ok(mut coarse) = EfgModel::<T>::build(shape, fine.material, &settings) else { break };
            if coarse.node_count() >= finer.node_count() {
                break;
            }
            // stiffness scale (stiffer regions) sampled from the nearest fine point
            for p in 0..coarse.point_count() {
                let x = cast3::<T, f64>(coarse.point_pos[p]);
                if let Some(q) = fine.nearest_point(x) {
                    let s = fine.point_scale[q];
                    if s != T::ONE {
                        coarse.point_scale[p] = s;
                        coarse.point_stab[p] = T::from_f64(crate::model::stabilisation(&coarse, p));
                    }
                }
            }
            // the cut so far
            let tris = fine.cut_surface().triangles().to_vec();
            if !tris.is_empty() {
                coarse.cut_with_triangles(tris, &CutSettings::default(), Instant::now())?;
            }
            levels.push(Level::new(coarse)?);
        }
        if levels.is_empty() {
            return Err(EfgError::InvalidSetting("the body is too small for a coarse level".into()));
        }
        let mut mg = Self {
            levels,
            direct: None,
            factor_generation: 0,
            sweeps: 1,
            set_for: None,
            factored_for: None,
            refactor: false,
            fine_weight_for: None,
            keep_fine_weight: false,
            cuts_since_factor: 0,
            cut_since_step: false,
            cut_since_setup: false,
            fine_omega: T::ONE,
            ax: vec![[T::ZERO; 3]; fine.node_count()],
            t: vec![[T::ZERO; 3]; fine.node_count()],
            setup_ms: 0.0,
            repacks: 0,
            rows_updated: 0,
            fine_eig: Vec::new(),
            rigid: Rigid::default(),
            node_point: (0..fine.node_count())
                .map(|i| fine.nearest_point(cast3::<T, f64>(fine.node_rest[i])).unwrap_or(0) as u32)
                .collect(),
        };
        mg.rebuild_transfers(fine)?;
        mg.setup_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(mg)
    }

    /// Node counts of the coarse levels, finest first.
    pub(crate) fn level_nodes(&self) -> Vec<usize> {
        self.levels.iter().map(|l| l.model.node_count()).collect()
    }

    /// Transfer rows and coarse fixed nodes of every level from the current models.
    fn rebuild_transfers(&mut self, fine: &EfgModel<T>) -> Result<()> {
        for k in 0..self.levels.len() {
            self.rebuild_level(fine, k)?;
        }
        self.set_for = None;
        Ok(())
    }

    /// Transfer rows, coarse fixed nodes and stiffness diagonal of level `k`, all rebuilt.
    fn rebuild_level(&mut self, fine: &EfgModel<T>, k: usize) -> Result<()> {
        let (head, tail) = self.levels.split_at_mut(k);
        let finer = head.last().map(|l| &l.model).unwrap_or(fine);
        let level = &mut tail[0];
        // the first build sizes the rows; later ones keep at most that many nodes a row (the
        // nearest), so a cut's rewritten rows always fit
        let max_nodes = if level.row_cap == 0 { usize::MAX } else { level.row_cap };
        let ((prol, reach), restr) = transfer(finer, &level.model, max_nodes);
        level.prol = Packed::new(&prol, level.row_cap)?;
        if level.row_cap == 0 {
            level.row_cap = level.prol.nodes.capacity();
        }
        level.reach = reach;
        level.restr = Packed::new(&restr, 0)?;
        for j in 0..level.model.node_count() {
            level.model.fixed[j] = coarse_held(&level.restr, &finer.fixed, j);
            level.model.prescribed[j] = [T::ZERO; 3];
        }
        level.finer_fixed = finer.fixed.clone();
        level.kdiag = kernels::stiffness_diagonal(&level.model);
        Ok(())
    }

    /// Level `k`'s planned rows written in place: the prolongation rows that changed, the
    /// restriction rows naming their nodes (a level whose restriction rows outgrow their
    /// capacity is repacked from the prolongation rows) and the held coarse nodes. Returns the
    /// number of prolongation rows that changed and whether the level was repacked.
    fn commit_level(&mut self, fine: &EfgModel<T>, k: usize, plan: Plan<T>) -> Result<(usize, bool)> {
        let (head, tail) = self.levels.split_at_mut(k);
        let finer = head.last().map(|l| &l.model).unwrap_or(fine);
        let level = &mut tail[0];
        let mut changed: Vec<(u32, Vec<(u32, T)>)> = Vec::new();
        for (i, row, reach) in plan {
            level.reach[i as usize] = reach;
            if let Some(row) = row {
                changed.push((i, row));
            }
        }
        if changed.is_empty() {
            level.held_follow(finer);
            return Ok((0, false));
        }
        // the restriction rows of the coarse nodes a changed row named before or names now:
        // the old entries of unchanged finer nodes merged with the new ones (both ascending)
        let mut is_changed = vec![false; finer.node_count()];
        let mut adds: Vec<(u32, u32, T)> = Vec::new();
        let mut touched: Vec<u32> = Vec::new();
        for (i, row) in &changed {
            is_changed[*i as usize] = true;
            touched.extend_from_slice(level.prol.nodes.row(*i as usize));
            adds.extend(row.iter().map(|&(j, w)| (j, *i, w)));
        }
        touched.extend(adds.iter().map(|a| a.0));
        touched.sort_unstable();
        touched.dedup();
        adds.sort_unstable_by_key(|a| (a.0, a.1));
        let rcap = level.restr.nodes.capacity();
        let mut new_restr: Vec<(u32, Vec<u32>, Vec<T>)> = Vec::with_capacity(touched.len());
        let mut overflow = false;
        let mut at = 0;
        for j in touched {
            let start = at;
            while at < adds.len() && adds[at].0 == j {
                at += 1;
            }
            let add = &adds[start..at];
            let (on, ow) = (level.restr.nodes.row(j as usize), level.restr.weights.row(j as usize));
            let mut old = on.iter().zip(ow).filter(|(i, _)| !is_changed[**i as usize]).peekable();
            let mut add = add.iter().peekable();
            let (mut n, mut w) = (Vec::with_capacity(on.len() + 4), Vec::with_capacity(on.len() + 4));
            loop {
                let take_old = match (old.peek(), add.peek()) {
                    (Some(o), Some(a)) => *o.0 < a.1,
                    (Some(_), None) => true,
                    (None, Some(_)) => false,
                    (None, None) => break,
                };
                if take_old {
                    let (i, x) = old.next().expect("peeked");
                    n.push(*i);
                    w.push(*x);
                } else {
                    let a = add.next().expect("peeked");
                    n.push(a.1);
                    w.push(a.2);
                }
            }
            overflow |= n.len() > rcap;
            new_restr.push((j, n, w));
        }
        for (i, row) in &changed {
            let (n, w): (Vec<u32>, Vec<T>) = row.iter().copied().unzip();
            level.prol.nodes.set_row(*i as usize, &n)?;
            level.prol.weights.set_row(*i as usize, &w)?;
        }
        if overflow {
            // a coarse node gained more finer nodes than its row has room for: the restriction
            // is repacked from the prolongation rows (no shape functions recomputed)
            let rows: Vec<Vec<(u32, T)>> = (0..level.prol.nodes.rows())
                .map(|i| {
                    level.prol.nodes.row(i).iter().copied().zip(level.prol.weights.row(i).iter().copied()).collect()
                })
                .collect();
            let coarse_nodes = level.model.node_count();
            level.restr = Packed::new(&transpose(rows.iter().map(Vec::as_slice), coarse_nodes), 0)?;
            for j in 0..level.model.node_count() {
                level.model.fixed[j] = coarse_held(&level.restr, &finer.fixed, j);
            }
            level.finer_fixed.clone_from(&finer.fixed);
            level.kdiag = kernels::stiffness_diagonal(&level.model);
            return Ok((changed.len(), true));
        }
        for (j, n, w) in &new_restr {
            level.restr.nodes.set_row(*j as usize, n)?;
            level.restr.weights.set_row(*j as usize, w)?;
            level.model.fixed[*j as usize] = coarse_held(&level.restr, &finer.fixed, *j as usize);
        }
        level.held_follow(finer);
        Ok((changed.len(), false))
    }

    /// Applies the fine level's new cut triangles to every level and rewrites the transfer rows
    /// the cut can change. The levels are cut in parallel, and their rows planned in parallel
    /// (a level's plan reads the cut finer model and its own rows only); the plans are written
    /// finest first (a level's held nodes follow the finer level's).
    pub(crate) fn after_cut(&mut self, fine: &EfgModel<T>, range: std::ops::Range<usize>) -> Result<()> {
        let t0 = Instant::now();
        let tris = fine.cut_surface().triangles()[range].to_vec();
        if tris.is_empty() {
            return Ok(());
        }
        // the new triangles indexed by the fine grid's cells, for the transfer rows' visibility
        // questions on every level (looked up with the same grid: a coarse level's cells are
        // other cells), and the table of those cells
        let mut sheet = CutSurface::default();
        sheet.extend(&tris, fine.grid());
        let table = sheet.occupancy(fine.grid());
        let grid = *fine.grid();
        let occupied = |x: glam::DVec3, r: f64| match &table {
            Some(t) => t.any_near(x, r),
            None => sheet.any_within(x, r, &grid),
        };
        let was_dropped: Vec<Vec<bool>> = self.levels.iter().map(|l| l.model.node_dropped.clone()).collect();
        let touched: Vec<Vec<u32>> = self
            .levels
            .par_iter_mut()
            .map(|l| l.model.cut_with_triangles(tris.clone(), &CutSettings::default(), Instant::now()))
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .map(|r| r.touched_nodes)
            .collect();
        let plans: Vec<Plan<T>> = (0..self.levels.len())
            .into_par_iter()
            .map(|k| {
                let finer = if k == 0 { fine } else { &self.levels[k - 1].model };
                plan_level(finer, &self.levels[k], &sheet, &occupied, &grid, &was_dropped[k])
            })
            .collect();
        self.rows_updated = 0;
        for (k, plan) in plans.into_iter().enumerate() {
            let (rows, repacked) = self.commit_level(fine, k, plan)?;
            self.rows_updated += rows;
            self.repacks += usize::from(repacked);
            let level = &mut self.levels[k];
            if !repacked {
                let model = &level.model;
                let diag: Vec<Vec3<T>> =
                    touched[k].par_iter().map(|&n| kernels::node_diagonal(model, n as usize)).collect();
                for (&n, d) in touched[k].iter().zip(diag) {
                    level.kdiag[n as usize] = d;
                }
            }
        }
        self.cut_since_setup = true;
        self.cuts_since_factor += 1;
        self.cut_since_step = true;
        self.setup_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }

    /// Scales every level's stiffness by `factor` (the body's material changed live); the
    /// smoothers and the coarsest factor are set up again at the next step.
    pub(crate) fn scale_stiffness(&mut self, factor: f64) -> Result<()> {
        for level in &mut self.levels {
            level.model.scale_stiffness_where(|_| true, factor)?;
            level.kdiag = kernels::stiffness_diagonal(&level.model);
        }
        self.set_for = None;
        self.fine_weight_for = None; // the fine operator changed too
        self.refactor = true;
        Ok(())
    }

    /// The transfer rows of every level as a full rebuild from the current models would make
    /// them (for tests of the local update).
    #[cfg(test)]
    fn rows_snapshot(&self) -> Vec<Snapshot> {
        let rows = |p: &Packed<T>| -> Vec<Vec<(u32, f64)>> {
            (0..p.nodes.rows())
                .map(|i| p.nodes.row(i).iter().zip(p.weights.row(i)).map(|(&n, w)| (n, w.to_f64())).collect())
                .collect()
        };
        self.levels.iter().map(|l| (rows(&l.prol), rows(&l.restr), l.model.fixed.clone(), l.kdiag_f64())).collect()
    }

    /// Smoother weights and the coarsest factor for `A = cm M + ck K`: the weights whenever the
    /// operator changed (a new time step, a cut), the factor when the time step changed or when
    /// [`Multigrid::begin_step`] asked for it.
    fn setup(&mut self, fine_op: &Operator<'_, T>, fine_dinv: &[Vec3<T>], slots: &mut [Vec3<T>]) -> Result<()> {
        let (cm, ck) = (fine_op.cm, fine_op.ck);
        let key = (cm.to_f64(), ck.to_f64());
        if self.set_for == Some(key) {
            if self.cut_since_setup {
                // a cut within a stroke: the levels' diagonals and the free pieces now, the
                // weights kept (see `begin_step`)
                let t0 = Instant::now();
                for level in &mut self.levels {
                    super::set_preconditioner(&level.model, &level.kdiag, &mut level.dinv, cm, ck);
                }
                self.rigid.setup(fine_op);
                self.cut_since_setup = false;
                self.setup_ms += t0.elapsed().as_secs_f64() * 1e3;
            }
            return Ok(());
        }
        let t0 = Instant::now();
        if !(self.keep_fine_weight && self.fine_weight_for == Some(key)) {
            self.fine_omega =
                T::from_f64(4.0 / (3.0 * lambda_max(fine_op, fine_dinv, slots, &mut self.ax, &mut self.fine_eig)));
            self.fine_weight_for = Some(key);
        }
        self.keep_fine_weight = false;
        let last = self.levels.len() - 1;
        for (k, level) in self.levels.iter_mut().enumerate() {
            super::set_preconditioner(&level.model, &level.kdiag, &mut level.dinv, cm, ck);
            let op = Operator { model: &level.model, rot: None, cm, ck };
            if k < last {
                level.omega = T::from_f64(
                    4.0 / (3.0 * lambda_max(&op, &level.dinv, &mut level.slots, &mut level.ax, &mut level.eig)),
                );
            }
        }
        self.rigid.setup(fine_op);
        if self.factored_for != Some(key) || self.refactor {
            self.factor(cm, ck)?;
            self.factored_for = Some(key);
            self.refactor = false;
            self.cuts_since_factor = 0;
        }
        self.set_for = Some(key);
        self.cut_since_setup = false;
        self.setup_ms += t0.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }

    /// Called by the body before each step's solve: a factor and smoother weights made stale
    /// by cuts are refreshed once the stroke ends (a step with no cut since the last one) or
    /// after [`REFACTOR_EVERY`] cutting frames of one stroke (then the coarse levels' only:
    /// the fine level's weight, the costliest, 20 ms at 80k cells on the CPU even for a GPU
    /// body, waits for the stroke's end). A stale factor is still the exact
    /// inverse of a symmetric positive definite matrix (the coarsest operator before the cut),
    /// so the V-cycle stays a valid preconditioner in between; it only converges more slowly.
    pub(crate) fn begin_step(&mut self) {
        if self.cuts_since_factor > 0 && (!self.cut_since_step || self.cuts_since_factor >= REFACTOR_EVERY) {
            self.refactor = true;
            self.set_for = None;
            self.keep_fine_weight = self.cut_since_step;
        }
        self.cut_since_step = false;
    }

    /// The coarsest level's operator assembled point by point (each point's kernel probed with
    /// the unit displacements of its own nodes: the same forces as the matrix-free product, at
    /// a fraction of the cost of probing the whole level once per column) and factored.
    fn factor(&mut self, cm: T, ck: T) -> Result<()> {
        let last = self.levels.len() - 1;
        let level = &mut self.levels[last];
        let n = level.model.node_count();
        let dofs: Vec<usize> = (0..3 * n).filter(|d| !level.model.fixed[d / 3]).collect();
        let mut index = vec![usize::MAX; 3 * n];
        for (k, &d) in dofs.iter().enumerate() {
            index[d] = k;
        }
        let mut a = DMatrix::<f64>::zeros(dofs.len(), dofs.len());
        for (k, &d) in dofs.iter().enumerate() {
            a[(k, k)] = (cm * level.model.mass[d / 3]).to_f64();
        }
        let model = &level.model;
        let cap = model.point_nodes.capacity();
        let mut e = vec![[T::ZERO; 3]; n];
        let mut out = vec![[T::ZERO; 3]; cap];
        let ckf = ck.to_f64();
        for p in 0..model.point_count() {
            let row = model.point_nodes.row(p);
            for &nc in row {
                for ax in 0..3 {
                    let Some(&c) = index.get(3 * nc as usize + ax).filter(|&&c| c != usize::MAX) else { continue };
                    e[nc as usize][ax] = T::ONE;
                    kernels::point_forces_one(model, p, &e, &mut out);
                    e[nc as usize][ax] = T::ZERO;
                    for (s, &nr) in row.iter().enumerate() {
                        for bx in 0..3 {
                            let r = index[3 * nr as usize + bx];
                            if r != usize::MAX {
                                a[(r, c)] -= ckf * out[s][bx].to_f64();
                            }
                        }
                    }
                }
            }
        }
        // symmetrise the round-off of the probed forces
        let a = (&a + a.transpose()) * 0.5;
        let chol =
            nalgebra::Cholesky::new(a).ok_or(EfgError::NotPositiveDefinite { iteration: 0, curvature: f64::NAN })?;
        self.direct = Some(Direct { dofs, chol });
        self.factor_generation += 1;
        Ok(())
    }

    /// The set-up a device V-cycle needs, done here on the CPU: smoother weights and the
    /// coarsest factor for `A = cm M + ck K` of the fine model `fine` (linear: the fine weight
    /// comes from the unrotated operator, whose largest eigenvalue the rotations barely move;
    /// the 10% margin of [`lambda_max`] covers the rest), refreshed only when the operator
    /// changed, as [`Multigrid::apply`] does. Returns whether anything was set up.
    pub(crate) fn prepare(&mut self, fine: &EfgModel<T>, kdiag: &[Vec3<T>], cm: T, ck: T) -> Result<bool> {
        let op = Operator { model: fine, rot: None, cm, ck };
        if self.set_for == Some((cm.to_f64(), ck.to_f64())) {
            if !self.cut_since_setup {
                return Ok(false);
            }
            self.setup(&op, &[], &mut [])?; // the weights kept: nothing of the fine level read
            return Ok(true);
        }
        let mut dinv = vec![[T::ZERO; 3]; fine.node_count()];
        super::set_preconditioner(fine, kdiag, &mut dinv, cm, ck);
        let mut slots = vec![[T::ZERO; 3]; fine.point_nodes().rows() * fine.point_nodes().capacity()];
        self.setup(&op, &dinv, &mut slots)?;
        Ok(true)
    }

    /// The free pieces' rigid-mode term as the device reads it (see `Rigid::device_data`).
    pub(crate) fn rigid_device_data(&self) -> RigidDeviceData {
        self.rigid.device_data()
    }

    /// The generation of the free pieces' set-up (it moves when the pieces or the mass coefficient change).
    pub(crate) fn rigid_generation(&self) -> u64 {
        self.rigid.generation
    }

    /// The coarsest level's free DOFs (`3 node + axis`) and the inverse of its operator over them,
    /// row-major (what the device's direct solve multiplies by), or `None` before the first
    /// factor. O(dofs^3): called when the factor changed ([`Multigrid::factor_generation`]).
    pub(crate) fn direct_inverse(&self) -> Option<(Vec<u32>, Vec<f32>)> {
        let d = self.direct.as_ref()?;
        let inv = d.chol.inverse();
        let n = d.dofs.len();
        let mut out = Vec::with_capacity(n * n);
        for r in 0..n {
            out.extend((0..n).map(|c| inv[(r, c)] as f32));
        }
        Some((d.dofs.iter().map(|&q| q as u32).collect(), out))
    }

    /// `z = B r`, one V-cycle: the preconditioner CG calls in place of Jacobi's `D^-1 r`.
    pub(crate) fn apply(
        &mut self,
        fine_op: &Operator<'_, T>,
        fine_dinv: &[Vec3<T>],
        r: &[Vec3<T>],
        z: &mut [Vec3<T>],
        slots: &mut [Vec3<T>],
    ) -> Result<()> {
        self.setup(fine_op, fine_dinv, slots)?;
        let sweeps = self.sweeps;
        // pre-smooth from zero, residual
        jacobi(fine_op, fine_dinv, self.fine_omega, r, z, &mut self.ax, slots, sweeps, true);
        residual(fine_op, r, z, &mut self.ax, slots, &mut self.t);
        // corotational: the coarse levels are linear, so the coarse correction is made in each
        // fine node's unrotated frame, Q P A_c^-1 P^T Q^T with Q the nodes' rotations (those of
        // their nearest points): SPD, and under a rigid rotation exactly the rotated operator's
        let rot = fine_op.rot.filter(|_| self.node_point.len() == r.len());
        if let Some(rot) = rot {
            let np = &self.node_point;
            self.t.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, t)| {
                *t = crate::math::mat_t_vec(&rot[np[i] as usize], *t);
            });
        }
        // restrict into level 0
        {
            let l0 = &mut self.levels[0];
            restrict(&l0.restr, &self.t, &mut l0.b);
        }
        self.cycle(0, fine_op.cm, fine_op.ck);
        // prolong and add
        match rot {
            None => prolong_add(&self.levels[0].prol, &self.levels[0].x, &fine_op.model.fixed, z),
            Some(rot) => {
                zero(&mut self.t);
                prolong_add(&self.levels[0].prol, &self.levels[0].x, &fine_op.model.fixed, &mut self.t);
                let np = &self.node_point;
                let t = &self.t;
                z.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, zi)| {
                    let c = crate::math::mat_vec(&rot[np[i] as usize], t[i]);
                    for a in 0..3 {
                        zi[a] += c[a];
                    }
                });
            }
        }
        // post-smooth
        jacobi(fine_op, fine_dinv, self.fine_omega, r, z, &mut self.ax, slots, sweeps, false);
        // the free pieces' rigid modes
        self.rigid.apply(fine_op.model, r, z);
        Ok(())
    }

    fn cycle(&mut self, k: usize, cm: T, ck: T) {
        let last = self.levels.len() - 1;
        if k == last {
            let level = &mut self.levels[k];
            zero(&mut level.x);
            if let Some(d) = &self.direct {
                let rhs =
                    DVector::<f64>::from_iterator(d.dofs.len(), d.dofs.iter().map(|&q| level.b[q / 3][q % 3].to_f64()));
                let sol = d.chol.solve(&rhs);
                for (c, &q) in d.dofs.iter().enumerate() {
                    level.x[q / 3][q % 3] = T::from_f64(sol[c]);
                }
            }
            return;
        }
        let sweeps = self.sweeps;
        {
            let level = &mut self.levels[k];
            let op = Operator { model: &level.model, rot: None, cm, ck };
            jacobi(
                &op,
                &level.dinv,
                level.omega,
                &level.b,
                &mut level.x,
                &mut level.ax,
                &mut level.slots,
                sweeps,
                true,
            );
            residual(&op, &level.b, &level.x, &mut level.ax, &mut level.slots, &mut level.t);
        }
        {
            let (head, tail) = self.levels.split_at_mut(k + 1);
            restrict(&tail[0].restr, &head[k].t, &mut tail[0].b);
        }
        self.cycle(k + 1, cm, ck);
        let (head, tail) = self.levels.split_at_mut(k + 1);
        let level = &mut head[k];
        prolong_add(&tail[0].prol, &tail[0].x, &level.model.fixed, &mut level.x);
        let op = Operator { model: &level.model, rot: None, cm, ck };
        jacobi(&op, &level.dinv, level.omega, &level.b, &mut level.x, &mut level.ax, &mut level.slots, sweeps, false);
    }
}

/// `out[j] = sum_i w_ij t[i]` over the restriction rows.
fn restrict<T: Real>(restr: &Packed<T>, t: &[Vec3<T>], out: &mut [Vec3<T>]) {
    out.par_iter_mut().with_min_len(NODE_GRAIN / 4).enumerate().for_each(|(j, o)| {
        let mut s = [T::ZERO; 3];
        for (&i, &w) in restr.nodes.row(j).iter().zip(restr.weights.row(j)) {
            let ti = t[i as usize];
            for a in 0..3 {
                s[a] += w * ti[a];
            }
        }
        *o = s;
    });
}

/// `z[i] += sum_j w_ij x[j]` over the prolongation rows (fixed finer nodes untouched).
fn prolong_add<T: Real>(prol: &Packed<T>, x: &[Vec3<T>], fixed: &[bool], z: &mut [Vec3<T>]) {
    z.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, zi)| {
        if fixed[i] {
            return;
        }
        for (&j, &w) in prol.nodes.row(i).iter().zip(prol.weights.row(i)) {
            let xj = x[j as usize];
            for a in 0..3 {
                zi[a] += w * xj[a];
            }
        }
    });
}

/// A level's prolongation rows, restriction rows, fixed nodes and stiffness diagonal.
#[cfg(test)]
type Snapshot = (Vec<Vec<(u32, f64)>>, Vec<Vec<(u32, f64)>>, Vec<bool>, Vec<[f64; 3]>);

impl<T: Real> Level<T> {
    /// Re-decides the held coarse nodes named by the rows of the finer nodes held or freed since
    /// the last decision (`finer_fixed`), as a full rebuild would decide them.
    fn held_follow(&mut self, finer: &EfgModel<T>) {
        if self.finer_fixed.len() != finer.fixed.len() {
            self.finer_fixed = vec![false; finer.fixed.len()];
        }
        for i in 0..finer.fixed.len() {
            if finer.fixed[i] != self.finer_fixed[i] {
                for &j in self.prol.nodes.row(i) {
                    self.model.fixed[j as usize] = coarse_held(&self.restr, &finer.fixed, j as usize);
                }
                self.finer_fixed[i] = finer.fixed[i];
            }
        }
    }

    #[cfg(test)]
    fn kdiag_f64(&self) -> Vec<[f64; 3]> {
        self.kdiag.iter().map(|d| cast3::<T, f64>(*d)).collect()
    }

    fn new(model: EfgModel<T>) -> Result<Self> {
        let n = model.node_count();
        let slots = vec![[T::ZERO; 3]; model.point_nodes().rows() * model.point_nodes().capacity()];
        let z = || vec![[T::ZERO; 3]; n];
        Ok(Self {
            prol: Packed::new(&Vec::new(), 0)?,
            reach: Vec::new(),
            row_cap: 0,
            finer_fixed: Vec::new(),
            restr: Packed::new(&Vec::new(), 0)?,
            kdiag: z(),
            dinv: z(),
            omega: T::ONE,
            eig: Vec::new(),
            slots,
            b: z(),
            x: z(),
            ax: z(),
            t: z(),
            model,
        })
    }
}

#[cfg(test)]
mod tests {
    use glam::DVec3;

    use super::*;
    use crate::cut::{Blade, Pose};
    use crate::model::{BuildSettings, Material};

    /// Invariant: the local update of the transfer rows after a cut (only the finer nodes whose
    /// rows the cut can reach) leaves every level exactly as a full rebuild from the cut models
    /// would: the same rows, weights, held coarse nodes and stiffness diagonals, bit for bit (the
    /// same functions on the same inputs; any difference means the local region missed a row),
    /// also where the cut dropped nodes and a grasp held more since the last cut (the coarse
    /// nodes their rows name are held as a rebuild would hold them).
    #[test]
    fn local_transfer_update_equals_a_full_rebuild() {
        let shape = Shape::Cuboid { min: [0.0, 0.0, 0.0], max: [0.4, 0.1, 0.1] };
        let mut model = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
        model.fix_nodes_where(|p| p[0] < 1e-9);
        let mut mg = Multigrid::new(&model, &shape, 100).unwrap();
        assert!(mg.levels.len() >= 2, "two coarse levels at least");
        // three strokes: a partial one, one crossing it, and one severing the bar's end
        let strokes = [
            (DVec3::new(0.13, 0.0, -0.1), DVec3::new(0.13, 0.0, 0.2), 0.12, 0.05),
            (DVec3::new(0.1, 0.0, 0.05), DVec3::new(0.3, 0.0, 0.05), 0.12, 0.03),
            (DVec3::new(0.31, 0.0, -0.1), DVec3::new(0.31, 0.0, 0.2), 0.12, -0.02),
        ];
        // the first two cut at rest (one swept quad a stroke: two triangles, which every row's
        // lookup of the new triangles lists whatever its grid); the last as a body cut where it
        // is (here at rest) is: the blade's edge sampled along the body, hundreds of small
        // triangles a frame, found by their cells (a lookup on a coarse level's grid missed them)
        for (s, (a, b, y0, y1)) in strokes.into_iter().enumerate() {
            let blade = Blade::straight(a, b).unwrap();
            let from = Pose::from_translation(DVec3::new(0.0, y0, 0.0));
            let to = Pose::from_translation(DVec3::new(0.0, y1, 0.0));
            let report = if s < 2 {
                model.cut(&blade, &from, &to, &CutSettings::default()).unwrap()
            } else {
                let u = vec![[0.0; 3]; model.node_count()];
                let mut edge = crate::cut::RestEdge::default();
                model.cut_deformed(&blade, &from, &to, &CutSettings::default(), &u, &mut edge).unwrap()
            };
            assert!(report.triangles_added > 0);
            println!("stroke {s}: {} triangles, {} nodes dropped", report.triangles_added, report.dropped_nodes.len());
            // as the body does: the nodes the cut dropped are held before the levels follow,
            // and (before the second stroke) a grasp holds the bar's free end
            for &n in &report.dropped_nodes {
                model.fixed[n as usize] = true;
            }
            if s == 1 {
                for n in 0..model.node_count() {
                    if model.node_rest[n][0] > 0.37 {
                        model.fixed[n] = true;
                    }
                }
            }
            mg.after_cut(&model, report.triangle_range.clone()).unwrap();
            assert!(mg.rows_updated > 0, "the cut rewrote some rows");
            let local = mg.rows_snapshot();
            for k in 0..mg.levels.len() {
                mg.rebuild_level(&model, k).unwrap();
            }
            let full = mg.rows_snapshot();
            for (k, (l, f)) in local.iter().zip(&full).enumerate() {
                assert!(l.0 == f.0, "level {k}: prolongation rows differ");
                assert!(l.1 == f.1, "level {k}: restriction rows differ");
                assert!(l.2 == f.2, "level {k}: held nodes differ");
                assert!(l.3 == f.3, "level {k}: stiffness diagonals differ");
            }
        }
    }
}
