//! # aniso-particles
//!
//! Adaptive-resolution particle methods with anisotropic kernels, after Häcki & Sbalzarini,
//! "A self-organizing adaptive-resolution particle method with anisotropic kernels".
//! The mathematics, with the paper's ambiguities resolved, is in `METHOD.md`; equation numbers in
//! these docs refer to it.
//!
//! ## The method in a screen
//!
//! Particles `x_p` carry field values `u_p` and a local metric: an isotropic smoothing length
//! `h_p` ([`metric::Iso`]) or a smoothing tensor `T_p` whose columns are the semi-axes of an
//! ellipsoid ([`metric::Tensor`]), with `G_p = T_p⁻¹`. Neighbours are the particles inside the
//! ellipsoid, `|G_p (x_p − x_q)| < r_c` ([`neighbors`]). A DC-PSE operator ([`dcpse`])
//! approximates any derivative `∂^β u` as a sparse stencil `Σ_q K_pq (u_q − u_p)`, with weights
//! from a small moment system per particle solved by QR in reference coordinates
//! `z = G_p (x_p − x_q)`, then mapped to physical space (METHOD Eq. 16).
//!
//! ```
//! use aniso_particles::prelude::*;
//!
//! // A distorted 30×30 grid on [0,1]², isotropic kernels one spacing wide.
//! let (points, h) = sample::distorted_grid::<2>(30, 0.0, 1.0, 0.2, 7)?;
//! let set = ParticleSet::with_uniform_metric(points, Iso::new(h)?)?;
//! // Order-2 gradient; the cut-off encloses about 20 neighbours.
//! let dcpse = DcPse::with_profile(2, Profile::with_expected_support(2, 20.0)?)?;
//! let grad = dcpse.stencils(&set, &Derivative::gradient(), None)?;
//! // u = x² + 3y is differentiated exactly by an order-2 operator.
//! let u: Vec<f64> = set.positions().iter().map(|p| p[0] * p[0] + 3.0 * p[1]).collect();
//! let dudy = grad.stencils[1].apply_vec(&u)?;
//! assert!(dudy.iter().all(|v| (v - 3.0).abs() < 1e-9));
//! // The values alone, in one call (built in the search's order, only the values put back).
//! let values = dcpse.derivatives(&set, &Derivative::gradient(), &u, None)?;
//! assert!(values[1].iter().zip(&dudy).all(|(a, b)| (a - b).abs() < 1e-12));
//! # Ok::<(), aniso_particles::Error>(())
//! ```

#![warn(missing_docs)]

pub mod dcpse;
pub mod dist;
pub mod error;
pub mod evolve;
pub mod io;
pub mod kernel;
pub mod metric;
pub mod monitor;
pub mod neighbors;
pub mod observe;
pub mod optim;
pub mod organize;
pub mod particles;
pub mod sample;
pub mod space;
pub mod spare;

pub use error::{Error, Result};

/// The items most programs need.
pub mod prelude {
    pub use crate::dcpse::{DcPse, Derivative, MultiIndex, Operator, Stencil, StencilSet};
    pub use crate::error::{Error, Result};
    pub use crate::kernel::{Gaussian, Profile, Window};
    pub use crate::metric::{Iso, Kernel, Tensor};
    pub use crate::neighbors::{NeighborList, PeriodicBox};
    pub use crate::particles::ParticleSet;
    pub use crate::sample;
    pub use crate::space::{Matrix, Real, SpaceDim, Vector};
    /// nalgebra's dimension type, for dimension-generic user code (`where Const<D>: SpaceDim<D>`).
    pub use nalgebra::Const;
}
