//! Distributed stencils on 2 and 3 ranks (threads of this process; the same stages run on MPI
//! with the `mpi` feature, `.ci/mpi`) against one process holding every particle: the same
//! supports, row by row in the same order, and bitwise the same derivatives.

use aniso_particles::dist::{self, Comm, Decomposition, DistEvolved};
use aniso_particles::observe::StepInfo;
use aniso_particles::prelude::*;

use crate::common::random_points;

#[path = "../shared/distributed.rs"]
mod shared;

#[test]
fn stencils_match_one_process_bitwise_on_2_and_3_ranks() {
    for ranks in [2, 3] {
        let out = dist::threads(ranks, shared::cases);
        for (name, r) in &out[0] {
            let c = r.as_ref().unwrap_or_else(|e| panic!("{name}, {ranks} ranks: {e}"));
            assert_eq!(c.diff, 0.0, "{name}, {ranks} ranks: relative difference {:e}", c.diff);
            // Estimated errors (METHOD §9) on ranks: bitwise those of one process.
            assert_eq!(
                c.estimate_diff.unwrap_or(0.0),
                0.0,
                "{name}, {ranks} ranks: estimates differ by {:?}",
                c.estimate_diff
            );
            assert_eq!(c.estimate_diff.is_some(), name.contains("estimates"), "{name}: moments as asked");
            let most = shared::most_ghosts(name, ranks);
            assert!(
                c.ghost_fraction > 0.0 && c.ghost_fraction <= most,
                "{name}, {ranks} ranks: ghosts {}",
                c.ghost_fraction
            );
            // With supports by count the sampled width holds every support at once; a widened
            // radius-rule support reaches past r_c and takes a second build.
            let rounds = if name.contains("widened") { 2 } else { 1 };
            assert!(c.rounds >= 1 && c.rounds <= rounds, "{name}, {ranks} ranks: {} builds", c.rounds);
        }
    }
}

#[test]
fn a_failure_on_one_rank_stops_every_rank_with_the_global_number() {
    // A duplicate pair: the build fails where the pair is owned, and every rank returns.
    let mut pts = random_points::<2>(1500, 51);
    pts[1234] = pts[77];
    let metrics = vec![Iso::new(1.0).unwrap(); pts.len()];
    let dcpse = DcPse::new(2).unwrap();
    let out = dist::threads(2, |c| {
        let share: Vec<usize> = (c.rank()..pts.len()).step_by(2).collect();
        let pos: Vec<[f64; 2]> = share.iter().map(|&i| pts[i]).collect();
        let met: Vec<Iso> = share.iter().map(|&i| metrics[i]).collect();
        let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
        let dec = Decomposition::balanced(c, &pos, None).unwrap();
        let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[]).unwrap();
        dist::stencils(c, &dcpse, &dec, &owned.local, &[Derivative::dx()]).map(|_| ())
    });
    let texts: Vec<String> = out.iter().map(|r| r.as_ref().unwrap_err().to_string()).collect();
    assert!(texts.iter().any(|t| t.contains("77") || t.contains("1234")), "{texts:?}");
    assert!(out.iter().any(|r| matches!(r, Err(Error::OnRank { .. }))) || texts[0] == texts[1], "{texts:?}");
}

#[test]
fn stencils_of_some_particles_are_those_rows_of_the_whole_set() {
    let pts = random_points::<2>(2000, 61);
    let set = ParticleSet::new(pts.clone(), sample::random_tensors::<2>(2000, 0.03, 3.0, 62).unwrap()).unwrap();
    let dcpse = DcPse::new(2).unwrap();
    let ops = [Derivative::dx(), Derivative::laplacian()];
    let all = dcpse.stencils(&set, &ops, None).unwrap();
    let some: Vec<usize> = (0..2000).filter(|i| i % 7 == 3).collect();
    let st = dcpse.stencils_of(&set, &some, &ops, None).unwrap();
    let u: Vec<f64> = pts.iter().map(|x| x[0].exp() * x[1]).collect();
    for (a, b) in all.stencils.iter().zip(&st.stencils) {
        assert_eq!(b.rows_of().unwrap().len(), some.len());
        let (va, vb) = (a.apply_vec(&u).unwrap(), b.apply_vec(&u).unwrap());
        let (ca, cb) = (a.to_csr(), b.to_csr());
        for (i, &p) in some.iter().enumerate() {
            assert_eq!(va[p], vb[i], "row of particle {p}");
            let row = |c: &aniso_particles::dcpse::CsrMatrix, r: usize| {
                (
                    c.col_indices[c.row_offsets[r]..c.row_offsets[r + 1]].to_vec(),
                    c.values[c.row_offsets[r]..c.row_offsets[r + 1]].to_vec(),
                )
            };
            assert_eq!(row(&ca, p), row(&cb, i), "CSR row of particle {p} (the diagonal at its column)");
        }
    }
    // Unsorted or out-of-range targets are refused.
    assert!(dcpse.stencils_of(&set, &[5, 3], &ops, None).is_err());
    assert!(dcpse.stencils_of(&set, &[1999, 2000], &ops, None).is_err());
}

#[test]
fn rebalancing_after_insertion_evens_the_counts_and_keeps_every_particle() {
    // 3 000 random points on 3 ranks; then rank 0 refines its box (a new particle beside each of
    // its own, numbered after the others), as insertion would: rank 0 holds twice its share.
    let pts = random_points::<2>(3000, 61);
    let f = |x: &[f64; 2]| (5.0 * x[0]).sin() + x[1] * x[1];
    let out = dist::threads(3, |c| {
        let share: Vec<usize> = (c.rank()..pts.len()).step_by(3).collect();
        let pos: Vec<[f64; 2]> = share.iter().map(|&i| pts[i]).collect();
        let met = vec![Iso::new(0.02).unwrap(); pos.len()];
        let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
        let dec = Decomposition::balanced(c, &pos, None).unwrap();
        let u: Vec<f64> = pos.iter().map(f).collect();
        let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&u]).unwrap();
        let mut pos = owned.local.owned_positions();
        let mut met = owned.local.owned_metrics();
        let mut ids = owned.local.owned_ids();
        if c.rank() == 0 {
            let n0 = pos.len();
            for i in 0..n0 {
                let x = pos[i];
                pos.push([x[0] * 0.999 + 1e-4, x[1] * 0.999 + 1e-4]);
                met.push(met[i]);
                ids.push(pts.len() as u64 + i as u64);
            }
        }
        let before = c.max(&[pos.len() as f64, -(pos.len() as f64)]);
        let u: Vec<f64> = pos.iter().map(f).collect();
        let grown = dist::LocalSet::owned_only(pos, met, ids, c.size()).unwrap();
        let (dec, moved) = dist::rebalance(c, &grown, &[&u], None).unwrap();
        let mine = moved.local.owned_positions();
        // Every particle in its new owner's box, with its own field value.
        let placed = mine.iter().all(|x| dec.owner(x) == c.rank());
        let carried = mine.iter().zip(&moved.fields[0]).all(|(x, v)| *v == f(x));
        let after = c.max(&[mine.len() as f64, -(mine.len() as f64)]);
        let all_ids: Vec<u64> = c.all_gather(&moved.local.owned_ids()).concat();
        (before, after, placed, carried, all_ids)
    });
    let (before, after, _, _, ids) = &out[0];
    // Rank 0 held about 2 000 particles, the others about 1 000.
    assert!(before[0] + before[1] > 800.0, "the insertion unbalanced the ranks: {before:?}");
    let mean = ids.len() as f64 / 3.0;
    assert!(
        after[0] - mean <= 1.0 && mean + after[1] <= 1.0,
        "after rebalancing: max {} min {} of mean {mean}",
        after[0],
        -after[1]
    );
    for (r, o) in out.iter().enumerate() {
        assert!(o.2 && o.3, "rank {r}: particles outside their box or fields not carried");
    }
    let mut sorted = ids.clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!(sorted.len(), ids.len(), "a particle owned twice");
    assert!(sorted.len() > 3000 && sorted[..3000].iter().enumerate().all(|(i, &g)| g == i as u64), "a particle lost");
}

/// `f(x) = Σ_i (x_i − a_i)² + x_i⁴/10 + (Σ_i c_i x_i)²/2` over variables spread over the ranks
/// of `comm` (each rank its own block): the coupling and every inner product are sums over the
/// ranks, taken in rank order so that every rank sees the same numbers.
struct Spread<'c, C> {
    comm: &'c C,
    a: Vec<f64>,
    c: Vec<f64>,
}

impl<C: Comm> Spread<'_, C> {
    fn total(&self, local: f64) -> f64 {
        self.comm.all_gather_real(local).iter().sum()
    }
}

impl<C: Comm> aniso_particles::optim::Objective for Spread<'_, C> {
    fn dim(&self) -> usize {
        self.a.len()
    }
    fn value_and_gradient(&mut self, x: &[f64], g: &mut [f64]) -> f64 {
        let s = self.total(x.iter().zip(&self.c).map(|(x, c)| x * c).sum());
        let mut f = 0.0;
        for i in 0..x.len() {
            f += (x[i] - self.a[i]).powi(2) + 0.1 * x[i].powi(4);
            g[i] = 2.0 * (x[i] - self.a[i]) + 0.4 * x[i].powi(3) + s * self.c[i];
        }
        self.total(f) + 0.5 * s * s
    }
    fn dot(&self, a: &[f64], b: &[f64]) -> f64 {
        self.total(aniso_particles::optim::dot(a, b))
    }
}

#[test]
fn minimizers_on_variables_spread_over_ranks_take_the_steps_of_one_process() {
    use aniso_particles::optim::{
        Backtracking, Lbfgs, MinimizeOptions, Minimizer, NonlinearCg, SteepestDescent, StrongWolfe, Termination,
    };
    let n = 600;
    let a: Vec<f64> = (0..n).map(|i| ((i * 7919) % 1000) as f64 / 250.0 - 2.0).collect();
    let c: Vec<f64> = (0..n).map(|i| ((i * 104_729) % 997) as f64 / 997.0 / (n as f64).sqrt()).collect();
    let opts = MinimizeOptions { max_iterations: 2000, gradient_tolerance: 1e-8, value_tolerance: 0.0 };
    // Each minimizer on one process, then on 2 and 3 ranks (blocks of the variables).
    fn run<M: Minimizer + Clone + Send, C: Comm>(
        comm: &C,
        m: &M,
        a: &[f64],
        c: &[f64],
        opts: &MinimizeOptions,
    ) -> (Vec<f64>, usize, Termination) {
        let n = a.len();
        let (lo, hi) = (n * comm.rank() / comm.size(), n * (comm.rank() + 1) / comm.size());
        let mut obj = Spread { comm, a: a[lo..hi].to_vec(), c: c[lo..hi].to_vec() };
        let mut x = vec![0.0; hi - lo];
        let r = m.clone().minimize(&mut obj, &mut x, opts, &mut ()).expect("minimizes");
        (x, r.iterations, r.termination)
    }
    fn check<M: Minimizer + Clone + Send + Sync>(m: M, a: &[f64], c: &[f64], opts: &MinimizeOptions) {
        let (x1, it1, t1) = run(&dist::Solo, &m, a, c, opts);
        assert_eq!(t1, Termination::GradientTolerance, "{}: one process", m.name());
        for k in [2, 3] {
            let out = dist::threads(k, |comm| run(comm, &m, a, c, opts));
            let x: Vec<f64> = out.iter().flat_map(|o| o.0.iter().copied()).collect();
            for (r, o) in out.iter().enumerate() {
                assert_eq!((o.1, o.2), (out[0].1, out[0].2), "{}: rank {r} of {k} stopped elsewhere", m.name());
            }
            // The same iterations up to the rounding of the sums' order (the problem is strongly
            // convex: nothing amplifies it).
            assert!(out[0].1.abs_diff(it1) <= 1, "{}: {} iterations on {k} ranks, {it1} on one", m.name(), out[0].1);
            let diff = x.iter().zip(&x1).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(diff < 1e-8, "{} on {k} ranks: |x − x₁| = {diff:e}", m.name());
        }
        // Step for step: after a few iterations (far from the minimum, where a direction taken in
        // another inner product shows) the iterate of one process to the rounding of the sums.
        let few = MinimizeOptions { max_iterations: 6, gradient_tolerance: 0.0, value_tolerance: 0.0 };
        let (x1, _, _) = run(&dist::Solo, &m, a, c, &few);
        let scale = x1.iter().fold(0.0_f64, |s, v| s.max(v.abs()));
        for k in [2, 3] {
            let out = dist::threads(k, |comm| run(comm, &m, a, c, &few));
            let x: Vec<f64> = out.iter().flat_map(|o| o.0.iter().copied()).collect();
            let diff = x.iter().zip(&x1).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(diff < 1e-12 * scale, "{} on {k} ranks after 6 iterations: |x − x₁| = {diff:e}", m.name());
        }
    }
    check(Lbfgs::new(StrongWolfe::default()), &a, &c, &opts);
    check(NonlinearCg::new(StrongWolfe::for_cg()), &a, &c, &opts);
    check(SteepestDescent::new(Backtracking::default()), &a, &c, &opts);
}

/// The pair energy of self-organization with particles spread over 2 and 3 ranks (ghost
/// positions refreshed at every evaluation) is that of one process: value and gradient to
/// rounding, and 8 L-BFGS steps (inner products and largest steps over the ranks) land on the
/// same positions; 2D with random tensors in a walled box (free and mirror walls) and a periodic
/// one, 3D with mirror walls. (A ghost width of 0.3 times the rule's fails it by 4e-5.)
#[test]
fn distributed_pair_energy_is_the_energy_of_one_process() {
    for ranks in [2, 3] {
        let out = dist::threads(ranks, shared::energy_cases);
        for (name, e) in &out[0] {
            let e = e.as_ref().unwrap_or_else(|m| panic!("{name}, {ranks} ranks: {m}"));
            assert!(e.ok(), "{name}, {ranks} ranks: {e:?}");
        }
    }
}

/// The organizer's relaxation stage on 2 and 3 ranks takes the steps of one process.
#[test]
fn distributed_relaxation_takes_the_steps_of_one_process() {
    for ranks in [2, 3] {
        let out = dist::threads(ranks, shared::relax_cases);
        for (name, r) in &out[0] {
            let (dx, de, sd, ss) = r.as_ref().unwrap_or_else(|m| panic!("{name}, {ranks} ranks: {m}"));
            assert_eq!(sd, ss, "{name}, {ranks} ranks: steps");
            assert!(*ss > 5, "{name}: the chunked loop ran ({ss} steps)");
            assert!(*dx < 1e-10, "{name}, {ranks} ranks: positions differ by {dx:e}");
            assert!(*de < 1e-12, "{name}, {ranks} ranks: reference energy differs by {de:e}");
        }
    }
}

/// Self-organization on 2 and 3 ranks (threads) ends as one process does: over three seeds,
/// the mean particle count within 1 % and the mean gradient error within 10 %, no two particles
/// closer than the removal bound (across the faces too), every particle numbered once (the
/// gather checks it) and in the box.
#[test]
fn self_organization_on_2_and_3_ranks_matches_one_process() {
    for size in [2, 3] {
        let results = dist::threads(size, shared::organize_cases);
        for (name, r) in results.into_iter().next().expect("rank 0") {
            let r = r.unwrap_or_else(|e| panic!("{size} ranks, {name}: {e}"));
            eprintln!(
                "{size} ranks, {name}: {r:?} (one process's counts spread {:.1} % over the seeds)",
                100.0 * r.spread
            );
            assert!(r.ok(), "{size} ranks, {name}: {r:?}");
        }
    }
}

/// On one rank the distributed organizer is one process's, particle for particle: the monitor
/// on the ghost layer, the coarsened start, removal and insertion keyed by position, the
/// relaxation on the distributed energy, the carried field.
#[test]
fn self_organization_on_one_rank_is_one_process_bitwise() {
    use aniso_particles::monitor::{GradientAligned, Resolution};
    use aniso_particles::optim::{Backtracking, Lbfgs};
    use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
    let points = random_points::<2>(1500, 61);
    let h = (1.0 / 1500f64).sqrt();
    let monitor = GradientAligned::new(Resolution::new(0.02, 0.1, 2.0).unwrap(), 4.0).unwrap();
    let opts = OrganizeOptions::new(PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap());
    let org = || SelfOrganizer::new(monitor, Lbfgs::new(Backtracking::default()), opts);
    let mut set = ParticleSet::with_uniform_metric(points.clone(), Iso::new(h).unwrap()).unwrap();
    set.add_field("u", points.iter().map(|x| shared::front(x).0).collect()).unwrap();
    let serial = org().run(&set, "u", &mut ()).unwrap();
    let (dist_set, carried) = shared::organize_on_ranks(&dist::Solo, &points, &mut org()).unwrap().unwrap();
    assert_eq!(dist_set.len(), serial.set.len());
    assert_eq!(dist_set.positions(), serial.set.positions());
    assert_eq!(carried.as_slice(), serial.set.field("u").unwrap());
}

/// Bad input to the distributed organizer fails on every rank with a typed error, naming the
/// cause: a field that is not there, field values of the wrong length.
#[test]
fn distributed_organizer_refuses_bad_input_on_every_rank() {
    use aniso_particles::monitor::{Isotropic, Resolution};
    use aniso_particles::optim::{Backtracking, Lbfgs};
    use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
    let points = random_points::<2>(400, 71);
    let results = dist::threads(2, |c| {
        let share: Vec<usize> = (c.rank()..points.len()).step_by(2).collect();
        let pos: Vec<[f64; 2]> = share.iter().map(|&i| points[i]).collect();
        let met = vec![Iso::new(0.05).unwrap(); pos.len()];
        let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
        let dec = Decomposition::balanced(c, &pos, None).unwrap();
        let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[]).unwrap();
        let u = vec![0.0; owned.local.owned()];
        let monitor = Isotropic { resolution: Resolution::new(0.02, 0.1, 2.0).unwrap() };
        let opts = OrganizeOptions::new(PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap());
        let mut org = SelfOrganizer::new(monitor, Lbfgs::new(Backtracking::default()), opts);
        let missing = dist::organize(c, &mut org, &dec, &owned.local, &[("u", &u)], "v", &mut ()).err();
        // Rank 1 passes one value too many.
        let long: Vec<f64> = vec![0.0; owned.local.owned() + c.rank()];
        let wrong = dist::organize(c, &mut org, &dec, &owned.local, &[("u", &long)], "u", &mut ()).err();
        (missing, wrong)
    });
    for (rank, (missing, wrong)) in results.into_iter().enumerate() {
        assert!(matches!(missing, Some(Error::UnknownField(ref f)) if f == "v"), "rank {rank}: {missing:?}");
        let wrong = wrong.map(|e| e.to_string()).unwrap_or_default();
        assert!(wrong.contains("field u") || wrong.contains("rank 1"), "rank {rank}: {wrong}");
    }
}

/// Burgers on 2 and 3 ranks (threads): without self-organization every step is one process's,
/// bitwise (positions and values, the same steps). With self-organization every 5 steps, one rank
/// is one process bitwise; on 2 and 3 ranks (two self-organizations by `t = 0.006`) the runs part
/// in their details, and keep the particle count within 3 % and the solution's extremes within 2 %
/// of one process's (measured: 0.9–1.9 % and 0.5 %).
#[test]
fn burgers_on_ranks_steps_as_one_process() {
    use aniso_particles::evolve::{Burgers, EvolveOptions, Lagrangian, NoReorganization};
    use aniso_particles::monitor::{Isotropic, Resolution};
    use aniso_particles::optim::{Backtracking, Lbfgs};
    use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
    let m = 24;
    let h = 1.0 / m as f64;
    let mut points: Vec<[f64; 2]> =
        (0..m * m).map(|i| [((i % m) as f64 + 0.5) * h, ((i / m) as f64 + 0.5) * h]).collect();
    // Jittered and shuffled: the ranks' numbering is not the lattice's.
    let jitter = random_points::<2>(m * m, 81);
    for (p, j) in points.iter_mut().zip(&jitter) {
        p[0] += 0.2 * h * (j[0] - 0.5);
        p[1] += 0.2 * h * (j[1] - 0.5);
    }
    let points = sample::shuffled(points, 82);
    let tau = std::f64::consts::TAU;
    let u0: Vec<f64> = points.iter().map(|x| 0.5 * (tau * x[0]).sin() * (tau * x[1]).cos()).collect();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let model = Burgers::new::<2>(5.0).unwrap();
    let t_end = 0.006;
    let run_one = |reorganize: bool| {
        let mut set = ParticleSet::with_uniform_metric(points.clone(), Iso::new(h).unwrap()).unwrap();
        set.add_field("u", u0.clone()).unwrap();
        let mut o = EvolveOptions::new(domain);
        o.reorganize_every = reorganize.then_some(5);
        o.reorganize_when_widened = None;
        if reorganize {
            let res = Resolution::new(0.03, 0.06, 2.0).unwrap();
            let org = SelfOrganizer::new(
                Isotropic { resolution: res },
                Lbfgs::new(Backtracking::default()),
                OrganizeOptions::new(domain),
            );
            let mut sim = Lagrangian::new(set, model.clone(), org, o).unwrap();
            sim.run(t_end, &mut (), |_, _| Ok(())).unwrap();
            (sim.set().clone(), sim.steps())
        } else {
            let mut sim = Lagrangian::new(set, model.clone(), NoReorganization, o).unwrap();
            sim.run(t_end, &mut (), |_, _| Ok(())).unwrap();
            (sim.set().clone(), sim.steps())
        }
    };
    let run_ranks = |size: usize, reorganize: bool| {
        let out = dist::threads(size, |c| {
            let share: Vec<usize> = (c.rank()..points.len()).step_by(size).collect();
            let pos: Vec<[f64; 2]> = share.iter().map(|&i| points[i]).collect();
            let met = vec![Iso::new(h).unwrap(); pos.len()];
            let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
            let uu: Vec<f64> = share.iter().map(|&i| u0[i]).collect();
            let dec = Decomposition::balanced(c, &pos, Some(&domain)).unwrap();
            let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&uu]).unwrap();
            let mut o = EvolveOptions::new(domain);
            o.reorganize_every = reorganize.then_some(5);
            o.reorganize_when_widened = None;
            let mut state = DistEvolved::start(c, dec, &owned.local, &owned.fields[0]).unwrap();
            // Re-balance after every self-organization that leaves the shares apart by more than
            // a particle: the shares seen after it are then within one particle of each other.
            state.rebalance_above = 1.0;
            let balanced_after = |s: &DistEvolved<2, Iso>, info: &StepInfo| {
                if info.reorganized && s.rebalances > 0 {
                    let loads: Vec<u64> = c.all_gather(&[s.owned.owned() as u64]).iter().map(|l| l[0]).collect();
                    let (lo, hi) = (loads.iter().min().unwrap(), loads.iter().max().unwrap());
                    assert!(hi - lo <= 1, "step {}: shares {loads:?} after re-balancing", info.step);
                }
                Ok(())
            };
            let r = if reorganize {
                let res = Resolution::new(0.03, 0.06, 2.0).unwrap();
                let mut org = SelfOrganizer::new(
                    Isotropic { resolution: res },
                    Lbfgs::new(Backtracking::default()),
                    OrganizeOptions::new(domain),
                );
                dist::burgers(c, state, &model, &o, t_end, &mut org, &mut (), balanced_after).unwrap()
            } else {
                dist::burgers(c, state, &model, &o, t_end, &mut NoReorganization, &mut (), balanced_after).unwrap()
            };
            assert!(!reorganize || size == 1 || r.rebalances > 0, "{size} ranks: never re-balanced");
            let own = r.owned.owned_ids();
            let total = r.n_history.last().unwrap().1;
            let p = r.owned.owned_positions();
            let x = dist::gather(c, &own, &p.iter().map(|q| q[0]).collect::<Vec<_>>(), total).unwrap();
            let y = dist::gather(c, &own, &p.iter().map(|q| q[1]).collect::<Vec<_>>(), total).unwrap();
            let u = dist::gather(c, &own, &r.u, total).unwrap();
            (x, y, u, r.steps, r.reorganizations)
        });
        let (x, y, u, steps, reorg) = out.into_iter().next().unwrap();
        (x.unwrap(), y.unwrap(), u.unwrap(), steps, reorg)
    };
    let (one, steps) = run_one(false);
    for size in [2, 3] {
        let (x, y, u, s, _) = run_ranks(size, false);
        assert_eq!(s, steps, "{size} ranks");
        let pos: Vec<[f64; 2]> = x.iter().zip(&y).map(|(a, b)| [*a, *b]).collect();
        assert_eq!(pos.as_slice(), one.positions(), "{size} ranks: positions");
        assert_eq!(u.as_slice(), one.field("u").unwrap(), "{size} ranks: u");
    }
    let (one, _) = run_one(true);
    let extremes = |u: &[f64]| u.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |a, &v| (a.0.min(v), a.1.max(v)));
    let (lo1, hi1) = extremes(one.field("u").unwrap());
    let (x, y, u, _, reorg) = run_ranks(1, true);
    assert!(reorg >= 2, "{reorg} self-organizations");
    let pos: Vec<[f64; 2]> = x.iter().zip(&y).map(|(a, b)| [*a, *b]).collect();
    assert_eq!(pos.as_slice(), one.positions(), "1 rank, self-organized: positions");
    assert_eq!(u.as_slice(), one.field("u").unwrap(), "1 rank, self-organized: u");
    for size in [2, 3] {
        let (_, _, u, _, reorg) = run_ranks(size, true);
        assert!(reorg >= 1, "{size} ranks: no self-organization");
        let (lo, hi) = extremes(&u);
        let dn = (u.len() as f64 - one.len() as f64).abs() / one.len() as f64;
        eprintln!(
            "{size} ranks: N {} (one process {}), u in [{lo:.4}, {hi:.4}] ([{lo1:.4}, {hi1:.4}])",
            u.len(),
            one.len()
        );
        assert!(dn < 0.03, "{size} ranks: N {} against {}", u.len(), one.len());
        assert!((lo - lo1).abs() < 0.02 * lo1.abs() && (hi - hi1).abs() < 0.02 * hi1.abs());
    }
}

/// A feature on one side of the box: the boxes balanced on the uniform start would give one rank
/// most of the new particles; the organizer re-cuts them by its demand before it creates any, so
/// the new set's shares on 2 and 3 ranks are within 15 % of each other (they would be 3:1 and
/// worse on the start's boxes), and the count is one process's within 3 %.
#[test]
fn self_organization_balances_a_lopsided_demand() {
    use aniso_particles::monitor::{Isotropic, Resolution};
    use aniso_particles::optim::{Backtracking, Lbfgs};
    use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
    let pts = random_points::<2>(2000, 61);
    let h = (1.0 / pts.len() as f64).sqrt();
    let bump = |x: &[f64; 2]| ((((x[0] - 0.2).powi(2) + (x[1] - 0.5).powi(2)).sqrt() - 0.12) / 0.04).tanh();
    let u: Vec<f64> = pts.iter().map(bump).collect();
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let organizer = || {
        let res = Resolution::new(0.012, 0.08, 2.0).unwrap();
        SelfOrganizer::new(
            Isotropic { resolution: res },
            Lbfgs::new(Backtracking::default()),
            OrganizeOptions::new(domain),
        )
    };
    let mut set = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h).unwrap()).unwrap();
    set.add_field("u", u.clone()).unwrap();
    let one = organizer().run(&set, "u", &mut ()).unwrap().set.len();
    for size in [2, 3] {
        let out = dist::threads(size, |c| {
            let share: Vec<usize> = (c.rank()..pts.len()).step_by(size).collect();
            let pos: Vec<[f64; 2]> = share.iter().map(|&i| pts[i]).collect();
            let met = vec![Iso::new(h).unwrap(); pos.len()];
            let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
            let uu: Vec<f64> = share.iter().map(|&i| u[i]).collect();
            let dec = Decomposition::balanced(c, &pos, None).unwrap();
            let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&uu]).unwrap();
            let r = dist::organize(c, &mut organizer(), &dec, &owned.local, &[("u", &owned.fields[0])], "u", &mut ())
                .unwrap();
            // Every new particle lies in the box of its rank in the decomposition returned.
            let own = r.organized.set.positions().iter().all(|x| r.decomposition.owner(x) == c.rank());
            (r.organized.set.len(), r.total, r.decomposition != dec, own)
        });
        let shares: Vec<usize> = out.iter().map(|o| o.0).collect();
        let total = out[0].1;
        eprintln!("{size} ranks: shares {shares:?}, N {total} (one process {one})");
        assert!(out.iter().all(|o| o.2 && o.3), "{size} ranks: not re-balanced, or a particle outside its box");
        let (lo, hi) = (*shares.iter().min().unwrap() as f64, *shares.iter().max().unwrap() as f64);
        assert!(hi <= 1.15 * lo, "{size} ranks: shares {shares:?}");
        assert!((total as f64 / one as f64 - 1.0).abs() < 0.03, "{size} ranks: N {total} against {one}");
    }
}
