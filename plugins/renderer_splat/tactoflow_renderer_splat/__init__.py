"""tactoflow_renderer_splat: render 3D Gaussian splats (mm) to RGB, alpha and depth images.

    from tactoflow_renderer_splat import Camera, render
    frame = render(gaussians, Camera.orbit(azimuth_deg=30, distance=150), backend="cpu")

Backends: "cpu" (numba, tiles in parallel), "reference" (slow PyTorch, for tests) and
"cuda" (gsplat, when CUDA and gsplat are installed). All follow the INRIA 3DGS conventions.
"""

from .api import BACKENDS, RenderResult, render
from .camera import MAX_RESOLUTION, Camera

__all__ = ["BACKENDS", "MAX_RESOLUTION", "Camera", "RenderResult", "render"]
