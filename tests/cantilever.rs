//! The Timoshenko cantilever in 3D with nu = 0 (REFERENCES.md): exact displacements imposed on
//! the nodes of x = 0, the exact parabolic shear traction at x = L, free side faces. Its exact
//! tip deflection is 8.800e-3.

mod common;
use bevy_efg::prelude::*;
use common::*;

/// Tip deflection within 2% of 8.800e-3 at h = 1 (12 cells through the depth, 1152 cells),
/// one-point quadrature: the resolution and setting whose dynamic step the benchmark times.
/// The 2% bound is the issue's; the measured error is far smaller and is printed.
#[test]
fn tip_deflection_within_two_percent() {
    let r = cantilever(1.0, 2.0, Quadrature::OnePoint);
    let err = (r.tip / 8.8e-3 - 1.0).abs();
    println!("h = 1: {} cells, tip {:.6e}, error {:.3}%, L2 {:.2e}", r.cells, r.tip, err * 100.0, r.l2);
    assert!(err < 0.02, "tip error {err}");
}

/// The relative L2 displacement error falls at a fitted rate of at least 1.8 over three
/// refinements (h = 4, 2, 1, 0.5; the linear basis gives O(h^2) in L2), for the one-point
/// quadrature; Gauss 2x2x2 is recorded at the first three levels and held to the same rate.
#[test]
fn l2_error_converges_at_second_order() {
    let hs = [4.0, 2.0, 1.0, 0.5];
    let mut errs = Vec::new();
    for &h in &hs {
        let r = cantilever(h, 4.0, Quadrature::OnePoint);
        println!(
            "one point h = {h}: {} cells, tip error {:+.3e}, L2 {:.3e}, {} CG iterations",
            r.cells,
            r.tip / 8.8e-3 - 1.0,
            r.l2,
            r.iterations
        );
        errs.push(r.l2);
    }
    let rate = fitted_rate(&hs, &errs);
    println!("one point fitted L2 rate {rate:.3}");
    assert!(rate >= 1.8, "rate {rate}");
    let mut gerrs = Vec::new();
    for &h in &hs[..3] {
        let r = cantilever(h, 4.0, Quadrature::Gauss2);
        println!("gauss2 h = {h}: {} cells, tip error {:+.3e}, L2 {:.3e}", r.cells, r.tip / 8.8e-3 - 1.0, r.l2);
        gerrs.push(r.l2);
    }
    let grate = fitted_rate(&hs[..3], &gerrs);
    println!("gauss2 fitted L2 rate {grate:.3}");
    assert!(grate >= 1.8, "rate {grate}");
}
