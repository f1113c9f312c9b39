"""Bending and twisting angles from a centreline (paper, Results, "Bending and Twisting
Angle Accuracy"), and their absolute errors in degrees.

Centreline. Points are binned along the body's long axis by a scalar coordinate ``s``
(``points @ axis`` by default; pass ``coords``, e.g. the *canonical* long-axis
coordinate of corresponding Gaussians, to follow a body that curls past 90 degrees); the
centreline is the per-bin centroid, parametrised by the mean ``s`` of each bin. Without
an ``axis`` the principal axis of the points (largest PCA eigenvector, sign fixed so its
largest component is positive) is used.

End segments. The proximal and distal end segments are the points whose ``s`` lies in
the first and last ``end_fraction`` (default 0.2) of the ``s`` range. A segment's
direction is, with ``canonical`` points (correspondences known), ``R axis`` where ``R``
is the Kabsch rotation taking the segment's canonical points to its deformed points;
without, the least-squares line through the segment's centreline centroids against ``s``.

Bending angle. The angle (0..180 deg) between the proximal and distal segment directions:
the two lines one draws along the ends of the body, as the paper measures by hand (Fig. 6).
A body bent between straight (clamped or rigid) end segments reads its full bend; a
constant-curvature arc of total angle theta reads exactly ``theta * (1 - end_fraction)``,
since a segment's direction is the arc's tangent at the segment's middle.

Twisting angle. The signed rotation (deg, right-handed about the distal tangent, the
tangent pointing proximal -> distal) of the distal end segment's material frame relative
to the proximal one, after the proximal frame is parallel-transported along the
centreline, so that bending alone gives zero twist. The end segments are the first and
last ``end_fraction`` of the length, as above. The material direction of a segment is:

- with ``canonical`` points (correspondences known): ``R d0``, where ``R`` is the Kabsch
  rotation taking the segment's canonical points to its deformed points and ``d0`` a fixed
  direction perpendicular to the canonical axis; the result lies in (-180, 180];
- without: the principal axis of the segment's cross-section (offsets from its centroid,
  perpendicular to the tangent). Its sign is unknowable, so the result is folded to
  (-90, 90] and a near-circular cross-section is refused.

Segments are measured whole, so a twist spread uniformly over the length reads as
``(1 - end_fraction)`` of the tip-to-base twist; a twist applied between clamped or rigid
end segments (the pneumatic twisting actuator) reads in full.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.metrics._checks import points3, unit3

DEFAULT_BINS = 20
DEFAULT_END_FRACTION = 0.2


def long_axis(points: np.ndarray) -> np.ndarray:
    """Unit [3]: principal axis of `points` [N, 3], largest-magnitude component positive."""
    p = points3("points", points)
    if p.shape[0] < 2:
        raise TactoflowError("long_axis needs at least 2 points; pass the body's points")
    _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
    a = vt[0]
    return a if a[np.argmax(np.abs(a))] > 0 else -a


def _coords(p: np.ndarray, axis: Optional[np.ndarray], coords: Optional[np.ndarray]) -> np.ndarray:
    if coords is not None:
        s = np.asarray(coords, dtype=np.float64)
        if s.shape != (p.shape[0],) or not np.all(np.isfinite(s)):
            raise TactoflowError(f"coords has shape {s.shape}, expected finite ({p.shape[0]},): one scalar per point")
        return s
    a = long_axis(p) if axis is None else unit3("axis", axis)
    return p @ a


def centreline(
    points: np.ndarray,
    *,
    axis: Optional[np.ndarray] = None,
    coords: Optional[np.ndarray] = None,
    n_bins: int = DEFAULT_BINS,
) -> tuple[np.ndarray, np.ndarray]:
    """(centres [M, 3] mm, s [M]): per-bin centroids of `points` [N, 3] along the long axis.

    Bins split [min s, max s] into `n_bins` equal parts; empty bins are dropped, and at
    least two non-empty bins are required.
    """
    p = points3("points", points)
    s = _coords(p, axis, coords)
    if int(n_bins) < 2:
        raise TactoflowError(f"n_bins is {n_bins}; use at least 2 bins along the centreline")
    lo, hi = float(s.min()), float(s.max())
    if hi - lo <= 0:
        raise TactoflowError("points have no extent along the long axis; pass a body or the right axis")
    b = np.minimum(((s - lo) / (hi - lo) * n_bins).astype(np.int64), n_bins - 1)
    count = np.bincount(b, minlength=n_bins)
    keep = count > 0
    if keep.sum() < 2:
        raise TactoflowError("fewer than 2 occupied centreline bins; pass more points or fewer bins")
    centres = np.stack([np.bincount(b, weights=p[:, k], minlength=n_bins) for k in range(3)], axis=1)
    s_mean = np.bincount(b, weights=s, minlength=n_bins)
    return centres[keep] / count[keep, None], s_mean[keep] / count[keep]


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] minimising |R (src - mean) - (dst - mean)|."""
    a, b = src - src.mean(axis=0), dst - dst.mean(axis=0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def _min_rotation(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`v` rotated by the smallest rotation taking unit `a` to unit `b` (Rodrigues)."""
    k = np.cross(a, b)
    sin, cos = np.linalg.norm(k), float(np.clip(a @ b, -1.0, 1.0))
    if sin < 1e-12:
        return v
    k = k / sin
    return v * cos + np.cross(k, v) * sin + k * (k @ v) * (1.0 - cos)


def _perp(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    w = v - (v @ t) * t
    n = np.linalg.norm(w)
    if n < 1e-9:
        raise TactoflowError("material direction is parallel to the centreline; check the axis or points")
    return w / n


def _cross_section_direction(pts: np.ndarray, t: np.ndarray) -> np.ndarray:
    off = pts - pts.mean(axis=0)
    off = off - np.outer(off @ t, t)
    w, v = np.linalg.eigh(off.T @ off)  # ascending; w[0] ~ 0 along t
    if w[2] <= 0 or w[1] / w[2] > 0.9:
        raise TactoflowError(
            "cross-section is nearly circular, so its orientation is undefined; pass canonical= points to "
            "measure twist by correspondence"
        )
    return v[:, 2]


def _line_direction(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    if c.shape[0] < 2:
        raise TactoflowError("an end segment holds fewer than 2 centreline bins; raise n_bins or end_fraction")
    ds = s - s.mean()
    t = (ds[:, None] * (c - c.mean(axis=0))).sum(axis=0)
    n = np.linalg.norm(t)
    if n == 0:
        raise TactoflowError("degenerate centreline end (zero direction); check the points")
    return t / n


class _Ends:
    """Both end segments of a body: masks, directions, and (with canonical) their rotations."""

    def __init__(self, points, canonical, axis, n_bins, end_fraction) -> None:
        p = points3("points", points)
        q = None
        if canonical is not None:
            q = points3("canonical", canonical)
            if q.shape != p.shape:
                raise TactoflowError(
                    f"canonical {q.shape} and points {p.shape} differ; pass one canonical row per point"
                )
        ref = q if q is not None else p
        a = long_axis(ref) if axis is None else unit3("axis", axis)
        s_pts = ref @ a
        if not 0.0 < float(end_fraction) < 0.5:
            raise TactoflowError(f"end_fraction is {end_fraction}; use a value in (0, 0.5)")
        self.c, self.s = centreline(p, coords=s_pts, n_bins=n_bins)
        lo, hi = float(s_pts.min()), float(s_pts.max())
        w = float(end_fraction) * (hi - lo)
        self.prox, self.dist = s_pts <= lo + w, s_pts >= hi - w
        if self.prox.sum() < 3 or self.dist.sum() < 3:
            raise TactoflowError("an end segment holds fewer than 3 points; pass more points or raise end_fraction")
        self.p, self.q, self.a, self.s_pts = p, q, a, s_pts
        if q is not None:
            self.r_p = _kabsch(q[self.prox], p[self.prox])
            self.r_d = _kabsch(q[self.dist], p[self.dist])
            self.t_p, self.t_d = self.r_p @ a, self.r_d @ a
        else:
            sp, sd = self.s <= lo + w, self.s >= hi - w
            self.t_p = _line_direction(self.c[sp], self.s[sp])
            self.t_d = _line_direction(self.c[sd], self.s[sd])


def end_directions(
    points: np.ndarray,
    *,
    canonical: Optional[np.ndarray] = None,
    axis: Optional[np.ndarray] = None,
    n_bins: int = DEFAULT_BINS,
    end_fraction: float = DEFAULT_END_FRACTION,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions [3], [3] of the proximal and distal end segments (module doc), pointing
    proximal -> distal. `points` [N, 3] deformed (mm); `canonical` [N, 3] optional."""
    e = _Ends(points, canonical, axis, n_bins, end_fraction)
    return e.t_p, e.t_d


def bending_angle(
    points: np.ndarray,
    *,
    canonical: Optional[np.ndarray] = None,
    axis: Optional[np.ndarray] = None,
    n_bins: int = DEFAULT_BINS,
    end_fraction: float = DEFAULT_END_FRACTION,
) -> float:
    """Bending angle (deg, 0..180) between the end-segment directions of `points` [N, 3]."""
    t0, t1 = end_directions(points, canonical=canonical, axis=axis, n_bins=n_bins, end_fraction=end_fraction)
    return float(np.degrees(np.arccos(np.clip(t0 @ t1, -1.0, 1.0))))


def twist_angle(
    points: np.ndarray,
    *,
    canonical: Optional[np.ndarray] = None,
    axis: Optional[np.ndarray] = None,
    n_bins: int = DEFAULT_BINS,
    end_fraction: float = DEFAULT_END_FRACTION,
) -> float:
    """Signed twist (deg) of the distal end segment relative to the proximal one (module doc).

    `points` [N, 3] are the deformed points (mm); `canonical` [N, 3], when given, their
    undeformed positions (one row per point), and `axis` the long axis in that frame
    (else the principal axis of `canonical`, or of `points`).
    """
    e = _Ends(points, canonical, axis, n_bins, end_fraction)
    p, a = e.p, e.a
    if e.q is not None:
        d0 = _perp(np.eye(3)[int(np.argmin(np.abs(a)))], a)
        m_p, m_d = _perp(e.r_p @ d0, e.t_p), _perp(e.r_d @ d0, e.t_d)
    else:
        m_p = _cross_section_direction(p[e.prox], e.t_p)
        m_d = _cross_section_direction(p[e.dist], e.t_d)
    # parallel transport of m_p along the centreline, from the proximal to the distal segment
    s_p, s_d = float(e.s_pts[e.prox].mean()), float(e.s_pts[e.dist].mean())
    inner = e.c[(e.s > s_p) & (e.s < s_d)]
    path = np.vstack([p[e.prox].mean(axis=0), inner, p[e.dist].mean(axis=0)])
    chords = np.diff(path, axis=0)
    norms = np.linalg.norm(chords, axis=1)
    tangents = [e.t_p] + [ch / n for ch, n in zip(chords, norms) if n > 1e-12] + [e.t_d]
    m = m_p
    for t0, t1 in zip(tangents[:-1], tangents[1:]):
        m = _min_rotation(t0, t1, m)
    m = _perp(m, e.t_d)
    angle = float(np.degrees(np.arctan2(e.t_d @ np.cross(m, m_d), m @ m_d)))
    if e.q is None:  # the cross-section axis is known only up to sign
        angle = (angle + 90.0) % 180.0 - 90.0
        if angle == -90.0:
            angle = 90.0
    return angle


def angle_error(pred_deg: float, gt_deg: float, *, period: float = 360.0) -> float:
    """Absolute angle error (deg), the difference wrapped into [0, period / 2]."""
    d = abs(float(pred_deg) - float(gt_deg)) % period
    return min(d, period - d)
