"""Rate or cage: how much of a test robot's bend or twist a linear read of the patch, fitted on
the beam rig, carries past the cage, read through the cage labels or as the rate itself.

    python benchmarks/rate_route.py [--mount rows|45] [--noise 0.05]

Needs `tactoflow sim beam-train --points 5000 --out data/beam-train/` and the test robots of
`python docs/make_results.py --points 5000` (build/results/test/ with the patch's rows along the
body, build/results/test45/ at 45 deg). For each test robot, a ridge map from the preprocessed
taxels (plus a constant) is fitted on the beam-train sequences of the robot's motion at the
mount's patch angles (rows: 0 deg; 45: +30 and +60 deg, both directions, all five beams). Its
penalty is what the training's input noise costs a linear map in expectation (``--noise`` x each
taxel's standard deviation, `train.noise_std`). Two targets:

- **cage**: the beams' cage labels (the config's, as `tactoflow train` fits them); the robot's
  predicted cage is read by the continuation propagator's slabs, the strain it carries beyond
  the cage (deformer_gain.py's `slab_rates`);
- **rate**: that strain itself, read from the beams' ground-truth motion (`body_slab_rates`).

Each is scored against the robot's own slab rate (its ground truth, the rate a perfect cage
gives): the least-squares gain over the frames where the rate is at least 30 % of its largest,
and the share at six frames of the ramp. The robot's own labels through the slabs are printed
as a reference. No network, no timing; deterministic for the data (docs/training.md, "A
validation split for the beam rig").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from deformer_gain import body_slab_rates, gain, slab_rates  # noqa: E402

from tactoflow.learn.strain import noise_ridge  # noqa: E402

MOUNTS = {"rows": ("test", ("+00",)), "45": ("test45", ("+30", "+60"))}
FRAMES = (28, 57, 85, 114, 142, 171)  # of the 172-frame pressure ramp (171: full pressure)


def main() -> None:
    from tactoflow.commands.train import cage_labels, label_displacements, load_train_config, preprocess_frames, sequence_cage
    from tactoflow.geometry.continuation import ContinuationPropagator
    from tactoflow.sim.bodies import BEAMS
    from tactoflow.sim.dataset import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mount", choices=sorted(MOUNTS), default="45", help="rows: the patch's rows along the body")
    ap.add_argument("--noise", type=float, default=0.05, help="input noise, x each taxel's std (train.noise_std)")
    ap.add_argument("--data", default=str(ROOT / "data" / "beam-train"))
    ap.add_argument("--tests", default=str(ROOT / "build" / "results"), help="the folder of test/ and test45/")
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_beams.yaml"), help="preprocess, cage, labels")
    args = ap.parse_args()
    if not args.noise >= 0:
        sys.exit(f"rate_route.py: --noise {args.noise} is not valid; give a share of each taxel's std >= 0")
    cfg = load_train_config(args.config)
    folder, angles = MOUNTS[args.mount]
    tests = sorted((Path(args.tests) / folder).glob("*.mcap"))
    if not tests:
        sys.exit(f"rate_route.py: no test robots in {Path(args.tests) / folder}; run `python docs/make_results.py "
                 f"--points 5000` first (or pass --tests)")

    def read(seq):
        """(taxels [T, 100], cage labels [T, 3C], the bound continuation, body slab rates (bend, twist) [T, 2])."""
        x = preprocess_frames(seq, cfg["preprocess"]).reshape(seq.n_frames, -1).astype(np.float64)
        cage = sequence_cage(seq, cfg["cage"])
        y, _ = cage_labels(seq, cage, cfg["labels"])
        prop = ContinuationPropagator().bind(np.asarray(seq.canonical_points), cage)
        rates = np.stack(body_slab_rates(prop, label_displacements(seq, cfg["labels"]["frame"])), 1)
        return x, y.reshape(len(y), -1).astype(np.float64), prop, rates - rates[0]

    beams = {}
    print(f"| robot | motion | robot's labels: gain | cage route: gain | shares at frames {', '.join(map(str, FRAMES))} "
          f"| rate route: gain | shares |\n|---|---|---|---|---|---|---|")
    for path in tests:
        seq = load_dataset(path)
        if seq.motion not in beams:
            files = [Path(args.data) / f"beam_{b}_{seq.motion}{d}_angle{a}.mcap" for b in BEAMS for a in angles for d in "pn"]
            for f in files:
                if not f.is_file():
                    sys.exit(f"rate_route.py: {f} not found; run `tactoflow sim beam-train --points 5000 --out {args.data}/` first")
            beams[seq.motion] = [read(load_dataset(f)) for f in files]
        train = beams[seq.motion]
        c = 0 if seq.motion == "bend" else 1
        x_train = np.concatenate([t[0] for t in train])
        w_cage = noise_ridge(x_train, np.concatenate([t[1] for t in train]), args.noise)
        w_rate = noise_ridge(x_train, np.concatenate([t[3][:, c:c + 1] for t in train]), args.noise)
        x, y, prop, body = read(seq)
        body = body[:, c]
        xa = np.hstack([x, np.ones((len(x), 1))])

        def through_slabs(field):
            r = slab_rates(prop, field.reshape(len(field), -1, 3))[c]
            return r - r[0]

        routes = {"cage": through_slabs(xa @ w_cage), "rate": (xa @ w_rate)[:, 0] - (xa @ w_rate)[0, 0]}
        cells = [f"{gain(r, body):.2f} | " + " / ".join(f"{r[i] / body[i]:.2f}" for i in FRAMES if i < len(r))
                 for r in routes.values()]
        print(f"| {seq.name} | {seq.motion} | {gain(through_slabs(y), body):.2f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
