"""Least-squares cage labels from 4DGS Gaussian displacements (paper, "Ground-Truth Cage Extraction").

For every frame t:  min_dc ||dp_t - W dc||^2 + lam * s * R(dc),  with W the fixed binding
[N, C]. All T frames share the normal matrix (W^T W + lam * s * L + mu I), so it is
factorised once (sparse LU) and solved for the [C, 3T] right-hand side at once. ``R`` is
one of:

- ``"laplacian"``: the cage graph's Laplacian energy, the sum over edges of
  ``||dc_i - dc_j||^2``. Nodes with no nearby Gaussians take the harmonic interpolation of
  their neighbours. It penalises every gradient, so near the cage's faces, where few
  Gaussians pull, the field flattens (its natural boundary condition is a zero normal
  derivative) and a twist or bend reads weaker at the cage's ends.
- ``"second_difference"``: the sum over every three consecutive nodes along a grid axis of
  ``||dc_a - 2 dc_b + dc_c||^2``. Zero for any affine field and for a pure twist
  (``w = k u v``), so unsupported nodes continue the field linearly and the ends keep
  the strain the data shows; a zig-zag between node layers costs the most. Needs the
  cage's grid shape.
- ``"ridge"``: ``||dc||^2``; unsupported nodes stay at zero.

``s`` = mean diagonal of W^T W makes ``lam`` dimensionless; ``mu`` is a 1e-9 ridge so the
system is always definite.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import Binding

__all__ = [
    "REGULARIZATIONS",
    "CageLabels",
    "graph_incidence",
    "load_labels",
    "save_labels",
    "second_difference",
    "solve_cage_labels",
    "solve_cage_labels_reference",
]


@dataclass(frozen=True, eq=False)
class CageLabels:
    """Attributes:
    dc: [T, C, 3] float32 cage displacements (mm, world frame).
    residual_rms: [T] RMS over Gaussians of ||dp_gt - W dc|| per frame (mm).
    residual_max: [T] worst Gaussian per frame (mm).
    unconstrained: number of nodes no Gaussian binds to (defined by the regulariser only).
    """

    dc: np.ndarray  # [T, C, 3]
    residual_rms: np.ndarray  # [T]
    residual_max: np.ndarray  # [T]
    unconstrained: int


def graph_incidence(edge_index: np.ndarray, n_nodes: int) -> sp.csr_matrix:
    """[E', C] signed incidence of the undirected edges in ``edge_index`` [2, E] (G^T G = Laplacian)."""
    e = np.asarray(edge_index)
    keep = e[0] < e[1]
    a, b = e[0, keep], e[1, keep]
    m = len(a)
    rows = np.repeat(np.arange(m), 2)
    cols = np.stack([a, b], 1).ravel()
    vals = np.tile([1.0, -1.0], m)
    return sp.csr_matrix((vals, (rows, cols)), shape=(m, n_nodes))


REGULARIZATIONS = ("laplacian", "second_difference", "ridge")


def second_difference(grid_shape: tuple[int, int, int]) -> sp.csr_matrix:
    """[M, C] second differences ``x_a - 2 x_b + x_c`` over every three consecutive nodes
    along each axis of a cage grid of ``grid_shape`` (nodes in C order, as ``Cage.nodes``)."""
    shape = tuple(int(v) for v in grid_shape)
    idx = np.arange(int(np.prod(shape))).reshape(shape)
    triples = [np.stack([a[:-2].ravel(), a[1:-1].ravel(), a[2:].ravel()], axis=1)
               for a in (np.moveaxis(idx, ax, 0) for ax in range(len(shape))) if a.shape[0] >= 3]
    t = np.concatenate(triples) if triples else np.zeros((0, 3), np.int64)
    m = len(t)
    return sp.csr_matrix((np.tile([1.0, -2.0, 1.0], m), (np.repeat(np.arange(m), 3), t.ravel())),
                         shape=(m, idx.size))


def _operator(regularization: str, edge_index: np.ndarray | None, grid_shape, c: int) -> sp.csr_matrix:
    """The regulariser's operator G (R(dc) = ||G dc||^2)."""
    if regularization == "laplacian":
        if edge_index is None:
            raise TactoflowError("regularization='laplacian' needs the cage's edge_index; pass cage.edge_index")
        return graph_incidence(edge_index, c)
    if regularization == "second_difference":
        if grid_shape is None or int(np.prod(grid_shape)) != c:
            raise TactoflowError(f"regularization='second_difference' needs the cage's grid shape ({c} nodes); "
                                 f"pass grid_shape=cage.shape")
        return second_difference(grid_shape)
    return sp.identity(c, format="csr")


def _check(binding: Binding, dp: np.ndarray, regularization: str, lam: float) -> np.ndarray:
    d = np.asarray(dp)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[1:] != (binding.n, 3):
        raise TactoflowError(f"Gaussian displacements have shape {np.shape(dp)}, expected (T, {binding.n}, 3)")
    if not np.all(np.isfinite(d)):
        raise TactoflowError("Gaussian displacements contain NaN or infinite values; clean the 4DGS sequence")
    if regularization not in REGULARIZATIONS:
        raise TactoflowError(f"regularization={regularization!r}; use one of {', '.join(REGULARIZATIONS)}")
    if not (lam >= 0 and np.isfinite(lam)):
        raise TactoflowError(f"lam={lam}; pass a small non-negative weight (e.g. 1e-3)")
    return d


def solve_cage_labels(
    binding: Binding,
    dp: np.ndarray,
    edge_index: np.ndarray | None = None,
    *,
    regularization: Literal["laplacian", "second_difference", "ridge"] = "laplacian",
    lam: float = 1e-3,
    grid_shape: tuple[int, int, int] | None = None,
) -> CageLabels:
    """Cage labels dc [T, C, 3] for Gaussian displacements dp [T, N, 3], one factorisation.
    ``grid_shape`` (``cage.shape``) is needed for ``regularization="second_difference"``."""
    d = _check(binding, dp, regularization, lam)
    t_count, c = d.shape[0], binding.n_nodes
    w = binding.matrix  # [N, C]
    wt = w.T.tocsr()  # [C, N]
    gram = (wt @ w).tocsc()  # [C, C]
    diag = gram.diagonal()
    scale = float(diag[diag > 0].mean()) if np.any(diag > 0) else 1.0
    g = _operator(regularization, edge_index, grid_shape, c)
    reg = (g.T @ g).tocsc()
    a = (gram + (lam * scale) * reg + (1e-9 * scale) * sp.identity(c, format="csc")).tocsc()
    lu = spla.splu(a)
    rhs = np.empty((c, 3 * t_count))  # [C, 3T]
    for t in range(t_count):
        rhs[:, 3 * t : 3 * t + 3] = wt @ d[t].astype(np.float64)
    x = lu.solve(rhs)  # [C, 3T]
    dc = np.ascontiguousarray(x.reshape(c, t_count, 3).transpose(1, 0, 2), dtype=np.float32)  # [T, C, 3]
    res = np.linalg.norm(binding.propagate(dc) - d, axis=2)  # [T, N]
    return CageLabels(
        dc=dc, residual_rms=np.sqrt((res**2).mean(axis=1)), residual_max=res.max(axis=1),
        unconstrained=int((diag == 0).sum()),
    )


def solve_cage_labels_reference(
    binding: Binding,
    dp: np.ndarray,
    edge_index: np.ndarray | None = None,
    *,
    regularization: Literal["laplacian", "second_difference", "ridge"] = "laplacian",
    lam: float = 1e-3,
    grid_shape: tuple[int, int, int] | None = None,
) -> np.ndarray:
    """Slow twin of :func:`solve_cage_labels`: lsqr per frame and axis on the stacked system, [T, C, 3]."""
    d = _check(binding, dp, regularization, lam)
    c = binding.n_nodes
    w = binding.matrix
    diag = np.asarray(w.multiply(w).sum(axis=0)).ravel()
    scale = float(diag[diag > 0].mean())
    g = _operator(regularization, edge_index, grid_shape, c)
    stacked = sp.vstack([w, np.sqrt(lam * scale) * g, np.sqrt(1e-9 * scale) * sp.identity(c)]).tocsr()
    out = np.zeros((d.shape[0], c, 3))
    for t in range(d.shape[0]):
        for axis in range(3):
            b = np.concatenate([d[t, :, axis], np.zeros(stacked.shape[0] - binding.n)])
            out[t, :, axis] = spla.lsqr(stacked, b, atol=1e-14, btol=1e-14, iter_lim=20000)[0]
    return out


def save_labels(path: str | Path, dc_local: np.ndarray, cage: Any, *, frames: np.ndarray | None = None,
                residual_rms: np.ndarray | None = None, residual_max: np.ndarray | None = None,
                extra: dict[str, str] | None = None) -> Path:
    """Write cage labels dc [T, C, 3] (cage LOCAL frame, mm) as ``.safetensors`` or ``.npz`` (never pickle).

    Tensors: ``dc`` [T, C, 3] float32, ``nodes`` [C, 3] (local rest nodes), ``dims`` [3],
    ``frames`` [T], ``residual_rms`` / ``residual_max`` [T] (mm). The cage config rides
    along as JSON (safetensors metadata ``cage``; npz array ``cage_json``).
    """
    path = Path(path)
    dc = np.ascontiguousarray(dc_local, dtype=np.float32)
    if dc.ndim != 3 or dc.shape[1:] != (cage.n_nodes, 3):
        raise TactoflowError(f"labels dc has shape {dc.shape}, expected (T, {cage.n_nodes}, 3)")
    t = dc.shape[0]
    tensors = {
        "dc": dc,
        "nodes": np.ascontiguousarray(cage.nodes_local, dtype=np.float32),
        "dims": np.asarray(cage.shape, dtype=np.int64),
        "frames": np.asarray(np.arange(t) if frames is None else frames, dtype=np.int64),
    }
    if residual_rms is not None:
        tensors["residual_rms"] = np.asarray(residual_rms, dtype=np.float32)
    if residual_max is not None:
        tensors["residual_max"] = np.asarray(residual_max, dtype=np.float32)
    meta = {"cage": json.dumps(cage.to_dict()), "frame": "cage-local", "units": "mm", **(extra or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors.numpy import save_file

        save_file(tensors, str(path), metadata=meta)
    elif suffix == ".npz":
        np.savez(path, **tensors, **{f"{k}_json" if k == "cage" else k: np.array(v) for k, v in meta.items()})
    else:
        raise TactoflowError(f"{path}: labels must be written as .safetensors or .npz (pickle is never used)")
    return path


def load_labels(path: str | Path) -> dict[str, Any]:
    """Read :func:`save_labels` output -> dict with ``dc`` [T, C, 3] local mm, ``dims``, ``frames``, ``cage`` (dict or None)."""
    path = Path(path)
    if not path.is_file():
        raise TactoflowError(f"{path}: no such labels file; make one with `tactoflow labels SEQUENCE --cage CAGE.json --out {path.name}`")
    suffix = path.suffix.lower()
    if suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        try:
            out: dict[str, Any] = dict(load_file(str(path)))
            from safetensors import safe_open

            with safe_open(str(path), framework="numpy") as f:
                meta = f.metadata() or {}
        except (SafetensorError, OSError) as e:
            raise TactoflowError(f"{path}: not a readable safetensors file ({e})") from None
        out["cage"] = json.loads(meta["cage"]) if "cage" in meta else None
    elif suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
        except (ValueError, OSError) as e:
            raise TactoflowError(f"{path}: not a readable .npz without pickles ({e})") from None
        out["cage"] = json.loads(str(out.pop("cage_json"))) if "cage_json" in out else None
    else:
        raise TactoflowError(f"{path}: labels must be .safetensors or .npz")
    if "dc" not in out:
        raise TactoflowError(f"{path}: no 'dc' array of cage displacements [T, C, 3]; keys: {sorted(out)}")
    dc = np.asarray(out["dc"], dtype=np.float32)
    if dc.ndim == 2:
        dc = dc[None]
    if dc.ndim != 3 or dc.shape[2] != 3:
        raise TactoflowError(f"{path}: 'dc' has shape {dc.shape}, expected (T, C, 3)")
    out["dc"] = dc
    out.setdefault("frames", np.arange(dc.shape[0]))
    return out
