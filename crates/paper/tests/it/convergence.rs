//! Convergence on distorted grids: the measured slope of the error against h is at least the
//! design order r less 0.25 (and not more than 0.5 above it) for ∂x and ∂xx, r = 1, 2, 3,
//! isotropic and anisotropic, 2D and 3D (METHOD §4.1, §7.1), on a smooth function at test-sized N
//! (h halved once), with the default supports by count.
//!
//! The slope is that of the relative RMS error over the interior. The max error over a randomly
//! distorted grid also falls at the design rate, but the maximum over 4× (2D) or 8× (3D) more
//! random neighbourhoods samples further into the tail of the per-particle error constants, which
//! biases a two-point slope by up to about 0.5 at these sizes; the `convergence` example prints
//! both norms over longer refinement sequences.

use nalgebra::Const;
use paper::experiments::{TestFunction, rate};
use paper::fixed::{Fixed, convergence_row};

fn study<const D: usize>(n: (usize, usize), aniso: bool)
where
    Const<D>: Fixed<D>,
{
    for order in 1..=3 {
        let a = convergence_row::<D>(TestFunction::Smooth, order, aniso, n.0, 100).unwrap();
        let b = convergence_row::<D>(TestFunction::Smooth, order, aniso, n.1, 101).unwrap();
        let sx = rate((a.h, b.h), (a.dx_rms, b.dx_rms));
        let sxx = rate((a.h, b.h), (a.dxx_rms, b.dxx_rms));
        let label = format!(
            "{D}D {} r={order}: dx {:.2e}->{:.2e} slope {sx:.2}; dxx {:.2e}->{:.2e} slope {sxx:.2}",
            if aniso { "aniso" } else { "iso" },
            a.dx_rms,
            b.dx_rms,
            a.dxx_rms,
            b.dxx_rms
        );
        // At least the design order less 0.25; at most 0.5 above it (coarse levels can be
        // pre-asymptotic, faster than the design rate, but not by a whole order).
        let r = order as f64;
        for slope in [sx, sxx] {
            assert!(slope >= r - 0.25 && slope <= r + 0.5, "{label}");
        }
        assert!(b.dx_max < a.dx_max || order == 1, "{label}: max error of dx did not fall");
    }
}

#[test]
fn convergence_2d_isotropic() {
    study::<2>((40, 80), false);
}

#[test]
fn convergence_2d_anisotropic() {
    study::<2>((40, 80), true);
}

#[test]
fn convergence_3d_isotropic() {
    study::<3>((14, 28), false);
}

#[test]
fn convergence_3d_anisotropic() {
    study::<3>((14, 28), true);
}
