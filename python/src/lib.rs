//! `aniso_particles._native`: the compiled half of the Python package. The typed, documented
//! functions users call live in `aniso_particles/__init__.py`, which hands these functions
//! C-contiguous `float64` arrays (no copy when the caller's arrays already are) and shapes the
//! results (dicts, `scipy.sparse.csr_matrix`).
//!
//! Every function releases the GIL while Rust works (`Python::detach`), reads its inputs in place
//! (values, tensors and metrics are borrowed slices; positions are copied once into the particle
//! set, which owns them), and raises `AnisoError` (a `ValueError`) with the library's message and,
//! where the error names one, the particle index as its `particle` attribute.

use std::path::PathBuf;

use aniso_particles::dcpse::Support;
use aniso_particles::io::gmf;
use aniso_particles::monitor::{ErrorTarget, GradientAligned, HessianMetric, Isotropic, Monitor, Resolution};
use aniso_particles::neighbors::local_spacing;
use aniso_particles::optim::{Backtracking, Bfgs, Lbfgs, Minimizer, NonlinearCg, SteepestDescent, StrongWolfe};
use aniso_particles::organize::{
    OrganizeOptions, Organized, ParticleLimit, SelfOrganizer, ToleranceOptions, organize_to_tolerance,
};
use aniso_particles::prelude::*;
use numpy::{IntoPyArray, PyArray1, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::create_exception;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

create_exception!(
    _native,
    AnisoError,
    pyo3::exceptions::PyValueError,
    "An error of aniso-particles: bad input or a failed computation. `particle` is the index of the particle it names, or None."
);

/// The library's error as `AnisoError`, its particle attached.
fn raise(py: Python<'_>, e: Error) -> PyErr {
    let err = AnisoError::new_err(e.to_string());
    let _ = err.value(py).setattr("particle", e.particle());
    err
}

type Res<T> = std::result::Result<T, Error>;

/// A C-contiguous slice of an array (the wrapper guarantees the layout).
fn slice<'a, T: numpy::Element, Dm: numpy::ndarray::Dimension>(
    a: &'a numpy::PyReadonlyArray<'_, T, Dm>,
    what: &str,
) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| AnisoError::new_err(format!("{what} must be a C-contiguous array")))
}

fn positions<const D: usize>(flat: &[f64]) -> Vec<[f64; D]> {
    flat.chunks_exact(D).map(|c| std::array::from_fn(|k| c[k])).collect()
}

/// Smoothing tensors from `n × D × D` entries (row by row; semi-axes as columns, or symmetric
/// positive definite), or from metrics `M = T⁻ᵀT⁻¹`.
fn parse_tensors<const D: usize>(flat: &[f64], n: usize, metric: bool) -> Res<Vec<Tensor<D>>>
where
    Const<D>: SpaceDim<D>,
{
    if flat.len() != n * D * D {
        return Err(Error::LengthMismatch {
            what: format!("{} entries ({D}×{D} per particle)", if metric { "metric" } else { "tensor" }),
            expected: n * D * D,
            found: flat.len(),
        });
    }
    (0..n)
        .map(|p| {
            let m = Matrix::<D>::from_fn(|i, j| flat[p * D * D + i * D + j]);
            if metric { Tensor::from_metric(m) } else { Tensor::from_entries(m) }.map_err(|e| e.at_particle(p))
        })
        .collect()
}

/// The tensors' or metrics' `n × D × D` entries, row by row.
fn flatten<const D: usize>(m: impl Iterator<Item = Matrix<D>>) -> Vec<f64> {
    m.flat_map(|t| (0..D * D).map(move |k| t[(k / D, k % D)])).collect()
}

/// The method: supports by count (`support` neighbours, default `2m + 4`).
fn method(order: usize, support: Option<usize>) -> Res<DcPse> {
    let mut d = DcPse::new(order)?;
    if let Some(k) = support {
        d.support = Support::neighbors(k);
    }
    Ok(d)
}

/// What a call computes on its particle set, whatever its dimension and kernel.
trait Job {
    type Out;
    fn run<const D: usize, M: Kernel<D>>(
        self,
        d: &DcPse,
        set: &ParticleSet<D, M>,
        ops: &[Derivative<D>],
    ) -> Res<Self::Out>
    where
        Const<D>: SpaceDim<D>;
}

/// The stencils of the operators.
struct Stencils;

impl Job for Stencils {
    type Out = StencilSet;
    fn run<const D: usize, M: Kernel<D>>(
        self,
        d: &DcPse,
        set: &ParticleSet<D, M>,
        ops: &[Derivative<D>],
    ) -> Res<StencilSet>
    where
        Const<D>: SpaceDim<D>,
    {
        d.stencils(set, ops, None)
    }
}

/// The operators' names and their values on a field, from [`DcPse::derivatives`] (built in the
/// search order, only the values put back), not from the stencils applied.
struct Values<'a>(&'a [f64]);

impl Job for Values<'_> {
    type Out = (Vec<String>, Vec<Vec<f64>>);
    fn run<const D: usize, M: Kernel<D>>(
        self,
        d: &DcPse,
        set: &ParticleSet<D, M>,
        ops: &[Derivative<D>],
    ) -> Res<Self::Out>
    where
        Const<D>: SpaceDim<D>,
    {
        let names = ops.iter().map(|o| o.name().to_string()).collect();
        Ok((names, d.derivatives(set, ops, self.0, None)?))
    }
}

/// `job` for `ops` on the points in `D` dimensions, with tensors (or metrics) or circles.
fn build<const D: usize, J: Job>(
    pts: &[f64],
    ops: &str,
    order: usize,
    metrics: Option<(&[f64], bool)>,
    support: Option<usize>,
    job: J,
) -> Res<J::Out>
where
    Const<D>: SpaceDim<D>,
{
    let x = positions::<D>(pts);
    let n = x.len();
    let ops = Derivative::<D>::parse_list(ops)?;
    let d = method(order, support)?;
    match metrics {
        Some((flat, is_metric)) => job.run(&d, &ParticleSet::new(x, parse_tensors::<D>(flat, n, is_metric)?)?, &ops),
        // The count rule needs no size: unit circles give every particle its shape.
        None => job.run(&d, &ParticleSet::new(x, vec![Iso::new(1.0)?; n])?, &ops),
    }
}

/// [`build`] in the points' dimension `d` (2 or 3, as [`dim_of`] checked).
fn build_in<J: Job>(
    d: usize,
    pts: &[f64],
    ops: &str,
    order: usize,
    metrics: Option<(&[f64], bool)>,
    support: Option<usize>,
    job: J,
) -> Res<J::Out> {
    if d == 2 {
        build::<2, J>(pts, ops, order, metrics, support, job)
    } else {
        build::<3, J>(pts, ops, order, metrics, support, job)
    }
}

fn dim_of(points: &PyReadonlyArray2<'_, f64>) -> PyResult<usize> {
    match points.shape()[1] {
        d @ (2 | 3) => Ok(d),
        d => Err(AnisoError::new_err(format!("points must have 2 or 3 columns (2D or 3D), got {d}"))),
    }
}

fn optional<'a>(a: &'a Option<PyReadonlyArray3<'_, f64>>, what: &str) -> PyResult<Option<&'a [f64]>> {
    a.as_ref().map(|t| slice(t, what)).transpose()
}

/// What [`build`] takes from a call: the dimension, the points' entries, and the tensors
/// (`false`) or metrics (`true`) if given.
type Inputs<'a> = (usize, &'a [f64], Option<(&'a [f64], bool)>);

fn inputs<'a>(
    points: &'a PyReadonlyArray2<'_, f64>,
    tensors: &'a Option<PyReadonlyArray3<'_, f64>>,
    metric: &'a Option<PyReadonlyArray3<'_, f64>>,
) -> PyResult<Inputs<'a>> {
    let t = optional(tensors, "tensors")?.map(|t| (t, false)).or(optional(metric, "metric")?.map(|m| (m, true)));
    Ok((dim_of(points)?, slice(points, "points")?, t))
}

/// Names and columns of derived values.
type Columns<'py> = (Vec<String>, Vec<Bound<'py, PyArray1<f64>>>);

/// derive(points, values, ops, order, tensors, metric, support) -> (names, columns)
#[pyfunction]
#[pyo3(signature = (points, values, ops, order, tensors=None, metric=None, support=None))]
#[allow(clippy::too_many_arguments)]
fn derive<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    values: PyReadonlyArray1<'py, f64>,
    ops: &str,
    order: usize,
    tensors: Option<PyReadonlyArray3<'py, f64>>,
    metric: Option<PyReadonlyArray3<'py, f64>>,
    support: Option<usize>,
) -> PyResult<Columns<'py>> {
    let (d, p, t) = inputs(&points, &tensors, &metric)?;
    let u = slice(&values, "values")?;
    let out = py.detach(|| build_in(d, p, ops, order, t, support, Values(u)));
    let (names, cols) = out.map_err(|e| raise(py, e))?;
    Ok((names, cols.into_iter().map(|c| c.into_pyarray(py)).collect()))
}

/// One stencil as CSR arrays.
type Csr<'py> = (String, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f64>>);

/// stencils(points, ops, order, tensors, metric, support) -> [(name, indptr, indices, data)]
#[pyfunction]
#[pyo3(signature = (points, ops, order, tensors=None, metric=None, support=None))]
fn stencils<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    ops: &str,
    order: usize,
    tensors: Option<PyReadonlyArray3<'py, f64>>,
    metric: Option<PyReadonlyArray3<'py, f64>>,
    support: Option<usize>,
) -> PyResult<Vec<Csr<'py>>> {
    let (d, p, t) = inputs(&points, &tensors, &metric)?;
    type Raw = (String, Vec<i64>, Vec<i64>, Vec<f64>);
    let out: Res<Vec<Raw>> = py.detach(|| {
        let st = build_in(d, p, ops, order, t, support, Stencils)?;
        Ok(st
            .stencils
            .iter()
            .map(|s| {
                let c = s.to_csr();
                (
                    s.name().to_string(),
                    c.row_offsets.iter().map(|&v| v as i64).collect(),
                    c.col_indices.iter().map(|&v| v as i64).collect(),
                    c.values,
                )
            })
            .collect())
    });
    let raw = out.map_err(|e| raise(py, e))?;
    Ok(raw.into_iter().map(|(n, a, b, c)| (n, a.into_pyarray(py), b.into_pyarray(py), c.into_pyarray(py))).collect())
}

/// A tolerance run: ε, met, the last estimate, and (N, estimate, constant) per round.
type ToleranceOut = (f64, bool, f64, usize, Vec<(usize, f64, f64)>);

/// What an organization returns: positions, tensors (flat), fields, and the report's entries.
struct OrganizedOut {
    positions: Vec<f64>,
    tensors: Vec<f64>,
    fields: Vec<(String, Vec<f64>)>,
    n: usize,
    termination: String,
    iterations: usize,
    seconds: f64,
    tolerance: Option<ToleranceOut>,
}

/// The organizer's settings from Python.
struct OrganizeSpec<'a> {
    dmax: f64,
    dmin: f64,
    monitor: &'a str,
    minimizer: &'a str,
    tolerance: Option<f64>,
    domain: Option<&'a [f64]>,
    periodic: bool,
    seed: u64,
    max_anisotropy: f64,
    max_particles: Option<usize>,
    max_outer: Option<usize>,
}

fn out_of<const D: usize, M: Kernel<D>>(r: Organized<D, M>) -> Res<OrganizedOut>
where
    Const<D>: SpaceDim<D>,
{
    let fields = r.set.field_names().map(|f| Ok((f.to_string(), r.set.field(f)?.to_vec()))).collect::<Res<Vec<_>>>()?;
    Ok(OrganizedOut {
        positions: r.set.positions().iter().flatten().copied().collect(),
        tensors: flatten::<D>(r.set.metrics().iter().map(|m| m.smoothing_tensor())),
        fields,
        n: r.set.len(),
        termination: format!("{:?}", r.termination),
        iterations: r.history.len(),
        seconds: r.timings.total,
        tolerance: None,
    })
}

fn organize_dim<const D: usize>(pts: &[f64], u: &[f64], spec: &OrganizeSpec<'_>) -> Res<OrganizedOut>
where
    Const<D>: SpaceDim<D>,
{
    let x = positions::<D>(pts);
    let n = x.len();
    if u.len() != n {
        return Err(Error::LengthMismatch { what: "field values (one per point)".into(), expected: n, found: u.len() });
    }
    let (mut lo, mut hi) = ([f64::INFINITY; D], [f64::NEG_INFINITY; D]);
    for p in &x {
        for k in 0..D {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if let Some(b) = spec.domain {
        if b.len() != 2 * D {
            return Err(Error::param("box", format!("needs {} numbers (lo, hi per axis), got {}", 2 * D, b.len())));
        }
        lo = std::array::from_fn(|k| b[2 * k]);
        hi = std::array::from_fn(|k| b[2 * k + 1]);
    } else if spec.periodic {
        return Err(Error::param("box", "a periodic run needs its box (the period is not in the points)"));
    }
    let h = local_spacing(&x)?;
    let metrics = h.into_iter().map(Iso::new).collect::<Res<Vec<_>>>()?;
    let mut start = ParticleSet::new(x, metrics)?;
    start.add_field("u", u.to_vec())?;
    let (umin, umax) = u.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |b, &v| (b.0.min(v), b.1.max(v)));
    let mut res = Resolution::new(spec.dmin, spec.dmax, 2.0)?;
    res.field_scale = if umax > umin { umax - umin } else { 1.0 };
    let mut opts = OrganizeOptions::new(PeriodicBox::new(lo, hi, [spec.periodic; D])?);
    opts.seed = spec.seed;
    if let Some(k) = spec.max_outer {
        opts.max_outer = k;
    }
    opts.max_particles = match spec.max_particles {
        Some(m) => ParticleLimit::Fixed(m),
        None => ParticleLimit::Demand { factor: 4.0, cap: 20_000_000 },
    };
    let cap = spec.max_anisotropy;
    fn run<const D: usize, Mon: Monitor<D>, Min: Minimizer>(
        start: &ParticleSet<D, Iso>,
        mon: Mon,
        min: Min,
        opts: OrganizeOptions<D>,
    ) -> Res<OrganizedOut>
    where
        Const<D>: SpaceDim<D>,
    {
        out_of(SelfOrganizer::new(mon, min, opts).run(start, "u", &mut ())?)
    }
    fn to_tolerance<const D: usize, Min: Minimizer + Clone>(
        start: &ParticleSet<D, Iso>,
        et: ErrorTarget,
        min: Min,
        opts: OrganizeOptions<D>,
    ) -> Res<OrganizedOut>
    where
        Const<D>: SpaceDim<D>,
    {
        let mut tol = ToleranceOptions::new(2)?;
        // A field known only at its points: every round organizes the data again.
        tol.rounds_from_start = true;
        let eps = et.tolerance;
        let tr = organize_to_tolerance(start, "u", et, min, opts, &tol, |_| Ok(()), &mut ())?;
        let est = tr.rounds.get(tr.chosen).map_or(f64::NAN, |r| r.estimate);
        let rounds = tr.rounds.iter().map(|r| (r.n, r.estimate, r.constant)).collect();
        let met = tr.met;
        let mut o = out_of(tr.organized)?;
        o.tolerance = Some((eps, met, est, tr.chosen, rounds));
        Ok(o)
    }
    macro_rules! with_minimizer {
        ($f:ident, $mon:expr) => {
            match spec.minimizer {
                "sd" => $f(&start, $mon, SteepestDescent::new(Backtracking::default()), opts),
                "cg" => $f(&start, $mon, NonlinearCg::new(StrongWolfe::for_cg()), opts),
                "bfgs" => $f(&start, $mon, Bfgs::new(StrongWolfe::default()), opts),
                "lbfgs" => $f(&start, $mon, Lbfgs::new(Backtracking::default()), opts),
                other => Err(Error::param("minimizer", format!("`{other}`: use sd, cg, bfgs or lbfgs"))),
            }
        };
    }
    if let Some(eps) = spec.tolerance {
        if !(eps > 0.0 && eps < 1.0) {
            return Err(Error::param("tolerance", format!("must be in (0, 1), got {eps}")));
        }
        return with_minimizer!(to_tolerance, ErrorTarget::new(res, eps, 2, 1.0, cap)?);
    }
    match spec.monitor {
        "iso" => with_minimizer!(run, Isotropic { resolution: res }),
        "aniso" => with_minimizer!(run, GradientAligned::new(res, cap)?),
        "hessian" => with_minimizer!(run, HessianMetric::new(res, spec.dmax, cap)?),
        other => Err(Error::param("monitor", format!("`{other}`: use iso, aniso or hessian"))),
    }
}

/// organize(points, values, dmax, dmin, monitor, minimizer, tolerance, box, periodic, seed,
/// max_anisotropy, max_particles, max_outer) -> (positions, tensors, fields, report)
#[pyfunction]
#[pyo3(signature = (points, values, dmax, dmin, monitor, minimizer, tolerance, domain, periodic, seed, max_anisotropy, max_particles, max_outer))]
#[allow(clippy::too_many_arguments)]
fn organize<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    values: PyReadonlyArray1<'py, f64>,
    dmax: f64,
    dmin: f64,
    monitor: &str,
    minimizer: &str,
    tolerance: Option<f64>,
    domain: Option<PyReadonlyArray1<'py, f64>>,
    periodic: bool,
    seed: u64,
    max_anisotropy: f64,
    max_particles: Option<usize>,
    max_outer: Option<usize>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = dim_of(&points)?;
    let (p, u) = (slice(&points, "points")?, slice(&values, "values")?);
    let b = domain.as_ref().map(|b| slice(b, "box")).transpose()?;
    let spec = OrganizeSpec {
        dmax,
        dmin,
        monitor,
        minimizer,
        tolerance,
        domain: b,
        periodic,
        seed,
        max_anisotropy,
        max_particles,
        max_outer,
    };
    let out = py.detach(|| if d == 2 { organize_dim::<2>(p, u, &spec) } else { organize_dim::<3>(p, u, &spec) });
    let o = out.map_err(|e| raise(py, e))?;
    let dict = PyDict::new(py);
    dict.set_item("positions", o.positions.into_pyarray(py))?;
    dict.set_item("tensors", o.tensors.into_pyarray(py))?;
    let fields = PyDict::new(py);
    for (name, v) in o.fields {
        fields.set_item(name, v.into_pyarray(py))?;
    }
    dict.set_item("fields", fields)?;
    let report = PyDict::new(py);
    report.set_item("n", o.n)?;
    report.set_item("termination", o.termination)?;
    report.set_item("iterations", o.iterations)?;
    report.set_item("seconds", o.seconds)?;
    if let Some((eps, met, est, chosen, rounds)) = o.tolerance {
        let t = PyDict::new(py);
        t.set_item("tolerance", eps)?;
        t.set_item("met", met)?;
        t.set_item("estimate_max", est)?;
        t.set_item("chosen", chosen)?;
        let list = PyList::empty(py);
        for (n, e, c) in rounds {
            let r = PyDict::new(py);
            r.set_item("n", n)?;
            r.set_item("estimate_max", e)?;
            r.set_item("constant", c)?;
            list.append(r)?;
        }
        t.set_item("rounds", list)?;
        report.set_item("tolerance", t)?;
    }
    dict.set_item("report", report)?;
    Ok(dict)
}

/// read_sol(path, dim) -> flat metrics (n·dim·dim)
#[pyfunction]
fn read_sol<'py>(py: Python<'py>, path: PathBuf, dim: usize) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let out: Res<Vec<f64>> = py.detach(|| match dim {
        2 => Ok(flatten::<2>(gmf::read_sol::<2>(&path)?.into_iter())),
        3 => Ok(flatten::<3>(gmf::read_sol::<3>(&path)?.into_iter())),
        d => Err(Error::param("dim", format!("2 or 3, got {d}"))),
    });
    Ok(out.map_err(|e| raise(py, e))?.into_pyarray(py))
}

/// write_sol(path, metrics) with metrics n × dim × dim
#[pyfunction]
fn write_sol(py: Python<'_>, path: PathBuf, metrics: PyReadonlyArray3<'_, f64>) -> PyResult<()> {
    let dim = metrics.shape()[1];
    let flat = slice(&metrics, "metrics")?;
    let n = metrics.shape()[0];
    let out: Res<()> = py.detach(|| {
        fn go<const D: usize>(path: &std::path::Path, flat: &[f64], n: usize) -> Res<()> {
            let m: Vec<Matrix<D>> = (0..n).map(|p| Matrix::<D>::from_fn(|i, j| flat[p * D * D + i * D + j])).collect();
            gmf::write_sol(path, &m)
        }
        match dim {
            2 => go::<2>(&path, flat, n),
            3 => go::<3>(&path, flat, n),
            d => Err(Error::param("metrics", format!("must be n × 2 × 2 or n × 3 × 3, got n × {d} × {d}"))),
        }
    });
    out.map_err(|e| raise(py, e))
}

/// read_mesh_vertices(path, dim) -> flat vertices
#[pyfunction]
fn read_mesh_vertices<'py>(py: Python<'py>, path: PathBuf, dim: usize) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let out: Res<Vec<f64>> = py.detach(|| match dim {
        2 => Ok(gmf::read_mesh_vertices::<2>(&path)?.into_iter().flatten().collect()),
        3 => Ok(gmf::read_mesh_vertices::<3>(&path)?.into_iter().flatten().collect()),
        d => Err(Error::param("dim", format!("2 or 3, got {d}"))),
    });
    Ok(out.map_err(|e| raise(py, e))?.into_pyarray(py))
}

/// write_mesh_vertices(path, points)
#[pyfunction]
fn write_mesh_vertices(py: Python<'_>, path: PathBuf, points: PyReadonlyArray2<'_, f64>) -> PyResult<()> {
    let d = dim_of(&points)?;
    let p = slice(&points, "points")?;
    let out: Res<()> = py.detach(|| {
        if d == 2 {
            gmf::write_mesh_vertices(&path, &positions::<2>(p))
        } else {
            gmf::write_mesh_vertices(&path, &positions::<3>(p))
        }
    });
    out.map_err(|e| raise(py, e))
}

/// metric_for(path, points) -> flat smoothing tensors of the particles from a .sol or .vtp
#[pyfunction]
fn metric_for<'py>(
    py: Python<'py>,
    path: PathBuf,
    points: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let d = dim_of(&points)?;
    let p = slice(&points, "points")?;
    let out: Res<Vec<f64>> = py.detach(|| {
        if d == 2 {
            let t = gmf::read_metric_for::<2>(&path, &positions::<2>(p))?;
            Ok(flatten::<2>(t.iter().map(|m| m.metric())))
        } else {
            let t = gmf::read_metric_for::<3>(&path, &positions::<3>(p))?;
            Ok(flatten::<3>(t.iter().map(|m| m.metric())))
        }
    });
    Ok(out.map_err(|e| raise(py, e))?.into_pyarray(py))
}

/// write_vtp(path, points, tensors) : particles with their smoothing tensor and metric arrays
#[pyfunction]
fn write_vtp(
    py: Python<'_>,
    path: PathBuf,
    points: PyReadonlyArray2<'_, f64>,
    tensors: PyReadonlyArray3<'_, f64>,
) -> PyResult<()> {
    let d = dim_of(&points)?;
    let (p, t) = (slice(&points, "points")?, slice(&tensors, "tensors")?);
    let n = points.shape()[0];
    let out: Res<()> = py.detach(|| {
        fn go<const D: usize>(path: &std::path::Path, p: &[f64], t: &[f64], n: usize) -> Res<()>
        where
            Const<D>: SpaceDim<D>,
        {
            let set = ParticleSet::new(positions::<D>(p), parse_tensors::<D>(t, n, false)?)?;
            aniso_particles::io::vtk::write_vtp(path, &set, None)
        }
        if d == 2 { go::<2>(&path, p, t, n) } else { go::<3>(&path, p, t, n) }
    });
    out.map_err(|e| raise(py, e))
}

/// The symmetric positive definite smoothing tensor `R L Rᵀ` of a tensor's axes (the same
/// ellipse as `T = R L`, and `M^{-1/2}` of its metric).
fn symmetric_root<const D: usize>(t: &Tensor<D>) -> Matrix<D>
where
    Const<D>: SpaceDim<D>,
{
    let (lengths, dirs) = t.axes();
    (0..D).fold(Matrix::<D>::zeros(), |a, j| a + dirs[j] * dirs[j].transpose() * lengths[j])
}

/// convert_tensors(tensors, from_metric) : M = T⁻ᵀT⁻¹ per particle, or back (the SPD T of M)
#[pyfunction]
fn convert_tensors<'py>(
    py: Python<'py>,
    tensors: PyReadonlyArray3<'py, f64>,
    from_metric: bool,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let d = tensors.shape()[1];
    let n = tensors.shape()[0];
    let flat = slice(&tensors, "tensors")?;
    let out: Res<Vec<f64>> = py.detach(|| match (d, from_metric) {
        (2, false) => Ok(flatten::<2>(parse_tensors::<2>(flat, n, false)?.iter().map(|t| t.metric()))),
        (3, false) => Ok(flatten::<3>(parse_tensors::<3>(flat, n, false)?.iter().map(|t| t.metric()))),
        (2, true) => Ok(flatten::<2>(parse_tensors::<2>(flat, n, true)?.iter().map(symmetric_root))),
        (3, true) => Ok(flatten::<3>(parse_tensors::<3>(flat, n, true)?.iter().map(symmetric_root))),
        _ => Err(Error::param("tensors", format!("must be n × 2 × 2 or n × 3 × 3, got n × {d} × {d}"))),
    });
    Ok(out.map_err(|e| raise(py, e))?.into_pyarray(py))
}

/// The compiled module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("AnisoError", m.py().get_type::<AnisoError>())?;
    m.add_function(wrap_pyfunction!(derive, m)?)?;
    m.add_function(wrap_pyfunction!(stencils, m)?)?;
    m.add_function(wrap_pyfunction!(organize, m)?)?;
    m.add_function(wrap_pyfunction!(read_sol, m)?)?;
    m.add_function(wrap_pyfunction!(write_sol, m)?)?;
    m.add_function(wrap_pyfunction!(read_mesh_vertices, m)?)?;
    m.add_function(wrap_pyfunction!(write_mesh_vertices, m)?)?;
    m.add_function(wrap_pyfunction!(metric_for, m)?)?;
    m.add_function(wrap_pyfunction!(write_vtp, m)?)?;
    m.add_function(wrap_pyfunction!(convert_tensors, m)?)?;
    Ok(())
}
