//! The paper's operator-convergence experiment (METHOD §7.1), shared by the `convergence`
//! example, the convergence tests and the benchmarks, so that all three measure the same thing.
//!
//! Particles sit on a distorted Cartesian grid (each coordinate moved by up to a quarter of the
//! spacing `h`). Isotropic runs use `h_p = h`; anisotropic runs use tensors with random rotations
//! and axis lengths uniform in `[h/1.5, 1.5h]` (METHOD §7.1). The kernel cut-off encloses about
//! [`default_support`](aniso_particles::kernel::default_support) neighbours; particles near the boundary whose neighbourhood is too small
//! get a widened support (the opt-in [`SupportFallback::Widen`]). Errors are measured over an
//! interior region where every stencil is a full neighbourhood, relative to the largest exact
//! value (max norm) and to the RMS of the exact values (RMS norm).

use std::time::Instant;

use nalgebra::Const;

use aniso_particles::dcpse::{DcPse, Derivative, SupportFallback};
use aniso_particles::error::Result;
use aniso_particles::kernel::Profile;
use aniso_particles::metric::{Iso, Kernel};
use aniso_particles::particles::ParticleSet;
use aniso_particles::sample;
use aniso_particles::space::{Real, SpaceDim};

/// The test function of a convergence study, with its first and second x-derivatives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TestFunction {
    /// `sin(2x + 0.3) cos(1.5y − 0.2) [cos(z + 0.1)]` on `[0, 1]^D`, interior `[0.25, 0.75]^D`.
    Smooth,
    /// The paper's `exp(−2000 |x|²)`, sampled on `[−0.15, 0.15]^D` with errors over
    /// `[−0.1, 0.1]^D`. The paper's domain is `[−1, 1]^D`, but `u < 10⁻¹⁹` beyond `|x| = 0.15`,
    /// and resolving the peak (width `σ ≈ 0.016`) on the whole domain would take 10⁸ particles
    /// in 3D; the paper's own resolutions (`N ≤ 2025` in 2D) never reach the asymptotic regime.
    Paper,
}

impl TestFunction {
    /// The domain `[lo, hi]` per axis.
    pub fn domain(&self) -> (Real, Real) {
        match self {
            TestFunction::Smooth => (0.0, 1.0),
            TestFunction::Paper => (-0.15, 0.15),
        }
    }
    fn interior(&self) -> (Real, Real) {
        match self {
            TestFunction::Smooth => (0.25, 0.75),
            TestFunction::Paper => (-0.1, 0.1),
        }
    }
    /// `(u, ∂u/∂x, ∂²u/∂x²)` at `x`.
    pub fn eval<const D: usize>(&self, x: &[Real; D]) -> (Real, Real, Real) {
        match self {
            TestFunction::Smooth => {
                let (a, b) = (2.0 * x[0] + 0.3, 1.5 * x[1] - 0.2);
                let rest = if D == 3 { (x[2] + 0.1).cos() } else { 1.0 };
                let c = b.cos() * rest;
                (a.sin() * c, 2.0 * a.cos() * c, -4.0 * a.sin() * c)
            }
            TestFunction::Paper => {
                let r2: Real = x.iter().map(|v| v * v).sum();
                let u = (-2000.0 * r2).exp();
                (u, -4000.0 * x[0] * u, (16.0e6 * x[0] * x[0] - 4000.0) * u)
            }
        }
    }
}

/// One resolution of a convergence study.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConvergenceRow {
    /// Grid spacing.
    pub h: Real,
    /// Number of particles.
    pub n: usize,
    /// Relative max error of ∂x.
    pub dx_max: Real,
    /// Relative RMS error of ∂x.
    pub dx_rms: Real,
    /// Relative max error of ∂xx.
    pub dxx_max: Real,
    /// Relative RMS error of ∂xx.
    pub dxx_rms: Real,
    /// Seconds for neighbour lists, stencil construction and both applications.
    pub seconds: Real,
    /// Largest condition estimate of any particle.
    pub cond_max: Real,
}

/// Runs one resolution: `n_axis` particles per axis, order `order`, isotropic or anisotropic.
pub fn convergence_row<const D: usize>(
    function: TestFunction,
    order: usize,
    anisotropic: bool,
    n_axis: usize,
    seed: u64,
) -> Result<ConvergenceRow>
where
    Const<D>: SpaceDim<D>,
{
    let (lo, hi) = function.domain();
    let (pts, h) = sample::distorted_grid::<D>(n_axis, lo, hi, 0.25, seed)?;
    if anisotropic {
        let t = sample::paper_tensors::<D>(pts.len(), h, seed.wrapping_add(7919))?;
        run(function, order, &ParticleSet::new(pts, t)?, h)
    } else {
        run(function, order, &ParticleSet::with_uniform_metric(pts, Iso::new(h)?)?, h)
    }
}

fn run<const D: usize, M: Kernel<D>>(
    function: TestFunction,
    order: usize,
    set: &ParticleSet<D, M>,
    h: Real,
) -> Result<ConvergenceRow>
where
    Const<D>: SpaceDim<D>,
{
    let ops = [Derivative::dx(), Derivative::dxx()];
    let mut dcpse = DcPse::new(order)?;
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
    let vals: Vec<(Real, Real, Real)> = set.positions().iter().map(|x| function.eval(x)).collect();
    let u: Vec<Real> = vals.iter().map(|v| v.0).collect();
    let t0 = Instant::now();
    let st = dcpse.stencils(set, &ops, None)?;
    let dx = st.stencils[0].apply_vec(&u)?;
    let dxx = st.stencils[1].apply_vec(&u)?;
    let seconds = t0.elapsed().as_secs_f64();
    let (a, b) = function.interior();
    let interior: Vec<usize> =
        (0..set.len()).filter(|&i| set.positions()[i].iter().all(|&c| (a..=b).contains(&c))).collect();
    let ex: Vec<Real> = vals.iter().map(|v| v.1).collect();
    let exx: Vec<Real> = vals.iter().map(|v| v.2).collect();
    let (dx_max, dx_rms) = rel_errors(&dx, &ex, &interior);
    let (dxx_max, dxx_rms) = rel_errors(&dxx, &exx, &interior);
    Ok(ConvergenceRow {
        h,
        n: set.len(),
        dx_max,
        dx_rms,
        dxx_max,
        dxx_rms,
        seconds,
        cond_max: st.diagnostics.summary(0).cond_max,
    })
}

/// Relative max and RMS errors over `rows`: `max|e| / max|exact|` and `rms(e) / rms(exact)`.
pub fn rel_errors(approx: &[Real], exact: &[Real], rows: &[usize]) -> (Real, Real) {
    let n = rows.len().max(1) as Real;
    let emax = rows.iter().map(|&i| (approx[i] - exact[i]).abs()).fold(0.0, Real::max);
    let xmax = rows.iter().map(|&i| exact[i].abs()).fold(0.0, Real::max).max(Real::MIN_POSITIVE);
    let erms = (rows.iter().map(|&i| (approx[i] - exact[i]).powi(2)).sum::<Real>() / n).sqrt();
    let xrms = (rows.iter().map(|&i| exact[i].powi(2)).sum::<Real>() / n).sqrt().max(Real::MIN_POSITIVE);
    (emax / xmax, erms / xrms)
}

/// The `q`-quantile of `|approx − exact|` over `rows`, relative to `max |exact|` there.
pub fn rel_quantile(approx: &[Real], exact: &[Real], rows: &[usize], q: Real) -> Real {
    let mut e: Vec<Real> = rows.iter().map(|&i| (approx[i] - exact[i]).abs()).collect();
    if e.is_empty() {
        return 0.0;
    }
    let xmax = rows.iter().map(|&i| exact[i].abs()).fold(0.0, Real::max).max(Real::MIN_POSITIVE);
    let k = ((q * e.len() as Real) as usize).min(e.len() - 1);
    let (_, v, _) = e.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *v / xmax
}

/// Observed rate between two rows: `log(e₀/e₁) / log(h₀/h₁)`.
pub fn rate(h: (Real, Real), e: (Real, Real)) -> Real {
    (e.0 / e.1).ln() / (h.0 / h.1).ln()
}

/// The median memory bandwidth (bytes per second) of a STREAM-style triad `a = b + s c` over
/// arrays of `n` doubles, parallel over the current rayon pool, counting 24 bytes per element.
pub fn triad_bandwidth(n: usize, reps: usize) -> Real {
    use rayon::prelude::*;
    let b = vec![1.0; n];
    let c = vec![2.0; n];
    let mut a = vec![0.0; n];
    let mut times: Vec<Real> = (0..reps.max(1))
        .map(|r| {
            let s = 0.5 + r as Real;
            let t0 = Instant::now();
            a.par_chunks_mut(1 << 14).zip(b.par_chunks(1 << 14)).zip(c.par_chunks(1 << 14)).for_each(|((a, b), c)| {
                for i in 0..a.len() {
                    a[i] = b[i] + s * c[i];
                }
            });
            let t = t0.elapsed().as_secs_f64();
            std::hint::black_box(&a);
            t
        })
        .collect();
    median(&mut times).map_or(0.0, |t| 24.0 * n as Real / t)
}

/// The bytes a [`Stencil::apply`](aniso_particles::dcpse::Stencil::apply) streams: per row the offset,
/// the diagonal, the row's own value and the output (8 bytes each), per entry the weight
/// (8), the index (4) and the gathered value (8, an upper bound that assumes no cache reuse).
pub fn apply_bytes(stencil: &aniso_particles::dcpse::Stencil) -> Real {
    let rows = stencil.rows() as Real;
    let nnz = stencil.weights().len() as Real;
    let diag = if stencil.diagonal().is_some() { 16.0 } else { 0.0 };
    rows * (16.0 + diag) + nnz * 20.0
}

/// The median of a slice of timings (sorted in place); `None` when empty.
pub fn median(values: &mut [Real]) -> Option<Real> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    Some(values[values.len() / 2])
}

/// The 2D ridge of the paper's §5.3: `u = exp(−50 (x − 0.5)²)` on `[0, 1]²` and its gradient.
pub fn ridge(x: &[Real; 2]) -> (Real, [Real; 2]) {
    let a = x[0] - 0.5;
    let u = (-50.0 * a * a).exp();
    (u, [-100.0 * a * u, 0.0])
}

/// The DC-PSE gradient error of a particle set on an exactly known field: relative max and RMS of
/// `|∇u − ∇_h u|₂` against `max |∇u|`, with kernels given by the particles' own metrics, cut-off
/// `cutoff`, order `order` and the support-widening fallback. Returns `(max, rms)`.
pub fn gradient_error<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    exact: impl Fn(&[Real; D]) -> (Real, [Real; D]),
    order: usize,
    cutoff: Real,
    periodic: Option<&aniso_particles::neighbors::PeriodicBox<D>>,
) -> Result<(Real, Real)>
where
    Const<D>: SpaceDim<D>,
{
    let mut dcpse = DcPse::with_profile(order, Profile::gaussian(cutoff)?)?;
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
    let st = dcpse.stencils(set, &Derivative::<D>::gradient(), periodic)?;
    let vals: Vec<(Real, [Real; D])> = set.positions().iter().map(&exact).collect();
    let u: Vec<Real> = vals.iter().map(|v| v.0).collect();
    let g = st.apply_all(&u)?;
    let gmax = vals
        .iter()
        .map(|v| v.1.iter().map(|c| c * c).sum::<Real>().sqrt())
        .fold(0.0, Real::max)
        .max(Real::MIN_POSITIVE);
    let errs: Vec<Real> =
        (0..set.len()).map(|p| (0..D).map(|k| (g[k][p] - vals[p].1[k]).powi(2)).sum::<Real>().sqrt()).collect();
    let max = errs.iter().cloned().fold(0.0, Real::max) / gmax;
    let rms = (errs.iter().map(|e| e * e).sum::<Real>() / errs.len().max(1) as Real).sqrt() / gmax;
    Ok((max, rms))
}

/// One self-organized distribution (METHOD §7.3).
#[derive(Clone, Debug)]
pub struct OrganizedRun<const D: usize> {
    /// `Dmax` of the run.
    pub dmax: Real,
    /// Final particle count.
    pub n: usize,
    /// Relative max gradient error (against `max |∇u|`).
    pub max_error: Real,
    /// Relative RMS gradient error.
    pub rms_error: Real,
    /// Wall time of self-organization (without the error evaluation).
    pub seconds: Real,
    /// Why it stopped.
    pub termination: aniso_particles::organize::OrganizeTermination,
    /// Outer iterations.
    pub outer: usize,
    /// Descent steps.
    pub steps: usize,
    /// Particles short of their neighbour requirement at the end.
    pub short: usize,
    /// Final positions.
    pub positions: Vec<[Real; D]>,
    /// Final target tensors `D_p`.
    pub tensors: Vec<aniso_particles::space::Matrix<D>>,
    /// The interpolated field on the final particles.
    pub values: Vec<Real>,
    /// Per outer iteration: seconds since the start and the energy.
    pub energy_history: Vec<(Real, Real)>,
    /// Insertions + removals per outer iteration (of the last round, for tolerance runs).
    pub churn: Vec<usize>,
    /// The distribution's quality in its metric (METHOD §10).
    pub quality: aniso_particles::organize::DistributionQuality,
}

/// A ridge run.
pub type RidgeRun = OrganizedRun<2>;

/// The paper's start set for the 2D ridge: a 40 × 40 isotropic lattice (spacing 0.025)
/// carrying `u`.
pub fn ridge_start() -> Result<ParticleSet<2, Iso>> {
    lattice_start::<2>(40, |x| ridge(x).0)
}

/// A lattice of `n` points per axis on `[0, 1]^D`, isotropic with the lattice spacing, carrying
/// the field `u`.
pub fn lattice_start<const D: usize>(n: usize, u: impl Fn(&[Real; D]) -> Real) -> Result<ParticleSet<D, Iso>>
where
    Const<D>: SpaceDim<D>,
{
    let (pts, h) = sample::distorted_grid::<D>(n, 0.0, 1.0, 0.0, 0)?;
    let values = pts.iter().map(&u).collect();
    let mut set = ParticleSet::with_uniform_metric(pts, Iso::new(h)?)?;
    set.add_field("u", values)?;
    Ok(set)
}

/// The 3D column of the paper's Fig. 8: `u = exp(−50 ((x − 0.5)² + (y − 0.5)²))` on `[0, 1]³`.
pub fn column(x: &[Real; 3]) -> (Real, [Real; 3]) {
    let (a, b) = (x[0] - 0.5, x[1] - 0.5);
    let u = (-50.0 * (a * a + b * b)).exp();
    (u, [-100.0 * a * u, -100.0 * b * u, 0.0])
}

/// Which monitor an experiment uses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MonitorKind {
    /// [`Isotropic`](aniso_particles::monitor::Isotropic).
    Iso,
    /// [`GradientAligned`](aniso_particles::monitor::GradientAligned) with this anisotropy cap.
    Aniso(Real),
    /// [`HessianMetric`](aniso_particles::monitor::HessianMetric) with accuracy constant `c` and cap.
    Hessian {
        /// Lengths are `c / √|λ|`.
        c: Real,
        /// The anisotropy cap.
        cap: Real,
    },
}

/// Self-organizes the ridge at `dmax` (`Dmin = 0.001`, `r* = 2`, order 2) with the given monitor.
pub fn organize_ridge<Min: aniso_particles::optim::Minimizer>(
    dmax: Real,
    monitor: MonitorKind,
    minimizer: Min,
    seed: u64,
) -> Result<RidgeRun> {
    organize_field(&ridge_start()?, ridge, dmax, monitor, minimizer, seed)
}

/// An organized set scored against `exact` (gradient error, quality in the metric) as an
/// [`OrganizedRun`]; `outer` counts the outer iterations of every round that led to it.
fn scored_run<const D: usize, M: Kernel<D>>(
    dmax: Real,
    r: &aniso_particles::organize::Organized<D, M>,
    seconds: Real,
    exact: impl Fn(&[Real; D]) -> (Real, [Real; D]),
    energy_history: Vec<(Real, Real)>,
    outer: usize,
) -> Result<OrganizedRun<D>>
where
    Const<D>: SpaceDim<D>,
{
    let (max_error, rms_error) = gradient_error(&r.set, exact, 2, 2.0, None)?;
    let domain = aniso_particles::neighbors::PeriodicBox::new([0.0; D], [1.0; D], [false; D])?;
    let quality = aniso_particles::organize::distribution_quality(&r.set, &domain, 2.0, 1)?;
    Ok(OrganizedRun {
        churn: r.history.iter().map(|h| h.inserted + h.removed).collect(),
        quality,
        dmax,
        n: r.set.len(),
        max_error,
        rms_error,
        seconds,
        termination: r.termination,
        outer,
        steps: r.descent_steps,
        short: r.short,
        positions: r.set.positions().to_vec(),
        tensors: r.set.metrics().iter().map(|m| m.smoothing_tensor()).collect(),
        values: r.set.field("u")?.to_vec(),
        energy_history,
    })
}

/// Self-organizes `start` (field `u`, exact values and gradient `exact`) in the unit box at
/// `dmax` (`Dmin = 0.001`, `r* = 2`, order 2) with the given monitor, and measures the DC-PSE
/// gradient error of the result.
pub fn organize_field<const D: usize, Min: aniso_particles::optim::Minimizer>(
    start: &ParticleSet<D, Iso>,
    exact: impl Fn(&[Real; D]) -> (Real, [Real; D]) + Copy,
    dmax: Real,
    monitor: MonitorKind,
    minimizer: Min,
    seed: u64,
) -> Result<OrganizedRun<D>>
where
    Const<D>: SpaceDim<D>,
{
    organize_field_from(aniso_particles::organize::StartRule::Coarsened, start, exact, dmax, monitor, minimizer, seed)
}

/// [`organize_field`] with the new set started by `rule` (the coarsened old set, or a fill in
/// the target metric).
pub fn organize_field_from<const D: usize, Min: aniso_particles::optim::Minimizer>(
    rule: aniso_particles::organize::StartRule,
    start: &ParticleSet<D, Iso>,
    exact: impl Fn(&[Real; D]) -> (Real, [Real; D]) + Copy,
    dmax: Real,
    monitor: MonitorKind,
    minimizer: Min,
    seed: u64,
) -> Result<OrganizedRun<D>>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::monitor::{GradientAligned, HessianMetric, Isotropic, Resolution};
    use aniso_particles::observe::Event;
    use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
    let domain = aniso_particles::neighbors::PeriodicBox::new([0.0; D], [1.0; D], [false; D])?;
    let mut opts = OrganizeOptions::new(domain);
    opts.seed = seed;
    opts.start = rule;
    let res = Resolution::new(0.001, dmax, 2.0)?;
    let t0 = Instant::now();
    let mut energy_history = Vec::new();
    let mut obs = |e: &Event| {
        if let Event::Outer(o) = e {
            energy_history.push((t0.elapsed().as_secs_f64(), o.energy));
        }
        std::ops::ControlFlow::Continue(())
    };
    match monitor {
        MonitorKind::Iso => {
            let r = SelfOrganizer::new(Isotropic { resolution: res }, minimizer, opts).run(start, "u", &mut obs)?;
            let t = t0.elapsed().as_secs_f64();
            scored_run(dmax, &r, t, exact, energy_history, r.history.len())
        }
        MonitorKind::Aniso(cap) => {
            let r = SelfOrganizer::new(GradientAligned::new(res, cap)?, minimizer, opts).run(start, "u", &mut obs)?;
            let t = t0.elapsed().as_secs_f64();
            scored_run(dmax, &r, t, exact, energy_history, r.history.len())
        }
        MonitorKind::Hessian { c, cap } => {
            let mon = HessianMetric::new(res, c, cap)?;
            let r = SelfOrganizer::new(mon, minimizer, opts).run(start, "u", &mut obs)?;
            let t = t0.elapsed().as_secs_f64();
            scored_run(dmax, &r, t, exact, energy_history, r.history.len())
        }
    }
}

/// The particle count the isotropic runs would need for error `e`: log-log interpolation of
/// `(error, n)` pairs (extrapolated with the end slopes). `None` with fewer than two runs.
pub fn count_at_error(runs: &[(Real, usize)], e: Real) -> Option<Real> {
    let mut pts: Vec<(Real, Real)> = runs.iter().map(|&(err, n)| (err.ln(), (n as Real).ln())).collect();
    if pts.len() < 2 {
        return None;
    }
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let le = e.ln();
    let i = pts.iter().position(|p| p.0 >= le).unwrap_or(pts.len() - 1).clamp(1, pts.len() - 1);
    let (a, b) = (pts[i - 1], pts[i]);
    let t = (le - a.0) / (b.0 - a.0);
    Some((a.1 + t * (b.1 - a.1)).exp())
}

/// The smooth test field of the cloud studies, `u = sin(3x + 0.3) cos(2y − 0.2) [cos(1.5z + 0.1)]`,
/// with `[u, ∂x u, ∂xx u, Δu]`.
pub fn cloud_field<const D: usize>(x: &[Real; D]) -> [Real; 4] {
    let (a, b) = (3.0 * x[0] + 0.3, 2.0 * x[1] - 0.2);
    let (c, cz) = if D == 3 { ((1.5 * x[2] + 0.1).cos(), 2.25) } else { (1.0, 0.0) };
    let u = a.sin() * b.cos() * c;
    [u, 3.0 * a.cos() * b.cos() * c, -9.0 * u, -(9.0 + 4.0 + cz) * u]
}

/// One resolution of a cloud study: relative errors of `[∂x, ∂xx, Δ]` (max and RMS, over the
/// interior and over every particle), the mean spacing, the fill distances and the support sizes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CloudLevel {
    /// Particles.
    pub n: usize,
    /// Mean spacing `(|Ω| / N)^{1/D}`.
    pub h: Real,
    /// Fill distance of the interior and of the whole sampled region.
    pub fill: [Real; 2],
    /// Relative max errors over the interior.
    pub max_interior: [Real; 3],
    /// Relative max errors over every particle.
    pub max_all: [Real; 3],
    /// Relative RMS errors over the interior.
    pub rms_interior: [Real; 3],
    /// Relative RMS errors over every particle.
    pub rms_all: [Real; 3],
    /// The 99th percentile of the relative errors over the interior and over every particle: a
    /// tail measure whose expectation does not grow with the number of particles sampled (the max
    /// over N particles does, by extreme-value statistics, wherever the per-particle error
    /// constants vary at random: random points, random tensors).
    pub p99: [[Real; 3]; 2],
    /// Smallest and largest support of the build.
    pub support: (usize, usize),
    /// Particles whose support a fallback had to grow.
    pub widened: usize,
    /// Seconds of support search, stencil build and application.
    pub seconds: Real,
}

/// The observed orders of a cloud study: the least-squares slope of the max error against the
/// fill distance and of the RMS error against the mean spacing, each over the interior and over
/// every particle, for `[∂x, ∂xx, Δ]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CloudSlopes {
    /// Max error against the interior fill distance.
    pub max_interior: [Real; 3],
    /// Max error against the fill distance of the whole region.
    pub max_all: [Real; 3],
    /// RMS error against the mean spacing, interior.
    pub rms_interior: [Real; 3],
    /// RMS error against the mean spacing, every particle.
    pub rms_all: [Real; 3],
    /// The 99th percentile against the mean spacing, interior and every particle.
    pub p99: [[Real; 3]; 2],
}

impl CloudSlopes {
    /// The kinds in the order max interior, max all, RMS interior, RMS all, p99 interior, p99 all.
    pub fn kinds(&self) -> [[Real; 3]; 6] {
        [self.max_interior, self.max_all, self.rms_interior, self.rms_all, self.p99[0], self.p99[1]]
    }
    /// The smallest slope of all kinds and operators.
    pub fn worst(&self) -> Real {
        self.kinds().iter().flatten().cloned().fold(Real::INFINITY, Real::min)
    }
}

/// The least-squares slope of `log y` against `log x`.
pub fn loglog_slope(x: &[Real], y: &[Real]) -> Real {
    let n = x.len() as Real;
    let (lx, ly): (Vec<Real>, Vec<Real>) = x.iter().zip(y).map(|(a, b)| (a.ln(), b.max(1e-300).ln())).unzip();
    let (mx, my) = (lx.iter().sum::<Real>() / n, ly.iter().sum::<Real>() / n);
    let sxy: Real = lx.iter().zip(&ly).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: Real = lx.iter().map(|a| (a - mx).powi(2)).sum();
    sxy / sxx
}

impl CloudSlopes {
    /// The slopes over a refinement.
    pub fn of(levels: &[CloudLevel]) -> Self {
        let h: Vec<Real> = levels.iter().map(|l| l.h).collect();
        let fi: Vec<Real> = levels.iter().map(|l| l.fill[0]).collect();
        let fa: Vec<Real> = levels.iter().map(|l| l.fill[1]).collect();
        let of = |x: &[Real], f: &dyn Fn(&CloudLevel) -> [Real; 3]| -> [Real; 3] {
            std::array::from_fn(|j| loglog_slope(x, &levels.iter().map(|l| f(l)[j]).collect::<Vec<_>>()))
        };
        CloudSlopes {
            max_interior: of(&fi, &|l| l.max_interior),
            max_all: of(&fa, &|l| l.max_all),
            rms_interior: of(&h, &|l| l.rms_interior),
            rms_all: of(&h, &|l| l.rms_all),
            p99: [of(&h, &|l| l.p99[0]), of(&h, &|l| l.p99[1])],
        }
    }
}

/// One resolution of a cloud study: about `n` points of `cloud` (seeded), isotropic or with the
/// paper's random tensors (lengths in `[h/1.5, 1.5h]`), `∂x` built on its own supports and
/// `(∂xx, Δ)` on theirs by `method(m)`, a DC-PSE method for a largest basis of `m` monomials.
pub fn cloud_level<const D: usize>(
    cloud: crate::clouds::Cloud,
    n: usize,
    aniso: bool,
    order: usize,
    seed: u64,
    method: &dyn Fn(usize) -> Result<DcPse>,
) -> Result<CloudLevel>
where
    Const<D>: SpaceDim<D>,
{
    let (pts, h) = cloud.points::<D>(n, seed)?;
    if aniso {
        let t = sample::paper_tensors::<D>(pts.len(), h, seed.wrapping_add(1))?;
        cloud_level_on(cloud, &ParticleSet::new(pts, t)?, h, order, method)
    } else {
        cloud_level_on(cloud, &ParticleSet::with_uniform_metric(pts, Iso::new(h)?)?, h, order, method)
    }
}

fn cloud_level_on<const D: usize, M: Kernel<D>>(
    cloud: crate::clouds::Cloud,
    set: &ParticleSet<D, M>,
    h: Real,
    order: usize,
    method: &dyn Fn(usize) -> Result<DcPse>,
) -> Result<CloudLevel>
where
    Const<D>: SpaceDim<D>,
{
    let vals: Vec<[Real; 4]> = set.positions().iter().map(cloud_field::<D>).collect();
    let u: Vec<Real> = vals.iter().map(|v| v[0]).collect();
    let all: Vec<usize> = (0..set.len()).collect();
    let interior: Vec<usize> = all.iter().copied().filter(|&i| cloud.interior(&set.positions()[i])).collect();
    let mut lvl = CloudLevel {
        n: set.len(),
        h,
        fill: [0.0; 2],
        max_interior: [0.0; 3],
        max_all: [0.0; 3],
        rms_interior: [0.0; 3],
        rms_all: [0.0; 3],
        p99: [[0.0; 3]; 2],
        support: (usize::MAX, 0),
        widened: 0,
        seconds: 0.0,
    };
    let t0 = Instant::now();
    for (first, ops) in [(0usize, vec![Derivative::dx()]), (1, vec![Derivative::dxx(), Derivative::laplacian()])] {
        let m = ops.iter().map(|o| o.basis(order, true).map(|b| b.len())).collect::<Result<Vec<_>>>()?;
        let d = method(m.into_iter().max().unwrap_or(1))?;
        let st = d.stencils(set, &ops, None)?;
        let s = st.diagnostics.summary(0).support;
        lvl.support = (lvl.support.0.min(s.min), lvl.support.1.max(s.max));
        lvl.widened += st.diagnostics.widened.len();
        for (j, stencil) in st.stencils.iter().enumerate() {
            let col = first + j;
            let exact: Vec<Real> = vals.iter().map(|v| v[1 + col]).collect();
            let got = stencil.apply_vec(&u)?;
            (lvl.max_interior[col], lvl.rms_interior[col]) = rel_errors(&got, &exact, &interior);
            (lvl.max_all[col], lvl.rms_all[col]) = rel_errors(&got, &exact, &all);
            lvl.p99[0][col] = rel_quantile(&got, &exact, &interior, 0.99);
            lvl.p99[1][col] = rel_quantile(&got, &exact, &all, 0.99);
        }
    }
    lvl.seconds = t0.elapsed().as_secs_f64();
    let vol: Real = {
        let (lo, hi) = cloud.bounds::<D>();
        (0..D).map(|k| hi[k] - lo[k]).product::<Real>()
            * if cloud == crate::clouds::Cloud::Clusters { 0.8 } else { 1.0 }
    };
    let probe = 0.3 * (vol / set.len() as Real).powf(1.0 / D as Real);
    lvl.fill = [
        cloud.fill_distance(set.positions(), |x| cloud.interior(x), probe, 3)?,
        cloud.fill_distance(set.positions(), |_| true, probe, 4)?,
    ];
    Ok(lvl)
}

/// The benchmark pair used by the report and the criterion benches: a distorted grid of `n_axis`
/// points per axis on `[0, 1]^D` (distortion 0.25 of the spacing `h`, seed 1), once with the
/// isotropic metric `h` and once with random tensors of anisotropy up to 4 (seed 2).
pub fn benchmark_sets<const D: usize>(
    n_axis: usize,
) -> Result<(
    aniso_particles::particles::ParticleSet<D, aniso_particles::metric::Iso>,
    aniso_particles::particles::ParticleSet<D, aniso_particles::metric::Tensor<D>>,
)>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::metric::Iso;
    use aniso_particles::particles::ParticleSet;
    let (pts, h) = sample::distorted_grid::<D>(n_axis, 0.0, 1.0, 0.25, 1)?;
    let iso = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h)?)?;
    let t = sample::random_tensors::<D>(pts.len(), h, 4.0, 2)?;
    Ok((iso, ParticleSet::new(pts, t)?))
}

/// The estimator of the tolerance runs: the operator [`gradient_error`] scores (the paper's
/// radius rule, `r_c = 2` in each particle's target metric, widened where the support is short),
/// order 2.
pub fn scoring_operator() -> Result<DcPse> {
    let mut d = DcPse::with_profile(2, Profile::gaussian(2.0)?)?;
    d.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
    Ok(d)
}

/// A self-organization to a tolerance and its rounds.
#[derive(Clone, Debug)]
pub struct ToleranceRun<const D: usize> {
    /// The tolerance asked for.
    pub tolerance: Real,
    /// The final distribution, scored like every other run (`dmax` holds the bound used).
    pub run: OrganizedRun<D>,
    /// Every round: constant, N, estimate.
    pub rounds: Vec<aniso_particles::organize::Round>,
    /// Whether the estimate met the tolerance.
    pub met: bool,
}

/// Self-organizes `start` in the unit box to the relative max gradient error `tolerance`
/// ([`ErrorTarget`](aniso_particles::monitor::ErrorTarget) monitor, `Dmin = 0.001`, `Dmax =
/// dmax`, `r* = 2`, anisotropy cap `cap`, rounds of [`organize_to_tolerance`]
/// (aniso_particles::organize::organize_to_tolerance) with [`scoring_operator`] as the
/// estimator). Every round's particles are re-sampled from `exact`, the error is then measured by
/// [`gradient_error`].
pub fn organize_to_tolerance<const D: usize, Min: aniso_particles::optim::Minimizer + Clone>(
    start: &ParticleSet<D, Iso>,
    exact: impl Fn(&[Real; D]) -> (Real, [Real; D]) + Copy,
    tolerance: Real,
    dmax: Real,
    cap: Real,
    minimizer: Min,
    seed: u64,
) -> Result<ToleranceRun<D>>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::monitor::{ErrorTarget, Resolution};
    use aniso_particles::observe::Event;
    use aniso_particles::organize::{OrganizeOptions, ToleranceOptions};
    let domain = aniso_particles::neighbors::PeriodicBox::new([0.0; D], [1.0; D], [false; D])?;
    let mut opts = OrganizeOptions::new(domain);
    opts.seed = seed;
    let res = Resolution::new(0.001, dmax, 2.0)?;
    let monitor = ErrorTarget::new(res, tolerance, 2, 1.0, cap)?;
    let mut tol = ToleranceOptions::new(2)?;
    tol.estimator = scoring_operator()?;
    let t0 = Instant::now();
    let mut energy_history = Vec::new();
    let mut obs = |e: &Event| {
        if let Event::Outer(o) = e {
            energy_history.push((t0.elapsed().as_secs_f64(), o.energy));
        }
        std::ops::ControlFlow::Continue(())
    };
    let refresh = |set: &mut ParticleSet<D, aniso_particles::metric::Tensor<D>>| {
        let u: Vec<Real> = set.positions().iter().map(|x| exact(x).0).collect();
        set.set_field("u", u)
    };
    let r = aniso_particles::organize::organize_to_tolerance(
        start, "u", monitor, minimizer, opts, &tol, refresh, &mut obs,
    )?;
    let seconds = t0.elapsed().as_secs_f64();
    let outer = r.rounds.iter().map(|x| x.outer).sum();
    Ok(ToleranceRun {
        tolerance,
        run: scored_run(dmax, &r.organized, seconds, exact, energy_history, outer)?,
        rounds: r.rounds,
        met: r.met,
    })
}

/// A circular front on `[0, 1]²`: `u = tanh((|x − c| − 0.3) / 0.06)`, `c = (0.5, 0.5)`, and its
/// gradient: the second tolerance case, with axes that turn along the front.
pub fn front(x: &[Real; 2]) -> (Real, [Real; 2]) {
    let (a, b) = (x[0] - 0.5, x[1] - 0.5);
    let r = (a * a + b * b).sqrt().max(1e-300);
    let w = 0.06;
    let u = ((r - 0.3) / w).tanh();
    let du = (1.0 - u * u) / w;
    (u, [du * a / r, du * b / r])
}

/// How well an error estimator predicts the true per-particle gradient error: quantiles of
/// `estimate / error` over the particles whose error exceeds 1e-3 of the largest, and the ratio
/// of the largest estimate to the largest error.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimatorStats {
    /// 10th percentile of `estimate / error`.
    pub p10: Real,
    /// Median of `estimate / error`.
    pub median: Real,
    /// 90th percentile of `estimate / error`.
    pub p90: Real,
    /// `max estimate / max error`.
    pub max_ratio: Real,
}

fn estimator_stats(est: &[Real], err: &[Real]) -> EstimatorStats {
    let emax = err.iter().cloned().fold(0.0, Real::max);
    let mut r: Vec<Real> = est.iter().zip(err).filter(|(_, e)| **e > 1e-3 * emax).map(|(a, e)| a / e).collect();
    r.sort_by(Real::total_cmp);
    let q = |f: Real| r.get(((r.len() as Real - 1.0) * f).round() as usize).copied().unwrap_or(Real::NAN);
    EstimatorStats {
        p10: q(0.1),
        median: q(0.5),
        p90: q(0.9),
        max_ratio: est.iter().cloned().fold(0.0, Real::max) / emax,
    }
}

/// METHOD §9's two estimators of the order-2 gradient error of [`scoring_operator`] on `set`,
/// against the exact gradient: the leading term (residual moments × DC-PSE third derivatives) and
/// the a-posteriori difference to the order-3 gradient on the same (radius) supports. Returns
/// `(leading term, a posteriori)`.
pub fn compare_estimators<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    exact: impl Fn(&[Real; D]) -> (Real, [Real; D]),
) -> Result<(EstimatorStats, EstimatorStats)>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::dcpse::Quality;
    let u: Vec<Real> = set.positions().iter().map(|x| exact(x).0).collect();
    let mut d2 = scoring_operator()?;
    d2.quality = Quality::Moments;
    let st2 = d2.stencils(set, &Derivative::<D>::gradient(), None)?;
    let g2 = st2.apply_all(&u)?;
    let lead = aniso_particles::dcpse::estimate::leading_term(set, &st2, &u, None)?;
    let mut d3 = scoring_operator()?;
    d3.order = 3;
    let g3 = d3.stencils(set, &Derivative::<D>::gradient(), None)?.apply_all(&u)?;
    let n = set.len();
    let norm = |f: &dyn Fn(usize) -> Real| -> Real { (0..D).map(|k| f(k).powi(2)).sum::<Real>().sqrt() };
    let mut err = Vec::with_capacity(n);
    let mut est_lead = Vec::with_capacity(n);
    let mut est_post = Vec::with_capacity(n);
    for p in 0..n {
        let g = exact(&set.positions()[p]).1;
        err.push(norm(&|k| g2[k][p] - g[k]));
        est_lead.push(norm(&|k| lead[k][p]));
        est_post.push(norm(&|k| g2[k][p] - g3[k][p]));
    }
    Ok((estimator_stats(&est_lead, &err), estimator_stats(&est_post, &err)))
}
