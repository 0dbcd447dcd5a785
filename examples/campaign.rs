//! A randomized robustness campaign over the public constructors, the neighbour search, the
//! stencil builder and the command-line tool: seeded random (often invalid) inputs, each call
//! wrapped in `catch_unwind`. It counts panics (there must be none), typed errors, successes, and
//! outputs with NaN (there must be none).
//!
//! A second phase, the hostile afternoon, runs the tool with output paths that may coincide with
//! inputs, with one another or with things that are not files (symbolic links, `./` forms,
//! folders, devices, missing folders), on a full disk (a 64 KiB tmpfs where the machine lets this
//! process mount one, else the tool's injected write limit), under random memory budgets and
//! particle bounds. It counts panics, aborts, inputs changed, partial or leftover files, and
//! runaways (a run past its particle bound, or past a 60 s timeout); there must be none.
//!
//! ```text
//! cargo build --release && cargo run --release --example campaign [-- --inputs 100000 --cli 2000 --hostile 600 --seed 1]
//! ```
//! Exits with code 1 if anything panicked, aborted, produced a NaN, lost data or ran away.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::process::Command;

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::io::csv;
use aniso_particles::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng as Rng8;

#[derive(Default)]
struct Tally {
    ok: usize,
    err: usize,
    panics: usize,
    nan: usize,
}

impl Tally {
    fn run(&mut self, f: impl FnOnce() -> std::result::Result<bool, String>) {
        match catch_unwind(AssertUnwindSafe(f)) {
            Ok(Ok(true)) => self.ok += 1,
            Ok(Ok(false)) => self.nan += 1,
            Ok(Err(_)) => self.err += 1,
            Err(_) => self.panics += 1,
        }
    }
}

fn arg(name: &str, default: u64) -> u64 {
    let a: Vec<String> = std::env::args().collect();
    a.iter()
        .position(|x| x == &format!("--{name}"))
        .and_then(|i| a.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A value that is often ordinary and sometimes hostile.
fn value(r: &mut Rng8) -> f64 {
    match r.random_range(0..20) {
        0 => f64::NAN,
        1 => f64::INFINITY,
        2 => -f64::INFINITY,
        3 => 0.0,
        4 => 1e300,
        5 => 1e-300,
        6 => -r.random::<f64>(),
        _ => r.random::<f64>(),
    }
}

/// A random CSV file: half of them well formed (`x,y,u`, enough rows for a stencil, so that the
/// tool's success path is exercised too), the rest with hostile headers, cells and row lengths.
fn random_csv(r: &mut Rng8) -> String {
    if r.random_range(0..2) == 0 {
        let mut s = String::from("x,y,u\n");
        for _ in 0..r.random_range(20..120) {
            let (x, y) = (r.random::<f64>(), r.random::<f64>());
            s += &format!("{x},{y},{}\n", (3.0 * x).sin() * y);
        }
        return s;
    }
    let cols = ["x", "y", "z", "u", "v", "", "x"];
    let nc = r.random_range(1..6);
    let header: Vec<&str> =
        (0..nc)
            .map(|i| {
                if r.random_range(0..8) == 0 {
                    cols[r.random_range(0..cols.len())]
                } else {
                    ["x", "y", "u", "z", "w"][i]
                }
            })
            .collect();
    let mut s = header.join(",") + "\n";
    for _ in 0..r.random_range(0..60) {
        let n = if r.random_range(0..15) == 0 { r.random_range(0..8) } else { nc };
        let row: Vec<String> = (0..n)
            .map(|_| match r.random_range(0..25) {
                0 => "nan".into(),
                1 => "abc".into(),
                2 => "".into(),
                3 => "1e999".into(),
                _ => format!("{}", r.random::<f64>()),
            })
            .collect();
        s += &(row.join(",") + "\n");
    }
    s
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn main() {
    let inputs = arg("inputs", 100_000) as usize;
    let cli = arg("cli", 2000) as usize;
    let seed = arg("seed", 1);
    let mut r = Rng8::seed_from_u64(seed);
    // Panics are counted, not printed.
    std::panic::set_hook(Box::new(|_| {}));
    let mut t = [Tally::default(), Tally::default(), Tally::default(), Tally::default()];
    for i in 0..inputs {
        match i % 4 {
            // Metrics from arbitrary matrices.
            0 => {
                let m = Matrix::<3>::from_fn(|_, _| value(&mut r));
                let kind = r.random_range(0..3);
                t[0].run(|| match kind {
                    0 => Tensor::<3>::from_matrix(m).map(|x| finite(x.frame().as_slice())).map_err(|e| e.to_string()),
                    1 => Tensor::<3>::from_metric(m).map(|x| finite(x.frame().as_slice())).map_err(|e| e.to_string()),
                    _ => Iso::new(m[(0, 0)]).map(|x| x.h().is_finite()).map_err(|e| e.to_string()),
                });
            }
            // CSV text.
            1 => {
                let text = random_csv(&mut r);
                t[1].run(|| {
                    csv::parse(&text, "fuzz.csv")
                        .map(|tab| tab.columns.iter().all(|c| finite(c)))
                        .map_err(|e| e.to_string())
                });
            }
            // Small particle sets through lists and stencils.
            _ => {
                let n = if r.random_range(0..2) == 0 { r.random_range(0..30) } else { r.random_range(30..90) };
                let dup = r.random_range(0..6) == 0;
                let collinear = r.random_range(0..6) == 0;
                let mut pts: Vec<[f64; 2]> = (0..n)
                    .map(|_| if collinear { [r.random::<f64>(), 0.5] } else { [r.random::<f64>(), r.random::<f64>()] })
                    .collect();
                if dup && n > 1 {
                    pts[n - 1] = pts[0];
                }
                if r.random_range(0..10) == 0 && n > 0 {
                    pts[0][1] = value(&mut r);
                }
                let h = value(&mut r).abs() * 0.5;
                let order = r.random_range(0..4);
                let cutoff = value(&mut r) * 4.0;
                let widen = r.random_range(0..2) == 0;
                let op = Derivative::of(MultiIndex([r.random_range(0..3), r.random_range(0..3)]));
                let periodic = r.random_range(0..3) == 0;
                let u: Vec<f64> =
                    (0..n).map(|_| if r.random_range(0..20) == 0 { value(&mut r) } else { r.random() }).collect();
                t[2 + (i % 2)].run(|| {
                    let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).map_err(|e| e.to_string())?)
                        .map_err(|e| e.to_string())?;
                    let b = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).map_err(|e| e.to_string())?;
                    let pb = periodic.then_some(&b);
                    if i % 2 == 0 {
                        let l = NeighborList::symmetric(&set, cutoff, pb).map_err(|e| e.to_string())?;
                        return Ok(l.is_symmetric());
                    }
                    let mut d = DcPse::with_radius(order, cutoff).map_err(|e| e.to_string())?;
                    if widen {
                        d.fallback = if order > 1 && i % 3 == 0 {
                            SupportFallback::WidenThenLower { factor: 1.5, max_rounds: 2, min_order: 1 }
                        } else {
                            SupportFallback::Widen { factor: 1.5, max_rounds: 8 }
                        };
                    }
                    let st = d.stencils(&set, std::slice::from_ref(&op), pb).map_err(|e| e.to_string())?;
                    let out = st.stencils[0].apply_vec(&u).map_err(|e| e.to_string())?;
                    Ok(finite(&out))
                });
            }
        }
    }
    // The command-line tool on random files and parameters.
    let exe = std::env::current_exe().ok().and_then(|p| p.parent()?.parent().map(|d| d.join("aniso-particles")));
    let mut tool = Tally::default();
    let dir = std::env::temp_dir().join(format!("aniso-campaign-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    match exe.filter(|p| p.exists()) {
        None => println!("(the tool is not built: run `cargo build --release` first to include it)"),
        Some(exe) => {
            for k in 0..cli {
                let p = dir.join("p.csv");
                let o = dir.join("o.csv");
                let _ = std::fs::write(&p, random_csv(&mut r));
                let ops = ["dx", "dy", "lap", "grad", "d[2,1]", "dq", "dz", "d[9]"];
                let op = ops[r.random_range(0..ops.len())];
                let order = ["1", "2", "3", "2", "0", "x"][r.random_range(0..6)].to_string();
                let mut args: Vec<String> = vec![
                    "derive".into(),
                    "--points".into(),
                    p.display().to_string(),
                    "--field".into(),
                    "u".into(),
                    "--op".into(),
                    op.into(),
                    "--order".into(),
                    order,
                    "--out".into(),
                    o.display().to_string(),
                ];
                if k % 3 != 0 {
                    args.push("--widen".into());
                }
                if k % 7 == 0 {
                    args.push("--min-order".into());
                    args.push(["1", "2", "0", "9"][r.random_range(0..4)].into());
                }
                if k % 5 == 0 {
                    args.push("--spacing".into());
                    args.push(format!("{}", value(&mut r)));
                }
                let _ = std::fs::remove_file(&o);
                match Command::new(&exe).args(&args).output() {
                    Ok(out) => {
                        let stderr = String::from_utf8_lossy(&out.stderr);
                        let code = out.status.code();
                        if stderr.contains("panicked")
                            || stderr.contains("internal error")
                            || !matches!(code, Some(0) | Some(2))
                        {
                            tool.panics += 1;
                        } else if code == Some(0) {
                            let clean = csv::read(&o).map(|t| t.columns.iter().all(|c| finite(c))).unwrap_or(false);
                            if clean { tool.ok += 1 } else { tool.nan += 1 }
                        } else {
                            tool.err += 1;
                        }
                    }
                    Err(_) => tool.panics += 1,
                }
            }
        }
    }
    let hostile_runs = arg("hostile", 600) as usize;
    let hostile_tally =
        match std::env::current_exe().ok().and_then(|p| p.parent()?.parent().map(|d| d.join("aniso-particles"))) {
            Some(exe) if exe.exists() && hostile_runs > 0 => Some(hostile(&exe, &dir, hostile_runs, &mut r)),
            _ => None,
        };
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::panic::take_hook();
    println!("seed {seed}: {inputs} library inputs and {cli} tool runs");
    println!("{:>22} | {:>8} {:>12} {:>7} {:>7}", "target", "ok", "typed error", "NaN", "panics");
    let names = ["metrics", "CSV parser", "neighbour lists", "stencils + apply"];
    let mut bad = 0;
    for (name, x) in names.iter().zip(&t).chain(std::iter::once((&"command-line tool", &tool))) {
        println!("{name:>22} | {:>8} {:>12} {:>7} {:>7}", x.ok, x.err, x.nan, x.panics);
        bad += x.nan + x.panics;
    }
    if let Some(h) = &hostile_tally {
        println!(
            "\nhostile afternoon ({hostile_runs} tool runs, full disk by {}): {} succeeded, {} refused or failed with exit 2",
            h.disk, h.ok, h.refused
        );
        println!(
            "  panics {}, aborts {}, inputs changed {}, partial or leftover files {}, runaways {}",
            h.panics, h.aborts, h.inputs_changed, h.partial, h.runaways
        );
        for e in h.examples.iter().take(5) {
            println!("  e.g. {e}");
        }
        bad += h.panics + h.aborts + h.inputs_changed + h.partial + h.runaways;
    }
    if bad > 0 {
        println!("FAILED: {bad} runs panicked, aborted, produced NaN, lost data or ran away");
        std::process::exit(1);
    }
    println!("0 panics, 0 aborts, 0 NaN outputs, 0 partial files, 0 runaways");
}

#[derive(Default)]
struct Hostile {
    ok: usize,
    refused: usize,
    panics: usize,
    aborts: usize,
    inputs_changed: usize,
    partial: usize,
    runaways: usize,
    disk: &'static str,
    examples: Vec<String>,
}

/// Every regular file of a folder (not descending) with its bytes.
fn files(dir: &std::path::Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    let mut m = std::collections::BTreeMap::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_file() {
                m.insert(p.clone(), std::fs::read(&p).unwrap_or_default());
            }
        }
    }
    m
}

/// Tries to mount a 64 KiB tmpfs (needs privileges the machine may not grant).
fn small_disk(at: &std::path::Path) -> bool {
    let _ = std::fs::create_dir_all(at);
    Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
        .arg(at)
        .output()
        .is_ok_and(|o| o.status.success())
}

fn hostile(exe: &std::path::Path, dir: &std::path::Path, runs: usize, r: &mut Rng8) -> Hostile {
    let mut h = Hostile::default();
    let work = dir.join("hostile");
    let _ = std::fs::create_dir_all(&work);
    let full = dir.join("full");
    let mounted = small_disk(&full);
    h.disk = if mounted { "a 64 KiB tmpfs" } else { "the injected write limit" };
    // Inputs: a points file with tensor columns, a separate tensors file, links to them.
    let (pts, step) = sample::distorted_grid::<2>(40, 0.0, 1.0, 0.25, 5).unwrap();
    let mut ptext = String::from("x,y,u,t00,t01,t10,t11\n");
    let mut ttext = String::from("t00,t01,t10,t11\n");
    for p in &pts {
        ptext += &format!("{},{},{},{s},0,0,{s}\n", p[0], p[1], (-50.0 * (p[0] - 0.5f64).powi(2)).exp(), s = step);
        ttext += &format!("{s},0,0,{s}\n", s = 1.5 * step);
    }
    let points = work.join("p.csv");
    let tensors = work.join("t.csv");
    std::fs::write(&points, &ptext).unwrap();
    std::fs::write(&tensors, &ttext).unwrap();
    let link = work.join("link.csv");
    let _ = std::fs::remove_file(&link);
    #[cfg(unix)]
    let _ = std::os::unix::fs::symlink(&points, &link);
    let sub = work.join("sub");
    let _ = std::fs::create_dir_all(&sub);
    let s = |p: &std::path::Path| p.display().to_string();
    let choose_path = |r: &mut Rng8, name: &str, on_full: bool| -> String {
        match r.random_range(0..14) {
            0 => s(&points),
            1 => s(&tensors),
            2 => s(&link),
            3 => format!("{}/./p.csv", work.display()),
            4 => "/dev/null".into(),
            5 => s(&sub),
            6 => s(&work.join("missing").join(name)),
            7 => s(&work.join("shared.out")),
            _ if on_full && mounted => s(&full.join(name)),
            _ => s(&work.join(name)),
        }
    };
    for k in 0..runs {
        let on_full = r.random_range(0..3) == 0;
        let mut args: Vec<String> = Vec::new();
        let mut bound: Option<usize> = None;
        match r.random_range(0..10) {
            0..=5 => {
                args.extend(["derive", "--points", &s(&points), "--field", "u", "--op"].map(String::from));
                args.push(["dx", "lap", "grad", "hess", "d[2,1]"][r.random_range(0..5)].into());
                args.extend(["--out".into(), choose_path(r, "o.csv", on_full)]);
                if r.random_bool(0.5) {
                    args.extend(["--report".into(), choose_path(r, "r.json", on_full)]);
                }
                if r.random_bool(0.3) {
                    args.extend([
                        "--tensors".into(),
                        [s(&tensors), s(&points), s(&link)][r.random_range(0..3)].clone(),
                    ]);
                }
                if r.random_bool(0.3) {
                    args.extend(["--support".into(), ["1000000", "1500", "40", "3"][r.random_range(0..4)].into()]);
                }
            }
            6..=8 => {
                args.extend(["organize", "--points", &s(&points), "--field", "u", "--monitor"].map(String::from));
                args.push(["iso", "aniso", "hessian"][r.random_range(0..3)].into());
                let dmax = [0.2, 0.1, 0.05, 0.02][r.random_range(0..4)];
                args.extend([
                    "--dmax".into(),
                    format!("{dmax}"),
                    "--dmin".into(),
                    format!("{}", dmax * [0.02, 0.2, 1.0][r.random_range(0..3)]),
                ]);
                if r.random_bool(0.5) {
                    let b = [100usize, 500, 2000, 20000][r.random_range(0..4)];
                    bound = Some(b);
                    args.extend(["--max-particles".into(), b.to_string()]);
                }
                args.extend(["--max-outer".into(), "30".into()]);
                args.extend(["--out".into(), choose_path(r, "org.csv", on_full)]);
                if r.random_bool(0.4) {
                    args.extend(["--vtk".into(), choose_path(r, "org.vtp", on_full)]);
                }
                args.extend(["--report".into(), s(&work.join(format!("org{k}.json")))]);
            }
            _ => {
                args.extend(["burgers", "--monitor", "iso", "--dmin", "0.05", "--t-end", "0.0001"].map(String::from));
                args.extend([
                    "--reference-n".into(),
                    ["16", "32", "100000000", "134217728", "7"][r.random_range(0..5)].into(),
                ]);
                if r.random_bool(0.5) {
                    args.extend(["--vtk-dir".into(), choose_path(r, "vtk", on_full)]);
                }
                if r.random_bool(0.5) {
                    args.extend(["--report".into(), choose_path(r, "b.json", on_full)]);
                }
            }
        }
        if r.random_bool(0.3) {
            args.extend(["--max-memory".into(), ["64K", "1M", "32M", "1G"][r.random_range(0..4)].into()]);
        }
        let limit = (!mounted && on_full).then(|| r.random_range(100..60000).to_string());
        // The run's own inputs: the points of derive and organize, the file given as --tensors.
        let mut inputs: Vec<std::path::PathBuf> = Vec::new();
        if args[0] != "burgers" {
            inputs.push(points.clone());
        }
        if let Some(i) = args.iter().position(|a| a == "--tensors") {
            inputs.push(std::path::PathBuf::from(&args[i + 1]));
        }
        let before_inputs: Vec<Vec<u8>> = inputs.iter().map(|p| std::fs::read(p).unwrap_or_default()).collect();
        let before_work = files(&work);
        let before_full = files(&full);
        let mut cmd = Command::new("timeout");
        cmd.arg("60").arg(exe).args(&args);
        if let Some(l) = &limit {
            cmd.env("ANISO_PARTICLES_WRITE_LIMIT", l);
        }
        let Ok(out) = cmd.output() else {
            h.panics += 1;
            continue;
        };
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        let code = out.status.code();
        let label = format!("{} → {code:?}: {}", args.join(" "), stderr.lines().next().unwrap_or(""));
        match code {
            Some(124) => {
                h.runaways += 1;
                h.examples.push(format!("timeout: {label}"));
            }
            None | Some(134) | Some(137) => {
                h.aborts += 1;
                h.examples.push(format!("abort: {label}"));
            }
            Some(0) | Some(2) if stderr.contains("panicked") || stderr.contains("internal error") => {
                h.panics += 1;
                h.examples.push(format!("panic: {label}"));
            }
            Some(0) => h.ok += 1,
            Some(2) => h.refused += 1,
            Some(_) => {
                h.panics += 1;
                h.examples.push(format!("exit: {label}"));
            }
        }
        if inputs.iter().map(|p| std::fs::read(p).unwrap_or_default()).collect::<Vec<_>>() != before_inputs {
            h.inputs_changed += 1;
            h.examples.push(format!("input changed: {label}"));
            std::fs::write(&points, &ptext).unwrap();
            std::fs::write(&tensors, &ttext).unwrap();
        }
        // Temporary files never remain; a failed run leaves every file as it was.
        for d in [&work, &full] {
            let after = files(d);
            if after.keys().any(|p| p.to_string_lossy().contains(".aniso-")) {
                h.partial += 1;
                h.examples.push(format!("temporary left: {label}"));
            }
            let before = if d == &work { &before_work } else { &before_full };
            if code != Some(0) && after.iter().any(|(p, v)| before.get(p) != Some(v)) {
                h.partial += 1;
                h.examples.push(format!("changed by a failed run: {label}"));
            }
        }
        if code == Some(0)
            && let Some(b) = bound
            && let Some(rep) = args.iter().position(|a| a == "--report").map(|i| std::path::PathBuf::from(&args[i + 1]))
        {
            let n = std::fs::read_to_string(&rep).ok().and_then(|t| {
                t.split("\"n\": ").nth(1).and_then(|v| v.split(',').next()).and_then(|v| v.trim().parse::<usize>().ok())
            });
            if n.is_some_and(|n| n > b) {
                h.runaways += 1;
                h.examples.push(format!("past the bound {b}: {label}"));
            }
        }
        // Start the next run from a clean folder with the inputs as they were.
        std::fs::write(&points, &ptext).unwrap();
        std::fs::write(&tensors, &ttext).unwrap();
        let _ = std::fs::remove_file(&link);
        #[cfg(unix)]
        let _ = std::os::unix::fs::symlink(&points, &link);
        for (p, _) in files(&full) {
            let _ = std::fs::remove_file(p);
        }
        for (p, _) in files(&work) {
            if p != points && p != tensors && p != link {
                let _ = std::fs::remove_file(p);
            }
        }
        let _ = std::fs::remove_dir_all(work.join("vtk"));
        let _ = std::fs::remove_dir_all(full.join("vtk"));
    }
    if mounted {
        let _ = Command::new("umount").arg(&full).output();
    }
    h
}
