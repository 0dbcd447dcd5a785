//! Self-organization in 3D (the paper's Fig. 8): `u = exp(−50 ((x − 0.5)² + (y − 0.5)²))` in
//! `[0, 1]³`, isotropic against anisotropic (gradient-aligned, cap 5), from a 25³ lattice,
//! `Dmin = 0.001`, `r* = 2`, order 2, L-BFGS, up to about 40 000 particles. Prints N, max and RMS
//! gradient error and time; writes a CSV and an error-against-N plot.
//!
//! ```text
//! cargo run --release --example self_organize_3d [-- --quick] [--out DIR]
//! ```

mod support;

use aniso_particles::io::plot::{Series, loglog};
use aniso_particles::optim::{Backtracking, Lbfgs};
use paper::experiments::{MonitorKind, column, count_at_error, lattice_start, organize_field};

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("self_organize_3d");
    let start = lattice_start::<3>(25, |x| column(x).0).expect("start");
    let dmaxes: &[f64] = if quick { &[0.35] } else { &[0.35, 0.25, 0.18] };
    println!("start: {} particles; N* = 25, N_abs = 12", start.len());
    println!(
        "\n{:>6} | {:>7} {:>9} {:>9} {:>8} {:>10} | {:>7} {:>9} {:>9} {:>8} {:>10} | {:>8}",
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
        "N@err"
    );
    let mut csv = String::from("dmax,method,n,max_error,rms_error,seconds,termination\n");
    let (mut iso_pts, mut s_iso, mut s_aniso) = (Vec::new(), Vec::new(), Vec::new());
    let mut rows = Vec::new();
    for &d in dmaxes {
        let i = organize_field(&start, column, d, MonitorKind::Iso, Lbfgs::new(Backtracking::default()), 5)
            .unwrap_or_else(|e| {
                eprintln!("iso Dmax {d}: {e}");
                std::process::exit(2)
            });
        let a = organize_field(&start, column, d, MonitorKind::Aniso(5.0), Lbfgs::new(Backtracking::default()), 5)
            .unwrap_or_else(|e| {
                eprintln!("aniso Dmax {d}: {e}");
                std::process::exit(2)
            });
        eprintln!("Dmax {d}: iso N {} ({:.1} s), aniso N {} ({:.1} s)", i.n, i.seconds, a.n, a.seconds);
        iso_pts.push((i.max_error, i.n));
        s_iso.push((i.n as f64, i.max_error));
        s_aniso.push((a.n as f64, a.max_error));
        for (m, r) in [("iso", &i), ("aniso", &a)] {
            csv += &format!("{d},{m},{},{},{},{},{:?}\n", r.n, r.max_error, r.rms_error, r.seconds, r.termination);
        }
        rows.push((d, i, a));
    }
    for (d, i, a) in &rows {
        let ratio = count_at_error(&iso_pts, a.max_error).map_or("-".to_string(), |n| format!("{:.2}", n / a.n as f64));
        println!(
            "{d:>6} | {:>7} {:>9.3e} {:>9.3e} {:>8.2} {:>10} | {:>7} {:>9.3e} {:>9.3e} {:>8.2} {:>10} | {:>8}",
            i.n,
            i.max_error,
            i.rms_error,
            i.seconds,
            format!("{:?}", i.termination),
            a.n,
            a.max_error,
            a.rms_error,
            a.seconds,
            format!("{:?}", a.termination),
            ratio
        );
    }
    let path = dir.join("self_organize_3d.csv");
    std::fs::write(&path, csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    println!(
        "\nwrote {}  (N@err: isotropic particles needed for the anisotropic run's error, per anisotropic particle)",
        path.display()
    );
    let s = vec![
        Series { label: "isotropic".into(), points: s_iso, reference: false },
        Series { label: "anisotropic".into(), points: s_aniso, reference: false },
    ];
    match loglog(&dir.join("error_vs_n_3d"), "3D column: max gradient error against N", "N", "relative max error", &s) {
        Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
        Err(e) => eprintln!("{e}"),
    }
}
