//! The experiments of Häcki & Sbalzarini's paper, "A self-organizing adaptive-resolution particle
//! method with anisotropic kernels", on aniso-particles: what the examples, the benchmarks and the
//! experiment-level tests share. Not a library for users: fixtures with the paper's constants, an
//! independent reference solver, report helpers.
//!
//! - [`experiments`]: operator convergence (METHOD §7.1) on distorted grids and on point-cloud
//!   families, the ridge and the column of §7.3, self-organization runs, timing helpers;
//! - [`clouds`]: the point-cloud families (jittered grid, uniform, clusters, strip) and the fill
//!   distance;
//! - [`burgers`]: the 2D Burgers case of §7.4 end to end; [`spectral`]: its pseudo-spectral
//!   reference;
//! - `fixed` (the default feature of the same name): the experiments at `D = 2, 3` with L-BFGS,
//!   compiled once here for the examples (each would otherwise compile the self-organizer again).

pub mod burgers;
pub mod clouds;
pub mod experiments;
#[cfg(feature = "fixed")]
pub mod fixed;
pub mod spectral;
