"""Per-frame inference latency of the three deformers on the CPU (issue 6, "Speed").

    python benchmarks/bench_deformer.py                # 15^3 cage, 10x10 frame, 2 threads
    python benchmarks/bench_deformer.py --rounds 9 --iters 100 --points 20000

One frame per call, ``torch.inference_mode``, ``torch.set_num_threads(2)``. Variants run
interleaved in rounds, so load from other processes on a shared machine hits them alike;
each round's median is taken and we print the median over rounds and the best round
(what a quiet machine gives). The target is the GAT at <= 5 ms (>= 200 Hz).
"""

from __future__ import annotations

import argparse
import os
import statistics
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
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--iters", type=int, default=50)
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dims = (args.cage,) * 3
    gat = GATCageDeformer(cage_dims=dims).eval()
    gat_elu = GATCageDeformer(cage_dims=dims, act="elu").eval()
    mlp = MLPCageDeformer(cage_dims=dims).eval()
    direct = DirectRegressor(points=torch.rand(args.points, 3) * 30.0).eval()
    frame = torch.randn(1, 10, 10)

    variants = {
        "gat (fast path)": lambda: gat(frame),
        "gat act=elu (fast path)": lambda: gat_elu(frame),
        "gat (PyG reference)": lambda: gat._forward_reference(frame),
        "mlp": lambda: mlp(frame),
        f"direct (N={args.points})": lambda: direct(frame),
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
    print(f"{'variant':28s} {'median ms':>10s} {'best round ms':>14s} {'Hz (median)':>12s}")
    for name, meds in results.items():
        med = statistics.median(meds)
        print(f"{name:28s} {med:10.2f} {min(meds):14.2f} {1e3 / med:12.0f}")
    med_gat = statistics.median(results["gat (fast path)"])
    verdict = "meets" if med_gat <= 5.0 else f"misses by {med_gat - 5.0:.2f} ms ({med_gat / 5.0:.2f}x)"
    print(f"GAT target <= 5 ms median: {verdict}")
    print(
        "speed-up of fast path over PyG reference: "
        f"{statistics.median(results['gat (PyG reference)']) / med_gat:.1f}x"
    )


if __name__ == "__main__":
    main()
