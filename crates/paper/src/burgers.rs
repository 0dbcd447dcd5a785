//! The paper's 2D Burgers experiment (METHOD §7.4, paper §5.4, Fig. 9), end to end.
//!
//! `∂u/∂t + Re v·∇u = Δu`, `v = (u, u)`, `u₀ = cos(2πx) cos(2πy)`, doubly periodic on `[0, 1]²`.
//! `u₀` is given on a lattice; the first self-organization starts from a fill of the box in the
//! target metric ([`BurgersCase::start`]; the paper coarsens the lattice) and the field is then
//! sampled exactly on the organized particles; they are moved by the Lagrangian model
//! [`Burgers`] with an explicit Runge–Kutta scheme, self-organizing every `k` steps. At the end the particle values are scored
//! against the pseudo-spectral reference ([`SpectralBurgers`]) evaluated exactly at the particle
//! positions: max and RMS error relative to the largest reference value.

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Const;

use crate::experiments::{MonitorKind, lattice_start};
use crate::spectral::{SpectralBurgers, SpectralSolution};
use aniso_particles::dist::{self, Comm, Decomposition, DistEvolved};
use aniso_particles::error::{Error, Result};
use aniso_particles::evolve::lagrangian::{EvolveOptions, Lagrangian};
use aniso_particles::evolve::models::Burgers;
use aniso_particles::evolve::rk::Scheme;
use aniso_particles::io::vtk::write_vtp;
use aniso_particles::metric::Kernel;
use aniso_particles::monitor::{GradientAligned, HessianMetric, Isotropic, Monitor, Resolution, Vicinity};
use aniso_particles::neighbors::{NeighborList, PeriodicBox};
use aniso_particles::observe::Observer;
use aniso_particles::optim::{Backtracking, Lbfgs};
use aniso_particles::organize::{FillOptions, OrganizeOptions, SelfOrganizer, StartRule};
use aniso_particles::particles::ParticleSet;
use aniso_particles::space::{Matrix, Real, SpaceDim};

/// The neighbourhood size `r*` of the case (METHOD §6.5); the VTK files count neighbours within it.
const R_STAR: Real = 2.0;

/// The initial condition `cos(2πx) cos(2πy)`.
pub fn u0(x: Real, y: Real) -> Real {
    (std::f64::consts::TAU * x).cos() * (std::f64::consts::TAU * y).cos()
}

/// The parameters of the case (defaults: the paper's).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BurgersCase {
    /// Reynolds number (100).
    pub re: Real,
    /// Largest spacing (0.15).
    pub dmax: Real,
    /// Smallest spacing (0.01).
    pub dmin: Real,
    /// End time (`0.126 / Re`).
    pub t_end: Real,
    /// The monitor.
    pub monitor: MonitorKind,
    /// The time integrator (RK4).
    pub scheme: Scheme,
    /// Self-organize every this many steps (5).
    pub reorganize_every: usize,
    /// Outer iterations of each self-organization after the first (10: measured on the paper's
    /// case, 40 took 1.5–3× longer for the same or larger errors).
    pub reorganize_outer: usize,
    /// Lattice points per axis of the set that carries `u₀` to the first self-organization (40).
    pub start_n: usize,
    /// Where the first self-organization's new set starts: a fill in the target metric (the
    /// default, METHOD §10), or the coarsened lattice (`StartRule::Coarsened`, the paper's).
    /// Later ones start from the organized set they re-organize.
    pub start: StartRule,
    /// Reference grid points per axis (256).
    pub reference_n: usize,
    /// The monitors' vicinity rule ([`Vicinity::Corrected`]; the paper's is
    /// [`Vicinity::Provisional`]).
    pub vicinity: Vicinity,
    /// Order of the DC-PSE interpolation of each self-organization (4).
    pub interpolation_order: usize,
    /// Seed of every random choice (1).
    pub seed: u64,
    /// The particle bound of every self-organization (the library's default).
    pub max_particles: aniso_particles::organize::ParticleLimit,
    /// Organize to this relative max gradient error instead (the error-target monitor, METHOD
    /// §9, with the anisotropy cap of `monitor`, 5 for the isotropic one), at the start and at
    /// every re-organization; `None` (the default): the monitor's own resolution.
    pub tolerance: Option<Real>,
}

impl BurgersCase {
    /// The paper's case with `monitor`.
    pub fn paper(monitor: MonitorKind) -> Self {
        BurgersCase {
            re: 100.0,
            dmax: 0.15,
            dmin: 0.01,
            t_end: 0.126 / 100.0,
            monitor,
            scheme: Scheme::Rk4,
            reorganize_every: 5,
            reorganize_outer: 10,
            start_n: 40,
            start: StartRule::Fill(FillOptions::default()),
            reference_n: 256,
            vicinity: Vicinity::Corrected,
            interpolation_order: 4,
            seed: 1,
            max_particles: aniso_particles::organize::ParticleLimit::default(),
            tolerance: None,
        }
    }

    /// Checks the case's parameters before anything is computed (the reference solve takes
    /// seconds): spacings, times, the schedule, and that the neighbourhoods stay within half the
    /// period.
    pub fn validate(&self) -> Result<()> {
        Resolution::new(self.dmin, self.dmax, R_STAR)?;
        if !(self.re >= 0.0 && self.re.is_finite()) {
            return Err(Error::param("re", format!("must be finite and non-negative, got {}", self.re)));
        }
        if !(self.t_end > 0.0 && self.t_end.is_finite()) {
            return Err(Error::param("t_end", format!("must be positive and finite, got {}", self.t_end)));
        }
        if self.reorganize_every == 0 {
            return Err(Error::param("reorganize_every", "must be at least 1 step"));
        }
        let o = OrganizeOptions::new(PeriodicBox::fully_periodic([0.0; 2], [1.0; 2])?);
        let reach = o.r_star * (1.0 + o.skin) * self.dmax;
        if 2.0 * reach >= 1.0 {
            return Err(Error::param(
                "dmax",
                format!(
                    "Dmax = {}: the particle neighbourhood r*(1 + skin) Dmax = {reach} is not below half the period 1 (Dmax < {:.4})",
                    self.dmax,
                    0.5 / (o.r_star * (1.0 + o.skin))
                ),
            ));
        }
        if !self.reference_n.is_power_of_two() || self.reference_n < 8 {
            return Err(Error::param(
                "reference_n",
                format!("the reference grid size must be a power of two of at least 8, got {}", self.reference_n),
            ));
        }
        if let Some(e) = self.tolerance
            && !(e > 0.0 && e < 1.0)
        {
            return Err(Error::param("tolerance", format!("must be in (0, 1), got {e}")));
        }
        Ok(())
    }

    /// Bytes the reference solve holds (its complex fields and FFT scratch), for memory budgets.
    pub fn reference_bytes(&self) -> f64 {
        (self.reference_n as f64).powi(2) * 16.0 * 12.0
    }

    /// The reference solution at `t_end` on `reference_n²` points.
    pub fn reference(&self) -> Result<SpectralSolution> {
        SpectralBurgers::new(self.reference_n, self.re)?.solve(u0, self.t_end)
    }

    /// The options of the first self-organization in `domain`.
    fn organize_options(&self, domain: PeriodicBox<2>) -> OrganizeOptions<2> {
        let mut opts = OrganizeOptions::new(domain);
        opts.seed = self.seed;
        opts.max_particles = self.max_particles;
        opts.interpolation_order = self.interpolation_order;
        opts.start = self.start;
        opts
    }

    /// Later self-organizations start from an organized set: fewer outer iterations.
    fn later_options(&self, first: OrganizeOptions<2>) -> OrganizeOptions<2> {
        let mut later = first;
        later.start = StartRule::Coarsened;
        later.max_outer = self.reorganize_outer;
        later.min_steps = later.min_steps.min(self.reorganize_outer * later.steps_per_outer / 2);
        later
    }

    /// A short label (`iso`, `aniso`, `hessian`, `tolerance`).
    pub fn label(&self) -> &'static str {
        if self.tolerance.is_some() {
            return "tolerance";
        }
        match self.monitor {
            MonitorKind::Iso => "iso",
            MonitorKind::Aniso(_) => "aniso",
            MonitorKind::Hessian { .. } => "hessian",
        }
    }
}

impl BurgersOutput {
    /// Creates the output folders.
    fn create_dirs(&self) -> Result<()> {
        for d in [&self.vtk_dir, &self.png_dir].into_iter().flatten() {
            std::fs::create_dir_all(d).map_err(|e| Error::Io(format!("cannot create {}: {e}", d.display())))?;
        }
        Ok(())
    }
}

/// Where a run writes what users look at.
#[derive(Clone, Debug, Default)]
pub struct BurgersOutput {
    /// VTK PolyData of every `vtk_every`-th step and the last, with a `.pvd` collection.
    pub vtk_dir: Option<PathBuf>,
    /// Steps between VTK files (0: first and last only).
    pub vtk_every: usize,
    /// PNG and SVG pictures of the initial and final particles (the paper's Fig. 9).
    pub png_dir: Option<PathBuf>,
}

/// Seconds per phase.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BurgersTimings {
    /// Self-organization to the initial condition.
    pub initial_organize: Real,
    /// Model rates over all stages (lists, stencils, application).
    pub rates: Real,
    /// Self-organization during the run.
    pub reorganize: Real,
    /// Scoring against the reference (its evaluation at the particles).
    pub scoring: Real,
    /// Files.
    pub output: Real,
    /// Everything (the reference solve excluded).
    pub total: Real,
}

/// The result of a run.
#[derive(Clone, Debug)]
pub struct BurgersRun {
    /// `iso`, `aniso` or `hessian`.
    pub label: &'static str,
    /// Final particle count.
    pub n: usize,
    /// `(t, N)` at the start and after every step.
    pub n_history: Vec<(Real, usize)>,
    /// Time steps.
    pub steps: usize,
    /// Self-organizations during the run.
    pub reorganizations: usize,
    /// Max error against the reference at `t_end`, relative to the largest reference value.
    pub max_error: Real,
    /// RMS error, same scale.
    pub rms_error: Real,
    /// Time per phase.
    pub timings: BurgersTimings,
    /// Final positions.
    pub positions: Vec<[Real; 2]>,
    /// Final smoothing tensors.
    pub tensors: Vec<Matrix<2>>,
    /// Final values.
    pub values: Vec<Real>,
    /// The reference at the final positions.
    pub reference: Vec<Real>,
    /// Files written.
    pub files: Vec<PathBuf>,
}

/// Runs `case` and scores it against `reference` (solved for the same `re` and `t_end`).
pub fn run<Obs: Observer>(
    case: &BurgersCase,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut Obs,
) -> Result<BurgersRun> {
    if (reference.t - case.t_end).abs() > 1e-12 * case.t_end.abs().max(1.0) {
        return Err(Error::param(
            "reference",
            format!("solved to t = {}, the case ends at {}", reference.t, case.t_end),
        ));
    }
    case.validate()?;
    if let Some(eps) = case.tolerance {
        let cap = match case.monitor {
            MonitorKind::Iso => 5.0,
            MonitorKind::Aniso(c) | MonitorKind::Hessian { cap: c, .. } => c,
        };
        return run_tolerance(case, eps, cap, reference, output, observer);
    }
    let mut res = Resolution::new(case.dmin, case.dmax, R_STAR)?;
    res.vicinity = case.vicinity;
    match case.monitor {
        MonitorKind::Iso => run_with(case, Isotropic { resolution: res }, reference, output, observer),
        MonitorKind::Aniso(cap) => run_with(case, GradientAligned::new(res, cap)?, reference, output, observer),
        MonitorKind::Hessian { c, cap } => {
            run_with(case, HessianMetric::new(res, c, cap)?, reference, output, observer)
        }
    }
}

fn run_with<Mon: Monitor<2> + Clone, Obs: Observer>(
    case: &BurgersCase,
    monitor: Mon,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut Obs,
) -> Result<BurgersRun>
where
    Const<2>: SpaceDim<2>,
{
    let t_total = Instant::now();
    let mut timings = BurgersTimings::default();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2])?;
    output.create_dirs()?;

    // Self-organize to u₀, then sample u₀ exactly on the new particles.
    let t = Instant::now();
    let start = lattice_start::<2>(case.start_n, |x| u0(x[0], x[1]))?;
    let opts = case.organize_options(domain);
    let mut organizer = SelfOrganizer::new(monitor.clone(), Lbfgs::new(Backtracking::default()), opts);
    let mut set = organizer.run(&start, "u", &mut ())?.set;
    let exact: Vec<Real> = set.positions().iter().map(|p| u0(p[0], p[1])).collect();
    set.set_field("u", exact)?;
    timings.initial_organize = t.elapsed().as_secs_f64();

    let later = case.later_options(opts);
    let reorganizer = SelfOrganizer::new(monitor, Lbfgs::new(Backtracking::default()), later);
    evolve_and_score(case, set, reorganizer, reference, output, observer, timings, t_total)
}

/// The run to a tolerance: the error-target monitor organizes the start to `eps` (rounds of
/// organize → estimate → re-target, u₀ sampled exactly on every round's particles) and every
/// re-organization holds it (at most two rounds each, from the constant the last one ended with).
fn run_tolerance<Obs: Observer>(
    case: &BurgersCase,
    eps: Real,
    cap: Real,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut Obs,
) -> Result<BurgersRun> {
    use aniso_particles::monitor::ErrorTarget;
    use aniso_particles::organize::{ToleranceOptions, ToleranceOrganizer};
    let t_total = Instant::now();
    let mut timings = BurgersTimings::default();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2])?;
    output.create_dirs()?;
    let t = Instant::now();
    let start = lattice_start::<2>(case.start_n, |x| u0(x[0], x[1]))?;
    let mut res = Resolution::new(case.dmin, case.dmax, R_STAR)?;
    res.vicinity = case.vicinity;
    let monitor = ErrorTarget::new(res, eps, 2, 1.0, cap)?;
    let opts = case.organize_options(domain);
    let tol = ToleranceOptions::new(2)?;
    let mut organizer = ToleranceOrganizer::new(monitor, Lbfgs::new(Backtracking::default()), opts, tol);
    let exact = |set: &mut ParticleSet<2, aniso_particles::metric::Tensor<2>>| {
        let u: Vec<Real> = set.positions().iter().map(|p| u0(p[0], p[1])).collect();
        set.set_field("u", u)
    };
    let set = organizer.organize(&start, "u", exact)?.organized.set;
    timings.initial_organize = t.elapsed().as_secs_f64();
    let later = case.later_options(opts);
    organizer.options = later;
    organizer.tolerance.max_rounds = 2;
    evolve_and_score(case, set, organizer, reference, output, observer, timings, t_total)
}

/// Time stepping from the organized `set` with `reorganizer`, then the score against the
/// reference and the output files.
#[allow(clippy::too_many_arguments)]
fn evolve_and_score<
    M: aniso_particles::metric::Kernel<2>,
    R: aniso_particles::evolve::Reorganizer<2, M>,
    Obs: Observer,
>(
    case: &BurgersCase,
    set: ParticleSet<2, M>,
    reorganizer: R,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut Obs,
    mut timings: BurgersTimings,
    t_total: Instant,
) -> Result<BurgersRun> {
    let mut files = Vec::new();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2])?;
    let label = case.label();
    let mut evolve = EvolveOptions::new(domain);
    evolve.scheme = case.scheme;
    evolve.reorganize_every = Some(case.reorganize_every);
    let mut sim = Lagrangian::new(set, Burgers::new::<2>(case.re)?, reorganizer, evolve)?;

    let t = Instant::now();
    let mut series: Vec<(Real, PathBuf)> = Vec::new();
    if let Some(dir) = &output.vtk_dir {
        let f = dir.join(format!("burgers_{label}_00000.vtp"));
        write_vtp(&f, sim.set(), Some(&NeighborList::gather(sim.set(), R_STAR, Some(&domain))?))?;
        series.push((0.0, f));
    }
    if let Some(dir) = &output.png_dir {
        files.extend(picture(dir, &format!("burgers_{label}_t0"), sim.set(), "t = 0")?);
    }
    timings.output += t.elapsed().as_secs_f64();

    let vtk_every = output.vtk_every;
    let vtk_dir = output.vtk_dir.clone();
    let mut out_seconds = 0.0;
    sim.run(case.t_end, observer, |s, info| {
        if let Some(dir) = &vtk_dir
            && vtk_every > 0
            && info.step % vtk_every == 0
            && s.t() < case.t_end
        {
            let c = Instant::now();
            let f = dir.join(format!("burgers_{label}_{:05}.vtp", info.step));
            write_vtp(&f, s.set(), Some(&NeighborList::gather(s.set(), R_STAR, Some(&domain))?))?;
            series.push((s.t(), f));
            out_seconds += c.elapsed().as_secs_f64();
        }
        Ok(())
    })?;
    timings.output += out_seconds;
    let et = sim.timings();
    timings.rates = et.rates;
    timings.reorganize = et.reorganize;
    let (steps, reorganizations, n_history) = (sim.steps(), sim.reorganizations(), sim.n_history().to_vec());

    // Score.
    let t = Instant::now();
    let mut set = sim.into_set();
    let positions = set.positions().to_vec();
    let values = set.field("u")?.to_vec();
    let refv = reference.eval_many(&positions);
    let scale = reference.max_abs();
    let (max_e, sum2) = deviations(&values, &refv);
    let n = positions.len();
    let (max_error, rms_error) = (max_e / scale, (sum2 / n as Real).sqrt() / scale);
    timings.scoring = t.elapsed().as_secs_f64();

    let t = Instant::now();
    if let Some(dir) = &output.vtk_dir {
        set.add_field("u_reference", refv.clone())?;
        set.add_field("error", values.iter().zip(&refv).map(|(v, r)| v - r).collect())?;
        let f = dir.join(format!("burgers_{label}_final.vtp"));
        let list = NeighborList::gather(&set, R_STAR, Some(&domain))?;
        write_vtp(&f, &set, Some(&list))?;
        series.push((case.t_end, f));
        let pvd = dir.join(format!("burgers_{label}.pvd"));
        aniso_particles::io::vtk::write_pvd(&pvd, &series)?;
        files.extend(series.into_iter().map(|(_, f)| f));
        files.push(pvd);
    }
    if let Some(dir) = &output.png_dir {
        let title = format!("t = 0.126/Re, {label}, N = {n}, max error {max_error:.2e}");
        files.extend(picture(dir, &format!("burgers_{label}_final"), &set, &title)?);
    }
    timings.output += t.elapsed().as_secs_f64();
    timings.total = t_total.elapsed().as_secs_f64();
    Ok(BurgersRun {
        label,
        n,
        n_history,
        steps,
        reorganizations,
        max_error,
        rms_error,
        timings,
        tensors: set.metrics().iter().map(|m| m.smoothing_tensor()).collect(),
        positions,
        values,
        reference: refv,
        files,
    })
}

/// The largest `|v − r|` and the sum of `(v − r)²` over the pairs of `values` and `reference`.
fn deviations(values: &[Real], reference: &[Real]) -> (Real, Real) {
    values.iter().zip(reference).fold((0.0, 0.0), |(m, s), (v, r)| (Real::max(m, (v - r).abs()), s + (v - r).powi(2)))
}

fn picture<M: Kernel<2>>(dir: &Path, stem: &str, set: &ParticleSet<2, M>, title: &str) -> Result<Vec<PathBuf>> {
    let tensors: Vec<Matrix<2>> = set.metrics().iter().map(|m| m.smoothing_tensor()).collect();
    let (png, svg) = aniso_particles::io::plot::particles_2d(
        &dir.join(stem),
        title,
        set.positions(),
        set.field("u")?,
        Some(&tensors),
        0.5,
        ([0.0; 2], [1.0; 2]),
    )?;
    Ok(vec![png, svg])
}

/// [`run`] on the ranks of `comm` (every stage distributed: [`dist::organize`] to `u₀` from the
/// lattice, whose points are dealt out round-robin and migrated to a balanced decomposition;
/// [`dist::burgers`] with [`SelfOrganizer`] as the [`DistReorganizer`](dist::DistReorganizer),
/// re-balancing after self-organizations; the score by global reductions). Every rank passes
/// the same `case` and `reference`. The counts, times, errors and the `(t, N)` history are the
/// run's on every rank; the particle arrays (`positions`, `tensors`, `values`, `reference`) are
/// every particle's in global order on rank 0 and empty elsewhere. VTK output is one piece per
/// rank (`STEM_R.vtp`, written by rank `R`) and a `STEM.pvtp` over them (rank 0), with a `.pvd`
/// of the `.pvtp`s; the pieces carry no neighbour counts. Pictures are drawn by rank 0. A run to
/// a tolerance (`case.tolerance`) is refused: it runs on one process so far.
pub fn run_ranks<C: Comm, Obs: Observer>(
    comm: &C,
    case: &BurgersCase,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut Obs,
) -> Result<BurgersRun> {
    comm.agree(
        if (reference.t - case.t_end).abs() > 1e-12 * case.t_end.abs().max(1.0) {
            Err(Error::param("reference", format!("solved to t = {}, the case ends at {}", reference.t, case.t_end)))
        } else {
            case.validate()
        }
        .and_then(|_| match case.tolerance {
            Some(_) => Err(Error::param("tolerance", "a run to a tolerance runs on one process so far")),
            None => Ok(()),
        }),
    )?;
    let mut res = Resolution::new(case.dmin, case.dmax, R_STAR)?;
    res.vicinity = case.vicinity;
    match case.monitor {
        MonitorKind::Iso => ranks_with(comm, case, Isotropic { resolution: res }, reference, output, observer),
        MonitorKind::Aniso(cap) => ranks_with(comm, case, GradientAligned::new(res, cap)?, reference, output, observer),
        MonitorKind::Hessian { c, cap } => {
            ranks_with(comm, case, HessianMetric::new(res, c, cap)?, reference, output, observer)
        }
    }
}

/// This rank's owned particles of `state` as a set with the fields `fields` (name, owned values).
fn owned_set<M: Kernel<2> + dist::Pack>(
    owned: &dist::LocalSet<2, M>,
    fields: &[(&str, &[Real])],
) -> Result<ParticleSet<2, M>> {
    let mut set = ParticleSet::new(owned.owned_positions(), owned.owned_metrics())?;
    for (name, v) in fields {
        set.add_field(name, v.to_vec())?;
    }
    Ok(set)
}

/// Writes this rank's piece `dir/STEM_R.vtp` of `set` and, on rank 0, `dir/STEM.pvtp` over the
/// pieces of all ranks; returns the `.pvtp`'s path (on every rank) and the files this rank wrote.
fn write_pieces<C: Comm, M: Kernel<2>>(
    comm: &C,
    dir: &Path,
    stem: &str,
    set: &ParticleSet<2, M>,
) -> Result<(PathBuf, Vec<PathBuf>)> {
    let piece = dir.join(format!("{stem}_{}.vtp", comm.rank()));
    let pvtp = dir.join(format!("{stem}.pvtp"));
    let wrote = write_vtp(&piece, set, None).and_then(|_| {
        if comm.rank() > 0 {
            return Ok(vec![piece.clone()]);
        }
        let pieces: Vec<String> = (0..comm.size()).map(|r| format!("{stem}_{r}.vtp")).collect();
        let fields: Vec<String> = set.field_names().map(str::to_string).collect();
        std::fs::write(&pvtp, aniso_particles::io::vtk::pvtp_string(&pieces, &fields, false))
            .map_err(|e| Error::Io(format!("cannot write {}: {e}", pvtp.display())))?;
        Ok(vec![pvtp.clone(), piece.clone()])
    });
    Ok((pvtp, comm.agree(wrote)?))
}

fn ranks_with<C: Comm, Mon: Monitor<2> + Clone, Obs: Observer>(
    comm: &C,
    case: &BurgersCase,
    monitor: Mon,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut Obs,
) -> Result<BurgersRun>
where
    Mon::Metric: dist::Pack,
{
    let t_total = Instant::now();
    let mut timings = BurgersTimings::default();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2])?;
    comm.agree(output.create_dirs())?;
    let label = case.label();
    let size = comm.size();

    // Self-organize to u₀ on the ranks, then sample u₀ exactly on the new particles.
    let t = Instant::now();
    let start = lattice_start::<2>(case.start_n, |x| u0(x[0], x[1]))?;
    let share: Vec<usize> = (comm.rank()..start.len()).step_by(size).collect();
    let pos: Vec<[Real; 2]> = share.iter().map(|&i| start.positions()[i]).collect();
    let met: Vec<_> = share.iter().map(|&i| start.metrics()[i]).collect();
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let u: Vec<Real> = pos.iter().map(|p| u0(p[0], p[1])).collect();
    let dec = Decomposition::balanced(comm, &pos, Some(&domain))?;
    let owned = dist::migrate(comm, &dec, &pos, &met, &ids, &[&u])?;
    let opts = case.organize_options(domain);
    let mut organizer = SelfOrganizer::new(monitor.clone(), Lbfgs::new(Backtracking::default()), opts);
    let r = dist::organize(comm, &mut organizer, &dec, &owned.local, &[("u", &owned.fields[0])], "u", &mut ())?;
    let local = r.local(size)?;
    let exact: Vec<Real> = local.owned_positions().iter().map(|p| u0(p[0], p[1])).collect();
    // The boxes were balanced on the lattice; the organizer re-cut them by its demand where the
    // shares were apart, and the count left after the final passes is evened out here.
    let mut state = DistEvolved::start(comm, r.decomposition.clone(), &local, &exact)?;
    state.balance(comm)?;
    timings.initial_organize = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let mut files = Vec::new();
    let mut series: Vec<(Real, PathBuf)> = Vec::new();
    if let Some(dir) = &output.vtk_dir {
        let set = owned_set(&state.owned, &[("u", &state.u)])?;
        let (pvtp, wrote) = write_pieces(comm, dir, &format!("burgers_{label}_00000"), &set)?;
        series.push((0.0, pvtp));
        files.extend(wrote);
    }
    if let Some(dir) = &output.png_dir {
        let set = owned_set(&state.owned, &[("u", &state.u)])?;
        if let Some(all) = dist::gather_set(comm, &set, &state.owned.owned_ids(), state.total())? {
            files.extend(comm.agree(picture(dir, &format!("burgers_{label}_t0"), &all, "t = 0"))?);
        } else {
            comm.agree(Ok(()))?;
        }
    }
    timings.output += t.elapsed().as_secs_f64();

    let later = case.later_options(opts);
    let mut reorganizer = SelfOrganizer::new(monitor, Lbfgs::new(Backtracking::default()), later);
    let mut evolve = EvolveOptions::new(domain);
    evolve.scheme = case.scheme;
    evolve.reorganize_every = Some(case.reorganize_every);
    let model = Burgers::new::<2>(case.re)?;
    let mut out_seconds = 0.0;
    let state = dist::burgers(comm, state, &model, &evolve, case.t_end, &mut reorganizer, observer, |s, info| {
        if let Some(dir) = &output.vtk_dir
            && output.vtk_every > 0
            && info.step % output.vtk_every == 0
            && s.t < case.t_end
        {
            let c = Instant::now();
            let set = owned_set(&s.owned, &[("u", &s.u)])?;
            let (pvtp, wrote) = write_pieces(comm, dir, &format!("burgers_{label}_{:05}", info.step), &set)?;
            series.push((s.t, pvtp));
            files.extend(wrote);
            out_seconds += c.elapsed().as_secs_f64();
        }
        Ok(())
    })?;
    timings.output += out_seconds;
    timings.rates = state.timings.rates;
    timings.reorganize = state.timings.reorganize;

    // Score: every rank its own particles, the sums over the ranks in rank order.
    let t = Instant::now();
    let positions = state.owned.owned_positions();
    let refv = reference.eval_many(&positions);
    let scale = reference.max_abs();
    let (max_e, sum2) = deviations(&state.u, &refv);
    let n = state.total();
    let max_e = comm.max(&[max_e])[0];
    let sum2: Real = comm.all_gather_real(sum2).iter().sum();
    let (max_error, rms_error) = (max_e / scale, (sum2 / n as Real).sqrt() / scale);
    timings.scoring = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let error: Vec<Real> = state.u.iter().zip(&refv).map(|(v, r)| v - r).collect();
    let set = owned_set(&state.owned, &[("u", &state.u), ("u_reference", &refv), ("error", &error)])?;
    if let Some(dir) = &output.vtk_dir {
        let (pvtp, wrote) = write_pieces(comm, dir, &format!("burgers_{label}_final"), &set)?;
        series.push((case.t_end, pvtp));
        files.extend(wrote);
        if comm.rank() == 0 {
            let pvd = dir.join(format!("burgers_{label}.pvd"));
            comm.agree(aniso_particles::io::vtk::write_pvd(&pvd, &series))?;
            files.push(pvd);
        } else {
            comm.agree(Ok(()))?;
        }
    }
    let all = dist::gather_set(comm, &set, &state.owned.owned_ids(), n)?;
    if let (Some(dir), Some(all)) = (&output.png_dir, &all) {
        let title = format!("t = 0.126/Re, {label}, N = {n}, max error {max_error:.2e}");
        files.extend(comm.agree(picture(dir, &format!("burgers_{label}_final"), all, &title))?);
    } else if output.png_dir.is_some() {
        comm.agree(Ok(()))?;
    }
    timings.output += t.elapsed().as_secs_f64();
    timings.total = t_total.elapsed().as_secs_f64();
    let (steps, reorganizations, n_history) = (state.steps, state.reorganizations, state.n_history);
    let (positions, tensors, values, reference) = match all {
        Some(all) => (
            all.positions().to_vec(),
            all.metrics().iter().map(|m| m.smoothing_tensor()).collect(),
            all.field("u")?.to_vec(),
            all.field("u_reference")?.to_vec(),
        ),
        None => Default::default(),
    };
    Ok(BurgersRun {
        label,
        n,
        n_history,
        steps,
        reorganizations,
        max_error,
        rms_error,
        timings,
        positions,
        tensors,
        values,
        reference,
        files,
    })
}
