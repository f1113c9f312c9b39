"""3D Gaussian Splatting PLY I/O in the INRIA layout, and 4DGS per-frame folders.

The INRIA layout (Kerbl et al. 2023, ``gaussian_model.py: save_ply``) is one ``vertex``
element with float properties::

    x y z [nx ny nz] f_dc_0 f_dc_1 f_dc_2 [f_rest_0 .. f_rest_{3(K-1)-1}]
    opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

``f_rest_*`` is channel-major (all R coefficients, then G, then B), ``opacity`` is a
logit, ``scale_*`` are natural logs of the standard deviations and ``rot_*`` is an
unnormalised (w, x, y, z) quaternion. :func:`read_ply` returns activated values in a
:class:`~tactoflow.geometry.gaussians.Gaussians`; :func:`write_ply` inverts that.

The reader is a small header parser plus one ``numpy.frombuffer`` over a structured
dtype, so it needs no PLY library and reads binary (either endianness) and ASCII files.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians

__all__ = [
    "GaussianSequence",
    "read_ply",
    "read_ply_sequence",
    "write_ply",
    "write_ply_sequence",
]

_PLY_TYPES = {
    "char": "i1", "int8": "i1",
    "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4",
    "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "ascii"}
_SH_REST = {0: 0, 9: 1, 24: 2, 45: 3}  # number of f_rest_* fields -> SH degree
_FRAME_RE = re.compile(r"^time_(\d+)\.ply$")


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy type code); list properties rejected


def _parse_header(path: Path, raw: bytes) -> tuple[str, list[_Element], int]:
    """Parse a PLY header -> (format, elements, byte offset of the body)."""
    if not raw.startswith(b"ply"):
        raise TactoflowError(f"{path}: not a PLY file (no 'ply' magic); pass a 3DGS .ply export")
    end = raw.find(b"end_header")
    if end < 0:
        raise TactoflowError(f"{path}: PLY header has no 'end_header' line; the file is truncated or not PLY")
    body = raw.find(b"\n", end) + 1
    fmt = None
    elements: list[_Element] = []
    for line in raw[:end].decode("ascii", errors="replace").splitlines()[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        if parts[0] == "format":
            if len(parts) < 2 or parts[1] not in _FORMATS:
                raise TactoflowError(f"{path}: unknown PLY format line {line!r}")
            fmt = _FORMATS[parts[1]]
        elif parts[0] == "element":
            elements.append(_Element(parts[1], int(parts[2]), []))
        elif parts[0] == "property":
            if not elements:
                raise TactoflowError(f"{path}: PLY property before any element: {line!r}")
            if parts[1] == "list":
                elements[-1].props.append((parts[-1], "list"))
            elif parts[1] in _PLY_TYPES:
                elements[-1].props.append((parts[2], _PLY_TYPES[parts[1]]))
            else:
                raise TactoflowError(f"{path}: unknown PLY property type in {line!r}")
    if fmt is None:
        raise TactoflowError(f"{path}: PLY header has no 'format' line")
    return fmt, elements, body


def _read_vertex_table(path: Path) -> dict[str, np.ndarray]:
    """All scalar properties of the ``vertex`` element, as 1-D arrays keyed by name."""
    path = Path(path)
    if not path.is_file():
        raise TactoflowError(f"{path}: no such PLY file; check the path")
    raw = path.read_bytes()
    fmt, elements, offset = _parse_header(path, raw)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise TactoflowError(f"{path}: PLY has no 'vertex' element (elements: {names}); not a Gaussian splat")
    vi = names.index("vertex")
    vertex = elements[vi]
    for e in elements[: vi + 1]:
        if any(t == "list" for _, t in e.props):
            raise TactoflowError(
                f"{path}: element {e.name!r} has list properties before the Gaussians; "
                "a 3DGS PLY has one 'vertex' element of scalar properties"
            )
    if fmt == "ascii":
        lines = raw[offset:].decode("ascii", errors="replace").splitlines()
        skip = sum(e.count for e in elements[:vi])
        rows = lines[skip : skip + vertex.count]
        if len(rows) < vertex.count:
            raise TactoflowError(f"{path}: ASCII PLY declares {vertex.count} vertices but has {len(rows)} rows")
        table = np.array([r.split()[: len(vertex.props)] for r in rows], dtype=np.float64)
        table = table.reshape(vertex.count, len(vertex.props))
        return {name: table[:, i] for i, (name, _) in enumerate(vertex.props)}
    for e in elements[:vi]:
        offset += e.count * np.dtype([(n, fmt + t) for n, t in e.props]).itemsize
    dtype = np.dtype([(n, fmt + t) for n, t in vertex.props])
    need = offset + vertex.count * dtype.itemsize
    if len(raw) < need:
        raise TactoflowError(
            f"{path}: PLY declares {vertex.count} vertices ({need} bytes) but the file has {len(raw)} bytes; "
            "the file is truncated"
        )
    arr = np.frombuffer(raw, dtype=dtype, count=vertex.count, offset=offset)
    return {name: arr[name] for name in dtype.names}


def read_ply(
    path: str | Path,
    *,
    zero_quat: Literal["identity", "error"] = "identity",
    units: Literal["mm", "m"] = "mm",
) -> Gaussians:
    """Load an INRIA-layout 3DGS PLY as activated Gaussians in millimetres.

    ``units`` says what the file's coordinates are: ``"m"`` multiplies means and scales
    by 1000 (most trained scenes, e.g. the donut asset, are in metres or arbitrary units).

    Quaternions are normalised; a zero-norm quaternion becomes the identity with a
    warning (``zero_quat="identity"``) or raises (``"error"``). Missing fields, an
    ``f_rest`` count that is not an SH degree 0-3, or non-finite values raise
    :class:`TactoflowError` naming the file and the field.
    """
    path = Path(path)
    t = _read_vertex_table(path)
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [f for f in required if f not in t]
    if missing:
        raise TactoflowError(
            f"{path}: missing 3DGS field(s) {', '.join(missing)}; expected the INRIA layout "
            "(x y z f_dc_0..2 [f_rest_*] opacity scale_0..2 rot_0..3)"
        )
    rest_names = sorted((k for k in t if k.startswith("f_rest_")), key=lambda k: int(k[7:]))
    if [int(k[7:]) for k in rest_names] != list(range(len(rest_names))):
        raise TactoflowError(f"{path}: f_rest_* fields are not numbered 0..{len(rest_names) - 1} without gaps")
    if len(rest_names) not in _SH_REST:
        raise TactoflowError(
            f"{path}: {len(rest_names)} f_rest_* fields is not SH degree 0-3 (expected 0, 9, 24 or 45)"
        )
    n = len(t["x"])
    k = (_SH_REST[len(rest_names)] + 1) ** 2

    def stack(names: list[str]) -> np.ndarray:
        return np.stack([np.asarray(t[f], dtype=np.float32) for f in names], axis=1) if names else np.zeros((n, 0), np.float32)

    means = stack(["x", "y", "z"])  # [N, 3]
    sh = np.empty((n, k, 3), dtype=np.float32)  # [N, K, 3]
    sh[:, 0, :] = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    if k > 1:
        sh[:, 1:, :] = stack(rest_names).reshape(n, 3, k - 1).transpose(0, 2, 1)  # channel-major
    logit = np.asarray(t["opacity"], dtype=np.float32)  # [N]
    log_scales = stack(["scale_0", "scale_1", "scale_2"])  # [N, 3]
    quats = stack(["rot_0", "rot_1", "rot_2", "rot_3"])  # [N, 4] wxyz

    for name, arr in (("x/y/z", means), ("f_dc/f_rest", sh), ("opacity", logit),
                      ("scale", log_scales), ("rot", quats)):
        bad = int((~np.isfinite(arr)).reshape(n, -1).any(axis=1).sum()) if n else 0
        if bad:
            raise TactoflowError(f"{path}: {bad} Gaussian(s) have NaN or infinite {name}; re-export or prune them")

    norm = np.linalg.norm(quats, axis=1)  # [N]
    zero = norm < 1e-12
    if zero.any():
        if zero_quat == "error":
            raise TactoflowError(
                f"{path}: {int(zero.sum())} Gaussian(s) have a zero-norm quaternion; "
                "pass zero_quat='identity' to replace them by the identity rotation"
            )
        warnings.warn(f"{path}: {int(zero.sum())} zero-norm quaternion(s) replaced by the identity", stacklevel=2)
        quats[zero] = (1.0, 0.0, 0.0, 0.0)
        norm[zero] = 1.0
    quats /= norm[:, None]

    if units not in ("mm", "m"):
        raise TactoflowError(f"read_ply units={units!r}; use 'mm' or 'm'")
    to_mm = np.float32(1000.0 if units == "m" else 1.0)
    with np.errstate(over="ignore"):
        opacities = (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)
        scales = np.exp(log_scales).astype(np.float32) * to_mm
    means = means * to_mm
    return Gaussians(
        means=np.ascontiguousarray(means), scales=scales, quats=np.ascontiguousarray(quats),
        opacities=opacities, sh=sh,
    )


def write_ply(path: str | Path, g: Gaussians, *, normals: bool = True) -> None:
    """Write Gaussians as a binary little-endian INRIA-layout PLY that 3DGS viewers open.

    Opacities are stored as logits (clipped to [1e-6, 1 - 1e-6] first), scales as logs
    (scales must be > 0), quaternions as given (wxyz). ``nx ny nz`` are written as zeros
    when ``normals`` (the INRIA trainer does the same).
    """
    path = Path(path)
    if not np.all(np.isfinite(g.means)):
        raise TactoflowError(f"{path}: refusing to write Gaussians with NaN or infinite means")
    if np.any(g.scales <= 0) or not np.all(np.isfinite(g.scales)):
        raise TactoflowError(f"{path}: refusing to write Gaussians with non-positive or non-finite scales")
    n, k = g.n, g.sh.shape[1]
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals else [])
    names += [f"f_dc_{i}" for i in range(3)] + [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    table = np.empty((n, len(names)), dtype="<f4")  # [N, F]
    cols = [g.means]
    if normals:
        cols.append(np.zeros((n, 3), np.float32))
    cols.append(g.sh[:, 0, :])
    cols.append(g.sh[:, 1:, :].transpose(0, 2, 1).reshape(n, 3 * (k - 1)))  # channel-major
    op = np.clip(g.opacities.astype(np.float64), 1e-6, 1.0 - 1e-6)
    cols.append(np.log(op / (1.0 - op))[:, None])
    cols.append(np.log(g.scales.astype(np.float64)))
    cols.append(g.quats)
    table[:] = np.concatenate([np.asarray(c, dtype=np.float64).reshape(n, -1) for c in cols], axis=1)
    header = "ply\nformat binary_little_endian 1.0\n"
    header += f"element vertex {n}\n" + "".join(f"property float {name}\n" for name in names)
    header += "end_header\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(table.tobytes())


@dataclass(frozen=True)
class GaussianSequence:
    """A 4DGS export: T frames of the same N Gaussians.

    Attributes:
        frames: [T] int frame indices parsed from ``time_XXXXX.ply``.
        means: [T, N, 3] float32 centres per frame (mm).
        quats: [T, N, 4] float32 unit wxyz rotations per frame, or None if not loaded.
        first: the full Gaussians of the first frame (colours, opacities, scales).
    """

    frames: np.ndarray  # [T]
    means: np.ndarray  # [T, N, 3]
    quats: np.ndarray | None  # [T, N, 4]
    first: Gaussians

    @property
    def displacements(self) -> np.ndarray:
        """[T, N, 3] displacement of every Gaussian from frame 0 (the label solver's input)."""
        return self.means - self.means[:1]


def read_ply_sequence(folder: str | Path, *, with_quats: bool = False, units: Literal["mm", "m"] = "mm") -> GaussianSequence:
    """Read a 4DGS per-frame folder of ``time_XXXXX.ply`` files, sorted by frame index.

    Every frame must hold the same number of Gaussians (4DGS keeps correspondence by
    index); a mismatch raises naming the frame. ``units`` as in :func:`read_ply`.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise TactoflowError(f"{folder}: not a folder; pass the 4DGS export folder holding time_XXXXX.ply files")
    found = sorted(
        ((int(m.group(1)), p) for p in folder.iterdir() if (m := _FRAME_RE.match(p.name))),
        key=lambda fp: fp[0],
    )
    if not found:
        raise TactoflowError(f"{folder}: no time_XXXXX.ply files; is this a 4DGS per-frame export?")
    first = read_ply(found[0][1], units=units)
    t_count, n = len(found), first.n
    means = np.empty((t_count, n, 3), dtype=np.float32)  # [T, N, 3]
    quats = np.empty((t_count, n, 4), dtype=np.float32) if with_quats else None  # [T, N, 4]
    for i, (_, p) in enumerate(found):
        g = first if i == 0 else read_ply(p, units=units)
        if g.n != n:
            raise TactoflowError(
                f"{p}: {g.n} Gaussians but {found[0][1].name} has {n}; 4DGS frames must correspond one to one"
            )
        means[i] = g.means
        if quats is not None:
            quats[i] = g.quats
    return GaussianSequence(
        frames=np.array([f for f, _ in found], dtype=np.int64), means=means, quats=quats, first=first
    )


def write_ply_sequence(folder: str | Path, first: Gaussians, means: np.ndarray) -> list[Path]:
    """Write ``means`` [T, N, 3] as ``time_00000.ply`` ... with the other fields of ``first``."""
    folder = Path(folder)
    means = np.asarray(means, dtype=np.float32)
    if means.ndim != 3 or means.shape[1:] != (first.n, 3):
        raise TactoflowError(f"means has shape {means.shape}, expected (T, {first.n}, 3)")
    paths = []
    for t in range(means.shape[0]):
        p = folder / f"time_{t:05d}.ply"
        write_ply(p, first.with_means(means[t]))
        paths.append(p)
    return paths
