//! VTK PolyData (`.vtp`) output for ParaView, through the `vtkio` crate: positions (z = 0 in 2D),
//! every field, the smoothing tensor as a 3×3 tensor attribute (ParaView's Tensor Glyph filter draws
//! the ellipses; a 2D tensor gets its shortest axis as the third one) and, optionally, the
//! neighbour count.

use std::path::Path;

use nalgebra::Const;
use vtkio::model::{
    Attribute, Attributes, ByteOrder, DataArray, DataSet, IOBuffer, Piece, PolyDataPiece, Version, VertexNumbers, Vtk,
};

use crate::error::{Error, Result};
use crate::metric::LocalMetric;
use crate::neighbors::NeighborList;
use crate::particles::ParticleSet;
use crate::space::SpaceDim;

/// Writes `set` as VTK XML PolyData, one vertex per particle.
pub fn write_vtp<const D: usize, M: LocalMetric<D>>(
    path: &Path,
    set: &ParticleSet<D, M>,
    neighbors: Option<&NeighborList>,
) -> Result<()>
where
    Const<D>: SpaceDim<D>,
{
    let n = set.len();
    let points: Vec<f64> =
        set.positions().iter().flat_map(|p| (0..3).map(move |k| if k < D { p[k] } else { 0.0 })).collect();
    let mut point = Vec::new();
    for name in set.field_names() {
        point.push(Attribute::DataArray(DataArray::scalars(name, 1).with_data(set.field(name)?.to_vec())));
    }
    let tensors: Vec<f64> = set
        .metrics()
        .iter()
        .flat_map(|m| {
            let t = m.smoothing_tensor();
            let min = m.min_axis();
            (0..9).map(move |k| {
                let (i, j) = (k / 3, k % 3);
                if i < D && j < D {
                    t[(i, j)]
                } else if i == j {
                    min
                } else {
                    0.0
                }
            })
        })
        .collect();
    point.push(Attribute::DataArray(DataArray::tensors("smoothing_tensor").with_data(tensors)));
    if let Some(l) = neighbors {
        let counts: Vec<f64> = l.support_sizes().map(|c| c as f64).collect();
        point.push(Attribute::DataArray(DataArray::scalars("neighbors", 1).with_data(counts)));
    }
    let piece = PolyDataPiece {
        points: IOBuffer::new(points),
        verts: Some(VertexNumbers::XML { connectivity: (0..n as u64).collect(), offsets: (1..=n as u64).collect() }),
        lines: None,
        polys: None,
        strips: None,
        data: Attributes { point, cell: Vec::new() },
    };
    let vtk = Vtk {
        version: Version::new((1, 0)),
        title: String::from("aniso-particles"),
        byte_order: ByteOrder::LittleEndian,
        data: DataSet::PolyData { meta: None, pieces: vec![Piece::Inline(Box::new(piece))] },
        file_path: None,
    };
    vtk.export(path).map_err(|e| Error::Io(format!("cannot write {}: {e}", path.display())))
}

/// Reads back a `.vtp` file written by [`write_vtp`]: the number of points and the names of the
/// point arrays with their component counts.
pub fn read_vtp_summary(path: &Path) -> Result<(usize, Vec<(String, usize)>)> {
    let vtk = Vtk::import(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let DataSet::PolyData { pieces, .. } = vtk.data else {
        return Err(Error::Io(format!("{}: not PolyData", path.display())));
    };
    let Some(Piece::Inline(p)) = pieces.into_iter().next() else {
        return Err(Error::Io(format!("{}: no inline piece", path.display())));
    };
    let n = p.num_points();
    let arrays = p
        .data
        .point
        .iter()
        .filter_map(|a| match a {
            Attribute::DataArray(d) => Some((d.name.clone(), d.data.len() / n.max(1))),
            _ => None,
        })
        .collect();
    Ok((n, arrays))
}

/// Writes a ParaView collection (`.pvd`) of a time series: one `DataSet` entry per `(t, file)`,
/// with the file named relative to the collection's folder when it lies inside it. (A `.pvd` is a
/// five-element XML index that vtkio does not model; it is written directly.)
pub fn write_pvd(path: &Path, series: &[(f64, std::path::PathBuf)]) -> Result<()> {
    let base = path.parent().unwrap_or(Path::new(""));
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n",
    );
    for (t, f) in series {
        if !t.is_finite() {
            return Err(Error::NonFinite { what: "time of a .pvd entry".into(), index: 0, value: *t });
        }
        let rel = f.strip_prefix(base).unwrap_or(f);
        let name = rel.display().to_string().replace('&', "&amp;").replace('"', "&quot;").replace('<', "&lt;");
        s += &format!("    <DataSet timestep=\"{t:.9e}\" group=\"\" part=\"0\" file=\"{name}\"/>\n");
    }
    s += "  </Collection>\n</VTKFile>\n";
    std::fs::write(path, s).map_err(|e| Error::Io(format!("cannot write {}: {e}", path.display())))
}

/// Reads a `.pvd` collection written by [`write_pvd`]: `(timestep, file)` per entry, files
/// resolved against the collection's folder.
pub fn read_pvd(path: &Path) -> Result<Vec<(f64, std::path::PathBuf)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let base = path.parent().unwrap_or(Path::new(""));
    let attr = |line: &str, key: &str| -> Option<String> {
        let start = line.find(&format!("{key}=\""))? + key.len() + 2;
        let end = start + line[start..].find('"')?;
        Some(line[start..end].to_string())
    };
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| l.contains("<DataSet")) {
        let bad = || Error::Parse {
            file: path.display().to_string(),
            line: i + 1,
            column: 1,
            reason: "bad DataSet entry".into(),
        };
        let t: f64 = attr(line, "timestep").and_then(|v| v.parse().ok()).ok_or_else(bad)?;
        let f = attr(line, "file").ok_or_else(bad)?.replace("&lt;", "<").replace("&quot;", "\"").replace("&amp;", "&");
        out.push((t, base.join(f)));
    }
    Ok(out)
}
