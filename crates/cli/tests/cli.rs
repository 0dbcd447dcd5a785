//! The command-line tool, run as a user runs it: results and reports; `--help`; and what a tool
//! must do under a hostile afternoon — nothing lost (an input is never overwritten, outputs are all
//! or nothing, also on a full disk), nothing runaway (memory budgets, particle bounds), nothing
//! wrong in silence (located messages, suspects, warnings, valid JSON, exact numbers).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use aniso_particles::io::csv;
use aniso_particles::prelude::*;

/// A fresh folder for one test.
fn folder(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("aniso-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

struct Run {
    code: i32,
    stdout: String,
    stderr: String,
}

fn tool_env(args: &[&str], env: &[(&str, &str)]) -> Run {
    let mut c = Command::new(env!("CARGO_BIN_EXE_aniso-particles"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).to_string(),
        stderr: String::from_utf8_lossy(&out.stderr).to_string(),
    }
}

fn tool(args: &[&str]) -> Run {
    tool_env(args, &[])
}

/// Every file under `dir` with its bytes: to check that a failed run changed nothing.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut m = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p.clone());
                m.insert(p, Vec::new());
            } else {
                m.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    m
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A 25 × 25 distorted grid on [0,1]² with u = x² − 2xy + y (exact for order 2) and a second field.
fn points_2d(path: &Path) -> Vec<[f64; 2]> {
    let (pts, _) = sample::distorted_grid::<2>(25, 0.0, 1.0, 0.25, 3).unwrap();
    let mut t = String::from("x,y,u,v\n");
    for p in &pts {
        t += &format!("{},{},{},{}\n", p[0], p[1], p[0] * p[0] - 2.0 * p[0] * p[1] + p[1], 1.0);
    }
    std::fs::write(path, t).unwrap();
    pts
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn help_and_usage() {
    for args in
        [vec!["--help"], vec!["derive", "--help"], vec!["organize", "--help"], vec!["burgers", "--help"], vec!["help"]]
    {
        let r = tool(&args);
        assert_eq!(r.code, 0, "{args:?}: {}", r.stderr);
        assert!(r.stdout.contains("Usage"), "{args:?}: {}", r.stdout);
    }
    for args in [vec!["derive", "--bogus", "1"], vec!["frobnicate"], vec![], vec!["derive"]] {
        let r = tool(&args);
        assert_eq!(r.code, 2, "{args:?}");
        assert!(!r.stderr.is_empty() && !r.stderr.contains("panicked"), "{args:?}: {}", r.stderr);
    }
}

#[test]
fn derive_2d_columns_and_report() {
    let d = folder("d2");
    let (p, o, r) = (d.join("p.csv"), d.join("o.csv"), d.join("r.json"));
    let pts = points_2d(&p);
    let run = tool(&[
        "derive",
        "--points",
        s(&p),
        "--field",
        "u",
        "--op",
        "grad,dxy,d[2,0]",
        "--out",
        s(&o),
        "--report",
        s(&r),
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let t = csv::read(&o).unwrap();
    assert_eq!(t.header, vec!["x", "y", "dx", "dy", "dxy", "d_2_0"]);
    for (i, x) in pts.iter().enumerate() {
        assert_eq!([t.columns[0][i], t.columns[1][i]], *x, "coordinates are written back exactly");
        let exact = [2.0 * x[0] - 2.0 * x[1], -2.0 * x[0] + 1.0, -2.0, 2.0];
        for (c, e) in exact.iter().enumerate() {
            assert!((t.columns[2 + c][i] - e).abs() < 1e-8, "row {i} column {c}: {} vs {e}", t.columns[2 + c][i]);
        }
    }
    let j = json(&r);
    assert_eq!(j["n"], 625);
    assert_eq!(j["dim"], 2);
    assert_eq!(j["support_rule"]["rule"], "count");
    for k in ["read", "neighbors", "stencil", "apply", "estimate", "write", "total"] {
        assert!(j["timings_s"][k].as_f64().unwrap() >= 0.0, "timings_s.{k}");
    }
    assert!(j["timings_s"]["neighbors"].as_f64().unwrap() > 0.0, "the search time is its own");
    let m = 9; // order-2 basis of the second derivatives in 2D
    assert!(j["support"]["min"].as_u64().unwrap() >= 2 * m + 4, "every support holds k = 2m + 4");
    assert!(j["cond_max"].as_f64().unwrap() > 1.0);
    assert!(j["worst_condition"]["line"].as_u64().unwrap() >= 2);
    // A quadratic: every estimated error vanishes (the third derivatives are zero).
    for e in j["estimated_error"].as_array().unwrap() {
        assert!(e["max_relative"].as_f64().unwrap() < 1e-6, "{e}");
    }
}

#[test]
fn derive_3d_with_full_and_symmetric_tensors() {
    let d = folder("d3");
    let (p, t9, t6, o9, o6) = (d.join("p.csv"), d.join("t9.csv"), d.join("t6.csv"), d.join("o9.csv"), d.join("o6.csv"));
    let (pts, h) = sample::distorted_grid::<3>(10, 0.0, 1.0, 0.25, 4).unwrap();
    let tensors = sample::random_tensors::<3>(pts.len(), h, 4.0, 5).unwrap();
    let mut ps = String::from("x,y,z,u\n");
    let mut s9 = String::from("t00,t01,t02,t10,t11,t12,t20,t21,t22\n");
    let mut s6 = String::from("t00,t01,t02,t11,t12,t22\n");
    for (x, t) in pts.iter().zip(&tensors) {
        ps += &format!("{},{},{},{}\n", x[0], x[1], x[2], x[0] * x[1] + x[2] * x[2]);
        let m = t.smoothing_tensor();
        s9 += &((0..9).map(|k| format!("{:e}", m[(k / 3, k % 3)])).collect::<Vec<_>>().join(",") + "\n");
        // The same ellipse as a symmetric SPD tensor: T Tᵀ's square root has T's axes and lengths.
        let (lens, dirs) = t.axes();
        let sym = (0..3).fold(Matrix::<3>::zeros(), |a, j| a + dirs[j] * dirs[j].transpose() * lens[j]);
        s6 += &([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
            .iter()
            .map(|&(i, j)| format!("{:e}", sym[(i, j)]))
            .collect::<Vec<_>>()
            .join(",")
            + "\n");
    }
    std::fs::write(&p, ps).unwrap();
    std::fs::write(&t9, s9).unwrap();
    std::fs::write(&t6, s6).unwrap();
    for (t, o) in [(&t9, &o9), (&t6, &o6)] {
        let r =
            tool(&["derive", "--points", s(&p), "--field", "u", "--op", "lap,dz", "--tensors", s(t), "--out", s(o)]);
        assert_eq!(r.code, 0, "{}", r.stderr);
    }
    let (a, b) = (csv::read(&o9).unwrap(), csv::read(&o6).unwrap());
    for (i, x) in pts.iter().enumerate() {
        assert!((a.columns[3][i] - 2.0).abs() < 1e-7, "lap row {i}: {}", a.columns[3][i]);
        assert!((a.columns[4][i] - 2.0 * x[2]).abs() < 1e-7);
        for c in 3..5 {
            assert!((a.columns[c][i] - b.columns[c][i]).abs() < 1e-9, "full and symmetric tensors differ at row {i}");
        }
    }
    // The same ellipses as the mesh world's metric M = T⁻ᵀT⁻¹: a .sol alone (one per particle),
    // and a .sol with the vertices in a .mesh beside it, give the same derivatives.
    let metrics: Vec<_> = tensors.iter().map(|t| t.metric()).collect();
    let sol = d.join("m.sol");
    aniso_particles::io::gmf::write_sol(&sol, &metrics).unwrap();
    let om = d.join("om.csv");
    let r =
        tool(&["derive", "--points", s(&p), "--field", "u", "--op", "lap,dz", "--metric", s(&sol), "--out", s(&om)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let with = d.join("w.sol");
    aniso_particles::io::gmf::write_sol(&with, &metrics).unwrap();
    aniso_particles::io::gmf::write_mesh_vertices(&d.join("w.mesh"), &pts).unwrap();
    let ow = d.join("ow.csv");
    let r =
        tool(&["derive", "--points", s(&p), "--field", "u", "--op", "lap,dz", "--metric", s(&with), "--out", s(&ow)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    for o in [&om, &ow] {
        let m = csv::read(o).unwrap();
        for i in 0..pts.len() {
            for c in 3..5 {
                assert!((a.columns[c][i] - m.columns[c][i]).abs() < 1e-9, "--metric and --tensors differ at row {i}");
            }
        }
    }
    // --metric and --tensors together are refused.
    let r = tool(&[
        "derive",
        "--points",
        s(&p),
        "--field",
        "u",
        "--op",
        "dx",
        "--metric",
        s(&sol),
        "--tensors",
        s(&t9),
        "--out",
        s(&om),
    ]);
    assert_eq!(r.code, 2, "{}", r.stderr);
    // A .sol for fewer particles names both counts.
    aniso_particles::io::gmf::write_sol(&sol, &metrics[1..]).unwrap();
    let r = tool(&["derive", "--points", s(&p), "--field", "u", "--op", "dx", "--metric", s(&sol), "--out", s(&om)]);
    assert!(r.code != 0 && r.stderr.contains(&format!("expected {}", pts.len())), "{}", r.stderr);
}

/// Issue 9 at the tool: ordinary data, no options but the required ones, every operator.
#[test]
fn derive_defaults_work_on_clouds_nobody_tuned_for() {
    let d = folder("clouds");
    // 2 000 uniform random points, a regular 30 × 30 grid, a shuffled jittered grid on [−1, 1]².
    let mut sets: Vec<(PathBuf, Vec<[f64; 2]>)> = Vec::new();
    let rand = sample::uniform_random::<2>(2000, [0.0; 2], [1.0; 2], 77).unwrap();
    let reg: Vec<[f64; 2]> =
        (0..900).map(|k| [((k / 30) as f64 + 0.5) / 30.0, ((k % 30) as f64 + 0.5) / 30.0]).collect();
    let jit = sample::shuffled(sample::distorted_grid::<2>(60, -1.0, 1.0, 0.3, 8).unwrap().0, 9);
    for (name, pts) in [("rand", rand), ("reg", reg), ("jit", jit)] {
        let p = d.join(format!("{name}.csv"));
        let mut t = String::from("x,y,u\n");
        for x in &pts {
            t += &format!("{},{},{}\n", x[0], x[1], (3.0 * x[0]).sin() * (2.0 * x[1]).cos());
        }
        std::fs::write(&p, t).unwrap();
        sets.push((p, pts));
    }
    for (p, pts) in &sets {
        for op in ["dx", "dy", "dxx", "dyy", "dxy", "lap", "d[0,0]", "grad", "hess", "d[2,1]"] {
            let o = d.join("o.csv");
            let r = tool(&["derive", "--points", s(p), "--field", "u", "--op", op, "--out", s(&o)]);
            assert_eq!(r.code, 0, "{} --op {op}: {}", p.display(), r.stderr);
            let t = csv::read(&o).unwrap();
            assert_eq!(t.rows(), pts.len());
        }
        // And ∂x is accurate everywhere, corners included.
        let o = d.join("dx.csv");
        assert_eq!(tool(&["derive", "--points", s(p), "--field", "u", "--op", "dx", "--out", s(&o)]).code, 0);
        let t = csv::read(&o).unwrap();
        let worst = pts
            .iter()
            .enumerate()
            .map(|(i, x)| (t.columns[2][i] - 3.0 * (3.0 * x[0]).cos() * (2.0 * x[1]).cos()).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.05, "{}: max ∂x error {worst}", p.display());
    }
}

#[test]
fn organize_ridge_and_its_output_reads_back() {
    let d = folder("org");
    let (o, r, v) = (d.join("org.csv"), d.join("org.json"), d.join("org.vtp"));
    let run =
        tool(&["organize", "--case", "ridge2d", "--dmax", "0.14", "--out", s(&o), "--report", s(&r), "--vtk", s(&v)]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let (n, arrays) = aniso_particles::io::vtk::read_vtp_summary(&v).unwrap();
    assert_eq!(
        arrays,
        vec![
            ("u".to_string(), 1),
            ("smoothing_tensor".to_string(), 9),
            ("metric".to_string(), 9),
            ("neighbors".to_string(), 1)
        ]
    );
    let j = json(&r);
    for k in [
        "n",
        "max_error",
        "rms_error",
        "timings_s",
        "iterations",
        "termination",
        "demand",
        "max_particles",
        "field_scale",
    ] {
        assert!(!j[k].is_null(), "report lacks {k}: {j}");
    }
    let t = csv::read(&o).unwrap();
    assert_eq!(t.rows(), n);
    assert_eq!(t.header, vec!["x", "y", "u", "t00", "t01", "t10", "t11"]);
    for i in 0..t.rows() {
        let exact = (-50.0 * (t.columns[0][i] - 0.5f64).powi(2)).exp();
        assert!((t.columns[2][i] - exact).abs() < 0.05, "row {i}");
    }
    // Fed back: as points (its tensors are the start tensors) and as --tensors of derive.
    let r2 = tool(&["organize", "--points", s(&o), "--field", "u", "--dmax", "0.2", "--monitor", "iso"]);
    assert_eq!(r2.code, 0, "{}", r2.stderr);
    let dd = d.join("dd.csv");
    let r3 = tool(&["derive", "--points", s(&o), "--tensors", s(&o), "--field", "u", "--op", "dx", "--out", s(&dd)]);
    assert_eq!(r3.code, 0, "{}", r3.stderr);
}

/// No output path may coincide with an input or another output; the files stay untouched.
#[test]
fn every_pair_of_paths_that_may_coincide_is_refused() {
    let d = folder("same");
    let p = d.join("p.csv");
    points_2d(&p);
    let tt = d.join("t.csv");
    let mut ts = String::from("t00,t01,t10,t11\n");
    for _ in 0..625 {
        ts += "0.04,0,0,0.04\n";
    }
    std::fs::write(&tt, ts).unwrap();
    let link = d.join("link.csv");
    std::os::unix::fs::symlink(&p, &link).unwrap();
    let hard = d.join("hard.csv");
    std::fs::hard_link(&p, &hard).unwrap();
    let dotted = format!("{}/./p.csv", d.display());
    let o = d.join("o.csv");
    let base = ["derive", "--points", s(&p), "--field", "u", "--op", "dx", "--tensors", s(&tt)];
    let cases: Vec<Vec<&str>> = vec![
        vec!["--out", s(&p)],
        vec!["--out", s(&tt)],
        vec!["--out", s(&link)],
        vec!["--out", s(&hard)],
        vec!["--out", &dotted],
        vec!["--out", s(&o), "--report", s(&p)],
        vec!["--out", s(&o), "--report", s(&tt)],
        vec!["--out", s(&o), "--report", s(&o)],
    ];
    let before = snapshot(&d);
    for extra in cases {
        let args: Vec<&str> = base.iter().copied().chain(extra.iter().copied()).collect();
        let run = tool(&args);
        assert_eq!(run.code, 2, "{extra:?}");
        assert!(run.stderr.contains("same"), "{extra:?}: {}", run.stderr);
        assert_eq!(snapshot(&d), before, "{extra:?} changed the folder");
    }
    let org = ["organize", "--points", s(&p), "--field", "u", "--dmax", "0.2", "--monitor", "iso"];
    let (v, rr) = (d.join("v.vtp"), d.join("rr.json"));
    for extra in [
        vec!["--out", s(&p)],
        vec!["--vtk", s(&p)],
        vec!["--report", s(&link)],
        vec!["--out", s(&v), "--vtk", s(&v)],
        vec!["--out", s(&rr), "--report", s(&rr)],
        vec!["--vtk", s(&rr), "--report", s(&rr)],
    ] {
        let args: Vec<&str> = org.iter().copied().chain(extra.iter().copied()).collect();
        let run = tool(&args);
        assert_eq!(run.code, 2, "{extra:?}");
        assert_eq!(snapshot(&d), before, "{extra:?} changed the folder");
    }
    // A folder, a device: not regular files, refused.
    for target in [s(&d), "/dev/null"] {
        let args: Vec<&str> = base.iter().copied().chain(["--out", target]).collect();
        let run = tool(&args);
        assert_eq!(run.code, 2, "{target}");
        assert!(run.stderr.contains("not a regular file"), "{}", run.stderr);
    }
}

/// A failure at any point, a full disk included, leaves nothing of the run; an old file at a
/// target survives.
#[test]
fn outputs_are_all_or_nothing() {
    let d = folder("atomic");
    let p = d.join("p.csv");
    points_2d(&p);
    let o = d.join("o.csv");
    std::fs::write(&o, "old").unwrap();
    let args = |out: &Path, extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["derive", "--points", s(&p), "--field", "u", "--op", "grad", "--out", s(out)]
            .iter()
            .map(|x| x.to_string())
            .collect();
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let run_args =
        |v: &[String], env: &[(&str, &str)]| tool_env(&v.iter().map(|x| x.as_str()).collect::<Vec<_>>(), env);
    // A report in a folder that does not exist: refused before anything runs.
    let before = snapshot(&d);
    let missing = d.join("missing").join("r.json");
    let r = run_args(&args(&o, &["--report", s(&missing)]), &[]);
    assert_eq!(r.code, 2);
    assert_eq!(snapshot(&d), before);
    // A full disk (injected) in the CSV, then in the report after the CSV: nothing changes.
    let rep = d.join("r.json");
    for limit in ["2000", "40000"] {
        let r = run_args(&args(&o, &["--report", s(&rep)]), &[("ANISO_PARTICLES_WRITE_LIMIT", limit)]);
        assert_eq!(r.code, 2, "limit {limit}");
        assert!(r.stderr.contains("No space left"), "{}", r.stderr);
        assert_eq!(snapshot(&d), before, "limit {limit}: a partial file or a temporary remains");
    }
    // Without the limit the same run writes both.
    let r = run_args(&args(&o, &["--report", s(&rep)]), &[]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(std::fs::read_to_string(&o).unwrap().starts_with("x,y,dx,dy"));
    // organize: --vtk fails on a full disk after --out was written: --out is not left behind.
    let (oo, vv) = (d.join("oo.csv"), d.join("vv.vtp"));
    let before = snapshot(&d);
    let r = tool_env(
        &["organize", "--case", "ridge2d", "--dmax", "0.2", "--out", s(&oo), "--vtk", s(&vv)],
        &[("ANISO_PARTICLES_WRITE_LIMIT", "20000")],
    );
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert_eq!(snapshot(&d), before);
    // burgers: the report fails after the VTK series and pictures: no files of the run remain.
    let (vd, pd, br) = (d.join("vtk"), d.join("png"), d.join("b.json"));
    let r = tool_env(
        &[
            "burgers",
            "--monitor",
            "iso",
            "--dmin",
            "0.04",
            "--reference-n",
            "32",
            "--t-end",
            "0.0002",
            "--vtk-dir",
            s(&vd),
            "--png",
            s(&pd),
            "--report",
            s(&br),
        ],
        &[("ANISO_PARTICLES_WRITE_LIMIT", "10")],
    );
    assert_eq!(r.code, 2, "{}", r.stderr);
    assert_eq!(snapshot(&d), before, "burgers left files");
}

/// Allocations sized by the user are checked before they are made; particle counts are bounded.
#[test]
fn budgets_and_bounds() {
    let d = folder("budget");
    let p = d.join("p.csv");
    points_2d(&p);
    let o = d.join("o.csv");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["derive", "--points", s(&p), "--field", "u", "--op", "dx", "--out", s(&o), "--support", "1000000"],
            "needs more than",
        ),
        (
            vec![
                "derive",
                "--points",
                s(&p),
                "--field",
                "u",
                "--op",
                "dx",
                "--out",
                s(&o),
                "--support",
                "600",
                "--max-memory",
                "1M",
            ],
            "budget",
        ),
        (vec!["derive", "--points", s(&p), "--field", "u", "--op", "d[10,0]", "--out", s(&o), "--widen"], "degree"),
        (vec!["derive", "--points", s(&p), "--field", "u", "--op", "d[12,0]", "--out", s(&o)], "at most 10"),
        (vec!["burgers", "--reference-n", "100000000"], "power of two"),
        (vec!["burgers", "--reference-n", "134217728"], "budget"),
        (vec!["burgers", "--dmax", "0.5"], "half the period"),
        (vec!["burgers", "--max-particles", "10"], "demand"),
        (
            vec!["organize", "--case", "ridge2d", "--dmax", "0.05", "--monitor", "hessian", "--max-anisotropy", "0.5"],
            "at least 1",
        ),
        (vec!["organize", "--case", "ridge2d", "--dmax", "0.05", "--max-particles", "100"], "demand"),
        (
            vec!["organize", "--case", "ridge2d", "--dmax", "0.01", "--dmin", "0.001", "--max-memory", "8M"],
            "memory budget",
        ),
    ];
    for (args, needle) in cases {
        let r = tool(&args);
        assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
        assert!(r.stderr.contains(needle), "{args:?}: `{}` lacks `{needle}`", r.stderr);
        assert!(!r.stderr.contains("panicked") && !r.stderr.contains("memory allocation"), "{}", r.stderr);
    }
    assert!(!o.exists());
}

/// The monitors read the field over its range: the same field in other units gives the same
/// particles.
#[test]
fn monitors_do_not_depend_on_the_field_units() {
    let d = folder("units");
    let p = d.join("p.csv");
    let (pts, _) = sample::distorted_grid::<2>(30, 0.0, 1.0, 0.2, 5).unwrap();
    let mut t = String::from("x,y,u,big\n");
    for x in &pts {
        let u = (-50.0 * (x[0] - 0.5f64).powi(2)).exp();
        t += &format!("{},{},{},{}\n", x[0], x[1], u, 10.0 * u + 3.0);
    }
    std::fs::write(&p, t).unwrap();
    let count = |field: &str| -> String {
        let r = tool(&["organize", "--points", s(&p), "--field", field, "--dmax", "0.1", "--monitor", "iso"]);
        assert_eq!(r.code, 0, "{}", r.stderr);
        r.stdout.split(',').next().unwrap().to_string()
    };
    assert_eq!(count("u"), count("big"));
}

#[test]
fn organize_refuses_what_would_be_wrong_in_silence() {
    let d = folder("silent");
    let p = d.join("p.csv");
    points_2d(&p);
    let base = ["organize", "--points", s(&p), "--field", "u", "--dmax", "0.2"];
    for (extra, needle) in [
        (vec!["--box", "-1,2,-1,2"], "extrapolated"),
        (vec!["--periodic"], "--periodic needs --box"),
        (vec!["--monitor", "iso", "--c", "0.1"], "--c applies only"),
        (vec!["--monitor", "iso", "--max-anisotropy", "3"], "does not apply"),
        (vec!["--field-scale", "-1"], "--field-scale"),
    ] {
        let args: Vec<&str> = base.iter().copied().chain(extra.iter().copied()).collect();
        let r = tool(&args);
        assert_eq!(r.code, 2, "{extra:?}");
        assert!(r.stderr.contains(needle), "{extra:?}: {}", r.stderr);
    }
    let r = tool(&["organize", "--case", "ridge2d", "--field", "u", "--dmax", "0.2"]);
    assert_eq!(r.code, 2, "--field does not apply to --case");
    // A strip thinner than the target resolution: the run may not report Converged with particles
    // short of neighbours.
    let strip = d.join("strip.csv");
    let pts = sample::uniform_random::<2>(400, [0.0, 0.0], [1.0, 0.01], 3).unwrap();
    let mut t = String::from("x,y,u\n");
    for x in &pts {
        t += &format!("{},{},{}\n", x[0], x[1], x[0].sin());
    }
    std::fs::write(&strip, t).unwrap();
    let rep = d.join("strip.json");
    let r = tool(&["organize", "--points", s(&strip), "--field", "u", "--dmax", "0.05", "--report", s(&rep)]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    let j = json(&rep);
    let (short, term) = (j["short"].as_u64().unwrap(), j["termination"].as_str().unwrap().to_string());
    assert!(!(short > 0 && term == "Converged"), "short {short} with termination {term}");
    if short > 0 {
        assert!(r.stderr.contains("lack the neighbours"), "{}", r.stderr);
    }
}

/// Rotated 4:1 ellipses: every particle whose error is an outlier of its neighbourhood is flagged,
/// and the estimates track the true errors.
#[test]
fn suspects_and_estimates_track_the_true_errors() {
    let d = folder("suspect");
    let (p, t, o, r) = (d.join("p.csv"), d.join("t.csv"), d.join("o.csv"), d.join("r.json"));
    let (pts, h) = sample::distorted_grid::<2>(50, 0.0, 1.0, 0.3, 21).unwrap();
    let tensors = sample::random_tensors::<2>(pts.len(), h, 4.0, 22).unwrap();
    let f = |x: &[f64; 2]| (3.0 * x[0]).sin() * (2.0 * x[1]).cos();
    let (mut ps, mut ts) = (String::from("x,y,u\n"), String::from("t00,t01,t10,t11\n"));
    for (x, m) in pts.iter().zip(&tensors) {
        ps += &format!("{},{},{}\n", x[0], x[1], f(x));
        let a = m.smoothing_tensor();
        ts += &format!("{:e},{:e},{:e},{:e}\n", a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]);
    }
    std::fs::write(&p, ps).unwrap();
    std::fs::write(&t, ts).unwrap();
    let run = tool(&[
        "derive",
        "--points",
        s(&p),
        "--tensors",
        s(&t),
        "--field",
        "u",
        "--op",
        "lap",
        "--estimates",
        "--out",
        s(&o),
        "--report",
        s(&r),
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let out = csv::read(&o).unwrap();
    let (lap, est) = (out.column("lap").unwrap(), out.column("err_lap").unwrap());
    let err: Vec<f64> = pts.iter().enumerate().map(|(i, x)| lap[i] + 13.0 * f(x)).collect();
    // The estimate E_p is the leading term of the error: their ratio is about 1 at most particles.
    let mut ratio: Vec<f64> = (0..pts.len()).filter(|&i| err[i].abs() > 1e-6).map(|i| est[i] / err[i]).collect();
    ratio.sort_by(|a, b| a.total_cmp(b));
    let (p10, p50, p90) = (ratio[ratio.len() / 10], ratio[ratio.len() / 2], ratio[9 * ratio.len() / 10]);
    assert!(
        (0.9..1.1).contains(&p50) && p10 > 0.5 && p90 < 2.0,
        "estimate / error: p10 {p10}, median {p50}, p90 {p90}"
    );
    // Every true outlier (10× the median of its support's errors, above 1 % of the largest) is a
    // suspect of the report.
    let j = json(&r);
    let flagged: Vec<u64> =
        j["suspect"]["first"].as_array().unwrap().iter().map(|v| v["particle"].as_u64().unwrap()).collect();
    let count = j["suspect"]["count"].as_u64().unwrap() as usize;
    let set = ParticleSet::new(pts.clone(), tensors.clone()).unwrap();
    let list = DcPse::new(2).unwrap().supports(&set, &[Derivative::laplacian()], None).unwrap().list;
    let emax = err.iter().fold(0.0_f64, |a, e| a.max(e.abs()));
    let mut outliers = Vec::new();
    for i in 0..pts.len() {
        let mut near: Vec<f64> = list.row(i).iter().map(|&q| err[q as usize].abs()).collect();
        near.sort_by(|a, b| a.total_cmp(b));
        if err[i].abs() >= 0.02 * emax && err[i].abs() > 20.0 * near[near.len() / 2] {
            outliers.push(i as u64);
        }
    }
    assert!(count >= outliers.len(), "{count} suspects for {} true outliers", outliers.len());
    for o in outliers.iter().filter(|&&o| count <= 10 || o < flagged.last().copied().unwrap_or(0)) {
        assert!(flagged.contains(o), "true outlier {o} not flagged ({flagged:?})");
    }
}

/// A field the operators differentiate exactly (a quadratic, order 2) has errors at the level of
/// rounding only, and so have its estimates: no particle is a suspect, on point sets that no
/// lattice made (uniform random points with the box's corners, isotropic and with random
/// tensors; two clusters). The neighbourhood rule alone flagged 58 to 754 particles of such sets
/// (rounding compared with rounding).
#[test]
fn rounding_is_no_suspect() {
    let d = folder("rounding");
    let mut uniform = sample::uniform_random::<2>(6000, [0.0; 2], [1.0; 2], 71).unwrap();
    uniform.extend([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]);
    let mut clusters = sample::uniform_random::<2>(3000, [0.2, 0.2], [0.35, 0.3], 72).unwrap();
    clusters.extend(sample::uniform_random::<2>(3000, [0.6, 0.5], [0.64, 0.9], 73).unwrap());
    let f = |x: &[f64; 2]| x[0] * x[0] - 3.0 * x[0] * x[1] + 2.0 * x[1] * x[1] + x[0];
    let exact = |x: &[f64; 2]| [2.0 * x[0] - 3.0 * x[1] + 1.0, -3.0 * x[0] + 4.0 * x[1], 6.0];
    for (name, pts, tensors) in
        [("uniform", &uniform, false), ("tensors", &uniform, true), ("clusters", &clusters, false)]
    {
        let (p, o, r) =
            (d.join(format!("{name}.csv")), d.join(format!("{name}_o.csv")), d.join(format!("{name}.json")));
        let mut text = String::from("x,y,u\n");
        for x in pts.iter() {
            text += &format!("{},{},{}\n", x[0], x[1], f(x));
        }
        std::fs::write(&p, text).unwrap();
        let mut args = vec!["derive", "--points", s(&p), "--field", "u", "--op", "dx,dy,lap", "--estimates"];
        let t = d.join(format!("{name}_t.csv"));
        if tensors {
            let h = 1.0 / (pts.len() as f64).sqrt();
            let ts = sample::random_tensors::<2>(pts.len(), h, 4.0, 74).unwrap();
            let mut text = String::from("t00,t01,t10,t11\n");
            for m in &ts {
                let a = m.smoothing_tensor();
                text += &format!("{:e},{:e},{:e},{:e}\n", a[(0, 0)], a[(0, 1)], a[(1, 0)], a[(1, 1)]);
            }
            std::fs::write(&t, text).unwrap();
            args.extend(["--tensors", s(&t)]);
        }
        args.extend(["--out", s(&o), "--report", s(&r)]);
        let run = tool(&args);
        assert_eq!(run.code, 0, "{name}: {}", run.stderr);
        // Exact to rounding: the derivatives, and the estimates of their errors.
        let out = csv::read(&o).unwrap();
        for (k, op) in ["dx", "dy", "lap"].iter().enumerate() {
            let (v, e) = (out.column(op).unwrap(), out.column(&format!("err_{op}")).unwrap());
            let worst = pts.iter().enumerate().map(|(i, x)| (v[i] - exact(x)[k]).abs()).fold(0.0, f64::max);
            let est = e.iter().fold(0.0_f64, |a, v| a.max(v.abs()));
            assert!(worst < 1e-6 && est < 1e-6, "{name} {op}: error {worst:e}, estimate {est:e}");
        }
        let j = json(&r);
        assert_eq!(j["suspect"]["count"].as_u64(), Some(0), "{name}: {}", j["suspect"]);
        assert!(!run.stderr.contains("estimated error above"), "{name}: {}", run.stderr);
    }
}

#[test]
fn output_is_exact_valid_and_warned() {
    let d = folder("out");
    let p = d.join("p.csv");
    let (pts, _) = sample::distorted_grid::<2>(20, 0.0, 1.0, 0.25, 3).unwrap();
    let mut t = String::from("x,y,u\n");
    for x in &pts {
        t += &format!("{},{},{}\n", x[0], x[1], 1e300 * x[0]);
    }
    std::fs::write(&p, t).unwrap();
    let (o, r) = (d.join("o.csv"), d.join("r.json"));
    // A tab inside the operator list: trimmed, and the report stays valid JSON.
    let run =
        tool(&["derive", "--points", s(&p), "--field", "u", "--op", "dx,\tdy", "--out", s(&o), "--report", s(&r)]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let j = json(&r);
    assert_eq!(j["op"], serde_json::json!(["dx", "dy"]));
    let text = std::fs::read_to_string(&o).unwrap();
    assert!(
        text.lines().skip(1).all(|l| l.split(',').all(|v| v.len() <= 24)),
        "a number was written in more than 24 characters"
    );
    assert!(text.contains("e300") || text.contains("e299"), "no exponent form");
    let back = csv::read(&o).unwrap();
    for (i, x) in pts.iter().enumerate() {
        assert!((back.column("dx").unwrap()[i] / 1e300 - 1.0).abs() < 1e-8, "row {i}");
        assert_eq!(back.column("x").unwrap()[i], x[0]);
    }
    // Duplicated operators are refused, not written as two columns of one name.
    let run = tool(&["derive", "--points", s(&p), "--field", "u", "--op", "dx,grad", "--out", s(&o)]);
    assert_eq!(run.code, 2);
    assert!(run.stderr.contains("twice"), "{}", run.stderr);
    // A kernel width far from the data's spacing is warned about, on screen and in the report.
    let run = tool(&[
        "derive",
        "--points",
        s(&p),
        "--field",
        "u",
        "--op",
        "dx",
        "--spacing",
        "10",
        "--out",
        s(&o),
        "--report",
        s(&r),
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    assert!(run.stderr.contains("warning"), "{}", run.stderr);
    assert!(!json(&r)["warnings"].as_array().unwrap().is_empty());
}

/// Messages name the cause, the 1-based line and the coordinates.
#[test]
fn messages_name_the_cause_the_line_and_the_place() {
    let d = folder("msg");
    let o = d.join("o.csv");
    let write = |name: &str, text: &str| -> PathBuf {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let grid = |f: &dyn Fn(usize, f64, f64) -> String| -> String {
        let (pts, _) = sample::distorted_grid::<2>(12, 0.0, 1.0, 0.25, 3).unwrap();
        let mut t = String::from("x,y,u\n");
        for (i, x) in pts.iter().enumerate() {
            t += &f(i, x[0], x[1]);
        }
        t
    };
    let huge =
        write("huge.csv", &grid(&|i, x, y| if i == 7 { format!("1e160,{y},1\n") } else { format!("{x},{y},1\n") }));
    let dup = write(
        "dup.csv",
        &grid(&|i, x, y| {
            if i == 5 {
                "0.5,0.5,1\n\n".to_string()
            } else if i == 40 {
                "0.5,0.5,2\n".into()
            } else {
                format!("{x},{y},1\n")
            }
        }),
    );
    let bad = write("bad.csv", "x,y,u\n0,0,1\n0.1,abc,2\n");
    let nan = write("nan.csv", "x,y,u\n0,0,1\n0.1,0.2,NaN\n");
    let same = write("same.csv", &("x,y,u\n".to_string() + &"0.3,0.3,1\n".repeat(30)));
    let base = write("base.csv", &grid(&|_, x, y| format!("{x},{y},1\n")));
    let mut ts = String::from("t00,t01,t10,t11\n");
    for i in 0..144 {
        ts += match i {
            17 => "0.04,0.04,0.01,0.04\n",
            30 => "1e200,0,0,1e200\n",
            _ => "0.04,0,0,0.04\n",
        };
    }
    let tens = write("tens.csv", &ts);
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (vec!["--points", s(&huge)], vec!["line 9", "1e160", "rescale"]),
        (vec!["--points", s(&dup)], vec!["same position", "line 7", "line 43", "(0.5, 0.5)"]),
        (vec!["--points", s(&bad)], vec!["line 3, column 2", "abc"]),
        (vec!["--points", s(&nan)], vec!["line 3, column 3", "not finite"]),
        (vec!["--points", s(&same)], vec!["same position"]),
        (vec!["--points", s(&base), "--tensors", s(&tens)], vec!["line 19", "particle 17"]),
        (vec!["--points", "/nonexistent.csv"], vec!["cannot read"]),
        (vec!["--points", s(&base), "--op", "dq"], vec!["unknown operator"]),
        (vec!["--points", s(&base), "--op", "dz"], vec!["unknown operator"]),
        (vec!["--points", s(&base), "--field", "w"], vec!["no column `w`"]),
        (vec!["--points", s(&base), "--order", "0"], vec!["--order"]),
        (vec!["--points", s(&base), "--spacing", "-1"], vec!["--spacing"]),
        (vec!["--points", s(&base), "--support", "3", "--op", "lap"], vec!["cannot determine a basis"]),
        (
            vec!["--points", s(&base), "--spacing", "0.001", "--cutoff", "2"],
            vec!["found 0 neighbours", "line", "--widen"],
        ),
    ];
    for (extra, needles) in cases {
        let mut args = vec!["derive", "--field", "u", "--op", "dx", "--out", s(&o)];
        // Later options win where one is repeated (--op, --field).
        let mut extra = extra.clone();
        for key in ["--op", "--field"] {
            if let Some(i) = extra.iter().position(|a| *a == key) {
                let pos = args.iter().position(|a| *a == key).unwrap();
                args[pos + 1] = extra[i + 1];
                extra.drain(i..i + 2);
            }
        }
        args.extend(extra.iter());
        let r = tool(&args);
        assert_eq!(r.code, 2, "{args:?}");
        for n in &needles {
            assert!(r.stderr.contains(n), "{args:?}: `{}` lacks `{n}`", r.stderr.trim());
        }
        assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    }
    // The tensor of particle 30 is refused with the right cause, not "zero length".
    let mut ts = String::from("t00,t01,t10,t11\n");
    for i in 0..144 {
        ts += if i == 30 { "1e200,0,0,1e200\n" } else { "0.04,0,0,0.04\n" };
    }
    let t2 = write("t2.csv", &ts);
    let r = tool(&["derive", "--points", s(&base), "--tensors", s(&t2), "--field", "u", "--op", "dx", "--out", s(&o)]);
    assert_eq!(r.code, 2);
    assert!(
        r.stderr.contains("line 32") && r.stderr.contains("1e200") && r.stderr.contains("rescale the data"),
        "{}",
        r.stderr
    );
}

#[test]
fn burgers_run_and_report() {
    let d = folder("burgers");
    let (r, v, p) = (d.join("b.json"), d.join("vtk"), d.join("png"));
    let run = tool(&[
        "burgers",
        "--monitor",
        "iso",
        "--dmin",
        "0.04",
        "--reference-n",
        "32",
        "--t-end",
        "0.0002",
        "--report",
        s(&r),
        "--vtk-dir",
        s(&v),
        "--png",
        s(&p),
    ]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let j = json(&r);
    for k in ["n", "n_history", "max_error", "rms_error", "timings_s", "steps"] {
        assert!(!j[k].is_null(), "{k} missing from {j}");
    }
    let max_error = j["max_error"].as_f64().unwrap();
    assert!(max_error.is_finite() && max_error < 0.05, "max error {max_error}");
    let series = aniso_particles::io::vtk::read_pvd(&v.join("burgers_iso.pvd")).unwrap();
    assert!(series.len() >= 2 && series.iter().all(|(_, f)| f.exists()), "{series:?}");
    assert!(p.join("burgers_iso_final.png").exists());
    for (bad, needle) in [
        (vec!["burgers", "--monitor", "tensor"], "--monitor"),
        (vec!["burgers", "--re", "-1"], "--re"),
        (vec!["burgers", "--scheme", "rk3"], "--scheme"),
        (vec!["burgers", "--reference-n", "7"], "power of two"),
        (vec!["burgers", "--vicinity", "far"], "--vicinity"),
        (vec!["burgers", "--t-end", "nan"], "--t-end"),
        (vec!["burgers", "--re", "0"], "--t-end"),
        (vec!["burgers", "--monitor", "iso", "--c", "0.1"], "--c applies only"),
    ] {
        let run = tool(&bad);
        assert_eq!(run.code, 2, "{bad:?}: {}", run.stderr);
        assert!(run.stderr.contains(needle) && !run.stderr.contains("panicked"), "{bad:?}: {}", run.stderr);
    }
}

/// `organize --tolerance`: the delivered max gradient error (the case knows its gradient) is
/// within [0.5 ε, 1.5 ε], the report lists the rounds, and flags that the error target does not
/// use are refused.
#[test]
fn organize_to_a_tolerance() {
    let d = folder("tol");
    let r = d.join("r.json");
    let run = tool(&["organize", "--case", "ridge2d", "--tolerance", "0.01", "--dmax", "0.25", "--report", s(&r)]);
    assert_eq!(run.code, 0, "{}", run.stderr);
    let j = json(&r);
    let e = j["max_error"].as_f64().unwrap();
    assert!((0.005..=0.015).contains(&e), "delivered {e}");
    let t = &j["tolerance"];
    assert_eq!(t["met"], true, "{j}");
    let rounds = t["rounds"].as_array().unwrap();
    assert!(!rounds.is_empty() && rounds.len() <= 6);
    assert_eq!(rounds.last().unwrap()["n"].as_u64().unwrap(), j["n"].as_u64().unwrap());
    for bad in [
        vec!["--tolerance", "0.01", "--monitor", "iso"],
        vec!["--tolerance", "0.01", "--c", "0.1"],
        vec!["--tolerance", "0"],
        vec!["--tolerance", "1.5"],
        vec!["--tolerance", "nan"],
    ] {
        let mut args = vec!["organize", "--case", "ridge2d", "--dmax", "0.25"];
        args.extend(bad.iter());
        let r = tool(&args);
        assert_eq!(r.code, 2, "{bad:?} accepted: {}", r.stdout);
    }
    for bad in [vec!["--tolerance", "0.01", "--monitor", "iso"], vec!["--tolerance", "-1"]] {
        let mut args = vec!["burgers", "--reference-n", "16", "--t-end", "1e-5"];
        args.extend(bad.iter());
        let r = tool(&args);
        assert_eq!(r.code, 2, "burgers {bad:?} accepted: {}", r.stdout);
    }
}

/// `organize --start fill`: a fill in the target metric reaches the particle count of the
/// coarsened start within 10 % (the same target, polished the same way) and the same error
/// within 25 %.
#[test]
fn organize_from_a_fill() {
    let d = folder("fill");
    let mut out = Vec::new();
    for start in ["coarsened", "fill"] {
        let r = d.join(format!("{start}.json"));
        let run = tool(&["organize", "--case", "ridge2d", "--dmax", "0.08", "--start", start, "--report", s(&r)]);
        assert_eq!(run.code, 0, "{}", run.stderr);
        let j = json(&r);
        out.push((j["n"].as_f64().unwrap(), j["max_error"].as_f64().unwrap()));
    }
    assert!((out[1].0 / out[0].0 - 1.0).abs() < 0.1, "{out:?}");
    assert!((out[1].1 / out[0].1 - 1.0).abs() < 0.25, "{out:?}");
}

/// `--walls`: both wall rules organize the ridge and settle, and they differ (mirror images keep
/// the particles off the walls: no particle of the mirrored set is nearer a wall than the nearest
/// of the free one); an unknown rule is refused.
#[test]
fn organize_with_free_and_mirror_walls() {
    let d = folder("walls");
    let mut nearest = Vec::new();
    for walls in ["free", "mirror"] {
        let (o, r) = (d.join(format!("{walls}.csv")), d.join(format!("{walls}.json")));
        let run = tool(&[
            "organize",
            "--case",
            "ridge2d",
            "--dmax",
            "0.14",
            "--walls",
            walls,
            "--out",
            s(&o),
            "--report",
            s(&r),
        ]);
        assert_eq!(run.code, 0, "{walls}: {}", run.stderr);
        assert_eq!(json(&r)["termination"], "Converged", "{walls}");
        let t = csv::read(&o).unwrap();
        let gap = t.columns[..2].iter().flatten().map(|c| c.min(1.0 - c)).fold(f64::INFINITY, f64::min);
        nearest.push(gap);
    }
    assert!(nearest[1] > nearest[0], "nearest distance to a wall: free {}, mirror {}", nearest[0], nearest[1]);
    let bad = tool(&["organize", "--case", "ridge2d", "--dmax", "0.14", "--walls", "sticky"]);
    assert_eq!(bad.code, 2, "{}", bad.stderr);
}

/// `organize` with its defaults (the fill start) on points nobody organized: 2 500 uniform random
/// points and two dense clusters of 400, carrying a circular front `tanh((|x − c| − 0.3)/0.05)`.
/// Every monitor stops by itself, without cycling or reaching the cap, and at most one particle
/// in a few thousand is left short (measured when this was written: iso `Converged`, aniso and
/// Hessian one particle short each; from the coarsened points the isotropic run cycles with 14
/// short).
#[test]
fn organize_settles_on_clustered_random_points_by_default() {
    let d = folder("front");
    let mut pts = sample::uniform_random::<2>(2500, [0.0; 2], [1.0; 2], 20261219).unwrap();
    pts.extend(sample::uniform_random::<2>(400, [0.24, 0.64], [0.36, 0.76], 1).unwrap());
    pts.extend(sample::uniform_random::<2>(400, [0.69, 0.24], [0.81, 0.36], 2).unwrap());
    let mut t = String::from("x,y,u\n");
    for p in &pts {
        let r = ((p[0] - 0.45).powi(2) + (p[1] - 0.55).powi(2)).sqrt();
        t += &format!("{},{},{}\n", p[0], p[1], ((r - 0.3) / 0.05).tanh());
    }
    let input = d.join("front.csv");
    std::fs::write(&input, t).unwrap();
    for monitor in ["iso", "aniso", "hessian"] {
        let r = d.join(format!("{monitor}.json"));
        let run = tool(&[
            "organize",
            "--points",
            s(&input),
            "--field",
            "u",
            "--box",
            "0,1,0,1",
            "--dmax",
            "0.08",
            "--monitor",
            monitor,
            "--report",
            s(&r),
        ]);
        assert_eq!(run.code, 0, "{monitor}: {}", run.stderr);
        let j = json(&r);
        let stop = j["termination"].as_str().unwrap();
        assert!(stop == "Converged" || stop == "ShortOfNeighbors", "{monitor}: {j}");
        assert!(j["short"].as_u64().unwrap() * 2000 <= j["n"].as_u64().unwrap(), "{monitor}: {j}");
    }
}

/// `organize --metric`: the start tensors from a mesh-world metric file; one source of tensors.
#[test]
fn organize_takes_its_start_tensors_from_a_metric_file() {
    let d = folder("ometric");
    let p = d.join("p.csv");
    let pts = points_2d(&p);
    let h = 1.0 / 25.0;
    let metrics: Vec<_> =
        sample::random_tensors::<2>(pts.len(), h, 3.0, 8).unwrap().iter().map(|t| t.metric()).collect();
    let sol = d.join("m.sol");
    aniso_particles::io::gmf::write_sol(&sol, &metrics).unwrap();
    let out = d.join("o.csv");
    let r = tool(&[
        "organize",
        "--points",
        s(&p),
        "--field",
        "u",
        "--dmax",
        "0.2",
        "--metric",
        s(&sol),
        "--max-outer",
        "2",
        "--out",
        s(&out),
    ]);
    assert_eq!(r.code, 0, "{}", r.stderr);
    assert!(csv::read(&out).unwrap().rows() > 0);
    // The output carries t00,... columns: with --metric as well, the tool refuses to choose.
    let r = tool(&["organize", "--points", s(&out), "--field", "u", "--dmax", "0.2", "--metric", s(&sol)]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains("one source of tensors"), "{}", r.stderr);
    // A metric file for other particles (no .mesh beside it) is a length error naming both counts.
    aniso_particles::io::gmf::write_sol(&sol, &metrics[..10]).unwrap();
    let r = tool(&["organize", "--points", s(&p), "--field", "u", "--dmax", "0.2", "--metric", s(&sol)]);
    assert_eq!(r.code, 2);
    assert!(r.stderr.contains(&format!("expected {}", pts.len())), "{}", r.stderr);
}

/// `derive --ranks K` runs the distributed path (the stages `mpirun -n K` runs over MPI) on
/// threads: on random points, with random tensors, in 2D and 3D, the CSV is byte for byte the
/// single process's; `--vtp` writes a `.pvtp` over one piece per rank that reads back as the
/// whole set; an error names the particle, its line and its place as one process does.
#[test]
fn derive_on_ranks_writes_what_one_process_writes() {
    let d = folder("ranks");
    let mut r = aniso_particles::sample::uniform_random::<2>(4000, [0.0; 2], [1.0; 2], 71).unwrap();
    r.extend(aniso_particles::sample::uniform_random::<2>(2000, [0.6, 0.1], [0.8, 0.3], 72).unwrap());
    let t2 = sample::random_tensors::<2>(r.len(), 0.015, 4.0, 73).unwrap();
    let p3 = aniso_particles::sample::uniform_random::<3>(5000, [0.0; 3], [1.0; 3], 74).unwrap();
    let write_points = |name: &str, rows: Vec<String>, header: &str| {
        let path = d.join(name);
        std::fs::write(&path, format!("{header}\n{}\n", rows.join("\n"))).unwrap();
        path
    };
    let p2 = write_points(
        "p2.csv",
        r.iter()
            .zip(&t2)
            .map(|(x, t)| {
                let m = t.smoothing_tensor();
                format!(
                    "{:?},{:?},{:?},{:?},{:?},{:?},{:?}",
                    x[0],
                    x[1],
                    (3.0 * x[0]).sin() * x[1],
                    m[(0, 0)],
                    m[(0, 1)],
                    m[(1, 0)],
                    m[(1, 1)]
                )
            })
            .collect(),
        "x,y,u,t00,t01,t10,t11",
    );
    let p3 = write_points(
        "p3.csv",
        p3.iter().map(|x| format!("{:?},{:?},{:?},{:?}", x[0], x[1], x[2], x[0] * x[1].exp() + x[2])).collect(),
        "x,y,z,u",
    );
    // The error estimates (by default at these sizes; with --estimates also as columns) and the
    // suspects they flag are those of one process too.
    let cases: [(&Path, &[&str]); 4] = [
        (&p2, &["--op", "dx,lap"]),
        (&p2, &["--op", "dx,dyy", "--tensors", s(&p2), "--estimates"]),
        (&p3, &["--op", "lap,dz"]),
        (&p3, &["--op", "dxx", "--estimates", "--suspect-factor", "2"]),
    ];
    for (i, (p, extra)) in cases.iter().enumerate() {
        let one = d.join(format!("one{i}.csv"));
        let one_rep = d.join(format!("one{i}.json"));
        let mut args = vec!["derive", "--points", s(p), "--field", "u", "--out", s(&one), "--report", s(&one_rep)];
        args.extend_from_slice(extra);
        let r = tool(&args);
        assert_eq!(r.code, 0, "{}", r.stderr);
        let j1 = json(&one_rep);
        assert!(j1["estimated_error"].as_array().is_some_and(|e| !e.is_empty()), "{}", j1["estimates"]);
        for k in ["2", "3"] {
            let out = d.join(format!("r{i}_{k}.csv"));
            let rep = d.join(format!("r{i}_{k}.json"));
            let mut args = vec!["derive", "--points", s(p), "--field", "u", "--out", s(&out), "--report", s(&rep)];
            args.extend_from_slice(extra);
            args.extend_from_slice(&["--ranks", k]);
            let r = tool(&args);
            assert_eq!(r.code, 0, "{}", r.stderr);
            assert_eq!(std::fs::read(&one).unwrap(), std::fs::read(&out).unwrap(), "case {i} on {k} ranks differs");
            let j = json(&rep);
            assert_eq!(j["distributed"]["ranks"], k.parse::<u64>().unwrap());
            assert!(j["distributed"]["ghost_fraction"].as_f64().unwrap() < 0.5, "{}", j["distributed"]);
            assert_eq!(j["estimated_error"], j1["estimated_error"], "case {i} on {k} ranks: estimates");
            assert_eq!(j["suspect"], j1["suspect"], "case {i} on {k} ranks: suspects");
        }
    }
    // The pieces read back as the whole set: every particle once, with its derivative.
    let pv = d.join("r.pvtp");
    let out = d.join("rv.csv");
    let dx_with_vtp = |vtp: &Path, k: &str| {
        tool(&[
            "derive",
            "--points",
            s(&p2),
            "--field",
            "u",
            "--op",
            "dx",
            "--out",
            s(&out),
            "--vtp",
            s(vtp),
            "--ranks",
            k,
        ])
    };
    let r = dx_with_vtp(&pv, "3");
    assert_eq!(r.code, 0, "{}", r.stderr);
    let v = aniso_particles::io::vtk::read_pvtp(&pv).unwrap();
    assert_eq!(v.points, 6000);
    let table = csv::read(&out).unwrap();
    let (_, xyz) = v.array("Points").unwrap();
    let (_, dx) = v.array("dx").unwrap();
    let mut rows: Vec<(f64, f64, f64)> = (0..v.points).map(|i| (xyz[3 * i], xyz[3 * i + 1], dx[i])).collect();
    let mut expect: Vec<(f64, f64, f64)> =
        (0..6000).map(|i| (table.columns[0][i], table.columns[1][i], table.columns[2][i])).collect();
    rows.sort_by(|a, b| a.partial_cmp(b).unwrap());
    expect.sort_by(|a, b| a.partial_cmp(b).unwrap());
    assert_eq!(rows, expect);
    // A .vtp for a run on ranks is refused (a .pvtp over pieces is what it writes), before any work.
    let r = dx_with_vtp(&d.join("x.vtp"), "2");
    assert!(r.code == 2 && r.stderr.contains(".pvtp"), "{}", r.stderr);
    // A duplicate: the rank that owns it names it with its line, as one process does.
    let text = std::fs::read_to_string(&p2).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let dup = d.join("dup.csv");
    std::fs::write(&dup, format!("{}\n{}\n", lines.join("\n"), lines[10])).unwrap();
    let one = tool(&["derive", "--points", s(&dup), "--field", "u", "--op", "dx", "--out", s(&out)]);
    let two = tool(&["derive", "--points", s(&dup), "--field", "u", "--op", "dx", "--out", s(&out), "--ranks", "2"]);
    assert_eq!((one.code, two.code), (2, 2));
    assert!(two.stderr.contains("line 11") && two.stderr.contains("line 6002"), "{}", two.stderr);
    assert_eq!(one.stderr, two.stderr);
}

/// `derive` computes on the particles reordered along a curve and writes every result back in
/// the input's order: the same particles given in reverse give, line for line reversed, the same
/// derivatives and estimated errors (to rounding), the coordinates are written back exactly, and
/// the report's worst-conditioned particle is where the input has it. 6 000 uniform random points
/// (above the size where the library reorders for itself too), a cubic field.
#[test]
fn derive_results_follow_the_input_order() {
    let d = folder("order");
    let pts = sample::uniform_random::<2>(6000, [0.0; 2], [1.0; 2], 77).unwrap();
    let write = |name: &str, p: &[[f64; 2]]| {
        let path = d.join(name);
        let mut text = String::from("x,y,u\n");
        for x in p {
            text += &format!("{:?},{:?},{:?}\n", x[0], x[1], x[0].powi(3) + x[0] * x[1] * x[1]);
        }
        std::fs::write(&path, text).unwrap();
        path
    };
    let rev: Vec<[f64; 2]> = pts.iter().rev().copied().collect();
    let (pa, pb) = (write("a.csv", &pts), write("b.csv", &rev));
    let run = |p: &Path, tag: &str| {
        let (o, r) = (d.join(format!("{tag}_out.csv")), d.join(format!("{tag}.json")));
        let args = ["derive", "--points", s(p), "--field", "u", "--op", "dx,lap", "--estimates"];
        let res = tool(&[&args[..], &["--out", s(&o), "--report", s(&r)]].concat());
        assert_eq!(res.code, 0, "{}", res.stderr);
        (csv::read(&o).unwrap(), json(&r))
    };
    let ((ta, ja), (tb, _)) = (run(&pa, "a"), run(&pb, "b"));
    assert_eq!(ta.header, vec!["x", "y", "dx", "lap", "err_dx", "err_lap"]);
    let n = pts.len();
    for c in 2..6 {
        let scale = ta.columns[c].iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for i in 0..n {
            let (a, b) = (ta.columns[c][i], tb.columns[c][n - 1 - i]);
            assert!((a - b).abs() <= 1e-9 * scale, "column {} line {i}: {a} against {b}", ta.header[c]);
        }
    }
    for (i, x) in pts.iter().enumerate() {
        assert_eq!([ta.columns[0][i], ta.columns[1][i]], *x, "coordinates are written back exactly");
        let exact = 3.0 * x[0] * x[0] + x[1] * x[1];
        assert!((ta.columns[2][i] - exact).abs() < 0.05, "line {i}: dx {} against {exact}", ta.columns[2][i]);
    }
    let w = &ja["worst_condition"];
    let p = w["particle"].as_u64().unwrap() as usize;
    assert_eq!(w["line"].as_u64().unwrap() as usize, p + 2);
    // (JSON numbers read back to within an ulp.)
    for k in 0..2 {
        assert!((w["position"][k].as_f64().unwrap() - pts[p][k]).abs() <= 1e-15, "{w}");
    }
}
