//! An accuracy asked for, met with few particles (METHOD §9): the error-target monitor on a
//! second case beside the ridge of `self_organize`, a circular front
//! `u = tanh((|x − c| − 0.3) / 0.06)` on `[0, 1]²` whose anisotropy turns with the front. The
//! `Dmax` sweeps of the isotropic and gradient-aligned monitors (cap 5) are the reference; the
//! error-target runs are asked for ε ∈ {3e-2, 1e-2, 3e-3, 1e-3} and report the delivered
//! relative max gradient error (against the exact gradient), N, rounds and time. Writes a CSV,
//! an error-against-N plot and the distribution at ε = 3e-3.
//!
//! ```text
//! cargo run --release --example tolerance             # about 6 minutes
//! cargo run --release --example tolerance -- --quick  # seconds  [--out DIR]
//! ```

mod support;

use aniso_particles::io::plot::{Series, loglog, particles_2d};
use paper::experiments::{MonitorKind, front, lattice_start};
use paper::fixed::{compare_estimators, organize_field, organize_to_tolerance};

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("tolerance");
    let start = lattice_start::<2>(40, |x| front(x).0).expect("start");
    let dmaxes: &[f64] = if quick { &[0.1] } else { &[0.1, 0.05, 0.025] };
    let mut csv =
        String::from("dmax_or_tolerance,method,n,max_error,rms_error,seconds,outer,steps,short,termination,rounds\n");
    let (mut iso, mut aniso) = (Vec::new(), Vec::new());
    println!("Circular front, Dmax sweeps:");
    println!(
        "{:>6} | {:>7} {:>9} {:>7} {:>14} | {:>7} {:>9} {:>7} {:>14}",
        "Dmax", "iso N", "max err", "time s", "stop", "aniso N", "max err", "time s", "stop"
    );
    for &d in dmaxes {
        let run = |m| {
            organize_field(&start, front, d, m, 7).unwrap_or_else(|e| {
                eprintln!("Dmax = {d}: {e}");
                std::process::exit(2)
            })
        };
        let (i, a) = (run(MonitorKind::Iso), run(MonitorKind::Aniso(5.0)));
        println!(
            "{:>6} | {:>7} {:>9.3e} {:>7.2} {:>14} | {:>7} {:>9.3e} {:>7.2} {:>14}",
            d,
            i.n,
            i.max_error,
            i.seconds,
            format!("{:?}", i.termination),
            a.n,
            a.max_error,
            a.seconds,
            format!("{:?}", a.termination)
        );
        for (m, r) in [("iso", &i), ("aniso", &a)] {
            csv += &format!(
                "{},{m},{},{},{},{},{},{},{},{:?},\n",
                r.dmax, r.n, r.max_error, r.rms_error, r.seconds, r.outer, r.steps, r.short, r.termination
            );
        }
        iso.push(i);
        aniso.push(a);
    }
    let tols: &[f64] = if quick { &[3e-2, 1e-2] } else { &[3e-2, 1e-2, 3e-3, 1e-3] };
    let mut runs = Vec::new();
    for &eps in tols {
        match organize_to_tolerance(&start, front, eps, 0.25, 5.0, 7) {
            Ok(t) => runs.push(t),
            Err(e) => eprintln!("ε = {eps}: {e}"),
        }
    }
    println!("\nError-target monitor (cap 5, Dmax 0.25):");
    let pts = |v: &[paper::experiments::OrganizedRun<2>]| v.iter().map(|r| (r.max_error, r.n)).collect::<Vec<_>>();
    csv += &support::tolerance_table(&runs, &pts(&iso), &pts(&aniso));
    // Which estimator predicts the true error better (METHOD §9), on the organized sets.
    println!("\nError estimators against the true per-particle gradient error (estimate / error):");
    println!("{:>16} | {:>28} | {:>28}", "set", "leading term p10/median/p90 max", "a posteriori p10/median/p90 max");
    for t in &runs {
        let set = aniso_particles::particles::ParticleSet::new(
            t.run.positions.clone(),
            t.run
                .tensors
                .iter()
                .map(|m| aniso_particles::metric::Tensor::from_matrix(*m))
                .collect::<Result<Vec<_>, _>>()
                .expect("tensors"),
        )
        .expect("set");
        match compare_estimators(&set, front) {
            Ok((l, p)) => println!(
                "{:>16} | {:>6.2} {:>6.2} {:>6.2} {:>7.2} | {:>6.2} {:>6.2} {:>6.2} {:>7.2}",
                format!("front ε {:.0e}", t.tolerance),
                l.p10,
                l.median,
                l.p90,
                l.max_ratio,
                p.p10,
                p.median,
                p.p90,
                p.max_ratio
            ),
            Err(e) => eprintln!("estimators: {e}"),
        }
    }
    println!("\nDistribution quality in the metric (γ = covering radius / min separation):");
    let mut qruns: Vec<(String, &paper::experiments::OrganizedRun<2>)> = Vec::new();
    for (m, v) in [("iso", &iso), ("aniso", &aniso)] {
        for r in v.iter() {
            qruns.push((format!("{m} Dmax {}", r.dmax), r));
        }
    }
    for t in &runs {
        qruns.push((format!("tolerance {:.0e}", t.tolerance), &t.run));
    }
    let _ = support::quality_table(&qruns);
    let path = dir.join("tolerance.csv");
    std::fs::write(&path, csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    println!("wrote {}", path.display());
    let series = |label: &str, p: Vec<(f64, f64)>| Series { label: label.into(), points: p, reference: false };
    let plot = [
        series("isotropic (Dmax sweep)", iso.iter().map(|r| (r.n as f64, r.max_error)).collect()),
        series("anisotropic (Dmax sweep)", aniso.iter().map(|r| (r.n as f64, r.max_error)).collect()),
        series("error target (ε sweep)", runs.iter().map(|t| (t.run.n as f64, t.run.max_error)).collect()),
        series("asked for (ε)", runs.iter().map(|t| (t.run.n as f64, t.tolerance)).collect()),
    ];
    match loglog(
        &dir.join("error_vs_n"),
        "Circular front: max gradient error against N",
        "N",
        "relative max error",
        &plot,
    ) {
        Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
        Err(e) => eprintln!("{e}"),
    }
    if let Some(t) = runs.iter().find(|t| t.tolerance == 3e-3).or(runs.last()) {
        let r = &t.run;
        let title = format!("error target ε = {:.0e}: N = {}, max error {:.2e}", t.tolerance, r.n, r.max_error);
        match particles_2d(
            &dir.join("particles_tolerance"),
            &title,
            &r.positions,
            &r.values,
            Some(&r.tensors),
            0.5,
            ([0.0; 2], [1.0; 2]),
        ) {
            Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
            Err(e) => eprintln!("{e}"),
        }
    }
}
