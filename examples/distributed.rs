//! Sizing a distributed run: the library's distributed stages (`aniso_particles::dist`) on K
//! ranks as threads of this process (the same code `mpirun -n K` runs over MPI), on random
//! points in 2D and 3D, with isotropic and anisotropic supports by count. For every K: the
//! particles a rank owns, its ghosts (the union of the supports that cross a face) and their
//! share, the stencil bytes per particle, the words one ghost refresh sends, the max error of
//! ∂x against the exact derivative (the same on every K: the rows are bitwise those of one
//! process), and the time of build + apply. Then a weak-scaling model for 10⁹ particles from the
//! measured ghost shares: a sub-domain of n particles has a ghost layer of about
//! `c · n^{(D−1)/D}` particles, so the share falls as `c / n^{1/D}`; `c` is fitted here.
//!
//! ```text
//! cargo run --release --example distributed [-- --quick] [-- --out DIR]
//! ```
//!
//! The time column is that of K ranks sharing this machine's cores (threads): it checks the
//! overhead of the distributed stages, not a speed-up; BENCHMARKS.md has MPI runs.

mod support;

use std::fmt::Write as _;
use std::time::Instant;

use aniso_particles::dist::{self, Comm, Decomposition, Pack};
use aniso_particles::prelude::*;

/// What one run on K ranks measured.
struct Row {
    ranks: usize,
    owned_max: usize,
    ghosts: usize,
    bytes_per_particle: f64,
    refresh_words: usize,
    error: f64,
    seconds: f64,
}

fn run<const D: usize, M: Kernel<D> + Pack>(points: &[[f64; D]], metrics: &[M], ranks: usize) -> Row
where
    Const<D>: SpaceDim<D>,
{
    let n = points.len();
    let u: Vec<f64> = points.iter().map(|x| (3.0 * x[0]).sin() * (2.0 * x[1]).cos()).collect();
    let exact: Vec<f64> = points.iter().map(|x| 3.0 * (3.0 * x[0]).cos() * (2.0 * x[1]).cos()).collect();
    let dcpse = DcPse::new(2).expect("order 2");
    let t = Instant::now();
    let out = dist::threads(ranks, |c| {
        let share: Vec<usize> = (c.rank()..n).step_by(c.size()).collect();
        let pos: Vec<[f64; D]> = share.iter().map(|&i| points[i]).collect();
        let met: Vec<M> = share.iter().map(|&i| metrics[i]).collect();
        let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
        let uu: Vec<f64> = share.iter().map(|&i| u[i]).collect();
        let dec = Decomposition::balanced(c, &pos, None).expect("decomposition");
        let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&uu]).expect("migration");
        let (local, st) = dist::stencils(c, &dcpse, &dec, &owned.local, &[Derivative::dx()]).expect("stencils");
        let v = dist::apply(c, &local, &st.stencils[0], &owned.fields[0]).expect("apply");
        let own = local.owned_ids();
        let err = own.iter().zip(&v).map(|(&g, d)| (d - exact[g as usize]).abs()).fold(0.0, f64::max);
        // Weights and diagonal, and the shared list (u32 indices, usize offsets).
        let list = st.stencils[0].neighbors();
        let bytes = st.stencils[0].bytes() + 4 * list.nnz() + 8 * (list.len() + 1);
        (local.owned(), local.ghosts(), bytes, err)
    });
    let seconds = t.elapsed().as_secs_f64();
    let scale = exact.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    Row {
        ranks,
        owned_max: out.iter().map(|o| o.0).max().unwrap_or(0),
        ghosts: out.iter().map(|o| o.1).sum(),
        bytes_per_particle: out.iter().map(|o| o.2 as f64).sum::<f64>() / n as f64,
        refresh_words: out.iter().map(|o| o.1).sum(),
        error: out.iter().map(|o| o.3).fold(0.0, f64::max) / scale,
        seconds,
    }
}

/// Bytes per particle of everything but the stencils: position, metric, one field and its
/// derivative.
fn state_bytes<const D: usize, M: Pack>() -> f64 {
    (8 * (D + M::WORDS + 2)) as f64
}

fn table(name: &str, n: usize, rows: &[Row], state: f64, report: &mut String) -> Vec<(f64, f64)> {
    let _ = writeln!(report, "\n{name}: {n} particles");
    let _ = writeln!(
        report,
        "{:>5} {:>10} {:>9} {:>7} {:>10} {:>12} {:>10} {:>8}",
        "ranks", "owned max", "ghosts", "share", "B/particle", "refresh MiB", "max err", "time s"
    );
    let mut fit = Vec::new();
    for r in rows {
        let share = r.ghosts as f64 / n as f64;
        let _ = writeln!(
            report,
            "{:>5} {:>10} {:>9} {:>7.4} {:>10.0} {:>12.3} {:>10.3e} {:>8.3}",
            r.ranks,
            r.owned_max,
            r.ghosts,
            share,
            r.bytes_per_particle + state * (1.0 + share),
            (r.refresh_words * 8) as f64 / (1 << 20) as f64,
            r.error,
            r.seconds
        );
        if r.ranks > 1 {
            fit.push(((n / r.ranks) as f64, share));
        }
    }
    fit
}

/// Fits `share = c / n^{1/D}` (least squares in log space, slope fixed by the geometry).
fn fit_c(points: &[(f64, f64)], d: usize) -> f64 {
    let logs: Vec<f64> = points.iter().map(|&(n, g)| g.ln() + n.ln() / d as f64).collect();
    (logs.iter().sum::<f64>() / logs.len() as f64).exp()
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("distributed");
    let ks = [1, 2, 4, 8];
    let (n2, n3) = if quick { (40_000, 30_000) } else { (400_000, 200_000) };
    let mut report = String::new();
    let p2 = sample::uniform_random::<2>(n2, [0.0; 2], [1.0; 2], 1).expect("points");
    let iso2 = vec![Iso::new(1.0).expect("h"); n2];
    let h2 = 1.0 / (n2 as f64).sqrt();
    let t2 = sample::random_tensors::<2>(n2, h2, 4.0, 2).expect("tensors");
    let p3 = sample::uniform_random::<3>(n3, [0.0; 3], [1.0; 3], 3).expect("points");
    let iso3 = vec![Iso::new(1.0).expect("h"); n3];
    let mut fits = Vec::new();
    let rows: Vec<Row> = ks.iter().map(|&k| run(&p2, &iso2, k)).collect();
    fits.push(("2D iso", 2, fit_c(&table("2D iso", n2, &rows, state_bytes::<2, Iso>(), &mut report), 2)));
    let rows: Vec<Row> = ks.iter().map(|&k| run(&p2, &t2, k)).collect();
    let f = table("2D aniso (axis ratio ≤ 4)", n2, &rows, state_bytes::<2, Tensor<2>>(), &mut report);
    fits.push(("2D aniso", 2, fit_c(&f, 2)));
    let rows: Vec<Row> = ks.iter().map(|&k| run(&p3, &iso3, k)).collect();
    fits.push(("3D iso", 3, fit_c(&table("3D iso", n3, &rows, state_bytes::<3, Iso>(), &mut report), 3)));

    let _ = writeln!(
        report,
        "\nWeak-scaling model, 10⁹ particles (ghost share = c / n^(1/D), n per rank; c fitted above):"
    );
    let _ = writeln!(
        report,
        "{:>10} {:>6} {:>8} {:>10} {:>8} {:>16}",
        "case", "c", "ranks", "n/rank", "share", "refresh MiB/rank"
    );
    for (name, d, c) in &fits {
        for ranks in [100usize, 1_000, 10_000] {
            let n = 1e9 / ranks as f64;
            let share = c / n.powf(1.0 / *d as f64);
            let _ = writeln!(
                report,
                "{name:>10} {c:>6.2} {ranks:>8} {n:>10.0e} {share:>8.4} {:>16.3}",
                share * n * 8.0 / (1 << 20) as f64
            );
        }
    }
    print!("{report}");
    let path = dir.join("distributed.txt");
    std::fs::write(&path, &report).expect("write the table");
    println!("\ntable written to {}", path.display());
}
