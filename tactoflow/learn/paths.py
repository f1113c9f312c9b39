"""Checkpoint file names, importable without torch (`tactoflow validate` checks them)."""

from __future__ import annotations

from pathlib import Path


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, config) paths for a checkpoint given by either file or by its stem."""
    p = Path(path)
    stem = str(p.with_suffix("") if p.suffix in (".safetensors", ".json") else p)
    return Path(stem + ".safetensors"), Path(stem + ".json")  # a dotted NAME (gat.v2) keeps its dots
