"""A closed-form constant-curvature bend of a splat: a stand-in deformation for demos.

A PneuNet actuator bends, to first order, into a circular arc (Mosadegh et al. 2014).
This module bends a straight body that way, with no network and no simulation, so the
renderer has a deformed robot to draw before a trained deformer exists. Centres move
on the arc and each Gaussian's rotation turns with the local tangent; scales and
colours stay as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians

AXES = "xyz"


@dataclass(frozen=True)
class BendFrame:
    """Where the bend lives in the body: which axis runs along it and which way it curls.

    Attributes:
        along: index of the body's long axis (0, 1, 2 = x, y, z).
        toward: index of the axis the tip curls toward (the thickness direction).
        sign: +1 curls toward +toward, -1 toward -toward.
        base: coordinate along `along` where the body is clamped (mm); the bend starts there.
        length: length of the body along `along` (mm).
        neutral: coordinate along `toward` of the neutral (unstretched) layer (mm).
    """

    along: int
    toward: int
    sign: float
    base: float
    length: float
    neutral: float


def bend_frame(means: np.ndarray, along: str = "auto", toward: str = "auto", sign: float = 1.0) -> BendFrame:
    """The bend frame of a body with centres `means` [N, 3] mm: `auto` picks the longest
    extent as `along` and the shortest remaining one as `toward`; the base is the low end."""
    if means.shape[0] == 0:
        raise TactoflowError("cannot bend an empty splat; load an object with at least one Gaussian")
    lo, hi = means.min(0), means.max(0)  # [3], [3]
    ext = hi - lo
    a = int(np.argmax(ext)) if along == "auto" else _axis(along, "along")
    rest = [i for i in range(3) if i != a]
    t = min(rest, key=lambda i: ext[i]) if toward == "auto" else _axis(toward, "toward")
    if t == a:
        raise TactoflowError(f"bend along={AXES[a]!r} and toward={AXES[t]!r} are the same axis; pick two different axes")
    return BendFrame(along=a, toward=t, sign=1.0 if sign >= 0 else -1.0, base=float(lo[a]),
                     length=float(max(ext[a], 1e-6)), neutral=float(0.5 * (lo[t] + hi[t])))


def _axis(name: str, what: str) -> int:
    if name not in ("x", "y", "z"):
        raise TactoflowError(f"bend {what}={name!r}: choose x, y, z or auto")
    return AXES.index(name)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions, a [N, 4] or [4] times b [N, 4]."""
    aw, ax, ay, az = np.moveaxis(np.broadcast_to(a, b.shape), -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def bend(g: Gaussians, frame: BendFrame, angle_deg: float) -> Gaussians:
    """`g` bent so that its tip turns by `angle_deg` (0 = unchanged) about the base.

    Constant curvature k = angle / length: the point at arc length s = x_along - base and
    height h = sign * (x_toward - neutral) above the neutral layer goes to
    base + (R - h) sin(k s) along, neutral + sign * (R - (R - h) cos(k s)) toward, R = 1 / k;
    beyond the ends the body continues straight (s clamped, then the tangent extended).
    """
    if not math.isfinite(angle_deg):
        raise TactoflowError(f"bend angle {angle_deg} is not finite; pass degrees, e.g. 60")
    if abs(angle_deg) < 1e-9 or g.n == 0:
        return g
    a, t, sg = frame.along, frame.toward, frame.sign
    k = math.radians(angle_deg) / frame.length  # curvature, 1/mm
    m = g.means.astype(np.float64)  # [N, 3]
    s = m[:, a] - frame.base  # [N] arc length from the base
    h = sg * (m[:, t] - frame.neutral)  # [N] height above the neutral layer, toward the bend
    s_in = np.clip(s, 0.0, frame.length)
    extra = s - s_in  # [N] beyond the base (< 0) or the tip (> 0): continue along the tangent
    theta = k * s_in  # [N] tangent angle
    r = 1.0 / k
    out = m.copy()
    out[:, a] = frame.base + (r - h) * np.sin(theta) + extra * np.cos(theta)
    out[:, t] = frame.neutral + sg * (r - (r - h) * np.cos(theta) + extra * np.sin(theta))
    # The rotation taking the along axis to the tangent (about along x toward, scaled by sign).
    axis = np.zeros(3)
    axis[3 - a - t] = 1.0
    # e_along x e_toward is +e_other for a cyclic (a, t), -e_other otherwise.
    cyclic = (t - a) % 3 == 1
    axis *= (1.0 if cyclic else -1.0) * sg
    half = 0.5 * theta  # [N]
    rot = np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * axis[None, :]], axis=1)  # [N, 4]
    quats = _quat_mul(rot, g.quats.astype(np.float64))  # [N, 4] world rotation after the bend
    return replace(g, means=out.astype(np.float32), quats=quats.astype(np.float32))


def shade(g: Gaussians, base_rgb: np.ndarray, light: np.ndarray, amount: float) -> Gaussians:
    """`g` with its DC colour set to `base_rgb` [N, 3] lit by a distant light `light` [3]:
    rgb = base * ((1 - amount) + amount * max(0, n . l)), n the local +z axis (the outward
    face normal of a Gaussian sampled from a mesh), rotated by the Gaussian's quaternion.
    Gaussians that are not flat discs (interior ones) have no normal and get the mean
    light, 0.5. Only for sampled objects: a trained splat's colours contain their lighting."""
    from .sh import C0

    q = g.quats.astype(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)  # [N, 4]
    w, x, y, z = q.T
    normal = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)  # [N, 3] R e_z
    l = np.asarray(light, np.float64)
    lam = np.clip(normal @ (l / np.linalg.norm(l)), 0.0, 1.0)  # [N]
    flat = g.scales[:, 2] < 0.5 * g.scales[:, :2].min(axis=1)  # [N] a disc: local z is its normal
    lam = np.where(flat, lam, 0.5)
    rgb = base_rgb * ((1.0 - amount) + amount * lam)[:, None]  # [N, 3]
    sh = g.sh.copy()
    sh[:, 0] = (rgb - 0.5) / C0
    return replace(g, sh=sh.astype(np.float32))
