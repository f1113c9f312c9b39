"""Geometry benchmark (issue 4 targets): bind 1M Gaussians to a 15^3 cage, propagate, labels.

Run: python benchmarks/bench_geometry.py [--n 1000000] [--label-n 500000] [--frames 160] [--repeat 15]
Reports medians (and the best run, since the CPU is shared) with the scipy sparse product
beside each fast path; targets: bind <= 5 s, propagate <= 15 ms/frame, labels <= 60 s and 8 GiB.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from tactoflow.geometry.binding import propagate_reference
from tactoflow.geometry.cage import make_cage, save_cage
from tactoflow.geometry.gaussians import Gaussians
from tactoflow.geometry.labels import solve_cage_labels
from tactoflow.geometry.ply import write_ply
from tactoflow.geometry.propagators import BoundaryRigidPropagator, IDWPropagator, update_covariances


def timings(fn, repeat: int) -> tuple[float, float]:
    """(median, best) seconds over ``repeat`` runs after one warm-up."""
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(np.min(ts))


def ms(tb: tuple[float, float]) -> str:
    return f"median {tb[0] * 1e3:6.1f} ms (best {tb[1] * 1e3:5.1f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--label-n", type=int, default=500_000)
    ap.add_argument("--frames", type=int, default=160)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--skip-labels", action="store_true")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0], depth_mm=16)
    pts = np.stack([rng.uniform(-60, 60, a.n), rng.uniform(-15, 15, a.n), rng.uniform(-16, 0, a.n)], 1)
    IDWPropagator().bind(pts[:1000], cage)  # JIT warm-up outside the timing
    bind_t = []
    for _ in range(3):
        t = time.perf_counter()
        idw = IDWPropagator().bind(pts, cage)
        bind_t.append(time.perf_counter() - t)
    print(f"bind idw N={a.n:,} K=8 to 15^3: median {np.median(bind_t):.2f} s of 3 (target <= 5 s)")

    dc1 = rng.normal(size=(1, cage.n_nodes, 3)).astype(np.float32)
    base = pts.astype(np.float32)
    out = np.empty((1, a.n, 3), np.float32)
    ref = timings(lambda: propagate_reference(idw.binding.matrix, dc1[0]), 3)
    lib = timings(lambda: idw.propagate(dc1), a.repeat)
    fused = timings(lambda: idw.propagate(dc1, base=base, out=out), a.repeat)
    print(f"propagate idw 1 frame, dp only, new array:      {ms(lib)}   scipy reference {ms(ref)}, ratio {ref[0] / lib[0]:.1f}x")
    print(f"propagate idw 1 frame, means = rest + W dc, in place: {ms(fused)}   (target <= 15 ms)")
    dc8 = rng.normal(size=(8, cage.n_nodes, 3)).astype(np.float32)
    b8 = timings(lambda: idw.propagate(dc8, base=base), max(3, a.repeat // 3))
    print(f"propagate idw 8 frames batched: median {b8[0] / 8 * 1e3:.1f} ms/frame")

    # the whole stage, as a pipeline runs it: message checks, local -> world, fresh arrays, Gaussians object
    from tactoflow.stages.propagators import cage_message
    from tactoflow.testing import HarnessContext, make_stage

    with tempfile.TemporaryDirectory() as tmp:
        q = np.zeros((a.n, 4), np.float32)
        q[:, 0] = 1
        g = Gaussians(means=base, scales=np.full((a.n, 3), 0.3, np.float32), quats=q,
                      opacities=np.full(a.n, 0.9, np.float32), sh=np.zeros((a.n, 1, 3), np.float32))
        write_ply(Path(tmp) / "obj.ply", g)
        save_cage(Path(tmp) / "cage.json", cage)
        msg = cage_message(cage, dc1[0], 0)
        for plugin, extra in (("idw", {}), ("trilinear", {}), ("boundary_rigid", {}),
                              ("idw", {"update_covariance": True})):
            stage = make_stage(plugin, {"object": str(Path(tmp) / "obj.ply"), "cage": str(Path(tmp) / "cage.json"), **extra})
            ctx = HarnessContext(plugin, {"cage": "cage"}, {"cage": "tactoflow.CageDisplacement"}, None)
            stage.start(ctx)
            tb = timings(lambda: (stage.process("cage", msg, ctx), ctx.outputs["gaussians"].clear()),
                         a.repeat if not extra else 5)
            label = plugin + (" +update_covariance" if extra else "")
            print(f"stage {label:<30} 1 frame end to end: {ms(tb)}")
            stage.stop(ctx)
            del stage
    del idw

    t = time.perf_counter()
    br = BoundaryRigidPropagator().bind(pts, cage, gradients=False)
    bt = time.perf_counter() - t
    print(f"bind boundary_rigid: {bt:.2f} s ({len(br.outside):,} of {a.n:,} outside the cage); "
          f"propagate 1 frame: {ms(timings(lambda: br.propagate(dc1), a.repeat))}")
    del br

    prop = IDWPropagator().bind(pts[:200_000], cage, gradients=True)
    f = prop.deformation_gradient(dc1[0] * 0.01)
    qq = np.tile(np.array([[1, 0, 0, 0]], np.float32), (200_000, 1))
    ss = np.full((200_000, 3), 0.3, np.float32)
    tf = timings(lambda: prop.deformation_gradient(dc1[0] * 0.01), 5)
    tu = timings(lambda: update_covariances(f, qq, ss), 5)
    print(f"covariance update N=200k: F {ms(tf)}, rotations+scales {ms(tu)}")
    del prop

    if a.skip_labels:
        return
    b = IDWPropagator().bind(pts[: a.label_n], cage).binding
    dp = (b.propagate(rng.normal(size=(a.frames, cage.n_nodes, 3)).astype(np.float32))
          + rng.normal(scale=0.01, size=(a.frames, a.label_n, 3)).astype(np.float32))
    t = time.perf_counter()
    lab = solve_cage_labels(b, dp, cage.edge_index)
    print(f"labels N={a.label_n:,} T={a.frames}: {time.perf_counter() - t:.2f} s, "
          f"median residual {np.median(lab.residual_rms):.4f} mm, peak RSS of the whole benchmark "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB")


if __name__ == "__main__":
    main()
