"""Simulation benchmark (issue 5 targets): the full fabric training set and one test sequence,
simulated and written as dataset MCAPs, exactly what `tactoflow sim` does.

Run: python benchmarks/bench_sim.py [--points 20000] [--train-repeat 1] [--test-repeat 3] [--keep DIR]
Targets on the 2-core machine: training set (2 motions x 6 orientations x 172 frames, 20k
Gaussians) <= 5 min; one test sequence (each robot scene and the wallet) <= 30 s.
Reports medians (and the best run, the CPU being shared) and the share each part takes.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from tactoflow.sim.catalogue import SimOptions, count, generate
from tactoflow.sim.dataset import file_name, write_sequence


def run_scene(scene: str, o: SimOptions, out: Path) -> dict:
    """Simulate + write every sequence of a scene; seconds spent in each part."""
    t_sim = t_write = 0.0
    frames = 0
    t = time.perf_counter()
    it = generate(scene, o)
    while True:
        try:
            item = next(it)
        except StopIteration:
            break
        t_sim += time.perf_counter() - t
        t = time.perf_counter()
        write_sequence(out / file_name(item.sequence.name), item)
        t_write += time.perf_counter() - t
        frames += item.sequence.n_frames
        t = time.perf_counter()
    t_sim += time.perf_counter() - t
    return {"total": t_sim + t_write, "sim": t_sim, "write": t_write, "frames": frames}


def bench(scene: str, o: SimOptions, repeat: int, root: Path) -> dict:
    runs = []
    for r in range(repeat):
        out = root / f"{scene}_{r}"
        out.mkdir(parents=True, exist_ok=True)
        runs.append(run_scene(scene, o, out))
    tot = [x["total"] for x in runs]
    return {"median": float(np.median(tot)), "best": float(np.min(tot)), "sim": float(np.median([x["sim"] for x in runs])),
            "write": float(np.median([x["write"] for x in runs])), "frames": runs[0]["frames"],
            "bytes": sum(f.stat().st_size for f in (root / f"{scene}_0").glob("*.mcap"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=20_000)
    ap.add_argument("--train-repeat", type=int, default=1, help="full training-set runs (each ~1-2 min)")
    ap.add_argument("--test-repeat", type=int, default=3)
    ap.add_argument("--keep", help="write the datasets here instead of a temporary folder")
    ap.add_argument("--skip-train", action="store_true")
    a = ap.parse_args()
    o = SimOptions(points=a.points)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(a.keep) if a.keep else Path(tmp)
        rows = []
        for scene in ("pneunet-bend", "finger-twist", "wallet"):
            rows.append((scene, 30.0, bench(scene, o, a.test_repeat, root)))
        if not a.skip_train:
            rows.append(("fabric-train", 300.0, bench("fabric-train", o, a.train_repeat, root)))
        print(f"{'scene':<14} {'seqs':>4} {'frames':>6} {'median s':>9} {'best s':>7} {'sim s':>7} {'write s':>8} "
              f"{'MB':>6} {'target s':>8} {'ratio':>6}")
        for scene, target, r in rows:
            print(f"{scene:<14} {count(scene, o):>4} {r['frames']:>6} {r['median']:>9.1f} {r['best']:>7.1f} {r['sim']:>7.1f} "
                  f"{r['write']:>8.1f} {r['bytes'] / 1e6:>6.0f} {target:>8.0f} {r['median'] / target:>6.2f}")


if __name__ == "__main__":
    main()
