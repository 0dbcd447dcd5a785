//! The neighbour need at walls (`organize::adapt`): the part of a neighbourhood ellipsoid inside
//! the box against Monte Carlo for random rotated tensors near one wall (where the closed form is
//! exact) and axis-aligned ones near corners (where the product over walls is an approximation,
//! bounded here), the exact quarter and eighth on a corner, and a need that is continuous, monotone towards the interior
//! and `N*` wherever the ellipsoid lies inside.

use aniso_particles::organize::adapt::{needed_neighbors, neighbourhood_inside_fraction};
use aniso_particles::prelude::*;
use rand::Rng;

use crate::common::rng;

/// A random rotation (Gram–Schmidt of random vectors) and axis lengths in `[h/1.5, 1.5h]`.
fn random_tensor<const D: usize>(h: f64, r: &mut impl Rng) -> Tensor<D>
where
    Const<D>: SpaceDim<D>,
{
    let mut dirs: Vec<Vector<D>> = Vec::new();
    while dirs.len() < D {
        let mut v = Vector::<D>::from_fn(|_, _| r.random_range(-1.0..1.0));
        for d in &dirs {
            v -= *d * d.dot(&v);
        }
        if v.norm() > 0.1 {
            dirs.push(v.normalize());
        }
    }
    let lengths = std::array::from_fn(|_| h * r.random_range(1.0 / 1.5..1.5));
    Tensor::from_axes(std::array::from_fn(|k| dirs[k]), lengths).unwrap()
}

/// The inside fraction of `{x + r* T z : |z| < 1}` by `n` uniform samples of the unit ball.
fn monte_carlo<const D: usize, M: Kernel<D>>(
    x: &[f64; D],
    m: &M,
    r_star: f64,
    domain: &PeriodicBox<D>,
    n: usize,
    r: &mut impl Rng,
) -> f64
where
    Const<D>: SpaceDim<D>,
{
    let t = m.smoothing_tensor() * r_star;
    let (lo, hi, per) = (domain.lo(), domain.hi(), domain.periodic());
    let (mut drawn, mut inside) = (0, 0);
    while drawn < n {
        let z = Vector::<D>::from_fn(|_, _| r.random_range(-1.0..1.0));
        if z.norm_squared() >= 1.0 {
            continue;
        }
        drawn += 1;
        let y = Vector::<D>::from(*x) + t * z;
        if (0..D).all(|k| per[k] || (y[k] >= lo[k] && y[k] <= hi[k])) {
            inside += 1;
        }
    }
    inside as f64 / n as f64
}

/// Four binomial standard deviations of an `n`-sample estimate, at least 1e-3.
fn tolerance(f: f64, n: usize) -> f64 {
    (4.0 * (f * (1.0 - f) / n as f64).sqrt()).max(1e-3)
}

fn single_wall_is_exact_for_rotated_tensors<const D: usize>(seed: u64)
where
    Const<D>: SpaceDim<D>,
{
    let mut r = rng(seed);
    let domain = PeriodicBox::<D>::new([0.0; D], [1.0; D], [false; D]).unwrap();
    let (h, r_star, n) = (0.05, 2.0, 100_000);
    for case in 0..12 {
        let m = random_tensor::<D>(h, &mut r);
        let k = case % D;
        // Every coordinate mid-box but one, at a distance from its wall between −0.2 and 1.2
        // reaches of the ellipsoid (outside the box counts too: the organizer can overshoot).
        let reach = r_star * m.half_widths()[k];
        let mut x = [0.5; D];
        x[k] = r.random_range(-0.2..1.2) * reach;
        let f = neighbourhood_inside_fraction(&x, &m, r_star, &domain);
        let mc = monte_carlo(&x, &m, r_star, &domain, n, &mut r);
        assert!((f - mc).abs() < tolerance(f, n), "{D}D case {case}: closed form {f:.4}, Monte Carlo {mc:.4}");
    }
}

#[test]
fn one_wall_2d_and_3d() {
    single_wall_is_exact_for_rotated_tensors::<2>(11);
    single_wall_is_exact_for_rotated_tensors::<3>(12);
}

fn corners_of_axis_aligned_ellipsoids<const D: usize>(seed: u64) -> f64
where
    Const<D>: SpaceDim<D>,
{
    let mut r = rng(seed);
    let domain = PeriodicBox::<D>::new([0.0; D], [1.0; D], [false; D]).unwrap();
    let (r_star, n) = (2.0, 50_000);
    let dirs = || std::array::from_fn(|k| Vector::<D>::from_fn(|i, _| if i == k { 1.0 } else { 0.0 }));
    let m = Tensor::from_axes(dirs(), std::array::from_fn(|_| 0.05 * r.random_range(1.0 / 1.5..1.5))).unwrap();
    let hw = m.half_widths();
    // The ellipsoid's centre on a grid near the upper corner, from 0.1 reaches outside to 1.1
    // inside along every axis: the largest difference to Monte Carlo.
    let steps = if D == 2 { 12 } else { 6 };
    let mut worst: f64 = 0.0;
    for code in 0..(steps + 1usize).pow(D as u32) {
        let x: [f64; D] = std::array::from_fn(|k| {
            let i = (code / (steps + 1).pow(k as u32)) % (steps + 1);
            1.0 - (-0.1 + 1.2 * i as f64 / steps as f64) * r_star * hw[k]
        });
        let f = neighbourhood_inside_fraction(&x, &m, r_star, &domain);
        let mc = monte_carlo(&x, &m, r_star, &domain, n, &mut r);
        worst = worst.max((f - mc).abs() - tolerance(f, n));
    }
    // On the corner itself: a quarter in 2D, an eighth in 3D, for any axis lengths.
    let m = Tensor::from_axes(dirs(), std::array::from_fn(|k| 0.03 + 0.02 * k as f64)).unwrap();
    let f = neighbourhood_inside_fraction(&[0.0; D], &m, r_star, &domain);
    assert!((f - 0.5f64.powi(D as i32)).abs() < 1e-14, "{D}D corner: {f}");
    // Periodic axes count as inside.
    let periodic = PeriodicBox::<D>::fully_periodic([0.0; D], [1.0; D]).unwrap();
    assert_eq!(neighbourhood_inside_fraction(&[0.0; D], &m, r_star, &periodic), 1.0);
    worst
}

#[test]
fn corners_2d_and_3d() {
    let w2 = corners_of_axis_aligned_ellipsoids::<2>(21);
    let w3 = corners_of_axis_aligned_ellipsoids::<3>(22);
    // The product treats the walls' segments as independent: exact on one wall and on the corner
    // itself, off by less than 0.02 (2D) and 0.03 (3D) near the corner (measured here: 0.007 and
    // 0.018 beyond four standard deviations of the estimate).
    eprintln!("product rule near a corner: worst excess over Monte Carlo noise {w2:.4} (2D), {w3:.4} (3D)");
    assert!(w2 < 0.02 && w3 < 0.03, "2D {w2:.4}, 3D {w3:.4}");
}

/// Along a line from a wall into the box the need rises by at most one per small step, never
/// falls, is `⌈N*/2⌉` on the wall, less than `N*` within half a reach and `N*` from one reach on; on the corner it is `N_abs` or
/// `⌈N*/2^D⌉`, whichever is larger.
fn need_along_a_line<const D: usize>(n_star: usize, n_abs: usize)
where
    Const<D>: SpaceDim<D>,
{
    let domain = PeriodicBox::<D>::new([0.0; D], [1.0; D], [false; D]).unwrap();
    let (h, r_star) = (0.02, 2.0);
    let reach = r_star * h;
    let steps = 400;
    let pos: Vec<[f64; D]> = (0..=steps)
        .map(|i| std::array::from_fn(|k| if k == 0 { 1.5 * reach * i as f64 / steps as f64 } else { 0.5 }))
        .collect();
    let met = vec![Iso::new(h).unwrap(); pos.len()];
    let need = needed_neighbors(&pos, &met, r_star, n_star, n_abs, &domain);
    assert_eq!(need[0], n_star.div_ceil(2), "{D}D: on the wall");
    for i in 1..need.len() {
        assert!(need[i] >= need[i - 1] && need[i] - need[i - 1] <= 1, "{D}D: step {i}: {} → {}", need[i - 1], need[i]);
        if pos[i][0] >= reach {
            assert_eq!(need[i], n_star, "{D}D: at {} reaches", pos[i][0] / reach);
        } else if pos[i][0] < 0.5 * reach {
            assert!(need[i] < n_star, "{D}D: within half a reach, at {}", pos[i][0] / reach);
        }
    }
    let corner = needed_neighbors(&[[0.0; D]], &met[..1], r_star, n_star, n_abs, &domain)[0];
    assert_eq!(corner, n_star.div_ceil(1 << D).max(n_abs), "{D}D corner");
}

#[test]
fn need_is_continuous_and_full_inside() {
    need_along_a_line::<2>(15, 6);
    need_along_a_line::<3>(25, 7);
    need_along_a_line::<3>(25, 10);
}
