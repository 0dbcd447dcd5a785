//! Kernels (METHOD §1, Eq. 7 and 17): a particle's kernel is its **shape**, one per particle, the
//! [`Kernel`] trait (an isotropic [`Iso`](crate::metric::Iso) or an ellipsoidal
//! [`Tensor`](crate::metric::Tensor), defined in [`metric`](crate::metric)), times a
//! **profile** shared by all particles of an approximation, [`Profile`]: a radial [`Window`]
//! (the [`Gaussian`] by default, or a user's) and a cut-off `r_c`.
//!
//! The kernel of particle `p` evaluated at neighbour `q` is `φ(|z|²)` with
//! `z = G_p (x_p − x_q)` (METHOD Eq. 17) and support `|z| < r_c`. The window scale is the
//! metric (`|z| = 1` is one kernel width); the cut-off `r_c` is a separate parameter, in units of
//! the kernel width (METHOD §6.5: a sharper kernel over the same neighbourhood gives smaller
//! operator errors). With supports by count, the kernel is scaled to each support so that the
//! cut-off sits on its edge: the window is evaluated at `r_c² |ẑ|²`, `|ẑ| ≤ 1`.
//!
//! Why two parts and not one kernel type per (shape, window) pair: the shape varies per particle
//! and is stored per particle (an isotropic set stores one scalar each), the window does not and
//! is a type parameter of [`DcPse`](crate::dcpse::DcPse) (monomorphized in the assembly loop).

use std::fmt::Debug;

use crate::error::{Error, Result};
use crate::space::Real;

pub use crate::metric::Kernel;

/// A radial window `φ(|z|²)`, evaluated at the squared reference distance in kernel widths; it
/// must be finite and non-negative up to the cut-off (a negative weight is refused with an error
/// naming the particle).
///
/// ```
/// use aniso_particles::prelude::*;
/// use aniso_particles::dcpse::Support;
///
/// /// Wendland's C² function, zero beyond `radius` kernel widths.
/// #[derive(Clone, Copy, Debug)]
/// struct Wendland { radius: f64 }
/// impl Window for Wendland {
///     fn weight(&self, r2: f64) -> f64 {
///         let r = r2.sqrt() / self.radius;
///         if r >= 1.0 { 0.0 } else { (1.0 - r).powi(4) * (4.0 * r + 1.0) }
///     }
/// }
/// let (points, h) = sample::distorted_grid::<2>(20, 0.0, 1.0, 0.3, 5)?;
/// let set = ParticleSet::with_uniform_metric(points, Iso::new(h)?)?;
/// let d = DcPse::with_profile(2, Profile::new(Wendland { radius: 2.5 }, 2.0)?)?.with_support(Support::count());
/// let st = d.stencils(&set, &[Derivative::dx()], None)?;
/// let u: Vec<f64> = set.positions().iter().map(|x| x[0] * x[0] - x[1]).collect();
/// let dudx = st.stencils[0].apply_vec(&u)?;
/// assert!(set.positions().iter().zip(&dudx).all(|(x, v)| (v - 2.0 * x[0]).abs() < 1e-9));
/// # Ok::<(), aniso_particles::Error>(())
/// ```
pub trait Window: Copy + Send + Sync + Debug + 'static {
    /// The window at squared reference distance `r2 = |z|²`.
    fn weight(&self, r2: Real) -> Real;
    /// `√φ(r2)`, the row weight of the moment system (METHOD §4.2); override where it has a
    /// cheaper form than a square root of [`Window::weight`].
    #[inline(always)]
    fn sqrt_weight(&self, r2: Real) -> Real {
        self.weight(r2).sqrt()
    }
}

/// The Gaussian window `exp(−|z|²)` of DC-PSE (METHOD Eq. 7).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Gaussian;

impl Window for Gaussian {
    #[inline(always)]
    fn weight(&self, r2: Real) -> Real {
        (-r2).exp()
    }
    #[inline(always)]
    fn sqrt_weight(&self, r2: Real) -> Real {
        (-0.5 * r2).exp()
    }
}

/// The kernels' profile: a window composed with a reference-space cut-off `r_c` (in kernel
/// widths), shared by every particle of an approximation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Profile<W: Window = Gaussian> {
    window: W,
    cutoff: Real,
}

impl Profile<Gaussian> {
    /// A Gaussian kernel with cut-off `r_c` (in kernel widths).
    pub fn gaussian(cutoff: Real) -> Result<Self> {
        Self::new(Gaussian, cutoff)
    }

    /// A Gaussian kernel whose cut-off encloses about `neighbors` particles when the metric's
    /// axes are about one particle spacing long: `r_c = (n / ω_D)^{1/D}`, `ω_D` the unit-ball
    /// volume.
    pub fn with_expected_support(dim: usize, neighbors: Real) -> Result<Self> {
        let omega = match dim {
            2 => std::f64::consts::PI,
            3 => 4.0 * std::f64::consts::PI / 3.0,
            _ => return Err(Error::param("dim", format!("must be 2 or 3, got {dim}"))),
        };
        if !(neighbors.is_finite() && neighbors >= 1.0) {
            return Err(Error::param("neighbors", format!("must be at least 1, got {neighbors}")));
        }
        Self::gaussian((neighbors / omega).powf(1.0 / dim as Real))
    }
}

impl<W: Window> Profile<W> {
    /// A kernel with the given window and cut-off `r_c > 0`.
    pub fn new(window: W, cutoff: Real) -> Result<Self> {
        if cutoff.is_finite() && cutoff > 0.0 {
            Ok(Profile { window, cutoff })
        } else {
            Err(Error::param("cutoff", format!("must be positive and finite, got {cutoff}")))
        }
    }
    /// The cut-off `r_c` in reference units.
    pub fn cutoff(&self) -> Real {
        self.cutoff
    }
    /// The window.
    pub fn window(&self) -> &W {
        &self.window
    }
}

/// The cut-off `r_c` of the default kernel, in kernel widths at the support's edge (METHOD §8):
/// the Gaussian window `exp(−|z|²)` weighs the farthest neighbour of a support by
/// `exp(−r_c²)`.
pub const DEFAULT_CUTOFF: Real = 2.0;

/// The safety factor of count-based supports: a basis of `m` monomials gets
/// `⌈COUNT_FACTOR · m⌉` neighbours (see [`default_count`]).
pub const COUNT_FACTOR: Real = 2.0;

/// The margin of count-based supports: a basis of `m` monomials gets
/// `⌈COUNT_FACTOR · m⌉ + COUNT_MARGIN` neighbours (see [`default_count`]).
pub const COUNT_MARGIN: usize = 4;

/// The default neighbour count of a support by count for a basis of `m` monomials in `dim`
/// dimensions: `⌈COUNT_FACTOR · m⌉ + COUNT_MARGIN` (METHOD §8).
pub fn default_count(dim: usize, basis_size: usize) -> usize {
    let _ = dim;
    (COUNT_FACTOR * basis_size as Real).ceil() as usize + COUNT_MARGIN
}

/// The target neighbour count of the radius rule for a basis of `m` monomials in `dim`
/// dimensions: `max(2.5 m, 12)` in 2D, `max(2.5 m, 24)` in 3D; with
/// [`Profile::with_expected_support`] it sets a cut-off for metrics about one spacing long.
pub fn default_support(dim: usize, basis_size: usize) -> Real {
    let floor = if dim == 2 { 12.0 } else { 24.0 };
    (2.5 * basis_size as Real).max(floor)
}
