//! Criterion benchmarks of self-organization: the pair energy with its gradient, one iteration of
//! each minimizer, and one full outer iteration of Algorithm 1, over D ∈ {2, 3}, N = 10⁴…10⁶
//! (3D to 3·10⁵; dense BFGS only where its (D N)² matrix fits its memory bound, so at 2 500), isotropic and anisotropic metrics,
//! reported as particles per second.
//!
//! `cargo bench --bench organize` (all), or e.g. `cargo bench --bench organize -- "energy/2D"`.

use std::hint::black_box;

use aniso_particles::monitor::{GradientAligned, Isotropic, Resolution};
use aniso_particles::neighbors::PeriodicBox;
use aniso_particles::optim::{
    Backtracking, Bfgs, Lbfgs, MinimizeOptions, Minimizer, NonlinearCg, Objective, SteepestDescent, StrongWolfe,
};
use aniso_particles::organize::{Morse, OrganizeOptions, PairEnergy, SelfOrganizer};
use aniso_particles::prelude::*;
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::Const;
use paper::experiments::{lattice_start, ridge};

fn energy_and_minimizers<const D: usize, M: Kernel<D>>(c: &mut Criterion, label: &str, set: &ParticleSet<D, M>)
where
    Const<D>: SpaceDim<D>,
{
    let n = set.len();
    let domain = PeriodicBox::new([0.0; D], [1.0; D], [false; D]).expect("box");
    let pairs = NeighborList::gather(set, 2.6, None).expect("pairs").symmetrized().expect("symmetric");
    let x0: Vec<f64> = set.positions().iter().flat_map(|p| p.iter().copied()).collect();
    let mut g = c.benchmark_group(format!("energy/{D}D/{label}"));
    g.throughput(Throughput::Elements(n as u64));
    g.sample_size(10);
    let mut e = PairEnergy::new(set.metrics(), &pairs, Some(&domain), Morse::new(2.0).expect("morse"), 0.3).expect("e");
    let mut grad = vec![0.0; x0.len()];
    g.bench_function(BenchmarkId::new("value+gradient", n), |b| {
        b.iter(|| black_box(e.value_and_gradient(&x0, &mut grad)))
    });
    g.finish();

    let mut g = c.benchmark_group(format!("minimizer-iteration/{D}D/{label}"));
    g.throughput(Throughput::Elements(n as u64));
    g.sample_size(10);
    let one = MinimizeOptions { max_iterations: 1, gradient_tolerance: 0.0, value_tolerance: 0.0 };
    fn iterate<Mn: Minimizer, O: Objective>(m: &mut Mn, e: &mut O, x0: &[f64], opts: &MinimizeOptions) {
        m.reset();
        let mut x = x0.to_vec();
        black_box(m.minimize(e, &mut x, opts, &mut ()).expect("step"));
    }
    let mut sd = SteepestDescent::new(Backtracking::default());
    g.bench_function(BenchmarkId::new("steepest-descent", n), |b| b.iter(|| iterate(&mut sd, &mut e, &x0, &one)));
    let mut cg = NonlinearCg::new(StrongWolfe::for_cg());
    g.bench_function(BenchmarkId::new("nonlinear-cg", n), |b| b.iter(|| iterate(&mut cg, &mut e, &x0, &one)));
    let mut lb = Lbfgs::new(Backtracking::default());
    g.bench_function(BenchmarkId::new("l-bfgs", n), |b| b.iter(|| iterate(&mut lb, &mut e, &x0, &one)));
    // Dense BFGS holds a (D N)² matrix: only where it fits its memory bound.
    let mut bf = Bfgs::new(Backtracking::default());
    if (D * n).pow(2) * std::mem::size_of::<f64>() <= bf.max_bytes {
        g.bench_function(BenchmarkId::new("bfgs", n), |b| b.iter(|| iterate(&mut bf, &mut e, &x0, &one)));
    }
    g.finish();
}

/// One outer iteration of Algorithm 1 (derivatives, monitor, coarsening, removal, insertion,
/// lists, metric interpolation, 5 minimizer steps, the final passes and the field interpolation)
/// on the paper's ridge, from lattices of 1.6·10³, 10⁴ and 10⁵ particles with `Dmax` scaled to
/// the lattice spacing.
fn outer_iteration(c: &mut Criterion) {
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).expect("box");
    let mut opts = OrganizeOptions::new(domain);
    opts.max_outer = 1;
    for n_axis in [40, 100, 316] {
        let start = lattice_start::<2>(n_axis, |x| ridge(x).0).expect("start");
        let res = Resolution::new(0.001, 2.0 / n_axis as f64, 2.0).expect("res");
        let mut g = c.benchmark_group("outer-iteration/2D/ridge");
        g.throughput(Throughput::Elements(start.len() as u64));
        g.sample_size(10);
        let mut iso = SelfOrganizer::new(Isotropic { resolution: res }, Lbfgs::new(Backtracking::default()), opts);
        g.bench_function(BenchmarkId::new("iso", start.len()), |b| {
            b.iter(|| black_box(iso.run(&start, "u", &mut ()).expect("run")))
        });
        let mut an =
            SelfOrganizer::new(GradientAligned::new(res, 5.0).expect("m"), Lbfgs::new(Backtracking::default()), opts);
        g.bench_function(BenchmarkId::new("aniso", start.len()), |b| {
            b.iter(|| black_box(an.run(&start, "u", &mut ()).expect("run")))
        });
        g.finish();
    }
}

fn benches(c: &mut Criterion) {
    // 2 500 particles: the size at which dense BFGS is also measured.
    for n_axis in [50, 100, 316, 1000] {
        let (i, a) = paper::experiments::benchmark_sets::<2>(n_axis).expect("sets");
        energy_and_minimizers(c, "iso", &i);
        energy_and_minimizers(c, "aniso", &a);
    }
    for n_axis in [22, 46, 67] {
        let (i, a) = paper::experiments::benchmark_sets::<3>(n_axis).expect("sets");
        energy_and_minimizers(c, "iso", &i);
        energy_and_minimizers(c, "aniso", &a);
    }
    outer_iteration(c);
}

criterion_group!(organize_benches, benches);
criterion_main!(organize_benches);
