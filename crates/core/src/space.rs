//! Spatial dimension as a const generic, sealed to `D ∈ {2, 3}`.
//!
//! Every generic item of the crate carries the single bound `where Const<D>: SpaceDim<D>`. What
//! nalgebra cannot do generically on `SMatrix<f64, D, D>` (determinant, inverse, the symmetric
//! eigen-decomposition) lives in the two concrete implementations of [`SpaceDim`], so a 2D run
//! never pays for 3D code paths and vice versa.

use nalgebra::{Const, SMatrix, SVector};

/// The floating-point type of the crate.
pub type Real = f64;
/// A point or displacement in `D` dimensions.
pub type Vector<const D: usize> = SVector<Real, D>;
/// A `D × D` matrix (smoothing tensors, metrics, rotations).
pub type Matrix<const D: usize> = SMatrix<Real, D, D>;

mod sealed {
    pub trait Sealed {}
    impl Sealed for nalgebra::Const<2> {}
    impl Sealed for nalgebra::Const<3> {}
}

/// The spatial dimensions the library supports: implemented for `Const<2>` and `Const<3>` only.
pub trait SpaceDim<const D: usize>: sealed::Sealed + Send + Sync + 'static {
    /// Volume of the unit ball, `π` in 2D and `4π/3` in 3D.
    const UNIT_BALL_VOLUME: Real;
    /// Determinant of a `D × D` matrix.
    fn determinant(m: &Matrix<D>) -> Real;
    /// Inverse of a `D × D` matrix, `None` when it is singular.
    fn inverse(m: &Matrix<D>) -> Option<Matrix<D>>;
    /// Eigen-decomposition of a symmetric matrix: eigenvalues sorted in decreasing order and the
    /// matching orthonormal eigenvectors as columns.
    fn symmetric_eigen(m: &Matrix<D>) -> (Vector<D>, Matrix<D>);
}

fn sorted_eigen<const D: usize>(values: Vector<D>, vectors: Matrix<D>) -> (Vector<D>, Matrix<D>) {
    let mut order: [usize; D] = std::array::from_fn(|i| i);
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let vals = Vector::<D>::from_fn(|i, _| values[order[i]]);
    let vecs = Matrix::<D>::from_fn(|r, c| vectors[(r, order[c])]);
    (vals, vecs)
}

impl SpaceDim<2> for Const<2> {
    const UNIT_BALL_VOLUME: Real = std::f64::consts::PI;
    fn determinant(m: &Matrix<2>) -> Real {
        m.determinant()
    }
    fn inverse(m: &Matrix<2>) -> Option<Matrix<2>> {
        m.try_inverse()
    }
    fn symmetric_eigen(m: &Matrix<2>) -> (Vector<2>, Matrix<2>) {
        let e = m.symmetric_eigen();
        sorted_eigen(e.eigenvalues, e.eigenvectors)
    }
}

impl SpaceDim<3> for Const<3> {
    const UNIT_BALL_VOLUME: Real = 4.0 * std::f64::consts::PI / 3.0;
    fn determinant(m: &Matrix<3>) -> Real {
        m.determinant()
    }
    fn inverse(m: &Matrix<3>) -> Option<Matrix<3>> {
        m.try_inverse()
    }
    fn symmetric_eigen(m: &Matrix<3>) -> (Vector<3>, Matrix<3>) {
        let e = m.symmetric_eigen();
        sorted_eigen(e.eigenvalues, e.eigenvectors)
    }
}

/// Converts a stored position to a nalgebra vector.
#[inline(always)]
pub fn vec_of<const D: usize>(p: &[Real; D]) -> Vector<D> {
    Vector::<D>::from(*p)
}
