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
