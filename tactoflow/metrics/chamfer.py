"""Chamfer distance between point sets, in millimetres (paper, Results, Table I).

Our convention (:func:`chamfer_distance`), the one we report: for every point the
*unsquared* Euclidean distance to its nearest neighbour in the other set; the mean over
each set; the two directional means averaged:

    CD(P, Q) = 1/2 * ( mean_{p in P} min_{q in Q} |p - q|  +  mean_{q in Q} min_{p in P} |q - p| )   [mm]

For comparison, :func:`chamfer_distance_pytorch3d` gives ``pytorch3d.loss.chamfer_distance``
with its defaults (norm=2, point_reduction="mean", single set pair): squared distances,
mean per direction, the two *summed* (mm^2). It is not the square of ours.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from tactoflow.metrics._checks import mask1, points3


def nearest_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """[N] Euclidean distance (mm) from each `src` [N, 3] point to its nearest `dst` [M, 3] point."""
    s, d = points3("src", src), points3("dst", dst)
    dist, _ = cKDTree(d).query(s, k=1)
    return dist


def _masked(name: str, points: np.ndarray, mask: Optional[np.ndarray]) -> np.ndarray:
    p = points3(name, points)
    return p if mask is None else points3(f"{name}[{name}_mask]", p[mask1(f"{name}_mask", mask, p.shape[0])])


def chamfer_directions(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    pred_mask: Optional[np.ndarray] = None,
    gt_mask: Optional[np.ndarray] = None,
) -> tuple[float, float]:
    """(accuracy, completeness) in mm: mean NN distance pred -> gt, and gt -> pred."""
    p, g = _masked("pred", pred, pred_mask), _masked("gt", gt, gt_mask)
    return float(nearest_distances(p, g).mean()), float(nearest_distances(g, p).mean())


def chamfer_distance(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    pred_mask: Optional[np.ndarray] = None,
    gt_mask: Optional[np.ndarray] = None,
) -> float:
    """Symmetric Chamfer distance (mm, unsquared, mean per direction, directions averaged).

    `pred` [N, 3] and `gt` [M, 3] in mm; the optional bool masks ([N], [M]) restrict each
    set, e.g. to the sensor-covered centre region via :func:`region_mask` on canonical points.
    """
    a, b = chamfer_directions(pred, gt, pred_mask=pred_mask, gt_mask=gt_mask)
    return 0.5 * (a + b)


def chamfer_distance_pytorch3d(
    pred: np.ndarray,
    gt: np.ndarray,
    *,
    pred_mask: Optional[np.ndarray] = None,
    gt_mask: Optional[np.ndarray] = None,
) -> float:
    """pytorch3d's default Chamfer: mean squared NN distance each way, summed (mm^2)."""
    p, g = _masked("pred", pred, pred_mask), _masked("gt", gt, gt_mask)
    return float(np.mean(nearest_distances(p, g) ** 2) + np.mean(nearest_distances(g, p) ** 2))
