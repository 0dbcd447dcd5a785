//! Self-organization on the paper's ridge at test-sized resolutions: the properties Algorithm 1
//! promises (neighbour counts, no close pairs, well-posed stencils), convergence with refinement,
//! the anisotropic saving at equal error, monotone minimizers on the particle energy,
//! determinism across thread counts, and typed errors for bad parameters.

use std::ops::ControlFlow;

use aniso_particles::monitor::{FieldSample, GradientAligned, HessianMetric, Isotropic, Monitor, Resolution};
use aniso_particles::neighbors::PeriodicBox;
use aniso_particles::observe::Event;
use aniso_particles::optim::*;
use aniso_particles::organize::adapt::needed_neighbors;
use aniso_particles::organize::{
    FillOptions, Morse, OrganizeOptions, OrganizeTermination, PairEnergy, PairPotential, SelfOrganizer, StartRule,
};
use aniso_particles::prelude::*;
use paper::experiments::{MonitorKind, RidgeRun, column, count_at_error, lattice_start, ridge, ridge_start};
use paper::fixed::{organize_field_from, organize_ridge, organize_to_tolerance};

fn lbfgs() -> Lbfgs<Backtracking> {
    Lbfgs::new(Backtracking::default())
}

/// Neighbour counts against each particle's need, close pairs and particles outside the box.
fn check_properties(r: &RidgeRun, max_short: f64, label: &str) {
    let metrics: Vec<Tensor<2>> = r.tensors.iter().map(|t| Tensor::from_matrix(*t).unwrap()).collect();
    let set = ParticleSet::new(r.positions.clone(), metrics).unwrap();
    let nn = NeighborList::gather(&set, 2.0, None).unwrap();
    let close = NeighborList::gather(&set, 0.5, None).unwrap().symmetrized().unwrap();
    assert_eq!(close.nnz(), 0, "{label}: particles closer than the removal bound");
    let m = Derivative::<2>::dx().basis(2, true).unwrap().len();
    let min = nn.support_sizes().min().unwrap();
    assert!(min >= m, "{label}: a particle has {min} neighbours, the basis has {m}");
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let o = OrganizeOptions::new(domain);
    let need = needed_neighbors(set.positions(), set.metrics(), o.r_star, o.n_star, o.n_abs, &domain);
    // Every particle's need: N* where its neighbourhood lies inside the box, its part of N*
    // (at least N_abs) where it crosses a wall.
    let short = (0..set.len()).filter(|&p| nn.row(p).len() < need[p]).count();
    assert!(need.contains(&o.n_star), "{label}: no particle away from the walls");
    assert!(
        short as f64 <= max_short * set.len() as f64,
        "{label}: {short} of {} particles have fewer neighbours than they need",
        set.len()
    );
    assert!(r.positions.iter().all(|p| p.iter().all(|c| (0.0..=1.0).contains(c))), "{label}: particle outside the box");
}

#[test]
fn ridge_iso_and_aniso() {
    let iso: Vec<RidgeRun> =
        [0.25, 0.14, 0.08].iter().map(|&d| organize_ridge(d, MonitorKind::Iso, 7).unwrap()).collect();
    let aniso: Vec<RidgeRun> =
        [0.25, 0.14].iter().map(|&d| organize_ridge(d, MonitorKind::Aniso(5.0), 7).unwrap()).collect();
    for r in &iso {
        check_properties(r, 0.0, &format!("iso Dmax {}", r.dmax));
    }
    for r in &aniso {
        check_properties(r, 0.0, &format!("aniso Dmax {}", r.dmax));
    }
    // Every run settles (no insertion, no removal in its last iteration, energy converged);
    // with the paper's directional pair weight the anisotropic ones cycle.
    for r in iso.iter().chain(&aniso) {
        assert_eq!(r.termination, OrganizeTermination::Converged, "Dmax {}: churn {:?}", r.dmax, r.churn);
        assert_eq!(r.churn.last(), Some(&0), "Dmax {}: churn {:?}", r.dmax, r.churn);
        assert_eq!(r.short, 0);
    }
    // Refinement: max error against h = N^{-1/2}, order-2 operators.
    let (a, b) = (&iso[0], &iso[2]);
    let slope = (a.max_error / b.max_error).ln() / (0.5 * (b.n as f64 / a.n as f64).ln());
    assert!((1.5..=3.0).contains(&slope), "iso error slope {slope:.2}");
    // The anisotropic saving at equal max error.
    let pts: Vec<(f64, usize)> = iso.iter().map(|r| (r.max_error, r.n)).collect();
    for r in &aniso {
        let ratio = count_at_error(&pts, r.max_error).unwrap() / r.n as f64;
        assert!(ratio >= 3.0, "Dmax {}: only {ratio:.2}× fewer particles", r.dmax);
    }
}

/// From a fill in the target metric (METHOD §10) the runs only polish: isotropic, gradient-aligned
/// and Hessian monitors at Dmax 0.045 end `Converged` (measured: in 20, 24 and 30 outer
/// iterations; the bound here leaves room for rounding differences between machines), nothing
/// inserted or removed in the last, every particle with its neighbours.
#[test]
fn runs_from_the_fill_converge() {
    for monitor in [MonitorKind::Iso, MonitorKind::Aniso(5.0), MonitorKind::Hessian { c: 0.045, cap: 5.0 }] {
        let rule = StartRule::Fill(FillOptions::default());
        let r = organize_field_from(rule, &ridge_start().unwrap(), ridge, 0.045, monitor, 7).unwrap();
        let label = format!("{monitor:?}");
        assert_eq!(r.termination, OrganizeTermination::Converged, "{label}: churn {:?}", r.churn);
        assert!(r.outer <= 40, "{label}: {} outer iterations", r.outer);
        assert_eq!(r.churn.last(), Some(&0), "{label}");
        check_properties(&r, 0.0, &label);
    }
}

/// The same in 3D, on Fig. 8's column at Dmax 0.35 (a 16³ lattice carrying the field): isotropic
/// and gradient-aligned runs from the fill end `Converged` with nothing inserted or removed in the
/// last iteration and no particle short (measured with the field on a 25³ lattice: 14 and 16
/// outer iterations; before the 3D potential cut-off, fill spacing, wall need and mirror walls
/// the isotropic run took 124 and insertion fed the walls in every one of them).
#[test]
fn column_runs_from_the_fill_converge_in_3d() {
    let start = lattice_start::<3>(16, |x| column(x).0).unwrap();
    for monitor in [MonitorKind::Iso, MonitorKind::Aniso(5.0)] {
        let rule = StartRule::Fill(FillOptions::default());
        let r = organize_field_from(rule, &start, column, 0.35, monitor, 5).unwrap();
        let label = format!("{monitor:?}");
        assert_eq!(r.termination, OrganizeTermination::Converged, "{label}: churn {:?}", r.churn);
        assert!(r.outer <= 30, "{label}: {} outer iterations", r.outer);
        assert_eq!(r.churn.last(), Some(&0), "{label}");
        assert_eq!(r.short, 0, "{label}");
    }
}

#[test]
fn minimizers_lower_the_particle_energy_monotonically() {
    let start = ridge_start().unwrap();
    let res = Resolution::new(0.001, 0.1, 2.0).unwrap();
    let grad: Vec<[f64; 2]> = start.positions().iter().map(|p| ridge(p).1).collect();
    let sample = FieldSample {
        positions: start.positions(),
        values: start.field("u").unwrap(),
        gradient: &grad,
        hessian: None,
        domain: None,
        smoothing: None,
    };
    let metrics = GradientAligned::new(res, 5.0).unwrap().resolution(&sample).unwrap();
    let set = ParticleSet::new(start.positions().to_vec(), metrics.clone()).unwrap();
    let pairs = NeighborList::gather(&set, 2.6, None).unwrap().symmetrized().unwrap();
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let x0: Vec<f64> = start.positions().iter().flat_map(|p| p.iter().copied()).collect();
    let opts = MinimizeOptions { max_iterations: 15, gradient_tolerance: 0.0, value_tolerance: 0.0 };
    fn run<M: Minimizer>(
        m: &mut M,
        e: &mut PairEnergy<'_, 2, Tensor<2>>,
        x0: &[f64],
        o: &MinimizeOptions,
    ) -> (f64, Vec<f64>) {
        let mut x = x0.to_vec();
        let mut g = vec![0.0; x.len()];
        let f0 = e.value_and_gradient(&x, &mut g);
        let mut values = vec![f0];
        let mut obs = |ev: &Event| {
            if let Event::Iteration(i) = ev {
                values.push(i.value);
            }
            ControlFlow::Continue(())
        };
        m.minimize(e, &mut x, o, &mut obs).unwrap();
        (f0, values)
    }
    let mut e = PairEnergy::new(&metrics, &pairs, Some(&domain), Morse::new(2.0).unwrap(), 0.3).unwrap();
    let results = [
        ("sd", run(&mut SteepestDescent::new(Backtracking::default()), &mut e, &x0, &opts)),
        ("cg", run(&mut NonlinearCg::new(StrongWolfe::for_cg()), &mut e, &x0, &opts)),
        ("bfgs", run(&mut Bfgs::new(StrongWolfe::default()), &mut e, &x0, &opts)),
        ("lbfgs", run(&mut Lbfgs::new(Backtracking::default()), &mut e, &x0, &opts)),
    ];
    for (name, (f0, values)) in results {
        assert!(values.len() > 5, "{name}: only {} steps", values.len() - 1);
        assert!(values.windows(2).all(|w| w[1] <= w[0]), "{name}: energy rose");
        assert!(*values.last().unwrap() < f0, "{name}: no decrease");
    }
}

#[test]
fn same_seed_same_result_on_one_and_two_threads() {
    let run = |threads| {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| {
            let r = organize_ridge(0.14, MonitorKind::Aniso(5.0), 3).unwrap();
            let bits: Vec<u64> = r.positions.iter().flat_map(|p| p.iter().map(|v| v.to_bits())).collect();
            (r.n, bits, r.max_error.to_bits())
        })
    };
    assert!(run(1) == run(2), "results differ between 1 and 2 threads");
}

#[test]
fn periodic_box_keeps_particles_inside() {
    let n = 24;
    let h = 1.0 / n as f64;
    let pts: Vec<[f64; 2]> = (0..n * n).map(|i| [((i % n) as f64 + 0.5) * h, ((i / n) as f64 + 0.5) * h]).collect();
    let tau = std::f64::consts::TAU;
    let mut set = ParticleSet::with_uniform_metric(pts.clone(), Iso::new(h).unwrap()).unwrap();
    set.add_field("u", pts.iter().map(|p| (tau * p[0]).sin() * (tau * p[1]).cos()).collect()).unwrap();
    let domain = PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap();
    let mut opts = OrganizeOptions::new(domain);
    opts.max_outer = 40;
    let res = Resolution::new(0.01, 0.1, 2.0).unwrap();
    let r = SelfOrganizer::new(Isotropic { resolution: res }, lbfgs(), opts).run(&set, "u", &mut ()).unwrap();
    assert!(r.set.positions().iter().all(|p| p.iter().all(|c| (0.0..1.0).contains(c))));
    // No wall: every particle needs N*, and the interpolated field stays accurate across the seam.
    let u = r.set.field("u").unwrap();
    let err = r
        .set
        .positions()
        .iter()
        .zip(u)
        .map(|(p, v)| (v - (tau * p[0]).sin() * (tau * p[1]).cos()).abs())
        .fold(0.0, f64::max);
    assert!(err < 0.05, "interpolated field error {err}");
}

#[test]
fn monitors_on_known_fields() {
    let res = Resolution::new(0.001, 0.2, 2.0).unwrap();
    let (pts, _) = sample::distorted_grid::<3>(6, 0.0, 1.0, 0.2, 5).unwrap();
    // ∇u ∥ e_z: the 3D fall-back completes the frame.
    let grad: Vec<[f64; 3]> = vec![[0.0, 0.0, 10.0]; pts.len()];
    let vals = vec![0.0; pts.len()];
    let s =
        FieldSample { positions: &pts, values: &vals, gradient: &grad, hessian: None, domain: None, smoothing: None };
    let t = GradientAligned::new(res, 5.0).unwrap().resolution(&s).unwrap();
    let h1 = res.spacing(10.0);
    for m in &t {
        let (len, dirs) = m.axes();
        assert!((len[2] - h1).abs() < 1e-12 && dirs[2][2].abs() > 1.0 - 1e-9, "{len:?} {dirs:?}");
        assert!(len[0] <= 5.0 * h1 + 1e-12);
    }
    // Zero gradient: isotropic Dmax.
    let zero = vec![[0.0; 3]; pts.len()];
    let s = FieldSample { gradient: &zero, ..s };
    let t = GradientAligned::new(res, 5.0).unwrap().resolution(&s).unwrap();
    assert!(t.iter().all(|m| (m.extent() - 0.2).abs() < 1e-12 && (m.min_axis() - 0.2).abs() < 1e-12));
    // Hessian metric: u = 50 x² + 2 y² + z²/2 has eigenvalues 100, 4, 1.
    let hess = vec![Matrix::<3>::from_diagonal(&Vector::<3>::new(100.0, 4.0, 1.0)); pts.len()];
    let s = FieldSample { hessian: Some(&hess), ..s };
    let hm = HessianMetric { resolution: res, c: 0.1, max_anisotropy: 100.0 };
    let t = hm.resolution(&s).unwrap();
    let (len, _) = t[0].axes();
    assert!((len[2] - 0.01).abs() < 1e-12 && (len[1] - 0.05).abs() < 1e-12 && (len[0] - 0.1).abs() < 1e-12, "{len:?}");
    assert!(hm.resolution(&FieldSample { hessian: None, ..s }).is_err());
}

#[test]
fn bad_parameters_and_unreachable_targets() {
    assert!(Resolution::new(0.1, 0.01, 2.0).is_err(), "Dmin > Dmax");
    assert!(Resolution::new(f64::NAN, 0.1, 2.0).is_err());
    let start = ridge_start().unwrap();
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let res = Resolution::new(0.001, 0.1, 2.0).unwrap();
    let mut opts = OrganizeOptions::new(domain);
    opts.n_star = 4;
    let e = SelfOrganizer::new(Isotropic { resolution: res }, lbfgs(), opts).run(&start, "u", &mut ()).unwrap_err();
    assert!(e.to_string().contains("basis size"), "{e}");
    for cutoff in [1.0, 2.5, f64::NAN] {
        let mut opts = OrganizeOptions::new(domain);
        opts.potential_cutoff = cutoff;
        let e = SelfOrganizer::new(Isotropic { resolution: res }, lbfgs(), opts).run(&start, "u", &mut ()).unwrap_err();
        assert!(matches!(&e, Error::InvalidParameter { name, .. } if name == "potential_cutoff"), "{cutoff}: {e}");
    }
    let mut opts = OrganizeOptions::new(domain);
    opts.n_abs = 16;
    let e = SelfOrganizer::new(Isotropic { resolution: res }, lbfgs(), opts).run(&start, "u", &mut ()).unwrap_err();
    assert!(e.to_string().contains("N_abs = 16"), "{e}");
    let empty = ParticleSet::<2, Iso>::new(vec![], vec![]).unwrap();
    let opts = OrganizeOptions::new(domain);
    assert!(SelfOrganizer::new(Isotropic { resolution: res }, lbfgs(), opts).run(&empty, "u", &mut ()).is_err());
    assert!(matches!(
        SelfOrganizer::new(Isotropic { resolution: res }, lbfgs(), opts).run(&start, "missing", &mut ()),
        Err(Error::UnknownField(_))
    ));
    // A monitor asking for more particles than allowed: a typed error before any insertion, not
    // a runaway. Spacings of at most Dmax = 0.01 on the unit square demand at least 1/Dmax² = 10⁴
    // particles (det D ≤ Dmax²), which the start lattice's cells integrate exactly.
    let mut capped = OrganizeOptions::new(domain);
    capped.max_particles = aniso_particles::organize::ParticleLimit::Fixed(2000);
    let fine = Resolution::new(0.001, 0.01, 2.0).unwrap();
    let e = SelfOrganizer::new(Isotropic { resolution: fine }, lbfgs(), capped).run(&start, "u", &mut ()).unwrap_err();
    match e {
        Error::TooManyParticles { ref what, requested, limit, .. } => {
            assert!(what.contains("demand") && limit == 2000 && requested >= 10_000, "{e}")
        }
        other => panic!("expected TooManyParticles, got {other}"),
    }
    // A run cut short stops with a report saying so.
    let mut short = OrganizeOptions::new(domain);
    short.max_outer = 2;
    let r = SelfOrganizer::new(Isotropic { resolution: fine }, lbfgs(), short).run(&start, "u", &mut ()).unwrap();
    assert_eq!(r.termination, OrganizeTermination::MaxIterations);
    assert_eq!(r.history.len(), 2);
    assert!(r.short > 0);
}

/// The corrected vicinity (a second pass of Eq. 11 over `r*` times the corrected spacing) lies
/// between the paper's rule and the pointwise resolution: `D_paper ≤ D_corrected ≤ D̃`, and it is
/// strictly coarser somewhere on a field with a sharp feature.
#[test]
fn corrected_vicinity_lies_between_the_paper_rule_and_pointwise() {
    use aniso_particles::monitor::Vicinity;
    let (pts, _) = sample::distorted_grid::<2>(30, 0.0, 1.0, 0.2, 3).unwrap();
    let grad: Vec<[f64; 2]> =
        pts.iter().map(|p| [200.0 * (p[0] - 0.5) * (-50.0 * (p[0] - 0.5).powi(2)).exp(), 0.0]).collect();
    let vals = vec![0.0; pts.len()];
    let s =
        FieldSample { positions: &pts, values: &vals, gradient: &grad, hessian: None, domain: None, smoothing: None };
    let mut res = Resolution::new(0.005, 0.2, 2.0).unwrap();
    let paper = Isotropic { resolution: res }.resolution(&s).unwrap();
    res.vicinity = Vicinity::Corrected;
    let corr = Isotropic { resolution: res }.resolution(&s).unwrap();
    let mut coarser = 0;
    for ((a, b), g) in paper.iter().zip(&corr).zip(&grad) {
        let pointwise = res.spacing(g[0].hypot(g[1]));
        assert!(a.h() <= b.h() + 1e-15 && b.h() <= pointwise + 1e-15, "{} {} {}", a.h(), b.h(), pointwise);
        coarser += (b.h() > a.h() * 1.01) as usize;
    }
    assert!(coarser > pts.len() / 10, "only {coarser} particles coarser");
    // The anisotropic monitor accepts the rule too.
    let t = GradientAligned::new(res, 5.0).unwrap().resolution(&s).unwrap();
    assert_eq!(t.len(), pts.len());
}

/// METHOD §9: asked for a relative max gradient error ε, the rounds deliver a true error within
/// [0.5 ε, 1.5 ε] (measured against the exact gradient), the last round's estimate tracks the
/// true error within 25 %, and a tolerance 3.3× tighter costs more particles but, with the
/// ridge's one-dimensional variation, fewer than the isotropic law `N ∝ ε^{−D/r}` (≈ 3.3×).
#[test]
fn error_target_meets_the_tolerance_on_the_ridge() {
    let mut n = Vec::new();
    for eps in [1e-2, 3e-3] {
        let r = organize_to_tolerance(&ridge_start().unwrap(), ridge, eps, 0.25, 5.0, 7).unwrap();
        let e = r.run.max_error;
        assert!(r.met, "ε = {eps}: not met, rounds {:?}", r.rounds);
        assert!(r.rounds.len() <= 6);
        assert!(e >= 0.5 * eps && e <= 1.5 * eps, "ε = {eps}: true max error {e:.3e}");
        let est = r.rounds.last().unwrap().estimate;
        assert!((est / e - 1.0).abs() < 0.25, "ε = {eps}: estimate {est:.3e}, true {e:.3e}");
        check_properties(&r.run, 0.02, &format!("tolerance {eps}"));
        n.push(r.run.n as f64);
    }
    let growth = n[1] / n[0];
    assert!(growth > 1.2 && growth < 10.0f64 / 3.0, "N grew {growth:.2}× for a 3.3× tighter tolerance");
}

/// The minimizer's iterations inside self-organization reach the user's observer (one event per
/// descent step), and a stop asked for on one of them stops the run.
#[test]
fn observer_sees_the_inner_iterations_and_can_stop_them() {
    let res = Resolution::new(0.001, 0.14, 2.0).unwrap();
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let mut inner = 0usize;
    let mut count = |e: &Event| {
        if let Event::Iteration(_) = e {
            inner += 1;
        }
        ControlFlow::Continue(())
    };
    let r = SelfOrganizer::new(GradientAligned::new(res, 5.0).unwrap(), lbfgs(), OrganizeOptions::new(domain))
        .run(&ridge_start().unwrap(), "u", &mut count)
        .unwrap();
    assert_eq!(inner, r.descent_steps, "{inner} iteration events for {} descent steps", r.descent_steps);
    let mut seen = 0usize;
    let mut stop = |e: &Event| {
        if let Event::Iteration(_) = e {
            seen += 1;
            if seen == 7 {
                return ControlFlow::Break(());
            }
        }
        ControlFlow::Continue(())
    };
    let s = SelfOrganizer::new(GradientAligned::new(res, 5.0).unwrap(), lbfgs(), OrganizeOptions::new(domain))
        .run(&ridge_start().unwrap(), "u", &mut stop)
        .unwrap();
    assert_eq!(s.termination, OrganizeTermination::Stopped);
    assert_eq!(s.history.len(), 2, "stopped in the second outer iteration (5 steps each)");
}

/// The pair potential and the kernel window are type parameters of the organizer: a user's
/// potential is truncated at the options' cut-off (a copy of Morse built at another cut-off gives
/// bitwise the default run), a user's window reaches the derivatives and the interpolation (a
/// copy of the Gaussian gives bitwise the default run; a compact Wendland window changes the
/// particles and still settles, with the same properties).
#[test]
fn user_potential_and_window_reach_the_organizer() {
    #[derive(Clone, Copy, Debug)]
    struct MyMorse(Morse);
    impl PairPotential for MyMorse {
        fn truncated(&self, cutoff: f64) -> Result<Self> {
            Morse::new(cutoff).map(MyMorse)
        }
        fn cutoff(&self) -> f64 {
            self.0.cutoff()
        }
        fn eval(&self, s: f64) -> (f64, f64) {
            self.0.eval(s)
        }
    }
    #[derive(Clone, Copy, Debug)]
    struct MyGaussian;
    impl Window for MyGaussian {
        fn weight(&self, r2: f64) -> f64 {
            (-r2).exp()
        }
        fn sqrt_weight(&self, r2: f64) -> f64 {
            (-0.5 * r2).exp()
        }
    }
    #[derive(Clone, Copy, Debug)]
    struct Wendland;
    impl Window for Wendland {
        fn weight(&self, r2: f64) -> f64 {
            let r = r2.sqrt() / 2.5;
            if r >= 1.0 { 0.0 } else { (1.0 - r).powi(4) * (4.0 * r + 1.0) }
        }
    }
    let res = Resolution::new(0.001, 0.14, 2.0).unwrap();
    let domain = PeriodicBox::new([0.0; 2], [1.0; 2], [false; 2]).unwrap();
    let mut opts = OrganizeOptions::new(domain);
    opts.potential_cutoff = 1.8;
    let organizer = || SelfOrganizer::new(GradientAligned::new(res, 5.0).unwrap(), lbfgs(), opts);
    let start = ridge_start().unwrap();
    let base = organizer().run(&start, "u", &mut ()).unwrap();
    let mine = organizer()
        .with_potential(MyMorse(Morse::new(2.5).unwrap()))
        .with_window(MyGaussian)
        .run(&start, "u", &mut ())
        .unwrap();
    assert!(base.set.positions() == mine.set.positions(), "same potential and window, other types");
    assert!(base.set.field("u").unwrap() == mine.set.field("u").unwrap());
    let other = organizer().with_potential(Morse::new(2.0).unwrap()).run(&start, "u", &mut ()).unwrap();
    assert!(base.set.positions() == other.set.positions(), "the prototype's own cut-off is not used");
    let w = organizer().with_window(Wendland).run(&start, "u", &mut ()).unwrap();
    assert!(w.set.positions() != base.set.positions(), "the window reaches the run");
    assert_eq!(w.termination, OrganizeTermination::Converged, "{:?}", w.termination);
    let close = NeighborList::gather(&w.set, 0.5, None).unwrap().symmetrized().unwrap();
    assert_eq!(close.nnz(), 0, "Wendland run: particles closer than the removal bound");
    // The field carried over by the Wendland kernels' interpolation stays near the exact ridge.
    let err = w
        .set
        .positions()
        .iter()
        .zip(w.set.field("u").unwrap())
        .map(|(x, v)| (v - ridge(x).0).abs())
        .fold(0.0, f64::max);
    let base_err = base
        .set
        .positions()
        .iter()
        .zip(base.set.field("u").unwrap())
        .map(|(x, v)| (v - ridge(x).0).abs())
        .fold(0.0, f64::max);
    assert!(err < 3.0 * base_err.max(1e-6), "interpolation error {err:e} against {base_err:e} with the Gaussian");
}
