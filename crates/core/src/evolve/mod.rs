//! Time-dependent adaptive simulations (METHOD §7.4): explicit Runge–Kutta schemes
//! ([`rk`]), Lagrangian stepping of particle sets with periodic self-organization
//! ([`lagrangian`]) and built-in models ([`models`]: advection–diffusion, Burgers). The paper's
//! Burgers experiment end to end, with its pseudo-spectral reference, is in the workspace's
//! `aniso-particles-paper` crate.
//!
//! ```no_run
//! use aniso_particles::evolve::{AdvectionDiffusion, EvolveOptions, Lagrangian, Scheme};
//! use aniso_particles::monitor::{Isotropic, Resolution};
//! use aniso_particles::optim::{Backtracking, Lbfgs};
//! use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
//! use aniso_particles::prelude::*;
//!
//! # fn main() -> aniso_particles::Result<()> {
//! let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2])?;
//! let (points, h) = sample::distorted_grid::<2>(40, 0.0, 1.0, 0.0, 0)?; // a 40 × 40 lattice
//! let u = points.iter().map(|x| (6.28 * x[0]).sin()).collect();
//! let mut start = ParticleSet::with_uniform_metric(points, Iso::new(h)?)?;
//! start.add_field("u", u)?;
//! let organizer = SelfOrganizer::new(
//!     Isotropic { resolution: Resolution::new(0.02, 0.05, 2.0)? },
//!     Lbfgs::new(Backtracking::default()),
//!     OrganizeOptions::new(domain),
//! );
//! let mut options = EvolveOptions::new(domain); // RK4, stable step, self-organize every 5 steps
//! options.scheme = Scheme::Rk4;
//! let mut sim = Lagrangian::new(start, AdvectionDiffusion::new([1.0, 0.5], 0.01)?, organizer, options)?;
//! sim.run(0.1, &mut aniso_particles::observe::Progress::default(), |_, _| Ok(()))?;
//! println!("N = {} after {} steps", sim.set().len(), sim.steps());
//! # Ok(())
//! # }
//! ```

pub mod lagrangian;
pub mod models;
pub mod rk;

pub use lagrangian::{
    EvolveOptions, EvolveTimings, Lagrangian, LagrangianModel, NoReorganization, RateInfo, Reorganizer,
};
pub use models::{AdvectionDiffusion, Burgers};
pub use rk::{RungeKutta, Scheme};
