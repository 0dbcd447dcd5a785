//! The distributed-stencil check, run by the integration tests on threads (`it/distributed.rs`)
//! and under `mpirun` on MPI (`mpi.rs`, feature `mpi`): one rank's part of building stencils
//! distributed and comparing them with one process holding every particle.

use aniso_particles::dcpse::{Quality, estimate};
use aniso_particles::dist::{self, Comm, Decomposition, Pack};
use aniso_particles::prelude::*;

/// What one rank saw.
#[derive(Debug)]
pub struct Checked {
    /// Largest difference of a derivative, relative to its largest value, over every particle
    /// (on rank 0; 0 on the others). 0 means bitwise equal.
    pub diff: f64,
    /// Ghosts over owned particles, summed over the ranks.
    pub ghost_fraction: f64,
    /// The builds the ghost width took (1: the first width held every support).
    pub rounds: usize,
    /// With [`Quality::Moments`]: the largest difference of an estimated error
    /// ([`dist::leading_term`] against [`estimate::leading_term`]), relative to the largest
    /// estimate, over every particle (on rank 0); `None` for stencils built without moments.
    pub estimate_diff: Option<f64>,
}

/// Builds `ops` distributed on the ranks of `c` (each rank starting from every `size`-th
/// particle) and on one process; checks that every owned row has the serial support, neighbour
/// for neighbour in the same order, and that every particle is owned once (the gather checks
/// it). Fails with a message naming the first difference.
pub fn check<C: Comm, const D: usize, M: Kernel<D> + Pack>(
    c: &C,
    points: &[[f64; D]],
    metrics: &[M],
    dcpse: &DcPse,
    ops: &[Derivative<D>],
    periodic: Option<&PeriodicBox<D>>,
) -> Result<Checked, String>
where
    Const<D>: SpaceDim<D>,
{
    let e = |e: Error| e.to_string();
    let n = points.len();
    let u: Vec<f64> = points.iter().map(|x| (3.0 * x[0]).sin() * (2.0 * x[1]).cos() + x[D - 1] * x[0]).collect();
    let set = ParticleSet::new(points.to_vec(), metrics.to_vec()).map_err(e)?;
    let serial = dcpse.stencils(&set, ops, periodic).map_err(e)?;

    let share: Vec<usize> = (c.rank()..n).step_by(c.size()).collect();
    let pos: Vec<[f64; D]> = share.iter().map(|&i| points[i]).collect();
    let met: Vec<M> = share.iter().map(|&i| metrics[i]).collect();
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let uu: Vec<f64> = share.iter().map(|&i| u[i]).collect();
    let dec = Decomposition::balanced(c, &pos, periodic).map_err(e)?;
    let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&uu]).map_err(e)?;
    let (local, st) = dist::stencils(c, dcpse, &dec, &owned.local, ops).map_err(e)?;
    let own = local.owned_ids();
    let mut mismatch = None;
    for (i, &g) in own.iter().enumerate() {
        let row: Vec<u64> = st.stencils[0].neighbors().row(i).iter().map(|&q| local.ids()[q as usize]).collect();
        let expect: Vec<u64> = serial.stencils[0].neighbors().row(g as usize).iter().map(|&q| q as u64).collect();
        if row != expect {
            mismatch = Some(format!("particle {g}: support {row:?}, one process {expect:?}"));
            break;
        }
    }
    c.agree(mismatch.map_or(Ok(()), |m| Err(Error::param("support", m)))).map_err(e)?;
    let mut diff: f64 = 0.0;
    for (s, t) in st.stencils.iter().zip(&serial.stencils) {
        let v = dist::apply(c, &local, s, &owned.fields[0]).map_err(e)?;
        if let Some(all) = dist::gather(c, &own, &v, n).map_err(e)? {
            let expect = t.apply_vec(&u).map_err(e)?;
            let scale = expect.iter().fold(0.0_f64, |a, v| a.max(v.abs())).max(1.0);
            diff = diff.max(expect.iter().zip(&all).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max) / scale);
        }
    }
    // The estimated errors, where the stencils carry their moments.
    let estimate_diff = match dcpse.quality {
        Quality::Moments => {
            let est = dist::leading_term(c, &dec, &owned.local, &st, &owned.fields[0]).map_err(e)?;
            let expect = estimate::leading_term(&set, &serial, &u, periodic).map_err(e)?;
            let mut worst: f64 = 0.0;
            for (v, t) in est.iter().zip(&expect) {
                if let Some(all) = dist::gather(c, &own, v, n).map_err(e)? {
                    let scale = t.iter().filter(|x| x.is_finite()).fold(0.0_f64, |a, x| a.max(x.abs()));
                    for (a, b) in t.iter().zip(&all) {
                        // Rows without moments (a lowered order) are NaN on both sides.
                        let d =
                            if a.is_nan() && b.is_nan() { 0.0 } else { (a - b).abs() / scale.max(f64::MIN_POSITIVE) };
                        worst = worst.max(if d.is_nan() { f64::INFINITY } else { d });
                    }
                }
            }
            Some(worst)
        }
        Quality::ConditionOnly => None,
    };
    let counts = c.sum(&[local.ghosts() as u64, local.owned() as u64]);
    Ok(Checked { diff, ghost_fraction: counts[0] as f64 / counts[1] as f64, rounds: local.rounds(), estimate_diff })
}

/// The cases both runs check: (name, check on `c`), 2D and 3D, iso and aniso, by count and by
/// radius, in a box and periodic.
pub fn cases<C: Comm>(c: &C) -> Vec<(&'static str, Result<Checked, String>)> {
    use aniso_particles::dcpse::{Support, SupportFallback};
    let pts2 = random_points::<2>(3000, 21);
    let mut clustered = random_points::<2>(1500, 11);
    clustered.extend(random_points::<2>(1500, 12).into_iter().map(|x| [0.2 + 0.25 * x[0], 0.6 + 0.3 * x[1]]));
    let pts3 = random_points::<3>(4000, 31);
    let count = DcPse::new(2).expect("order 2");
    // With the residual moments: the estimated errors are compared too.
    let moments = DcPse { quality: Quality::Moments, ..count };
    let radius = DcPse {
        fallback: SupportFallback::Widen { factor: 1.25, max_rounds: 30 },
        ..DcPse::with_profile(2, Profile::with_expected_support(2, 20.0).expect("kernel"))
            .expect("order 2")
            .with_support(Support::Radius)
    };
    let iso = |n| vec![Iso::new(1.0).expect("h"); n];
    let t2 = sample::random_tensors::<2>(3000, 0.02, 4.0, 22).expect("tensors");
    let t3 = sample::random_tensors::<3>(4000, 0.06, 3.0, 32).expect("tensors");
    let b = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).expect("box");
    let ops2 = [Derivative::dx(), Derivative::laplacian()];
    let ops3 = [Derivative::dx(), Derivative::laplacian()];
    // Long axes across the faces of the ranks' boxes (0.4 along x, 0.04 along y, periodic):
    // searched among a box's own particles, a support near a face must go far along the short
    // axis, so that bound reaches past half the period although the true supports do not.
    let across = sample::uniform_random::<2>(900, [0.0; 2], [1.0; 2], 23).expect("points");
    let long_x = Tensor::from_axes([Vector::<2>::x(), Vector::<2>::y()], [0.4, 0.04]).expect("tensor");
    // Above the size where searches and builds run along a space-filling curve (4096 targets),
    // on one process and on every rank: the rows must not depend on the order.
    let big = random_points::<2>(12_000, 13);
    vec![
        ("2D iso 12 000, count", check(c, &big, &iso(12_000), &count, &ops2, None)),
        ("2D iso clustered, count", check(c, &clustered, &iso(3000), &count, &ops2, None)),
        ("2D aniso, count, estimates", check(c, &pts2, &t2, &moments, &[Derivative::dx(), Derivative::dxx()], None)),
        ("2D aniso, radius widened", check(c, &pts2, &t2, &radius, &[Derivative::dx(), Derivative::dxx()], None)),
        ("2D aniso periodic, count", check(c, &pts2, &t2, &count, &[Derivative::dy()], Some(&b))),
        ("2D long axes across the faces, periodic", check(c, &across, &vec![long_x; 900], &count, &ops2, Some(&b))),
        ("3D iso, count", check(c, &pts3, &iso(4000), &count, &ops3, None)),
        ("3D aniso, count, estimates", check(c, &pts3, &t3, &moments, &ops3, None)),
    ]
}

/// The most ghosts a case of [`cases`] may take, over its owned particles: the union of the
/// supports that cross a face, at these sizes (1000–2000 particles a rank, 3D supports of ~30)
/// under 60 %; the width alone, untrimmed, gave more ghosts than owned particles. Supports whose
/// long axes reach across most of a box (the `across` case: 0.28 of a 0.5 box) take nearly every
/// particle of the other ranks: at most all of them.
pub fn most_ghosts(name: &str, ranks: usize) -> f64 {
    if name.contains("across") { (ranks - 1) as f64 } else { 0.6 }
}

/// `n` uniform random points in `[0, 1]^D` (seeded).
fn random_points<const D: usize>(n: usize, seed: u64) -> Vec<[f64; D]> {
    sample::uniform_random::<D>(n, [0.0; D], [1.0; D], seed).expect("points")
}

/// One rank's view of the distributed pair energy against one process: relative differences on
/// rank 0 (0 on the others).
#[derive(Debug)]
pub struct EnergyChecked {
    /// `|W − W₁| / |W₁|` at the start.
    pub value: f64,
    /// Largest gradient difference over the largest gradient entry.
    pub gradient: f64,
    /// Largest position difference after 8 L-BFGS steps.
    pub positions: f64,
    /// Iterations distributed and on one process.
    pub iterations: (usize, usize),
}

impl EnergyChecked {
    /// Within the bounds: value and gradient to 1e-12, positions to 1e-10, the same iterations.
    pub fn ok(&self) -> bool {
        self.value < 1e-12 && self.gradient < 1e-12 && self.positions < 1e-10 && self.iterations.0 == self.iterations.1
    }
}

/// The distributed pair energy cases: 2D random tensors (free and mirror walls, periodic), 3D
/// mirror walls.
pub fn energy_cases<C: Comm>(c: &C) -> Vec<(&'static str, Result<EnergyChecked, String>)> {
    use aniso_particles::organize::Walls;
    let pts2 = sample::uniform_random::<2>(1200, [0.0; 2], [1.0; 2], 31).expect("points");
    let t2 = sample::random_tensors::<2>(pts2.len(), 1.0 / 1200f64.sqrt(), 4.0, 32).expect("tensors");
    let pts3 = sample::uniform_random::<3>(900, [0.0; 3], [1.0; 3], 33).expect("points");
    let t3 = sample::random_tensors::<3>(pts3.len(), 1.0 / 9.65, 3.0, 34).expect("tensors");
    let walled2 = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).expect("box");
    let periodic2 = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).expect("box");
    let walled3 = PeriodicBox::new([0.0; 3], [1.0; 3], [false; 3]).expect("box");
    vec![
        ("2D free walls", energy_case(c, &pts2, &t2, &walled2, Walls::Free)),
        ("2D mirror walls", energy_case(c, &pts2, &t2, &walled2, Walls::Mirror)),
        ("2D periodic", energy_case(c, &pts2, &t2, &periodic2, Walls::Free)),
        ("3D mirror walls", energy_case(c, &pts3, &t3, &walled3, Walls::Mirror)),
    ]
}

/// One rank's part of the distributed pair energy check: value, gradient and 8 L-BFGS steps
/// against one process holding every particle.
fn energy_case<C: Comm, const D: usize>(
    c: &C,
    points: &[[f64; D]],
    metrics: &[Tensor<D>],
    domain: &PeriodicBox<D>,
    walls: aniso_particles::organize::Walls,
) -> Result<EnergyChecked, String>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::optim::{Backtracking, Lbfgs, MinimizeOptions, Minimizer, Objective};
    use aniso_particles::organize::{Morse, PairEnergy};
    let e = |e: Error| e.to_string();
    let n = points.len();
    let reach = 2.0 * 1.25;
    let periodic = domain.periodic().iter().any(|&p| p).then_some(domain);
    let opts = MinimizeOptions { max_iterations: 8, gradient_tolerance: 1e-12, value_tolerance: 0.0 };
    // One process.
    let set = ParticleSet::new(points.to_vec(), metrics.to_vec()).map_err(e)?;
    let pairs = NeighborList::gather(&set, reach, periodic).map_err(e)?.symmetrized().map_err(e)?;
    let mut serial = PairEnergy::new(set.metrics(), &pairs, Some(domain), Morse::new(2.0).map_err(e)?, 0.3)
        .map_err(e)?
        .with_walls(walls);
    let x0: Vec<f64> = points.iter().flat_map(|p| p.iter().copied()).collect();
    let mut g0 = vec![0.0; x0.len()];
    let v0 = serial.value_and_gradient(&x0, &mut g0);
    let mut xs = x0.clone();
    let rs = Lbfgs::new(Backtracking::default()).minimize(&mut serial, &mut xs, &opts, &mut ()).map_err(e)?;
    // Distributed: every rank starts from every size-th particle.
    let share: Vec<usize> = (c.rank()..n).step_by(c.size()).collect();
    let pos: Vec<[f64; D]> = share.iter().map(|&i| points[i]).collect();
    let met: Vec<Tensor<D>> = share.iter().map(|&i| metrics[i]).collect();
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let dec = Decomposition::balanced(c, &pos, periodic).map_err(e)?;
    let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[]).map_err(e)?;
    let width = dist::pair_ghost_width(c, &owned.local.owned_metrics(), reach);
    let local = owned.local.with_ghosts(c, &dec, width).map_err(e)?;
    let lp = NeighborList::gather(local.set(), reach, periodic).map_err(e)?.symmetrized().map_err(e)?;
    let mut en = dist::DistPairEnergy::new(c, &local, &lp, Some(domain), Morse::new(2.0).map_err(e)?, 0.3)
        .map_err(e)?
        .with_walls(walls);
    let mut x: Vec<f64> = local.owned_positions().iter().flat_map(|p| p.iter().copied()).collect();
    let mut g = vec![0.0; x.len()];
    let v = en.value_and_gradient(&x, &mut g);
    let own = local.owned_ids();
    let by_axis = |x: &[f64], k: usize| -> Result<Option<Vec<f64>>, String> {
        let vals: Vec<f64> = x.chunks(D).map(|p| p[k]).collect();
        dist::gather(c, &own, &vals, n).map_err(e)
    };
    let grads: Vec<Option<Vec<f64>>> = (0..D).map(|k| by_axis(&g, k)).collect::<Result<_, _>>()?;
    let rd = Lbfgs::new(Backtracking::default()).minimize(&mut en, &mut x, &opts, &mut ()).map_err(e)?;
    if let Some(err) = en.take_error() {
        return Err(err.to_string());
    }
    let moved: Vec<Option<Vec<f64>>> = (0..D).map(|k| by_axis(&x, k)).collect::<Result<_, _>>()?;
    let iterations = (rd.iterations, rs.iterations);
    if c.rank() != 0 {
        return Ok(EnergyChecked { value: 0.0, gradient: 0.0, positions: 0.0, iterations });
    }
    let gmax = g0.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
    let mut dg: f64 = 0.0;
    let mut dx: f64 = 0.0;
    for k in 0..D {
        let missing = || "rank 0 gathered no field".to_string();
        let (gk, xk) = (grads[k].as_ref().ok_or_else(missing)?, moved[k].as_ref().ok_or_else(missing)?);
        for i in 0..n {
            dg = dg.max((gk[i] - g0[i * D + k]).abs() / gmax);
            dx = dx.max((xk[i] - xs[i * D + k]).abs());
        }
    }
    Ok(EnergyChecked { value: (v - v0).abs() / v0.abs(), gradient: dg, positions: dx, iterations })
}

/// The organizer's relaxation stage on the ranks ([`dist::relax`]) against
/// [`stages::relax`](aniso_particles::organize::stages::relax) on one process: up to 40 L-BFGS
/// steps in chunks of 5 on a shuffled jittered 36² lattice with random tensors in a box with
/// mirror walls (2D) and a 9³ one in the cube (3D). Returns (largest position difference, reference-energy
/// difference relative, steps distributed, steps of one process), on rank 0.
pub fn relax_cases<C: Comm>(c: &C) -> Vec<(&'static str, Result<RelaxChecked, String>)> {
    // Near equilibrium (a lattice of the metric's spacing, jittered), so that the moves stay
    // within the skin and the chunked loop runs past its first chunk.
    let (p2, h2) = sample::distorted_grid::<2>(36, 0.0, 1.0, 0.1, 41).expect("points");
    let p2 = sample::shuffled(p2, 45);
    let t2 = sample::random_tensors::<2>(p2.len(), h2, 1.2, 42).expect("tensors");
    let (p3, h3) = sample::distorted_grid::<3>(9, 0.0, 1.0, 0.1, 43).expect("points");
    // In 3D the truncated potential settles at 0.85 of its metric (an FCC-like packing).
    let t3 = sample::random_tensors::<3>(p3.len(), h3 / 0.85, 1.2, 44).expect("tensors");
    vec![("2D relax, mirror walls", relax_case(c, &p2, &t2)), ("3D relax, mirror walls", relax_case(c, &p3, &t3))]
}

/// Largest position difference, reference-energy difference (relative), steps distributed and
/// on one process.
pub type RelaxChecked = (f64, f64, usize, usize);

fn relax_case<C: Comm, const D: usize>(
    c: &C,
    points: &[[f64; D]],
    metrics: &[Tensor<D>],
) -> Result<RelaxChecked, String>
where
    Const<D>: SpaceDim<D>,
{
    use aniso_particles::optim::{Backtracking, Lbfgs};
    use aniso_particles::organize::{Morse, OrganizeOptions, PairPotential, Walls, stages};
    let e = |e: Error| e.to_string();
    let n = points.len();
    let domain = PeriodicBox::new([0.0; D], [1.0; D], [false; D]).map_err(e)?;
    let mut o = OrganizeOptions::new(domain);
    o.walls = Walls::Mirror;
    let potential = Morse::new(2.0).map_err(e)?.truncated(o.potential_cutoff).map_err(e)?;
    let mut serial_pos = points.to_vec();
    let rs =
        stages::relax(&mut Lbfgs::new(Backtracking::default()), potential, &mut serial_pos, metrics, &o, 40, &mut ())
            .map_err(e)?;
    let share: Vec<usize> = (c.rank()..n).step_by(c.size()).collect();
    let pos: Vec<[f64; D]> = share.iter().map(|&i| points[i]).collect();
    let met: Vec<Tensor<D>> = share.iter().map(|&i| metrics[i]).collect();
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let dec = Decomposition::balanced(c, &pos, None).map_err(e)?;
    let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[]).map_err(e)?;
    let (moved, rd) =
        dist::relax(c, &dec, &owned.local, &mut Lbfgs::new(Backtracking::default()), potential, &o, 40, &mut ())
            .map_err(e)?;
    let own = owned.local.owned_ids();
    let mut dx: f64 = 0.0;
    for k in 0..D {
        let vals: Vec<f64> = moved.iter().map(|p| p[k]).collect();
        if let Some(all) = dist::gather(c, &own, &vals, n).map_err(e)? {
            dx = dx.max(all.iter().zip(&serial_pos).map(|(a, b)| (a - b[k]).abs()).fold(0.0, f64::max));
        }
    }
    let de = (rd.reference_energy - rs.reference_energy).abs() / rs.reference_energy.abs();
    Ok((dx, de, rd.steps, rs.steps))
}

/// Self-organizations on the ranks ([`dist::organize`]) against one process
/// ([`SelfOrganizer::run`]) from the same points for three seeds, measured on rank 0 on the
/// gathered sets (0 elsewhere). One run is chaotic in its details (a rounding in a sum taken in
/// another order flips a close decision, and the runs part), so the counts and errors are
/// compared as means over the seeds; the spread of one process over the seeds is the scale.
#[derive(Debug)]
pub struct OrganizeChecked {
    /// Mean particles at the end: one process, the ranks.
    pub n: (f64, f64),
    /// Relative spread (max − min over mean) of one process's counts over the seeds.
    pub spread: f64,
    /// Mean RMS error of the order-2 DC-PSE gradient of the exact field on the new sets, over
    /// the largest gradient: one process, the ranks.
    pub gradient_error: (f64, f64),
    /// Mean RMS error of the carried field (interpolated from the old set): one process, the
    /// ranks.
    pub field_error: (f64, f64),
    /// Pairs closer than the removal bound (1/2 in either particle's metric) in the ranks' sets.
    pub close_pairs: usize,
    /// Every particle of the ranks' sets in the box.
    pub inside: bool,
}

impl OrganizeChecked {
    /// The bounds: the count within 1 %, the gradient error and the carried field's within
    /// 10 %, no close pair.
    pub fn ok(&self) -> bool {
        let within = |a: f64, b: f64, f: f64| (a - b).abs() <= f * a;
        within(self.n.0, self.n.1, 0.01)
            && within(self.gradient_error.0, self.gradient_error.1, 0.10)
            && within(self.field_error.0, self.field_error.1, 0.10)
            && self.close_pairs == 0
            && self.inside
    }
}

/// The organizer on the ranks and on one process: 2 400 uniform random points in the unit square
/// (walls) carrying a curved front `tanh((|x − c| − 0.3)/0.08)`, isotropic (Dmax 0.08) and
/// gradient-aligned (anisotropy up to 4).
pub fn organize_cases<C: Comm>(c: &C) -> Vec<(&'static str, Result<OrganizeChecked, String>)> {
    use aniso_particles::monitor::{GradientAligned, Isotropic, Resolution};
    let iso2 = Isotropic { resolution: Resolution::new(0.02, 0.08, 2.0).expect("bounds") };
    let aligned = GradientAligned::new(Resolution::new(0.02, 0.08, 2.0).expect("bounds"), 4.0).expect("monitor");
    vec![
        ("2D organize, isotropic", organize_case::<_, 2, _>(c, &random_points::<2>(2400, 51), iso2)),
        ("2D organize, gradient-aligned", organize_case::<_, 2, _>(c, &random_points::<2>(2400, 52), aligned)),
    ]
}

/// The front `tanh((|x − c| − 0.3)/0.08)` and its gradient.
pub fn front<const D: usize>(x: &[f64; D]) -> (f64, [f64; D]) {
    let c = [0.45; D];
    let r = (0..D).map(|k| (x[k] - c[k]).powi(2)).sum::<f64>().sqrt().max(1e-12);
    let d = 0.08;
    let t = ((r - 0.3) / d).tanh();
    let g = (1.0 - t * t) / d;
    (t, std::array::from_fn(|k| g * (x[k] - c[k]) / r))
}

/// The errors of a new set: RMS gradient error over the largest gradient, RMS carried-field
/// error.
fn organize_errors<const D: usize, M: Kernel<D>>(set: &ParticleSet<D, M>, carried: &[f64]) -> Result<(f64, f64), Error>
where
    Const<D>: SpaceDim<D>,
{
    let u: Vec<f64> = set.positions().iter().map(|x| front(x).0).collect();
    let st = DcPse::new(2)?.stencils(set, &Derivative::<D>::gradient(), None)?;
    let d = st.apply_all(&u)?;
    let (mut sq, mut top) = (0.0, 0.0_f64);
    for (p, x) in set.positions().iter().enumerate() {
        let g = front(x).1;
        top = top.max(g.iter().map(|v| v * v).sum::<f64>().sqrt());
        sq += (0..D).map(|k| (d[k][p] - g[k]).powi(2)).sum::<f64>();
    }
    let field = carried.iter().zip(&u).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / set.len() as f64;
    Ok(((sq / set.len() as f64).sqrt() / top, field.sqrt()))
}

/// One distributed organization from every `size`-th point on each rank (`Iso` kernels of the
/// mean spacing, field `u` the front), with the organizer `org`; its result gathered on rank 0
/// (positions, metrics, the carried field), `None` elsewhere.
#[allow(clippy::type_complexity)]
pub fn organize_on_ranks<C: Comm, const D: usize, Mon, Min>(
    c: &C,
    points: &[[f64; D]],
    org: &mut aniso_particles::organize::SelfOrganizer<D, Mon, Min>,
) -> Result<Option<(ParticleSet<D, Mon::Metric>, Vec<f64>)>, Error>
where
    Const<D>: SpaceDim<D>,
    Mon: aniso_particles::monitor::Monitor<D>,
    Mon::Metric: Pack,
    Min: aniso_particles::optim::Minimizer,
{
    let n = points.len();
    let h = (1.0 / n as f64).powf(1.0 / D as f64);
    let share: Vec<usize> = (c.rank()..n).step_by(c.size()).collect();
    let pos: Vec<[f64; D]> = share.iter().map(|&i| points[i]).collect();
    let met = vec![Iso::new(h)?; pos.len()];
    let ids: Vec<u64> = share.iter().map(|&i| i as u64).collect();
    let uu: Vec<f64> = share.iter().map(|&i| front(&points[i]).0).collect();
    let dec = Decomposition::balanced(c, &pos, None)?;
    let owned = dist::migrate(c, &dec, &pos, &met, &ids, &[&uu])?;
    let fields = [("u", owned.fields[0].as_slice())];
    let r = dist::organize(c, org, &dec, &owned.local, &fields, "u", &mut ())?;
    let own = &r.ids;
    let set = &r.organized.set;
    let (p, m) = (set.positions(), set.metrics());
    let mut cols: Vec<Vec<f64>> = (0..D).map(|k| p.iter().map(|x| x[k]).collect()).collect();
    let mut words = Vec::new();
    for w in 0..Mon::Metric::WORDS {
        cols.push(
            m.iter()
                .map(|mm| {
                    words.clear();
                    mm.pack(&mut words);
                    words[w]
                })
                .collect(),
        );
    }
    cols.push(set.field("u")?.to_vec());
    let mut g = Vec::new();
    for col in &cols {
        g.push(dist::gather(c, own, col, r.total)?);
    }
    let Some(g) = g.into_iter().collect::<Option<Vec<Vec<f64>>>>() else {
        return Ok(None);
    };
    let positions: Vec<[f64; D]> = (0..r.total).map(|i| std::array::from_fn(|k| g[k][i])).collect();
    let metrics: Vec<Mon::Metric> = (0..r.total)
        .map(|i| Mon::Metric::unpack(&(0..Mon::Metric::WORDS).map(|w| g[D + w][i]).collect::<Vec<_>>()))
        .collect();
    Ok(Some((ParticleSet::new(positions, metrics)?, g[D + Mon::Metric::WORDS].clone())))
}

fn organize_case<C: Comm, const D: usize, Mon: aniso_particles::monitor::Monitor<D> + Clone>(
    c: &C,
    points: &[[f64; D]],
    monitor: Mon,
) -> Result<OrganizeChecked, String>
where
    Const<D>: SpaceDim<D>,
    Mon::Metric: Pack,
{
    use aniso_particles::optim::{Backtracking, Lbfgs};
    use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
    let e = |e: Error| e.to_string();
    let n = points.len();
    let h = (1.0 / n as f64).powf(1.0 / D as f64);
    let domain = PeriodicBox::new([0.0; D], [1.0; D], [false; D]).map_err(e)?;
    let seeds = [1u64, 2, 3];
    let mut serial = Vec::new();
    let mut ranks = Vec::new();
    let (mut close_pairs, mut inside) = (0, true);
    for seed in seeds {
        let mut opts = OrganizeOptions::new(domain);
        opts.seed = seed;
        let mut org = SelfOrganizer::new(monitor.clone(), Lbfgs::new(Backtracking::default()), opts);
        // One process, on rank 0 only.
        if c.rank() == 0 {
            let mut set = ParticleSet::with_uniform_metric(points.to_vec(), Iso::new(h).map_err(e)?).map_err(e)?;
            set.add_field("u", points.iter().map(|x| front(x).0).collect()).map_err(e)?;
            let r = org.run(&set, "u", &mut ()).map_err(e)?;
            let (g, f) = organize_errors(&r.set, r.set.field("u").map_err(e)?).map_err(e)?;
            serial.push((r.set.len() as f64, g, f));
        }
        let mut org = SelfOrganizer::new(monitor.clone(), Lbfgs::new(Backtracking::default()), opts);
        if let Some((set, carried)) = organize_on_ranks(c, points, &mut org).map_err(e)? {
            let (g, f) = organize_errors(&set, &carried).map_err(e)?;
            ranks.push((set.len() as f64, g, f));
            close_pairs += aniso_particles::neighbors::NeighborList::gather(&set, 0.5, None).map_err(e)?.nnz();
            inside &= set.positions().iter().all(|x| x.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }
    let mean =
        |v: &[(f64, f64, f64)], k: usize| v.iter().map(|t| [t.0, t.1, t.2][k]).sum::<f64>() / v.len().max(1) as f64;
    let counts: Vec<f64> = serial.iter().map(|t| t.0).collect();
    let spread = (counts.iter().cloned().fold(0.0, f64::max) - counts.iter().cloned().fold(f64::INFINITY, f64::min))
        / mean(&serial, 0).max(1.0);
    Ok(OrganizeChecked {
        n: (mean(&serial, 0), mean(&ranks, 0)),
        spread: if serial.is_empty() { 0.0 } else { spread },
        gradient_error: (mean(&serial, 1), mean(&ranks, 1)),
        field_error: (mean(&serial, 2), mean(&ranks, 2)),
        close_pairs,
        inside,
    })
}
