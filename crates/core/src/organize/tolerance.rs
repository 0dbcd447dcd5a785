//! Organize → estimate → re-target (METHOD §9): self-organization that meets an error tolerance.
//!
//! Each round self-organizes the previous round's particles with an
//! [`ErrorTarget`] monitor, builds the gradient the user will apply
//! ([`ToleranceOptions::estimator`], with [`Quality::Moments`]) on the result, and estimates every
//! particle's error by its leading term ([`leading_term`]). The relative estimate
//! `max_p |E_p| / max_p |∇_h u_p|` is compared with the tolerance `ε`: within
//! [`ToleranceOptions::accept`] the run stops; otherwise the monitor's error constant is scaled by
//! `estimate / (target · ε)` — the error of the model depends on the constant as `c ℓ^r`, so the
//! lengths follow by `(target ε / estimate)^{1/r}` — and the next round polishes from the current
//! particles. The constant starts at [`lattice_constant`] of the estimator; one round changes it
//! by at most [`MAX_UPDATE`], and the rounds stop (not met) when a round with more particles
//! does not lower the estimate (a field known only at its data points resolves no finer than
//! they do).

use nalgebra::Const;

use super::driver::{OrganizeOptions, OrganizeTermination, Organized, SelfOrganizer};
use crate::dcpse::estimate::leading_term;
use crate::dcpse::{DcPse, Derivative, Quality};
use crate::error::{Error, Result};
use crate::metric::{Kernel, Tensor};
use crate::monitor::{ErrorTarget, lattice_constant};
use crate::observe::Observer;
use crate::optim::Minimizer;
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};

/// The largest factor by which one round changes the error constant.
pub const MAX_UPDATE: Real = 4.0;

/// Parameters of the rounds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ToleranceOptions {
    /// The gradient whose error is to be met (built with [`Quality::Moments`] on every round's
    /// particles); also gives the starting constant ([`lattice_constant`]).
    pub estimator: DcPse,
    /// Most rounds.
    pub max_rounds: usize,
    /// A round whose estimate lies in `[accept.0 · ε, accept.1 · ε]` ends the run.
    pub accept: (Real, Real),
    /// The estimate a re-targeted round aims at, as a fraction of `ε`.
    pub target: Real,
    /// Start from this constant instead of the estimator's [`lattice_constant`].
    pub constant: Option<Real>,
    /// Every round organizes the start set again (with the re-targeted constant) instead of the
    /// previous round's particles. For a field known only at the start's points: carried by
    /// interpolation from round to round, its interpolation error would enter the next round's
    /// derivatives and estimates (measured on 3 000 random points of a front: 9 700 particles
    /// after round 1, 130 000 and growing in round 2). Chained rounds (`false`, the default) are
    /// faster when `refresh` samples the field anew.
    pub rounds_from_start: bool,
}

impl ToleranceOptions {
    /// The defaults for an order-`r` gradient by the library's default operator
    /// ([`DcPse::new`]): at most 6 rounds, accept `[0.6 ε, ε]`, aim at `0.8 ε`.
    pub fn new(order: usize) -> Result<Self> {
        Ok(ToleranceOptions {
            estimator: DcPse::new(order)?,
            max_rounds: 6,
            accept: (0.6, 1.0),
            target: 0.8,
            constant: None,
            rounds_from_start: false,
        })
    }
}

/// One round.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Round {
    /// The monitor's error constant in this round.
    pub constant: Real,
    /// Particles at the end of the round.
    pub n: usize,
    /// The largest relative error estimate `max_p |E_p| / max_p |∇_h u_p|`.
    pub estimate: Real,
    /// The 99th percentile of the relative estimates.
    pub estimate_p99: Real,
    /// Why the round's self-organization stopped.
    pub termination: OrganizeTermination,
    /// Its outer iterations.
    pub outer: usize,
    /// Its wall time (organization and estimate), seconds.
    pub seconds: Real,
}

/// The result of [`organize_to_tolerance`].
#[derive(Clone, Debug)]
pub struct ToleranceRun<const D: usize> {
    /// The result: the last round's organized set, or, when the last round stagnated (more
    /// particles, no smaller estimate), the round's before it ([`ToleranceRun::chosen`]).
    pub organized: Organized<D, Tensor<D>>,
    /// Every round, in order.
    pub rounds: Vec<Round>,
    /// The round of `rounds` that is the result (the last, or the one before on stagnation).
    pub chosen: usize,
    /// Whether the result's estimate is at most `accept.1 · ε`.
    pub met: bool,
    /// The result's relative error estimate per particle.
    pub estimates: Vec<Real>,
}

/// The relative error estimates `|E_p| / max |∇_h u|` of `estimator`'s gradient of field `field`
/// on `set`.
pub fn gradient_estimates<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    field: &str,
    estimator: &DcPse,
    periodic: Option<&crate::neighbors::PeriodicBox<D>>,
) -> Result<Vec<Real>>
where
    Const<D>: SpaceDim<D>,
{
    let mut d = *estimator;
    d.quality = Quality::Moments;
    let u = set.field(field)?;
    let st = d.stencils(set, &Derivative::<D>::gradient(), periodic)?;
    let g = st.apply_all(u)?;
    let e = leading_term(set, &st, u, periodic)?;
    let norm = |v: &[Vec<Real>], p: usize| v.iter().map(|c| c[p] * c[p]).sum::<Real>().sqrt();
    let gmax = (0..set.len()).map(|p| norm(&g, p)).fold(0.0, Real::max);
    // A particle whose order a fallback lowered has no moments (NaN): it counts as unbounded.
    Ok((0..set.len())
        .map(|p| {
            let v = norm(&e, p);
            if v.is_nan() { Real::INFINITY } else { v / gmax.max(Real::MIN_POSITIVE) }
        })
        .collect())
}

/// Self-organizes `start` (field `field`) in rounds until the estimated relative max error of the
/// gradient is within the tolerance of `monitor` (see the module docs). `refresh` is called on
/// every round's result before its estimate (to re-sample a field known everywhere, or to do
/// nothing: `|_| Ok(())`); the observer sees every round's events.
#[allow(clippy::too_many_arguments)]
pub fn organize_to_tolerance<const D: usize, M0, Min, Obs>(
    start: &ParticleSet<D, M0>,
    field: &str,
    mut monitor: ErrorTarget,
    minimizer: Min,
    options: OrganizeOptions<D>,
    tol: &ToleranceOptions,
    mut refresh: impl FnMut(&mut ParticleSet<D, Tensor<D>>) -> Result<()>,
    observer: &mut Obs,
) -> Result<ToleranceRun<D>>
where
    Const<D>: SpaceDim<D>,
    M0: Kernel<D>,
    Min: Minimizer + Clone,
    Obs: Observer,
{
    if tol.max_rounds == 0 {
        return Err(Error::param("max_rounds", "must be at least 1"));
    }
    if !(tol.accept.0 > 0.0 && tol.accept.0 < tol.accept.1 && tol.target > tol.accept.0 && tol.target < tol.accept.1) {
        return Err(Error::param(
            "accept",
            format!("need 0 < accept.0 < target < accept.1, got {:?} and target {}", tol.accept, tol.target),
        ));
    }
    if tol.estimator.order != monitor.order {
        return Err(Error::param(
            "estimator",
            format!("its order {} differs from the monitor's {}", tol.estimator.order, monitor.order),
        ));
    }
    monitor.constant = match tol.constant {
        Some(c) => c,
        None => lattice_constant::<D, _>(&tol.estimator)?,
    };
    let eps = monitor.tolerance;
    let periodic = options.domain.periodic().iter().any(|&p| p).then_some(&options.domain);
    let mut rounds = Vec::new();
    let mut previous: Option<ParticleSet<D, Tensor<D>>> = None;
    let mut last: Option<(Organized<D, Tensor<D>>, Vec<Real>, Real)> = None;
    loop {
        let t = std::time::Instant::now();
        let mut organizer = SelfOrganizer::new(monitor, minimizer.clone(), options);
        let mut organized = match &previous {
            None => organizer.run(start, field, observer)?,
            Some(p) => organizer.run(p, field, observer)?,
        };
        refresh(&mut organized.set)?;
        let estimates = gradient_estimates(&organized.set, field, &tol.estimator, periodic)?;
        let mut sorted = estimates.clone();
        sorted.sort_by(Real::total_cmp);
        let estimate = sorted.last().copied().unwrap_or(0.0);
        let p99 = sorted.get((sorted.len() as Real * 0.99) as usize).copied().unwrap_or(estimate);
        rounds.push(Round {
            constant: monitor.constant,
            n: organized.set.len(),
            estimate,
            estimate_p99: p99,
            termination: organized.termination,
            outer: organized.history.len(),
            seconds: t.elapsed().as_secs_f64(),
        });
        let ratio = estimate / eps;
        let stopped = organized.termination == OrganizeTermination::Stopped;
        // Stagnation: more particles and no smaller estimate (a field given as data resolves no
        // finer than its own points; interpolated onto finer particles it keeps its error).
        let stagnant = rounds.len() >= 2 && {
            let (a, b) = (&rounds[rounds.len() - 2], &rounds[rounds.len() - 1]);
            b.n as Real > 1.2 * a.n as Real && b.estimate > 0.9 * a.estimate
        };
        if stagnant && let Some((best, best_estimates, best_ratio)) = last.take() {
            // The round before had fewer particles and no larger estimate: it is the result.
            let chosen = rounds.len() - 2;
            return Ok(ToleranceRun {
                organized: best,
                rounds,
                chosen,
                met: best_ratio <= tol.accept.1,
                estimates: best_estimates,
            });
        }
        if (ratio >= tol.accept.0 && ratio <= tol.accept.1) || rounds.len() >= tol.max_rounds || stopped || stagnant {
            let chosen = rounds.len() - 1;
            return Ok(ToleranceRun { organized, rounds, chosen, met: ratio <= tol.accept.1, estimates });
        }
        if !ratio.is_finite() {
            return Err(Error::param(
                "estimator",
                "a particle's error cannot be estimated (its order was lowered); widen its supports instead",
            ));
        }
        // At most 4× per round either way: N follows the constant as its D/r-th power.
        monitor.constant *= (ratio / tol.target).clamp(1.0 / MAX_UPDATE, MAX_UPDATE);
        if !tol.rounds_from_start {
            previous = Some(organized.set.clone());
        }
        last = Some((organized, estimates, ratio));
    }
}

/// Re-organization to a tolerance during a time-dependent run: every call runs
/// [`organize_to_tolerance`] from the current particles, starting from the error constant the
/// previous call ended with (so that later calls need fewer rounds). Implements
/// [`Reorganizer`](crate::evolve::Reorganizer).
#[derive(Clone, Debug)]
pub struct ToleranceOrganizer<const D: usize, Min> {
    /// The monitor (its tolerance, bounds and cap).
    pub monitor: ErrorTarget,
    /// The minimizer.
    pub minimizer: Min,
    /// The self-organization parameters of every round.
    pub options: OrganizeOptions<D>,
    /// The rounds' parameters (`constant` is updated after every call).
    pub tolerance: ToleranceOptions,
    /// Every call's rounds, in order.
    pub history: Vec<Vec<Round>>,
}

impl<const D: usize, Min: Minimizer + Clone> ToleranceOrganizer<D, Min>
where
    Const<D>: SpaceDim<D>,
{
    /// A re-organizer to the tolerance of `monitor`.
    pub fn new(monitor: ErrorTarget, minimizer: Min, options: OrganizeOptions<D>, tolerance: ToleranceOptions) -> Self {
        ToleranceOrganizer { monitor, minimizer, options, tolerance, history: Vec::new() }
    }

    /// Organizes `set` (field `field`) to the tolerance; `refresh` as in [`organize_to_tolerance`].
    pub fn organize<M0: Kernel<D>>(
        &mut self,
        set: &ParticleSet<D, M0>,
        field: &str,
        refresh: impl FnMut(&mut ParticleSet<D, Tensor<D>>) -> Result<()>,
    ) -> Result<ToleranceRun<D>> {
        let r = organize_to_tolerance(
            set,
            field,
            self.monitor,
            self.minimizer.clone(),
            self.options,
            &self.tolerance,
            refresh,
            &mut (),
        )?;
        if let Some(last) = r.rounds.last() {
            let ratio = last.estimate / self.monitor.tolerance;
            // The next call starts where this one would have gone next.
            self.tolerance.constant = Some(if ratio.is_finite() && ratio > 0.0 {
                last.constant * ratio / self.tolerance.target
            } else {
                last.constant
            });
        }
        self.history.push(r.rounds.clone());
        Ok(r)
    }
}
