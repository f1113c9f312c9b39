"""Where the test robots' angle error comes from: the cage, the rates carried along the body, or how they are carried.

    python benchmarks/angle_error_sources.py [--checkpoint checkpoints/gat_beams] [--readout checkpoints/strain_beams12qr]
        [--figure PNG] [DATA.mcap ...]

For each test sequence (default: the ones `python docs/make_results.py` simulates, both mounts),
the continuation propagator moves the robot's Gaussians from a cage and two rates (bending
and twist, 1 / mm), each from one of three places, and the table gives the motion's angle
error (bending on the bending robots, twist on the twisting ones; deg, mean over every
``--every``-th frame):

- the cage: ``labels`` (fitted by least squares to the ground truth inside the cage through the
  inner IDW, as `tactoflow labels` does: a perfect deformer) or ``deformer`` (the checkpoint's
  prediction from the preprocessed frames);
- the rates: ``cage`` (what the continuation's slabs read from that cage, the shipped default),
  ``readout`` (the strain readout's, from the same frames) or ``body`` (what the slabs read from
  the Gaussians' own ground-truth motion: a perfect rate);
- how they are carried (``carry``): past the cage's ends, or along the whole ``body`` from the
  cage's middle slab (ContinuationPropagator, module docstring, step 5).

Also per sequence: the readout's mean absolute rate error (1e-3 / mm) and its least-squares
gain on the body's rate (changes from the first frame; 1: the right amount), both of the motion's own
rate, and the mean absolute error of the other rate (a bend read on a twisting robot, a twist on a
bending one: with ``carry`` body it bends or twists the whole body). The frames go
through the config's preprocess chain without the pipeline's EMA, so the "deformer, readout"
cells differ slightly from `tactoflow eval`'s. ``--figure PNG`` plots each sequence's rate, the body's
and the readout's, frame by frame (docs/images/angle_error_sources_rates_qr.png; _qs.png is
strain_beams12qs's, _quad.png strain_beams12q's, angle_error_sources_rates.png strain_beams12sl's).
Deterministic; under a minute on 2 cores (43 s measured).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_propagators import oracle_labels  # noqa: E402

#: (cage, rates, carry) of each column
VARIANTS = (("labels", "cage", "ends"), ("labels", "body", "body"), ("deformer", "cage", "ends"),
            ("deformer", "readout", "ends"), ("deformer", "readout", "body"), ("deformer", "body", "ends"),
            ("deformer", "body", "body"))


def rate_gain(pred: np.ndarray, body: np.ndarray) -> float:
    """Least-squares gain of a rate on the body's, both as changes from the first frame."""
    from tactoflow.learn.strain import rate_gain as ls_gain

    return ls_gain(pred - pred[0], body - body[0])


def main() -> None:
    import torch

    from tactoflow.commands.train import load_train_config, preprocess_frames
    from tactoflow.geometry.cage import load_cage
    from tactoflow.geometry.continuation import ContinuationPropagator, end_rates
    from tactoflow.learn.checkpoint import load_checkpoint
    from tactoflow.learn.strain import StrainReadout
    from tactoflow.metrics import bending_angle, twist_angle
    from tactoflow.sim.dataset import body_axis_deg, load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="*", help="test sequences (default build/results/test/*.mcap and test45/*.mcap)")
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "gat_beams"), help="cage deformer checkpoint")
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_beams.yaml"),
                    help="its training config (the preprocess chain)")
    ap.add_argument("--readout", default=str(ROOT / "checkpoints" / "strain_beams12qr"), help="strain readout (fit-strain)")
    ap.add_argument("--cage", default=str(ROOT / "checkpoints" / "fabric_cage.json"), help="cage template")
    ap.add_argument("--every", type=int, default=4, help="score every n-th frame")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--figure", metavar="PNG", help="also plot the body's and the readout's rate of each sequence")
    args = ap.parse_args()
    files = [Path(p) for p in args.data] or sorted((ROOT / "build" / "results" / "test").glob("*.mcap")) + sorted(
        (ROOT / "build" / "results" / "test45").glob("*.mcap"))
    if not files:
        sys.exit("no test sequences: run `python docs/make_results.py --quick` first or pass MCAP files")
    if args.every < 1:
        sys.exit(f"--every {args.every}: give a positive integer")
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        sys.exit(f"{missing[0]}: no such test sequence; simulate the test robots with `python docs/make_results.py "
                 "--points 5000` (build/results/test*/) or pass MCAP files from `tactoflow sim`")
    torch.set_num_threads(args.threads)
    cfg = load_train_config(args.config)
    model, _ = load_checkpoint(args.checkpoint)
    readout = StrainReadout.load(args.readout)
    template = load_cage(args.cage)
    head = " | ".join(f"{c}, {r}, {k}" for c, r, k in VARIANTS)
    print(f"| sequence | mount | {head} | readout MAE (1e-3/mm) | readout gain | other rate's MAE (1e-3/mm) |")
    print("|---|---|" + "---|" * len(VARIANTS) + "---|---|---|")
    pooled: dict[tuple, list] = {}
    curves = []  # (sequence, mount, rate name, body's rate, readout's) for --figure
    for f in files:
        ds = load_dataset(f)
        gt, cage, rest, labels = oracle_labels(ds, template)  # a perfect deformer's cage
        x = preprocess_frames(ds, cfg["preprocess"])
        axis = body_axis_deg(ds)
        ax = torch.full((len(x),), axis) if getattr(model, "axis_input", False) else None
        with torch.inference_mode():
            p = torch.cat([model(torch.from_numpy(x[i:i + 64]), None, None if ax is None else ax[i:i + 64])
                           for i in range(0, len(x), 64)]).numpy()
        if p.shape[1:] != labels.shape[1:]:
            sys.exit(f"{f}: the checkpoint predicts {p.shape[1:]} cage displacements, the cage has {labels.shape[1:]}; "
                     "use a cage model (gat or mlp) for this cage")
        n = min(len(x), len(gt))
        cages = {"labels": labels[:n], "deformer": (p[:n].astype(np.float64) @ cage.rotation.T)}
        props = {c: ContinuationPropagator(carry=c).bind(rest, cage) for c in ("ends", "body")}
        body = np.stack(end_rates(props["ends"].body_frames(gt[:n] - rest[None])[2]), 1)
        rates = {"readout": readout.predict(x[:n], axis), "body": body}
        bend = ds.motion == "bend"
        angle = (lambda q: bending_angle(q, canonical=rest)) if bend else (lambda q: twist_angle(q, canonical=rest))
        truth = {t: angle(gt[t]) for t in range(0, n, args.every)}
        cells = []
        for c, r, k in VARIANTS:
            err = [abs(angle(rest + props[k].propagate(cages[c][t], strain=None if r == "cage" else rates[r][t])) - truth[t])
                   for t in truth]
            cells.append(float(np.mean(err)))
        i = 0 if bend else 1
        mae = float(np.mean(np.abs(rates["readout"][:, i] - body[:, i]))) * 1e3
        cross = float(np.mean(np.abs(rates["readout"][:, 1 - i] - body[:, 1 - i]))) * 1e3  # a bend read on a twister
        mount = "rows" if abs(((axis + 90.0) % 180.0) - 90.0) < 1e-6 else f"{axis:g} deg"
        curves.append((ds.name, mount, ("bending", "twist")[i], body[:, i], rates["readout"][:, i]))
        for j, v in enumerate(cells):
            pooled.setdefault((mount, "bend" if bend else "twist", j), []).append(v)
        print(f"| {ds.name} | {mount} | " + " | ".join(f"{v:.2f}" for v in cells)
              + f" | {mae:.2f} | {rate_gain(rates['readout'][:, i], body[:, i]):.2f} | {cross:.2f} |", flush=True)
    print()
    print(f"| mount | motion | {head} |")
    print("|---|---|" + "---|" * len(VARIANTS))
    for mount, motion in sorted({(m, mo) for m, mo, _ in pooled}):
        print(f"| {mount} | {motion} | " + " | ".join(f"{np.mean(pooled[(mount, motion, j)]):.2f}"
                                                   for j in range(len(VARIANTS))) + " |")
    if args.figure:
        _figure(Path(args.figure), curves, Path(args.readout).name)


def _figure(path: Path, curves: list, readout: str) -> None:
    """One panel per sequence: the body's rate and the readout's over the frames (1e-3 / mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, len(curves))
    rows = -(-len(curves) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (name, mount, what, body, read) in zip(axes.flat, curves):
        ax.plot(body * 1e3, label="body (ground truth)", color="k")
        ax.plot(read * 1e3, label=f"readout ({readout})", color="tab:orange")
        ax.set_title(f"{name.removeprefix('robot/')}, {mount}", fontsize=9)
        ax.set_xlabel("frame")
        ax.set_ylabel(f"{what} rate (1e-3 / mm)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(curves):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
