"""A clamped Kirchhoff rod (inextensible, unshearable Cosserat rod) for elongated soft robots.

The robot's neutral line is a rod of n segments with piecewise-constant material curvature
kappa = (k1, k2, tau) (1/mm; bending about d1, d2 and twist about d3). Pneumatic actuation
is an intrinsic (spontaneous) curvature or twist kappa_hat(s); gravity is a dead load. For
a clamped base and a free tip the internal moment is known from the shape alone,

    m(s) = sum_{segments j distal of s} (c_j - r(s)) x m_j g,

so the statics reduce to the fixed point kappa = kappa_hat + B^-1 R(s)^T m(s) (Kirchhoff's
constitutive law m = R B (kappa - kappa_hat)), iterated with relaxation. Each segment is
integrated exactly for constant kappa, so with no gravity a uniform kappa_hat gives an
exact circular arc (pure bend) or a uniform twist: the closed-form oracles.
The body follows its cross-sections: a point at arc length s and material offset d maps
to r(s) + R(s) d (plane sections stay plane). Units: mm, N, kg, N mm^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from tactoflow.errors import TactoflowError


def _hat(w: np.ndarray) -> np.ndarray:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [np.stack([z, -w[..., 2], w[..., 1]], -1), np.stack([w[..., 2], z, -w[..., 0]], -1),
         np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _exp_and_v(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SO(3) exponential Exp(phi) and V(phi) = int_0^1 Exp(t phi) dt, for phi [..., 3]."""
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = _hat(phi)
    K2 = K @ K
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    c = np.where(small, 1.0 / 6 - th**2 / 120, (ths - np.sin(ths)) / ths**3)
    eye = np.eye(3)
    return eye + a * K + b * K2, eye + b * K + c * K2


@dataclass(frozen=True, kw_only=True)
class RodParams:
    """Rod stiffness and loading. ``stiffness`` = (EI_1, EI_2, GJ) in N mm^2 about d1, d2, d3."""

    length_mm: float
    stiffness: tuple[float, float, float]
    mass_kg: float
    n_segments: int = 80
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0)  # m/s^2, world frame
    com_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # section centroid, material frame


@dataclass
class RodState:
    """Solved rod: s [n+1] rest arc length (mm), r [n+1, 3] neutral-line nodes (mm),
    R [n+1, 3, 3] material frames (columns d1, d2, d3), kappa [n, 3] (1/mm), iterations."""

    s: np.ndarray
    r: np.ndarray
    R: np.ndarray
    kappa: np.ndarray
    iterations: int


class KirchhoffRod:
    """Clamped-base, free-tip Kirchhoff rod; ``base`` [3] and ``frame`` [3, 3] are the clamp."""

    def __init__(self, params: RodParams, base: np.ndarray, frame: np.ndarray):
        self.p = params
        self.base = np.asarray(base, dtype=np.float64)
        self.frame = np.asarray(frame, dtype=np.float64)
        n = params.n_segments
        self.ds = params.length_mm / n
        self.s = np.linspace(0.0, params.length_mm, n + 1)
        self.s_mid = 0.5 * (self.s[1:] + self.s[:-1])
        self.B = np.asarray(params.stiffness, dtype=np.float64)  # [3]
        self.f = (params.mass_kg / n) * np.asarray(params.gravity, dtype=np.float64)  # [3] N per segment

    def integrate(self, kappa: np.ndarray, stretch: np.ndarray | float = 1.0):
        """Nodes r [n+1, 3], frames R [n+1, 3, 3], segment centroids c [n, 3], mid frames [n, 3, 3]."""
        n = kappa.shape[0]
        ds = self.ds * np.broadcast_to(np.asarray(stretch, dtype=np.float64), (n,))
        E, V = _exp_and_v(kappa * ds[:, None])  # [n, 3, 3]
        Eh, Vh = _exp_and_v(kappa * (0.5 * ds)[:, None])
        R = np.empty((n + 1, 3, 3))
        r = np.empty((n + 1, 3))
        R[0], r[0] = self.frame, self.base
        e3 = np.array([0.0, 0.0, 1.0])
        for k in range(n):
            r[k + 1] = r[k] + ds[k] * (R[k] @ (V[k] @ e3))
            R[k + 1] = R[k] @ E[k]
        Rm = R[:-1] @ Eh  # [n, 3, 3]
        mid = r[:-1] + (0.5 * ds)[:, None] * np.einsum("nij,nj->ni", R[:-1] @ Vh, np.broadcast_to(e3, (n, 3)))
        c = mid + np.einsum("nij,j->ni", Rm, np.asarray(self.p.com_offset_mm, dtype=np.float64))
        return r, R, c, Rm, mid

    def solve(
        self,
        kappa_hat: np.ndarray,  # [n, 3] intrinsic material curvature (1/mm)
        stretch: np.ndarray | float = 1.0,  # axial stretch of each segment (fibre-reinforced extension)
        kappa_init: np.ndarray | None = None,  # [n, 3] warm start
        tol: float = 1e-9,
        max_iter: int = 200,
        relax: float = 0.8,
    ) -> RodState:
        kappa_hat = np.asarray(kappa_hat, dtype=np.float64)
        kappa = kappa_hat.copy() if kappa_init is None else np.asarray(kappa_init, dtype=np.float64).copy()
        for it in range(1, max_iter + 1):
            r, R, c, Rm, mid = self.integrate(kappa, stretch)
            # moments about each segment midpoint from the segments distal of it
            F_suffix = np.cumsum(np.broadcast_to(self.f, c.shape)[::-1], axis=0)[::-1]  # [n, 3] sum_{j>=k} f
            cxf = np.cross(c, self.f)  # [n, 3]
            M_suffix = np.cumsum(cxf[::-1], axis=0)[::-1]
            F_after = np.vstack([F_suffix[1:], np.zeros((1, 3))])
            M_after = np.vstack([M_suffix[1:], np.zeros((1, 3))])
            m = M_after - np.cross(mid, F_after) + 0.5 * np.cross(c - mid, self.f)  # [n, 3] world
            mu = np.einsum("nji,nj->ni", Rm, m)  # material frame
            new = kappa_hat + mu / self.B
            delta = np.max(np.abs(new - kappa))
            kappa = kappa + relax * (new - kappa)
            if delta < tol:
                break
        else:
            raise TactoflowError(f"rod statics did not converge in {max_iter} iterations: gravity "
                                 f"{np.linalg.norm(self.p.gravity):.3g} m/s^2 is too strong for this body's stiffness; "
                                 "lower it (tactoflow sim --gravity X,Y,Z)")
        r, R, *_ = self.integrate(kappa, stretch)
        return RodState(s=self.s * np.mean(stretch), r=r, R=R, kappa=kappa, iterations=it)


class RodBodyMap:
    """Carries body points with their cross-sections: rest point p -> (s, d), deformed
    r(s) + R(s) d. Positions use a cubic spline and frames a slerp over the rod nodes."""

    def __init__(self, rod: KirchhoffRod, points: np.ndarray):  # points [N, 3] rest, mm
        p = np.asarray(points, dtype=np.float64)
        d3 = rod.frame[:, 2]
        s = (p - rod.base) @ d3
        self.sc = np.clip(s, 0.0, rod.p.length_mm)  # [N]
        rest_line = rod.base + self.sc[:, None] * d3[None]
        self.d = (p - rest_line) @ rod.frame  # [N, 3] material offsets (axial part beyond the ends)
        self.rod = rod

    def __call__(self, state: RodState) -> np.ndarray:  # [N, 3] float64
        from scipy.interpolate import CubicSpline

        s_nodes = self.rod.s
        u = self.sc
        r = CubicSpline(s_nodes, state.r, axis=0)(u)  # [N, 3]
        rot = Slerp(s_nodes, Rotation.from_matrix(state.R))(u)
        return r + rot.apply(self.d)


def bend_and_twist_deg(state: RodState) -> tuple[float, float]:
    """Tip-vs-base bending angle (between the tangents d3) and twist (swing-twist about d3)."""
    R0, R1 = state.R[0], state.R[-1]
    bend = np.degrees(np.arccos(np.clip(R0[:, 2] @ R1[:, 2], -1.0, 1.0)))
    q = Rotation.from_matrix(R0.T @ R1).as_quat()  # x, y, z, w in the base material frame
    twist = np.degrees(2.0 * np.arctan2(q[2], q[3]))
    twist = (twist + 180.0) % 360.0 - 180.0
    return float(bend), float(twist)
