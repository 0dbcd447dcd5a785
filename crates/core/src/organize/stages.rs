//! The stages of Algorithm 1 (METHOD §6.4) as plain functions of their inputs;
//! [`SelfOrganizer::run`](super::SelfOrganizer::run) is their sequence, and a user can run any
//! of them alone (only the derivatives, only the monitor, one adaptation, one relaxation) or
//! compose them differently.
//!
//! 1. [`derivatives`]: `∇u` (and the Hessian) by DC-PSE on the old set;
//! 2. [`target_resolution`]: the monitor's tensor `D` per old particle, and [`demand`], its
//!    particle count `∫ 1/det D`;
//! 3. [`start_set`]: the new set's first positions and metrics (the old set coarsened, or a fill
//!    of the box in the target metric, METHOD §10);
//! 4. per outer iteration: [`adapt`] (removal, Eq. 26, then insertion around particles short of
//!    neighbours), the target metric at the new positions ([`TargetMetric::at_all`]), and
//!    [`relax`] (the minimizer on the pair energy with the metrics frozen); [`cycling`] tells a
//!    churn that does not settle;
//! 5. [`final_passes`]: removal and insertion without moving anything;
//! 6. [`carry_fields`]: every field from the old set to the new by DC-PSE interpolation, and
//!    [`short_of_neighbors`] for the report.
//!
//! ```
//! use aniso_particles::prelude::*;
//! use aniso_particles::monitor::{Isotropic, Resolution};
//! use aniso_particles::organize::stages;
//!
//! // Stages 1 and 2 alone: the monitor's target spacing and the particle count it asks for.
//! let (points, h) = sample::distorted_grid::<2>(40, 0.0, 1.0, 0.2, 3)?;
//! let u: Vec<f64> = points.iter().map(|x| (-50.0 * (x[0] - 0.5).powi(2)).exp()).collect();
//! let set = ParticleSet::with_uniform_metric(points, Iso::new(h)?)?;
//! let d = stages::derivatives(&DcPse::new(2)?, &set, &u, false, None)?;
//! let monitor = Isotropic { resolution: Resolution::new(0.005, 0.1, 2.0)? };
//! let target = stages::target_resolution(&monitor, &set, &u, &d.gradient, None, None)?;
//! let demand = stages::demand(&set, &target);
//! // At least the count of spacing Dmax everywhere, at most that of Dmin.
//! assert!(demand >= 1.0 / (0.1 * 0.1) && demand <= 1.0 / (0.005 * 0.005), "{demand}");
//! # Ok::<(), aniso_particles::Error>(())
//! ```

use std::time::Instant;

use nalgebra::Const;

use super::adapt::{insertion_candidates, needed_neighbors, removal_mask};
use super::driver::{OrganizeOptions, StartRule, interpolation_stencil};
use super::potential::{PairEnergy, PairPotential};
use super::target::TargetMetric;
use crate::dcpse::{DcPse, Derivative};
use crate::error::{Error, Result, check_len};
use crate::kernel::{Kernel, Window};
use crate::monitor::{FieldSample, Monitor};
use crate::neighbors::{NeighborList, PeriodicBox};
use crate::observe::{Observer, OuterInfo};
use crate::optim::{MinimizeOptions, MinimizeReport, Minimizer, Objective, Termination};
use crate::particles::ParticleSet;
use crate::space::{Matrix, Real, SpaceDim};

/// The periodic box of `o`'s domain, if any of its axes is periodic (the minimum image then
/// applies); `None` for a box with walls only.
pub fn periodic_of<const D: usize>(o: &OrganizeOptions<D>) -> Option<&PeriodicBox<D>> {
    o.domain.periodic().iter().any(|&p| p).then_some(&o.domain)
}

/// The derivatives of stage 1, per particle.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldDerivatives<const D: usize> {
    /// `∇u`.
    pub gradient: Vec<[Real; D]>,
    /// The Hessian (symmetric), if asked for.
    pub hessian: Option<Vec<Matrix<D>>>,
}

/// Stage 1: `∇u` and, with `hessian`, the `D(D+1)/2` second derivatives by `dcpse` on `set`
/// (values `u`), as per-particle vectors and symmetric matrices.
pub fn derivatives<const D: usize, M: Kernel<D>, W: Window>(
    dcpse: &DcPse<W>,
    set: &ParticleSet<D, M>,
    u: &[Real],
    hessian: bool,
    periodic: Option<&PeriodicBox<D>>,
) -> Result<FieldDerivatives<D>>
where
    Const<D>: SpaceDim<D>,
{
    let st = dcpse.stencils(set, &derivative_ops::<D>(hessian), periodic)?;
    Ok(FieldDerivatives::from_rows(&st.apply_all(u)?, set.len(), hessian))
}

/// The operators of stage 1: the gradient, then (with `hessian`) the Hessian's upper triangle.
pub(crate) fn derivative_ops<const D: usize>(hessian: bool) -> Vec<Derivative<D>>
where
    Const<D>: SpaceDim<D>,
{
    let mut ops = Derivative::<D>::gradient();
    if hessian {
        ops.extend(Derivative::<D>::hessian());
    }
    ops
}

impl<const D: usize> FieldDerivatives<D> {
    /// From the applied stencils of the gradient, then (with `hessian`) the upper triangle of
    /// the Hessian row by row (`Derivative::gradient()` then `Derivative::hessian()`), `n` values
    /// each.
    pub(crate) fn from_rows(d: &[Vec<Real>], n: usize, hessian: bool) -> Self {
        let gradient: Vec<[Real; D]> = (0..n).map(|p| std::array::from_fn(|k| d[k][p])).collect();
        let hessian = hessian.then(|| {
            (0..n)
                .map(|p| {
                    let mut h = Matrix::<D>::zeros();
                    let mut idx = D;
                    for i in 0..D {
                        for j in i..D {
                            h[(i, j)] = d[idx][p];
                            h[(j, i)] = d[idx][p];
                            idx += 1;
                        }
                    }
                    h
                })
                .collect()
        });
        FieldDerivatives { gradient, hessian }
    }
}

/// Stage 2: the monitor's target resolution tensor for every particle of `set` (field `u`, its
/// gradient and Hessian from [`derivatives`]); one per particle, checked.
pub fn target_resolution<const D: usize, M: Kernel<D>, Mon: Monitor<D>>(
    monitor: &Mon,
    set: &ParticleSet<D, M>,
    u: &[Real],
    gradient: &[[Real; D]],
    hessian: Option<&[Matrix<D>]>,
    periodic: Option<&PeriodicBox<D>>,
) -> Result<Vec<Mon::Metric>>
where
    Const<D>: SpaceDim<D>,
{
    let smoothing: Vec<Matrix<D>> = set.metrics().iter().map(|m| m.smoothing_tensor()).collect();
    let sample = FieldSample {
        positions: set.positions(),
        values: u,
        gradient,
        hessian,
        domain: periodic,
        smoothing: Some(&smoothing),
    };
    let d = monitor.resolution(&sample)?;
    check_len("monitor output", set.len(), d.len())?;
    Ok(d)
}

/// The particle count the target resolution `target` of `set`'s particles asks for,
/// `∫ 1/det D`, with the particles' own cells (`det T` of their kernels) as the quadrature.
pub fn demand<const D: usize, M0: Kernel<D>, M: Kernel<D>>(set: &ParticleSet<D, M0>, target: &[M]) -> Real
where
    Const<D>: SpaceDim<D>,
{
    demand_terms(set, target).iter().sum()
}

/// The terms of [`demand`]: the new particles each old particle asks for, `det T_p / det D_p`.
pub fn demand_terms<const D: usize, M0: Kernel<D>, M: Kernel<D>>(set: &ParticleSet<D, M0>, target: &[M]) -> Vec<Real>
where
    Const<D>: SpaceDim<D>,
{
    let det = |m: Matrix<D>| <Const<D> as SpaceDim<D>>::determinant(&m).abs();
    set.metrics().iter().zip(target).map(|(a, b)| det(a.smoothing_tensor()) / det(b.smoothing_tensor())).collect()
}

/// The particle bound of a run (`o.max_particles` for the monitor's `demand` and a start of
/// `start` particles, with the reason), or [`Error::TooManyParticles`] when the demand alone
/// exceeds it, checked before anything is inserted.
pub(crate) fn particle_bound<const D: usize>(
    o: &OrganizeOptions<D>,
    demand: Real,
    start: usize,
) -> Result<(usize, String)> {
    let (max_particles, why) = o.max_particles.bound(demand, start);
    if demand > max_particles as Real {
        return Err(Error::TooManyParticles {
            what: "the monitor's demand ∫ 1/det D".into(),
            requested: demand.min(usize::MAX as Real) as usize,
            limit: max_particles,
            why,
        });
    }
    Ok((max_particles, why))
}

/// Stage 3: the first positions and metrics of the new set by `o.start`: the old particles
/// `old_pos` with their targets `d_old`, coarsened where they are denser than the target (no pair
/// closer than 0.9 target spacings, so that the final count does not depend on how dense the old
/// set was, METHOD §6.5), or a fill of the box in the `target` metric (METHOD §10) of at most
/// `max_particles`.
pub fn start_set<const D: usize, M: Kernel<D>, M0: Kernel<D>>(
    o: &OrganizeOptions<D>,
    old_pos: &[[Real; D]],
    d_old: &[M],
    target: &TargetMetric<'_, D, M, M0>,
    max_particles: usize,
) -> Result<(Vec<[Real; D]>, Vec<M>)>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    match o.start {
        StartRule::Coarsened => {
            let mut pos = old_pos.to_vec();
            let mut met = d_old.to_vec();
            for round in 0..20u64 {
                if remove_close(&mut pos, &mut met, o.r_star, 0.9, periodic, o.seed, u64::MAX - round)? == 0 {
                    break;
                }
            }
            Ok((pos, met))
        }
        StartRule::Fill(f) => super::fill::metric_fill(&o.domain, target, &f, max_particles),
    }
}

/// What one [`adapt`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Adaptation {
    /// Particles removed (closer than half a target spacing to another, Eq. 26).
    pub removed: usize,
    /// Particles inserted.
    pub inserted: usize,
    /// The fewest neighbours of a particle after the removal.
    pub min_neighbors: usize,
    /// Particles short of the neighbours they need after the removal.
    pub short: usize,
    /// Seconds spent on the neighbour list (the rest is removal and insertion).
    pub list_seconds: Real,
}

/// Stage 4a, the adaptation of outer iteration `iteration`: one removal pass (Eq. 26), then
/// insertion around the particles short of the neighbours they need (`N*`, reduced at walls;
/// METHOD §6.5), seeded by `o.seed` and the iteration.
pub fn adapt<const D: usize, M: Kernel<D>>(
    pos: &mut Vec<[Real; D]>,
    met: &mut Vec<M>,
    o: &OrganizeOptions<D>,
    iteration: usize,
) -> Result<Adaptation>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    let removed = remove_close(pos, met, o.r_star, 0.5, periodic, o.seed, iteration as u64)?;
    let t = Instant::now();
    let work = ParticleSet::new(pos.clone(), met.clone())?;
    let nn = NeighborList::gather(&work, o.r_star, periodic)?;
    let list_seconds = t.elapsed().as_secs_f64();
    let counts: Vec<usize> = nn.support_sizes().collect();
    let need = needed_neighbors(pos, met, o.r_star, o.n_star, o.n_abs, &o.domain);
    let short = counts.iter().zip(&need).filter(|(c, n)| c < n).count();
    let (new_p, new_m) = insertion_candidates(pos, met, &counts, &need, o.r_star, &o.domain, o.seed, iteration as u64)?;
    let inserted = new_p.len();
    pos.extend(new_p);
    met.extend(new_m);
    Ok(Adaptation { removed, inserted, min_neighbors: counts.iter().copied().min().unwrap_or(0), short, list_seconds })
}

/// What one [`relax`] did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Relaxation {
    /// Descent steps taken.
    pub steps: usize,
    /// The pair energy at the end.
    pub energy: Real,
    /// Its gradient norm.
    pub gradient_norm: Real,
    /// The energy per pair in the reference space (what the energy test reads: the weighted
    /// energy is dominated by the coarsest particles).
    pub reference_energy: Real,
    /// The observer asked to stop during the minimization.
    pub stopped: bool,
    /// Seconds spent on the pair list (the rest is the minimization).
    pub list_seconds: Real,
}

impl Relaxation {
    /// From the last minimizer report and the steps, reference energy and list time of the
    /// relaxation.
    pub(crate) fn of(rep: &MinimizeReport, steps: usize, reference_energy: Real, list_seconds: Real) -> Self {
        Relaxation {
            steps,
            energy: rep.value,
            gradient_norm: rep.gradient_norm,
            reference_energy,
            stopped: rep.termination == Termination::Stopped,
            list_seconds,
        }
    }
}

/// Stage 4b: moves `pos` by `minimizer` on the pair energy (`potential`, truncated already, with
/// `o`'s pair weight, walls and largest move) with the metrics `met` frozen:
/// `o.steps_per_outer` steps, then more in chunks of that size up to `max_steps` while no
/// particle has moved half the pair list's skin (in its metric), so that the list built here
/// stays valid. The minimizer's iterations reach `observer`.
pub fn relax<const D: usize, M: Kernel<D>, Min: Minimizer, P: PairPotential, Obs: Observer>(
    minimizer: &mut Min,
    potential: P,
    pos: &mut Vec<[Real; D]>,
    met: &[M],
    o: &OrganizeOptions<D>,
    max_steps: usize,
    observer: &mut Obs,
) -> Result<Relaxation>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    let t = Instant::now();
    let work = ParticleSet::new(pos.clone(), met.to_vec())?;
    let pairs = NeighborList::gather(&work, o.r_star * (1.0 + o.skin), periodic)?.symmetrized()?;
    let list_seconds = t.elapsed().as_secs_f64();
    let mut energy = PairEnergy::new(met, &pairs, Some(&o.domain), potential, o.max_move)?
        .with_weight(o.pair_weight)
        .with_walls(o.walls);
    let mut x: Vec<Real> = pos.iter().flat_map(|x| x.iter().copied()).collect();
    let (rep, taken) = minimize_in_chunks(minimizer, &mut energy, &mut x, o, max_steps, observer, |x| {
        largest_move(x, pos, met, periodic)
    })?;
    check_contract(&x, pos, met, o, taken)?;
    let reference_energy = energy.reference_energy(&x);
    *pos = x.chunks(D).map(|c| std::array::from_fn(|k| c[k])).collect();
    Ok(Relaxation::of(&rep, taken, reference_energy, list_seconds))
}

/// The minimization of a relaxation: `o.steps_per_outer` steps, then more in chunks of that size
/// up to `max_steps` while `largest(x)`, the largest move in the particles' metrics, stays below
/// half the pair list's skin. Returns the last chunk's report and the steps taken.
#[allow(clippy::too_many_arguments)]
pub(crate) fn minimize_in_chunks<const D: usize, Obj: Objective, Min: Minimizer, Obs: Observer>(
    minimizer: &mut Min,
    objective: &mut Obj,
    x: &mut [Real],
    o: &OrganizeOptions<D>,
    max_steps: usize,
    observer: &mut Obs,
    largest: impl Fn(&[Real]) -> Real,
) -> Result<(MinimizeReport, usize)> {
    let opts = MinimizeOptions { max_iterations: o.steps_per_outer, gradient_tolerance: 1e-12, value_tolerance: 0.0 };
    let mut rep = minimizer.minimize(objective, x, &opts, observer)?;
    let mut taken = rep.iterations;
    while taken < max_steps && rep.termination == Termination::MaxIterations && largest(x) < 0.5 * o.skin * o.r_star {
        rep = minimizer.minimize(objective, x, &opts, observer)?;
        taken += rep.iterations;
    }
    Ok((rep, taken))
}

/// The contract of a [`Minimizer`] on the pair energy, checked after every relaxation (it costs
/// one pass over the particles): every particle stays in the box (the minimizer called
/// [`Objective::project`](crate::optim::Objective::project)) and moved, in its own metric, at
/// most `max_move` per step taken ([`Objective::max_step`](crate::optim::Objective::max_step)),
/// so that the pair list built before the relaxation still holds its pairs. A minimizer that
/// breaks it gets an error naming the particle, instead of a set whose pairs went unseen.
pub(crate) fn check_contract<const D: usize, M: Kernel<D>>(
    x: &[Real],
    before: &[[Real; D]],
    metrics: &[M],
    o: &OrganizeOptions<D>,
    steps: usize,
) -> Result<()>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    let (lo, hi, per) = (o.domain.lo(), o.domain.hi(), o.domain.periodic());
    let bound = steps as Real * o.max_move * (1.0 + 1e-9);
    for (p, ((xp, b), m)) in x.chunks(D).zip(before).zip(metrics).enumerate() {
        if let Some(k) = (0..D).find(|&k| !per[k] && !(lo[k]..=hi[k]).contains(&xp[k])) {
            return Err(Error::param(
                "minimizer",
                format!(
                    "particle {p} left the box along axis {k} ({} outside [{}, {}]): a minimizer must project its \
                     trial points (Objective::project)",
                    xp[k], lo[k], hi[k]
                ),
            ));
        }
        let mut dx: [Real; D] = std::array::from_fn(|k| xp[k] - b[k]);
        if let Some(bx) = periodic {
            dx = bx.min_image(dx);
        }
        let moved = m.to_reference(&crate::space::Vector::<D>::from(dx)).norm();
        if moved > bound {
            return Err(Error::param(
                "minimizer",
                format!(
                    "particle {p} moved {moved:.3e} of its axes in {steps} steps, more than max_move = {} per step \
                     allows: a minimizer must cap its steps by Objective::max_step",
                    o.max_move
                ),
            ));
        }
    }
    Ok(())
}

/// Whether the last ten outer iterations of `history` cycle: the count steady (within 0.2 %),
/// every iteration inserting or removing, removals undoing at least half of what is inserted,
/// and the churn of the last five more than half that of the first five (a churn that halves is
/// settling; a trickle of insertions alone is the set still filling).
pub fn cycling(history: &[OuterInfo]) -> bool {
    if history.len() <= 10 {
        return false;
    }
    let w = &history[history.len() - 10..];
    let n0 = history[history.len() - 11].n as Real;
    let steady = w.iter().all(|h| (h.n as Real - n0).abs() <= 0.002 * n0 + 2.0);
    // Measured on 3 300 clustered random points: a churn of 47 then 14 converged when let run.
    let churn = |s: &[OuterInfo]| s.iter().map(|h| h.inserted + h.removed).sum::<usize>();
    let settling = 2 * churn(&w[5..]) <= churn(&w[..5]);
    // Measured from the fill at Dmax 0.014 on the ridge: 1–6 insertions and 0–2 removals per
    // iteration at 40 800 (Hessian) and 70 500 (isotropic) particles, dying out.
    let net = (w[w.len() - 1].n as Real - n0).abs();
    let undone = 2.0 * net < churn(w) as Real;
    steady && !settling && undone && w.iter().all(|h| h.inserted + h.removed > 0)
}

/// The bookkeeping of the outer iterations (stage 4), shared by
/// [`SelfOrganizer::run`](super::SelfOrganizer::run) and the distributed run: the history, the
/// descent steps, the energy test and the steps of the next relaxation.
#[derive(Clone, Debug)]
pub(crate) struct OuterLoop {
    pub history: Vec<OuterInfo>,
    pub steps: usize,
    last_energy: Option<Real>,
    energy_settled: bool,
    pub steps_now: usize,
    last_n: usize,
}

impl OuterLoop {
    pub fn new<const D: usize>(o: &OrganizeOptions<D>) -> Self {
        OuterLoop {
            history: Vec::new(),
            steps: 0,
            last_energy: None,
            energy_settled: false,
            steps_now: o.steps_per_outer,
            last_n: 0,
        }
    }

    /// Converged: the energy settled in the previous iteration and the adaptation `a` of
    /// iteration `it` (leaving `n` particles) removed and inserted nothing (so the result is
    /// checked after its last move). The check is an iteration of its own in the history (no
    /// insertion, no removal, no move: the energy and gradient of the state it checked), returned
    /// for the observer.
    pub fn converged(&mut self, it: usize, n: usize, a: &Adaptation) -> Option<Option<OuterInfo>> {
        if !(self.energy_settled && a.inserted == 0 && a.removed == 0) {
            return None;
        }
        let info = self.history.last().copied().map(|last| OuterInfo {
            iteration: it,
            n,
            inserted: 0,
            removed: 0,
            min_neighbors: a.min_neighbors,
            short: a.short,
            ..last
        });
        self.history.extend(info);
        Some(info)
    }

    /// Whether the minimizer starts afresh: the particle count changed since its last run.
    pub fn count_changed(&mut self, n: usize) -> bool {
        let changed = n != self.last_n;
        self.last_n = n;
        changed
    }

    /// Records iteration `it` (adaptation `a`, relaxation `r`, `n` particles) and returns its
    /// entry of the history.
    pub fn record(&mut self, it: usize, n: usize, a: &Adaptation, r: &Relaxation) -> OuterInfo {
        self.steps += r.steps;
        let info = OuterInfo {
            iteration: it,
            n,
            inserted: a.inserted,
            removed: a.removed,
            energy: r.energy,
            gradient_norm: r.gradient_norm,
            min_neighbors: a.min_neighbors,
            short: a.short,
        };
        self.history.push(info);
        info
    }

    /// After a recorded iteration the observer did not stop: the energy test, the next
    /// relaxation's steps; returns whether the run cycles ([`cycling`]).
    pub fn advance<const D: usize>(&mut self, a: &Adaptation, r: &Relaxation, o: &OrganizeOptions<D>) -> bool {
        // The energy test reads the energy per pair in the reference space: the weighted
        // energy is dominated by the coarsest particles, a few of which moving between
        // iterations changed it by ±3 % on 3 300 clustered random points (isotropic, Dmax
        // 0.08), where the per-pair energy moved by 0.1–1 %; on the ridge sweep the runs
        // from the fill took 61.5 s with the weighted test and 43.2 s with this one.
        let e_test = r.reference_energy;
        let de =
            self.last_energy.map_or(Real::INFINITY, |e: Real| (e_test - e).abs() / e.abs().max(Real::MIN_POSITIVE));
        self.last_energy = Some(e_test);
        let per_step = r.steps.max(1) as Real / o.steps_per_outer as Real;
        self.energy_settled = self.steps >= o.min_steps && de < o.energy_tolerance * per_step.max(1.0);
        self.steps_now = if a.inserted + a.removed == 0 {
            (2 * self.steps_now).min(o.max_steps_per_outer.max(o.steps_per_outer))
        } else {
            o.steps_per_outer
        };
        self.steps >= o.min_steps && cycling(&self.history)
    }
}

/// Stage 5: up to 8 passes without moving anything: remove close pairs, then (with `insert`)
/// insert where particles are short (candidates that pass the removal test in both metrics), so
/// that no two particles are closer than the removal bound and as few as possible are short.
pub fn final_passes<const D: usize, M: Kernel<D>>(
    pos: &mut Vec<[Real; D]>,
    met: &mut Vec<M>,
    o: &OrganizeOptions<D>,
    insert: bool,
) -> Result<()>
where
    Const<D>: SpaceDim<D>,
{
    let periodic = periodic_of(o);
    for round in 0..8u64 {
        remove_close(pos, met, o.r_star, 0.5, periodic, o.seed, round)?;
        if !insert {
            break;
        }
        let work = ParticleSet::new(pos.clone(), met.clone())?;
        let nn = NeighborList::gather(&work, o.r_star, periodic)?;
        let counts: Vec<usize> = nn.support_sizes().collect();
        let need = needed_neighbors(pos, met, o.r_star, o.n_star, o.n_abs, &o.domain);
        let seed_round = (o.max_outer as u64 + 1) * 1000 + round;
        let (new_p, new_m) = insertion_candidates(pos, met, &counts, &need, o.r_star, &o.domain, o.seed, seed_round)?;
        if new_p.is_empty() {
            break;
        }
        pos.extend(new_p);
        met.extend(new_m);
    }
    Ok(())
}

/// Stage 6: every field of `old` interpolated onto `set` by DC-PSE interpolation of order
/// `o.interpolation_order` with kernels of window `window` (METHOD §4.4).
pub fn carry_fields<const D: usize, M: Kernel<D>, M0: Kernel<D>, W: Window>(
    window: W,
    set: &mut ParticleSet<D, M>,
    old: &ParticleSet<D, M0>,
    o: &OrganizeOptions<D>,
) -> Result<()>
where
    Const<D>: SpaceDim<D>,
{
    let fields: Vec<String> = old.field_names().map(|s| s.to_string()).collect();
    if fields.is_empty() {
        return Ok(());
    }
    let interp = interpolation_stencil(
        window,
        set.positions(),
        set.metrics(),
        old.positions(),
        o.interpolation_order,
        o.r_star,
        periodic_of(o),
    )?;
    for name in &fields {
        let v = interp.apply_vec(old.field(name)?)?;
        set.add_field(name, v)?;
    }
    Ok(())
}

/// The particles of `set` with fewer neighbours (within `r*` in their metric) than they need.
pub fn short_of_neighbors<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    o: &OrganizeOptions<D>,
) -> Result<usize>
where
    Const<D>: SpaceDim<D>,
{
    let nn = NeighborList::gather(set, o.r_star, periodic_of(o))?;
    let need = needed_neighbors(set.positions(), set.metrics(), o.r_star, o.n_star, o.n_abs, &o.domain);
    Ok(nn.support_sizes().zip(&need).filter(|(c, n)| c < n).count())
}

/// The largest move from `before` to the flat positions `x`, each measured in its particle's
/// metric (minimum image on periodic axes).
pub(crate) fn largest_move<const D: usize, M: Kernel<D>>(
    x: &[Real],
    before: &[[Real; D]],
    metrics: &[M],
    periodic: Option<&PeriodicBox<D>>,
) -> Real
where
    Const<D>: SpaceDim<D>,
{
    x.chunks(D)
        .zip(before)
        .zip(metrics)
        .map(|((a, b), m)| {
            let mut dx: [Real; D] = std::array::from_fn(|k| a[k] - b[k]);
            if let Some(bx) = periodic {
                dx = bx.min_image(dx);
            }
            m.to_reference(&crate::space::Vector::<D>::from(dx)).norm()
        })
        .fold(0.0, Real::max)
}

/// One removal pass: drops one particle of every pair closer than `threshold` target spacings
/// (METHOD Eq. 26 at `threshold = 1/2`). Returns how many were removed.
pub(crate) fn remove_close<const D: usize, M: Kernel<D>>(
    pos: &mut Vec<[Real; D]>,
    met: &mut Vec<M>,
    r_star: Real,
    threshold: Real,
    periodic: Option<&PeriodicBox<D>>,
    seed: u64,
    tag: u64,
) -> Result<usize>
where
    Const<D>: SpaceDim<D>,
{
    let work = ParticleSet::new(std::mem::take(pos), std::mem::take(met))?;
    let close = NeighborList::gather(&work, threshold, periodic)?.symmetrized()?;
    let (p0, m0) = (work.positions().to_vec(), work.metrics().to_vec());
    if close.nnz() == 0 {
        *pos = p0;
        *met = m0;
        return Ok(0);
    }
    let nn = NeighborList::gather(&work, r_star, periodic)?;
    let keep = removal_mask(&p0, &m0, &nn, &close, periodic, seed, tag);
    let before = p0.len();
    (*pos, *met) = p0.into_iter().zip(m0).zip(&keep).filter(|(_, k)| **k).map(|(pm, _)| pm).unzip();
    Ok(before - pos.len())
}
