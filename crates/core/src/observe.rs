//! Observers: events out of long runs (progress, logging, early stop). Named `Observer`, never
//! "monitor" (a monitor is the paper's resolution function).

use std::ops::ControlFlow;

use crate::space::Real;

/// One iteration of a minimizer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IterationInfo {
    /// Iteration number (from 1).
    pub iteration: usize,
    /// Objective value after the step.
    pub value: Real,
    /// Euclidean norm of the gradient after the step.
    pub gradient_norm: Real,
    /// Accepted step length.
    pub step: Real,
    /// Objective evaluations so far.
    pub evaluations: usize,
}

/// One outer iteration of self-organization (Algorithm 1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OuterInfo {
    /// Outer iteration number (from 1).
    pub iteration: usize,
    /// Particles after this iteration.
    pub n: usize,
    /// Particles inserted in this iteration.
    pub inserted: usize,
    /// Particles removed in this iteration.
    pub removed: usize,
    /// Energy after the minimization of this iteration.
    pub energy: Real,
    /// Gradient norm after the minimization.
    pub gradient_norm: Real,
    /// Fewest neighbours of any particle (against its required count, see the driver's docs).
    pub min_neighbors: usize,
    /// Particles still short of their required neighbour count.
    pub short: usize,
}

/// An event of a long run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Event {
    /// A minimizer iteration.
    Iteration(IterationInfo),
    /// An outer iteration of self-organization.
    Outer(OuterInfo),
    /// A time step of a Lagrangian simulation.
    Step(StepInfo),
}

/// One time step of a Lagrangian simulation ([`crate::evolve`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    /// Steps taken so far (this one included).
    pub step: usize,
    /// Time after the step.
    pub t: Real,
    /// The step size.
    pub dt: Real,
    /// Which limit set the step: the diffusion limit, the advection limit, or the end time.
    pub limit: StepLimit,
    /// Particles after the step (and after any self-organization it triggered).
    pub n: usize,
    /// Whether the particles were self-organized after this step.
    pub reorganized: bool,
}

/// The limit that set a time step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepLimit {
    /// `c_d β / ρ`, `ρ` the bound of the diffusion operator's spectral radius.
    Diffusion,
    /// `c_a min_p h_p / |v_p|`.
    Advection,
    /// The step was shortened to land on the end time.
    EndTime,
}

/// Receives events; returning `ControlFlow::Break(())` asks the run to stop early.
pub trait Observer {
    /// Handles one event.
    fn observe(&mut self, event: &Event) -> ControlFlow<()>;
}

impl Observer for () {
    fn observe(&mut self, _: &Event) -> ControlFlow<()> {
        ControlFlow::Continue(())
    }
}

impl<F: FnMut(&Event) -> ControlFlow<()>> Observer for F {
    fn observe(&mut self, event: &Event) -> ControlFlow<()> {
        self(event)
    }
}

/// Prints one line per outer iteration to standard error: a progress display for long runs.
#[derive(Clone, Copy, Debug, Default)]
pub struct Progress {
    /// Also print minimizer iterations every this many iterations (0: never).
    pub inner_every: usize,
}

impl Observer for Progress {
    fn observe(&mut self, event: &Event) -> ControlFlow<()> {
        match event {
            Event::Outer(o) => eprintln!(
                "  outer {:>3}: N = {:>7} (+{} −{}), energy {:.6e}, |g| {:.3e}, fewest neighbours {}, short {}",
                o.iteration, o.n, o.inserted, o.removed, o.energy, o.gradient_norm, o.min_neighbors, o.short
            ),
            Event::Iteration(i) if self.inner_every > 0 && i.iteration % self.inner_every == 0 => {
                eprintln!(
                    "    iter {:>5}: f {:.6e}, |g| {:.3e}, step {:.2e}",
                    i.iteration, i.value, i.gradient_norm, i.step
                )
            }
            Event::Iteration(_) => {}
            Event::Step(s) => eprintln!(
                "  step {:>5}: t = {:.6e}, dt = {:.3e} ({:?}), N = {}{}",
                s.step,
                s.t,
                s.dt,
                s.limit,
                s.n,
                if s.reorganized { ", self-organized" } else { "" }
            ),
        }
        ControlFlow::Continue(())
    }
}
