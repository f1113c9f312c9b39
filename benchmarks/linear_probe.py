"""How much of a beam's twist a linear read of the patch carries, within one body and across bodies.

    python benchmarks/linear_probe.py [--motion twist|bend] [--test box30x16] [--config configs/train_beams.yaml]

Needs `tactoflow sim beam-train --points 5000 --out data/beam-train/`. For each of the beam rig's
patch angles, a ridge map from the 100 preprocessed taxels (plus a constant) to the config's cage
labels is fitted on the sequences of that angle (both directions) of: the test beam alone; all five
beams; the four other beams. Each is scored on the test beam's two sequences with deformer_gain.py's
least-squares gain and cosine (1: the labels' amount), three ways:
- the cage labels, every node;
- the cage labels on the test beam's own nodes only (those its Gaussians in the cage bind to
  through the labels' IDW: what the propagators read);
- the motion's rate (`actuation`: the imposed twist or bend rate as a share of the rig's maximum,
  one rate for every beam), fitted by the same ridge as one more output.
A map fitted on one body reads that body's twist; where the fit over several bodies reads less of
its labels but all of its rate, one patch reading stands for one rate and for different cage labels
on different bodies (docs/training.md, "A validation split for the beam rig").
No timing; deterministic for a dataset.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from deformer_gain import gain, gains  # noqa: E402

ANGLES = ("+00", "+30", "+60", "+90", "-30", "-60")


def ridge(xs: list[np.ndarray], ys: list[np.ndarray], rel: float = 1e-3) -> np.ndarray:
    """[features + 1, outputs] ridge weights (a constant column appended), penalty ``rel`` x the mean diagonal."""
    x = np.hstack([np.concatenate(xs), np.ones((sum(len(a) for a in xs), 1))])
    gram = x.T @ x
    return np.linalg.solve(gram + rel * np.trace(gram) / len(gram) * np.eye(len(gram)), x.T @ np.concatenate(ys))


def scores(pred: np.ndarray, lab: np.ndarray, own: np.ndarray) -> dict:
    """pred, lab [T, 3 C + 1] (cage labels, then the rate), own: the body's node indices ->
    gain and cosine of the labels, gain of the labels on ``own``, gain of the rate."""
    p3, y3 = pred[:, :-1].reshape(len(pred), -1, 3), lab[:, :-1].reshape(len(lab), -1, 3)
    g = gains(p3, y3)
    return {"gain": g["gain"], "cosine": g["cosine"], "gain_own": gains(p3[:, own], y3[:, own])["gain"],
            "gain_rate": gain(pred[:, -1], lab[:, -1])}


def main() -> None:
    from tactoflow.commands.train import cage_labels, load_train_config, preprocess_frames, sequence_cage
    from tactoflow.geometry.propagators import IDWPropagator
    from tactoflow.sim.bodies import BEAMS
    from tactoflow.sim.dataset import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motion", choices=("twist", "bend"), default="twist")
    ap.add_argument("--test", default="box30x16", choices=sorted(BEAMS), help="the beam scored")
    ap.add_argument("--data", default=str(ROOT / "data" / "beam-train"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_beams.yaml"), help="preprocess, cage, labels")
    args = ap.parse_args()
    cfg = load_train_config(args.config)
    data, nodes = {}, {}
    lab = cfg["labels"]
    for body in BEAMS:
        for a in ANGLES:
            for d in "pn":
                path = Path(args.data) / f"beam_{body}_{args.motion}{d}_angle{a}.mcap"
                if not path.is_file():
                    sys.exit(f"linear_probe.py: {path} not found; run `tactoflow sim beam-train --points 5000 "
                             f"--out {args.data}/` first")
                seq = load_dataset(path)
                x = preprocess_frames(seq, cfg["preprocess"]).reshape(seq.n_frames, -1).astype(np.float64)
                cage = sequence_cage(seq, cfg["cage"])
                y, _ = cage_labels(seq, cage, lab)
                rate = np.asarray(seq.actuation, np.float64)[:, None]
                data[(body, a, d)] = (x, np.hstack([y.reshape(len(y), -1).astype(np.float64), rate]))
                if (body, a) not in nodes:  # the nodes the body's Gaussians in the cage bind to
                    rest = np.asarray(seq.canonical_points, np.float64)
                    binding = IDWPropagator(k=int(lab["k"]), eps=float(lab["eps"])).bind(rest[cage.contains(rest)],
                                                                                       cage).binding
                    nodes[(body, a)] = np.unique(np.asarray(binding.index))
    fits = {f"{args.test} alone": [args.test], "all five": list(BEAMS),
            "the other four": [b for b in BEAMS if b != args.test]}
    m = args.motion
    print(f"| patch angle | fitted on | {m}p labels: gain, cosine | {m}n labels: gain, cosine | {m}p, {m}n labels on "
          f"the body's nodes: gain | {m}p, {m}n rate: gain |\n|---|---|---|---|---|---|")
    for a in ANGLES:
        for label, bodies in fits.items():
            w = ridge(*zip(*[data[(b, a, d)] for b in bodies for d in "pn"]))
            cells, own, rates = [], [], []
            for d in "pn":
                x, y = data[(args.test, a, d)]
                sc = scores(np.hstack([x, np.ones((len(x), 1))]) @ w, y, nodes[(args.test, a)])
                cells.append(f"{sc['gain']:.2f}, {sc['cosine']:.2f}")
                own.append(f"{sc['gain_own']:.2f}")
                rates.append(f"{sc['gain_rate']:.2f}")
            print(f"| {a} | {label} | " + " | ".join(cells) + f" | {', '.join(own)} | {', '.join(rates)} |", flush=True)


if __name__ == "__main__":
    main()
