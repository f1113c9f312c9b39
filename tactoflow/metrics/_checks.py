"""Shape checks shared by the metrics: user-supplied arrays raise TactoflowError, never assert."""

from __future__ import annotations

import numpy as np

from tactoflow.errors import TactoflowError


def points3(name: str, points: object, *, allow_empty: bool = False) -> np.ndarray:
    """`points` as a float64 [N, 3] array, or a TactoflowError naming `name` and the fix."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise TactoflowError(f"{name} has shape {arr.shape}, expected (N, 3); pass one xyz row per point in mm")
    if not allow_empty and arr.shape[0] == 0:
        raise TactoflowError(f"{name} is empty; pass at least one point (check the region mask selects some)")
    if not np.all(np.isfinite(arr)):
        raise TactoflowError(f"{name} contains NaN or inf; drop non-finite points before computing metrics")
    return arr


def mask1(name: str, mask: object, n: int) -> np.ndarray:
    """`mask` as a bool [n] array, or a TactoflowError naming `name`."""
    arr = np.asarray(mask)
    if arr.shape != (n,) or arr.dtype != np.bool_:
        raise TactoflowError(
            f"{name} has shape {arr.shape} and dtype {arr.dtype}, expected bool ({n},); "
            "build it with tactoflow.metrics.region_mask(canonical_points, region)"
        )
    return arr


def vec3(name: str, v: object) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise TactoflowError(f"{name} is {arr.tolist()!r}, expected three finite numbers (x, y, z)")
    return arr


def unit3(name: str, v: object) -> np.ndarray:
    arr = vec3(name, v)
    norm = float(np.linalg.norm(arr))
    if norm == 0.0:
        raise TactoflowError(f"{name} is the zero vector; pass a non-zero direction such as (1, 0, 0)")
    return arr / norm


def positive(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise TactoflowError(f"{name} is {value!r}; it must be a positive number")
    return v
