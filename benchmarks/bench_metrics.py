"""Metrics benchmark: the volumetric IoU of one splat frame, and its two parts, beside their baselines.

Run: python benchmarks/bench_metrics.py [--object checkpoints/fabric_object.ply] [--n 5000] [--repeat 9] [--json]

One frame = ``volumetric_iou`` of the object against a bent copy of itself at 1 mm voxels
(what `tactoflow eval` computes twice per frame, full body and centre region). Its parts:

- the Gaussian density on the voxel grid: the numba splatting kernel on all of numba's
  threads, beside the same kernel restricted to one thread and one slab;
- filling the shells' cavities: the one-pass labelling fill, beside
  ``scipy.ndimage.binary_fill_holes`` (the same result, checked here).

Rounds are interleaved (baseline, then fast, in each round) so both see the same machine
load; medians over the rounds and their ratio are printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _bent(means: np.ndarray, deg: float) -> np.ndarray:
    """The points bent about y by `deg` over their x extent (a circular arc), for a second shape."""
    x = means[:, 0] - means[:, 0].min()
    length = float(x.max()) or 1.0
    k = np.radians(deg) / length
    ang = k * x
    z = means[:, 2]
    out = means.copy()
    out[:, 0] = means[:, 0].min() + np.sin(ang) * (1.0 / k - z)
    out[:, 2] = 1.0 / k - np.cos(ang) * (1.0 / k - z)
    return out.astype(np.float32)


def main() -> None:
    import numba
    from scipy import ndimage

    from tactoflow.geometry.gaussians import Gaussians
    from tactoflow.geometry.ply import read_ply
    from tactoflow.metrics import volumetric_iou
    from tactoflow.metrics.voxels import VoxelGrid, _bounds_of, _fill, gaussian_density_grid

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--object", default=str(ROOT / "checkpoints" / "fabric_object.ply"), help="splat PLY")
    ap.add_argument("--n", type=int, default=5000, help="Gaussians drawn from the object (docs/results.md uses 5000)")
    ap.add_argument("--repeat", type=int, default=9, help="interleaved rounds")
    ap.add_argument("--json", action="store_true", help="print the numbers as JSON")
    a = ap.parse_args()
    g = read_ply(a.object)
    rng = np.random.default_rng(0)
    keep = np.sort(rng.choice(len(g.means), size=min(a.n, len(g.means)), replace=False))
    g = Gaussians(means=g.means[keep], scales=g.scales[keep], quats=g.quats[keep], opacities=g.opacities[keep],
                  sh=g.sh[keep])
    bent = g.with_means(_bent(np.asarray(g.means, np.float64), 60.0))
    grid = VoxelGrid.enclosing([_bounds_of(g), _bounds_of(bent)], 1.0)
    threads = numba.get_num_threads()

    def density_one_thread():
        numba.set_num_threads(1)
        try:
            return gaussian_density_grid(bent, grid, bands=1)
        finally:
            numba.set_num_threads(threads)

    def density_all():
        return gaussian_density_grid(bent, grid)

    occ = density_all() >= 0.5
    same = bool(np.array_equal(density_one_thread(), density_all()))
    fill_same = bool(np.array_equal(_fill(occ), ndimage.binary_fill_holes(occ)))
    volumetric_iou(g, bent)  # compile outside the timing
    pairs = {
        "density": (density_one_thread, density_all),
        "fill_holes": (lambda: ndimage.binary_fill_holes(occ), lambda: _fill(occ)),
    }
    ts: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in pairs}
    iou_t = []
    for _ in range(a.repeat):
        for k, (base, fast) in pairs.items():
            for fn, bucket in ((base, ts[k][0]), (fast, ts[k][1])):
                t = time.perf_counter()
                fn()
                bucket.append(time.perf_counter() - t)
        t = time.perf_counter()
        volumetric_iou(g, bent)
        iou_t.append(time.perf_counter() - t)
    res = {"gaussians": int(len(g.means)), "grid": list(grid.shape), "numba_threads": threads,
           "volumetric_iou_ms": float(np.median(iou_t) * 1e3)}
    for k, (b, f) in ts.items():
        res[k] = {"baseline_ms": float(np.median(b) * 1e3), "ms": float(np.median(f) * 1e3),
                  "speedup": float(np.median(b) / np.median(f))}
    res["density_identical_across_threads"] = same
    res["fill_equals_scipy"] = fill_same
    if a.json:
        print(json.dumps(res, indent=2))
        return
    print(f"{res['gaussians']} Gaussians, grid {tuple(grid.shape)} at 1 mm, {threads} numba threads, "
          f"{a.repeat} interleaved rounds")
    print(f"density grid: 1 thread, 1 slab {res['density']['baseline_ms']:.1f} ms; all threads "
          f"{res['density']['ms']:.1f} ms ({res['density']['speedup']:.2f}x); identical: {same}")
    print(f"fill holes:   scipy binary_fill_holes {res['fill_holes']['baseline_ms']:.1f} ms; labelling "
          f"{res['fill_holes']['ms']:.1f} ms ({res['fill_holes']['speedup']:.2f}x); identical: {fill_same}")
    print(f"volumetric_iou (two shapes): median {res['volumetric_iou_ms']:.1f} ms")


if __name__ == "__main__":
    main()
