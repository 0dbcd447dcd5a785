"""Side by side, in one run: `aniso-particles derive` against the Python peers on the same
particles, the same neighbour count and the same order of accuracy (issue 11).

Peers: wlsqm (compiled Cython, OpenMP; a weighted least-squares fit of a quadratic per particle,
whose first derivatives are second-order accurate) and a plain numpy DC-PSE (the same method as
ours, batched over particles with numpy's stacked QR: the normal equations are not formed).
Every solver gets the same k nearest neighbours per particle (scipy's cKDTree for the peers, our
own count rule for us); the peers' times include their search. Particles: a jittered grid
(each coordinate moved by U(-0.3h, 0.3h)), randomly permuted, in [0, 1]^D;
u = sin(3x) cos(2y) [exp(z/2)], the derivative d/dx.

Usage (from benches/peers/run.sh): python peers.py TOOL OUTDIR [--quick]
"""

import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

try:
    from scipy.spatial import cKDTree
except ImportError:  # pragma: no cover - reported below
    cKDTree = None
try:
    import wlsqm
except ImportError:
    wlsqm = None

REPEATS = 3


def field(x):
    d = x.shape[1]
    u = np.sin(3 * x[:, 0]) * np.cos(2 * x[:, 1])
    dx = 3 * np.cos(3 * x[:, 0]) * np.cos(2 * x[:, 1])
    if d == 3:
        u = u * np.exp(0.5 * x[:, 2])
        dx = dx * np.exp(0.5 * x[:, 2])
    return u, dx


def jittered_grid(n_side, d, seed):
    rng = np.random.default_rng(seed)
    h = 1.0 / n_side
    axes = [(np.arange(n_side) + 0.5) * h] * d
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
    g += rng.uniform(-0.3 * h, 0.3 * h, g.shape)
    return g[rng.permutation(len(g))]


def errors(x, approx, exact):
    """Max |error| / max |exact| over all particles and over the interior [0.1, 0.9]^D."""
    scale = np.abs(exact).max()
    inner = np.all((x > 0.1) & (x < 0.9), axis=1)
    e = np.abs(approx - exact)
    return e.max() / scale, e[inner].max() / scale


def neighbours(x, k):
    tree = cKDTree(x)
    _, idx = tree.query(x, k + 1, workers=2)
    return idx[:, 1:]


def monomials(z, d):
    """Degrees 1 and 2 (the difference form of an order-2 first derivative needs no constant)."""
    cols = [z[..., i] for i in range(d)]
    for i in range(d):
        for j in range(i, d):
            cols.append(z[..., i] * z[..., j])
    return np.stack(cols, -1)


def numpy_dcpse(x, u, k):
    d = x.shape[1]
    t = time.perf_counter()
    nb = neighbours(x, k)
    t_search = time.perf_counter() - t
    dxs = x[nb] - x[:, None, :]
    r = np.sqrt((dxs**2).sum(-1)).max(1) * 1.02
    z = dxs / r[:, None, None]
    sw = np.exp(-2.0 * (z**2).sum(-1))  # sqrt of the Gaussian window exp(-4 |z|^2)
    b = sw[..., None] * monomials(z, d)
    q, rr = np.linalg.qr(b)
    rhs = np.zeros((len(x), b.shape[-1]))
    rhs[:, 0] = 1.0  # the moment of z_x is 1, all others 0
    c = np.linalg.solve(np.swapaxes(rr, 1, 2), rhs[..., None])
    kern = sw * (q @ c)[..., 0]
    return (kern * (u[nb] - u[:, None])).sum(1) / r, t_search


def wlsqm_fit(x, u, k):
    d = x.shape[1]
    t = time.perf_counter()
    nb = neighbours(x, k)
    t_search = time.perf_counter() - t
    n = len(x)
    ndofs = wlsqm.number_of_dofs(d, 2)
    xk = np.ascontiguousarray(x[nb])
    fk = np.ascontiguousarray(u[nb])
    nk = np.full(n, k, dtype=np.int32)
    xi = np.ascontiguousarray(x)
    fi = np.zeros((n, ndofs))
    sens = np.zeros((n, k, ndofs))
    order = np.full(n, 2, dtype=np.int32)
    weighting = np.full(n, wlsqm.WEIGHT_UNIFORM, dtype=np.int32)
    if d == 2:
        fi[:, wlsqm.i2_F] = u
        knowns = np.full(n, wlsqm.b2_F, dtype=np.int64)
        wlsqm.fit_2D_many_parallel(xk, fk, nk, xi, fi, sens, 0, order, knowns, weighting, ntasks=2)
        return fi[:, wlsqm.i2_X], t_search
    fi[:, wlsqm.i3_F] = u
    knowns = np.full(n, wlsqm.b3_F, dtype=np.int64)
    wlsqm.fit_3D_many_parallel(xk, fk, nk, xi, fi, sens, 0, order, knowns, weighting, ntasks=2)
    return fi[:, wlsqm.i3_X], t_search


def timed(f, *args):
    """Median total time over the repeats, the search time of that run, and the result."""
    runs = []
    for _ in range(REPEATS):
        t = time.perf_counter()
        out, t_search = f(*args)
        runs.append((time.perf_counter() - t, t_search, out))
    runs.sort(key=lambda r: r[0])
    return runs[REPEATS // 2]


def ours(tool, x, u, outdir, tag):
    d = x.shape[1]
    pts = os.path.join(outdir, f"{tag}.csv")
    header = ",".join(["x", "y", "z"][:d] + ["u"])
    np.savetxt(pts, np.column_stack([x, u]), delimiter=",", header=header, comments="", fmt="%.17g")
    out, rep = os.path.join(outdir, f"{tag}_dx.csv"), os.path.join(outdir, f"{tag}_report.json")
    compute, wall, phases = [], [], []
    for _ in range(REPEATS):
        t = time.perf_counter()
        subprocess.run([tool, "derive", "--points", pts, "--field", "u", "--op", "dx", "--out", out,
                        "--report", rep, "--no-estimates"], check=True)
        wall.append(time.perf_counter() - t)
        r = json.load(open(rep))
        ts = r["timings_s"]
        compute.append(ts["neighbors"] + ts["stencil"] + ts["apply"])
        phases.append(ts)
    dx = np.loadtxt(out, delimiter=",", skiprows=1)[:, d]
    mid = sorted(range(REPEATS), key=lambda i: compute[i])[REPEATS // 2]
    return statistics.median(compute), statistics.median(wall), phases[mid], r["support"], dx


def main():
    tool, outdir = sys.argv[1], sys.argv[2]
    quick = "--quick" in sys.argv[3:]
    cases = [(2, 300 if quick else 1000, 14), (3, 30 if quick else 67, 22)]
    rows = []
    for d, side, k in cases:
        x = jittered_grid(side, d, 11)
        n = len(x)
        u, exact = field(x)
        t_c, t_w, ph, sup, dx = ours(tool, x, u, outdir, f"grid{d}d")
        e_all, e_in = errors(x, dx, exact)
        rows.append((d, n, "aniso-particles derive (compute)", k, t_c, ph["neighbors"], e_all, e_in))
        rows.append((d, n, "aniso-particles derive (whole command)", k, t_w, ph["neighbors"], e_all, e_in))
        print(f"{d}D, N = {n}: our phases (s): " + ", ".join(f"{p} {ph[p]:.3f}" for p in
              ("read", "neighbors", "stencil", "apply", "write", "total")) +
              f"; support {sup['min']}-{sup['max']} (mean {sup['mean']:.1f})", flush=True)
        if cKDTree is None:
            print("scipy is not installed: no peer runs")
            continue
        t, ts, v = timed(numpy_dcpse, x, u, k)
        rows.append((d, n, "numpy DC-PSE (kd-tree + batched QR)", k, t, ts, *errors(x, v, exact)))
        if wlsqm is None:
            print("wlsqm could not be installed: its row is missing")
        else:
            t, ts, v = timed(wlsqm_fit, x, u, k)
            rows.append((d, n, "wlsqm (kd-tree + fit_*D_many_parallel, 2 threads)", k, t, ts, *errors(x, v, exact)))
    lines = ["| D | N | solver | neighbours | seconds (median of 3) | of which search | particles/s | max rel. error (all) | (interior) | ours faster |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for d, n, name, k, t, ts, ea, ei in rows:
        ref = next(r[4] for r in rows if r[0] == d and r[2].endswith("(compute)"))
        lines.append(f"| {d} | {n} | {name} | {k} | {t:.3f} | {ts:.3f} | {n / t / 1e6:.2f} M | {ea:.2e} | {ei:.2e} | {t / ref:.1f}× |")
    table = "\n".join(lines)
    print(table)
    open(os.path.join(outdir, "peers.md"), "w").write(table + "\n")


if __name__ == "__main__":
    main()
