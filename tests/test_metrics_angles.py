"""Bending and twisting angles on closed-form bent arcs and twisted bars."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.metrics import angle_error, bending_angle, centreline, long_axis, twist_angle

L = 100.0  # bar length along x, mm


def _bar(width=10.0, depth=10.0, n=20_000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.random((n, 3)) * [L, width, depth] - [0, width / 2, depth / 2]


def _bend(c, theta_deg, clamp=0.0):
    """Bend about z into an arc of `theta_deg` over the middle (1 - 2 clamp) L; ends straight."""
    th = np.radians(theta_deg)
    arc = L * (1 - 2 * clamp)
    r0 = arc / th
    x = c[:, 0] - clamp * L
    phi = np.clip(x, 0, arc) / r0
    r = r0 - c[:, 1]
    out = np.stack([r * np.sin(phi), r0 - r * np.cos(phi), c[:, 2]], axis=1)
    before, after = np.minimum(x, 0), np.maximum(x - arc, 0)
    out[:, 0] += before + after * np.cos(th)
    out[:, 1] += after * np.sin(th)
    return out


def _twist(c, theta_deg, clamp=0.0):
    """Twist about x by `theta_deg`, linearly over the middle (1 - 2 clamp) L; ends rigid."""
    u = np.clip((c[:, 0] / L - clamp) / (1 - 2 * clamp), 0, 1)
    a = np.radians(theta_deg) * u
    y = c[:, 1] * np.cos(a) - c[:, 2] * np.sin(a)
    z = c[:, 1] * np.sin(a) + c[:, 2] * np.cos(a)
    return np.stack([c[:, 0], y, z], axis=1)


@pytest.mark.parametrize("theta", [10.0, 45.0, 90.0, 150.0], ids=lambda t: f"{t:g}deg")
def test_bending_arc_reads_closed_form(theta):
    canon = _bar()
    # constant-curvature arc: the segment directions are the tangents at the segment middles
    assert bending_angle(_bend(canon, theta), canonical=canon) == pytest.approx(theta * 0.8, abs=0.5)
    assert bending_angle(_bend(canon, theta), canonical=canon, end_fraction=0.1) == pytest.approx(theta * 0.9, abs=0.5)
    # bent between straight clamped ends: the full bend
    assert bending_angle(_bend(canon, theta, clamp=0.2), canonical=canon) == pytest.approx(theta, abs=1e-3)


def test_bending_without_correspondences_on_a_slender_bar():
    canon = _bar(width=3.0, depth=3.0, n=60_000)
    bent = _bend(canon, 40.0, clamp=0.25)
    # principal-axis fallback: bins along the chord of the bent body
    assert bending_angle(bent) == pytest.approx(40.0, abs=2.0)
    assert bending_angle(canon) == pytest.approx(0.0, abs=0.5)


def test_bending_is_rigid_invariant():
    canon = _bar()
    bent = _bend(canon, 60.0)
    q, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    moved = bent @ q.T + [10.0, -20.0, 5.0]
    assert bending_angle(moved, canonical=canon) == pytest.approx(bending_angle(bent, canonical=canon), abs=1e-6)


@pytest.mark.parametrize("theta", [20.0, -45.0, 90.0, 170.0], ids=lambda t: f"{t:g}deg")
def test_twist_closed_form(theta):
    canon = _bar(width=20.0, depth=8.0)
    # uniform twist along the bar: end segments centred at f/2 and 1 - f/2 -> (1 - f) theta
    assert twist_angle(_twist(canon, theta), canonical=canon) == pytest.approx(theta * 0.8, abs=0.5)
    clamped = _twist(canon, theta, clamp=0.25)  # rigid end segments: the full twist
    assert twist_angle(clamped, canonical=canon) == pytest.approx(theta, abs=0.5)
    # bending the twisted bar by 90 degrees leaves the twist (parallel transport)
    assert twist_angle(_bend(clamped, 90.0, clamp=0.25), canonical=canon) == pytest.approx(theta, abs=1.0)
    # without correspondences the cross-section axis has no sign: folded to (-90, 90]
    folded = (theta + 90.0) % 180.0 - 90.0
    assert twist_angle(clamped) == pytest.approx(folded, abs=1.0)


def test_bending_alone_gives_no_twist_and_twist_alone_no_bend():
    canon = _bar(width=20.0, depth=8.0)
    assert twist_angle(_bend(canon, 120.0), canonical=canon) == pytest.approx(0.0, abs=0.5)
    assert bending_angle(_twist(canon, 120.0), canonical=canon) == pytest.approx(0.0, abs=0.5)


def test_centreline_of_straight_bar_and_principal_axis():
    canon = _bar()
    c, s = centreline(canon, n_bins=10)
    assert c.shape == (10, 3) and np.all(np.diff(s) > 0)
    np.testing.assert_allclose(c[:, 1:], 0.0, atol=0.3)
    np.testing.assert_allclose(np.abs(long_axis(canon)), [1, 0, 0], atol=1e-2)


@pytest.mark.parametrize(
    "pred, gt, period, expected",
    [(10.0, 4.0, 360.0, 6.0), (-179.0, 179.0, 360.0, 2.0), (89.0, -89.0, 180.0, 2.0)],
    ids=["plain", "wrap360", "wrap180"],
)
def test_angle_error_wraps(pred, gt, period, expected):
    assert angle_error(pred, gt, period=period) == pytest.approx(expected)


def test_angles_bad_input_is_user_error():
    canon = _bar(width=10.0, depth=10.0)
    with pytest.raises(TactoflowError, match="nearly circular"):
        twist_angle(_twist(canon, 30.0))
    with pytest.raises(TactoflowError, match="canonical"):
        twist_angle(canon, canonical=canon[:10])
    with pytest.raises(TactoflowError, match="end_fraction"):
        bending_angle(canon, end_fraction=0.6)
    with pytest.raises(TactoflowError, match="zero vector"):
        bending_angle(canon, axis=(0, 0, 0))
    with pytest.raises(TactoflowError, match="n_bins"):
        centreline(canon, n_bins=1)
