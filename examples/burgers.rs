//! The paper's 2D Burgers case (§5.4, Fig. 9; METHOD §7.4): `∂u/∂t + Re v·∇u = Δu`, `v = (u, u)`,
//! `u₀ = cos(2πx) cos(2πy)`, doubly periodic on `[0, 1]²`, `Re = 100`, `Dmax = 0.15`,
//! `Dmin = 0.01`, to `t = 0.126/Re`, with isotropic and anisotropic (gradient-aligned, cap 5)
//! self-organizing particles, RK4, self-organization every 5 steps; each with the monitors'
//! corrected vicinity (the library's default for this case) and with the paper's provisional one.
//!
//! First the pseudo-spectral reference is checked by its own refinement study (n, 2n, 4n);
//! then each particle run prints N, its error against the reference, and its time per phase.
//! Writes the Fig. 9 pictures (PNG, SVG), VTK time series with `.pvd` collections, and a CSV.
//!
//! ```text
//! cargo run --release --example burgers              # the paper's case (about a minute)
//! cargo run --release --example burgers -- --quick   # coarser reference and particles
//!                                                    [--lattice] [--out DIR] [--vtk-every K]
//! ```
//!
//! The first self-organization starts from a fill in the target metric (`--lattice`: from the
//! coarsened 40 × 40 lattice, the paper's start).

mod support;

use std::time::Instant;

use aniso_particles::monitor::Vicinity;
use aniso_particles::observe::{Event, Observer};
use aniso_particles::organize::StartRule;
use paper::burgers::{BurgersCase, BurgersOutput, u0};
use paper::experiments::MonitorKind;
use paper::spectral::SpectralBurgers;

fn fail(e: impl std::fmt::Display) -> ! {
    eprintln!("burgers: {e}");
    std::process::exit(2)
}

/// Prints a line every 10 steps.
struct Every10;
impl Observer for Every10 {
    fn observe(&mut self, e: &Event) -> std::ops::ControlFlow<()> {
        if let Event::Step(s) = e
            && (s.step % 10 == 0 || s.reorganized && s.step % 10 == 5)
        {
            eprintln!(
                "    step {:>4}: t·Re = {:.4}, dt = {:.2e} ({:?}), N = {}",
                s.step,
                s.t * 100.0,
                s.dt,
                s.limit,
                s.n
            );
        }
        std::ops::ControlFlow::Continue(())
    }
}

fn main() {
    let quick = support::flag("quick");
    let dir = support::out_dir("burgers");
    let args: Vec<String> = std::env::args().collect();
    let vtk_every = args
        .iter()
        .position(|a| a == "--vtk-every")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let mut cases = [
        BurgersCase::paper(MonitorKind::Iso),
        BurgersCase::paper(MonitorKind::Aniso(5.0)),
        BurgersCase { vicinity: Vicinity::Provisional, ..BurgersCase::paper(MonitorKind::Iso) },
        BurgersCase { vicinity: Vicinity::Provisional, ..BurgersCase::paper(MonitorKind::Aniso(5.0)) },
    ];
    if quick {
        for c in &mut cases {
            c.reference_n = 128;
            c.dmin = 0.02;
        }
    }
    if support::flag("lattice") {
        for c in &mut cases {
            c.start = StartRule::Coarsened;
        }
    }
    let case0 = cases[0];

    // The reference and its refinement study at the points of a 101² grid.
    let t = Instant::now();
    let probe: Vec<[f64; 2]> = (0..101 * 101).map(|i| [(i % 101) as f64 / 100.0, (i / 101) as f64 / 100.0]).collect();
    let coarse = SpectralBurgers::new(case0.reference_n / 4, case0.re).unwrap_or_else(|e| fail(e));
    let (d1, d2, reference) = coarse.refinement_study(u0, case0.t_end, &probe).unwrap_or_else(|e| fail(e));
    let t_ref = t.elapsed().as_secs_f64();
    let n = reference.n();
    println!("reference: pseudo-spectral IF-RK4, 2/3 dealiasing, Re = {}, t = {:.3e}", case0.re, case0.t_end);
    println!("  max |u_{} − u_{}| = {d1:.2e}", n / 4, n / 2);
    println!(
        "  max |u_{} − u_{}| = {d2:.2e}   (the {n}² solution is used; {} steps; {t_ref:.1} s for all three)",
        n / 2,
        n,
        reference.steps
    );
    println!("  max |u_ref| = {:.4}", reference.max_abs());

    let mut rows = Vec::new();
    for case in &cases {
        let vicinity = if case.vicinity == Vicinity::Corrected { "corrected" } else { "paper" };
        eprintln!("{} particles, {vicinity} vicinity:", case.label());
        let sub = dir.join(vicinity);
        let out = BurgersOutput { vtk_dir: Some(sub.join("vtk")), vtk_every, png_dir: Some(sub) };
        let r = paper::fixed::burgers(case, &reference, &out, &mut Every10).unwrap_or_else(|e| fail(e));
        rows.push((vicinity, r));
    }
    println!();
    println!(
        "| monitor | vicinity | N final | N min–max | steps | self-org. | max error | RMS error | initial org. (s) | rates (s) | re-org. (s) | total (s) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (vicinity, r) in &rows {
        let (lo, hi) = r.n_history.iter().fold((usize::MAX, 0), |(a, b), &(_, n)| (a.min(n), b.max(n)));
        println!(
            "| {} | {vicinity} | {} | {lo}–{hi} | {} | {} | {:.2e} | {:.2e} | {:.2} | {:.2} | {:.2} | {:.2} |",
            r.label,
            r.n,
            r.steps,
            r.reorganizations,
            r.max_error,
            r.rms_error,
            r.timings.initial_organize,
            r.timings.rates,
            r.timings.reorganize,
            r.timings.total
        );
    }
    println!();
    for pair in rows.chunks(2) {
        let ((v, iso), (_, aniso)) = (&pair[0], &pair[1]);
        println!(
            "{v} vicinity, aniso / iso: {:.2}× the particles, {:.2}× the max error, {:.2}× the time",
            aniso.n as f64 / iso.n as f64,
            aniso.max_error / iso.max_error,
            aniso.timings.total / iso.timings.total
        );
    }
    // Reorder the pairs above as (corrected iso, corrected aniso), (paper iso, paper aniso).
    let rows: Vec<_> = rows.into_iter().map(|(_, r)| r).collect();
    let csv = dir.join("burgers.csv");
    let header: Vec<String> = ["corrected", "aniso", "n", "steps", "max_error", "rms_error", "seconds"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let cols: Vec<Vec<f64>> = vec![
        (0..rows.len()).map(|i| (i < 2) as u8 as f64).collect(),
        rows.iter().map(|r| (r.label == "aniso") as u8 as f64).collect(),
        rows.iter().map(|r| r.n as f64).collect(),
        rows.iter().map(|r| r.steps as f64).collect(),
        rows.iter().map(|r| r.max_error).collect(),
        rows.iter().map(|r| r.rms_error).collect(),
        rows.iter().map(|r| r.timings.total).collect(),
    ];
    aniso_particles::io::csv::write(&csv, &header, &cols).unwrap_or_else(|e| fail(e));
    println!(
        "wrote {} and, per run under corrected/ and paper/, Fig. 9 pictures (PNG, SVG) and vtk/*.vtp with a .pvd collection",
        csv.display()
    );
}
