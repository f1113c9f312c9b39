"""Evaluation regions: the sensor-covered centre region versus the full body.

The paper (Results, Table I) reports each metric twice: over the region covered by the
tactile patch ("center") and over the whole robot ("full"). A region here is a simple
solid in the *canonical* (undeformed) frame; a point belongs to it when its canonical
position lies inside. Because predicted and ground-truth Gaussians share identities,
the same canonical mask selects corresponding subsets of both, however they deform.
``None`` stands for the full body everywhere a region is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.metrics._checks import points3, positive, vec3


@dataclass(frozen=True)
class BoxRegion:
    """Axis-aligned box [lo, hi] (mm, canonical frame), faces included."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = vec3("BoxRegion.lo", self.lo), vec3("BoxRegion.hi", self.hi)
        if np.any(hi < lo):
            raise TactoflowError(f"BoxRegion lo {lo.tolist()} exceeds hi {hi.tolist()}; swap or fix the corners")

    def contains(self, points: np.ndarray) -> np.ndarray:  # [N, 3] -> [N] bool
        p = points3("points", points, allow_empty=True)
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        return np.all((p >= lo) & (p <= hi), axis=1)


@dataclass(frozen=True)
class BallRegion:
    """Points within `radius` mm of `centre` (canonical frame), boundary included."""

    centre: tuple[float, float, float]
    radius: float

    def __post_init__(self) -> None:
        vec3("BallRegion.centre", self.centre)
        positive("BallRegion.radius", self.radius)

    def contains(self, points: np.ndarray) -> np.ndarray:  # [N, 3] -> [N] bool
        p = points3("points", points, allow_empty=True)
        d = p - np.asarray(self.centre, float)
        return np.einsum("ij,ij->i", d, d) <= float(self.radius) ** 2


Region = Union[BoxRegion, BallRegion]


def region_mask(canonical_points: np.ndarray, region: Optional[Region]) -> np.ndarray:
    """Bool [N]: which points (by canonical position, [N, 3] mm) are in `region`; all for None."""
    p = points3("canonical_points", canonical_points, allow_empty=True)
    if region is None:
        return np.ones(p.shape[0], dtype=bool)
    if not isinstance(region, (BoxRegion, BallRegion)):
        raise TactoflowError(
            f"region is a {type(region).__name__}; pass a BoxRegion, a BallRegion or None (full body)"
        )
    return region.contains(p)
