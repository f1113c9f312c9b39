"""Volumetric IoU: scan-line mesh occupancy vs a winding-number reference, closed forms, splats."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from tactoflow.errors import TactoflowError
from tactoflow.metrics import (
    BoxRegion,
    VoxelGrid,
    gaussian_density,
    mesh_occupancy,
    occupancy_iou,
    point_occupancy,
    region_mask,
    volumetric_iou,
)
from tactoflow.metrics.voxels import quat_to_rotmat


def _winding_number_reference(vertices: np.ndarray, faces: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Generalised winding number (van Oosterom & Strackee solid angles), brute force."""
    tri = vertices[faces]  # [F, 3, 3]
    out = np.zeros(x.shape[0])
    for start in range(0, x.shape[0], 512):
        a, b, c = (tri[None, :, k, :] - x[start : start + 512, None, :] for k in range(3))
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
               + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
        out[start : start + 512] = (2 * np.arctan2(det, den)).sum(axis=1) / (4 * np.pi)
    return np.abs(out) > 0.5


# CAD meshes have faces on integer coordinates, where voxel centres can lie exactly on the
# surface (winding number 1/2, ambiguous); an irrational offset keeps the reference decisive.
OFFSET = (0.1234, 0.3111, 0.0571)


def _finger(assets_dir):
    mesh = trimesh.load(assets_dir / "robots" / "soft_finger.stl")
    mesh.apply_translation(OFFSET)
    return mesh


def test_mesh_occupancy_matches_winding_number_on_real_stl(assets_dir):
    mesh = _finger(assets_dir)
    grid = VoxelGrid.enclosing([mesh.bounds], voxel_size=2.0)
    occ = mesh_occupancy(mesh, grid)
    ref = _winding_number_reference(mesh.vertices, mesh.faces, grid.centres()).reshape(grid.shape)
    assert occ.sum() > 1000
    assert np.count_nonzero(occ != ref) == 0
    fine = VoxelGrid.enclosing([mesh.bounds], voxel_size=1.0)
    assert mesh_occupancy(mesh, fine).sum() * 1.0 == pytest.approx(mesh.volume, rel=0.02)


@pytest.mark.parametrize("name", ["pneunet_bending.stl", "soft_finger.stl"], ids=["pneunet", "finger"])
def test_mesh_occupancy_volume_matches_stl_volume(assets_dir, name):
    mesh = trimesh.load(assets_dir / "robots" / name)  # grid-aligned CAD mesh, 1 mm voxels
    occ = mesh_occupancy(mesh, VoxelGrid.enclosing([mesh.bounds], voxel_size=1.0))
    assert occ.sum() == pytest.approx(mesh.volume, rel=0.02)


def test_iou_of_shifted_real_stl_matches_reference(assets_dir):
    mesh = _finger(assets_dir)
    moved = mesh.copy()
    moved.apply_translation([4.0, 1.0, 0.0])
    got = volumetric_iou(moved, mesh, voxel_size=2.0)
    grid = VoxelGrid.enclosing([mesh.bounds, moved.bounds], voxel_size=2.0)
    a = _winding_number_reference(moved.vertices, moved.faces, grid.centres())
    b = _winding_number_reference(mesh.vertices, mesh.faces, grid.centres())
    assert got == pytest.approx((a & b).sum() / (a | b).sum(), abs=1e-12)
    assert 0.3 < got < 0.95
    assert volumetric_iou(mesh, mesh, voxel_size=2.0) == 1.0


@pytest.mark.parametrize("shift, expected", [(5.0, 1 / 3), (0.0, 1.0), (10.0, 0.0)], ids=["half", "same", "touching"])
def test_box_iou_closed_form(shift, expected):
    a = trimesh.creation.box(extents=(10, 10, 10))
    b = trimesh.creation.box(extents=(10, 10, 10))
    b.apply_translation([shift, 0, 0])
    assert volumetric_iou(a, b, voxel_size=1.0) == pytest.approx(expected, abs=1e-12)


def test_box_iou_over_region_counts_only_region_voxels():
    a = trimesh.creation.box(extents=(10, 10, 10))
    b = a.copy()
    b.apply_translation([5.0, 0, 0])
    # region x in [0, 5]: both boxes fill it -> IoU 1; region x in [-5, 5]: 1/2
    assert volumetric_iou(a, b, region=BoxRegion((0, -9, -9), (5, 9, 9))) == pytest.approx(1.0)
    assert volumetric_iou(a, b, region=BoxRegion((-5, -9, -9), (5, 9, 9))) == pytest.approx(0.5)


def test_point_occupancy_of_volume_samples_approaches_mesh(assets_dir):
    mesh = _finger(assets_dir)
    rng = np.random.default_rng(0)
    box = rng.uniform(mesh.bounds[0], mesh.bounds[1], size=(200_000, 3))
    grid = VoxelGrid.enclosing([mesh.bounds], voxel_size=1.0)
    inside = mesh_occupancy(mesh, grid)
    idx = np.floor((box - np.asarray(grid.origin)) / 1.0).astype(int)
    pts = box[inside[idx[:, 0], idx[:, 1], idx[:, 2]]]
    surface = trimesh.sample.sample_surface(mesh, 200_000, seed=1)[0]
    assert occupancy_iou(point_occupancy(pts, grid), inside) > 0.97
    # a closed surface shell fills to the solid; unfilled it is only a shell
    filled = occupancy_iou(point_occupancy(surface, grid), inside)
    shell = occupancy_iou(point_occupancy(surface, grid, fill_holes=False), inside)
    assert filled > 0.8 and shell < 0.3


def _density_reference(means, scales, quats, opac, x):
    r = quat_to_rotmat(quats)
    cov = r @ np.stack([np.diag(s**2) for s in scales]) @ r.transpose(0, 2, 1)
    d = x[:, None, :] - means[None]
    md = np.einsum("pni,nij,pnj->pn", d, np.linalg.inv(cov), d)
    cut = np.linalg.norm(d, axis=-1) <= 3 * scales.max(axis=1)[None]
    return (opac[None] * np.exp(-0.5 * md) * cut).sum(axis=1)


def test_gaussian_density_matches_brute_force():
    from tactoflow.geometry.gaussians import Gaussians

    rng = np.random.default_rng(2)
    n = 40
    g = Gaussians(
        means=rng.uniform(-5, 5, (n, 3)).astype(np.float32),
        scales=rng.uniform(0.5, 2.0, (n, 3)).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        opacities=rng.uniform(0.1, 1.0, n).astype(np.float32),
        sh=np.zeros((n, 1, 3), np.float32),
    )
    x = rng.uniform(-8, 8, (3000, 3))
    ref = _density_reference(g.means.astype(float), g.scales.astype(float), g.quats.astype(float),
                             g.opacities.astype(float), x)
    np.testing.assert_allclose(gaussian_density(g, x, chunk=7), ref, rtol=1e-9, atol=1e-12)
    assert volumetric_iou(g, g) == 1.0


def test_iou_with_canonical_masks_selects_subsets():
    rng = np.random.default_rng(3)
    canon = rng.uniform(0, 24, (100_000, 3))
    pred = canon + [2.0, 0, 0]
    mask = region_mask(canon, BoxRegion((4, 4, 4), (20, 20, 20)))
    got = volumetric_iou(pred, canon, pred_mask=mask, gt_mask=mask)
    assert got == pytest.approx(14 / 18, abs=0.03)  # 16 mm cube shifted by 2 mm
    assert volumetric_iou(pred, canon) == pytest.approx(22 / 26, abs=0.03)


def test_iou_bad_input_is_user_error():
    box = trimesh.creation.box(extents=(10, 10, 10))
    with pytest.raises(TactoflowError, match="mask"):
        volumetric_iou(box, box, pred_mask=np.ones(8, bool))
    with pytest.raises(TactoflowError, match=r"\(N, 3\)"):
        volumetric_iou(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(TactoflowError, match="undefined"):
        occupancy_iou(np.zeros((2, 2, 2), bool), np.zeros((2, 2, 2), bool))
    with pytest.raises(TactoflowError, match="outside the voxel grid"):
        point_occupancy(np.full((1, 3), 100.0), VoxelGrid((0, 0, 0), 1.0, (4, 4, 4)))
    with pytest.raises(TactoflowError, match="voxel_size"):
        volumetric_iou(box, box, voxel_size=0)


def _random_gaussians(*, seed: int, n: int, extent: float, scales: tuple[float, float]):
    """n Gaussians with centres uniform in [0, extent]^3 mm, random orientations, opacities 0.1-1."""
    from tactoflow.geometry.gaussians import Gaussians

    rng = np.random.default_rng(seed)
    q = rng.standard_normal((n, 4))
    return Gaussians(means=rng.uniform(0, extent, (n, 3)).astype(np.float32),
                     scales=rng.uniform(*scales, (n, 3)).astype(np.float32),
                     quats=(q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32),
                     opacities=rng.uniform(0.1, 1, n).astype(np.float32), sh=np.zeros((n, 1, 3), np.float32))


def test_gaussian_density_grid_matches_kdtree_reference():
    """The numba splatting kernel equals the k-d tree density at every voxel centre."""
    from tactoflow.metrics.voxels import VoxelGrid, gaussian_density, gaussian_density_grid

    g = _random_gaussians(seed=3, n=300, extent=10, scales=(0.2, 1.5))
    grid = VoxelGrid.enclosing([np.array([[-3.0, -3, -3], [13, 13, 13]])], 0.7)
    fast = gaussian_density_grid(g, grid)
    ref = gaussian_density(g, grid.centres()).reshape(grid.shape)
    np.testing.assert_allclose(fast, ref, rtol=1e-4, atol=1e-7)
    assert fast.max() > 0.5


def test_gaussian_density_grid_is_the_same_for_any_slab_split():
    """The x slabs run in parallel, each summing its voxels' terms in Gaussian order: the
    density does not depend on the split, bit for bit, and matches the k-d tree reference."""
    from tactoflow.metrics.voxels import VoxelGrid, gaussian_density, gaussian_density_grid

    g = _random_gaussians(seed=7, n=400, extent=20, scales=(0.1, 2.5))
    grid = VoxelGrid.enclosing([np.array([[-8.0, -8, -8], [28, 28, 28]])], 0.9)
    one = gaussian_density_grid(g, grid, bands=1)
    for bands in (2, 3, 7, grid.shape[0], 10 * grid.shape[0]):
        assert np.array_equal(gaussian_density_grid(g, grid, bands=bands), one), bands
    ref = gaussian_density(g, grid.centres()).reshape(grid.shape)
    np.testing.assert_allclose(one, ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("shape", [(1, 1, 1), (5, 1, 7), (30, 24, 18), (12, 12)])
def test_fill_holes_equals_scipy_binary_fill_holes(shape):
    """The labelling fill gives scipy's binary_fill_holes on shells, nested cavities, random noise
    and cavities that touch the border (which stay open)."""
    from scipy import ndimage

    from tactoflow.metrics.voxels import _fill

    rng = np.random.default_rng(11)
    cases = [np.zeros(shape, bool), np.ones(shape, bool)]
    for p in (0.3, 0.55, 0.7):
        cases.append(rng.random(shape) < p)
    if len(shape) == 3 and min(shape) >= 18:
        g = np.indices(shape).astype(float)
        r = np.sqrt(((g - np.array(shape)[:, None, None, None] / 2) ** 2).sum(0))
        cases.append((r > 5) & (r < 7))  # a shell: its inside is a hole
        cases.append(((r > 2) & (r < 3)) | ((r > 5) & (r < 7)))  # nested shells
        open_shell = (r > 5) & (r < 7)
        open_shell[: shape[0] // 2, shape[1] // 2, shape[2] // 2] = False  # a channel to the border
        cases.append(open_shell)
    for occ in cases:
        assert np.array_equal(_fill(occ), ndimage.binary_fill_holes(occ))
    if len(shape) == 3 and min(shape) >= 18:
        shell, open_shell = cases[-3], cases[-1]
        assert _fill(shell).sum() > shell.sum()  # the closed shell's inside is filled
        assert np.array_equal(_fill(open_shell), open_shell)  # the open one's is not
