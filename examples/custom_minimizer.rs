//! A minimizer of the user's own, written against the public API: heavy-ball momentum (Polyak)
//! as a direction rule on the shared [`Driver`] (which keeps the contract: `max_step`, `project`,
//! the observer's events, the tolerances), compared with the built-in minimizers on the same
//! self-organization (the ridge, anisotropic monitor): N, max gradient error, time.
//!
//! ```text
//! cargo run --release --example custom_minimizer [-- --quick] [-- --out DIR]
//! ```

mod support;

use std::time::Instant;

use aniso_particles::monitor::{GradientAligned, Resolution};
use aniso_particles::observe::Observer;
use aniso_particles::optim::*;
use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
use aniso_particles::prelude::*;
use paper::experiments::{gradient_error, ridge, ridge_start};

/// The user's minimizer: `d = −g + β d₋` (restarted by the driver where it is not a descent
/// direction), the first step `1/|g|` and then the last accepted one.
struct HeavyBall<L> {
    beta: f64,
    line_search: L,
}

impl<L: LineSearch> Minimizer for HeavyBall<L> {
    fn minimize<O: Objective, Obs: Observer>(
        &mut self,
        objective: &mut O,
        x: &mut [f64],
        options: &MinimizeOptions,
        observer: &mut Obs,
    ) -> Result<MinimizeReport> {
        let beta = self.beta;
        let dir = |st: &State<'_>, d: &mut [f64]| {
            for ((di, gi), dp) in d.iter_mut().zip(st.g).zip(st.d_prev) {
                *di = -gi + beta * dp;
            }
        };
        let guess = |it: usize, last: f64, gd: f64, _| if it == 1 || last <= 0.0 { 1.0 / (-gd).sqrt() } else { last };
        Driver { objective, observer, options }.run(x, &mut self.line_search, dir, guess)
    }
    fn reset(&mut self) {}
    fn name(&self) -> &'static str {
        "heavy ball"
    }
}

fn organize<Min: Minimizer>(dmax: f64, min: Min) -> Result<(usize, f64, f64, String)> {
    let mut opts = OrganizeOptions::new(PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2])?);
    opts.seed = 7;
    let mon = GradientAligned::new(Resolution::new(0.001, dmax, 2.0)?, 5.0)?;
    let t = Instant::now();
    let r = SelfOrganizer::new(mon, min, opts).run(&ridge_start()?, "u", &mut ())?;
    let secs = t.elapsed().as_secs_f64();
    let (max_err, _) = gradient_error(&r.set, ridge, 2, 2.0, None)?;
    Ok((r.set.len(), max_err, secs, format!("{:?}", r.termination)))
}

fn main() -> Result<()> {
    let _dir = support::out_dir("custom_minimizer");
    let dmax = if support::flag("quick") { 0.1 } else { 0.05 };
    println!(
        "\nThe ridge, anisotropic monitor, Dmax = {dmax}: a user's heavy-ball rule beside the built-in minimizers"
    );
    println!("{:>14} | {:>6} {:>10} {:>8} {:>12}", "minimizer", "N", "max err", "time s", "stop");
    let rows = [
        ("heavy ball", organize(dmax, HeavyBall { beta: 0.5, line_search: Backtracking::default() })?),
        ("SD", organize(dmax, SteepestDescent::new(Backtracking::default()))?),
        ("CG (PR+)", organize(dmax, NonlinearCg::new(StrongWolfe::for_cg()))?),
        ("L-BFGS", organize(dmax, Lbfgs::new(Backtracking::default()))?),
    ];
    for (name, (n, err, secs, stop)) in rows {
        println!("{name:>14} | {n:>6} {err:>10.3e} {secs:>8.2} {stop:>12}");
    }
    Ok(())
}
