"""The documented scenes of `tactoflow sim`: which sequences each one makes, with which
canonical Gaussians, and which split they belong to (docs/datasets.md).

Train and validation come from the rigs only (the fabric rig; the beam rig of plain
silicone beams, ``beam-train`` and ``beam-val``); every robot and the wallet are test only (the paper's
zero-shot protocol). Each scene yields :class:`SceneItem` objects one at
a time, so a whole training set never sits in memory.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.sim.bodies import BEAMS, BEAMS_VAL
from tactoflow.sim.scenes import MOUNT_RADIUS_MM

TRAIN_ORIENTATIONS_DEG = tuple(float(d) for d in range(0, 180, 10))  # 18 clamp orientations (paper's rig: >= 6)
VAL_ORIENTATIONS_DEG = (15.0, 75.0, 135.0)  # held-out clamp orientations, in between the train ones
MOTIONS = ("bend", "twist")
SCENES = {
    "fabric": "fabric rig, the train orientations (or --orientation DEG, any in [0, 180)), both motions or --motion",
    "fabric-train": "training split: fabric rig, 18 orientations 0..170 deg x bend, twist",
    "fabric-val": "validation split: fabric rig, held-out orientations 15, 75, 135 deg x bend, twist",
    "robot-val": "validation robots: a chambered bender and a fibre tube in other sizes than the test robots x patch "
                 "angles 0, 45 deg (4 sequences; for choosing between pipelines, never trained on)",
    "pneunet-bend": "test: procedural PneuNet-like chambered bending actuator, pressure ramp",
    "finger-twist": "test: procedural fibre-reinforced twisting tube (finger), pressure ramp",
    "robot": "test: any watertight robot mesh (--robot MESH, mm), bend or twist (--motion)",
    "wallet": "test: a wallet-sized slab pressed by a fingertip, patch on its face (paper Fig. 7)",
    "flat-press": "the patch lying flat, at rest then under a uniform --press-kpa (default 1): a raw recording for "
                  "`tactoflow equilibrate`, no ground truth",
    "beam-train": "second training rig: 5 plain silicone beams (boxes, cylinders; no test robot) x bend both ways, "
                  "twist both ways x 6 patch angles (120 sequences)",
    "beam-val": "validation split of the beam rig: 2 held-out beams x bend, twist both ways x held-out patch angles "
                "15, 75, -45 deg (24 sequences)",
}
BEAM_ANGLES_DEG = (0.0, 30.0, 60.0, 90.0, -30.0, -60.0)  # the beam rig's patch angles (0: rows along the beam)
BEAM_VAL_ANGLES_DEG = (15.0, 75.0, -45.0)  # beam-val's patch angles, in between the train ones
ROBOT_VAL_ANGLES_DEG = (0.0, 45.0)  # robot-val's patch angles: the two mounts docs/results.md evaluates
BEAM_DIRECTIONS = ((1.0, "p"), (-1.0, "n"))  # bend towards / away from the patch face; twist of either hand
BEAM_MAX_CURVATURE = np.pi / 100.0  # 1/mm at full actuation (free, before gravity): 180 deg over 100 mm
BEAM_MAX_TWIST_RATE = np.radians(180.0) / 90.0  # rad/mm at full actuation: 180 deg over 90 mm (the tube reaches 150 over 97)
#: beam rig: a strain-limiting layer's neutral line stays inside the thinnest beam (half its thickness across the
#: patch face, y: a box's second extent, a cylinder's radius)
MAX_NEUTRAL_OFFSET_MM = min(d[1] / 2 if kind == "box" else d[0] for kind, d in {**BEAMS, **BEAMS_VAL}.values())
MAX_MOUNTS = 4  # curved-rest re-readings per fabric sequence
ROBOT_SCENES = ("robot", "pneunet-bend", "finger-twist")  # the scenes a patch placement applies to
MAX_GRAVITY = 100.0  # m/s^2, about 10 g: beyond it the rod statics are not what a lab sees
POINTS_RANGE = (16, 200_000)  # tracked Gaussians per sequence: T x N x 12 bytes must fit in memory


@dataclass
class SimOptions:
    """What the CLI passes through to every scene (validated in :func:`check_options`)."""

    seed: int = 0
    points: int = 20_000
    key_poses: int = 20
    between: int = 8
    rate_hz: float = 200.0
    r_ref_ohm: float = 10_000.0
    motion: str | None = None
    orientation_deg: float | None = None
    robot: str | None = None
    patch_side: str | None = None
    patch_at: float | tuple[float, float, float] | None = None
    mechanics: str = "sheet"
    mounts: int = 0  # fabric: curved-rest re-readings per sequence (tactoflow.sim.scenes.remount)
    mount_radius_mm: tuple[float, float] = MOUNT_RADIUS_MM  # fabric: the mounts' wrap radii, mm
    mount_axis: str = "uv"  # fabric: the mounts' bend along u or v ("uv") or any direction ("any")
    laminated: str = "body"  # robots: the patch laminated in the body's shape, or made flat and wrapped on
    patch_angle_deg: float = 0.0  # robots: the patch turned about its normal (0: rows along the body)
    angles_deg: tuple[float, ...] | None = None  # beam rig: its patch angles instead of the scene's own
    neutral_offset_mm: float = 0.0  # beam rig, bending: a strain-limiting layer on the patch face (0: none)
    gravity: tuple[float, float, float] | None = None  # robots: dead load, m/s^2, mesh frame (None: -y, 9.81)
    sensor: dict = field(default_factory=dict)  # SensorParams overrides (docs/sensor_model.md), e.g. hysteresis_mix
    extra: dict = field(default_factory=dict)


@dataclass
class SceneItem:
    """One sequence with what the dataset writer needs beside it."""

    sequence: object  # tactoflow.sim.Sequence
    gaussians: object  # tactoflow.geometry.gaussians.Gaussians, means == sequence.canonical_points
    rest_vertices: np.ndarray  # [V, 3] the rest surface mesh
    split: str
    scene: str


def check_options(scene: str, o: SimOptions) -> None:
    """Every range check with the valid range in the message (one line each)."""
    if scene not in SCENES:
        raise TactoflowError(f"scene {scene!r} is not known; use one of {', '.join(SCENES)}")
    if not 0 <= int(o.seed) < 2**32:
        raise TactoflowError(f"--seed {o.seed} is out of range; use 0..{2**32 - 1}")
    lo, hi = POINTS_RANGE
    if not lo <= int(o.points) <= hi:
        raise TactoflowError(f"--points {o.points} is out of range; use {lo}..{hi} (paper coarse setting: 20000)")
    if not 2 <= o.key_poses <= 200:
        raise TactoflowError(f"--key-poses {o.key_poses} is out of range; use 2..200 (paper: 20)")
    if not 0 <= o.between <= 64:
        raise TactoflowError(f"--between {o.between} is out of range; use 0..64 (paper: 8-16)")
    if not 200.0 <= o.rate_hz <= 500.0:
        raise TactoflowError(f"--rate-hz {o.rate_hz} is out of range; the ESP32 patch scans at 200..500 Hz")
    if not 100.0 <= o.r_ref_ohm <= 1_000_000.0:
        raise TactoflowError(f"--r-ref-ohm {o.r_ref_ohm} is out of range; use 100..1000000 (firmware board: 10000)")
    if o.motion is not None and o.motion not in MOTIONS:
        raise TactoflowError(f"--motion {o.motion!r} is not valid; use bend or twist")
    if o.orientation_deg is not None:
        if scene not in ("fabric",):
            raise TactoflowError(f"--orientation applies to the fabric scene only (not {scene}); drop it")
        if not 0.0 <= o.orientation_deg < 180.0:
            raise TactoflowError(f"--orientation {o.orientation_deg} is out of range; use 0 <= DEG < 180 (an axis)")
    if scene == "robot" and not o.robot:
        raise TactoflowError("scene robot needs --robot MESH (an STL/OBJ/PLY in mm, e.g. ../shared/assets/robots/soft_finger.stl)")
    if scene != "robot" and o.robot:
        raise TactoflowError(f"--robot applies to the robot scene only; use `tactoflow sim robot --robot {o.robot}`")
    if (o.patch_side or o.patch_at is not None) and scene not in ROBOT_SCENES:
        raise TactoflowError(f"--patch-side/--patch-at apply to robot scenes only (not {scene}); drop them")
    if scene in ("pneunet-bend", "finger-twist", "wallet") and o.motion is not None:
        want = {"pneunet-bend": "bend", "finger-twist": "twist", "wallet": None}[scene]
        if o.motion != want:
            raise TactoflowError(f"scene {scene} is a {want or 'press'} scene; drop --motion {o.motion}")
    if not 0 <= int(o.mounts) <= MAX_MOUNTS:
        raise TactoflowError(f"--mounts {o.mounts} is out of range; use 0..{MAX_MOUNTS} (0: the flat patch only)")
    if o.mounts and not scene.startswith("fabric"):
        raise TactoflowError(f"--mounts applies to the fabric scenes only (not {scene}); drop it")
    r = tuple(float(x) for x in o.mount_radius_mm)
    if len(r) != 2 or not (np.isfinite(r[0]) and np.isfinite(r[1]) and 1.0 <= r[0] <= r[1] <= 1000.0):
        raise TactoflowError(f"--mount-radius {','.join(map(str, o.mount_radius_mm))} is not valid; give LO,HI in mm, "
                             "1 <= LO <= HI <= 1000 (default 10,40)")
    if o.mount_axis not in ("uv", "any"):
        raise TactoflowError(f"--mount-axis {o.mount_axis!r} is not valid; use uv (default) or any")
    if (r != MOUNT_RADIUS_MM or o.mount_axis != "uv") and not o.mounts:
        raise TactoflowError("--mount-radius/--mount-axis shape the curved mounts; add --mounts M (1..4) or drop them")
    if not (np.isfinite(o.patch_angle_deg) and -90.0 < o.patch_angle_deg <= 90.0):
        raise TactoflowError(f"--patch-angle {o.patch_angle_deg} is out of range; use -90 < DEG <= 90 (0: rows along the body)")
    if o.patch_angle_deg and scene not in ROBOT_SCENES:
        raise TactoflowError(f"--patch-angle applies to robot scenes only (not {scene}); drop it")
    if o.angles_deg is not None:
        if not (scene.startswith("beam-") or scene == "robot-val"):
            raise TactoflowError(f"--angles applies to the beam rig (beam-train, beam-val) and robot-val only (not {scene}); "
                                 "drop it")
        bad = [a for a in o.angles_deg if not (np.isfinite(a) and -90.0 < a <= 90.0 and a == int(a))]
        if not o.angles_deg or bad or len(set(o.angles_deg)) != len(o.angles_deg):
            raise TactoflowError(f"--angles {','.join(f'{a:g}' for a in o.angles_deg)} is not valid; give distinct whole-degree "
                                 "patch angles -90 < DEG <= 90 (they name the files), e.g. 15,45,75,-15,-45,-75")
    if o.neutral_offset_mm:
        if not scene.startswith("beam-"):
            raise TactoflowError(f"--neutral-offset applies to the beam rig (beam-train, beam-val) only (not {scene}); drop it")
        if not (np.isfinite(o.neutral_offset_mm) and 0.0 < o.neutral_offset_mm < MAX_NEUTRAL_OFFSET_MM):
            raise TactoflowError(f"--neutral-offset {o.neutral_offset_mm:g} is out of range; give 0 < MM < "
                                 f"{MAX_NEUTRAL_OFFSET_MM:g} (half the thinnest beam; robots' layers: 1)")
        if o.motion != "bend":
            raise TactoflowError("--neutral-offset models a bending actuator's strain-limiting layer; add --motion bend")
    if o.laminated not in ("flat", "body"):
        raise TactoflowError(f"--laminated {o.laminated!r} is not valid; use body (default) or flat (wrapped on)")
    if o.laminated != "body" and scene not in ROBOT_SCENES:
        raise TactoflowError(f"--laminated applies to robot scenes only (not {scene}); drop it")
    if o.mechanics not in ("sheet", "closed_form"):
        raise TactoflowError(f"--mechanics {o.mechanics!r} is not valid; use sheet or closed_form")
    if o.gravity is not None:
        g = np.asarray(o.gravity, dtype=np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) > MAX_GRAVITY:
            raise TactoflowError(f"--gravity {o.gravity}: give X,Y,Z in m/s^2, at most {MAX_GRAVITY:g} long "
                                 "(default 0,-9.81,0; 0,0,0 for none)")
        if scene not in ROBOT_SCENES:
            raise TactoflowError(f"--gravity applies to robot scenes only (not {scene}); drop it")
    if o.sensor:
        sensor_params(o)  # unknown names and out-of-range values fail here, before anything is simulated


_KIND_WORDS = {float: "a number", int: "a whole number", str: "a name"}


def sensor_overrides(items: list[str]) -> dict:
    """``["KEY=VALUE", ...]`` -> SensorParams overrides, each value of its field's type (one-line errors)."""
    from dataclasses import fields

    from tactoflow.sim.sensor import SensorParams

    kinds = {f.name: type(f.default) for f in fields(SensorParams)}
    kinds.pop("r_ref_ohm")  # has its own flag
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise TactoflowError(f"--sensor {item!r}: give KEY=VALUE, e.g. hysteresis_mix=0 (docs/sensor_model.md)")
        if key == "r_ref_ohm":
            raise TactoflowError("--sensor r_ref_ohm: use --r-ref-ohm OHM")
        if key not in kinds:
            raise TactoflowError(f"--sensor {key}: not a sensor parameter; use one of {', '.join(sorted(kinds))}")
        kind = kinds[key]
        try:
            value = kind(text.strip()) if kind is not str else text.strip()
        except ValueError:
            raise TactoflowError(f"--sensor {item!r}: {key} takes {_KIND_WORDS.get(kind, kind.__name__)}") from None
        if kind is float and not np.isfinite(value):
            raise TactoflowError(f"--sensor {item!r}: give a finite number")
        out[key] = value
    return out


def sensor_params(o: SimOptions):
    """The patch's SensorParams: the defaults, ``--r-ref-ohm`` and the ``--sensor`` overrides."""
    from tactoflow.sim.sensor import SensorParams

    try:
        return SensorParams(r_ref_ohm=float(o.r_ref_ohm), **o.sensor)
    except TactoflowError as e:
        raise TactoflowError(f"--sensor: {e}") from None


def noise_key(name: str, split: str) -> int:
    """A stable per-recording noise stream id (same patch, a new recording session)."""
    return zlib.crc32(f"{split}:{name}".encode())


def fabric_gaussians(n: int, seed: int, size_mm: float = 100.0, thickness_mm: float = 1.0):
    """Canonical Gaussians of the fabric sheet: the 1 mm sheet's surface, from its mesh."""
    import trimesh

    from tactoflow.geometry.mesh import LoadedMesh, mesh_to_gaussians

    box = trimesh.creation.box(extents=(size_mm, size_mm, thickness_mm))
    loaded = LoadedMesh(mesh=box, watertight=True, repaired=False, scale_to_mm=1.0, warnings=())
    g, _ = mesh_to_gaussians(loaded, n, interior_fraction=0.0, seed=seed)
    return g


def body_gaussians(mesh, n: int, seed: int):
    """Canonical Gaussians from a body mesh alone (the paper's STL initialisation)."""
    from tactoflow.geometry.mesh import LoadedMesh, mesh_to_gaussians

    loaded = LoadedMesh(mesh=mesh, watertight=bool(mesh.is_watertight), repaired=False, scale_to_mm=1.0, warnings=())
    g, _ = mesh_to_gaussians(loaded, n, seed=seed)
    return g


def patch_model(o: SimOptions):
    """The scene's one physical patch: the SensorParams of ``o`` and its seed."""
    from tactoflow.sim.sensor import SensorModel

    return SensorModel(sensor_params(o), seed=int(o.seed))


def count(scene: str, o: SimOptions) -> int:
    """How many sequences :func:`generate` will yield."""
    if scene.startswith("fabric"):
        return len(_fabric_plan(scene, o)) * (1 + int(o.mounts))
    if scene.startswith("beam-"):
        return len(_beam_plan(scene, o))
    if scene == "robot-val":
        return len(_robot_val_plan(o))
    return 1


def _beam_scene(scene: str) -> tuple[dict, tuple[float, ...], str]:
    """(bodies, patch angles, split) of a beam-rig scene."""
    return {"beam-train": (BEAMS, BEAM_ANGLES_DEG, "train"), "beam-val": (BEAMS_VAL, BEAM_VAL_ANGLES_DEG, "val")}[scene]


def _beam_plan(scene: str, o: SimOptions) -> list[tuple[str, str, float, str, float]]:
    """(body, motion, direction, direction tag, patch angle) of every sequence of a beam-rig scene."""
    bodies, angles, _ = _beam_scene(scene)
    angles = angles if o.angles_deg is None else tuple(float(a) for a in o.angles_deg)
    motions = (o.motion,) if o.motion else MOTIONS
    return [(b, m, d, tag, a) for b in bodies for m in motions for d, tag in BEAM_DIRECTIONS for a in angles]


def _robot_val_plan(o: SimOptions) -> list[tuple[str, float]]:
    """(validation robot, patch angle) of every sequence of robot-val."""
    from tactoflow.sim.scenes import ROBOTS_VAL

    angles = ROBOT_VAL_ANGLES_DEG if o.angles_deg is None else tuple(float(a) for a in o.angles_deg)
    return [(r, a) for r, p in ROBOTS_VAL.items() if o.motion in (None, p.motion) for a in angles]


def _fabric_plan(scene: str, o: SimOptions) -> list[tuple[str, float, str]]:
    motions = (o.motion,) if o.motion else MOTIONS
    if scene == "fabric-val":
        orients, split = VAL_ORIENTATIONS_DEG, "val"
    elif scene == "fabric" and o.orientation_deg is not None:
        d = float(o.orientation_deg)
        split = "train" if d in TRAIN_ORIENTATIONS_DEG else "val" if d in VAL_ORIENTATIONS_DEG else "custom"
        orients = (d,)
    else:
        orients, split = TRAIN_ORIENTATIONS_DEG, "train"
    return [(m, d, split) for m in motions for d in orients]


def generate(scene: str, o: SimOptions) -> Iterator[SceneItem]:
    """The scene's sequences, one at a time, deterministic for ``o.seed``."""
    check_options(scene, o)
    sensor = patch_model(o)  # one physical patch records every sequence of a scene, as on the rig
    if scene.startswith("fabric"):
        from tactoflow.sim.scenes import fabric_sequence, mount_curvatures, remount
        from tactoflow.sim.sheet import FabricSheet, SheetParams

        g = fabric_gaussians(int(o.points), int(o.seed))
        sheet = SheetParams()
        for motion, deg, split in _fabric_plan(scene, o):
            name = f"fabric/{motion}/orient{int(round(deg)):03d}"
            seq = fabric_sequence(motion, deg, g.means, key_poses=o.key_poses, between=o.between, seed=int(o.seed),
                                  rate_hz=o.rate_hz, sheet=sheet, sensor=sensor, mechanics=o.mechanics,
                                  noise_key=noise_key(name, split), sweep=o.extra.get("sweep", "round_trip"))
            rest = FabricSheet(sheet, deg).X0.astype(np.float32)
            yield SceneItem(seq, g, rest, split, scene)
            for j, k in enumerate(mount_curvatures(name, int(o.mounts), tuple(o.mount_radius_mm), o.mount_axis)):
                mname = f"{name}/mount{j}"
                yield SceneItem(remount(seq, sensor, k, mname, noise_key(mname, split)), g, rest, split, scene)
        return
    if scene.startswith("beam-"):
        yield from _beam_items(scene, o, sensor)
        return
    if scene == "robot-val":
        yield from _robot_val_items(o, sensor)
        return
    if scene == "wallet":
        from tactoflow.sim.bodies import wallet_slab
        from tactoflow.sim.press import WalletParams, wallet_sequence

        wp = WalletParams(**o.extra.get("wallet", {}))
        mesh = wallet_slab(wp.length_mm, wp.width_mm, wp.thickness_mm)
        g = body_gaussians(mesh, int(o.points), int(o.seed))
        seq = wallet_sequence(g.means, mesh=mesh, key_poses=o.key_poses, between=o.between, seed=int(o.seed),
                              rate_hz=o.rate_hz, sensor=sensor, params=wp, noise_key=noise_key("wallet/press", "test"))
        yield SceneItem(seq, g, np.asarray(mesh.vertices, np.float32), "test", scene)
        return
    from tactoflow.sim.scenes import ROBOTS, load_robot_mesh, robot_sequences

    if scene in ("pneunet-bend", "finger-twist"):
        from tactoflow.sim.bodies import BODIES

        robot = "pneunet" if scene == "pneunet-bend" else "fibre_tube"
        mesh = load_robot_mesh(BODIES[ROBOTS[robot].procedural](), name=robot)
        mesh_arg, motion = mesh, None
    else:
        path = Path(o.robot)
        mesh = load_robot_mesh(path)  # watertight, mm, elongated: clear errors otherwise
        robot = next((k for k, r in ROBOTS.items() if r.mesh_file and r.mesh_file == path.name), "custom")
        motion = o.motion or (ROBOTS[robot].motion if robot != "custom" else "bend")
        mesh_arg = path
    g = body_gaussians(mesh, int(o.points), int(o.seed))
    name = f"robot/{robot if robot != 'custom' else Path(o.robot).stem}/{motion or ROBOTS[robot].motion}"
    seq = next(robot_sequences(robot, mesh_arg, g.means, motion=motion, key_poses=o.key_poses, between=o.between,
                               seed=int(o.seed), rate_hz=o.rate_hz, sensor=sensor, patch_side=o.patch_side,
                               patch_at=o.patch_at, noise_key=noise_key(name, "test"), laminated=o.laminated,
                               patch_angle_deg=float(o.patch_angle_deg),
                               **({} if o.gravity is None else {"gravity": tuple(float(v) for v in o.gravity)})))
    yield SceneItem(seq, g, np.asarray(mesh.vertices, np.float32), "test", scene)


def _robot_val_items(o: SimOptions, sensor) -> Iterator[SceneItem]:
    """The validation robots, each under the test robots' pressure ramp, the patch at each angle."""
    from dataclasses import replace

    from tactoflow.sim.bodies import BODIES
    from tactoflow.sim.scenes import ROBOTS_VAL, load_robot_mesh, robot_sequences

    current = None
    for robot, angle in _robot_val_plan(o):
        preset = ROBOTS_VAL[robot]
        if robot != current:
            current = robot
            mesh = load_robot_mesh(BODIES[preset.procedural](**dict(preset.body)), name=robot)
            g = body_gaussians(mesh, int(o.points), int(o.seed))
        name = f"robot/{robot}/{preset.motion}/angle{int(angle):+03d}"
        seq = next(robot_sequences(preset, mesh, g.means, key_poses=o.key_poses, between=o.between, seed=int(o.seed),
                                   rate_hz=o.rate_hz, sensor=sensor, noise_key=noise_key(name, "robot-val"),
                                   patch_angle_deg=angle))
        seq = replace(seq, name=name, meta={**seq.meta, "split": "robot-val"})
        yield SceneItem(seq, g, np.asarray(mesh.vertices, np.float32), "robot-val", "robot-val")


def _beam_items(scene: str, o: SimOptions, sensor) -> Iterator[SceneItem]:
    """The beam rig: each plain beam a horizontal cantilever (the robots' rod statics and
    gravity), bent or twisted through a loading and unloading ramp, read by the same patch."""
    from dataclasses import replace

    from tactoflow.sim.bodies import beam_body
    from tactoflow.sim.scenes import RobotPreset, load_robot_mesh, robot_sequences

    split = _beam_scene(scene)[2]
    current = None  # the plan runs body by body: each body's mesh and Gaussians are made once
    layer = f"-sl{o.neutral_offset_mm:g}" if o.neutral_offset_mm else ""  # the neutral line's offset names the body
    for body, motion, direction, tag, angle in _beam_plan(scene, o):
        if body != current:
            current, mesh = body, load_robot_mesh(beam_body(body), name=body)
            g = body_gaussians(mesh, int(o.points), int(o.seed))
        name = f"beam/{body}{layer}/{motion}{tag}/angle{int(angle):+03d}"
        preset = RobotPreset(name=body + layer, motion=motion, mesh_file="", fill=1.0, max_curvature=BEAM_MAX_CURVATURE,
                             max_twist_rate=BEAM_MAX_TWIST_RATE, patch_side="-y", neutral_offset_mm=float(o.neutral_offset_mm))
        seq = next(robot_sequences(preset, mesh, g.means, key_poses=o.key_poses, between=o.between, seed=int(o.seed),
                                   rate_hz=o.rate_hz, sensor=sensor, sweep="up_down", noise_key=noise_key(name, split),
                                   patch_angle_deg=angle, direction=direction))
        seq = replace(seq, name=name, meta={**seq.meta, "split": f"{split} (beam rig)"})
        yield SceneItem(seq, g, np.asarray(mesh.vertices, np.float32), split, scene)
