"""`render(gaussians, camera, backend=...)`: the one entry point, shared by every backend.

It validates the input once (user mistakes raise :class:`TactoflowError`; individual
non-finite Gaussians are dropped and counted), hands clean float32 arrays to a backend
that returns premultiplied radiance, alpha and accumulated depth, and finishes the frame
the same way for all of them: exposure, background, clip to [0, 1], depth / alpha.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians

from .camera import Camera

Backend = Literal["cpu", "reference", "cuda"]
BACKENDS: tuple[str, ...] = ("cpu", "reference", "cuda")

# INRIA 3DGS rasterizer constants (diff-gaussian-rasterization, forward.cu), shared by all backends.
EPS2D = 0.3  # low-pass dilation added to the 2D covariance diagonal (px^2)
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4  # a pixel stops once its transmittance would fall below this
TILE = 16


@dataclass(frozen=True)
class RenderResult:
    """One rendered frame.

    Attributes:
        rgb: [H, W, 3] float32 in [0, 1]: 2 ** exposure * radiance + (1 - alpha) * background, clipped.
        alpha: [H, W] float32 accumulated opacity, 1 - final transmittance.
        depth: [H, W] float32 expected camera-z of the splats (mm), sum(w z) / alpha; 0 where alpha == 0.
        backend: which backend drew it.
        n_input: Gaussians passed in.
        n_invalid: Gaussians dropped for non-finite values or a zero quaternion (never drawn).
        n_in_frustum: valid Gaussians whose centre lies between the near and far planes.
    """

    rgb: np.ndarray  # [H, W, 3]
    alpha: np.ndarray  # [H, W]
    depth: np.ndarray  # [H, W]
    backend: str
    n_input: int
    n_invalid: int
    n_in_frustum: int


@dataclass(frozen=True)
class Prepared:
    """Validated, contiguous float32 Gaussians a backend can trust: all finite, quaternions
    non-zero (backends normalise them, as INRIA does), opacities in [0, 1], scales >= 0."""

    means: np.ndarray  # [N, 3]
    scales: np.ndarray  # [N, 3]
    quats: np.ndarray  # [N, 4]
    opacities: np.ndarray  # [N]
    sh: np.ndarray  # [N, K, 3]
    n_input: int
    n_invalid: int

    @property
    def n(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1


def _f32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32)


@numba.njit(parallel=True, cache=True)
def _scan(means, scales, quats, opacities, sh, ok):  # -> (n bad, min opacity, max opacity, min scale)
    """One parallel pass over the scene: ok[i] = Gaussian i is finite with a non-zero quaternion
    (the others are counted), and the opacity and scale ranges of the usable ones."""
    n = means.shape[0]
    bad = 0
    o_lo, o_hi, s_lo = np.inf, -np.inf, np.inf
    for i in numba.prange(n):
        good = True
        for c in range(3):
            good = good and np.isfinite(means[i, c]) and np.isfinite(scales[i, c])
        q2 = 0.0
        for c in range(4):
            good = good and np.isfinite(quats[i, c])
            q2 += float(quats[i, c]) * float(quats[i, c])
        good = good and np.isfinite(opacities[i]) and q2 > 1e-24
        for k in range(sh.shape[1]):
            for c in range(3):
                good = good and np.isfinite(sh[i, k, c])
        ok[i] = good
        if good:
            o_lo = min(o_lo, float(opacities[i]))
            o_hi = max(o_hi, float(opacities[i]))
            s_lo = min(s_lo, float(min(scales[i, 0], scales[i, 1], scales[i, 2])))
        else:
            bad += 1
    return bad, o_lo, o_hi, s_lo


def prepare(gaussians: Gaussians) -> Prepared:
    """Check the scene once for every backend; drop (and count) non-finite Gaussians."""
    if not isinstance(gaussians, Gaussians):
        raise TactoflowError(
            f"render() needs a tactoflow.geometry.gaussians.Gaussians, got {type(gaussians).__name__}; "
            "load one with tactoflow.geometry.ply.read_ply"
        )
    means, scales, quats = _f32(gaussians.means), _f32(gaussians.scales), _f32(gaussians.quats)
    opacities, sh = _f32(gaussians.opacities), _f32(gaussians.sh)
    n = means.shape[0]  # shapes: checked by Gaussians itself
    ok = np.empty(n, dtype=np.bool_)
    bad, o_lo, o_hi, s_lo = _scan(means, scales, quats, opacities, sh, ok)
    if bad:
        means, scales, quats, opacities, sh = (_f32(a[ok]) for a in (means, scales, quats, opacities, sh))
    if means.shape[0] and (o_lo < 0.0 or o_hi > 1.0):
        raise TactoflowError(
            f"Gaussians.opacities span [{o_lo:.3g}, {o_hi:.3g}], outside [0, 1]; "
            "pass activated opacities (apply a sigmoid to the logits, as read_ply does)"
        )
    if means.shape[0] and s_lo < 0.0:
        raise TactoflowError(
            f"Gaussians.scales has negative entries (min {s_lo:.3g}); "
            "pass linear standard deviations in mm (apply exp to log-scales, as read_ply does)"
        )
    return Prepared(
        means=means,
        scales=scales,
        quats=quats,
        opacities=opacities,
        sh=sh,
        n_input=n,
        n_invalid=int(bad),
    )


@numba.njit(parallel=True, fastmath=True, cache=True)
def finish_frame(radiance, alpha, depth_acc, gain, bg):
    """Every backend's finishing step, one parallel pass (no full-frame temporaries): rgb [H, W, 3] =
    clip(gain * radiance + (1 - alpha) * bg, 0, 1) and depth [H, W] = depth_acc / alpha (0 where
    alpha == 0), float32."""
    h, w = alpha.shape
    rgb = np.empty((h, w, 3), dtype=np.float32)
    depth = np.empty((h, w), dtype=np.float32)
    for y in numba.prange(h):
        for x in range(w):
            a = alpha[y, x]
            rest = np.float32(1.0) - a
            for c in range(3):
                v = radiance[y, x, c] * gain + rest * bg[c]
                rgb[y, x, c] = min(max(v, np.float32(0.0)), np.float32(1.0))
            depth[y, x] = depth_acc[y, x] / a if a > np.float32(0.0) else np.float32(0.0)
    return rgb, depth


def _parse_background(background) -> np.ndarray:
    bg = np.asarray(background, dtype=np.float32).reshape(-1)
    if bg.shape != (3,) or not np.isfinite(bg).all():
        raise TactoflowError(f"render(background={background!r}): pass three finite RGB values, e.g. (0, 0, 0)")
    return bg


def render(
    gaussians: Gaussians,
    camera: Camera,
    backend: Backend = "cpu",
    *,
    background: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
) -> RenderResult:
    """Rasterize `gaussians` (mm) seen by `camera` into RGB [H, W, 3], alpha [H, W], depth [H, W].

    Follows the INRIA 3DGS forward pass (Kerbl et al. 2023, sec. 4 and 6): EWA splatting
    with a 0.3 px^2 low-pass dilation, per-view SH colour, depth-sorted front-to-back
    compositing with alpha = min(0.99, opacity * G), alpha < 1/255 skipped, a pixel stopped
    once its transmittance would drop below 1e-4. `backend` picks the implementation;
    all of them return the same image within float32 rounding.
    """
    if backend not in BACKENDS:
        raise TactoflowError(f"render(backend={backend!r}): choose one of {', '.join(BACKENDS)}")
    if not isinstance(camera, Camera):
        raise TactoflowError(f"render() needs a Camera, got {type(camera).__name__}; build one with Camera.orbit(...)")
    bg = _parse_background(background)
    prep = prepare(gaussians)
    if backend == "cpu":
        from .cpu import render_cpu as impl
    elif backend == "reference":
        from .reference import render_reference as impl
    else:
        from .cuda import render_cuda as impl
    radiance, alpha, depth_acc, n_in_frustum = impl(prep, camera)  # [H, W, 3], [H, W], [H, W], int
    gain = np.float32(2.0**camera.exposure)
    rgb, depth = finish_frame(  # exposure, background, clip; depth = accumulated depth / alpha
        np.ascontiguousarray(radiance, np.float32), np.ascontiguousarray(alpha, np.float32),
        np.ascontiguousarray(depth_acc, np.float32), gain, bg)
    return RenderResult(
        rgb=rgb.astype(np.float32, copy=False),
        alpha=alpha.astype(np.float32, copy=False),
        depth=depth,
        backend=backend,
        n_input=prep.n_input,
        n_invalid=prep.n_invalid,
        n_in_frustum=int(n_in_frustum),
    )
