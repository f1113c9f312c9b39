"""The CUDA backend (gsplat) against the CPU backend and the reference, pixel by pixel.

Skips without a CUDA device and gsplat; `benchmarks/gpu_check.sh` runs it on a GPU machine.
gsplat clamps alpha at 0.999 (INRIA: 0.99) and bounds splats by 3 sigma (CPU: the exact
1/255 ellipse), so scenes here keep opacity <= 0.98 and the tolerance covers faint tails.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow_renderer_splat import Camera, render
from tactoflow_renderer_splat.cuda import cuda_available
from tactoflow_renderer_splat.synthetic import random_gaussians, torus_gaussians

needs_cuda = pytest.mark.skipif(not cuda_available(), reason="needs a CUDA device and gsplat (pip install gsplat)")
TAIL = 0.02  # the largest alpha a 3-sigma cut can drop is o * exp(-4.5) < 0.012, twice for slack


def close_frames(a, b, *, mean_tol=2e-3):
    for name in ("rgb", "alpha"):
        x, y = getattr(a, name), getattr(b, name)
        assert np.abs(x - y).max() <= TAIL, f"{name}: max |diff| {np.abs(x - y).max():.4f}"
        assert np.abs(x - y).mean() <= mean_tol, f"{name}: mean |diff| {np.abs(x - y).mean():.5f}"
    both = (a.alpha > 0.5) & (b.alpha > 0.5)
    np.testing.assert_allclose(a.depth[both], b.depth[both], rtol=2e-2, err_msg="depth")
    assert a.n_in_frustum == b.n_in_frustum


def capped(g, top=0.98):
    return replace(g, opacities=np.minimum(g.opacities, top).astype(np.float32))


@needs_cuda
@pytest.mark.parametrize("seed,degree", [(0, 0), (1, 1), (2, 3)], ids=["deg0", "deg1", "deg3"])
def test_render_cuda_matches_cpu_on_random_scenes(seed, degree):
    g = capped(random_gaussians(5000, seed=seed, sh_degree=degree))
    rng = np.random.default_rng(seed)
    cam = Camera.orbit(azimuth_deg=rng.uniform(0, 360), elevation_deg=rng.uniform(-50, 50), distance=110,
                       width=160, height=100, fov_y_deg=50, exposure=0.5)
    close_frames(render(g, cam, "cuda", background=(0.1, 0.2, 0.3)), render(g, cam, "cpu", background=(0.1, 0.2, 0.3)))


@needs_cuda
def test_render_cuda_matches_reference_on_a_small_scene():
    g = capped(random_gaussians(2000, seed=5, sh_degree=3))
    cam = Camera.orbit(azimuth_deg=20, elevation_deg=10, distance=100, width=64, height=48)
    close_frames(render(g, cam, "cuda"), render(g, cam, "reference"))


@needs_cuda
def test_render_cuda_matches_cpu_on_torus_at_high_resolution():
    g = capped(torus_gaussians(200_000, seed=0))
    cam = Camera.orbit(azimuth_deg=30, elevation_deg=35, distance=150, width=1600, height=1000)
    close_frames(render(g, cam, "cuda"), render(g, cam, "cpu"))


@needs_cuda
def test_render_cuda_matches_cpu_on_donut(assets_dir):
    from tactoflow.geometry.ply import read_ply

    g = capped(read_ply(assets_dir / "splats" / "donut.ply", units="m"))
    cam = Camera.orbit(azimuth_deg=30, elevation_deg=40, distance=320, target=tuple(g.means.mean(0)), width=320, height=200)
    close_frames(render(g, cam, "cuda"), render(g, cam, "cpu"))


@pytest.mark.skipif(cuda_available(), reason="CUDA is present")
def test_render_cuda_without_device_is_a_clear_error():
    with pytest.raises(TactoflowError, match="backend='cuda'"):
        render(random_gaussians(10), Camera.orbit(width=8, height=8), "cuda")


# ------------------------------------------------------------ the wrapper, with no GPU here


def _gsplat_stand_in(calls: list):
    """A stand-in for gsplat.rasterization that checks the arguments it is given against
    gsplat's documented signature and INRIA's settings, then draws with the reference."""
    import types

    import torch

    from tactoflow_renderer_splat.api import Prepared
    from tactoflow_renderer_splat.reference import render_reference

    def rasterization(*, means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane,
                      far_plane, radius_clip, eps2d, sh_degree, packed, tile_size, backgrounds, render_mode,
                      rasterize_mode):
        calls.append(dict(eps2d=eps2d, sh_degree=sh_degree, packed=packed, tile_size=tile_size, radius_clip=radius_clip,
                          backgrounds=backgrounds, render_mode=render_mode, rasterize_mode=rasterize_mode,
                          near=near_plane, far=far_plane))
        n = means.shape[0]
        assert means.shape == (n, 3) and quats.shape == (n, 4) and scales.shape == (n, 3) and opacities.shape == (n,)
        assert colors.shape == (n, (sh_degree + 1) ** 2, 3) and viewmats.shape == (1, 4, 4) and Ks.shape == (1, 3, 3)
        assert all(t.dtype == torch.float32 for t in (means, quats, scales, opacities, colors, viewmats, Ks))
        torch.testing.assert_close(quats.norm(dim=1), torch.ones(n))
        view = viewmats[0].double().numpy()
        cam = Camera(width=width, height=height, world_to_camera=view, near=near_plane, far=far_plane,
                     fov_y_deg=float(2 * np.degrees(np.arctan(0.5 * height / Ks[0, 1, 1].item()))))
        np.testing.assert_allclose(cam.K, Ks[0].numpy(), rtol=1e-6)
        prep = Prepared(means.numpy(), scales.numpy(), quats.numpy(), opacities.numpy(), colors.numpy(), n, 0)
        rgb, alpha, depth, _ = render_reference(prep, cam)
        out = np.concatenate([rgb, depth[..., None]], axis=-1)[None]  # [1, H, W, 4] RGB + accumulated depth
        return torch.from_numpy(out), torch.from_numpy(alpha[None, ..., None]), {}

    return types.SimpleNamespace(rasterization=rasterization, __version__="stand-in")


def test_render_cuda_wrapper_maps_arguments_and_outputs_like_gsplat(monkeypatch):
    import sys

    from tactoflow_renderer_splat import cuda

    calls: list = []
    monkeypatch.setitem(sys.modules, "gsplat", _gsplat_stand_in(calls))
    monkeypatch.setattr(cuda, "DEVICE", "cpu")
    g = capped(random_gaussians(400, seed=3, sh_degree=2))
    cam = Camera.orbit(azimuth_deg=40, elevation_deg=20, distance=90, width=40, height=28, near=2.0, far=500.0,
                       exposure=0.7)
    got = render(g, cam, "cuda", background=(0.2, 0.1, 0.3))
    ref = render(g, cam, "reference", background=(0.2, 0.1, 0.3))
    np.testing.assert_allclose(got.rgb, ref.rgb, atol=1e-6)
    np.testing.assert_allclose(got.alpha, ref.alpha, atol=1e-6)
    np.testing.assert_allclose(got.depth, ref.depth, rtol=1e-5, atol=1e-4)
    assert got.n_in_frustum == ref.n_in_frustum and got.backend == "cuda"
    assert calls == [dict(eps2d=0.3, sh_degree=2, packed=True, tile_size=16, radius_clip=0.0, backgrounds=None,
                          render_mode="RGB+D", rasterize_mode="classic", near=2.0, far=500.0)]
