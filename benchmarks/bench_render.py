"""Speed and memory of the splat renderer (issue 7), every case side by side in one run.

    PYTHONPATH=plugins/renderer_splat python benchmarks/bench_render.py [--repeats 7] [--quick] [--cuda]

Cases (scenes are seeded synthetic torus surfaces of flat splats, like a trained object):
  coarse   100k Gaussians at 640x400 on the CPU backend          (target >= 30 FPS)
           with 1 numba thread, 2 threads (OpenMP layer, numba's default here), 2 OpenMP threads
           with OMP_WAIT_POLICY=PASSIVE, and 2 threads on numba's workqueue layer (neither spins
           waiting for a descheduled thread: what a loaded, shared machine wants)
  high     1M Gaussians at 1600x1000 on the CPU backend          (target >= 5 FPS), 1 and 2 threads
  donut    the real donut.ply (45,624 Gaussians) at 640x400, when the asset is present
  speedup  reference vs CPU on the coarse scene (same 100k Gaussians) at a small image,
           because the brute-force reference needs minutes per 640x400 frame (target >= 100x)
Each case runs in its own subprocess so its peak RSS (resource.ru_maxrss) is its own; the
tracemalloc peak covers numpy-side allocations of one frame. Times are medians of warm
runs (the numba kernels are compiled and cached before timing); "cpu ms" is the process's
CPU time per frame (all threads, OpenMP spinning included): with one thread it is the work
itself, which a loaded machine stretches less than the wall time. The 2 cores are shared:
read the ratios and medians, and rerun when the load average printed at the top is high.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DONUT = ROOT.parent / "shared" / "assets" / "splats" / "donut.ply"
CASES = {
    # name: (scene, n, width, height, backend, target FPS, numba threads (0 = default), extra environment)
    "coarse-1t": ("torus", 100_000, 640, 400, "cpu", 30.0, 1, {}),
    "coarse-2t": ("torus", 100_000, 640, 400, "cpu", 30.0, 2, {}),
    "coarse-2t-passive": ("torus", 100_000, 640, 400, "cpu", 30.0, 2, {"OMP_WAIT_POLICY": "PASSIVE"}),
    "coarse-2t-wq": ("torus", 100_000, 640, 400, "cpu", 30.0, 2, {"NUMBA_THREADING_LAYER": "workqueue"}),
    "high-1t": ("torus", 1_000_000, 1600, 1000, "cpu", 5.0, 1, {}),
    "high-2t": ("torus", 1_000_000, 1600, 1000, "cpu", 5.0, 2, {}),
    "high-2t-wq": ("torus", 1_000_000, 1600, 1000, "cpu", 5.0, 2, {"NUMBA_THREADING_LAYER": "workqueue"}),
    "donut": ("donut", 45_624, 640, 400, "cpu", None, 0, {}),
    "speedup-cpu": ("torus", 100_000, 64, 40, "cpu", None, 0, {}),
    "speedup-reference": ("torus", 100_000, 64, 40, "reference", None, 0, {}),
}
CUDA_CASES = {
    "coarse-cuda": ("torus", 100_000, 640, 400, "cuda", 30.0, 0, {}),
    "high-cuda": ("torus", 1_000_000, 1600, 1000, "cuda", 5.0, 0, {}),
    "donut-cuda": ("donut", 45_624, 640, 400, "cuda", None, 0, {}),
}


def scene(kind: str, n: int, w: int, h: int):
    """(gaussians, camera) of a case."""
    from tactoflow_renderer_splat import Camera
    from tactoflow_renderer_splat.synthetic import benchmark_scene

    if kind == "donut":
        from tactoflow.geometry.ply import read_ply

        g = read_ply(DONUT, units="m")
        return g, Camera.orbit(azimuth_deg=30, elevation_deg=35, distance=320.0, target=tuple(g.means.mean(0)), width=w, height=h)
    return benchmark_scene(n, w, h)  # the torus scene `tactoflow bench` renders too


def run_case(name: str, repeats: int) -> dict:
    import numba

    from tactoflow_renderer_splat import render

    kind, n, w, h, backend, target, threads, _env = {**CASES, **CUDA_CASES}[name]
    if threads:
        numba.set_num_threads(threads)
    g, cam = scene(kind, n, w, h)
    if backend == "reference":
        repeats = 1  # tens of seconds a frame
    else:
        render(g, cam, backend)  # compile / load the cached kernels
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    tracemalloc.start()
    frame = render(g, cam, backend)
    _, traced_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    times = [0.0] * repeats
    cpu_times = [0.0] * repeats  # process CPU time: all threads, spinning included; less load-sensitive than wall time
    for i in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        frame = render(g, cam, backend)
        times[i], cpu_times[i] = time.perf_counter() - t0, time.process_time() - c0
    med = float(np.median(times))
    return {
        "case": name,
        "scene": kind,
        "n": int(g.n),
        "size": f"{w}x{h}",
        "backend": backend,
        "median_s": med,
        "min_s": float(np.min(times)),
        "cpu_median_s": float(np.median(cpu_times)),
        "runs": repeats,
        "fps": 1.0 / med,
        "threads": numba.get_num_threads() if backend == "cpu" else 0,
        "layer": numba.threading_layer() if backend == "cpu" else "-",
        "target_fps": target,
        "coverage": float(frame.alpha.mean()),
        "traced_peak_mb": traced_peak / 2**20,
        "rss_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_before_mb": rss_before,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="timed frames per case (median reported)")
    ap.add_argument("--quick", action="store_true", help="skip the 1M-Gaussian cases")
    ap.add_argument("--cuda", action="store_true", help="add the same scenes on the CUDA backend (needs gsplat)")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case, print JSON
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, args.repeats)))
        return 0
    import numba

    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; numba threads {numba.get_num_threads()}")
    cases = {**CASES, **(CUDA_CASES if args.cuda else {})}
    names = [c for c in cases if not (args.quick and c.startswith("high")) and not (c.startswith("donut") and not DONUT.exists())]
    rows = {}
    for name in names:
        out = subprocess.run(
            [sys.executable, __file__, "--case", name, "--repeats", str(args.repeats)],
            capture_output=True, text=True, env={**os.environ, **cases[name][7]},
        )
        if out.returncode != 0:
            print(f"{name}: failed\n{out.stderr.strip()}")
            continue
        rows[name] = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"{'case':<18} {'scene':<6} {'N':>9} {'size':>10} {'backend':<9} {'thr':>3} {'layer':<9} {'median ms':>10} {'min ms':>8} {'cpu ms':>8} "
          f"{'FPS':>7} {'target':>7} {'met':>4} {'cover':>6} {'RSS MB':>7} {'traced MB':>9}")
    for r in rows.values():
        tgt = r["target_fps"]
        met = "" if tgt is None else ("yes" if r["fps"] >= tgt else "NO")
        print(f"{r['case']:<18} {r['scene']:<6} {r['n']:>9} {r['size']:>10} {r['backend']:<9} {r['threads']:>3} "
              f"{r['layer']:<9} {1e3 * r['median_s']:>10.1f} {1e3 * r['min_s']:>8.1f} {1e3 * r['cpu_median_s']:>8.1f} "
              f"{r['fps']:>7.1f} {'' if tgt is None else f'{tgt:.0f}':>7} {met:>4} {r['coverage']:>6.2f} "
              f"{r['rss_peak_mb']:>7.0f} {r['traced_peak_mb']:>9.1f}")
    if "speedup-cpu" in rows and "speedup-reference" in rows:
        ratio = rows["speedup-reference"]["median_s"] / rows["speedup-cpu"]["median_s"]
        print(f"speedup of cpu over reference, same 100k scene at {rows['speedup-cpu']['size']}: {ratio:.0f}x "
              f"(target >= 100x: {'yes' if ratio >= 100 else 'NO'})")
        if "coarse-2t" in rows:  # the reference's cost is linear in pixels x Gaussians
            est = rows["speedup-reference"]["median_s"] * (640 * 400) / (64 * 40) / rows["coarse-2t"]["median_s"]
            print(f"estimated speedup at 640x400 (reference time scaled by pixel count, not measured): {est:.0f}x")
    print(f"load average at the end {os.getloadavg()[0]:.2f} (1 min), {os.getloadavg()[1]:.2f} (5 min)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
