"""The fast CPU backend against the PyTorch reference, pixel by pixel, and the reference
against values worked out by hand. Small images keep the brute-force reference quick."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians
from tactoflow_renderer_splat import Camera, render
from tactoflow_renderer_splat.sh import C0
from tactoflow_renderer_splat.synthetic import random_gaussians, torus_gaussians

# float32 (CPU) vs float64 (reference): rounding is ~1e-6; the slack covers one splat
# flipping across the 1/255 or 1e-4 thresholds at T ~ 1e-4.
RGB_TOL = {"rtol": 1e-4, "atol": 2e-4}
DEPTH_TOL = {"rtol": 1e-4, "atol": 2e-2}  # mm


def assert_same_frame(fast, ref, *, rgb_tol=RGB_TOL, depth_tol=DEPTH_TOL):
    np.testing.assert_allclose(fast.rgb, ref.rgb, **rgb_tol, err_msg="rgb")
    np.testing.assert_allclose(fast.alpha, ref.alpha, **rgb_tol, err_msg="alpha")
    np.testing.assert_allclose(fast.depth, ref.depth, **depth_tol, err_msg="depth")
    assert fast.n_in_frustum == ref.n_in_frustum


def splats(means, *, scales=1.0, opacities=0.9, dc=(0.0, 0.0, 0.0), quats=None) -> Gaussians:
    means = np.atleast_2d(np.asarray(means, np.float32))
    n = len(means)
    sh = np.zeros((n, 1, 3), np.float32)
    sh[:, 0] = np.asarray(dc, np.float32)
    return Gaussians(
        means=means,
        scales=np.broadcast_to(np.asarray(scales, np.float32), (n, 3)).copy(),
        quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)) if quats is None else np.asarray(quats, np.float32),
        opacities=np.broadcast_to(np.asarray(opacities, np.float32), (n,)).copy(),
        sh=sh,
    )


def front_camera(width=32, height=32, **kw) -> Camera:
    """Looks down world -z from (0, 0, 100): world x -> image right, world y -> image down."""
    view = np.diag([1.0, -1.0, -1.0, 1.0])
    view[2, 3] = 100.0
    return Camera(width=width, height=height, world_to_camera=view, fov_y_deg=40.0, **kw)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_render_single_splat_centre_pixel_matches_hand_computation(backend):
    cam = front_camera(33, 33)  # odd size: the principal point (16.5, 16.5) is a pixel centre
    g = splats([0, 0, 0], scales=2.0, opacities=0.8, dc=(0.5, -0.2, 1.0))
    r = render(g, cam, backend)
    colour = np.clip(np.array([0.5, -0.2, 1.0]) * C0 + 0.5, 0, None)
    np.testing.assert_allclose(r.alpha[16, 16], 0.8, rtol=1e-5)
    np.testing.assert_allclose(r.rgb[16, 16], 0.8 * colour, rtol=1e-5)
    np.testing.assert_allclose(r.depth[16, 16], 100.0, rtol=1e-6)
    # one pixel to the right: G = exp(-0.5 dx^2 / (sigma_px^2 + 0.3)), sigma_px = f * 2 / 100
    var = (cam.fx * 2.0 / 100.0) ** 2 + 0.3
    np.testing.assert_allclose(r.alpha[16, 17], 0.8 * np.exp(-0.5 / var), rtol=1e-5)
    assert r.alpha[0, 0] == 0.0 and r.depth[0, 0] == 0.0


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_render_front_splat_occludes_the_back_one(backend):
    cam = front_camera(33, 33)
    red, blue = (0.5 / C0, -0.5 / C0, -0.5 / C0), (-0.5 / C0, -0.5 / C0, 0.5 / C0)
    # given back first: the renderer must sort by depth, not by index
    g = Gaussians(
        means=np.float32([[0, 0, -10], [0, 0, 10]]),
        scales=np.full((2, 3), 3.0, np.float32),
        quats=np.tile(np.float32([1, 0, 0, 0]), (2, 1)),
        opacities=np.float32([0.9, 0.9]),
        sh=np.float32([[blue], [red]]),
    )
    r = render(g, cam, backend)
    # front red at alpha 0.9, then blue through T = 0.1 at alpha 0.9
    np.testing.assert_allclose(r.rgb[16, 16], [0.9, 0.0, 0.09], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(r.alpha[16, 16], 0.99, rtol=1e-6)
    np.testing.assert_allclose(r.depth[16, 16], (0.9 * 90 + 0.09 * 110) / 0.99, rtol=1e-5)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_render_clamps_alpha_at_099_and_stops_below_transmittance_1e_4(backend):
    cam = front_camera(17, 17)
    one = render(splats([0, 0, 0], scales=3.0, opacities=1.0), cam, backend)
    assert one.alpha[8, 8] == pytest.approx(0.99, rel=1e-6)
    # alpha 0.95 layers leave T = 0.05, 2.5e-3, 1.25e-4; the 4th would give 6.25e-6 < 1e-4, so
    # the pixel stops with three drawn and the 4th and 5th (green, nearer the back) are absent
    g = splats([[0, 0, 8], [0, 0, 4], [0, 0, 0], [0, 0, -4], [0, 0, -8]], scales=3.0, opacities=0.95)
    g = replace(g, sh=np.float32([[[0.5 / C0, -0.5 / C0, -0.5 / C0]]] * 3 + [[[-0.5 / C0, 0.5 / C0, -0.5 / C0]]] * 2))
    r = render(g, cam, backend)
    assert r.alpha[8, 8] == pytest.approx(1 - 0.05**3, rel=1e-5)
    assert r.rgb[8, 8, 1] == 0.0
    assert r.rgb[8, 8, 0] == pytest.approx(1 - 0.05**3, rel=1e-5)


@pytest.mark.parametrize(
    "seed,n,degree,size",
    [(0, 300, 0, (48, 32)), (1, 1500, 1, (64, 40)), (2, 800, 2, (40, 56)), (3, 1000, 3, (50, 50)), (4, 3000, 3, (80, 50))],
    ids=["n300-deg0", "n1500-deg1", "n800-deg2", "n1000-deg3", "n3000-deg3"],
)
def test_render_cpu_matches_reference_on_random_scenes(seed, n, degree, size):
    g = random_gaussians(n, seed=seed, sh_degree=degree)
    rng = np.random.default_rng(100 + seed)
    cam = Camera.orbit(
        azimuth_deg=rng.uniform(0, 360), elevation_deg=rng.uniform(-60, 60), distance=rng.uniform(60, 140),
        target=rng.normal(scale=5, size=3), width=size[0], height=size[1], fov_y_deg=rng.uniform(30, 70),
    )
    fast, ref = render(g, cam, "cpu"), render(g, cam, "reference")
    assert ref.alpha.max() > 0.5  # the scene is actually on screen
    assert_same_frame(fast, ref)


def test_render_cpu_gaussian_falloff_is_exact_to_float32_over_the_whole_footprint():
    # The fast blend loop evaluates exp as a polynomial (relative error <= 2.7e-6): over every
    # pixel a lone splat reaches, alpha must match the float64 reference that closely, and be 0
    # below 1/255.
    g = splats([[0.3, -0.2, 0.0]], scales=(12.0, 6.0, 1.0), opacities=0.7,
               quats=[[np.cos(0.3), 0.0, 0.0, np.sin(0.3)]])
    cam = front_camera(width=61, height=47)
    fast, ref = render(g, cam, "cpu"), render(g, cam, "reference")
    reached = ref.alpha >= 1.0 / 255.0 * (1 + 1e-5)
    assert reached.sum() > 500  # the footprint spans several tiles
    # atol: alpha is 1 - T, and T = 1 - alpha in float32 carries up to ~6e-8 absolute rounding
    np.testing.assert_allclose(fast.alpha[reached], ref.alpha[reached], rtol=5e-6, atol=1.2e-7)
    assert np.all(fast.alpha[ref.alpha < 1.0 / 255.0 * (1 - 1e-5)] == 0.0)


def test_render_cpu_matches_reference_across_tile_edges_and_exposure():
    g = torus_gaussians(4000, seed=7, sh_degree=1)
    cam = Camera.orbit(azimuth_deg=50, elevation_deg=30, distance=130, width=45, height=37, exposure=1.0)
    fast, ref = render(g, cam, "cpu", background=(0.2, 0.3, 0.4)), render(g, cam, "reference", background=(0.2, 0.3, 0.4))
    assert_same_frame(fast, ref)
    # exposure scales radiance only; the background shows through (1 - alpha)
    plain = render(g, replace(cam, exposure=0.0), "cpu")
    expect = np.clip(2.0 * (plain.rgb) + (1 - plain.alpha)[..., None] * np.float32([0.2, 0.3, 0.4]), 0, 1)
    np.testing.assert_allclose(fast.rgb, expect, atol=1e-5)


def test_render_cpu_matches_reference_on_donut(assets_dir):
    ply = pytest.importorskip("tactoflow.geometry.ply", reason="tactoflow.geometry.ply (read_ply) not written yet")
    g = ply.read_ply(assets_dir / "splats" / "donut.ply", units="m")
    assert g.n == 45624
    cam = Camera.orbit(azimuth_deg=30, elevation_deg=40, distance=320, target=tuple(g.means.mean(0)), width=64, height=40)
    fast, ref = render(g, cam, "cpu"), render(g, cam, "reference")
    assert ref.alpha.mean() > 0.1
    assert_same_frame(fast, ref, rgb_tol={"rtol": 1e-3, "atol": 5e-4})


def test_render_unknown_backend_is_a_clear_error():
    with pytest.raises(TactoflowError, match="choose one of cpu, reference, cuda"):
        render(random_gaussians(10), Camera.orbit(width=8, height=8), "vulkan")
