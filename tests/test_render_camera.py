"""The pinhole camera: orbit placement, intrinsics, and clear errors for impossible settings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow_renderer_splat import MAX_RESOLUTION, Camera


def project(cam: Camera, p) -> np.ndarray:
    """World point (mm) -> pixel coordinates (u, v) and camera z."""
    x = cam.world_to_camera[:3, :3] @ np.asarray(p, float) + cam.world_to_camera[:3, 3]
    return np.array([cam.fx * x[0] / x[2] + cam.cx, cam.fy * x[1] / x[2] + cam.cy, x[2]])


@pytest.mark.parametrize("az,el", [(0, 0), (30, 20), (135, -45), (270, 89), (10, 90), (0, -90)], ids=str)
def test_camera_orbit_looks_at_target_from_distance(az, el):
    target = (3.0, -2.0, 5.0)
    cam = Camera.orbit(azimuth_deg=az, elevation_deg=el, distance=120.0, target=target, width=64, height=40)
    assert np.linalg.norm(cam.position - target) == pytest.approx(120.0)
    u, v, z = project(cam, target)
    assert (u, v, z) == pytest.approx((32.0, 20.0, 120.0))
    rot = cam.world_to_camera[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_camera_orbit_azimuth_zero_is_on_plus_x_and_up_is_up():
    cam = Camera.orbit(azimuth_deg=0, elevation_deg=0, distance=100.0, width=64, height=40)
    np.testing.assert_allclose(cam.position, [100.0, 0.0, 0.0], atol=1e-9)
    u_up, v_up, _ = project(cam, (0, 0, 10))  # world +z appears above the centre
    assert u_up == pytest.approx(32.0) and v_up < 20.0
    u_y, _, _ = project(cam, (0, 10, 0))  # seen from +x with z up, +y is on the right
    assert u_y > 32.0
    cam90 = Camera.orbit(azimuth_deg=90, elevation_deg=0, distance=100.0)
    np.testing.assert_allclose(cam90.position, [0.0, 100.0, 0.0], atol=1e-9)


def test_camera_intrinsics_follow_fov_and_size():
    cam = Camera.orbit(distance=50.0, width=1600, height=1000, fov_y_deg=60.0)
    assert cam.fy == pytest.approx(500.0 / math.tan(math.radians(30.0)))
    assert cam.fx == cam.fy
    np.testing.assert_allclose(cam.K, [[cam.fx, 0, 800.0], [0, cam.fy, 500.0], [0, 0, 1]])
    np.testing.assert_allclose(cam.camera_to_world @ cam.world_to_camera, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("w,h", [(0, 400), (640, 0), (MAX_RESOLUTION + 1, 400), (640, 10**6), (-5, 4)], ids=str)
def test_camera_rejects_resolution_out_of_range(w, h):
    with pytest.raises(TactoflowError, match=r"outside \[1, 8192\]"):
        Camera.orbit(width=w, height=h)


def test_camera_accepts_largest_resolution():
    cam = Camera.orbit(width=MAX_RESOLUTION, height=MAX_RESOLUTION)
    assert (cam.width, cam.height) == (MAX_RESOLUTION, MAX_RESOLUTION)


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"width": 64.5}, "not an integer"),
        ({"fov_y_deg": 0.0}, "fov_y_deg"),
        ({"fov_y_deg": 180.0}, "fov_y_deg"),
        ({"near": 0.0}, "near"),
        ({"near": 10.0, "far": 5.0}, "far"),
        ({"far": float("nan")}, "far"),
        ({"exposure": float("inf")}, "exposure"),
        ({"distance": 0.0}, "distance"),
        ({"distance": float("nan")}, "finite"),
        ({"up": (0, 0, 0)}, "up"),
    ],
    ids=lambda v: str(v) if isinstance(v, str) else "-".join(f"{k}={v[k]}" for k in v),
)
def test_camera_rejects_bad_settings_with_a_clear_message(kwargs, message):
    with pytest.raises(TactoflowError, match=message):
        Camera.orbit(**kwargs)


def test_camera_rejects_a_non_rigid_pose():
    with pytest.raises(TactoflowError, match="not a rotation"):
        Camera(world_to_camera=np.diag([2.0, 1.0, 1.0, 1.0]))
