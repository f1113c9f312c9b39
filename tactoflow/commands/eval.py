"""`tactoflow eval`: the paper's metrics and tables for pipelines on held-out sequences."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
from pathlib import Path


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt in the main thread while the block runs (then the old handler)."""
    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        old = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (an embedding caller): leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def cmd_eval(args: argparse.Namespace) -> int:
    from tactoflow.errors import TactoflowError
    from tactoflow.evaluation import compare_markdown, run_eval, sequence_markdown

    pipelines = list(args.compare or []) + ([args.pipeline] if args.pipeline else [])
    if not pipelines:
        raise TactoflowError("give a pipeline (tactoflow eval PIPELINE.yaml --data T.mcap) or --compare A.yaml B.yaml ...")
    if not args.data:
        raise TactoflowError("no --data given; create test sequences with `tactoflow sim pneunet-bend --out test/`")
    out = Path(args.out)
    docs = {}
    with _sigterm_as_interrupt():  # a batch job's kill keeps what was scored, as Ctrl-C does
        for i, p in enumerate(pipelines):
            sub = out / Path(p).stem if len(pipelines) > 1 else out
            docs[Path(p).stem] = doc = run_eval(p, args.data, overrides=args.set, out_dir=sub,
                                                voxel_size=args.voxel_size, allow_training_split=args.allow_training_split,
                                                plots=not args.no_plots, frame=args.frame, every=args.every)
            if doc.get("interrupted"):  # stop here: the pipelines after it are not run, and not reported
                skipped = pipelines[i + 1:]
                if skipped:
                    print(f"tactoflow: interrupted; not evaluated: {', '.join(skipped)}", file=sys.stderr)
                break
    if len(pipelines) > 1:
        table = compare_markdown(docs)
        (out / "comparison.md").write_text(table + "\n")
    if args.json:
        print(json.dumps(docs if len(pipelines) > 1 else next(iter(docs.values())), indent=1, default=float))
    else:
        for name, doc in docs.items():
            print(f"== {name}{' (PARTIAL)' if doc.get('partial') else ''}")
            print(doc.get("table_one_markdown", ""))
            ang = doc.get("angle_errors", {})
            print("angle errors (deg): " + ", ".join(f"{k} {'--' if v is None else f'{v:.2f}'}" for k, v in ang.items()))
            if doc.get("by_sequence"):
                print(sequence_markdown(doc["by_sequence"]))
        if len(pipelines) > 1:
            print(table)
        print(f"results written to {out}/")
    return 0 if not any(d.get("partial") for d in docs.values()) else 1


def add_commands(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a pipeline on held-out test sequences (IoU, Chamfer, SSIM, angles)",
                       description="Run PIPELINE offline on each --data sequence (from `tactoflow sim`) and report the "
                                   "paper's Table I (and with --compare, Table II), angle errors, a row per sequence and plots.")
    p.add_argument("pipeline", nargs="?", help="pipeline YAML whose source is replaced by the test data")
    p.add_argument("--data", action="append", default=[], metavar="TEST.mcap", help="a test sequence or folder (repeatable)")
    p.add_argument("--compare", nargs="+", metavar="PIPELINE", help="evaluate several pipelines and tabulate them")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE", help="parameter override")
    p.add_argument("--out", default="eval_results", help="output folder (results.json, results.md, PNG plots)")
    p.add_argument("--voxel-size", type=float, default=1.0, help="IoU voxel size in mm (default 1)")
    p.add_argument("--allow-training-split", action="store_true", help="also accept training-rig sequences")
    p.add_argument("--frame", choices=["patch", "world"], default="patch",
                   help="compare shapes in the patch's rest frame (default; the sensor cannot see where its patch "
                        "went) or in the simulation's world frame")
    p.add_argument("--every", type=int, default=1, metavar="N",
                   help="score every N-th frame only (default 1: all); the pipeline still runs on every frame")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--json", action="store_true", help="print the numbers as JSON")
    p.set_defaults(func=cmd_eval)
