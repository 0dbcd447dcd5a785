//! VTK XML PolyData (`.vtp`) for ParaView: positions (z = 0 in 2D), every field, the smoothing
//! tensor as a 3×3 tensor attribute (ParaView's Tensor Glyph filter draws the ellipses; a 2D
//! tensor gets its shortest axis as the third one) and, optionally, the neighbour count; and the
//! `.pvd` collection of a time series.
//!
//! Arrays are written in VTK's inline `binary` encoding: per array, the base64 of a `UInt64`
//! byte count followed by the little-endian values (`header_type="UInt64"`), about a third of the
//! size of ASCII and exact to the last bit. [`read_vtp`] reads back what [`write_vtp`] writes.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as B64;
use nalgebra::Const;

use crate::error::{Error, Result};
use crate::metric::Kernel;
use crate::neighbors::NeighborList;
use crate::particles::ParticleSet;
use crate::space::{Matrix, Real, SpaceDim};

/// Escapes a string for an XML attribute value.
fn xml_attr(s: &str) -> String {
    s.replace('&', "&amp;").replace('"', "&quot;").replace('<', "&lt;").replace('>', "&gt;")
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<").replace("&gt;", ">").replace("&quot;", "\"").replace("&amp;", "&")
}

/// Appends one `DataArray` of 64-bit values in the inline binary encoding.
fn data_array(out: &mut String, ty: &str, name: Option<&str>, components: usize, bytes: &[u8], indent: &str) {
    let mut payload = Vec::with_capacity(8 + bytes.len());
    payload.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    payload.extend_from_slice(bytes);
    let _ = write!(out, "{indent}<DataArray type=\"{ty}\"");
    if let Some(n) = name {
        let _ = write!(out, " Name=\"{}\"", xml_attr(n));
    }
    if components != 1 {
        let _ = write!(out, " NumberOfComponents=\"{components}\"");
    }
    let _ = writeln!(out, " format=\"binary\">");
    let _ = writeln!(out, "{indent}  {}", B64.encode(&payload));
    let _ = writeln!(out, "{indent}</DataArray>");
}

fn f64_bytes(v: impl Iterator<Item = f64>) -> Vec<u8> {
    v.flat_map(|x| x.to_le_bytes()).collect()
}

fn i64_bytes(v: impl Iterator<Item = i64>) -> Vec<u8> {
    v.flat_map(|x| x.to_le_bytes()).collect()
}

/// The text of a `.vtp` file of `set`, one vertex per particle.
pub fn vtp_string<const D: usize, M: Kernel<D>>(
    set: &ParticleSet<D, M>,
    neighbors: Option<&NeighborList>,
) -> Result<String>
where
    Const<D>: SpaceDim<D>,
{
    let n = set.len();
    if let Some(l) = neighbors {
        crate::error::check_len("neighbour list rows (one per particle)", n, l.len())?;
    }
    let mut s = String::new();
    s.push_str("<?xml version=\"1.0\"?>\n");
    s.push_str("<VTKFile type=\"PolyData\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n");
    s.push_str("  <PolyData>\n");
    let _ = writeln!(
        s,
        "    <Piece NumberOfPoints=\"{n}\" NumberOfVerts=\"{n}\" NumberOfLines=\"0\" NumberOfStrips=\"0\" NumberOfPolys=\"0\">"
    );
    s.push_str("      <PointData>\n");
    let ind = "        ";
    for name in set.field_names() {
        data_array(&mut s, "Float64", Some(name), 1, &f64_bytes(set.field(name)?.iter().copied()), ind);
    }
    // A D × D tensor as VTK's 3 × 3, a 2D one padded with `third` on the third axis.
    fn padded<const D: usize>(t: Matrix<D>, third: Real) -> impl Iterator<Item = Real> {
        (0..9).map(move |k| {
            let (i, j) = (k / 3, k % 3);
            if i < D && j < D {
                t[(i, j)]
            } else if i == j {
                third
            } else {
                0.0
            }
        })
    }
    let tensors = set.metrics().iter().flat_map(|m| padded(m.smoothing_tensor(), m.min_axis()));
    data_array(&mut s, "Float64", Some("smoothing_tensor"), 9, &f64_bytes(tensors), ind);
    // The mesh world's metric M = T⁻ᵀT⁻¹ (eigenvalues 1/h²), 2D padded with 1/min² on the third axis.
    let metrics = set.metrics().iter().flat_map(|m| padded(m.metric(), 1.0 / (m.min_axis() * m.min_axis())));
    data_array(&mut s, "Float64", Some("metric"), 9, &f64_bytes(metrics), ind);
    if let Some(l) = neighbors {
        data_array(&mut s, "Int64", Some("neighbors"), 1, &i64_bytes(l.support_sizes().map(|c| c as i64)), ind);
    }
    s.push_str("      </PointData>\n      <Points>\n");
    let points = set.positions().iter().flat_map(|p| (0..3).map(move |k| if k < D { p[k] } else { 0.0 }));
    data_array(&mut s, "Float64", Some("Points"), 3, &f64_bytes(points), ind);
    s.push_str("      </Points>\n      <Verts>\n");
    data_array(&mut s, "Int64", Some("connectivity"), 1, &i64_bytes(0..n as i64), ind);
    data_array(&mut s, "Int64", Some("offsets"), 1, &i64_bytes(1..=n as i64), ind);
    s.push_str("      </Verts>\n    </Piece>\n  </PolyData>\n</VTKFile>\n");
    Ok(s)
}

/// Writes `set` as VTK XML PolyData, one vertex per particle.
pub fn write_vtp<const D: usize, M: Kernel<D>>(
    path: &Path,
    set: &ParticleSet<D, M>,
    neighbors: Option<&NeighborList>,
) -> Result<()>
where
    Const<D>: SpaceDim<D>,
{
    let s = vtp_string(set, neighbors)?;
    std::fs::write(path, s).map_err(|e| Error::Io(format!("cannot write {}: {e}", path.display())))
}

/// A `.vtp` file read back: the number of points and every point array (`Points` included) with
/// its component count and values.
#[derive(Clone, Debug, PartialEq)]
pub struct VtpData {
    /// Number of points.
    pub points: usize,
    /// `(name, components, values)` of every array, in file order.
    pub arrays: Vec<(String, usize, Vec<f64>)>,
}

impl VtpData {
    /// An array by name.
    pub fn array(&self, name: &str) -> Option<(usize, &[f64])> {
        self.arrays.iter().find(|a| a.0 == name).map(|a| (a.1, a.2.as_slice()))
    }
}

fn attr(tag: &str, key: &str) -> Option<String> {
    let pat = format!(" {key}=\"");
    let start = tag.find(&pat)? + pat.len();
    let end = start + tag[start..].find('"')?;
    Some(unescape(&tag[start..end]))
}

/// Reads a `.vtp` file: this library's own ([`write_vtp`]) and VTK's with inline arrays, ascii or
/// uncompressed binary (`UInt32` or `UInt64` block headers; `Float32/64`, `Int32/64`, `UInt32/64`).
/// Appended data and compressed blocks fail with a typed error that says so.
pub fn read_vtp(path: &Path) -> Result<VtpData> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let file = path.display().to_string();
    let bad = |at: usize, reason: &str| {
        let line = text[..at.min(text.len())].matches('\n').count() + 1;
        Error::Parse { file: file.clone(), line, column: 1, reason: reason.to_string() }
    };
    let piece = text.find("<Piece ").ok_or_else(|| bad(0, "no <Piece>"))?;
    let tag_end = piece + text[piece..].find('>').ok_or_else(|| bad(piece, "unterminated <Piece>"))?;
    let points: usize = attr(&text[piece..tag_end], "NumberOfPoints")
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| bad(piece, "no NumberOfPoints"))?;
    // The binary block header: UInt64 (this library's files) or UInt32 (VTK's older default).
    let root = text.find("<VTKFile").map(|i| &text[i..i + text[i..].find('>').unwrap_or(0)]).unwrap_or("");
    let header = if attr(root, "header_type").as_deref() == Some("UInt32") { 4 } else { 8 };
    let compressed = attr(root, "compressor").is_some();
    if attr(root, "byte_order").as_deref() == Some("BigEndian") {
        return Err(bad(0, "big-endian files are not read"));
    }
    let mut arrays = Vec::new();
    let mut at = 0;
    while let Some(i) = text[at..].find("<DataArray ") {
        let start = at + i;
        let close = start + text[start..].find('>').ok_or_else(|| bad(start, "unterminated <DataArray>"))?;
        let tag = &text[start..close];
        let end = close + text[close..].find("</DataArray>").ok_or_else(|| bad(start, "no </DataArray>"))?;
        let name = attr(tag, "Name").unwrap_or_default();
        let comps: usize = attr(tag, "NumberOfComponents").and_then(|v| v.parse().ok()).unwrap_or(1);
        let ty = attr(tag, "type").unwrap_or_default();
        // The values end at the first nested tag (VTK adds <InformationKey> elements after them).
        let body = &text[close + 1..end];
        let body = &body[..body.find('<').unwrap_or(body.len())];
        let values: Vec<f64> = match attr(tag, "format").as_deref() {
            // ASCII arrays (VTK writers in ascii mode, hand-made files).
            Some("ascii") => body
                .split_whitespace()
                .map(|t| t.parse::<f64>().map_err(|_| bad(start, &format!("`{t}` is not a number"))))
                .collect::<Result<_>>()?,
            Some("binary") => {
                if compressed {
                    return Err(bad(start, "compressed arrays are not read (write without a compressor)"));
                }
                let bytes = B64.decode(body.trim()).map_err(|e| bad(start, &format!("bad base64: {e}")))?;
                if bytes.len() < header {
                    return Err(bad(start, "array shorter than its header"));
                }
                let len = if header == 8 {
                    u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize
                } else {
                    u32::from_le_bytes(bytes[..4].try_into().expect("4 bytes")) as usize
                };
                let width = match ty.as_str() {
                    "Float32" | "Int32" | "UInt32" => 4,
                    _ => 8,
                };
                if len != bytes.len() - header || !len.is_multiple_of(width) {
                    return Err(bad(start, "array length does not match its header"));
                }
                bytes[header..]
                    .chunks_exact(width)
                    .map(|c| match (ty.as_str(), width) {
                        ("Int64", _) => i64::from_le_bytes(c.try_into().expect("8 bytes")) as f64,
                        ("UInt64", _) => u64::from_le_bytes(c.try_into().expect("8 bytes")) as f64,
                        ("Float32", _) => f32::from_le_bytes(c.try_into().expect("4 bytes")) as f64,
                        ("Int32", _) => i32::from_le_bytes(c.try_into().expect("4 bytes")) as f64,
                        ("UInt32", _) => u32::from_le_bytes(c.try_into().expect("4 bytes")) as f64,
                        _ => f64::from_le_bytes(c.try_into().expect("8 bytes")),
                    })
                    .collect()
            }
            _ => return Err(bad(start, "only inline ascii and binary arrays are read (not appended data)")),
        };
        arrays.push((name, comps, values));
        at = end;
    }
    Ok(VtpData { points, arrays })
}

/// Reads back a `.vtp` file written by [`write_vtp`]: the number of points and the names of the
/// point arrays (the topology and `Points` excluded) with their component counts.
pub fn read_vtp_summary(path: &Path) -> Result<(usize, Vec<(String, usize)>)> {
    let d = read_vtp(path)?;
    let arrays = d
        .arrays
        .into_iter()
        .filter(|a| !matches!(a.0.as_str(), "Points" | "connectivity" | "offsets"))
        .map(|a| (a.0, a.1))
        .collect();
    Ok((d.points, arrays))
}

/// The text of a ParaView parallel PolyData file (`.pvtp`) over `pieces` (file names, relative
/// to the `.pvtp`'s folder, one per rank, each written by [`write_vtp`] of that rank's owned
/// particles): the point arrays of [`vtp_string`] for a set with the fields `fields` and, with
/// `neighbors`, the support sizes.
pub fn pvtp_string(pieces: &[String], fields: &[String], neighbors: bool) -> String {
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"PPolyData\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n  <PPolyData GhostLevel=\"0\">\n    <PPointData>\n",
    );
    for f in fields {
        let _ = writeln!(s, "      <PDataArray type=\"Float64\" Name=\"{}\" NumberOfComponents=\"1\"/>", xml_attr(f));
    }
    s += "      <PDataArray type=\"Float64\" Name=\"smoothing_tensor\" NumberOfComponents=\"9\"/>\n";
    s += "      <PDataArray type=\"Float64\" Name=\"metric\" NumberOfComponents=\"9\"/>\n";
    if neighbors {
        s += "      <PDataArray type=\"Int64\" Name=\"neighbors\" NumberOfComponents=\"1\"/>\n";
    }
    s += "    </PPointData>\n    <PPoints>\n      <PDataArray type=\"Float64\" Name=\"Points\" NumberOfComponents=\"3\"/>\n    </PPoints>\n";
    for p in pieces {
        let _ = writeln!(s, "    <Piece Source=\"{}\"/>", xml_attr(p));
    }
    s += "  </PPolyData>\n</VTKFile>\n";
    s
}

/// Reads a `.pvtp` file: its pieces ([`read_vtp`] each, resolved against the `.pvtp`'s folder),
/// concatenated in piece order (point counts added, every array joined; topology arrays are
/// renumbered as one piece's would be).
pub fn read_pvtp(path: &Path) -> Result<VtpData> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let base = path.parent().unwrap_or(Path::new(""));
    let mut all = VtpData { points: 0, arrays: Vec::new() };
    let mut pieces = 0;
    for (i, line) in text.lines().enumerate().filter(|(_, l)| l.contains("<Piece")) {
        let src = attr(line, "Source").ok_or_else(|| Error::Parse {
            file: path.display().to_string(),
            line: i + 1,
            column: 1,
            reason: "a <Piece> without Source".into(),
        })?;
        let d = read_vtp(&base.join(&src))?;
        if pieces == 0 {
            all.arrays = d.arrays.iter().map(|a| (a.0.clone(), a.1, Vec::new())).collect();
        }
        let names_match = d.arrays.len() == all.arrays.len()
            && d.arrays.iter().zip(&all.arrays).all(|(a, b)| a.0 == b.0 && a.1 == b.1);
        if !names_match {
            return Err(Error::Parse {
                file: path.display().to_string(),
                line: i + 1,
                column: 1,
                reason: format!("piece {src} has other arrays than the first piece"),
            });
        }
        for (a, b) in all.arrays.iter_mut().zip(d.arrays) {
            match a.0.as_str() {
                "connectivity" => a.2.extend(b.2.iter().map(|v| v + all.points as f64)),
                "offsets" => {
                    let last = a.2.last().copied().unwrap_or(0.0);
                    a.2.extend(b.2.iter().map(|v| v + last));
                }
                _ => a.2.extend(b.2),
            }
        }
        all.points += d.points;
        pieces += 1;
    }
    if pieces == 0 {
        return Err(Error::Parse { file: path.display().to_string(), line: 1, column: 1, reason: "no <Piece>".into() });
    }
    Ok(all)
}

/// Writes a ParaView collection (`.pvd`) of a time series: one `DataSet` entry per `(t, file)`,
/// with the file named relative to the collection's folder when it lies inside it.
pub fn write_pvd(path: &Path, series: &[(f64, PathBuf)]) -> Result<()> {
    let base = path.parent().unwrap_or(Path::new(""));
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n",
    );
    for (t, f) in series {
        if !t.is_finite() {
            return Err(Error::NonFinite { what: "time of a .pvd entry".into(), index: 0, value: *t });
        }
        let rel = f.strip_prefix(base).unwrap_or(f);
        let name = xml_attr(&rel.display().to_string());
        let _ = writeln!(s, "    <DataSet timestep=\"{t:.9e}\" group=\"\" part=\"0\" file=\"{name}\"/>");
    }
    s += "  </Collection>\n</VTKFile>\n";
    std::fs::write(path, s).map_err(|e| Error::Io(format!("cannot write {}: {e}", path.display())))
}

/// Reads a `.pvd` collection written by [`write_pvd`]: `(timestep, file)` per entry, files
/// resolved against the collection's folder.
pub fn read_pvd(path: &Path) -> Result<Vec<(f64, PathBuf)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io(format!("cannot read {}: {e}", path.display())))?;
    let base = path.parent().unwrap_or(Path::new(""));
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| l.contains("<DataSet")) {
        let bad = || Error::Parse {
            file: path.display().to_string(),
            line: i + 1,
            column: 1,
            reason: "bad DataSet entry".into(),
        };
        let t: f64 = attr(line, "timestep").and_then(|v| v.parse().ok()).ok_or_else(bad)?;
        let f = attr(line, "file").ok_or_else(bad)?;
        out.push((t, base.join(f)));
    }
    Ok(out)
}
