//! Picking a resolution from an accuracy target: the body's own convergence, measured on two
//! coarse probes of its static sag under gravity.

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
