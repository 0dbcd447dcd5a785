//! The command-line tool: correct derivatives file-in file-out, the JSON report, and exit code 2
//! with a clear message (never a panic) on every kind of bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

use aniso_particles::io::csv;
use aniso_particles::prelude::*;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("aniso-cli-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn tool(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_aniso-particles")).args(args).output().unwrap();
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).to_string())
}

fn write(path: &Path, text: &str) {
    std::fs::write(path, text).unwrap();
}

fn points_2d(path: &Path) -> Vec<[f64; 2]> {
    let (pts, _) = sample::distorted_grid::<2>(25, 0.0, 1.0, 0.25, 3).unwrap();
    let mut s = String::from("x,y,u,v\n");
    for p in &pts {
        s += &format!("{},{},{},{}\n", p[0], p[1], p[0] * p[0] - 2.0 * p[0] * p[1] + p[1], 1.0);
    }
    write(path, &s);
    pts
}

#[test]
fn derive_2d_isotropic_with_report() {
    let (p, o, r) = (tmp("p2.csv"), tmp("o2.csv"), tmp("r2.json"));
    let pts = points_2d(&p);
    let (code, err) = tool(&[
        "derive",
        "--points",
        p.to_str().unwrap(),
        "--field",
        "u",
        "--op",
        "grad,dxy,d[2,0]",
        "--order",
        "2",
        "--out",
        o.to_str().unwrap(),
        "--report",
        r.to_str().unwrap(),
        "--widen",
    ]);
    assert_eq!(code, 0, "{err}");
    let t = csv::read(&o).unwrap();
    assert_eq!(t.header, vec!["dx", "dy", "dxy", "d_2_0"]);
    for (i, x) in pts.iter().enumerate() {
        let exact = [2.0 * x[0] - 2.0 * x[1], -2.0 * x[0] + 1.0, -2.0, 2.0];
        for (c, e) in exact.iter().enumerate() {
            assert!((t.columns[c][i] - e).abs() < 1e-8, "row {i} column {c}: {} vs {e}", t.columns[c][i]);
        }
    }
    let rep = std::fs::read_to_string(&r).unwrap();
    for key in [
        "\"n\": 625",
        "\"dim\": 2",
        "\"order\": 2",
        "\"neighbors\"",
        "\"stencil\"",
        "\"apply\"",
        "\"total\"",
        "\"min\"",
        "\"cond_max\"",
    ] {
        assert!(rep.contains(key), "report lacks {key}: {rep}");
    }
}

#[test]
fn derive_3d_with_tensors() {
    let (p, tf, o) = (tmp("p3.csv"), tmp("t3.csv"), tmp("o3.csv"));
    let (pts, h) = sample::distorted_grid::<3>(10, 0.0, 1.0, 0.25, 4).unwrap();
    let tensors = sample::random_tensors::<3>(pts.len(), h, 4.0, 5).unwrap();
    let mut s = String::from("x,y,z,u\n");
    let mut ts = String::from("t00,t01,t02,t10,t11,t12,t20,t21,t22\n");
    for (x, t) in pts.iter().zip(&tensors) {
        s += &format!("{},{},{},{}\n", x[0], x[1], x[2], x[0] * x[1] + x[2] * x[2]);
        let m = t.smoothing_tensor();
        let row: Vec<String> = (0..9).map(|k| format!("{:e}", m[(k / 3, k % 3)])).collect();
        ts += &(row.join(",") + "\n");
    }
    write(&p, &s);
    write(&tf, &ts);
    let (code, err) = tool(&[
        "derive",
        "--points",
        p.to_str().unwrap(),
        "--field",
        "u",
        "--op",
        "lap,dz",
        "--tensors",
        tf.to_str().unwrap(),
        "--out",
        o.to_str().unwrap(),
        "--widen",
    ]);
    assert_eq!(code, 0, "{err}");
    let t = csv::read(&o).unwrap();
    for (i, x) in pts.iter().enumerate() {
        assert!((t.columns[0][i] - 2.0).abs() < 1e-7, "lap row {i}: {}", t.columns[0][i]);
        assert!((t.columns[1][i] - 2.0 * x[2]).abs() < 1e-7);
    }
}

#[test]
fn failures_exit_with_code_2_and_a_message() {
    let (p, o) = (tmp("pf.csv"), tmp("of.csv"));
    points_2d(&p);
    let ps = p.to_str().unwrap();
    let os = o.to_str().unwrap();
    let bad = tmp("bad.csv");
    write(&bad, "x,y,u\n0,0,1\n0.1,abc,2\n");
    let tens = tmp("tens.csv");
    let mut ts = String::from("t00,t01,t10,t11\n");
    for i in 0..625 {
        ts += if i == 17 { "0.04,0.04,0.0,0.04\n" } else { "0.04,0,0,0.04\n" };
    }
    write(&tens, &ts);
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["derive", "--points", bad.to_str().unwrap(), "--field", "u", "--op", "dx", "--out", os],
            "line 3, column 2",
        ),
        (vec!["derive", "--points", "/nonexistent.csv", "--field", "u", "--op", "dx", "--out", os], "cannot read"),
        (vec!["derive", "--points", ps, "--field", "w", "--op", "dx", "--out", os], "no column `w`"),
        (vec!["derive", "--points", ps, "--field", "u", "--op", "dq", "--out", os], "unknown operator"),
        (vec!["derive", "--points", ps, "--field", "u", "--op", "dz", "--out", os], "unknown operator"),
        (vec!["derive", "--points", ps, "--field", "u", "--op", "dx", "--order", "0", "--out", os], "--order"),
        (vec!["derive", "--points", ps, "--field", "u", "--op", "dx", "--spacing", "-1", "--out", os], "--spacing"),
        (vec!["derive", "--points", ps, "--field", "u", "--op", "dx", "--spacing", "0.001", "--out", os], "neighbours"),
        (
            vec![
                "derive",
                "--points",
                ps,
                "--field",
                "u",
                "--op",
                "dx",
                "--tensors",
                tens.to_str().unwrap(),
                "--out",
                os,
            ],
            "particle 17",
        ),
        (vec!["derive", "--points", ps, "--field", "u", "--op", "dx"], "missing `--out`"),
        (vec!["derive", "--bogus", "1"], "unknown option"),
        (vec!["frobnicate"], "unknown command"),
    ];
    for (args, expect) in cases {
        let (code, err) = tool(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(expect), "{args:?}: message `{err}` lacks `{expect}`");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
    }
    write(&bad, "x,y,u\n0,0,1\n0.1,0.2,NaN\n");
    let (code, err) = tool(&["derive", "--points", bad.to_str().unwrap(), "--field", "u", "--op", "dx", "--out", os]);
    assert_eq!(code, 2);
    assert!(err.contains("line 3, column 3") && err.contains("not finite"), "{err}");
}

#[test]
fn organize_ridge_with_report_and_errors() {
    let (o, r, v) = (tmp("org.csv"), tmp("org.json"), tmp("org.vtp"));
    let (code, err) = tool(&[
        "organize",
        "--case",
        "ridge2d",
        "--monitor",
        "aniso",
        "--minimizer",
        "lbfgs",
        "--dmax",
        "0.14",
        "--out",
        o.to_str().unwrap(),
        "--report",
        r.to_str().unwrap(),
        "--vtk",
        v.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    // The VTK file reads back with the same crate: one point per particle, the field, the 3×3
    // smoothing tensor and the neighbour count.
    let (n, arrays) = aniso_particles::io::vtk::read_vtp_summary(&v).unwrap();
    assert_eq!(arrays, vec![("u".to_string(), 1), ("smoothing_tensor".to_string(), 9), ("neighbors".to_string(), 1)]);
    let rep = std::fs::read_to_string(&r).unwrap();
    for key in [
        "\"n\"",
        "\"max_error\"",
        "\"rms_error\"",
        "\"timings_s\"",
        "\"minimize\"",
        "\"iterations\"",
        "\"termination\"",
    ] {
        assert!(rep.contains(key), "report lacks {key}: {rep}");
    }
    let t = csv::read(&o).unwrap();
    assert_eq!(t.rows(), n);
    assert_eq!(t.header, vec!["x", "y", "u", "d00", "d01", "d10", "d11"]);
    assert!(t.rows() > 200 && t.rows() < 2000, "{} particles", t.rows());
    // The interpolated field matches the ridge.
    for i in 0..t.rows() {
        let exact = (-50.0 * (t.columns[0][i] - 0.5f64).powi(2)).exp();
        assert!((t.columns[2][i] - exact).abs() < 0.05, "row {i}");
    }
    // The same from a points file, and the errors.
    let (code, err) =
        tool(&["organize", "--points", o.to_str().unwrap(), "--field", "u", "--dmax", "0.2", "--monitor", "iso"]);
    assert_eq!(code, 0, "{err}");
    for (args, expect) in [
        (vec!["organize", "--case", "ridge2d", "--dmax", "0.01", "--dmin", "0.1"], "dmax"),
        (vec!["organize", "--case", "ridge2d", "--dmax", "0.1", "--monitor", "magic"], "unknown monitor"),
        (vec!["organize", "--case", "ridge2d", "--dmax", "0.1", "--minimizer", "newton"], "unknown minimizer"),
        (vec!["organize", "--case", "torus", "--dmax", "0.1"], "unknown case"),
        (vec!["organize", "--case", "ridge2d"], "--dmax"),
    ] {
        let (code, err) = tool(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(expect), "{args:?}: `{err}` lacks `{expect}`");
    }
}

#[test]
fn burgers_with_report_and_errors() {
    let r = tmp("burgers.json");
    let args = ["burgers", "--monitor", "iso", "--dmin", "0.04", "--reference-n", "32", "--t-end", "0.0002"];
    let mut with_report: Vec<&str> = args.to_vec();
    let rs = r.display().to_string();
    with_report.extend(["--report", rs.as_str()]);
    let (code, err) = tool(&with_report);
    assert_eq!(code, 0, "{err}");
    let json = std::fs::read_to_string(&r).unwrap();
    for key in
        ["\"n\"", "\"n_history\"", "\"max_error\"", "\"rms_error\"", "\"timings_s\"", "\"reference\"", "\"total\""]
    {
        assert!(json.contains(key), "{key} missing from {json}");
    }
    let max_error: f64 = json
        .split("\"max_error\": ")
        .nth(1)
        .and_then(|s| s.split(',').next())
        .and_then(|v| v.trim().parse().ok())
        .unwrap();
    assert!(max_error.is_finite() && max_error < 0.05, "max error {max_error}");
    for (bad, needle) in [
        (vec!["burgers", "--monitor", "tensor"], "--monitor"),
        (vec!["burgers", "--re", "-1"], "--re"),
        (vec!["burgers", "--scheme", "rk3"], "scheme"),
        (vec!["burgers", "--reference-n", "7"], "grid size"),
        (vec!["burgers", "--vicinity", "far"], "--vicinity"),
        (vec!["burgers", "--t-end", "nan"], "--t-end"),
        (vec!["burgers", "--re", "0"], "--t-end"),
    ] {
        let (code, err) = tool(&bad);
        assert_eq!(code, 2, "{bad:?}: {err}");
        assert!(err.contains(needle) && !err.contains("panicked"), "{bad:?}: {err}");
    }
}
