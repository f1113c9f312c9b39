"""Summaries and the paper's Table I shape (Results, "Quantitative Results of Zero-Shot
Deformation Reconstruction") as Markdown.

``results`` maps a motion ("bending", "twisting") to per-frame metric lists keyed
``"<metric>/<region>"`` with metric in ``iou``, ``ssim``, ``chamfer_mm`` and region in
``centre``, ``full``, e.g. ``results["bending"]["chamfer_mm/full"] == [3.1, 2.9, ...]``.
Cells are mean +- std over frames (population std, ddof=0); a missing key prints "--"
(the paper has no centre-region SSIM). The "Average (full)" row pools the full-body
frames of every motion, which for equally long sequences is the paper's average.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from tactoflow.errors import TactoflowError

METRICS = (("iou", "IoU ↑", 2), ("ssim", "SSIM ↑", 3), ("chamfer_mm", "Chamfer (mm) ↓", 2))
REGIONS = (("centre", "center"), ("full", "full"))


def summarise(values: Sequence[float]) -> tuple[float, float]:
    """(mean, population std) of per-frame values; NaN frames are a user error, not skipped."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        raise TactoflowError("no values to summarise; evaluate at least one frame")
    if not np.all(np.isfinite(v)):
        raise TactoflowError(f"{int((~np.isfinite(v)).sum())} of {v.size} values are NaN/inf; fix the failing frames")
    return float(v.mean()), float(v.std())


def _cell(values: Sequence[float] | None, digits: int) -> str:
    if values is None or len(values) == 0:
        return "--"
    m, s = summarise(values)
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def table_one_markdown(results: Mapping[str, Mapping[str, Sequence[float]]]) -> str:
    """Markdown table: one row per motion x region (centre then full), then the pooled average."""
    if not results:
        raise TactoflowError("results is empty; pass {motion: {'iou/full': [...], ...}}")
    valid = {f"{m}/{r}" for m, _, _ in METRICS for r, _ in REGIONS}
    for motion, per in results.items():
        unknown = sorted(set(per) - valid)
        if unknown:
            raise TactoflowError(f"results[{motion!r}] has unknown keys {unknown}; use {sorted(valid)}")
    header = "| Deformation | " + " | ".join(h for _, h, _ in METRICS) + " |"
    lines = [header, "|" + "---|" * (len(METRICS) + 1)]
    for motion, per in results.items():
        for region, label in REGIONS:
            cells = [_cell(per.get(f"{m}/{region}"), d) for m, _, d in METRICS]
            if all(c == "--" for c in cells):
                continue
            lines.append(f"| {motion.capitalize()} ({label}) | " + " | ".join(cells) + " |")
    pooled = []
    for m, _, d in METRICS:
        vals = [v for per in results.values() for v in per.get(f"{m}/full", [])]
        pooled.append(_cell(vals, d))
    lines.append("| **Average (full)** | " + " | ".join(pooled) + " |")
    return "\n".join(lines) + "\n"


__all__ = ["summarise", "table_one_markdown", "METRICS", "REGIONS"]
