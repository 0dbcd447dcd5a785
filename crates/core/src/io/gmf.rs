//! Metric fields as the mesh-adaptation world writes them: the GMF / libMeshb ASCII formats of
//! MMG, refine and Omega_h.
//!
//! - A `.mesh` file's `Vertices` section (`x y (z) ref` per vertex) gives the points.
//! - A `.sol` file's `SolAtVertices` section with a field of type 3 (symmetric tensor) gives a
//!   metric per vertex in lower-triangular order: `m11 m21 m22` in 2D, `m11 m21 m22 m31 m32 m33`
//!   in 3D.
//!
//! The metric is the mesh world's `M = T⁻ᵀ T⁻¹` of a smoothing tensor `T` (METHOD §2): its
//! eigenvectors are the kernel's axes and its eigenvalues `1/h²` for axis lengths `h`
//! ([`Tensor::from_metric`], [`Tensor::metric`]). Only `T Tᵀ` is recoverable from `M`, and it is
//! all that the kernel sees: `|T⁻¹ dx|² = dxᵀ M dx`.
//!
//! A metric given on other points (a background mesh's vertices) is carried to the particles by
//! [`metric_at`]. Binary files (`.meshb`, `.solb`) are not read: they fail with a typed error that
//! says so.

use std::io::Write;
use std::path::Path;

use nalgebra::Const;

use crate::error::{Error, Result};
use crate::metric::{Kernel, Tensor};
use crate::neighbors::{CountRule, NeighborList};
use crate::space::{Matrix, Real, SpaceDim};

/// The whitespace-separated tokens of a GMF ASCII file, `#` comments dropped, each with its line.
struct Tokens<'a> {
    file: String,
    items: Vec<(&'a str, usize)>,
    at: usize,
}

impl<'a> Tokens<'a> {
    fn new(text: &'a str, file: &str) -> Self {
        let mut items = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("");
            items.extend(line.split_whitespace().map(|t| (t, i + 1)));
        }
        Tokens { file: file.to_string(), items, at: 0 }
    }

    fn error(&self, reason: impl Into<String>) -> Error {
        let line = self.items.get(self.at.min(self.items.len().saturating_sub(1))).map_or(1, |t| t.1);
        Error::Parse { file: self.file.clone(), line, column: 1, reason: reason.into() }
    }

    // `what` names the entry in messages; it is built only when one is (not once per number).
    fn next(&mut self, what: &impl Fn() -> String) -> Result<&'a str> {
        let t =
            self.items.get(self.at).map(|t| t.0).ok_or_else(|| self.error(format!("file ends before {}", what())))?;
        self.at += 1;
        Ok(t)
    }

    fn int(&mut self, what: impl Fn() -> String) -> Result<usize> {
        let t = self.next(&what)?;
        t.parse::<usize>().map_err(|_| {
            self.at -= 1;
            self.error(format!("{}: expected a non-negative integer, got `{t}`", what()))
        })
    }

    fn real(&mut self, what: impl Fn() -> String) -> Result<Real> {
        let t = self.next(&what)?;
        // Fortran-style exponents (`1.0D+00`) appear in older files; plain numbers parse as they are.
        let parsed =
            if t.contains(['D', 'd']) { t.replace(['D', 'd'], "e").parse::<Real>() } else { t.parse::<Real>() };
        let v = parsed.map_err(|_| {
            self.at -= 1;
            self.error(format!("{}: expected a number, got `{t}`", what()))
        })?;
        if !v.is_finite() {
            self.at -= 1;
            return Err(self.error(format!("{}: {v} is not finite", what())));
        }
        Ok(v)
    }

    /// Moves past the keyword `key` (case-insensitive); false if the file has none.
    fn seek(&mut self, key: &str) -> bool {
        while let Some(&(t, _)) = self.items.get(self.at) {
            self.at += 1;
            if t.eq_ignore_ascii_case(key) {
                return true;
            }
        }
        false
    }

    /// The `Dimension` of the file, which must be `D`.
    fn dimension<const D: usize>(&mut self) -> Result<()> {
        self.at = 0;
        if !self.seek("Dimension") {
            return Err(self.error("no `Dimension` keyword"));
        }
        let d = self.int(|| "the dimension".into())?;
        if d != D {
            return Err(self.error(format!("the file is {d}D, expected {D}D")));
        }
        Ok(())
    }
}

fn read_text(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io(format!("{}: {e}", path.display())))?;
    String::from_utf8(bytes).map_err(|_| {
        Error::Io(format!("{}: not an ASCII GMF file (binary .meshb/.solb files are not read)", path.display()))
    })
}

/// The entries of a symmetric tensor in the GMF lower-triangular order: `(i, j)` with `j ≤ i`,
/// row by row.
fn lower_order<const D: usize>() -> Vec<(usize, usize)> {
    (0..D).flat_map(|i| (0..=i).map(move |j| (i, j))).collect()
}

/// The vertices of a `.mesh` file (its `Vertices` section; references dropped).
pub fn parse_mesh_vertices<const D: usize>(text: &str, file: &str) -> Result<Vec<[Real; D]>> {
    let mut t = Tokens::new(text, file);
    t.dimension::<D>()?;
    t.at = 0;
    if !t.seek("Vertices") {
        return Err(t.error("no `Vertices` section"));
    }
    let n = t.int(|| "the number of vertices".into())?;
    let mut out = Vec::with_capacity(n.min(1 << 24));
    for v in 0..n {
        let mut x = [0.0; D];
        for (k, xk) in x.iter_mut().enumerate() {
            *xk = t.real(|| format!("coordinate {k} of vertex {}", v + 1))?;
        }
        t.int(|| format!("the reference of vertex {}", v + 1))?;
        out.push(x);
    }
    Ok(out)
}

/// The metric tensors of a `.sol` file: the first symmetric-tensor field (type 3) of its
/// `SolAtVertices` section, each checked symmetric positive definite.
pub fn parse_sol<const D: usize>(text: &str, file: &str) -> Result<Vec<Matrix<D>>>
where
    Const<D>: SpaceDim<D>,
{
    let mut t = Tokens::new(text, file);
    t.dimension::<D>()?;
    t.at = 0;
    if !t.seek("SolAtVertices") {
        return Err(t.error("no `SolAtVertices` section"));
    }
    let n = t.int(|| "the number of vertices".into())?;
    let nfields = t.int(|| "the number of fields".into())?;
    let sizes: Vec<(usize, usize)> = (0..nfields)
        .map(|i| {
            let ty = t.int(|| format!("the type of field {}", i + 1))?;
            let size = match ty {
                1 => 1,
                2 => D,
                3 => D * (D + 1) / 2,
                4 => D * D,
                _ => return Err(t.error(format!("field {}: unknown solution type {ty} (1, 2, 3 or 4)", i + 1))),
            };
            Ok((ty, size))
        })
        .collect::<Result<_>>()?;
    let Some(field) = sizes.iter().position(|s| s.0 == 3) else {
        return Err(t.error("no symmetric-tensor field (type 3) among the solutions at vertices"));
    };
    let offset: usize = sizes[..field].iter().map(|s| s.1).sum();
    let per: usize = sizes.iter().map(|s| s.1).sum();
    let order = lower_order::<D>();
    let mut out = Vec::with_capacity(n.min(1 << 24));
    let mut row = vec![0.0; per];
    for v in 0..n {
        for (c, r) in row.iter_mut().enumerate() {
            *r = t.real(|| format!("entry {} of vertex {}", c + 1, v + 1))?;
        }
        let mut m = Matrix::<D>::zeros();
        for (e, &(i, j)) in order.iter().enumerate() {
            m[(i, j)] = row[offset + e];
            m[(j, i)] = row[offset + e];
        }
        // The metric must be a metric: SPD (a Tensor can be made of it).
        Tensor::<D>::from_metric(m).map_err(|e| e.at_particle(v))?;
        out.push(m);
    }
    Ok(out)
}

/// Reads the vertices of a `.mesh` file.
pub fn read_mesh_vertices<const D: usize>(path: &Path) -> Result<Vec<[Real; D]>> {
    parse_mesh_vertices(&read_text(path)?, &path.display().to_string())
}

/// Reads the metric tensors of a `.sol` file ([`parse_sol`]).
pub fn read_sol<const D: usize>(path: &Path) -> Result<Vec<Matrix<D>>>
where
    Const<D>: SpaceDim<D>,
{
    parse_sol(&read_text(path)?, &path.display().to_string())
}

/// A `.mesh` file of vertices only (reference 0), coordinates in the shortest round-trip form.
pub fn mesh_vertices_string<const D: usize>(points: &[[Real; D]]) -> String {
    let mut s = format!("MeshVersionFormatted 2\n\nDimension {D}\n\nVertices\n{}\n", points.len());
    let mut b = zmij::Buffer::new();
    for p in points {
        for x in p {
            let (head, exponent) = super::shortest(&mut b, *x);
            s.push_str(head);
            s.push_str(exponent);
            s.push(' ');
        }
        s.push_str("0\n");
    }
    s.push_str("\nEnd\n");
    s
}

/// A `.sol` file with one symmetric-tensor field per vertex (lower-triangular order), values in
/// the shortest round-trip form (so a read gives back the same bits).
pub fn sol_string<const D: usize>(metrics: &[Matrix<D>]) -> String {
    let mut s = format!("MeshVersionFormatted 2\n\nDimension {D}\n\nSolAtVertices\n{}\n1 3\n", metrics.len());
    let mut b = zmij::Buffer::new();
    let order = lower_order::<D>();
    for m in metrics {
        for (e, &(i, j)) in order.iter().enumerate() {
            if e > 0 {
                s.push(' ');
            }
            // The symmetric part (a metric built from a tensor is symmetric to rounding).
            let (head, exponent) = super::shortest(&mut b, 0.5 * (m[(i, j)] + m[(j, i)]));
            s.push_str(head);
            s.push_str(exponent);
        }
        s.push('\n');
    }
    s.push_str("\nEnd\n");
    s
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    let io = |e: std::io::Error| Error::Io(format!("{}: {e}", path.display()));
    let mut f = std::fs::File::create(path).map_err(io)?;
    f.write_all(text.as_bytes()).map_err(io)
}

/// Writes the vertices of a `.mesh` file.
pub fn write_mesh_vertices<const D: usize>(path: &Path, points: &[[Real; D]]) -> Result<()> {
    write_text(path, &mesh_vertices_string(points))
}

/// Writes metrics as a `.sol` file.
pub fn write_sol<const D: usize>(path: &Path, metrics: &[Matrix<D>]) -> Result<()> {
    write_text(path, &sol_string(metrics))
}

/// The metric at `targets` of a metric field given at `sources` (a background mesh's vertices):
/// the inverse-distance-weighted mean of the metrics of the `D + 1` nearest sources (the
/// arithmetic mean of SPD matrices is SPD); a target on a source takes that source's metric
/// exactly. Returned as smoothing tensors.
pub fn metric_at<const D: usize>(
    targets: &[[Real; D]],
    sources: &[[Real; D]],
    metrics: &[Matrix<D>],
) -> Result<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    if sources.len() != metrics.len() {
        return Err(Error::LengthMismatch {
            what: "metrics (one per source point)".into(),
            expected: sources.len(),
            found: metrics.len(),
        });
    }
    if sources.is_empty() {
        return Err(Error::param("metric", "the metric field has no points"));
    }
    let k = (D + 1).min(sources.len());
    let unit = vec![crate::metric::Iso::new(1.0)?; targets.len()];
    let near = NeighborList::cross_by_count(targets, &unit, sources, CountRule { k, tie: 0.0 }, None)?;
    (0..targets.len())
        .map(|p| {
            let row = near.list.row(p);
            let mut acc = Matrix::<D>::zeros();
            let mut wsum = 0.0;
            for &q in row {
                let q = q as usize;
                let d2: Real = (0..D).map(|j| (targets[p][j] - sources[q][j]).powi(2)).sum();
                if d2 == 0.0 {
                    return Tensor::from_metric(metrics[q]).map_err(|e| e.at_particle(p));
                }
                let w = 1.0 / d2.sqrt();
                acc += metrics[q] * w;
                wsum += w;
            }
            Tensor::from_metric(acc / wsum).map_err(|e| e.at_particle(p))
        })
        .collect()
}

/// The metrics `M = T⁻ᵀ T⁻¹` of a set's particles, for [`write_sol`].
pub fn metrics_of<const D: usize, M: Kernel<D>>(metrics: &[M]) -> Vec<Matrix<D>>
where
    Const<D>: SpaceDim<D>,
{
    metrics.iter().map(|m| m.metric()).collect()
}

/// The metric tensors of a `.vtp` file's points: its `metric` array (9 components, row by row,
/// or 6 in VTK's symmetric order `XX, YY, ZZ, XY, YZ, XZ`), else the `smoothing_tensor` array
/// this library writes (9 components; `M = T⁻ᵀT⁻¹`). 2D takes the leading 2 × 2 block.
pub fn vtp_metrics<const D: usize>(data: &super::vtk::VtpData, file: &str) -> Result<(Vec<[Real; D]>, Vec<Matrix<D>>)>
where
    Const<D>: SpaceDim<D>,
{
    let bad = |reason: String| Error::Parse { file: file.to_string(), line: 1, column: 1, reason };
    let (c, pts) = data.array("Points").ok_or_else(|| bad("no Points array".into()))?;
    if c != 3 || pts.len() != 3 * data.points {
        return Err(bad(format!("Points has {c} components, expected 3")));
    }
    let points: Vec<[Real; D]> = pts.chunks_exact(3).map(|p| std::array::from_fn(|k| p[k])).collect();
    let full = |v: &[Real]| Matrix::<D>::from_fn(|i, j| v[3 * i + j]);
    let metrics: Vec<Matrix<D>> = match (data.array("metric"), data.array("smoothing_tensor")) {
        (Some((9, v)), _) => v.chunks_exact(9).map(full).collect(),
        (Some((6, v)), _) => v
            .chunks_exact(6)
            .map(|e| {
                // XX, YY, ZZ, XY, YZ, XZ.
                let m3 = [[e[0], e[3], e[5]], [e[3], e[1], e[4]], [e[5], e[4], e[2]]];
                Matrix::<D>::from_fn(|i, j| m3[i][j])
            })
            .collect(),
        (Some((c, _)), _) => return Err(bad(format!("the metric array has {c} components, expected 9 or 6"))),
        (None, Some((9, v))) => v
            .chunks_exact(9)
            .enumerate()
            .map(|(p, t)| {
                let t = full(t);
                Tensor::<D>::from_matrix(t).map(|m| m.metric()).map_err(|e| e.at_particle(p))
            })
            .collect::<Result<_>>()?,
        _ => return Err(bad("no `metric` (9 or 6 components) or `smoothing_tensor` (9) point array".into())),
    };
    if metrics.len() != points.len() {
        return Err(bad(format!("{} metrics for {} points", metrics.len(), points.len())));
    }
    Ok((points, metrics))
}

/// Smoothing tensors for `particles` from a metric file: a `.sol` (with a `.mesh` of the same
/// name beside it, its vertices carry the metric and it is interpolated by [`metric_at`];
/// without one, it must hold one metric per particle, in order) or a `.vtp` (its points carry
/// the metric, interpolated onto the particles; exact where they coincide).
pub fn read_metric_for<const D: usize>(path: &Path, particles: &[[Real; D]]) -> Result<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    let file = path.display().to_string();
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "sol" => {
            let metrics = read_sol::<D>(path)?;
            let mesh = path.with_extension("mesh");
            if mesh.exists() {
                let verts = read_mesh_vertices::<D>(&mesh)?;
                if verts.len() != metrics.len() {
                    return Err(Error::LengthMismatch {
                        what: format!("metrics of {file} (one per vertex of {})", mesh.display()),
                        expected: verts.len(),
                        found: metrics.len(),
                    });
                }
                metric_at(particles, &verts, &metrics)
            } else {
                if metrics.len() != particles.len() {
                    return Err(Error::LengthMismatch {
                        what: format!(
                            "metrics of {file} (one per particle; or put the vertices in {} beside it)",
                            mesh.display()
                        ),
                        expected: particles.len(),
                        found: metrics.len(),
                    });
                }
                metrics
                    .into_iter()
                    .enumerate()
                    .map(|(p, m)| Tensor::from_metric(m).map_err(|e| e.at_particle(p)))
                    .collect()
            }
        }
        "vtp" => {
            let data = super::vtk::read_vtp(path)?;
            let (points, metrics) = vtp_metrics::<D>(&data, &file)?;
            metric_at(particles, &points, &metrics)
        }
        "solb" | "meshb" => Err(Error::Io(format!("{file}: binary GMF files are not read (write it as ASCII .sol)"))),
        _ => Err(Error::param("metric", format!("{file}: expected a .sol or .vtp file"))),
    }
}
