//! Time-dependent adaptive simulations (METHOD §7.4): explicit Runge–Kutta schemes
//! ([`rk`]), Lagrangian stepping of particle sets with periodic self-organization
//! ([`lagrangian`]), built-in models ([`models`]: advection–diffusion, Burgers), an independent
//! pseudo-spectral reference solver for the Burgers case ([`spectral`]), and the paper's Burgers
//! experiment end to end ([`burgers`]).

pub mod burgers;
pub mod lagrangian;
pub mod models;
pub mod rk;
pub mod spectral;

pub use lagrangian::{
    EvolveOptions, EvolveTimings, Lagrangian, LagrangianModel, NoReorganization, RateInfo, Reorganizer,
};
pub use models::{AdvectionDiffusion, Burgers};
pub use rk::{RungeKutta, Scheme};
pub use spectral::{SpectralBurgers, SpectralSolution};
