//! `organize`: self-organized particles for a field (Algorithm 1).

use aniso_particles::dist::Pack;
#[cfg(feature = "mpi")]
use aniso_particles::dist::{self, Comm, Decomposition};
use aniso_particles::io::{csv, vtk};
use aniso_particles::monitor::{ErrorTarget, GradientAligned, HessianMetric, Isotropic, Monitor, Resolution};
use aniso_particles::neighbors::local_spacing;
use aniso_particles::observe::Progress;
use aniso_particles::optim::{Backtracking, Bfgs, Lbfgs, Minimizer, NonlinearCg, SteepestDescent, StrongWolfe};
use aniso_particles::organize::{
    FillOptions, OrganizeOptions, Organized, PairWeight, ParticleLimit, Round, SelfOrganizer, StartRule,
    ToleranceOptions, Walls, organize_to_tolerance,
};
use aniso_particles::prelude::*;
use nalgebra::Const;
use serde::Serialize;

use crate::args::{Case, MinimizerArg, MonitorArg, OrganizeArgs, PairWeightArg, StartArg, WallsArg};
use crate::budget::{Budget, show};
use crate::input::{self, AXES, Points};
use crate::output::Outputs;
use crate::ranks::Ranks;

/// Heap bytes a particle of self-organization holds at most (positions, target tensor, its share
/// of the pair and neighbour lists, the minimizer's history), for the memory budget.
pub const BYTES_PER_PARTICLE: f64 = 2048.0;

type Exact<'a, const D: usize> = Option<&'a dyn Fn(&[f64; D]) -> (f64, [f64; D])>;

/// The monitor-independent parts of a run.
struct Job<'a, const D: usize> {
    args: &'a OrganizeArgs,
    outputs: Outputs,
    field: String,
    exact: Exact<'a, D>,
    periodic: Option<PeriodicBox<D>>,
    budget_particles: usize,
    /// One process, or the ranks of an MPI run (read by the `mpi` build only).
    #[cfg_attr(not(feature = "mpi"), allow(dead_code))]
    ranks: &'a Ranks,
}

/// Parses `--box lo,hi,...`.
fn parse_box<const D: usize>(s: &str) -> Result<([f64; D], [f64; D]), String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("--box must be {} numbers lo,hi per axis, got `{s}`", 2 * D))?;
    if v.len() != 2 * D {
        return Err(format!("--box must be {} numbers lo,hi per axis for {D}D data, got {}", 2 * D, v.len()));
    }
    Ok((std::array::from_fn(|k| v[2 * k]), std::array::from_fn(|k| v[2 * k + 1])))
}

/// Runs `organize`.
/// Runs `organize` (on one process, or on the ranks of an MPI run).
pub fn run(a: &OrganizeArgs, budget: &Budget, ranks: &Ranks) -> Result<(), String> {
    let mut outputs = Outputs::new();
    if let Some(p) = &a.points {
        outputs.input("--points", p)?;
    }
    if let Some(m) = &a.metric {
        outputs.input("--metric", m)?;
    }
    for (label, path) in [("--out", &a.out), ("--report", &a.report)] {
        if let Some(p) = path {
            outputs.output(label, p)?;
        }
    }
    if let Some(v) = &a.vtk {
        for (i, p) in crate::derive::piece_paths("--vtk", v, ranks.size())?.iter().enumerate() {
            outputs.output(if i == 0 { "--vtk" } else { "--vtk (a piece)" }, p)?;
        }
    }
    // Options that do not apply to the chosen monitor are refused, not ignored.
    if a.c.is_some() && a.monitor != MonitorArg::Hessian {
        return Err("--c applies only to --monitor hessian".into());
    }
    if a.max_anisotropy.is_some() && a.monitor == MonitorArg::Iso {
        return Err("--max-anisotropy does not apply to --monitor iso".into());
    }
    if let Some(cap) = a.max_anisotropy
        && !(cap >= 1.0 && cap.is_finite())
    {
        return Err(format!(
            "--max-anisotropy must be at least 1 (the ratio of the longest to the shortest axis), got {cap}"
        ));
    }
    if ranks.size() > 1 && a.tolerance.is_some() {
        return Err(
            "--tolerance runs on one process (the rounds of organize → estimate are not distributed yet)".into()
        );
    }
    let budget_particles = (budget.bytes / BYTES_PER_PARTICLE) as usize;
    match (a.case, &a.points) {
        (Some(Case::Ridge2d), _) => {
            let start = paper::experiments::ridge_start().map_err(|e| e.to_string())?;
            let exact = |x: &[f64; 2]| paper::experiments::ridge(x);
            let domain = ([0.0; 2], [1.0; 2]);
            let job = Job {
                args: a,
                outputs,
                field: "u".into(),
                exact: Some(&exact),
                periodic: None,
                budget_particles,
                ranks,
            };
            job.monitor(start, domain, None)
        }
        (None, Some(path)) => {
            let table = input::read_table(path, budget)?;
            if input::dimension(&table, path)? == 3 {
                points::<3>(a, outputs, table, budget_particles, ranks)
            } else {
                points::<2>(a, outputs, table, budget_particles, ranks)
            }
        }
        (None, None) => Err("give --case ridge2d or --points P.csv --field u".into()),
    }
}

fn points<const D: usize>(
    a: &OrganizeArgs,
    outputs: Outputs,
    table: csv::Table,
    budget_particles: usize,
    ranks: &Ranks,
) -> Result<(), String>
where
    Const<D>: SpaceDim<D>,
{
    let path = a.points.as_ref().expect("points given");
    let field = a.field.clone().expect("clap requires --field with --points");
    let pts = Points::<D>::new(path, table)?;
    if AXES[..D].contains(&field.as_str()) || input::is_tensor_column(&field, D) {
        return Err(format!("--field {field} is a coordinate or tensor column"));
    }
    pts.field(&field)?;
    // The data's bounding box and spacing: the box may not reach beyond the data.
    let n = pts.positions.len();
    let mut lo = [f64::INFINITY; D];
    let mut hi = [f64::NEG_INFINITY; D];
    for p in &pts.positions {
        for k in 0..D {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let h = local_spacing(&pts.positions).map_err(|e| input::describe(&e, &pts))?;
    let mut hs = h.clone();
    hs.sort_by(|x, y| x.total_cmp(y));
    let h_med = hs[n / 2];
    let domain = match &a.domain {
        None if a.periodic => {
            return Err("--periodic needs --box: the period cannot be inferred from the points (the last point of a \
                        period is not on its upper face)"
                .into());
        }
        None => (lo, hi),
        Some(b) => {
            let (blo, bhi) = parse_box::<D>(b)?;
            for k in 0..D {
                if !(blo[k] < bhi[k]) {
                    return Err(format!("--box: axis {k} needs lo < hi, got [{}, {}]", blo[k], bhi[k]));
                }
                if !a.periodic && (blo[k] < lo[k] - 0.5 * h_med || bhi[k] > hi[k] + 0.5 * h_med) {
                    return Err(format!(
                        "--box [{}, {}] on axis {} reaches beyond the data [{}, {}] by more than half their spacing \
                         ({:.3e}): the field would be extrapolated there; give a box within the data",
                        blo[k],
                        bhi[k],
                        AXES[k],
                        lo[k],
                        hi[k],
                        0.5 * h_med
                    ));
                }
                if a.periodic && (lo[k] < blo[k] || hi[k] >= bhi[k]) {
                    return Err(format!(
                        "--box [{}, {}) on axis {} does not hold the data [{}, {}] (periodic boxes are half-open)",
                        blo[k], bhi[k], AXES[k], lo[k], hi[k]
                    ));
                }
            }
            (blo, bhi)
        }
    };
    let periodic = if a.periodic {
        Some(PeriodicBox::fully_periodic(domain.0, domain.1).map_err(|e| e.to_string())?)
    } else {
        None
    };
    // Fields: every column but the coordinates and the tensor entries.
    let fields: Vec<(&String, &Vec<f64>)> = pts
        .table
        .header
        .iter()
        .zip(&pts.table.columns)
        .filter(|(name, _)| !AXES[..D].contains(&name.as_str()) && !input::is_tensor_column(name, D))
        .collect();
    let has_tensors = input::tensor_layout(path, &pts.table, D)?.is_some();
    if has_tensors && a.metric.is_some() {
        return Err(format!(
            "{} has tensor columns (t00, ...) and --metric is given: one source of tensors, please",
            path.display()
        ));
    }
    let job = Job { args: a, outputs, field, exact: None, periodic, budget_particles, ranks };
    if has_tensors || a.metric.is_some() {
        let t = match &a.metric {
            Some(m) => aniso_particles::io::gmf::read_metric_for::<D>(m, &pts.positions)
                .map_err(|e| input::describe(&e, &pts))?,
            None => input::read_tensors::<D>(path, &pts.table, n)?,
        };
        let mut start = ParticleSet::new(pts.positions.clone(), t).map_err(|e| input::describe(&e, &pts))?;
        for (name, col) in &fields {
            start.add_field(name, col.to_vec()).map_err(|e| e.to_string())?;
        }
        job.monitor(start, domain, Some(&pts))
    } else {
        let metrics = h.into_iter().map(Iso::new).collect::<Result<Vec<_>>>().map_err(|e| e.to_string())?;
        let mut start = ParticleSet::new(pts.positions.clone(), metrics).map_err(|e| input::describe(&e, &pts))?;
        for (name, col) in &fields {
            start.add_field(name, col.to_vec()).map_err(|e| e.to_string())?;
        }
        job.monitor(start, domain, Some(&pts))
    }
}

#[derive(Serialize)]
struct Timings {
    derivatives: f64,
    monitor: f64,
    adapt: f64,
    lists: f64,
    metric_interpolation: f64,
    minimize: f64,
    field_interpolation: f64,
    total: f64,
}

#[derive(Serialize)]
struct Report {
    n: usize,
    dim: usize,
    start: usize,
    demand: f64,
    max_particles: usize,
    field_scale: f64,
    max_error: Option<f64>,
    rms_error: Option<f64>,
    timings_s: Timings,
    iterations: usize,
    descent_steps: usize,
    short: usize,
    termination: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    tolerance: Option<Tolerance>,
}

/// The rounds of a `--tolerance` run.
#[derive(Serialize)]
struct Tolerance {
    tolerance: f64,
    met: bool,
    estimate_max: f64,
    /// The round (0-based) whose particles are the result: the last, or the one before when the
    /// last stagnated.
    chosen: usize,
    rounds: Vec<RoundReport>,
}

#[derive(Serialize)]
struct RoundReport {
    constant: f64,
    n: usize,
    estimate_max: f64,
    estimate_p99: f64,
    termination: String,
    outer: usize,
    seconds: f64,
}

impl From<&Round> for RoundReport {
    fn from(r: &Round) -> Self {
        RoundReport {
            constant: r.constant,
            n: r.n,
            estimate_max: r.estimate,
            estimate_p99: r.estimate_p99,
            termination: format!("{:?}", r.termination),
            outer: r.outer,
            seconds: r.seconds,
        }
    }
}

/// An error with its place in the input file, when the particles came from one.
fn located<const D: usize>(e: Error, pts: Option<&Points<D>>) -> String
where
    Const<D>: SpaceDim<D>,
{
    match pts {
        Some(p) => input::describe(&e, p),
        None => e.to_string(),
    }
}

/// The error of a run, with the flags that move a particle bound the user did not set.
fn run_error<const D: usize>(e: Error, a: &OrganizeArgs, pts: Option<&Points<D>>) -> String
where
    Const<D>: SpaceDim<D>,
{
    match e {
        Error::TooManyParticles { .. } if a.max_particles.is_none() => format!(
            "{} (the cap is what the memory budget holds, at about {} per particle; --max-memory, --max-particles)",
            located(e, pts),
            show(BYTES_PER_PARTICLE)
        ),
        other => located(other, pts),
    }
}

impl<const D: usize> Job<'_, D>
where
    Const<D>: SpaceDim<D>,
{
    fn monitor<M0: Kernel<D> + Pack>(
        self,
        start: ParticleSet<D, M0>,
        domain: ([f64; D], [f64; D]),
        pts: Option<&Points<D>>,
    ) -> Result<(), String> {
        let a = self.args;
        let s = |e: Error| match pts {
            Some(p) => input::describe(&e, p),
            None => e.to_string(),
        };
        let u = start.field(&self.field).map_err(|e| e.to_string())?;
        let (umin, umax) = u.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |b, &v| (b.0.min(v), b.1.max(v)));
        let field_scale = match a.field_scale {
            Some(v) if v.is_finite() && v > 0.0 => v,
            Some(v) => return Err(format!("--field-scale must be positive and finite, got {v}")),
            None if umax > umin => umax - umin,
            None => 1.0,
        };
        let mut res = Resolution::new(a.dmin, a.dmax, 2.0).map_err(s)?;
        res.field_scale = field_scale;
        let pb = PeriodicBox::new(domain.0, domain.1, [a.periodic; D]).map_err(s)?;
        let mut opts = OrganizeOptions::new(pb);
        opts.seed = a.seed;
        if a.start == StartArg::Fill {
            opts.start = StartRule::Fill(FillOptions { seed: a.seed, ..FillOptions::default() });
        }
        opts.pair_weight = match a.pair_weight {
            PairWeightArg::Volume => PairWeight::Volume,
            PairWeightArg::Directional => PairWeight::Directional,
        };
        match a.walls {
            Some(WallsArg::Free) => opts.walls = Walls::Free,
            Some(WallsArg::Mirror) => opts.walls = Walls::Mirror,
            None => {}
        }
        if let Some(k) = a.max_outer {
            if k == 0 {
                return Err("--max-outer must be at least 1".into());
            }
            opts.max_outer = k;
        }
        // The particle bound: the given maximum (within the memory budget), else the demand rule
        // capped by what the budget holds.
        opts.max_particles = match a.max_particles {
            Some(0) => return Err("--max-particles must be at least 1".into()),
            Some(m) if m > self.budget_particles => {
                return Err(format!(
                    "--max-particles {m} would need about {}, more than the memory budget (--max-memory) holds",
                    show(m as f64 * BYTES_PER_PARTICLE)
                ));
            }
            Some(m) => ParticleLimit::Fixed(m),
            None => ParticleLimit::Demand { factor: 4.0, cap: self.budget_particles },
        };
        let cap = a.max_anisotropy.unwrap_or(5.0);
        let field_scale_used = field_scale;
        macro_rules! with_minimizer {
            ($mon:expr) => {
                match a.minimizer {
                    MinimizerArg::Sd => self.run(
                        $mon,
                        SteepestDescent::new(Backtracking::default()),
                        opts,
                        &start,
                        field_scale_used,
                        pts,
                    ),
                    MinimizerArg::Cg => {
                        self.run($mon, NonlinearCg::new(StrongWolfe::for_cg()), opts, &start, field_scale_used, pts)
                    }
                    MinimizerArg::Bfgs => {
                        self.run($mon, Bfgs::new(StrongWolfe::default()), opts, &start, field_scale_used, pts)
                    }
                    MinimizerArg::Lbfgs => {
                        self.run($mon, Lbfgs::new(Backtracking::default()), opts, &start, field_scale_used, pts)
                    }
                }
            };
        }
        if let Some(eps) = a.tolerance {
            if !(eps > 0.0 && eps < 1.0) {
                return Err(format!("--tolerance must be in (0, 1), got {eps}"));
            }
            let mon = ErrorTarget::new(res, eps, 2, 1.0, cap).map_err(s)?;
            return match a.minimizer {
                MinimizerArg::Sd => {
                    self.run_tolerance(mon, SteepestDescent::new(Backtracking::default()), opts, &start, pts)
                }
                MinimizerArg::Cg => self.run_tolerance(mon, NonlinearCg::new(StrongWolfe::for_cg()), opts, &start, pts),
                MinimizerArg::Bfgs => self.run_tolerance(mon, Bfgs::new(StrongWolfe::default()), opts, &start, pts),
                MinimizerArg::Lbfgs => self.run_tolerance(mon, Lbfgs::new(Backtracking::default()), opts, &start, pts),
            };
        }
        match a.monitor {
            MonitorArg::Iso => with_minimizer!(Isotropic { resolution: res }),
            MonitorArg::Aniso => with_minimizer!(GradientAligned::new(res, cap).map_err(s)?),
            MonitorArg::Hessian => {
                let c = a.c.unwrap_or(a.dmax);
                if !(c.is_finite() && c > 0.0) {
                    return Err(format!("--c must be positive and finite, got {c}"));
                }
                with_minimizer!(HessianMetric::new(res, c, cap).map_err(s)?)
            }
        }
    }

    fn run<Mon: Monitor<D>, Min: Minimizer, M0: Kernel<D> + Pack>(
        self,
        monitor: Mon,
        minimizer: Min,
        opts: OrganizeOptions<D>,
        start: &ParticleSet<D, M0>,
        field_scale: f64,
        pts: Option<&Points<D>>,
    ) -> Result<(), String>
    where
        Mon::Metric: Pack,
    {
        let a = self.args;
        let too_many = |e: Error| run_error(e, a, pts);
        let mut so = SelfOrganizer::new(monitor, minimizer, opts);
        #[cfg(feature = "mpi")]
        if let Ranks::Mpi(c) = self.ranks {
            let progress = a.progress && c.rank() == 0;
            let (r, mine) = distributed(c, &mut so, start, &self.field, self.periodic.as_ref(), progress)
                .map_err(|e| crate::ranks::tagged(e, |e| run_error(e, a, pts)))?;
            // One VTK piece per rank beside the `.pvtp` (rank 0), no neighbour counts.
            let mut job = self;
            let mut pieces = Ok(());
            if let Some(v) = &a.vtk {
                let paths = crate::derive::piece_paths("--vtk", v, c.size())?;
                let mut write = |path: &std::path::Path, text: String| {
                    job.outputs.write_file(path, |w| w.write_all(text.as_bytes()).map_err(|e| e.to_string()))
                };
                pieces = vtk::vtp_string(&mine, None)
                    .map_err(|e| e.to_string())
                    .and_then(|text| write(&paths[1 + c.rank()], text));
                if c.rank() == 0 && pieces.is_ok() {
                    let names: Vec<String> = paths[1..]
                        .iter()
                        .map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default())
                        .collect();
                    let fields: Vec<String> = mine.field_names().map(str::to_string).collect();
                    pieces = write(&paths[0], vtk::pvtp_string(&names, &fields, false));
                }
            }
            return match r {
                Some(r) => job.finish_after(pieces, r, start.len(), field_scale, pts, None),
                // The other ranks commit their pieces when rank 0's outputs are written too.
                None => {
                    job.ranks.agree(pieces)?;
                    job.outputs.commit().map(|_| ())
                }
            };
        }
        let r: Organized<D, Mon::Metric> = if a.progress {
            so.run(start, &self.field, &mut Progress::default())
        } else {
            so.run(start, &self.field, &mut ())
        }
        .map_err(too_many)?;
        self.finish(r, start.len(), field_scale, pts, None)
    }

    /// Rounds of organize → estimate → re-target to the tolerance of `et` (METHOD §9).
    fn run_tolerance<Min: Minimizer + Clone, M0: Kernel<D>>(
        self,
        et: ErrorTarget,
        minimizer: Min,
        opts: OrganizeOptions<D>,
        start: &ParticleSet<D, M0>,
        pts: Option<&Points<D>>,
    ) -> Result<(), String> {
        let a = self.args;
        let s = |e: Error| located(e, pts);
        let too_many = |e: Error| run_error(e, a, pts);
        let mut tol = ToleranceOptions::new(2).map_err(s)?;
        tol.estimator = paper::experiments::scoring_operator().map_err(s)?;
        // Data (no exact field): every round from the data, not from interpolated particles.
        tol.rounds_from_start = self.exact.is_none();
        let exact = self.exact;
        // A field known everywhere (a built-in case) is sampled anew on every round's
        // particles; data are carried by interpolation.
        let refresh = |set: &mut ParticleSet<D, Tensor<D>>| match exact {
            Some(f) => set.set_field(&self.field, set.positions().iter().map(|x| f(x).0).collect()),
            None => Ok(()),
        };
        let tr = if a.progress {
            organize_to_tolerance(start, &self.field, et, minimizer, opts, &tol, refresh, &mut Progress::default())
        } else {
            organize_to_tolerance(start, &self.field, et, minimizer, opts, &tol, refresh, &mut ())
        }
        .map_err(too_many)?;
        if a.progress {
            for (i, r) in tr.rounds.iter().enumerate() {
                eprintln!(
                    "round {}: c = {:.3e}, N = {}, estimated max error {:.3e} (p99 {:.3e}), {:?}, {:.2} s",
                    i + 1,
                    r.constant,
                    r.n,
                    r.estimate,
                    r.estimate_p99,
                    r.termination,
                    r.seconds
                );
            }
        }
        let est = tr.rounds.get(tr.chosen).map_or(f64::NAN, |r| r.estimate);
        let tolerance = Tolerance {
            tolerance: et.tolerance,
            met: tr.met,
            estimate_max: est,
            chosen: tr.chosen,
            rounds: tr.rounds.iter().map(RoundReport::from).collect(),
        };
        if !tr.met {
            eprintln!(
                "aniso-particles: warning: the tolerance {:.3e} was not met in {} rounds (estimated max error {est:.3e})",
                et.tolerance,
                tr.rounds.len()
            );
        }
        self.finish(tr.organized, start.len(), 1.0, pts, Some(tolerance))
    }

    fn finish<M: Kernel<D>>(
        self,
        r: Organized<D, M>,
        start_len: usize,
        field_scale: f64,
        pts: Option<&Points<D>>,
        tolerance: Option<Tolerance>,
    ) -> Result<(), String> {
        self.finish_after(Ok(()), r, start_len, field_scale, pts, tolerance)
    }

    /// [`Job::finish`] after `pending` (what this process wrote before: an MPI run's VTK
    /// piece): the outputs are committed when every rank has written its own.
    fn finish_after<M: Kernel<D>>(
        mut self,
        pending: Result<(), String>,
        r: Organized<D, M>,
        start_len: usize,
        field_scale: f64,
        pts: Option<&Points<D>>,
        tolerance: Option<Tolerance>,
    ) -> Result<(), String> {
        let errors = pending.and_then(|_| self.write_outputs(&r, start_len, field_scale, pts, tolerance));
        self.ranks.agree(errors.as_ref().map(|_| ()).map_err(Clone::clone))?;
        let errors = errors?;
        self.outputs.commit()?;
        match errors {
            Some((mx, rms)) => println!(
                "N = {}, max gradient error {mx:.3e}, rms {rms:.3e}, {:.2} s, {:?}",
                r.set.len(),
                r.timings.total,
                r.termination
            ),
            None => println!("N = {}, {:.2} s, {:?}", r.set.len(), r.timings.total, r.termination),
        }
        if r.short > 0 {
            eprintln!(
                "aniso-particles: warning: {} particles lack the neighbours their stencils need (the domain may be thinner than the target resolution)",
                r.short
            );
        }
        Ok(())
    }

    /// The CSV, the VTK file (one process) and the report of `r`, staged; returns the gradient
    /// errors of a case with a known gradient.
    fn write_outputs<M: Kernel<D>>(
        &mut self,
        r: &Organized<D, M>,
        start_len: usize,
        field_scale: f64,
        pts: Option<&Points<D>>,
        tolerance: Option<Tolerance>,
    ) -> Result<Option<(f64, f64)>, String> {
        let a = self.args;
        let s = |e: Error| match pts {
            Some(p) => input::describe(&e, p),
            None => e.to_string(),
        };
        let errors = match self.exact {
            Some(f) => Some(paper::experiments::gradient_error(&r.set, f, 2, 2.0, self.periodic.as_ref()).map_err(s)?),
            None => None,
        };
        if let Some(out) = &a.out {
            let mut header: Vec<String> = AXES[..D].iter().map(|s| s.to_string()).collect();
            let mut cols: Vec<Vec<f64>> = (0..D).map(|k| r.set.positions().iter().map(|p| p[k]).collect()).collect();
            for f in r.set.field_names() {
                header.push(f.to_string());
                cols.push(r.set.field(f).map_err(|e| e.to_string())?.to_vec());
            }
            for i in 0..D {
                for j in 0..D {
                    header.push(format!("t{i}{j}"));
                    cols.push(r.set.metrics().iter().map(|m| m.smoothing_tensor()[(i, j)]).collect());
                }
            }
            self.outputs.write_file(out, |w| csv::write_to(w, &header, &cols).map_err(|e| e.to_string()))?;
        }
        if let Some(path) = a.vtk.as_ref().filter(|_| self.ranks.size() == 1) {
            let nn = NeighborList::gather(&r.set, 2.0, self.periodic.as_ref()).map_err(|e| e.to_string())?;
            let text = vtk::vtp_string(&r.set, Some(&nn)).map_err(|e| e.to_string())?;
            self.outputs.write_file(path, |w| w.write_all(text.as_bytes()).map_err(|e| e.to_string()))?;
        }
        if let Some(path) = &a.report {
            let t = r.timings;
            let report = Report {
                n: r.set.len(),
                dim: D,
                start: start_len,
                demand: r.demand,
                max_particles: r.max_particles,
                field_scale,
                max_error: errors.map(|e| e.0),
                rms_error: errors.map(|e| e.1),
                timings_s: Timings {
                    derivatives: t.derivatives,
                    monitor: t.monitor,
                    adapt: t.adapt,
                    lists: t.lists,
                    metric_interpolation: t.metric_interpolation,
                    minimize: t.minimize,
                    field_interpolation: t.field_interpolation,
                    total: t.total,
                },
                iterations: r.history.len(),
                descent_steps: r.descent_steps,
                short: r.short,
                termination: format!("{:?}", r.termination),
                tolerance,
            };
            let json = serde_json::to_string_pretty(&report).map_err(|e| e.to_string())? + "\n";
            self.outputs.write_file(path, |w| w.write_all(json.as_bytes()).map_err(|e| e.to_string()))?;
        }
        Ok(errors)
    }
}

/// What [`distributed`] returns: the whole new set on rank 0 (`None` elsewhere), and this rank's
/// own new particles.
#[cfg(feature = "mpi")]
type Gathered<const D: usize, M> = (Option<Organized<D, M>>, ParticleSet<D, M>);

/// [`SelfOrganizer::run`] on the ranks of `comm` ([`dist::organize`]): every rank read the start
/// set; each takes every `size`-th particle, the particles migrate to the boxes of a balanced
/// decomposition, the run is distributed, and the new set is gathered on rank 0 (`Some` there,
/// `None` elsewhere), numbered rank by rank; beside it, this rank's own new particles.
#[cfg(feature = "mpi")]
fn distributed<C: Comm, const D: usize, Mon: Monitor<D>, Min: Minimizer, M0: Kernel<D> + Pack>(
    comm: &C,
    so: &mut SelfOrganizer<D, Mon, Min>,
    start: &ParticleSet<D, M0>,
    field: &str,
    periodic: Option<&PeriodicBox<D>>,
    progress: bool,
) -> Result<Gathered<D, Mon::Metric>>
where
    Const<D>: SpaceDim<D>,
    Mon::Metric: Pack,
{
    let n = start.len();
    let share: Vec<usize> = (comm.rank()..n).step_by(comm.size()).collect();
    let pos: Vec<[f64; D]> = share.iter().map(|&i| start.positions()[i]).collect();
    let met: Vec<M0> = share.iter().map(|&i| start.metrics()[i]).collect();
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let names: Vec<String> = start.field_names().map(str::to_string).collect();
    let cols: Vec<Vec<f64>> =
        names.iter().map(|f| start.field(f).map(|v| share.iter().map(|&i| v[i]).collect())).collect::<Result<_>>()?;
    let col_refs: Vec<&[f64]> = cols.iter().map(Vec::as_slice).collect();
    let dec = Decomposition::balanced(comm, &pos, periodic)?;
    let owned = dist::migrate(comm, &dec, &pos, &met, &ids, &col_refs)?;
    let fields: Vec<(&str, &[f64])> =
        names.iter().map(String::as_str).zip(owned.fields.iter().map(Vec::as_slice)).collect();
    let r = if progress {
        dist::organize(comm, so, &dec, &owned.local, &fields, field, &mut Progress::default())?
    } else {
        dist::organize(comm, so, &dec, &owned.local, &fields, field, &mut ())?
    };
    // Gather positions, metrics and fields on rank 0.
    let Some(set) = dist::gather_set(comm, &r.organized.set, &r.ids, r.total)? else {
        return Ok((None, r.organized.set));
    };
    let mine = r.organized.set.clone();
    Ok((Some(Organized { set, ..r.organized }), mine))
}
