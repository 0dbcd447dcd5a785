//! `burgers`: the paper's 2D Burgers case against its pseudo-spectral reference, on one process
//! or on the ranks of an MPI run (`mpirun -n K`, the `mpi` build: every rank solves the reference,
//! the run is [`paper::burgers::run_ranks`], rank 0 writes the report; VTK output is one piece per
//! rank under a `.pvtp` per snapshot).

use aniso_particles::evolve::Scheme;
use aniso_particles::monitor::Vicinity;
use aniso_particles::observe::Progress;
use aniso_particles::organize::{FillOptions, ParticleLimit, StartRule};
use paper::burgers::{self, BurgersCase, BurgersOutput};
use paper::experiments::MonitorKind;
use serde::Serialize;

use crate::args::{BurgersArgs, MonitorArg, SchemeArg, StartArg, VicinityArg};
use crate::budget::{Budget, show};
use crate::organize::BYTES_PER_PARTICLE;
use crate::output::Outputs;
use crate::ranks::Ranks;

#[derive(Serialize)]
struct Timings {
    reference: f64,
    initial_organize: f64,
    rates: f64,
    reorganize: f64,
    scoring: f64,
    output: f64,
    total: f64,
}

#[derive(Serialize)]
struct Report {
    n: usize,
    n_history: Vec<(f64, usize)>,
    max_error: f64,
    rms_error: f64,
    monitor: String,
    re: f64,
    t_end: f64,
    steps: usize,
    reorganizations: usize,
    reference_n: usize,
    ranks: usize,
    timings_s: Timings,
}

/// Runs `burgers` (on one process, or on the ranks of an MPI run).
pub fn run(a: &BurgersArgs, budget: &Budget, ranks: &Ranks) -> Result<(), String> {
    let mut outputs = Outputs::new();
    if let Some(d) = &a.vtk_dir {
        outputs.output_folder("--vtk-dir", d)?;
    }
    if let Some(d) = &a.png {
        outputs.output_folder("--png", d)?;
    }
    if let Some(r) = &a.report {
        outputs.output("--report", r)?;
    }
    if a.c.is_some() && a.monitor != MonitorArg::Hessian {
        return Err("--c applies only to --monitor hessian".into());
    }
    if a.max_anisotropy.is_some() && a.monitor == MonitorArg::Iso {
        return Err("--max-anisotropy does not apply to --monitor iso".into());
    }
    let cap = a.max_anisotropy.unwrap_or(5.0);
    if !(cap >= 1.0 && cap.is_finite()) {
        return Err(format!("--max-anisotropy must be at least 1, got {cap}"));
    }
    let monitor = match a.monitor {
        MonitorArg::Iso => MonitorKind::Iso,
        MonitorArg::Aniso => MonitorKind::Aniso(cap),
        MonitorArg::Hessian => MonitorKind::Hessian { c: a.c.unwrap_or(a.dmax), cap },
    };
    let mut case = BurgersCase::paper(monitor);
    case.tolerance = a.tolerance;
    if !(a.re >= 0.0 && a.re.is_finite()) {
        return Err(format!("--re must be a non-negative number, got {}", a.re));
    }
    case.re = a.re;
    case.t_end = match a.t_end {
        Some(t) if t.is_finite() && t > 0.0 => t,
        Some(t) => return Err(format!("--t-end must be positive and finite, got {t}")),
        None if a.re > 0.0 => 0.126 / a.re,
        None => return Err("--re 0 needs --t-end (the default end time 0.126/Re is undefined)".into()),
    };
    case.dmax = a.dmax;
    case.dmin = a.dmin;
    case.scheme = match a.scheme {
        SchemeArg::Euler => Scheme::Euler,
        SchemeArg::Rk2 => Scheme::Rk2,
        SchemeArg::Rk4 => Scheme::Rk4,
    };
    case.reorganize_every = a.reorganize_every;
    case.reference_n = a.reference_n;
    case.seed = a.seed;
    if ranks.size() > 1 && a.tolerance.is_some() {
        return Err("--tolerance runs on one process so far (not under mpirun -n K with K > 1)".into());
    }
    case.start = match a.start {
        StartArg::Fill => StartRule::Fill(FillOptions { seed: a.seed, ..FillOptions::default() }),
        StartArg::Coarsened => StartRule::Coarsened,
    };
    case.vicinity = match a.vicinity {
        VicinityArg::Corrected => Vicinity::Corrected,
        VicinityArg::Paper => Vicinity::Provisional,
    };
    let budget_particles = (budget.bytes / BYTES_PER_PARTICLE) as usize;
    case.max_particles = match a.max_particles {
        Some(0) => return Err("--max-particles must be at least 1".into()),
        Some(m) if m > budget_particles => {
            return Err(format!(
                "--max-particles {m} would need about {}, more than the memory budget (--max-memory) holds",
                show(m as f64 * BYTES_PER_PARTICLE)
            ));
        }
        Some(m) => ParticleLimit::Fixed(m),
        None => ParticleLimit::Demand { factor: 4.0, cap: budget_particles },
    };
    // Everything is checked before the reference solve, which takes seconds.
    case.validate().map_err(|e| format!("{e} (--dmax, --dmin, --t-end, --reorganize-every, --reference-n)"))?;
    budget.check(&format!("the reference solution on {}² points", case.reference_n), case.reference_bytes())?;

    let t = std::time::Instant::now();
    let reference = case.reference().map_err(|e| e.to_string())?;
    let t_reference = t.elapsed().as_secs_f64();
    let output = BurgersOutput {
        vtk_dir: match &a.vtk_dir {
            Some(d) => Some(outputs.stage_folder(d)?),
            None => None,
        },
        vtk_every: a.vtk_every,
        png_dir: match &a.png {
            Some(d) => Some(outputs.stage_folder(d)?),
            None => None,
        },
    };
    let r = evolve(a, &case, &reference, &output, ranks)?;
    let report = if ranks.writes() { a.report.as_ref() } else { None };
    let written = report.map_or(Ok(()), |path| {
        let tm = r.timings;
        let report = Report {
            n: r.n,
            n_history: r.n_history.clone(),
            max_error: r.max_error,
            rms_error: r.rms_error,
            monitor: r.label.to_string(),
            re: case.re,
            t_end: case.t_end,
            steps: r.steps,
            reorganizations: r.reorganizations,
            reference_n: case.reference_n,
            ranks: ranks.size(),
            timings_s: Timings {
                reference: t_reference,
                initial_organize: tm.initial_organize,
                rates: tm.rates,
                reorganize: tm.reorganize,
                scoring: tm.scoring,
                output: tm.output,
                total: tm.total + t_reference,
            },
        };
        let json = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n";
        outputs.write_file(path, |w| w.write_all(json.as_bytes()).map_err(|e| e.to_string()))
    });
    // Every rank commits its files, or none does.
    ranks.agree(written)?;
    outputs.commit()?;
    if !ranks.writes() {
        return Ok(());
    }
    println!(
        "burgers ({}): N = {}, {} steps, {} self-organizations, max error {:.3e}, RMS error {:.3e} (relative to max |u_ref| = {:.4}), {:.2} s",
        r.label,
        r.n,
        r.steps,
        r.reorganizations,
        r.max_error,
        r.rms_error,
        reference.max_abs(),
        r.timings.total + t_reference
    );
    Ok(())
}

/// The run itself: [`burgers::run`] on one process, [`burgers::run_ranks`] on MPI ranks
/// (progress printed by rank 0).
fn evolve(
    a: &BurgersArgs,
    case: &BurgersCase,
    reference: &paper::spectral::SpectralSolution,
    output: &BurgersOutput,
    ranks: &Ranks,
) -> Result<burgers::BurgersRun, String> {
    #[cfg(feature = "mpi")]
    if let Ranks::Mpi(c) = ranks {
        use aniso_particles::dist::Comm;
        let r = if a.progress && c.rank() == 0 {
            burgers::run_ranks(c, case, reference, output, &mut Progress::default())
        } else {
            burgers::run_ranks(c, case, reference, output, &mut ())
        };
        return r.map_err(|e| crate::ranks::tagged(e, |e| e.to_string()));
    }
    let _ = ranks;
    if a.progress {
        burgers::run(case, reference, output, &mut Progress::default())
    } else {
        burgers::run(case, reference, output, &mut ())
    }
    .map_err(|e| e.to_string())
}
