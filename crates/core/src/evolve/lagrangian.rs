//! Lagrangian time stepping of a particle set carrying fields (METHOD §7.4; paper Eqs. 3–4).
//!
//! A [`LagrangianModel`] gives, at the current positions, the particle velocities `dx_p/dt = v_p`
//! and the rates `du_p/dt` of its fields, from DC-PSE operators built on the current particles.
//! The state `y = (x_1 … x_N, u_1 … u_N, …)` is advanced by an explicit Runge–Kutta scheme
//! ([`Scheme`]); every stage rebuilds the operators at the stage positions (the metrics travel
//! with their particles and are frozen within a step), so the scheme keeps its design order.
//!
//! **Time step.** `Δt = min(c_d β / ρ, c_a min_p h_p / |v_p|)`, shortened to land on the end
//! time, with `h_p` the shortest axis of particle `p`'s metric, `β` the scheme's real stability
//! interval ([`Scheme::real_stability`]) and `ρ` the model's bound of the spectral radius of its
//! diffusion operator at the current particles ([`RateInfo::stiffness`]; for `κΔ` the
//! Gershgorin bound of the DC-PSE Laplacian, which scales as `κ / h_min²`). The bound is taken
//! from the stencils themselves rather than from `h_min²` because the flow distorts the
//! particles: measured on the Burgers case from a 64² lattice, `ρ h²` grows from 2.5 on the
//! lattice to 125 where the front has compressed the particles, and a step `0.1 h²/κ` that is
//! 10× inside the lattice's limit tripled the error. The advection limit keeps a particle from
//! moving more than `c_a` of its shortest axis per step, so neighbourhoods change little within a
//! step. A step below [`EvolveOptions::min_dt`] stops the run with [`Error::StepCollapsed`]
//! naming the particle that set it, instead of running forever.
//!
//! **Domain.** Periodic axes wrap positions after every step (and at every stage, before the
//! neighbour search); wall axes project particles back into the box.
//!
//! **Self-organization** (Algorithm 1) runs through a [`Reorganizer`] every `k` steps
//! ([`EvolveOptions::reorganize_every`]) and whenever the operators had to widen the support of
//! more than a fraction of the particles ([`EvolveOptions::reorganize_when_widened`]), a
//! measure of how far the flow has distorted the particle distribution. Every field is
//! interpolated onto the new particles by DC-PSE interpolation.

use std::cell::Cell;
use std::time::Instant;

use nalgebra::Const;

use super::rk::{RungeKutta, Scheme};
use crate::error::{Error, Result, check_len};
use crate::kernel::Window;
use crate::metric::{Kernel, Tensor};
use crate::monitor::Monitor;
use crate::neighbors::PeriodicBox;
use crate::observe::{Event, Observer, StepInfo, StepLimit};
use crate::optim::Minimizer;
use crate::organize::{PairPotential, SelfOrganizer, ToleranceOrganizer};
use crate::particles::ParticleSet;
use crate::space::{Real, SpaceDim};

/// What one evaluation of a model's rates reports (a measure of the particle distribution's
/// health).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RateInfo {
    /// The smallest stencil support used.
    pub min_support: usize,
    /// Particles whose support had to be widened to build their stencils.
    pub widened: usize,
    /// An upper bound of the spectral radius of the rates' Jacobian with respect to the fields
    /// (for a diffusion `κ L`: the Gershgorin bound `κ max_p (|L_pp| + Σ_q |L_pq|)`; 0 if none).
    pub stiffness: Real,
}

/// A model `dx_p/dt = v_p`, `du_p/dt = F_p(u)` on particles.
pub trait LagrangianModel<const D: usize>
where
    Const<D>: SpaceDim<D>,
{
    /// The evolved fields, in the order of [`LagrangianModel::rates`]; the particle set must carry
    /// them (other fields travel with the particles unchanged).
    fn fields(&self) -> Vec<String>;
    /// Velocities (`velocity[p * D + k]`) and rates (`rates[f * N + p]` for field `f`) at the
    /// particles of `set` (positions and metrics of the stage), given the evolved fields' values.
    fn rates<M: Kernel<D>>(
        &mut self,
        set: &ParticleSet<D, M>,
        fields: &[&[Real]],
        periodic: Option<&PeriodicBox<D>>,
        velocity: &mut [Real],
        rates: &mut [Real],
    ) -> Result<RateInfo>;
}

/// Produces a new particle set for the current one (every field carried over).
pub trait Reorganizer<const D: usize, M> {
    /// Whether this reorganizer does anything (a run without one never calls it).
    fn enabled(&self) -> bool {
        true
    }
    /// A new set adapted to the field `field` of `set`.
    fn reorganize(&mut self, set: &ParticleSet<D, M>, field: &str) -> Result<ParticleSet<D, M>>;
}

/// No self-organization: the particles only move with the flow.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoReorganization;

impl<const D: usize, M: Kernel<D>> Reorganizer<D, M> for NoReorganization
where
    Const<D>: SpaceDim<D>,
{
    fn enabled(&self) -> bool {
        false
    }
    fn reorganize(&mut self, set: &ParticleSet<D, M>, _: &str) -> Result<ParticleSet<D, M>> {
        Ok(set.clone())
    }
}

impl<const D: usize, Mon: Monitor<D>, Min: Minimizer, P: PairPotential, W: Window> Reorganizer<D, Mon::Metric>
    for SelfOrganizer<D, Mon, Min, P, W>
where
    Const<D>: SpaceDim<D>,
{
    fn reorganize(&mut self, set: &ParticleSet<D, Mon::Metric>, field: &str) -> Result<ParticleSet<D, Mon::Metric>> {
        Ok(self.run(set, field, &mut ())?.set)
    }
}

impl<const D: usize, Min: Minimizer + Clone> Reorganizer<D, Tensor<D>> for ToleranceOrganizer<D, Min>
where
    Const<D>: SpaceDim<D>,
{
    fn reorganize(&mut self, set: &ParticleSet<D, Tensor<D>>, field: &str) -> Result<ParticleSet<D, Tensor<D>>> {
        Ok(self.organize(set, field, |_| Ok(()))?.organized.set)
    }
}

/// Parameters of a Lagrangian run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EvolveOptions<const D: usize> {
    /// The box (periodic or walled per axis).
    pub domain: PeriodicBox<D>,
    /// The Runge–Kutta scheme.
    pub scheme: Scheme,
    /// `c_d` of the diffusion limit `Δt ≤ c_d β / ρ` (a fraction of the stability interval).
    pub cfl_diffusion: Real,
    /// `c_a` of the advection limit `Δt ≤ c_a h_p / |v_p|`.
    pub cfl_advection: Real,
    /// A step below this stops the run with [`Error::StepCollapsed`].
    pub min_dt: Real,
    /// Most steps per call of [`Lagrangian::run`].
    pub max_steps: usize,
    /// Self-organize every this many steps (`None`: only when distorted).
    pub reorganize_every: Option<usize>,
    /// Self-organize when more than this fraction of the particles needed a widened support.
    pub reorganize_when_widened: Option<Real>,
}

impl<const D: usize> EvolveOptions<D> {
    /// RK4, `c_d = 0.5`, `c_a = 0.25`, `min_dt = 1e-12`, at most 10⁶ steps, self-organization
    /// every 5 steps or when more than 5 % of the particles needed widening.
    pub fn new(domain: PeriodicBox<D>) -> Self {
        EvolveOptions {
            domain,
            scheme: Scheme::Rk4,
            cfl_diffusion: 0.5,
            cfl_advection: 0.25,
            min_dt: 1e-12,
            max_steps: 1_000_000,
            reorganize_every: Some(5),
            reorganize_when_widened: Some(0.05),
        }
    }
}

/// Seconds per phase of a run.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EvolveTimings {
    /// Model rates (neighbour lists, stencils, their application) over all stages.
    pub rates: Real,
    /// Self-organization.
    pub reorganize: Real,
    /// Everything.
    pub total: Real,
}

/// A Lagrangian simulation: a particle set, a model, a reorganizer, and the clock.
pub struct Lagrangian<const D: usize, M, Model, Reorg> {
    set: ParticleSet<D, M>,
    model: Model,
    reorganizer: Reorg,
    options: EvolveOptions<D>,
    rk: RungeKutta,
    t: Real,
    steps: usize,
    since_reorganized: usize,
    last_widened: usize,
    timings: EvolveTimings,
    n_history: Vec<(Real, usize)>,
    reorganizations: usize,
}

impl<const D: usize, M: Kernel<D>, Model: LagrangianModel<D>, Reorg: Reorganizer<D, M>> Lagrangian<D, M, Model, Reorg>
where
    Const<D>: SpaceDim<D>,
{
    /// A simulation starting at `t = 0`. Fails if `set` lacks a field of the model, lies outside
    /// the box, or the options are out of range.
    pub fn new(set: ParticleSet<D, M>, model: Model, reorganizer: Reorg, options: EvolveOptions<D>) -> Result<Self> {
        for f in model.fields() {
            set.field(&f)?;
        }
        let o = &options;
        if !(o.cfl_diffusion > 0.0 && o.cfl_advection > 0.0 && o.min_dt >= 0.0) {
            return Err(Error::param("options", "need c_d > 0, c_a > 0 and min_dt ≥ 0"));
        }
        if o.reorganize_every == Some(0) {
            return Err(Error::param("reorganize_every", "must be at least 1 step"));
        }
        let (lo, hi) = (o.domain.lo(), o.domain.hi());
        for (i, p) in set.positions().iter().enumerate() {
            if (0..D).any(|k| !(p[k] >= lo[k] && p[k] <= hi[k])) {
                return Err(Error::param("particles", format!("particle {i} at {p:?} is outside the box")));
            }
        }
        let n = set.len();
        Ok(Lagrangian {
            set,
            model,
            reorganizer,
            options,
            rk: RungeKutta::new(options.scheme),
            t: 0.0,
            steps: 0,
            since_reorganized: 0,
            last_widened: 0,
            timings: EvolveTimings::default(),
            n_history: vec![(0.0, n)],
            reorganizations: 0,
        })
    }

    /// The current particles and fields.
    pub fn set(&self) -> &ParticleSet<D, M> {
        &self.set
    }
    /// The current time.
    pub fn t(&self) -> Real {
        self.t
    }
    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.steps
    }
    /// Self-organizations done.
    pub fn reorganizations(&self) -> usize {
        self.reorganizations
    }
    /// Time per phase so far.
    pub fn timings(&self) -> EvolveTimings {
        self.timings
    }
    /// `(t, N)` at the start and after every step.
    pub fn n_history(&self) -> &[(Real, usize)] {
        &self.n_history
    }
    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }
    /// Ends the run, returning the particles.
    pub fn into_set(self) -> ParticleSet<D, M> {
        self.set
    }

    /// Self-organizes now (whatever the schedule).
    pub fn reorganize(&mut self) -> Result<()> {
        let t = Instant::now();
        let field = self.model.fields().into_iter().next().ok_or_else(|| Error::param("model", "has no field"))?;
        self.set = self.reorganizer.reorganize(&self.set, &field)?;
        self.since_reorganized = 0;
        self.reorganizations += 1;
        self.timings.reorganize += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// One time step, not past `t_end`; then self-organization if it is due.
    pub fn step(&mut self, t_end: Real) -> Result<StepInfo> {
        let t_total = Instant::now();
        if !(t_end > self.t) {
            return Err(Error::param("t_end", format!("must exceed the current time {}, got {t_end}", self.t)));
        }
        let names = self.model.fields();
        let n = self.set.len();
        let nf = names.len();
        let mut y: Vec<Real> = Vec::with_capacity(n * (D + nf));
        y.extend(self.set.positions().iter().flat_map(|p| p.iter().copied()));
        for f in &names {
            y.extend_from_slice(self.set.field(f)?);
        }
        let domain = self.options.domain;
        let periodic = domain.periodic().iter().any(|&p| p).then_some(domain);
        let metrics = self.set.metrics();
        // One stage set, built once: the stages only move its particles (the metrics travel with
        // them and are frozen within the step).
        let mut stage = ParticleSet::new(self.set.positions().to_vec(), metrics.to_vec())?;
        let model = &mut self.model;
        // Written by the stages, read between them.
        let widened_max = Cell::new(0usize);
        let stiffness = Cell::new(None::<Real>);
        let rate_seconds = Cell::new(0.0);
        let mut f = |_t: Real, y: &[Real], dy: &mut [Real]| -> Result<()> {
            let clock = Instant::now();
            let pos: Vec<[Real; D]> = (0..n).map(|p| domain.wrap(std::array::from_fn(|k| y[p * D + k]))).collect();
            stage.set_positions(pos)?;
            let fields: Vec<&[Real]> = (0..nf).map(|i| &y[n * D + i * n..n * D + (i + 1) * n]).collect();
            let (vel, rates) = dy.split_at_mut(n * D);
            let info = model.rates(&stage, &fields, periodic.as_ref(), vel, rates)?;
            widened_max.set(widened_max.get().max(info.widened));
            if stiffness.get().is_none() {
                stiffness.set(Some(info.stiffness));
            }
            if let Some(i) = dy.iter().position(|v| !v.is_finite()) {
                return Err(Error::NonFinite { what: "rate (particle × component)".into(), index: i, value: dy[i] });
            }
            rate_seconds.set(rate_seconds.get() + clock.elapsed().as_secs_f64());
            Ok(())
        };
        // The first stage gives the velocities that set the advection limit.
        let k1 = self.rk.first_stage(&y, self.t, &mut f)?;
        let mut dt = Real::INFINITY;
        let mut limit = StepLimit::EndTime;
        let mut who = 0;
        for (p, m) in metrics.iter().enumerate() {
            let h = m.min_axis();
            let speed = (0..D).map(|k| k1[p * D + k].powi(2)).sum::<Real>().sqrt();
            if speed > 0.0 {
                let a = self.options.cfl_advection * h / speed;
                if a < dt {
                    (dt, limit, who) = (a, StepLimit::Advection, p);
                }
            }
        }
        let stiff = stiffness.get().unwrap_or(0.0);
        if stiff > 0.0 {
            let d = self.options.cfl_diffusion * self.options.scheme.real_stability() / stiff;
            if d < dt {
                (dt, limit) = (d, StepLimit::Diffusion);
                who = metrics
                    .iter()
                    .enumerate()
                    .fold((0, Real::INFINITY), |a, (p, m)| if m.min_axis() < a.1 { (p, m.min_axis()) } else { a })
                    .0;
            }
        }
        if dt < self.options.min_dt {
            return Err(Error::StepCollapsed {
                step: self.steps + 1,
                t: self.t,
                dt,
                min_dt: self.options.min_dt,
                particle: who,
            });
        }
        if self.t + dt >= t_end {
            dt = t_end - self.t;
            limit = StepLimit::EndTime;
        }
        self.rk.step(&mut y, self.t, dt, &mut f)?;
        // Positions back into the box; fields checked before anything is replaced.
        let pos: Vec<[Real; D]> = (0..n).map(|p| domain.confine(std::array::from_fn(|k| y[p * D + k]))).collect();
        let mut next = self.set.clone();
        next.set_positions(pos)?;
        for (i, name) in names.iter().enumerate() {
            next.set_field(name, y[n * D + i * n..n * D + (i + 1) * n].to_vec())?;
        }
        self.set = next;
        self.timings.rates += rate_seconds.get();
        let widened_max = widened_max.get();
        self.t = if limit == StepLimit::EndTime { t_end } else { self.t + dt };
        self.steps += 1;
        self.since_reorganized += 1;
        self.last_widened = widened_max;
        let due = self.reorganizer.enabled()
            && (self.options.reorganize_every.is_some_and(|k| self.since_reorganized >= k)
                || self.options.reorganize_when_widened.is_some_and(|f| widened_max as Real > f * n as Real));
        if due {
            self.reorganize()?;
        }
        self.n_history.push((self.t, self.set.len()));
        self.timings.total += t_total.elapsed().as_secs_f64();
        Ok(StepInfo { step: self.steps, t: self.t, dt, limit, n: self.set.len(), reorganized: due })
    }

    /// Steps until `t_end` (at most [`EvolveOptions::max_steps`] steps), reporting every step to
    /// `observer` (which may stop the run early) and calling `snapshot` after every step.
    pub fn run<Obs: Observer>(
        &mut self,
        t_end: Real,
        observer: &mut Obs,
        mut snapshot: impl FnMut(&Self, &StepInfo) -> Result<()>,
    ) -> Result<()> {
        let mut taken = 0;
        while self.t < t_end {
            if taken >= self.options.max_steps {
                return Err(Error::param(
                    "max_steps",
                    format!("{} steps reached at t = {} before t_end = {t_end}", taken, self.t),
                ));
            }
            let info = self.step(t_end)?;
            taken += 1;
            snapshot(self, &info)?;
            if observer.observe(&Event::Step(info)).is_break() {
                break;
            }
        }
        Ok(())
    }
}

/// Checks the output lengths a model must fill.
pub(crate) fn check_rate_lengths<const D: usize>(n: usize, nf: usize, velocity: &[Real], rates: &[Real]) -> Result<()> {
    check_len("velocity", n * D, velocity.len())?;
    check_len("rates", n * nf, rates.len())
}
