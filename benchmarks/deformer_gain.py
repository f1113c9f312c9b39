"""How much of each sequence's cage motion a deformer predicts: gain and cosine against the labels.

    python benchmarks/deformer_gain.py [--checkpoint checkpoints/gat_small] [--config configs/train_small.yaml] DATA.mcap ...

For each sequence: the frames through the config's preprocess chain, the checkpoint's cage
prediction, and the cage labels the config fits to the ground truth (as `tactoflow train`
does). Over the frames whose label norm is at least 30 % of the sequence's largest, it prints
the least-squares gain (p . y / y . y: 1 predicts the labels' amount, 0 none, < 0 the wrong
sign), the cosine of prediction and labels, and the gain per cage-local axis (u, v along the
patch, w along its normal). No timing; deterministic for a checkpoint and a file.

With ``--curvature`` it prints instead, for 7 frames spread over each sequence, the shape of
the normal displacement w over the cage's surface layer for labels and prediction: the
least-squares fit w ~ c0 + c1 u + c2 v + a u^2 + b v^2 + c u v, as the curvatures 2a (along
u, the body's axis on a robot: a bend about v), 2b (along v) and the twist c, in 1e-3 / mm,
and the RMS of the in-plane displacements (mm). These describe the map's centre; what the
continuation propagator carries along a robot's body is the slab strain of ``--slab``.

With ``--edges`` it prints, for the same 7 frames, what the preprocessed map (no checkpoint)
reads at its edges: the mean of its two outer rows (the v edges) and of its two outer columns
(the u edges) over the central four columns / rows, each as a share of the central 4 x 4 taxels.
A bend reads weaker at the edges along it (docs/sensor_model.md, shear lag), and on a body
narrower than the patch the rows on its side faces read weaker too (docs/training.md, "Narrow
bodies").

With ``--slab`` it prints what the continuation propagator reads from the cage: the bending and
twist rates (1e-3 / mm, signed, about the body's lateral axis and about its axis) that
ContinuationPropagator carries beyond the cage (from rigid fits of slabs of Gaussians across the
body's axis: the strain over the last ``span`` slabs, the mean of both ends), from the
Gaussians' own ground-truth motion ("body": what a perfect cage would give), the labels' cage and
the prediction's, with the labels' and the prediction's shares of the body's rate where that is
at least a tenth of the body's largest (bending or twist). All are changes from the first frame,
for the same 7 frames and the frame where the body's rate peaks. The labels are a fit, not the
body: on some bodies they carry less of its motion (docs/training.md, "What the continuation
propagator reads from the cage").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from tactoflow.geometry.continuation import end_rates  # noqa: E402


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


def gain(pred: np.ndarray, body: np.ndarray, share: float = 0.3) -> float:
    """Least-squares gain of a scalar pred [T] on body [T] over the frames with |body| >= share x its
    largest (the frames :func:`gains` scores)."""
    sel = np.abs(body) >= share * np.abs(body).max()
    return float(pred[sel] @ body[sel] / (body[sel] @ body[sel]))


def surface_curvatures(field: np.ndarray, nodes_local: np.ndarray) -> dict:
    """field [C, 3] cage displacement (cage-local u, v, w), nodes_local [C, 3] -> the quadratic
    fit of w over the layer of nodes nearest the surface (local z = 0): curvatures 2a (along u),
    2b (along v) and twist c of w ~ c0 + c1 u + c2 v + a u^2 + b v^2 + c u v (1 / mm), and the
    RMS of the in-plane displacements u, v over that layer (mm)."""
    z = nodes_local[:, 2]
    layer = np.isclose(z, z[np.argmin(np.abs(z))])
    u, v = nodes_local[layer, 0], nodes_local[layer, 1]
    X = np.stack([np.ones_like(u), u, v, u * u, v * v, u * v], 1)
    coef, *_ = np.linalg.lstsq(X, field[layer, 2], rcond=None)
    rms_u, rms_v = np.sqrt((field[layer, :2] ** 2).mean(0))
    return {"k_u": 2 * float(coef[3]), "k_v": 2 * float(coef[4]), "twist": float(coef[5]),
            "rms_u": float(rms_u), "rms_v": float(rms_v)}


def edge_ratios(frame: np.ndarray) -> tuple[float, float, float]:
    """frame [H, W] (rows along v, columns along u) -> (centre mean, outer rows / centre, outer
    columns / centre): the two outer rows over the central four columns, the two outer columns over
    the central four rows, the centre the central 4 x 4 taxels."""
    H, W = frame.shape
    r, c = slice(H // 2 - 2, H // 2 + 2), slice(W // 2 - 2, W // 2 + 2)
    centre = float(frame[r, c].mean())
    rows = float(frame[[0, 1, H - 2, H - 1], c].mean()) / centre
    cols = float(frame[r][:, [0, 1, W - 2, W - 1]].mean()) / centre
    return centre, rows, cols


def slab_rates(prop, field_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A bound ContinuationPropagator and cage displacements [T, C, 3] (cage-local) -> (bending rate,
    twist rate) [T] (1 / mm) that it carries beyond the cage: the strain it measures over the last
    ``span`` slabs at each end (about the body's lateral axis, and about its axis), the two ends'
    mean."""
    _, _, xi = prop.cage_frames(np.asarray(field_local, np.float64) @ prop.cage.rotation.T)
    return end_rates(xi)


def body_slab_rates(prop, disp_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same rates read from the Gaussians' own motion [T, N, 3] (world mm, every bound Gaussian)
    instead of a cage's: what a perfect cage would let the propagator carry."""
    _, _, xi = prop.body_frames(disp_world)
    return end_rates(xi)


def _slab_rows(name: str, seq, pred: np.ndarray, lab: np.ndarray, cage, frame: str, slabs: str = "inner") -> list[str]:
    from tactoflow.commands.train import label_displacements
    from tactoflow.geometry.continuation import ContinuationPropagator

    prop = ContinuationPropagator(slabs=slabs).bind(np.asarray(seq.canonical_points), cage)
    (kl, tl), (kp, tp) = slab_rates(prop, lab), slab_rates(prop, pred)
    kb, tb = body_slab_rates(prop, label_displacements(seq, frame))
    kl, tl, kp, tp, kb, tb = (a - a[0] for a in (kl, tl, kp, tp, kb, tb))  # changes from the first frame
    frames = sorted(set(_spread(len(lab)).tolist()) | {int(np.argmax(np.maximum(np.abs(kb), np.abs(tb))))})

    floor = max(0.1 * max(np.abs(kb).max(), np.abs(tb).max()), 1e-4)  # a tenth of the body's largest rate

    def cells(b, y, p, i):  # shares only where the body moves at least that much
        r = (lambda a: f"{a[i] / b[i]:.2f}" if abs(b[i]) >= floor else "--")
        return f"{b[i] * 1e3:.1f} / {y[i] * 1e3:.1f} / {p[i] * 1e3:.1f} | {r(y)}, {r(p)}"

    return [f"| {name} | {i} | {cells(kb, kl, kp, i)} | {cells(tb, tl, tp, i)} |" for i in frames]


def _spread(n: int) -> np.ndarray:
    """The 7 frames, first to last, that --curvature and --edges print for an n-frame sequence."""
    return np.linspace(0, n - 1, 7).astype(int)


def _curvature_rows(name: str, pred: np.ndarray, lab: np.ndarray, nodes_local: np.ndarray) -> list[str]:
    rows = []
    for i in _spread(len(lab)):
        y, p = surface_curvatures(lab[i], nodes_local), surface_curvatures(pred[i], nodes_local)
        rows.append(f"| {name} | {i} | " + " | ".join(
            f"{y[k] * 1e3:.1f} / {p[k] * 1e3:.1f}" for k in ("k_u", "k_v", "twist"))
            + f" | {y['rms_u']:.2f} {y['rms_v']:.2f} / {p['rms_u']:.2f} {p['rms_v']:.2f} |")
    return rows


def main() -> None:
    import torch

    from tactoflow.commands.train import cage_labels, load_train_config, preprocess_frames, sequence_cage
    from tactoflow.learn.checkpoint import load_checkpoint
    from tactoflow.sim.dataset import body_axis_deg, load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="+", help="dataset MCAPs (tactoflow sim)")
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "gat_small"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "train_small.yaml"),
                    help="training config: its preprocess, cage and labels sections")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--curvature", action="store_true",
                    help="print the surface layer's curvatures of labels and prediction instead of the gains")
    ap.add_argument("--slab", action="store_true",
                    help="print the bending and twist rates the continuation propagator reads from the body, "
                         "the labels and the prediction")
    ap.add_argument("--slabs", choices=("inner", "trilinear"), default="inner",
                    help="with --slab: how the continuation propagator's slabs read the cage (its `slabs` parameter)")
    ap.add_argument("--edges", action="store_true",
                    help="print the preprocessed maps' edge rows and columns as shares of their centre (no checkpoint)")
    args = ap.parse_args()
    cfg = load_train_config(args.config)
    if args.edges:
        print("| sequence | frame | centre | outer rows / centre | outer columns / centre |\n|---|---|---|---|---|")
        for path in args.data:
            seq = load_dataset(path)
            x = preprocess_frames(seq, cfg["preprocess"])
            for i in _spread(len(x)):
                c, r, k = edge_ratios(x[i])
                print(f"| {seq.name} | {i} | {c:.3f} | {r:.2f} | {k:.2f} |", flush=True)
        return
    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.checkpoint)
    if args.curvature and args.slab:
        sys.exit("deformer_gain.py: --curvature and --slab print different tables; pass one of them")
    if args.slab:
        print("| sequence | frame | bending rate (1e-3 / mm): body / label / pred | label / body, pred / body | "
              "twist rate: body / label / pred | label / body, pred / body |")
    elif args.curvature:
        print("| sequence | frame | 2a along u (label / pred) | 2b along v | twist c | in-plane RMS u v (mm, label / pred) |")
    else:
        print("| sequence | file | frames | gain | cosine | gain u / v / w |")
    print("|---|---|---|---|---|---|")
    for path in args.data:
        seq = load_dataset(path)
        x = preprocess_frames(seq, cfg["preprocess"])
        cage = sequence_cage(seq, cfg["cage"])
        y, _ = cage_labels(seq, cage, cfg["labels"])
        # an axis_input checkpoint gets the file's own body axis (a robot's long axis in its patch frame)
        axis = torch.full((len(x),), body_axis_deg(seq)) if getattr(model, "axis_input", False) else None
        with torch.inference_mode():
            p = torch.cat([model(torch.from_numpy(x[i:i + 64]), None, None if axis is None else axis[i:i + 64])
                           for i in range(0, len(x), 64)]).numpy()
        if p.shape != y.shape:
            sys.exit(f"{path}: the checkpoint predicts {p.shape[1:]}, the labels are {y.shape[1:]}; use a cage model "
                     "(gat or mlp) and the config it was trained with")
        if args.slab:
            print("\n".join(_slab_rows(seq.name, seq, p, y, cage, cfg["labels"]["frame"], args.slabs)), flush=True)
            continue
        if args.curvature:
            print("\n".join(_curvature_rows(seq.name, p, y, cage.nodes_local)), flush=True)
            continue
        g = gains(p, y)
        print(f"| {seq.name} | {Path(path).name} | {g['frames']} | {g['gain']:.2f} | {g['cosine']:.2f} | "
              f"{g['gain_u']:.2f} / {g['gain_v']:.2f} / {g['gain_w']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
