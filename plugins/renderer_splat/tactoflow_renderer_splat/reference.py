"""The slow, obviously correct renderer: INRIA 3DGS's forward pass written out in PyTorch.

Float64, no tiles, no bounding boxes: every pixel looks at every Gaussian in the frustum,
in global depth order, so it checks the fast backends' binning, culling and early exits
rather than sharing them. Pixels are processed in chunks so memory stays at about
`max_elements` x a few float64 tensors, never N x H x W.
"""

from __future__ import annotations

import numpy as np
import torch

from .api import ALPHA_MAX, ALPHA_MIN, EPS2D, T_MIN, Prepared
from .camera import Camera
from .sh import eval_sh_torch


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z) [N, 4] -> rotation matrices [N, 3, 3]."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def project_reference(prep: Prepared, camera: Camera) -> dict[str, torch.Tensor]:
    """EWA projection (Zwicker et al. 2002; Kerbl et al. 2023 eq. 5) of the Gaussians whose
    centre lies in [near, far], sorted front to back (stable, so ties keep input order)."""
    f64 = torch.float64
    means = torch.from_numpy(prep.means).to(f64)  # [N, 3]
    view = torch.from_numpy(np.array(camera.world_to_camera)).to(f64)  # [4, 4]
    rot_w2c, t_w2c = view[:3, :3], view[:3, 3]
    p_cam = means @ rot_w2c.T + t_w2c  # [N, 3]
    z = p_cam[:, 2]
    keep = (z >= camera.near) & (z <= camera.far)  # [N] the frustum test on the centre
    n_in_frustum = int(keep.sum())
    idx = torch.nonzero(keep).squeeze(1)
    p_cam, z = p_cam[idx], z[idx]
    quats = torch.from_numpy(prep.quats).to(f64)[idx]  # [M, 4]
    rot = quat_to_rotmat(quats / quats.norm(dim=1, keepdim=True))  # [M, 3, 3]
    m = rot * torch.from_numpy(prep.scales).to(f64)[idx][:, None, :]  # [M, 3, 3] R S
    cov_world = m @ m.transpose(1, 2)  # [M, 3, 3] R S S^T R^T
    cov_cam = rot_w2c @ cov_world @ rot_w2c.T  # [M, 3, 3]
    fx, fy, cx, cy, w, h = camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height
    # Jacobian of the perspective map, evaluated at a centre clamped to 1.3x the view (INRIA's guard).
    tan_x, tan_y = 0.5 * w / fx, 0.5 * h / fy
    tx = z * torch.clamp(p_cam[:, 0] / z, -(cx / fx + 0.3 * tan_x), (w - cx) / fx + 0.3 * tan_x)
    ty = z * torch.clamp(p_cam[:, 1] / z, -(cy / fy + 0.3 * tan_y), (h - cy) / fy + 0.3 * tan_y)
    zeros = torch.zeros_like(z)
    jac = torch.stack(
        [fx / z, zeros, -fx * tx / (z * z), zeros, fy / z, -fy * ty / (z * z)], dim=-1
    ).reshape(-1, 2, 3)  # [M, 2, 3]
    cov2d = jac @ cov_cam @ jac.transpose(1, 2)  # [M, 2, 2]
    a = cov2d[:, 0, 0] + EPS2D
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + EPS2D
    det = a * c - b * b
    ok = det > 0
    sel = torch.nonzero(ok).squeeze(1)
    conic = torch.stack([c / det, -b / det, a / det], dim=-1)[sel]  # [M', 3]
    mean2d = torch.stack([fx * p_cam[:, 0] / z + cx, fy * p_cam[:, 1] / z + cy], dim=-1)[sel]  # [M', 2]
    src = idx[sel]
    campos = torch.from_numpy(camera.position).to(f64)
    dirs = means[src] - campos
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    rgb = eval_sh_torch(torch.from_numpy(prep.sh).to(f64)[src], dirs)  # [M', 3]
    order = torch.argsort(z[sel], stable=True)
    return {
        "mean2d": mean2d[order],
        "conic": conic[order],
        "opacity": torch.from_numpy(prep.opacities).to(f64)[src][order],
        "rgb": rgb[order],
        "depth": z[sel][order],
        "n_in_frustum": torch.tensor(n_in_frustum),
    }


def render_reference(
    prep: Prepared, camera: Camera, *, max_elements: int = 1 << 22
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Premultiplied radiance [H, W, 3], alpha [H, W], accumulated depth [H, W] and the
    frustum count, by brute-force front-to-back compositing (Kerbl et al. 2023 eq. 3)."""
    g = project_reference(prep, camera)
    h, w = camera.height, camera.width
    rgb_out = torch.zeros(h * w, 3, dtype=torch.float64)
    alpha_out = torch.zeros(h * w, dtype=torch.float64)
    depth_out = torch.zeros(h * w, dtype=torch.float64)
    m = g["mean2d"].shape[0]
    if m:
        rows, cols = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
        pix = torch.stack([cols.reshape(-1) + 0.5, rows.reshape(-1) + 0.5], dim=-1)  # [H*W, 2] pixel centres
        chunk = max(1, max_elements // m)
        ca, cb, cc = g["conic"].unbind(-1)
        for s in range(0, h * w, chunk):
            p = pix[s : s + chunk]  # [P, 2]
            dx = p[:, 0:1] - g["mean2d"][None, :, 0]  # [P, M]
            dy = p[:, 1:2] - g["mean2d"][None, :, 1]
            power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
            alpha = torch.clamp_max(g["opacity"] * torch.exp(power), ALPHA_MAX)
            alpha = torch.where((power <= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
            t_after = torch.cumprod(1.0 - alpha, dim=1)  # [P, M] transmittance after each splat
            t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
            # INRIA stops a pixel before the splat that would take T below T_MIN; T only falls,
            # so the splats drawn are exactly those with T_after >= T_MIN.
            weight = alpha * t_before * (t_after >= T_MIN)  # [P, M]
            rgb_out[s : s + chunk] = weight @ g["rgb"]
            alpha_out[s : s + chunk] = weight.sum(1)  # = 1 - T_final (telescoping sum)
            depth_out[s : s + chunk] = weight @ g["depth"]
    return (
        rgb_out.reshape(h, w, 3).numpy().astype(np.float32),
        alpha_out.reshape(h, w).numpy().astype(np.float32),
        depth_out.reshape(h, w).numpy().astype(np.float32),
        int(g["n_in_frustum"]),
    )
