"""Closed-form deformation fields: a pure bend of curvature k and a pure twist of rate tau.

They are the fast mode and the test oracles for the mechanics (:mod:`tactoflow.sim.sheet`,
:mod:`tactoflow.sim.rod`): under the matching boundary conditions, without gravity and with
uniform stiffness, the solvers must reproduce them. Millimetres, radians.
"""

from __future__ import annotations

import numpy as np


def _frame(span: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    b = np.asarray(span, dtype=np.float64)
    b = b / np.linalg.norm(b)
    n = np.asarray(normal, dtype=np.float64)
    n = n - (n @ b) * b
    n = n / np.linalg.norm(n)
    a = np.cross(n, b)  # bend axis, in the surface, perpendicular to the span
    return a, b, n


def bend_sin(k: float, s: np.ndarray) -> np.ndarray:
    """sin(k s) / k, finite at k = 0."""
    return s * np.sinc(k * s / np.pi)


def bend_versin(k: float, s: np.ndarray) -> np.ndarray:
    """(1 - cos(k s)) / k = k s^2 / 2 * sinc^2(k s / 2 pi), finite at k = 0."""
    return 0.5 * k * s**2 * np.sinc(k * s / (2.0 * np.pi)) ** 2


def pure_bend(
    points: np.ndarray,  # [N, 3] mm
    curvature: float,  # 1/mm
    origin=(0.0, 0.0, 0.0),  # [3] a point on the neutral surface
    span=(1.0, 0.0, 0.0),  # [3] direction along which the surface curves
    normal=(0.0, 0.0, 1.0),  # [3] neutral-surface normal at rest
) -> np.ndarray:  # [N, 3]
    """Bend the flat neutral surface through ``origin`` to a cylinder of curvature ``k``.

    Positive curvature makes the ``+normal`` side convex (the ends move towards ``-normal``).
    A point at span coordinate s and normal offset w maps to radius 1/k + w at angle k s, so
    plane sections stay plane and normal (Euler-Bernoulli / Kirchhoff kinematics).
    """
    a, b, n = _frame(np.asarray(span), np.asarray(normal))
    x = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)  # [N, 3]
    s, t, w = x @ b, x @ a, x @ n  # [N]
    k = float(curvature)
    phi = k * s
    along = bend_sin(k, s) + w * np.sin(phi)  # [N]
    up = -bend_versin(k, s) + w * np.cos(phi)  # [N]
    out = origin + t[:, None] * a + along[:, None] * b + up[:, None] * n
    return out.astype(np.float32)


def pure_bend_rigid_beyond(
    points: np.ndarray,  # [N, 3]
    curvature: float,
    half_span: float,  # mm: the bend covers |s| <= half_span; beyond, sections move rigidly
    origin=(0.0, 0.0, 0.0),
    span=(1.0, 0.0, 0.0),
    normal=(0.0, 0.0, 1.0),
) -> np.ndarray:  # [N, 3]
    """:func:`pure_bend` over |s| <= half_span, continued rigidly (the clamp jaws) beyond it."""
    a, b, n = _frame(np.asarray(span), np.asarray(normal))
    x = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    s = x @ b
    sc = np.clip(s, -half_span, half_span)
    xc = x + (sc - s)[:, None] * b  # [N, 3] point pulled back to the bent region
    base = pure_bend(xc + origin, curvature, origin, b, n).astype(np.float64)  # [N, 3]
    phi = curvature * sc
    tangent = np.cos(phi)[:, None] * b - np.sin(phi)[:, None] * n  # [N, 3]
    return (base + (s - sc)[:, None] * tangent).astype(np.float32)


def rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """[..., 3, 3] Rodrigues rotation by ``angle`` [...] (rad) about the unit ``axis`` [3]."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    ang = np.asarray(angle, dtype=np.float64)[..., None, None]
    return np.eye(3) + np.sin(ang) * K + (1.0 - np.cos(ang)) * (K @ K)


def pure_twist(
    points: np.ndarray,  # [N, 3] mm
    rate: float,  # rad/mm
    origin=(0.0, 0.0, 0.0),  # [3] a point on the twist axis (zero rotation there)
    axis=(1.0, 0.0, 0.0),  # [3] twist axis direction
    half_span: float | None = None,  # beyond |s| > half_span sections rotate rigidly
) -> np.ndarray:  # [N, 3]
    """Rotate each cross-section about ``axis`` by ``rate * s`` (s measured along the axis)."""
    b = np.asarray(axis, dtype=np.float64)
    b = b / np.linalg.norm(b)
    o = np.asarray(origin, dtype=np.float64)
    x = np.asarray(points, dtype=np.float64) - o  # [N, 3]
    s = x @ b  # [N]
    if half_span is not None:
        s = np.clip(s, -half_span, half_span)
    R = rotation_about(b, rate * s)  # [N, 3, 3]
    return (o + np.einsum("nij,nj->ni", R, x)).astype(np.float32)
