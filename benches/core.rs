//! Criterion benches of the core's hot paths at two sizes of the paper's torus (about 1.5k and
//! 20k cells, f32, the machine's threads): the matrix-free `K p`, one implicit step (20 PCG
//! iterations, no early exit), one cut (a blade stroke through the tube, on a fresh body each
//! time) and the surface update (vertex positions from the nodal displacements).
//!
//! `cargo bench` (or `cargo bench --no-default-features` to skip building Bevy). The report's
//! figures come from the benchmark examples (`examples/benchmark.rs` and friends); these are
//! for comparing one change against another on one machine.

use std::hint::black_box;

use bevy_efg::prelude::*;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use glam::DVec3;

fn torus() -> Shape {
    Shape::Torus { center: [0.0, 0.0, 0.0], major: 0.3, minor: 0.1 }
}

/// The cell size for about `cells` cells of the torus (volume estimate; the boundary cells make
/// the count a few % off, which does not matter for a bench).
fn cell_size(cells: usize) -> f64 {
    let v = 2.0 * std::f64::consts::PI.powi(2) * 0.3 * 0.01;
    (v / cells as f64).cbrt() * 1.05
}

fn model(cells: usize) -> EfgModel<f32> {
    let h = cell_size(cells);
    let mut model = EfgModel::<f32>::build(&torus(), Material::soft_tissue(), &BuildSettings::new(h)).expect("build");
    model.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    model
}

fn settings() -> SolverSettings {
    SolverSettings::default().max_iterations(20).relative_tolerance(0.0)
}

fn body(model: EfgModel<f32>) -> EfgBody<f32> {
    let mut body = EfgBody::new(model, settings()).expect("body");
    body.set_gravity([0.0, -9.81, 0.0]).expect("gravity");
    for _ in 0..3 {
        body.step(1.0 / 60.0).expect("step");
    }
    body
}

const SIZES: [usize; 2] = [1_500, 20_000];

fn benches(c: &mut Criterion) {
    for cells in SIZES {
        let pristine = model(cells);
        let mut b = body(pristine.clone());
        let n = b.model().cell_count();
        let p: Vec<[f32; 3]> = b.velocities().to_vec();
        let mut out = vec![[0.0f32; 3]; p.len()];
        c.bench_with_input(BenchmarkId::new("K p", n), &n, |bench, _| {
            bench.iter(|| b.apply_stiffness(black_box(&p), &mut out).expect("K p"))
        });
        let mut group = c.benchmark_group("step (20 PCG iterations)");
        group.sample_size(10);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |bench, _| {
            bench.iter(|| b.step(1.0 / 60.0).expect("step"))
        });
        group.finish();

        let surface = SurfaceMapping::new(b.model(), torus().surface(160)).expect("surface");
        let mut x = Vec::new();
        c.bench_with_input(BenchmarkId::new("surface update", n), &n, |bench, _| {
            bench.iter(|| surface.positions_into(black_box(b.displacements()), &mut x).expect("surface"))
        });

        // a stroke down through the tube at x = 0.3 (across it), on a fresh body each time
        let blade = Blade::straight(DVec3::new(0.3, 0.0, -0.15), DVec3::new(0.3, 0.0, 0.15)).expect("blade");
        let from = Pose::from_translation(DVec3::new(0.0, 0.12, 0.0));
        let to = Pose::from_translation(DVec3::new(0.0, -0.14, 0.0));
        let mut group = c.benchmark_group("cut (one stroke through the tube)");
        group.sample_size(10);
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |bench, _| {
            bench.iter_batched(
                || EfgBody::new(pristine.clone(), settings()).expect("body"),
                |mut fresh| fresh.cut(&blade, &from, &to, &CutSettings::default()).expect("cut"),
                criterion::BatchSize::LargeInput,
            )
        });
        group.finish();
    }
}

criterion_group!(core, benches);
criterion_main!(core);
