"""How much of a beam's twist a linear read of the patch carries, within one body and across bodies.

    python benchmarks/linear_probe.py [--motion twist|bend] [--test box30x16] [--config configs/train_beams.yaml]

Needs `tactoflow sim beam-train --points 5000 --out data/beam-train/`. For each of the beam rig's
patch angles, a ridge map from the 100 preprocessed taxels (plus a constant) to the config's cage
labels is fitted on the sequences of that angle (both directions) of: the test beam alone; all five
beams; the four other beams. Each is scored on the test beam's two sequences with deformer_gain.py's
least-squares gain and cosine (1: the labels' amount). A map fitted on one body reads that body's
twist; where the fit over several bodies reads less of it, the same patch reading stands for
different labels on different bodies (docs/training.md, "A validation split for the beam rig").
No timing; deterministic for a dataset.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from deformer_gain import gains  # noqa: E402

ANGLES = ("+00", "+30", "+60", "+90", "-30", "-60")


def ridge(xs: list[np.ndarray], ys: list[np.ndarray], rel: float = 1e-3) -> np.ndarray:
    """[features + 1, outputs] ridge weights (a constant column appended), penalty ``rel`` x the mean diagonal."""
    x = np.hstack([np.concatenate(xs), np.ones((sum(len(a) for a in xs), 1))])
    gram = x.T @ x
    return np.linalg.solve(gram + rel * np.trace(gram) / len(gram) * np.eye(len(gram)), x.T @ np.concatenate(ys))


def main() -> None:
    from tactoflow.commands.train import cage_labels, load_train_config, preprocess_frames, sequence_cage
    from tactoflow.sim.bodies import BEAMS
    from tactoflow.sim.dataset import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motion", choices=("twist", "bend"), default="twist")
    ap.add_argument("--test", default="box30x16", choices=sorted(BEAMS), help="the beam scored")
    ap.add_argument("--data", default=str(ROOT / "data" / "beam-train"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_beams.yaml"), help="preprocess, cage, labels")
    args = ap.parse_args()
    cfg = load_train_config(args.config)
    data = {}
    for body in BEAMS:
        for a in ANGLES:
            for d in "pn":
                path = Path(args.data) / f"beam_{body}_{args.motion}{d}_angle{a}.mcap"
                if not path.is_file():
                    sys.exit(f"linear_probe.py: {path} not found; run `tactoflow sim beam-train --points 5000 "
                             f"--out {args.data}/` first")
                seq = load_dataset(path)
                x = preprocess_frames(seq, cfg["preprocess"]).reshape(seq.n_frames, -1).astype(np.float64)
                y, _ = cage_labels(seq, sequence_cage(seq, cfg["cage"]), cfg["labels"])
                data[(body, a, d)] = (x, y.reshape(len(y), -1).astype(np.float64))
    fits = {f"{args.test} alone": [args.test], "all five": list(BEAMS),
            "the other four": [b for b in BEAMS if b != args.test]}
    print(f"| patch angle | fitted on | {args.motion}p: gain, cosine | {args.motion}n: gain, cosine |\n|---|---|---|---|")
    for a in ANGLES:
        for label, bodies in fits.items():
            w = ridge(*zip(*[data[(b, a, d)] for b in bodies for d in "pn"]))
            cells = []
            for d in "pn":
                x, y = data[(args.test, a, d)]
                p = np.hstack([x, np.ones((len(x), 1))]) @ w
                g = gains(p.reshape(len(p), -1, 3), y.reshape(len(y), -1, 3))
                cells.append(f"{g['gain']:.2f}, {g['cosine']:.2f}")
            print(f"| {a} | {label} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
