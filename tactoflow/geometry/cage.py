"""Regular-grid cages in a canonical frame aligned with the patch's surface normal.

Paper, "Cage Representation and Gaussian Binding": each sensor region is enclosed by a
regular-grid cage (15 x 15 x 15, C = 3375) in a normalised canonical coordinate frame
aligned with the local surface normal. The canonical frame has x, y in the tangent plane
(x along the patch's first axis) and z along the outward normal; the cage spans the
patch footprint times a margin in x and y, and from ``depth`` below the surface to
``outward`` above it in z. Normalised coordinates map the cage box to [-1, 1]^3 so a
model trained on one object transfers to another.

A cage is saved as a small JSON (or YAML) "cage config" (:meth:`Cage.to_dict`,
:func:`save_cage`, :func:`load_cage`) so the simulation, the deformer, the labels verb
and the propagator stages rebuild exactly the same nodes; the format is in
``docs/geometry.md``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from tactoflow.errors import TactoflowError
from tactoflow.geometry.rotations import frame_from_normal, kabsch

__all__ = [
    "CAGE_FORMAT",
    "Cage",
    "cage_from_fiducials",
    "cage_from_mesh",
    "grid_edge_index",
    "load_cage",
    "make_cage",
    "save_cage",
    "surface_point",
]

#: the ``format`` tag of a cage config file; bump the suffix on an incompatible change.
CAGE_FORMAT = "tactoflow.cage/1"


def grid_edge_index(shape: tuple[int, int, int]) -> np.ndarray:
    """[2, E] int64 6-neighbour edges of an (nx, ny, nz) grid, both directions (PyG style).

    Node (i, j, k) has index ``(i * ny + j) * nz + k``.
    """
    idx = np.arange(int(np.prod(shape))).reshape(shape)
    src, dst = [], []
    for axis in range(3):
        a = np.take(idx, np.arange(shape[axis] - 1), axis=axis).ravel()
        b = np.take(idx, np.arange(1, shape[axis]), axis=axis).ravel()
        src += [a, b]
        dst += [b, a]
    return np.stack([np.concatenate(src), np.concatenate(dst)]).astype(np.int64)


@dataclass(frozen=True, eq=False)
class Cage:
    """A regular grid of C = nx * ny * nz nodes in a canonical frame (mm).

    Attributes:
        origin: [3] world position of the canonical origin (the patch centre on the surface).
        rotation: [3, 3] columns are the canonical x, y, z (= outward normal) axes in world.
        shape: (nx, ny, nz) nodes per axis.
        lo, hi: [3] canonical box corners (mm); nodes are evenly spaced between them.
        margin: the factor the patch footprint was enlarged by (x, y extent = footprint * margin).
        source: provenance written into the cage config (mesh, point, fiducials); not used in maths.
    """

    origin: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]
    shape: tuple[int, int, int]
    lo: np.ndarray  # [3]
    hi: np.ndarray  # [3]
    margin: float = 1.0
    source: dict = field(default_factory=dict, compare=False)
    _edges: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("origin", "rotation", "lo", "hi"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        if self.origin.shape != (3,) or self.lo.shape != (3,) or self.hi.shape != (3,):
            raise TactoflowError("cage origin, lo and hi must be 3-vectors (mm)")
        if not (np.isfinite(self.margin) and self.margin > 0):
            raise TactoflowError(f"cage margin={self.margin}; pass a positive factor (e.g. 1.2)")
        if len(self.shape) != 3 or min(self.shape) < 2:
            raise TactoflowError(f"cage shape {self.shape}: need at least 2 nodes along each of 3 axes")
        ext = np.asarray(self.hi, float) - np.asarray(self.lo, float)
        if not np.all(np.isfinite(ext)) or np.any(ext <= 0):
            raise TactoflowError(
                f"cage extent {ext.tolist()} mm has a zero or negative side; give a positive footprint and depth"
            )
        r = np.asarray(self.rotation, float)
        if r.shape != (3, 3) or not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise TactoflowError("cage rotation must be a proper 3x3 rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "_edges", grid_edge_index(tuple(int(s) for s in self.shape)))

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacing(self) -> np.ndarray:
        """[3] node spacing along canonical x, y, z (mm)."""
        return (self.hi - self.lo) / (np.asarray(self.shape) - 1)

    @property
    def nodes_local(self) -> np.ndarray:
        """[C, 3] node positions in the canonical frame (mm)."""
        axes = [np.linspace(self.lo[a], self.hi[a], self.shape[a]) for a in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)  # [nx, ny, nz, 3]
        return g.reshape(-1, 3)

    @property
    def nodes(self) -> np.ndarray:
        """[C, 3] node positions in world (mm)."""
        return self.to_world(self.nodes_local)

    @property
    def nodes_normalized(self) -> np.ndarray:
        """[C, 3] node positions in normalised coordinates, [-1, 1]^3."""
        return self.normalize(self.nodes_local)

    @property
    def edge_index(self) -> np.ndarray:
        """[2, E] int64 6-neighbour graph, both directions (E = 2 * 3 * 14 * 15 * 15 for 15^3)."""
        return self._edges

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """[N, 3] world mm -> [N, 3] canonical mm."""
        return (np.asarray(points, float) - self.origin) @ self.rotation

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """[N, 3] canonical mm -> [N, 3] world mm."""
        return np.asarray(local, float) @ self.rotation.T + self.origin

    def vectors_to_local(self, v: np.ndarray) -> np.ndarray:
        """[..., 3] world displacement vectors -> canonical (rotation only)."""
        return np.asarray(v) @ self.rotation

    def vectors_to_world(self, v: np.ndarray) -> np.ndarray:
        """[..., 3] canonical displacement vectors -> world (rotation only)."""
        return np.asarray(v) @ self.rotation.T

    def normalize(self, local: np.ndarray) -> np.ndarray:
        """[N, 3] canonical mm -> [N, 3] normalised ([-1, 1] on the cage box)."""
        c, h = (self.hi + self.lo) / 2, (self.hi - self.lo) / 2
        return (np.asarray(local, float) - c) / h

    def denormalize(self, normalized: np.ndarray) -> np.ndarray:
        """[N, 3] normalised -> [N, 3] canonical mm."""
        c, h = (self.hi + self.lo) / 2, (self.hi - self.lo) / 2
        return np.asarray(normalized, float) * h + c

    def contains(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """[N] bool: world points inside the cage box."""
        loc = self.to_local(points)
        return np.all((loc >= self.lo - tol) & (loc <= self.hi + tol), axis=1)

    @property
    def footprint_mm(self) -> tuple[float, float]:
        """The patch footprint (x, y) in mm: the cage's x, y extent divided by the margin."""
        ext = (self.hi - self.lo)[:2] / self.margin
        return float(ext[0]), float(ext[1])

    def to_dict(self) -> dict[str, Any]:
        """The cage config (JSON-serialisable): pose, footprint, margin, depth, outward, resolution.

        A cage centred in x, y (every cage :func:`make_cage` builds) is written in the
        footprint form; any other box as explicit ``lo_mm``/``hi_mm``. :meth:`from_dict`
        reads both and rebuilds identical nodes.
        """
        d: dict[str, Any] = {
            "format": CAGE_FORMAT,
            "units": "mm",
            "origin_mm": [float(v) for v in self.origin],
            "rotation": [[float(v) for v in row] for row in self.rotation],
            "resolution": [int(s) for s in self.shape],
        }
        if np.allclose(self.lo[:2], -self.hi[:2], atol=1e-9) and self.lo[2] <= 0 <= self.hi[2]:
            d.update(footprint_mm=list(self.footprint_mm), margin=float(self.margin),
                     depth_mm=float(-self.lo[2]), outward_mm=float(self.hi[2]))
        else:
            d.update(lo_mm=[float(v) for v in self.lo], hi_mm=[float(v) for v in self.hi], margin=float(self.margin))
        if self.source:
            d["source"] = self.source
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], *, where: str = "cage config") -> "Cage":
        """Rebuild a cage from :meth:`to_dict` output; errors name the field and the fix."""
        if not isinstance(d, dict):
            raise TactoflowError(f"{where}: expected a mapping with origin_mm, rotation, resolution, ...; got {type(d).__name__}")
        fmt = d.get("format", CAGE_FORMAT)
        if fmt != CAGE_FORMAT:
            raise TactoflowError(f"{where}: format {fmt!r} is not {CAGE_FORMAT!r}; re-create it with `tactoflow cage`")
        if d.get("units", "mm") != "mm":
            raise TactoflowError(f"{where}: units {d.get('units')!r}; cage configs are in millimetres ('mm')")
        known = {"format", "units", "origin_mm", "rotation", "resolution", "footprint_mm", "margin", "depth_mm",
                 "outward_mm", "lo_mm", "hi_mm", "source"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise TactoflowError(f"{where}: unknown field {unknown[0]!r}; valid fields: {', '.join(sorted(known))}")
        for key in ("origin_mm", "rotation", "resolution"):
            if key not in d:
                raise TactoflowError(f"{where}: missing field {key!r}; re-create it with `tactoflow cage`")

        def arr(key: str, shape: tuple[int, ...]) -> np.ndarray:
            try:
                a = np.asarray(d[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise TactoflowError(f"{where}: field {key!r} = {d[key]!r} is not numeric") from None
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise TactoflowError(f"{where}: field {key!r} must be finite numbers of shape {shape}, got {a.shape}")
            return a

        margin = float(d.get("margin", 1.0))
        has_box, has_fp = "lo_mm" in d or "hi_mm" in d, "footprint_mm" in d or "depth_mm" in d
        if has_box and has_fp:
            raise TactoflowError(f"{where}: give either footprint_mm/depth_mm/outward_mm or lo_mm/hi_mm, not both")
        if has_box:
            lo, hi = arr("lo_mm", (3,)), arr("hi_mm", (3,))
        else:
            for key in ("footprint_mm", "depth_mm"):
                if key not in d:
                    raise TactoflowError(f"{where}: missing field {key!r}; re-create it with `tactoflow cage`")
            fp = arr("footprint_mm", (2,))
            depth, outward = float(d["depth_mm"]), float(d.get("outward_mm", 0.0))
            if np.any(fp <= 0) or margin <= 0 or depth + outward <= 0:
                raise TactoflowError(
                    f"{where}: cage extent footprint_mm={fp.tolist()} margin={margin} depth_mm={depth} "
                    f"outward_mm={outward} is zero or negative; pass positive sizes")
            lo = np.array([-fp[0] * margin / 2, -fp[1] * margin / 2, -depth])
            hi = np.array([fp[0] * margin / 2, fp[1] * margin / 2, outward])
        rot = arr("rotation", (3, 3))
        return cls(origin=arr("origin_mm", (3,)), rotation=rot, shape=_as_shape(d["resolution"]), lo=lo, hi=hi,
                   margin=margin, source=dict(d.get("source", {})))

    def same_nodes(self, other: "Cage", atol: float = 1e-6) -> bool:
        """True when both cages have the same grid and world node positions (within ``atol`` mm)."""
        return tuple(self.shape) == tuple(other.shape) and bool(np.allclose(self.nodes, other.nodes, atol=atol))


def save_cage(path: str | Path, cage: Cage) -> Path:
    """Write the cage config as JSON (``.json``) or YAML (``.yaml``/``.yml``)."""
    path = Path(path)
    d = cage.to_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        path.write_text(yaml.safe_dump(d, sort_keys=False))
    elif path.suffix.lower() == ".json":
        path.write_text(json.dumps(d, indent=2) + "\n")
    else:
        raise TactoflowError(f"{path}: cage config must end in .json, .yaml or .yml")
    return path


def load_cage(path: str | Path) -> Cage:
    """Read a cage config written by :func:`save_cage` (or by hand, see docs/geometry.md)."""
    path = Path(path)
    if not path.is_file():
        what = "a folder, not a cage config" if path.is_dir() else "no such cage config"
        raise TactoflowError(f"{path}: {what}; create one with `tactoflow cage MESH --point X,Y,Z --out {path.name}`")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise TactoflowError(f"{path}: not a text file, so not a cage config (JSON/YAML); "
                             "create one with `tactoflow cage MESH --point X,Y,Z --out CAGE.json`") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            d = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise TactoflowError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    else:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise TactoflowError(f"{path}: not valid JSON ({e}); re-create it with `tactoflow cage`") from None
    return Cage.from_dict(d, where=str(path))


def _as_shape(resolution: int | tuple[int, int, int]) -> tuple[int, int, int]:
    shape = (resolution,) * 3 if np.isscalar(resolution) else tuple(resolution)
    if len(shape) != 3 or any(int(s) != s or s < 2 for s in shape):
        raise TactoflowError(f"cage resolution {resolution!r}: pass an int >= 2 or three of them")
    return tuple(int(s) for s in shape)


def make_cage(
    origin: np.ndarray,
    normal: np.ndarray,
    tangent: np.ndarray | None = None,
    *,
    footprint_mm: tuple[float, float] = (30.0, 30.0),
    margin: float = 1.2,
    depth_mm: float = 20.0,
    outward_mm: float = 2.0,
    resolution: int | tuple[int, int, int] = 15,
) -> Cage:
    """A cage centred on ``origin`` (a surface point, mm) with z along the outward ``normal``.

    x follows ``tangent`` projected into the tangent plane (default: the world axis least
    aligned with the normal). Extent: footprint * margin in x, y; [-depth, +outward] in z.
    """
    origin = np.asarray(origin, float).reshape(-1)
    normal = np.asarray(normal, float).reshape(-1)
    if origin.shape != (3,) or normal.shape != (3,) or not np.all(np.isfinite(origin)) or not np.all(np.isfinite(normal)):
        raise TactoflowError("cage origin and normal must be finite 3-vectors")
    if np.linalg.norm(normal) < 1e-12:
        raise TactoflowError("cage normal has zero length; pass the outward surface normal")
    if margin <= 0 or min(footprint_mm) <= 0 or depth_mm + outward_mm <= 0:
        raise TactoflowError(
            f"cage extent footprint={footprint_mm} margin={margin} depth={depth_mm} outward={outward_mm} "
            "is zero or negative; pass positive sizes"
        )
    rot = frame_from_normal(normal[None], None if tangent is None else np.asarray(tangent, float))[0]
    half = np.array([footprint_mm[0] * margin / 2, footprint_mm[1] * margin / 2])
    lo = np.array([-half[0], -half[1], -float(depth_mm)])
    hi = np.array([half[0], half[1], float(outward_mm)])
    return Cage(origin=origin, rotation=rot, shape=_as_shape(resolution), lo=lo, hi=hi, margin=float(margin))


def surface_point(mesh: trimesh.Trimesh, point: np.ndarray, *, normal_radius_mm: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on ``mesh`` to ``point`` [3] and its outward normal (area-averaged within a radius)."""
    point = np.asarray(point, float).reshape(1, 3)
    tri = mesh.triangles  # [F, 3, 3]
    centroids = tri.mean(axis=1)
    k = min(64, len(tri))
    _, cand = cKDTree(centroids).query(point, k=k)
    cand = np.atleast_1d(cand.ravel())
    cp = trimesh.triangles.closest_point(tri[cand], np.repeat(point, len(cand), axis=0))  # [k, 3]
    best = int(np.argmin(np.linalg.norm(cp - point, axis=1)))
    p = cp[best]
    near = np.linalg.norm(centroids - p, axis=1) < normal_radius_mm
    near[cand[best]] = True
    n = (mesh.face_normals[near] * mesh.area_faces[near, None]).sum(0)
    if np.linalg.norm(n) < 1e-12:
        n = mesh.face_normals[cand[best]]
    return p, n / np.linalg.norm(n)


def cage_from_mesh(
    mesh: trimesh.Trimesh,
    point: np.ndarray,
    tangent: np.ndarray | None = None,
    *,
    footprint_mm: tuple[float, float] = (30.0, 30.0),
    margin: float = 1.2,
    depth_mm: float | None = None,
    outward_mm: float = 2.0,
    resolution: int | tuple[int, int, int] = 15,
) -> Cage:
    """A cage on the mesh surface nearest ``point`` (mm), normal from the mesh.

    ``depth_mm=None`` takes the object's thickness under the footprint (the span along
    the normal of the vertices whose tangent-plane position lies inside it).
    """
    p, n = surface_point(mesh, point)
    if depth_mm is None:
        probe = make_cage(p, n, tangent, footprint_mm=footprint_mm, margin=margin, depth_mm=1.0,
                          outward_mm=outward_mm, resolution=2)
        loc = probe.to_local(mesh.vertices)
        under = np.all(np.abs(loc[:, :2]) <= probe.hi[:2], axis=1)
        depth_mm = float(max(-loc[under, 2].min(), 1.0)) if under.any() else float(np.ptp(loc[:, 2]))
    cage = make_cage(p, n, tangent, footprint_mm=footprint_mm, margin=margin, depth_mm=depth_mm,
                     outward_mm=outward_mm, resolution=resolution)
    return replace(cage, source={"point_mm": [float(v) for v in np.ravel(point)], "surface_point_mm": p.tolist(),
                                 "normal": [float(v) for v in n]})


def cage_from_fiducials(
    fiducials_world: np.ndarray,
    fiducials_patch: np.ndarray,
    *,
    footprint_mm: tuple[float, float] = (30.0, 30.0),
    margin: float = 1.2,
    depth_mm: float = 20.0,
    outward_mm: float = 2.0,
    resolution: int | tuple[int, int, int] = 15,
) -> Cage:
    """A cage from the Procrustes fit of the patch's fiducials (paper: four markers).

    ``fiducials_patch`` [M, 2 or 3] are marker positions in the patch frame (mm, patch
    plane z = 0, centre at 0, +z out of the surface); ``fiducials_world`` [M, 3] where
    they were measured. The canonical frame is the fitted patch frame.
    """
    w = np.asarray(fiducials_world, float)
    pp = np.asarray(fiducials_patch, float)
    if pp.ndim == 2 and pp.shape[1] == 2:
        pp = np.concatenate([pp, np.zeros((len(pp), 1))], axis=1)
    if w.ndim != 2 or w.shape[1] != 3 or pp.shape != w.shape or len(w) < 3:
        raise TactoflowError(
            f"fiducials: world {w.shape} and patch {pp.shape}; pass matching [M, 3] and [M, 2|3] arrays, M >= 3"
        )
    if np.linalg.matrix_rank(pp - pp.mean(0), tol=1e-6) < 2:
        raise TactoflowError("fiducials are collinear in the patch frame; use at least 3 non-collinear markers")
    rot, t = kabsch(pp, w)
    return Cage(origin=t, rotation=rot, shape=_as_shape(resolution),
                lo=np.array([-footprint_mm[0] * margin / 2, -footprint_mm[1] * margin / 2, -float(depth_mm)]),
                hi=np.array([footprint_mm[0] * margin / 2, footprint_mm[1] * margin / 2, float(outward_mm)]),
                margin=float(margin), source={"fiducials_world_mm": w.tolist(), "fiducials_patch_mm": pp.tolist()})
