"""The Python binding against the mathematics (exactness on polynomials, convergence under
refinement), against the Rust command line on the same points, and on bad input."""

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import aniso_particles as ap


def rng(seed):
    return np.random.default_rng(seed)


def random_tensors(n, d, h, cap, seed):
    """Random rotations with axis lengths in [h/cap, h] (row-major T, columns the semi-axes)."""
    g = rng(seed)
    q, _ = np.linalg.qr(g.normal(size=(n, d, d)))
    lengths = h * np.exp(g.uniform(-np.log(cap), 0.0, size=(n, d)))
    return q * lengths[:, None, :]


def jittered(n_axis, d, seed):
    """A jittered grid on [0, 1]^d, randomly permuted (corners included, not aligned to anything)."""
    h = 1.0 / n_axis
    axes = [(np.arange(n_axis) + 0.5) * h] * d
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
    x += rng(seed).uniform(-0.3 * h, 0.3 * h, size=x.shape)
    return x[rng(seed + 1).permutation(len(x))], h


# --- exactness: an order-r operator of degree k reproduces polynomials of degree k + r - 1 -----


def test_dx_and_laplacian_exact_on_polynomials_random_points():
    x = rng(1).random((1500, 2))
    quad = 1 + 2 * x[:, 0] - x[:, 1] + 3 * x[:, 0] ** 2 - x[:, 0] * x[:, 1] + 0.5 * x[:, 1] ** 2
    d = ap.derive(x, quad, "dx")
    assert np.abs(d["dx"] - (2 + 6 * x[:, 0] - x[:, 1])).max() < 1e-9
    cubic = x[:, 0] ** 3 - 2 * x[:, 0] * x[:, 1] ** 2 + x[:, 1] ** 2
    d = ap.derive(x, cubic, ["lap"])
    assert np.abs(d["lap"] - (6 * x[:, 0] - 4 * x[:, 0] + 2)).max() < 1e-7


def test_anisotropic_3d_exact_on_polynomials():
    x, h = jittered(9, 3, 3)
    t = random_tensors(len(x), 3, 1.5 * h, 1.5, 4)
    u = x[:, 0] * x[:, 1] + x[:, 2] ** 2 - x[:, 0] ** 2
    d = ap.derive(x, u, "dx,lap", tensors=t)
    assert np.abs(d["dx"] - (x[:, 1] - 2 * x[:, 0])).max() < 1e-8
    assert np.abs(d["lap"] - 0.0).max() < 1e-6
    # The same ellipses given as the mesh world's metric M = T⁻ᵀT⁻¹.
    m = ap.metric_of(t)
    dm = ap.derive(x, u, "dx,lap", metric=m)
    for k in d:
        assert np.abs(d[k] - dm[k]).max() < 1e-9


def test_order_two_converges_on_random_points():
    """Max error of dx and of the Laplacian of a smooth field on uniform random points: 16× the
    points is h/4, so an order-2 error falls by about 16; at least 8 (slope ≥ 1.5) is asked."""
    errs = {"dx": [], "lap": []}
    for n in (1000, 16000):
        x = rng(n).uniform(0.2, 0.8, size=(n, 2))
        u = np.sin(3 * x[:, 0]) * np.cos(2 * x[:, 1])
        d = ap.derive(x, u, "dx,lap")
        # The interior (the boundary rate is lower: one-sided supports).
        inner = np.all((x > 0.3) & (x < 0.7), axis=1)
        errs["dx"].append(np.abs(d["dx"] - 3 * np.cos(3 * x[:, 0]) * np.cos(2 * x[:, 1]))[inner].max())
        errs["lap"].append(np.abs(d["lap"] + 13 * u)[inner].max())
    for k, (coarse, fine) in errs.items():
        assert coarse / fine > 8.0, f"{k}: {coarse:.3e} -> {fine:.3e}"


# --- stencils as sparse matrices ------------------------------------------------------------------


def test_csr_matrices_reproduce_derive():
    x, _ = jittered(30, 2, 5)
    u = np.exp(-((x - 0.5) ** 2).sum(1) * 8)
    d = ap.derive(x, u, "grad,lap,d[2,1]")
    mats = ap.stencils(x, "grad,lap,d[2,1]")
    assert set(mats) == set(d) == {"dx", "dy", "lap", "d_2_1"}
    for k, a in mats.items():
        assert isinstance(a, sp.csr_matrix) and a.shape == (len(x), len(x))
        scale = np.abs(d[k]).max()
        assert np.abs(a @ u - d[k]).max() <= 1e-12 * scale
    # Difference form: every row sums to zero (constants have zero derivative).
    assert np.abs(mats["lap"] @ np.ones(len(x))).max() < 1e-8 * np.abs(mats["lap"].data).max()


def cli():
    exe = os.environ.get("ANISO_PARTICLES_CLI")
    if exe:
        return exe
    here = Path(__file__).resolve().parents[2] / "target" / "release" / "aniso-particles"
    return str(here) if here.exists() else shutil.which("aniso-particles")


def test_same_numbers_as_the_command_line(tmp_path):
    exe = cli()
    if exe is None:
        pytest.skip("the aniso-particles binary is not built (cargo build --release -p aniso-particles-cli)")
    x = rng(7).random((800, 2))
    u = np.sin(4 * x[:, 0] + x[:, 1])
    pts = tmp_path / "p.csv"
    np.savetxt(pts, np.column_stack([x, u]), delimiter=",", header="x,y,u", comments="", fmt="%.17g")
    out = tmp_path / "o.csv"
    subprocess.run([exe, "derive", "--points", str(pts), "--field", "u", "--op", "dx,lap", "--out", str(out)], check=True)
    ref = np.genfromtxt(out, delimiter=",", names=True)
    d = ap.derive(x, u, "dx,lap")
    for k in ("dx", "lap"):
        assert np.abs(d[k] - ref[k]).max() <= 1e-12 * np.abs(ref[k]).max()


# --- self-organization ----------------------------------------------------------------------------


def ridge(x):
    return np.tanh((x[:, 0] - 0.5 + 0.2 * (x[:, 1] - 0.5)) / 0.05)


def test_organize_a_small_ridge():
    x, _ = jittered(30, 2, 9)
    r = ap.organize(x, ridge(x), dmax=0.08, dmin=0.005, monitor="aniso", seed=3)
    p, t, rep = r["positions"], r["tensors"], r["report"]
    n = len(p)
    assert rep["n"] == n and p.shape == (n, 2) and t.shape == (n, 2, 2) and r["fields"]["u"].shape == (n,)
    assert np.all(p >= 0) and np.all(p <= 1)
    # Particles gather at the ridge: the band |u| < 0.9 is 7 % of the area; more of the particles.
    band = np.abs(ridge(p)) < 0.9
    assert band.mean() > 0.2, band.mean()
    # And their ellipses lie along it: the long semi-axis (T's leading left singular vector) is
    # across the ridge normal (1, 0.2)/|·|, the short one along it.
    uu, s, _ = np.linalg.svd(t[band])
    normal = np.array([1.0, 0.2]) / np.hypot(1.0, 0.2)
    assert np.median(s[:, 0] / s[:, 1]) > 2.0
    assert np.median(np.abs(uu[:, :, 0] @ normal)) < 0.2
    # Deterministic for a seed.
    r2 = ap.organize(x, ridge(x), dmax=0.08, dmin=0.005, monitor="aniso", seed=3)
    assert np.array_equal(r2["positions"], p)


def test_organize_to_a_tolerance_reports_rounds():
    x, _ = jittered(30, 2, 11)
    r = ap.organize(x, ridge(x), dmax=0.1, dmin=0.002, tolerance=0.05, minimizer="lbfgs")
    tol = r["report"]["tolerance"]
    assert tol["tolerance"] == 0.05 and len(tol["rounds"]) >= 1
    # The result is the last round, or the one before when the last stagnated (more particles,
    # no smaller estimate).
    chosen = tol["chosen"]
    assert chosen in (len(tol["rounds"]) - 1, len(tol["rounds"]) - 2)
    assert tol["rounds"][chosen]["n"] == r["report"]["n"]
    assert tol["estimate_max"] == tol["rounds"][chosen]["estimate_max"]
    assert tol["met"] == (tol["estimate_max"] <= 0.05)


# --- bad input ------------------------------------------------------------------------------------


def test_bad_input_raises_and_names_the_particle():
    x = rng(2).random((300, 2))
    u = x[:, 0]
    bad = x.copy()
    bad[17, 1] = np.nan
    with pytest.raises(ap.AnisoError) as e:
        ap.derive(bad, u, "dx")
    assert e.value.particle == 17 and "17" in str(e.value)
    dup = x.copy()
    dup[40] = dup[3]
    with pytest.raises(ap.AnisoError) as e:
        ap.derive(dup, u, "dx")
    assert e.value.particle in (3, 40)
    with pytest.raises(ap.AnisoError, match="length"):
        ap.derive(x, u[:-1], "dx")
    with pytest.raises(ap.AnisoError, match="unknown operator"):
        ap.derive(x, u, "dq")
    with pytest.raises(ap.AnisoError, match="n × 2 or n × 3"):
        ap.derive(np.zeros((10, 4)), np.zeros(10), "dx")
    t = np.tile(np.eye(2), (300, 1, 1))
    t[5] = 0.0
    with pytest.raises(ap.AnisoError) as e:
        ap.derive(x, u, "dx", tensors=t)
    assert e.value.particle == 5
    with pytest.raises(ap.AnisoError, match="shape"):
        ap.derive(x, u, "dx", tensors=t[:10])
    with pytest.raises(ap.AnisoError, match="monitor"):
        ap.organize(x, u, dmax=0.1, monitor="nope")
    with pytest.raises(ap.AnisoError, match="box"):
        ap.organize(x, u, dmax=0.1, periodic=True)
    # The inputs are untouched (read in place, never written).
    assert np.isnan(bad[17, 1]) and np.array_equal(x, rng(2).random((300, 2)))


def test_non_contiguous_and_other_dtypes_are_converted():
    x = rng(3).random((400, 2))
    u = x[:, 0] ** 2
    ref = ap.derive(x, u, "dx")["dx"]
    fortran = np.asfortranarray(x)
    as32 = x.astype(np.float32)
    assert np.array_equal(ap.derive(fortran, u, "dx")["dx"], ref)
    u32 = as32[:, 0].astype(np.float64) ** 2
    assert np.abs(ap.derive(as32, u32, "dx")["dx"] - 2 * as32[:, 0]).max() < 1e-8
    wide = np.zeros((len(x), 4))
    wide[:, ::2] = x
    strided = wide[:, ::2]
    assert np.array_equal(ap.derive(strided, u, "dx")["dx"], ref)


# --- metric files ---------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_sol_round_trip(tmp_path, d):
    x, h = jittered(6, d, 13)
    t = random_tensors(len(x), d, h, 20.0, 14)
    m = ap.metric_of(t)
    f = tmp_path / "m.sol"
    ap.write_sol(f, m)
    back = ap.read_sol(f, d)
    sym = 0.5 * (m + np.swapaxes(m, 1, 2))
    assert np.array_equal(back, sym)
    # .sol → particles' tensors → .sol.
    t2 = ap.tensor_of(back)
    assert np.allclose(t2, np.swapaxes(t2, 1, 2), rtol=0, atol=1e-14 * np.abs(t2).max())
    m2 = ap.metric_of(t2)
    assert (np.abs(m2 - back).max(axis=(1, 2)) / np.abs(back).max(axis=(1, 2))).max() < 1e-12
    ap.write_sol(tmp_path / "m2.sol", m2)
    again = ap.read_sol(tmp_path / "m2.sol", d)
    assert (np.abs(again - m).max(axis=(1, 2)) / np.abs(m).max(axis=(1, 2))).max() < 1e-12
    # With the vertices beside it: interpolated onto other points, exact on the vertices.
    ap.write_mesh_vertices(tmp_path / "m.mesh", x)
    assert np.array_equal(ap.read_mesh_vertices(tmp_path / "m.mesh", d), x)
    on = ap.metric_for(tmp_path / "m.sol", x)
    assert (np.abs(on - sym).max(axis=(1, 2)) / np.abs(sym).max(axis=(1, 2))).max() < 1e-12
    y = rng(15).uniform(0.2, 0.8, size=(50, d))
    between = ap.metric_for(tmp_path / "m.sol", y)
    assert np.all(np.linalg.eigvalsh(between) > 0)
    # derive reads the file directly.
    u = x[:, 0] * x[:, -1]
    a = ap.derive(x, u, "dx", metric=str(tmp_path / "m.sol"))["dx"]
    b = ap.derive(x, u, "dx", tensors=t)["dx"]
    assert np.abs(a - b).max() < 1e-8


def test_vtk_tensors_read_back_by_vtk(tmp_path):
    vtk = pytest.importorskip("vtk", reason="pip install vtk to check the files with VTK itself")
    from vtk.util.numpy_support import vtk_to_numpy

    x, h = jittered(7, 3, 17)
    t = random_tensors(len(x), 3, h, 5.0, 18)
    f = tmp_path / "p.vtp"
    ap.write_vtp(f, x, t)
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(f))
    reader.Update()
    poly = reader.GetOutput()
    assert poly.GetNumberOfPoints() == len(x)
    assert np.array_equal(vtk_to_numpy(poly.GetPoints().GetData()), x)
    st = vtk_to_numpy(poly.GetPointData().GetArray("smoothing_tensor")).reshape(-1, 3, 3)
    mt = vtk_to_numpy(poly.GetPointData().GetArray("metric")).reshape(-1, 3, 3)
    assert np.abs(st - t).max() <= 1e-12 * np.abs(t).max()
    m = ap.metric_of(t)
    assert (np.abs(mt - m).max(axis=(1, 2)) / np.abs(m).max(axis=(1, 2))).max() < 1e-12
    # And back as a metric field onto the same particles.
    back = ap.metric_for(f, x)
    assert (np.abs(back - m).max(axis=(1, 2)) / np.abs(m).max(axis=(1, 2))).max() < 1e-12


@pytest.mark.parametrize("mode", ["ascii", "binary"])
def test_metric_written_by_vtk_reads_onto_particles(tmp_path, mode):
    """A metric field made by VTK itself (6 components, XX YY ZZ XY YZ XZ), ascii and
    uncompressed binary with VTK's own block headers, interpolated onto particles."""
    vtk = pytest.importorskip("vtk", reason="pip install vtk to check the files with VTK itself")
    from vtk.util.numpy_support import numpy_to_vtk

    x, h = jittered(5, 3, 19)
    m = ap.metric_of(random_tensors(len(x), 3, h, 4.0, 20))
    six = np.column_stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], m[:, 0, 1], m[:, 1, 2], m[:, 0, 2]])
    poly = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(x, deep=True))
    poly.SetPoints(pts)
    arr = numpy_to_vtk(six, deep=True)
    arr.SetName("metric")
    poly.GetPointData().AddArray(arr)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "m.vtp"))
    w.SetInputData(poly)
    if mode == "ascii":
        w.SetDataModeToAscii()
    else:
        w.SetDataModeToBinary()
        w.SetCompressorTypeToNone()
    assert w.Write() == 1
    back = ap.metric_for(tmp_path / "m.vtp", x)
    sym = 0.5 * (m + np.swapaxes(m, 1, 2))
    tol = 1e-12  # VTK writes ascii doubles with 17 digits
    assert (np.abs(back - sym).max(axis=(1, 2)) / np.abs(sym).max(axis=(1, 2))).max() < tol
