//! Supports by count (METHOD §8): how many neighbours, and how sharp a window, make the design
//! order hold on point clouds that nobody tuned a default for.
//!
//! ```text
//! cargo run --release --example supports                # the defaults, 2D and 3D, four resolutions
//! cargo run --release --example supports -- --quick     # the defaults, small N (seconds)
//! cargo run --release --example supports -- --factors 1.5,2,3 --cutoffs 1.5,2,3 --margin 4
//!         [--dims 2,3] [--sizes2 N1,N2,..] [--sizes3 N1,N2,..] [--out DIR]
//! ```
//!
//! For every count factor `c` and margin `a` (a basis of `m` monomials gets `⌈c m⌉ + a`
//! neighbours) and window cut-off `r_c` (kernel widths at the support's edge), on four clouds (a
//! jittered grid in a random order, uniform random points, two clusters with a gap, a thin strip
//! or slab), isotropic and with random rotated tensors (lengths in `[h/1.5, 1.5h]`), orders 1–3:
//! the observed orders of ∂x, ∂xx and the Laplacian of a smooth function, max error against the
//! fill distance and RMS error against the mean spacing, over the interior and over every particle
//! (corners and faces included). Prints the worst margin below the design order per setting with
//! the time, and writes `supports.csv` (one row per case and kind).

mod support;

use std::fmt::Write as _;

use aniso_particles::dcpse::Support;
use aniso_particles::kernel::{COUNT_FACTOR, COUNT_MARGIN, DEFAULT_CUTOFF, Profile};
use aniso_particles::prelude::*;
use nalgebra::Const;
use paper::clouds::Cloud;
use paper::experiments::{CloudLevel, CloudSlopes};
use paper::fixed::{Fixed, cloud_level};

struct Row {
    dim: usize,
    factor: f64,
    cutoff: f64,
    cloud: Cloud,
    aniso: bool,
    order: usize,
    levels: Vec<CloudLevel>,
    slopes: Option<CloudSlopes>,
    failed: Option<String>,
}

#[allow(clippy::too_many_arguments)]
fn study<const D: usize>(sizes: &[usize], factor: f64, cutoff: f64, margin: usize, rows: &mut Vec<Row>)
where
    Const<D>: Fixed<D>,
{
    let method = |m: usize| -> Result<DcPse> {
        let k = (factor * m as f64).ceil() as usize + margin;
        Ok(DcPse::with_profile(1, Profile::gaussian(cutoff)?)?.with_support(Support::neighbors(k)))
    };
    for cloud in Cloud::ALL {
        for aniso in [false, true] {
            for order in 1..=3 {
                let with_order = |m: usize| -> Result<DcPse> { Ok(DcPse { order, ..method(m)? }) };
                let mut levels = Vec::new();
                let mut failed = None;
                for (level, &n) in sizes.iter().enumerate() {
                    // The strip holds 1/100 of the square's area: N/8 points make it 2 to 11
                    // spacings thick over the refinement and keep its errors above rounding.
                    let n = if cloud == Cloud::Strip { n / 8 } else { n };
                    match cloud_level::<D>(cloud, n, aniso, order, 1000 * level as u64 + 17, &with_order) {
                        Ok(l) => levels.push(l),
                        Err(e) => {
                            failed = Some(format!("N = {n}: {e}"));
                            break;
                        }
                    }
                }
                let slopes = failed.is_none().then(|| CloudSlopes::of(&levels));
                rows.push(Row { dim: D, factor, cutoff, cloud, aniso, order, levels, slopes, failed });
            }
        }
    }
}

fn list(name: &str, default: &[f64]) -> Vec<f64> {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == &format!("--{name}"))
        .and_then(|i| args.get(i + 1))
        .map(|v| v.split(',').filter_map(|s| s.trim().parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("supports");
    let factors = list("factors", &[COUNT_FACTOR]);
    let cutoffs = list("cutoffs", &[DEFAULT_CUTOFF]);
    let margin = list("margin", &[COUNT_MARGIN as f64])[0] as usize;
    let dims: Vec<usize> = list("dims", &[2.0, 3.0]).into_iter().map(|d| d as usize).collect();
    let sizes = |name: &str, q: &[f64], full: &[f64]| -> Vec<usize> {
        list(name, if quick { q } else { full }).into_iter().map(|v| v as usize).collect()
    };
    let s2 = sizes("sizes2", &[1000.0, 4000.0, 16000.0], &[4000.0, 16000.0, 64000.0, 256000.0]);
    let s3 = sizes("sizes3", &[2000.0, 8000.0, 27000.0], &[8000.0, 27000.0, 64000.0, 216000.0]);
    println!("neighbours per support: ceil(factor * m) + {margin}, m the basis size; 2D N = {s2:?}, 3D N = {s3:?}");
    let mut rows = Vec::new();
    for &d in &dims {
        for &f in &factors {
            for &c in &cutoffs {
                match d {
                    2 => study::<2>(&s2, f, c, margin, &mut rows),
                    3 => study::<3>(&s3, f, c, margin, &mut rows),
                    _ => eprintln!("dimension {d} skipped (2 or 3)"),
                }
            }
        }
    }

    let kinds = ["max_interior", "max_all", "rms_interior", "rms_all", "p99_interior", "p99_all"];
    let mut csv = String::from(
        "dim,factor,margin,cutoff,cloud,metric,order,kind,slope_dx,slope_dxx,slope_lap,finest_dx,finest_dxx,finest_lap,support_min,support_max,seconds,failed\n",
    );
    for r in &rows {
        let metric = if r.aniso { "aniso" } else { "iso" };
        let sl = r.slopes.map_or([[f64::NAN; 3]; 6], |s| s.kinds());
        let last = r.levels.last();
        for (j, (kind, v)) in kinds.iter().zip(sl).enumerate() {
            let fin = last.map_or([f64::NAN; 3], |l| {
                [l.max_interior, l.max_all, l.rms_interior, l.rms_all, l.p99[0], l.p99[1]][j]
            });
            let _ = writeln!(
                csv,
                "{},{},{margin},{},{},{metric},{},{kind},{},{},{},{:e},{:e},{:e},{},{},{},{}",
                r.dim,
                r.factor,
                r.cutoff,
                r.cloud.name(),
                r.order,
                v[0],
                v[1],
                v[2],
                fin[0],
                fin[1],
                fin[2],
                r.levels.iter().map(|l| l.support.0).min().unwrap_or(0),
                r.levels.iter().map(|l| l.support.1).max().unwrap_or(0),
                r.levels.iter().map(|l| l.seconds).sum::<f64>(),
                r.failed.as_deref().unwrap_or("").replace(',', ";")
            );
        }
    }
    let path = dir.join("supports.csv");
    if let Err(e) = std::fs::write(&path, csv) {
        eprintln!("cannot write {}: {e}", path.display());
        std::process::exit(2);
    }

    println!(
        "\nobserved − design order, worst over 4 clouds × iso/aniso × (dx, dxx, lap), interior/all: max error vs fill distance | RMS vs mean spacing | p99 vs mean spacing"
    );
    println!(
        "{:>2} {:>6} {:>4} | {:>47} | {:>47} | {:>47} | {:>7} failures",
        "D", "factor", "r_c", "r = 1: max | rms | p99", "r = 2: max | rms | p99", "r = 3: max | rms | p99", "time s",
    );
    for &d in &dims {
        for &f in &factors {
            for &c in &cutoffs {
                let sel: Vec<&Row> = rows.iter().filter(|r| r.dim == d && r.factor == f && r.cutoff == c).collect();
                let mut cells = Vec::new();
                for order in 1..=3 {
                    let of: Vec<CloudSlopes> =
                        sel.iter().filter(|r| r.order == order).filter_map(|r| r.slopes).collect();
                    let worst = |kind: usize| {
                        of.iter().flat_map(|s| s.kinds()[kind]).map(|s| s - order as f64).fold(f64::INFINITY, f64::min)
                    };
                    cells.push(format!(
                        "{:>+5.2} {:>+5.2} | {:>+5.2} {:>+5.2} | {:>+5.2} {:>+5.2}",
                        worst(0),
                        worst(1),
                        worst(2),
                        worst(3),
                        worst(4),
                        worst(5)
                    ));
                }
                let failures = sel.iter().filter(|r| r.failed.is_some()).count();
                let secs: f64 = sel.iter().flat_map(|r| r.levels.iter().map(|l| l.seconds)).sum();
                println!("{d:>2} {f:>6} {c:>4} | {} | {secs:>7.1} {failures}", cells.join(" | "));
            }
        }
    }
    if factors.len() * cutoffs.len() == 1 {
        println!(
            "\nper case: slopes (dx dxx lap) of max error (interior | all), RMS error (interior | all); finest interior max errors; support sizes"
        );
        for r in &rows {
            let label =
                format!("{}D {:>8} {:>5} r={}", r.dim, r.cloud.name(), if r.aniso { "aniso" } else { "iso" }, r.order);
            match (&r.failed, r.slopes, r.levels.last()) {
                (Some(e), _, _) => println!("{label}: FAILED {e}"),
                (None, Some(s), Some(l)) => {
                    let f = |v: [f64; 3]| format!("{:.2} {:.2} {:.2}", v[0], v[1], v[2]);
                    println!(
                        "{label}: max {} | {} ; rms {} | {} ; err {:.1e} {:.1e} {:.1e} ; support {}..{}",
                        f(s.max_interior),
                        f(s.max_all),
                        f(s.rms_interior),
                        f(s.rms_all),
                        l.max_interior[0],
                        l.max_interior[1],
                        l.max_interior[2],
                        r.levels.iter().map(|l| l.support.0).min().unwrap_or(0),
                        r.levels.iter().map(|l| l.support.1).max().unwrap_or(0)
                    )
                }
                _ => {}
            }
        }
    }
    println!("\nwrote {}", path.display());
}
