//! The library measures itself: speed against error, scaling, memory, parallel efficiency and the
//! bandwidth ceiling, all from runs made here (no constants), written as tables (stdout, Markdown),
//! CSV files and PNG/SVG plots. `BENCHMARKS.md` holds the latest output.
//!
//! ```text
//! cargo run --release --example report              # the full report (about 70 s on 2 cores)
//! cargo run --release --example report -- --quick   # smaller sizes (about 15 s)
//!                                                   [--out DIR]
//! ```
//!
//! Sections:
//! - memory per particle (sizes, and resident memory measured around a 10⁶-particle build);
//! - the STREAM-style triad;
//! - time against N for each phase (neighbour list, stencil build, apply, energy + gradient) with the
//!   fitted exponent, and the stencil apply against the triad;
//! - 1 against 2 threads per phase;
//! - DC-PSE error against time (orders 1–3, iso and aniso, the Pareto front);
//! - self-organization iso against aniso, error against N and time, the paper's counts marked;
//! - energy against time for each minimizer.

mod support;

use std::fmt::Write as _;
use std::path::Path;

use aniso_particles::dcpse::SupportFallback;
use aniso_particles::io::csv;
use aniso_particles::io::plot::{Series, loglog};
use aniso_particles::optim::Objective;
use aniso_particles::organize::{Morse, PairEnergy};
use aniso_particles::prelude::*;
use nalgebra::Const;
use paper::experiments::{MonitorKind, TestFunction, apply_bytes, triad_bandwidth};
use paper::fixed::{Method, convergence_row, organize_ridge, organize_ridge_with};

/// The Markdown written to `report.md`, mirrored on stdout.
struct Out {
    md: String,
}

impl Out {
    fn line(&mut self, s: impl AsRef<str>) {
        println!("{}", s.as_ref());
        let _ = writeln!(self.md, "{}", s.as_ref());
    }
}

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("thread pool")
}

/// Least-squares slope of `log t` against `log N`.
fn exponent(points: &[(f64, f64)]) -> f64 {
    let pts: Vec<(f64, f64)> = points.iter().filter(|p| p.0 > 0.0 && p.1 > 0.0).map(|p| (p.0.ln(), p.1.ln())).collect();
    let n = pts.len() as f64;
    let (mx, my) = (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n);
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    sxy / sxx
}

/// A line of `/proc/self/status` (`VmRSS` now, `VmHWM` the peak), in bytes, where `/proc` has it.
fn status(key: &str) -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024.0)
}

/// Resets the peak resident memory (`VmHWM`) to the current one (Linux ≥ 4.0); `false` if not
/// supported.
fn reset_peak() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn dcpse<const D: usize>(order: usize, ops: &[Derivative<D>]) -> DcPse
where
    Const<D>: SpaceDim<D>,
{
    let _ = ops;
    let mut d = DcPse::new(order).expect("dcpse");
    d.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    d
}

/// Per-phase seconds of one set: list, build (gradient order 2), apply, energy + gradient.
#[derive(Clone, Copy, Debug, Default)]
struct Phases {
    list: f64,
    build: f64,
    apply: f64,
    energy: f64,
    apply_bytes: f64,
}

fn phases<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, reps: usize) -> Phases
where
    Const<D>: SpaceDim<D>,
{
    let ops = Derivative::<D>::gradient();
    let d = dcpse::<D>(2, &ops);
    let grad = Derivative::<D>::gradient();
    let (list, _) = support::time(reps, || d.supports(set, &grad, None).expect("supports"));
    let (all, st) = support::time(reps, || d.stencils(set, &ops, None).expect("stencils"));
    let u: Vec<f64> = set.positions().iter().map(|p| p[0].sin() + p[1]).collect();
    let mut out = vec![0.0; set.len()];
    let (apply, _) = support::time(reps * 5, || st.stencils[0].apply(&u, &mut out).expect("apply"));
    let pairs = NeighborList::gather(set, 2.6, None).expect("pairs").symmetrized().expect("symmetric");
    let mut e = PairEnergy::new(set.metrics(), &pairs, None, Morse::new(2.0).expect("morse"), 0.3).expect("energy");
    let x: Vec<f64> = set.positions().iter().flat_map(|p| p.iter().copied()).collect();
    let mut g = vec![0.0; x.len()];
    let (energy, _) = support::time(reps, || e.value_and_gradient(&x, &mut g));
    Phases { list, build: (all - list).max(0.0), apply, energy, apply_bytes: apply_bytes(&st.stencils[0]) }
}

fn plot(dir: &Path, stem: &str, title: &str, x: &str, y: &str, series: &[Series]) {
    match loglog(&dir.join(stem), title, x, y, series) {
        Ok((png, _)) => println!("  plot: {} (and .svg)", png.display()),
        Err(e) => eprintln!("plot {stem}: {e}"),
    }
}

fn series(label: impl Into<String>, points: Vec<(f64, f64)>) -> Series {
    Series { label: label.into(), points, reference: false }
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("report");
    let mut o = Out { md: String::new() };
    let threads = rayon::current_num_threads();
    o.line(format!("# aniso-particles report ({} mode, {threads} threads)\n", if quick { "quick" } else { "full" }));

    // 2. Memory.
    o.line("## Memory per particle\n");
    o.line("| item | 2D iso | 2D aniso | 3D iso | 3D aniso |");
    o.line("|---|---|---|---|---|");
    o.line(format!(
        "| positions + metric (bytes) | {} | {} | {} | {} |",
        ParticleSet::<2, Iso>::bytes_per_particle(),
        ParticleSet::<2, Tensor<2>>::bytes_per_particle(),
        ParticleSet::<3, Iso>::bytes_per_particle(),
        ParticleSet::<3, Tensor<3>>::bytes_per_particle()
    ));
    let n_mem = if quick { 200 } else { 1000 };
    let mut lists = Vec::new();
    let mut stencils = Vec::new();
    let mut measured = Vec::new();
    for aniso in [false, true] {
        let peak_ok = reset_peak();
        let before = status("VmRSS:");
        let (pts, h) = sample::distorted_grid::<2>(n_mem, 0.0, 1.0, 0.25, 1).expect("grid");
        let n = pts.len() as f64;
        let ops = Derivative::<2>::gradient();
        let d = dcpse::<2>(2, &ops);
        // Only the set measured is built: an isotropic run never allocates a tensor.
        let (bytes_set, st, kept) = if aniso {
            let t = sample::random_tensors::<2>(pts.len(), h, 4.0, 2).expect("tensors");
            let set = ParticleSet::new(pts, t).expect("set");
            let st = d.stencils(&set, &ops, None).expect("st");
            (ParticleSet::<2, Tensor<2>>::bytes_per_particle() as f64, st, status("VmRSS:"))
        } else {
            let set = ParticleSet::with_uniform_metric(pts, Iso::new(h).expect("h")).expect("set");
            let st = d.stencils(&set, &ops, None).expect("st");
            (ParticleSet::<2, Iso>::bytes_per_particle() as f64, st, status("VmRSS:"))
        };
        let peak = if peak_ok { status("VmHWM:") } else { None };
        let list_b = st.stencils[0].neighbors().bytes() as f64 / n;
        let st_b = st.stencils.iter().map(|s| s.bytes()).sum::<usize>() as f64 / n;
        lists.push(list_b);
        stencils.push(st_b);
        // + the diagnostics kept with the stencils (support u32, condition f64).
        let accounted = bytes_set + list_b + st_b + 12.0;
        let per = |x: Option<f64>| x.zip(before).map(|(a, b)| (a - b) / n);
        measured.push((per(kept), per(peak), accounted, n));
    }
    o.line(format!("| neighbour list (bytes, 2D, order-2 gradient support) | {:.0} | {:.0} | | |", lists[0], lists[1]));
    o.line(format!("| gradient stencils, 2 operators (bytes, 2D) | {:.0} | {:.0} | | |", stencils[0], stencils[1]));
    o.line("");
    o.line("| 2D, N | accounted (bytes/particle) | resident growth, kept | peak resident growth |");
    o.line("|---|---|---|---|");
    for (label, (kept, peak, acc, n)) in ["iso", "aniso"].iter().zip(&measured) {
        let f = |x: &Option<f64>| x.map_or("n/a".to_string(), |v| format!("{v:.0}"));
        o.line(format!("| {label}, {n:.0} | {acc:.0} | {} | {} |", f(kept), f(peak)));
    }
    o.line("\nAccounted: positions, metrics, the neighbour list, both gradient stencils and the diagnostics. \
            Resident growth is measured (`/proc/self/status`) from before the set is built to after its stencils are; \
            the peak includes the transient buffers of the build (the second search of the widening fallback, the per-chunk workspaces).");
    o.line("An isotropic set stores one scalar per particle (`Iso`), a 2D set two coordinates: the sizes above are `size_of` of the types the sets hold.\n");

    // 1. Triad.
    let bw = triad_bandwidth(1 << 24, 10);
    o.line(format!("## Bandwidth\n\nSTREAM-style triad, 3 × 2²⁴ doubles, median of 10: **{:.1} GB/s**\n", bw / 1e9));

    // 3–5. Scaling, threads, bandwidth.
    o.line("## Time against N\n");
    let sizes2: &[usize] = if quick { &[100, 178, 316] } else { &[100, 178, 316, 562, 1000] };
    let sizes3: &[usize] = if quick { &[22, 30, 40] } else { &[22, 30, 46, 67] };
    o.line("| D | kernels | N | list (s) | build (s) | apply (s) | energy+grad (s) | apply / triad |");
    o.line("|---|---|---|---|---|---|---|---|");
    let mut curves: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    let mut csv_rows: Vec<[f64; 8]> = Vec::new();
    let mut run_grid = |dim: usize, aniso: bool, o: &mut Out, curves: &mut Vec<(String, Vec<(f64, f64)>)>| {
        let sizes = if dim == 2 { sizes2 } else { sizes3 };
        let mut pts: [Vec<(f64, f64)>; 4] = Default::default();
        for &na in sizes {
            let (n, p) = if dim == 2 {
                let (i, a) = paper::experiments::benchmark_sets::<2>(na).expect("sets");
                let reps = if i.len() > 300_000 { 1 } else { 3 };
                (i.len(), if aniso { phases(&a, reps) } else { phases(&i, reps) })
            } else {
                let (i, a) = paper::experiments::benchmark_sets::<3>(na).expect("sets");
                let reps = if i.len() > 100_000 { 1 } else { 3 };
                (i.len(), if aniso { phases(&a, reps) } else { phases(&i, reps) })
            };
            let frac = p.apply_bytes / p.apply / bw;
            o.line(format!(
                "| {dim} | {} | {n} | {:.4} | {:.4} | {:.5} | {:.4} | {:.0} % |",
                if aniso { "aniso" } else { "iso" },
                p.list,
                p.build,
                p.apply,
                p.energy,
                100.0 * frac
            ));
            csv_rows.push([dim as f64, aniso as u8 as f64, n as f64, p.list, p.build, p.apply, p.energy, frac]);
            for (k, t) in [p.list, p.build, p.apply, p.energy].into_iter().enumerate() {
                pts[k].push((n as f64, t));
            }
        }
        let kind = if aniso { "aniso" } else { "iso" };
        for (k, name) in ["list", "build", "apply", "energy"].iter().enumerate() {
            curves.push((format!("{dim}D {kind} {name}"), pts[k].clone()));
        }
    };
    for dim in [2, 3] {
        for aniso in [false, true] {
            run_grid(dim, aniso, &mut o, &mut curves);
        }
    }
    o.line("\nFitted exponents `t ∝ N^a` (N log N over this range corresponds to a ≈ 1.07–1.09):\n");
    o.line("| phase | a |");
    o.line("|---|---|");
    let mut short_scaling = Vec::new();
    for (name, pts) in &curves {
        let a = exponent(pts);
        o.line(format!("| {name} | {a:.2} |"));
        if a > 1.15 {
            short_scaling.push(format!("{name} (a = {a:.2})"));
        }
    }
    if short_scaling.is_empty() {
        o.line("\nEvery phase scales as N log N or better over the measured range.");
    } else {
        o.line(format!("\n**Falls short of N log N:** {}.", short_scaling.join(", ")));
    }
    // Apply against the triad at the largest N of each grid (smaller sets sit partly in cache,
    // which is why they can exceed 100 %).
    for dim in [2.0, 3.0] {
        for aniso in [0.0, 1.0] {
            let Some(r) = csv_rows.iter().filter(|r| r[0] == dim && r[1] == aniso).max_by(|a, b| a[2].total_cmp(&b[2]))
            else {
                continue;
            };
            let kind = if aniso == 1.0 { "aniso" } else { "iso" };
            let verdict = if r[7] < 0.5 {
                "**falls short of half the triad bandwidth**"
            } else {
                "at least half the triad bandwidth"
            };
            o.line(format!("Apply, {dim}D {kind}, N = {:.0}: {:.0} % of the triad: {verdict}.", r[2], 100.0 * r[7]));
        }
    }
    o.line("(Fractions above 100 % at small N: the stencil's arrays fit in the caches, the triad's 400 MB do not.)");
    let series_t: Vec<Series> =
        curves.iter().filter(|(n, _)| n.starts_with("2D")).map(|(n, p)| series(n.clone(), p.clone())).collect();
    plot(&dir, "time_vs_n_2d", "time against N (2D)", "N", "seconds", &series_t);
    let series_t: Vec<Series> =
        curves.iter().filter(|(n, _)| n.starts_with("3D")).map(|(n, p)| series(n.clone(), p.clone())).collect();
    plot(&dir, "time_vs_n_3d", "time against N (3D)", "N", "seconds", &series_t);
    let header: Vec<String> = ["dim", "aniso", "n", "list_s", "build_s", "apply_s", "energy_s", "apply_over_triad"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let cols: Vec<Vec<f64>> = (0..8).map(|k| csv_rows.iter().map(|r| r[k]).collect()).collect();
    let _ = csv::write(&dir.join("scaling.csv"), &header, &cols);

    // 4. Threads.
    o.line("\n## 1 against 2 threads\n");
    let na = if quick { 178 } else { 316 };
    let (_, a2) = paper::experiments::benchmark_sets::<2>(na).expect("sets");
    // Alternate 1 and 2 threads over 5 rounds and keep each phase's best time: the machine is
    // shared and noisy, and the best of several runs is the least disturbed one.
    let (p1, p2) = (pool(1), pool(2));
    let best = |a: Phases, b: Phases| Phases {
        list: a.list.min(b.list),
        build: a.build.min(b.build),
        apply: a.apply.min(b.apply),
        energy: a.energy.min(b.energy),
        apply_bytes: a.apply_bytes,
    };
    let inf = Phases {
        list: f64::INFINITY,
        build: f64::INFINITY,
        apply: f64::INFINITY,
        energy: f64::INFINITY,
        apply_bytes: 0.0,
    };
    let (mut one, mut two) = (inf, inf);
    for _ in 0..5 {
        one = best(one, p1.install(|| phases(&a2, 1)));
        two = best(two, p2.install(|| phases(&a2, 1)));
    }
    o.line(format!("2D aniso, N = {} (best of 5 alternating rounds):\n", a2.len()));
    o.line("| phase | 1 thread (s) | 2 threads (s) | speed-up |");
    o.line("|---|---|---|---|");
    let mut short_threads = Vec::new();
    for (name, t1, t2, need) in [
        ("list", one.list, two.list, 1.7),
        ("build", one.build, two.build, 1.7),
        ("apply", one.apply, two.apply, 1.0),
        ("energy+grad", one.energy, two.energy, 1.7),
    ] {
        let s = t1 / t2;
        o.line(format!("| {name} | {t1:.4} | {t2:.4} | {s:.2}× |"));
        if s < need {
            short_threads.push(format!("{name} ({s:.2}×)"));
        }
    }
    // The machine's own ceiling in the same run: a compute-bound loop with no memory traffic.
    let spin = || {
        use rayon::prelude::*;
        let t0 = std::time::Instant::now();
        let v: f64 = (0..64u64)
            .into_par_iter()
            .map(|k| {
                let mut x = k as f64 * 1e-3;
                for _ in 0..400_000 {
                    x = x.mul_add(0.999_999, 1e-7).sin();
                }
                x
            })
            .sum();
        std::hint::black_box(v);
        t0.elapsed().as_secs_f64()
    };
    let (mut c1, mut c2) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..5 {
        c1 = c1.min(p1.install(spin));
        c2 = c2.min(p2.install(spin));
    }
    o.line(format!("| compute-bound reference loop (no memory traffic) | {c1:.4} | {c2:.4} | {:.2}× |", c1 / c2));
    if short_threads.is_empty() {
        o.line("\nEvery compute phase reaches 1.7× on two threads.");
    } else {
        o.line(format!(
            "\n**Below 1.7× on two threads:** {}. (Apply is bandwidth bound: its ceiling is the triad's own speed-up, not 2×. \
             The reference loop's {:.2}× is what this machine gives any compute-bound code in this run.)",
            short_threads.join(", "),
            c1 / c2
        ));
    }
    let triad1 = pool(1).install(|| triad_bandwidth(1 << 24, 10));
    o.line(format!("Triad on 1 thread: {:.1} GB/s ({:.2}× less than on 2).", triad1 / 1e9, bw / triad1));

    // 6. DC-PSE error against time.
    o.line("\n## DC-PSE: error against time (∂x of the smooth test function, 2D)\n");
    let res: &[usize] = if quick { &[32, 64, 128] } else { &[32, 64, 128, 256, 512] };
    let mut pareto: Vec<(f64, f64, String)> = Vec::new();
    let mut s_err = Vec::new();
    o.line("| kernels | order | N | max rel. error | seconds |");
    o.line("|---|---|---|---|---|");
    for aniso in [false, true] {
        for order in 1..=3 {
            let mut pts = Vec::new();
            for &na in res {
                let r = convergence_row::<2>(TestFunction::Smooth, order, aniso, na, 5).expect("row");
                let label = format!("{} r={order}", if aniso { "aniso" } else { "iso" });
                o.line(format!(
                    "| {} | {order} | {} | {:.2e} | {:.4} |",
                    if aniso { "aniso" } else { "iso" },
                    r.n,
                    r.dx_max,
                    r.seconds
                ));
                pts.push((r.seconds, r.dx_max));
                pareto.push((r.seconds, r.dx_max, format!("{label}, N = {}", r.n)));
            }
            s_err.push(series(format!("{} order {order}", if aniso { "aniso" } else { "iso" }), pts));
        }
    }
    pareto.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut front = Vec::new();
    let mut best = f64::INFINITY;
    for p in &pareto {
        if p.1 < best {
            best = p.1;
            front.push(p.clone());
        }
    }
    o.line("\nPareto front (fastest run for each error level reached):\n");
    for p in &front {
        o.line(format!("- {:.2e} in {:.4} s ({})", p.1, p.0, p.2));
    }
    s_err.push(Series {
        label: "Pareto front".into(),
        points: front.iter().map(|p| (p.0, p.1)).collect(),
        reference: true,
    });
    plot(&dir, "dcpse_error_vs_time", "DC-PSE ∂x: error against time", "seconds", "max relative error", &s_err);

    // 7. Self-organization, iso against aniso.
    o.line("\n## Self-organization: iso against aniso (ridge, paper Figs. 5–6)\n");
    let dmaxes: &[f64] = if quick { &[0.25, 0.14, 0.08] } else { &[0.25, 0.14, 0.08, 0.045, 0.025] };
    o.line("| Dmax | iso N | iso error | iso s | iso outer iterations (stop) | aniso N | aniso error | aniso s | aniso outer iterations (stop) |");
    o.line("|---|---|---|---|---|---|---|---|---|");
    let (mut iso_n, mut iso_t, mut an_n, mut an_t, mut n_dmax_iso, mut n_dmax_an) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &dm in dmaxes {
        let i = organize_ridge(dm, MonitorKind::Iso, 7).expect("iso");
        let a = organize_ridge(dm, MonitorKind::Aniso(5.0), 7).expect("aniso");
        o.line(format!(
            "| {dm} | {} | {:.2e} | {:.2} | {} ({:?}) | {} | {:.2e} | {:.2} | {} ({:?}) |",
            i.n, i.max_error, i.seconds, i.outer, i.termination, a.n, a.max_error, a.seconds, a.outer, a.termination
        ));
        iso_n.push((i.n as f64, i.max_error));
        iso_t.push((i.seconds, i.max_error));
        an_n.push((a.n as f64, a.max_error));
        an_t.push((a.seconds, a.max_error));
        n_dmax_iso.push((dm, i.n as f64));
        n_dmax_an.push((dm, a.n as f64));
    }
    plot(
        &dir,
        "organize_error_vs_n",
        "ridge: max gradient error against N",
        "N",
        "max error",
        &[series("iso", iso_n), series("aniso (cap 5)", an_n)],
    );
    plot(
        &dir,
        "organize_error_vs_time",
        "ridge: max gradient error against time",
        "seconds",
        "max error",
        &[series("iso", iso_t), series("aniso (cap 5)", an_t)],
    );
    // The paper reports its particle counts at the ends of the Dmax range (METHOD §7.3).
    let paper_iso = vec![(0.25, 764.0), (0.014, 109_579.0)];
    let paper_an = vec![(0.25, 203.0), (0.014, 32_722.0)];
    plot(
        &dir,
        "organize_n_vs_dmax",
        "ridge: particles against Dmax (paper's counts marked)",
        "Dmax",
        "N",
        &[
            series("iso", n_dmax_iso),
            series("aniso (cap 5)", n_dmax_an),
            Series { label: "paper iso (Dmax 0.25, 0.014)".into(), points: paper_iso, reference: true },
            Series { label: "paper aniso (Dmax 0.25, 0.014)".into(), points: paper_an, reference: true },
        ],
    );

    // Fig. 5: the cost of anisotropy against the cap, at one Dmax.
    let dm = if quick { 0.14 } else { 0.045 };
    o.line(format!("\n### The cost of anisotropy against its cap (Fig. 5), Dmax = {dm}\n"));
    let iso = organize_ridge(dm, MonitorKind::Iso, 11).expect("iso");
    o.line(format!(
        "isotropic: N = {}, max error {:.2e}, {:.2} s, {} outer iterations ({:?})\n",
        iso.n, iso.max_error, iso.seconds, iso.outer, iso.termination
    ));
    o.line("| cap | N aniso / iso | time aniso / iso | error aniso / iso |");
    o.line("|---|---|---|---|");
    let (mut rn, mut rt) = (Vec::new(), Vec::new());
    for cap in [1.0, 1.15, 2.0, 5.0, 10.0] {
        let a = organize_ridge(dm, MonitorKind::Aniso(cap), 11).expect("aniso");
        let (n_r, t_r, e_r) = (a.n as f64 / iso.n as f64, a.seconds / iso.seconds, a.max_error / iso.max_error);
        o.line(format!("| {cap} | {n_r:.2} | {t_r:.2} | {e_r:.2} |"));
        rn.push((cap, n_r));
        rt.push((cap, t_r));
    }
    o.line("\nThe paper (Fig. 5): time ratio 1.05 at cap 1, 1 at 1.15; at cap 5 about 0.2 of the particles and 0.33 of the time.");
    plot(
        &dir,
        "anisotropy_cost",
        "aniso / iso against the anisotropy cap (paper's points marked)",
        "cap",
        "ratio",
        &[
            series("particles", rn),
            series("time", rt),
            Series { label: "paper: particles".into(), points: vec![(5.0, 0.2)], reference: true },
            Series {
                label: "paper: time".into(),
                points: vec![(1.0, 1.05), (1.15, 1.0), (5.0, 0.33)],
                reference: true,
            },
        ],
    );

    // 8. Minimizers: energy against time on the same self-organization.
    o.line("\n## Minimizers: energy against time (ridge, aniso, Dmax = 0.08)\n");
    o.line("| minimizer | N | max error | seconds | final energy |");
    o.line("|---|---|---|---|---|");
    let mut s_energy = Vec::new();
    fn row(m: Method, o: &mut Out, s: &mut Vec<Series>) {
        let name = m.name();
        let r = organize_ridge_with(0.08, MonitorKind::Aniso(5.0), m, 7).expect("run");
        let last = r.energy_history.last().map_or(f64::NAN, |e| e.1);
        o.line(format!("| {name} | {} | {:.2e} | {:.2} | {last:.5e} |", r.n, r.max_error, r.seconds));
        let e0 = r.energy_history.iter().map(|e| e.1.abs()).fold(0.0, f64::max).max(1e-300);
        s.push(series(name, r.energy_history.iter().map(|&(t, e)| (t, e.abs() / e0)).collect()));
    }
    row(Method::SteepestDescent, &mut o, &mut s_energy);
    row(Method::NonlinearCg, &mut o, &mut s_energy);
    row(Method::Bfgs, &mut o, &mut s_energy);
    row(Method::Lbfgs, &mut o, &mut s_energy);
    plot(
        &dir,
        "minimizers_energy_vs_time",
        "energy (|E| / max|E|) against time",
        "seconds",
        "|energy|, scaled",
        &s_energy,
    );

    let md = dir.join("report.md");
    if let Err(e) = std::fs::write(&md, &o.md) {
        eprintln!("cannot write {}: {e}", md.display());
    }
    println!("\nwrote {} with the tables above; plots and CSV in {}", md.display(), dir.display());
}
