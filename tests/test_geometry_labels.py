"""Least-squares cage labels: recovery, one factorisation against per-frame lsqr, regularisation."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import idw_binding
from tactoflow.geometry.cage import make_cage
from tactoflow.geometry.labels import second_difference, solve_cage_labels, solve_cage_labels_reference


@pytest.fixture(scope="module")
def setup():
    cage = make_cage([0, 0, 0], [0, 0, 1], resolution=(5, 4, 3), depth_mm=10)
    rng = np.random.default_rng(0)
    pts = cage.to_world(cage.denormalize(rng.uniform(-1, 1, size=(3000, 3))))
    return cage, idw_binding(pts, cage.nodes, k=8), rng


def test_labels_recover_cage_displacements(setup):
    cage, b, rng = setup
    dc = rng.normal(size=(4, cage.n_nodes, 3)).astype(np.float32)
    out = solve_cage_labels(b, b.propagate(dc), cage.edge_index, lam=1e-9)
    np.testing.assert_allclose(out.dc, dc, atol=2e-3)
    assert out.residual_rms.shape == (4,) and np.all(out.residual_rms < 1e-3)
    assert out.unconstrained == 0


@pytest.mark.parametrize("reg", ["laplacian", "second_difference", "ridge"])
def test_labels_match_lsqr_reference(setup, reg):
    cage, b, rng = setup
    dp = rng.normal(size=(3, b.n, 3))
    fast = solve_cage_labels(b, dp, cage.edge_index, regularization=reg, lam=1e-2, grid_shape=cage.shape).dc
    ref = solve_cage_labels_reference(b, dp, cage.edge_index, regularization=reg, lam=1e-2, grid_shape=cage.shape)
    np.testing.assert_allclose(fast, ref, rtol=1e-3, atol=1e-4)


def test_labels_nodes_without_gaussians_follow_their_neighbours():
    cage = make_cage([0, 0, 0], [0, 0, 1], resolution=(6, 3, 3), depth_mm=10)
    rng = np.random.default_rng(1)
    loc = cage.denormalize(rng.uniform(-1, 1, size=(2000, 3)))
    loc = loc[loc[:, 0] < 0]  # Gaussians only in the -x half of the cage
    b = idw_binding(cage.to_world(loc), cage.nodes, k=4)
    dp = np.tile([[[1.0, 2.0, 3.0]]], (1, b.n, 1))  # a translation
    out = solve_cage_labels(b, dp, cage.edge_index, lam=1e-4)
    assert out.unconstrained > 0
    np.testing.assert_allclose(out.dc[0], np.broadcast_to([1, 2, 3], (cage.n_nodes, 3)), atol=1e-2)
    ridge = solve_cage_labels(b, dp, cage.edge_index, regularization="ridge", lam=1e-4)
    free = np.asarray(b.matrix.sum(axis=0)).ravel() == 0
    np.testing.assert_allclose(ridge.dc[0, free], 0, atol=1e-6)


def test_second_difference_is_zero_on_affine_fields_and_twists():
    cage = make_cage([0, 0, 0], [0, 0, 1], resolution=(6, 5, 4), depth_mm=10)
    d2 = second_difference(cage.shape)
    # triples along x: 4 per line x 5 x 4 lines; along y: 3 x 6 x 4; along z: 2 x 6 x 5
    assert d2.shape == (4 * 5 * 4 + 3 * 6 * 4 + 2 * 6 * 5, cage.n_nodes)
    x, y, z = cage.nodes_local.T
    for field in (1.5 * x - 0.3 * y + 2.0 * z + 4.0, 0.02 * x * y, 0.01 * y * z + 0.2 * x):
        np.testing.assert_allclose(d2 @ field, 0, atol=1e-9)
    bend = 0.01 * x**2  # a bend costs: every x-triple gives 2 * 0.01 * dx^2
    dx = cage.spacing[0]
    np.testing.assert_allclose(np.abs(d2 @ bend).max(), 0.02 * dx**2, rtol=1e-6)
    zigzag = 2.0 * (np.indices(cage.shape)[2].ravel() % 2) - 1.0  # +-1 mm between node layers
    np.testing.assert_allclose(np.abs(d2 @ zigzag).max(), 4.0)  # the costliest unit field


def test_second_difference_keeps_the_strain_where_no_gaussian_pulls():
    """Gaussians only in the -x half of the cage moving as a bend plus a twist: the
    Laplacian fit flattens the field towards the free +x face, the second-difference fit
    continues it; both fit the data they see."""
    cage = make_cage([0, 0, 0], [0, 0, 1], resolution=(9, 5, 3), depth_mm=10)
    rng = np.random.default_rng(2)
    loc = cage.denormalize(rng.uniform(-1, 1, size=(4000, 3)))
    loc = loc[loc[:, 0] < 0]
    b = idw_binding(cage.to_world(loc), cage.nodes, k=8)

    def field(p):
        x, y = p[:, 0], p[:, 1]
        return np.stack([0 * x, -0.02 * x * p[:, 2], 0.004 * x**2 + 0.02 * x * y], axis=1)

    dp = (field(loc) @ cage.rotation.T)[None]  # the fit takes world components
    truth = field(cage.nodes_local)  # local components, as dc @ cage.rotation gives
    far = cage.nodes_local[:, 0] > cage.nodes_local[:, 0].max() - 1e-6  # the +x face, no Gaussian near
    err = {}
    for reg in ("laplacian", "second_difference"):
        out = solve_cage_labels(b, dp, cage.edge_index, regularization=reg, lam=1e-2, grid_shape=cage.shape)
        assert out.residual_rms[0] < 0.1 * np.sqrt((dp**2).sum(-1).mean())  # IDW's own limit: ~8 %
        err[reg] = np.abs(out.dc[0, far] @ cage.rotation - truth[far]).mean()
    mean_far = np.abs(truth[far]).mean()  # 2.0 mm
    assert err["laplacian"] > 0.9 * mean_far, err  # the Laplacian leaves the free face nearly at rest
    assert err["second_difference"] < 0.5 * err["laplacian"], err  # measured 0.68 against 1.96 mm


def test_labels_bad_input(setup):
    cage, b, _ = setup
    with pytest.raises(TactoflowError, match="expected"):
        solve_cage_labels(b, np.zeros((2, b.n + 1, 3)), cage.edge_index)
    with pytest.raises(TactoflowError, match="NaN"):
        solve_cage_labels(b, np.full((1, b.n, 3), np.nan), cage.edge_index)
    with pytest.raises(TactoflowError, match="edge_index"):
        solve_cage_labels(b, np.zeros((1, b.n, 3)))
    with pytest.raises(TactoflowError, match="grid_shape=cage.shape"):
        solve_cage_labels(b, np.zeros((1, b.n, 3)), regularization="second_difference")
    with pytest.raises(TactoflowError, match="use one of laplacian, second_difference, ridge"):
        solve_cage_labels(b, np.zeros((1, b.n, 3)), cage.edge_index, regularization="tikhonov")
