//! Local metrics, the shape of a particle's kernel (METHOD §1): the [`Kernel`] trait and its two
//! implementations.
//!
//! A particle's influence region is an ellipsoid `{x_p + T_p y : |y| ≤ 1}`. Its **smoothing
//! tensor** `T_p` has the ellipsoid's orthogonal semi-axes as columns; the **inverse smoothing
//! tensor** `G_p = T_p⁻¹` maps a displacement to **reference coordinates**
//! `z = G_p (x_p − x_q)` (METHOD Eq. 17). Everything downstream depends on `G_p` only through the
//! metric `M_p = G_pᵀ G_p`.
//!
//! Two implementations of [`Kernel`]:
//! - [`Iso`]: one scalar `h` per particle (`T = h I`); an isotropic set never stores a tensor.
//! - [`Tensor`]: the smoothing tensor and its inverse, validated on construction (finite entries,
//!   non-zero and mutually orthogonal axes, a bounded anisotropy ratio).

use std::fmt::Debug;

use nalgebra::Const;

use crate::error::{Error, Result};
use crate::space::{Matrix, Real, SpaceDim, Vector};

/// The largest ratio of longest to shortest axis accepted for a tensor. Beyond it the reference
/// coordinates lose more than half of the available digits.
pub const MAX_ANISOTROPY: Real = 1e8;

/// The range of lengths (semi-axes, smoothing lengths) and coordinates the library accepts:
/// within `[1e-100, 1e100]` squared lengths and metrics neither overflow nor underflow.
pub const LENGTH_RANGE: (Real, Real) = (1e-100, 1e100);

/// Relative tolerance for the orthogonality of the axes of a tensor given as a matrix or axes.
pub const ORTHOGONALITY_TOLERANCE: Real = 1e-8;

/// A particle's kernel shape, its local metric: how it measures distances to its neighbours
/// (`z = G dx`, the reference coordinates of METHOD Eq. 17). Implemented by [`Iso`] (one scalar)
/// and [`Tensor`] (an ellipsoid); the radial profile every kernel shares is
/// [`Profile`](crate::kernel::Profile).
pub trait Kernel<const D: usize>: Copy + Send + Sync + Debug + 'static
where
    Const<D>: SpaceDim<D>,
{
    /// `true` for metrics that are a multiple of the identity.
    const ISOTROPIC: bool;
    /// Reference coordinates of a displacement: `z = G dx`.
    fn to_reference(&self, dx: &Vector<D>) -> Vector<D>;
    /// The inverse smoothing tensor `G`.
    fn frame(&self) -> Matrix<D>;
    /// The smoothing tensor `T = G⁻¹` (columns: the semi-axes).
    fn smoothing_tensor(&self) -> Matrix<D>;
    /// The Euclidean reach of the unit reference ball: the longest semi-axis length.
    fn extent(&self) -> Real;
    /// The shortest semi-axis length.
    fn min_axis(&self) -> Real;
    /// Half-widths of the ellipsoid's axis-aligned bounding box, `|row_k(T)|` per axis `k`.
    fn half_widths(&self) -> [Real; D];
    /// The same metric with every axis multiplied by `s > 0`.
    fn scaled(&self, s: Real) -> Self;
    /// The SPD metric `M = Gᵀ G`.
    fn metric(&self) -> Matrix<D> {
        let g = self.frame();
        g.transpose() * g
    }
    /// The metric of this type closest to an SPD matrix `m` (for [`Iso`]: `h = (tr m / D)^{−1/2}`).
    fn from_metric(m: &Matrix<D>) -> Result<Self>;
}

/// An isotropic metric: `T = h I`, one scalar per particle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Iso {
    h: Real,
}

impl Iso {
    /// A metric of smoothing length `h`; `h` must be positive and finite.
    pub fn new(h: Real) -> Result<Self> {
        if !(h.is_finite() && h > 0.0) {
            return Err(Error::metric(
                None,
                format!("isotropic smoothing length must be positive and finite, got {h}"),
            ));
        }
        if !(LENGTH_RANGE.0..=LENGTH_RANGE.1).contains(&h) {
            return Err(Error::metric(
                None,
                format!(
                    "smoothing length {h:e} is outside [{:e}, {:e}] (squared lengths would overflow or underflow; rescale the data)",
                    LENGTH_RANGE.0, LENGTH_RANGE.1
                ),
            ));
        }
        Ok(Iso { h })
    }
    /// The smoothing length `h`.
    pub fn h(&self) -> Real {
        self.h
    }
}

impl<const D: usize> Kernel<D> for Iso
where
    Const<D>: SpaceDim<D>,
{
    const ISOTROPIC: bool = true;
    #[inline(always)]
    fn to_reference(&self, dx: &Vector<D>) -> Vector<D> {
        dx / self.h
    }
    fn frame(&self) -> Matrix<D> {
        Matrix::<D>::identity() / self.h
    }
    fn smoothing_tensor(&self) -> Matrix<D> {
        Matrix::<D>::identity() * self.h
    }
    fn extent(&self) -> Real {
        self.h
    }
    fn min_axis(&self) -> Real {
        self.h
    }
    fn half_widths(&self) -> [Real; D] {
        [self.h; D]
    }
    fn scaled(&self, s: Real) -> Self {
        Iso { h: self.h * s }
    }
    fn from_metric(m: &Matrix<D>) -> Result<Self> {
        Iso::new((m.trace() / D as Real).powf(-0.5))
    }
}

/// A tensor (ellipsoidal) metric: smoothing tensor `T` with orthogonal columns, and `G = T⁻¹`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tensor<const D: usize> {
    t: Matrix<D>,
    g: Matrix<D>,
    extent: Real,
    min_axis: Real,
}

impl<const D: usize> Tensor<D>
where
    Const<D>: SpaceDim<D>,
{
    /// The isotropic tensor `h I`.
    pub fn isotropic(h: Real) -> Result<Self> {
        Self::from_matrix(Matrix::<D>::identity() * h)
    }

    /// From axis directions (need not be normalized; must be non-zero and mutually orthogonal)
    /// and positive semi-axis lengths.
    pub fn from_axes(directions: [Vector<D>; D], lengths: [Real; D]) -> Result<Self> {
        let mut t = Matrix::<D>::zeros();
        for (j, (d, &l)) in directions.iter().zip(lengths.iter()).enumerate() {
            if !(l.is_finite() && l > 0.0) {
                return Err(Error::metric(
                    None,
                    format!("axis {j} has length {l}; lengths must be positive and finite"),
                ));
            }
            if !(LENGTH_RANGE.0..=LENGTH_RANGE.1).contains(&l) {
                return Err(Error::metric(
                    None,
                    format!(
                        "axis {j} has length {l:e}, outside [{:e}, {:e}] (squared lengths would overflow or underflow; rescale the data)",
                        LENGTH_RANGE.0, LENGTH_RANGE.1
                    ),
                ));
            }
            let n = d.norm();
            if !n.is_finite() || d.iter().any(|v| !v.is_finite()) {
                return Err(Error::metric(None, format!("axis {j} direction is not finite")));
            }
            if n == 0.0 {
                return Err(Error::metric(None, format!("axis {j} direction is zero")));
            }
            t.set_column(j, &(d * (l / n)));
        }
        Self::from_matrix(t)
    }

    /// From the `D²` entries of a smoothing tensor as users write them: orthogonal columns are
    /// the semi-axes ([`Tensor::from_matrix`]); else a symmetric positive definite `T` (the form
    /// `R L Rᵀ` of the same ellipse, and `M^{-1/2}` of its metric) gives them as its eigenvectors
    /// times its eigenvalues.
    pub fn from_entries(t: Matrix<D>) -> Result<Self> {
        match Self::from_matrix(t) {
            Ok(m) => Ok(m),
            Err(first) => {
                let scale = t.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
                let asym = (t - t.transpose()).iter().fold(0.0_f64, |a, v| a.max(v.abs()));
                if scale > 0.0 && asym <= 1e-10 * scale {
                    let (vals, vecs) = <Const<D> as SpaceDim<D>>::symmetric_eigen(&(0.5 * (t + t.transpose())));
                    if vals[D - 1] <= 0.0 {
                        return Err(Error::metric(
                            None,
                            format!("the symmetric tensor is not positive definite (eigenvalue {:.3e})", vals[D - 1]),
                        ));
                    }
                    let dirs: [Vector<D>; D] = std::array::from_fn(|j| vecs.column(j).into_owned());
                    let lengths: [Real; D] = std::array::from_fn(|j| vals[j]);
                    Self::from_axes(dirs, lengths)
                } else {
                    Err(first)
                }
            }
        }
    }

    /// From the smoothing tensor itself: the columns of `t` are the semi-axes. They must be finite,
    /// non-zero and mutually orthogonal (relative tolerance [`ORTHOGONALITY_TOLERANCE`]), with an
    /// anisotropy ratio of at most [`MAX_ANISOTROPY`].
    pub fn from_matrix(t: Matrix<D>) -> Result<Self> {
        if let Some(v) = t.iter().find(|v| !v.is_finite()) {
            return Err(Error::metric(None, format!("tensor entry {v} is not finite")));
        }
        let (lo, hi) = LENGTH_RANGE;
        if let Some(v) = t.iter().find(|v| v.abs() > hi) {
            return Err(Error::metric(
                None,
                format!(
                    "tensor entry {v:e} exceeds the largest length {hi:e} (squared lengths would overflow; rescale the data)"
                ),
            ));
        }
        let norms: [Real; D] = std::array::from_fn(|j| t.column(j).norm());
        for (j, &n) in norms.iter().enumerate() {
            if n == 0.0 {
                return Err(Error::metric(None, format!("axis {j} has zero length")));
            }
            if n < lo {
                return Err(Error::metric(
                    None,
                    format!("axis {j} has length {n:e}, below the smallest length {lo:e} (rescale the data)"),
                ));
            }
        }
        for i in 0..D {
            for j in (i + 1)..D {
                let cos = t.column(i).dot(&t.column(j)) / (norms[i] * norms[j]);
                if cos.abs() > ORTHOGONALITY_TOLERANCE {
                    return Err(Error::metric(None, format!("axes {i} and {j} are not orthogonal (cosine {cos:.3e})")));
                }
            }
        }
        let extent = norms.iter().cloned().fold(0.0, Real::max);
        let min_axis = norms.iter().cloned().fold(Real::INFINITY, Real::min);
        if extent / min_axis > MAX_ANISOTROPY {
            return Err(Error::metric(
                None,
                format!("anisotropy ratio {:.3e} exceeds {MAX_ANISOTROPY:.0e}", extent / min_axis),
            ));
        }
        // G = L⁻¹ Rᵀ for T = R L: row j of G is column j of T divided by its squared length.
        let g = Matrix::<D>::from_fn(|r, c| t[(c, r)] / (norms[r] * norms[r]));
        Ok(Tensor { t, g, extent, min_axis })
    }

    /// From a symmetric positive definite metric `M = Gᵀ G`: axes are M's eigenvectors and the
    /// semi-axis lengths its eigenvalues to the power −1/2.
    pub fn from_metric(m: Matrix<D>) -> Result<Self> {
        if let Some(v) = m.iter().find(|v| !v.is_finite()) {
            return Err(Error::metric(None, format!("metric entry {v} is not finite")));
        }
        let scale = m.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        let asym = (m - m.transpose()).iter().fold(0.0_f64, |a, v| a.max(v.abs()));
        if scale == 0.0 {
            return Err(Error::metric(None, "the metric is zero (lengths beyond the representable range?)"));
        }
        if asym > 1e-10 * scale {
            return Err(Error::metric(
                None,
                format!("the metric is not symmetric (asymmetry {asym:.3e} of {scale:.3e})"),
            ));
        }
        let (vals, vecs) = <Const<D> as SpaceDim<D>>::symmetric_eigen(&(0.5 * (m + m.transpose())));
        let lmin = vals[D - 1];
        if lmin <= 0.0 {
            return Err(Error::metric(None, format!("metric is not positive definite (eigenvalue {lmin:.3e})")));
        }
        let lengths: [Real; D] = std::array::from_fn(|j| 1.0 / vals[j].sqrt());
        let dirs: [Vector<D>; D] = std::array::from_fn(|j| vecs.column(j).into_owned());
        Self::from_axes(dirs, lengths)
    }

    /// The metric `M = Gᵀ G`.
    pub fn metric(&self) -> Matrix<D> {
        self.g.transpose() * self.g
    }

    /// Semi-axis lengths and unit directions, sorted by decreasing length.
    pub fn axes(&self) -> ([Real; D], [Vector<D>; D]) {
        let mut order: [usize; D] = std::array::from_fn(|i| i);
        let norms: [Real; D] = std::array::from_fn(|j| self.t.column(j).norm());
        order.sort_by(|&a, &b| norms[b].total_cmp(&norms[a]));
        (std::array::from_fn(|i| norms[order[i]]), std::array::from_fn(|i| self.t.column(order[i]) / norms[order[i]]))
    }

    /// Ratio of the longest to the shortest semi-axis.
    pub fn anisotropy(&self) -> Real {
        self.extent / self.min_axis
    }
}

impl<const D: usize> Kernel<D> for Tensor<D>
where
    Const<D>: SpaceDim<D>,
{
    const ISOTROPIC: bool = false;
    #[inline(always)]
    fn to_reference(&self, dx: &Vector<D>) -> Vector<D> {
        self.g * dx
    }
    fn frame(&self) -> Matrix<D> {
        self.g
    }
    fn smoothing_tensor(&self) -> Matrix<D> {
        self.t
    }
    fn extent(&self) -> Real {
        self.extent
    }
    fn min_axis(&self) -> Real {
        self.min_axis
    }
    fn half_widths(&self) -> [Real; D] {
        std::array::from_fn(|k| self.t.row(k).norm())
    }
    fn scaled(&self, s: Real) -> Self {
        Tensor { t: self.t * s, g: self.g / s, extent: self.extent * s, min_axis: self.min_axis * s }
    }
    fn from_metric(m: &Matrix<D>) -> Result<Self> {
        Tensor::from_metric(*m)
    }
}

impl crate::dist::Pack for Iso {
    const WORDS: usize = 1;
    fn pack(&self, out: &mut Vec<Real>) {
        out.push(self.h);
    }
    fn unpack(words: &[Real]) -> Self {
        Iso { h: words[0] }
    }
}

impl<const D: usize> crate::dist::Pack for Tensor<D>
where
    Const<D>: SpaceDim<D>,
{
    // T and G (both, so that nothing is recomputed), the extent and the shortest axis.
    const WORDS: usize = 2 * D * D + 2;
    fn pack(&self, out: &mut Vec<Real>) {
        out.extend(self.t.iter());
        out.extend(self.g.iter());
        out.push(self.extent);
        out.push(self.min_axis);
    }
    fn unpack(words: &[Real]) -> Self {
        let n = D * D;
        Tensor {
            t: Matrix::<D>::from_column_slice(&words[..n]),
            g: Matrix::<D>::from_column_slice(&words[n..2 * n]),
            extent: words[2 * n],
            min_axis: words[2 * n + 1],
        }
    }
}
