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
