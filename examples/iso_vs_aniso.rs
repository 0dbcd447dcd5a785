//! The cost of anisotropy (the paper's Fig. 5): for anisotropy-ratio caps 1, 1.15, 2, 5 and 10,
//! the particles and time the anisotropic method needs relative to the isotropic one at the same
//! max gradient error, on the ridge (`Dmax` swept, `Dmin = 0.001`, L-BFGS). The paper reports about
//! 5 % overhead at cap 1, break-even at 1.15, and at cap 5 about 5× fewer particles and 3× less time.
//!
//! ```text
//! cargo run --release --example iso_vs_aniso [-- --quick] [--out DIR]
//! ```

mod support;

use aniso_particles::io::plot::{Series, loglog};
use paper::experiments::{MonitorKind, RidgeRun, count_at_error};
use paper::fixed::organize_ridge;

fn run(d: f64, cap: MonitorKind) -> RidgeRun {
    organize_ridge(d, cap, 11).unwrap_or_else(|e| {
        eprintln!("Dmax {d}, cap {cap:?}: {e}");
        std::process::exit(2)
    })
}

/// Log-log interpolation of `y(err)` through `(err, y)` pairs.
fn at_error(pts: &[(f64, f64)], e: f64) -> Option<f64> {
    let mut p: Vec<(f64, f64)> = pts.iter().map(|&(err, y)| (err.ln(), y.ln())).collect();
    if p.len() < 2 {
        return None;
    }
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    let le = e.ln();
    let i = p.iter().position(|q| q.0 >= le).unwrap_or(p.len() - 1).clamp(1, p.len() - 1);
    let t = (le - p[i - 1].0) / (p[i].0 - p[i - 1].0);
    Some((p[i - 1].1 + t * (p[i].1 - p[i - 1].1)).exp())
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("iso_vs_aniso");
    let dmaxes: &[f64] = if quick { &[0.25, 0.14, 0.08] } else { &[0.25, 0.14, 0.08, 0.045, 0.025] };
    let iso: Vec<RidgeRun> = dmaxes.iter().map(|&d| run(d, MonitorKind::Iso)).collect();
    let iso_n: Vec<(f64, usize)> = iso.iter().map(|r| (r.max_error, r.n)).collect();
    let iso_t: Vec<(f64, f64)> = iso.iter().map(|r| (r.max_error, r.seconds)).collect();
    println!(
        "\nisotropic reference: {}",
        iso.iter()
            .map(|r| format!("Dmax {} → N {}, err {:.2e}, {:.2} s", r.dmax, r.n, r.max_error, r.seconds))
            .collect::<Vec<_>>()
            .join("; ")
    );
    println!(
        "\n{:>6} | {:>22} | {:>22} | per Dmax (N ratio, time ratio)",
        "cap", "particles aniso/iso", "time aniso/iso"
    );
    let mut csv = String::from("cap,dmax,n,max_error,seconds,n_ratio,time_ratio\n");
    let mut series_n = Vec::new();
    let mut series_t = Vec::new();
    for &cap in &[1.0, 1.15, 2.0, 5.0, 10.0] {
        let runs: Vec<RidgeRun> = dmaxes.iter().map(|&d| run(d, MonitorKind::Aniso(cap))).collect();
        let mut rn = Vec::new();
        let mut rt = Vec::new();
        for r in &runs {
            let n_iso = count_at_error(&iso_n, r.max_error);
            let t_iso = at_error(&iso_t, r.max_error);
            let (a, b) = (n_iso.map(|n| r.n as f64 / n), t_iso.map(|t| r.seconds / t));
            if let (Some(a), Some(b)) = (a, b) {
                rn.push(a);
                rt.push(b);
            }
            csv += &format!(
                "{cap},{},{},{},{},{},{}\n",
                r.dmax,
                r.n,
                r.max_error,
                r.seconds,
                a.unwrap_or(f64::NAN),
                b.unwrap_or(f64::NAN)
            );
        }
        let med = |v: &mut Vec<f64>| {
            v.sort_by(|a, b| a.total_cmp(b));
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        let detail = rn.iter().zip(&rt).map(|(a, b)| format!("({a:.2}, {b:.2})")).collect::<Vec<_>>().join(" ");
        let (mn, mt) = (med(&mut rn.clone()), med(&mut rt.clone()));
        println!(
            "{cap:>6} | {:>22} | {:>22} | {detail}",
            format!("{mn:.2} (1/{:.2})", 1.0 / mn),
            format!("{mt:.2} (1/{:.2})", 1.0 / mt)
        );
        series_n.push((cap, mn));
        series_t.push((cap, mt));
    }
    let path = dir.join("iso_vs_aniso.csv");
    std::fs::write(&path, csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    println!("\nwrote {}", path.display());
    println!(
        "(ratios below 1: the anisotropic method needs fewer particles / less time for the same max gradient error; medians over the Dmax sweep)"
    );
    let s = vec![
        Series { label: "particles aniso / iso".into(), points: series_n, reference: false },
        Series { label: "time aniso / iso".into(), points: series_t, reference: false },
        Series { label: "break-even".into(), points: vec![(1.0, 1.0), (10.0, 1.0)], reference: true },
    ];
    match loglog(
        &dir.join("ratios_vs_cap"),
        "Anisotropic against isotropic at equal error",
        "anisotropy cap",
        "ratio",
        &s,
    ) {
        Ok((png, svg)) => println!("wrote {} and {}", png.display(), svg.display()),
        Err(e) => eprintln!("{e}"),
    }
}
