//! Files: VTK PolyData written and read back bit for bit; escaping of names.

use aniso_particles::io::vtk::{read_vtp, write_vtp};
use aniso_particles::prelude::*;

#[test]
fn vtp_round_trip_is_exact() {
    let dir = std::env::temp_dir().join(format!("aniso-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (pts, h) = sample::distorted_grid::<2>(7, 0.0, 1.0, 0.3, 3).unwrap();
    let t = sample::random_tensors::<2>(pts.len(), h, 3.0, 4).unwrap();
    let mut set = ParticleSet::new(pts.clone(), t.clone()).unwrap();
    let u: Vec<f64> = pts.iter().map(|p| (p[0] * 7.0).sin() * 1e-300 + p[1] * 1e300).collect();
    set.add_field("u<&\"v\">", u.clone()).unwrap();
    let list = NeighborList::gather(&set, 2.0, None).unwrap();
    let path = dir.join("set.vtp");
    write_vtp(&path, &set, Some(&list)).unwrap();
    let d = read_vtp(&path).unwrap();
    assert_eq!(d.points, pts.len());
    let (c, p) = d.array("Points").unwrap();
    assert_eq!(c, 3);
    for (i, x) in pts.iter().enumerate() {
        assert_eq!([p[3 * i], p[3 * i + 1], p[3 * i + 2]], [x[0], x[1], 0.0]);
    }
    let (c, v) = d.array("u<&\"v\">").unwrap();
    assert_eq!((c, v), (1, u.as_slice()));
    let (c, tt) = d.array("smoothing_tensor").unwrap();
    assert_eq!(c, 9);
    for (i, m) in t.iter().enumerate() {
        let s = m.smoothing_tensor();
        assert_eq!(
            [tt[9 * i], tt[9 * i + 1], tt[9 * i + 3], tt[9 * i + 4]],
            [s[(0, 0)], s[(0, 1)], s[(1, 0)], s[(1, 1)]]
        );
        assert_eq!(tt[9 * i + 8], m.min_axis());
    }
    let (_, nb) = d.array("neighbors").unwrap();
    let counts: Vec<f64> = list.support_sizes().map(|c| c as f64).collect();
    assert_eq!(nb, counts.as_slice());
    let (_, off) = d.array("offsets").unwrap();
    assert_eq!(off.last().copied(), Some(pts.len() as f64));
}

/// A file large enough to be parsed in parallel parts reads exactly as one part would, and an
/// error deep inside it names its line.
#[test]
fn large_csv_parses_in_parts_with_the_right_lines() {
    use aniso_particles::io::csv;
    let mut text = String::from("\n\nx,y,u\n");
    let n = 200_000;
    for i in 0..n {
        if i % 1000 == 7 {
            text += "\n";
        }
        text += &format!("{},{},{}\n", i as f64 * 1e-3, (i as f64).sqrt(), (i as f64 * 0.1).sin() * 1e-200);
    }
    assert!(text.len() > 1 << 22, "the test needs the parallel path");
    let t = csv::parse(&text, "big").unwrap();
    assert_eq!(t.rows(), n);
    for i in [0, 1, 999, 123_456, n - 1] {
        assert_eq!(t.columns[0][i], i as f64 * 1e-3);
        assert_eq!(t.columns[2][i], (i as f64 * 0.1).sin() * 1e-200);
    }
    // Line of row i: 3 header lines, one data line per row, a blank line before rows 7, 1007, ….
    let line = |i: usize| 4 + i + (i + 993) / 1000;
    for i in [0, 6, 7, 8, 150_000, n - 1] {
        assert_eq!(t.line_of(i), line(i), "row {i}");
    }
    // Written back and read again: the same numbers, bit for bit.
    let mut out = Vec::new();
    csv::write_to(&mut out, &t.header, &t.columns).unwrap();
    let back = csv::parse(std::str::from_utf8(&out).unwrap(), "back").unwrap();
    assert_eq!(back.columns, t.columns);
    // A bad value near the end: its line.
    let bad_row = n - 10;
    let mut lines: Vec<&str> = text.lines().collect();
    let bad_line = line(bad_row);
    lines[bad_line - 1] = "1,2,oops";
    let e = csv::parse(&(lines.join("\n") + "\n"), "big").unwrap_err().to_string();
    assert!(e.contains(&format!("line {bad_line}, column 3")), "{e}");
}
