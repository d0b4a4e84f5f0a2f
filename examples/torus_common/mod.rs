//! What the core (Bevy-free) benchmark examples share: the paper's torus and the cell size that
//! gives it about a number of cells, rapier's stiff beam and its beam-theory deflection.

#![allow(dead_code)]

use bevy_efg::prelude::*;

/// The paper's test case: a torus of major radius 0.3 m and tube radius 0.1 m.
pub fn torus() -> Shape {
    Shape::Torus { center: [0.0, 0.0, 0.0], major: 0.3, minor: 0.1 }
}

/// The cell size that gives about `cells` cells: start from the volume, then correct twice for
/// the boundary cells by the measured count.
pub fn cell_size_for(cells: usize) -> f64 {
    let v = 2.0 * std::f64::consts::PI.powi(2) * 0.3 * 0.01;
    let mut h = (v / cells as f64).cbrt();
    for _ in 0..2 {
        let m = EfgModel::<f32>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("build");
        h *= (m.cell_count() as f64 / cells as f64).cbrt();
    }
    h
}

/// The median (upper median for an even count).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// rapier's bench beam: L = 2 m, 0.2 x 0.2 m, clamped at x = 0 (E = 1.2e7 Pa, nu = 0,
/// rho = 100 kg/m^3 in [`stiff_beam_material`]).
pub fn stiff_beam_shape() -> Shape {
    Shape::Cuboid { min: [0.0, -0.1, -0.1], max: [2.0, 0.1, 0.1] }
}

/// The stiff beam's material.
pub fn stiff_beam_material() -> Material {
    Material::new(1.2e7, 0.0, 100.0)
}

/// The stiff beam's static tip deflection in Euler-Bernoulli plus Timoshenko shear (5/6), m.
pub fn stiff_beam_theory_tip() -> f64 {
    let (l, a, e) = (2.0f64, 0.04f64, 1.2e7f64);
    let i = 0.2f64.powi(4) / 12.0;
    let q = 100.0 * 9.81 * a;
    q * l.powi(4) / (8.0 * e * i) + q * l * l / (2.0 * 5.0 / 6.0 * e / 2.0 * a)
}
