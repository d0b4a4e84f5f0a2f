//! MLS consistency on random, jittered node clouds: partition of unity, linear reproduction and
//! their gradient identities.
//!
//! Tolerances (REFERENCES.md): 1e-12 in f64 and 1e-5 in f32. They come from the unit roundoff
//! (1.1e-16, 6e-8) times the condition number of the scaled moment matrix (at most ~1e3 for
//! these clouds) times a small constant; the shifted, scaled basis is what keeps the condition
//! number independent of where the cloud sits in the world, which the offset cloud checks.

use bevy_efg::model::mls::shape_functions;
use bevy_efg::prelude::*;

/// xorshift64*: deterministic pseudo-random numbers in [0, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Worst violation of the four identities over many random points of random jittered clouds, in
/// units scaled by the support `d` (so that every quantity is O(1)).
fn worst_violation<T: Real>(offset: f64, weight: WeightFunction, seed: u64) -> (f64, usize) {
    let mut rng = Rng(seed);
    let mut worst: f64 = 0.0;
    let mut evaluated = 0;
    for _cloud in 0..20 {
        let spacing = 0.01 + 0.02 * rng.next();
        let jitter = 0.35 * rng.next();
        let mut nodes = Vec::new();
        for k in 0..6 {
            for j in 0..6 {
                for i in 0..6 {
                    let mut p = [i as f64, j as f64, k as f64];
                    for c in p.iter_mut() {
                        *c = (*c + jitter * (2.0 * rng.next() - 1.0)) * spacing + offset;
                    }
                    nodes.push(p);
                }
            }
        }
        let d = spacing * (1.6 + 1.2 * rng.next());
        for _ in 0..50 {
            let x = [0, 1, 2].map(|_| offset + spacing * (1.5 + 2.0 * rng.next()));
            let xt: [T; 3] = x.map(T::from_f64);
            let support: Vec<[T; 3]> = nodes
                .iter()
                .filter(|p| (0..3).map(|a| (p[a] - x[a]).powi(2)).sum::<f64>() < d * d)
                .map(|p| p.map(T::from_f64))
                .collect();
            let mut phi = vec![T::ZERO; support.len()];
            let mut grad = vec![[T::ZERO; 3]; support.len()];
            shape_functions(xt, &support, T::from_f64(d), weight, 1e8, &mut phi, &mut grad)
                .expect("a jittered cloud at >= 1.6 spacings always supports a linear basis");
            // Work in f64 on the returned values, relative to the evaluation point.
            let mut sum_phi = 0.0;
            let mut lin = [0.0; 3];
            let mut sum_grad = [0.0; 3];
            let mut grad_x = [[0.0; 3]; 3];
            for (n, p) in support.iter().enumerate() {
                let dx = [0, 1, 2].map(|a| (p[a].to_f64() - xt[a].to_f64()) / d);
                let ph = phi[n].to_f64();
                let g = grad[n].map(|v| v.to_f64() * d);
                sum_phi += ph;
                for a in 0..3 {
                    lin[a] += ph * dx[a];
                    sum_grad[a] += g[a];
                    for b in 0..3 {
                        grad_x[a][b] += g[a] * dx[b];
                    }
                }
            }
            let mut v = (sum_phi - 1.0).abs();
            for a in 0..3 {
                v = v.max(lin[a].abs()).max(sum_grad[a].abs());
                for b in 0..3 {
                    let id = if a == b { 1.0 } else { 0.0 };
                    v = v.max((grad_x[a][b] - id).abs());
                }
            }
            worst = worst.max(v);
            evaluated += 1;
        }
    }
    (worst, evaluated)
}

/// f64: all four identities to 1e-12, near the origin and 100 m away, for both weights.
#[test]
fn consistency_f64() {
    for w in [WeightFunction::CubicSpline, WeightFunction::QuarticSpline] {
        for offset in [0.0, 100.0] {
            let (worst, n) = worst_violation::<f64>(offset, w, 7);
            println!("f64 {w:?} offset {offset}: worst {worst:.2e} over {n} points");
            assert!(worst < 1e-12, "{w:?} at offset {offset}: {worst:e}");
        }
    }
}

/// f32: all four identities to 1e-5 near the origin. At 100 m the f32 coordinates themselves
/// carry 100 * 6e-8 = 6e-6 m of rounding, which relative to a 1-3 cm support is ~5e-4: the
/// identities then hold to what the inputs allow (checked at 2e-3), not better.
#[test]
fn consistency_f32() {
    for w in [WeightFunction::CubicSpline, WeightFunction::QuarticSpline] {
        let (worst, n) = worst_violation::<f32>(0.0, w, 11);
        println!("f32 {w:?}: worst {worst:.2e} over {n} points");
        assert!(worst < 1e-5, "{w:?}: {worst:e}");
    }
    let (worst, _) = worst_violation::<f32>(100.0, WeightFunction::CubicSpline, 11);
    println!("f32 at 100 m: worst {worst:.2e}");
    assert!(worst < 2e-3, "{worst:e}");
}

/// The rows stored in a built model (jittered nodes, both quadratures) satisfy the same
/// identities at their integration points, to 1e-12 (f64).
#[test]
fn stored_rows_are_consistent() {
    for q in [Quadrature::OnePoint, Quadrature::Gauss2] {
        let shape = Shape::Sphere { center: [0.1, 0.2, 0.3], radius: 0.05 };
        let settings = BuildSettings::new(0.01).quadrature(q).jitter(0.2, 3);
        let m = EfgModel::<f64>::build(&shape, Material::soft_tissue(), &settings).unwrap();
        let mut worst: f64 = 0.0;
        let d = m.support_radius();
        for p in 0..m.point_count() {
            let x = m.point_positions()[p];
            let mut s = 0.0;
            let mut gx = [[0.0; 3]; 3];
            for ((&n, &ph), g) in
                m.point_nodes().row(p).iter().zip(m.shape_values().row(p)).zip(m.shape_gradients().row(p))
            {
                let xn = m.node_positions()[n as usize];
                s += ph;
                for a in 0..3 {
                    for b in 0..3 {
                        gx[a][b] += g[a] * (xn[b] - x[b]);
                    }
                }
                let _ = d;
            }
            worst = worst.max((s - 1.0).abs());
            for a in 0..3 {
                for b in 0..3 {
                    worst = worst.max((gx[a][b] - if a == b { 1.0 } else { 0.0 }).abs());
                }
            }
        }
        println!("{q:?}: {} points, worst {worst:.2e}", m.point_count());
        assert!(worst < 1e-12, "{q:?}: {worst:e}");
    }
}
