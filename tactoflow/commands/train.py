"""`tactoflow train CONFIG.yaml --out RUN_DIR`: train a deformer on simulated MCAP datasets.

Reads the datasets a YAML config lists (docs/training.md), runs each sequence's raw frames
through the same filter stages a pipeline runs (``calibrate`` first, fed the
``calib/rest`` frames for its baseline R0), builds each sequence's cage from its patch
pose, computes cage labels by least squares and trains with
:func:`tactoflow.learn.train.train`. Running it again on the same RUN_DIR resumes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

#: top-level sections of a training config and the keys each accepts (docs/training.md)
SECTIONS: dict[str, tuple[str, ...]] = {
    "datasets": ("train", "val", "rest_frames"),
    "preprocess": (),
    "cage": ("file", "footprint_mm", "margin", "depth_mm", "outward_mm", "resolution"),
    "labels": ("method", "k", "eps", "region", "regularization", "lam", "frame", "extension"),
    "model": (),  # kind, time_mode, phase_period_s + the model's constructor arguments
    "train": ("epochs", "batch_size", "window", "lr", "smooth_lambda", "noise_std", "val_fraction", "patience",
              "min_delta", "seed", "frames_per_epoch", "val_frames", "gat_path", "compile", "threads",
              "narrow_body", "narrow_body_width_mm", "narrow_body_side"),
}
CAGE_DEFAULTS = {"footprint_mm": [30.0, 30.0], "margin": 1.2, "depth_mm": 5.0, "outward_mm": 5.0, "resolution": 15}
LABEL_DEFAULTS = {"method": "idw", "k": 8, "eps": 1e-6, "region": "cage", "regularization": "laplacian", "lam": 0.1,
                  "frame": "patch", "extension": "shell"}
DEFAULT_PREPROCESS = [{"plugin": "calibrate"}]


def _err(where: str, msg: str):
    from tactoflow.errors import TactoflowError

    return TactoflowError(f"{where}: {msg}")


def load_train_config(path: str | Path) -> dict[str, Any]:
    """Read and check a training config (YAML, safe-loaded); errors name the key and the fix."""
    import yaml

    path = Path(path)
    if not path.is_file():
        what = "is a folder, not a training config" if path.is_dir() else "training config not found"
        raise _err(str(path), f"{what}; see docs/training.md or configs/train_small.yaml")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise _err(str(path), f"not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise _err(str(path), "expected a mapping with datasets, preprocess, cage, labels, model, train")
    unknown = sorted(set(doc) - set(SECTIONS))
    if unknown:
        raise _err(str(path), f"unknown section {unknown[0]!r}; valid sections: {', '.join(SECTIONS)}")
    for name, keys in SECTIONS.items():
        sec = doc.get(name)
        if sec is None or name in ("preprocess", "model"):
            continue
        if not isinstance(sec, dict):
            raise _err(str(path), f"section {name!r} must be a mapping")
        bad = sorted(set(sec) - set(keys))
        if bad:
            raise _err(str(path), f"{name}.{bad[0]} is not a known key; valid: {', '.join(keys)}")
    ds = doc.get("datasets") or {}
    if not ds.get("train"):
        raise _err(str(path), "datasets.train is missing; list MCAP files or folders from `tactoflow sim fabric-train --out DIR/`")
    for key in ("train", "val"):
        v = ds.get(key)
        if v is not None and not isinstance(v, (list, str)):
            raise _err(str(path), f"datasets.{key} must be a path or a list of paths")
        for e in v if isinstance(v, list) else []:
            if isinstance(e, dict):  # {path: DIR/, labels: {extension: fit}}: this entry's own label settings
                if set(e) - {"path", "labels"} or not isinstance(e.get("path"), str) or not isinstance(e.get("labels") or {}, dict):
                    raise _err(str(path), f"datasets.{key} entry {e!r}: give a path, or {{path: DIR/, labels: {{KEY: VALUE}}}}")
                bad = sorted(set(e.get("labels") or {}) - set(SECTIONS["labels"]))
                if bad:
                    raise _err(str(path), f"datasets.{key} entry {e['path']}: labels.{bad[0]} is not a known key; "
                                          f"valid: {', '.join(SECTIONS['labels'])}")
    pre = doc.get("preprocess", DEFAULT_PREPROCESS)
    if not isinstance(pre, list) or not pre or not all(isinstance(s, dict) and "plugin" in s for s in pre):
        raise _err(str(path), "preprocess must be a list of {plugin: NAME, params: {...}}, starting with calibrate")
    if pre[0]["plugin"] != "calibrate":
        raise _err(str(path), f"preprocess starts with {pre[0]['plugin']!r}; the first stage must be calibrate (raw -> tactile)")
    for s in pre:
        extra = sorted(set(s) - {"plugin", "params"})
        if extra:
            raise _err(str(path), f"preprocess entry {s['plugin']!r} has unknown key {extra[0]!r}; use plugin and params")
    model = dict(doc.get("model") or {})
    if not isinstance(doc.get("model") or {}, dict):
        raise _err(str(path), "section 'model' must be a mapping (kind, time_mode, hidden, ...)")
    return {
        "datasets": {"train": _as_list(ds["train"]), "val": _as_list(ds.get("val")),
                     "rest_frames": _rest_flag(path, ds.get("rest_frames", False))},
        "preprocess": [{"plugin": s["plugin"], "params": dict(s.get("params") or {})} for s in pre],
        "cage": {**({} if (doc.get("cage") or {}).get("file") else CAGE_DEFAULTS), **(doc.get("cage") or {})},
        "labels": {**LABEL_DEFAULTS, **(doc.get("labels") or {})},
        "model": model,
        "train": dict(doc.get("train") or {}),
    }


def _rest_flag(path: Path, v) -> bool:
    if not isinstance(v, bool):
        raise _err(str(path), f"datasets.rest_frames must be true or false, not {v!r}")
    return v


def _as_list(v) -> list:
    """Dataset entries: paths (str), or {path, labels} with that entry's own label settings."""
    if v is None:
        return []
    return [{"path": str(x["path"]), "labels": dict(x.get("labels") or {})} if isinstance(x, dict) else str(x)
            for x in (v if isinstance(v, list) else [v])]


def dataset_files(entries: list[str]) -> list[Path]:
    """Every .mcap named by ``entries`` (files, or folders of them), in the order given."""
    files: list[Path] = []
    for e in entries:
        p = Path(e)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise _err(e, "folder holds no .mcap files; write them with `tactoflow sim fabric-train --out DIR/`")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise _err(e, "dataset not found; generate it with `tactoflow sim fabric-train --out DIR/`")
    return files


def preprocess_frames(seq, chain: list[dict[str, Any]], frames=None, stamps=None):
    """Raw frames [T, H, W] uint16 -> tactile frames [T, H, W] float32 through the pipeline's own
    stages (``tactoflow.testing.run_stage``): calibrate gets the ``calib/rest`` frames first, so
    its baseline R0 is exactly what a live pipeline computes at start-up.

    ``frames``/``stamps`` (default: the motion frames ``seq.raw_adc`` at ``seq.host_time_ns``)
    are what goes through the chain after the baseline."""
    import numpy as np

    from tactoflow.messages import RawFrame
    from tactoflow.testing import run_stage

    rest = seq.rest_adc
    raw = seq.raw_adc if frames is None else frames
    stamps = np.asarray(seq.host_time_ns if stamps is None else stamps, np.int64)
    t_rest = stamps[0] - np.arange(len(rest), 0, -1) * int(round(1e9 / seq.rate_hz))
    msgs = [RawFrame(patch_id=0, seq=i, device_time_us=0, host_time_ns=int(t_rest[i]), adc=a) for i, a in enumerate(rest)]
    msgs += [RawFrame(patch_id=0, seq=len(rest) + i, device_time_us=0, host_time_ns=int(ts), adc=a)
             for i, (ts, a) in enumerate(zip(stamps, raw))]
    cal = dict(chain[0]["params"])
    if len(rest) == 0 and "calibration_file" not in cal:
        raise _err(str(seq.path), "has no calib/rest frames for the baseline R0; regenerate it or give "
                                  "preprocess[0].params.calibration_file with r0_ohm")
    cal.setdefault("baseline_frames", max(len(rest), 1))
    cal.setdefault("r_ref_ohm", float(seq.r_ref_ohm) if seq.r_ref_ohm > 0 else 10_000.0)
    out = run_stage("calibrate", cal, inputs=[("raw", m) for m in msgs])["out"]
    for step in chain[1:]:
        out = run_stage(step["plugin"], step["params"], inputs=[(_input_port(step["plugin"]), m) for m in out])
        out = next(iter(out.values()), [])
    got = np.array([m.time_ns for m in out], np.int64)
    if len(out) != len(raw) or not np.array_equal(got, stamps):
        raise _err(str(seq.path), f"the preprocess chain returned {len(out)} frames for {len(raw)} raw frames; "
                                  "use 1:1 filter stages, and baseline_frames equal to the calib/rest count")
    return np.stack([m.values for m in out]).astype(np.float32)


def preprocess_rest_frames(seq, chain: list[dict[str, Any]]):
    """The file's ``calib/rest`` frames [R, H, W] float32 as tactile frames: the same chain, fed the
    rest frames once for the baseline and then again as frames (what the patch reads lying flat)."""
    import numpy as np

    stamps = int(seq.host_time_ns[0]) + np.arange(len(seq.rest_adc), dtype=np.int64) * int(round(1e9 / seq.rate_hz))
    return preprocess_frames(seq, chain, frames=seq.rest_adc, stamps=stamps)


def _input_port(plugin: str) -> str:
    from tactoflow.plugins import get_plugins

    cls = get_plugins().stages.get(plugin)
    if len(cls.inputs) != 1:
        raise _err("preprocess", f"stage {plugin!r} has {len(cls.inputs)} inputs; only 1-in filters can preprocess")
    return cls.inputs[0].name


def sequence_cage(seq, cage_cfg: dict[str, Any]):
    """The cage of a sequence: a cage config file, or make_cage on the dataset's patch pose."""
    from tactoflow.geometry.cage import load_cage, make_cage

    if cage_cfg.get("file"):
        return load_cage(cage_cfg["file"])
    p = seq.patch
    kw = {k: v for k, v in cage_cfg.items() if k != "file"}
    kw["footprint_mm"] = tuple(float(v) for v in kw["footprint_mm"])
    return make_cage(p["centre"], p["normal"], p["u"], **kw)


def label_displacements(seq, frame: str):
    """[T, N, 3] ground-truth displacements the labels are fitted to.

    ``frame="patch"`` (default): in the patch's rest frame, the patch's rigid motion removed
    (`tactoflow.evaluation.patch_frame_ground_truth`, what `tactoflow eval` compares): a
    patch senses its own shape, not where the rig or robot carried it. ``"world"``: as
    simulated, rigid motion included."""
    import numpy as np

    if frame == "world":
        return seq.displacements
    if frame != "patch":
        raise _err("labels.frame", f"{frame!r} is not one of 'patch', 'world'")
    from tactoflow.evaluation import patch_frame_ground_truth

    return (patch_frame_ground_truth(seq) - np.asarray(seq.canonical_points, np.float32)[None]).astype(np.float32)


def cage_labels(seq, cage, lab: dict[str, Any]):
    """Least-squares cage labels [T, C, 3] in the cage's LOCAL frame (mm) and the fit residual [T] (mm)."""
    import numpy as np

    from tactoflow.geometry.labels import solve_cage_labels
    from tactoflow.geometry.propagators import IDWPropagator, TrilinearPropagator

    rest = np.asarray(seq.canonical_points, np.float64)
    disp = label_displacements(seq, lab["frame"])
    if lab["region"] == "cage":  # as `tactoflow labels`: fit the Gaussians of the sensed region
        keep = cage.contains(rest)
        if not keep.any():
            raise _err(str(seq.path), "no Gaussian lies inside the cage; check cage.depth_mm / footprint_mm")
        rest, disp = rest[keep], disp[:, keep]
    elif lab["region"] != "all":
        raise _err("labels.region", f"{lab['region']!r} is not one of 'cage', 'all'")
    if lab["method"] not in ("idw", "trilinear"):
        raise _err("labels.method", f"{lab['method']!r} is not one of 'idw', 'trilinear'")
    prop = IDWPropagator(k=int(lab["k"]), eps=float(lab["eps"])) if lab["method"] == "idw" else TrilinearPropagator()
    binding = prop.bind(rest, cage).binding
    sol = solve_cage_labels(binding, disp, cage.edge_index, regularization=lab["regularization"], lam=float(lab["lam"]),
                            grid_shape=tuple(cage.shape))
    local = (sol.dc @ cage.rotation.astype(np.float32)).astype(np.float32)
    ext = lab["extension"]
    if ext == "shell":
        local = shell_extension(cage, local)
    elif ext != "fit":
        raise _err("labels.extension", f"{ext!r} is not one of 'shell', 'fit'")
    return local, sol.residual_rms


def shell_extension(cage, local):
    """Cage labels [T, C, 3] (local frame) with every node off the patch's surface layer moved
    as the surface's Kirchhoff-Love kinematics dictate: a node at height z above the surface
    point it stands on goes to that point's deformed position plus z times the deformed unit
    normal (normals stay normal, sections stay rigid through the thickness).

    Why: the fitted labels only see the Gaussians that are there. On a 1 mm fabric sheet the
    nodes 5 mm above and below it carry the regulariser's guesses, which do not turn with
    the sheet; on a robot those nodes sit inside the body, whose sections do turn. Labels with
    the surface's own kinematics through the whole cage are what a body bonded under the
    patch does, on the rig and on a robot alike. The surface is the patch plane (local z = 0):
    a node layer, or interpolated between the two layers around it."""
    import numpy as np

    nx, ny, nz = (int(v) for v in cage.shape)
    nodes = cage.nodes_local.reshape(nx, ny, nz, 3)
    z = nodes[0, 0, :, 2]
    if nz < 2 or not z[0] <= 0.0 <= z[-1]:
        raise _err("labels.extension", "'shell' needs a cage reaching from below to above the patch surface "
                                       "(depth_mm > 0 and outward_mm > 0, 2+ nodes across); or use extension: fit")
    k = int(min(np.searchsorted(z, 0.0, side="right") - 1, nz - 2))
    w = float((0.0 - z[k]) / (z[k + 1] - z[k]))
    L = np.asarray(local, np.float64).reshape(-1, nx, ny, nz, 3)
    rest = nodes[:, :, k].copy()
    rest[..., 2] = 0.0
    surf = rest[None] + (1 - w) * L[:, :, :, k] + w * L[:, :, :, k + 1]  # [T, nx, ny, 3] deformed surface
    sx, sy = cage.spacing[0], cage.spacing[1]
    du = np.gradient(surf, sx, axis=1)
    dv = np.gradient(surf, sy, axis=2)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    out = surf[:, :, :, None, :] + z[None, None, None, :, None] * n[:, :, :, None, :] - nodes[None]
    return out.reshape(local.shape).astype(np.float32)


def _label_key(seq, cage) -> bytes:
    """Digest of what a sequence's cage labels depend on: its tracked points at rest and in every
    frame, its fiducials and patch pose (the patch-frame ground truth) and the cage."""
    import hashlib
    import json

    import numpy as np

    h = hashlib.blake2b(digest_size=20)
    for a in (seq.canonical_points, seq.points, seq.fiducials, cage.nodes_local, cage.rotation, cage.origin):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    h.update(json.dumps(seq.patch, sort_keys=True, default=str).encode())
    return h.digest()


def prepare(cfg: dict[str, Any], kind: str, log=print):
    """Load every dataset and build (frames, labels, seq_ids, times, val_ids, cage, points, info)."""
    import time

    import numpy as np

    from tactoflow.sim.dataset import body_axis_deg, load_dataset

    # (path, its own label settings) per entry; an entry's settings win over the labels section's
    entries = [(e["path"], e["labels"]) if isinstance(e, dict) else (e, {})
               for e in cfg["datasets"]["train"] + cfg["datasets"]["val"]]
    per_entry = [dataset_files([p]) for p, _ in entries]
    n_train = sum(len(f) for f in per_entry[:len(cfg["datasets"]["train"])])
    files = [f for fs in per_entry for f in fs]
    train_files, val_files = files[:n_train], files[n_train:]
    file_labels = [{**cfg["labels"], **own} for (_, own), fs in zip(entries, per_entry) for _ in fs]
    frames, labels, seq_ids, times, durations, spans, axes = [], [], [], [], [], [], []
    cage0, points0, names, res, taxel_uv = None, None, [], [], None
    fitted: dict[bytes, tuple] = {}
    for sid, path in enumerate(train_files + val_files):
        t0 = time.perf_counter()
        seq = load_dataset(path)
        x = preprocess_frames(seq, cfg["preprocess"])
        cage = sequence_cage(seq, cfg["cage"])
        if cage0 is None:
            cage0 = cage
        elif tuple(cage.shape) != tuple(cage0.shape) or not np.allclose(cage.nodes_local, cage0.nodes_local, atol=1e-6):
            raise _err(str(path), f"its cage {cage.shape} has other local nodes than the first dataset's; "
                                  "train one model per cage geometry")
        if kind == "direct":
            local = cage.to_local(seq.canonical_points).astype(np.float32)  # [N, 3]
            if points0 is None:
                points0 = local
            elif local.shape != points0.shape or not np.allclose(local, points0, atol=1e-4):
                raise _err(str(path), "the direct model needs the same object in every dataset (other canonical Gaussians)")
            y = cage.vectors_to_local(label_displacements(seq, cfg["labels"]["frame"])).astype(np.float32)  # [T, N, 3] local frame
            r = np.zeros(len(x))
        else:
            # a sequence's curved-mount re-readings (`tactoflow sim --mounts`) share its motion, so
            # its labels: fit once per distinct ground truth, cage and rest points
            lab = file_labels[sid]
            key = _label_key(seq, cage) + repr(sorted(lab.items())).encode()
            if key not in fitted:
                fitted[key] = cage_labels(seq, cage, lab)
            y, r = fitted[key]
        frames.append(x)
        labels.append(y)
        seq_ids.append(np.full(len(x), sid))
        times.append(np.asarray(seq.times_s, np.float64))
        # the rig's bends, for the narrow-body augmentation: their direction in the patch plane
        is_rig_bend = sid < len(train_files) and seq.object == "fabric" and seq.motion == "bend"
        spans.append(np.full(len(x), seq.orientation_deg if is_rig_bend else np.nan, np.float32))
        axis = body_axis_deg(seq)
        axes.append(np.full(len(x), axis, np.float32))
        if taxel_uv is None:
            rel = np.asarray(seq.patch["taxels"], np.float64) - np.asarray(seq.patch["centre"], np.float64)
            taxel_uv = np.stack([rel @ np.asarray(seq.patch["u"]), rel @ np.asarray(seq.patch["v"])], -1)
        if sid < len(train_files):
            durations.append(float(times[-1][-1] - times[-1][0]))
        n_rest = 0
        if cfg["datasets"]["rest_frames"] and sid < len(train_files) and len(seq.rest_adc):
            # the flat patch: rest readings, zero displacement (anchors the network's output at rest);
            # its own sequence id so no training window spans rest and motion
            xr = preprocess_rest_frames(seq, cfg["preprocess"])
            n_rest = len(xr)
            frames.append(xr)
            labels.append(np.zeros((n_rest,) + y.shape[1:], np.float32))
            seq_ids.append(np.full(n_rest, len(train_files) + len(val_files) + sid))
            times.append(np.zeros(n_rest))
            spans.append(np.full(n_rest, np.nan, np.float32))
            axes.append(np.full(n_rest, axis, np.float32))
        names.append(seq.name)
        res.append(float(np.median(r)))
        split = "val" if sid >= len(train_files) else "train"
        log(f"[{sid + 1}/{len(train_files) + len(val_files)}] {path} ({split}): {seq.name}, {len(x)} frames, "
            f"label fit rms median {np.median(r):.3f} mm" + (f", +{n_rest} rest frames" if n_rest else "")
            + f", {time.perf_counter() - t0:.1f} s")
    val_ids = np.arange(len(train_files), len(train_files) + len(val_files)) if val_files else None
    info = {"sequences": names, "label_residual_rms_mm": res, "sequence_duration_s": float(np.median(durations)),
            "bend_span_deg": np.concatenate(spans), "taxel_uv": taxel_uv.astype(np.float32),
            "body_axis_deg": np.concatenate(axes)}
    return (np.concatenate(frames), np.concatenate(labels), np.concatenate(seq_ids), np.concatenate(times),
            val_ids, cage0, points0, info)


def cmd_train(args: argparse.Namespace) -> int:
    import json
    import time

    import yaml

    from tactoflow.errors import TactoflowError
    from tactoflow.learn.train import TrainConfig, train
    from tactoflow.stages.rerun_sink import ScalarLog

    cfg = load_train_config(args.config)
    model = dict(cfg["model"])
    kind = model.pop("kind", "gat")
    time_mode = model.pop("time_mode", "off")
    period = model.pop("phase_period_s", None)
    tr = dict(cfg["train"])
    if args.epochs is not None:
        tr["epochs"] = args.epochs
    try:
        tc = TrainConfig(kind=kind, model=model, time_mode=time_mode, phase_period_s=period, progress=not args.no_progress,
                         **tr)
    except TypeError as e:
        raise TactoflowError(f"{args.config}: {e}") from None
    if tc.threads:
        import torch

        torch.set_num_threads(tc.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    frames, labels, seq_ids, times, val_ids, cage, points, info = prepare(cfg, kind)
    t_prep = time.perf_counter() - t0
    print(f"prepared {len(frames)} frames of {len(info['sequences'])} sequences in {t_prep:.1f} s; "
          f"labels {labels.shape[1]} x 3 per frame ({'Gaussians' if kind == 'direct' else 'cage nodes'})", flush=True)
    from tactoflow.geometry.cage import save_cage

    save_cage(out / "cage.json", cage)
    (out / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    extra = {
        "cage": cage.to_dict(),
        "frame": "cage-local",
        "preprocess": cfg["preprocess"],
        "labels": cfg["labels"],
        "time": {"mode": time_mode, "phase_period_s": period, "sequence_duration_s": info["sequence_duration_s"]},
        "datasets": info["sequences"],
    }
    last_json = out / "last.json"
    history = json.loads(last_json.read_text())["extra"].get("history", []) if last_json.is_file() and not args.restart else []
    rrd = ScalarLog(out / "metrics.rrd", history)
    t1 = time.perf_counter()
    try:
        res = train(frames, labels, seq_ids, times, config=tc, run_dir=out,
                    cage_dims=None if kind == "direct" else tuple(cage.shape), points=points,
                    resume=not args.restart, max_epochs=args.max_epochs, val_sequences=val_ids,
                    checkpoint_extra=extra, on_epoch=rrd,
                    bend_span_deg=info["bend_span_deg"], taxel_uv=info["taxel_uv"],
                    body_axis_deg=info["body_axis_deg"])
    finally:
        rrd.close()
    t_train = time.perf_counter() - t1
    best = next((r for r in res.history if r["epoch"] == res.best_epoch), None)
    rmse = f", val node RMSE {best['val_rmse_mm']:.4f} mm" if best else ""
    stop = " (stopped early)" if res.stopped_early else ""
    print(f"{out}: best epoch {res.best_epoch}, val loss {res.best_val_loss:.5g}{rmse}; "
          f"{len(res.history)} epochs done{stop}; data {t_prep:.0f} s + training {t_train:.0f} s this call")
    print(f"  checkpoint {res.best_checkpoint} (+ .json); metrics {out / 'metrics.csv'}, {out / 'metrics.rrd'}, "
          f"{out / 'loss_curve.png'}")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser(
        "train", help="train a deformer (gat, mlp, direct) on simulated MCAP datasets",
        description="Train a sensor-to-cage deformer from MCAP datasets (`tactoflow sim`): the config lists the "
                    "datasets, the filter stages that turn raw frames into tactile frames (the pipeline's own), the "
                    "cage, the label fit and the model; see docs/training.md. RUN_DIR receives best.safetensors + "
                    "best.json (what deformer_gat/mlp/direct load), last.* (resume), metrics.csv, metrics.rrd, "
                    "loss_curve.png, cage.json. Running it again on the same RUN_DIR resumes after the last epoch.",
        epilog="example:\n  tactoflow sim fabric-train --out data/fabric-train/\n"
               "  tactoflow sim fabric-val --out data/fabric-val/\n"
               "  tactoflow train configs/train_small.yaml --out runs/small\n",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", metavar="CONFIG.yaml", help="training config (docs/training.md)")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory (created; resumed when it holds a run)")
    p.add_argument("--restart", action="store_true", help="ignore a run in RUN_DIR and start over")
    p.add_argument("--epochs", type=int, help="override train.epochs")
    p.add_argument("--max-epochs", type=int, metavar="N", help="run at most N epochs in this call (resume later)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run it as `tactoflow train`")
