"""Place the patch on the object from fiducial markers: a Procrustes / Umeyama fit.

Paper: four markers on the patch, measured again on the object. The fit finds the
rotation R, translation t (mm) and, optionally, the uniform scale s minimising
``sum_i |s R p_i + t - q_i|^2`` (Umeyama 1991, "Least-squares estimation of
transformation parameters between two point patterns", eqs. 40-42). The rotation is
:func:`tactoflow.geometry.rotations.kabsch` (the same SVD with the reflection fix);
the scale is ``s = sum_i <R p'_i, q'_i> / sum_i |p'_i|^2`` over centred points, which is
Umeyama's ``tr(D S) / sigma_p^2``. Degenerate markers (duplicates, collinear) are refused.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.geometry.rotations import kabsch, rotmat_to_quat

__all__ = ["FiducialFit", "fit_fiducials", "load_markers"]

#: markers closer than this (mm) count as the same marker
MIN_SEPARATION_MM = 0.5
#: smallest / largest spread of the markers below this is "collinear"
MIN_PLANARITY = 1e-3


@dataclass(frozen=True)
class FiducialFit:
    """``object = scale * rotation @ patch + translation`` (mm), and how well it fits."""

    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3] mm
    scale: float
    residuals_mm: np.ndarray  # [M] distance of each fitted marker from its measured position
    patch_markers: np.ndarray  # [M, 3] mm, patch frame
    object_markers: np.ndarray  # [M, 3] mm, object frame

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_mm**2)))

    @property
    def max_mm(self) -> float:
        return float(self.residuals_mm.max())

    def apply(self, patch_points: np.ndarray) -> np.ndarray:
        """[N, 2|3] patch-frame points (mm; z = 0 on the patch) -> [N, 3] object frame."""
        p = _as3(np.asarray(patch_points, np.float64), "points")
        return self.scale * p @ self.rotation.T + self.translation

    def cage(self, **kwargs):
        """The patch's cage on the object (:func:`tactoflow.geometry.cage.cage_from_fiducials`), scale applied to the patch markers."""
        from tactoflow.geometry.cage import cage_from_fiducials

        return cage_from_fiducials(self.object_markers, self.patch_markers * self.scale, **kwargs)

    def to_json(self) -> dict:
        return {"rotation": self.rotation.tolist(), "quaternion_wxyz": rotmat_to_quat(self.rotation).tolist(),
                "translation_mm": self.translation.tolist(), "scale": self.scale,
                "residuals_mm": self.residuals_mm.tolist(), "rms_mm": self.rms_mm, "max_mm": self.max_mm}


def _as3(a: np.ndarray, name: str) -> np.ndarray:
    if a.ndim != 2 or a.shape[1] not in (2, 3):
        raise TactoflowError(f"{name} markers have shape {a.shape}; give M rows of x, y (patch plane) or x, y, z in mm")
    if a.shape[1] == 2:
        a = np.concatenate([a, np.zeros((len(a), 1))], axis=1)
    return a


def _check(points: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(points)):
        raise TactoflowError(f"{name} markers contain NaN or inf; re-measure them")
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)  # [M, M]
    i, j = np.triu_indices(len(points), 1)
    close = np.nonzero(d[i, j] < MIN_SEPARATION_MM)[0]
    if len(close):
        a, b = i[close[0]], j[close[0]]
        raise TactoflowError(f"{name} markers {a + 1} and {b + 1} are the same point ({d[a, b]:.3f} mm apart); "
                             "each marker must be measured at its own position")
    sv = np.linalg.svd(points - points.mean(0), compute_uv=False)  # [3]
    if sv[1] < MIN_PLANARITY * sv[0]:
        raise TactoflowError(f"{name} markers are collinear (spread {sv[0]:.2f} mm along a line, {sv[1]:.4f} mm across); "
                             "place the fiducials so that they span an area, not a line")


def fit_fiducials(patch_markers: np.ndarray, object_markers: np.ndarray, *, scale: bool = False) -> FiducialFit:
    """Fit ``object ~ s R patch + t`` from M >= 3 marker pairs (the paper uses four).

    ``patch_markers`` [M, 2|3] in the patch frame (mm, the patch plane is z = 0),
    ``object_markers`` [M, 3] where the same markers were measured on the object (mm).
    ``scale=False`` keeps s = 1 (a rigid fit). Raises TactoflowError for mismatched
    counts, duplicate or collinear markers, or a scale that comes out <= 0.
    """
    p = _as3(np.asarray(patch_markers, np.float64), "patch")  # [M, 3]
    q = np.asarray(object_markers, np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise TactoflowError(f"object markers have shape {q.shape}; give M rows of x, y, z in mm")
    if len(p) != len(q):
        raise TactoflowError(f"{len(p)} patch markers but {len(q)} object markers; give the same markers in the same order")
    if len(p) < 3:
        raise TactoflowError(f"{len(p)} marker pairs; a pose needs at least 3 non-collinear markers (the patch has four)")
    _check(p, "patch")
    _check(q, "object")
    rot, _ = kabsch(p, q)  # [3, 3]; the optimal rotation does not depend on the scale
    pc, qc = p - p.mean(0), q - q.mean(0)
    s = float(np.sum((pc @ rot.T) * qc) / np.sum(pc**2)) if scale else 1.0
    if s <= 0:
        raise TactoflowError("the fitted scale is not positive; the markers are probably listed in a different order on the object")
    t = q.mean(0) - s * rot @ p.mean(0)  # [3]
    res = np.linalg.norm(s * p @ rot.T + t - q, axis=1)  # [M]
    return FiducialFit(rotation=rot, translation=t, scale=s, residuals_mm=res, patch_markers=p, object_markers=q)


def load_markers(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A markers file: JSON ``{"patch": [[x, y(, z)], ...], "object": [[x, y, z], ...]}`` in mm."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise TactoflowError(f"markers file {p} not found; give a JSON file with 'patch' and 'object' lists") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TactoflowError(f"markers file {p} is not valid JSON ({e}); fix it") from None
    if not isinstance(doc, dict) or "patch" not in doc or "object" not in doc:
        raise TactoflowError(f"markers file {p}: expected {{\"patch\": [[x, y], ...], \"object\": [[x, y, z], ...]}} (mm)")
    try:
        return np.asarray(doc["patch"], np.float64), np.asarray(doc["object"], np.float64)
    except (TypeError, ValueError):
        raise TactoflowError(f"markers file {p}: 'patch' and 'object' must be lists of number lists (mm)") from None
