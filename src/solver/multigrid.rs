//! Geometric multigrid preconditioner for the implicit step's CG (a first, CPU-only version).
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
//! (nalgebra). Cuts are applied to every level with the fine level's new rest-frame triangles,
//! and the transfer rows and the coarsest factor are rebuilt.
//!
//! What is not here yet (see the issue notes): the GPU V-cycle, corotated coarse operators
//! (the coarse levels are linear; the fine smoother sees the rotations), transfer rows updated
//! for the cut's neighbourhood only.

use std::time::Instant;

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::{NODE_GRAIN, Operator, kernels};
use crate::cut::CutSettings;
use crate::error::{EfgError, Result};
use crate::math::{Real, Vec3, cast3};
use crate::model::{EfgModel, Shape};
use crate::rows::PaddedRows;

/// Power iterations for `lambda_max(D^-1 A)`.
const POWER_ITERATIONS: usize = 12;

/// Per node: the other level's nodes and weights (a transfer row).
type Rows<T> = Vec<Vec<(u32, T)>>;

/// Transfer rows packed as the paper's padded rows (one allocation, a row-length array): what a
/// GPU version uploads, and contiguous for the CPU's gathers.
struct Packed<T: Real> {
    nodes: PaddedRows<u32>,
    weights: PaddedRows<T>,
}

impl<T: Real> Packed<T> {
    /// Packs `rows`, the capacity being the longest row.
    fn new(rows: &Rows<T>) -> Result<Self> {
        let cap = rows.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let n = rows.len().max(1);
        let mut nodes = PaddedRows::new(n, cap, 64, u32::MAX)?;
        let mut weights = PaddedRows::new(n, cap, 64, T::ZERO)?;
        for (i, row) in rows.iter().enumerate() {
            let (a, b): (Vec<u32>, Vec<T>) = row.iter().copied().unzip();
            nodes.set_row(i, &a)?;
            weights.set_row(i, &b)?;
        }
        Ok(Self { nodes, weights })
    }
}

/// One coarse level.
struct Level<T: Real> {
    model: EfgModel<T>,
    /// Per node of the next finer level: this level's nodes and weights.
    prol: Packed<T>,
    /// Per node of this level: the finer nodes and weights (`prol` transposed).
    restr: Packed<T>,
    kdiag: Vec<Vec3<T>>,
    dinv: Vec<Vec3<T>>,
    omega: T,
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
    levels: Vec<Level<T>>,
    direct: Option<Direct>,
    /// Damped-Jacobi sweeps before and after each coarse correction.
    sweeps: usize,
    /// The `(cm, ck)` the smoothers and the factor are set up for.
    set_for: Option<(f64, f64)>,
    fine_omega: T,
    /// Fine-level scratch: `A z`, residual.
    ax: Vec<Vec3<T>>,
    t: Vec<Vec3<T>>,
    /// Time spent setting up (ms), last setup.
    pub(crate) setup_ms: f64,
}

fn zero<T: Real>(v: &mut [Vec3<T>]) {
    v.par_iter_mut().with_min_len(NODE_GRAIN).for_each(|x| *x = [T::ZERO; 3]);
}

/// `lambda_max(D^-1 A)` by power iteration from a fixed, non-smooth start.
fn lambda_max<T: Real>(op: &Operator<'_, T>, dinv: &[Vec3<T>], slots: &mut [Vec3<T>], ax: &mut [Vec3<T>]) -> f64 {
    let n = dinv.len();
    let mut x: Vec<Vec3<T>> = (0..n)
        .map(|i| {
            let s = |k: usize| T::from_f64(1.0 + 0.5 * (((i * 7 + k * 3) % 11) as f64 / 11.0));
            [s(0), s(1), s(2)]
        })
        .collect();
    let mut lambda = 1.0;
    for _ in 0..POWER_ITERATIONS {
        op.apply(&x, slots, ax);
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

/// The transfer rows between a finer model and a coarser one: per finer node, the coarse
/// shape functions at its rest position (visible nodes only), and the transpose.
fn transfer<T: Real>(fine: &EfgModel<T>, coarse: &EfgModel<T>) -> (Rows<T>, Rows<T>) {
    let prol: Rows<T> = (0..fine.node_count())
        .into_par_iter()
        .map(|i| {
            if fine.fixed[i] {
                return Vec::new();
            }
            let x = cast3::<T, f64>(fine.node_rest[i]);
            match coarse.shape_at(x) {
                Ok(rows) => rows.into_iter().map(|(n, phi, _)| (n, phi)).collect(),
                Err(_) => Vec::new(),
            }
        })
        .collect();
    let mut restr = vec![Vec::new(); coarse.node_count()];
    for (i, row) in prol.iter().enumerate() {
        for &(j, w) in row {
            restr[j as usize].push((i as u32, w));
        }
    }
    (prol, restr)
}

/// Coarse nodes held fixed: those whose finer nodes (by restriction weight) are mostly fixed.
fn coarse_fixed<T: Real>(coarse: &mut EfgModel<T>, restr: &[Vec<(u32, T)>], all: &[Vec<(u32, T)>]) {
    for j in 0..coarse.node_count() {
        // `restr` skips fixed finer nodes; `all` has every finer node's weight
        let free: f64 = restr[j].iter().map(|&(_, w)| w.to_f64().abs()).sum();
        let total: f64 = all[j].iter().map(|&(_, w)| w.to_f64().abs()).sum();
        let held = total > 0.0 && (total - free) / total > 0.5;
        coarse.fixed[j] = held;
        coarse.prescribed[j] = [T::ZERO; 3];
    }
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
            sweeps: 1,
            set_for: None,
            fine_omega: T::ONE,
            ax: vec![[T::ZERO; 3]; fine.node_count()],
            t: vec![[T::ZERO; 3]; fine.node_count()],
            setup_ms: 0.0,
        };
        mg.rebuild_transfers(fine)?;
        mg.setup_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(mg)
    }

    /// Node counts of the coarse levels, finest first.
    pub(crate) fn level_nodes(&self) -> Vec<usize> {
        self.levels.iter().map(|l| l.model.node_count()).collect()
    }

    /// Transfer rows and coarse fixed nodes from the current models (after a build or a cut).
    fn rebuild_transfers(&mut self, fine: &EfgModel<T>) -> Result<()> {
        for k in 0..self.levels.len() {
            let (head, tail) = self.levels.split_at_mut(k);
            let finer = head.last().map(|l| &l.model).unwrap_or(fine);
            let level = &mut tail[0];
            let (prol, restr) = transfer(finer, &level.model);
            // every finer node's weights, fixed ones too, to decide which coarse nodes are held
            let mut all = vec![Vec::new(); level.model.node_count()];
            for i in 0..finer.node_count() {
                let x = cast3::<T, f64>(finer.node_rest[i]);
                if let Ok(rows) = level.model.shape_at(x) {
                    for (j, w, _) in rows {
                        all[j as usize].push((i as u32, w));
                    }
                }
            }
            coarse_fixed(&mut level.model, &restr, &all);
            level.prol = Packed::new(&prol)?;
            level.restr = Packed::new(&restr)?;
            level.kdiag = kernels::stiffness_diagonal(&level.model);
        }
        self.set_for = None;
        Ok(())
    }

    /// Applies the fine level's new cut triangles to every level and rebuilds the transfers.
    pub(crate) fn after_cut(&mut self, fine: &EfgModel<T>, range: std::ops::Range<usize>) -> Result<()> {
        let t0 = Instant::now();
        let tris = fine.cut_surface().triangles()[range].to_vec();
        if tris.is_empty() {
            return Ok(());
        }
        for level in &mut self.levels {
            level.model.cut_with_triangles(tris.clone(), &CutSettings::default(), Instant::now())?;
        }
        self.rebuild_transfers(fine)?;
        self.setup_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(())
    }

    /// Smoother weights and the coarsest factor for `A = cm M + ck K`.
    fn setup(&mut self, fine_op: &Operator<'_, T>, fine_dinv: &[Vec3<T>], slots: &mut [Vec3<T>]) -> Result<()> {
        let (cm, ck) = (fine_op.cm, fine_op.ck);
        let key = (cm.to_f64(), ck.to_f64());
        if self.set_for == Some(key) {
            return Ok(());
        }
        let t0 = Instant::now();
        self.fine_omega = T::from_f64(4.0 / (3.0 * lambda_max(fine_op, fine_dinv, slots, &mut self.ax)));
        let last = self.levels.len() - 1;
        for (k, level) in self.levels.iter_mut().enumerate() {
            super::set_preconditioner(&level.model, &level.kdiag, &mut level.dinv, cm, ck);
            let op = Operator { model: &level.model, rot: None, cm, ck };
            if k < last {
                level.omega = T::from_f64(4.0 / (3.0 * lambda_max(&op, &level.dinv, &mut level.slots, &mut level.ax)));
            }
        }
        // the coarsest level, assembled column by column and factored
        let level = &mut self.levels[last];
        let n = level.model.node_count();
        let dofs: Vec<usize> = (0..3 * n).filter(|d| !level.model.fixed[d / 3]).collect();
        let mut a = DMatrix::<f64>::zeros(dofs.len(), dofs.len());
        let op = Operator { model: &level.model, rot: None, cm, ck };
        let mut e = vec![[T::ZERO; 3]; n];
        for (c, &d) in dofs.iter().enumerate() {
            e[d / 3][d % 3] = T::ONE;
            op.apply(&e, &mut level.slots, &mut level.ax);
            e[d / 3][d % 3] = T::ZERO;
            for (r, &dr) in dofs.iter().enumerate() {
                a[(r, c)] = level.ax[dr / 3][dr % 3].to_f64();
            }
        }
        // symmetrise the round-off of the column products
        let a = (&a + a.transpose()) * 0.5;
        let chol =
            nalgebra::Cholesky::new(a).ok_or(EfgError::NotPositiveDefinite { iteration: 0, curvature: f64::NAN })?;
        self.direct = Some(Direct { dofs, chol });
        self.set_for = Some(key);
        self.setup_ms += t0.elapsed().as_secs_f64() * 1e3;
        Ok(())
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
        // restrict into level 0
        {
            let l0 = &mut self.levels[0];
            restrict(&l0.restr, &self.t, &mut l0.b);
        }
        self.cycle(0, fine_op.cm, fine_op.ck);
        // prolong and add
        prolong_add(&self.levels[0].prol, &self.levels[0].x, &fine_op.model.fixed, z);
        // post-smooth
        jacobi(fine_op, fine_dinv, self.fine_omega, r, z, &mut self.ax, slots, sweeps, false);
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

impl<T: Real> Level<T> {
    fn new(model: EfgModel<T>) -> Result<Self> {
        let n = model.node_count();
        let slots = vec![[T::ZERO; 3]; model.point_nodes().rows() * model.point_nodes().capacity()];
        let z = || vec![[T::ZERO; 3]; n];
        Ok(Self {
            prol: Packed::new(&Vec::new())?,
            restr: Packed::new(&Vec::new())?,
            kdiag: z(),
            dinv: z(),
            omega: T::ONE,
            slots,
            b: z(),
            x: z(),
            ax: z(),
            t: z(),
            model,
        })
    }
}
