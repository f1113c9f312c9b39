"""Geometry benchmark (issue 4 targets): bind 1M Gaussians to a 15^3 cage, propagate, labels.

Run: python benchmarks/bench_geometry.py [--n 1000000] [--label-n 500000] [--frames 160]
Reports medians; targets: bind <= 5 s, propagate <= 15 ms/frame, labels <= 60 s and 8 GiB.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from tactoflow.geometry.binding import propagate_reference
from tactoflow.geometry.cage import make_cage
from tactoflow.geometry.labels import solve_cage_labels
from tactoflow.geometry.propagators import BoundaryRigidPropagator, IDWPropagator


def median_time(fn, repeat=5):
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--label-n", type=int, default=500_000)
    ap.add_argument("--frames", type=int, default=160)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0], depth_mm=16)
    pts = np.stack([rng.uniform(-60, 60, a.n), rng.uniform(-15, 15, a.n), rng.uniform(-16, 0, a.n)], 1)
    t = time.perf_counter()
    idw = IDWPropagator().bind(pts, cage)
    print(f"bind idw N={a.n:,}: {time.perf_counter() - t:.2f} s")
    dc1 = rng.normal(size=(1, cage.n_nodes, 3)).astype(np.float32)
    idw.propagate(dc1)
    fast = median_time(lambda: idw.propagate(dc1))
    ref = median_time(lambda: propagate_reference(idw.binding.matrix, dc1[0]), 3)
    print(f"propagate idw 1 frame: {fast * 1e3:.1f} ms (reference scipy {ref * 1e3:.1f} ms, ratio {ref / fast:.1f}x)")
    dc8 = rng.normal(size=(8, cage.n_nodes, 3)).astype(np.float32)
    print(f"propagate idw 8 frames: {median_time(lambda: idw.propagate(dc8)) / 8 * 1e3:.1f} ms/frame")
    t = time.perf_counter()
    br = BoundaryRigidPropagator().bind(pts, cage)
    print(f"bind boundary_rigid: {time.perf_counter() - t:.2f} s; propagate 1 frame: "
          f"{median_time(lambda: br.propagate(dc1), 3) * 1e3:.1f} ms")
    del idw, br
    b = IDWPropagator().bind(pts[: a.label_n], cage).binding
    dp = (b.propagate(rng.normal(size=(a.frames, cage.n_nodes, 3)).astype(np.float32))
          + rng.normal(scale=0.01, size=(a.frames, a.label_n, 3)).astype(np.float32))
    t = time.perf_counter()
    lab = solve_cage_labels(b, dp, cage.edge_index)
    print(f"labels N={a.label_n:,} T={a.frames}: {time.perf_counter() - t:.2f} s, "
          f"median residual {np.median(lab.residual_rms):.4f} mm, peak RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB")


if __name__ == "__main__":
    main()
