//! Picking a resolution from an accuracy target (the body's own convergence, measured on two
//! coarse probes of its static sag under gravity) or from a frame budget (a probe's step timed
//! on the backend that will run the body).

use super::{EfgBody, SolverSettings};
use crate::error::{EfgError, Result};
use crate::model::EfgModel;

/// What [`cell_size_for_accuracy`] measured and chose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AccuracyEstimate {
    /// The cell size chosen (m).
    pub cell_size: f64,
    /// The probes' cell sizes (m).
    pub probe_cell_size: [f64; 2],
    /// The probes' cells.
    pub probe_cells: [usize; 2],
    /// The probes' compliance, `sum m g . u` of the static sag (J).
    pub probe_compliance: [f64; 2],
    /// The compliance extrapolated to `h -> 0` (J).
    pub limit: f64,
    /// The constant `C` of the error model `W(h) = W* + C h^2`.
    pub constant: f64,
}

impl AccuracyEstimate {
    /// The relative error the model predicts at cell size `h`.
    pub fn predicted_error(&self, h: f64) -> f64 {
        (self.constant * h * h / self.limit).abs()
    }
}

/// The work of gravity on a model's static sag, `sum m g . u` (J). The model must hold some
/// nodes fixed (a free body has no static sag).
pub fn static_compliance(model: EfgModel<f64>, gravity: [f64; 3]) -> Result<f64> {
    if !(0..model.node_count()).any(|i| model.is_fixed(i)) {
        return Err(EfgError::InvalidSetting(
            "an accuracy target is measured on the body's static sag: hold it with fixed nodes".into(),
        ));
    }
    if gravity.iter().all(|&g| g == 0.0) || !gravity.iter().all(|g| g.is_finite()) {
        return Err(EfgError::InvalidSetting(format!("an accuracy target needs gravity, not {gravity:?}")));
    }
    let mut b = EfgBody::new(model, SolverSettings::default())?;
    b.set_gravity(gravity)?;
    b.solve_static(20_000, 1e-10)?;
    Ok(b.model()
        .masses()
        .iter()
        .zip(b.displacements())
        .map(|(m, u)| m * (0..3).map(|k| gravity[k] * u[k]).sum::<f64>())
        .sum())
}

/// The cell size whose static-sag error (relative, in compliance) is estimated at `target`:
/// `build(h)` builds the body at cell size `h` (with its fixed nodes), `volume` is its volume.
/// Two probes of about 800 and 3,200 cells are solved statically; their compliance taken as
/// `W* + C h^2` (the rate `tests/cantilever.rs` measures) gives `C` and `W*`, and `h` follows
/// from `|C| h^2 / |W*| = target`, kept between the coarse probe's and a million cells'. The
/// estimate errs on the fine side at these coarse probes (the realised error comes out below the
/// target; measured on rapier's clamped beam: docs/BENCHMARKS.md §8): it is pre-asymptotic, and
/// fitting the rate from a third probe was tried and is unreliable there, where the grid's
/// alignment with the boundary changes from one probe to the next.
pub fn cell_size_for_accuracy(
    build: impl Fn(f64) -> Result<EfgModel<f64>>,
    volume: f64,
    gravity: [f64; 3],
    target: f64,
) -> Result<AccuracyEstimate> {
    if !(target.is_finite() && target > 0.0 && target < 1.0) {
        return Err(EfgError::InvalidSetting(format!("accuracy target {target} (a relative error in (0, 1))")));
    }
    if !(volume.is_finite() && volume > 0.0) {
        return Err(EfgError::InvalidSetting(format!("volume {volume}")));
    }
    let h1 = (volume / 800.0).cbrt();
    let h2 = (volume / 3200.0).cbrt();
    let (m1, m2) = (build(h1)?, build(h2)?);
    let probe_cells = [m1.cell_count(), m2.cell_count()];
    let (w1, w2) = (static_compliance(m1, gravity)?, static_compliance(m2, gravity)?);
    if !(w1.is_finite() && w2.is_finite()) || w2 == 0.0 {
        return Err(EfgError::InvalidSetting(format!("accuracy probes gave no sag ({w1}, {w2})")));
    }
    let constant = (w1 - w2) / (h1 * h1 - h2 * h2);
    let limit = w2 - constant * h2 * h2;
    let h_min = (volume / 1e6).cbrt();
    let cell_size = if constant == 0.0 { h1 } else { (target * limit.abs() / constant.abs()).sqrt().clamp(h_min, h1) };
    Ok(AccuracyEstimate {
        cell_size,
        probe_cell_size: [h1, h2],
        probe_cells,
        probe_compliance: [w1, w2],
        limit,
        constant,
    })
}

/// What [`cell_size_for_budget`] measured and chose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BudgetEstimate {
    /// The cell size chosen (m).
    pub cell_size: f64,
    /// Cells of the probe.
    pub probe_cells: usize,
    /// The probe's step time (ms, the median of three after a warm-up).
    pub probe_ms: f64,
    /// The probe's CG iterations (median).
    pub probe_iterations: usize,
    /// Whether the probe's solve ran into the iteration cap.
    pub capped: bool,
    /// The cells the budget allows, by [`cells_for_budget`].
    pub target_cells: f64,
}

/// The cells whose step fits `budget_ms`, from a probe of `probe_cells` cells whose step took
/// `probe_ms`: a step converged to the tolerance costs as `cells^(4/3)` (Jacobi's iterations
/// grow as `1/h`), so the cells grow as the budget's ratio to the probe's time to the power
/// 3/4; where the probe ran into the iteration cap (`capped`), linearly. Kept between 300 and a
/// million cells. (Where the automatic preconditioner later chooses multigrid, whose iterations
/// do not grow, the step comes out cheaper than this.)
pub fn cells_for_budget(probe_cells: usize, probe_ms: f64, capped: bool, budget_ms: f64) -> f64 {
    let ratio = budget_ms / probe_ms.max(1e-4);
    let grow = if capped { ratio } else { ratio.powf(0.75) };
    (probe_cells as f64 * grow).clamp(300.0, 1e6)
}

/// The cell size whose dynamic step (1/60 s, under `gravity`, with `settings`) fits `budget_ms`,
/// on the backend that will run the body: a probe of about 1,500 cells (`build(h)` builds the
/// body at cell size `h`, with its fixed nodes) is stepped four times on the GPU of `gpu`, or on
/// the CPU where it is `None`, and the median of the last three steps scaled by
/// [`cells_for_budget`] to the body's `volume`. The result is 5% coarser than the estimate, to
/// leave the frame its other work.
pub fn cell_size_for_budget(
    build: impl Fn(f64) -> Result<EfgModel<f32>>,
    volume: f64,
    settings: SolverSettings,
    gravity: [f64; 3],
    gpu: Option<&crate::gpu::GpuContext>,
    budget_ms: f64,
) -> Result<BudgetEstimate> {
    if !(budget_ms.is_finite() && budget_ms > 0.0) {
        return Err(EfgError::InvalidSetting(format!("frame budget {budget_ms} ms")));
    }
    if !(volume.is_finite() && volume > 0.0) {
        return Err(EfgError::InvalidSetting(format!("volume {volume}")));
    }
    let h0 = (volume / 1500.0).cbrt();
    let dt = 1.0 / 60.0;
    let (mut times, mut its) = (Vec::new(), Vec::new());
    let mut model = build(h0)?;
    let probe_cells = model.cell_count();
    match gpu {
        Some(ctx) => {
            let mut solver = crate::gpu::GpuSolver::new(ctx, &mut model, settings)?;
            let mut u = Vec::new();
            for k in 0..4 {
                let t = std::time::Instant::now();
                let s = solver.step(ctx, &model, dt, gravity, &mut u)?;
                if k > 0 {
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                    its.push(s.iterations);
                }
            }
        }
        None => {
            let mut b = EfgBody::new(model, settings)?;
            b.set_gravity(gravity)?;
            for k in 0..4 {
                let s = b.step(dt)?;
                if k > 0 {
                    times.push(s.total_ms);
                    its.push(s.iterations);
                }
            }
        }
    }
    times.sort_by(f64::total_cmp);
    its.sort_unstable();
    let (probe_ms, probe_iterations) = (times[1], its[1]);
    let capped = probe_iterations >= settings.max_iterations;
    let target_cells = cells_for_budget(probe_cells, probe_ms, capped, budget_ms);
    Ok(BudgetEstimate {
        cell_size: (volume / target_cells).cbrt() * 1.05,
        probe_cells,
        probe_ms,
        probe_iterations,
        capped,
        target_cells,
    })
}

#[cfg(test)]
mod budget_tests {
    use super::*;

    /// Invariant: the budget's cells scale as `(budget / probe)^(3/4)` for a converged probe and
    /// linearly for a capped one, from the probe's cells, and stay within [300, 1e6]. Exact
    /// arithmetic (the tolerance is f64 round-off).
    #[test]
    fn the_cells_a_budget_allows_follow_the_cost_of_a_converged_step() {
        let c = cells_for_budget(1500, 2.0, false, 32.0);
        assert!((c - 1500.0 * 16f64.powf(0.75)).abs() < 1e-9, "{c}");
        assert!((cells_for_budget(1500, 2.0, true, 32.0) - 24_000.0).abs() < 1e-9);
        assert_eq!(cells_for_budget(1500, 2.0, false, 1e-6), 300.0);
        assert_eq!(cells_for_budget(1500, 1e-9, true, 1e9), 1e6);
        // a slower probe for the same budget allows fewer cells
        assert!(cells_for_budget(1500, 4.0, false, 32.0) < c);
    }
}
