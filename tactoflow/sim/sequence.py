"""What a simulated recording is: the :class:`Sequence` container and its timing schedule.

A sequence is one motion of one object: the paper's 20 key poses densified to a
continuous ~160-frame sequence (paper, "Training platform on compliant substrate" and
"Frame Interpolation"), with the raw 10x10 ADC frames the patch would have produced.
Millimetres, seconds, float32 unless a name says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tactoflow.errors import TactoflowError

H = W = 10  # taxel grid (rows x columns)
PATCH_SIZE_MM = 30.0  # the paper's 3 x 3 cm patch
TAXEL_PITCH_MM = PATCH_SIZE_MM / W  # 3 mm electrode pitch


@dataclass(frozen=True)
class PatchPose:
    """Where the patch sits on the undeformed body (rest frame, mm).

    Attributes:
        centre: [3] patch centre on the body surface.
        normal: [3] unit outward normal (away from the body, through the TPU cover).
        u: [3] unit tangent along taxel columns (column index j grows along +u).
        v: [3] unit tangent along taxel rows (row index i grows along +v); u x v = normal.
        taxels: [H, W, 3] rest taxel centres on the surface (wrapped onto the body).
        fiducials: [4, 3] rest patch corners (the four fiducial markers), order
            (-u,-v), (+u,-v), (+u,+v), (-u,+v).
    """

    centre: np.ndarray  # [3]
    normal: np.ndarray  # [3]
    u: np.ndarray  # [3]
    v: np.ndarray  # [3]
    taxels: np.ndarray  # [H, W, 3]
    fiducials: np.ndarray  # [4, 3]

    def frame(self) -> np.ndarray:
        """[3, 3] rotation whose columns are (u, v, normal): patch-local -> body coordinates."""
        return np.stack([self.u, self.v, self.normal], axis=1).astype(np.float32)


@dataclass
class Sequence:
    """One simulated motion sequence with ground truth and raw sensor frames.

    Shapes: T frames, N tracked points, V mesh vertices, F faces, M centreline samples,
    H x W taxels.

    Attributes:
        name: e.g. ``"fabric/bend/orient030"``.
        object: ``"fabric"`` or the robot name.
        motion: ``"bend"`` or ``"twist"``.
        orientation_deg: clamp / axis orientation in the body's rest frame (fabric), 0 for robots.
        times: [T] float64 seconds (sensor sample times, 200-500 Hz).
        actuation: [T] float32 in [0, 1], the actuation fraction (clamp angle or pressure);
            in [-1, 0] for a robot run the other way (the beam rig's ``direction=-1``).
        key_pose: [T] int32 index of the key pose at or before this frame (0..K-1).
        is_key: [T] bool, True on the K key-pose frames.
        canonical_points: [N, 3] tracked points at rest (e.g. canonical Gaussian centres).
        points: [T, N, 3] the same points deformed, temporally corresponded.
        mesh_vertices: [T, V, 3] deformed surface mesh; ``mesh_faces`` [F, 3] int32.
        centreline: [T, M, 3] body centreline (rod neutral line / fabric span line).
        patch: rest :class:`PatchPose`.
        taxels: [T, H, W, 3] deformed taxel centres; ``fiducials`` [T, 4, 3].
        strain: [T, H, W, 2, 2] Green-Lagrange surface strain in the patch (u, v) frame.
        curvature: [T, H, W, 2, 2] surface curvature tensor (1/mm) in the patch frame,
            sign: positive where the patch is on the convex side (``-n . d2x``).
        pressure: [T, H, W] external contact pressure on the patch (kPa).
        adc: [T, H, W] uint16 raw 12-bit frames, exactly what the ESP32 sends.
        bend_angle_deg: [T] tip-vs-base bending angle; ``twist_angle_deg`` [T] likewise.
        rest_adc: [R, H, W] uint16 frames recorded at rest just before the motion, from the
            same simulated patch (the host's per-channel baseline R0 comes from these).
        meta: free-form metadata (units, parameters, seed, sensor parameters).
    """

    name: str
    object: str
    motion: str
    orientation_deg: float
    times: np.ndarray  # [T]
    actuation: np.ndarray  # [T]
    key_pose: np.ndarray  # [T]
    is_key: np.ndarray  # [T]
    canonical_points: np.ndarray  # [N, 3]
    points: np.ndarray  # [T, N, 3]
    mesh_vertices: np.ndarray  # [T, V, 3]
    mesh_faces: np.ndarray  # [F, 3]
    centreline: np.ndarray  # [T, M, 3]
    patch: PatchPose
    taxels: np.ndarray  # [T, H, W, 3]
    fiducials: np.ndarray  # [T, 4, 3]
    strain: np.ndarray  # [T, H, W, 2, 2]
    curvature: np.ndarray  # [T, H, W, 2, 2]
    pressure: np.ndarray  # [T, H, W]
    adc: np.ndarray  # [T, H, W]
    bend_angle_deg: np.ndarray  # [T]
    twist_angle_deg: np.ndarray  # [T]
    rest_adc: np.ndarray | None = None  # [R, H, W] uint16 frames at rest before the motion (for R0)
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.times.shape[0])

    @property
    def displacements(self) -> np.ndarray:
        """[T, N, 3] point displacements from rest (what cage-label extraction consumes)."""
        return self.points - self.canonical_points[None]


def actuation_schedule(
    key_poses: int = 20,
    between: int = 8,
    sweep: str = "up",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Actuation fraction per frame: K key poses evenly spanning [0, 1], ``between`` frames
    interpolated between neighbours (paper: 20 key poses, 8-16 interpolated frames).

    ``sweep="up"`` ramps 0 -> 1; ``"up_down"`` ramps 0 -> 1 -> 0 (shows sensor hysteresis).

    Returns:
        actuation [T] float32, key_pose [T] int32, is_key [T] bool.
    """
    if not 2 <= key_poses <= 200:
        raise TactoflowError(f"key_poses={key_poses} is out of range; use 2..200")
    if not 0 <= between <= 64:
        raise TactoflowError(f"between={between} is out of range; use 0..64 (paper: 8-16)")
    if sweep not in ("up", "up_down"):
        raise TactoflowError(f"sweep={sweep!r} is not valid; use 'up' or 'up_down'")
    keys = np.linspace(0.0, 1.0, key_poses)
    if sweep == "up_down":
        keys = np.concatenate([keys, keys[-2::-1]])
    step = between + 1
    t = np.arange((keys.size - 1) * step + 1)
    k = np.minimum(t // step, keys.size - 2)
    frac = (t - k * step) / step
    frac[-1] = 1.0
    act = keys[k] + (keys[k + 1] - keys[k]) * frac
    key_idx = np.where(frac >= 1.0, k + 1, k)
    is_key = (t % step) == 0
    # key-pose index modulo the ramp (up_down revisits the same poses)
    key_idx = np.where(key_idx >= key_poses, 2 * (key_poses - 1) - key_idx, key_idx)
    return act.astype(np.float32), key_idx.astype(np.int32), is_key


def sample_times(n_frames: int, rate_hz: float = 200.0, t0: float = 0.0) -> np.ndarray:
    """[T] float64 sample times at the firmware's scan rate (paper: 200-500 Hz)."""
    if not 200.0 <= rate_hz <= 500.0:
        raise TactoflowError(f"rate_hz={rate_hz} is out of range; the ESP32 patch scans at 200..500 Hz")
    return t0 + np.arange(n_frames, dtype=np.float64) / rate_hz


def taxel_offsets() -> np.ndarray:
    """[H, W, 2] taxel centre coordinates (u, v) in mm relative to the patch centre."""
    c = (np.arange(W) - (W - 1) / 2.0) * TAXEL_PITCH_MM  # -13.5 .. 13.5
    r = (np.arange(H) - (H - 1) / 2.0) * TAXEL_PITCH_MM
    uu, vv = np.meshgrid(c, r)  # [H, W]
    return np.stack([uu, vv], axis=-1)
