"""The CUDA backend: gsplat's `rasterization()` with the same conventions as the CPU backends.

gsplat (>= 1.4) implements the INRIA forward pass: eps2d = 0.3 px^2 dilation, 1/255 skip,
1e-4 transmittance stop, 16x16 tiles, centre-in-[near, far] culling, SH evaluated per view
from the camera centre with + 0.5 and a clamp at 0. This module maps the camera and the
arrays across and asks for exactly those settings. Two documented differences from
INRIA (and from the CPU and reference backends) remain, both at the 1e-2 level on
a few pixels:

- gsplat clamps alpha at 0.999, INRIA at 0.99: they differ where opacity * G > 0.99;
- gsplat bounds a splat by 3 sigma of its 2D covariance (or an opacity-aware radius in
  newer releases), the CPU backend by the exact alpha >= 1/255 ellipse, so gsplat can
  drop faint tails (alpha < 0.012) beyond 3 sigma.

The background is not passed (`backgrounds=None`): :func:`api.render` composites it for
every backend after exposure, from the alpha this returns. Imported lazily: gsplat and a
CUDA device are optional, and their absence is a clear error, not an ImportError.
"""

from __future__ import annotations

import numpy as np

from tactoflow.errors import TactoflowError

from .api import EPS2D, TILE, Prepared
from .camera import Camera

DEVICE = "cuda"  # torch device the arrays go to (tests without a GPU point it at "cpu" with a stand-in gsplat)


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

    if DEVICE == "cuda" and not torch.cuda.is_available():
        raise TactoflowError("render(backend='cuda'): no CUDA device is visible to torch; use backend='cpu'")
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise TactoflowError(
            f"render(backend='cuda'): gsplat is not importable ({exc}); `pip install gsplat` or use backend='cpu'"
        ) from None
    dev = torch.device(DEVICE)
    h, w = camera.height, camera.width
    if prep.n == 0:
        zeros = np.zeros((h, w), dtype=np.float32)
        return np.zeros((h, w, 3), dtype=np.float32), zeros, zeros.copy(), 0

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(dev)

    means, quats = t(prep.means), t(prep.quats)
    viewmat = torch.tensor(np.asarray(camera.world_to_camera), dtype=torch.float32, device=dev)[None]  # [1, 4, 4]
    ks = torch.tensor(camera.K, dtype=torch.float32, device=dev)[None]  # [1, 3, 3]
    with torch.no_grad():
        colors, alphas, _meta = rasterization(
            means=means,  # [N, 3]
            quats=quats / quats.norm(dim=1, keepdim=True),  # [N, 4] wxyz, as gsplat expects
            scales=t(prep.scales),  # [N, 3] linear
            opacities=t(prep.opacities),  # [N] activated
            colors=t(prep.sh),  # [N, K, 3] SH coefficients; with sh_degree gsplat evaluates them per view
            viewmats=viewmat,  # [1, 4, 4] world -> camera, OpenCV axes
            Ks=ks,  # [1, 3, 3], principal point at W/2, H/2 (pixel centres at +0.5)
            width=w,
            height=h,
            near_plane=float(camera.near),
            far_plane=float(min(camera.far, 1e10)),
            radius_clip=0.0,  # draw every splat, however small
            eps2d=EPS2D,
            sh_degree=prep.sh_degree,
            packed=True,  # memory ~ visible (Gaussian, camera) pairs, not N x cameras
            tile_size=TILE,
            backgrounds=None,  # composited in render() for every backend
            render_mode="RGB+D",  # accumulated depth sum(w z), normalised by alpha in render()
            rasterize_mode="classic",  # INRIA's, not the antialiased (mip) variant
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
