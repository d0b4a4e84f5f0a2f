//! What the core (Bevy-free) benchmark examples share: the paper's torus and the cell size that
//! gives it about a number of cells.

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
