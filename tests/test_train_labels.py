"""Training labels: the patch-frame convention and the shell extension through the cage.

The labels a deformer learns must be what the patch can sense and what a body under it does:
its own shape (the patch's rigid motion removed, as `tactoflow eval` compares) and, off the
sensed surface, sections that stay rigid and turn with the surface (Kirchhoff-Love)."""

import numpy as np
import pytest

from tactoflow.commands.train import shell_extension
from tactoflow.errors import TactoflowError
from tactoflow.geometry.cage import make_cage


def _cage(res=(15, 15, 15), depth=5.0, out=5.0):
    return make_cage(np.zeros(3), np.array([0, 0, 1.0]), np.array([1.0, 0, 0]), footprint_mm=(30, 30), margin=1.2,
                     depth_mm=depth, outward_mm=out, resolution=res)


def _arc(nodes, kappa):
    """Exact bending of the local frame about y with curvature kappa (1/mm), centre of curvature
    at z = 1 / kappa: a point (x, y, z) goes to its section's position on the arc."""
    x, y, z = nodes[:, 0], nodes[:, 1], nodes[:, 2]
    r = 1.0 / kappa - z  # distance from the centre of curvature
    th = kappa * x
    return np.stack([r * np.sin(th), y, 1.0 / kappa - r * np.cos(th)], 1)


def test_shell_extension_rebuilds_exact_bending_from_the_surface_layer():
    cage = _cage()
    nodes = cage.nodes_local
    kappa = 0.03
    exact = _arc(nodes, kappa) - nodes  # [C, 3]
    # keep only the surface layer right; scramble everything off it (the regulariser's guess)
    rng = np.random.default_rng(0)
    guess = exact + np.where(np.abs(nodes[:, 2:3]) > 1e-9, rng.normal(0, 1.0, exact.shape), 0.0)
    out = shell_extension(cage, guess[None].astype(np.float32))[0]
    inner = np.abs(nodes[:, 0]) < 16.0  # one-sided differences at the two end columns
    err = np.linalg.norm(out - exact, axis=1)
    assert err[inner].max() < 0.05  # mm; the surface normals come from central differences
    assert np.linalg.norm(guess - exact, axis=1)[inner].max() > 1.0


def test_shell_extension_keeps_rigid_motions_and_rest():
    from scipy.spatial.transform import Rotation

    cage = _cage()
    nodes = cage.nodes_local
    R = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
    rigid = nodes @ R.T + np.array([1.0, -2.0, 0.5]) - nodes
    out = shell_extension(cage, np.stack([rigid, np.zeros_like(rigid)]).astype(np.float32))
    assert np.abs(out[0] - rigid).max() < 1e-4
    assert np.abs(out[1]).max() == 0.0


def test_shell_extension_interpolates_the_surface_between_layers_and_needs_one():
    cage = _cage(res=(15, 15, 8))  # no node layer at z = 0
    nodes = cage.nodes_local
    exact = _arc(nodes, 0.02) - nodes
    out = shell_extension(cage, exact[None].astype(np.float32))[0]
    inner = np.abs(nodes[:, 0]) < 16.0
    assert np.linalg.norm(out - exact, axis=1)[inner].max() < 0.1  # linear between layers 0.7 mm apart
    with pytest.raises(TactoflowError, match="extension: fit"):
        from types import SimpleNamespace

        g = np.stack(np.meshgrid([0.0, 1.0], [0.0, 1.0], [1.0, 2.0], indexing="ij"), -1).reshape(-1, 3)
        above = SimpleNamespace(shape=(2, 2, 2), nodes_local=g, spacing=np.ones(3))  # a cage file off the patch
        shell_extension(above, np.zeros((1, 8, 3), np.float32))


def test_patch_frame_labels_remove_the_patch_rigid_motion():
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from tactoflow.commands.train import label_displacements

    rng = np.random.default_rng(1)
    pts = rng.uniform(-20, 20, (50, 3)).astype(np.float32)
    fid = np.array([[-15, -15, 0], [15, -15, 0], [15, 15, 0], [-15, 15, 0]], np.float32)
    R = Rotation.from_rotvec([0.3, 0.1, -0.2]).as_matrix()
    t = np.array([5.0, -3.0, 2.0])
    moved = (pts @ R.T + t).astype(np.float32)
    seq = SimpleNamespace(
        canonical_points=pts, points=np.stack([pts, moved]), fiducials=np.stack([fid, (fid @ R.T + t).astype(np.float32)]),
        patch={"fiducials": fid}, displacements=np.stack([pts, moved]) - pts[None])
    world = label_displacements(seq, "world")
    patch = label_displacements(seq, "patch")
    assert np.abs(world[1]).max() > 3.0
    assert np.abs(patch).max() < 1e-4  # a rigidly carried patch senses nothing
    with pytest.raises(TactoflowError, match="labels.frame"):
        label_displacements(seq, "camera")
