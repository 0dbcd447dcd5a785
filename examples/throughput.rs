//! Speed against error for the foundation: neighbour search, stencil build and apply for an
//! order-2 gradient on distorted grids, 2D up to 10⁶ and 3D up to 3·10⁵ particles, isotropic and
//! anisotropic, with the error of the result and a STREAM-style triad measured in the same run;
//! then ∂x, the gradient, the Laplacian and the Hessian at orders 1–3 on 250 000 shuffled
//! jittered-grid particles (particles per second next to the error, and the build on one thread
//! against all); then a Laplacian rebuilt on a moving set, fresh and into the buffers of the
//! build before (page faults and time per build). Writes `throughput.csv`, `operators.csv` and
//! `rebuilds.csv`.
//!
//! ```text
//! cargo run --release --example throughput [-- --quick] [--out DIR]
//! ```
//! Times are medians of 3 runs (apply: of 10; the build on one thread and on all alternate, so
//! that a slow spell of a shared machine falls on both).

mod support;

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::prelude::*;
use nalgebra::Const;
use paper::experiments::{apply_bytes, triad_bandwidth};

struct Row {
    dim: usize,
    metric: &'static str,
    n: usize,
    support: f64,
    t_nb: f64,
    t_st: f64,
    t_ap: f64,
    err: f64,
    bw: f64,
}

fn case<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, metric: &'static str) -> Row
where
    Const<D>: SpaceDim<D>,
{
    let ops = Derivative::<D>::gradient();
    let mut dcpse = DcPse::new(2).expect("dcpse");
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    // Search alone (supports by count), then search + build; the build time is the difference
    // (on a set in no local order `stencils` keeps the rows in the curve's order from the search
    // to the build, which `supports` alone puts back: the difference is the build less that).
    let (t_nb, list) = support::time(3, || dcpse.supports(set, &ops, None).expect("supports").list);
    let (t_all, st) = support::time(3, || dcpse.stencils(set, &ops, None).expect("stencils"));
    let t_st = (t_all - t_nb).max(0.0);
    let tau = std::f64::consts::TAU;
    let u: Vec<f64> = set.positions().iter().map(|p| (tau * p[0]).sin() * (tau * p[1]).cos()).collect();
    let mut out = vec![0.0; set.len()];
    let (t_ap, _) = support::time(10, || st.stencils[0].apply(&u, &mut out).expect("apply"));
    let err = set
        .positions()
        .iter()
        .zip(&out)
        .filter(|(p, _)| p.iter().all(|c| (0.1..0.9).contains(c)))
        .map(|(p, d)| (d - tau * (tau * p[0]).cos() * (tau * p[1]).cos()).abs() / tau)
        .fold(0.0, f64::max);
    Row {
        dim: D,
        metric,
        n: set.len(),
        support: list.support_stats().mean,
        t_nb,
        t_st,
        t_ap,
        err,
        bw: apply_bytes(&st.stencils[0]) / t_ap,
    }
}

fn run<const D: usize>(n_axis: usize, rows: &mut Vec<Row>)
where
    Const<D>: SpaceDim<D>,
{
    let (pts, h) = sample::distorted_grid::<D>(n_axis, 0.0, 1.0, 0.25, 5).expect("grid");
    let iso = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h).expect("h")).expect("set");
    rows.push(case(&iso, "iso"));
    let t = sample::random_tensors::<D>(pts.len(), h, 4.0, 6).expect("tensors");
    rows.push(case(&ParticleSet::new(pts, t).expect("set"), "aniso"));
}

/// `u = sin 3x cos 2y` and its derivative by name (`dx`, `dy`, `dxx`, `dxy`, `dyy`, `lap`).
fn exact(name: &str, p: &[f64; 2]) -> f64 {
    let (s, c, s2, c2) = ((3.0 * p[0]).sin(), (3.0 * p[0]).cos(), (2.0 * p[1]).sin(), (2.0 * p[1]).cos());
    match name {
        "dx" => 3.0 * c * c2,
        "dy" => -2.0 * s * s2,
        "dxx" => -9.0 * s * c2,
        "dxy" => -6.0 * c * s2,
        "dyy" => -4.0 * s * c2,
        "lap" => -13.0 * s * c2,
        _ => f64::NAN,
    }
}

/// Particles per second of search + build + apply and the max error (relative to the largest
/// exact value, every particle) for operator families and orders on one 2D set, and the build
/// (search included) on one thread against the machine's threads.
fn operators(set: &ParticleSet<2, Iso>, csv: &mut String) {
    let u: Vec<f64> = set.positions().iter().map(|p| (3.0 * p[0]).sin() * (2.0 * p[1]).cos()).collect();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("pool");
    println!(
        "
2D, N = {}, u = sin 3x cos 2y, supports by count: operators and orders",
        set.len()
    );
    println!(
        "{:>9} {:>5} {:>6} | {:>9} {:>9} {:>9} | {:>9} {:>9} | {:>10}",
        "operator", "order", "nbrs", "search s", "build s", "apply s", "all Mp/s", "1→N thr", "max err"
    );
    let families: [(&str, Vec<Derivative<2>>); 4] = [
        ("dx", vec![Derivative::dx()]),
        ("gradient", Derivative::gradient()),
        ("lap", vec![Derivative::laplacian()]),
        ("hessian", Derivative::hessian()),
    ];
    for (name, ops) in &families {
        for order in 1..=3 {
            let dcpse = DcPse::new(order).expect("dcpse");
            let (t_nb, list) = support::time(3, || dcpse.supports(set, ops, None).expect("supports").list);
            let ((t_all, st), (t_one, _)) = support::time_alternating(
                3,
                || dcpse.stencils(set, ops, None).expect("stencils"),
                || one.install(|| dcpse.stencils(set, ops, None).expect("stencils")),
            );
            let mut outs = vec![vec![0.0; set.len()]; ops.len()];
            let (t_ap, _) = support::time(5, || {
                for (s, o) in st.stencils.iter().zip(outs.iter_mut()) {
                    s.apply(&u, o).expect("apply");
                }
            });
            let mut err: f64 = 0.0;
            for (s, o) in st.stencils.iter().zip(&outs) {
                let want: Vec<f64> = set.positions().iter().map(|p| exact(s.name(), p)).collect();
                let scale = want.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
                err = err.max(o.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max) / scale);
            }
            let all = set.len() as f64 / (t_all + t_ap);
            let speedup = t_one / t_all;
            println!(
                "{name:>9} {order:>5} {:>6.1} | {t_nb:>9.4} {:>9.4} {t_ap:>9.5} | {:>9.2} {speedup:>8.2}x | {err:>10.2e}",
                list.support_stats().mean,
                (t_all - t_nb).max(0.0),
                all / 1e6
            );
            csv.push_str(&format!(
                "{name},{order},{},{},{},{t_ap},{all},{speedup},{err}\n",
                list.support_stats().mean,
                t_nb,
                (t_all - t_nb).max(0.0)
            ));
        }
    }
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("throughput");
    let triad = triad_bandwidth(if quick { 1 << 22 } else { 1 << 25 }, 10);
    println!("threads: {}, STREAM-style triad: {:.2} GB/s", rayon::current_num_threads(), triad / 1e9);
    let mut rows = Vec::new();
    let (n2, n3): (&[usize], &[usize]) =
        if quick { (&[100, 316], &[22, 46]) } else { (&[100, 316, 1000], &[22, 46, 67]) };
    for &n in n2 {
        run::<2>(n, &mut rows);
    }
    for &n in n3 {
        run::<3>(n, &mut rows);
    }
    println!(
        "\n{:>2} {:>6} {:>8} {:>6} | {:>9} {:>9} {:>9} | {:>11} {:>11} | {:>8} {:>6} | {:>9}",
        "D",
        "metric",
        "N",
        "nbrs",
        "search s",
        "build s",
        "apply s",
        "all Mp/s",
        "apply Mp/s",
        "GB/s",
        "triad",
        "max err"
    );
    let mut csv = String::from(
        "dim,metric,n,mean_support,neighbors_s,stencil_s,apply_s,particles_per_s,apply_gb_s,triad_fraction,max_rel_error\n",
    );
    for r in &rows {
        let all = r.n as f64 / (r.t_nb + r.t_st + r.t_ap);
        println!(
            "{:>2} {:>6} {:>8} {:>6.1} | {:>9.4} {:>9.4} {:>9.5} | {:>11.2} {:>11.1} | {:>8.2} {:>5.0}% | {:>9.2e}",
            r.dim,
            r.metric,
            r.n,
            r.support,
            r.t_nb,
            r.t_st,
            r.t_ap,
            all / 1e6,
            r.n as f64 / r.t_ap / 1e6,
            r.bw / 1e9,
            100.0 * r.bw / triad,
            r.err
        );
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},{},{}\n",
            r.dim,
            r.metric,
            r.n,
            r.support,
            r.t_nb,
            r.t_st,
            r.t_ap,
            all,
            r.bw / 1e9,
            r.bw / triad,
            r.err
        );
    }
    let (pts, h) = sample::distorted_grid::<2>(if quick { 200 } else { 500 }, 0.0, 1.0, 0.25, 5).expect("grid");
    let set = ParticleSet::with_uniform_metric(sample::shuffled(pts, 9), Iso::new(h).expect("h")).expect("set");
    let mut ops_csv = String::from(
        "operator,order,mean_support,neighbors_s,stencil_s,apply_s,particles_per_s,threads_speedup,max_rel_error\n",
    );
    operators(&set, &mut ops_csv);
    let path = dir.join("operators.csv");
    std::fs::write(&path, ops_csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    let path = dir.join("rebuilds.csv");
    let rb = rebuilds(if quick { 300 } else { 1000 }, if quick { 4 } else { 8 });
    std::fs::write(&path, rb).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    let path = dir.join("throughput.csv");
    std::fs::write(&path, csv).unwrap_or_else(|e| eprintln!("cannot write {}: {e}", path.display()));
    println!("\nwrote {}", path.display());
    println!(
        "(Mp/s = million particles per second; GB/s of apply counts the bytes it streams, see experiments::apply_bytes)"
    );
}

/// Minor page faults of this process so far (`/proc/self/stat`, its 10th field); `None` where
/// there is no such file.
fn minor_faults() -> Option<u64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The fields after the command name, which is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    rest.split(' ').nth(7)?.parse().ok()
}

/// Repeated builds on a moving set, as a time stepper does at every stage: the Laplacian of order
/// 2 with the time stepper's method (`evolve::models::laplacian_method`) on an `n_axis²`
/// distorted grid whose particles move a little before every build, built fresh
/// (`DcPse::stencils`) and into the buffers of the build before (`DcPse::stencils_reusing`,
/// `Spare::keep`), alternating. Prints the page faults per particle and the median time of the
/// builds after the first two (the steady state); returns the CSV.
fn rebuilds(n_axis: usize, rounds: usize) -> String {
    use aniso_particles::evolve::models::laplacian_method;
    use aniso_particles::spare::Spare;
    let (pts, h) = sample::distorted_grid::<2>(n_axis, 0.0, 1.0, 0.3, 17).expect("grid");
    let n = pts.len();
    let dcpse = laplacian_method::<2>(2).expect("method");
    let ops = [Derivative::<2>::laplacian()];
    let mut spare = Spare::new();
    let (mut fresh, mut reused) = (Vec::new(), Vec::new());
    for r in 0..rounds {
        let moved: Vec<[f64; 2]> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| [p[0] + 0.05 * h * ((i + r) as f64).sin(), p[1] + 0.05 * h * ((i * 3 + r) as f64).cos()])
            .collect();
        let set = ParticleSet::with_uniform_metric(moved, Iso::new(1.0).expect("h")).expect("set");
        let f0 = minor_faults();
        let t = std::time::Instant::now();
        let st = dcpse.stencils(&set, &ops, None).expect("build");
        let dt = t.elapsed().as_secs_f64();
        drop(st);
        fresh.push((dt, minor_faults().zip(f0).map(|(a, b)| a - b)));
        let f0 = minor_faults();
        let t = std::time::Instant::now();
        let st = dcpse.stencils_reusing(&set, &ops, None, &mut spare).expect("build");
        let dt = t.elapsed().as_secs_f64();
        spare.keep(st);
        reused.push((dt, minor_faults().zip(f0).map(|(a, b)| a - b)));
    }
    println!(
        "\n2D, N = {n}, the Laplacian rebuilt on a moving set {rounds} times: fresh against into the kept buffers"
    );
    println!(" {:>18} | {:>26} | {:>16}", "build", "faults/particle, steady", "median build s");
    let mut csv = String::from("build,n,rounds,faults_per_particle_steady,median_build_s\n");
    for (name, runs) in [("fresh", &fresh), ("reusing a Spare", &reused)] {
        let steady = &runs[2.min(runs.len() - 1)..];
        let faults = steady.iter().map(|r| r.1).collect::<Option<Vec<u64>>>();
        let per = faults.map(|f| f.iter().sum::<u64>() as f64 / (f.len() as f64 * n as f64));
        let mut ts: Vec<f64> = steady.iter().map(|r| r.0).collect();
        let med = paper::experiments::median(&mut ts).unwrap_or(0.0);
        let shown = per.map_or("not measured".to_string(), |p| format!("{p:.4}"));
        println!(" {name:>18} | {shown:>26} | {med:>16.4}");
        csv += &format!("{name},{n},{rounds},{},{med}\n", per.map_or(f64::NAN, |p| p));
    }
    csv
}
