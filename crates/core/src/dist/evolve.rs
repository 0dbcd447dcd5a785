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
//! steps or when more than a fraction of all particles needed a widened support, as in one process.

use std::cell::Cell;

use nalgebra::Const;

use super::Pack;
use super::comm::Comm;
use super::decomposition::Decomposition;
use super::local::{LocalSet, migrate};
use crate::dcpse::Derivative;
use crate::error::{Error, Result, check_len};
use crate::evolve::models::gershgorin;
use crate::evolve::{Burgers, EvolveOptions, NoReorganization, RungeKutta};
use crate::kernel::Window;
use crate::metric::Kernel;
use crate::monitor::Monitor;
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
    /// ghosts) and their values `u`.
    fn reorganize(
        &mut self,
        comm: &C,
        dec: &Decomposition<D>,
        set: &LocalSet<D, M>,
        u: &[Real],
    ) -> Result<(LocalSet<D, M>, Vec<Real>)>;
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
        _: &Decomposition<D>,
        set: &LocalSet<D, M>,
        u: &[Real],
    ) -> Result<(LocalSet<D, M>, Vec<Real>)> {
        Ok((set.clone(), u.to_vec()))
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
    ) -> Result<(LocalSet<D, Mon::Metric>, Vec<Real>)> {
        let r = super::organize(comm, self, dec, set, &[("u", u)], "u", &mut ())?;
        let local = r.local(comm.size())?;
        let u = r.organized.set.field("u")?.to_vec();
        Ok((local, u))
    }
}

/// Where a distributed run stands.
#[derive(Clone, Debug)]
pub struct DistEvolved<const D: usize, M> {
    /// The owned particles (no ghosts).
    pub owned: LocalSet<D, M>,
    /// Their values of `u`, in their order.
    pub u: Vec<Real>,
    /// The time reached.
    pub t: Real,
    /// Steps taken.
    pub steps: usize,
    /// Self-organizations run.
    pub reorganizations: usize,
    /// `(t, N)` after every step, `N` over all ranks (from `(0, N₀)`).
    pub n_history: Vec<(Real, usize)>,
}

/// Steps the Burgers equation `∂u/∂t + Re v·∇u = Δu` (`v = (u, …, u)`) on the owned particles
/// `start` (no ghosts; from [`migrate`] with `dec`) with values `u` until `t_end`, with the options
/// of one process (`options`: scheme, limits, the self-organization schedule) and `reorganizer`.
/// Fails, on every rank, as one process would (a collapsed step names the particle by its global
/// number).
pub fn burgers<C: Comm, const D: usize, M: Kernel<D> + Pack, R: DistReorganizer<C, D, M>>(
    comm: &C,
    dec: &Decomposition<D>,
    start: &LocalSet<D, M>,
    u: &[Real],
    model: &Burgers,
    options: &EvolveOptions<D>,
    t_end: Real,
    reorganizer: &mut R,
) -> Result<DistEvolved<D, M>>
where
    Const<D>: SpaceDim<D>,
{
    let o = options;
    comm.agree(check_len("values of u (one per owned particle)", start.owned(), u.len()).and_then(|_| {
        if !(o.cfl_diffusion > 0.0 && o.cfl_advection > 0.0 && o.min_dt >= 0.0) {
            return Err(Error::param("options", "need c_d > 0, c_a > 0 and min_dt ≥ 0"));
        }
        if o.reorganize_every == Some(0) {
            return Err(Error::param("reorganize_every", "must be at least 1 step"));
        }
        if !(t_end >= 0.0 && t_end.is_finite()) {
            return Err(Error::param("t_end", format!("must be finite and non-negative, got {t_end}")));
        }
        Ok(())
    }))?;
    let domain = o.domain;
    let total = |n: usize| comm.sum(&[n as u64])[0] as usize;
    let mut cur = comm.agree(LocalSet::owned_only(
        start.owned_positions(),
        start.owned_metrics(),
        start.owned_ids(),
        comm.size(),
    ))?;
    let mut u = u.to_vec();
    let mut rk = RungeKutta::new(o.scheme);
    let (mut t, mut steps, mut since, mut reorganizations) = (0.0, 0, 0, 0);
    let mut n_history = vec![(0.0, total(cur.owned()))];
    while t < t_end {
        if steps >= o.max_steps {
            return Err(Error::param("max_steps", format!("{steps} steps reached at t = {t} before t_end = {t_end}")));
        }
        let n = cur.owned();
        let (ids, metrics) = (cur.owned_ids(), cur.owned_metrics());
        let mut y: Vec<Real> = cur.owned_positions().iter().flat_map(|p| p.iter().copied()).collect();
        y.extend_from_slice(&u);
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
        let mut dt = Real::INFINITY;
        let mut who = None;
        for (p, m) in metrics.iter().enumerate() {
            let speed = (0..D).map(|k| k1[p * D + k].powi(2)).sum::<Real>().sqrt();
            if speed > 0.0 && o.cfl_advection * m.min_axis() / speed < dt {
                (dt, who) = (o.cfl_advection * m.min_axis() / speed, Some(ids[p]));
            }
        }
        let stiff = stiffness.get().unwrap_or(0.0);
        if stiff > 0.0 {
            dt = dt.min(o.cfl_diffusion * o.scheme.real_stability() / stiff);
        }
        let dt_all = comm.min(&[dt])[0];
        if dt_all < o.min_dt {
            // The particle that set it: the lowest global number among the ranks whose limit it is.
            let mine = who.filter(|_| dt == dt_all).unwrap_or(u64::MAX);
            let particle = comm.all_gather(&[mine]).iter().map(|v| v[0]).min().unwrap_or(u64::MAX) as usize;
            return Err(Error::StepCollapsed { step: steps + 1, t, dt: dt_all, min_dt: o.min_dt, particle });
        }
        let end = t + dt_all >= t_end;
        let dt = if end { t_end - t } else { dt_all };
        rk.step(&mut y, t, dt, &mut f)?;
        let pos: Vec<[Real; D]> = (0..n).map(|p| domain.confine(std::array::from_fn(|k| y[p * D + k]))).collect();
        let moved = migrate(comm, dec, &pos, &metrics, &ids, &[&y[n * D..]])?;
        cur = moved.local;
        u = moved.fields.into_iter().next().unwrap_or_default();
        t = if end { t_end } else { t + dt };
        steps += 1;
        since += 1;
        let n_all = total(cur.owned());
        let due = reorganizer.enabled()
            && (o.reorganize_every.is_some_and(|k| since >= k)
                || o.reorganize_when_widened.is_some_and(|f| widened.get() as Real > f * n_all as Real));
        if due {
            (cur, u) = reorganizer.reorganize(comm, dec, &cur, &u)?;
            since = 0;
            reorganizations += 1;
        }
        n_history.push((t, total(cur.owned())));
    }
    Ok(DistEvolved { owned: cur, u, t, steps, reorganizations, n_history })
}
