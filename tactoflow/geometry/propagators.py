"""Propagators: cage node displacements dc [T, C, 3] -> Gaussian displacements dp [T, N, 3].

All share one interface: ``bind(points, cage)`` once (points in world mm), then
``propagate(dc)`` per frame or batch, with dc in world mm. Linear ones expose their
weights as ``binding`` (what the label solver inverts).

- ``idw``: the paper's inverse-distance weighting over the k nearest nodes.
- ``trilinear``: exact (reproduces any affine field) inside the cage; outside, the value
  at the nearest point of the cage box.
- ``boundary_rigid``: trilinear inside; outside, each point follows the rigid (or affine)
  motion fitted at the nearest cage boundary, blended like linear-blend skinning, so a
  bent or twisted end rotates instead of only translating.
- ``continuation`` (:mod:`tactoflow.geometry.continuation`): inner IDW inside; along the
  body, the cage's measured curvature and twist continued at constant strain.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Literal

import numba
import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import Binding, check_displacements, check_points, idw_binding
from tactoflow.geometry.cage import Cage
from tactoflow.geometry.rotations import kabsch

__all__ = [
    "BoundaryRigidPropagator",
    "ContinuationPropagator",
    "update_covariances",
    "update_covariances_reference",
    "idw_weight_gradients",
    "idw_weight_gradients_reference",
    "IDWPropagator",
    "PROPAGATORS",
    "Propagator",
    "TrilinearPropagator",
    "node_transforms",
    "node_transforms_reference",
    "trilinear_binding",
    "trilinear_binding_reference",
]


class Propagator(ABC):
    """Common interface: bind once, propagate many frames (world frame, mm).

    ``bind(..., gradients=True)`` also precomputes d w / d p [N, K, 3], which
    :meth:`deformation_gradient` needs to update Gaussian rotations and scales.
    """

    name: ClassVar[str]

    def __init__(self) -> None:
        self.cage: Cage | None = None
        self.n: int = 0
        self.binding: Binding | None = None
        self.grad: np.ndarray | None = None  # [N, K, 3]

    def bind(self, points: np.ndarray, cage: Cage, *, gradients: bool = False) -> "Propagator":
        """Precompute everything that depends only on the rest pose: points [N, 3] mm."""
        self.cage = cage
        pts = check_points(points, "Gaussian centres")
        self.n = len(pts)
        self._bind(pts, cage)
        self.grad = self._weight_gradients(pts, cage) if gradients else None
        return self

    def propagate(self, dc: np.ndarray, *, base: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """dc [C, 3] or [T, C, 3] (world mm) -> dp [N, 3] or [T, N, 3] float32.

        With ``base`` [N, 3] the result is ``base + dp`` (the deformed means), computed in
        the same pass; ``out`` [T, N, 3] float32 is filled in place.
        """
        if self.cage is None:
            raise TactoflowError(f"{self.name} propagator: call bind(points, cage) before propagate()")
        d, batched = check_displacements(dc, self.cage.n_nodes)
        res = self._propagate(d, base, out)
        return res if batched else res[0]

    def deformation_gradient(self, dc: np.ndarray) -> np.ndarray:
        """F [N, 3, 3] float32 = d(p + dp)/dp for one frame dc [C, 3] (world)."""
        if self.grad is None:
            raise TactoflowError(f"{self.name} propagator: bind(points, cage, gradients=True) to get deformation gradients")
        return self.binding.jacobian(self.grad, dc)

    @abstractmethod
    def _bind(self, points: np.ndarray, cage: Cage) -> None: ...

    @abstractmethod
    def _weight_gradients(self, points: np.ndarray, cage: Cage) -> np.ndarray: ...  # [N, K, 3]

    def _propagate(self, dc: np.ndarray, base: np.ndarray | None, out: np.ndarray | None) -> np.ndarray:
        return self.binding.propagate(dc, base=base, out=out)  # [T, C, 3] -> [T, N, 3]


@numba.njit(parallel=True, cache=True)
def _idw_grad_kernel(points, nodes, index, eps, out):  # pragma: no cover - jitted
    n, k = index.shape
    for j in numba.prange(n):
        s = 0.0
        gs0 = 0.0
        gs1 = 0.0
        gs2 = 0.0
        for a in range(k):
            i = index[j, a]
            d0 = points[j, 0] - nodes[i, 0]
            d1 = points[j, 1] - nodes[i, 1]
            d2 = points[j, 2] - nodes[i, 2]
            dist = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            u = 1.0 / (dist + eps)
            s += u
            f = -u * u / dist if dist > 0 else 0.0  # d u / d p = -u^2 (p - c) / |p - c|
            out[j, a, 0] = f * d0
            out[j, a, 1] = f * d1
            out[j, a, 2] = f * d2
            gs0 += f * d0
            gs1 += f * d1
            gs2 += f * d2
        for a in range(k):  # w = u / s  ->  dw = (du - w ds) / s
            i = index[j, a]
            d0 = points[j, 0] - nodes[i, 0]
            d1 = points[j, 1] - nodes[i, 1]
            d2 = points[j, 2] - nodes[i, 2]
            w = (1.0 / (np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + eps)) / s
            out[j, a, 0] = (out[j, a, 0] - w * gs0) / s
            out[j, a, 1] = (out[j, a, 1] - w * gs1) / s
            out[j, a, 2] = (out[j, a, 2] - w * gs2) / s


def idw_weight_gradients(points: np.ndarray, nodes: np.ndarray, binding: Binding, eps: float) -> np.ndarray:
    """d w_ij / d p_j [N, K, 3] float32 of the IDW weights of eq. (1) (analytic, mm^-1)."""
    out = np.empty(binding.index.shape + (3,), dtype=np.float32)
    _idw_grad_kernel(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(nodes, np.float64),
                     binding.index, float(eps), out)
    return out


def idw_weight_gradients_reference(points: np.ndarray, nodes: np.ndarray, binding: Binding, eps: float,
                                   h: float = 1e-4) -> np.ndarray:
    """Slow twin of :func:`idw_weight_gradients`: central differences of eq. (1), neighbours held fixed."""
    p = np.asarray(points, np.float64)
    c = np.asarray(nodes, np.float64)[binding.index]  # [N, K, 3]

    def weights(q: np.ndarray) -> np.ndarray:
        u = 1.0 / (np.linalg.norm(q[:, None, :] - c, axis=2) + eps)
        return u / u.sum(1, keepdims=True)

    g = np.empty(binding.index.shape + (3,))
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = h
        g[..., axis] = (weights(p + e) - weights(p - e)) / (2 * h)
    return g


class IDWPropagator(Propagator):
    """The paper's IDW (eq. 1-2) over the ``k`` nearest cage nodes, distances in mm."""

    name = "idw"

    def __init__(self, k: int = 8, eps: float = 1e-6) -> None:
        super().__init__()
        self.k, self.eps = k, eps
        self.binding: Binding | None = None

    def _bind(self, points: np.ndarray, cage: Cage) -> None:
        self.binding = idw_binding(points, cage.nodes, k=self.k, eps=self.eps)

    def _weight_gradients(self, points: np.ndarray, cage: Cage) -> np.ndarray:
        return idw_weight_gradients(points, cage.nodes, self.binding, self.eps)


def _cell_coords(local: np.ndarray, cage: Cage) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clamped canonical points [N, 3] -> (cell [N, 3] int, fraction [N, 3], clamped point [N, 3])."""
    q = np.clip(local, cage.lo, cage.hi)  # [N, 3]
    u = (q - cage.lo) / cage.spacing  # [N, 3] in node units
    cell = np.clip(np.floor(u).astype(np.int64), 0, np.asarray(cage.shape) - 2)
    return cell, u - cell, q


def trilinear_binding(points: np.ndarray, cage: Cage) -> tuple[Binding, np.ndarray]:
    """Trilinear weights of world points [N, 3] at their clamped cage position; also the clamped points [N, 3] (world)."""
    local = cage.to_local(check_points(points, "Gaussian centres"))
    cell, f, q = _cell_coords(local, cage)
    nx, ny, nz = cage.shape
    idx = np.empty((len(local), 8), dtype=np.int32)
    w = np.empty((len(local), 8), dtype=np.float64)
    for a, (di, dj, dk) in enumerate(np.ndindex(2, 2, 2)):
        idx[:, a] = ((cell[:, 0] + di) * ny + (cell[:, 1] + dj)) * nz + (cell[:, 2] + dk)
        w[:, a] = (
            (f[:, 0] if di else 1 - f[:, 0]) * (f[:, 1] if dj else 1 - f[:, 1]) * (f[:, 2] if dk else 1 - f[:, 2])
        )
    return Binding(index=idx, weight=w.astype(np.float32), n_nodes=cage.n_nodes), cage.to_world(q)


def trilinear_weight_gradients(points: np.ndarray, cage: Cage) -> np.ndarray:
    """d w_a / d p [N, 8, 3] float32 (world, mm^-1) of :func:`trilinear_binding`'s weights.

    Along an axis where the point lies outside the box the weights do not change (the
    point is clamped), so that component is zero.
    """
    local = cage.to_local(check_points(points, "Gaussian centres"))
    cell, f, _ = _cell_coords(local, cage)
    free = (local >= cage.lo) & (local <= cage.hi)  # [N, 3] not clamped along this axis
    g = np.empty((len(local), 8, 3), dtype=np.float64)
    for a, bits in enumerate(np.ndindex(2, 2, 2)):
        b = np.stack([f[:, d] if bits[d] else 1 - f[:, d] for d in range(3)], 1)  # [N, 3]
        for d in range(3):
            others = np.prod(np.delete(b, d, axis=1), axis=1)
            g[:, a, d] = (1.0 if bits[d] else -1.0) / cage.spacing[d] * others * free[:, d]
    return (g @ cage.rotation.T).astype(np.float32)  # local gradient -> world


def trilinear_binding_reference(points: np.ndarray, cage: Cage) -> np.ndarray:
    """Slow twin of :func:`trilinear_binding`: dense [N, C] from the tensor-product hat functions."""
    local = np.clip(cage.to_local(check_points(points)), cage.lo, cage.hi)
    nodes = cage.nodes_local  # [C, 3]
    h = cage.spacing
    hat = np.clip(1 - np.abs(local[:, None, :] - nodes[None, :, :]) / h, 0, None)  # [N, C, 3]
    return hat.prod(axis=2)


class TrilinearPropagator(Propagator):
    """Trilinear interpolation in the cage grid; outside, the value at the nearest box point."""

    name = "trilinear"

    def __init__(self) -> None:
        super().__init__()
        self.binding: Binding | None = None

    def _bind(self, points: np.ndarray, cage: Cage) -> None:
        self.binding, _ = trilinear_binding(points, cage)

    def _weight_gradients(self, points: np.ndarray, cage: Cage) -> np.ndarray:
        return trilinear_weight_gradients(points, cage)


def _stencils(cage: Cage, nodes: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """For node indices [U]: neighbour indices [U, S] within a (2r+1)^3 box, and a validity mask [U, S]."""
    shape = np.asarray(cage.shape)
    ijk = np.stack(np.unravel_index(nodes, cage.shape), axis=1)  # [U, 3]
    offs = np.stack(np.meshgrid(*[np.arange(-radius, radius + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)  # [S, 3]
    nb = ijk[:, None, :] + offs[None]  # [U, S, 3]
    valid = np.all((nb >= 0) & (nb < shape), axis=2)
    nb = np.clip(nb, 0, shape - 1)
    return np.ravel_multi_index((nb[..., 0], nb[..., 1], nb[..., 2]), cage.shape), valid


def node_transforms(
    cage: Cage, dc: np.ndarray, nodes: np.ndarray, mode: Literal["rigid", "affine"] = "rigid", radius: int = 1
) -> np.ndarray:
    """Local linear part A [T, U, 3, 3] of the cage motion at ``nodes`` [U] (world frame).

    Fitted over each node's (2 radius + 1)^3 neighbourhood: the Kabsch rotation
    (``rigid``) or the least-squares deformation gradient (``affine``), both about the
    node itself (offsets from the node, no centroid), since the node's own displacement
    is the translation part.
    """
    nb, valid = _stencils(cage, nodes, radius)  # [U, S]
    rest = cage.nodes  # [C, 3]
    src = rest[nb] - rest[nodes][:, None, :]  # [U, S, 3]
    dcd = np.asarray(dc, dtype=np.float64)
    dst = src[None] + dcd[:, nb] - dcd[:, nodes][:, :, None, :]  # [T, U, S, 3]
    w = valid.astype(np.float64)
    if mode == "rigid":
        r, _ = kabsch(np.broadcast_to(src, dst.shape), dst, np.broadcast_to(w, dst.shape[:-1]), center=False)
        return r
    ss = np.einsum("us,usi,usj->uij", w, src, src)  # [U, 3, 3]
    ds = np.einsum("us,tusi,usj->tuij", w, dst, src)  # [T, U, 3, 3]
    return ds @ np.linalg.inv(ss)[None]


def node_transforms_reference(cage: Cage, dc: np.ndarray, node: int, mode: str = "rigid", radius: int = 1) -> np.ndarray:
    """Slow twin of :func:`node_transforms` for one node and one frame dc [C, 3]: explicit loops."""
    i0, j0, k0 = np.unravel_index(node, cage.shape)
    rest = cage.nodes
    src, dst = [], []
    for i in range(i0 - radius, i0 + radius + 1):
        for j in range(j0 - radius, j0 + radius + 1):
            for k in range(k0 - radius, k0 + radius + 1):
                if 0 <= i < cage.shape[0] and 0 <= j < cage.shape[1] and 0 <= k < cage.shape[2]:
                    m = np.ravel_multi_index((i, j, k), cage.shape)
                    src.append(rest[m] - rest[node])
                    dst.append(rest[m] + dc[m] - rest[node] - dc[node])
    src, dst = np.array(src), np.array(dst)
    if mode == "affine":
        return np.linalg.lstsq(src, dst, rcond=None)[0].T
    u, _, vt = np.linalg.svd(src.T @ dst)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1, 1, d]) @ u.T


@numba.njit(parallel=True, fastmath=True, cache=True)
def _boundary_add_kernel(outside, index, weight, amat, offset, out):  # pragma: no cover - jitted
    """out[outside[m]] += sum_a weight[m, a] amat[index[m, a]] @ offset[m]  (amat = A - I, [U, 3, 3])."""
    m_count, k = index.shape
    for m in numba.prange(m_count):
        o0, o1, o2 = offset[m, 0], offset[m, 1], offset[m, 2]
        x = np.float32(0.0)
        y = np.float32(0.0)
        z = np.float32(0.0)
        for a in range(k):
            u = index[m, a]
            w = weight[m, a]
            x += w * (amat[u, 0, 0] * o0 + amat[u, 0, 1] * o1 + amat[u, 0, 2] * o2)
            y += w * (amat[u, 1, 0] * o0 + amat[u, 1, 1] * o1 + amat[u, 1, 2] * o2)
            z += w * (amat[u, 2, 0] * o0 + amat[u, 2, 1] * o1 + amat[u, 2, 2] * o2)
        j = outside[m]
        out[j, 0] += x
        out[j, 1] += y
        out[j, 2] += z


@numba.njit(parallel=True, cache=True)
def _boundary_blend_kernel(outside, index, weight, amat, out):  # pragma: no cover - jitted
    """out[outside[m]] = sum_a weight[m, a] amat[index[m, a]]  ([U, 3, 3] node transforms)."""
    m_count, k = index.shape
    for m in numba.prange(m_count):
        j = outside[m]
        for r in range(3):
            for c in range(3):
                acc = np.float32(0.0)
                for a in range(k):
                    acc += weight[m, a] * amat[index[m, a], r, c]
                out[j, r, c] = acc


class BoundaryRigidPropagator(Propagator):
    """Trilinear inside the cage; outside, the motion fitted at the nearest cage boundary.

    For a point p outside, q is its nearest point on the cage box and w_a(q) the
    trilinear weights of the 8 surrounding nodes. Then

        dp = sum_a w_a dc_a + sum_a w_a (A_a - I) (p - q)

    with A_a the rotation (``mode="rigid"``) or deformation gradient (``"affine"``) of
    the cage motion at node a. Continuous at the cage surface, exact inside, and a rigid
    rotation of the cage's end carries the points beyond it along the rotation.
    """

    name = "boundary_rigid"

    def __init__(self, mode: Literal["rigid", "affine"] = "rigid", radius: int = 1) -> None:
        super().__init__()
        if mode not in ("rigid", "affine"):
            raise TactoflowError(f"boundary_rigid mode={mode!r}; use 'rigid' or 'affine'")
        if int(radius) != radius or radius < 1:
            raise TactoflowError(f"boundary_rigid radius={radius}; pass a positive integer (in nodes)")
        self.mode, self.radius = mode, int(radius)

    def _bind(self, points: np.ndarray, cage: Cage) -> None:
        self.binding, q = trilinear_binding(points, cage)
        offset = points - q  # [N, 3] world
        self.outside = np.flatnonzero(np.linalg.norm(offset, axis=1) > 1e-9)  # [M]
        self.offset = np.ascontiguousarray(offset[self.outside], dtype=np.float32)  # [M, 3]
        out_idx = self.binding.index[self.outside]  # [M, 8]
        self.nodes, inv = np.unique(out_idx, return_inverse=True)  # [U]
        # the same trilinear weights, re-indexed into the U boundary nodes that need a transform
        self.out_binding = Binding(
            index=inv.reshape(out_idx.shape).astype(np.int32),
            weight=np.ascontiguousarray(self.binding.weight[self.outside]), n_nodes=len(self.nodes),
        )
        self._outside32 = self.outside.astype(np.int64)

    def _weight_gradients(self, points: np.ndarray, cage: Cage) -> np.ndarray:
        return trilinear_weight_gradients(points, cage)

    def _propagate(self, dc: np.ndarray, base: np.ndarray | None, out: np.ndarray | None) -> np.ndarray:
        dp = self.binding.propagate(dc, base=base, out=out)  # [T, N, 3]
        if len(self.outside):
            a = node_transforms(self.cage, dc, self.nodes, self.mode, self.radius) - np.eye(3)  # [T, U, 3, 3]
            a = np.ascontiguousarray(a, dtype=np.float32)
            for t in range(dc.shape[0]):
                _boundary_add_kernel(self._outside32, self.out_binding.index, self.out_binding.weight, a[t],
                                     self.offset, dp[t])
        return dp

    def deformation_gradient(self, dc: np.ndarray) -> np.ndarray:
        """F [N, 3, 3]: the trilinear gradient inside; outside, the blended boundary transform sum_a w_a A_a."""
        f = super().deformation_gradient(dc)
        if len(self.outside):
            d, _ = check_displacements(dc, self.cage.n_nodes)
            a = np.ascontiguousarray(node_transforms(self.cage, d[:1], self.nodes, self.mode, self.radius)[0],
                                     dtype=np.float32)  # [U, 3, 3]
            _boundary_blend_kernel(self._outside32, self.out_binding.index, self.out_binding.weight, a, f)
        return f

    def propagate_reference(self, dc: np.ndarray) -> np.ndarray:
        """Slow twin for one frame dc [C, 3]: the formula above, point by point."""
        dc = np.asarray(dc, dtype=np.float64)
        w = self.binding.matrix
        dp = np.asarray(w @ dc)
        for row, j in enumerate(self.outside):
            for a in range(8):
                node = int(self.binding.index[j, a])
                amat = node_transforms_reference(self.cage, dc, node, self.mode, self.radius)
                dp[j] += self.binding.weight[j, a] * (amat - np.eye(3)) @ self.offset[row]
        return dp


from tactoflow.geometry.continuation import ContinuationPropagator  # noqa: E402 (it builds on the classes above)

PROPAGATORS: dict[str, type] = {
    cls.name: cls for cls in (IDWPropagator, TrilinearPropagator, BoundaryRigidPropagator, ContinuationPropagator)
}


@numba.njit(cache=True)
def _polar_rotation(f, r):  # pragma: no cover - jitted
    """Rotation factor of the polar decomposition F = R U into r [3, 3] (Newton, float64).

    X <- (X + X^-T) / 2 converges quadratically to R for det F > 0. Returns False (and
    the identity) when F is singular or a reflection.
    """
    x = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            x[i, j] = f[i, j]
    for _ in range(30):
        c00 = x[1, 1] * x[2, 2] - x[1, 2] * x[2, 1]
        c01 = x[1, 2] * x[2, 0] - x[1, 0] * x[2, 2]
        c02 = x[1, 0] * x[2, 1] - x[1, 1] * x[2, 0]
        c10 = x[0, 2] * x[2, 1] - x[0, 1] * x[2, 2]
        c11 = x[0, 0] * x[2, 2] - x[0, 2] * x[2, 0]
        c12 = x[0, 1] * x[2, 0] - x[0, 0] * x[2, 1]
        c20 = x[0, 1] * x[1, 2] - x[0, 2] * x[1, 1]
        c21 = x[0, 2] * x[1, 0] - x[0, 0] * x[1, 2]
        c22 = x[0, 0] * x[1, 1] - x[0, 1] * x[1, 0]
        det = x[0, 0] * c00 + x[0, 1] * c01 + x[0, 2] * c02
        if not det > 1e-12:
            for i in range(3):
                for j in range(3):
                    r[i, j] = 1.0 if i == j else 0.0
            return False
        cof = ((c00, c01, c02), (c10, c11, c12), (c20, c21, c22))  # X^-T = cof(X) / det
        change = 0.0
        for i in range(3):
            for j in range(3):
                v = 0.5 * (x[i, j] + cof[i][j] / det)
                change += (v - x[i, j]) ** 2
                x[i, j] = v
        if change < 1e-20:
            break
    for i in range(3):
        for j in range(3):
            r[i, j] = x[i, j]
    return True


@numba.njit(parallel=True, cache=True)
def _covariance_kernel(f, quats, scales, out_q, out_s, bad):  # pragma: no cover - jitted
    n = f.shape[0]
    for j in numba.prange(n):
        fj = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                fj[a, b] = f[j, a, b]
        w, x, y, z = quats[j, 0], quats[j, 1], quats[j, 2], quats[j, 3]
        rq = np.empty((3, 3))  # the Gaussian's rotation, columns = its local axes
        rq[0, 0] = 1 - 2 * (y * y + z * z)
        rq[0, 1] = 2 * (x * y - w * z)
        rq[0, 2] = 2 * (x * z + w * y)
        rq[1, 0] = 2 * (x * y + w * z)
        rq[1, 1] = 1 - 2 * (x * x + z * z)
        rq[1, 2] = 2 * (y * z - w * x)
        rq[2, 0] = 2 * (x * z - w * y)
        rq[2, 1] = 2 * (y * z + w * x)
        rq[2, 2] = 1 - 2 * (x * x + y * y)
        for c in range(3):  # stretch of each local axis: ||F r_c||
            s = 0.0
            for a in range(3):
                v = fj[a, 0] * rq[0, c] + fj[a, 1] * rq[1, c] + fj[a, 2] * rq[2, c]
                s += v * v
            out_s[j, c] = scales[j, c] * np.sqrt(s)
        r = np.empty((3, 3))
        if not _polar_rotation(fj, r):
            bad[j] = 1
            for a in range(4):
                out_q[j, a] = quats[j, a]
            for c in range(3):
                out_s[j, c] = scales[j, c]
            continue
        # quaternion of r (Shepperd), then q' = q_r * q
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s4 = np.sqrt(tr + 1.0) * 2
            qw, qx, qy, qz = 0.25 * s4, (r[2, 1] - r[1, 2]) / s4, (r[0, 2] - r[2, 0]) / s4, (r[1, 0] - r[0, 1]) / s4
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s4 = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
            qw, qx, qy, qz = (r[2, 1] - r[1, 2]) / s4, 0.25 * s4, (r[0, 1] + r[1, 0]) / s4, (r[0, 2] + r[2, 0]) / s4
        elif r[1, 1] > r[2, 2]:
            s4 = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
            qw, qx, qy, qz = (r[0, 2] - r[2, 0]) / s4, (r[0, 1] + r[1, 0]) / s4, 0.25 * s4, (r[1, 2] + r[2, 1]) / s4
        else:
            s4 = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
            qw, qx, qy, qz = (r[1, 0] - r[0, 1]) / s4, (r[0, 2] + r[2, 0]) / s4, (r[1, 2] + r[2, 1]) / s4, 0.25 * s4
        nw = qw * w - qx * x - qy * y - qz * z
        nx = qw * x + qx * w + qy * z - qz * y
        ny = qw * y - qx * z + qy * w + qz * x
        nz = qw * z + qx * y - qy * x + qz * w
        norm = np.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        sign = 1.0 if nw >= 0 else -1.0
        out_q[j, 0] = sign * nw / norm
        out_q[j, 1] = sign * nx / norm
        out_q[j, 2] = sign * ny / norm
        out_q[j, 3] = sign * nz / norm


def update_covariances(
    f: np.ndarray, quats: np.ndarray, scales: np.ndarray,
    out_q: np.ndarray | None = None, out_s: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Rotate and stretch Gaussians by the local deformation gradient F [N, 3, 3].

    The new rotation is R_F R (R_F the rotation of the polar decomposition F = R_F U),
    the new scale along each local axis r_c is s_c ||F r_c||. Exact for a rigid motion
    (F = R_F) and for stretches along the Gaussian's own axes; a first-order
    approximation of F Sigma F^T otherwise. Where F is singular or a reflection the
    Gaussian keeps its rotation and scale (counted in the third return value).

    Returns quats [N, 4] (unit wxyz, w >= 0), scales [N, 3] (mm), number left unchanged.
    """
    n = len(quats)
    if f.shape != (n, 3, 3) or quats.shape != (n, 4) or scales.shape != (n, 3):
        raise TactoflowError(f"update_covariances: F {f.shape}, quats {quats.shape}, scales {scales.shape}; "
                             "expected [N, 3, 3], [N, 4], [N, 3]")
    out_q = np.empty((n, 4), np.float32) if out_q is None else out_q
    out_s = np.empty((n, 3), np.float32) if out_s is None else out_s
    bad = np.zeros(n, np.uint8)
    _covariance_kernel(np.ascontiguousarray(f), np.ascontiguousarray(quats), np.ascontiguousarray(scales),
                       out_q, out_s, bad)
    return out_q, out_s, int(bad.sum())


def update_covariances_reference(f: np.ndarray, quats: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slow twin of :func:`update_covariances`: polar factor by SVD (U V^T), numpy float64."""
    from tactoflow.geometry.rotations import quat_to_rotmat, rotmat_to_quat

    f = np.asarray(f, np.float64)
    u, _, vt = np.linalg.svd(f)
    rf = u @ vt  # [N, 3, 3]
    rq = quat_to_rotmat(quats)
    q = rotmat_to_quat(rf @ rq)
    s = np.asarray(scales, np.float64) * np.linalg.norm(f @ rq, axis=1)  # column norms
    return q, s
