//! Helpers shared by the examples: the output folder and simple flags.
#![allow(dead_code)]

use std::path::PathBuf;

/// `--out DIR` if given, else `<temp>/aniso-particles/<name>`; created, and named on screen.
pub fn out_dir(name: &str) -> PathBuf {
    let args: Vec<String> = std::env::args().collect();
    let dir = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from)
        .unwrap_or_else(|| std::env::temp_dir().join("aniso-particles").join(name));
    if let Err(e) = std::fs::create_dir_all(&dir) {
        eprintln!("cannot create {}: {e}", dir.display());
        std::process::exit(2);
    }
    println!("output folder: {}", dir.display());
    dir
}

/// `true` when `--flag` is on the command line.
pub fn flag(name: &str) -> bool {
    std::env::args().any(|a| a == format!("--{name}"))
}

/// Runs `f` `reps` times (at least once); returns the median seconds and the last result.
pub fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut ts = Vec::new();
    let mut last = None;
    for _ in 0..reps.max(1) {
        let t0 = std::time::Instant::now();
        last = Some(f());
        ts.push(t0.elapsed().as_secs_f64());
    }
    (paper::experiments::median(&mut ts).unwrap_or(0.0), last.expect("at least one run"))
}

/// Runs `f` and `g` alternately `reps` times each (at least once): the medians of their seconds
/// and their last results. For ratios of two variants (one thread against two): a slow spell of
/// a shared machine falls on both, not on one.
pub fn time_alternating<T, U>(reps: usize, mut f: impl FnMut() -> T, mut g: impl FnMut() -> U) -> ((f64, T), (f64, U)) {
    let (mut tf, mut tg) = (Vec::new(), Vec::new());
    let (mut last_f, mut last_g) = (None, None);
    for _ in 0..reps.max(1) {
        let t0 = std::time::Instant::now();
        last_f = Some(f());
        tf.push(t0.elapsed().as_secs_f64());
        let t0 = std::time::Instant::now();
        last_g = Some(g());
        tg.push(t0.elapsed().as_secs_f64());
    }
    let med = |v: &mut Vec<f64>| paper::experiments::median(v).unwrap_or(0.0);
    ((med(&mut tf), last_f.expect("at least one run")), (med(&mut tg), last_g.expect("at least one run")))
}

/// Prints the table of a tolerance sweep (ε, N, true max error, its ratio to ε, the last
/// estimate, rounds, time, and the particles the isotropic and gradient-aligned Dmax sweeps
/// would need for the same error) and returns its CSV rows (`tolerance,…`).
pub fn tolerance_table(
    runs: &[paper::experiments::ToleranceRun<2>],
    iso: &[(f64, usize)],
    aniso: &[(f64, usize)],
) -> String {
    use paper::experiments::count_at_error;
    println!(
        "{:>8} | {:>7} {:>9} {:>7} {:>9} {:>6} {:>7} | {:>13} {:>15}",
        "ε", "N", "max err", "err/ε", "estimate", "rounds", "time s", "iso N@err / N", "aniso N@err / N"
    );
    let mut csv = String::new();
    for t in runs {
        let r = &t.run;
        let est = t.rounds.last().map_or(f64::NAN, |x| x.estimate);
        let vs = |pts: &[(f64, usize)]| {
            count_at_error(pts, r.max_error).map_or("-".into(), |n| format!("{:.2}", n / r.n as f64))
        };
        println!(
            "{:>8.1e} | {:>7} {:>9.3e} {:>7.2} {:>9.3e} {:>6} {:>7.2} | {:>13} {:>15}",
            t.tolerance,
            r.n,
            r.max_error,
            r.max_error / t.tolerance,
            est,
            t.rounds.len(),
            r.seconds,
            vs(iso),
            vs(aniso)
        );
        let rounds: Vec<String> = t.rounds.iter().map(|x| format!("{}:{:.3e}", x.n, x.estimate)).collect();
        csv += &format!(
            "{},tolerance,{},{},{},{},{},{},{},{:?},{}\n",
            t.tolerance,
            r.n,
            r.max_error,
            r.rms_error,
            r.seconds,
            r.outer,
            r.steps,
            r.short,
            r.termination,
            rounds.join(" ")
        );
    }
    csv
}

/// Prints the quality of distributions in their metric (METHOD §10: mesh ratio, packing density,
/// neighbour counts) and the churn of their last outer iteration; returns CSV rows
/// (`label,n,mesh_ratio,median_mesh_ratio,packing,nn_min,nn_median,nn_max,nn_cv,churn_last`).
pub fn quality_table(runs: &[(String, &paper::experiments::OrganizedRun<2>)]) -> String {
    println!(
        "{:>22} | {:>7} {:>7} {:>9} {:>8} {:>13} {:>6} {:>11}",
        "run", "N", "γ", "γ median", "packing", "neighbours", "cv", "churn last"
    );
    let mut csv = String::new();
    for (label, r) in runs {
        let q = &r.quality;
        let churn = r.churn.last().copied().unwrap_or(0);
        println!(
            "{:>22} | {:>7} {:>7.3} {:>9.3} {:>8.3} {:>13} {:>6.3} {:>11}",
            label,
            r.n,
            q.mesh_ratio,
            q.median_mesh_ratio,
            q.packing_density,
            format!("{}/{}/{}", q.neighbors_min, q.neighbors_median, q.neighbors_max),
            q.neighbors_cv,
            churn
        );
        csv += &format!(
            "{label},{},{},{},{},{},{},{},{},{churn}\n",
            r.n,
            q.mesh_ratio,
            q.median_mesh_ratio,
            q.packing_density,
            q.neighbors_min,
            q.neighbors_median,
            q.neighbors_max,
            q.neighbors_cv
        );
    }
    csv
}
