"""IDW/trilinear binding and propagation: fast paths against their reference twins, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import idw_binding, idw_binding_reference, propagate_reference
from tactoflow.geometry.cage import make_cage
from tactoflow.geometry.propagators import (
    BoundaryRigidPropagator,
    IDWPropagator,
    TrilinearPropagator,
    node_transforms,
    node_transforms_reference,
    trilinear_binding,
    trilinear_binding_reference,
)


@pytest.fixture
def cage():
    return make_cage([1.0, -2.0, 3.0], [0.3, -0.2, 0.9], [1, 0, 0], resolution=(6, 5, 4), depth_mm=10)


def _points(cage, n, spread=1.6, seed=0):
    rng = np.random.default_rng(seed)
    return cage.to_world(cage.denormalize(rng.uniform(-spread, spread, size=(n, 3))))


@pytest.mark.parametrize("k,eps", [(1, 1e-6), (4, 1e-3), (8, 0.5)], ids=["k1", "k4", "k8-eps"])
def test_idw_binding_matches_reference(cage, k, eps):
    p = _points(cage, 300)
    fast = idw_binding(p, cage.nodes, k=k, eps=eps).matrix.toarray()
    ref = idw_binding_reference(p, cage.nodes, k=k, eps=eps).toarray()
    np.testing.assert_allclose(fast, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(fast.sum(1), 1.0, atol=1e-5)


def test_idw_weight_is_the_paper_formula_at_a_node(cage):
    b = idw_binding(cage.nodes[[7]], cage.nodes, k=8, eps=1e-6)
    assert b.index[0, 0] == 7 and b.weight[0, 0] > 0.9999


def test_propagate_matches_sparse_product(cage):
    rng = np.random.default_rng(2)
    b = idw_binding(_points(cage, 2000), cage.nodes, k=8)
    dc = rng.normal(size=(5, cage.n_nodes, 3)).astype(np.float32)
    np.testing.assert_allclose(b.propagate(dc), propagate_reference(b.matrix, dc), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(b.propagate(dc[2]), propagate_reference(b.matrix, dc[2]), rtol=1e-5, atol=1e-5)


def test_trilinear_matches_hat_functions_and_is_exact_for_affine(cage):
    p = _points(cage, 400, spread=1.3)
    b, _ = trilinear_binding(p, cage)
    np.testing.assert_allclose(b.matrix.toarray(), trilinear_binding_reference(p, cage), atol=1e-6)
    rng = np.random.default_rng(3)
    a, t = rng.normal(size=(3, 3)) * 0.05, rng.normal(size=3)
    prop = TrilinearPropagator().bind(p, cage)
    inside = cage.contains(p)
    assert 50 < inside.sum() < len(p)
    np.testing.assert_allclose(prop.propagate(cage.nodes @ a.T + t)[inside], (p @ a.T + t)[inside], atol=1e-4)


@pytest.mark.parametrize("mode", ["rigid", "affine"])
def test_node_transforms_match_reference(cage, mode):
    rng = np.random.default_rng(4)
    dc = rng.normal(size=(2, cage.n_nodes, 3)) * 0.3
    nodes = np.array([0, 17, cage.n_nodes - 1])
    fast = node_transforms(cage, dc, nodes, mode)
    for t in range(2):
        for u, node in enumerate(nodes):
            np.testing.assert_allclose(fast[t, u], node_transforms_reference(cage, dc[t], node, mode), atol=1e-9)


@pytest.mark.parametrize("mode", ["rigid", "affine"])
def test_boundary_rigid_matches_reference(cage, mode):
    rng = np.random.default_rng(5)
    p = _points(cage, 150)
    prop = BoundaryRigidPropagator(mode).bind(p, cage)
    dc = rng.normal(size=(cage.n_nodes, 3)) * 0.2
    np.testing.assert_allclose(prop.propagate(dc), prop.propagate_reference(dc), rtol=1e-4, atol=1e-4)


def test_every_propagator_reproduces_a_translation(cage):
    p = _points(cage, 500)
    dc = np.tile([[1.5, -2.0, 0.25]], (cage.n_nodes, 1))
    for prop in (IDWPropagator(), TrilinearPropagator(), BoundaryRigidPropagator(), BoundaryRigidPropagator("affine")):
        np.testing.assert_allclose(prop.bind(p, cage).propagate(dc), np.broadcast_to(dc[0], p.shape), atol=1e-5)


def test_binding_bad_input(cage):
    p = _points(cage, 10)
    with pytest.raises(TactoflowError, match="larger than"):
        idw_binding(p, cage.nodes, k=cage.n_nodes + 1)
    with pytest.raises(TactoflowError, match="eps"):
        idw_binding(p, cage.nodes, eps=0)
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(TactoflowError, match="NaN"):
        idw_binding(bad, cage.nodes)
    with pytest.raises(TactoflowError, match="shape"):
        idw_binding(p[:, :2], cage.nodes)
    prop = IDWPropagator().bind(p, cage)
    with pytest.raises(TactoflowError, match="cage displacements"):
        prop.propagate(np.zeros((cage.n_nodes + 1, 3)))
    with pytest.raises(TactoflowError, match="bind"):
        IDWPropagator().propagate(np.zeros((cage.n_nodes, 3)))


def test_matrix_view_does_not_mutate_the_binding(cage):
    b = idw_binding(_points(cage, 50), cage.nodes, k=8)
    before = b.index.copy(), b.weight.copy()
    _ = b.matrix
    np.testing.assert_array_equal(b.index, before[0])
    np.testing.assert_array_equal(b.weight, before[1])


def test_binding_fused_base_and_out_match_the_reference():
    from tactoflow.geometry.binding import propagate_reference
    from tactoflow.geometry.cage import make_cage

    rng = np.random.default_rng(11)
    cage = make_cage([0, 0, 0], [0, 0, 1], resolution=6)
    p = cage.to_world(rng.uniform(cage.lo * 1.3, cage.hi * 1.3, size=(4000, 3)))
    b = IDWPropagator().bind(p, cage).binding
    dc = rng.normal(size=(3, cage.n_nodes, 3)).astype(np.float32)
    out = np.empty((3, len(p), 3), np.float32)
    res = b.propagate(dc, base=p.astype(np.float32), out=out)
    assert res is out
    for t in range(3):
        np.testing.assert_allclose(out[t], p + propagate_reference(b.matrix, dc[t]), rtol=1e-5, atol=1e-4)
    with pytest.raises(TactoflowError, match="out="):
        b.propagate(dc, out=np.empty((2, len(p), 3), np.float32))
