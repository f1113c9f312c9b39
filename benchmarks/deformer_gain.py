"""How much of each sequence's cage motion a deformer predicts: gain and cosine against the labels.

    python benchmarks/deformer_gain.py [--checkpoint checkpoints/gat_small] [--config configs/train_small.yaml] DATA.mcap ...

For each sequence: the frames through the config's preprocess chain, the checkpoint's cage
prediction, and the cage labels the config fits to the ground truth (as `tactoflow train`
does). Over the frames whose label norm is at least 30 % of the sequence's largest, it prints
the least-squares gain (p . y / y . y: 1 predicts the labels' amount, 0 none, < 0 the wrong
sign), the cosine of prediction and labels, and the gain per cage-local axis (u, v along the
patch, w along its normal). No timing; deterministic for a checkpoint and a file.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def gains(pred: np.ndarray, lab: np.ndarray, share: float = 0.3) -> dict:
    """pred, lab [T, C, 3] -> gain, cosine and per-axis gains over the frames with |lab| >= share * max."""
    mag = np.linalg.norm(lab.reshape(len(lab), -1), axis=1)
    sel = mag >= share * mag.max()
    p, y = pred[sel], lab[sel]
    flat_p, flat_y = p.reshape(-1), y.reshape(-1)
    out = {"frames": int(sel.sum()),
           "gain": float(flat_p @ flat_y / (flat_y @ flat_y)),
           "cosine": float(flat_p @ flat_y / (np.linalg.norm(flat_p) * np.linalg.norm(flat_y)))}
    for a, name in enumerate("uvw"):
        pa, ya = p[..., a].reshape(-1), y[..., a].reshape(-1)
        out[f"gain_{name}"] = float(pa @ ya / max(ya @ ya, 1e-12))
    return out


def main() -> None:
    import torch

    from tactoflow.commands.train import cage_labels, load_train_config, preprocess_frames, sequence_cage
    from tactoflow.learn.checkpoint import load_checkpoint
    from tactoflow.sim.dataset import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="+", help="dataset MCAPs (tactoflow sim)")
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "gat_small"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_small.yaml"),
                    help="training config: its preprocess, cage and labels sections")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_train_config(args.config)
    model, _ = load_checkpoint(args.checkpoint)
    print("| sequence | file | frames | gain | cosine | gain u / v / w |")
    print("|---|---|---|---|---|---|")
    for path in args.data:
        seq = load_dataset(path)
        x = preprocess_frames(seq, cfg["preprocess"])
        y, _ = cage_labels(seq, sequence_cage(seq, cfg["cage"]), cfg["labels"])
        with torch.inference_mode():
            p = torch.cat([model(torch.from_numpy(x[i:i + 64]), None) for i in range(0, len(x), 64)]).numpy()
        if p.shape != y.shape:
            sys.exit(f"{path}: the checkpoint predicts {p.shape[1:]}, the labels are {y.shape[1:]}; use a cage model "
                     "(gat or mlp) and the config it was trained with")
        g = gains(p, y)
        print(f"| {seq.name} | {Path(path).name} | {g['frames']} | {g['gain']:.2f} | {g['cosine']:.2f} | "
              f"{g['gain_u']:.2f} / {g['gain_v']:.2f} / {g['gain_w']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
