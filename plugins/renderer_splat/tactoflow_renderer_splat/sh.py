"""Real spherical harmonics up to degree 3, evaluated per view as in the INRIA 3DGS code.

colour = clamp(sum_k sh[k] * Y_k(d) + 0.5, 0), with d the unit direction from the camera
centre to the Gaussian's centre (Kerbl et al. 2023, sec. 4; `computeColorFromSH` in
diff-gaussian-rasterization). The constants and the sign convention are that code's.
Two twins: `eval_sh_torch` (reference, any float dtype) and `eval_sh_point` (numba, one
Gaussian, called inside the CPU backend's kernels).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba

if TYPE_CHECKING:  # torch is needed by the reference only; the CPU backend must not import it
    import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)
C2_0, C2_1, C2_2, C2_3, C2_4 = C2
C3_0, C3_1, C3_2, C3_3, C3_4, C3_5, C3_6 = C3


def sh_basis_torch(degree: int, dirs: "torch.Tensor") -> "torch.Tensor":
    """The (degree + 1) ** 2 basis values at unit directions dirs [N, 3] -> [N, K]."""
    import torch

    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    out = [torch.full_like(x, C0)]
    if degree >= 1:
        out += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            C2_0 * xy,
            C2_1 * yz,
            C2_2 * (2.0 * zz - xx - yy),
            C2_3 * xz,
            C2_4 * (xx - yy),
        ]
    if degree >= 3:
        out += [
            C3_0 * y * (3.0 * xx - yy),
            C3_1 * xy * z,
            C3_2 * y * (4.0 * zz - xx - yy),
            C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3_4 * x * (4.0 * zz - xx - yy),
            C3_5 * z * (xx - yy),
            C3_6 * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=1)


def eval_sh_torch(sh: "torch.Tensor", dirs: "torch.Tensor") -> "torch.Tensor":
    """RGB [N, 3] = clamp(SH(sh [N, K, 3], unit dirs [N, 3]) + 0.5, 0)."""
    import torch

    degree = int(round(sh.shape[1] ** 0.5)) - 1
    basis = sh_basis_torch(degree, dirs)  # [N, K]
    rgb = torch.einsum("nk,nkc->nc", basis, sh)  # [N, 3]
    return torch.clamp_min(rgb + 0.5, 0.0)


@numba.njit(cache=True, inline="always")
def eval_sh_point(sh, i, degree, x, y, z, out, row, col):
    """out[row, col:col + 3] = clamp(SH(sh[i] [K, 3], unit (x, y, z)) + 0.5, 0) for one Gaussian i
    (indices, not a slice: a slice per Gaussian costs a reference-count round trip)."""
    for c in range(3):
        v = C0 * sh[i, 0, c]
        if degree >= 1:
            v += -C1 * y * sh[i, 1, c] + C1 * z * sh[i, 2, c] - C1 * x * sh[i, 3, c]
        if degree >= 2:
            xx, yy, zz = x * x, y * y, z * z
            v += (
                C2_0 * x * y * sh[i, 4, c]
                + C2_1 * y * z * sh[i, 5, c]
                + C2_2 * (2.0 * zz - xx - yy) * sh[i, 6, c]
                + C2_3 * x * z * sh[i, 7, c]
                + C2_4 * (xx - yy) * sh[i, 8, c]
            )
            if degree >= 3:
                v += (
                    C3_0 * y * (3.0 * xx - yy) * sh[i, 9, c]
                    + C3_1 * x * y * z * sh[i, 10, c]
                    + C3_2 * y * (4.0 * zz - xx - yy) * sh[i, 11, c]
                    + C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[i, 12, c]
                    + C3_4 * x * (4.0 * zz - xx - yy) * sh[i, 13, c]
                    + C3_5 * z * (xx - yy) * sh[i, 14, c]
                    + C3_6 * x * (xx - 3.0 * yy) * sh[i, 15, c]
                )
        v += 0.5
        out[row, col + c] = v if v > 0.0 else 0.0
