"""Structure-aware propagation beats IDW outside the sensed region on closed-form bend and twist."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.geometry.cage import make_cage
from tactoflow.geometry.propagators import PROPAGATORS, BoundaryRigidPropagator, IDWPropagator

# a 120 x 16 x 16 mm beam, top face z = 0, neutral axis z = -8; the patch sits at its centre
ZN = -8.0


def bend(p, kappa=1 / 60):
    """Pure bend about y with curvature kappa (1/mm): plane sections stay plane and rotate."""
    r0, th, zc = 1 / kappa, kappa * p[:, 0], p[:, 2] - ZN
    return np.stack([(r0 - zc) * np.sin(th), p[:, 1], ZN + r0 - (r0 - zc) * np.cos(th)], 1)


def twist(p, tau=np.deg2rad(1.0)):
    """Pure twist about the beam axis, tau rad/mm: each section rotates by tau * x."""
    a, y, z = tau * p[:, 0], p[:, 1], p[:, 2] - ZN
    return np.stack([p[:, 0], np.cos(a) * y - np.sin(a) * z, ZN + np.sin(a) * y + np.cos(a) * z], 1)


@pytest.fixture(scope="module")
def beam():
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(-60, 60, 8000), rng.uniform(-8, 8, 8000), rng.uniform(-16, 0, 8000)], 1)


@pytest.mark.parametrize("field", [bend, twist], ids=["bend", "twist"])
@pytest.mark.parametrize("depth", [16.0, 8.0], ids=["full-depth", "shallow"])
@pytest.mark.parametrize("mode", ["rigid", "affine"])
def test_boundary_rigid_beats_idw_outside_the_cage(beam, field, depth, mode):
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0], depth_mm=depth)
    outside = ~cage.contains(beam)
    assert outside.sum() > 1000
    dc = field(cage.nodes) - cage.nodes
    truth = field(beam) - beam
    err = {}
    for name, prop in (("idw", IDWPropagator()), ("structure", BoundaryRigidPropagator(mode))):
        e = np.linalg.norm(prop.bind(beam, cage).propagate(dc) - truth, axis=1)
        err[name] = (e[outside].mean(), e[~outside].mean())
    assert err["structure"][0] < 0.6 * err["idw"][0], err
    assert err["structure"][1] <= err["idw"][1] + 1e-6, err  # inside: trilinear, never worse here


def test_rigid_end_follows_a_rigid_rotation_of_the_whole_cage(beam):
    """A rigid rotation of the cage moves every point exactly with boundary_rigid; IDW cannot."""
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0], depth_mm=16)
    a = np.deg2rad(20)
    r = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    dc = cage.nodes @ r.T - cage.nodes
    truth = beam @ r.T - beam
    dp = BoundaryRigidPropagator().bind(beam, cage).propagate(dc)
    np.testing.assert_allclose(dp, truth, atol=1e-3)
    assert np.abs(IDWPropagator().bind(beam, cage).propagate(dc) - truth).max() > 5


def test_propagator_registry_names():
    assert sorted(PROPAGATORS) == ["boundary_rigid", "continuation", "idw", "trilinear"]
