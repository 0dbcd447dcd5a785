//! Self-organization in 3D (the paper's Fig. 8): `u = exp(−50 ((x − 0.5)² + (y − 0.5)²))` in
//! `[0, 1]³`, isotropic against anisotropic (gradient-aligned, cap 5), the field given on a 25³
//! lattice, `Dmin = 0.001`, `r* = 2`, order 2, L-BFGS, Dmax 0.35 … 0.12 (up to about 90 000
//! particles). The new set starts from a fill in the target metric (METHOD §10; `--lattice`: from
//! the coarsened lattice, the paper's start). Prints N, max and RMS gradient error, time, how the
//! run stopped, its outer iterations and the particles left short of neighbours; writes a CSV and
//! an error-against-N plot. Then an accuracy asked for (issue 13): the error-target monitor
//! ([`organize_to_tolerance`](paper::experiments::organize_to_tolerance), cap 5, Dmax 0.35 as a
//! bound) at ε = 0.15, 0.1 and 0.07 (`--quick`: 0.15) from the same lattice, with the true max
//! error against ε, on the same plot.
//!
//! ```text
//! cargo run --release --example self_organize_3d [-- --quick] [--lattice] [--out DIR]
//! ```

mod support;

use aniso_particles::io::plot::{Series, loglog};
use aniso_particles::organize::{FillOptions, StartRule};
use paper::experiments::{MonitorKind, OrganizedRun, column, count_at_error, lattice_start};
use paper::fixed::{organize_field_from, organize_to_tolerance};

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("self_organize_3d");
    let start = lattice_start::<3>(25, |x| column(x).0).expect("start");
    let dmaxes: &[f64] = if quick { &[0.35] } else { &[0.35, 0.25, 0.18, 0.12] };
    let (rule, start_name) = if support::flag("lattice") {
        (StartRule::Coarsened, "the coarsened lattice")
    } else {
        (StartRule::Fill(FillOptions::default()), "a fill in the target metric")
    };
    println!("field on {} lattice points; N* = 25, N_abs = 7; new sets start from {start_name}", start.len());
    println!(
        "\n{:>6} | {:>7} {:>9} {:>9} {:>8} {:>16} | {:>7} {:>9} {:>9} {:>8} {:>16} | {:>8}",
        "Dmax",
        "iso N",
        "max err",
        "rms err",
        "time s",
        "stop (outer)",
        "aniso N",
        "max err",
        "rms err",
        "time s",
        "stop (outer)",
        "N@err"
    );
    let stop = |r: &OrganizedRun<3>| {
        let short = if r.short > 0 { format!(", {} short", r.short) } else { String::new() };
        format!("{:?} ({}{short})", r.termination, r.outer)
    };
    let t0 = std::time::Instant::now();
    let mut csv = String::from("dmax,method,n,max_error,rms_error,seconds,termination,outer,short\n");
    let (mut iso_pts, mut s_iso, mut s_aniso) = (Vec::new(), Vec::new(), Vec::new());
    let mut rows = Vec::new();
    for &d in dmaxes {
        let i = organize_field_from(rule, &start, column, d, MonitorKind::Iso, 5).unwrap_or_else(|e| {
            eprintln!("iso Dmax {d}: {e}");
            std::process::exit(2)
        });
        let aniso = MonitorKind::Aniso(5.0);
        let a = organize_field_from(rule, &start, column, d, aniso, 5).unwrap_or_else(|e| {
            eprintln!("aniso Dmax {d}: {e}");
            std::process::exit(2)
        });
        eprintln!("Dmax {d}: iso N {} ({:.1} s), aniso N {} ({:.1} s)", i.n, i.seconds, a.n, a.seconds);
        iso_pts.push((i.max_error, i.n));
        s_iso.push((i.n as f64, i.max_error));
        s_aniso.push((a.n as f64, a.max_error));
        for (m, r) in [("iso", &i), ("aniso", &a)] {
            csv += &format!(
                "{d},{m},{},{},{},{},{:?},{},{}\n",
                r.n, r.max_error, r.rms_error, r.seconds, r.termination, r.outer, r.short
            );
        }
        rows.push((d, i, a));
    }
    for (d, i, a) in &rows {
        let ratio = count_at_error(&iso_pts, a.max_error).map_or("-".to_string(), |n| format!("{:.2}", n / a.n as f64));
        println!(
            "{d:>6} | {:>7} {:>9.3e} {:>9.3e} {:>8.2} {:>16} | {:>7} {:>9.3e} {:>9.3e} {:>8.2} {:>16} | {:>8}",
            i.n,
            i.max_error,
            i.rms_error,
            i.seconds,
            stop(i),
            a.n,
            a.max_error,
            a.rms_error,
            a.seconds,
            stop(a),
            ratio
        );
    }
    println!("whole sweep: {:.1} s", t0.elapsed().as_secs_f64());

    // An accuracy asked for: the error target at each tolerance, the true error measured.
    let tolerances: &[f64] = if quick { &[0.15] } else { &[0.15, 0.1, 0.07] };
    println!(
        "\n{:>6} | {:>7} {:>9} {:>6} {:>9} {:>6} {:>8} {:>16} | {:>8}",
        "ε", "N", "max err", "err/ε", "estimate", "rounds", "time s", "stop (outer)", "iso N@err"
    );
    let mut s_tol = Vec::new();
    for &eps in tolerances {
        let r = organize_to_tolerance(&start, column, eps, 0.35, 5.0, 5).unwrap_or_else(|e| {
            eprintln!("tolerance {eps}: {e}");
            std::process::exit(2)
        });
        let run = &r.run;
        let estimate = r.rounds.last().map_or(f64::NAN, |x| x.estimate);
        let iso =
            count_at_error(&iso_pts, run.max_error).map_or("-".to_string(), |n| format!("{:.2}", n / run.n as f64));
        println!(
            "{eps:>6} | {:>7} {:>9.3e} {:>6.2} {:>9.3e} {:>6} {:>8.2} {:>16} | {:>8}{}",
            run.n,
            run.max_error,
            run.max_error / eps,
            estimate,
            r.rounds.len(),
            run.seconds,
            stop(run),
            iso,
            if r.met { "" } else { "  (not met)" }
        );
        csv += &format!(
            "{eps},tolerance,{},{},{},{},{:?},{},{}\n",
            run.n, run.max_error, run.rms_error, run.seconds, run.termination, run.outer, run.short
        );
        s_tol.push((run.n as f64, run.max_error));
    }
    println!("(iso N@err: isotropic particles of the Dmax sweep for the same error, per particle here)");
    let path = dir.join("self_organize_3d.csv");
    std::fs::write(&path, csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    println!(
        "\nwrote {}  (N@err: isotropic particles needed for the anisotropic run's error, per anisotropic particle)",
        path.display()
    );
    let s = vec![
        Series { label: "isotropic".into(), points: s_iso, reference: false },
        Series { label: "anisotropic".into(), points: s_aniso, reference: false },
        Series { label: "error target (tolerances)".into(), points: s_tol, reference: false },
    ];
    match loglog(&dir.join("error_vs_n_3d"), "3D column: max gradient error against N", "N", "relative max error", &s) {
        Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
        Err(e) => eprintln!("{e}"),
    }
}
