"""Volumetric IoU on a shared voxel grid (paper, Results: "global volumetric overlap").

Convention. Both shapes are rasterised onto the *same* axis-aligned grid of cubic voxels
(default edge 1 mm, :data:`DEFAULT_VOXEL_SIZE`), a voxel being sampled at its centre:

- a watertight triangle mesh occupies a voxel when the voxel centre is inside it, decided
  by ray parity along +x (a scan-line rasteriser; exact for closed meshes);
- a point set occupies every voxel that at least one point falls in;
- Gaussians occupy a voxel where their summed, opacity-weighted, unnormalised density
  ``D(x) = sum_j o_j exp(-1/2 (x - mu_j)^T Sigma_j^-1 (x - mu_j))`` reaches ``threshold``
  (default 0.5, i.e. inside the 1.18-sigma ellipsoid of one opaque Gaussian alone);
  each Gaussian is truncated at 3 sigma of its largest axis.

Splats and point sets mostly sit on the surface, so their occupancy is a shell; with
``fill_holes=True`` (the default) enclosed cavities are filled (6-connected background,
as ``scipy.ndimage.binary_fill_holes`` does) so that a closed shell counts as the solid it bounds.
IoU = |A and B| / |A or B| over the voxels of the grid, or over those whose centres lie
in a region.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numba
import numpy as np
from numba import prange
from scipy import ndimage
from scipy.spatial import cKDTree

from tactoflow.errors import TactoflowError
from tactoflow.metrics._checks import mask1, points3, positive
from tactoflow.metrics.regions import Region, region_mask

DEFAULT_VOXEL_SIZE = 1.0  # mm
DEFAULT_DENSITY_THRESHOLD = 0.5
_GAUSSIAN_CUTOFF_SIGMA = 3.0


@dataclass(frozen=True)
class VoxelGrid:
    """Axis-aligned grid: voxel (i, j, k) spans origin + [i, i+1) * voxel_size in x (etc.), mm."""

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    @classmethod
    def enclosing(
        cls, bounds: Sequence[np.ndarray], voxel_size: float = DEFAULT_VOXEL_SIZE, pad: int = 2
    ) -> "VoxelGrid":
        """The grid covering every [2, 3] (min, max) box in `bounds`, snapped to multiples of
        `voxel_size` and padded by `pad` voxels on each side (so filled shells close)."""
        v = positive("voxel_size", voxel_size)
        if len(bounds) == 0:
            raise TactoflowError("VoxelGrid.enclosing got no bounds; pass at least one (2, 3) min/max box")
        b = np.stack([np.asarray(x, dtype=np.float64).reshape(2, 3) for x in bounds])
        lo = (np.floor(b[:, 0].min(axis=0) / v) - pad) * v
        hi = (np.ceil(b[:, 1].max(axis=0) / v) + pad) * v
        shape = tuple(int(n) for n in np.maximum(np.round((hi - lo) / v), 1).astype(int))
        if int(np.prod(shape)) > 200_000_000:
            raise TactoflowError(
                f"voxel grid {shape} at {v} mm is too large; raise voxel_size or check the units are mm"
            )
        return cls(origin=tuple(float(x) for x in lo), voxel_size=v, shape=shape)  # type: ignore[arg-type]

    def axis_centres(self, axis: int) -> np.ndarray:  # [shape[axis]]
        return self.origin[axis] + (np.arange(self.shape[axis]) + 0.5) * self.voxel_size

    def centres(self) -> np.ndarray:
        """Voxel centres [X*Y*Z, 3] in C order (x slowest), matching ``occ.reshape(-1)``."""
        xs, ys, zs = (self.axis_centres(a) for a in range(3))
        g = np.meshgrid(xs, ys, zs, indexing="ij")
        return np.stack([c.reshape(-1) for c in g], axis=1)

    def region_mask(self, region: Optional[Region]) -> np.ndarray:
        """Bool [X, Y, Z]: voxels whose centres lie in `region` (all for None)."""
        if region is None:
            return np.ones(self.shape, dtype=bool)
        return region_mask(self.centres(), region).reshape(self.shape)


def _mesh_arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, tuple) and len(mesh) == 2:
        vertices, faces = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    else:
        raise TactoflowError(
            f"mesh is a {type(mesh).__name__}; pass a trimesh.Trimesh or a (vertices [V,3], faces [F,3]) tuple"
        )
    v = points3("mesh.vertices", vertices)
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0 or not np.issubdtype(f.dtype, np.integer):
        raise TactoflowError(f"mesh.faces has shape {f.shape} dtype {f.dtype}; expected integer (F, 3), F > 0")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise TactoflowError(f"mesh.faces index vertices outside 0..{v.shape[0] - 1}; check the mesh file")
    return v, f.astype(np.int64)


def mesh_bounds(mesh: Any) -> np.ndarray:  # [2, 3]
    v, _ = _mesh_arrays(mesh)
    return np.stack([v.min(axis=0), v.max(axis=0)])


def mesh_occupancy(mesh: Any, grid: VoxelGrid) -> np.ndarray:
    """Bool [X, Y, Z]: voxel centres inside a watertight mesh (trimesh.Trimesh or (V, F)).

    For every (y, z) column of centres a ray is cast along +x; a centre is inside when an
    odd number of triangles cross the ray before it. Ray origins are offset by ~1e-6 voxel
    so that rays never pass exactly through edges or vertices of grid-aligned CAD meshes;
    a centre lying exactly on the surface is thereby decided as if sampled ~1e-6 voxel
    towards +x, +y, +z.
    """
    vertices, faces = _mesh_arrays(mesh)
    v = grid.voxel_size
    nx, ny, nz = grid.shape
    ys = grid.axis_centres(1) + v * 0.7320508e-6
    zs = grid.axis_centres(2) + v * 0.4142136e-6
    tri = vertices[faces]  # [F, 3, 3]
    toggles = np.zeros((ny, nz, nx + 1), dtype=np.int32)
    y0, z0 = grid.origin[1], grid.origin[2]
    for t in tri:
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = t
        det = (by - ay) * (cz - az) - (cy - ay) * (bz - az)
        if det == 0.0:
            continue  # parallel to the ray: never crossed by a perturbed ray
        j0 = max(int(np.ceil((min(ay, by, cy) - y0) / v - 0.5)) - 1, 0)
        j1 = min(int(np.floor((max(ay, by, cy) - y0) / v - 0.5)) + 1, ny - 1)
        k0 = max(int(np.ceil((min(az, bz, cz) - z0) / v - 0.5)) - 1, 0)
        k1 = min(int(np.floor((max(az, bz, cz) - z0) / v - 0.5)) + 1, nz - 1)
        if j1 < j0 or k1 < k0:
            continue
        yy, zz = np.meshgrid(ys[j0 : j1 + 1], zs[k0 : k1 + 1], indexing="ij")
        # barycentric coordinates of the column (y, z) in the triangle's yz projection
        w1 = ((yy - ay) * (cz - az) - (cy - ay) * (zz - az)) / det
        w2 = ((by - ay) * (zz - az) - (yy - ay) * (bz - az)) / det
        w0 = 1.0 - w1 - w2
        hit = (w0 > 0) & (w1 > 0) & (w2 > 0)
        if not hit.any():
            continue
        x_hit = w0[hit] * ax + w1[hit] * bx + w2[hit] * cx
        i = np.clip(np.ceil((x_hit - grid.origin[0]) / v - 0.5).astype(np.int64), 0, nx)
        jj, kk = np.nonzero(hit)
        np.add.at(toggles, (jj + j0, kk + k0, i), 1)
    inside = (np.cumsum(toggles[:, :, :nx], axis=2) % 2).astype(bool)  # [Y, Z, X]
    return np.ascontiguousarray(inside.transpose(2, 0, 1))


def _indices_in_grid(name: str, points: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    idx = np.floor((points - np.asarray(grid.origin)) / grid.voxel_size).astype(np.int64)
    outside = np.any((idx < 0) | (idx >= np.asarray(grid.shape)), axis=1)
    if outside.any():
        raise TactoflowError(
            f"{outside.sum()} of {name} lie outside the voxel grid; build it with VoxelGrid.enclosing "
            "over the bounds of both shapes"
        )
    return idx


def point_occupancy(points: np.ndarray, grid: VoxelGrid, *, fill_holes: bool = True) -> np.ndarray:
    """Bool [X, Y, Z]: voxels containing at least one of `points` [N, 3] mm (cavities filled)."""
    p = points3("points", points)
    idx = _indices_in_grid("points", p, grid)
    occ = np.zeros(grid.shape, dtype=bool)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return _fill(occ) if fill_holes else occ


def quat_to_rotmat(quats: np.ndarray) -> np.ndarray:
    """[N, 4] (w, x, y, z), normalised here -> [N, 3, 3] rotation matrices."""
    q = np.asarray(quats, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _gaussian_arrays(gaussians: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        means, scales, quats, opac = gaussians.means, gaussians.scales, gaussians.quats, gaussians.opacities
    except AttributeError:
        raise TactoflowError(
            f"gaussians is a {type(gaussians).__name__}; pass a tactoflow.geometry.gaussians.Gaussians"
        ) from None
    m = points3("gaussians.means", means)
    s = np.asarray(scales, dtype=np.float64)
    q = np.asarray(quats, dtype=np.float64)
    o = np.asarray(opac, dtype=np.float64)
    n = m.shape[0]
    if s.shape != (n, 3) or q.shape != (n, 4) or o.shape != (n,):
        raise TactoflowError(
            f"Gaussian arrays disagree: means {m.shape}, scales {s.shape}, quats {q.shape}, opacities {o.shape}; "
            "expected [N,3], [N,3], [N,4], [N]"
        )
    if np.any(s <= 0) or np.any(np.linalg.norm(q, axis=1) == 0):
        raise TactoflowError("Gaussian scales must be positive (linear, not log) and quats non-zero")
    return m, s, q, o


def gaussian_density(gaussians: Any, query: np.ndarray, *, chunk: int = 4096) -> np.ndarray:
    """[M] summed density D(x) (see module docstring) of Gaussians at `query` [M, 3] mm."""
    m, s, q, o = _gaussian_arrays(gaussians)
    x = points3("query", query, allow_empty=True)
    rot = quat_to_rotmat(q)  # [N, 3, 3]
    radius = _GAUSSIAN_CUTOFF_SIGMA * s.max(axis=1)  # [N]
    tree = cKDTree(x)
    out = np.zeros(x.shape[0], dtype=np.float64)
    for start in range(0, m.shape[0], chunk):
        sl = slice(start, start + chunk)
        lists = tree.query_ball_point(m[sl], radius[sl])
        counts = np.fromiter((len(li) for li in lists), dtype=np.int64, count=len(lists))
        if counts.sum() == 0:
            continue
        gi = np.repeat(np.arange(start, start + len(lists)), counts)  # [P]
        vi = np.concatenate([np.asarray(li, dtype=np.int64) for li in lists])  # [P]
        d = x[vi] - m[gi]  # [P, 3]
        local = np.einsum("pji,pj->pi", rot[gi], d) / s[gi]  # R^T d / s   [P, 3]
        out += np.bincount(vi, weights=o[gi] * np.exp(-0.5 * np.einsum("pi,pi->p", local, local)), minlength=x.shape[0])
    return out


def _splat_density_kernel(m, rot, s, o, origin, voxel, shape, cutoff, n_bands):  # pragma: no cover - compiled
    """Each Gaussian adds o * exp(-d^2/2) to the voxel centres within `cutoff` sigma of it.

    The grid is split into `n_bands` slabs along x, run in parallel; each slab visits the
    Gaussians in index order and writes only its own voxels, so every voxel sums the same
    terms in the same order whatever the number of slabs or threads (bit-identical results).
    The Mahalanobis form d^T (R S^-2 R^T) d is evaluated as a quadratic in dz along the
    innermost axis, over the chord of the cut-off sphere only.
    """
    out = np.zeros((shape[0], shape[1], shape[2]), np.float64)
    width = (shape[0] + n_bands - 1) // n_bands
    for b in prange(n_bands):
        b0 = b * width
        b1 = min(shape[0], b0 + width)
        for n in range(m.shape[0]):
            r = cutoff * max(s[n, 0], s[n, 1], s[n, 2])
            i0 = max(b0, int(np.floor((m[n, 0] - r - origin[0]) / voxel - 0.5)))
            i1 = min(b1 - 1, int(np.ceil((m[n, 0] + r - origin[0]) / voxel - 0.5)))
            if i0 > i1:
                continue
            j0 = max(0, int(np.floor((m[n, 1] - r - origin[1]) / voxel - 0.5)))
            j1 = min(shape[1] - 1, int(np.ceil((m[n, 1] + r - origin[1]) / voxel - 0.5)))
            kmin = max(0, int(np.floor((m[n, 2] - r - origin[2]) / voxel - 0.5)))
            kmax = min(shape[2] - 1, int(np.ceil((m[n, 2] + r - origin[2]) / voxel - 0.5)))
            # A = R diag(1 / s^2) R^T (symmetric): q = d^T A d = |R^T d / s|^2
            w0, w1, w2 = 1.0 / (s[n, 0] * s[n, 0]), 1.0 / (s[n, 1] * s[n, 1]), 1.0 / (s[n, 2] * s[n, 2])
            a00 = rot[n, 0, 0] ** 2 * w0 + rot[n, 0, 1] ** 2 * w1 + rot[n, 0, 2] ** 2 * w2
            a11 = rot[n, 1, 0] ** 2 * w0 + rot[n, 1, 1] ** 2 * w1 + rot[n, 1, 2] ** 2 * w2
            a22 = rot[n, 2, 0] ** 2 * w0 + rot[n, 2, 1] ** 2 * w1 + rot[n, 2, 2] ** 2 * w2
            a01 = rot[n, 0, 0] * rot[n, 1, 0] * w0 + rot[n, 0, 1] * rot[n, 1, 1] * w1 + rot[n, 0, 2] * rot[n, 1, 2] * w2
            a02 = rot[n, 0, 0] * rot[n, 2, 0] * w0 + rot[n, 0, 1] * rot[n, 2, 1] * w1 + rot[n, 0, 2] * rot[n, 2, 2] * w2
            a12 = rot[n, 1, 0] * rot[n, 2, 0] * w0 + rot[n, 1, 1] * rot[n, 2, 1] * w1 + rot[n, 1, 2] * rot[n, 2, 2] * w2
            r2 = r * r
            for i in range(i0, i1 + 1):
                dx = origin[0] + (i + 0.5) * voxel - m[n, 0]
                for j in range(j0, j1 + 1):
                    dy = origin[1] + (j + 0.5) * voxel - m[n, 1]
                    rest = r2 - dx * dx - dy * dy
                    if rest < 0.0:
                        continue
                    h = np.sqrt(rest)  # the sphere's chord along z (a superset; the exact test stays)
                    k0 = max(kmin, int(np.floor((m[n, 2] - h - origin[2]) / voxel - 0.5)))
                    k1 = min(kmax, int(np.ceil((m[n, 2] + h - origin[2]) / voxel - 0.5)))
                    c0 = a00 * dx * dx + a11 * dy * dy + 2.0 * a01 * dx * dy
                    c1 = 2.0 * (a02 * dx + a12 * dy)
                    for k in range(k0, k1 + 1):
                        dz = origin[2] + (k + 0.5) * voxel - m[n, 2]
                        if dx * dx + dy * dy + dz * dz > r2:
                            continue
                        out[i, j, k] += o[n] * np.exp(-0.5 * (c0 + dz * (c1 + a22 * dz)))
    return out


_splat_density_compiled = None


def gaussian_density_grid(gaussians: Any, grid: VoxelGrid, *, bands: Optional[int] = None) -> np.ndarray:
    """[X, Y, Z] summed Gaussian density at every voxel centre of `grid` (numba splatting).

    Same density as :func:`gaussian_density` (its slow, obviously correct twin evaluated at
    ``grid.centres()``), computed by visiting only the voxels within the cut-off of each
    Gaussian instead of querying a k-d tree. The grid's x slabs run on numba's threads;
    ``bands`` (default: 4 per thread) changes nothing but the split.
    """
    global _splat_density_compiled
    m, s, q, o = _gaussian_arrays(gaussians)
    if _splat_density_compiled is None:
        _splat_density_compiled = numba.njit(cache=True, nogil=True, parallel=True)(_splat_density_kernel)
    if bands is None:
        bands = 4 * numba.get_num_threads()
    bands = max(1, min(int(bands), int(grid.shape[0])))
    rot = quat_to_rotmat(q)
    return _splat_density_compiled(m, rot, s, o, np.asarray(grid.origin, np.float64), float(grid.voxel_size),
                                   np.asarray(grid.shape, np.int64), float(_GAUSSIAN_CUTOFF_SIGMA), bands)


def _fill(occ: np.ndarray) -> np.ndarray:
    """`occ` with every background region that does not reach the grid's border filled.

    The same result as ``scipy.ndimage.binary_fill_holes`` (6-connected background in 3D,
    4-connected in 2D), computed by one connected-component labelling of the background
    instead of a dilation from the border repeated until it stops changing.
    """
    occ = np.asarray(occ, dtype=bool)
    if occ.size == 0:
        return occ.copy()
    labels, n = ndimage.label(~occ)  # default structure: face-connected
    if n == 0:
        return occ.copy()
    border = np.zeros(n + 1, dtype=bool)
    for axis in range(occ.ndim):
        for end in (0, -1):
            border[np.take(labels, end, axis=axis)] = True
    border[0] = False  # label 0 is the shape itself: kept
    return ~border[labels]


def gaussian_occupancy(
    gaussians: Any,
    grid: VoxelGrid,
    *,
    threshold: float = DEFAULT_DENSITY_THRESHOLD,
    fill_holes: bool = True,
) -> np.ndarray:
    """Bool [X, Y, Z]: voxel centres where the Gaussian density reaches `threshold`."""
    positive("threshold", threshold)
    occ = gaussian_density_grid(gaussians, grid) >= threshold
    return _fill(occ) if fill_holes else occ


def occupancy_iou(a: np.ndarray, b: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """|a and b| / |a or b| of two bool [X, Y, Z] grids, over the voxels where `mask` is True."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or a.dtype != np.bool_ or b.dtype != np.bool_:
        raise TactoflowError(
            f"occupancies {a.shape}/{a.dtype} and {b.shape}/{b.dtype} differ; rasterise both on one VoxelGrid"
        )
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != a.shape or mask.dtype != np.bool_:
            raise TactoflowError(f"mask {mask.shape}/{mask.dtype} must be bool of the grid shape {a.shape}")
        a, b = a & mask, b & mask
    union = int(np.count_nonzero(a | b))
    if union == 0:
        raise TactoflowError("IoU is undefined: both shapes are empty in the evaluated region; check the region")
    return float(np.count_nonzero(a & b)) / union


def _subset(name: str, shape: Any, mask: Optional[np.ndarray]) -> Any:
    if mask is None:
        return shape
    if hasattr(shape, "faces") or (isinstance(shape, tuple) and len(shape) == 2):
        raise TactoflowError(f"{name}_mask given for a mesh; masks select points or Gaussians, use region= for meshes")
    if hasattr(shape, "means"):
        m, s, q, o = _gaussian_arrays(shape)
        keep = mask1(f"{name}_mask", mask, m.shape[0])
        return _GaussianView(m[keep], s[keep], q[keep], o[keep])
    p = points3(name, shape)
    return p[mask1(f"{name}_mask", mask, p.shape[0])]


@dataclass(frozen=True)
class _GaussianView:
    means: np.ndarray
    scales: np.ndarray
    quats: np.ndarray
    opacities: np.ndarray


def _bounds_of(shape: Any) -> np.ndarray:
    if hasattr(shape, "faces") or (isinstance(shape, tuple) and len(shape) == 2):
        return mesh_bounds(shape)
    if hasattr(shape, "means"):
        m, s, _, _ = _gaussian_arrays(shape)
        r = (_GAUSSIAN_CUTOFF_SIGMA * s.max(axis=1))[:, None]
        return np.stack([(m - r).min(axis=0), (m + r).max(axis=0)])
    p = points3("points", shape)
    return np.stack([p.min(axis=0), p.max(axis=0)])


def occupancy(
    shape: Any,
    grid: VoxelGrid,
    *,
    threshold: float = DEFAULT_DENSITY_THRESHOLD,
    fill_holes: bool = True,
) -> np.ndarray:
    """Bool [X, Y, Z] of a mesh (has .faces, or (V, F)), Gaussians (has .means) or points [N, 3]."""
    if hasattr(shape, "faces") or (isinstance(shape, tuple) and len(shape) == 2):
        return mesh_occupancy(shape, grid)
    if hasattr(shape, "means"):
        return gaussian_occupancy(shape, grid, threshold=threshold, fill_holes=fill_holes)
    return point_occupancy(shape, grid, fill_holes=fill_holes)


def volumetric_iou(
    pred: Any,
    gt: Any,
    *,
    voxel_size: float = DEFAULT_VOXEL_SIZE,
    region: Optional[Region] = None,
    pred_mask: Optional[np.ndarray] = None,
    gt_mask: Optional[np.ndarray] = None,
    threshold: float = DEFAULT_DENSITY_THRESHOLD,
    fill_holes: bool = True,
) -> float:
    """Volumetric IoU of `pred` and `gt` (each a mesh, Gaussians or points [N, 3], mm).

    Both are rasterised on one :meth:`VoxelGrid.enclosing` grid of `voxel_size` mm
    (default 1 mm). With `region`, only voxels whose centres lie in it count; the region
    is taken in the frame the shapes are given in. To select by *canonical* position
    instead (the usual centre-region convention for corresponding Gaussians), pass the
    masks ``pred_mask``/``gt_mask`` = ``region_mask(canonical_points, region)``, which
    keep only those points or Gaussians (not accepted for meshes).
    """
    pred, gt = _subset("pred", pred, pred_mask), _subset("gt", gt, gt_mask)
    grid = VoxelGrid.enclosing([_bounds_of(pred), _bounds_of(gt)], voxel_size)
    a = occupancy(pred, grid, threshold=threshold, fill_holes=fill_holes)
    b = occupancy(gt, grid, threshold=threshold, fill_holes=fill_holes)
    return occupancy_iou(a, b, None if region is None else grid.region_mask(region))
