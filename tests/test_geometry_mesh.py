"""Mesh -> canonical Gaussians: every robot asset, formats, units, open meshes, bad meshes."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh

from tactoflow.errors import TactoflowError
from tactoflow.geometry.mesh import init_object, inside_mesh, inside_mesh_reference, load_mesh, mesh_to_gaussians
from tactoflow.geometry.ply import read_ply
from tactoflow.geometry.rotations import quat_to_rotmat

ROBOTS = ["pneunet_bending.stl", "soft_finger.stl"]


@pytest.mark.parametrize("name", ROBOTS)
def test_init_object_on_every_robot(assets_dir, tmp_path, name):
    summary = init_object(assets_dir / "robots" / name, tmp_path / "o.ply", count=5000)
    g = read_ply(tmp_path / "o.ply")
    mesh = trimesh.load(assets_dir / "robots" / name)
    assert g.n == 5000 and summary["watertight"] and summary["interior"] == 1500
    lo, hi = mesh.bounds
    assert np.all(g.means >= lo - 1e-3) and np.all(g.means <= hi + 1e-3)
    inner = g.means[summary["surface"]:]
    assert inside_mesh(mesh.vertices, mesh.faces, inner).all()
    # surface Gaussians are flat, their thin axis along the face normal
    assert np.all(g.scales[: summary["surface"], 2] < g.scales[: summary["surface"], 0])
    axis = quat_to_rotmat(g.quats[:200])[:, :, 2]  # [200, 3]
    _, _, tri = trimesh.proximity.closest_point_naive(mesh, g.means[:200].astype(float))
    np.testing.assert_allclose(np.abs((axis * mesh.face_normals[tri]).sum(1)), 1.0, atol=1e-3)


def test_inside_mesh_matches_reference(assets_dir):
    mesh = trimesh.load(assets_dir / "robots" / "pneunet_bending.stl")
    rng = np.random.default_rng(0)
    p = mesh.bounds[0] + rng.random((2000, 3)) * (mesh.bounds[1] - mesh.bounds[0])
    np.testing.assert_array_equal(inside_mesh(mesh.vertices, mesh.faces, p), inside_mesh_reference(mesh.vertices, mesh.faces, p))


@pytest.mark.parametrize("fmt", ["stl_ascii", "obj", "ply"])
def test_load_mesh_other_formats(tmp_path, fmt):
    box = trimesh.creation.box((10, 20, 30))
    suffix = {"stl_ascii": ".stl", "obj": ".obj", "ply": ".ply"}[fmt]
    path = tmp_path / f"box{suffix}"
    box.export(path, file_type=fmt)
    loaded = load_mesh(path)
    assert loaded.watertight
    np.testing.assert_allclose(loaded.mesh.extents, [10, 20, 30], atol=1e-5)


def test_load_mesh_detects_metres(tmp_path):
    trimesh.creation.box((0.1, 0.02, 0.02)).export(tmp_path / "m.stl")
    with pytest.warns(UserWarning, match="metres"):
        loaded = load_mesh(tmp_path / "m.stl")
    np.testing.assert_allclose(loaded.mesh.extents, [100, 20, 20], atol=1e-4)
    assert load_mesh(tmp_path / "m.stl", units="mm").scale_to_mm == 1.0


def test_open_mesh_samples_surface_only_with_a_warning(tmp_path):
    box = trimesh.creation.box((10, 10, 10))
    box.update_faces(np.arange(len(box.faces)) > 1)  # drop two triangles: a square hole ...
    tube = trimesh.creation.cylinder(radius=5, height=20, sections=32)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # ... and a tube without caps
    tube.export(tmp_path / "open.stl")
    with pytest.warns(UserWarning, match="surface only"):
        loaded = load_mesh(tmp_path / "open.stl", units="mm")
    g, summary = mesh_to_gaussians(loaded, 1000)
    assert summary["interior"] == 0 and g.n == 1000
    box.export(tmp_path / "box_hole.stl")
    with pytest.warns(UserWarning, match="holes filled"):
        assert load_mesh(tmp_path / "box_hole.stl").watertight


def test_bad_meshes_raise(tmp_path):
    (tmp_path / "empty.stl").write_bytes(b"\0" * 80 + struct.pack("<I", 0))
    with pytest.raises(TactoflowError, match="empty"):
        load_mesh(tmp_path / "empty.stl")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    with pytest.raises(TactoflowError, match="NaN"):
        load_mesh(tmp_path / "nan.obj")
    # a binary STL header announcing 10M triangles is refused before anything is read
    with open(tmp_path / "huge.stl", "wb") as f:
        f.write(b"\0" * 80 + struct.pack("<I", 10_000_000))
        f.truncate(84 + 50 * 10_000_000)
    with pytest.raises(TactoflowError, match="max_faces"):
        load_mesh(tmp_path / "huge.stl")
    with pytest.raises(TactoflowError, match="no such"):
        load_mesh(tmp_path / "missing.stl")
    with pytest.raises(TactoflowError, match="count"):
        init_object(tmp_path / "nan.obj", tmp_path / "o.ply", count="medium")
