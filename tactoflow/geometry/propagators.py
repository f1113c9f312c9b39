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
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import Binding, check_displacements, check_points, idw_binding
from tactoflow.geometry.cage import Cage
from tactoflow.geometry.rotations import kabsch

__all__ = [
    "BoundaryRigidPropagator",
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
    """Common interface: bind once, propagate many frames."""

    name: ClassVar[str]

    def __init__(self) -> None:
        self.cage: Cage | None = None
        self.n: int = 0

    def bind(self, points: np.ndarray, cage: Cage) -> "Propagator":
        """Precompute everything that depends only on the rest pose: points [N, 3] mm."""
        self.cage = cage
        pts = check_points(points, "Gaussian centres")
        self.n = len(pts)
        self._bind(pts, cage)
        return self

    def propagate(self, dc: np.ndarray) -> np.ndarray:
        """dc [C, 3] or [T, C, 3] (world mm) -> dp [N, 3] or [T, N, 3] float32."""
        if self.cage is None:
            raise TactoflowError(f"{self.name} propagator: call bind(points, cage) before propagate()")
        d, batched = check_displacements(dc, self.cage.n_nodes)
        out = self._propagate(d)
        return out if batched else out[0]

    @abstractmethod
    def _bind(self, points: np.ndarray, cage: Cage) -> None: ...

    @abstractmethod
    def _propagate(self, dc: np.ndarray) -> np.ndarray: ...  # [T, C, 3] -> [T, N, 3]


class IDWPropagator(Propagator):
    """The paper's IDW (eq. 1-2) over the ``k`` nearest cage nodes, distances in mm."""

    name = "idw"

    def __init__(self, k: int = 8, eps: float = 1e-6) -> None:
        super().__init__()
        self.k, self.eps = k, eps
        self.binding: Binding | None = None

    def _bind(self, points: np.ndarray, cage: Cage) -> None:
        self.binding = idw_binding(points, cage.nodes, k=self.k, eps=self.eps)

    def _propagate(self, dc: np.ndarray) -> np.ndarray:
        return self.binding.propagate(dc)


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

    def _propagate(self, dc: np.ndarray) -> np.ndarray:
        return self.binding.propagate(dc)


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
        self.offset = offset[self.outside]  # [M, 3]
        out_idx = self.binding.index[self.outside]  # [M, 8]
        self.nodes, inv = np.unique(out_idx, return_inverse=True)  # [U]
        # the same trilinear weights, re-indexed into the U boundary nodes that need a transform
        self.out_binding = Binding(
            index=inv.reshape(out_idx.shape).astype(np.int32), weight=self.binding.weight[self.outside],
            n_nodes=len(self.nodes),
        )

    def _propagate(self, dc: np.ndarray) -> np.ndarray:
        dp = self.binding.propagate(dc)  # [T, N, 3]
        if len(self.outside):
            a = node_transforms(self.cage, dc, self.nodes, self.mode, self.radius) - np.eye(3)  # [T, U, 3, 3]
            a = a.astype(np.float32)
            off = self.offset.astype(np.float32)  # [M, 3]
            for row in range(3):  # blended (A - I) row by row: [T, M, 3] each
                m_row = self.out_binding.propagate(np.ascontiguousarray(a[:, :, row, :]))
                dp[:, self.outside, row] += np.einsum("tmj,mj->tm", m_row, off)
        return dp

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


PROPAGATORS: dict[str, type[Propagator]] = {
    cls.name: cls for cls in (IDWPropagator, TrilinearPropagator, BoundaryRigidPropagator)
}
