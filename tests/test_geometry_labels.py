"""Least-squares cage labels: recovery, one factorisation against per-frame lsqr, regularisation."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import idw_binding
from tactoflow.geometry.cage import make_cage
from tactoflow.geometry.labels import solve_cage_labels, solve_cage_labels_reference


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


@pytest.mark.parametrize("reg", ["laplacian", "ridge"])
def test_labels_match_lsqr_reference(setup, reg):
    cage, b, rng = setup
    dp = rng.normal(size=(3, b.n, 3))
    fast = solve_cage_labels(b, dp, cage.edge_index, regularization=reg, lam=1e-2).dc
    ref = solve_cage_labels_reference(b, dp, cage.edge_index, regularization=reg, lam=1e-2)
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


def test_labels_bad_input(setup):
    cage, b, _ = setup
    with pytest.raises(TactoflowError, match="expected"):
        solve_cage_labels(b, np.zeros((2, b.n + 1, 3)), cage.edge_index)
    with pytest.raises(TactoflowError, match="NaN"):
        solve_cage_labels(b, np.full((1, b.n, 3), np.nan), cage.edge_index)
    with pytest.raises(TactoflowError, match="edge_index"):
        solve_cage_labels(b, np.zeros((1, b.n, 3)))
