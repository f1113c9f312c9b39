"""``tactoflow fit-strain``: fit a strain readout (tactoflow.learn.strain) on simulated datasets of
bodies with an axis (the beam rig), for a deformer's ``strain_readout`` parameter."""

from __future__ import annotations

import argparse
import sys

#: the continuation propagator's axis and the body's own may differ this much (deg) in a training sequence
MAX_AXIS_OFF_DEG = 10.0


def cmd_fit_strain(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    import numpy as np

    from tactoflow.commands.train import (_err, dataset_files, label_displacements, load_train_config, preprocess_frames,
                                          sequence_cage)
    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.continuation import ContinuationPropagator, end_rates
    from tactoflow.learn.strain import StrainReadout, mount_deg
    from tactoflow.sim.dataset import body_axis_deg, load_dataset

    cfg = load_train_config(args.config)
    noise = float(cfg["train"].get("noise_std", 0.05)) if args.noise is None else float(args.noise)
    for d in [*args.data, *args.val]:  # the shared loader's hint names the fabric rig, which has no axis to fit on
        if not Path(d).exists():
            raise TactoflowError(f"{d}: dataset not found; simulate bodies with an axis with `tactoflow sim "
                                 f"{'beam-val' if d in args.val else 'beam-train'} --points 5000 --out "
                                 f"{d if str(d).endswith('/') else d + '/'}`")
    files = dataset_files(list(args.data))
    val_files = dataset_files(list(args.val)) if args.val else []
    propagator = ContinuationPropagator(span=args.span)  # a bad span is its own one-line error, not the body's

    def read(path):
        """A sequence -> (the sequence, its mount, preprocessed frames [T, H, W], its body's rates [T, 2])."""
        seq = load_dataset(path)
        x = preprocess_frames(seq, cfg["preprocess"])
        try:
            prop = propagator.bind(np.asarray(seq.canonical_points), sequence_cage(seq, cfg["cage"]))
        except TactoflowError as e:
            raise _err(str(path), f"the continuation propagator cannot follow this body's axis ({e}); fit on bodies "
                                  "with an axis (tactoflow sim beam-train)") from None
        mount = mount_deg(body_axis_deg(seq))
        off = abs((prop.axis_angle_deg - mount + 90.0) % 180.0 - 90.0)
        if off > MAX_AXIS_OFF_DEG:  # a sheet: the propagator falls back to a cage axis, not the body's
            raise _err(str(path), f"the continuation propagator follows an axis {off:.0f} deg off this body's axis "
                                  f"({mount:g} deg in the patch frame): not a body with an axis of its own (a sheet?); "
                                  "fit on bodies with an axis (tactoflow sim beam-train)")
        r = np.stack(end_rates(prop.body_frames(label_displacements(seq, cfg["labels"]["frame"]))[2]), 1)
        n = min(len(x), len(r))
        return seq, mount, x[:n], r[:n]

    frames: dict[float, list] = {}
    rates: dict[float, list] = {}
    t0 = time.perf_counter()
    for i, path in enumerate(files):
        seq, mount, x, r = read(path)
        frames.setdefault(mount, []).append(x)
        rates.setdefault(mount, []).append(r)
        print(f"[{i + 1}/{len(files)}] {path}: {seq.name}, body axis {mount:g} deg, {seq.n_frames} frames, largest "
              f"bending / twist rate {np.abs(r[:, 0]).max() * 1e3:.1f} / {np.abs(r[:, 1]).max() * 1e3:.1f} e-3/mm", flush=True)
    readout = StrainReadout.fit(frames, rates, noise, features=args.features, info={
        "config": str(args.config), "datasets": [str(d) for d in args.data], "span": int(args.span),
        "preprocess": cfg["preprocess"], "cage": cfg["cage"], "units": "1/mm (bending, twist)"})
    st, js = readout.save(args.out)
    print(f"fitted {len(files)} sequence(s) at {len(frames)} mount(s) ({', '.join(f'{a:g}' for a in sorted(frames))} deg) "
          f"in {time.perf_counter() - t0:.1f} s; wrote {st} and {js}")
    _in_sample(readout)
    if val_files:
        _validate(readout, [read(p) for p in val_files])
    return 0


def _in_sample(readout) -> None:
    """Each mount's in-sample gain on the rates its sequences move, and a note naming the mounts where the
    patch barely carries one (StrainReadout.weak_rates)."""
    from tactoflow.learn.strain import RATES

    print("| mount (deg) | " + " | ".join(f"in-sample gain, {r}" for r in RATES) + " |\n|---|" + "---|" * len(RATES))
    for a in readout.angles_deg:
        g = readout.gain_at(a)
        print(f"| {a:g} | " + " | ".join(f"{g[r]:.2f}" if r in g else "-" for r in RATES) + " |")
    for note in filter(None, (readout.weak_rates(a) for a in readout.angles_deg)):
        print(f"note: {note}")


def _validate(readout, seqs) -> None:
    """Per held-out sequence and pooled per mount: the readout's gain on its motion's rate (least squares,
    1: the right amount) and its mean absolute error (1e-3 / mm)."""
    import numpy as np

    from tactoflow.learn.strain import RATES, rate_gain

    rows: dict[tuple[float, str], list] = {}
    print("| held-out sequence | mount (deg) | rate | gain | MAE (1e-3/mm) |\n|---|---|---|---|---|")
    for seq, mount, x, r in seqs:
        i = 1 if seq.motion == "twist" else 0
        p, y = readout.predict(x, mount)[:, i], r[:, i]
        gain, mae = rate_gain(p, y), float(np.mean(np.abs(p - y))) * 1e3
        rows.setdefault((mount, RATES[i]), []).append((gain, mae))
        print(f"| {seq.name} | {mount:g} | {RATES[i]} | {gain:.2f} | {mae:.2f} |")
    print("\n| mount (deg) | rate | sequences | mean gain | mean MAE (1e-3/mm) |\n|---|---|---|---|---|")
    for (mount, what), v in sorted(rows.items()):
        g, e = np.array(v).T
        print(f"| {mount:g} | {what} | {len(v)} | {g.mean():.2f} | {e.mean():.2f} |")
    allv = np.array([x for v in rows.values() for x in v])
    print(f"held out: {len(allv)} sequence(s), mean |gain - 1| {np.abs(allv[:, 0] - 1).mean():.3f}, "
          f"mean MAE {allv[:, 1].mean():.2f} e-3/mm")


def add_commands(sub) -> None:
    from tactoflow.learn.strain import FEATURES

    p = sub.add_parser(
        "fit-strain", help="fit a strain readout: the beyond-cage bending and twist rates, read from the patch",
        description="Fit a linear readout from the preprocessed taxels to the bending and twist rates the continuation "
                    "propagator carries past the cage, one map per mount of the data (the body axis in the patch "
                    "frame), on datasets of bodies with an axis (`tactoflow sim beam-train`). A deformer with "
                    "strain_readout: NAME stamps these rates on its cage messages; the continuation propagator with "
                    "strain: message carries them (docs/training.md, \"A strain readout\").",
        epilog="example (checkpoints/strain_beams12qr: the beam rig at 12 mounts, 15 deg apart, its bending beams also\n"
               "with a strain-limiting layer 1 mm inside the patch face, read with quad_roots features, scored on beam-val;\n"
               "about 45 min of simulation; --features quad_sqrt gives checkpoints/strain_beams12qs, quad strain_beams12q,\n"
               "abs strain_beams12sl):\n"
               "  A15=--angles=15,45,75,-15,-45,-75; SL=\"--motion bend --neutral-offset 1\"\n"
               "  tactoflow sim beam-train --points 1500 --out data/beam-train/\n"
               "  tactoflow sim beam-train $A15 --points 1500 --out data/beam-train15/\n"
               "  tactoflow sim beam-train $SL --points 1500 --out data/beam-train-sl1/\n"
               "  tactoflow sim beam-train $SL $A15 --points 1500 --out data/beam-train15-sl1/\n"
               "  tactoflow sim beam-val --points 1500 --out data/beam-val/\n"
               "  tactoflow sim beam-val $SL --points 1500 --out data/beam-val-sl1/\n"
               "  tactoflow fit-strain --data data/beam-train/ --data data/beam-train15/ --data data/beam-train-sl1/ \\\n"
               "      --data data/beam-train15-sl1/ --config configs/train_beams.yaml --features quad_roots \\\n"
               "      --val data/beam-val/ --val data/beam-val-sl1/ --out checkpoints/strain_beams12qr\n"
               "  tactoflow eval pipelines/ablation/strain_continuation.yaml --data TEST.mcap\n",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", action="append", required=True, metavar="DIR_OR_MCAP", help="dataset folder or file (repeat)")
    p.add_argument("--config", required=True, metavar="CONFIG.yaml",
                   help="training config whose preprocess, cage and labels.frame the readout uses (the deformer's)")
    p.add_argument("--out", required=True, metavar="NAME", help="writes NAME.safetensors and NAME.json")
    p.add_argument("--noise", type=float, help="input noise penalty, x each taxel's std (default: the config's train.noise_std)")
    p.add_argument("--features", choices=FEATURES, default="linear",
                   help="what the ridge reads: each taxel's value (linear, default); its value and magnitude (abs); or "
                        "those and the signed squares of the patch's row and column means (quad); or quad and the "
                        "signed square roots of the same means (quad_sqrt); or quad_sqrt and their signed fourth "
                        "roots (quad_roots)")
    p.add_argument("--val", action="append", default=[], metavar="DIR_OR_MCAP",
                   help="held-out datasets (tactoflow sim beam-val) to score the fitted readout on: gain and mean "
                        "absolute error of each sequence's rate (repeat)")
    p.add_argument("--span", type=int, default=7, help="slabs over which the end strain is measured (the propagator's span)")
    p.set_defaults(func=cmd_fit_strain)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run it as `tactoflow fit-strain`")
