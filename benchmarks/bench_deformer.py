"""Per-frame inference latency of the three deformers on the CPU (issue 6, "Speed").

    python benchmarks/bench_deformer.py                # 15^3 cage, 10x10 frame, 1 thread
    python benchmarks/bench_deformer.py --rounds 9 --iters 100 --points 20000

One frame per call, ``torch.inference_mode``, ``torch.set_num_threads(1)`` (on the shared
2-core machine 2 threads are slower under load). Sizes: the paper's (GAT hidden 256, plain
readout, and with ``readout: basis`` and 32 fields, what ``configs/train_fabric.yaml``
trains) and the shipped checkpoints' (hidden 64, ``readout: basis`` with 32 fields; the
plain-readout h64 beside them), each in float32 and with bf16
autocast; "stage" rows time ``deformer_gat.process`` on a
TactileFrame (numpy in, CageDisplacement out), i.e. what a pipeline pays: h64 in float32,
h256 with ``precision: bfloat16`` (AMX on this CPU). Variants run
interleaved in rounds, so load from other processes on a shared machine hits them alike;
each round's median is taken and we print the median over rounds and the best round
(what a quiet machine gives). The target is the GAT at <= 5 ms (>= 200 Hz).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings

import torch

from tactoflow.learn.models import DirectRegressor, GATCageDeformer, MLPCageDeformer

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")


def _round_median_ms(fn, iters: int) -> float:
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cage", type=int, default=15, help="cage nodes per axis (default 15)")
    ap.add_argument("--points", type=int, default=20000, help="Gaussians for the direct variant")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--iters", type=int, default=50)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dims = (args.cage,) * 3
    gat = GATCageDeformer(cage_dims=dims).eval()
    gat64 = GATCageDeformer(cage_dims=dims, hidden=64).eval()
    mlp = MLPCageDeformer(cage_dims=dims).eval()
    mlp64 = MLPCageDeformer(cage_dims=dims, hidden=64).eval()
    gat64b = GATCageDeformer(cage_dims=dims, hidden=64, readout="basis", basis=32).eval()
    gat256b = GATCageDeformer(cage_dims=dims, hidden=256, readout="basis", basis=32).eval()
    mlp64b = MLPCageDeformer(cage_dims=dims, hidden=64, readout="basis", basis=32).eval()
    direct = DirectRegressor(points=torch.rand(args.points, 3) * 30.0).eval()
    direct64 = DirectRegressor(points=torch.rand(args.points, 3) * 30.0, hidden=64).eval()
    frame = torch.randn(1, 10, 10)

    def bf16(fn):
        def run():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return fn()
        return run

    tmp = tempfile.mkdtemp()
    stage_fn = _stage_runner(gat64b, tmp, args.threads, "float32")
    stage256 = _stage_runner(gat, tmp, args.threads, "bfloat16")
    variants = {
        "gat h256 (paper size)": lambda: gat(frame),
        "gat h256 bf16": bf16(lambda: gat(frame)),
        "gat h256 (PyG reference)": lambda: gat._forward_reference(frame),
        "gat h256 bf16 stage": stage256,
        "gat h256 basis 32 (train_fabric)": lambda: gat256b(frame),
        "gat h64 basis 32 (shipped)": lambda: gat64b(frame),
        "gat h64": lambda: gat64(frame),
        "gat h64 bf16": bf16(lambda: gat64(frame)),
        "gat h64 basis 32 stage process()": stage_fn,
        "mlp h256": lambda: mlp(frame),
        "mlp h64 basis 32 (shipped)": lambda: mlp64b(frame),
        "mlp h64": lambda: mlp64(frame),
        f"direct h128 N={args.points}": lambda: direct(frame),
        f"direct h64 N={args.points}": lambda: direct64(frame),
    }
    results: dict[str, list[float]] = {k: [] for k in variants}
    with torch.inference_mode():
        for fn in variants.values():  # warm-up: caches, allocator, sparse tables
            for _ in range(10):
                fn()
        for _ in range(args.rounds):
            for name, fn in variants.items():
                results[name].append(_round_median_ms(fn, args.iters))

    n_edges = gat.edge_index.shape[1]
    print(
        f"cage {args.cage}^3 = {gat.n_nodes} nodes, {n_edges} directed edges; frame 10x10; "
        f"threads {torch.get_num_threads()}; torch {torch.__version__}; "
        f"load avg {os.getloadavg()[0]:.2f}"
    )
    print(f"{'variant':34s} {'median ms':>10s} {'best round ms':>14s} {'Hz (median)':>12s}")
    for name, meds in results.items():
        med = statistics.median(meds)
        print(f"{name:34s} {med:10.2f} {min(meds):14.2f} {1e3 / med:12.0f}")
    for key in ("gat h256 (paper size)", "gat h256 bf16", "gat h256 bf16 stage", "gat h256 basis 32 (train_fabric)",
                "gat h64 basis 32 (shipped)", "gat h64",
                "gat h64 basis 32 stage process()"):
        med = statistics.median(results[key])
        verdict = "meets" if med <= 5.0 else f"misses by {med - 5.0:.2f} ms ({med / 5.0:.2f}x)"
        print(f"GAT target <= 5 ms median, {key}: {verdict}")
    print(
        "speed-up of fast path over PyG reference (h256): "
        f"{statistics.median(results['gat h256 (PyG reference)']) / statistics.median(results['gat h256 (paper size)']):.1f}x"
    )


def _stage_runner(model, tmp: str, threads: int, precision: str):
    """deformer_gat's process() on one TactileFrame, with ``model`` saved as its checkpoint."""
    import numpy as np

    from tactoflow.geometry.cage import make_cage
    from tactoflow.learn.checkpoint import save_checkpoint
    from tactoflow.messages import TactileFrame
    from tactoflow.testing import HarnessContext, make_stage

    cage = make_cage(np.zeros(3), np.array([0.0, 0.0, 1.0]), resolution=model.cage_dims)
    name = f"{tmp}/gat{model.hidden}"
    save_checkpoint(name, model, extra={"cage": cage.to_dict()})
    stage = make_stage("deformer_gat", {"checkpoint": name, "device": "cpu", "threads": threads, "precision": precision})
    ctx = HarnessContext("deformer", {"tactile": "tactile"}, {"tactile": TactileFrame.type_name})
    stage.start(ctx)
    msg = TactileFrame(patch_id=0, time_ns=0, values=np.random.default_rng(0).random((10, 10), dtype=np.float32))

    def run():
        ctx.outputs.clear()
        stage.process("tactile", msg, ctx)

    return run


if __name__ == "__main__":
    main()
