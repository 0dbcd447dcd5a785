//! A randomized robustness campaign over the public constructors, the neighbour search, the
//! stencil builder and the command-line tool: seeded random (often invalid) inputs, each call
//! wrapped in `catch_unwind`. It counts panics (there must be none), typed errors, successes, and
//! outputs with NaN (there must be none).
//!
//! ```text
//! cargo build --release && cargo run --release --example campaign [-- --inputs 100000 --cli 2000 --seed 1]
//! ```
//! Exits with code 1 if anything panicked or produced a NaN.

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
                let op = Operator::derivative(MultiIndex([r.random_range(0..3), r.random_range(0..3)]));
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
    if bad > 0 {
        println!("FAILED: {bad} inputs panicked or produced NaN");
        std::process::exit(1);
    }
    println!("0 panics, 0 NaN outputs");
}
