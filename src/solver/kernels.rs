//! The matrix-free kernels of the CPU step: per-point forces into per-slot buffers (pass 1),
//! gathered per node over the inverse adjacency (pass 2). No two threads ever add into the same
//! value, so the result does not depend on the thread count.

use rayon::prelude::*;

use crate::math::{Mat3, Real, Vec3, mat_mul, mat_t_mul, zero33};
use crate::model::EfgModel;

/// Points per rayon task: large enough to amortise scheduling, small enough to balance 2 cores.
const POINT_GRAIN: usize = 256;
/// Nodes per rayon task.
pub(crate) const NODE_GRAIN: usize = 512;

/// The strain of `grad` (the displacement gradient `H = sum p_n (x) grad phi_n`), in the rotated
/// frame `R^T H` when `rot` is given, with the rest term `sym(R^T) - I` when `rest` is set.
#[inline(always)]
fn strain<T: Real>(h: &Mat3<T>, rot: Option<&Mat3<T>>, rest: bool) -> Mat3<T> {
    let half = T::from_f64(0.5);
    let m = match rot {
        Some(r) => {
            let mut m = mat_t_mul(r, h);
            if rest {
                for a in 0..3 {
                    for b in 0..3 {
                        m[a][b] += r[b][a];
                    }
                    m[a][a] -= T::ONE;
                }
            }
            m
        }
        None => *h,
    };
    let mut e = zero33();
    for a in 0..3 {
        for b in 0..3 {
            e[a][b] = half * (m[a][b] + m[b][a]);
        }
    }
    e
}

#[inline(always)]
fn stress<T: Real>(e: &Mat3<T>, lambda: T, mu: T) -> Mat3<T> {
    let tr = e[0][0] + e[1][1] + e[2][2];
    let two_mu = mu + mu;
    let mut s = zero33();
    for a in 0..3 {
        for b in 0..3 {
            s[a][b] = two_mu * e[a][b];
        }
        s[a][a] += lambda * tr;
    }
    s
}

/// Per-point quantities of one evaluation.
#[derive(Clone, Copy)]
struct PointState<T: Real> {
    h: Mat3<T>,
    ubar: Vec3<T>,
}

#[inline(always)]
fn gather_point<T: Real>(model: &EfgModel<T>, p: usize, u: &[Vec3<T>]) -> PointState<T> {
    let nodes = model.point_nodes.row(p);
    let phi = model.phi.row(p);
    let grad = model.grad.row(p);
    let mut h = zero33();
    let mut ubar = [T::ZERO; 3];
    for s in 0..nodes.len() {
        let un = u[nodes[s] as usize];
        let g = grad[s];
        for a in 0..3 {
            h[a][0] += un[a] * g[0];
            h[a][1] += un[a] * g[1];
            h[a][2] += un[a] * g[2];
            ubar[a] += phi[s] * un[a];
        }
    }
    PointState { h, ubar }
}

/// Pass 1: for every point, the force it exerts on each node of its row, written to
/// `slots[point * capacity + slot]`. The force is `-dE/du` of the elastic energy
/// (linear or corotated with the fixed rotations `rot`) plus the hourglass penalty.
pub(crate) fn point_forces<T: Real>(
    model: &EfgModel<T>,
    rot: Option<&[Mat3<T>]>,
    u: &[Vec3<T>],
    rest: bool,
    slots: &mut [Vec3<T>],
) {
    let cap = model.point_nodes.capacity();
    slots.par_chunks_mut(cap).with_min_len(POINT_GRAIN).enumerate().for_each(|(p, out)| {
        point_dispatch(model, p, rot.map(|r| &r[p]), u, rest, out);
    });
}

/// Point `p`'s forces alone (pass 1 for one point, linear, no rest term) into `out` (its row's
/// slots): what assembling a small level's matrix point by point probes.
pub(crate) fn point_forces_one<T: Real>(model: &EfgModel<T>, p: usize, u: &[Vec3<T>], out: &mut [Vec3<T>]) {
    point_dispatch(model, p, None, u, false, out);
}

/// Point `p`'s corotated forces alone into `out` (its row's slots), its rotation taken from
/// `u` itself (the polar factor of its deformation gradient, as the solver's own rotations
/// are at the start of a step): the force a point of a body whose rotations live elsewhere (on
/// the device) puts on its nodes. The linear forces of a point that turned with its piece are
/// the rotation's spurious strain, not the tissue's pull.
pub(crate) fn point_forces_corotated_one<T: Real>(model: &EfgModel<T>, p: usize, u: &[Vec3<T>], out: &mut [Vec3<T>]) {
    match point_rotation(model, p, u) {
        Some(r) => point_dispatch(model, p, Some(&crate::math::cast33(&r)), u, true, out),
        // a degenerate gradient (an inverted point): the linear force
        None => point_dispatch(model, p, None, u, false, out),
    }
}

/// The rotation of point `p` under `u`: the polar factor of its deformation gradient
/// `I + sum u_n grad_n^T` (`None` where the gradient is degenerate).
pub(crate) fn point_rotation<T: Real>(model: &EfgModel<T>, p: usize, u: &[Vec3<T>]) -> Option<Mat3<f64>> {
    let mut f = [[0.0f64; 3]; 3];
    for (&n, g) in model.point_nodes.row(p).iter().zip(model.grad.row(p)) {
        for a in 0..3 {
            for b in 0..3 {
                f[a][b] += u[n as usize][a].to_f64() * g[b].to_f64();
            }
        }
    }
    for (a, row) in f.iter_mut().enumerate() {
        row[a] += 1.0;
    }
    crate::math::polar_rotation(&f)
}

/// [`point_kernel`] with the smallest row bound that fits point `p`'s row.
#[inline(always)]
fn point_dispatch<T: Real>(
    model: &EfgModel<T>,
    p: usize,
    rot: Option<&Mat3<T>>,
    u: &[Vec3<T>],
    rest: bool,
    out: &mut [Vec3<T>],
) {
    let n = model.point_nodes.len(p);
    if n <= 8 {
        point_kernel::<T, 8>(model, p, rot, u, rest, out);
    } else if n <= 16 {
        point_kernel::<T, 16>(model, p, rot, u, rest, out);
    } else if n <= 32 {
        point_kernel::<T, 32>(model, p, rot, u, rest, out);
    } else {
        point_kernel::<T, 64>(model, p, rot, u, rest, out);
    }
}

/// One point's forces. `N` bounds the row length (so the per-slot residuals live in a small
/// stack array).
#[inline(always)]
fn point_kernel<T: Real, const N: usize>(
    model: &EfgModel<T>,
    p: usize,
    rot: Option<&Mat3<T>>,
    u: &[Vec3<T>],
    rest: bool,
    out: &mut [Vec3<T>],
) {
    let nodes = model.point_nodes.row(p);
    let n = nodes.len();
    let phi = model.phi.row(p);
    let grad = model.grad.row(p);
    let xc = model.point_pos[p];
    let z = T::ZERO;
    // Displacement gradient H[a][b] = sum u_a g_b, and the MLS value ubar.
    let mut h = zero33();
    let mut ubar = [z; 3];
    for ((&node, g), &f) in nodes.iter().zip(grad).zip(phi) {
        let un = u[node as usize];
        for a in 0..3 {
            h[a][0] += un[a] * g[0];
            h[a][1] += un[a] * g[1];
            h[a][2] += un[a] * g[2];
            ubar[a] += f * un[a];
        }
    }
    let e = strain(&h, rot, rest);
    let sig = stress(&e, model.lambda, model.mu);
    let pk = match rot {
        Some(r) => mat_mul(r, &sig),
        None => sig,
    };
    let v = model.point_volume[p] * model.point_scale[p];
    let mut t = zero33();
    for a in 0..3 {
        for b in 0..3 {
            t[a][b] = -v * pk[a][b];
        }
    }
    let k = model.point_stab[p];
    let out = &mut out[..n];
    if k > z && model.point_symmetric[p] {
        // Symmetric 8-corner row: dx_n = 2h^2 grad_n, S0 = S1 = 0, so
        // f_n = t g_n - k (u_n - ubar - H dx_n) = (t + 2 h^2 k H) g_n - k (u_n - ubar).
        let c = T::from_f64(2.0 * model.grid.cell_size * model.grid.cell_size) * k;
        for a in 0..3 {
            for b in 0..3 {
                t[a][b] += c * h[a][b];
            }
        }
        for ((o, g), &node) in out.iter_mut().zip(grad).zip(nodes) {
            let un = u[node as usize];
            for a in 0..3 {
                o[a] = t[a][0] * g[0] + t[a][1] * g[1] + t[a][2] * g[2] - k * (un[a] - ubar[a]);
            }
        }
    } else if k > z {
        // Residual of the linear fit, r = u - ubar - H dx, kept as -k r.
        let mut kr = [[z; 3]; N];
        let mut s0 = [z; 3];
        for (s, &node) in nodes.iter().enumerate() {
            let un = u[node as usize];
            let xn = model.node_rest[node as usize];
            let dx = [xn[0] - xc[0], xn[1] - xc[1], xn[2] - xc[2]];
            for a in 0..3 {
                let r = un[a] - ubar[a] - (h[a][0] * dx[0] + h[a][1] * dx[1] + h[a][2] * dx[2]);
                kr[s][a] = k * r;
            }
            // t += k S1 (S1 = sum r dx^T), s0 = k S0 (S0 = sum r)
            for a in 0..3 {
                s0[a] += kr[s][a];
                t[a][0] += kr[s][a] * dx[0];
                t[a][1] += kr[s][a] * dx[1];
                t[a][2] += kr[s][a] * dx[2];
            }
        }
        for (s, ((o, g), &f)) in out.iter_mut().zip(grad).zip(phi).enumerate() {
            for a in 0..3 {
                o[a] = t[a][0] * g[0] + t[a][1] * g[1] + t[a][2] * g[2] + f * s0[a] - kr[s][a];
            }
        }
    } else {
        for (o, g) in out.iter_mut().zip(grad) {
            for a in 0..3 {
                o[a] = t[a][0] * g[0] + t[a][1] * g[1] + t[a][2] * g[2];
            }
        }
    }
}

/// Pass 2: `f[node] = sum of its slots`, in the fixed order of the inverse adjacency.
pub(crate) fn gather<T: Real>(model: &EfgModel<T>, slots: &[Vec3<T>], f: &mut [Vec3<T>]) {
    f.par_iter_mut().with_min_len(NODE_GRAIN).enumerate().for_each(|(i, fi)| {
        let mut acc = [T::ZERO; 3];
        for &s in model.node_slots.row(i) {
            let v = slots[s as usize];
            acc[0] += v[0];
            acc[1] += v[1];
            acc[2] += v[2];
        }
        *fi = acc;
    });
}

/// Elastic energy of displacement `u` (with the rest term when corotated).
pub(crate) fn elastic_energy<T: Real>(model: &EfgModel<T>, rot: Option<&[Mat3<T>]>, u: &[Vec3<T>]) -> f64 {
    let (lambda, mu) = (model.lambda.to_f64(), model.mu.to_f64());
    let parts: Vec<f64> = (0..model.point_count())
        .into_par_iter()
        .with_min_len(POINT_GRAIN)
        .map(|p| {
            let st = gather_point(model, p, u);
            let e = strain(&st.h, rot.map(|r| &r[p]), rot.is_some());
            let mut ee = 0.0;
            let mut tr = 0.0;
            for a in 0..3 {
                tr += e[a][a].to_f64();
                for b in 0..3 {
                    ee += e[a][b].to_f64().powi(2);
                }
            }
            let mut w = (model.point_volume[p] * model.point_scale[p]).to_f64() * (mu * ee + 0.5 * lambda * tr * tr);
            let k = model.point_stab[p].to_f64();
            if k > 0.0 {
                let xc = model.point_pos[p];
                for &n in model.point_nodes.row(p) {
                    let xn = model.node_rest[n as usize];
                    let un = u[n as usize];
                    for a in 0..3 {
                        let mut lin = st.ubar[a];
                        for b in 0..3 {
                            lin += st.h[a][b] * (xn[b] - xc[b]);
                        }
                        w += 0.5 * k * (un[a] - lin).to_f64().powi(2);
                    }
                }
            }
            w
        })
        .collect();
    parts.iter().sum()
}

/// The stiffness diagonal's contribution of slot `i` of point `p` (unrotated).
fn slot_diagonal<T: Real>(model: &EfgModel<T>, p: usize, i: usize) -> [f64; 3] {
    let (lambda, mu) = (model.lambda.to_f64(), model.mu.to_f64());
    let nodes = model.point_nodes.row(p);
    let phi = model.phi.row(p);
    let g = model.grad.row(p)[i].map(|x| x.to_f64());
    let v = (model.point_volume[p] * model.point_scale[p]).to_f64();
    let k = model.point_stab[p].to_f64();
    let xc = model.point_pos[p];
    let gg = g[0] * g[0] + g[1] * g[1] + g[2] * g[2];
    // Stabilisation: d r_n / d u_i = delta_ni - phi_i - grad_i . (x_n - x_c).
    let mut stab = 0.0;
    if k > 0.0 {
        for (s, &n) in nodes.iter().enumerate() {
            let xn = model.node_rest[n as usize];
            let mut c = if s == i { 1.0 } else { 0.0 } - phi[i].to_f64();
            for b in 0..3 {
                c -= g[b] * (xn[b] - xc[b]).to_f64();
            }
            stab += c * c;
        }
    }
    [0, 1, 2].map(|a| v * (mu * gg + (lambda + mu) * g[a] * g[a]) + k * stab)
}

/// The diagonal of the (unrotated) stiffness matrix at node `n`: the Jacobi preconditioner's
/// stiffness part.
pub(crate) fn node_diagonal<T: Real>(model: &EfgModel<T>, n: usize) -> Vec3<T> {
    let cap = model.point_nodes.capacity();
    let mut acc = [0.0; 3];
    for &s in model.node_slots.row(n) {
        let d = slot_diagonal(model, s as usize / cap, s as usize % cap);
        for a in 0..3 {
            acc[a] += d[a];
        }
    }
    acc.map(T::from_f64)
}

/// The stiffness diagonal of every node.
pub(crate) fn stiffness_diagonal<T: Real>(model: &EfgModel<T>) -> Vec<Vec3<T>> {
    (0..model.node_count()).into_par_iter().with_min_len(NODE_GRAIN).map(|n| node_diagonal(model, n)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prelude::*;

    /// The fast path for symmetric rows (S0 = S1 = 0 and dx = 2h^2 grad phi by construction)
    /// gives the same product as the full formula, to 1e-12 of the force scale (f64 round-off).
    #[test]
    fn symmetric_shortcut_matches_full_formula() {
        let shape = Shape::Sphere { center: [0.0; 3], radius: 0.05 };
        let mut m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &BuildSettings::new(0.01)).unwrap();
        let count = m.point_symmetric.iter().filter(|s| **s).count();
        assert!(count > m.point_count() / 2, "{count} of {}", m.point_count());
        let u: Vec<[f64; 3]> =
            m.node_positions().iter().map(|x| [x[1] * x[2] * 40.0, x[0] * x[0] * 30.0, x[2].sin()]).collect();
        let mut slots = vec![[0.0; 3]; m.point_count() * m.point_nodes.capacity()];
        let mut fast = vec![[0.0; 3]; u.len()];
        point_forces(&m, None, &u, false, &mut slots);
        gather(&m, &slots, &mut fast);
        m.point_symmetric.iter_mut().for_each(|s| *s = false);
        let mut full = vec![[0.0; 3]; u.len()];
        point_forces(&m, None, &u, false, &mut slots);
        gather(&m, &slots, &mut full);
        let scale = full.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
        let diff =
            fast.iter().zip(&full).flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs())).fold(0.0, f64::max);
        assert!(diff <= 1e-12 * scale, "{diff:e} vs {scale:e}");
    }
}
