//! Steepest descent, nonlinear CG, BFGS and L-BFGS on the same self-organization (the ridge,
//! anisotropic monitor, `Dmax = 0.05`): the energy against outer iterations and against time,
//! the final particle count, gradient error and time, as a table and plots (PNG and SVG); and,
//! on one frozen particle problem (fixed N and metrics), the energy against iterations and time,
//! with the time each minimizer needs to reach a common energy.
//!
//! ```text
//! cargo run --release --example minimizers [-- --out DIR]
//! ```

mod support;

use std::ops::ControlFlow;
use std::time::Instant;

use aniso_particles::io::plot::{Series, loglog};
use aniso_particles::monitor::{FieldSample, GradientAligned, Monitor, Resolution};
use aniso_particles::observe::Event;
use aniso_particles::optim::*;
use aniso_particles::organize::{Morse, PairEnergy};
use aniso_particles::prelude::*;
use paper::experiments::{MonitorKind, ridge, ridge_start};
use paper::fixed::{Method, organize_ridge_with};

fn frozen<M: Minimizer>(
    m: &mut M,
    e: &mut PairEnergy<'_, 2, Tensor<2>>,
    x0: &[f64],
    iters: usize,
) -> Vec<(usize, f64, f64)> {
    let mut x = x0.to_vec();
    let mut g = vec![0.0; x.len()];
    let t0 = Instant::now();
    let mut out = vec![(0, 0.0, e.value_and_gradient(&x, &mut g))];
    let mut obs = |ev: &Event| {
        if let Event::Iteration(i) = ev {
            out.push((i.iteration, t0.elapsed().as_secs_f64(), i.value));
        }
        ControlFlow::Continue(())
    };
    let opts = MinimizeOptions { max_iterations: iters, gradient_tolerance: 0.0, value_tolerance: 0.0 };
    if let Err(err) = m.minimize(e, &mut x, &opts, &mut obs) {
        eprintln!("{}: {err}", m.name());
    }
    out
}

fn main() {
    let dir = support::out_dir("minimizers");
    // 1. Full self-organization with each minimizer.
    let runs = vec![
        ("SD", organize_ridge_with(0.05, MonitorKind::Aniso(5.0), Method::SteepestDescent, 7)),
        ("CG", organize_ridge_with(0.05, MonitorKind::Aniso(5.0), Method::NonlinearCg, 7)),
        ("BFGS", organize_ridge_with(0.05, MonitorKind::Aniso(5.0), Method::BfgsWolfe, 7)),
        ("L-BFGS", organize_ridge_with(0.05, MonitorKind::Aniso(5.0), Method::Lbfgs, 7)),
    ];
    println!("\nSelf-organization of the ridge, anisotropic, Dmax = 0.05:");
    println!(
        "{:>7} | {:>6} {:>10} {:>10} {:>8} {:>6} {:>6} {:>12} {:>13}",
        "method", "N", "max err", "rms err", "time s", "outer", "steps", "stop", "final energy"
    );
    let mut by_iter = Vec::new();
    let mut by_time = Vec::new();
    for (name, r) in &runs {
        match r {
            Ok(r) => {
                let e = r.energy_history.last().map_or(f64::NAN, |h| h.1);
                println!(
                    "{name:>7} | {:>6} {:>10.3e} {:>10.3e} {:>8.2} {:>6} {:>6} {:>12} {:>13.6e}",
                    r.n,
                    r.max_error,
                    r.rms_error,
                    r.seconds,
                    r.outer,
                    r.steps,
                    format!("{:?}", r.termination),
                    e
                );
                // Energies are negative: plot −W on log axes.
                by_iter.push(Series {
                    label: name.to_string(),
                    points: r.energy_history.iter().enumerate().map(|(i, h)| ((i + 1) as f64, -h.1)).collect(),
                    reference: false,
                });
                by_time.push(Series {
                    label: name.to_string(),
                    points: r.energy_history.iter().map(|h| (h.0, -h.1)).collect(),
                    reference: false,
                });
            }
            Err(e) => println!("{name:>7} | failed: {e}"),
        }
    }
    for (stem, xl, s) in
        [("organize_energy_vs_outer", "outer iteration", by_iter), ("organize_energy_vs_time", "seconds", by_time)]
    {
        match loglog(&dir.join(stem), "Self-organization: −energy (higher is lower energy)", xl, "−W", &s) {
            Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
            Err(e) => eprintln!("{e}"),
        }
    }

    // 2. One frozen particle problem: the start lattice with anisotropic target tensors.
    let start = ridge_start().expect("start");
    let grad: Vec<[f64; 2]> = start.positions().iter().map(|p| ridge(p).1).collect();
    let res = Resolution::new(0.001, 0.05, 2.0).expect("bounds");
    let sample = FieldSample {
        positions: start.positions(),
        values: start.field("u").expect("u"),
        gradient: &grad,
        hessian: None,
        domain: None,
        smoothing: None,
    };
    let metrics = GradientAligned::new(res, 5.0).expect("monitor").resolution(&sample).expect("tensors");
    let set = ParticleSet::new(start.positions().to_vec(), metrics.clone()).expect("set");
    let pairs = NeighborList::gather(&set, 2.6, None).expect("pairs").symmetrized().expect("pairs");
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).expect("box");
    let x0: Vec<f64> = start.positions().iter().flat_map(|p| p.iter().copied()).collect();
    let mut e = PairEnergy::new(&metrics, &pairs, Some(&domain), Morse::new(2.0).expect("morse"), 0.3).expect("energy");
    let iters = 300;
    let curves = vec![
        ("SD", frozen(&mut SteepestDescent::new(Backtracking::default()), &mut e, &x0, iters)),
        ("CG", frozen(&mut NonlinearCg::new(StrongWolfe::for_cg()), &mut e, &x0, iters)),
        ("BFGS", frozen(&mut Bfgs::new(StrongWolfe::default()), &mut e, &x0, iters)),
        ("L-BFGS", frozen(&mut Lbfgs::new(Backtracking::default()), &mut e, &x0, iters)),
    ];
    let w0 = curves[0].1[0].2;
    let best = curves.iter().map(|c| c.1.last().map_or(f64::INFINITY, |v| v.2)).fold(f64::INFINITY, f64::min);
    // The common target: 90 % of the way from the start to the best energy any method reached.
    let target = w0 + 0.9 * (best - w0);
    println!(
        "\nFrozen problem: {} particles, {} iterations each; start energy {w0:.6e}, target {target:.6e}",
        start.len(),
        iters
    );
    println!(
        "{:>7} | {:>13} {:>10} | {:>14} {:>12}",
        "method", "final energy", "time s", "iters to target", "s to target"
    );
    for (name, c) in &curves {
        let hit = c.iter().find(|v| v.2 <= target);
        let last = c.last().expect("points");
        println!(
            "{name:>7} | {:>13.6e} {:>10.3} | {:>14} {:>12}",
            last.2,
            last.1,
            hit.map_or("-".into(), |h| h.0.to_string()),
            hit.map_or("-".into(), |h| format!("{:.3}", h.1))
        );
    }
    let shift = |v: f64| v - best + 1e-9 * best.abs();
    let s_it: Vec<Series> = curves
        .iter()
        .map(|(n, c)| Series {
            label: n.to_string(),
            points: c.iter().skip(1).map(|v| (v.0 as f64, shift(v.2))).collect(),
            reference: false,
        })
        .collect();
    let s_t: Vec<Series> = curves
        .iter()
        .map(|(n, c)| Series {
            label: n.to_string(),
            points: c.iter().skip(1).map(|v| (v.1, shift(v.2))).collect(),
            reference: false,
        })
        .collect();
    for (stem, xl, s) in [("frozen_energy_vs_iterations", "iteration", s_it), ("frozen_energy_vs_time", "seconds", s_t)]
    {
        match loglog(&dir.join(stem), "Frozen particle problem: W − W_best", xl, "W − W_best", &s) {
            Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
            Err(e) => eprintln!("{e}"),
        }
    }
}
