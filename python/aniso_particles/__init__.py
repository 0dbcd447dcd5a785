"""aniso-particles from Python: DC-PSE derivatives on scattered points (isotropic or with
ellipsoidal, tensor-metric kernels), their stencils as sparse matrices, self-organizing adaptive
particles, and metric fields as the mesh world writes them (GMF ``.sol``/``.mesh``, VTK).

numpy in, numpy out::

    import numpy as np, aniso_particles as ap
    x = np.random.default_rng(0).random((2000, 2))
    u = np.sin(3 * x[:, 0]) * np.cos(2 * x[:, 1])
    d = ap.derive(x, u, "dx,lap")            # {"dx": array, "lap": array}
    A = ap.stencils(x, "lap")["lap"]          # scipy.sparse.csr_matrix, A @ u == d["lap"]

Arrays are read in place when they are C-contiguous ``float64`` (else converted once); the GIL is
released while Rust works; bad input raises :class:`AnisoError` (a ``ValueError``) whose
``particle`` attribute names the particle, where the error has one.
"""

from __future__ import annotations

import os
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import AnisoError

__all__ = [
    "AnisoError",
    "derive",
    "stencils",
    "organize",
    "read_sol",
    "write_sol",
    "read_mesh_vertices",
    "write_mesh_vertices",
    "metric_for",
    "write_vtp",
    "metric_of",
    "tensor_of",
]

PathLike = Union[str, "os.PathLike[str]"]


def _f64(a, what: str, ndim: int) -> np.ndarray:
    """A C-contiguous float64 view of ``a`` (a copy only when its dtype or layout differ)."""
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.ndim != ndim:
        raise AnisoError(f"{what} must be a {ndim}-dimensional array, got shape {arr.shape}")
    return arr


def _points(points) -> np.ndarray:
    p = _f64(points, "points", 2)
    if p.shape[1] not in (2, 3):
        raise AnisoError(f"points must be n × 2 or n × 3, got shape {p.shape}")
    return p


def _tensors(t, n: int, d: int, what: str) -> Optional[np.ndarray]:
    if t is None:
        return None
    arr = _f64(t, what, 3)
    if arr.shape != (n, d, d):
        raise AnisoError(f"{what} must have shape ({n}, {d}, {d}) for {n} points in {d}D, got {arr.shape}")
    return arr


def _ops(ops: Union[str, Sequence[str]]) -> str:
    return ops if isinstance(ops, str) else ",".join(ops)


def _metric_args(points: np.ndarray, tensors, metric):
    n, d = points.shape
    if tensors is not None and metric is not None:
        raise AnisoError("give tensors or metric, not both")
    if isinstance(metric, (str, os.PathLike)):
        metric = metric_for(metric, points)
    return _tensors(tensors, n, d, "tensors"), _tensors(metric, n, d, "metric")


def derive(
    points,
    values,
    ops: Union[str, Sequence[str]],
    order: int = 2,
    tensors=None,
    support: Optional[int] = None,
    metric=None,
) -> Dict[str, np.ndarray]:
    """DC-PSE derivatives of ``values`` sampled at ``points``.

    ``points``: (n, 2) or (n, 3). ``values``: (n,). ``ops``: ``"dx,dy,lap"`` or a list; any of
    ``dx dy dz dxx dyy dzz dxy dxz dyz lap grad hess`` or a multi-index ``d[2,1]`` (key
    ``d_2_1``). ``order``: the order of accuracy r. ``tensors``: (n, d, d) smoothing tensors T
    (columns the kernel's semi-axes), or ``metric``: (n, d, d) metrics M = T⁻ᵀT⁻¹ or the path of a
    ``.sol``/``.vtp`` metric file. ``support``: neighbours per stencil (default 2m + 4 for a basis
    of m monomials, measured in each particle's metric). Returns ``{name: (n,) array}``.

    Operators asked for together share one support per particle, sized for the largest basis
    among them: ``dx`` asked with ``lap`` uses more neighbours than ``dx`` alone, and the two
    results differ within the method's error. :func:`stencils` with the same ``ops`` gives the
    same numbers as a matrix.
    """
    p = _points(points)
    u = _f64(values, "values", 1)
    t, m = _metric_args(p, tensors, metric)
    names, cols = _native.derive(p, u, _ops(ops), int(order), t, m, support)
    return dict(zip(names, cols))


def stencils(
    points,
    ops: Union[str, Sequence[str]],
    order: int = 2,
    tensors=None,
    support: Optional[int] = None,
    metric=None,
) -> Dict[str, "scipy.sparse.csr_matrix"]:  # noqa: F821
    """The DC-PSE stencils as ``scipy.sparse.csr_matrix`` (n × n): ``A @ u`` is the derivative
    of ``u`` (the same numbers :func:`derive` returns), for implicit solves. Arguments as
    :func:`derive`."""
    import scipy.sparse as sp

    p = _points(points)
    t, m = _metric_args(p, tensors, metric)
    n = p.shape[0]
    out = {}
    for name, indptr, indices, data in _native.stencils(p, _ops(ops), int(order), t, m, support):
        out[name] = sp.csr_matrix((data, indices, indptr), shape=(n, n))
    return out


def organize(
    points,
    field,
    dmax: float,
    dmin: float = 1e-3,
    monitor: str = "aniso",
    minimizer: str = "lbfgs",
    tolerance: Optional[float] = None,
    box: Optional[Sequence[float]] = None,
    periodic: bool = False,
    seed: int = 1,
    max_anisotropy: float = 5.0,
    max_particles: Optional[int] = None,
    max_outer: Optional[int] = None,
) -> dict:
    """Self-organized particles for a field given at ``points`` (METHOD Algorithm 1).

    ``monitor``: ``"iso"``, ``"aniso"`` (gradient-aligned) or ``"hessian"``; ``minimizer``:
    ``"sd"``, ``"cg"``, ``"bfgs"`` or ``"lbfgs"``; ``tolerance``: ask for an accuracy instead (the
    relative max error of the order-2 gradient; rounds of organize → estimate → re-target, Dmin and
    Dmax stay bounds). ``box``: ``[lo0, hi0, lo1, hi1, ...]`` (default: the points' bounding box;
    needed when ``periodic``). Returns ``{"positions": (N, d), "tensors": (N, d, d), "fields":
    {"u": (N,)}, "report": {...}}``; with ``tolerance`` the report's ``"tolerance"`` lists the
    ``"rounds"`` and names the one returned (``"chosen"``: the last, or the one before when the last
    stagnated, more particles for no smaller estimate).
    """
    p = _points(points)
    u = _f64(field, "field", 1)
    b = None if box is None else _f64(box, "box", 1)
    r = _native.organize(
        p,
        u,
        float(dmax),
        float(dmin),
        monitor,
        minimizer,
        None if tolerance is None else float(tolerance),
        b,
        bool(periodic),
        int(seed),
        float(max_anisotropy),
        max_particles,
        max_outer,
    )
    d = p.shape[1]
    r["positions"] = r["positions"].reshape(-1, d)
    r["tensors"] = r["tensors"].reshape(-1, d, d)
    return r


def read_sol(path: PathLike, dim: int) -> np.ndarray:
    """The metric tensors (n, dim, dim) of a GMF ``.sol`` file (its first symmetric-tensor field
    of ``SolAtVertices``; lower-triangular order on disk)."""
    return _native.read_sol(os.fspath(path), int(dim)).reshape(-1, dim, dim)


def write_sol(path: PathLike, metrics) -> None:
    """Writes metrics (n, d, d) as a GMF ``.sol`` file (shortest round-trip decimals)."""
    m = _f64(metrics, "metrics", 3)
    _native.write_sol(os.fspath(path), m)


def read_mesh_vertices(path: PathLike, dim: int) -> np.ndarray:
    """The vertices (n, dim) of a GMF ``.mesh`` file."""
    return _native.read_mesh_vertices(os.fspath(path), int(dim)).reshape(-1, dim)


def write_mesh_vertices(path: PathLike, points) -> None:
    """Writes points (n, d) as the ``Vertices`` of a GMF ``.mesh`` file."""
    _native.write_mesh_vertices(os.fspath(path), _points(points))


def metric_for(path: PathLike, points) -> np.ndarray:
    """The metrics (n, d, d) at ``points`` of a metric file: a ``.sol`` (one per point, or with a
    ``.mesh`` of the same name beside it whose vertices carry it, interpolated) or a ``.vtp``
    (its points' ``metric`` array, 9 or 6 components, interpolated)."""
    p = _points(points)
    d = p.shape[1]
    return _native.metric_for(os.fspath(path), p).reshape(-1, d, d)


def write_vtp(path: PathLike, points, tensors) -> None:
    """Writes particles (n, d) with smoothing tensors (n, d, d) as VTK PolyData: point arrays
    ``smoothing_tensor`` and ``metric`` (9 components each; ParaView's Tensor Glyph draws them)."""
    p = _points(points)
    t = _tensors(tensors, p.shape[0], p.shape[1], "tensors")
    _native.write_vtp(os.fspath(path), p, t)


def metric_of(tensors) -> np.ndarray:
    """The metrics M = T⁻ᵀT⁻¹ (n, d, d) of smoothing tensors T."""
    t = _f64(tensors, "tensors", 3)
    return _native.convert_tensors(t, False).reshape(t.shape)


def tensor_of(metrics) -> np.ndarray:
    """The symmetric positive definite smoothing tensors T (n, d, d) of metrics M (T = M^(-1/2))."""
    m = _f64(metrics, "metrics", 3)
    return _native.convert_tensors(m, True).reshape(m.shape)
