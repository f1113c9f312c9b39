"""Surface strain and curvature under each taxel, from a 3x3 finite-difference stencil.

The patch is a thin laminate bonded to the body, so under each taxel it sees the body
surface's membrane strain (first fundamental form change) and its curvature (second
fundamental form). Both come from the same 3x3 stencil of surface points around the
taxel centre, at spacing h along the patch axes (u, v), carried through the deformation
like any other point. Works for any deformation map (closed form, sheet, rod).
"""

from __future__ import annotations

import numpy as np

from tactoflow.sim.sequence import H, W, taxel_offsets

STENCIL = np.array([-1.0, 0.0, 1.0])


def stencil_uv(h: float = 1.5) -> np.ndarray:
    """[H, W, 3, 3, 2] (u, v) patch coordinates of each taxel's stencil; axis -3 runs along v,
    axis -2 along u (index 1 is the centre)."""
    c = taxel_offsets()  # [H, W, 2]
    du, dv = np.meshgrid(STENCIL * h, STENCIL * h)  # [3, 3], row = v, col = u
    off = np.stack([du, dv], axis=-1)  # [3, 3, 2]
    return c[:, :, None, None, :] + off[None, None]


def fields_from_stencil(
    x: np.ndarray,  # [..., 3, 3, 3] deformed stencil points (v index, u index, xyz), mm
    x0: np.ndarray,  # [..., 3, 3, 3] the same stencil at rest, mm
    h: float,  # stencil spacing in mm (patch arc-length coordinates)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Green-Lagrange strain, curvature and unit normal at each stencil centre.

    Returns:
        strain [..., 2, 2]: 1/2 (g - g0), g = F^T F with F = [x_u, x_v] (central differences).
        curvature [..., 2, 2] (1/mm): -n . x_ab, positive on the convex side of ``n``.
        normal [..., 3]: unit (x_u x x_v).
    """
    x = np.asarray(x, dtype=np.float64)
    x0 = np.asarray(x0, dtype=np.float64)

    def metric(p):
        xu = (p[..., 1, 2, :] - p[..., 1, 0, :]) / (2 * h)  # [..., 3]
        xv = (p[..., 2, 1, :] - p[..., 0, 1, :]) / (2 * h)
        F = np.stack([xu, xv], axis=-1)  # [..., 3, 2]
        return F, np.einsum("...ka,...kb->...ab", F, F)  # [..., 2, 2]

    F, g = metric(x)
    _, g0 = metric(x0)
    strain = 0.5 * (g - g0)
    n = np.cross(F[..., 0], F[..., 1])
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)  # [..., 3]
    xuu = (x[..., 1, 2, :] - 2 * x[..., 1, 1, :] + x[..., 1, 0, :]) / h**2
    xvv = (x[..., 2, 1, :] - 2 * x[..., 1, 1, :] + x[..., 0, 1, :]) / h**2
    xuv = (x[..., 2, 2, :] - x[..., 2, 0, :] - x[..., 0, 2, :] + x[..., 0, 0, :]) / (4 * h**2)
    kuu, kvv, kuv = (-(n * d).sum(-1) for d in (xuu, xvv, xuv))
    curv = np.stack([np.stack([kuu, kuv], -1), np.stack([kuv, kvv], -1)], -2)  # [..., 2, 2]
    return strain.astype(np.float32), curv.astype(np.float32), n.astype(np.float32)


def grid_fields(
    X: np.ndarray,  # [n, n, ..., 3] deformed grid nodes (row = v, col = u), mm
    X0: np.ndarray,  # [n, n, ..., 3] rest grid nodes
    h: float,  # grid spacing, mm
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`fields_from_stencil` at every interior node of a regular grid.

    Returns strain, curvature [n-2, n-2, ..., 2, 2] and normal [n-2, n-2, ..., 3] on the interior nodes.
    """
    n = X.shape[0]

    def stencils(P):
        rows = [P[i : n - 2 + i] for i in range(3)]  # v offsets
        st = np.stack([np.stack([r[:, j : n - 2 + j] for j in range(3)], axis=-2) for r in rows], axis=-3)
        return st  # [n-2, n-2, ..., 3(v), 3(u), 3]

    return fields_from_stencil(stencils(X), stencils(X0), h)


def bilinear(field: np.ndarray, origin: float, h: float, uv: np.ndarray) -> np.ndarray:
    """Sample a node field [n, n, ...] (row = v, col = u, node (0,0) at (origin, origin))
    at points uv [..., 2] by bilinear interpolation."""
    n = field.shape[0]
    fu = np.clip((uv[..., 0] - origin) / h, 0, n - 1 - 1e-9)
    fv = np.clip((uv[..., 1] - origin) / h, 0, n - 1 - 1e-9)
    j, i = np.floor(fu).astype(int), np.floor(fv).astype(int)
    a, b = fu - j, fv - i
    extra = (None,) * (field.ndim - 2)
    a, b = a[(...,) + extra], b[(...,) + extra]
    return (
        (1 - a) * (1 - b) * field[i, j]
        + a * (1 - b) * field[i, j + 1]
        + (1 - a) * b * field[i + 1, j]
        + a * b * field[i + 1, j + 1]
    )


__all__ = ["fields_from_stencil", "grid_fields", "stencil_uv", "bilinear", "H", "W"]
