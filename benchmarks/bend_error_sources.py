"""Where the bending robots' angle error comes from: the same robots, one effect of the simulation removed at a time.

    python benchmarks/bend_error_sources.py [--checkpoint checkpoints/gat_small] [--points 5000]

Simulates the two bending test robots of docs/results.md (the PneuNet preset and
``pneunet_bending.stl``), with the patch's rows along the body and at 45 deg, four ways:

- ``as tested``: as `python docs/make_results.py` simulates them;
- ``no gravity`` (``tactoflow sim ... --gravity 0,0,0``): the body does not sag under its
  weight. The default cantilever already hangs bent at zero pressure, where the rest frames
  (hence R0) are recorded, so the sensor cannot see that sag, while the ground truth has it;
- ``no hysteresis`` (``--sensor hysteresis_mix=0``): the patch without its play operator;
- ``neither, no creep`` (``--gravity 0,0,0 --sensor hysteresis_mix=0 --sensor creep_ln=0``).

Only the test robots change: the checkpoint is the one given (trained on the rig, whose
sensor keeps its hysteresis and creep). Each set is scored by `tactoflow eval` with the
continuation propagator, and the table gives the full-body IoU and bending error per robot,
and the share of the true bend change the prediction reaches over the first third of the
ramp (1: all of it). Deterministic; about 8 min on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ASSETS = ROOT.parent / "shared" / "assets" / "robots"
VARIANTS = {
    "as tested": [],
    "no gravity": ["--gravity", "0,0,0"],
    "no hysteresis": ["--sensor", "hysteresis_mix=0"],
    "neither, no creep": ["--gravity", "0,0,0", "--sensor", "hysteresis_mix=0", "--sensor", "creep_ln=0"],
}
MOUNTS = {"rows along the body": [], "45 deg": ["--patch-angle", "45"]}


def _run(args: list[str]) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "tactoflow.cli", *args], cwd=ROOT, capture_output=True, text=True, env=env)
    if proc.returncode not in (0, 1):
        sys.exit(f"failed ({proc.returncode}): tactoflow {' '.join(args)}\n{proc.stderr}")


def _early_share(gt: np.ndarray, pred: np.ndarray) -> float:
    """Least-squares share of the true bend change predicted over the first third of the ramp."""
    n = max(2, gt.size // 3)
    dg, dp = gt[:n] - gt[0], pred[:n] - pred[0]
    return float(dp @ dg / max(dg @ dg, 1e-9))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="checkpoints/gat_small", help="deformer checkpoint (default the shipped GAT)")
    ap.add_argument("--pipeline", default="pipelines/ablation/propagator_continuation.yaml", help="pipeline to score")
    ap.add_argument("--points", type=int, default=5000, help="Gaussians per robot (docs/results.md: 5000)")
    ap.add_argument("--work", default=str(ROOT / "build" / "bend_sources"), help="scratch folder")
    ap.add_argument("--jobs", type=int, default=2, help="processes at once (one torch thread each)")
    args = ap.parse_args()
    stl = ASSETS / "pneunet_bending.stl"
    if not stl.is_file():
        sys.exit(f"{stl} is missing: this benchmark needs the shared assets (../shared/assets/robots)")
    robots = {"pneunet_bend": ["pneunet-bend"],
              "stl_pneunet_bend": ["robot", "--robot", str(stl), "--motion", "bend"]}
    work = Path(args.work)
    sims, evals = [], []
    for vi, extra in enumerate(VARIANTS.values()):
        for mi, mount in enumerate(MOUNTS.values()):
            folder = work / f"v{vi}m{mi}"
            folder.mkdir(parents=True, exist_ok=True)
            files = []
            for name, scene in robots.items():
                files.append(folder / f"{name}.mcap")
                sims.append(["sim", *scene, "--out", str(files[-1]), "--points", str(args.points), *mount, *extra])
            evals.append(["eval", args.pipeline, *[a for f in files for a in ("--data", str(f))],
                          "--set", f"deformer.checkpoint={args.checkpoint}", "--out", str(folder / "eval"), "--json"])
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        list(pool.map(_run, sims))
        list(pool.map(_run, evals))

    print(f"checkpoint {args.checkpoint}, pipeline {args.pipeline}; full body; bending error in deg; "
          "early: share of the true bend change predicted over the first third of the ramp")
    print("| test robots | mount | IoU | bend err | PneuNet preset: bend err, early | pneunet_bending.stl: bend err, early |")
    print("|---|---|---|---|---|---|")
    for vi, variant in enumerate(VARIANTS):
        for mi, mount in enumerate(MOUNTS):
            res = json.loads((work / f"v{vi}m{mi}" / "eval" / "results.json").read_text())
            if res.get("partial"):
                sys.exit(f"{work / f'v{vi}m{mi}' / 'eval'}: partial results; run again")
            cells = []
            for key in ("robot/pneunet/bend", "robot/pneunet_bending/bend"):
                pf = res["per_frame"][key]
                gt, pred = np.asarray(pf["bend_gt_deg"]), np.asarray(pf["bend_pred_deg"])
                cells.append(f"{np.mean(pf['bend_err_deg']):.1f}, {_early_share(gt, pred):.2f}")
            print(f"| {variant} | {mount} | {res['average_full']['iou/full']:.3f} | "
                  f"{res['angle_errors']['bending_err_deg']:.2f} | {cells[0]} | {cells[1]} |")


if __name__ == "__main__":
    main()
