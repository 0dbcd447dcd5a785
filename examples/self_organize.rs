//! Self-organized particles for the paper's 2D ridge (§5.3, Figs. 6–7; METHOD §7.3):
//! `u = exp(−50 (x − 0.5)²)` on `[0, 1]²`, `Dmin = 0.001`, `r* = 2`, order-2 operators, `Dmax`
//! swept over `[0.014, 0.25]`, isotropic against anisotropic (gradient-aligned monitor, cap 5),
//! and the Hessian-metric monitor (beyond the paper) on the same cases, and the error-target
//! monitor (METHOD §9) asked for relative max errors ε ∈ {3e-2 … 3e-4}; L-BFGS with Armijo
//! backtracking. Prints particle count, max and RMS gradient error and time for
//! each, and the particle ratio at equal max error; writes a CSV, an error-against-N plot and the
//! distributions with their ellipses (PNG and SVG).
//!
//! ```text
//! cargo run --release --example self_organize             # the sweep (a few minutes)
//! cargo run --release --example self_organize -- --quick  # three coarse Dmax values
//!                                                          [--out DIR]
//! ```

mod support;

use aniso_particles::io::plot::{Series, loglog, particles_2d};
use aniso_particles::organize::{FillOptions, StartRule};
use paper::experiments::{MonitorKind, RidgeRun, count_at_error, ridge, ridge_start};
use paper::fixed::{organize_field_from, organize_ridge, organize_to_tolerance};

fn run(dmax: f64, cap: MonitorKind) -> RidgeRun {
    organize_ridge(dmax, cap, 7).unwrap_or_else(|e| {
        eprintln!("Dmax = {dmax}: {e}");
        std::process::exit(2)
    })
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("self_organize");
    let dmaxes: &[f64] = if quick { &[0.25, 0.14, 0.08] } else { &[0.25, 0.14, 0.08, 0.045, 0.025, 0.014] };
    let mut iso = Vec::new();
    let mut aniso = Vec::new();
    let mut hess = Vec::new();
    for &d in dmaxes {
        let i = run(d, MonitorKind::Iso);
        let a = run(d, MonitorKind::Aniso(5.0));
        // The Hessian metric with c = Dmax: lengths c/√|λ| meet Dmax where the curvature is 1.
        hess.push(run(d, MonitorKind::Hessian { c: d, cap: 5.0 }));
        eprintln!("Dmax {d}: iso N {} ({:.1} s), aniso N {} ({:.1} s)", i.n, i.seconds, a.n, a.seconds);
        iso.push(i);
        aniso.push(a);
    }
    let iso_pts: Vec<(f64, usize)> = iso.iter().map(|r| (r.max_error, r.n)).collect();
    println!(
        "\n{:>6} | {:>7} {:>9} {:>9} {:>7} {:>12} | {:>7} {:>9} {:>9} {:>7} {:>12} | {:>10} {:>10}",
        "Dmax",
        "iso N",
        "max err",
        "rms err",
        "time s",
        "stop",
        "aniso N",
        "max err",
        "rms err",
        "time s",
        "stop",
        "N ratio",
        "N ratio@err"
    );
    let mut csv =
        String::from("dmax_or_tolerance,method,n,max_error,rms_error,seconds,outer,steps,short,termination,rounds\n");
    let mut ratios = Vec::new();
    for (i, a) in iso.iter().zip(&aniso) {
        let at_err = count_at_error(&iso_pts, a.max_error).map(|n| n / a.n as f64);
        if let Some(r) = at_err {
            ratios.push(r);
        }
        println!(
            "{:>6} | {:>7} {:>9.3e} {:>9.3e} {:>7.2} {:>8.4} {:>12} | {:>7} {:>9.3e} {:>9.3e} {:>7.2} {:>8.4} {:>12} | {:>10.2} {:>10}",
            i.dmax,
            i.n,
            i.max_error,
            i.rms_error,
            i.seconds,
            i.seconds / i.outer.max(1) as f64,
            format!("{:?}", i.termination),
            a.n,
            a.max_error,
            a.rms_error,
            a.seconds,
            a.seconds / a.outer.max(1) as f64,
            format!("{:?}", a.termination),
            i.n as f64 / a.n as f64,
            at_err.map_or("-".into(), |r| format!("{r:.2}")),
        );
        for (m, r) in [("iso", i), ("aniso", a)] {
            csv += &format!(
                "{},{m},{},{},{},{},{},{},{},{:?},\n",
                r.dmax, r.n, r.max_error, r.rms_error, r.seconds, r.outer, r.steps, r.short, r.termination
            );
        }
    }
    // The Hessian metric (beyond the paper) against the gradient-aligned monitor, same cases.
    let aniso_pts: Vec<(f64, usize)> = aniso.iter().map(|r| (r.max_error, r.n)).collect();
    println!("\nHessian-metric monitor (c = Dmax, cap 5) on the same cases:");
    println!(
        "{:>6} | {:>7} {:>9} {:>9} {:>7} {:>12} | {:>16} {:>18}",
        "Dmax", "N", "max err", "rms err", "time s", "stop", "iso N@err / N", "gradient N@err / N"
    );
    for h in &hess {
        let vs_iso = count_at_error(&iso_pts, h.max_error).map_or("-".into(), |n| format!("{:.2}", n / h.n as f64));
        let vs_aniso = count_at_error(&aniso_pts, h.max_error).map_or("-".into(), |n| format!("{:.2}", n / h.n as f64));
        println!(
            "{:>6} | {:>7} {:>9.3e} {:>9.3e} {:>7.2} {:>12} | {:>16} {:>18}",
            h.dmax,
            h.n,
            h.max_error,
            h.rms_error,
            h.seconds,
            format!("{:?}", h.termination),
            vs_iso,
            vs_aniso
        );
        csv += &format!(
            "{},hessian,{},{},{},{},{},{},{},{:?},\n",
            h.dmax, h.n, h.max_error, h.rms_error, h.seconds, h.outer, h.steps, h.short, h.termination
        );
    }
    // An accuracy asked for instead of a spacing: the error-target monitor in rounds.
    let tols: &[f64] = if quick { &[3e-2, 1e-2] } else { &[3e-2, 1e-2, 3e-3, 1e-3, 3e-4] };
    let mut tol_runs = Vec::new();
    for &eps in tols {
        let start = ridge_start().expect("start");
        match organize_to_tolerance(&start, ridge, eps, 0.25, 5.0, 7) {
            Ok(t) => {
                eprintln!("ε {eps}: N {} ({:.1} s, {} rounds)", t.run.n, t.run.seconds, t.rounds.len());
                tol_runs.push(t);
            }
            Err(e) => eprintln!("ε = {eps}: {e}"),
        }
    }
    println!(
        "
Error-target monitor (cap 5, Dmax 0.25), asked for the relative max gradient error ε:"
    );
    csv += &support::tolerance_table(&tol_runs, &iso_pts, &aniso_pts);
    ratios.sort_by(|a, b| a.total_cmp(b));
    if let Some(m) = ratios.get(ratios.len() / 2) {
        println!(
            "\nanisotropic particles need {m:.2}× fewer particles than isotropic ones for the same max gradient error (median over the sweep; paper: about 3.8× at the coarse end)"
        );
    }
    // The start: the coarsened lattice against a fill in the target metric (METHOD §10).
    println!("\nStart from the coarsened lattice or from a fill in the target metric:");
    println!("{:>22} | {:>7} {:>9} {:>7} {:>6} {:>16} {:>7}", "run", "N", "max err", "time s", "outer", "stop", "γ");
    let fill_cases: &[(f64, MonitorKind)] = if quick {
        &[(0.08, MonitorKind::Aniso(5.0))]
    } else {
        &[
            (0.08, MonitorKind::Iso),
            (0.08, MonitorKind::Aniso(5.0)),
            (0.025, MonitorKind::Aniso(5.0)),
            (0.014, MonitorKind::Iso),
        ]
    };
    for &(d, m) in fill_cases {
        for (name, rule) in [("lattice", StartRule::Coarsened), ("fill", StartRule::Fill(FillOptions::default()))] {
            match organize_field_from(rule, &ridge_start().expect("start"), ridge, d, m, 7) {
                Ok(r) => println!(
                    "{:>22} | {:>7} {:>9.3e} {:>7.2} {:>6} {:>16} {:>7.3}",
                    format!("{} {d} {name}", if m == MonitorKind::Iso { "iso" } else { "aniso" }),
                    r.n,
                    r.max_error,
                    r.seconds,
                    r.outer,
                    format!("{:?}", r.termination),
                    r.quality.mesh_ratio
                ),
                Err(e) => eprintln!("Dmax {d} {name}: {e}"),
            }
        }
    }
    println!(
        "\nDistribution quality in the metric (γ = covering radius / min separation; 0.5 is the limit, a hexagonal lattice 0.58):"
    );
    let mut runs: Vec<(String, &RidgeRun)> = Vec::new();
    for (m, v) in [("iso", &iso), ("aniso", &aniso), ("hessian", &hess)] {
        for r in v.iter() {
            runs.push((format!("{m} Dmax {}", r.dmax), r));
        }
    }
    for t in &tol_runs {
        runs.push((format!("tolerance {:.0e}", t.tolerance), &t.run));
    }
    let quality = support::quality_table(&runs);
    let qpath = dir.join("quality.csv");
    let qcsv = String::from("run,n,mesh_ratio,median_mesh_ratio,packing,nn_min,nn_median,nn_max,nn_cv,churn_last\n")
        + &quality;
    std::fs::write(&qpath, qcsv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", qpath.display()));
    let path = dir.join("self_organize.csv");
    std::fs::write(&path, csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    println!("wrote {}", path.display());
    let series = vec![
        Series {
            label: "isotropic".into(),
            points: iso.iter().map(|r| (r.n as f64, r.max_error)).collect(),
            reference: false,
        },
        Series {
            label: "anisotropic".into(),
            points: aniso.iter().map(|r| (r.n as f64, r.max_error)).collect(),
            reference: false,
        },
        Series {
            label: "error target (ε sweep)".into(),
            points: tol_runs.iter().map(|t| (t.run.n as f64, t.run.max_error)).collect(),
            reference: false,
        },
        Series {
            label: "N^-1 (h^2)".into(),
            points: {
                let r = &iso[0];
                let l = &iso[iso.len() - 1];
                vec![(r.n as f64, r.max_error), (l.n as f64, r.max_error * r.n as f64 / l.n as f64)]
            },
            reference: true,
        },
    ];
    match loglog(
        &dir.join("error_vs_n"),
        "Ridge: max gradient error against particle count",
        "N",
        "relative max error",
        &series,
    ) {
        Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
        Err(e) => eprintln!("{e}"),
    }
    // The distributions at one Dmax (the paper's Fig. 7).
    let k = dmaxes.iter().position(|&d| d == 0.08).unwrap_or(0);
    for (name, r) in [("iso", &iso[k]), ("aniso", &aniso[k])] {
        let title = format!("{name}, Dmax = {}: N = {}, max error {:.2e}", r.dmax, r.n, r.max_error);
        match particles_2d(
            &dir.join(format!("particles_{name}")),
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
