"""Message types and their one codec, shared by Zenoh payloads and MCAP records.

Every message encodes to a protobuf of a Foxglove well-known schema, so recordings open
in Foxglove and in Rerun's MCAP loader:

======================  =====================  ===========================================
message                 schema                 layout
======================  =====================  ===========================================
``RawFrame``            foxglove.RawImage      ``mono16``: 12-bit ADC counts, uint16 LE
``TactileFrame``        foxglove.RawImage      ``32FC1``: calibrated, normalised values
``Image``               foxglove.RawImage      ``rgb8``: a rendered view
``CageDisplacement``    foxglove.PointCloud    float32 x,y,z (deformed node, mm), dx,dy,dz
``GaussianState``       foxglove.PointCloud    float32 x,y,z (Gaussian centres, mm)
======================  =====================  ===========================================

Fields the Foxglove schema has no slot for (patch id, sequence number, device clock,
flags, cage dimensions) travel in ``frame_id`` as a query string,
``patch0?seq=42&dev_us=123456&flags=0``: readable by a person in any viewer, parsed
back exactly by :func:`decode`. The full specification is ``docs/messages.md``.

Within one process, stages pass these objects by reference and nothing is encoded;
encoding happens only where a message crosses Zenoh or lands in a recording. A
``GaussianState`` may carry its full :class:`~tactoflow.geometry.gaussians.Gaussians`
in-process; across processes only the centres travel (send the compact cage
displacement across hosts and propagate where you render).
"""

from __future__ import annotations

import difflib
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar
from urllib.parse import parse_qsl, urlencode

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError

from tactoflow.errors import TactoflowError


class MessageDecodeError(TactoflowError):
    """Bytes on a topic that do not decode as the topic's declared type."""


def now_ns() -> int:
    return time.time_ns()


def _file_descriptor_set(message_cls: Any) -> bytes:
    """The serialised FileDescriptorSet of a protobuf class and all its imports (MCAP schema)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        fds.file.append(proto)

    add(message_cls.DESCRIPTOR.file)
    return fds.SerializeToString()


def _meta_encode(base: str, fields: dict[str, Any]) -> str:
    return base + "?" + urlencode({k: v for k, v in fields.items()}) if fields else base


def _meta_decode(frame_id: str) -> tuple[str, dict[str, str]]:
    base, _, query = frame_id.partition("?")
    return base, dict(parse_qsl(query, keep_blank_values=True))


def _stamp(pb: Any, t_ns: int) -> None:
    pb.timestamp.seconds = int(t_ns // 1_000_000_000)
    pb.timestamp.nanos = int(t_ns % 1_000_000_000)


def _unstamp(pb: Any) -> int:
    return int(pb.timestamp.seconds) * 1_000_000_000 + int(pb.timestamp.nanos)


class Message:
    """Base class: a typed message with one binary codec."""

    type_name: ClassVar[str]
    schema_name: ClassVar[str]
    schema_encoding: ClassVar[str] = "protobuf"
    description: ClassVar[str] = ""
    _pb_class: ClassVar[Any]

    # every message has ``time_ns`` (a field or a property): its data time, the MCAP log time

    def encode(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def decode(cls, data: bytes) -> "Message":
        raise NotImplementedError

    @classmethod
    def schema_data(cls) -> bytes:
        return _file_descriptor_set(cls._pb_class)

    @classmethod
    def _parse(cls, data: bytes) -> Any:
        pb = cls._pb_class()
        try:
            pb.ParseFromString(bytes(data))
        except DecodeError as e:
            raise MessageDecodeError(f"{len(data)} bytes do not decode as {cls.type_name}: {e}") from None
        return pb


# --------------------------------------------------------------------------- images


def _image_to_pb(t_ns: int, frame_id: str, arr: np.ndarray, encoding: str) -> bytes:
    pb = RawImage()
    _stamp(pb, t_ns)
    pb.frame_id = frame_id
    pb.height, pb.width = int(arr.shape[0]), int(arr.shape[1])
    pb.encoding = encoding
    pb.step = int(arr.strides[0]) if arr.flags.c_contiguous else int(arr.shape[1] * arr.itemsize * (arr.shape[2] if arr.ndim == 3 else 1))
    pb.data = np.ascontiguousarray(arr).tobytes()
    return pb.SerializeToString()


_IMAGE_DTYPES = {"mono16": ("<u2", 1), "16UC1": ("<u2", 1), "32FC1": ("<f4", 1), "rgb8": ("u1", 3), "mono8": ("u1", 1)}


def _image_from_pb(cls: type, pb: Any, expect: tuple[str, ...]) -> np.ndarray:
    if pb.encoding not in expect:
        raise MessageDecodeError(f"{cls.type_name}: image encoding {pb.encoding!r}, expected one of {list(expect)}")
    dtype, ch = _IMAGE_DTYPES[pb.encoding]
    itemsize = np.dtype(dtype).itemsize
    if pb.step != pb.width * itemsize * ch or len(pb.data) != pb.step * pb.height:
        raise MessageDecodeError(
            f"{cls.type_name}: {len(pb.data)} data bytes do not fit {pb.height}x{pb.width} {pb.encoding} (step {pb.step})")
    arr = np.frombuffer(pb.data, dtype=dtype)
    shape = (pb.height, pb.width, ch) if ch > 1 else (pb.height, pb.width)
    return arr.reshape(shape).astype(dtype[-2:] if dtype.startswith("<") else dtype, copy=True)


def _int_field(cls: type, meta: dict[str, str], key: str, default: int | None = None) -> int:
    if key not in meta:
        if default is not None:
            return default
        raise MessageDecodeError(f"{cls.type_name}: frame_id lacks '{key}'")
    try:
        return int(meta[key])
    except ValueError:
        raise MessageDecodeError(f"{cls.type_name}: frame_id field {key}={meta[key]!r} is not an integer") from None


def _patch_id(cls: type, base: str) -> int:
    if not base.startswith("patch") or not base[5:].isdigit():
        raise MessageDecodeError(f"{cls.type_name}: frame_id {base!r} is not 'patch<id>'")
    return int(base[5:])


@dataclass
class RawFrame(Message):
    """One scan of a patch as the ESP32 sends it: 12-bit ADC counts [H, W] uint16."""

    type_name: ClassVar[str] = "tactoflow.RawFrame"
    schema_name: ClassVar[str] = "foxglove.RawImage"
    description: ClassVar[str] = "raw ADC counts of one patch scan (mono16), with patch id, sequence and device clock"
    _pb_class: ClassVar[Any] = RawImage

    patch_id: int
    seq: int
    device_time_us: int
    host_time_ns: int
    adc: np.ndarray  # [H, W] uint16
    flags: int = 0

    @property
    def time_ns(self) -> int:
        return self.host_time_ns

    def encode(self) -> bytes:
        frame_id = _meta_encode(f"patch{self.patch_id}", {"seq": self.seq, "dev_us": self.device_time_us, "flags": self.flags})
        return _image_to_pb(self.host_time_ns, frame_id, np.asarray(self.adc, dtype="<u2"), "mono16")

    @classmethod
    def decode(cls, data: bytes) -> "RawFrame":
        pb = cls._parse(data)
        base, meta = _meta_decode(pb.frame_id)
        adc = _image_from_pb(cls, pb, ("mono16", "16UC1"))
        return cls(patch_id=_patch_id(cls, base), seq=_int_field(cls, meta, "seq"),
                   device_time_us=_int_field(cls, meta, "dev_us"), host_time_ns=_unstamp(pb),
                   adc=adc.astype(np.uint16), flags=_int_field(cls, meta, "flags", 0))


@dataclass
class TactileFrame(Message):
    """A calibrated, normalised tactile image [H, W] float32 (one patch, or tiled patches)."""

    type_name: ClassVar[str] = "tactoflow.TactileFrame"
    schema_name: ClassVar[str] = "foxglove.RawImage"
    description: ClassVar[str] = "calibrated, normalised tactile map (32FC1): (R0 - R) / R0 per taxel"
    _pb_class: ClassVar[Any] = RawImage

    patch_id: int
    time_ns: int
    values: np.ndarray  # [H, W] float32
    seq: int = 0
    #: patches (by id) whose data in this frame is stale (a tile of several patches).
    stale: tuple[int, ...] = ()

    def encode(self) -> bytes:
        meta: dict[str, Any] = {"seq": self.seq}
        if self.stale:
            meta["stale"] = ",".join(str(s) for s in self.stale)
        frame_id = _meta_encode(f"patch{self.patch_id}", meta)
        return _image_to_pb(self.time_ns, frame_id, np.asarray(self.values, dtype="<f4"), "32FC1")

    @classmethod
    def decode(cls, data: bytes) -> "TactileFrame":
        pb = cls._parse(data)
        base, meta = _meta_decode(pb.frame_id)
        stale = tuple(int(s) for s in meta.get("stale", "").split(",") if s)
        return cls(patch_id=_patch_id(cls, base), time_ns=_unstamp(pb),
                   values=_image_from_pb(cls, pb, ("32FC1",)).astype(np.float32),
                   seq=_int_field(cls, meta, "seq", 0), stale=stale)


@dataclass
class Image(Message):
    """A rendered RGB view [H, W, 3] uint8."""

    type_name: ClassVar[str] = "tactoflow.Image"
    schema_name: ClassVar[str] = "foxglove.RawImage"
    description: ClassVar[str] = "rendered RGB image (rgb8)"
    _pb_class: ClassVar[Any] = RawImage

    time_ns: int
    rgb: np.ndarray  # [H, W, 3] uint8
    frame_id: str = "camera"

    def encode(self) -> bytes:
        return _image_to_pb(self.time_ns, self.frame_id, np.asarray(self.rgb, dtype=np.uint8), "rgb8")

    @classmethod
    def decode(cls, data: bytes) -> "Image":
        pb = cls._parse(data)
        return cls(time_ns=_unstamp(pb), rgb=_image_from_pb(cls, pb, ("rgb8",)), frame_id=pb.frame_id)


# --------------------------------------------------------------------------- point clouds


def _cloud_to_pb(t_ns: int, frame_id: str, columns: dict[str, np.ndarray]) -> bytes:
    pb = PointCloud()
    _stamp(pb, t_ns)
    pb.frame_id = frame_id
    pb.pose.orientation.w = 1.0
    names = list(columns)
    for i, name in enumerate(names):
        pb.fields.add(name=name, offset=4 * i, type=PackedElementField.FLOAT32)
    pb.point_stride = 4 * len(names)
    block = np.stack([np.asarray(columns[n], dtype="<f4") for n in names], axis=1)  # [N, F]
    pb.data = np.ascontiguousarray(block).tobytes()
    return pb.SerializeToString()


def _cloud_from_pb(cls: type, pb: Any, names: tuple[str, ...]) -> np.ndarray:
    got = [(f.name, f.offset, f.type) for f in pb.fields]
    want = [(n, 4 * i, PackedElementField.FLOAT32) for i, n in enumerate(names)]
    if got != want or pb.point_stride != 4 * len(names) or len(pb.data) % pb.point_stride:
        raise MessageDecodeError(f"{cls.type_name}: point cloud fields {[g[0] for g in got]} do not match {list(names)}")
    return np.frombuffer(pb.data, dtype="<f4").reshape(-1, len(names)).astype(np.float32)


@dataclass
class CageDisplacement(Message):
    """Displacements of the C = nx*ny*nz cage nodes, in the cage's canonical frame (mm)."""

    type_name: ClassVar[str] = "tactoflow.CageDisplacement"
    schema_name: ClassVar[str] = "foxglove.PointCloud"
    description: ClassVar[str] = "cage node displacements [C, 3] mm with rest positions (x,y,z deformed; dx,dy,dz)"
    _pb_class: ClassVar[Any] = PointCloud

    time_ns: int
    dims: tuple[int, int, int]
    nodes: np.ndarray  # [C, 3] rest positions, mm
    displacement: np.ndarray  # [C, 3] mm
    cage_id: str = "cage0"
    stale: bool = False
    #: (bending rate, twist rate) 1 / mm to carry past the cage (a deformer's ``strain_readout``), or None
    strain: tuple[float, float] | None = None

    def encode(self) -> bytes:
        d = np.asarray(self.displacement, np.float32)
        x = np.asarray(self.nodes, np.float32) + d
        nx, ny, nz = self.dims
        meta = {"nx": nx, "ny": ny, "nz": nz, "stale": int(self.stale)}
        if self.strain is not None:
            meta["strain"] = ",".join(repr(float(v)) for v in self.strain)
        frame_id = _meta_encode(self.cage_id, meta)
        return _cloud_to_pb(self.time_ns, frame_id, {"x": x[:, 0], "y": x[:, 1], "z": x[:, 2],
                                                     "dx": d[:, 0], "dy": d[:, 1], "dz": d[:, 2]})

    @classmethod
    def decode(cls, data: bytes) -> "CageDisplacement":
        pb = cls._parse(data)
        base, meta = _meta_decode(pb.frame_id)
        block = _cloud_from_pb(cls, pb, ("x", "y", "z", "dx", "dy", "dz"))
        dims = (_int_field(cls, meta, "nx"), _int_field(cls, meta, "ny"), _int_field(cls, meta, "nz"))
        if dims[0] * dims[1] * dims[2] != block.shape[0]:
            raise MessageDecodeError(f"{cls.type_name}: {block.shape[0]} nodes do not fit a {dims} cage")
        disp = block[:, 3:6].copy()
        strain = None
        if "strain" in meta:
            try:
                strain = tuple(float(v) for v in meta["strain"].split(","))
            except ValueError:
                strain = ()
            if len(strain) != 2 or not all(np.isfinite(strain)):
                raise MessageDecodeError(f"{cls.type_name}: frame_id field strain={meta['strain']!r} is not two "
                                         "finite rates (bend,twist)")
        return cls(time_ns=_unstamp(pb), dims=dims, nodes=block[:, 0:3] - disp, displacement=disp,
                   cage_id=base, stale=bool(_int_field(cls, meta, "stale", 0)), strain=strain)


@dataclass
class GaussianState(Message):
    """The current Gaussian centres [N, 3] mm (and, in-process only, the full splat)."""

    type_name: ClassVar[str] = "tactoflow.GaussianState"
    schema_name: ClassVar[str] = "foxglove.PointCloud"
    description: ClassVar[str] = "deformed Gaussian centres [N, 3] mm (full splat passed by reference in-process)"
    _pb_class: ClassVar[Any] = PointCloud

    time_ns: int
    means: np.ndarray  # [N, 3]
    frame_id: str = "object"
    #: the full Gaussians (covariances, colours); never serialised.
    gaussians: Any = field(default=None, compare=False, repr=False)

    def encode(self) -> bytes:
        m = np.asarray(self.means, np.float32)
        return _cloud_to_pb(self.time_ns, self.frame_id, {"x": m[:, 0], "y": m[:, 1], "z": m[:, 2]})

    @classmethod
    def decode(cls, data: bytes) -> "GaussianState":
        pb = cls._parse(data)
        return cls(time_ns=_unstamp(pb), means=_cloud_from_pb(cls, pb, ("x", "y", "z")), frame_id=pb.frame_id)


@dataclass
class Centreline(Message):
    """A body's centreline [M, 3] mm, base to tip (ground truth for bending/twisting angles)."""

    type_name: ClassVar[str] = "tactoflow.Centreline"
    schema_name: ClassVar[str] = "foxglove.PointCloud"
    description: ClassVar[str] = "centreline points [M, 3] mm, ordered base to tip"
    _pb_class: ClassVar[Any] = PointCloud

    time_ns: int
    points: np.ndarray  # [M, 3]
    frame_id: str = "object"

    def encode(self) -> bytes:
        m = np.asarray(self.points, np.float32)
        return _cloud_to_pb(self.time_ns, self.frame_id, {"x": m[:, 0], "y": m[:, 1], "z": m[:, 2]})

    @classmethod
    def decode(cls, data: bytes) -> "Centreline":
        pb = cls._parse(data)
        return cls(time_ns=_unstamp(pb), points=_cloud_from_pb(cls, pb, ("x", "y", "z")), frame_id=pb.frame_id)


@dataclass
class CameraInfo(Message):
    """Pinhole intrinsics K [3, 3] and the camera-to-world pose [4, 4] (mm) of a rendered view.

    Encoded as foxglove.CameraCalibration (K, P, width, height; distortion none). The
    camera-to-world pose, which that schema has no field for, travels in ``frame_id`` as
    ``<camera>?T=<16 comma-separated row-major values>``.
    """

    type_name: ClassVar[str] = "tactoflow.CameraInfo"
    schema_name: ClassVar[str] = "foxglove.CameraCalibration"
    description: ClassVar[str] = "intrinsics and camera-to-world pose (mm) of the rendered image of the same time"
    _pb_class: ClassVar[Any] = CameraCalibration

    time_ns: int
    width: int
    height: int
    K: np.ndarray  # [3, 3]
    camera_to_world: np.ndarray  # [4, 4]
    frame_id: str = "camera"

    def encode(self) -> bytes:
        pb = CameraCalibration()
        _stamp(pb, self.time_ns)
        T = np.asarray(self.camera_to_world, np.float64).reshape(16)
        pb.frame_id = _meta_encode(self.frame_id, {"T": ",".join(repr(float(v)) for v in T)})
        pb.width, pb.height = int(self.width), int(self.height)
        pb.distortion_model = ""
        K = np.asarray(self.K, np.float64).reshape(3, 3)
        pb.K.extend(K.reshape(9).tolist())
        pb.R.extend(np.eye(3).reshape(9).tolist())
        P = np.zeros((3, 4))
        P[:, :3] = K
        pb.P.extend(P.reshape(12).tolist())
        return pb.SerializeToString()

    @classmethod
    def decode(cls, data: bytes) -> "CameraInfo":
        pb = cls._parse(data)
        base, meta = _meta_decode(pb.frame_id)
        try:
            T = np.array([float(v) for v in meta["T"].split(",")]).reshape(4, 4)
        except (KeyError, ValueError):
            raise MessageDecodeError(f"{cls.type_name}: frame_id lacks a 16-value camera pose 'T'") from None
        if len(pb.K) != 9:
            raise MessageDecodeError(f"{cls.type_name}: K has {len(pb.K)} values, expected 9")
        return cls(time_ns=_unstamp(pb), width=pb.width, height=pb.height, K=np.array(pb.K).reshape(3, 3),
                   camera_to_world=T, frame_id=base)


BUILTIN_MESSAGES: tuple[type[Message], ...] = (RawFrame, TactileFrame, Image, CageDisplacement, GaussianState,
                                               Centreline, CameraInfo)

#: short aliases accepted in YAML ``topics:`` and shown by `tactoflow plugins`.
def short_name(type_name: str) -> str:
    return type_name.rsplit(".", 1)[-1]


class MessageRegistry:
    """Message types by name; filled through the ``tactoflow_register_messages`` hook."""

    def __init__(self) -> None:
        self._types: dict[str, type[Message]] = {}
        self._owner: dict[str, str] = {}
        self._current_plugin = "?"

    def add(self, cls: type[Message]) -> None:
        name = cls.type_name
        if name in self._types and self._types[name] is not cls:
            raise TactoflowError(
                f"message type '{name}' registered by both '{self._owner[name]}' and '{self._current_plugin}'; "
                "rename one or block a plugin with TACTOFLOW_BLOCK_PLUGINS")
        self._types[name] = cls
        self._owner[name] = self._current_plugin

    def get(self, name: str) -> type[Message]:
        if name in self._types:
            return self._types[name]
        for full, cls in self._types.items():
            if short_name(full) == name:
                return cls
        close = difflib.get_close_matches(name, list(self._types) + [short_name(n) for n in self._types], n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; known: {', '.join(sorted(self._types))}"
        raise TactoflowError(f"unknown message type '{name}'{hint}")

    def names(self) -> list[str]:
        return sorted(self._types)
