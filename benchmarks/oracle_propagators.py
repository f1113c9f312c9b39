"""Upper bound of each propagator: ground-truth cage labels (no network) on the zero-shot test robots.

    python benchmarks/oracle_propagators.py [build/results/test/*.mcap]

For each test sequence (default: the ones `python docs/make_results.py` simulates), the cage
labels are fitted by least squares to the ground truth inside the cage, in the patch's rest
frame (as `tactoflow eval` compares shapes; second-difference regulariser, lam 1e-3, as
`tactoflow labels`), and propagated to the whole body by IDW,
boundary_rigid and continuation (its slabs read through the inner IDW, the default, and, as
continuation_trilinear, by trilinear interpolation of the cage); every 5th frame is scored (IoU at 1 mm voxels, Chamfer mm,
bending and twisting angle errors, deg). What a perfect deformer would reach with each
propagator; also the per-frame propagation time (median, ms).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def oracle_labels(ds, template, regularization: str = "second_difference", lam: float = 1e-3):
    """A test sequence -> (ground truth [T, N, 3] in the patch's rest frame, its cage, the rest means [N, 3]
    float64, cage labels [T, C, 3] world): the labels fitted by least squares to the ground truth of the
    Gaussians inside the cage through IDW (k 8), as `tactoflow labels` fits them (a perfect deformer)."""
    from tactoflow.evaluation import cage_for_patch, patch_frame_ground_truth
    from tactoflow.geometry.labels import solve_cage_labels
    from tactoflow.geometry.propagators import IDWPropagator

    gt = patch_frame_ground_truth(ds)
    cage = cage_for_patch(ds.patch, template)
    rest = ds.gaussians.means.astype(np.float64)
    keep = cage.contains(rest)
    binding = IDWPropagator(k=8).bind(rest[keep], cage).binding
    dc = solve_cage_labels(binding, (gt[:, keep] - rest[keep]).astype(np.float32), cage.edge_index,
                           regularization=regularization, lam=lam, grid_shape=tuple(cage.shape)).dc
    return gt, cage, rest, dc


def main() -> None:
    from tactoflow.geometry.continuation import ContinuationPropagator
    from tactoflow.geometry.cage import load_cage
    from tactoflow.geometry.labels import REGULARIZATIONS
    from tactoflow.geometry.propagators import PROPAGATORS
    from tactoflow.metrics import bending_angle, chamfer_distance, twist_angle, volumetric_iou
    from tactoflow.sim.dataset import load_dataset

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", nargs="*", help="test sequences (default build/results/test/*.mcap)")
    ap.add_argument("--cage", default=str(ROOT / "checkpoints" / "fabric_cage.json"), help="cage template")
    ap.add_argument("--every", type=int, default=5, help="score every n-th frame")
    ap.add_argument("--regularization", default="second_difference", choices=REGULARIZATIONS,
                    help="the label fit's regulariser (tactoflow.geometry.labels; default second_difference, "
                         "as `tactoflow labels`)")
    ap.add_argument("--lam", type=float, default=1e-3, help="the label fit's regularisation weight (default 1e-3)")
    ap.add_argument("--no-timing", action="store_true", help="leave out the ms/frame column (deterministic output)")
    ap.add_argument("--figure", metavar="PNG", help="also render the last frame of the first bending sequence: "
                                                    "ground truth and each propagator, side by side")
    args = ap.parse_args()
    files = [Path(p) for p in args.data] or sorted((ROOT / "build" / "results" / "test").glob("*.mcap"))
    if not files:
        sys.exit("no test sequences: run `python docs/make_results.py --quick` first or pass MCAP files")
    template = load_cage(args.cage)
    figure_done = not args.figure
    timing = not args.no_timing
    print("| sequence | propagator | IoU | Chamfer (mm) | bend err (deg) | twist err (deg) |" + (" ms/frame |" if timing else ""))
    print("|---|---|---|---|---|---|" + ("---|" if timing else ""))
    names = ("idw", "boundary_rigid", "continuation", "continuation_trilinear")
    pooled = {n: {"iou": [], "cd": [], "bend": [], "twist": []} for n in names}
    for f in files:
        ds = load_dataset(f)
        gt, cage, rest, dc = oracle_labels(ds, template, args.regularization, args.lam)
        props = {name: PROPAGATORS[name]().bind(rest, cage) for name in names[:-1]}
        props["continuation_trilinear"] = ContinuationPropagator(slabs="trilinear").bind(rest, cage)
        if not figure_done and ds.motion == "bend":
            _figure(Path(args.figure), ds, gt, rest, cage, dc, props)
            figure_done = True
        for name, prop in props.items():
            m = {"iou": [], "cd": [], "bend": [], "twist": [], "ms": []}
            for t in range(0, ds.n_frames, args.every):
                t0 = time.perf_counter()
                pred = (rest + prop.propagate(dc[t])).astype(np.float32)
                m["ms"].append((time.perf_counter() - t0) * 1e3)
                m["iou"].append(volumetric_iou(ds.gaussians.with_means(pred), ds.gaussians.with_means(gt[t]), voxel_size=1.0))
                m["cd"].append(chamfer_distance(pred, gt[t]))
                m["bend"].append(abs(bending_angle(pred, canonical=rest) - bending_angle(gt[t], canonical=rest)))
                m["twist"].append(abs(twist_angle(pred, canonical=rest) - twist_angle(gt[t], canonical=rest)))
            print(f"| {ds.name} | {name} | {np.mean(m['iou']):.3f} | {np.mean(m['cd']):.2f} | {np.mean(m['bend']):.1f} "
                  f"| {np.mean(m['twist']):.1f} |" + (f" {np.median(m['ms']):.1f} |" if timing else ""), flush=True)
            pooled[name]["iou"] += m["iou"]
            pooled[name]["cd"] += m["cd"]
            pooled[name]["bend" if ds.motion == "bend" else "twist"] += m["bend" if ds.motion == "bend" else "twist"]
    print()
    print("| propagator (all sequences) | IoU | Chamfer (mm) | bending err (deg), bend sequences | "
          "twisting err (deg), twist sequences |")
    print("|---|---|---|---|---|")
    for name in names:
        q = pooled[name]
        fmt = lambda v: f"{np.mean(v):.2f}" if v else "--"  # noqa: E731
        print(f"| {name} | {np.mean(q['iou']):.3f} | {np.mean(q['cd']):.2f} | {fmt(q['bend'])} | {fmt(q['twist'])} |")


def _figure(path: Path, ds, gt, rest, cage, dc, props) -> None:
    """Ground truth and each propagator's body at the sequence's last frame (patch frame), rendered."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sys.path.insert(0, str(ROOT / "plugins" / "renderer_splat"))
    from tactoflow_renderer_splat import Camera, render

    t = ds.n_frames - 1
    shapes = {"ground truth": gt[t]}
    for name, prop in props.items():
        shapes[name] = (rest + prop.propagate(dc[t])).astype(np.float32)
    allp = np.concatenate(list(shapes.values()))
    centre = 0.5 * (allp.min(0) + allp.max(0))
    extent = float(np.linalg.norm(allp.max(0) - allp.min(0)))
    # look along the bend axis (the cage's lateral axis), patch normal up, so the bend shows in profile
    side, up = cage.rotation[:, 1], cage.rotation[:, 2]
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])  # Camera.orbit's basis
    e1 = ref - ref.dot(up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    az = float(np.degrees(np.arctan2(side @ e2, side @ e1)))
    cam = Camera.orbit(azimuth_deg=az, elevation_deg=0.0, distance=1.2 * extent, target=centre, up=up,
                       width=480, height=360)
    fig, axes = plt.subplots(1, len(shapes), figsize=(3.2 * len(shapes), 2.8))
    for ax, (label, means) in zip(axes, shapes.items()):
        ax.imshow(render(ds.gaussians.with_means(means), cam, "cpu").rgb.clip(0, 1))
        ax.set_title(label if label == "ground truth" else f"{label} (ground-truth cage)", fontsize=9)
        ax.axis("off")
    fig.suptitle(f"{ds.name}, frame {t}: bend {ds.bend_angle_deg[t]:.0f} deg; the cage covers the middle 36 mm",
                 fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
