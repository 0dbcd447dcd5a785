//! Operator convergence (the paper's Fig. 4, METHOD §7.1): ∂x and ∂xx by DC-PSE of orders 1, 2
//! and 3, in 2D and 3D, with isotropic kernels and with random anisotropic tensors (axis lengths
//! uniform in [h/1.5, 1.5h], random rotations), on distorted Cartesian grids.
//!
//! ```text
//! cargo run --release --example convergence            # the paper's exp(−2000|x|²), fine grids
//! cargo run --release --example convergence -- --quick # a smooth function, small grids (seconds)
//!                                                       [--out DIR]
//! ```
//! Prints a table of h, N, relative max and RMS errors, observed rates and time, and writes
//! `convergence.csv` and log-log plots (PNG and SVG) of error against h.

mod support;

use aniso_particles::io::plot::{Series, loglog};
use nalgebra::Const;
use paper::experiments::{ConvergenceRow, TestFunction, rate};
use paper::fixed::{Fixed, convergence_row};

struct Case {
    dim: usize,
    aniso: bool,
    order: usize,
    rows: Vec<ConvergenceRow>,
}

fn run_case<const D: usize>(f: TestFunction, aniso: bool, order: usize, ns: &[usize]) -> Case
where
    Const<D>: Fixed<D>,
{
    let rows = ns
        .iter()
        .enumerate()
        .map(|(k, &n)| {
            convergence_row::<D>(f, order, aniso, n, 1000 + k as u64).unwrap_or_else(|e| {
                eprintln!("{D}D n = {n}: {e}");
                std::process::exit(2)
            })
        })
        .collect();
    Case { dim: D, aniso, order, rows }
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("convergence");
    let (f, n2, n3): (_, &[usize], &[usize]) = if quick {
        (TestFunction::Smooth, &[20, 40, 80], &[10, 14, 20])
    } else {
        (TestFunction::Paper, &[32, 64, 128, 256, 512], &[24, 32, 48, 64, 96])
    };
    println!("function: {f:?} on [{}, {}]^D, distorted grids (25% of h)", f.domain().0, f.domain().1);
    let mut cases = Vec::new();
    for aniso in [false, true] {
        for order in 1..=3 {
            cases.push(run_case::<2>(f, aniso, order, n2));
            cases.push(run_case::<3>(f, aniso, order, n3));
        }
    }
    cases.sort_by_key(|c| (c.dim, c.aniso, c.order));

    let mut csv = String::from("dim,metric,order,h,n,dx_max,dx_rms,dxx_max,dxx_rms,seconds,cond_max\n");
    println!(
        "\n{:>3} {:>5} {:>2} {:>9} {:>8} | {:>9} {:>5} {:>9} {:>5} | {:>9} {:>5} {:>9} {:>5} | {:>8} {:>8}",
        "D",
        "metric",
        "r",
        "h",
        "N",
        "dx max",
        "rate",
        "dx rms",
        "rate",
        "dxx max",
        "rate",
        "dxx rms",
        "rate",
        "time s",
        "cond"
    );
    for c in &cases {
        let metric = if c.aniso { "aniso" } else { "iso" };
        for (i, r) in c.rows.iter().enumerate() {
            let rt = |g: fn(&ConvergenceRow) -> f64| {
                if i == 0 {
                    "".to_string()
                } else {
                    format!("{:.2}", rate((c.rows[i - 1].h, r.h), (g(&c.rows[i - 1]), g(r))))
                }
            };
            println!(
                "{:>3} {:>6} {:>2} {:>9.3e} {:>8} | {:>9.2e} {:>5} {:>9.2e} {:>5} | {:>9.2e} {:>5} {:>9.2e} {:>5} | {:>8.3} {:>8.1}",
                c.dim,
                metric,
                c.order,
                r.h,
                r.n,
                r.dx_max,
                rt(|r| r.dx_max),
                r.dx_rms,
                rt(|r| r.dx_rms),
                r.dxx_max,
                rt(|r| r.dxx_max),
                r.dxx_rms,
                rt(|r| r.dxx_rms),
                r.seconds,
                r.cond_max
            );
            csv += &format!(
                "{},{metric},{},{},{},{},{},{},{},{},{}\n",
                c.dim, c.order, r.h, r.n, r.dx_max, r.dx_rms, r.dxx_max, r.dxx_rms, r.seconds, r.cond_max
            );
        }
    }
    let path = dir.join("convergence.csv");
    if let Err(e) = std::fs::write(&path, csv) {
        eprintln!("cannot write {}: {e}", path.display());
        std::process::exit(2);
    }
    println!("\nwrote {}", path.display());

    for dim in [2, 3] {
        for (op, pick) in
            [("dx", (|r: &ConvergenceRow| r.dx_max) as fn(&ConvergenceRow) -> f64), ("dxx", |r| r.dxx_max)]
        {
            let mut series = Vec::new();
            for c in cases.iter().filter(|c| c.dim == dim) {
                series.push(Series {
                    label: format!("{} r={}", if c.aniso { "aniso" } else { "iso" }, c.order),
                    points: c.rows.iter().map(|r| (r.h, pick(r))).collect(),
                    reference: false,
                });
            }
            // Slope guides h^r through the last isotropic point of each order.
            for c in cases.iter().filter(|c| c.dim == dim && !c.aniso) {
                let last = c.rows.last().expect("rows");
                let first = c.rows.first().expect("rows");
                let y = |h: f64| pick(last) * (h / last.h).powi(c.order as i32);
                series.push(Series {
                    label: format!("h^{}", c.order),
                    points: vec![(first.h, y(first.h)), (last.h, y(last.h))],
                    reference: true,
                });
            }
            let stem = dir.join(format!("convergence_{dim}d_{op}"));
            match loglog(
                &stem,
                &format!("{dim}D ∂{}: relative max error", &op[1..]),
                "h",
                "relative max error",
                &series,
            ) {
                Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
                Err(e) => {
                    eprintln!("{e}");
                    std::process::exit(2)
                }
            }
        }
    }
}
