//! The paper's test body, uncut (`torus_cut` cuts it): a soft torus resting on its lowest nodes
//! sags under gravity for 3 s of 1/60 s implicit steps, each capped at 20 PCG iterations, on the
//! core `EfgBody` alone (no Bevy). Headless: it prints the body it built (cells, nodes, fixed
//! nodes, cell size, build time), then every half second the top nodes' mean sag, the step's CG
//! iterations, residual and time, and the kinetic energy, then the median and worst step and the
//! body's memory per cell, and exits.
//!
//! Flags: `--f64` (double precision; f32 otherwise), `--corotational` (linear elasticity
//! otherwise), `--cells N` (about N cells; 20,000 by default).
//!
//! ```text
//! cargo run --release --example torus_sag                    # f32, linear, ~20k cells
//! cargo run --release --example torus_sag -- --f64 --corotational --cells 5000
//! ```

use bevy_efg::prelude::*;

fn arg_value(name: &str) -> Option<String> {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned())
}

fn run<T: Real>(cells: usize, model: ElasticModel) -> Result<(), EfgError> {
    let shape = Shape::Torus { center: [0.0; 3], major: 0.3, minor: 0.1 };
    let volume = shape.validate()?;
    // boundary cells add ~15% at 20k cells: aim a little coarser than volume / cells
    let h = (volume / cells as f64).cbrt() * 1.05;
    let t = std::time::Instant::now();
    let mut m = EfgModel::<T>::build(&shape, Material::soft_tissue(), &BuildSettings::new(h))?;
    let fixed = m.fix_nodes_where(|p| p[1] < -0.1 + 0.6 * h);
    println!(
        "torus: {} cells, {} nodes ({fixed} fixed), h = {:.1} mm, {} precision, {model:?}, built in {:.0} ms",
        m.cell_count(),
        m.node_count(),
        h * 1e3,
        T::NAME,
        t.elapsed().as_secs_f64() * 1e3
    );
    let mut body = EfgBody::new(m, SolverSettings::default().max_iterations(20).elastic_model(model))?;
    body.set_gravity([0.0, -9.81, 0.0])?;
    let dt = 1.0 / 60.0;
    let top = body.model().nodes_where(|p| p[1] > 0.1 - 0.6 * h);
    let mut ms = Vec::new();
    for frame in 1..=180 {
        let s = body.step(dt)?;
        ms.push(s.total_ms);
        if frame % 30 == 0 {
            let sag = top.iter().map(|&i| body.displacements()[i][1].to_f64()).sum::<f64>() / top.len() as f64;
            let e = body.energy();
            println!(
                "t = {:.1} s: top sag {:+.2} mm, {} CG iterations (residual {:.1e}), step {:.2} ms, kinetic {:.2e} J",
                frame as f64 * dt,
                sag * 1e3,
                s.iterations,
                s.relative_residual,
                s.total_ms,
                e.kinetic
            );
        }
    }
    ms.sort_by(|a, b| a.total_cmp(b));
    println!(
        "median step {:.2} ms ({:.0} fps), worst {:.2} ms; memory {:.0} bytes per cell",
        ms[ms.len() / 2],
        1e3 / ms[ms.len() / 2],
        ms[ms.len() - 1],
        body.memory_bytes() as f64 / body.model().cell_count() as f64
    );
    Ok(())
}

fn main() {
    let cells = arg_value("--cells").and_then(|v| v.parse().ok()).unwrap_or(20_000);
    let model =
        if std::env::args().any(|a| a == "--corotational") { ElasticModel::Corotational } else { ElasticModel::Linear };
    let r = if std::env::args().any(|a| a == "--f64") { run::<f64>(cells, model) } else { run::<f32>(cells, model) };
    if let Err(e) = r {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
