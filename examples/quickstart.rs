//! The library in under 40 lines: anisotropic particles, a gradient stencil, its error.
use aniso_particles::dcpse::SupportFallback;
use aniso_particles::prelude::*;

fn main() -> Result<()> {
    // 100 × 100 particles on a distorted grid in [0, 1]², with seeded random ellipses of area h²
    // and anisotropy up to 4.
    let (points, h) = sample::distorted_grid::<2>(100, 0.0, 1.0, 0.25, 42)?;
    let tensors = sample::random_tensors::<2>(points.len(), h, 4.0, 7)?;
    let set = ParticleSet::new(points, tensors)?;

    // Order-2 DC-PSE, cut-off enclosing about 24 neighbours; wall particles that see too few
    // get a wider support (an opt-in fallback, reported in the diagnostics).
    let mut dcpse = DcPse::with_profile(2, Profile::with_expected_support(2, 24.0)?)?;
    dcpse.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    let grad = dcpse.stencils(&set, &Derivative::gradient(), None)?;

    // Differentiate u = sin(2πx) cos(2πy); compare with the exact ∂u/∂x.
    let tau = std::f64::consts::TAU;
    let u: Vec<f64> = set.positions().iter().map(|p| (tau * p[0]).sin() * (tau * p[1]).cos()).collect();
    let dudx = grad.stencils[0].apply_vec(&u)?;
    let (mut all, mut interior) = (0.0_f64, 0.0_f64);
    for (p, d) in set.positions().iter().zip(&dudx) {
        let e = (d - tau * (tau * p[0]).cos() * (tau * p[1]).cos()).abs();
        all = all.max(e);
        if p.iter().all(|c| (0.1..0.9).contains(c)) {
            interior = interior.max(e);
        }
    }
    let s = grad.diagnostics.summary(1);
    println!("N = {}, neighbours {}..{} (mean {:.1})", set.len(), s.support.min, s.support.max, s.support.mean);
    println!("max |du/dx error| {all:.3e}, interior {interior:.3e} (max |du/dx| = {tau:.3})");
    println!("worst condition estimate {:.1}, {} widened supports", s.cond_max, grad.diagnostics.widened.len());
    Ok(())
}
