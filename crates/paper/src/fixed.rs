//! The experiments at the dimensions, kernels and minimizer the examples run, compiled once, here.
//!
//! Rust compiles a generic function in every crate that instantiates it: release builds share no
//! instance between crates. An example that calls
//! [`experiments::organize_field_from`]`::<2, Lbfgs<Backtracking>, _>` compiles the whole
//! self-organizer (monitor, stencils, pair energy, minimizer, insertion and removal) in its own
//! crate: about 25 s of release build each, for each of the examples `cargo test` builds. The
//! functions here take the same arguments (without the minimizer: it is L-BFGS with
//! backtracking, [`lbfgs`]; [`organize_ridge_with`] takes a [`Method`] for the comparisons of
//! minimizers) and return the same runs, but their bodies are
//! ordinary functions of this crate for `D = 2` and `D = 3` (the impls of [`Fixed`] for
//! `Const<2>` and `Const<3>`): an example calling them compiles in about a second.
//!
//! The results are those of the generic functions, bit for bit: these only forward to them.

use nalgebra::Const;

use aniso_particles::dcpse::DcPse;
use aniso_particles::error::Result;
use aniso_particles::metric::{Iso, Tensor};
use aniso_particles::observe::{Event, Observer};
use aniso_particles::optim::{Backtracking, Bfgs, Lbfgs, Minimizer, NonlinearCg, SteepestDescent, StrongWolfe};
use aniso_particles::organize::StartRule;
use aniso_particles::particles::ParticleSet;
use aniso_particles::space::Real;

use crate::burgers::{self, BurgersCase, BurgersOutput, BurgersRun};
use crate::clouds::Cloud;
use crate::experiments::{
    self, CloudLevel, ConvergenceRow, EstimatorStats, MonitorKind, OrganizedRun, RidgeRun, TestFunction, ToleranceRun,
};
use crate::spectral::SpectralSolution;

/// An exact field: its value and gradient at a point (the ridge, the column, the front).
pub type Exact<const D: usize> = fn(&[Real; D]) -> (Real, [Real; D]);

/// The minimizer of the examples' self-organizations: L-BFGS with backtracking.
pub fn lbfgs() -> Lbfgs<Backtracking> {
    Lbfgs::new(Backtracking::default())
}

/// A built-in minimizer with the line search the comparisons give it (the minimizer examples and
/// the report's energy-against-time table).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Steepest descent, backtracking.
    SteepestDescent,
    /// Nonlinear CG (PR+), strong Wolfe for CG.
    NonlinearCg,
    /// Dense BFGS, backtracking.
    Bfgs,
    /// Dense BFGS, strong Wolfe.
    BfgsWolfe,
    /// L-BFGS, backtracking ([`lbfgs`]).
    Lbfgs,
}

impl Method {
    /// The minimizer's own name ([`Minimizer::name`]).
    pub fn name(self) -> &'static str {
        match self {
            Method::SteepestDescent => SteepestDescent::new(Backtracking::default()).name(),
            Method::NonlinearCg => NonlinearCg::new(StrongWolfe::for_cg()).name(),
            Method::Bfgs => Bfgs::new(Backtracking::default()).name(),
            Method::BfgsWolfe => Bfgs::new(StrongWolfe::default()).name(),
            Method::Lbfgs => lbfgs().name(),
        }
    }
}

/// The experiments at one dimension, implemented for `Const<2>` and `Const<3>` (see the module
/// docs for why). Call them through the free functions of this module.
pub trait Fixed<const D: usize> {
    /// [`experiments::convergence_row`].
    fn convergence_row(f: TestFunction, order: usize, aniso: bool, n_axis: usize, seed: u64) -> Result<ConvergenceRow>;
    /// [`experiments::cloud_level`].
    fn cloud_level(
        cloud: Cloud,
        n: usize,
        aniso: bool,
        order: usize,
        seed: u64,
        method: &dyn Fn(usize) -> Result<DcPse>,
    ) -> Result<CloudLevel>;
    /// [`experiments::organize_field_from`] with [`lbfgs`].
    fn organize_field_from(
        rule: StartRule,
        start: &ParticleSet<D, Iso>,
        exact: Exact<D>,
        dmax: Real,
        monitor: MonitorKind,
        seed: u64,
    ) -> Result<OrganizedRun<D>>;
    /// [`experiments::organize_to_tolerance`] with [`lbfgs`].
    fn organize_to_tolerance(
        start: &ParticleSet<D, Iso>,
        exact: Exact<D>,
        tolerance: Real,
        dmax: Real,
        cap: Real,
        seed: u64,
    ) -> Result<ToleranceRun<D>>;
    /// [`experiments::compare_estimators`] on a set with tensor kernels.
    fn compare_estimators(set: &ParticleSet<D, Tensor<D>>, exact: Exact<D>)
    -> Result<(EstimatorStats, EstimatorStats)>;
}

macro_rules! fixed {
    ($d:literal) => {
        impl Fixed<$d> for Const<$d> {
            fn convergence_row(
                f: TestFunction,
                order: usize,
                aniso: bool,
                n_axis: usize,
                seed: u64,
            ) -> Result<ConvergenceRow> {
                experiments::convergence_row::<$d>(f, order, aniso, n_axis, seed)
            }
            fn cloud_level(
                cloud: Cloud,
                n: usize,
                aniso: bool,
                order: usize,
                seed: u64,
                method: &dyn Fn(usize) -> Result<DcPse>,
            ) -> Result<CloudLevel> {
                experiments::cloud_level::<$d>(cloud, n, aniso, order, seed, method)
            }
            fn organize_field_from(
                rule: StartRule,
                start: &ParticleSet<$d, Iso>,
                exact: Exact<$d>,
                dmax: Real,
                monitor: MonitorKind,
                seed: u64,
            ) -> Result<OrganizedRun<$d>> {
                experiments::organize_field_from(rule, start, exact, dmax, monitor, lbfgs(), seed)
            }
            fn organize_to_tolerance(
                start: &ParticleSet<$d, Iso>,
                exact: Exact<$d>,
                tolerance: Real,
                dmax: Real,
                cap: Real,
                seed: u64,
            ) -> Result<ToleranceRun<$d>> {
                experiments::organize_to_tolerance(start, exact, tolerance, dmax, cap, lbfgs(), seed)
            }
            fn compare_estimators(
                set: &ParticleSet<$d, Tensor<$d>>,
                exact: Exact<$d>,
            ) -> Result<(EstimatorStats, EstimatorStats)> {
                experiments::compare_estimators(set, exact)
            }
        }
    };
}
fixed!(2);
fixed!(3);

/// [`experiments::convergence_row`] at dimension `D`.
pub fn convergence_row<const D: usize>(
    f: TestFunction,
    order: usize,
    aniso: bool,
    n_axis: usize,
    seed: u64,
) -> Result<ConvergenceRow>
where
    Const<D>: Fixed<D>,
{
    <Const<D> as Fixed<D>>::convergence_row(f, order, aniso, n_axis, seed)
}

/// [`experiments::cloud_level`] at dimension `D`.
pub fn cloud_level<const D: usize>(
    cloud: Cloud,
    n: usize,
    aniso: bool,
    order: usize,
    seed: u64,
    method: &dyn Fn(usize) -> Result<DcPse>,
) -> Result<CloudLevel>
where
    Const<D>: Fixed<D>,
{
    <Const<D> as Fixed<D>>::cloud_level(cloud, n, aniso, order, seed, method)
}

/// [`experiments::organize_ridge`] with [`lbfgs`].
pub fn organize_ridge(dmax: Real, monitor: MonitorKind, seed: u64) -> Result<RidgeRun> {
    organize_field(&experiments::ridge_start()?, experiments::ridge, dmax, monitor, seed)
}

/// [`experiments::organize_ridge`] with the minimizer `method`.
pub fn organize_ridge_with(dmax: Real, monitor: MonitorKind, method: Method, seed: u64) -> Result<RidgeRun> {
    match method {
        Method::SteepestDescent => {
            experiments::organize_ridge(dmax, monitor, SteepestDescent::new(Backtracking::default()), seed)
        }
        Method::NonlinearCg => {
            experiments::organize_ridge(dmax, monitor, NonlinearCg::new(StrongWolfe::for_cg()), seed)
        }
        Method::Bfgs => experiments::organize_ridge(dmax, monitor, Bfgs::new(Backtracking::default()), seed),
        Method::BfgsWolfe => experiments::organize_ridge(dmax, monitor, Bfgs::new(StrongWolfe::default()), seed),
        Method::Lbfgs => organize_ridge(dmax, monitor, seed),
    }
}

/// [`burgers::run`] with any observer.
pub fn burgers(
    case: &BurgersCase,
    reference: &SpectralSolution,
    output: &BurgersOutput,
    observer: &mut dyn Observer,
) -> Result<BurgersRun> {
    let mut forward = |e: &Event| observer.observe(e);
    burgers::run(case, reference, output, &mut forward)
}

/// [`experiments::organize_field`] with [`lbfgs`].
pub fn organize_field<const D: usize>(
    start: &ParticleSet<D, Iso>,
    exact: Exact<D>,
    dmax: Real,
    monitor: MonitorKind,
    seed: u64,
) -> Result<OrganizedRun<D>>
where
    Const<D>: Fixed<D>,
{
    organize_field_from(StartRule::Coarsened, start, exact, dmax, monitor, seed)
}

/// [`experiments::organize_field_from`] with [`lbfgs`].
pub fn organize_field_from<const D: usize>(
    rule: StartRule,
    start: &ParticleSet<D, Iso>,
    exact: Exact<D>,
    dmax: Real,
    monitor: MonitorKind,
    seed: u64,
) -> Result<OrganizedRun<D>>
where
    Const<D>: Fixed<D>,
{
    <Const<D> as Fixed<D>>::organize_field_from(rule, start, exact, dmax, monitor, seed)
}

/// [`experiments::organize_to_tolerance`] with [`lbfgs`].
pub fn organize_to_tolerance<const D: usize>(
    start: &ParticleSet<D, Iso>,
    exact: Exact<D>,
    tolerance: Real,
    dmax: Real,
    cap: Real,
    seed: u64,
) -> Result<ToleranceRun<D>>
where
    Const<D>: Fixed<D>,
{
    <Const<D> as Fixed<D>>::organize_to_tolerance(start, exact, tolerance, dmax, cap, seed)
}

/// [`experiments::compare_estimators`] on a set with tensor kernels.
pub fn compare_estimators<const D: usize>(
    set: &ParticleSet<D, Tensor<D>>,
    exact: Exact<D>,
) -> Result<(EstimatorStats, EstimatorStats)>
where
    Const<D>: Fixed<D>,
{
    <Const<D> as Fixed<D>>::compare_estimators(set, exact)
}
