"""Closed-form oracles: a pure bend of curvature k comes out as one, a pure twist likewise,
through the taxel field computation, the sheet's clamp geometry and the rod solver."""

import numpy as np
import pytest

from tactoflow.sim.closed_form import pure_bend, pure_twist
from tactoflow.sim.rod import KirchhoffRod, RodParams, bend_and_twist_deg
from tactoflow.sim.surface import fields_from_stencil, stencil_uv


def _patch_stencil():
    st = stencil_uv(1.5)  # [H, W, 3, 3, 2]
    return np.concatenate([st, np.zeros(st.shape[:-1] + (1,))], -1).reshape(-1, 3), st.shape[:-1]


@pytest.mark.parametrize("k", [0.01, -0.02, 0.035], ids=["convex", "concave", "max"])
def test_pure_bend_curvature_is_k(k):
    x0, shape = _patch_stencil()
    x = pure_bend(x0, k)
    strain, curv, _ = fields_from_stencil(x.reshape(shape + (3,)), x0.reshape(shape + (3,)), 1.5)
    np.testing.assert_allclose(curv[..., 0, 0], k, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(curv[..., 1, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(strain, 0.0, atol=(k * 1.5) ** 2 / 3)  # an isometry, up to O((k h)^2) chord error


def test_pure_bend_points_lie_on_circle():
    s = np.linspace(-40, 40, 81)
    pts = np.column_stack([s, np.zeros_like(s), np.zeros_like(s)])
    k = 0.03
    out = pure_bend(pts, k)
    centre = np.array([0, 0, -1 / k])
    np.testing.assert_allclose(np.linalg.norm(out - centre, axis=1), 1 / k, rtol=1e-5)


def test_pure_twist_curvature_is_tau():
    x0, shape = _patch_stencil()
    tau = 0.0175
    x = pure_twist(x0, tau, axis=(1, 0, 0))
    _, curv, _ = fields_from_stencil(x.reshape(shape + (3,)), x0.reshape(shape + (3,)), 1.5)
    from tactoflow.sim.sequence import taxel_offsets

    v = taxel_offsets()[..., 1]  # helicoid: II_uv = tau / sqrt(1 + (tau v)^2)
    np.testing.assert_allclose(np.abs(curv[..., 0, 1]), tau / np.sqrt(1 + (tau * v) ** 2), rtol=2e-3)
    np.testing.assert_allclose(curv[..., 0, 0], 0.0, atol=1e-5)


def _rod(mass=0.0, g=(0.0, 0.0, 0.0)):
    frame = np.stack([np.array([0, -1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])], axis=1)
    return KirchhoffRod(RodParams(length_mm=100, stiffness=(2000, 2000, 1200), mass_kg=mass, gravity=g), np.zeros(3), frame)


def test_rod_uniform_intrinsic_curvature_is_circular_arc():
    rod = _rod()
    kh = np.zeros((80, 3))
    kh[:, 1] = 0.02
    st = rod.solve(kh)
    centre = rod.frame[:, 0] / 0.02  # bends towards d1
    np.testing.assert_allclose(np.linalg.norm(st.r - centre, axis=1), 50.0, rtol=1e-9)
    assert bend_and_twist_deg(st)[0] == pytest.approx(np.degrees(2.0), rel=1e-9)


def test_rod_uniform_intrinsic_twist_is_pure_twist():
    rod = _rod()
    kh = np.zeros((80, 3))
    kh[:, 2] = 0.015
    st = rod.solve(kh)
    bend, twist = bend_and_twist_deg(st)
    assert bend == pytest.approx(0.0, abs=1e-9)
    assert twist == pytest.approx(np.degrees(1.5), rel=1e-9)
    np.testing.assert_allclose(st.r[:, 1:], 0.0, atol=1e-9)  # the axis stays straight
