"""Cages: canonical frame, normalised coordinates, 6-neighbour graph, frames from mesh and fiducials."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tactoflow.errors import TactoflowError
from tactoflow.geometry.cage import Cage, cage_from_fiducials, cage_from_mesh, grid_edge_index, make_cage


def test_cage_default_is_15_cubed_with_normal_along_z():
    normal = np.array([0.0, 1.0, 1.0]) / np.sqrt(2)
    cage = make_cage([1, 2, 3], normal)
    assert cage.n_nodes == 3375 and cage.nodes.shape == (3375, 3)
    np.testing.assert_allclose(cage.rotation[:, 2], normal, atol=1e-12)
    np.testing.assert_allclose(cage.rotation.T @ cage.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(cage.hi - cage.lo, [36, 36, 22])
    np.testing.assert_allclose(cage.nodes_normalized.min(0), -1)
    np.testing.assert_allclose(cage.nodes_normalized.max(0), 1)
    np.testing.assert_allclose(cage.to_local(cage.nodes), cage.nodes_local, atol=1e-9)
    np.testing.assert_allclose(cage.denormalize(cage.nodes_normalized), cage.nodes_local, atol=1e-9)


def test_cage_edge_index_is_6_neighbour_and_symmetric():
    e = grid_edge_index((15, 15, 15))
    assert e.shape == (2, 2 * 3 * 14 * 15 * 15) and e.dtype == np.int64
    cage = make_cage([0, 0, 0], [0, 0, 1])
    d = np.linalg.norm(cage.nodes_local[e[0]] - cage.nodes_local[e[1]], axis=1)
    assert np.all(np.isclose(d[:, None], cage.spacing[None]).any(axis=1))  # one grid step
    pairs = set(map(tuple, e.T))
    assert all((b, a) in pairs for a, b in pairs)
    deg = np.bincount(e[0], minlength=3375)
    assert deg.min() == 3 and deg.max() == 6


@pytest.mark.parametrize(
    "kwargs",
    [dict(footprint_mm=(0, 30)), dict(depth_mm=0, outward_mm=0), dict(margin=0), dict(resolution=1)],
    ids=["zero-footprint", "zero-depth", "zero-margin", "one-node"],
)
def test_cage_rejects_zero_extent(kwargs):
    with pytest.raises(TactoflowError):
        make_cage([0, 0, 0], [0, 0, 1], **kwargs)


def test_cage_rejects_zero_normal_and_bad_rotation():
    with pytest.raises(TactoflowError, match="normal"):
        make_cage([0, 0, 0], [0, 0, 0])
    with pytest.raises(TactoflowError, match="rotation"):
        Cage(origin=np.zeros(3), rotation=np.diag([1.0, 1, -1]), shape=(3, 3, 3), lo=-np.ones(3), hi=np.ones(3))


def test_cage_from_mesh_sits_on_the_top_face_of_the_pneunet(assets_dir):
    mesh = trimesh.load(assets_dir / "robots" / "soft_finger.stl")
    top = mesh.bounds[1][2]
    cage = cage_from_mesh(mesh, [-50, 7.5, top + 5], tangent=[1, 0, 0])
    np.testing.assert_allclose(cage.origin, [-50, 7.5, top], atol=1e-6)
    np.testing.assert_allclose(cage.rotation[:, 2], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(cage.lo[2], -15.0, atol=1e-6)  # auto depth: the finger's thickness


def test_cage_from_fiducials_recovers_the_patch_pose():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    patch = np.array([[-15, -15], [15, -15], [15, 15], [-15, 15]], float)
    world = np.c_[patch, np.zeros(4)] @ q.T + [5, 6, 7]
    cage = cage_from_fiducials(world, patch)
    np.testing.assert_allclose(cage.rotation, q, atol=1e-9)
    np.testing.assert_allclose(cage.origin, [5, 6, 7], atol=1e-9)
    with pytest.raises(TactoflowError, match="collinear"):
        cage_from_fiducials(world[:3] * 0 + [[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.array([[0, 0], [1, 0], [2, 0]], float))
