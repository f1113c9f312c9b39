"""Gaussian-to-cage binding weights and the sparse propagation dp = W dc.

Paper, "Cage Representation and Gaussian Binding", eq. (1)-(2):

    w_ij = (1 / (||p_j - c_i|| + eps)) / sum_{i' in N_k(j)} 1 / (||p_j - c_i'|| + eps)
    dp_j = sum_{i in N_k(j)} w_ij dc_i

Every binding here has exactly K nonzeros per Gaussian, so it is stored as two dense
arrays ``index`` [N, K] and ``weight`` [N, K] (the CSR matrix is a view built on demand);
propagation is a numba gather over them, with :func:`propagate_reference` (the scipy
sparse product) as its slow twin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from tactoflow.errors import TactoflowError

__all__ = [
    "Binding",
    "check_displacements",
    "check_points",
    "idw_binding",
    "idw_binding_reference",
    "propagate_reference",
]


def check_points(points: np.ndarray, what: str = "points") -> np.ndarray:
    """[N, 3] finite float64 copy of ``points`` or a TactoflowError naming ``what``."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise TactoflowError(f"{what} has shape {p.shape}, expected (N, 3) in mm")
    if not np.all(np.isfinite(p)):
        raise TactoflowError(f"{what}: {int((~np.isfinite(p)).any(1).sum())} rows are NaN or infinite")
    return p


def check_displacements(dc: np.ndarray, n_nodes: int) -> tuple[np.ndarray, bool]:
    """dc [C, 3] or [T, C, 3] -> ([T, C, 3] float32 contiguous, whether it was batched)."""
    d = np.asarray(dc)
    batched = d.ndim == 3
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[1:] != (n_nodes, 3):
        raise TactoflowError(f"cage displacements have shape {np.shape(dc)}, expected ({n_nodes}, 3) or (T, {n_nodes}, 3)")
    return np.ascontiguousarray(d, dtype=np.float32), batched


@numba.njit(parallel=True, fastmath=False, cache=True)
def _gather_kernel(index, weight, dc, out):  # pragma: no cover - jitted
    n, k = index.shape
    t_count = dc.shape[0]
    for j in numba.prange(n):
        for t in range(t_count):
            x = np.float32(0.0)
            y = np.float32(0.0)
            z = np.float32(0.0)
            for a in range(k):
                i = index[j, a]
                w = weight[j, a]
                x += w * dc[t, i, 0]
                y += w * dc[t, i, 1]
                z += w * dc[t, i, 2]
            out[t, j, 0] = x
            out[t, j, 1] = y
            out[t, j, 2] = z


@numba.njit(parallel=True, fastmath=True, cache=True)
def _gather_add_kernel(index, weight, dc, base, out):  # pragma: no cover - jitted
    """out[t, j] = base[j] + sum_a weight[j, a] dc[t, index[j, a]]: the propagation and the
    rest-pose add in one pass over memory (the bound is bandwidth: 1M x K=8 reads 64 MB)."""
    n, k = index.shape
    t_count = dc.shape[0]
    for j in numba.prange(n):
        bx, by, bz = base[j, 0], base[j, 1], base[j, 2]
        for t in range(t_count):
            x = np.float32(0.0)
            y = np.float32(0.0)
            z = np.float32(0.0)
            for a in range(k):
                i = index[j, a]
                w = weight[j, a]
                x += w * dc[t, i, 0]
                y += w * dc[t, i, 1]
                z += w * dc[t, i, 2]
            out[t, j, 0] = bx + x
            out[t, j, 1] = by + y
            out[t, j, 2] = bz + z


@numba.njit(parallel=True, fastmath=True, cache=True)
def _jacobian_kernel(index, grad, dc, out):  # pragma: no cover - jitted
    """out[j] = I + sum_a dc[index[j, a]] (x) grad[j, a]: the deformation gradient [N, 3, 3]."""
    n, k = index.shape
    for j in numba.prange(n):
        for r in range(3):
            for c in range(3):
                out[j, r, c] = np.float32(1.0) if r == c else np.float32(0.0)
        for a in range(k):
            i = index[j, a]
            for r in range(3):
                d = dc[i, r]
                for c in range(3):
                    out[j, r, c] += d * grad[j, a, c]


@dataclass(frozen=True, eq=False)
class Binding:
    """Fixed-K sparse weights from N points to C cage nodes.

    Attributes:
        index: [N, K] int32 node indices.
        weight: [N, K] float32 weights (rows sum to 1 for IDW and trilinear).
        n_nodes: C.
    """

    index: np.ndarray  # [N, K]
    weight: np.ndarray  # [N, K]
    n_nodes: int

    @property
    def n(self) -> int:
        return int(self.index.shape[0])

    @property
    def matrix(self) -> sp.csr_matrix:
        """W as a scipy CSR matrix [N, C] (duplicate indices in a row are summed)."""
        n, k = self.index.shape
        w = sp.csr_matrix(
            # copies: sum_duplicates sorts in place and must not reorder self.index
            (self.weight.astype(np.float64).ravel(), self.index.astype(np.int64).ravel(), np.arange(0, n * k + 1, k)),
            shape=(n, self.n_nodes),
        )
        w.sum_duplicates()
        return w

    def propagate(self, dc: np.ndarray, *, base: np.ndarray | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """dc [C, 3] or [T, C, 3] -> dp [N, 3] or [T, N, 3] float32 (numba, all cores).

        ``base`` [N, 3] float32 is added to every frame in the same pass (the rest means,
        so the result is the deformed means); ``out`` [T, N, 3] float32 is written in
        place instead of allocating (both are what a 15 ms frame budget needs).
        """
        d, batched = check_displacements(dc, self.n_nodes)
        shape = (d.shape[0], self.n, 3)
        if out is None:
            out = np.empty(shape, dtype=np.float32)  # [T, N, 3]
        elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise TactoflowError(f"propagate out= has shape {out.shape} {out.dtype}; pass a C-contiguous float32 {shape}")
        if base is None:
            _gather_kernel(self.index, self.weight, d, out)
        else:
            b = np.ascontiguousarray(base, dtype=np.float32)
            if b.shape != (self.n, 3):
                raise TactoflowError(f"propagate base= has shape {b.shape}, expected ({self.n}, 3)")
            _gather_add_kernel(self.index, self.weight, d, b, out)
        return out if batched else out[0]

    def jacobian(self, grad: np.ndarray, dc: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Deformation gradient F [N, 3, 3] = I + sum_a dc_a grad_a^T for one frame dc [C, 3].

        ``grad`` [N, K, 3] float32 is d weight[j, a] / d p_j (world mm^-1), from the propagator.
        """
        d, _ = check_displacements(dc, self.n_nodes)
        if d.shape[0] != 1:
            raise TactoflowError("jacobian takes one frame of cage displacements [C, 3]")
        if grad.shape != self.index.shape + (3,):
            raise TactoflowError(f"weight gradients have shape {grad.shape}, expected {self.index.shape + (3,)}")
        if out is None:
            out = np.empty((self.n, 3, 3), dtype=np.float32)
        _jacobian_kernel(self.index, np.ascontiguousarray(grad, dtype=np.float32), d[0], out)
        return out


def propagate_reference(matrix: sp.spmatrix, dc: np.ndarray) -> np.ndarray:
    """Slow twin of :meth:`Binding.propagate`: one scipy sparse product per frame, float64."""
    d = np.asarray(dc, dtype=np.float64)
    if d.ndim == 2:
        return matrix @ d
    return np.stack([matrix @ d[t] for t in range(d.shape[0])])


def _check_k_eps(k: int, eps: float, n_nodes: int) -> None:
    if int(k) != k or k < 1:
        raise TactoflowError(f"IDW k={k}; pass a positive integer number of nearest cage nodes")
    if k > n_nodes:
        raise TactoflowError(f"IDW k={k} is larger than the cage's {n_nodes} nodes; pass k <= {n_nodes}")
    if not (eps > 0 and np.isfinite(eps)):
        raise TactoflowError(f"IDW eps={eps}; pass a small positive distance in mm (e.g. 1e-6)")


def idw_binding(points: np.ndarray, nodes: np.ndarray, k: int = 8, eps: float = 1e-6) -> Binding:
    """IDW weights of eq. (1) over the k nearest nodes (mm), via a cKDTree on all cores."""
    p = check_points(points, "Gaussian centres")  # [N, 3]
    c = check_points(nodes, "cage nodes")  # [C, 3]
    _check_k_eps(k, eps, len(c))
    dist, idx = cKDTree(c).query(p, k=k, workers=-1)  # [N, K]
    dist = dist.reshape(len(p), k)
    idx = idx.reshape(len(p), k)
    inv = 1.0 / (dist + eps)
    w = inv / inv.sum(axis=1, keepdims=True)
    return Binding(index=idx.astype(np.int32), weight=w.astype(np.float32), n_nodes=len(c))


def idw_binding_reference(points: np.ndarray, nodes: np.ndarray, k: int = 8, eps: float = 1e-6) -> sp.csr_matrix:
    """Slow twin of :func:`idw_binding`: eq. (1) point by point with a full sort, as CSR [N, C]."""
    p = check_points(points, "Gaussian centres")
    c = check_points(nodes, "cage nodes")
    _check_k_eps(k, eps, len(c))
    w = sp.lil_matrix((len(p), len(c)))
    for j in range(len(p)):
        d = np.sqrt(((c - p[j]) ** 2).sum(axis=1))
        near = np.argsort(d, kind="stable")[:k]
        denom = sum(1.0 / (d[i] + eps) for i in near)
        for i in near:
            w[j, i] = (1.0 / (d[i] + eps)) / denom
    return w.tocsr()
