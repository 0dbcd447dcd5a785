"""The binding's overhead: `aniso_particles.derive` (wall time from Python, arrays in and out)
against the Rust compute phases of the same call (search + build + apply, from the command
line's report), on jittered grids of 10⁵ and 10⁶ particles, ∂x at order 2. Median of 3 runs each.

    python python/examples/overhead.py [--cli target/release/aniso-particles]

Writes its inputs and reports under a temporary folder it names on screen.
"""

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

import aniso_particles as ap


def jittered(n_axis, seed=1):
    h = 1.0 / n_axis
    ax = (np.arange(n_axis) + 0.5) * h
    x = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    x += np.random.default_rng(seed).uniform(-0.3 * h, 0.3 * h, size=x.shape)
    return x


def main():
    ap_ = argparse.ArgumentParser()
    ap_.add_argument("--cli", default=str(Path(__file__).resolve().parents[2] / "target/release/aniso-particles"))
    args = ap_.parse_args()
    out = Path(tempfile.mkdtemp(prefix="aniso-overhead-"))
    print(f"inputs and reports in {out}")
    print(f"{'N':>9} {'python s':>10} {'rust s':>10} {'overhead':>9} {'max |err|':>10}")
    for n_axis in (316, 1000):
        x = jittered(n_axis)
        u = np.sin(3 * x[:, 0]) * np.cos(2 * x[:, 1])
        exact = 3 * np.cos(3 * x[:, 0]) * np.cos(2 * x[:, 1])
        py = []
        for _ in range(3):
            t = time.perf_counter()
            d = ap.derive(x, u, "dx")
            py.append(time.perf_counter() - t)
        csv = out / f"p{len(x)}.csv"
        np.savetxt(csv, np.column_stack([x, u]), delimiter=",", header="x,y,u", comments="", fmt="%.17g")
        rust = []
        for i in range(3):
            rep = out / f"r{len(x)}_{i}.json"
            subprocess.run(
                [args.cli, "derive", "--points", str(csv), "--field", "u", "--op", "dx", "--no-estimates",
                 "--out", str(out / f"o{len(x)}.csv"), "--report", str(rep)],
                check=True,
            )
            t = json.loads(rep.read_text())["timings_s"]
            rust.append(t["neighbors"] + t["stencil"] + t["apply"])
        p, r = float(np.median(py)), float(np.median(rust))
        print(f"{len(x):>9} {p:>10.3f} {r:>10.3f} {p / r:>8.2f}x {np.abs(d['dx'] - exact).max():>10.2e}")


if __name__ == "__main__":
    main()
