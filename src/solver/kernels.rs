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
    let (lambda, mu) = (model.lambda, model.mu);
    slots.par_chunks_mut(cap).with_min_len(POINT_GRAIN).enumerate().for_each(|(p, out)| {
        let nodes = model.point_nodes.row(p);
        let n = nodes.len();
        let phi = model.phi.row(p);
        let grad = model.grad.row(p);
        let st = gather_point(model, p, u);
        let r = rot.map(|r| &r[p]);
        let e = strain(&st.h, r, rest);
        let sig = stress(&e, lambda, mu);
        let pk = match r {
            Some(r) => mat_mul(r, &sig),
            None => sig,
        };
        let v = model.point_volume[p];
        let k = model.point_stab[p];
        // t = -V P (+ k S1 below); force_n = t grad_n + k phi_n S0 - k r_n
        let mut t = zero33();
        for a in 0..3 {
            for b in 0..3 {
                t[a][b] = -v * pk[a][b];
            }
        }
        if k > T::ZERO {
            let xc = model.point_pos[p];
            let mut res = [[T::ZERO; 3]; 64];
            let res = &mut res[..n.min(64)];
            let mut s0 = [T::ZERO; 3];
            for s in 0..res.len() {
                let xn = model.node_rest[nodes[s] as usize];
                let dx = [xn[0] - xc[0], xn[1] - xc[1], xn[2] - xc[2]];
                let un = u[nodes[s] as usize];
                for a in 0..3 {
                    let lin = st.ubar[a] + st.h[a][0] * dx[0] + st.h[a][1] * dx[1] + st.h[a][2] * dx[2];
                    let ra = un[a] - lin;
                    res[s][a] = ra;
                    s0[a] += ra;
                    t[a][0] += k * ra * dx[0];
                    t[a][1] += k * ra * dx[1];
                    t[a][2] += k * ra * dx[2];
                }
            }
            for s in 0..res.len() {
                let g = grad[s];
                for a in 0..3 {
                    out[s][a] = t[a][0] * g[0] + t[a][1] * g[1] + t[a][2] * g[2] + k * (phi[s] * s0[a] - res[s][a]);
                }
            }
        } else {
            for s in 0..n {
                let g = grad[s];
                for a in 0..3 {
                    out[s][a] = t[a][0] * g[0] + t[a][1] * g[1] + t[a][2] * g[2];
                }
            }
        }
    });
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
            let mut w = model.point_volume[p].to_f64() * (mu * ee + 0.5 * lambda * tr * tr);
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

/// The diagonal of the (unrotated) stiffness matrix, per node and component: the Jacobi
/// preconditioner's stiffness part.
pub(crate) fn stiffness_diagonal<T: Real>(model: &EfgModel<T>) -> Vec<Vec3<T>> {
    let cap = model.point_nodes.capacity();
    let (lambda, mu) = (model.lambda.to_f64(), model.mu.to_f64());
    let mut per_slot = vec![[0.0f64; 3]; model.point_count() * cap];
    per_slot.par_chunks_mut(cap).with_min_len(POINT_GRAIN).enumerate().for_each(|(p, out)| {
        let nodes = model.point_nodes.row(p);
        let phi = model.phi.row(p);
        let grad = model.grad.row(p);
        let v = model.point_volume[p].to_f64();
        let k = model.point_stab[p].to_f64();
        let xc = model.point_pos[p];
        for i in 0..nodes.len() {
            let g = grad[i].map(|x| x.to_f64());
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
            for a in 0..3 {
                out[i][a] = v * (mu * gg + (lambda + mu) * g[a] * g[a]) + k * stab;
            }
        }
    });
    (0..model.node_count())
        .map(|i| {
            let mut acc = [0.0; 3];
            for &s in model.node_slots.row(i) {
                for a in 0..3 {
                    acc[a] += per_slot[s as usize][a];
                }
            }
            acc.map(T::from_f64)
        })
        .collect()
}
