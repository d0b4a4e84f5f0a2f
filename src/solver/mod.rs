//! The CPU step: implicit (backward Euler) dynamics solved matrix-free by Jacobi-preconditioned
//! conjugate gradient, a static solve, and the explicit integrator kept only as the baseline the
//! stability tests show failing.
//!
//! The implicit step solves, for the velocity change `dv`,
//! `(M (1 + dt alpha) + (dt^2 + dt beta) K) dv = dt (f_el(u0) + f_ext - C v0) - dt^2 K v0`,
//! then `v = v0 + dv`, `u = u0 + dt v`. This is the paper's eq. 3-4 with Rayleigh damping
//! `C = alpha M + beta K`, plus the `-dt^2 K v0` term that the paper's eq. 3 drops: with it the
//! step is exactly backward Euler for a linear model, whose energy never grows for any `dt`
//! (without it the scheme is a symplectic-Euler variant that neither dissipates nor is
//! guaranteed monotone).

pub(crate) mod kernels;
pub(crate) mod multigrid;
mod resolution;

use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

use crate::cut::{Blade, CutReport, CutSettings, Pose};
use crate::error::{EfgError, Result};
use crate::math::{Mat3, Real, Vec3, cast33, identity};
use crate::model::EfgModel;
use kernels::NODE_GRAIN;
pub use resolution::{
    AccuracyEstimate, BudgetEstimate, cell_size_for_accuracy, cell_size_for_budget, cells_for_budget, static_compliance,
};

/// Entries per partial sum of a dot product: fixed, so the sum is the same on any thread count.
const DOT_CHUNK: usize = 2048;

/// Which elasticity model the step uses.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ElasticModel {
    /// Linear elasticity (the paper's model): exact for small displacements, spurious strain
    /// `1 - cos(theta)` under a rigid rotation theta.
    #[default]
    Linear,
    /// Corotational: a rotation per integration point from the polar decomposition of the
    /// deformation gradient, updated at the start of every step; no internal force under rigid
    /// rotation.
    Corotational,
}

/// What preconditions the step's CG.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Preconditioner {
    /// The diagonal: one vector product an iteration, iterations growing as `1/h` and with the
    /// stiffness.
    Jacobi,
    /// The geometric multigrid V-cycle (on the CPU, and on the device for the GPU backend, set
    /// up on the CPU): iterations independent of the resolution and
    /// of the stiffness, each costing about four Jacobi iterations (see the `multigrid` module
    /// docs). A body too small for a coarse level refuses it with an error.
    Multigrid,
    /// Jacobi while it converges cheaply; when the steps need more than
    /// [`AUTO_MULTIGRID_ITERATIONS`] iterations (median of 8), multigrid is built and measured
    /// against Jacobi over the next steps, and the faster one kept. The verdict is revisited
    /// when the kept one's last 8 steps have each become twice as slow as when it was chosen (the scene
    /// changed: a cut severed the body, forceps lift a piece): the other is measured again in
    /// the same way and the faster kept. A cap below that count
    /// keeps Jacobi. [`EfgBody::preconditioner_in_use`] says which runs. The choice depends
    /// on measured times, so two runs can choose differently (their trajectories then agree
    /// to the tolerance, not bit for bit): pin `Jacobi` or `Multigrid` for reproducible runs.
    #[default]
    Auto,
}

/// The median Jacobi iteration count above which [`Preconditioner::Auto`] tries multigrid: a
/// V-cycle costs about four Jacobi iterations and multigrid converges in 8-13 where Jacobi needs
/// 14-280 (`examples/multigrid_benchmark`), so below ~48 Jacobi is the faster one.
pub const AUTO_MULTIGRID_ITERATIONS: usize = 48;

/// Settings of the step and of its CG solve.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverSettings {
    /// CG iteration cap: a safety net (the stopping rule is `relative_tolerance`).
    pub max_iterations: usize,
    /// Stop when `|r| / |b|` falls below this (the paper's threshold 1).
    pub relative_tolerance: f64,
    /// Stop when `p^T A p`, relative to its first value, falls below this (the paper's
    /// threshold 2); 0 disables it.
    pub curvature_tolerance: f64,
    /// Elasticity model.
    pub elastic_model: ElasticModel,
    /// Worker threads; 0 means one per core.
    pub threads: usize,
    /// After each (possibly capped) CG solve, shift every connected piece that has no fixed node
    /// by the uniform velocity change that makes its momentum change exact: on a free piece the
    /// rows of K sum to zero, so the exact solution satisfies `(1 + dt alpha) sum m dv = sum b`,
    /// and a capped CG does not. Without it, a body whose contact nodes are projected every
    /// step (resting on a table) loses a large share of gravity's impulse each step under a low
    /// iteration cap (measured: docs/DESIGN_NOTES.md, "Exact momentum per free piece"). CPU
    /// only: the GPU backend ignores it. Off by default in the core; on in the Bevy plugin.
    pub exact_momentum: bool,
    /// The CG's preconditioner (CPU; the GPU backend runs Jacobi).
    pub preconditioner: Preconditioner,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            max_iterations: 200,
            relative_tolerance: 1e-3,
            curvature_tolerance: 0.0,
            elastic_model: ElasticModel::Linear,
            threads: 0,
            exact_momentum: false,
            preconditioner: Preconditioner::Auto,
        }
    }
}

impl SolverSettings {
    /// Sets the iteration cap.
    #[must_use]
    pub fn max_iterations(mut self, n: usize) -> Self {
        self.max_iterations = n;
        self
    }

    /// Sets the relative residual tolerance.
    #[must_use]
    pub fn relative_tolerance(mut self, tol: f64) -> Self {
        self.relative_tolerance = tol;
        self
    }

    /// Sets the elasticity model.
    #[must_use]
    pub fn elastic_model(mut self, m: ElasticModel) -> Self {
        self.elastic_model = m;
        self
    }

    /// Makes each free piece's momentum change exact after a capped solve (see
    /// [`SolverSettings::exact_momentum`]).
    #[must_use]
    pub fn exact_momentum(mut self, on: bool) -> Self {
        self.exact_momentum = on;
        self
    }

    /// Sets the preconditioner.
    #[must_use]
    pub fn preconditioner(mut self, p: Preconditioner) -> Self {
        self.preconditioner = p;
        self
    }

    /// Sets the thread count (0: one per core).
    #[must_use]
    pub fn threads(mut self, n: usize) -> Self {
        self.threads = n;
        self
    }

    fn validate(&self) -> Result<()> {
        if self.max_iterations == 0 {
            return Err(EfgError::InvalidSetting("max_iterations must be > 0".into()));
        }
        if !(self.relative_tolerance.is_finite() && self.relative_tolerance >= 0.0) {
            return Err(EfgError::InvalidSetting(format!("relative tolerance {}", self.relative_tolerance)));
        }
        if !(self.curvature_tolerance.is_finite() && self.curvature_tolerance >= 0.0) {
            return Err(EfgError::InvalidSetting(format!("curvature tolerance {}", self.curvature_tolerance)));
        }
        Ok(())
    }
}

/// What one step (or static solve) did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepStats {
    /// CG iterations run.
    pub iterations: usize,
    /// Final `|r| / |b|` (0 when `b = 0`).
    pub relative_residual: f64,
    /// Sum over nodes of the final residual (free nodes): bounds the momentum error.
    pub residual_sum: [f64; 3],
    /// Whether a tolerance was met before the cap.
    pub converged: bool,
    /// Rotations, right-hand side (ms).
    pub rhs_ms: f64,
    /// The CG solve (ms).
    pub solve_ms: f64,
    /// State update (ms).
    pub update_ms: f64,
    /// The whole step (ms).
    pub total_ms: f64,
}

/// Kinetic, elastic and gravitational energy of the state.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Energy {
    /// `1/2 v^T M v`.
    pub kinetic: f64,
    /// Elastic energy, hourglass penalty included.
    pub elastic: f64,
    /// `-sum m_I g . u_I` (zero at rest position).
    pub gravitational: f64,
}

impl Energy {
    /// Sum of all three.
    pub fn total(&self) -> f64 {
        self.kinetic + self.elastic + self.gravitational
    }
}

/// A simulated EFG body on the CPU: the model, its state (displacements and velocities of the
/// nodes) and the solver's work space. `T` is `f32` or `f64`.
pub struct EfgBody<T: Real> {
    model: EfgModel<T>,
    settings: SolverSettings,
    pool: Arc<rayon::ThreadPool>,
    u: Vec<Vec3<T>>,
    v: Vec<Vec3<T>>,
    external: Vec<Vec3<T>>,
    gravity: Vec3<T>,
    rot: Vec<Mat3<T>>,
    kdiag: Vec<Vec3<T>>,
    slots: Vec<Vec3<T>>,
    work: Work<T>,
    /// Connected piece of each node, for [`SolverSettings::exact_momentum`] (empty: stale).
    piece_of: Vec<u32>,
    /// The multigrid preconditioner, when enabled ([`EfgBody::enable_multigrid`]).
    mg: Option<multigrid::Multigrid<T>>,
    /// [`Preconditioner::Auto`]'s measurements and verdict.
    auto: AutoChoice,
}

/// Steps a verdict of [`Preconditioner::Auto`] stands at least before it may be revisited.
const AUTO_REVISIT_AFTER: usize = 60;
/// How much slower than when it was chosen (median of 8 steps) the kept preconditioner must
/// become for [`Preconditioner::Auto`] to try the other one again.
const AUTO_REVISIT_SLOWDOWN: f64 = 2.0;

/// What [`Preconditioner::Auto`] has measured, and its decisions: the same on the CPU body and
/// the GPU solver (`gpu::GpuSolver`), which each act on them.
#[derive(Default)]
pub(crate) struct AutoChoice {
    /// The last steps on Jacobi: (iterations, ms).
    jacobi: Vec<(f64, f64)>,
    jacobi_ms: f64,
    jacobi_its: f64,
    /// ms of the steps since multigrid was turned on for the trial.
    trial: Vec<f64>,
    settled: bool,
    /// After a verdict: the kept preconditioner's median ms a step when it was chosen.
    kept_ms: f64,
    /// After a verdict: the kept preconditioner's last steps (ms).
    recent: Vec<f64>,
    /// Steps since the last verdict.
    since_verdict: usize,
    /// A verdict being revisited: the incumbent's median ms a step (measured in the 8 steps
    /// before), whether the incumbent is multigrid, and the challenger's steps so far (ms).
    revisit: Option<(f64, bool, Vec<f64>)>,
    /// Multigrid could not be built: never tried again.
    refused: bool,
    /// Verdicts revisited so far.
    pub(crate) revisits: usize,
    pub(crate) note: Option<String>,
}

/// What [`AutoChoice::observe`] asks the caller to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum AutoAction {
    /// Go on as it is.
    Keep,
    /// Build multigrid and run it from the next step (report a failure with
    /// [`AutoChoice::refused`]).
    TryMultigrid,
    /// The trial lost: back to Jacobi.
    BackToJacobi,
}

/// Steps of [`AutoChoice`]'s windows (the medians of 8 steps; a trial adds 2 for its set-up).
const AUTO_WINDOW: usize = 8;

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

impl AutoChoice {
    /// After a step that took `ms` and `iterations`, with multigrid on or not: Jacobi is watched
    /// until the median of its last 8 steps exceeds [`AUTO_MULTIGRID_ITERATIONS`], then
    /// multigrid is tried for 10 steps (the first two carry its set-up) and the faster kept.
    /// A verdict is not for good: when every one of the kept preconditioner's last 8 steps has
    /// become [`AUTO_REVISIT_SLOWDOWN`] times slower than its median when it was chosen (the scene changed: a cut
    /// severed the body, a grasp lifts a piece), at least [`AUTO_REVISIT_AFTER`] steps after
    /// the verdict, the other one is tried again the same way against the kept one's last 8
    /// steps, and the faster kept.
    pub(crate) fn observe(&mut self, multigrid_on: bool, iterations: usize, ms: f64) -> AutoAction {
        if self.settled {
            return self.watch(multigrid_on, ms);
        }
        if !multigrid_on {
            self.jacobi.push((iterations as f64, ms));
            if self.jacobi.len() > AUTO_WINDOW {
                self.jacobi.remove(0);
            }
            let its: Vec<f64> = self.jacobi.iter().map(|j| j.0).collect();
            if its.len() < AUTO_WINDOW || median(&its) <= AUTO_MULTIGRID_ITERATIONS as f64 {
                return AutoAction::Keep;
            }
            let times: Vec<f64> = self.jacobi.iter().map(|j| j.1).collect();
            self.jacobi_ms = median(&times);
            self.jacobi_its = median(&its);
            self.trial.clear();
            return AutoAction::TryMultigrid;
        }
        self.trial.push(ms);
        if self.trial.len() < AUTO_WINDOW + 2 {
            return AutoAction::Keep;
        }
        let mg_ms = median(&self.trial[2..]);
        if mg_ms < self.jacobi_ms {
            self.note = Some(format!(
                "multigrid: {mg_ms:.1} ms a step against Jacobi's {:.1} ms at {:.0} iterations",
                self.jacobi_ms, self.jacobi_its
            ));
            self.verdict(mg_ms);
            AutoAction::Keep
        } else {
            self.note = Some(format!(
                "Jacobi kept ({:.0} iterations, {:.1} ms a step): multigrid took {mg_ms:.1} ms",
                self.jacobi_its, self.jacobi_ms
            ));
            self.verdict(self.jacobi_ms);
            AutoAction::BackToJacobi
        }
    }

    fn verdict(&mut self, kept_ms: f64) {
        self.settled = true;
        self.kept_ms = kept_ms;
        self.recent.clear();
        self.since_verdict = 0;
    }

    /// After a verdict: watches the kept preconditioner's steps, and runs a revisit (see
    /// [`AutoChoice::observe`]).
    fn watch(&mut self, multigrid_on: bool, ms: f64) -> AutoAction {
        let name = |mg: bool| if mg { "multigrid" } else { "Jacobi" };
        let switch = |to_mg: bool| if to_mg { AutoAction::TryMultigrid } else { AutoAction::BackToJacobi };
        if let Some((incumbent_ms, incumbent_mg, steps)) = self.revisit.as_mut() {
            steps.push(ms);
            if steps.len() < AUTO_WINDOW + 2 {
                return AutoAction::Keep;
            }
            let (incumbent_ms, incumbent_mg) = (*incumbent_ms, *incumbent_mg);
            let challenger_ms = median(&steps[2..]);
            self.revisit = None;
            self.revisits += 1;
            let (kept, kept_ms, other_ms) = if challenger_ms < incumbent_ms {
                (!incumbent_mg, challenger_ms, incumbent_ms)
            } else {
                (incumbent_mg, incumbent_ms, challenger_ms)
            };
            self.note = Some(format!(
                "{}: {kept_ms:.1} ms a step against {}'s {other_ms:.1} ms (revisited {} time(s) as the scene changed)",
                name(kept),
                name(!kept),
                self.revisits
            ));
            self.verdict(kept_ms);
            return if kept == multigrid_on { AutoAction::Keep } else { switch(kept) };
        }
        self.since_verdict += 1;
        self.recent.push(ms);
        if self.recent.len() > AUTO_WINDOW {
            self.recent.remove(0);
        }
        if self.since_verdict < AUTO_REVISIT_AFTER || self.recent.len() < AUTO_WINDOW || (self.refused && !multigrid_on)
        {
            return AutoAction::Keep;
        }
        // every one of the last 8 steps slow, not a few (a cutting frame's steps are slower for
        // a frame or two: that is no reason to measure again)
        let fastest = self.recent.iter().copied().fold(f64::INFINITY, f64::min);
        if fastest <= AUTO_REVISIT_SLOWDOWN * self.kept_ms {
            return AutoAction::Keep;
        }
        self.revisit = Some((median(&self.recent), multigrid_on, Vec::new()));
        switch(!multigrid_on)
    }

    /// Multigrid could not be built for the trial: Jacobi stays, for good.
    pub(crate) fn refused(&mut self, e: &EfgError) {
        self.settled = true;
        self.refused = true;
        self.revisit = None;
        self.note = Some(format!("Jacobi kept: no multigrid for this body ({e})"));
    }
}

/// Which preconditioner a body's steps run now ([`EfgBody::preconditioner_in_use`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PreconditionerInUse {
    /// The diagonal.
    Jacobi,
    /// The multigrid V-cycle.
    Multigrid,
}

/// The multigrid's levels and its last cut update ([`EfgBody::multigrid_stats`]).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MultigridStats {
    /// Node counts of the coarse levels, finest first.
    pub levels: Vec<usize>,
    /// The last set-up or cut update (ms), with the set-up of the steps since.
    pub setup_ms: f64,
    /// Transfer rows the last cut rewrote (all levels).
    pub rows_updated: usize,
    /// Times a cut found restriction rows longer than their capacity and repacked a level.
    pub repacks: usize,
}

#[derive(Default)]
struct Work<T> {
    b: Vec<Vec3<T>>,
    x: Vec<Vec3<T>>,
    r: Vec<Vec3<T>>,
    z: Vec<Vec3<T>>,
    p: Vec<Vec3<T>>,
    ap: Vec<Vec3<T>>,
    tmp: Vec<Vec3<T>>,
    dinv: Vec<Vec3<T>>,
    /// When recording ([`EfgBody::record_cg_energy`]): the CG energy after each iteration.
    energy: Option<Vec<f64>>,
}

/// The operator `A p = cm M p + ck K p` (fixed rows left as they are for the caller to filter).
pub(crate) struct Operator<'a, T: Real> {
    model: &'a EfgModel<T>,
    rot: Option<&'a [Mat3<T>]>,
    cm: T,
    ck: T,
}

impl<T: Real> Operator<'_, T> {
    fn apply(&self, p: &[Vec3<T>], slots: &mut [Vec3<T>], out: &mut [Vec3<T>]) {
        kernels::point_forces(self.model, self.rot, p, false, slots);
        kernels::gather(self.model, slots, out);
        let (cm, ck) = (self.cm, self.ck);
        let mass = &self.model.mass;
        let fixed = &self.model.fixed;
        out.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, o)| {
            if fixed[i] {
                *o = [T::ZERO; 3];
            } else {
                let m = cm * mass[i];
                for a in 0..3 {
                    o[a] = m * p[i][a] - ck * o[a];
                }
            }
        });
    }
}

fn dot<T: Real>(a: &[Vec3<T>], b: &[Vec3<T>]) -> T {
    let parts: Vec<T> = a
        .par_chunks(DOT_CHUNK)
        .zip(b.par_chunks(DOT_CHUNK))
        .map(|(x, y)| {
            let mut s = T::ZERO;
            for (xi, yi) in x.iter().zip(y) {
                s += xi[0] * yi[0] + xi[1] * yi[1] + xi[2] * yi[2];
            }
            s
        })
        .collect();
    parts.into_iter().fold(T::ZERO, |acc, v| acc + v)
}

/// `(a . b, a . a)` in one pass, summed over the same fixed chunks as [`dot`] (so each equals
/// what `dot` gives, bit for bit).
fn dot_and_norm<T: Real>(a: &[Vec3<T>], b: &[Vec3<T>]) -> (T, T) {
    let parts: Vec<(T, T)> = a
        .par_chunks(DOT_CHUNK)
        .zip(b.par_chunks(DOT_CHUNK))
        .map(|(x, y)| {
            let (mut s, mut n) = (T::ZERO, T::ZERO);
            for (xi, yi) in x.iter().zip(y) {
                s += xi[0] * yi[0] + xi[1] * yi[1] + xi[2] * yi[2];
                n += xi[0] * xi[0] + xi[1] * xi[1] + xi[2] * xi[2];
            }
            (s, n)
        })
        .collect();
    parts.into_iter().fold((T::ZERO, T::ZERO), |(s, n), (a, b)| (s + a, n + b))
}

fn set_preconditioner<T: Real>(model: &EfgModel<T>, kd: &[Vec3<T>], dinv: &mut [Vec3<T>], cm: T, ck: T) {
    dinv.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, d)| {
        if model.fixed[i] {
            *d = [T::ZERO; 3];
        } else {
            for a in 0..3 {
                d[a] = T::ONE / (cm * model.mass[i] + ck * kd[i][a]);
            }
        }
    });
}

fn finite<T: Real>(v: &[Vec3<T>]) -> bool {
    v.par_iter().all(|x| x[0].is_finite() && x[1].is_finite() && x[2].is_finite())
}

/// Appends the CG energy `1/2 x^T A x - b^T x` of the iterate, as `-1/2 x^T (b + r)` (with
/// `A x = b - r` on the free DOFs; exact where the fixed DOFs of `x` are zero, a step without
/// prescribed motion), when recording.
fn record_energy<T: Real>(w: &mut Work<T>) {
    if w.energy.is_none() {
        return;
    }
    let f = -0.5 * (dot(&w.x, &w.b).to_f64() + dot(&w.x, &w.r).to_f64());
    if let Some(e) = w.energy.as_mut() {
        e.push(f);
    }
}

struct CgResult {
    iterations: usize,
    relative_residual: f64,
    converged: bool,
}

/// Jacobi-preconditioned CG on the free DOFs for `A x = b`, from the initial `x` (fixed DOFs of
/// `x` hold their prescribed values and never change).
fn pcg<T: Real>(
    op: &Operator<'_, T>,
    settings: &SolverSettings,
    slots: &mut [Vec3<T>],
    w: &mut Work<T>,
    mut mg: Option<&mut multigrid::Multigrid<T>>,
) -> Result<CgResult> {
    let fixed = &op.model.fixed;
    // r = b - A x (one product saved when x = 0: every step without prescribed motion)
    if w.x.par_iter().any(|x| x.iter().any(|v| *v != T::ZERO)) {
        op.apply(&w.x, slots, &mut w.ap);
    } else {
        w.ap.par_iter_mut().for_each(|v| *v = [T::ZERO; 3]);
    }
    w.r.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, r)| {
        *r = if fixed[i] {
            [T::ZERO; 3]
        } else {
            [w.b[i][0] - w.ap[i][0], w.b[i][1] - w.ap[i][1], w.b[i][2] - w.ap[i][2]]
        };
    });
    // Callers zero b at fixed nodes, so |b| is already the norm over the free DOFs.
    let b_free = dot(&w.b, &w.b).to_f64().sqrt();
    match mg.as_deref_mut() {
        Some(m) => m.apply(op, &w.dinv, &w.r, &mut w.z, slots)?,
        None => w.z.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, zi)| {
            *zi = [w.r[i][0] * w.dinv[i][0], w.r[i][1] * w.dinv[i][1], w.r[i][2] * w.dinv[i][2]];
        }),
    }
    w.p.copy_from_slice(&w.z);
    let (mut rho, rr0) = dot_and_norm(&w.r, &w.z);
    let mut rr = rr0.to_f64();
    let rel = |rr: f64| if b_free > 0.0 { rr.sqrt() / b_free } else { rr.sqrt() };
    // Squared norms below this are round-off of underflow, not residuals (1e-31 in f32).
    let tiny = (T::MIN_POSITIVE / T::EPSILON).to_f64();
    let mut first_curvature = None;
    let mut it = 0;
    if let Some(e) = w.energy.as_mut() {
        e.clear();
    }
    record_energy(w);
    while it < settings.max_iterations {
        // The second and third tests catch a residual decayed into the subnormal range (a body
        // long at rest), where the recurrences would otherwise divide 0 by 0.
        if rel(rr) <= settings.relative_tolerance || rr <= tiny || rho == T::ZERO {
            return Ok(CgResult { iterations: it, relative_residual: rel(rr), converged: true });
        }
        op.apply(&w.p, slots, &mut w.ap);
        let d = dot(&w.p, &w.ap);
        if d == T::ZERO && dot(&w.p, &w.p).to_f64() <= tiny {
            return Ok(CgResult { iterations: it, relative_residual: rel(rr), converged: true });
        }
        if !(d > T::ZERO) {
            return Err(EfgError::NotPositiveDefinite { iteration: it, curvature: d.to_f64() });
        }
        let d0 = *first_curvature.get_or_insert(d.to_f64());
        let alpha = rho / d;
        w.x.par_iter_mut()
            .zip(w.r.par_iter_mut())
            .zip(w.z.par_iter_mut())
            .with_min_len(NODE_GRAIN)
            .enumerate()
            .for_each(|(i, ((x, r), z))| {
                for a in 0..3 {
                    x[a] += alpha * w.p[i][a];
                    r[a] -= alpha * w.ap[i][a];
                    z[a] = r[a] * w.dinv[i][a];
                }
            });
        if let Some(m) = mg.as_deref_mut() {
            m.apply(op, &w.dinv, &w.r, &mut w.z, slots)?;
        }
        it += 1;
        record_energy(w);
        let (rho_new, rr_new) = dot_and_norm(&w.r, &w.z);
        rr = rr_new.to_f64();
        if settings.curvature_tolerance > 0.0 && d.to_f64() <= settings.curvature_tolerance * d0 {
            return Ok(CgResult { iterations: it, relative_residual: rel(rr), converged: true });
        }
        let beta = rho_new / rho;
        rho = rho_new;
        w.p.par_iter_mut().zip(w.z.par_iter()).with_min_len(NODE_GRAIN).for_each(|(p, z)| {
            for a in 0..3 {
                p[a] = z[a] + beta * p[a];
            }
        });
    }
    let converged = rel(rr) <= settings.relative_tolerance;
    Ok(CgResult { iterations: it, relative_residual: rel(rr), converged })
}

impl<T: Real> EfgBody<T> {
    /// A body at rest in its reference configuration.
    pub fn new(model: EfgModel<T>, settings: SolverSettings) -> Result<Self> {
        settings.validate()?;
        let threads = if settings.threads == 0 {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        } else {
            settings.threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| EfgError::InvalidSetting(format!("thread pool: {e}")))?;
        let nn = model.node_count();
        let np = model.point_count();
        let cap = model.point_nodes.capacity();
        let kdiag = pool.install(|| kernels::stiffness_diagonal(&model));
        let z = || vec![[T::ZERO; 3]; nn];
        let mut body = Self {
            settings,
            pool: Arc::new(pool),
            u: z(),
            v: z(),
            external: z(),
            gravity: [T::ZERO; 3],
            rot: vec![identity(); np],
            kdiag,
            slots: vec![[T::ZERO; 3]; np * cap],
            work: Work { b: z(), x: z(), r: z(), z: z(), p: z(), ap: z(), tmp: z(), dinv: z(), energy: None },
            model,
            piece_of: Vec::new(),
            mg: None,
            auto: AutoChoice::default(),
        };
        if body.settings.preconditioner == Preconditioner::Multigrid {
            body.enable_multigrid()?;
        }
        Ok(body)
    }

    /// The model.
    pub fn model(&self) -> &EfgModel<T> {
        &self.model
    }

    /// The model, mutable (fixed nodes, prescribed displacements).
    pub fn model_mut(&mut self) -> &mut EfgModel<T> {
        &mut self.model
    }

    /// The solver settings.
    pub fn settings(&self) -> &SolverSettings {
        &self.settings
    }

    /// Changes the solver settings (the thread pool is kept).
    pub fn set_settings(&mut self, settings: SolverSettings) -> Result<()> {
        settings.validate()?;
        let before = self.settings;
        self.settings = settings;
        if settings.preconditioner != before.preconditioner
            && let Err(e) = self.apply_preconditioner()
        {
            self.settings = before;
            return Err(e);
        }
        Ok(())
    }

    /// Puts the settings' preconditioner in place: Jacobi and Auto start on the diagonal (Auto
    /// observing afresh), Multigrid builds its levels.
    fn apply_preconditioner(&mut self) -> Result<()> {
        self.auto = AutoChoice::default();
        match self.settings.preconditioner {
            Preconditioner::Jacobi | Preconditioner::Auto => self.mg = None,
            Preconditioner::Multigrid => {
                if self.mg.is_none() {
                    self.enable_multigrid()?;
                }
            }
        }
        Ok(())
    }

    /// Nodal displacements.
    pub fn displacements(&self) -> &[Vec3<T>] {
        &self.u
    }

    /// Nodal velocities.
    pub fn velocities(&self) -> &[Vec3<T>] {
        &self.v
    }

    /// Sets the nodal displacements (e.g. an initial condition).
    pub fn set_displacements(&mut self, u: &[Vec3<T>]) -> Result<()> {
        self.check_len(u.len())?;
        if !finite(u) {
            return Err(EfgError::NonFiniteInput("displacements".into()));
        }
        self.u.copy_from_slice(u);
        Ok(())
    }

    /// Sets the nodal velocities.
    pub fn set_velocities(&mut self, v: &[Vec3<T>]) -> Result<()> {
        self.check_len(v.len())?;
        if !finite(v) {
            return Err(EfgError::NonFiniteInput("velocities".into()));
        }
        self.v.copy_from_slice(v);
        Ok(())
    }

    /// Current node positions (rest + displacement).
    pub fn positions(&self) -> Vec<Vec3<T>> {
        self.model.node_rest.iter().zip(&self.u).map(|(x, u)| [x[0] + u[0], x[1] + u[1], x[2] + u[2]]).collect()
    }

    /// Sets the gravity acceleration applied to every node.
    pub fn set_gravity(&mut self, g: [f64; 3]) -> Result<()> {
        if !g.iter().all(|v| v.is_finite()) {
            return Err(EfgError::NonFiniteInput(format!("gravity {g:?}")));
        }
        self.gravity = g.map(T::from_f64);
        Ok(())
    }

    /// External nodal forces, kept until changed (e.g. from
    /// [`EfgModel::distribute_point_force`]).
    pub fn external_forces_mut(&mut self) -> &mut [Vec3<T>] {
        &mut self.external
    }

    /// Sets every external nodal force to zero.
    pub fn clear_external_forces(&mut self) {
        self.external.iter_mut().for_each(|f| *f = [T::ZERO; 3]);
    }

    fn check_len(&self, n: usize) -> Result<()> {
        if n != self.model.node_count() {
            return Err(EfgError::InvalidSetting(format!(
                "expected {} nodal values, got {n}",
                self.model.node_count()
            )));
        }
        Ok(())
    }

    /// Recomputes per-point rotations from the current displacements (corotational model).
    fn update_rotations(&mut self) {
        let model = &self.model;
        let u = &self.u;
        self.rot.par_iter_mut().with_min_len(256).enumerate().for_each(|(p, r)| {
            if let Some(rot) = kernels::point_rotation(model, p, u) {
                *r = cast33(&rot);
            }
        });
    }

    /// Internal elastic force at the current displacements, per node (fixed nodes included).
    pub fn elastic_forces(&mut self) -> Vec<Vec3<T>> {
        let mut f = vec![[T::ZERO; 3]; self.model.node_count()];
        let pool = self.pool.clone();
        pool.install(|| {
            if self.settings.elastic_model == ElasticModel::Corotational {
                self.update_rotations();
            }
            let rest = self.settings.elastic_model == ElasticModel::Corotational;
            let rot = if rest { Some(self.rot.as_slice()) } else { None };
            kernels::point_forces(&self.model, rot, &self.u, rest, &mut self.slots);
            kernels::gather(&self.model, &self.slots, &mut f);
        });
        f
    }

    /// Makes the whole body `factor` times as stiff (Young's modulus; Poisson ratio and density
    /// stay), e.g. from a live material slider: the points' stiffness scale and the
    /// preconditioner's diagonal are updated; the state is kept. A factor that is not finite and
    /// positive is refused and changes nothing.
    pub fn scale_stiffness(&mut self, factor: f64) -> Result<()> {
        self.model.scale_stiffness_where(|_| true, factor)?;
        let model = &self.model;
        self.kdiag = self.pool.install(|| kernels::stiffness_diagonal(model));
        if let Some(mg) = self.mg.as_mut() {
            self.pool.install(|| mg.scale_stiffness(factor))?;
        }
        Ok(())
    }

    /// Cuts the body (see [`crate::cut`]): the model's rows are rewritten in place, the
    /// preconditioner is refreshed for the nodes the cut touched, and nodes cut off as dust are
    /// held still where they are (reported in [`CutReport::nodes_dropped`]). Invalid poses are
    /// refused before anything changes.
    pub fn cut(&mut self, blade: &Blade, from: &Pose, to: &Pose, settings: &CutSettings) -> Result<CutReport> {
        let report = self.model.cut(blade, from, to, settings)?;
        self.after_cut(report)
    }

    /// [`EfgBody::cut`] where the body is now: the blade's poses are in the world and the body
    /// is cut where its deformed shape meets the blade (see [`EfgModel::cut_deformed`]).
    pub fn cut_deformed(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        edge: &mut crate::cut::RestEdge,
    ) -> Result<CutReport> {
        self.cut_deformed_and(blade, from, to, settings, edge, |_, _| ()).map(|(r, ())| r)
    }

    /// [`EfgBody::cut_deformed`], then `also` on the cut model and the cut's report, run beside
    /// the update of the multigrid's coarse levels (both only read the model; a render surface's
    /// split and re-mapping, say, which does not wait for the levels then). Returns the report
    /// and what `also` returned. Should the levels' update fail, the multigrid is turned off
    /// (Jacobi from the next step, the reason in [`EfgBody::preconditioner_note`]) and the cut
    /// still succeeds: the model is cut and `also` has run.
    #[allow(clippy::too_many_arguments)]
    pub fn cut_deformed_and<R: Send>(
        &mut self,
        blade: &Blade,
        from: &Pose,
        to: &Pose,
        settings: &CutSettings,
        edge: &mut crate::cut::RestEdge,
        also: impl FnOnce(&EfgModel<T>, &CutReport) -> R + Send,
    ) -> Result<(CutReport, R)> {
        let report = self.model.cut_deformed(blade, from, to, settings, &self.u, edge)?;
        self.after_cut_and(report, also)
    }

    /// Preconditions the step's CG with a geometric multigrid V-cycle instead of Jacobi: the
    /// body is built again from the shape its model was built from
    /// ([`EfgModel::source_shape`]) at 2h, 4h, ... down to a few hundred nodes (see the
    /// `multigrid` module docs). Returns the coarse levels' node counts. Cuts are applied to
    /// every level. The static solve keeps Jacobi. The settings' preconditioner is left as it
    /// is: under [`Preconditioner::Auto`] the automatic choice may turn it off again.
    pub fn enable_multigrid(&mut self) -> Result<Vec<usize>> {
        let shape = self
            .model
            .source
            .clone()
            .ok_or_else(|| EfgError::InvalidSetting("multigrid needs the shape the model was built from".into()))?;
        let mg = self.pool.install(|| multigrid::Multigrid::new(&self.model, &shape, 400))?;
        let levels = mg.level_nodes();
        self.mg = Some(mg);
        Ok(levels)
    }

    /// Back to the Jacobi preconditioner.
    pub fn disable_multigrid(&mut self) {
        self.mg = None;
    }

    /// Records, from the next step on, the CG energy `1/2 x^T A x - b^T x` of each iterate of
    /// each step's solve ([`EfgBody::cg_energy_trace`]): a diagnostic (two dot products an
    /// iteration). CG with an SPD preconditioner decreases it monotonically, whatever the
    /// preconditioner, so a rise means the preconditioner is not SPD.
    pub fn record_cg_energy(&mut self, on: bool) {
        self.work.energy = on.then(Vec::new);
    }

    /// The CG energy before and after each iteration of the last step, when recording (see
    /// [`EfgBody::record_cg_energy`]; exact where no fixed node moves in the step).
    pub fn cg_energy_trace(&self) -> &[f64] {
        self.work.energy.as_deref().unwrap_or(&[])
    }

    /// Which preconditioner the steps run now.
    pub fn preconditioner_in_use(&self) -> PreconditionerInUse {
        if self.mg.is_some() { PreconditionerInUse::Multigrid } else { PreconditionerInUse::Jacobi }
    }

    /// What [`Preconditioner::Auto`] measured and chose, once it has (e.g. "multigrid: 13.1 ms a
    /// step against Jacobi's 74.0 ms at 280 iterations").
    pub fn preconditioner_note(&self) -> Option<&str> {
        self.auto.note.as_deref()
    }

    /// The coarse levels' node counts, finest first, when multigrid is on.
    pub fn multigrid_levels(&self) -> Option<Vec<usize>> {
        self.mg.as_ref().map(|m| m.level_nodes())
    }

    /// Time the multigrid's last set-up or cut update took (ms; building the levels, or applying
    /// a cut to them and rewriting their transfer rows, plus the set-up of the steps since),
    /// when multigrid is on.
    pub fn multigrid_setup_ms(&self) -> Option<f64> {
        self.mg.as_ref().map(|m| m.setup_ms)
    }

    /// The multigrid's levels and what its last cut update did, when multigrid is on.
    pub fn multigrid_stats(&self) -> Option<MultigridStats> {
        self.mg.as_ref().map(|m| MultigridStats {
            levels: m.level_nodes(),
            setup_ms: m.setup_ms,
            rows_updated: m.rows_updated,
            repacks: m.repacks,
        })
    }

    /// [`Preconditioner::Auto`]'s bookkeeping after a step: Jacobi's iterations and times
    /// while it observes, multigrid's times during its trial, then the verdict.
    fn choose_preconditioner(&mut self, iterations: usize, ms: f64) {
        if self.settings.preconditioner != Preconditioner::Auto {
            return;
        }
        match self.auto.observe(self.mg.is_some(), iterations, ms) {
            AutoAction::Keep => {}
            AutoAction::TryMultigrid => {
                if let Err(e) = self.enable_multigrid() {
                    self.auto.refused(&e);
                }
            }
            AutoAction::BackToJacobi => self.mg = None,
        }
    }

    fn after_cut(&mut self, report: CutReport) -> Result<CutReport> {
        self.after_cut_and(report, |_, _| ()).map(|(r, ())| r)
    }

    fn after_cut_and<R: Send>(
        &mut self,
        report: CutReport,
        also: impl FnOnce(&EfgModel<T>, &CutReport) -> R + Send,
    ) -> Result<(CutReport, R)> {
        if report.triangles_added > 0 {
            self.piece_of.clear(); // relabelled at the next step that needs it
        }
        for &n in &report.touched_nodes {
            self.kdiag[n as usize] = kernels::node_diagonal(&self.model, n as usize);
        }
        for &n in &report.dropped_nodes {
            let i = n as usize;
            self.model.fixed[i] = true;
            self.model.prescribed[i] = self.u[i];
            self.v[i] = [T::ZERO; 3];
        }
        // after the dropped nodes are held: the coarse levels' held nodes follow them
        let model = &self.model;
        let also = match self.mg.as_mut() {
            Some(mg) if report.triangles_added > 0 => {
                let range = report.triangle_range.clone();
                let (levels, also) =
                    self.pool.install(|| rayon::join(|| mg.after_cut(model, range), || also(model, &report)));
                if let Err(e) = levels {
                    // the body is cut (and `also` ran on it): the steps go on with Jacobi, said
                    // in the preconditioner's note, rather than the cut being reported refused
                    self.mg = None;
                    self.auto.refused(&e);
                }
                also
            }
            _ => also(model, &report),
        };
        Ok((report, also))
    }

    /// The step's preconditioner applied once, `z = B r`, for the operator of a step of `dt`
    /// (the multigrid V-cycle when it is on, else Jacobi's `D^-1 r`; zero at fixed nodes): a
    /// diagnostic, e.g. to compare with the device V-cycle ([`crate::gpu::GpuSolver::precondition`]).
    pub fn precondition(&mut self, dt: f64, r: &[Vec3<T>]) -> Result<Vec<Vec3<T>>> {
        self.check_len(r.len())?;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(EfgError::NonFiniteInput(format!("time step {dt}")));
        }
        let mat = self.model.material;
        let cm = T::from_f64(1.0 + dt * mat.mass_damping);
        let ck = T::from_f64(dt * dt + dt * mat.stiffness_damping);
        let pool = self.pool.clone();
        pool.install(|| {
            set_preconditioner(&self.model, &self.kdiag, &mut self.work.dinv, cm, ck);
            let corot = self.settings.elastic_model == ElasticModel::Corotational;
            let rot = if corot { Some(self.rot.as_slice()) } else { None };
            let op = Operator { model: &self.model, rot, cm, ck };
            let fixed = &self.model.fixed;
            let r: Vec<Vec3<T>> = r.iter().enumerate().map(|(i, v)| if fixed[i] { [T::ZERO; 3] } else { *v }).collect();
            let mut z = vec![[T::ZERO; 3]; r.len()];
            match self.mg.as_mut() {
                Some(mg) => {
                    mg.begin_step();
                    mg.apply(&op, &self.work.dinv, &r, &mut z, &mut self.slots)?;
                }
                None => {
                    for (i, zi) in z.iter_mut().enumerate() {
                        *zi = std::array::from_fn(|a| r[i][a] * self.work.dinv[i][a]);
                    }
                }
            }
            Ok(z)
        })
    }

    /// The matrix-free product `out = K p` (linear stiffness with the hourglass penalty, or the
    /// corotated stiffness with the current rotations), fixed nodes included: the kernel every CG
    /// iteration runs, exposed for benchmarks and tests.
    pub fn apply_stiffness(&mut self, p: &[Vec3<T>], out: &mut [Vec3<T>]) -> Result<()> {
        self.check_len(p.len())?;
        self.check_len(out.len())?;
        let pool = self.pool.clone();
        pool.install(|| {
            let rot = match self.settings.elastic_model {
                ElasticModel::Linear => None,
                ElasticModel::Corotational => Some(self.rot.as_slice()),
            };
            kernels::point_forces(&self.model, rot, p, false, &mut self.slots);
            kernels::gather(&self.model, &self.slots, out);
            out.par_iter_mut().with_min_len(NODE_GRAIN).for_each(|o| {
                for v in o.iter_mut() {
                    *v = -*v;
                }
            });
        });
        Ok(())
    }

    /// Bytes one `K p` product must move at the least (each array read or written once): the
    /// used part of the rows, the per-point constants, the per-slot force buffer written and read
    /// back, the inverse adjacency, `p` read and `K p` written. Divided by the product's time it
    /// gives the effective bandwidth the benchmark reports.
    pub fn stiffness_product_bytes(&self) -> usize {
        let t = std::mem::size_of::<T>();
        let m = &self.model;
        let slots: usize = (0..m.point_count()).map(|p| m.point_nodes.len(p)).sum();
        let per_point = 4 + 5 * t; // row length, volume, penalty, position
        slots * (4 + t + 3 * t)
            + m.point_count() * per_point
            + slots * (3 * t * 2 + 4)
            + m.node_count() * (3 * t * 2 + 4)
    }

    /// Kinetic, elastic and gravitational energy.
    pub fn energy(&self) -> Energy {
        let m = &self.model.mass;
        let kinetic = 0.5
            * self
                .v
                .iter()
                .zip(m)
                .map(|(v, m)| m.to_f64() * v.iter().map(|x| x.to_f64().powi(2)).sum::<f64>())
                .sum::<f64>();
        let g = self.gravity.map(|x| x.to_f64());
        let gravitational = -self
            .u
            .iter()
            .zip(m)
            .map(|(u, m)| m.to_f64() * (g[0] * u[0].to_f64() + g[1] * u[1].to_f64() + g[2] * u[2].to_f64()))
            .sum::<f64>();
        let rot = match self.settings.elastic_model {
            ElasticModel::Linear => None,
            ElasticModel::Corotational => Some(self.rot.as_slice()),
        };
        let elastic = self.pool.install(|| kernels::elastic_energy(&self.model, rot, &self.u));
        Energy { kinetic, elastic, gravitational }
    }

    /// Total linear momentum `sum m v`.
    pub fn momentum(&self) -> [f64; 3] {
        let mut p = [0.0; 3];
        for (v, m) in self.v.iter().zip(&self.model.mass) {
            for a in 0..3 {
                p[a] += m.to_f64() * v[a].to_f64();
            }
        }
        p
    }

    fn set_preconditioner(&mut self, cm: T, ck: T) {
        set_preconditioner(&self.model, &self.kdiag, &mut self.work.dinv, cm, ck);
    }

    /// Advances the body by `dt` with the implicit step (see the module docs). On error the state
    /// is left as it was before the call.
    pub fn step(&mut self, dt: f64) -> Result<StepStats> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(EfgError::NonFiniteInput(format!("time step {dt}")));
        }
        let t0 = Instant::now();
        let pool = self.pool.clone();
        pool.install(|| self.step_inner(dt, t0))
    }

    fn step_inner(&mut self, dt_f: f64, t0: Instant) -> Result<StepStats> {
        if !finite(&self.external) {
            return Err(EfgError::NonFiniteInput("external nodal forces".into()));
        }
        let corot = self.settings.elastic_model == ElasticModel::Corotational;
        if corot {
            self.update_rotations();
        }
        let mat = self.model.material;
        let dt = T::from_f64(dt_f);
        let cm = T::from_f64(1.0 + dt_f * mat.mass_damping);
        let ck_f = dt_f * dt_f + dt_f * mat.stiffness_damping;
        let ck = T::from_f64(ck_f);
        let lead = T::from_f64(ck_f / dt_f);
        let alpha_m = T::from_f64(mat.mass_damping);
        // tmp = u0 + (ck/dt) v0; b = dt (f(tmp) + f_ext - alpha M v0)
        {
            let (u, v) = (&self.u, &self.v);
            self.work.tmp.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, t)| {
                for a in 0..3 {
                    t[a] = u[i][a] + lead * v[i][a];
                }
            });
        }
        let rot = if corot { Some(self.rot.as_slice()) } else { None };
        kernels::point_forces(&self.model, rot, &self.work.tmp, corot, &mut self.slots);
        kernels::gather(&self.model, &self.slots, &mut self.work.b);
        {
            let model = &self.model;
            let (u, v, ext, g) = (&self.u, &self.v, &self.external, self.gravity);
            let inv_dt = T::ONE / dt;
            self.work.b.par_iter_mut().zip(self.work.x.par_iter_mut()).with_min_len(NODE_GRAIN).enumerate().for_each(
                |(i, (b, x))| {
                    let m = model.mass[i];
                    if model.fixed[i] {
                        for a in 0..3 {
                            // the velocity change that lands the node on its prescribed value
                            x[a] = (model.prescribed[i][a] - u[i][a]) * inv_dt - v[i][a];
                            b[a] = T::ZERO;
                        }
                    } else {
                        for a in 0..3 {
                            b[a] = dt * (b[a] + ext[i][a] + m * g[a] - alpha_m * m * v[i][a]);
                            x[a] = T::ZERO;
                        }
                    }
                },
            );
        }
        set_preconditioner(&self.model, &self.kdiag, &mut self.work.dinv, cm, ck);
        let t1 = Instant::now();
        let op = Operator { model: &self.model, rot, cm, ck };
        if let Some(mg) = self.mg.as_mut() {
            mg.begin_step();
        }
        let cg = pcg(&op, &self.settings, &mut self.slots, &mut self.work, self.mg.as_mut())?;
        let t2 = Instant::now();

        if !finite(&self.work.x) {
            return Err(EfgError::Diverged);
        }
        let residual_sum = self.residual_sum();
        if self.settings.exact_momentum {
            self.correct_momentum(cm);
        }
        {
            let model = &self.model;
            let dv = &self.work.x;
            self.v.par_iter_mut().zip(self.u.par_iter_mut()).with_min_len(NODE_GRAIN).enumerate().for_each(
                |(i, (v, u))| {
                    for a in 0..3 {
                        v[a] += dv[i][a];
                        u[a] = if model.fixed[i] { model.prescribed[i][a] } else { u[a] + dt * v[a] };
                    }
                },
            );
        }
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        self.choose_preconditioner(cg.iterations, ms(t0, t3));
        Ok(StepStats {
            iterations: cg.iterations,
            relative_residual: cg.relative_residual,
            residual_sum,
            converged: cg.converged,
            rhs_ms: ms(t0, t1),
            solve_ms: ms(t1, t2),
            update_ms: ms(t2, t3),
            total_ms: ms(t0, t3),
        })
    }

    /// Per connected piece without fixed nodes: adds the uniform velocity change that makes
    /// `cm sum m dv = sum b` (see [`SolverSettings::exact_momentum`]).
    fn correct_momentum(&mut self, cm: T) {
        if self.piece_of.len() != self.model.node_count() {
            self.relabel_pieces();
        }
        let pieces = self.piece_of.iter().filter(|&&p| p != u32::MAX).map(|&p| p as usize + 1).max().unwrap_or(0);
        let mut acc = vec![([0.0f64; 3], [0.0f64; 3], 0.0f64, false); pieces];
        for i in 0..self.model.node_count() {
            let p = self.piece_of[i];
            if p == u32::MAX {
                continue;
            }
            let a = &mut acc[p as usize];
            if self.model.fixed[i] {
                a.3 = true;
                continue;
            }
            let m = self.model.mass[i].to_f64();
            for k in 0..3 {
                a.0[k] += self.work.b[i][k].to_f64();
                a.1[k] += m * self.work.x[i][k].to_f64();
            }
            a.2 += m;
        }
        let cm = cm.to_f64();
        let shift: Vec<Option<[T; 3]>> = acc
            .iter()
            .map(|a| {
                (!a.3 && a.2 > 0.0).then(|| std::array::from_fn(|k| T::from_f64((a.0[k] - cm * a.1[k]) / (cm * a.2))))
            })
            .collect();
        let (piece_of, fixed) = (&self.piece_of, &self.model.fixed);
        self.work.x.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, x)| {
            if let Some(Some(c)) = shift.get(piece_of[i] as usize)
                && !fixed[i]
            {
                for k in 0..3 {
                    x[k] += c[k];
                }
            }
        });
    }

    /// Labels each node with its connected piece (dropped nodes: none).
    fn relabel_pieces(&mut self) {
        let frags = self.model.fragments();
        self.piece_of = vec![u32::MAX; self.model.node_count()];
        for (k, f) in frags.iter().enumerate() {
            for &n in f.nodes.iter() {
                self.piece_of[n as usize] = k as u32;
            }
        }
    }

    fn residual_sum(&self) -> [f64; 3] {
        let mut s = [0.0; 3];
        for (r, f) in self.work.r.iter().zip(&self.model.fixed) {
            if !f {
                for a in 0..3 {
                    s[a] += r[a].to_f64();
                }
            }
        }
        s
    }

    /// Solves the static problem `K u = f_ext + M g` (linear elasticity) for the free nodes, with
    /// fixed nodes at their prescribed displacements, starting from the current displacements.
    /// Velocities are set to zero.
    pub fn solve_static(&mut self, max_iterations: usize, relative_tolerance: f64) -> Result<StepStats> {
        let t0 = Instant::now();
        let pool = self.pool.clone();
        if !finite(&self.external) {
            return Err(EfgError::NonFiniteInput("external nodal forces".into()));
        }
        pool.install(|| {
            let model = &self.model;
            let (u, ext, g) = (&self.u, &self.external, self.gravity);
            self.work.b.par_iter_mut().zip(self.work.x.par_iter_mut()).with_min_len(NODE_GRAIN).enumerate().for_each(
                |(i, (b, x))| {
                    if model.fixed[i] {
                        *x = model.prescribed[i];
                        *b = [T::ZERO; 3];
                    } else {
                        *x = u[i];
                        for a in 0..3 {
                            b[a] = ext[i][a] + model.mass[i] * g[a];
                        }
                    }
                },
            );
            self.set_preconditioner(T::ZERO, T::ONE);
            let settings =
                SolverSettings { max_iterations, relative_tolerance, curvature_tolerance: 0.0, ..self.settings };
            let t1 = Instant::now();
            let op = Operator { model: &self.model, rot: None, cm: T::ZERO, ck: T::ONE };
            let cg = pcg(&op, &settings, &mut self.slots, &mut self.work, None)?;
            let t2 = Instant::now();
            if !finite(&self.work.x) {
                return Err(EfgError::Diverged);
            }
            let residual_sum = self.residual_sum();
            self.u.copy_from_slice(&self.work.x);
            self.v.iter_mut().for_each(|v| *v = [T::ZERO; 3]);
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            Ok(StepStats {
                iterations: cg.iterations,
                relative_residual: cg.relative_residual,
                residual_sum,
                converged: cg.converged,
                rhs_ms: ms(t0, t1),
                solve_ms: ms(t1, t2),
                update_ms: 0.0,
                total_ms: ms(t0, t2),
            })
        })
    }

    /// One explicit (symplectic Euler) step: `v += dt M^-1 (f_el + f_ext - C v)`, `u += dt v`.
    /// Kept only as the baseline the stability tests show failing above the critical step.
    pub fn step_explicit(&mut self, dt: f64) -> Result<()> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(EfgError::NonFiniteInput(format!("time step {dt}")));
        }
        let pool = self.pool.clone();
        pool.install(|| {
            let corot = self.settings.elastic_model == ElasticModel::Corotational;
            if corot {
                self.update_rotations();
            }
            let rot = if corot { Some(self.rot.as_slice()) } else { None };
            let mat = self.model.material;
            // Stiffness damping: f_el(u + beta v) = f_el(u) - beta K v for the linear part.
            let beta = T::from_f64(mat.stiffness_damping);
            {
                let (u, v) = (&self.u, &self.v);
                self.work.tmp.par_iter_mut().enumerate().for_each(|(i, t)| {
                    for a in 0..3 {
                        t[a] = u[i][a] + beta * v[i][a];
                    }
                });
            }
            kernels::point_forces(&self.model, rot, &self.work.tmp, corot, &mut self.slots);
            kernels::gather(&self.model, &self.slots, &mut self.work.b);
            let dt = T::from_f64(dt);
            let alpha = T::from_f64(mat.mass_damping);
            let model = &self.model;
            let (f, ext, g) = (&self.work.b, &self.external, self.gravity);
            self.v.par_iter_mut().zip(self.u.par_iter_mut()).enumerate().for_each(|(i, (v, u))| {
                if model.fixed[i] {
                    *u = model.prescribed[i];
                    *v = [T::ZERO; 3];
                    return;
                }
                let m = model.mass[i];
                for a in 0..3 {
                    v[a] += dt * ((f[i][a] + ext[i][a]) / m + g[a] - alpha * v[a]);
                    u[a] += dt * v[a];
                }
            });
        });
        Ok(())
    }

    /// The critical time step of the explicit integrator, `2 / sqrt(lambda_max(M^-1 K))`, with
    /// `lambda_max` from power iteration on `M^-1/2 K M^-1/2` over the free nodes (linear model).
    /// Iterates until the Rayleigh quotient changes by less than 1e-10 relative, or `max_iter`.
    pub fn critical_time_step(&mut self, max_iter: usize) -> f64 {
        let pool = self.pool.clone();
        pool.install(|| {
            let nn = self.model.node_count();
            let fixed = self.model.fixed.clone();
            let sq: Vec<f64> = self.model.mass.iter().map(|m| 1.0 / m.to_f64().sqrt()).collect();
            // deterministic start vector
            let mut y: Vec<[f64; 3]> = (0..nn)
                .map(|i| {
                    if fixed[i] {
                        [0.0; 3]
                    } else {
                        [0, 1, 2].map(|a| ((i * 3 + a) as f64 * 0.618_033_988_75).fract() - 0.5)
                    }
                })
                .collect();
            let mut lam = 0.0;
            let mut x = vec![[T::ZERO; 3]; nn];
            let mut f = vec![[T::ZERO; 3]; nn];
            for _ in 0..max_iter {
                let n = y.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
                for (i, xi) in x.iter_mut().enumerate() {
                    for a in 0..3 {
                        xi[a] = T::from_f64(y[i][a] / n * sq[i]);
                    }
                }
                kernels::point_forces(&self.model, None, &x, false, &mut self.slots);
                kernels::gather(&self.model, &self.slots, &mut f);
                let mut num = 0.0;
                for i in 0..nn {
                    for a in 0..3 {
                        let ky = if fixed[i] { 0.0 } else { -f[i][a].to_f64() * sq[i] };
                        num += ky * y[i][a] / n;
                        y[i][a] = ky;
                    }
                }
                let done = (num - lam).abs() <= 1e-10 * num.abs();
                lam = num;
                if done {
                    break;
                }
            }
            2.0 / lam.sqrt()
        })
    }

    /// Bytes the body holds: model, state, solver work space.
    pub fn memory_bytes(&self) -> usize {
        let v3 = std::mem::size_of::<Vec3<T>>();
        self.model.memory_bytes()
            + (self.u.len() + self.v.len() + self.external.len() + self.kdiag.len()) * v3
            + self.rot.len() * std::mem::size_of::<Mat3<T>>()
            + self.slots.len() * v3
            + self.work.b.len() * 8 * v3
    }
}

#[cfg(test)]
mod auto_tests {
    use super::*;

    /// Drives an [`AutoChoice`] as a body does: `ms(step, multigrid_on)` is what a step costs,
    /// Jacobi needing `jacobi_its` iterations. Returns whether multigrid ran at each step.
    fn drive(steps: usize, jacobi_its: usize, ms: impl Fn(usize, bool) -> f64, auto: &mut AutoChoice) -> Vec<bool> {
        let mut mg = false;
        let mut ran = Vec::new();
        for k in 0..steps {
            ran.push(mg);
            match auto.observe(mg, if mg { 10 } else { jacobi_its }, ms(k, mg)) {
                AutoAction::Keep => {}
                AutoAction::TryMultigrid => mg = true,
                AutoAction::BackToJacobi => mg = false,
            }
        }
        ran
    }

    /// Invariant: a verdict stands while the kept preconditioner costs what it did (no
    /// switching back and forth on a steady scene).
    #[test]
    fn a_steady_scene_keeps_its_verdict() {
        let mut auto = AutoChoice::default();
        let ran = drive(400, 100, |_, mg| if mg { 10.0 } else { 30.0 }, &mut auto);
        let first_mg = ran.iter().position(|&m| m).expect("multigrid tried");
        assert!(ran[first_mg..].iter().all(|&m| m), "multigrid kept from step {first_mg}");
        assert_eq!(auto.revisits, 0);
    }

    /// Invariant: once the kept multigrid has become more than twice as slow as when chosen
    /// (here 3x: the scene changed) and Jacobi is now the faster, Jacobi runs after the revisit.
    #[test]
    fn a_verdict_is_revisited_when_the_kept_one_slows_down() {
        let mut auto = AutoChoice::default();
        let ms = |k: usize, mg: bool| match (k < 150, mg) {
            (true, true) => 10.0,
            (true, false) => 30.0,
            (false, true) => 30.0,
            (false, false) => 20.0,
        };
        let ran = drive(400, 100, ms, &mut auto);
        assert!(ran[100], "multigrid chosen first");
        assert!(ran[300..].iter().all(|&m| !m), "Jacobi after the revisit");
        assert_eq!(auto.revisits, 1, "{:?}", auto.note);
        assert!(auto.note.as_deref().is_some_and(|n| n.starts_with("Jacobi")), "{:?}", auto.note);
        // the revisit took 8 slow steps to notice and 10 of the challenger
        let switched = (150..400).find(|&k| !ran[k]).expect("switched");
        assert!(switched < 150 + AUTO_WINDOW + 2, "switched at {switched}");
    }

    /// Invariant: slow steps now and then (a stroke's cutting frames, here 3x slower every
    /// fourth step) are no reason to measure again: only a window of 8 slow steps is.
    #[test]
    fn a_few_slow_steps_do_not_revisit() {
        let mut auto = AutoChoice::default();
        let ms = |k: usize, mg: bool| match (mg, k > 100 && k.is_multiple_of(4)) {
            (true, true) => 30.0,
            (true, false) => 10.0,
            (false, _) => 20.0,
        };
        let ran = drive(400, 100, ms, &mut auto);
        assert!(ran[100..].iter().all(|&m| m), "multigrid kept");
        assert_eq!(auto.revisits, 0, "{:?}", auto.note);
    }

    /// Invariant: a revisit whose challenger is slower goes back to the incumbent, and the
    /// incumbent's new cost is the baseline (no revisit every window after).
    #[test]
    fn a_revisit_that_loses_goes_back() {
        let mut auto = AutoChoice::default();
        let ms = |k: usize, mg: bool| match (k < 150, mg) {
            (true, true) => 10.0,
            (_, false) => 60.0,
            (false, true) => 30.0,
        };
        let ran = drive(600, 100, ms, &mut auto);
        assert!(ran[400..].iter().all(|&m| m), "multigrid again after the revisit");
        assert_eq!(auto.revisits, 1, "{:?}", auto.note);
    }

    /// Invariant: a body whose multigrid could not be built never asks for it again.
    #[test]
    fn a_refused_multigrid_is_not_tried_again() {
        let mut auto = AutoChoice::default();
        let mut asked = 0;
        for k in 0..300 {
            if auto.observe(false, 100, if k < 100 { 10.0 } else { 50.0 }) == AutoAction::TryMultigrid {
                asked += 1;
                auto.refused(&EfgError::InvalidSetting("test".into()));
            }
        }
        assert_eq!(asked, 1);
    }
}
