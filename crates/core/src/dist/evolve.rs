//! Burgers time stepping on the ranks ([`Lagrangian`](crate::evolve::Lagrangian) with the
//! [`Burgers`] model, distributed; METHOD §7.4).
//!
//! The state of a rank is its owned particles' positions and values. Every Runge–Kutta stage
//! builds the Laplacian on the stage positions by [`stencils`](super::stencils) (ghosts found
//! anew at every stage: the particles move) and applies it with the ghosts' values refreshed; the
//! velocities `Re u` are the rank's own. The step is the smallest over the ranks of the
//! advection limit `c_a h_p / |v_p|` and the diffusion limit `c_d β / ρ` (`ρ` the largest
//! Gershgorin bound of any rank's rows), so every rank takes the same step. Without
//! self-organization a run is one process's bitwise (the stencils are, and the rest is per
//! particle). After a step the particles that crossed a face migrate; self-organization
//! ([`DistReorganizer`]: [`organize`](super::organize) for a [`SelfOrganizer`]) runs every `k`
//! steps or when more than a fraction of all particles needed a widened support, as in one process;
//! after it, when the most loaded rank owns more than [`DistEvolved::rebalance_above`] times the
//! mean (insertion and removal follow the field, not the boxes), the decomposition is re-balanced
//! ([`rebalance`](super::rebalance): a new bisection on the owned positions, every particle with
//! its value moved to its new owner). The stencils do not depend on the decomposition, so a
//! re-balancing changes no number of the next steps.

use std::cell::Cell;
use std::time::Instant;

use nalgebra::Const;

use super::Pack;
use super::comm::Comm;
use super::decomposition::Decomposition;
use super::local::{LocalSet, migrate};
use crate::dcpse::Derivative;
use crate::error::{Error, Result, check_len};
use crate::evolve::models::gershgorin;
use crate::evolve::{Burgers, EvolveOptions, EvolveTimings, NoReorganization, RungeKutta};
use crate::kernel::Window;
use crate::metric::Kernel;
use crate::monitor::Monitor;
use crate::observe::{Event, Observer, StepInfo, StepLimit};
use crate::optim::Minimizer;
use crate::organize::{PairPotential, SelfOrganizer};
use crate::space::{Real, SpaceDim};

/// Produces a new distributed set for the current one (the field carried over): the ranks'
/// counterpart of [`Reorganizer`](crate::evolve::Reorganizer).
pub trait DistReorganizer<C: Comm, const D: usize, M> {
    /// Whether this reorganizer does anything.
    fn enabled(&self) -> bool {
        true
    }
    /// The new owned particles and their values of `u`, from the owned particles `set` (no
    /// ghosts) of the decomposition `dec` and their values `u`, with the decomposition they live
    /// in (`dec`, or a new one where the reorganizer re-balanced).
    fn reorganize(
        &mut self,
        comm: &C,
        dec: &Decomposition<D>,
        set: &LocalSet<D, M>,
        u: &[Real],
    ) -> Result<(Decomposition<D>, LocalSet<D, M>, Vec<Real>)>;
}

impl<C: Comm, const D: usize, M: Kernel<D> + Pack> DistReorganizer<C, D, M> for NoReorganization
where
    Const<D>: SpaceDim<D>,
{
    fn enabled(&self) -> bool {
        false
    }
    fn reorganize(
        &mut self,
        _: &C,
        dec: &Decomposition<D>,
        set: &LocalSet<D, M>,
        u: &[Real],
    ) -> Result<(Decomposition<D>, LocalSet<D, M>, Vec<Real>)> {
        Ok((dec.clone(), set.clone(), u.to_vec()))
    }
}

impl<C: Comm, const D: usize, Mon, Min, P, W> DistReorganizer<C, D, Mon::Metric> for SelfOrganizer<D, Mon, Min, P, W>
where
    Const<D>: SpaceDim<D>,
    Mon: Monitor<D>,
    Mon::Metric: Pack,
    Min: Minimizer,
    P: PairPotential,
    W: Window,
{
    fn reorganize(
        &mut self,
        comm: &C,
        dec: &Decomposition<D>,
        set: &LocalSet<D, Mon::Metric>,
        u: &[Real],
    ) -> Result<(Decomposition<D>, LocalSet<D, Mon::Metric>, Vec<Real>)> {
        let r = super::organize(comm, self, dec, set, &[("u", u)], "u", &mut ())?;
        let local = r.local(comm.size())?;
        let u = r.organized.set.field("u")?.to_vec();
        Ok((r.decomposition, local, u))
    }
}

/// The imbalance a distributed run tolerates: after a self-organization the decomposition is
/// re-balanced when the most loaded rank owns more than this factor times the mean
/// ([`DistEvolved::rebalance_above`]'s default), and [`organize`](super::organize) re-cuts the
/// boxes by the demand when a rank's share of it exceeds this factor times the mean.
pub const REBALANCE_ABOVE: Real = 1.1;

/// Where a distributed run stands: the state [`burgers`] steps, and what it reports.
#[derive(Clone, Debug)]
pub struct DistEvolved<const D: usize, M> {
    /// The decomposition the owned particles live in (re-balanced after self-organizations).
    pub decomposition: Decomposition<D>,
    /// The owned particles (no ghosts).
    pub owned: LocalSet<D, M>,
    /// Their values of `u`, in their order.
    pub u: Vec<Real>,
    /// The time reached.
    pub t: Real,
    /// Steps taken.
    pub steps: usize,
    /// Steps since the last self-organization.
    pub since_reorganized: usize,
    /// Self-organizations run.
    pub reorganizations: usize,
    /// Re-balancings of the decomposition.
    pub rebalances: usize,
    /// Re-balance after a self-organization when the largest rank's share exceeds this factor
    /// times the mean ([`REBALANCE_ABOVE`]; `Real::INFINITY` never re-balances).
    pub rebalance_above: Real,
    /// `(t, N)` after every step, `N` over all ranks (from `(0, N₀)`).
    pub n_history: Vec<(Real, usize)>,
    /// This rank's time per phase (`rates`: the stages' stencils and their application;
    /// `reorganize`: self-organization and re-balancing).
    pub timings: EvolveTimings,
}

impl<const D: usize, M: Kernel<D> + Pack> DistEvolved<D, M>
where
    Const<D>: SpaceDim<D>,
{
    /// The state at `t = 0` of the owned particles `owned` (ghosts, if any, dropped; from
    /// [`migrate`] with `decomposition`) with values `u`. Fails on every rank on a length
    /// mismatch.
    pub fn start<C: Comm>(
        comm: &C,
        decomposition: Decomposition<D>,
        owned: &LocalSet<D, M>,
        u: &[Real],
    ) -> Result<Self> {
        comm.agree(check_len("values of u (one per owned particle)", owned.owned(), u.len()))?;
        let owned = comm.agree(LocalSet::owned_only(
            owned.owned_positions(),
            owned.owned_metrics(),
            owned.owned_ids(),
            comm.size(),
        ))?;
        let n = comm.sum(&[owned.owned() as u64])[0] as usize;
        Ok(DistEvolved {
            decomposition,
            owned,
            u: u.to_vec(),
            t: 0.0,
            steps: 0,
            since_reorganized: 0,
            reorganizations: 0,
            rebalances: 0,
            rebalance_above: REBALANCE_ABOVE,
            n_history: vec![(0.0, n)],
            timings: EvolveTimings::default(),
        })
    }

    /// Re-balances the decomposition ([`rebalance`](super::rebalance), every particle with its
    /// value moved to its new owner) when the most loaded rank owns more than
    /// [`rebalance_above`](Self::rebalance_above) times the mean; returns whether it did.
    /// [`burgers`] calls it after every self-organization; call it on a start whose particles
    /// do not follow the decomposition's balance (e.g. organized in boxes balanced on another set).
    pub fn balance<C: Comm>(&mut self, comm: &C) -> Result<bool> {
        let loads = comm.all_gather(&[self.owned.owned() as u64]);
        let most = loads.iter().map(|l| l[0]).max().unwrap_or(0) as Real;
        let mean = loads.iter().map(|l| l[0]).sum::<u64>() as Real / comm.size() as Real;
        if most <= self.rebalance_above * mean {
            return Ok(false);
        }
        let (dec, moved) = super::rebalance(comm, &self.owned, &[&self.u], self.decomposition.periodic())?;
        self.decomposition = dec;
        self.owned = moved.local;
        self.u = moved.fields.into_iter().next().unwrap_or_default();
        self.rebalances += 1;
        Ok(true)
    }

    /// Particles over all ranks (the last entry of the history).
    pub fn total(&self) -> usize {
        self.n_history.last().map_or(0, |h| h.1)
    }
}

/// Steps the Burgers equation `∂u/∂t + Re v·∇u = Δu` (`v = (u, …, u)`) from `state` (from
/// [`DistEvolved::start`], or a run to continue) until `t_end`, with the options of one process
/// (`options`: scheme, limits, the self-organization schedule) and `reorganizer`, as
/// [`Lagrangian::run`](crate::evolve::Lagrangian::run) does: `observer` sees every step (a
/// `Break` of any rank's stops every rank) and `snapshot` is called after every step on every
/// rank (its failure on one rank stops all). After a self-organization the decomposition is
/// re-balanced when it is out of balance by more than [`DistEvolved::rebalance_above`].
/// Fails, on every rank, as one process would (a collapsed step names the particle by its global
/// number).
#[allow(clippy::too_many_arguments)]
pub fn burgers<C, const D: usize, M, R, Obs>(
    comm: &C,
    mut state: DistEvolved<D, M>,
    model: &Burgers,
    options: &EvolveOptions<D>,
    t_end: Real,
    reorganizer: &mut R,
    observer: &mut Obs,
    mut snapshot: impl FnMut(&DistEvolved<D, M>, &StepInfo) -> Result<()>,
) -> Result<DistEvolved<D, M>>
where
    Const<D>: SpaceDim<D>,
    C: Comm,
    M: Kernel<D> + Pack,
    R: DistReorganizer<C, D, M>,
    Obs: Observer,
{
    let o = options;
    comm.agree(check_len("values of u (one per owned particle)", state.owned.owned(), state.u.len()).and_then(|_| {
        if !(o.cfl_diffusion > 0.0 && o.cfl_advection > 0.0 && o.min_dt >= 0.0) {
            return Err(Error::param("options", "need c_d > 0, c_a > 0 and min_dt ≥ 0"));
        }
        if o.reorganize_every == Some(0) {
            return Err(Error::param("reorganize_every", "must be at least 1 step"));
        }
        if !(t_end >= 0.0 && t_end.is_finite()) {
            return Err(Error::param("t_end", format!("must be finite and non-negative, got {t_end}")));
        }
        if state.rebalance_above.is_nan() || state.rebalance_above < 1.0 {
            return Err(Error::param("rebalance_above", format!("must be at least 1, got {}", state.rebalance_above)));
        }
        Ok(())
    }))?;
    let domain = o.domain;
    let total = |n: usize| comm.sum(&[n as u64])[0] as usize;
    let mut rk = RungeKutta::new(o.scheme);
    let mut taken = 0;
    while state.t < t_end {
        if taken >= o.max_steps {
            return Err(Error::param(
                "max_steps",
                format!("{taken} steps reached at t = {} before t_end = {t_end}", state.t),
            ));
        }
        let clock = Instant::now();
        let t = state.t;
        let cur = &state.owned;
        let n = cur.owned();
        let (ids, metrics) = (cur.owned_ids(), cur.owned_metrics());
        let mut y: Vec<Real> = cur.owned_positions().iter().flat_map(|p| p.iter().copied()).collect();
        y.extend_from_slice(&state.u);
        let dec = &state.decomposition;
        // Written by the stages, read between them.
        let widened = Cell::new(0usize);
        let stiffness = Cell::new(None::<Real>);
        let mut f = |_t: Real, y: &[Real], dy: &mut [Real]| -> Result<()> {
            let pos: Vec<[Real; D]> = (0..n).map(|p| domain.wrap(std::array::from_fn(|k| y[p * D + k]))).collect();
            let stage = comm.agree(LocalSet::owned_only(pos, metrics.clone(), ids.clone(), comm.size()))?;
            let (local, st) = super::stencils(comm, &model.dcpse, dec, &stage, &[Derivative::<D>::laplacian()])?;
            let us = &y[n * D..];
            let lap = super::apply(comm, &local, &st.stencils[0], us)?;
            let (vel, rates) = dy.split_at_mut(n * D);
            for (v, &up) in vel.chunks_mut(D).zip(us) {
                v.fill(model.re * up);
            }
            rates.copy_from_slice(&lap);
            widened.set(widened.get().max(total(st.diagnostics.widened.len())));
            if stiffness.get().is_none() {
                stiffness.set(Some(comm.max(&[gershgorin(&st.stencils[0])])[0]));
            }
            let bad = dy.iter().position(|v| !v.is_finite()).map(|i| {
                let (p, what) = if i < n * D { (i / D, "velocity") } else { (i - n * D, "rate of u") };
                Error::NonFinite { what: format!("{what} of particle {}", ids[p]), index: i, value: dy[i] }
            });
            comm.agree(bad.map_or(Ok(()), Err))
        };
        let k1 = rk.first_stage(&y, t, &mut f)?.to_vec();
        // The step: the smallest over the ranks (each rank's limit and the particle that sets it).
        let mut advection = Real::INFINITY;
        let mut who = None;
        for (p, m) in metrics.iter().enumerate() {
            let speed = (0..D).map(|k| k1[p * D + k].powi(2)).sum::<Real>().sqrt();
            if speed > 0.0 && o.cfl_advection * m.min_axis() / speed < advection {
                (advection, who) = (o.cfl_advection * m.min_axis() / speed, Some(ids[p]));
            }
        }
        let stiff = stiffness.get().unwrap_or(0.0);
        let diffusion = if stiff > 0.0 { o.cfl_diffusion * o.scheme.real_stability() / stiff } else { Real::INFINITY };
        let advection_all = comm.min(&[advection])[0];
        let (dt_all, mut limit) = if diffusion < advection_all {
            (diffusion, StepLimit::Diffusion)
        } else {
            (advection_all, StepLimit::Advection)
        };
        if dt_all < o.min_dt {
            // The particle that set it: the lowest global number among the ranks whose limit it
            // is (for the diffusion limit, the owned particle with the shortest axis).
            let mine = match limit {
                StepLimit::Advection => who.filter(|_| advection == advection_all),
                _ => {
                    metrics.iter().zip(&ids).min_by(|a, b| a.0.min_axis().total_cmp(&b.0.min_axis())).map(|(_, &id)| id)
                }
            }
            .unwrap_or(u64::MAX);
            let particle = comm.all_gather(&[mine]).iter().map(|v| v[0]).min().unwrap_or(u64::MAX) as usize;
            return Err(Error::StepCollapsed { step: state.steps + 1, t, dt: dt_all, min_dt: o.min_dt, particle });
        }
        let end = t + dt_all >= t_end;
        let dt = if end { t_end - t } else { dt_all };
        if end {
            limit = StepLimit::EndTime;
        }
        rk.step(&mut y, t, dt, &mut f)?;
        let pos: Vec<[Real; D]> = (0..n).map(|p| domain.confine(std::array::from_fn(|k| y[p * D + k]))).collect();
        let moved = migrate(comm, dec, &pos, &metrics, &ids, &[&y[n * D..]])?;
        state.owned = moved.local;
        state.u = moved.fields.into_iter().next().unwrap_or_default();
        state.t = if end { t_end } else { t + dt };
        state.steps += 1;
        state.since_reorganized += 1;
        taken += 1;
        state.timings.rates += clock.elapsed().as_secs_f64();
        let n_all = total(state.owned.owned());
        let due = reorganizer.enabled()
            && (o.reorganize_every.is_some_and(|k| state.since_reorganized >= k)
                || o.reorganize_when_widened.is_some_and(|f| widened.get() as Real > f * n_all as Real));
        if due {
            let clock = Instant::now();
            (state.decomposition, state.owned, state.u) =
                reorganizer.reorganize(comm, &state.decomposition, &state.owned, &state.u)?;
            state.since_reorganized = 0;
            state.reorganizations += 1;
            state.balance(comm)?;
            state.timings.reorganize += clock.elapsed().as_secs_f64();
        }
        let n_now = total(state.owned.owned());
        state.n_history.push((state.t, n_now));
        state.timings.total += clock.elapsed().as_secs_f64();
        let info = StepInfo { step: state.steps, t: state.t, dt, limit, n: n_now, reorganized: due };
        comm.agree(snapshot(&state, &info))?;
        let stop = observer.observe(&Event::Step(info)).is_break();
        if comm.sum(&[stop as u64])[0] > 0 {
            break;
        }
    }
    Ok(state)
}
