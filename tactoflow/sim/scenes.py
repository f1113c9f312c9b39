"""Scene generators: the fabric training rig and the unseen pneumatic robots, as Sequences.

Each generator yields one :class:`~tactoflow.sim.sequence.Sequence` at a time (a full
sequence with 20k tracked points is ~40 MB). Deterministic for a seed.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator, Literal

import numpy as np
import scipy.sparse as sp

from tactoflow.errors import TactoflowError
from tactoflow.sim.closed_form import pure_bend, pure_twist
from tactoflow.sim.rod import KirchhoffRod, RodBodyMap, RodParams, bend_and_twist_deg
from tactoflow.sim.sensor import SensorModel, SensorParams
from tactoflow.sim.sequence import (
    H,
    PATCH_SIZE_MM,
    W,
    PatchPose,
    Sequence,
    actuation_schedule,
    sample_times,
    taxel_offsets,
)
from tactoflow.sim.sheet import FabricSheet, SheetParams
from tactoflow.sim.surface import bilinear, fields_from_stencil, grid_fields, stencil_uv

MAX_BEND_CURVATURE = 0.035  # 1/mm: the jaws turn by +-120 deg over the 60 mm free span
MAX_TWIST_RATE = float(np.radians(100.0) / 60.0)  # rad/mm: +-100 deg between the jaws, 60 mm apart
FIDUCIAL_UV = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64) * PATCH_SIZE_MM / 2
REST_FRAMES = 40  # sensor frames at rest before each motion (0.2 s at 200 Hz)


def _check_seed(seed: int) -> None:
    if not 0 <= int(seed) < 2**32:
        raise TactoflowError(f"seed={seed} is out of range; use 0..2**32-1")


def _rest_fields(T: int):
    return np.zeros((T, H, W, 2, 2), np.float32), np.zeros((T, H, W, 2, 2), np.float32), np.zeros((T, H, W), np.float32)


def _sensor_frames(sensor: SensorModel, strain, curv, press, times, rest_frames: int, rest_index: int | None = None,
                   noise_key: int | None = None, mount_curvature: np.ndarray | None = None):
    """Run rest frames then the motion through one patch, so drift/hysteresis carry over.

    The rest frames see a flat, unloaded patch, or with ``rest_index`` the surface fields
    of that motion frame (a robot at zero pressure: the patch already wraps its body).
    ``noise_key`` gives this recording its own noise stream (same patch, new session);
    without it every recording of one patch replays the same noise. ``mount_curvature``
    [2, 2] (1/mm, convex positive) is added to every frame's curvature, rest frames
    included: a patch that rests curved (:func:`remount`)."""
    dt = times[1] - times[0] if times.size > 1 else 1 / 200.0
    t_rest = times[0] - dt * np.arange(rest_frames, 0, -1)
    if rest_index is None:
        s0, c0, p0 = _rest_fields(rest_frames)
    else:
        rep_ = lambda a: np.repeat(a[rest_index : rest_index + 1], rest_frames, axis=0)  # noqa: E731
        s0, c0, p0 = rep_(strain), rep_(curv), rep_(press)
    allt = np.concatenate([t_rest, times])
    c_all = np.concatenate([c0, curv])
    if mount_curvature is not None:
        c_all = (c_all + np.asarray(mount_curvature, np.float32)).astype(np.float32)
    state = None
    if noise_key is not None:
        state = sensor.new_state(t0=float(allt[0]))
        state.rng = np.random.default_rng([sensor.seed, 0x5E75, int(noise_key)])
    adc = sensor.simulate(np.concatenate([s0, strain]), c_all, np.concatenate([p0, press]), allt, state)
    return adc[rest_frames:], adc[:rest_frames]


MOUNT_RADIUS_MM = (10.0, 40.0)  # the curved mounts' default wrap radii (mm)


def mount_curvatures(name: str, count: int, radius_range_mm: tuple[float, float] = MOUNT_RADIUS_MM,
                     axis: str = "uv") -> list[np.ndarray]:
    """``count`` rest curvatures [2, 2] (1/mm) for :func:`remount`, deterministic per sequence name.

    Mount j wraps the patch round a cylinder of a radius drawn uniformly in curvature between
    1 / radius_range_mm[1] and 1 / radius_range_mm[0], convex (the patch on a body's outside).
    ``axis="uv"`` (the default) bends it along u (j even: the cylinder's axis along v) or along
    v (j odd); ``axis="any"`` along a direction drawn uniformly in [0, 180) deg from u, as a
    patch turned on its body is wrapped (``--patch-angle``)."""
    lo_mm, hi_mm = float(radius_range_mm[0]), float(radius_range_mm[1])
    if not (np.isfinite(lo_mm) and np.isfinite(hi_mm) and 0.0 < lo_mm <= hi_mm):
        raise TactoflowError(f"mount radius range {radius_range_mm} is not valid; give LO,HI in mm with 0 < LO <= HI")
    if axis not in ("uv", "any"):
        raise TactoflowError(f"mount axis {axis!r} is not valid; use uv (along u or v) or any (any direction)")
    lo, hi = 1.0 / hi_mm, 1.0 / lo_mm
    rng = np.random.default_rng(zlib.crc32(f"mount:{name}".encode()))
    out = []
    for j in range(count):
        kappa = rng.uniform(lo, hi)
        if axis == "uv":
            k = np.zeros((2, 2), np.float32)
            k[j % 2, j % 2] = kappa
        else:
            phi = rng.uniform(0.0, np.pi)
            d = np.array([np.cos(phi), np.sin(phi)])
            k = (kappa * np.outer(d, d)).astype(np.float32)
        out.append(k)
    return out


def remount(seq: Sequence, sensor: SensorModel, mount_curvature: np.ndarray, name: str,
            noise_key: int | None = None) -> Sequence:
    """The same motion read by a patch that rests curved by ``mount_curvature`` [2, 2] (1/mm).

    A patch on a robot is wrapped round its body before it moves: its Velostat is preloaded
    by that curvature, and the two-point calibration takes the curved rest as R0. This reruns
    the sensor on ``seq``'s taxel fields plus that rest curvature (rest frames included); the
    motion, the ground truth and so the labels are ``seq``'s own (docs/sensor_model.md,
    section 2, "Rest curvature")."""
    if seq.object != "fabric":
        raise TactoflowError(f"remount reruns the fabric rig's flat-rest patch; {seq.name} is a {seq.object} sequence")
    k = np.asarray(mount_curvature, np.float32)
    if k.shape != (2, 2) or not np.all(np.isfinite(k)):
        raise TactoflowError(f"mount_curvature has shape {k.shape}; give a finite [2, 2] curvature tensor in 1/mm")
    adc, rest_adc = _sensor_frames(sensor, seq.strain, seq.curvature, seq.pressure, seq.times, seq.rest_adc.shape[0],
                                   noise_key=noise_key, mount_curvature=k)
    meta = dict(seq.meta, mount_curvature_per_mm=k.tolist())
    return replace(seq, name=name, adc=adc, rest_adc=rest_adc, meta=meta)


# --- fabric -------------------------------------------------------------------------------


def fabric_canonical_points(n_points: int = 20_000, seed: int = 0, size_mm: float = 100.0, thickness_mm: float = 1.0) -> np.ndarray:
    """[N, 3] float32 stand-in canonical Gaussian centres: both faces of the sheet, uniform."""
    _check_seed(seed)
    rng = np.random.default_rng([seed, 0xFAB])
    xy = rng.uniform(-size_mm / 2, size_mm / 2, (n_points, 2))
    z = np.where(rng.random(n_points) < 0.5, -0.5, 0.5) * thickness_mm
    return np.column_stack([xy, z]).astype(np.float32)


def _bilinear_matrix(uv: np.ndarray, n: int, h: float, origin: float) -> sp.csr_matrix:
    """[N, n*n] sparse bilinear weights of points uv [N, 2] on a node grid (row = v)."""
    fu = np.clip((uv[:, 0] - origin) / h, 0, n - 1 - 1e-9)
    fv = np.clip((uv[:, 1] - origin) / h, 0, n - 1 - 1e-9)
    j, i = np.floor(fu).astype(int), np.floor(fv).astype(int)
    a, b = fu - j, fv - i
    rows = np.repeat(np.arange(uv.shape[0]), 4)
    cols = np.stack([i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1], 1).ravel()
    vals = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], 1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(uv.shape[0], n * n))


def _grid_faces(n: int) -> np.ndarray:
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def _node_normals(P: np.ndarray) -> np.ndarray:  # P [n, n, 3] -> [n, n, 3]
    xu = np.gradient(P, axis=1)
    xv = np.gradient(P, axis=0)
    nrm = np.cross(xu, xv)
    return nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)


def fabric_sequence(
    motion: Literal["bend", "twist"],
    orientation_deg: float,
    points: np.ndarray | None = None,  # [N, 3] canonical points on the sheet (z = normal offset)
    *,
    key_poses: int = 20,
    between: int = 8,
    seed: int = 0,
    rate_hz: float = 200.0,
    sheet: SheetParams | None = None,
    sensor: SensorModel | None = None,
    mechanics: Literal["sheet", "closed_form"] = "sheet",
    solve_every_frame: bool = False,
    noise_key: int | None = None,
    sweep: Literal["round_trip", "across"] = "round_trip",
) -> Sequence:
    """One fabric-rig sequence. ``sweep="round_trip"``: the jaws start flat and go to -max,
    across to +max and back to flat (4 m + 1 key poses, m = round(key_poses / 4), evenly
    spaced in amount), so every bend and twist of either sign is both loaded and relaxed, as
    a robot's is; ``"across"``: -max to +max through ``key_poses`` key poses. With
    ``mechanics="sheet"`` the key poses are static equilibria of the clamped sheet under
    gravity; frames between key poses are the closed-form jaw motion plus the linearly
    interpolated mechanical correction (or full solves with ``solve_every_frame``).
    ``"closed_form"`` is the fast oracle: a pure bend / twist."""
    _check_seed(seed)
    if motion not in ("bend", "twist"):
        raise TactoflowError(f"motion={motion!r} is not valid; use 'bend' or 'twist'")
    sp_ = sheet or SheetParams()
    fs = FabricSheet(sp_, orientation_deg)
    n, h = fs.n, fs.h
    half = sp_.size_mm / 2
    amax = MAX_BEND_CURVATURE if motion == "bend" else MAX_TWIST_RATE
    if sweep == "across":
        key_amounts = 2.0 * np.linspace(0, 1, key_poses) - 1.0
    elif sweep == "round_trip":
        m = max(1, int(round(key_poses / 4)))
        key_amounts = np.concatenate([np.linspace(0, -1, m + 1), np.linspace(-1, 1, 2 * m + 1)[1:],
                                      np.linspace(1, 0, m + 1)[1:]])
    else:
        raise TactoflowError(f"sweep={sweep!r} is not valid; use 'round_trip' or 'across'")
    key_poses = key_amounts.size
    act, key_idx, is_key = actuation_schedule(key_poses, between)
    # [T] signed curvature / twist rate, linear between key poses (act spans them evenly)
    amount = np.interp(act * (key_poses - 1), np.arange(key_poses), key_amounts) * amax
    act = (0.5 * (amount / amax + 1.0)).astype(np.float32)  # jaw position: 0 = -max, 1 = +max
    T = act.size
    times = sample_times(T, rate_hz)

    if points is None:
        points = fabric_canonical_points(seed=seed, size_mm=sp_.size_mm)
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise TactoflowError(f"canonical points have shape {points.shape}; expected [N, 3]")
    if np.any(np.abs(points[:, :2]) > half + 1e-3) or np.any(np.abs(points[:, 2]) > 5.0):
        raise TactoflowError(
            f"canonical points lie off the {sp_.size_mm:.0f} mm fabric sheet; give points with |x|,|y| <= {half} and |z| <= 5 mm"
        )

    # node positions per frame [T, n*n, 3]
    nodes = np.empty((T, n * n, 3))
    if mechanics == "closed_form":
        for t in range(T):
            nodes[t] = fs.clamp_positions(motion, amount[t])
    elif mechanics == "sheet":
        if solve_every_frame:
            x = fs.solve(motion, 0.0)
            prev = 0.0
            for t in range(T):
                x = fs.continue_to(motion, amount[t], x, prev)
                prev = amount[t]
                nodes[t] = x
        else:
            keys = key_amounts * amax
            x = fs.solve(motion, 0.0)
            prev = 0.0
            corr = np.empty((key_poses, n * n, 3))
            for k, a in enumerate(keys):
                x = fs.continue_to(motion, a, x, prev)
                prev = a
                corr[k] = x - fs.clamp_positions(motion, a)
            step = between + 1
            for t in range(T):
                k = min(t // step, key_poses - 2)
                f = (t - k * step) / step
                nodes[t] = fs.clamp_positions(motion, amount[t]) + (1 - f) * corr[k] + f * corr[k + 1]
    else:
        raise TactoflowError(f"mechanics={mechanics!r} is not valid; use 'sheet' or 'closed_form'")

    grid = nodes.reshape(T, n, n, 3)
    X0 = fs.X0.reshape(n, n, 3)
    # taxel fields: finite differences on interior nodes, bilinear to taxel centres
    strain, curv, _ = grid_fields(grid.transpose(1, 2, 0, 3), X0[:, :, None, :].repeat(T, 2), h)  # [n-2, n-2, T, ...]
    tuv = taxel_offsets()  # [H, W, 2]
    strain_t = bilinear(strain, -half + h, h, tuv)  # [H, W, T, 2, 2]
    curv_t = bilinear(curv, -half + h, h, tuv)
    strain_t = np.moveaxis(strain_t, 2, 0).astype(np.float32)  # [T, H, W, 2, 2]
    curv_t = np.moveaxis(curv_t, 2, 0).astype(np.float32)
    press = np.zeros((T, H, W), np.float32)

    Wp = _bilinear_matrix(points[:, :2].astype(np.float64), n, h, -half)  # [N, n*n]
    Wt = _bilinear_matrix(tuv.reshape(-1, 2), n, h, -half)
    Wf = _bilinear_matrix(FIDUCIAL_UV, n, h, -half)
    th = np.deg2rad(orientation_deg)
    span = np.array([np.cos(th), np.sin(th)])
    Lb = half / max(abs(span[0]), abs(span[1])) - 1e-6
    cl_uv = np.linspace(-Lb, Lb, 41)[:, None] * span[None]
    Wc = _bilinear_matrix(cl_uv, n, h, -half)
    pts = np.empty((T, points.shape[0], 3), np.float32)
    tax = np.empty((T, H * W, 3), np.float32)
    fid = np.empty((T, 4, 3), np.float32)
    cl = np.empty((T, 41, 3), np.float32)
    w = points[:, 2:3].astype(np.float64)
    for t in range(T):
        nrm = _node_normals(grid[t]).reshape(-1, 3)
        pn = Wp @ nrm
        pn /= np.linalg.norm(pn, axis=1, keepdims=True)
        pts[t] = Wp @ nodes[t] + w * pn
        tax[t] = Wt @ nodes[t]
        fid[t] = Wf @ nodes[t]
        cl[t] = Wc @ nodes[t]

    sensor = sensor or SensorModel(seed=seed)
    adc, rest_adc = _sensor_frames(sensor, strain_t, curv_t, press, times, REST_FRAMES, noise_key=noise_key)
    jaw_angle = np.degrees(amount * 2 * sp_.clamp_half_span_mm)  # [T]
    patch = PatchPose(
        centre=np.zeros(3, np.float32),
        normal=np.array([0, 0, 1], np.float32),
        u=np.array([1, 0, 0], np.float32),
        v=np.array([0, 1, 0], np.float32),
        taxels=np.concatenate([tuv, np.zeros((H, W, 1))], -1).astype(np.float32),
        fiducials=np.column_stack([FIDUCIAL_UV, np.zeros(4)]).astype(np.float32),
    )
    zeros = np.zeros(T, np.float32)
    return Sequence(
        name=f"fabric/{motion}/orient{int(round(orientation_deg)):03d}",
        object="fabric",
        motion=motion,
        orientation_deg=float(orientation_deg),
        times=times,
        actuation=(2.0 * act - 1.0).astype(np.float32),
        key_pose=key_idx,
        is_key=is_key,
        canonical_points=points,
        points=pts,
        mesh_vertices=nodes.astype(np.float32),
        mesh_faces=_grid_faces(n),
        centreline=cl,
        patch=patch,
        taxels=tax.reshape(T, H, W, 3),
        fiducials=fid,
        strain=strain_t,
        curvature=curv_t,
        pressure=press,
        adc=adc,
        bend_angle_deg=jaw_angle.astype(np.float32) if motion == "bend" else zeros,
        twist_angle_deg=jaw_angle.astype(np.float32) if motion == "twist" else zeros,
        rest_adc=rest_adc,
        meta={
            "units": "mm, s, kPa, 1/mm",
            "seed": int(seed),
            "mechanics": mechanics,
            "max_amount": amax,
            "amount_unit": "1/mm curvature" if motion == "bend" else "rad/mm twist rate",
            "sheet": {k: getattr(sp_, k) for k in sp_.__dataclass_fields__},
            "sensor": sensor.p.to_dict(),
            "split": "train/val (fabric rig)",
        },
    )


def fabric_rig_sequences(
    motion: Literal["bend", "twist"] | None = None,
    orientations: int = 6,
    key_poses: int = 20,
    between: int = 8,
    seed: int = 0,
    points: np.ndarray | None = None,
    **kwargs,
) -> Iterator[Sequence]:
    """The training rig: for each motion (both when ``motion`` is None) and each of
    ``orientations`` clamp orientations evenly over [0, 180) deg, one :func:`fabric_sequence`.
    One patch (one ``SensorModel(seed)``) records them all, as on the real rig."""
    if not 1 <= orientations <= 36:
        raise TactoflowError(f"orientations={orientations} is out of range; use 1..36 (paper rig: >= 6)")
    motions = ("bend", "twist") if motion is None else (motion,)
    sensor = kwargs.pop("sensor", None) or SensorModel(seed=seed)
    for m in motions:
        for k in range(orientations):
            yield fabric_sequence(
                m, 180.0 * k / orientations, points, key_poses=key_poses, between=between, seed=seed, sensor=sensor, **kwargs
            )


# --- robots -------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RobotPreset:
    """How a robot body is actuated and where its patch sits (mesh coordinates, mm)."""

    name: str
    motion: Literal["bend", "twist"]
    mesh_file: str
    youngs_mpa: float = 0.5  # silicone elastomer (Elastosil M4601 / Dragon Skin class)
    density_kg_mm3: float = 1.1e-6
    fill: float = 1.0  # solid fraction of the bounding cross-section, for stiffness
    neutral_offset_mm: float = 0.0  # neutral line above the patch face (0: section centre)
    max_curvature: float = 0.0  # 1/mm, free (no gravity) intrinsic bend at full pressure
    max_twist_rate: float = 0.0  # rad/mm, free intrinsic twist at full pressure
    max_extension: float = 0.0  # axial strain at full pressure
    end_caps_mm: tuple[float, float] = (8.0, 5.0)  # passive lengths at base and tip
    patch_side: str = "-y"  # face the patch sits on by default
    bend_side: str = ""  # face bending goes towards (the strain-limiting layer); "" = patch_side
    max_pressure_kpa: float = 60.0
    procedural: str = ""  # a body of :data:`tactoflow.sim.bodies.BODIES` instead of mesh_file
    body: tuple = ()  # (name, value) pairs passed to the procedural body's builder (its defaults otherwise)


ROBOTS = {
    "pneunet_bending": RobotPreset(
        name="pneunet_bending", motion="bend", mesh_file="pneunet_bending.stl", fill=0.55,
        neutral_offset_mm=1.0, max_curvature=np.pi / 100.0, max_pressure_kpa=60.0,
    ),
    "soft_finger_twist": RobotPreset(
        name="soft_finger_twist", motion="twist", mesh_file="soft_finger.stl", fill=1.0,
        max_twist_rate=np.radians(120.0) / 90.0, max_extension=0.05, max_pressure_kpa=100.0,
    ),
    # procedural unseen robots (tactoflow.sim.bodies): the paper's two test actuators
    "pneunet": RobotPreset(
        name="pneunet", motion="bend", mesh_file="", procedural="pneunet", fill=0.6,
        neutral_offset_mm=1.0, max_curvature=np.pi / 110.0, max_pressure_kpa=50.0, end_caps_mm=(10.0, 6.0),
    ),
    "fibre_tube": RobotPreset(
        name="fibre_tube", motion="twist", mesh_file="", procedural="fibre_tube", fill=0.65,
        max_twist_rate=np.radians(150.0) / 97.0, max_extension=0.04, max_pressure_kpa=120.0, end_caps_mm=(8.0, 5.0),
    ),
}

#: Validation robots (``tactoflow sim robot-val``): the test robots' two kinds, a chambered bender and a
#: fibre-wound twisting tube, in other sizes, chamber counts, fibre windings and actuation ranges. They are
#: for choosing between pipelines, checkpoints and readouts without looking at the test robots; nothing is
#: trained on them.
ROBOTS_VAL = {
    "pneunet_val": RobotPreset(
        name="pneunet_val", motion="bend", mesh_file="", procedural="pneunet", fill=0.6, neutral_offset_mm=1.0,
        body=(("length_mm", 104.0), ("width_mm", 30.0), ("base_mm", 4.0), ("height_mm", 16.0), ("chambers", 7),
              ("caps_mm", (9.0, 6.0))),
        max_curvature=np.pi / 95.0, max_pressure_kpa=55.0, end_caps_mm=(9.0, 6.0),
    ),
    "fibre_tube_val": RobotPreset(
        name="fibre_tube_val", motion="twist", mesh_file="", procedural="fibre_tube", fill=0.6,
        body=(("length_mm", 100.0), ("radius_mm", 12.5), ("bore_mm", 7.5), ("fibres", 8), ("fibre_pitch_deg", 25.0)),
        max_twist_rate=np.radians(135.0) / 100.0, max_extension=0.035, max_pressure_kpa=110.0, end_caps_mm=(8.0, 5.0),
    ),
}


def load_robot_mesh(mesh_path, name: str | None = None):
    """Load and check a robot mesh: watertight, in millimetres, elongated. ``mesh_path``
    may also be a ``trimesh.Trimesh`` already in memory (a procedural body)."""
    import trimesh

    if isinstance(mesh_path, trimesh.Trimesh):
        mesh, path = mesh_path, name or "(procedural body)"
    else:
        path = Path(mesh_path)
        if not path.is_file():
            raise TactoflowError(f"robot mesh {path}: file not found; pass an existing STL/OBJ/PLY path")
        try:
            mesh = trimesh.load(path, force="mesh")
        except Exception as exc:  # trimesh raises many types for corrupt files
            raise TactoflowError(f"robot mesh {path}: could not be read as a mesh ({type(exc).__name__}: {exc})") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise TactoflowError(f"robot mesh {path}: no triangles; export the solid again")
    if not mesh.is_watertight:
        raise TactoflowError(f"robot mesh {path}: surface is open (not watertight); close it (e.g. trimesh fill_holes) first")
    ext = np.sort(mesh.extents)[::-1]
    if ext[0] < 10.0:
        raise TactoflowError(
            f"robot mesh {path}: longest side is {ext[0]:.3g}, too small for millimetres; was it exported in metres? scale by 1000"
        )
    if ext[0] > 2000.0:
        raise TactoflowError(f"robot mesh {path}: longest side is {ext[0]:.0f} mm; robots must be 10..2000 mm long")
    if ext[0] < 1.5 * ext[1]:
        raise TactoflowError(f"robot mesh {path}: not elongated (extents {ext.round(1)}); the rod model needs length >= 1.5 x width")
    if ext[1] < PATCH_SIZE_MM / 4:
        raise TactoflowError(f"robot mesh {path}: {ext[1]:.1f} mm wide, too narrow to carry the 30 mm patch")
    return mesh


def _axis_vec(side: str) -> np.ndarray:
    if len(side) != 2 or side[0] not in "+-" or side[1] not in "xyz":
        raise TactoflowError(f"patch_side={side!r} is not valid; use one of +x -x +y -y +z -z")
    v = np.zeros(3)
    v["xyz".index(side[1])] = 1.0 if side[0] == "+" else -1.0
    return v


def _wrap_patch(mesh, centre_s: float, base: np.ndarray, d3: np.ndarray, normal: np.ndarray, h: float,
                at_point: np.ndarray | None = None, angle_deg: float = 0.0):
    """Rest stencil points [H, W, 3, 3, 3], taxel centres [H, W, 3] and fiducials [4, 3] of a
    patch wrapped around the body's cross-section contour (u along the body, v around it;
    ``angle_deg`` turns the patch about its normal, u towards v: its rows then run along
    helices, laid out on the body's (axial, arc-length) coordinates).

    The patch centre is where the outward ``normal`` leaves the section, or, with
    ``at_point``, the contour point nearest to it; then ``normal`` becomes the contour's
    outward normal there. Also returns v [3], the centre [3], the normal [3] and the
    distance (mm) from ``at_point`` to the surface (0 without it)."""
    origin = base + centre_s * d3
    sec = mesh.section(plane_origin=origin, plane_normal=d3)
    if sec is None:
        raise TactoflowError("patch centre is off the robot body: the cross-section there is empty; move the patch onto the body")
    loops = [np.asarray(l, dtype=np.float64) for l in sec.discrete]
    # the outer loop, resampled at 0.1 mm; the patch centre is where the ray from the
    # section centre along the outward normal leaves the body
    if at_point is not None:
        loop = min(loops, key=lambda l: float(np.min(np.linalg.norm(l - at_point, axis=1))))
    else:
        loop = max(loops, key=lambda l: float(np.max(l @ normal)))
    if not np.allclose(loop[0], loop[-1]):
        loop = np.vstack([loop, loop[:1]])
    seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.arange(0.0, arc[-1], 0.1)
    loop = np.stack([np.interp(q, arc, loop[:, c]) for c in range(3)], -1)  # [P, 3]
    centroid = loop.mean(0)
    off = loop - centroid
    perp = np.linalg.norm(off - np.outer(off @ normal, normal) - np.outer(off @ d3, d3), axis=1)
    off_mm = 0.0
    if at_point is not None:
        dists = np.linalg.norm(loop - at_point, axis=1)
        k = int(np.argmin(dists))
        off_mm = float(dists[k])
        tang = loop[(k + 5) % len(loop)] - loop[(k - 5) % len(loop)]
        nrm_k = np.cross(tang, d3)
        nrm_k -= (nrm_k @ d3) * d3
        nrm_k /= max(np.linalg.norm(nrm_k), 1e-12)
        # outward: a step along it leaves the solid
        probe = loop[k] + 0.5 * nrm_k
        if _inside(mesh, probe[None])[0]:
            nrm_k = -nrm_k
        normal = nrm_k
    else:
        top = loop @ normal >= np.max(loop @ normal) - 0.05
        k = int(np.argmin(np.where(top, perp, np.inf)))
    # arc length around the loop, starting at the patch centre point
    loop = np.roll(loop, -k, axis=0)
    seg = np.linalg.norm(np.diff(np.vstack([loop, loop[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    perim = arc[-1]
    closed = np.vstack([loop, loop[:1]])
    v_dir = np.cross(normal, d3)
    if (closed[1] - closed[0]) @ v_dir < 0:  # walk the loop in +v
        closed = closed[::-1]
        seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])

    def around(v):  # v [...] arc length from centre (signed) -> point [..., 3]
        q = np.mod(v, perim)
        return np.stack([np.interp(q, arc, closed[:, c]) for c in range(3)], -1)

    if 2 * (PATCH_SIZE_MM / 2 + h) > perim:
        raise TactoflowError(f"robot cross-section perimeter {perim:.1f} mm is shorter than the 30 mm patch; use a thicker body")
    a = np.radians(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # patch (u, v) -> body (axial, arc)

    def place(uv):  # [..., 2] patch coordinates (mm) -> [..., 3] points on the body
        sa = uv @ rot.T
        return around(sa[..., 1]) + sa[..., 0][..., None] * d3

    stencil, taxels, fid = place(stencil_uv(h)), place(taxel_offsets()), place(FIDUCIAL_UV)
    return stencil, taxels, fid, v_dir, around(np.zeros(1))[0], normal, off_mm


def _inside(mesh, pts: np.ndarray) -> np.ndarray:
    from tactoflow.geometry.mesh import inside_mesh

    return inside_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(pts, np.float64))


def robot_sequences(
    robot: str = "pneunet_bending",
    mesh_path: str | Path | None = None,
    points: np.ndarray | None = None,  # [N, 3] canonical points (mesh frame); default: surface samples
    *,
    motion: Literal["bend", "twist"] | None = None,
    n_points: int = 20_000,
    key_poses: int = 20,
    between: int = 8,
    seed: int = 0,
    rate_hz: float = 200.0,
    sensor: SensorModel | None = None,
    gravity: tuple[float, float, float] = (0.0, -9.81, 0.0),
    assets_dir: str | Path | None = None,
    sweep: Literal["up", "up_down"] = "up",
    patch_side: str | None = None,
    patch_at: float | tuple[float, float, float] | None = None,
    noise_key: int | None = None,
    laminated: Literal["flat", "body"] = "body",
    patch_angle_deg: float = 0.0,
    direction: float = 1.0,
) -> Iterator[Sequence]:
    """Test sequences for a pneumatic robot: a pressure ramp through ``key_poses`` key poses.

    ``robot`` names a preset in :data:`ROBOTS` (its default mesh is looked up in
    ``assets_dir``, default ``../shared/assets/robots``) or ``"custom"`` with a ``mesh_path``
    and ``motion``. The body is a clamped Kirchhoff rod along its longest axis (base at the
    max-coordinate end), gravity along ``gravity``; the patch wraps the body's central
    cross-section on ``patch_side``. Yields one sequence (a generator, like the fabric rig).

    Patch placement (the user's choice; default: the preset's side, mid-length):
    ``patch_side`` one of ``+x -x +y -y +z -z`` (not the long axis); ``patch_at`` either
    a distance in mm from the base along the body, or a point (x, y, z) in mesh
    coordinates on the surface (the patch centre goes to the nearest surface point of the
    cross-section through it; more than 2 mm off the surface is an error).
    A preset with ``procedural`` builds its body with :mod:`tactoflow.sim.bodies`.

    ``patch_angle_deg`` (-90, 90]: the patch turned about its normal from u along the body
    (0) towards v; the cage and the patch frame turn with it.

    ``robot`` may also be a :class:`RobotPreset` itself (the beam rig's bodies).
    ``direction`` -1 runs the actuation the other way: a bend away from ``bend_side``, a
    twist of the other hand (the beam rig loads both ways, as the fabric rig does).

    ``laminated``: ``"body"`` (default): a patch laminated in the body's rest shape, which
    reads only the change of curvature from it; ``"flat"``: a patch made flat and wrapped
    onto the body, which reads the body's whole curvature, its rest shape's included, with
    calibration taking that curved rest as R0 (docs/sensor_model.md, section 2, "Rest curvature").
    """
    _check_seed(seed)
    if not (np.isfinite(patch_angle_deg) and -90.0 < patch_angle_deg <= 90.0):
        raise TactoflowError(f"patch_angle_deg={patch_angle_deg} is out of range; use -90 < DEG <= 90 (0: rows along the body)")
    if laminated not in ("flat", "body"):
        raise TactoflowError(f"laminated={laminated!r} is not one of 'flat' (patch made flat, wrapped on) or 'body'")
    if direction not in (1.0, -1.0):
        raise TactoflowError(f"direction={direction}; use 1 or -1")
    if isinstance(robot, RobotPreset):
        preset = robot
    elif robot in ROBOTS:
        preset = ROBOTS[robot]
    elif robot == "custom":
        if mesh_path is None or motion is None:
            raise TactoflowError("robot='custom' needs mesh_path and motion ('bend' or 'twist')")
        preset = RobotPreset(name=Path(mesh_path).stem, motion=motion, mesh_file=str(mesh_path),
                             max_curvature=np.pi / 100.0, max_twist_rate=np.radians(120.0) / 90.0)
    else:
        raise TactoflowError(f"robot={robot!r} is not known; use one of {sorted(ROBOTS)} or 'custom' with a mesh")
    if motion is not None and motion != preset.motion:
        preset = replace(preset, motion=motion, max_curvature=preset.max_curvature or np.pi / 100.0,
                         max_twist_rate=preset.max_twist_rate or np.radians(120.0) / 90.0)
    if mesh_path is None and preset.procedural:
        from tactoflow.sim.bodies import BODIES

        mesh_path = BODIES[preset.procedural](**dict(preset.body))
    elif mesh_path is None:
        root = Path(assets_dir) if assets_dir else Path(__file__).resolve().parents[3] / "shared" / "assets" / "robots"
        mesh_path = root / preset.mesh_file
    mesh = load_robot_mesh(mesh_path, name=preset.name)
    mesh_label = str(mesh_path) if isinstance(mesh_path, (str, Path)) else f"procedural:{preset.procedural or preset.name}"
    side = patch_side or preset.patch_side
    lo, hi = mesh.bounds
    axis = int(np.argmax(hi - lo))
    d3 = np.zeros(3)
    d3[axis] = -1.0  # from the base (max end) towards the tip
    nrm = _axis_vec(side)
    if abs(nrm[axis]) > 0:
        raise TactoflowError(f"patch_side={side!r} is the robot's long axis; pick a side face")
    bside = preset.bend_side or preset.patch_side
    bnrm = _axis_vec(bside)
    if abs(bnrm[axis]) > 0:
        raise TactoflowError(f"bend_side={bside!r} is the robot's long axis; pick a side face")
    length = float(hi[axis] - lo[axis])
    cross = [c for c in range(3) if c != axis]
    centre_cs = 0.5 * (lo + hi)
    bface = lo if bnrm.sum() < 0 else hi
    neutral = centre_cs.copy()
    if preset.neutral_offset_mm > 0:
        c = int(np.argmax(np.abs(bnrm)))
        neutral[c] = bface[c] - bnrm[c] * preset.neutral_offset_mm
    base = neutral.copy()
    base[axis] = hi[axis]
    d1 = bnrm.copy()  # bending goes towards the strain-limiting face
    d2 = np.cross(d3, d1)
    frame = np.stack([d1, d2, d3], axis=1)
    if preset.motion == "bend" and preset.max_curvature <= 0 or preset.motion == "twist" and preset.max_twist_rate <= 0:
        raise TactoflowError(f"robot {preset.name}: actuation range is zero; set max_curvature / max_twist_rate > 0")

    # stiffness from the cross-section box and fill fraction, E in N/mm^2 (= MPa)
    a, b = (hi - lo)[cross]
    e1, e2 = (np.abs(d1[cross]) @ [a, b]), (np.abs(d2[cross]) @ [a, b])  # extents along d1, d2
    E = preset.youngs_mpa * preset.fill
    G = E / 3.0
    I_1 = e2 * e1**3 / 12.0  # bending towards d1 (about d2) uses extent along d1
    I_2 = e1 * e2**3 / 12.0
    J = 0.141 * min(a, b) ** 3 * max(a, b)
    rp = RodParams(
        length_mm=length, stiffness=(E * I_2, E * I_1, G * J), mass_kg=float(mesh.volume * preset.density_kg_mm3),
        gravity=gravity, com_offset_mm=tuple(frame.T @ (mesh.center_mass - neutral) * np.array([1, 1, 0])),
    )
    rod = KirchhoffRod(rp, base, frame)

    # tracked points, mesh, patch
    if points is None:
        import trimesh

        pts0, _ = trimesh.sample.sample_surface(mesh, n_points, seed=int(seed) % (2**31))
        points = pts0.astype(np.float32)
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise TactoflowError(f"canonical points have shape {points.shape}; expected [N, 3]")
    h = 1.5
    at_point = None
    if patch_at is None:
        centre_s = 0.5 * length
    elif np.ndim(patch_at) == 0:
        centre_s = float(patch_at)
    else:
        at_point = np.asarray(patch_at, np.float64).reshape(-1)
        if at_point.shape != (3,) or not np.all(np.isfinite(at_point)):
            raise TactoflowError(f"patch_at={patch_at!r}; give a distance in mm from the base or a point x,y,z in mm")
        centre_s = float((at_point - base) @ d3)
    lim = PATCH_SIZE_MM / 2 + h
    if not lim <= centre_s <= length - lim:
        raise TactoflowError(
            f"patch centre at {centre_s:.1f} mm from the base is off the {length:.0f} mm body (the 30 mm patch needs "
            f"{lim:.1f}..{length - lim:.1f} mm); move it onto the body")
    stencil, taxels0, fid0, v_dir, pc, nrm, off_mm = _wrap_patch(mesh, centre_s, base, d3, nrm, h, at_point,
                                                                 angle_deg=float(patch_angle_deg))
    if at_point is not None and off_mm > 2.0:
        raise TactoflowError(
            f"patch point {at_point.round(1).tolist()} is {off_mm:.1f} mm off the surface of {preset.name}; "
            f"give a point on the surface (nearest: {pc.round(1).tolist()})")
    face = lo if nrm.sum() < 0 else hi
    centre_taxels = taxels0[H // 2 - 1 : H // 2 + 1, W // 2 - 1 : W // 2 + 1].reshape(-1, 3)  # [4, 3]
    dist = float(np.linalg.norm(centre_taxels.mean(0) - pc)) if at_point is not None else float(
        np.abs(centre_taxels @ nrm - face @ nrm).max())  # depth below the side's outer face
    if dist > 5.0:
        raise TactoflowError(f"patch on {side} of {preset.name} is {dist:.1f} mm off the surface; move it onto a face")

    maps = {
        "points": RodBodyMap(rod, points),
        "mesh": RodBodyMap(rod, mesh.vertices),
        "stencil": RodBodyMap(rod, stencil.reshape(-1, 3)),
        "taxels": RodBodyMap(rod, taxels0.reshape(-1, 3)),
        "fid": RodBodyMap(rod, fid0),
    }
    act, key_idx, is_key = actuation_schedule(key_poses, between, sweep)
    act = act * np.float32(direction)
    T = act.size
    times = sample_times(T, rate_hz)
    s_mid = rod.s_mid
    c0, c1 = preset.end_caps_mm
    ramp = np.clip(np.minimum((s_mid - c0) / 4.0, (length - c1 - s_mid) / 4.0), 0.0, 1.0)
    profile = ramp * ramp * (3 - 2 * ramp)  # smooth on/off at the passive end caps

    out = {k: np.empty((T, m.d.shape[0], 3), np.float32) for k, m in maps.items()}
    cl = np.empty((T, rod.s.size, 3), np.float32)
    bend = np.empty(T, np.float32)
    twist = np.empty(T, np.float32)
    kappa = None
    for t in range(T):
        kh = np.zeros((s_mid.size, 3))
        if preset.motion == "bend":
            kh[:, 1] = act[t] * preset.max_curvature * profile  # about d2: towards d1 (patch side)
        else:
            kh[:, 2] = act[t] * preset.max_twist_rate * profile
        stretch = 1.0 + act[t] * preset.max_extension * profile
        state = rod.solve(kh, stretch, kappa_init=kappa)
        kappa = state.kappa
        for k, m in maps.items():
            out[k][t] = m(state)
        cl[t] = state.r
        bend[t], twist[t] = bend_and_twist_deg(state)

    st_def = out["stencil"].reshape(T, H, W, 3, 3, 3)
    strain, curv, _ = fields_from_stencil(st_def, stencil[None].repeat(T, 0), h)
    _, curv_bonded, _ = fields_from_stencil(stencil, stencil, h)  # the body's own curvature at rest
    press = np.zeros((T, H, W), np.float32)
    sensor = sensor or SensorModel(seed=seed)
    # laminated flat and wrapped on, the patch reads the body's whole curvature (the rest frames
    # at zero pressure, hence R0, include the wrap); laminated in the body's rest shape, its
    # layers relax there and it reads the change of curvature from it. Strain is measured
    # from rest either way.
    felt = curv if laminated == "flat" else curv - curv_bonded[None]
    adc, rest_adc = _sensor_frames(sensor, strain, felt, press, times, REST_FRAMES,
                                   rest_index=int(np.argmin(np.abs(act))),  # zero pressure, either direction
                                   noise_key=noise_key)
    a = np.radians(patch_angle_deg)
    u_dir, v_dir = np.cos(a) * d3 + np.sin(a) * v_dir, -np.sin(a) * d3 + np.cos(a) * v_dir
    patch = PatchPose(
        centre=pc.astype(np.float32), normal=nrm.astype(np.float32), u=u_dir.astype(np.float32),
        v=v_dir.astype(np.float32), taxels=taxels0.astype(np.float32), fiducials=fid0.astype(np.float32),
    )
    yield Sequence(
        name=f"robot/{preset.name}/{preset.motion}",
        object=preset.name,
        motion=preset.motion,
        orientation_deg=0.0,
        times=times,
        actuation=act,
        key_pose=key_idx,
        is_key=is_key,
        canonical_points=points,
        points=out["points"],
        mesh_vertices=out["mesh"],
        mesh_faces=np.asarray(mesh.faces, dtype=np.int32),
        centreline=cl,
        patch=patch,
        taxels=out["taxels"].reshape(T, H, W, 3),
        fiducials=out["fid"],
        strain=strain,
        curvature=curv,
        pressure=press,
        adc=adc,
        bend_angle_deg=bend,
        twist_angle_deg=twist,
        rest_adc=rest_adc,
        meta={
            "units": "mm, s, kPa, 1/mm",
            "seed": int(seed),
            "mesh": mesh_label,
            "patch_side": side,
            "patch_at_mm_from_base": centre_s,
            "laminated": laminated,
            "patch_angle_deg": float(patch_angle_deg),
            "patch_rest_curvature_per_mm": np.asarray(curv_bonded, np.float64).mean(axis=(0, 1)).round(5).tolist(),
            "pressure_kpa_max": preset.max_pressure_kpa,
            "pressure_kpa": (act * preset.max_pressure_kpa).tolist(),
            "rod": {"length_mm": length, "stiffness_Nmm2": rp.stiffness, "mass_kg": rp.mass_kg, "n_segments": rp.n_segments,
                    "gravity_m_s2": [float(v) for v in gravity]},
            "sensor": sensor.p.to_dict(),
            "split": "test (unseen robot)",
        },
    )
