"""Mesh (STL/OBJ/PLY) -> canonical Gaussians: the paper's static "geometry proxy".

The undeformed object is initialised from its fabrication STL (paper, "Zero-Shot
Deployment on Unseen Soft Robots"): Gaussians are sampled on the surface (flat, their
thin axis along the face normal) and inside the volume (isotropic), with scales from
the neighbour spacing as in the INRIA 3DGS initialisation (sqrt of the mean squared
distance to the 3 nearest neighbours).
"""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numba
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians
from tactoflow.geometry.ply import write_ply
from tactoflow.geometry.rotations import frame_from_normal, rotmat_to_quat

__all__ = [
    "LEVELS",
    "LoadedMesh",
    "init_object",
    "inside_mesh",
    "inside_mesh_reference",
    "load_mesh",
    "mesh_to_gaussians",
]

SH_C0 = 0.28209479177387814
LEVELS = {"coarse": 20_000, "high": 500_000}
MAX_FACES = 2_000_000
MAX_COUNT = 10_000_000
_UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}


@dataclass(frozen=True)
class LoadedMesh:
    """A validated triangle mesh in millimetres.

    Attributes:
        mesh: the trimesh, vertices in mm, merged and cleaned.
        watertight: True when the volume is closed (interior sampling is possible).
        repaired: True when holes were filled to make it watertight.
        scale_to_mm: factor applied to the file's coordinates.
        warnings: what was detected and done, one line each (also emitted as warnings).
    """

    mesh: trimesh.Trimesh
    watertight: bool
    repaired: bool
    scale_to_mm: float
    warnings: tuple[str, ...]


def _count_faces_cheaply(path: Path) -> int | None:
    """Face count from the file header where the format has one (binary STL, PLY), else None."""
    suffix = path.suffix.lower()
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(4096)
    if suffix == ".stl" and size >= 84:
        (n,) = struct.unpack("<I", head[80:84])
        if 84 + 50 * n == size:  # binary STL
            return int(n)
        return size // 200  # ASCII STL: ~250 bytes per facet, lower bound-ish
    if suffix == ".ply" and head.startswith(b"ply"):
        for line in head.split(b"\n"):
            parts = line.split()
            if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"face":
                return int(parts[2])
        return None
    if suffix == ".obj":
        return size // 40  # 'f a b c' lines; a rough upper estimate of the face count
    return None


def load_mesh(
    path: str | Path,
    *,
    units: Literal["auto", "mm", "cm", "m", "in"] = "auto",
    max_faces: int = MAX_FACES,
    repair: bool = True,
) -> LoadedMesh:
    """Read an STL (binary or ASCII), OBJ or PLY mesh and return it cleaned, in mm.

    ``units="auto"`` treats a mesh whose largest extent is under 2 units as metres
    (warns and scales by 1000). Open or non-manifold meshes are repaired where trimesh
    can fill the holes; otherwise ``watertight`` is False and callers sample the surface
    only. Meshes above ``max_faces`` are refused before they are loaded.
    """
    path = Path(path)
    notes: list[str] = []
    if not path.is_file():
        what = "is a folder; give a mesh file in it (.stl, .obj, .ply)" if path.is_dir() else "no such mesh file; check the path"
        raise TactoflowError(f"{path}: {what}")
    if path.suffix.lower() not in (".stl", ".obj", ".ply", ".off", ".glb", ".gltf"):
        raise TactoflowError(f"{path}: unsupported mesh format {path.suffix!r}; use STL, OBJ or PLY")
    if units not in ("auto", *_UNITS):
        raise TactoflowError(f"units={units!r} is not one of auto, {', '.join(_UNITS)}")
    estimate = _count_faces_cheaply(path)
    if estimate is not None and estimate > max_faces:
        raise TactoflowError(
            f"{path}: about {estimate:,} triangles exceeds max_faces={max_faces:,}; decimate the mesh "
            "(e.g. Blender Decimate or trimesh simplify_quadric_decimation) or raise max_faces"
        )
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise TactoflowError(f"{path}: could not be read as a mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise TactoflowError(f"{path}: the mesh is empty (no triangles); export the solid again")
    if len(mesh.faces) > max_faces:
        raise TactoflowError(
            f"{path}: {len(mesh.faces):,} triangles exceeds max_faces={max_faces:,}; decimate the mesh or raise max_faces"
        )
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise TactoflowError(f"{path}: {int(bad.sum())} vertices are NaN or infinite; fix the export")
    extent = float(np.ptp(verts, axis=0).max())
    if extent <= 0:
        raise TactoflowError(f"{path}: all vertices coincide (zero extent); the mesh is degenerate")
    if units == "auto":
        scale = 1000.0 if extent < 2.0 else 1.0
        if scale != 1.0:
            notes.append(f"{path.name}: largest extent {extent:.4g} units looks like metres; scaled by 1000 to mm "
                         "(pass units='mm' to keep it)")
    else:
        scale = _UNITS[units]
    mesh = trimesh.Trimesh(vertices=verts * scale, faces=np.asarray(mesh.faces), visual=mesh.visual, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise TactoflowError(f"{path}: every triangle is degenerate (zero area); export the solid again")
    repaired = False
    watertight = bool(mesh.is_watertight)
    if not watertight and repair:
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
        watertight = bool(mesh.is_watertight)
        repaired = watertight
        notes.append(
            f"{path.name}: mesh was open or non-manifold; "
            + ("holes filled, now watertight" if watertight else "repair failed, sampling the surface only")
        )
    elif not watertight:
        notes.append(f"{path.name}: mesh is open or non-manifold; sampling the surface only")
    if watertight and mesh.volume < 0:
        mesh.invert()
    for n in notes:
        warnings.warn(n, stacklevel=2)
    return LoadedMesh(mesh=mesh, watertight=watertight, repaired=repaired, scale_to_mm=scale, warnings=tuple(notes))


@numba.njit(cache=True)
def _parity_kernel(tri, pts, cell_start, cell_pts, x0, y0, h, nx, ny):  # pragma: no cover - jitted
    out = np.zeros(pts.shape[0], dtype=np.uint8)
    for f in range(tri.shape[0]):
        ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
        bx, by, bz = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
        cx, cy, cz = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
        det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if abs(det) < 1e-300:
            continue
        i0 = max(int((min(ax, bx, cx) - x0) / h), 0)
        i1 = min(int((max(ax, bx, cx) - x0) / h), nx - 1)
        j0 = max(int((min(ay, by, cy) - y0) / h), 0)
        j1 = min(int((max(ay, by, cy) - y0) / h), ny - 1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                c = i * ny + j
                for s in range(cell_start[c], cell_start[c + 1]):
                    p = cell_pts[s]
                    px, py, pz = pts[p, 0], pts[p, 1], pts[p, 2]
                    l1 = ((by - cy) * (px - cx) + (cx - bx) * (py - cy)) / det
                    l2 = ((cy - ay) * (px - cx) + (ax - cx) * (py - cy)) / det
                    l3 = 1.0 - l1 - l2
                    if l1 < 0 or l2 < 0 or l3 < 0:
                        continue
                    if l1 * az + l2 * bz + l3 * cz > pz:
                        out[p] ^= 1
    return out


def inside_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[P] bool: is each point inside the closed mesh (ray parity along +z), O(F + hits).

    Points are binned on an xy grid; each triangle visits only the points under its
    footprint. Exact ties (a ray through an edge) are avoided by a fixed tiny xy shift.
    """
    v = np.asarray(vertices, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64).copy()  # [P, 3]
    extent = float(np.ptp(v, axis=0).max())
    pts[:, 0] += extent * 1.234567e-7
    pts[:, 1] += extent * 7.654321e-8
    tri = v[np.asarray(faces)]  # [F, 3, 3]
    lo = v.min(axis=0)[:2]
    span = np.maximum(np.ptp(v, axis=0)[:2], 1e-9)
    cells = max(1, int(np.sqrt(max(len(faces), len(pts)) / 4)))
    h = float(max(span) / cells)
    nx, ny = int(span[0] / h) + 1, int(span[1] / h) + 1
    ij = np.floor((pts[:, :2] - lo) / h).astype(np.int64)
    keep = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
    cell = np.where(keep, ij[:, 0] * ny + ij[:, 1], nx * ny)  # outside the footprint -> dummy cell
    order = np.argsort(cell, kind="stable")
    start = np.searchsorted(cell[order], np.arange(nx * ny + 1))
    out = _parity_kernel(tri, pts, start.astype(np.int64), order.astype(np.int64), lo[0], lo[1], h, nx, ny)
    return out.astype(bool) & keep


def inside_mesh_reference(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Brute-force twin of :func:`inside_mesh`: every point against every triangle, O(P F)."""
    v = np.asarray(vertices, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64).copy()
    extent = float(np.ptp(v, axis=0).max())
    pts[:, 0] += extent * 1.234567e-7
    pts[:, 1] += extent * 7.654321e-8
    a, b, c = (v[np.asarray(faces)[:, i]] for i in range(3))  # [F, 3] each
    count = np.zeros(len(pts), dtype=np.int64)
    for f in range(len(a)):
        det = (b[f, 1] - c[f, 1]) * (a[f, 0] - c[f, 0]) + (c[f, 0] - b[f, 0]) * (a[f, 1] - c[f, 1])
        if abs(det) < 1e-300:
            continue
        l1 = ((b[f, 1] - c[f, 1]) * (pts[:, 0] - c[f, 0]) + (c[f, 0] - b[f, 0]) * (pts[:, 1] - c[f, 1])) / det
        l2 = ((c[f, 1] - a[f, 1]) * (pts[:, 0] - c[f, 0]) + (a[f, 0] - c[f, 0]) * (pts[:, 1] - c[f, 1])) / det
        l3 = 1 - l1 - l2
        hit = (l1 >= 0) & (l2 >= 0) & (l3 >= 0) & (l1 * a[f, 2] + l2 * b[f, 2] + l3 * c[f, 2] > pts[:, 2])
        count += hit
    return count % 2 == 1


def _mesh_colours(mesh: trimesh.Trimesh, face_index: np.ndarray) -> np.ndarray | None:
    """[M, 3] RGB in [0, 1] from the mesh's face/vertex colours, or None if it has none."""
    visual = mesh.visual
    if getattr(visual, "kind", None) not in ("face", "vertex"):
        if getattr(visual, "kind", None) == "texture":
            try:
                visual = visual.to_color()
            except (ValueError, AttributeError, IndexError):
                return None
        else:
            return None
    try:
        fc = np.asarray(visual.face_colors)[:, :3]
    except (ValueError, IndexError):
        return None
    if len(fc) != len(mesh.faces):
        return None
    return fc[face_index].astype(np.float32) / 255.0


def mesh_to_gaussians(
    loaded: LoadedMesh,
    count: int,
    *,
    interior_fraction: float = 0.3,
    color: tuple[float, float, float] = (0.75, 0.75, 0.72),
    opacity: float = 0.9,
    flatness: float = 0.1,
    sh_degree: int = 0,
    seed: int = 0,
) -> tuple[Gaussians, dict]:
    """Sample ``count`` Gaussians on and inside a mesh (mm); return them and a summary.

    Surface Gaussians are flat discs in the tangent plane (third axis along the face
    normal, scale ``flatness`` times the spacing); interior ones are isotropic. Scales
    are sqrt(mean squared distance to the 3 nearest samples), capped at the 99th
    percentile. Colour is the mesh's face colour when it has one, else ``color``.
    """
    mesh = loaded.mesh
    if not 1 <= count <= MAX_COUNT:
        raise TactoflowError(f"count={count} Gaussians; pass 1 to {MAX_COUNT:,}")
    if not 0.0 <= interior_fraction < 1.0:
        raise TactoflowError(f"interior_fraction={interior_fraction}; pass a value in [0, 1)")
    if not 0 <= sh_degree <= 3:
        raise TactoflowError(f"sh_degree={sh_degree}; pass 0, 1, 2 or 3")
    rng = np.random.default_rng(seed)
    n_in = int(round(count * interior_fraction)) if loaded.watertight else 0
    n_surf = count - n_in

    # surface: area-weighted face choice, uniform barycentric point
    area = mesh.area_faces
    face_index = rng.choice(len(area), size=n_surf, p=area / area.sum())  # [Ns]
    r1, r2 = rng.random(n_surf), rng.random(n_surf)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    tri = mesh.triangles[face_index]  # [Ns, 3, 3]
    surf = tri[:, 0] + r1[:, None] * (tri[:, 1] - tri[:, 0]) + r2[:, None] * (tri[:, 2] - tri[:, 0])  # [Ns, 3]
    normals = mesh.face_normals[face_index]  # [Ns, 3]

    # interior: rejection sampling in the bounding box, in batches (bounded memory)
    inner = np.zeros((0, 3))
    if n_in:
        lo, hi = mesh.bounds
        frac = max(mesh.volume / np.prod(hi - lo), 1e-3)
        got: list[np.ndarray] = []
        have, tries = 0, 0
        while have < n_in:
            batch = int(min(max((n_in - have) / frac * 1.2, 1024), 2_000_000))
            cand = lo + rng.random((batch, 3)) * (hi - lo)
            ok = cand[inside_mesh(mesh.vertices, mesh.faces, cand)]
            got.append(ok)
            have += len(ok)
            tries += 1
            if tries > 50:
                raise TactoflowError("interior sampling found almost no inside points; is the mesh inside out?")
        inner = np.concatenate(got)[:n_in]

    means = np.concatenate([surf, inner]).astype(np.float64)  # [N, 3]
    n = len(means)
    kk = min(4, n)
    if n > 1:
        dist, _ = cKDTree(means).query(means, k=kk, workers=-1)  # [N, kk], column 0 is self
        spacing = np.sqrt(np.mean(dist[:, 1:] ** 2, axis=1))
    else:
        spacing = np.full(1, float(np.ptp(mesh.vertices, axis=0).max()) / 10)
    floor = max(float(np.median(spacing)) * 0.05, 1e-4)
    spacing = np.clip(spacing, floor, max(float(np.percentile(spacing, 99)), floor))
    scales = np.repeat(spacing[:, None], 3, axis=1)  # [N, 3]
    scales[:n_surf, 2] *= flatness
    quats = np.zeros((n, 4))
    quats[:, 0] = 1.0
    quats[:n_surf] = rotmat_to_quat(frame_from_normal(normals))  # local z = face normal

    rgb = np.empty((n, 3), dtype=np.float32)
    rgb[:] = np.asarray(color, dtype=np.float32)
    mc = _mesh_colours(mesh, face_index)
    if mc is not None and n_surf:
        rgb[:n_surf] = mc
        if n_in:  # interior takes the colour of the nearest surface sample
            _, near = cKDTree(surf).query(inner, k=1, workers=-1)
            rgb[n_surf:] = mc[near]
    sh = np.zeros((n, (sh_degree + 1) ** 2, 3), dtype=np.float32)
    sh[:, 0] = (rgb - 0.5) / SH_C0
    g = Gaussians(
        means=means.astype(np.float32),
        scales=scales.astype(np.float32),
        quats=quats.astype(np.float32),
        opacities=np.full(n, opacity, dtype=np.float32),
        sh=sh,
    )
    summary = {
        "count": n,
        "surface": n_surf,
        "interior": n_in,
        "watertight": loaded.watertight,
        "repaired": loaded.repaired,
        "faces": int(len(mesh.faces)),
        "bounds_mm": mesh.bounds.tolist(),
        "extent_mm": np.ptp(mesh.vertices, axis=0).tolist(),
        "volume_mm3": float(mesh.volume) if loaded.watertight else None,
        "median_spacing_mm": float(np.median(spacing)),
        "mesh_colours": mc is not None,
    }
    return g, summary


def init_object(
    mesh_path: str | Path,
    out_path: str | Path,
    count: int | Literal["coarse", "high"] = "coarse",
    units: Literal["auto", "mm", "cm", "m", "in"] = "auto",
    *,
    interior_fraction: float = 0.3,
    color: tuple[float, float, float] = (0.75, 0.75, 0.72),
    opacity: float = 0.9,
    sh_degree: int = 0,
    max_faces: int = MAX_FACES,
    seed: int = 0,
) -> dict:
    """Mesh file -> canonical Gaussians written to ``out_path`` (INRIA PLY); returns a summary.

    ``count`` is a number of Gaussians or a level name (coarse = 20k, high = 500k).
    The summary dict (JSON-serialisable) says what was sampled and every warning raised.
    """
    if isinstance(count, str):
        if count not in LEVELS:
            raise TactoflowError(f"count={count!r}; pass a number or one of {', '.join(LEVELS)}")
        count = LEVELS[count]
    loaded = load_mesh(mesh_path, units=units, max_faces=max_faces)
    g, summary = mesh_to_gaussians(
        loaded, int(count), interior_fraction=interior_fraction, color=color,
        opacity=opacity, sh_degree=sh_degree, seed=seed,
    )
    write_ply(out_path, g)
    summary.update(
        mesh=str(mesh_path), out=str(out_path), scale_to_mm=loaded.scale_to_mm, warnings=list(loaded.warnings)
    )
    return summary
