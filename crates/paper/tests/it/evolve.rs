//! Time stepping: design order of the Runge–Kutta schemes, the reference solver's exactness and
//! convergence, periodic boundaries, a collapsing time step, and the files users look at.

use aniso_particles::dist;
use aniso_particles::evolve::models::laplacian_method;
use aniso_particles::evolve::*;
use aniso_particles::io::vtk::{read_pvd, read_pvtp, read_vtp_summary};
use aniso_particles::monitor::{Isotropic, Resolution};
use aniso_particles::optim::{Backtracking, Lbfgs};
use aniso_particles::organize::{OrganizeOptions, SelfOrganizer};
use aniso_particles::prelude::*;
use paper::burgers::{self, BurgersCase, BurgersOutput, u0};
use paper::experiments::{MonitorKind, lattice_start};
use paper::spectral::SpectralBurgers;
use std::f64::consts::TAU;

fn unit_box() -> PeriodicBox<2> {
    PeriodicBox::fully_periodic([0.0; 2], [1.0; 2]).unwrap()
}

fn mode(x: &[f64; 2]) -> f64 {
    (TAU * x[0]).sin() * (TAU * x[1]).sin()
}

/// On a periodic lattice moving with a constant velocity, `sin 2πx sin 2πy` is an eigenvector of
/// the (translation-invariant, reflection-symmetric) DC-PSE Laplacian, so the semi-discrete
/// solution is exactly `e^{λ_h t} u(0)`: the only error left is the time integrator's, which must
/// fall as `Δt^p` (p = 1, 2, 4) when the step is halved.
#[test]
fn runge_kutta_reaches_its_design_order() {
    let set = lattice_start::<2>(16, mode).unwrap();
    let l = laplacian_method::<2>(2).unwrap().stencils(&set, &[Derivative::laplacian()], Some(&unit_box())).unwrap();
    let u = set.field("u").unwrap().to_vec();
    let lu = l.stencils[0].apply_vec(&u).unwrap();
    let p = (0..u.len()).max_by(|&a, &b| u[a].abs().total_cmp(&u[b].abs())).unwrap();
    let lambda = lu[p] / u[p];
    // The order-2 Laplacian on a 16² lattice: within 10 % of −8π².
    assert!((lambda / (-2.0 * TAU * TAU) - 1.0).abs() < 0.1, "λ_h = {lambda}");
    let t_end = 0.01;
    for scheme in [Scheme::Euler, Scheme::Rk2, Scheme::Rk4] {
        let mut errors = Vec::new();
        for c_d in [0.4, 0.2, 0.1] {
            let mut o = EvolveOptions::new(unit_box());
            o.scheme = scheme;
            o.cfl_diffusion = c_d;
            let model = AdvectionDiffusion::new([0.3, 0.1], 1.0).unwrap();
            let mut sim = Lagrangian::new(set.clone(), model, NoReorganization, o).unwrap();
            sim.run(t_end, &mut (), |_, _| Ok(())).unwrap();
            let exact = (lambda * t_end).exp();
            let got = sim.set().field("u").unwrap();
            let err = got.iter().zip(&u).fold(0.0f64, |a, (g, u0)| a.max((g - exact * u0).abs()));
            errors.push(err);
            println!("{scheme:?} c_d {c_d}: steps {}, error {err:.3e}", sim.steps());
        }
        for w in errors.windows(2) {
            let rate = (w[0] / w[1]).log2();
            assert!((rate - scheme.order() as f64).abs() < 0.3, "{scheme:?}: errors {errors:?}, rate {rate:.2}");
        }
    }
}

/// Without advection the integrating factor makes the reference exact: `cos 2πx cos 2πy` decays
/// as `e^{−8π² t}`.
#[test]
fn reference_solver_is_exact_for_the_heat_equation() {
    let t = 0.01;
    let s = SpectralBurgers::new(16, 0.0).unwrap().solve(u0, t).unwrap();
    let decay = (-2.0 * TAU * TAU * t).exp();
    for p in [[0.1, 0.2], [0.77, 0.31], [0.5, 0.5]] {
        assert!((s.eval(p) - decay * u0(p[0], p[1])).abs() < 1e-13, "{p:?}");
    }
    assert!((s.max_abs() - decay).abs() < 1e-13);
}

/// The reference converges under refinement (32, 64, 128 points per axis) on the paper's case:
/// spectral convergence makes each difference much smaller than the one before.
#[test]
fn reference_solver_converges() {
    let pts: Vec<[f64; 2]> =
        (0..400).map(|i| [(i % 20) as f64 / 20.0 + 0.013, (i / 20) as f64 / 20.0 + 0.007]).collect();
    let (d1, d2, fine) = SpectralBurgers::new(32, 100.0).unwrap().refinement_study(u0, 0.126 / 100.0, &pts).unwrap();
    assert!(d2 < d1 / 20.0 && d2 < 1e-3, "differences {d1:.2e}, {d2:.2e}");
    assert_eq!(fine.n(), 128);
    // The solution is still bounded by its initial maximum (a maximum principle).
    assert!(fine.max_abs() <= 1.0 + 1e-9);
}

/// Particles leaving the box re-enter on the other side, exactly where a wrapped straight path
/// puts them; and a periodic field stays periodic through self-organization: the error along
/// the box edges is no larger than inside.
#[test]
fn periodic_boundaries() {
    let c = [1.0, 0.6];
    let kappa = 0.01;
    let t_end = 0.3;
    let exact = |x: &[f64; 2], t: f64| {
        (-2.0 * TAU * TAU * kappa * t).exp() * (TAU * (x[0] - c[0] * t)).sin() * (TAU * (x[1] - c[1] * t)).cos()
    };
    // Without self-organization: every particle moved by c t, wrapped.
    let start = lattice_start::<2>(20, |x| exact(x, 0.0)).unwrap();
    let mut o = EvolveOptions::new(unit_box());
    o.reorganize_every = None;
    let model = AdvectionDiffusion::new(c, kappa).unwrap();
    let mut sim = Lagrangian::new(start.clone(), model, NoReorganization, o).unwrap();
    sim.run(t_end, &mut (), |_, _| Ok(())).unwrap();
    let mut wrapped = 0;
    for (p0, p) in start.positions().iter().zip(sim.set().positions()) {
        for k in 0..2 {
            let moved = p0[k] + c[k] * t_end;
            wrapped += (moved >= 1.0) as usize;
            assert!((p[k] - (moved - moved.floor())).abs() < 1e-12 && (0.0..1.0).contains(&p[k]), "{p0:?} → {p:?}");
        }
    }
    assert!(wrapped > 100, "only {wrapped} coordinates wrapped");

    // With self-organization every 10 steps.
    let res = Resolution::new(0.03, 0.06, 2.0).unwrap();
    let mut oo = OrganizeOptions::new(unit_box());
    oo.interpolation_order = 3;
    oo.max_outer = 40;
    let org = SelfOrganizer::new(Isotropic { resolution: res }, Lbfgs::new(Backtracking::default()), oo);
    let mut o = EvolveOptions::new(unit_box());
    o.reorganize_every = Some(10);
    let mut sim = Lagrangian::new(start, AdvectionDiffusion::new(c, kappa).unwrap(), org, o).unwrap();
    sim.run(t_end, &mut (), |_, _| Ok(())).unwrap();
    assert!(sim.reorganizations() >= 2);
    let set = sim.set();
    let u = set.field("u").unwrap();
    let (mut edge, mut inner): (f64, f64) = (0.0, 0.0);
    for (p, v) in set.positions().iter().zip(u) {
        assert!((0.0..1.0).contains(&p[0]) && (0.0..1.0).contains(&p[1]));
        let e = (v - exact(p, t_end)).abs();
        let near = p.iter().any(|&x| !(0.08..0.92).contains(&x));
        if near { edge = edge.max(e) } else { inner = inner.max(e) }
    }
    let amplitude = (-2.0 * TAU * TAU * kappa * t_end).exp();
    assert!(inner < 0.05 * amplitude, "interior error {inner:.2e}");
    assert!(edge <= 1.5 * inner, "seam: edge error {edge:.2e} against interior {inner:.2e}");
}

/// A time step that collapses below the bound stops the run with a typed error naming the particle
/// that set it, and leaves the state as it was.
#[test]
fn collapsing_time_step_is_an_error() {
    let start = lattice_start::<2>(10, mode).unwrap();
    let mut o = EvolveOptions::new(unit_box());
    o.min_dt = 1e-6;
    let mut sim =
        Lagrangian::new(start, AdvectionDiffusion::new([1e9, 0.0], 0.0).unwrap(), NoReorganization, o).unwrap();
    let before = sim.set().positions().to_vec();
    match sim.run(1.0, &mut (), |_, _| Ok(())) {
        Err(Error::StepCollapsed { step: 1, dt, min_dt, .. }) => assert!(dt < min_dt),
        other => panic!("expected StepCollapsed, got {other:?}"),
    }
    assert_eq!(sim.set().positions(), &before[..]);
    // Bad options are parameter errors.
    let mut o = EvolveOptions::new(unit_box());
    o.reorganize_every = Some(0);
    let start = lattice_start::<2>(10, mode).unwrap();
    assert!(matches!(
        Lagrangian::new(start, AdvectionDiffusion::new([1.0, 0.0], 0.1).unwrap(), NoReorganization, o),
        Err(Error::InvalidParameter { .. })
    ));
}

/// The paper's case, gradient-aligned, cut short and coarse for a test: t = 0.03/Re, Dmin 0.03,
/// a 24² start, a 64² reference, self-organized every 3 steps.
fn short_case() -> BurgersCase {
    let paper = BurgersCase::paper(MonitorKind::Aniso(5.0));
    BurgersCase { t_end: 0.03 / paper.re, dmin: 0.03, start_n: 24, reference_n: 64, reorganize_every: 3, ..paper }
}

/// A short Burgers run writes a VTK series with a `.pvd` collection (read back: one entry per
/// snapshot, every file with the particles of its time, the fields and the 3×3 smoothing tensor)
/// and an SVG picture with one mark per particle; its error against the reference is small.
#[test]
fn burgers_files_and_accuracy() {
    let dir = std::env::temp_dir().join(format!("aniso-evolve-test-{}", std::process::id()));
    let case = short_case();
    let reference = case.reference().unwrap();
    let out = BurgersOutput { vtk_dir: Some(dir.join("vtk")), vtk_every: 2, png_dir: Some(dir.clone()) };
    let r = burgers::run(&case, &reference, &out, &mut ()).unwrap();
    assert!(r.max_error < 0.02, "max error {:.2e}", r.max_error);
    assert!(r.reorganizations >= 1 && r.n_history.len() == r.steps + 1);
    let series = read_pvd(&dir.join("vtk").join("burgers_aniso.pvd")).unwrap();
    assert_eq!(series.len(), 1 + (r.steps - 1) / 2 + 1, "{} steps", r.steps);
    assert!(series.windows(2).all(|w| w[0].0 < w[1].0));
    let (n_last, arrays) = read_vtp_summary(&series.last().unwrap().1).unwrap();
    assert_eq!(n_last, r.n);
    for (name, comps) in [("u", 1), ("u_reference", 1), ("error", 1), ("smoothing_tensor", 9), ("neighbors", 1)] {
        assert!(arrays.contains(&(name.to_string(), comps)), "{name} missing from {arrays:?}");
    }
    let (n_first, first_arrays) = read_vtp_summary(&series[0].1).unwrap();
    assert_eq!(n_first, r.n_history[0].1);
    assert!(first_arrays.contains(&("neighbors".to_string(), 1)), "{first_arrays:?}");
    let svg = std::fs::read_to_string(dir.join("burgers_aniso_final.svg")).unwrap();
    assert_eq!(svg.matches("<circle").count(), r.n, "one mark per particle");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Burgers to a tolerance (the error-target monitor at the start and at every re-organization):
/// a tolerance three times tighter takes more particles and gives a smaller error of `u`, and
/// the re-organizations keep the particle count near the start's (the tolerance is held, not
/// re-derived from scratch).
#[test]
fn burgers_to_a_tolerance() {
    let mut runs = Vec::new();
    for eps in [1e-1, 3e-2] {
        let mut case = BurgersCase::paper(MonitorKind::Aniso(5.0));
        case.t_end = 0.05 / case.re;
        case.reference_n = 64;
        case.tolerance = Some(eps);
        case.reorganize_every = 2;
        let reference = case.reference().unwrap();
        let out = BurgersOutput { vtk_dir: None, vtk_every: 0, png_dir: None };
        let r = burgers::run(&case, &reference, &out, &mut ()).unwrap();
        assert_eq!(r.label, "tolerance");
        assert!(r.reorganizations >= 1);
        let n0 = r.n_history[0].1 as f64;
        assert!(r.n_history.iter().all(|&(_, n)| (n as f64 / n0 - 1.0).abs() < 0.5), "ε = {eps}: {:?}", r.n_history);
        runs.push(r);
    }
    assert!(runs[1].n > runs[0].n, "N {} then {}", runs[0].n, runs[1].n);
    assert!(runs[1].max_error < runs[0].max_error, "errors {:.2e} then {:.2e}", runs[0].max_error, runs[1].max_error);
    assert!(BurgersCase { tolerance: Some(1.5), ..BurgersCase::paper(MonitorKind::Iso) }.validate().is_err());
}

/// The Burgers experiment on the ranks ([`burgers::run_ranks`], ranks as threads): on one rank
/// it is one process's run bitwise (particles, values, errors). On two and three ranks, with the
/// decomposition re-balanced after self-organizations, the particle count is one process's within
/// 1.5 % on the mean over three seeds (one seed's count varies by about ±1.2 % on one process
/// alone) and 4 % each, the max error within a quarter of one process's, and the VTK output is
/// one piece per rank under a `.pvtp` per snapshot, the `.pvd` listing them, the last holding
/// every particle.
#[test]
fn burgers_on_ranks_matches_one_process() {
    let case = short_case();
    let reference = case.reference().unwrap();
    let none = BurgersOutput::default();
    let one = burgers::run(&case, &reference, &none, &mut ()).unwrap();
    let solo = dist::threads(1, |c| burgers::run_ranks(c, &case, &reference, &none, &mut ()).unwrap()).remove(0);
    assert_eq!(solo.positions, one.positions);
    assert_eq!(solo.values, one.values);
    assert_eq!((solo.max_error, solo.rms_error, solo.steps), (one.max_error, one.rms_error, one.steps));
    for size in [2, 3] {
        let mut ratios = Vec::new();
        for seed in 1..=3 {
            let case = BurgersCase { seed, ..case };
            let one = if seed == 1 { one.clone() } else { burgers::run(&case, &reference, &none, &mut ()).unwrap() };
            let dir = std::env::temp_dir().join(format!("aniso-burgers-ranks-{}-{size}", std::process::id()));
            let out = BurgersOutput { vtk_dir: Some(dir.clone()), vtk_every: 2, png_dir: None };
            let out = if seed == 1 { &out } else { &none };
            let runs = dist::threads(size, |c| burgers::run_ranks(c, &case, &reference, out, &mut ()).unwrap());
            let r = &runs[0];
            eprintln!(
                "{size} ranks, seed {seed}: N {} (one process {}), max error {:.3e} ({:.3e}), {} steps ({})",
                r.n, one.n, r.max_error, one.max_error, r.steps, one.steps
            );
            let alike = |(k, x): (usize, &burgers::BurgersRun)| {
                x.n == r.n && x.max_error == r.max_error && x.positions.is_empty() == (k > 0)
            };
            assert!(runs.iter().enumerate().all(alike), "the ranks disagree, or a rank other than 0 holds particles");
            assert_eq!(r.positions.len(), r.n);
            let ratio = r.n as f64 / one.n as f64;
            assert!((ratio - 1.0).abs() < 0.04, "{size} ranks, seed {seed}: N {} against {}", r.n, one.n);
            assert!(
                (r.max_error - one.max_error).abs() < 0.25 * one.max_error,
                "{size} ranks: max error {:.3e}",
                r.max_error
            );
            ratios.push(ratio);
            if seed > 1 {
                continue;
            }
            let series = read_pvd(&dir.join("burgers_aniso.pvd")).unwrap();
            assert_eq!(series.len(), 1 + (r.steps - 1) / 2 + 1, "{} steps", r.steps);
            for (_, f) in &series {
                assert_eq!(f.extension().unwrap(), "pvtp");
            }
            let last = read_pvtp(&series.last().unwrap().1).unwrap();
            assert_eq!(last.points, r.n);
            for name in ["u", "u_reference", "error", "smoothing_tensor"] {
                assert!(last.array(name).is_some(), "{name} missing from the last snapshot");
            }
            for rank in 0..size {
                assert!(dir.join(format!("burgers_aniso_final_{rank}.vtp")).is_file());
            }
            let _ = std::fs::remove_dir_all(&dir);
        }
        let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
        assert!((mean - 1.0).abs() < 0.015, "{size} ranks: N / N(one process) {ratios:?}");
    }
    // A run to a tolerance is refused on the ranks, on every rank alike.
    let tol = BurgersCase { tolerance: Some(0.1), ..case };
    let errs = dist::threads(2, |c| burgers::run_ranks(c, &tol, &reference, &none, &mut ()).is_err());
    assert!(errs.iter().all(|&e| e));
}
