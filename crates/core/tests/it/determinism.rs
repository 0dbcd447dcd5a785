//! Results are bitwise identical with 1 and 2 rayon threads: neighbour lists, stencil weights,
//! diagnostics and applied derivatives.

use aniso_particles::prelude::*;

fn run(threads: usize) -> (Vec<u32>, Vec<u64>, Vec<u64>, Vec<u64>) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let (pts, h) = sample::distorted_grid::<3>(22, 0.0, 1.0, 0.3, 21).unwrap();
        let t = sample::random_tensors::<3>(pts.len(), 1.2 * h, 5.0, 22).unwrap();
        let set = ParticleSet::new(pts, t).unwrap();
        let mut dcpse = DcPse::with_kernel(2, Kernel::with_expected_support(3, 50.0).unwrap()).unwrap();
        dcpse.fallback = aniso_particles::dcpse::SupportFallback::Widen { factor: 1.25, max_rounds: 10 };
        let mut ops = Operator::<3>::gradient();
        ops.push(Operator::laplacian());
        let st = dcpse.stencils(&set, &ops, None).unwrap();
        let u: Vec<f64> = set.positions().iter().map(|p| (p[0] * 3.0).sin() * p[1] + p[2]).collect();
        let out: Vec<u64> = st.apply_all(&u).unwrap().concat().iter().map(|v| v.to_bits()).collect();
        let w: Vec<u64> = st
            .stencils
            .iter()
            .flat_map(|s| s.weights().iter().chain(s.diagonal().unwrap()))
            .map(|v| v.to_bits())
            .collect();
        let c: Vec<u64> = st.diagnostics.condition.iter().map(|v| v.to_bits()).collect();
        (st.stencils[0].neighbors().indices().to_vec(), w, c, out)
    })
}

#[test]
fn one_and_two_threads_agree_bitwise() {
    let a = run(1);
    let b = run(2);
    assert!(a.0 == b.0, "neighbour lists differ");
    assert!(a.1 == b.1, "stencil weights differ");
    assert!(a.2 == b.2, "condition estimates differ");
    assert!(a.3 == b.3, "applied derivatives differ");
}
