//! An operator and a kernel window of the user's own, written against the public API.
//!
//! The operator is the advection term `v(x) · ∇u` of a rotation `v = (½ − y, x − ½)`: a
//! variable-coefficient operator, one stencil whose row of particle `p` is
//! `v_x(x_p) ∂x + v_y(x_p) ∂y` (the coefficients enter the moment system's right-hand side, so it
//! costs one factorization per particle, as the gradient does, and one apply instead of two).
//! The window is Wendland's C² function `(1 − r/R)⁴ (4r/R + 1)`, compact on a radius `R` a little
//! beyond the kernel's cut-off. Both are compared with the built-in way (the Gaussian window, the
//! two gradient stencils applied and combined with `v` afterwards): N, max error, build and apply
//! time, and the observed orders (max and RMS) between sizes. The table is also written as CSV into the output
//! folder.
//!
//! ```text
//! cargo run --release --example custom_operator [-- --quick] [-- --out DIR]
//! ```

mod support;

use std::fmt::Write as _;

use aniso_particles::dcpse::{DcPse, Support};
use aniso_particles::kernel::DEFAULT_CUTOFF;
use aniso_particles::prelude::*;

/// The user's operator: `v(x) · ∇`.
struct Advection;

impl Operator<2> for Advection {
    fn name(&self) -> &str {
        "v_grad"
    }
    fn multi_indices(&self) -> Vec<MultiIndex<2>> {
        vec![MultiIndex([1, 0]), MultiIndex([0, 1])]
    }
    fn coefficients(&self, x: &[f64; 2], c: &mut [f64]) {
        c[0] = 0.5 - x[1];
        c[1] = x[0] - 0.5;
    }
}

/// The user's window: Wendland's C² function, zero beyond `radius` (in kernel widths).
#[derive(Clone, Copy, Debug)]
struct Wendland {
    radius: f64,
}

impl Window for Wendland {
    fn weight(&self, r2: f64) -> f64 {
        let r = r2.sqrt() / self.radius;
        if r >= 1.0 { 0.0 } else { (1.0 - r).powi(4) * (4.0 * r + 1.0) }
    }
}

fn u(x: &[f64; 2]) -> f64 {
    (3.0 * x[0]).sin() * (2.0 * x[1]).cos()
}

fn exact(x: &[f64; 2]) -> f64 {
    let (ux, uy) = (3.0 * (3.0 * x[0]).cos() * (2.0 * x[1]).cos(), -2.0 * (3.0 * x[0]).sin() * (2.0 * x[1]).sin());
    (0.5 - x[1]) * ux + (x[0] - 0.5) * uy
}

/// Max and RMS error, relative to the max of the exact values.
fn errors(got: &[f64], want: &[f64]) -> (f64, f64) {
    let scale = want.iter().map(|w| w.abs()).fold(0.0, f64::max);
    let max = got.iter().zip(want).map(|(g, w)| (g - w).abs()).fold(0.0, f64::max);
    let rms = (got.iter().zip(want).map(|(g, w)| (g - w).powi(2)).sum::<f64>() / got.len() as f64).sqrt();
    (max / scale, rms / scale)
}

struct Row {
    n: usize,
    err: (f64, f64),
    build: f64,
    apply: f64,
}

/// The built-in way: two gradient stencils, combined with `v` after applying them.
fn builtin(set: &ParticleSet<2, Tensor<2>>, values: &[f64], want: &[f64]) -> Result<Row> {
    let d = DcPse::new(2)?;
    let (build, st) = support::time(3, || d.stencils(set, &Derivative::<2>::gradient(), None));
    let st = st?;
    let (apply, g) = support::time(3, || st.apply_all(values));
    let g = g?;
    let got: Vec<f64> =
        set.positions().iter().enumerate().map(|(p, x)| (0.5 - x[1]) * g[0][p] + (x[0] - 0.5) * g[1][p]).collect();
    Ok(Row { n: set.len(), err: errors(&got, want), build, apply })
}

/// The user's operator on a DC-PSE with window `W`.
fn user<W: Window>(d: &DcPse<W>, set: &ParticleSet<2, Tensor<2>>, values: &[f64], want: &[f64]) -> Result<Row> {
    let (build, st) = support::time(3, || d.stencils(set, &[Advection], None));
    let st = st?;
    let (apply, got) = support::time(3, || st.stencils[0].apply_vec(values));
    Ok(Row { n: set.len(), err: errors(&got?, want), build, apply })
}

fn main() -> Result<()> {
    let dir = support::out_dir("custom_operator");
    let sides: &[usize] = if support::flag("quick") { &[40, 80] } else { &[50, 100, 200, 400] };
    let mut wendland =
        DcPse::with_profile(2, Profile::new(Wendland { radius: 1.25 * DEFAULT_CUTOFF }, DEFAULT_CUTOFF)?)?;
    wendland.support = Support::count();
    wendland.fallback = DcPse::DEFAULT_FALLBACK;
    let gaussian = DcPse::new(2)?;
    println!("\nv · ∇u, v = (1/2 − y, x − 1/2), u = sin 3x cos 2y, order 2, jittered grid with random ellipses");
    println!(
        "{:>30} | {:>7} {:>10} {:>10} {:>5} {:>5} {:>8} {:>8}",
        "method", "N", "max err", "rms err", "p max", "p rms", "build s", "apply s"
    );
    let mut csv = String::from("method,n,max_error,rms_error,order_max,order_rms,build_s,apply_s\n");
    let mut last: [Option<(usize, (f64, f64))>; 3] = [None; 3];
    for &side in sides {
        let (points, h) = sample::distorted_grid::<2>(side, 0.0, 1.0, 0.3, 11)?;
        let points = sample::shuffled(points, 12);
        let tensors = sample::random_tensors::<2>(points.len(), h, 2.0, 13)?;
        let set = ParticleSet::new(points, tensors)?;
        let values: Vec<f64> = set.positions().iter().map(u).collect();
        let want: Vec<f64> = set.positions().iter().map(exact).collect();
        let rows = [
            ("gradient stencils, then v ·", builtin(&set, &values, &want)?),
            ("user operator, Gaussian", user(&gaussian, &set, &values, &want)?),
            ("user operator + user window", user(&wendland, &set, &values, &want)?),
        ];
        for (k, (name, r)) in rows.iter().enumerate() {
            // The observed orders in h ∝ N^{−1/2} against the previous size.
            let rate = |e0: f64, e: f64, n0: usize| (e0 / e).ln() / (0.5 * (r.n as f64 / n0 as f64).ln());
            let (pm, pr) = match last[k] {
                Some((n0, (m0, r0))) => {
                    (format!("{:.2}", rate(m0, r.err.0, n0)), format!("{:.2}", rate(r0, r.err.1, n0)))
                }
                None => ("-".into(), "-".into()),
            };
            last[k] = Some((r.n, r.err));
            println!(
                "{name:>30} | {:>7} {:>10.3e} {:>10.3e} {pm:>5} {pr:>5} {:>8.4} {:>8.4}",
                r.n, r.err.0, r.err.1, r.build, r.apply
            );
            let _ = writeln!(csv, "{name},{},{:e},{:e},{pm},{pr},{},{}", r.n, r.err.0, r.err.1, r.build, r.apply);
        }
    }
    println!(
        "(the max error sits at wall particles with one-sided supports and random ellipses, and its rate \
         fluctuates from size to size; the RMS error keeps the design order 2)"
    );
    let path = dir.join("custom_operator.csv");
    std::fs::write(&path, csv).map_err(|e| Error::param("out", format!("{}: {e}", path.display())))?;
    println!("table: {}", path.display());
    Ok(())
}
