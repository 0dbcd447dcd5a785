//! The self-organizer: Algorithm 1 of the paper (METHOD §6.4) with the choices of §6.5.
//!
//! From a particle set carrying a field `u` (the *old* set):
//! 1. `∇u` (and the Hessian, if the monitor asks) by DC-PSE of order `r` on the old set;
//! 2. the monitor gives the target resolution `D` of every old particle;
//! 3. the new set starts as a copy of the old one with metrics `D`; then, per outer iteration:
//!    remove close pairs, insert around particles short of neighbours, rebuild lists,
//!    interpolate `D` from the old set ([`TargetMetric`]: Gaussian-weighted average of the
//!    metrics `D⁻ᵀD⁻¹` in the old particles' own windows, which stays SPD; the fill start places
//!    its particles in the same function), and take `steps_per_outer` minimizer steps on the pair
//!    energy with the metrics frozen (after an iteration without insertion or removal, twice the
//!    steps of the one before, up to `max_steps_per_outer`, while no particle has moved half
//!    the lists' skin);
//! 4. stop when at least `min_steps` descent steps are done, an iteration inserts and removes
//!    nothing and the energy per pair in the reference space changed by less than
//!    `energy_tolerance` per `steps_per_outer` steps (that check is the last entry
//!    of the history, with no insertion and no removal); or when insertions and removals cycle
//!    (the count stays within 0.2 % over 10 churning iterations, removals undo at least half of
//!    what is inserted, and the churn of their last five is more than half that of their first
//!    five: a guard; a trickle of insertions alone is the set still filling); or at `max_outer`; the
//!    reason is reported; a last removal pass then guarantees that no two particles are closer
//!    than the removal bound, and up to 8 insertion passes (into holes that pass the removal
//!    test, without moving anything) serve the particles still short of their neighbour count;
//!    what remains is reported ([`Organized::short`]). With the volume pair weight, the metric
//!    interpolated in the old particles' own ellipses, `N_abs = 6` and insertion that climbs into
//!    the holes it samples near, every run of the 2D ridge sweep (iso, gradient-aligned, Hessian;
//!    Dmax 0.25 to 0.014) ends `Converged` with none short, from the lattice and from the fill;
//!    see the README (*Stopping*) for the table;
//! 5. interpolate every field from the old set to the new by DC-PSE interpolation of order `r`
//!    (METHOD §4.4), widening thin ellipses until they hold `3m` old particles.
//!
//! Particles stay in the box: steps are projected onto it (walls) or wrapped (periodic axes);
//! insertion reflects at walls. At walls the neighbour requirement is reduced to the part of the
//! neighbourhood inside the box (see [`adapt`](super::adapt)).

use std::sync::Arc;
use std::time::Instant;

use nalgebra::Const;

use super::potential::{Morse, PairPotential, PairWeight, Walls};
use super::stages;
use super::target::TargetMetric;
use crate::dcpse::{DcPse, Derivative, Support, SupportFallback};
use crate::error::{Error, Result};
use crate::kernel::{DEFAULT_CUTOFF, Gaussian, Profile, Window};
use crate::metric::Kernel;
use crate::monitor::Monitor;
use crate::neighbors::{NeighborList, PeriodicBox};
use crate::observe::{Event, Observer, OuterInfo};
use crate::optim::Minimizer;
use crate::particles::ParticleSet;
use crate::space::{Matrix, Real, SpaceDim};

/// Parameters of self-organization.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrganizeOptions<const D: usize> {
    /// The box: walls, or periodic along chosen axes.
    pub domain: PeriodicBox<D>,
    /// Neighbourhood radius in units of the target spacing, `r*`.
    pub r_star: Real,
    /// The pair potential's cut-off `s_c` in units of the target spacing (`1 < s_c ≤ r*`): `r*`
    /// in 2D (METHOD §6.1), 1.75 in 3D, where the potential's close-packed lattice has unit
    /// spacing. With `s_c = 2` the attractive tail reaches the third shell of an FCC lattice and
    /// its equilibrium spacing is 0.85 (0.97 for the hexagonal lattice in 2D), far denser than
    /// `N* = 25` asks: a set at the fill's spacing is under tension and condenses, voids open at
    /// random and insertion refills them for a hundred outer iterations (measured on the 3D
    /// column, isotropic: 130 outer iterations at Dmax 0.35, 150 at 0.25 from a fill 5 % denser;
    /// see the README, *Stopping*).
    pub potential_cutoff: Real,
    /// Neighbours every interior particle needs, `N*`.
    pub n_star: usize,
    /// Neighbours every particle needs, even in a corner, `N_abs` (at walls the need is
    /// `max(⌈N* f⌉, N_abs)`, `f` the part of the neighbourhood inside the box).
    pub n_abs: usize,
    /// Order of the DC-PSE gradient (and Hessian) the monitor reads.
    pub order: usize,
    /// Order of the DC-PSE interpolation that carries the fields from the old particles to the
    /// new (exact for polynomials of degree `interpolation_order − 1`). Order 2 suffices for
    /// smooth fields; a field with fronts a few spacings wide needs 3 or 4 (measured on the Burgers
    /// case at Dmin = 0.02: the max error after six transfers fell from 16 % at order 2 to 0.40 % at
    /// order 3 and 0.33 % at order 4).
    pub interpolation_order: usize,
    /// Most outer iterations.
    pub max_outer: usize,
    /// Minimizer steps per outer iteration.
    pub steps_per_outer: usize,
    /// Most minimizer steps of an outer iteration that follows one without insertion or
    /// removal: each such quiet iteration doubles the steps of the next, up to this bound, and
    /// any insertion or removal returns to `steps_per_outer`. The energy test is taken per step
    /// (the change over `k` steps against `energy_tolerance · k / steps_per_outer`), so a longer
    /// iteration converges no sooner than the same steps split up, and only the rebuilding of
    /// lists and metrics between them is saved. Set it to `steps_per_outer` for the paper's fixed
    /// schedule.
    pub max_steps_per_outer: usize,
    /// Descent steps before convergence may be declared.
    pub min_steps: usize,
    /// Relative change per outer iteration (of `steps_per_outer` steps) of the energy per pair in
    /// the reference space ([`PairEnergy::reference_energy`](super::PairEnergy::reference_energy)) below which the energy counts as
    /// converged.
    pub energy_tolerance: Real,
    /// The largest particle count the run may reach ([`ParticleLimit`]): a monitor whose demand
    /// exceeds it is refused before anything is inserted, and a run that grows past it stops
    /// with [`Error::TooManyParticles`].
    pub max_particles: ParticleLimit,
    /// Seed of every random choice.
    pub seed: u64,
    /// Verlet skin of the pair lists, as a fraction of `r*`.
    pub skin: Real,
    /// Largest move of a particle per step, as a fraction of its shortest axis.
    pub max_move: Real,
    /// Where the new set starts.
    pub start: StartRule,
    /// How the pair energy weights a pair ([`PairWeight`]; `Volume` by default, the paper's
    /// `Directional` weight makes anisotropic runs cycle, see [`potential`](super::potential)).
    pub pair_weight: PairWeight,
    /// How the pair energy treats the box's walls ([`Walls`]): `Free` (the paper's) in 2D,
    /// `Mirror` in 3D. With free walls the potential's attractive tail pulls a free surface
    /// inwards, most at the edges of a 3D box (a quarter of the neighbours, all on one side): on
    /// the 3D column (isotropic, Dmax 0.12, from the fill) the edge particles drifted inwards,
    /// 1–13 particles were inserted into the emptied edges in every outer iteration, and the run
    /// stopped `Cycling` after 12 (converged after 51 when let run); with mirror walls all eight
    /// runs of the sweep (Dmax 0.35 … 0.12, iso and gradient-aligned) end `Converged` in at most
    /// 23, max errors 0–20 % lower. On the 2D ridge sweep mirror walls also lower the max errors
    /// (up to 20 %) but take longer (51.6 s against 42.3 s for the 18 runs, up to 35 outer
    /// iterations against 28), so 2D keeps the paper's free walls.
    pub walls: Walls,
}

/// Where the new set of a self-organization starts (METHOD §6.5, §10).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum StartRule {
    /// The old set, coarsened where it is denser than the target (the paper's: it then grows by
    /// insertion, one outer iteration at a time).
    #[default]
    Coarsened,
    /// A fill of the box at about unit spacing in the target metric ([`metric_fill`](super::fill::metric_fill)),
    /// so that the outer iterations only polish.
    Fill(super::fill::FillOptions),
}

impl<const D: usize> OrganizeOptions<D> {
    /// METHOD §6.5's defaults in `domain`: `r* = 2`, `N* = 15` (2D) or 25 (3D), order 2, 150
    /// outer iterations of 5 steps, at least 60 steps; and, changed from METHOD's 8 or 12,
    /// `N_abs = 6` (2D) or 7 (3D): a 2D corner holds a quarter of an interior neighbourhood,
    /// about 4 of 15, so 8 asks for twice the interior density there, which the potential undoes
    /// after every insertion (measured on the 2D ridge: the four corner particles short at 6–7 of
    /// 8 in every run from Dmax 0.045 down, insertions into the corners in every iteration, no run
    /// converged); a 3D edge holds a quarter of 25, 7, and 10 (the basis size of an order-2
    /// gradient, plus one) kept insertion feeding the twelve edges (on the 3D column, isotropic,
    /// Dmax 0.35: 33 outer iterations with 10, 19 with 7). The operators' supports do not depend
    /// on it (the organizer's stencils widen, `derive` chooses supports by count). The pair
    /// potential is cut off at `r*` in 2D and 1.75 in 3D ([`potential_cutoff`](Self::potential_cutoff)),
    /// the pair energy weighted by [`PairWeight::Volume`], walls free in 2D and mirrored in 3D
    /// ([`walls`](Self::walls)).
    pub fn new(domain: PeriodicBox<D>) -> Self {
        OrganizeOptions {
            domain,
            r_star: 2.0,
            potential_cutoff: if D == 2 { 2.0 } else { 1.75 },
            n_star: if D == 2 { 15 } else { 25 },
            n_abs: if D == 2 { 6 } else { 7 },
            order: 2,
            interpolation_order: 2,
            max_outer: 150,
            steps_per_outer: 5,
            max_steps_per_outer: 20,
            min_steps: 60,
            energy_tolerance: 1e-3,
            max_particles: ParticleLimit::default(),
            seed: 1,
            skin: 0.3,
            max_move: 0.3,
            start: StartRule::Coarsened,
            pair_weight: PairWeight::Volume,
            walls: if D == 2 { Walls::Free } else { Walls::Mirror },
        }
    }
}

/// The bound on the particle count of a run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ParticleLimit {
    /// `factor` times the monitor's pointwise demand `∫ 1/det D` (the particles its target
    /// spacing asks for, estimated on the start set as `Σ_p det T_p / det D_p` with `T_p` the
    /// start particles' own tensors) plus twice the start count, and never more than `cap`. A
    /// demand above `cap` is refused before the first insertion; growth past the bound (insertion
    /// that does not settle) stops the run.
    Demand {
        /// Headroom over the demand (4 by default: distributions reach 1–2× the demand).
        factor: Real,
        /// A hard cap whatever the demand (e.g. what memory allows; 5·10⁷ by default).
        cap: usize,
    },
    /// A fixed bound.
    Fixed(usize),
}

impl Default for ParticleLimit {
    fn default() -> Self {
        ParticleLimit::Demand { factor: 4.0, cap: 50_000_000 }
    }
}

impl ParticleLimit {
    /// The bound for a demand and a start count, and where it comes from.
    pub fn bound(&self, demand: Real, start: usize) -> (usize, String) {
        match *self {
            ParticleLimit::Fixed(n) => (n, "the given maximum".to_string()),
            ParticleLimit::Demand { factor, cap } => {
                let b = factor * demand + 2.0 * start as Real;
                if b >= cap as Real {
                    (cap, "the cap on the particle count".to_string())
                } else {
                    (
                        b.ceil() as usize,
                        format!("{factor} × the monitor's demand {demand:.0} + 2 × the {start} start particles"),
                    )
                }
            }
        }
    }
}

/// Why self-organization stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OrganizeTermination {
    /// No insertion or removal, energy converged, and every particle has the neighbours it needs.
    Converged,
    /// No insertion or removal and the energy converged, but some particles lack the neighbours
    /// they need and no insertion could place one near them (a domain thinner than the target
    /// resolution, a crowded corner): [`Organized::short`] counts them.
    ShortOfNeighbors,
    /// Insertions and removals kept cycling at a steady count.
    Cycling,
    /// `max_outer` reached.
    MaxIterations,
    /// The observer asked to stop.
    Stopped,
}

/// Seconds spent per phase.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timings {
    /// DC-PSE derivatives of the field on the old set.
    pub derivatives: Real,
    /// The monitor.
    pub monitor: Real,
    /// Removal and insertion.
    pub adapt: Real,
    /// Neighbour and pair lists.
    pub lists: Real,
    /// Interpolating the target metric from the old set.
    pub metric_interpolation: Real,
    /// Energy minimization.
    pub minimize: Real,
    /// Interpolating the fields onto the new set.
    pub field_interpolation: Real,
    /// Everything.
    pub total: Real,
}

/// The result of self-organization.
#[derive(Clone, Debug)]
pub struct Organized<const D: usize, M> {
    /// The new particles with their target tensors and every field of the start set.
    pub set: ParticleSet<D, M>,
    /// One entry per outer iteration.
    pub history: Vec<OuterInfo>,
    /// Why it stopped.
    pub termination: OrganizeTermination,
    /// Descent steps taken.
    pub descent_steps: usize,
    /// Particles still short of their required neighbours at the end.
    pub short: usize,
    /// The monitor's pointwise demand `∫ 1/det D` on the start set (see [`ParticleLimit`]).
    pub demand: Real,
    /// The particle bound the run kept to.
    pub max_particles: usize,
    /// Time per phase.
    pub timings: Timings,
}

/// Algorithm 1, composed at compile time from a monitor, a minimizer, a pair potential (the
/// generalized [`Morse`] by default) and the window of its DC-PSE kernels ([`Gaussian`] by
/// default: the derivatives the monitor reads and the interpolation of the fields).
pub struct SelfOrganizer<const D: usize, Mon, Min, P = Morse, W = Gaussian> {
    /// The monitor.
    pub monitor: Mon,
    /// The minimizer.
    pub minimizer: Min,
    /// The parameters.
    pub options: OrganizeOptions<D>,
    /// The pair potential; the run truncates it at
    /// [`OrganizeOptions::potential_cutoff`] ([`PairPotential::truncated`]).
    pub potential: P,
    /// The window of the DC-PSE kernels (cut-off [`DEFAULT_CUTOFF`] at each support's edge):
    /// the derivatives the monitor reads and the interpolation of the fields. The average of the
    /// target metric ([`TargetMetric`]) keeps its Gaussian weight: it averages SPD metrics and is
    /// no moment system.
    pub window: W,
}

impl<const D: usize, Mon: Monitor<D>, Min: Minimizer> SelfOrganizer<D, Mon, Min>
where
    Const<D>: SpaceDim<D>,
{
    /// A self-organizer with the Morse potential and the Gaussian window.
    pub fn new(monitor: Mon, minimizer: Min, options: OrganizeOptions<D>) -> Self {
        let potential = Morse::new(2.0).expect("2 exceeds the minimum at 1");
        SelfOrganizer { monitor, minimizer, options, potential, window: Gaussian }
    }
}

impl<const D: usize, Mon: Monitor<D>, Min: Minimizer, P: PairPotential, W: Window> SelfOrganizer<D, Mon, Min, P, W>
where
    Const<D>: SpaceDim<D>,
{
    /// The same organizer with another pair potential (see [`PairPotential`] for its contract).
    pub fn with_potential<P2: PairPotential>(self, potential: P2) -> SelfOrganizer<D, Mon, Min, P2, W> {
        let SelfOrganizer { monitor, minimizer, options, window, .. } = self;
        SelfOrganizer { monitor, minimizer, options, potential, window }
    }

    /// The same organizer with another window for its DC-PSE kernels.
    pub fn with_window<W2: Window>(self, window: W2) -> SelfOrganizer<D, Mon, Min, P, W2> {
        let SelfOrganizer { monitor, minimizer, options, potential, .. } = self;
        SelfOrganizer { monitor, minimizer, options, potential, window }
    }

    /// The DC-PSE of order `order` on this organizer's window: supports by count, cut-off
    /// [`DEFAULT_CUTOFF`] (with the Gaussian, [`DcPse::new`]).
    pub(crate) fn dcpse(&self, order: usize) -> Result<DcPse<W>> {
        DcPse::with_profile(order, Profile::new(self.window, DEFAULT_CUTOFF)?).map(|d| d.with_support(Support::count()))
    }

    fn validate<M0: Kernel<D>>(&self, start: &ParticleSet<D, M0>, field: &str) -> Result<()> {
        self.validate_options()?;
        if start.is_empty() {
            return Err(Error::param("particles", "the start set is empty"));
        }
        start.field(field)?;
        self.check_in_box(start.positions(), |i| i as u64)
    }

    /// Every position inside the box; a particle outside is named by `name(i)`.
    pub(crate) fn check_in_box(&self, positions: &[[Real; D]], name: impl Fn(usize) -> u64) -> Result<()> {
        let (lo, hi) = (self.options.domain.lo(), self.options.domain.hi());
        for (i, p) in positions.iter().enumerate() {
            if (0..D).any(|k| p[k] < lo[k] || p[k] > hi[k]) {
                return Err(Error::param("particles", format!("particle {} at {p:?} is outside the box", name(i))));
            }
        }
        Ok(())
    }

    /// The options and the monitor's bounds, checked before anything is computed.
    pub(crate) fn validate_options(&self) -> Result<()> {
        let o = &self.options;
        let (dmin, dmax) = self.monitor.bounds();
        if !(dmin > 0.0 && dmin <= dmax) {
            return Err(Error::param("dmin", format!("need 0 < dmin <= dmax, got dmin = {dmin}, dmax = {dmax}")));
        }
        let m = Derivative::<D>::dx().basis(o.order, true)?.len();
        if o.n_star < m + 2 || o.n_abs == 0 || o.n_abs > o.n_star {
            return Err(Error::param(
                "n_star",
                format!(
                    "N* = {} must be at least the basis size {m} of order-{} gradients + 2, and N_abs = {} between 1 and N*",
                    o.n_star, o.order, o.n_abs
                ),
            ));
        }
        if o.interpolation_order == 0 || o.interpolation_order > 8 {
            return Err(Error::param(
                "interpolation_order",
                format!("must be between 1 and 8, got {}", o.interpolation_order),
            ));
        }
        if !(o.r_star > 1.0) || !(o.skin >= 0.0) || !(o.max_move > 0.0) || o.steps_per_outer == 0 {
            return Err(Error::param("options", "need r* > 1, skin ≥ 0, max_move > 0, steps_per_outer ≥ 1"));
        }
        if !(o.potential_cutoff > 1.0 && o.potential_cutoff <= o.r_star) {
            return Err(Error::param(
                "potential_cutoff",
                format!("need 1 < s_c ≤ r* = {}, got {}", o.r_star, o.potential_cutoff),
            ));
        }
        // A pair list reaches r*(1 + skin) Dmax: within half of every period.
        let (lo, hi, per) = (o.domain.lo(), o.domain.hi(), o.domain.periodic());
        for k in 0..D {
            let reach = o.r_star * (1.0 + o.skin) * dmax;
            if per[k] && 2.0 * reach >= hi[k] - lo[k] {
                return Err(Error::param(
                    "dmax",
                    format!(
                        "Dmax = {dmax}: the pair neighbourhood r*(1 + skin) Dmax = {reach} is not below half the period {} of axis {k}",
                        hi[k] - lo[k]
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Runs Algorithm 1 on `start` for the field named `field`; every field of `start` is carried
    /// to the new set.
    pub fn run<M0: Kernel<D>, Obs: Observer>(
        &mut self,
        start: &ParticleSet<D, M0>,
        field: &str,
        observer: &mut Obs,
    ) -> Result<Organized<D, Mon::Metric>> {
        let t_total = Instant::now();
        self.validate(start, field)?;
        let o = self.options;
        let periodic = stages::periodic_of(&o);
        let mut timings = Timings::default();

        // 1. Derivatives on the old set.
        let t = Instant::now();
        let u = start.field(field)?;
        let mut dcpse = self.dcpse(o.order)?;
        dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 20 };
        let d = stages::derivatives(&dcpse, start, u, self.monitor.needs_hessian(), periodic)?;
        timings.derivatives = t.elapsed().as_secs_f64();

        // 2. Target resolution on the old set, and its demand checked against the bound before
        // anything is inserted.
        let t = Instant::now();
        let d_old = stages::target_resolution(&self.monitor, start, u, &d.gradient, d.hessian.as_deref(), periodic)?;
        timings.monitor = t.elapsed().as_secs_f64();
        let demand = stages::demand(start, &d_old);
        let (max_particles, why) = stages::particle_bound(&o, demand, start.len())?;

        // 3. The new set's start.
        let t = Instant::now();
        let target = TargetMetric::new(start.positions(), start.metrics(), &d_old, o.r_star, periodic)?;
        let (mut pos, mut met) = stages::start_set(&o, start.positions(), &d_old, &target, max_particles)?;
        timings.adapt += t.elapsed().as_secs_f64();

        // 4. Outer iterations: adapt, re-target, relax.
        let potential = self.potential.truncated(o.potential_cutoff)?;
        let mut outer = stages::OuterLoop::new(&o);
        let mut termination = OrganizeTermination::MaxIterations;
        for it in 1..=o.max_outer {
            let t = Instant::now();
            let a = stages::adapt(&mut pos, &mut met, &o, it)?;
            timings.adapt += t.elapsed().as_secs_f64() - a.list_seconds;
            timings.lists += a.list_seconds;
            if pos.len() > max_particles {
                return Err(Error::TooManyParticles {
                    what: format!("insertion at outer iteration {it} (the demand is {demand:.0})"),
                    requested: pos.len(),
                    limit: max_particles,
                    why: why.clone(),
                });
            }
            if let Some(info) = outer.converged(it, pos.len(), &a) {
                termination = OrganizeTermination::Converged;
                if let Some(info) = info {
                    let _ = observer.observe(&Event::Outer(info));
                }
                break;
            }
            // Target metric at the new positions, from the old set.
            let t = Instant::now();
            met = target.at_all(&pos)?;
            timings.metric_interpolation += t.elapsed().as_secs_f64();
            // Minimization with frozen metrics; its iterations reach the observer too
            // (Progress::inner_every), and a stop asked for there stops the whole run after this
            // iteration is recorded.
            let t = Instant::now();
            if outer.count_changed(pos.len()) {
                self.minimizer.reset();
            }
            let r = stages::relax(&mut self.minimizer, potential, &mut pos, &met, &o, outer.steps_now, observer)?;
            timings.lists += r.list_seconds;
            timings.minimize += t.elapsed().as_secs_f64() - r.list_seconds;
            let info = outer.record(it, pos.len(), &a, &r);
            if r.stopped || observer.observe(&Event::Outer(info)).is_break() {
                termination = OrganizeTermination::Stopped;
                break;
            }
            if outer.advance(&a, &r, &o) {
                termination = OrganizeTermination::Cycling;
                break;
            }
        }
        let (history, steps) = (outer.history, outer.steps);

        // 5. Final passes without moving anything (a churning run ends with a minimization that
        // may have just changed both the close pairs and the short particles).
        let t = Instant::now();
        let settled = matches!(termination, OrganizeTermination::Converged | OrganizeTermination::Stopped);
        stages::final_passes(&mut pos, &mut met, &o, !settled)?;
        timings.adapt += t.elapsed().as_secs_f64();

        // 6. Fields from the old set to the new.
        let t = Instant::now();
        let mut set = ParticleSet::new(pos, met)?;
        stages::carry_fields(self.window, &mut set, start, &o)?;
        timings.field_interpolation = t.elapsed().as_secs_f64();
        timings.total = t_total.elapsed().as_secs_f64();
        let short = stages::short_of_neighbors(&set, &o)?;
        if termination == OrganizeTermination::Converged && short > 0 {
            termination = OrganizeTermination::ShortOfNeighbors;
        }
        Ok(Organized { set, history, termination, descent_steps: steps, short, demand, max_particles, timings })
    }
}

/// The target metric at `targets`, interpolated from the old particles ([`TargetMetric`]: the
/// mean of their target metrics `D_q⁻ᵀD_q⁻¹` weighted by `exp(−|T_q⁻¹(x − x_q)|²)` over the old
/// particles whose own ellipse `T_q` (`windows`, the old set's smoothing tensors: the resolution
/// of the data), scaled by `r*`, holds `x`, METHOD §6.5; SPD by construction, and a fixed function
/// of the position; a target in no old particle's reach takes the nearest old particle's metric).
/// A run that interpolates often builds the [`TargetMetric`] once and calls
/// [`TargetMetric::at_all`].
///
/// Earlier the weights were measured in each target's *current* metric, which made the metric of
/// an iteration depend on that of the one before: on 3 300 clustered random points with a
/// circular front (gradient-aligned monitor, Dmax 0.08) it oscillated with period two, every other
/// minimization started with 40–58 pairs below the removal bound (most of them pairs of old
/// particles that had not moved), and the run never stopped.
pub fn interpolate_metric<const D: usize, M: Kernel<D>, W: Kernel<D>>(
    targets: &[[Real; D]],
    sources: &[[Real; D]],
    windows: &[W],
    source_metrics: &[M],
    r_star: Real,
    periodic: Option<&PeriodicBox<D>>,
) -> Result<Vec<M>>
where
    Const<D>: SpaceDim<D>,
{
    TargetMetric::new(sources, windows, source_metrics, r_star, periodic)?.at_all(targets)
}

/// A DC-PSE interpolation stencil from `sources` to `targets` (METHOD §4.4). Each target's
/// ellipse is widened by the local source spacing `h` (`T Tᵀ + h² I`, METHOD §6.5: a thin new
/// ellipse across a coarse old set holds too few, or collinear, old particles), then by ×1.25 until
/// it holds at least `3m` sources (`m` the basis size); a target whose sources are still in a
/// degenerate position is widened ×2 until its moment system is well posed. The kernels' window
/// is `window` ([`Gaussian`] for the paper's).
pub fn interpolation_stencil<const D: usize, M: Kernel<D>, W: Window>(
    window: W,
    targets: &[[Real; D]],
    metrics: &[M],
    sources: &[[Real; D]],
    order: usize,
    cutoff: Real,
    periodic: Option<&PeriodicBox<D>>,
) -> Result<crate::dcpse::Stencil>
where
    Const<D>: SpaceDim<D>,
{
    use crate::neighbors::local_spacing;
    let op = Derivative::<D>::interpolation();
    let m = op.basis(order, false)?.len();
    let need = (3 * m).min(sources.len());
    // Widen by the spacing of the nearest sources (those in reach of the unwidened ellipse, else
    // the largest source spacing).
    let h_src = if sources.len() > 2 * D { local_spacing(sources)? } else { vec![1.0; sources.len()] };
    let h_max = h_src.iter().cloned().fold(0.0, Real::max);
    let first = NeighborList::cross(targets, metrics, sources, cutoff, periodic)?;
    let mut metrics: Vec<M> = metrics
        .iter()
        .enumerate()
        .map(|(p, mt)| {
            let h = first.row(p).iter().map(|&q| h_src[q as usize]).fold(Real::INFINITY, Real::min);
            let h = if h.is_finite() { h } else { h_max };
            let t = mt.smoothing_tensor();
            let widened = t * t.transpose() + Matrix::<D>::identity() * (h * h);
            let inv = <Const<D> as SpaceDim<D>>::inverse(&widened)
                .ok_or_else(|| Error::metric(Some(p), "singular widened tensor"))?;
            M::from_metric(&inv).map_err(|e| e.at_particle(p))
        })
        .collect::<Result<_>>()?;
    let mut list = NeighborList::cross(targets, &metrics, sources, cutoff, periodic)?;
    let widen = |list: &NeighborList, metrics: &mut [M], ids: &[usize], f: Real| -> Result<NeighborList> {
        let tp: Vec<[Real; D]> = ids.iter().map(|&p| targets[p]).collect();
        let tm: Vec<M> = ids.iter().map(|&p| metrics[p].scaled(f)).collect();
        let sub = NeighborList::cross(&tp, &tm, sources, cutoff, periodic)?;
        let rows: Vec<Vec<u32>> = (0..sub.len()).map(|i| sub.row(i).to_vec()).collect();
        for (&p, mm) in ids.iter().zip(tm) {
            metrics[p] = mm;
        }
        list.with_rows_replaced(ids, &rows)
    };
    for _ in 0..12 {
        let short: Vec<usize> = (0..list.len()).filter(|&p| list.row(p).len() < need).collect();
        if short.is_empty() {
            break;
        }
        list = widen(&list, &mut metrics, &short, 1.25)?;
    }
    let dcpse = DcPse::with_profile(order, Profile::new(window, cutoff)?)?;
    for _ in 0..64 {
        match dcpse.cross_stencils_on(
            targets,
            &metrics,
            sources,
            Arc::new(list.clone()),
            std::slice::from_ref(&op),
            periodic,
        ) {
            Ok(st) => return Ok(st.stencils.into_iter().next().expect("one operator")),
            Err(Error::RankDeficient { particle, .. }) | Err(Error::TooFewNeighbors { particle, .. }) => {
                list = widen(&list, &mut metrics, &[particle], 2.0)?;
            }
            Err(e) => return Err(e),
        }
    }
    Err(Error::param("interpolation", "more than 64 targets with degenerate source neighbourhoods"))
}
