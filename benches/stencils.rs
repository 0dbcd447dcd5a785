//! Criterion benchmarks of the foundation: neighbour lists (supports by count against the radius
//! search at the same mean support), stencil construction (gradient, Laplacian and Hessian at
//! orders 1–3; the support search included, as a user pays it; the gradient also rebuilt into the
//! buffers of the build before, `neighbors+stencil/reusing`) and stencil application, over
//! D ∈ {2, 3}, N from 10⁴ to 10⁶ (3D to 3·10⁵), isotropic and anisotropic, reported as particles
//! per second.
//!
//! `supports/count/search-order` is the search by count on the set put in the search's own order
//! ([`search_order`](aniso_particles::neighbors::search_order)). `derivatives` is
//! [`DcPse::derivatives`] (the gradient's values in one call) against `stencils+apply_all`, on the
//! set as given and shuffled.
//!
//! `cargo bench --bench stencils` (all), or e.g. `cargo bench --bench stencils -- "2D/iso"`,
//! `cargo bench --bench stencils -- "laplacian/r3"`, `cargo bench --bench stencils -- supports`.

use std::hint::black_box;

use aniso_particles::dcpse::{Support, SupportFallback};
use aniso_particles::kernel::default_count;
use aniso_particles::neighbors::CountRule;
use aniso_particles::prelude::*;
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::Const;

fn dcpse<const D: usize>() -> DcPse
where
    Const<D>: SpaceDim<D>,
{
    dcpse_for(2)
}

fn dcpse_for(order: usize) -> DcPse {
    let mut d = DcPse::new(order).expect("dcpse");
    d.fallback = SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
    d
}

fn bench_set<const D: usize, M: Kernel<D>>(c: &mut Criterion, label: &str, set: &ParticleSet<D, M>)
where
    Const<D>: SpaceDim<D>,
{
    let n = set.len();
    let d = dcpse::<D>();
    let ops = Derivative::<D>::gradient();
    let mut g = c.benchmark_group(format!("{D}D/{label}"));
    g.throughput(Throughput::Elements(n as u64));
    g.sample_size(10);
    // Supports by count (the default) against the radius search at the same N and the same mean
    // support: the radius that encloses, on average, as many neighbours as the count rule gives.
    let m = Derivative::<D>::dx().basis(2, true).expect("basis").len();
    let rule = CountRule { k: default_count(D, m), tie: Support::TIE };
    let counted = NeighborList::by_count(set, rule, None).expect("count");
    let mean = counted.list.support_stats().mean;
    // The cut-off whose mean support equals the count rule's (walls thin the radius rule's
    // supports): a few secant steps on mean(cut-off) ∝ cut-off^D.
    let omega = <Const<D> as SpaceDim<D>>::UNIT_BALL_VOLUME;
    let mut cutoff = (mean / omega).powf(1.0 / D as f64);
    let mut radius_mean = 0.0;
    for _ in 0..4 {
        radius_mean = NeighborList::gather(set, cutoff, None).expect("list").support_stats().mean;
        cutoff *= (mean / radius_mean).powf(1.0 / D as f64);
    }
    eprintln!(
        "{D}D/{label} N = {n}: count k = {} (mean {mean:.1}), radius {cutoff:.3} (mean {radius_mean:.1})",
        rule.k
    );
    g.bench_with_input(BenchmarkId::new("supports/count", n), set, |b, s| {
        b.iter(|| black_box(NeighborList::by_count(s, rule, None).expect("count")))
    });
    // The same set put in the search's own order once (`search_order`, what `derive` does): rows
    // found ascending, no sort.
    let ordered = set
        .reordered(&aniso_particles::neighbors::search_order(set.positions(), set.metrics(), rule.k).expect("order"))
        .expect("reordered");
    g.bench_with_input(BenchmarkId::new("supports/count/search-order", n), &ordered, |b, s| {
        b.iter(|| black_box(NeighborList::by_count(s, rule, None).expect("count")))
    });
    g.bench_with_input(BenchmarkId::new("supports/radius", n), set, |b, s| {
        b.iter(|| black_box(NeighborList::gather(s, cutoff, None).expect("list")))
    });
    g.bench_with_input(BenchmarkId::new("neighbors+stencil", n), set, |b, s| {
        b.iter(|| black_box(d.stencils(s, &ops, None).expect("stencils")))
    });
    // The same into the buffers of the build before, as a time stepper rebuilds.
    let mut spare = aniso_particles::spare::Spare::new();
    g.bench_with_input(BenchmarkId::new("neighbors+stencil/reusing", n), set, |b, s| {
        b.iter(|| {
            let st = d.stencils_reusing(s, &ops, None, &mut spare).expect("stencils");
            spare.keep(black_box(st));
        })
    });
    for order in 1..=3 {
        for (name, family) in [
            ("gradient", Derivative::<D>::gradient()),
            ("laplacian", vec![Derivative::laplacian()]),
            ("hessian", Derivative::hessian()),
        ] {
            let dd = dcpse_for(order);
            g.bench_with_input(BenchmarkId::new(format!("build/{name}/r{order}"), n), set, |b, s| {
                b.iter(|| black_box(dd.stencils(s, &family, None).expect("stencils")))
            });
        }
    }
    let st = d.stencils(set, &ops, None).expect("stencils");
    let u: Vec<f64> = set.positions().iter().map(|p| p[0].sin() + p[1]).collect();
    let mut out = vec![0.0; n];
    g.bench_with_input(BenchmarkId::new("apply", n), &u, |b, u| {
        b.iter(|| st.stencils[0].apply(black_box(u), &mut out).expect("apply"))
    });
    // The values in one call (`DcPse::derivatives`: search, build and apply in the search order,
    // the values put back) against the two stages, on the set as given and shuffled (seeded).
    g.bench_with_input(BenchmarkId::new("stencils+apply_all", n), &u, |b, u| {
        b.iter(|| black_box(d.stencils(set, &ops, None).expect("stencils").apply_all(u).expect("apply")))
    });
    g.bench_with_input(BenchmarkId::new("derivatives", n), &u, |b, u| {
        b.iter(|| black_box(d.derivatives(set, &ops, u, None).expect("derivatives")))
    });
    let perm = sample::shuffled((0..n).collect::<Vec<usize>>(), 5);
    let shuffled = set.reordered(&perm).expect("shuffled");
    let us: Vec<f64> = perm.iter().map(|&p| u[p]).collect();
    g.bench_with_input(BenchmarkId::new("stencils+apply_all/shuffled", n), &us, |b, u| {
        b.iter(|| black_box(d.stencils(&shuffled, &ops, None).expect("stencils").apply_all(u).expect("apply")))
    });
    g.bench_with_input(BenchmarkId::new("derivatives/shuffled", n), &us, |b, u| {
        b.iter(|| black_box(d.derivatives(&shuffled, &ops, u, None).expect("derivatives")))
    });
    g.finish();
}

fn grid<const D: usize>(c: &mut Criterion, sizes: &[usize])
where
    Const<D>: SpaceDim<D>,
{
    for &n_axis in sizes {
        let (iso, aniso) = paper::experiments::benchmark_sets::<D>(n_axis).expect("sets");
        bench_set(c, "iso", &iso);
        bench_set(c, "aniso", &aniso);
    }
}

fn benches(c: &mut Criterion) {
    grid::<2>(c, &[100, 316, 1000]);
    grid::<3>(c, &[22, 46, 67]);
}

criterion_group!(stencil_benches, benches);
criterion_main!(stencil_benches);
