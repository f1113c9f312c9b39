"""Simulated datasets as MCAP: one file per sequence (docs/datasets.md is the contract).

Writer: :func:`write_sequence` (what `tactoflow sim` calls). Reader: :func:`load_dataset`,
which the training and evaluation code use; it returns numpy arrays, validated against the
metadata, and names the problem when a file is not a simulated dataset.

Layout of one file (all times on the fixed epoch :data:`EPOCH_NS` = 2024-01-01T00:00Z,
motion frame t at ``EPOCH_NS + times[t]``, rest frames just before it):

- ``calib/rest``    RawFrame x R   the patch at rest before the motion (baseline R0)
- ``raw``           RawFrame x T   one per ground-truth frame
- ``gt/gaussians``  GaussianState x T  deformed tracked points [N, 3] mm, canonical order
- ``gt/mesh``       GaussianState x T  (frame_id "mesh") deformed surface mesh vertices [V, 3]
- ``gt/centreline`` Centreline x T     [M, 3] mm, base to tip
- ``gt/fiducials``  GaussianState x T  (frame_id "fiducials") the 4 patch corners [4, 3]
- metadata ``tactoflow.dataset``; attachments ``object.ply`` and ``object_mesh.ply``.
"""

from __future__ import annotations

import io
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tactoflow.errors import TactoflowError

FORMAT = "tactoflow-sim-dataset"
VERSION = 1
EPOCH_NS = 1_704_067_200_000_000_000  # 2024-01-01T00:00:00Z: t = 0 of every motion
METADATA = "tactoflow.dataset"
TOPICS = {
    "calib/rest": "tactoflow.RawFrame",
    "raw": "tactoflow.RawFrame",
    "gt/gaussians": "tactoflow.GaussianState",
    "gt/mesh": "tactoflow.GaussianState",
    "gt/centreline": "tactoflow.Centreline",
    "gt/fiducials": "tactoflow.GaussianState",
}
PATCH_ID = 0


def file_name(sequence_name: str) -> str:
    """``fabric/bend/orient030`` -> ``fabric_bend_orient030.mcap`` (the directory form)."""
    return sequence_name.replace("/", "_") + ".mcap"


def _js(x) -> str:
    return json.dumps(np.asarray(x).tolist() if isinstance(x, np.ndarray) else x, separators=(",", ":"))


def _jsonable(d):
    if isinstance(d, dict):
        return {k: _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    if isinstance(d, np.ndarray):
        return d.tolist()
    if isinstance(d, np.generic):
        return d.item()
    return d


def write_sequence(path: str | Path, item) -> dict:
    """Write one :class:`~tactoflow.sim.catalogue.SceneItem` as a dataset MCAP; returns its metadata."""
    import trimesh

    from tactoflow.geometry.ply import write_ply
    from tactoflow.messages import Centreline, GaussianState, RawFrame
    from tactoflow.recording import Recorder

    seq, g = item.sequence, item.gaussians
    if not np.array_equal(np.asarray(g.means, np.float32), seq.canonical_points):
        raise TactoflowError("dataset: the canonical Gaussians' means are not the sequence's tracked points (internal error)")
    T = seq.n_frames
    R = 0 if seq.rest_adc is None else seq.rest_adc.shape[0]
    dt = float(seq.times[1] - seq.times[0]) if T > 1 else 1.0 / float(seq.meta.get("rate_hz", 200.0))
    rate = 1.0 / dt
    t_all = np.concatenate([seq.times[0] - dt * np.arange(R, 0, -1), seq.times])  # [R + T] s
    host = EPOCH_NS + np.rint(t_all * 1e9).astype(np.int64)
    dev_us = np.rint((t_all - t_all[0]) * 1e6).astype(np.int64)
    sensor = seq.meta.get("sensor", {})
    p = seq.patch
    meta = {
        "format": FORMAT,
        "version": str(VERSION),
        "scene": item.scene,
        "sequence": seq.name,
        "object": seq.object,
        "motion": seq.motion,
        "orientation_deg": _js(float(seq.orientation_deg)),
        "split": item.split,
        "seed": str(int(seq.meta.get("seed", 0))),
        "units": "mm",
        "time_units": "s",
        "rate_hz": _js(rate),
        "n_frames": str(T),
        "n_rest_frames": str(R),
        "n_points": str(seq.canonical_points.shape[0]),
        "n_mesh_vertices": str(seq.mesh_vertices.shape[1]),
        "epoch_ns": str(EPOCH_NS),
        "patch_id": str(PATCH_ID),
        "patch_centre": _js(p.centre),
        "patch_normal": _js(p.normal),
        "patch_u": _js(p.u),
        "patch_v": _js(p.v),
        "patch_fiducials": _js(p.fiducials),
        "patch_taxels": _js(p.taxels),
        "sensor": json.dumps(_jsonable(sensor)),
        "r_ref_ohm": _js(float(sensor.get("r_ref_ohm", 0.0))),
        "key_pose": _js(seq.key_pose),
        "key_frames": _js(np.flatnonzero(seq.is_key)),
        "actuation": _js(np.round(seq.actuation.astype(np.float64), 7)),
        "times_s": _js(np.round(seq.times, 9)),
        "bend_angle_deg": _js(np.round(seq.bend_angle_deg.astype(np.float64), 5)),
        "twist_angle_deg": _js(np.round(seq.twist_angle_deg.astype(np.float64), 5)),
        "scene_meta": json.dumps(_jsonable({k: v for k, v in seq.meta.items() if k != "sensor"})),
    }
    rec = Recorder(path, chunk_size=1 << 20)
    try:
        rec.add_metadata(METADATA, meta)
        with tempfile.TemporaryDirectory() as tmp:
            ply = Path(tmp) / "object.ply"
            write_ply(ply, g)
            rec.add_attachment("object.ply", ply.read_bytes(), "application/x-ply", EPOCH_NS)
        rest = trimesh.Trimesh(vertices=item.rest_vertices, faces=seq.mesh_faces, process=False)
        rec.add_attachment("object_mesh.ply", rest.export(file_type="ply"), "application/x-ply", EPOCH_NS)
        for topic, tname in TOPICS.items():
            rec.add_topic(topic, {"tactoflow.RawFrame": RawFrame, "tactoflow.GaussianState": GaussianState,
                                  "tactoflow.Centreline": Centreline}[tname])
        for k in range(R):
            rec.write("calib/rest", RawFrame(patch_id=PATCH_ID, seq=k, device_time_us=int(dev_us[k]),
                                             host_time_ns=int(host[k]), adc=seq.rest_adc[k]).encode(), int(host[k]))
        for t in range(T):
            ts = int(host[R + t])
            rec.write("raw", RawFrame(patch_id=PATCH_ID, seq=R + t, device_time_us=int(dev_us[R + t]), host_time_ns=ts,
                                      adc=seq.adc[t]).encode(), ts)
            rec.write("gt/gaussians", GaussianState(time_ns=ts, means=seq.points[t], frame_id="object").encode(), ts)
            rec.write("gt/mesh", GaussianState(time_ns=ts, means=seq.mesh_vertices[t], frame_id="mesh").encode(), ts)
            rec.write("gt/centreline", Centreline(time_ns=ts, points=seq.centreline[t], frame_id="object").encode(), ts)
            rec.write("gt/fiducials", GaussianState(time_ns=ts, means=seq.fiducials[t], frame_id="fiducials").encode(), ts)
    finally:
        rec.close()
    return meta


@dataclass
class DatasetSequence:
    """One simulated sequence read back from its MCAP (T frames, N points, V vertices).

    Attributes:
        path: the file. name, object, motion, split, scene: strings from the metadata.
        orientation_deg, rate_hz, r_ref_ohm: floats. seed: int.
        host_time_ns: [T] int64 stamps of the raw frames; times_s: [T] float64 s from t = 0.
        raw_adc: [T, H, W] uint16; rest_adc: [R, H, W] uint16 (the calib/rest segment).
        points: [T, N, 3] float32 deformed tracked points (mm), canonical order.
        gaussians: the canonical :class:`~tactoflow.geometry.gaussians.Gaussians` (object.ply);
            ``gaussians.means`` [N, 3] are the rest positions of ``points``.
        mesh_vertices: [T, V, 3]; mesh_faces: [F, 3] int; rest_mesh_vertices: [V, 3].
        centreline: [T, M, 3]; fiducials: [T, 4, 3] deformed patch corners.
        patch: dict of centre/normal/u/v [3], fiducials [4, 3], taxels [H, W, 3] (rest, mm).
        key_pose: [T] int; key_frames: [K] int; actuation: [T] float32;
        bend_angle_deg, twist_angle_deg: [T] float32. sensor: the sensor parameters (dict).
        meta: the raw metadata record (strings).
    """

    path: Path
    name: str
    object: str
    motion: str
    split: str
    scene: str
    orientation_deg: float
    seed: int
    rate_hz: float
    r_ref_ohm: float
    host_time_ns: np.ndarray
    times_s: np.ndarray
    raw_adc: np.ndarray
    rest_adc: np.ndarray
    points: np.ndarray
    gaussians: object
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    rest_mesh_vertices: np.ndarray
    centreline: np.ndarray
    fiducials: np.ndarray
    patch: dict
    key_pose: np.ndarray
    key_frames: np.ndarray
    actuation: np.ndarray
    bend_angle_deg: np.ndarray
    twist_angle_deg: np.ndarray
    sensor: dict
    meta: dict

    @property
    def n_frames(self) -> int:
        return int(self.raw_adc.shape[0])

    @property
    def canonical_points(self) -> np.ndarray:
        """[N, 3] rest positions of the tracked points (the canonical Gaussian means)."""
        return self.gaussians.means

    @property
    def displacements(self) -> np.ndarray:
        """[T, N, 3] displacement of every tracked point from rest (mm)."""
        return self.points - self.gaussians.means[None]


def _fail(path, what: str) -> TactoflowError:
    return TactoflowError(f"dataset {path}: {what}")


def load_dataset(path: str | Path) -> DatasetSequence | list[DatasetSequence]:
    """Read a dataset MCAP (one :class:`DatasetSequence`) or a directory of them (a list,
    sorted by file name). Raises :class:`TactoflowError` naming the problem and the fix."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise _fail(path, "folder holds no .mcap files; write one with `tactoflow sim SCENE --out DIR/`")
        return [_load_one(f) for f in files]
    return _load_one(path)


def _load_one(path: Path) -> DatasetSequence:
    import trimesh

    from tactoflow.geometry.ply import read_ply
    from tactoflow.messages import Centreline, GaussianState, RawFrame
    from tactoflow.recording import read_attachment, read_messages, read_metadata, topic_types

    if not path.is_file():
        raise _fail(path, "file not found; check the path")
    meta = read_metadata(path).get(METADATA)
    types = topic_types(path)
    if meta is None or "gt/gaussians" not in types:
        missing = "metadata record 'tactoflow.dataset'" if meta is None else "topic gt/gaussians"
        raise _fail(path, f"no ground truth ({missing} missing): it is a plain recording, not a simulated dataset; "
                          "make one with `tactoflow sim fabric --out DIR/`")
    if meta.get("format") != FORMAT or int(meta.get("version", "0")) > VERSION:
        raise _fail(path, f"format {meta.get('format')!r} version {meta.get('version')!r}; this reader takes "
                          f"{FORMAT} <= {VERSION}: upgrade tactoflow or regenerate the file")
    for topic, tname in TOPICS.items():
        if types.get(topic) != tname:
            raise _fail(path, f"topic {topic} is {types.get(topic) or 'missing'}, expected {tname}; regenerate it with `tactoflow sim`")
    decode = {"calib/rest": RawFrame, "raw": RawFrame, "gt/gaussians": GaussianState, "gt/mesh": GaussianState,
              "gt/centreline": Centreline, "gt/fiducials": GaussianState}
    by_topic: dict[str, list] = {t: [] for t in TOPICS}
    for m in read_messages(path):
        if m.topic in decode:
            by_topic[m.topic].append(decode[m.topic].decode(m.data))
    T, R, N = int(meta["n_frames"]), int(meta["n_rest_frames"]), int(meta["n_points"])
    for topic, msgs in by_topic.items():
        want = R if topic == "calib/rest" else T
        if len(msgs) != want:
            raise _fail(path, f"topic {topic} has {len(msgs)} messages, the metadata says {want}; the file is truncated: "
                              "regenerate it (or `tactoflow recover` and accept the loss)")
    raw = by_topic["raw"]
    host = np.array([f.host_time_ns for f in raw], np.int64)
    for topic in ("gt/gaussians", "gt/mesh", "gt/centreline", "gt/fiducials"):
        stamps = np.array([m.time_ns for m in by_topic[topic]], np.int64)
        if not np.array_equal(stamps, host):
            raise _fail(path, f"{topic} stamps do not match the raw frames; the ground truth is misaligned")
    points = np.stack([m.means for m in by_topic["gt/gaussians"]]) if T else np.zeros((0, N, 3), np.float32)
    if points.shape[1:] != (N, 3):
        raise _fail(path, f"gt/gaussians carries {points.shape[1]} points per frame, the metadata says {N}")
    g = _read_gaussians(path, read_attachment(path, "object.ply"), read_ply)
    if g.n != N:
        raise _fail(path, f"object.ply holds {g.n} Gaussians but gt/gaussians tracks {N}; the files do not belong together")
    mesh = trimesh.load(io.BytesIO(read_attachment(path, "object_mesh.ply")), file_type="ply", process=False)
    mesh_v = np.stack([m.means for m in by_topic["gt/mesh"]])
    if mesh_v.shape[1] != len(mesh.vertices):
        raise _fail(path, f"gt/mesh has {mesh_v.shape[1]} vertices per frame but object_mesh.ply has {len(mesh.vertices)}")
    J = json.loads
    patch = {k: np.asarray(J(meta[f"patch_{k}"]), np.float32) for k in ("centre", "normal", "u", "v", "fiducials", "taxels")}
    return DatasetSequence(
        path=path, name=meta["sequence"], object=meta["object"], motion=meta["motion"], split=meta["split"],
        scene=meta.get("scene", ""), orientation_deg=float(J(meta["orientation_deg"])), seed=int(meta["seed"]),
        rate_hz=float(J(meta["rate_hz"])), r_ref_ohm=float(J(meta["r_ref_ohm"])), host_time_ns=host,
        times_s=(host - int(meta["epoch_ns"])) / 1e9,
        raw_adc=np.stack([f.adc for f in raw]).astype(np.uint16),
        rest_adc=(np.stack([f.adc for f in by_topic["calib/rest"]]) if R else np.zeros((0, *raw[0].adc.shape))).astype(np.uint16),
        points=points, gaussians=g, mesh_vertices=mesh_v, mesh_faces=np.asarray(mesh.faces),
        rest_mesh_vertices=np.asarray(mesh.vertices, np.float32),
        centreline=np.stack([m.points for m in by_topic["gt/centreline"]]),
        fiducials=np.stack([m.means for m in by_topic["gt/fiducials"]]),
        patch=patch, key_pose=np.asarray(J(meta["key_pose"]), np.int32),
        key_frames=np.asarray(J(meta["key_frames"]), np.int64),
        actuation=np.asarray(J(meta["actuation"]), np.float32),
        bend_angle_deg=np.asarray(J(meta["bend_angle_deg"]), np.float32),
        twist_angle_deg=np.asarray(J(meta["twist_angle_deg"]), np.float32),
        sensor=J(meta["sensor"]), meta=dict(meta),
    )


def _read_gaussians(path: Path, data: bytes, read_ply):
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "object.ply"
        f.write_bytes(data)
        try:
            return read_ply(f)
        except TactoflowError as e:
            raise _fail(path, f"attachment object.ply is unreadable ({e}); regenerate the file") from None


def body_axis_deg(seq) -> float:
    """A sequence's body axis in its patch frame, deg from u toward v in (-90, 90]: the fabric rig's
    clamp span direction (its bends curve along it, its twists turn about it); otherwise the
    first frame's centreline tangent at the point nearest the patch centre (a robot's long axis);
    NaN without a centreline."""
    if seq.object == "fabric":
        a = float(seq.orientation_deg)
    else:
        cl = np.asarray(seq.centreline[0], np.float64) if len(seq.centreline) else np.zeros((0, 3))
        if len(cl) < 2:
            return float("nan")
        i = int(np.argmin(np.linalg.norm(cl - np.asarray(seq.patch["centre"], np.float64), axis=1)))
        tan = cl[min(i + 1, len(cl) - 1)] - cl[max(i - 1, 0)]
        a = float(np.degrees(np.arctan2(tan @ seq.patch["v"], tan @ seq.patch["u"])))
    return 90.0 - (90.0 - a) % 180.0
