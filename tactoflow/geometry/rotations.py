"""Small rotation helpers shared by mesh initialisation, cages and propagators (wxyz quaternions)."""

from __future__ import annotations

import numpy as np

__all__ = ["frame_from_normal", "quat_to_rotmat", "rotmat_to_quat", "kabsch"]


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """[..., 4] unit wxyz quaternions -> [..., 3, 3] rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def rotmat_to_quat(r: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotation matrices -> [..., 4] unit wxyz quaternions (w >= 0).

    Shepperd's method: pick the largest of (w, x, y, z) to divide by, per matrix.
    """
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = np.argmax(cand, axis=-1)  # [...]
    s = np.sqrt(np.maximum(np.take_along_axis(cand, best[..., None], -1)[..., 0], 1e-300)) * 2  # 4 * largest
    q = np.empty(r.shape[:-2] + (4,))
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s21, s02, s10 = r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1]
    rows = [
        (s / 4, d21 / s, d02 / s, d10 / s),
        (d21 / s, s / 4, s10 / s, s02 / s),
        (d02 / s, s10 / s, s / 4, s21 / s),
        (d10 / s, s02 / s, s21 / s, s / 4),
    ]
    for i, row in enumerate(rows):
        sel = best == i
        for j in range(4):
            q[..., j] = np.where(sel, row[j], q[..., j]) if i else row[j]
    q *= np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def frame_from_normal(normals: np.ndarray, tangent_hint: np.ndarray | None = None) -> np.ndarray:
    """[N, 3] unit normals -> [N, 3, 3] right-handed frames whose third column is the normal.

    The first column is ``tangent_hint`` projected onto the tangent plane (default: the
    world axis least aligned with the normal), so frames are deterministic.
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    if tangent_hint is None:
        hint = np.eye(3)[np.argmin(np.abs(n), axis=1)]  # [N, 3]
    else:
        hint = np.broadcast_to(np.asarray(tangent_hint, dtype=np.float64), n.shape).copy()
    t = hint - (hint * n).sum(1, keepdims=True) * n
    bad = np.linalg.norm(t, axis=1) < 1e-9
    if bad.any():  # hint parallel to the normal: fall back to the least-aligned axis
        alt = np.eye(3)[np.argmin(np.abs(n[bad]), axis=1)]
        t[bad] = alt - (alt * n[bad]).sum(1, keepdims=True) * n[bad]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    b = np.cross(n, t)
    return np.stack([t, b, n], axis=-1)


def kabsch(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, *, center: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid fit dst ~ R @ src + t over the last-but-one axis, batched.

    src, dst: [..., M, 3]; weights: [..., M] or None. Returns R [..., 3, 3], t [..., 3].
    ``center=False`` fits a rotation about the origin (t = 0).
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(src.shape[:-1]) if weights is None else np.broadcast_to(weights, src.shape[:-1])
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-300)
    cs = (w[..., None] * src).sum(-2) if center else np.zeros(src.shape[:-2] + (3,))
    cd = (w[..., None] * dst).sum(-2) if center else np.zeros(dst.shape[:-2] + (3,))
    h = np.einsum("...m,...mi,...mj->...ij", w, src - cs[..., None, :], dst - cd[..., None, :])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.swapaxes(vt, -1, -2) @ np.swapaxes(u, -1, -2)))
    fix = np.ones(h.shape[:-1])
    fix[..., 2] = np.where(d == 0, 1.0, d)
    r = np.swapaxes(vt, -1, -2) @ (fix[..., :, None] * np.swapaxes(u, -1, -2))
    t = cd - np.einsum("...ij,...j->...i", r, cs)
    return r, t
