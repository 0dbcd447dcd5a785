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
