//! Supports by count (METHOD §8) with the library's defaults, on point clouds generated here, none
//! of them a lattice aligned with the axes: a jittered grid in a random order, uniform random
//! points, two clusters with a gap, a thin strip (3D: a slab), each isotropic and with random
//! rotated tensors (lengths in [h/1.5, 1.5h]); ∂x, ∂xx and the Laplacian at orders 1–3.
//!
//! What is asserted, per case, over three resolutions (N ×4 in 2D, ×3.4 and ×3.4 in 3D):
//! no failure and no fallback; the observed order of the relative RMS error against the mean
//! spacing, and of its 99th percentile, at least r − 0.25, over the interior and over every
//! particle (corners, faces and the clusters' inner faces included); and no isolated failure
//! (every particle's error within 50× the 99th percentile). The max over N particles of
//! per-particle constants that vary at random (random points, random tensors) grows with N by
//! extreme-value statistics, so its slopes wander by up to about one order at these sizes whatever
//! the support size (measured in the `supports` example, factors 2–4, four resolutions to
//! N = 2.6·10⁵: RMS and p99 within 0.09 of r, max 0.3–0.8 below); the 99th percentile has no
//! such drift.

use aniso_particles::neighbors::{BruteForce, CountRule, NeighborList, NeighborSearch};
use aniso_particles::prelude::*;
use nalgebra::Const;
use paper::clouds::Cloud;
use paper::experiments::CloudSlopes;
use paper::fixed::{Fixed, cloud_level};

fn study<const D: usize>(sizes: &[usize])
where
    Const<D>: Fixed<D>,
{
    let mut failures = Vec::new();
    for cloud in Cloud::ALL {
        for aniso in [false, true] {
            for order in 1..=3 {
                let label = format!("{D}D {} {} r={order}", cloud.name(), if aniso { "aniso" } else { "iso" });
                let levels: Vec<_> = sizes
                    .iter()
                    .enumerate()
                    .map(|(l, &n)| {
                        // The strip holds 1/100 (2D) or 1/20 (3D) of the box: a quarter of the points
                        // keeps it 2 to 9 spacings thick.
                        let n = if cloud == Cloud::Strip && D == 2 { n / 4 } else { n };
                        cloud_level::<D>(cloud, n, aniso, order, 500 + l as u64, &|_| DcPse::new(order))
                            .unwrap_or_else(|e| panic!("{label}, N = {n}: {e}"))
                    })
                    .collect();
                for l in &levels {
                    assert_eq!(l.widened, 0, "{label}: {} supports widened", l.widened);
                }
                let s = CloudSlopes::of(&levels);
                let r = order as f64;
                let kinds = [
                    ("rms interior", s.rms_interior),
                    ("rms all", s.rms_all),
                    ("p99 interior", s.p99[0]),
                    ("p99 all", s.p99[1]),
                ];
                for (name, v) in kinds {
                    for (op, slope) in ["dx", "dxx", "lap"].iter().zip(v) {
                        if slope < r - 0.25 {
                            failures.push(format!("{label} {op} {name}: slope {slope:.2}"));
                        }
                    }
                }
                // No isolated failure: every particle's error within 50 times the 99th percentile
                // (measured at most 27 over these 432 case-levels).
                for l in &levels {
                    for (j, op) in ["dx", "dxx", "lap"].iter().enumerate() {
                        let ratio = l.max_all[j] / l.p99[1][j];
                        if !(ratio <= 50.0) {
                            failures.push(format!(
                                "{label} {op} N = {}: max error {:.2e} is {ratio:.0}× the 99th percentile",
                                l.n, l.max_all[j]
                            ));
                        }
                    }
                }
            }
        }
    }
    assert!(failures.is_empty(), "{} slopes below the bound:\n{}", failures.len(), failures.join("\n"));
}

#[test]
fn defaults_converge_on_clouds_2d() {
    study::<2>(&[2000, 8000, 32000]);
}

#[test]
fn defaults_converge_on_clouds_3d() {
    study::<3>(&[2000, 8000, 27000]);
}

/// Every support holds at least k = 2m + 4 neighbours, corners and the clusters' faces included,
/// and equals the brute-force k nearest in the particle's own metric (with the near-ties).
#[test]
fn count_supports_are_the_k_nearest_in_the_metric() {
    fn check<const D: usize>(cloud: Cloud, aniso: bool)
    where
        Const<D>: SpaceDim<D>,
    {
        let (pts, h) = cloud.points::<D>(1500, 7).unwrap();
        let rule = CountRule { k: 14, tie: 0.02 };
        let (fast, slow) = if aniso {
            let set =
                ParticleSet::new(pts.clone(), sample::random_tensors::<D>(pts.len(), h, 5.0, 8).unwrap()).unwrap();
            let brute = BruteForce::build(&pts).unwrap();
            (
                NeighborList::by_count(&set, rule, None).unwrap(),
                NeighborList::by_count_with(&brute, &set, rule, None).unwrap(),
            )
        } else {
            let set = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h).unwrap()).unwrap();
            let brute = BruteForce::build(&pts).unwrap();
            (
                NeighborList::by_count(&set, rule, None).unwrap(),
                NeighborList::by_count_with(&brute, &set, rule, None).unwrap(),
            )
        };
        assert_eq!(fast.list, slow.list, "{D}D {} {aniso}", cloud.name());
        assert_eq!(fast.radius, slow.radius);
        assert!(fast.list.support_stats().min >= rule.k);
        // By definition: the support is every point within (1 + δ) ρ_k, ρ_k the k-th distance.
        let m = if aniso {
            sample::random_tensors::<D>(pts.len(), h, 5.0, 8).unwrap()
        } else {
            vec![Tensor::isotropic(h).unwrap(); pts.len()]
        };
        for p in (0..pts.len()).step_by(37) {
            let mut d: Vec<(f64, u32)> = (0..pts.len())
                .filter(|&q| q != p)
                .map(|q| {
                    let dx = Vector::<D>::from_fn(|k, _| pts[p][k] - pts[q][k]);
                    (m[p].to_reference(&dx).norm(), q as u32)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0));
            let edge = (1.0 + rule.tie) * d[rule.k - 1].0;
            let mut want: Vec<u32> = d.iter().filter(|e| e.0 <= edge).map(|e| e.1).collect();
            want.sort_unstable();
            assert_eq!(fast.list.row(p), want.as_slice(), "{D}D {} particle {p}", cloud.name());
        }
    }
    for cloud in Cloud::ALL {
        for aniso in [false, true] {
            check::<2>(cloud, aniso);
            check::<3>(cloud, aniso);
        }
    }
}

/// The residual-moment estimate (METHOD §9) is the leading term of each particle's error: their
/// ratio is about 1 at most particles, on every cloud.
#[test]
fn error_estimates_track_the_true_errors() {
    use aniso_particles::dcpse::{Quality, estimate};
    use paper::experiments::cloud_field;
    for cloud in Cloud::ALL {
        for order in 1..=3 {
            let (pts, h) = cloud.points::<2>(8000, 3).unwrap();
            let set = ParticleSet::new(pts.clone(), sample::paper_tensors::<2>(pts.len(), h, 4).unwrap()).unwrap();
            let mut d = DcPse::new(order).unwrap();
            d.quality = Quality::Moments;
            let st = d.stencils(&set, &[Derivative::laplacian()], None).unwrap();
            let u: Vec<f64> = pts.iter().map(|p| cloud_field(p)[0]).collect();
            let got = st.stencils[0].apply_vec(&u).unwrap();
            let est = estimate::leading_term(&set, &st, &u, None).unwrap();
            let err: Vec<f64> = pts.iter().enumerate().map(|(i, p)| got[i] - cloud_field(p)[3]).collect();
            let emax = err.iter().fold(0.0_f64, |a, e| a.max(e.abs()));
            let mut ratio: Vec<f64> =
                (0..pts.len()).filter(|&i| err[i].abs() > 1e-2 * emax).map(|i| est[0][i] / err[i]).collect();
            ratio.sort_by(|a, b| a.total_cmp(b));
            let q = |f: f64| ratio[(f * ratio.len() as f64) as usize];
            let label =
                format!("{} r={order}: est/err p10 {:.2} p50 {:.2} p90 {:.2}", cloud.name(), q(0.1), q(0.5), q(0.9));
            assert!((0.9..1.1).contains(&q(0.5)) && q(0.1) > 0.5 && q(0.9) < 1.5, "{label}");
            let pmax = est[0].iter().fold(0.0_f64, |a, e| a.max(e.abs()));
            assert!((pmax / emax - 1.0).abs() < 0.25, "{label}: max estimate {pmax:.3e} against max error {emax:.3e}");
        }
    }
}
