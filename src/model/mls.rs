//! Moving-least-squares shape functions with a linear basis.
//!
//! The basis is shifted to the evaluation point and scaled by the support size,
//! `p(y) = [1, (y - x)/d]`, so the 4x4 moment matrix stays well conditioned in f32 whatever the
//! body's position in the world. Values and gradients follow Belytschko et al. (1994):
//! `phi_I = gamma^T p_I w_I` with `A gamma = p(x)`, and
//! `d_k phi_I = (d_k gamma)^T p_I w_I + gamma^T p_I d_k w_I`, `A d_k gamma = d_k p - d_k A gamma`.

use crate::math::{Real, Vec3};

/// The MLS weight function of `r = |x - x_I| / d`.
#[cfg_attr(feature = "plugin", derive(bevy::reflect::Reflect))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightFunction {
    /// Cubic spline: `2/3 - 4r^2 + 4r^3` (r <= 1/2), `4/3 - 4r + 4r^2 - 4/3 r^3` (r <= 1).
    #[default]
    CubicSpline,
    /// Quartic spline: `1 - 6r^2 + 8r^3 - 3r^4`.
    QuarticSpline,
}

impl WeightFunction {
    /// The weight and its derivative with respect to `r`; zero for `r >= 1`.
    #[inline]
    pub fn eval<T: Real>(self, r: T) -> (T, T) {
        let c = T::from_f64;
        if r >= T::ONE {
            return (T::ZERO, T::ZERO);
        }
        match self {
            WeightFunction::CubicSpline => {
                if r <= c(0.5) {
                    (c(2.0 / 3.0) - c(4.0) * r * r + c(4.0) * r * r * r, -c(8.0) * r + c(12.0) * r * r)
                } else {
                    (
                        c(4.0 / 3.0) - c(4.0) * r + c(4.0) * r * r - c(4.0 / 3.0) * r * r * r,
                        -c(4.0) + c(8.0) * r - c(4.0) * r * r,
                    )
                }
            }
            WeightFunction::QuarticSpline => {
                let r2 = r * r;
                (
                    T::ONE - c(6.0) * r2 + c(8.0) * r2 * r - c(3.0) * r2 * r2,
                    -c(12.0) * r + c(24.0) * r2 - c(12.0) * r2 * r,
                )
            }
        }
    }
}

/// Why a moment matrix was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum MlsError {
    /// Fewer than 4 nodes with a positive weight.
    TooFewNodes(usize),
    /// The 1-norm condition number exceeds the bound (coplanar or nearly coplanar nodes).
    IllConditioned(f64),
}

impl std::fmt::Display for MlsError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MlsError::TooFewNodes(n) => write!(f, "has only {n} supporting nodes (4 needed)"),
            MlsError::IllConditioned(k) => write!(f, "is singular or ill-conditioned (condition number {k:.3e})"),
        }
    }
}

/// Inverts a symmetric 4x4 matrix by Cholesky; `None` if not positive definite.
fn cholesky_inverse<T: Real>(a: &[[T; 4]; 4]) -> Option<[[T; 4]; 4]> {
    let mut l = [[T::ZERO; 4]; 4];
    for i in 0..4 {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s <= T::ZERO || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut inv = [[T::ZERO; 4]; 4];
    for col in 0..4 {
        // forward L y = e_col, then back L^T x = y
        let mut y = [T::ZERO; 4];
        for i in 0..4 {
            let mut s = if i == col { T::ONE } else { T::ZERO };
            for k in 0..i {
                s -= l[i][k] * y[k];
            }
            y[i] = s / l[i][i];
        }
        let mut x = [T::ZERO; 4];
        for i in (0..4).rev() {
            let mut s = y[i];
            for k in i + 1..4 {
                s -= l[k][i] * x[k];
            }
            x[i] = s / l[i][i];
        }
        for i in 0..4 {
            inv[i][col] = x[i];
        }
    }
    Some(inv)
}

fn norm1<T: Real>(a: &[[T; 4]; 4]) -> T {
    let mut best = T::ZERO;
    for j in 0..4 {
        let s: T = (0..4).map(|i| a[i][j].abs()).sum();
        best = best.max(s);
    }
    best
}

fn mv4<T: Real>(a: &[[T; 4]; 4], v: [T; 4]) -> [T; 4] {
    let mut o = [T::ZERO; 4];
    for i in 0..4 {
        o[i] = a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] + a[i][3] * v[3];
    }
    o
}

/// MLS shape function values `phi[i]` and gradients `grad[i]` at `x` for the nodes at
/// `nodes[i]`, all with support radius `support`.
///
/// Returns the 1-norm condition number of the (scaled) moment matrix. Fails if fewer than 4 nodes
/// have a positive weight or the condition number exceeds `max_condition`: the moment matrix is
/// then never inverted.
pub fn shape_functions<T: Real>(
    x: Vec3<T>,
    nodes: &[Vec3<T>],
    support: T,
    weight: WeightFunction,
    max_condition: f64,
    phi: &mut [T],
    grad: &mut [Vec3<T>],
) -> Result<f64, MlsError> {
    let n = nodes.len();
    debug_assert!(phi.len() >= n && grad.len() >= n);
    let inv_d = T::ONE / support;
    let mut a = [[T::ZERO; 4]; 4];
    let mut da = [[[T::ZERO; 4]; 4]; 3];
    let mut positive = 0usize;
    // First pass: weights (kept in phi temporarily), weight gradients (in grad), moment matrix.
    for i in 0..n {
        let s = [(nodes[i][0] - x[0]) * inv_d, (nodes[i][1] - x[1]) * inv_d, (nodes[i][2] - x[2]) * inv_d];
        let r = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
        let (w, dw) = weight.eval(r);
        // d w / d x_k = w'(r) * d r / d x_k, r = |x - x_I| / d => d r / d x_k = -(s_k) / (r d)
        let g = if r > T::ZERO {
            let f = -dw / (r * support);
            [f * s[0], f * s[1], f * s[2]]
        } else {
            [T::ZERO; 3]
        };
        phi[i] = w;
        grad[i] = g;
        if w > T::ZERO {
            positive += 1;
        }
        let p = [T::ONE, s[0], s[1], s[2]];
        for r_ in 0..4 {
            for c_ in 0..4 {
                let pp = p[r_] * p[c_];
                a[r_][c_] += w * pp;
                for k in 0..3 {
                    da[k][r_][c_] += g[k] * pp;
                }
            }
        }
    }
    if positive < 4 {
        return Err(MlsError::TooFewNodes(positive));
    }
    let inv = match cholesky_inverse(&a) {
        Some(inv) => inv,
        None => return Err(MlsError::IllConditioned(f64::INFINITY)),
    };
    let cond = norm1(&a).to_f64() * norm1(&inv).to_f64();
    if !(cond <= max_condition) {
        return Err(MlsError::IllConditioned(cond));
    }
    // gamma = A^-1 p(x), p(x) = e0 in the shifted basis.
    let gamma = [inv[0][0], inv[1][0], inv[2][0], inv[3][0]];
    // d_k gamma = A^-1 (d_k p - d_k A gamma), d_k p = e_{k+1} / d.
    let mut dgamma = [[T::ZERO; 4]; 3];
    for k in 0..3 {
        let dag = mv4(&da[k], gamma);
        let mut rhs = [-dag[0], -dag[1], -dag[2], -dag[3]];
        rhs[k + 1] += inv_d;
        dgamma[k] = mv4(&inv, rhs);
    }
    for i in 0..n {
        let s = [(nodes[i][0] - x[0]) * inv_d, (nodes[i][1] - x[1]) * inv_d, (nodes[i][2] - x[2]) * inv_d];
        let p = [T::ONE, s[0], s[1], s[2]];
        let w = phi[i];
        let g = grad[i];
        let gp = gamma[0] * p[0] + gamma[1] * p[1] + gamma[2] * p[2] + gamma[3] * p[3];
        phi[i] = gp * w;
        let mut out = [T::ZERO; 3];
        for k in 0..3 {
            let dgp = dgamma[k][0] * p[0] + dgamma[k][1] * p[1] + dgamma[k][2] * p[2] + dgamma[k][3] * p[3];
            out[k] = dgp * w + gp * g[k];
        }
        grad[i] = out;
    }
    Ok(cond)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both splines are 2/3 resp. 1 at r = 0, vanish with zero slope at r = 1, and the cubic's two
    /// pieces meet at r = 1/2 (value and slope), to 1e-15.
    #[test]
    fn weights_are_smooth() {
        let (w0, d0) = WeightFunction::CubicSpline.eval(0.0f64);
        assert!((w0 - 2.0 / 3.0).abs() < 1e-15 && d0 == 0.0);
        let (a, da) = WeightFunction::CubicSpline.eval(0.5f64 - 1e-12);
        let (b, db) = WeightFunction::CubicSpline.eval(0.5f64 + 1e-12);
        assert!((a - b).abs() < 1e-10 && (da - db).abs() < 1e-10);
        let (w1, d1) = WeightFunction::CubicSpline.eval(1.0f64 - 1e-9);
        assert!(w1.abs() < 1e-15 && d1.abs() < 1e-8);
        let (q1, dq1) = WeightFunction::QuarticSpline.eval(1.0f64 - 1e-9);
        assert!(q1.abs() < 1e-15 && dq1.abs() < 1e-8);
    }

    /// Coplanar nodes give a singular moment matrix, which is reported and never inverted.
    #[test]
    fn coplanar_nodes_are_refused() {
        let nodes: Vec<[f64; 3]> = (0..9).map(|i| [(i % 3) as f64 * 0.5, (i / 3) as f64 * 0.5, 0.0]).collect();
        let mut phi = vec![0.0; 9];
        let mut grad = vec![[0.0; 3]; 9];
        let r = shape_functions([0.5, 0.5, 0.0], &nodes, 1.5, WeightFunction::CubicSpline, 1e8, &mut phi, &mut grad);
        assert!(matches!(r, Err(MlsError::IllConditioned(_))), "{r:?}");
        let r =
            shape_functions([0.5, 0.5, 0.0], &nodes[..3], 1.5, WeightFunction::CubicSpline, 1e8, &mut phi, &mut grad);
        assert_eq!(r, Err(MlsError::TooFewNodes(3)));
    }
}
