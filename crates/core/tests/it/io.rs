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

/// A file large enough to be read in parts by several threads reads as its text parses, in a
/// pool of one thread and of two.
#[test]
fn large_csv_file_reads_as_its_text_parses() {
    use aniso_particles::io::csv;
    let mut text = String::from("x,y,u\n");
    let mut i = 0u64;
    while text.len() <= 1 << 24 {
        text += &format!("{},{},{}\n", i as f64 * 1e-3, (i as f64).sqrt(), (i as f64 * 0.1).sin());
        if i % 777 == 5 {
            text += "\r\n";
        }
        i += 1;
    }
    let path = std::env::temp_dir().join(format!("aniso-large-{}.csv", std::process::id()));
    std::fs::write(&path, &text).unwrap();
    let want = csv::parse(&text, "t").unwrap();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let got = pool.install(|| csv::read(&path)).unwrap();
        assert_eq!(got.rows(), i as usize, "{threads} threads");
        assert_eq!((&got.header, &got.columns, &got.lines), (&want.header, &want.columns, &want.lines));
    }
    std::fs::remove_file(&path).unwrap();
}

/// Files large enough to be read a block at a time read as their texts parse, with 2 threads:
/// a byte-order mark, blank lines and no line end after the last row; rows so long in the first
/// block and so short after it that the columns sized from the first block must grow; a quoted
/// field near the end and records ended by a lone `\r` (both read whole instead); a bad value in
/// the last block, named at the same line as the text's parse names it.
#[test]
fn large_csv_files_read_in_blocks_as_their_texts_parse() {
    use aniso_particles::io::csv;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let path = std::env::temp_dir().join(format!("aniso-blocks-{}.csv", std::process::id()));
    let make = |eol: &str, long_first: bool| {
        let mut text = String::from("\u{feff}x,y,u");
        text += eol;
        let mut i = 0u64;
        while text.len() <= (1 << 24) + (1 << 22) {
            if long_first && text.len() > 1 << 23 {
                text += &format!("{},{},{}", i % 10, i % 7, i % 3);
            } else {
                text += &format!("{},{},{}", i as f64 * 1e-3, (i as f64).sqrt() * 1e-7, -(i as f64 * 0.1).sin());
            }
            text += eol;
            if i % 1013 == 11 {
                text += eol;
            }
            i += 1;
        }
        text
    };
    let mut cases = Vec::new();
    let mut no_end = make("\n", false);
    no_end.pop();
    cases.push(("no final line end", no_end));
    cases.push(("long rows first", make("\r\n", true)));
    let mut quoted = make("\n", false);
    let at = quoted.len() - 100;
    let at = at + quoted[at..].find('\n').unwrap() + 1;
    quoted.insert_str(at, "\"1.5\",2,3\n");
    cases.push(("a quoted field", quoted));
    cases.push(("lone CR", make("\r", false)));
    for (what, text) in &cases {
        std::fs::write(&path, text).unwrap();
        let want = csv::parse(text, "t").unwrap();
        let got = pool.install(|| csv::read(&path)).unwrap();
        assert!(got.rows() > 300_000, "{what}: {} rows", got.rows());
        assert_eq!((&got.header, &got.columns, &got.lines), (&want.header, &want.columns, &want.lines), "{what}");
    }
    let mut bad = make("\n", false);
    let at = bad.len() - 1000;
    let at = at + bad[at..].find('\n').unwrap() + 1;
    bad.insert_str(at, "1,oops,3\n");
    std::fs::write(&path, &bad).unwrap();
    let want = csv::parse(&bad, "t").unwrap_err().to_string();
    let got = pool.install(|| csv::read(&path)).unwrap_err().to_string();
    let line = |m: &str| m[m.find("line").unwrap()..].to_string();
    assert_eq!(line(&got), line(&want));
    std::fs::remove_file(&path).unwrap();
}

mod gmf {
    use aniso_particles::io::gmf::{mesh_vertices_string, metric_at, parse_mesh_vertices, parse_sol, sol_string};
    use aniso_particles::prelude::*;

    /// The largest entry of `a − b` relative to the largest entry of `b`.
    fn rel<const D: usize>(a: &nalgebra::SMatrix<f64, D, D>, b: &nalgebra::SMatrix<f64, D, D>) -> f64 {
        (a - b).amax() / b.amax()
    }

    fn round_trip<const D: usize>()
    where
        nalgebra::Const<D>: SpaceDim<D>,
    {
        // Random rotated tensors over 3 decades of size and anisotropy up to 30.
        let (pts, h) = sample::distorted_grid::<D>(5, 0.0, 1.0, 0.3, 11).unwrap();
        let t = sample::random_tensors::<D>(pts.len(), h, 30.0, 12).unwrap();
        let metrics: Vec<_> = t.iter().enumerate().map(|(i, m)| m.metric() * 10f64.powi((i % 4) as i32 - 2)).collect();
        let text = sol_string(&metrics);
        let back = parse_sol::<D>(&text, "m.sol").unwrap();
        assert_eq!(back.len(), metrics.len());
        for (a, b) in back.iter().zip(&metrics) {
            // The file holds the symmetric part in shortest round-trip decimals.
            assert!(rel(a, &(0.5 * (b + b.transpose()))) == 0.0);
        }
        // .sol → particles' tensors → .sol: the metric survives the eigen-decomposition.
        for m in &back {
            let tensor = Tensor::<D>::from_metric(*m).unwrap();
            assert!(rel(&tensor.metric(), m) < 1e-12, "{}", rel(&tensor.metric(), m));
        }
        let verts = parse_mesh_vertices::<D>(&mesh_vertices_string(&pts), "v.mesh").unwrap();
        assert_eq!(verts, pts);
    }

    #[test]
    fn sol_round_trips_in_2d_and_3d() {
        round_trip::<2>();
        round_trip::<3>();
    }

    #[test]
    fn sol_with_several_fields_comments_and_fortran_exponents() {
        // A scalar field before the tensor field; a comment; the keyword in another case.
        let text = "MeshVersionFormatted 2\nDimension\n2\n# a comment\nsolatvertices\n2\n2 1 3\n\
                    7.0 4.0D+00 1.0 9.0\n8.0 1.0 0.0 1.0\nEnd\n";
        let m = parse_sol::<2>(text, "s.sol").unwrap();
        assert_eq!(m[0][(0, 0)], 4.0);
        assert_eq!((m[0][(1, 0)], m[0][(0, 1)], m[0][(1, 1)]), (1.0, 1.0, 9.0));
        assert_eq!(m[1], nalgebra::Matrix2::identity());
    }

    #[test]
    fn bad_sol_files_name_the_vertex_or_the_line() {
        let head = "MeshVersionFormatted 2\nDimension 2\nSolAtVertices\n2\n1 3\n";
        // Not positive definite: vertex 1 (0-based) named.
        let e = parse_sol::<2>(&format!("{head}1 0 1\n1 2 1\nEnd\n"), "s.sol").unwrap_err();
        assert_eq!(e.particle(), Some(1), "{e}");
        // Not a number: the line named.
        let e = parse_sol::<2>(&format!("{head}1 0 1\n1 x 1\nEnd\n"), "s.sol").unwrap_err();
        assert!(matches!(e, Error::Parse { line: 7, .. }), "{e}");
        // Truncated, wrong dimension, no tensor field.
        assert!(parse_sol::<2>(&format!("{head}1 0 1\n"), "s.sol").is_err());
        assert!(parse_sol::<3>(&format!("{head}1 0 1\n1 0 1\n"), "s.sol").is_err());
        let e = parse_sol::<2>("Dimension 2\nSolAtVertices\n1\n1 1\n3.0\n", "s.sol").unwrap_err();
        assert!(e.to_string().contains("type 3"), "{e}");
    }

    #[test]
    fn metric_at_is_exact_on_sources_and_spd_between() {
        let src: Vec<[f64; 2]> = (0..6).flat_map(|i| (0..6).map(move |j| [i as f64 * 0.2, j as f64 * 0.2])).collect();
        let t = sample::random_tensors::<2>(src.len(), 0.1, 8.0, 5).unwrap();
        let m: Vec<_> = t.iter().map(|x| x.metric()).collect();
        let on = metric_at(&src, &src, &m).unwrap();
        for (a, b) in on.iter().zip(&m) {
            assert!(rel(&a.metric(), b) < 1e-12);
        }
        let between: Vec<[f64; 2]> = (0..25).map(|i| [0.1 + 0.04 * i as f64, 0.93 - 0.035 * i as f64]).collect();
        let mid = metric_at(&between, &src, &m).unwrap();
        // Between sources: within the range of the sources' sizes (a mean of SPD matrices).
        let (lo, hi) = m.iter().fold((f64::INFINITY, 0.0f64), |b, x| {
            let e = x.symmetric_eigenvalues();
            (b.0.min(e.min()), b.1.max(e.max()))
        });
        for x in &mid {
            let e = x.metric().symmetric_eigenvalues();
            assert!(e.min() >= lo * (1.0 - 1e-12) && e.max() <= hi * (1.0 + 1e-12));
        }
        assert!(metric_at(&between, &src, &m[..3]).is_err());
    }

    /// Metric files of both worlds onto particles: a `.sol` alone (one per particle), a `.sol`
    /// with a `.mesh` beside it (interpolated), and this library's own `.vtp` (its `metric`).
    #[test]
    fn metric_files_load_onto_particles() {
        use aniso_particles::io::gmf::{read_metric_for, write_mesh_vertices, write_sol};
        use aniso_particles::io::vtk::write_vtp;
        let dir = std::env::temp_dir().join(format!("aniso-gmf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (pts, h) = sample::distorted_grid::<3>(4, 0.0, 1.0, 0.3, 21).unwrap();
        let t = sample::random_tensors::<3>(pts.len(), h, 6.0, 22).unwrap();
        let m: Vec<_> = t.iter().map(|x| x.metric()).collect();
        let check = |got: &[Tensor<3>]| {
            assert_eq!(got.len(), m.len());
            for (a, b) in got.iter().zip(&m) {
                assert!(rel(&a.metric(), b) < 1e-12, "{}", rel(&a.metric(), b));
            }
        };
        let alone = dir.join("alone.sol");
        write_sol(&alone, &m).unwrap();
        check(&read_metric_for::<3>(&alone, &pts).unwrap());
        // One particle too many: a length error, not a silent truncation.
        let mut more = pts.clone();
        more.push([0.5; 3]);
        assert!(matches!(read_metric_for::<3>(&alone, &more), Err(Error::LengthMismatch { .. })));
        let with = dir.join("with.sol");
        write_sol(&with, &m).unwrap();
        write_mesh_vertices(&dir.join("with.mesh"), &pts).unwrap();
        check(&read_metric_for::<3>(&with, &pts).unwrap());
        // The extra particle between vertices gets an SPD metric.
        assert_eq!(read_metric_for::<3>(&with, &more).unwrap().len(), more.len());
        let set = ParticleSet::new(pts.clone(), t.clone()).unwrap();
        let vtp = dir.join("set.vtp");
        write_vtp(&vtp, &set, None).unwrap();
        check(&read_metric_for::<3>(&vtp, &pts).unwrap());
        assert!(read_metric_for::<3>(&dir.join("x.solb"), &pts).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
