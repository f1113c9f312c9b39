"""The CUDA backend: gsplat's rasterizer with the same conventions as the CPU backends.

gsplat (>= 1.4) implements the INRIA forward pass (eps2d = 0.3 dilation, alpha clamp 0.99,
1/255 skip, 1e-4 transmittance stop, 16x16 tiles, near/far culling, SH + 0.5 clamped at 0),
so this module only maps the camera and the arrays across. Imported lazily: gsplat and a
CUDA device are optional, and their absence is a clear error, not an ImportError.
"""

from __future__ import annotations

import numpy as np

from tactoflow.errors import TactoflowError

from .api import EPS2D, TILE, Prepared
from .camera import Camera


def cuda_available() -> bool:
    """True when torch sees a CUDA device and gsplat imports."""
    try:
        import torch

        if not torch.cuda.is_available():
            return False
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def render_cuda(prep: Prepared, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Premultiplied radiance [H, W, 3], alpha [H, W], accumulated depth [H, W], frustum count."""
    import torch

    if not torch.cuda.is_available():
        raise TactoflowError("render(backend='cuda'): no CUDA device is visible to torch; use backend='cpu'")
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise TactoflowError(
            f"render(backend='cuda'): gsplat is not importable ({exc}); `pip install gsplat` or use backend='cpu'"
        ) from None
    dev = torch.device("cuda")
    h, w = camera.height, camera.width
    if prep.n == 0:
        zeros = np.zeros((h, w), dtype=np.float32)
        return np.zeros((h, w, 3), dtype=np.float32), zeros, zeros.copy(), 0

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(dev)

    means, quats = t(prep.means), t(prep.quats)
    viewmat = torch.tensor(np.asarray(camera.world_to_camera), dtype=torch.float32, device=dev)[None]  # [1, 4, 4]
    ks = torch.tensor(camera.K, dtype=torch.float32, device=dev)[None]  # [1, 3, 3]
    colors, alphas, _meta = rasterization(
        means=means,
        quats=quats / quats.norm(dim=1, keepdim=True),
        scales=t(prep.scales),
        opacities=t(prep.opacities),
        colors=t(prep.sh),  # [N, K, 3] SH coefficients; gsplat evaluates them per view
        viewmats=viewmat,
        Ks=ks,
        width=w,
        height=h,
        near_plane=float(camera.near),
        far_plane=float(min(camera.far, 1e10)),
        eps2d=EPS2D,
        sh_degree=prep.sh_degree,
        packed=False,
        tile_size=TILE,
        render_mode="RGB+D",  # accumulated depth, normalised by alpha in render()
        rasterize_mode="classic",
    )
    z = means @ viewmat[0, :3, :3].T + viewmat[0, :3, 3]
    n_in_frustum = int(((z[:, 2] >= camera.near) & (z[:, 2] <= camera.far)).sum())
    out = colors[0].float().cpu().numpy()  # [H, W, 4]
    return (
        np.ascontiguousarray(out[..., :3]),
        np.ascontiguousarray(alphas[0, ..., 0].float().cpu().numpy()),
        np.ascontiguousarray(out[..., 3]),
        n_in_frustum,
    )
