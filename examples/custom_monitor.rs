//! A monitor of the user's own, written against the public API: an isotropic spacing that
//! follows the field's curvature, `h = Dmax / √(1 + c |H|_F)` from the DC-PSE Hessian the organizer
//! provides (the monitor asks for it), compared with the built-in monitors on the ridge: N, max
//! gradient error, time. The built-in monitors also take the minimum over each particle's
//! neighbourhood (Eq. 11), which grades the spacing; this 15-line monitor does not, and the table
//! shows the price (more particles for the error, particles short of neighbours where the spacing
//! jumps).
//!
//! ```text
//! cargo run --release --example custom_monitor [-- --quick] [-- --out DIR]
//! ```

mod support;

use std::time::Instant;

use aniso_particles::monitor::{FieldSample, GradientAligned, HessianMetric, Isotropic, Monitor, Resolution};
use aniso_particles::optim::Backtracking;
use aniso_particles::optim::Lbfgs;
use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
use aniso_particles::prelude::*;
use paper::experiments::{gradient_error, ridge, ridge_start};

/// The user's monitor (the 15 lines a monitor takes).
struct Curvature {
    dmin: f64,
    dmax: f64,
    c: f64,
}

impl Monitor<2> for Curvature {
    type Metric = Iso;
    fn needs_hessian(&self) -> bool {
        true
    }
    fn resolution(&self, s: &FieldSample<'_, 2>) -> Result<Vec<Iso>> {
        let hess = s.hessian.ok_or_else(|| Error::param("hessian", "the organizer did not provide it"))?;
        hess.iter().map(|h| Iso::new((self.dmax / (1.0 + self.c * h.norm()).sqrt()).max(self.dmin))).collect()
    }
    fn bounds(&self) -> (f64, f64) {
        (self.dmin, self.dmax)
    }
}

fn organize<Mon: Monitor<2>>(mon: Mon) -> Result<(usize, f64, f64, String)> {
    let mut opts = OrganizeOptions::new(PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2])?);
    opts.seed = 7;
    let t = Instant::now();
    let r = SelfOrganizer::new(mon, Lbfgs::new(Backtracking::default()), opts).run(&ridge_start()?, "u", &mut ())?;
    let secs = t.elapsed().as_secs_f64();
    let (max_err, _) = gradient_error(&r.set, ridge, 2, 2.0, None)?;
    Ok((r.set.len(), max_err, secs, format!("{:?}", r.termination)))
}

fn main() -> Result<()> {
    let _dir = support::out_dir("custom_monitor");
    let dmax = if support::flag("quick") { 0.1 } else { 0.05 };
    let res = Resolution::new(0.001, dmax, 2.0)?;
    println!("\nThe ridge, Dmax = {dmax}: a user's curvature monitor beside the built-in monitors (L-BFGS)");
    println!("{:>16} | {:>6} {:>10} {:>8} {:>12}", "monitor", "N", "max err", "time s", "stop");
    let rows = [
        ("curvature (user)", organize(Curvature { dmin: 0.001, dmax, c: 1.5 })?),
        ("isotropic", organize(Isotropic { resolution: res })?),
        ("gradient-aligned", organize(GradientAligned::new(res, 5.0)?)?),
        ("Hessian", organize(HessianMetric::new(res, dmax, 5.0)?)?),
    ];
    for (name, (n, err, secs, stop)) in rows {
        println!("{name:>16} | {n:>6} {err:>10.3e} {secs:>8.2} {stop:>12}");
    }
    Ok(())
}
