"""Bad scenes and cameras give a defined frame or a one-line TactoflowError, never a crash,
and every backend agrees on which."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians
from tactoflow_renderer_splat import Camera, render
from tactoflow_renderer_splat.synthetic import random_gaussians, torus_gaussians

BACKENDS = ["cpu", "reference"]
TOL = {"rtol": 1e-4, "atol": 2e-4}


def finite_frame(r, cam):
    assert r.rgb.shape == (cam.height, cam.width, 3) and r.rgb.dtype == np.float32
    assert r.alpha.shape == r.depth.shape == (cam.height, cam.width)
    for a in (r.rgb, r.alpha, r.depth):
        assert np.isfinite(a).all()
    assert r.rgb.min() >= 0.0 and r.rgb.max() <= 1.0
    assert r.alpha.min() >= 0.0 and r.alpha.max() <= 1.0


def both(g, cam, **kw):
    fast, ref = (render(g, cam, b, **kw) for b in BACKENDS)
    finite_frame(fast, cam)
    finite_frame(ref, cam)
    np.testing.assert_allclose(fast.rgb, ref.rgb, **TOL)
    np.testing.assert_allclose(fast.alpha, ref.alpha, **TOL)
    np.testing.assert_allclose(fast.depth, ref.depth, rtol=1e-4, atol=2e-2)
    assert (fast.n_invalid, fast.n_in_frustum) == (ref.n_invalid, ref.n_in_frustum)
    return fast


CAM = Camera.orbit(azimuth_deg=40, elevation_deg=25, distance=100, width=40, height=30, near=5.0)


def test_render_empty_scene_is_background():
    g = random_gaussians(0)
    r = both(g, CAM, background=(0.1, 0.2, 0.3))
    np.testing.assert_array_equal(r.alpha, 0.0)
    np.testing.assert_array_equal(r.depth, 0.0)
    np.testing.assert_allclose(r.rgb, np.broadcast_to(np.float32([0.1, 0.2, 0.3]), r.rgb.shape))
    assert (r.n_input, r.n_invalid, r.n_in_frustum) == (0, 0, 0)


def test_render_gaussians_behind_camera_are_culled():
    g = random_gaussians(500, seed=1, spread=5.0)
    behind = g.with_means(g.means + 2.0 * CAM.position)  # all on the far side of the camera
    r = both(behind, CAM)
    assert r.n_in_frustum == 0
    np.testing.assert_array_equal(r.alpha, 0.0)


def test_render_gaussians_straddling_near_plane_are_defined():
    # centres just in front of and just behind the near plane, big enough to cross it
    fwd = CAM.world_to_camera[2, :3]
    rng = np.random.default_rng(2)
    means = CAM.position + np.outer(rng.uniform(4.0, 6.0, 400), fwd) + rng.normal(scale=2.0, size=(400, 3))
    g = replace(random_gaussians(400, seed=2, scale_range=(1.0, 8.0)), means=means.astype(np.float32))
    r = both(g, CAM)
    assert 0 < r.n_in_frustum < 400
    assert r.alpha.max() > 0.5


def test_render_camera_inside_object_is_defined():
    g = torus_gaussians(3000, seed=3)
    inside = Camera.orbit(azimuth_deg=0, elevation_deg=0, distance=40.0, width=40, height=30, near=0.5)  # in the tube
    r = both(g, inside)
    assert r.alpha.mean() > 0.5


def test_render_far_plane_culls():
    g = random_gaussians(300, seed=4, spread=5.0)
    r = both(g, replace(CAM, far=50.0))  # the scene is ~100 mm away
    assert r.n_in_frustum == 0 and r.alpha.max() == 0.0


def test_render_zero_scales_draw_dilated_points():
    g = replace(random_gaussians(300, seed=5), scales=np.zeros((300, 3), np.float32))
    r = both(g, CAM)
    assert r.alpha.max() > 0.1  # the 0.3 px^2 dilation keeps them visible, as in INRIA 3DGS


def test_render_negative_scales_are_a_clear_error():
    g = random_gaussians(50, seed=6)
    bad = replace(g, scales=np.log(g.scales))  # log-scales passed by mistake
    for backend in BACKENDS:
        with pytest.raises(TactoflowError, match="scales has negative entries.*apply exp"):
            render(bad, CAM, backend)


@pytest.mark.parametrize("value", [-0.1, 1.5, 7.0], ids=["negative", "above-one", "logit"])
def test_render_opacity_outside_unit_interval_is_a_clear_error(value):
    g = random_gaussians(50, seed=7)
    op = g.opacities.copy()
    op[3] = value
    for backend in BACKENDS:
        with pytest.raises(TactoflowError, match=r"opacities span .* outside \[0, 1\]"):
            render(replace(g, opacities=op), CAM, backend)


@pytest.mark.parametrize("field", ["means", "scales", "quats", "opacities", "sh"])
def test_render_non_finite_gaussians_are_dropped_and_counted(field):
    g = random_gaussians(400, seed=8, spread=8.0, sh_degree=1)
    arr = getattr(g, field).copy()
    arr[[0, 10, 20]] = np.nan
    arr[30] = np.inf
    r = both(replace(g, **{field: arr}), CAM)
    assert r.n_input == 400 and r.n_invalid == 4
    keep = np.setdiff1d(np.arange(400), [0, 10, 20, 30])
    clean = Gaussians(g.means[keep], g.scales[keep], g.quats[keep], g.opacities[keep], g.sh[keep])
    np.testing.assert_allclose(r.rgb, render(clean, CAM).rgb, atol=1e-6)


def test_render_zero_quaternion_is_dropped_and_counted():
    g = random_gaussians(100, seed=9)
    q = g.quats.copy()
    q[5] = 0.0
    assert both(replace(g, quats=q), CAM).n_invalid == 1


def test_render_unnormalised_quaternions_are_normalised():
    g = random_gaussians(200, seed=10, spread=8.0)
    r1 = both(replace(g, quats=g.quats * 3.0), CAM)
    np.testing.assert_allclose(r1.rgb, render(g, CAM).rgb, atol=1e-5)


def test_render_huge_and_tiny_values_do_not_crash():
    g = random_gaussians(200, seed=11, spread=8.0)
    means, scales = g.means.copy(), g.scales.copy()
    means[0] = 1e30
    scales[1] = 1e30
    scales[2] = 1e-30
    means[3] = CAM.position + 1e-3  # right on the camera centre, inside near
    finite_frame(render(replace(g, means=means, scales=scales), CAM, "cpu"), CAM)


def test_render_rejects_things_that_are_not_scenes_or_cameras():
    with pytest.raises(TactoflowError, match="needs a tactoflow.geometry.gaussians.Gaussians"):
        render({"means": []}, CAM)
    with pytest.raises(TactoflowError, match="needs a Camera"):
        render(random_gaussians(5), "front")
    with pytest.raises(TactoflowError, match="three finite RGB values"):
        render(random_gaussians(5), CAM, background=(0, 0))
