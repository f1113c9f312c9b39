"""The ``continuation`` propagator: constant-strain continuation of the cage along the body.

The cage covers the patch; an elongated soft robot extends far beyond it. IDW and
trilinear propagation can only translate the unsensed body with the cage's boundary, and
``boundary_rigid`` rotates it by the boundary's rotation, so a bend of the sensed section
never grows along the rest of the body. A soft bending or twisting actuator is, to first
order, a rod of constant curvature and twist (the piecewise-constant-curvature model of
soft-robot kinematics). This propagator makes that the structural prior:

1. Inside the cage: the inner linear propagator (IDW by default, the paper's), unchanged.
2. Along the body axis (the cage's in-plane axis the object extends along; ``axis:
   auto`` picks it from the bound points), the cage's surface layer (the node layer at the
   patch surface, local z nearest 0) is cut into slices. Each slice gets a frame from the
   deformed cage: origin at the slice's centroid, x along the centroid curve's tangent,
   y along the slice's lateral direction (least-squares slope of the slice's nodes
   against their lateral coordinate), z = x cross y. At rest these frames are the
   identity translated along the axis.
3. Between consecutive slices the motion is interpolated on SE(3) (``exp(s log(F_k^-1
   F_k+1))``); beyond the end slices it is continued at the strain (curvature, twist
   and stretch per mm, an se(3) vector) measured over the last ``span`` slices:
   ``F(x) = F_end exp((x - x_end) xi_end)``.
4. Every Gaussian outside the cage moves rigidly with the frame at its axial coordinate,
   keeping its lateral and normal offset from the axis (cross-sections stay rigid).

A cage deformed by an exact circular arc or a uniform twist is continued exactly
(tests/test_geometry_continuation.py); a cage at rest moves nothing.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import check_displacements
from tactoflow.geometry.cage import Cage

__all__ = ["ContinuationPropagator", "se3_exp", "se3_log", "slice_frames"]


def _hat(w: np.ndarray) -> np.ndarray:  # [..., 3] -> [..., 3, 3]
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _vcoeffs(th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(1 - cos t) / t^2 and (t - sin t) / t^3, with their series near 0."""
    small = th < 1e-4
    t = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24, (1 - np.cos(t)) / t ** 2)
    b = np.where(small, 1 / 6 - th ** 2 / 120, (t - np.sin(t)) / t ** 3)
    return a, b


def se3_exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """xi [..., 6] = (omega, v) -> (R [..., 3, 3], t [..., 3])."""
    w, v = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(w, axis=-1)
    W = _hat(w)
    R = Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(*w.shape[:-1], 3, 3)
    a, b = _vcoeffs(th)
    V = np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)
    return R, np.einsum("...ij,...j->...i", V, v)


def se3_log(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(R [..., 3, 3], t [..., 3]) -> xi [..., 6], the inverse of :func:`se3_exp` (angles < pi)."""
    w = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(*R.shape[:-2], 3)
    th = np.linalg.norm(w, axis=-1)
    W = _hat(w)
    small = th < 1e-4
    ts = np.where(small, 1.0, th)
    c = np.where(small, 1 / 12 + th ** 2 / 720, (1 - ts * np.sin(ts) / (2 * (1 - np.cos(ts)))) / ts ** 2)
    Vinv = np.eye(3) - 0.5 * W + c[..., None, None] * (W @ W)
    return np.concatenate([w, np.einsum("...ij,...j->...i", Vinv, t)], -1)


def slice_frames(surface: np.ndarray, lateral: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames of the deformed surface slices.

    surface [T, A, L, 3]: the surface-layer nodes (axial coordinates: x along the body),
    lateral [L]: their rest lateral coordinate. Returns (R [T, A, 3, 3], origin [T, A, 3]).

    y is the slice's lateral direction and z the surface normal (tangent x y); x = y x z
    completes them. Taking x from the normal rather than from the tangent keeps the frame a
    rigid image of the cross-section under surface shear (a twisted rod's surface lines
    become helices: their tangent tilts inside the surface, its normal does not). The
    tangent is the central difference of the slice centroids (parallel to the tangent of a
    circular arc); the two end frames, where only a one-sided difference exists, are the
    neighbouring frames carried one spacing further at the neighbouring segment's strain.
    """
    c = surface.mean(axis=2)  # [T, A, 3]
    tang = np.gradient(c, axis=1)
    dl = lateral - lateral.mean()
    slope = np.einsum("l,talk->tak", dl, surface - c[:, :, None]) / float(dl @ dl)  # d pos / d lateral
    ey = slope / np.linalg.norm(slope, axis=-1, keepdims=True)
    ez = np.cross(tang, ey)
    ez /= np.linalg.norm(ez, axis=-1, keepdims=True)
    ex = np.cross(ey, ez)
    R = np.stack([ex, ey, ez], -1)
    if R.shape[1] >= 4:
        for end, a, b in ((0, 1, 2), (R.shape[1] - 1, R.shape[1] - 2, R.shape[1] - 3)):
            rel = np.swapaxes(R[:, b], -1, -2) @ R[:, a]  # R_b^T R_a: one spacing from b towards the end
            R[:, end] = R[:, a] @ rel
    return R, c


class ContinuationPropagator:
    """Inner linear propagator inside the cage; outside, constant-strain continuation along the body.

    ``axis``: "auto" (the in-plane cage axis along which the bound points extend furthest
    beyond the cage), "x" or "y" (cage-local). ``span``: slices (node spacings) over which
    the end strain is measured, 1 .. nodes along the axis - 1. ``inner``: "idw" or
    "trilinear"; ``k``, ``eps``: IDW's.
    """

    name = "continuation"

    def __init__(self, axis: Literal["auto", "x", "y"] = "auto", span: int = 7,
                 inner: Literal["idw", "trilinear"] = "idw", k: int = 8, eps: float = 1e-6) -> None:
        from tactoflow.geometry.propagators import IDWPropagator, TrilinearPropagator

        if axis not in ("auto", "x", "y"):
            raise TactoflowError(f"continuation axis={axis!r}; use 'auto', 'x' or 'y'")
        if int(span) != span or span < 1:
            raise TactoflowError(f"continuation span={span}; pass a positive integer (node spacings)")
        if inner not in ("idw", "trilinear"):
            raise TactoflowError(f"continuation inner={inner!r}; use 'idw' or 'trilinear'")
        self.axis, self.span = axis, int(span)
        self.inner = IDWPropagator(k=k, eps=eps) if inner == "idw" else TrilinearPropagator()
        self.cage: Cage | None = None
        self.n = 0

    # the linear part, as the other propagators expose it
    @property
    def binding(self):
        return self.inner.binding

    @property
    def grad(self):
        return self.inner.grad

    def bind(self, points: np.ndarray, cage: Cage, *, gradients: bool = False) -> "ContinuationPropagator":
        self.inner.bind(points, cage, gradients=gradients)
        self.cage, self.n = cage, self.inner.n
        pts = np.asarray(points, np.float64)
        local = cage.to_local(pts)
        nx, ny, nz = (int(s) for s in cage.shape)
        if self.axis == "auto":
            beyond = [max(0.0, local[:, a].max() - cage.hi[a]) + max(0.0, cage.lo[a] - local[:, a].min()) for a in (0, 1)]
            a = 0 if beyond[0] >= beyond[1] else 1
        else:
            a = 0 if self.axis == "x" else 1
        self.axis_index = a
        # axial frame: a proper rotation taking cage-local coordinates to (along, lateral, normal)
        self._perm = np.eye(3) if a == 0 else np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]])
        n_along = (nx, ny)[a]
        if n_along < 2:
            raise TactoflowError(f"continuation: the cage has {n_along} node along its {'xy'[a]} axis; it needs >= 2")
        if self.span > n_along - 1:
            raise TactoflowError(f"continuation span={self.span} exceeds the cage's {n_along - 1} node spacings "
                                 f"along {'xy'[a]}; use 1..{n_along - 1}")
        nodes_ax = cage.nodes_local @ self._perm.T  # [C, 3]
        order = np.lexsort((nodes_ax[:, 2].round(6), nodes_ax[:, 1].round(6), nodes_ax[:, 0].round(6)))
        n_lat = (ny, nx)[a]
        self._order = order.reshape(n_along, n_lat, nz)
        grid = nodes_ax[self._order]  # [A, L, Z, 3]
        self._kz = int(np.argmin(np.abs(grid[0, 0, :, 2])))
        self._xs = grid[:, 0, 0, 0].copy()  # [A]
        self._lat = grid[0, :, self._kz, 1].copy()  # [L]
        self._surface_rest = grid[:, :, self._kz]  # [A, L, 3]
        # outside points: which frame (slice k), axial offset s from it, which strain
        self.outside = np.flatnonzero(~cage.contains(pts))
        p_ax = local[self.outside] @ self._perm.T  # [M, 3]
        x = p_ax[:, 0]
        xs = self._xs
        k = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, n_along - 2)
        below, above = x < xs[0], x > xs[-1]
        k = np.where(below, 0, np.where(above, n_along - 1, k))
        self._k = k
        self._s = x - xs[k]
        # strain ids: 0..A-2 the segments, A-1 the low end, A the high end
        self._strain_id = np.where(below, n_along - 1, np.where(above, n_along, k))
        origin_rest = np.stack([x, np.full_like(x, self._lat.mean()), np.full_like(x, self._surface_rest[0, 0, 2])], 1)
        self._q = p_ax - origin_rest  # [M, 3] offset from the axis, in the rest slice frame
        self._q[:, 0] = 0.0
        self._p_ax = p_ax
        return self

    def _frames(self, d_world: np.ndarray):
        """[T, C, 3] world displacements -> slice frames and strains in axial coordinates."""
        cage = self.cage
        d_ax = (d_world @ cage.rotation) @ self._perm.T  # [T, C, 3]
        surface = self._surface_rest[None] + d_ax[:, self._order[:, :, self._kz]]  # [T, A, L, 3]
        R, c = slice_frames(surface, self._lat)
        A = len(self._xs)
        # segment strains: log(F_k^-1 F_k+1) / dx
        Rt = np.swapaxes(R[:, :-1], -1, -2)
        rel_R = Rt @ R[:, 1:]
        rel_t = np.einsum("taij,taj->tai", Rt, c[:, 1:] - c[:, :-1])
        seg = se3_log(rel_R, rel_t) / np.diff(self._xs)[None, :, None]  # [T, A-1, 6]
        m = self.span

        def strain(i: int, j: int) -> np.ndarray:  # xi with F_j = F_i exp((x_j - x_i) xi)
            Rit = np.swapaxes(R[:, i], -1, -2)
            return se3_log(Rit @ R[:, j], np.einsum("tij,tj->ti", Rit, c[:, j] - c[:, i])) / (self._xs[j] - self._xs[i])

        xi = np.concatenate([seg, strain(m, 0)[:, None], strain(A - 1 - m, A - 1)[:, None]], 1)  # [T, A+1, 6]
        return R, c, xi

    def _outside_motion(self, d_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Deformed positions (axial coordinates) [T, M, 3] and rotations [T, M, 3, 3] of the outside points."""
        R, c, xi = self._frames(d_world)
        Re, te = se3_exp(self._s[None, :, None] * xi[:, self._strain_id])  # [T, M, 3, 3], [T, M, 3]
        Rk, ck = R[:, self._k], c[:, self._k]
        Rm = Rk @ Re
        new = np.einsum("tmij,tmj->tmi", Rm, self._q[None]) + np.einsum("tmij,tmj->tmi", Rk, te) + ck
        return new, Rm

    def propagate(self, dc: np.ndarray, *, base: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """dc [C, 3] or [T, C, 3] world mm -> dp (or base + dp) [N, 3] / [T, N, 3] float32."""
        if self.cage is None:
            raise TactoflowError("continuation propagator: call bind(points, cage) before propagate()")
        d, batched = check_displacements(dc, self.cage.n_nodes)
        res = self.inner.propagate(d, base=base, out=out)  # [T, N, 3]
        if len(self.outside):
            new, _ = self._outside_motion(d.astype(np.float64))
            disp_world = ((new - self._p_ax[None]) @ self._perm) @ self.cage.rotation.T  # [T, M, 3]
            if base is not None:
                disp_world = disp_world + np.asarray(base, np.float64)[self.outside][None]
            res[:, self.outside] = disp_world.astype(np.float32)
        return res if batched else res[0]

    def deformation_gradient(self, dc: np.ndarray) -> np.ndarray:
        """F [N, 3, 3]: the inner propagator's inside; outside, the rotation of the point's slice frame."""
        if self.inner.grad is None:
            raise TactoflowError("continuation propagator: bind(points, cage, gradients=True) to get deformation gradients")
        d, _ = check_displacements(dc, self.cage.n_nodes)
        f = self.inner.deformation_gradient(d[0])
        if len(self.outside):
            _, Rm = self._outside_motion(d[:1].astype(np.float64))
            M = self.cage.rotation @ self._perm.T  # axial -> world
            f[self.outside] = (M @ Rm[0] @ M.T).astype(np.float32)
        return f
