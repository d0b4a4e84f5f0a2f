//! Contact between two soft bodies, per frame: detection (BVH refit and probe queries) and
//! response, against the implicit step of the two bodies, on the core path (`EfgBody`,
//! `SurfaceMapping`, `bevy_efg::contact`), f32, the machine's threads. Two boxes of about
//! `cells` cells each (2:1:1), the right one pressed 2 mm into the left, their far ends fixed
//! so that they stay pressed together, no gravity; 30 frames at 1/60 s, medians.
//!
//! ```text
//! cargo run --release --no-default-features --example soft_contact_benchmark            # 2.5k and 10k cells
//! cargo run --release --no-default-features --example soft_contact_benchmark -- --quick  # 2.5k only
//! ```

use std::time::Instant;

use bevy_efg::contact::{ContactNodes, ContactRows, ContactSurface, SoftContact, SoftContactSettings, inverse_masses};
use bevy_efg::prelude::*;

#[path = "torus_common/mod.rs"]
mod torus_common;
use torus_common::median;

struct Body {
    body: EfgBody<f32>,
    surface: SurfaceMapping<f32>,
    positions: Vec<[f32; 3]>,
}

/// A box with its far end (`clamp_x` within half a cell) fixed, so that the pair stays pressed.
fn body(min: [f64; 3], max: [f64; 3], h: f64, clamp_x: f64) -> Body {
    let mut model =
        EfgModel::<f32>::build(&Shape::Cuboid { min, max }, Material::soft_tissue(), &BuildSettings::new(h))
            .expect("a box builds");
    model.fix_nodes_where(|x| (x[0] - clamp_x).abs() < 0.5 * h);
    let n = ((max[0] - min[0]) / (0.5 * h)).ceil() as u32;
    let surface = SurfaceMapping::new(&model, TriMesh::cuboid_subdivided(min, max, n)).expect("the surface maps");
    let body = EfgBody::new(model, SolverSettings::default()).expect("a body");
    let mut b = Body { body, surface, positions: Vec::new() };
    b.refresh();
    b
}

impl Body {
    fn refresh(&mut self) {
        let mut x = Vec::new();
        self.surface.positions_into(self.body.displacements(), &mut x).expect("positions");
        self.positions = x;
    }
}

fn run(cells: usize) {
    // a 2:1:1 box of `cells` cells: h^3 * cells = 2 L^3
    let l = 0.05;
    let h = (2.0 * l * l * l / cells as f64).cbrt();
    let (a, b) = ([0.0, 0.0, 0.0], [2.0 * l - 0.002, 0.0, 0.0]);
    let mut world = [body(a, [2.0 * l, l, l], h, 0.0), body(b, [4.0 * l - 0.002, l, l], h, 4.0 * l - 0.002)];
    let mut contact = SoftContact::new();
    let settings = SoftContactSettings::default();
    let (mut step, mut detect, mut resolve, mut found) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for _ in 0..30 {
        let t0 = Instant::now();
        for b in world.iter_mut() {
            b.body.step(1.0 / 60.0).expect("a step");
            b.refresh();
        }
        step.push(t0.elapsed().as_secs_f64() * 1e3);
        let t1 = Instant::now();
        let surfaces: Vec<ContactSurface> = world
            .iter()
            .enumerate()
            .map(|(i, b)| ContactSurface {
                key: i as u64,
                topology: 0,
                positions: &b.positions,
                rest_positions: &b.surface.mesh().positions,
                cap_triangles: (0, 0),
                triangles: &b.surface.mesh().triangles,
                vertex_piece: &[],
                band: h,
                motion: 0.0,
                friction: 0.5,
                self_contact: false,
            })
            .collect();
        let rows: Vec<&dyn ContactRows> = world.iter().map(|b| &b.surface as &dyn ContactRows).collect();
        found.push(contact.detect(&surfaces, &rows, &[], &settings).len() as f64);
        detect.push(t1.elapsed().as_secs_f64() * 1e3);
        let t2 = Instant::now();
        let v: Vec<Vec<[f64; 3]>> =
            world.iter().map(|b| b.body.velocities().iter().map(|v| v.map(|c| c as f64)).collect()).collect();
        let im: Vec<Vec<f64>> = world.iter().map(|b| inverse_masses(b.body.model())).collect();
        let nodes: Vec<Option<ContactNodes>> =
            v.iter().zip(&im).map(|(v, im)| Some(ContactNodes { velocities: v, inverse_masses: im })).collect();
        let r = contact.resolve(&surfaces, &rows, &nodes, &settings);
        drop(surfaces);
        for (i, b) in world.iter_mut().enumerate() {
            if r.du[i].is_empty() {
                continue;
            }
            let u: Vec<[f32; 3]> = b
                .body
                .displacements()
                .iter()
                .zip(&r.du[i])
                .map(|(u, d)| std::array::from_fn(|a| u[a] + d[a] as f32))
                .collect();
            let v: Vec<[f32; 3]> = b
                .body
                .velocities()
                .iter()
                .zip(&r.dv[i])
                .map(|(v, d)| std::array::from_fn(|a| v[a] + d[a] as f32))
                .collect();
            b.body.set_displacements(&u).expect("finite");
            b.body.set_velocities(&v).expect("finite");
            b.refresh();
        }
        resolve.push(t2.elapsed().as_secs_f64() * 1e3);
    }
    let cells_each = world[0].body.model().cell_count();
    let vertices = world[0].positions.len();
    let (s, d, r) = (median(step.clone()), median(detect.clone()), median(resolve.clone()));
    println!(
        "{cells_each:>6} cells, {vertices:>6} surface vertices each: contacts {:>5.0} | step (both) {s:7.2} ms | \
         detection {d:6.2} ms | response {r:6.2} ms | contact's share of the frame {:4.1}%",
        median(found),
        100.0 * (d + r) / (s + d + r)
    );
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    println!("two soft boxes pressed together (core path, f32, {} threads)", rayon::current_num_threads());
    for cells in if quick { vec![2_500] } else { vec![2_500, 10_000] } {
        run(cells);
    }
}
