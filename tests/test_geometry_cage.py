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


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_cage_config_roundtrips_and_rebuilds_the_same_nodes(tmp_path, suffix):
    from tactoflow.geometry.cage import load_cage, save_cage

    cage = make_cage([1, 2, 3], [0, 1, 1], [1, 0, 0], footprint_mm=(30, 20), margin=1.1, depth_mm=12,
                     resolution=(5, 6, 7))
    back = load_cage(save_cage(tmp_path / f"c{suffix}", cage))
    assert back.same_nodes(cage, atol=1e-12) and back.shape == (5, 6, 7)
    assert back.footprint_mm == pytest.approx((30, 20)) and back.margin == pytest.approx(1.1)
    odd = Cage(origin=np.zeros(3), rotation=np.eye(3), shape=(3, 3, 3), lo=np.array([0, -1, -2]), hi=np.array([4, 1, 0]))
    assert "lo_mm" in odd.to_dict() and Cage.from_dict(odd.to_dict()).same_nodes(odd)


@pytest.mark.parametrize("change,needle", [
    ({"depth_mm": 0, "outward_mm": 0}, "zero or negative"),
    ({"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "rotation"),
    ({"format": "other/9"}, "format"),
    ({"colour": 1}, "unknown field 'colour'"),
    ({"resolution": [15, 15, 1]}, "resolution"),
    ({"origin_mm": [0, "x", 0]}, "not numeric"),
], ids=["zero-extent", "reflection", "format", "unknown", "one-node", "text"])
def test_cage_config_rejects_bad_fields(change, needle):
    d = {**make_cage([0, 0, 0], [0, 0, 1]).to_dict(), **change}
    with pytest.raises(TactoflowError, match=needle):
        Cage.from_dict(d)
