"""Deformer checkpoints: weights in safetensors, everything else in a JSON config beside them.

A checkpoint is two files with one stem: ``NAME.safetensors`` (tensors only) and
``NAME.json`` (model kind, constructor arguments, cage dims, sensor H x W, time_mode,
normalisation statistics, format version, the SHA-256 of the weights file). Neither format
can run code when loaded (no pickle). Any of the two paths, or the stem, opens it.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from tactoflow.errors import TactoflowError, where_relative
from tactoflow.learn.models import MODEL_KINDS, build_model
from tactoflow.learn.paths import checkpoint_paths

FORMAT = "tactoflow-deformer"
VERSION = 1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _shape_str(shape) -> str:
    return "x".join(str(int(v)) for v in shape)


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    *,
    extra: dict[str, Any] | None = None,
    tensors: dict[str, torch.Tensor] | None = None,
) -> tuple[Path, Path]:
    """Write ``model`` as NAME.safetensors + NAME.json; returns both paths.

    ``extra`` is stored under ``"extra"`` in the JSON (e.g. training metrics, epoch);
    ``tensors`` are stored beside the weights under ``"extra/<key>"`` (e.g. optimiser state).
    The weights file is written first and the JSON last, each by rename, so a crash leaves
    either the old checkpoint or a weights file with no matching config (reported on load).
    """
    wpath, cpath = checkpoint_paths(path)
    wpath.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for k, v in (tensors or {}).items():
        state[f"extra/{k}"] = v.detach().cpu().contiguous()
    tmp = wpath.with_suffix(".safetensors.tmp")
    save_file(state, str(tmp), metadata={"format": FORMAT, "version": str(VERSION)})
    tmp.replace(wpath)
    config = {
        "format": FORMAT,
        "version": VERSION,
        "kind": model.kind,
        "model": model.config(),
        "sensor_hw": list(model.sensor_hw),
        "cage_dims": list(getattr(model, "cage_dims", [])) or None,
        "n_points": getattr(model, "n_points", None),
        "time_mode": model.time_mode,
        "normalisation": {
            "frame_mean": model.frame_mean.cpu().tolist(),
            "frame_std": model.frame_std.cpu().tolist(),
            "disp_scale_mm": model.disp_scale_mm,
        },
        "weights_sha256": _sha256(wpath),
        "torch_version": torch.__version__,
        "extra": extra or {},
    }
    tmpc = cpath.with_suffix(".json.tmp")
    tmpc.write_text(json.dumps(config, indent=1))
    tmpc.replace(cpath)
    return wpath, cpath


def read_config(path: str | Path) -> dict[str, Any]:
    """The JSON config of a checkpoint, validated for format and version."""
    wpath, cpath = checkpoint_paths(path)
    if not cpath.is_file():
        raise TactoflowError(
            f"checkpoint config {cpath} not found{where_relative(cpath)}; a checkpoint is NAME.safetensors + "
            "NAME.json, written by `tactoflow train CONFIG --out RUN` as RUN/best"
        )
    try:
        config = json.loads(cpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TactoflowError(f"checkpoint config {cpath} is corrupt ({e}); re-export or retrain") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise TactoflowError(f"{cpath} is not a tactoflow deformer checkpoint config (format != {FORMAT!r})")
    if config.get("version") != VERSION:
        raise TactoflowError(
            f"checkpoint {cpath} has format version {config.get('version')}, this tactoflow reads "
            f"version {VERSION}; upgrade tactoflow or re-export the checkpoint"
        )
    if config.get("kind") not in MODEL_KINDS:
        raise TactoflowError(f"checkpoint {cpath} has unknown model kind {config.get('kind')!r}")
    return config


def load_checkpoint(
    path: str | Path,
    *,
    cage_dims: tuple[int, int, int] | None = None,
    sensor_hw: tuple[int, int] | None = None,
    kind: str | None = None,
    device: str | torch.device = "cpu",
    return_extra_tensors: bool = False,
):
    """Load a checkpoint into a fresh model in eval mode; returns (model, config).

    ``cage_dims``/``sensor_hw``/``kind``: what the pipeline expects; a checkpoint for another
    cage or sensor grid raises :class:`TactoflowError` naming both shapes. With
    ``return_extra_tensors`` also returns the ``extra/*`` tensors as a third item.
    """
    wpath, cpath = checkpoint_paths(path)
    config = read_config(cpath)
    if kind is not None and config["kind"] != kind:
        raise TactoflowError(
            f"checkpoint {wpath} holds a {config['kind']!r} model, the stage expects {kind!r}; "
            f"use a {kind} checkpoint or the deformer_{config['kind']} plugin"
        )
    ck_hw = tuple(config["sensor_hw"])
    if sensor_hw is not None and tuple(sensor_hw) != ck_hw:
        raise TactoflowError(
            f"checkpoint {wpath} is for a {_shape_str(ck_hw)} sensor grid, the pipeline has "
            f"{_shape_str(sensor_hw)}; use a checkpoint trained on {_shape_str(sensor_hw)} frames or retrain"
        )
    ck_cage = tuple(config["cage_dims"]) if config.get("cage_dims") else None
    if cage_dims is not None and ck_cage is not None and tuple(cage_dims) != ck_cage:
        raise TactoflowError(
            f"checkpoint {wpath} is for a {_shape_str(ck_cage)} cage "
            f"({math.prod(ck_cage)} nodes), the pipeline has a {_shape_str(cage_dims)} cage "
            f"({math.prod(cage_dims)} nodes); use a matching checkpoint or retrain"
        )
    if not wpath.is_file():
        raise TactoflowError(f"checkpoint weights {wpath} not found (config {cpath} exists)")
    if config.get("weights_sha256") != _sha256(wpath):
        raise TactoflowError(
            f"checkpoint weights {wpath} do not match their config (SHA-256 differs): the file is "
            "truncated, corrupt or from another save; re-copy or retrain"
        )
    try:
        tensors = load_file(str(wpath))
    except (SafetensorError, OSError, ValueError) as e:
        raise TactoflowError(f"checkpoint weights {wpath} are corrupt ({e}); re-copy or retrain") from None
    extras = {k[len("extra/") :]: v for k, v in tensors.items() if k.startswith("extra/")}
    weights = {k: v for k, v in tensors.items() if not k.startswith("extra/")}
    model = _build(config, weights, wpath)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(weights))
    unexpected = sorted(set(weights) - set(expected))
    bad = [k for k in expected if k in weights and weights[k].shape != expected[k].shape]
    if missing or unexpected or bad:
        raise TactoflowError(
            f"checkpoint weights {wpath} do not fit a {config['kind']} model with config "
            f"{config['model']} (missing {missing[:3]}, unexpected {unexpected[:3]}, "
            f"wrong shape {bad[:3]}); the file is corrupt or from another version"
        )
    model.load_state_dict(weights)
    model.to(device).eval()
    return (model, config, extras) if return_extra_tensors else (model, config)


def _build(config: dict[str, Any], weights: dict[str, torch.Tensor], wpath: Path):
    kw = dict(config["model"])
    norm = config.get("normalisation") or {}
    try:
        kw["frame_mean"] = torch.tensor(norm["frame_mean"], dtype=torch.float32)
        kw["frame_std"] = torch.tensor(norm["frame_std"], dtype=torch.float32)
        kw["disp_scale_mm"] = float(norm["disp_scale_mm"])
        if config["kind"] == "gat":
            kw["edge_index"] = weights["edge_index"]
        if config["kind"] == "direct":
            kw.pop("n_points", None)
            kw["points"] = weights["points"]
        kw["cage_dims"] = tuple(kw["cage_dims"]) if "cage_dims" in kw else None
        if kw["cage_dims"] is None:
            kw.pop("cage_dims")
        kw["sensor_hw"] = tuple(kw["sensor_hw"])
        return build_model(config["kind"], **kw)
    except (KeyError, TypeError, ValueError) as e:
        raise TactoflowError(
            f"checkpoint {wpath} has an incomplete or invalid config ({type(e).__name__}: {e}); "
            "re-export or retrain"
        ) from None
