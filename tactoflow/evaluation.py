"""`tactoflow eval`: a pipeline over held-out simulated sequences, in the paper's terms.

For each dataset sequence (``tactoflow sim`` output, see docs/datasets.md) the pipeline's
sources are dropped and its remaining stages run offline (:mod:`tactoflow.offline`),
fed the sequence's resting frames (calibration baseline) and then its raw frames. Stages
that take an ``object`` or ``cage`` parameter get the sequence's canonical Gaussians and
the cage built on its patch pose; calibration stages get the sequence's divider
resistor. The first ``GaussianState`` topic is the prediction; the first ``Image`` topic,
if any, is compared with the same renderer's view of the ground-truth Gaussians.

Per frame, over the sensor-covered centre region (Gaussians whose rest position lies in
the cage) and the full body:

- volumetric IoU of the Gaussian density occupancy (``tactoflow.metrics.volumetric_iou``,
  1 mm voxels by default);
- Chamfer distance in mm (unsquared nearest-neighbour distances, mean per direction, the
  two averaged) and, for comparison, pytorch3d's squared-sum convention (mm^2);
- SSIM (Wang et al. 2004) between the rendered prediction and the rendered ground truth;
- bending and twisting angle (degrees, ``tactoflow.metrics.angles``) of prediction and
  ground truth, and their absolute difference.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import GaussianState, Image, RawFrame
from tactoflow.stage import Kind

MOTION_NAMES = {"bend": "bending", "twist": "twisting", "press": "pressing"}


def cage_for_patch(patch: dict, template: Any = None):
    """The cage of a sequence: ``template``'s local geometry (footprint, margin, depth,
    resolution: what the model was trained with) placed on the sequence's patch pose.
    Without a template, the default cage of :func:`tactoflow.geometry.cage.make_cage`."""
    from tactoflow.geometry.cage import make_cage

    centre, normal, u = (np.asarray(patch[k], np.float64) for k in ("centre", "normal", "u"))
    if template is None:
        return make_cage(centre, normal, u)
    return make_cage(centre, normal, u, footprint_mm=tuple(template.footprint_mm), margin=float(template.margin),
                     depth_mm=float(-template.lo[2]), outward_mm=float(template.hi[2]),
                     resolution=tuple(int(s) for s in template.shape))


def pipeline_cage_template(spec: Any):
    """The cage config a pipeline names (its stages' ``cage`` parameter), or None."""
    from tactoflow.geometry.cage import load_cage

    for s in spec.stages:
        path = getattr(s.params, "cage", "")
        if isinstance(path, str) and path and Path(path).is_file():
            return load_cage(path)
    return None


@dataclasses.dataclass
class SequenceResult:
    name: str
    motion: str
    frames: int
    per_frame: dict[str, list[float]]
    partial: bool = False  # fewer frames scored than the sequence has
    interrupted: bool = False  # Ctrl-C (or SIGTERM under `tactoflow eval`) stopped it


def _override_params(spec: Any, object_path: str, cage_path: str, n_rest: int, r_ref_ohm: float,
                     body_axis_deg: float = float("nan")) -> list[str]:
    """--set style overrides that bind a pipeline to one sequence's object, cage, sensor and mount
    (the body axis in the patch frame, for deformers whose checkpoint takes it: ``model.axis_input``)."""
    sets = []
    for s in spec.stages:
        fields = {f.name for f in dataclasses.fields(s.cls.Params)}
        if "body_axis_deg" in fields and np.isfinite(body_axis_deg) and _takes_axis(s.params.checkpoint):
            sets.append(f"{s.id}.body_axis_deg={body_axis_deg:.6g}")
        if "object" in fields:
            sets.append(f"{s.id}.object={object_path}")
        if "cage" in fields:
            sets.append(f"{s.id}.cage={cage_path}")
        if s.plugin == "calibrate":
            sets.append(f"{s.id}.baseline_frames={n_rest}")
            sets.append(f"{s.id}.r_ref_ohm={r_ref_ohm}")
            if "calibration_file" in fields:
                sets.append(f"{s.id}.calibration_file=''")
    return sets


def _takes_axis(checkpoint: str) -> bool:
    from tactoflow.learn.checkpoint import read_config

    return bool((read_config(checkpoint).get("model") or {}).get("axis_input", False))


def _first_topic(spec: Any, type_name: str) -> str | None:
    for s in spec.stages:
        for port, topic in s.outputs.items():
            if spec.topics[topic] == type_name and Kind(s.cls.kind) != Kind.SOURCE:
                return topic
    return None


def _renderer_of(spec: Any, image_topic: str):
    for s in spec.stages:
        if image_topic in s.outputs.values():
            return s
    return None


def patch_frame_ground_truth(ds: Any) -> np.ndarray:
    """[T, N, 3] ground truth expressed in the patch's rest frame.

    The reconstruction is camera-free and lives in the patch's canonical frame (paper:
    "Both cage control nodes and Gaussian centers are transformed into the canonical region
    coordinate frame"): the sensor cannot know where its patch went in the world. So each
    frame is moved by the rigid transform that takes the patch's four deformed fiducials
    back onto their rest positions (Kabsch), and the shape is compared there.
    """
    from tactoflow.geometry.rotations import kabsch

    rest = np.asarray(ds.patch["fiducials"], np.float64)  # [4, 3]
    R, t = kabsch(np.asarray(ds.fiducials, np.float64), np.broadcast_to(rest, ds.fiducials.shape))  # [T,3,3], [T,3]
    return (np.einsum("tij,tnj->tni", R, ds.points.astype(np.float64)) + t[:, None, :]).astype(np.float32)


def evaluate_sequence(pipeline: str | Path, ds: Any, *, overrides: list[str] | None = None,
                      voxel_size: float = 1.0, workdir: Path, frame: str = "patch", every: int = 1) -> SequenceResult:
    """Run ``pipeline`` on one dataset sequence and compute every metric per frame.

    ``frame``: "patch" compares shapes in the patch's rest frame (the default, see
    :func:`patch_frame_ground_truth`); "world" compares them where the simulation put them.
    ``every``: score frames 0, every, 2 every, ... only; the pipeline still runs on every frame,
    so its filters see the sequence as recorded.
    """
    if frame not in ("patch", "world"):
        raise TactoflowError(f"frame {frame!r}: use 'patch' or 'world'")
    _check_every(every)
    gt_points = patch_frame_ground_truth(ds) if frame == "patch" else ds.points
    from tactoflow.geometry.cage import save_cage
    from tactoflow.geometry.ply import write_ply
    from tactoflow.metrics import (bending_angle, chamfer_distance, chamfer_distance_pytorch3d, ssim, twist_angle,
                                   volumetric_iou)
    from tactoflow.offline import OfflineChain
    from tactoflow.pipeline import load_pipeline

    base = load_pipeline(pipeline, overrides)
    cage = cage_for_patch(ds.patch, pipeline_cage_template(base))
    obj = workdir / f"{ds.name.replace('/', '_')}.ply"
    cage_path = workdir / f"{ds.name.replace('/', '_')}.cage.json"
    write_ply(obj, ds.gaussians)
    save_cage(cage_path, cage)
    from tactoflow.sim.dataset import body_axis_deg

    sets = _override_params(base, str(obj), str(cage_path), int(ds.rest_adc.shape[0]), float(ds.r_ref_ohm),
                            body_axis_deg(ds))
    # a body axis the user --set explicitly wins over the sequence's (e.g. to measure a wrong mount)
    mine = {o.split("=", 1)[0].strip() for o in overrides or [] if o.split("=", 1)[0].endswith(".body_axis_deg")}
    sets = [x for x in sets if x.split("=", 1)[0] not in mine]
    spec = load_pipeline(pipeline, list(overrides or []) + sets)
    chain = OfflineChain(spec)
    raw_topics = [t for t, ty in chain.source_topics().items() if ty == RawFrame.type_name]
    if len(raw_topics) != 1:
        raise TactoflowError(f"{pipeline}: eval needs exactly one source producing RawFrame, found {raw_topics or 'none'}")
    pred_topic = _first_topic(spec, GaussianState.type_name)
    if pred_topic is None:
        raise TactoflowError(f"{pipeline}: no stage produces a GaussianState to evaluate; add a propagator or a direct deformer")
    image_topic = _first_topic(spec, Image.type_name)

    period_us = int(round(1e6 / ds.rate_hz))
    t_rest0 = int(ds.host_time_ns[0]) - (ds.rest_adc.shape[0] + 1) * period_us * 1000

    def feed():
        for i, adc in enumerate(ds.rest_adc):
            yield raw_topics[0], RawFrame(patch_id=0, seq=i, device_time_us=i * period_us,
                                          host_time_ns=t_rest0 + i * period_us * 1000, adc=adc)
        n0 = ds.rest_adc.shape[0]
        for i, adc in enumerate(ds.raw_adc):
            yield raw_topics[0], RawFrame(patch_id=0, seq=n0 + i, device_time_us=(n0 + 1 + i) * period_us,
                                          host_time_ns=int(ds.host_time_ns[i]), adc=adc)

    collect = [pred_topic] + ([image_topic] if image_topic else [])
    partial = False
    with chain:
        try:
            out = chain.run(feed(), collect=collect)
        except KeyboardInterrupt:
            out, partial = dict(chain.collected), True
    preds = out.get(pred_topic, [])
    by_time = {int(t): i for i, t in enumerate(ds.host_time_ns)}
    renderer = None
    if image_topic:
        rspec = _renderer_of(spec, image_topic)
        renderer = rspec.cls(rspec.params)
        from tactoflow.testing import HarnessContext

        rctx = HarnessContext(rspec.id, {}, spec.topics)
        renderer.start(rctx)
    images = {m.time_ns: m for m in out.get(image_topic, [])} if image_topic else {}

    canonical = ds.gaussians.means
    centre = cage.contains(canonical)
    per: dict[str, list[float]] = {k: [] for k in (
        "iou/full", "iou/centre", "chamfer_mm/full", "chamfer_mm/centre", "chamfer_sq_mm2/full",
        "ssim/full", "bend_pred_deg", "bend_gt_deg", "bend_err_deg", "twist_pred_deg", "twist_gt_deg",
        "twist_err_deg", "frame")}
    per["gaussian_err_mm"] = []  # mean per-Gaussian error over frames (for the heat map)
    err_sum = np.zeros(len(canonical))
    for msg in preds:
        i = by_time.get(int(msg.time_ns))
        if i is None or i % every:
            continue
        gt_means = gt_points[i]
        pred_means = np.asarray(msg.means, np.float32)
        if pred_means.shape != gt_means.shape:
            raise TactoflowError(f"prediction has {pred_means.shape[0]} Gaussians but {ds.name} has {gt_means.shape[0]}; "
                                 "evaluate with the sequence's own object (the pipeline's object parameter)")
        g_pred = ds.gaussians.with_means(pred_means)
        g_gt = ds.gaussians.with_means(gt_means)
        per["frame"].append(i)
        per["iou/full"].append(volumetric_iou(g_pred, g_gt, voxel_size=voxel_size))
        per["iou/centre"].append(volumetric_iou(g_pred, g_gt, voxel_size=voxel_size, pred_mask=centre, gt_mask=centre))
        per["chamfer_mm/full"].append(chamfer_distance(pred_means, gt_means))
        per["chamfer_mm/centre"].append(chamfer_distance(pred_means, gt_means, pred_mask=centre, gt_mask=centre))
        per["chamfer_sq_mm2/full"].append(chamfer_distance_pytorch3d(pred_means, gt_means))
        for key, fn in (("bend", bending_angle), ("twist", twist_angle)):
            try:
                a_pred, a_gt = fn(pred_means, canonical=canonical), fn(gt_means, canonical=canonical)
            except TactoflowError:
                a_pred = a_gt = math.nan
            per[f"{key}_pred_deg"].append(float(a_pred))
            per[f"{key}_gt_deg"].append(float(a_gt))
            per[f"{key}_err_deg"].append(float(abs(a_pred - a_gt)))
        err_sum += np.linalg.norm(pred_means - gt_means, axis=1)
        if renderer is not None and msg.time_ns in images:
            rctx.outputs.clear()
            renderer.process("gaussians", GaussianState(time_ns=msg.time_ns, means=gt_means, gaussians=g_gt), rctx)
            gt_img = next(iter(m for m in rctx.outputs.get("image", [])), None)
            if gt_img is not None:
                per["ssim/full"].append(ssim(images[msg.time_ns].rgb.astype(np.float32) / 255.0,
                                             gt_img.rgb.astype(np.float32) / 255.0))
    if renderer is not None:
        renderer.stop(rctx)
    n = len(per["frame"])
    if n:
        per["gaussian_err_mm"] = (err_sum / n).tolist()
    if not image_topic:
        per.pop("ssim/full")
    return SequenceResult(name=ds.name, motion=MOTION_NAMES.get(ds.motion, ds.motion), frames=n, per_frame=per,
                          partial=partial or n < -(-ds.n_frames // every), interrupted=partial)


def _check_every(every) -> None:
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise TactoflowError(f"--every {every!r} is not valid; give a whole number >= 1 (1: score every frame)")


def _mean(v: list[float]) -> float | None:
    a = np.asarray([x for x in v if np.isfinite(x)], np.float64)
    return float(a.mean()) if a.size else None


def _std(v: list[float]) -> float | None:
    a = np.asarray([x for x in v if np.isfinite(x)], np.float64)
    return float(a.std()) if a.size else None


#: the per-frame metrics averaged per sequence in ``by_sequence``
SEQUENCE_KEYS = ("iou/full", "iou/centre", "chamfer_mm/full", "chamfer_mm/centre", "ssim/full",
                 "bend_err_deg", "twist_err_deg")


def _fmt(v: float | None, digits: int = 2) -> str:
    """A table cell: ``--`` for a missing value."""
    return "--" if v is None else f"{v:.{digits}f}"


def summarise_results(results: list[SequenceResult]) -> dict:
    """Group per-frame metrics by motion; Table I, angle errors, means and stds."""
    from tactoflow.metrics import table_one_markdown

    by_motion: dict[str, dict[str, list[float]]] = {}
    for r in results:
        dst = by_motion.setdefault(r.motion, {})
        for k, v in r.per_frame.items():
            if k in ("frame", "gaussian_err_mm"):
                continue
            dst.setdefault(k, []).extend(v)
    table_keys = ("iou/full", "iou/centre", "chamfer_mm/full", "chamfer_mm/centre", "ssim/full")
    table_input = {m: {k: [x for x in v if np.isfinite(x)] for k, v in d.items() if k in table_keys}
                   for m, d in by_motion.items()}
    summary = {m: {k: {"mean": _mean(v), "std": _std(v), "n": len(v)} for k, v in d.items()}
               for m, d in by_motion.items()}
    full_keys = ("iou/full", "chamfer_mm/full", "ssim/full")
    average = {k: _mean([x for d in by_motion.values() for x in d.get(k, [])]) for k in full_keys}
    angles = {
        "bending_err_deg": _mean(by_motion.get("bending", {}).get("bend_err_deg", [])),
        "twisting_err_deg": _mean(by_motion.get("twisting", {}).get("twist_err_deg", [])),
    }
    # per sequence (robot, mount): the means over its frames; the angle error of its own motion
    by_sequence = {r.name: {"motion": r.motion, "frames": r.frames, "partial": r.partial,
                            **{k: _mean(r.per_frame.get(k, [])) for k in SEQUENCE_KEYS}} for r in results}
    return {"by_motion": summary, "by_sequence": by_sequence, "average_full": average, "angle_errors": angles,
            "table_one_markdown": table_one_markdown(table_input) if table_input else "",
            "partial": any(r.partial for r in results)}


def sequence_markdown(by_sequence: dict) -> str:
    """One row per evaluated sequence: full-body IoU, Chamfer, SSIM and the angle error of its motion."""
    lines = ["| sequence | motion | frames | IoU (full) | Chamfer (mm, full) | SSIM | angle err (deg) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in by_sequence.items():
        err = r.get("bend_err_deg" if r["motion"] == "bending" else "twist_err_deg")
        lines.append(f"| {name}{' (partial)' if r.get('partial') else ''} | {r['motion']} | {r['frames']} | "
                     f"{_fmt(r.get('iou/full'), 3)} | {_fmt(r.get('chamfer_mm/full'))} | "
                     f"{_fmt(r.get('ssim/full'), 3)} | {_fmt(err, 1)} |")
    return "\n".join(lines)


def plot_results(results: list[SequenceResult], datasets: list[Any], out_dir: Path) -> list[Path]:
    """Per-frame error curves and a per-Gaussian error heat map on the body (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for r in results:
        f = r.per_frame["frame"]
        axes[0].plot(f, r.per_frame["chamfer_mm/full"], label=r.name)
        axes[1].plot(f, r.per_frame["iou/full"], label=r.name)
        key = "bend_err_deg" if r.motion == "bending" else "twist_err_deg"
        axes[2].plot(f, r.per_frame[key], label=f"{r.name} ({key[:5]})")
    for ax, title in zip(axes, ("Chamfer, full body (mm)", "IoU, full body", "angle error (deg)")):
        ax.set_title(title)
        ax.set_xlabel("frame")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    p = out_dir / "per_frame_errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    for r, ds in zip(results, datasets):
        err = np.asarray(r.per_frame.get("gaussian_err_mm") or [], np.float32)
        if err.size != len(ds.gaussians.means):
            continue
        pts = ds.gaussians.means
        axis = int(np.argmax(np.ptp(pts, axis=0)))
        other = [a for a in range(3) if a != axis]
        fig, ax = plt.subplots(figsize=(8, 3))
        sc = ax.scatter(pts[:, axis], pts[:, other[0]], c=err, s=1.5, cmap="magma")
        ax.set_aspect("equal")
        ax.set_title(f"{r.name}: mean per-Gaussian error (mm) on the rest body")
        fig.colorbar(sc, ax=ax, shrink=0.8)
        fig.tight_layout()
        p = out_dir / f"heatmap_{r.name.replace('/', '_').replace('@', '_')}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def run_eval(pipeline: str | Path, data: list[str | Path], *, overrides: list[str] | None = None,
             out_dir: str | Path | None = None, voxel_size: float = 1.0, allow_training_split: bool = False,
             plots: bool = True, frame: str = "patch", every: int = 1) -> dict:
    """Evaluate one pipeline on the given sequences; write JSON, Markdown and plots to ``out_dir``.
    ``every``: score every ``every``-th frame of each sequence (:func:`evaluate_sequence`)."""
    from tactoflow.sim.dataset import load_dataset

    _check_every(every)
    seqs = []
    for d in data:
        loaded = load_dataset(d)
        seqs.extend(loaded if isinstance(loaded, list) else [loaded])
    if not seqs:
        raise TactoflowError("no dataset sequences given; pass --data FILE.mcap (from `tactoflow sim`)")
    train = [s for s in seqs if s.split in ("train", "val")]
    if train and not allow_training_split:
        raise TactoflowError(f"{train[0].name} is a {train[0].split} sequence of the training rig; zero-shot evaluation "
                             "uses unseen robots (split 'test', or 'robot-val' to choose between pipelines), or pass "
                             "--allow-training-split")
    out = Path(out_dir) if out_dir else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    results: list[SequenceResult] = []
    t0 = time.time()
    interrupted = False
    with tempfile.TemporaryDirectory() as tmp:
        try:
            for ds in seqs:
                result = evaluate_sequence(pipeline, ds, overrides=overrides, voxel_size=voxel_size,
                                           workdir=Path(tmp), frame=frame, every=every)
                results.append(result)
                if result.interrupted:
                    interrupted = True
                    break
        except KeyboardInterrupt:
            interrupted = True
    # two files of one scene (e.g. the same robot with another patch placement) share a sequence
    # name: key their per-frame results and plots by name@file instead of overwriting one
    counts = collections.Counter(r.name for r in results)
    for r, ds in zip(results, seqs):
        if counts[r.name] > 1:
            r.name = f"{r.name}@{Path(str(ds.path)).stem}"
    doc = summarise_results(results) if results else {"partial": True}
    doc["partial"] = doc.get("partial", False) or len(results) < len(seqs)
    doc["interrupted"] = interrupted
    doc.update({"pipeline": str(pipeline), "datasets": [str(d) for d in data], "sequences":
                [{"name": r.name, "motion": r.motion, "frames": r.frames, "partial": r.partial, "path": str(ds.path)}
                 for r, ds in zip(results, seqs)],
                "voxel_size_mm": voxel_size, "frame": frame, "every": every, "seconds": time.time() - t0})
    if out:
        (out / "results.json").write_text(json.dumps({**doc, "per_frame": {r.name: r.per_frame for r in results}},
                                                     indent=1, default=float))
        md = [f"# Evaluation of `{pipeline}`", "", "**PARTIAL RESULTS**" if doc["partial"] else "", "",
              doc.get("table_one_markdown", "")]
        if doc.get("angle_errors"):
            md += ["", "| angle error | deg |", "|---|---|"]
        for k, v in doc.get("angle_errors", {}).items():
            md.append(f"| {k} | {_fmt(v)} |")
        if not results:
            md += ["", "Interrupted before any sequence was scored: nothing to report."]
        if doc.get("by_sequence"):
            md += ["", "Per sequence (means over its frames):", "", sequence_markdown(doc["by_sequence"])]
        (out / "results.md").write_text("\n".join(md) + "\n")
        if plots and results:
            doc["plots"] = [str(p) for p in plot_results(results, seqs, out)]
    return doc


def compare_markdown(rows: dict[str, dict]) -> str:
    """The paper's Table II shape (full robot): one row per pipeline."""
    lines = ["| Method | IoU ↑ | Chamfer (mm) ↓ | SSIM ↑ | bend err (deg) ↓ | twist err (deg) ↓ |", "|---|---|---|---|---|---|"]
    for name, doc in rows.items():
        a, ang = doc.get("average_full", {}), doc.get("angle_errors", {})
        name = f"{name} (partial)" if doc.get("partial") else name
        lines.append(f"| {name} | {_fmt(a.get('iou/full'))} | {_fmt(a.get('chamfer_mm/full'))} | "
                     f"{_fmt(a.get('ssim/full'), 3)} | {_fmt(ang.get('bending_err_deg'))} | "
                     f"{_fmt(ang.get('twisting_err_deg'))} |")
    return "\n".join(lines)
