"""A pinhole camera in millimetres, placed by orbiting a target (the live view's controls).

Conventions are those of the INRIA 3DGS rasterizer and gsplat: the camera frame is
OpenCV's (x right, y down, z forward), `world_to_camera` maps world mm to camera mm, and
pixel (col, row) has its centre at (col + 0.5, row + 0.5) in the image plane, so the
principal point of a centred camera is exactly (W / 2, H / 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tactoflow.errors import TactoflowError

MAX_RESOLUTION = 8192  # pixels per side; beyond this a frame is a mistake, not a request


@dataclass(frozen=True, kw_only=True)
class Camera:
    """A pinhole camera: image size, vertical field of view, clip planes, exposure and pose.

    Attributes:
        width, height: image size in pixels, each in [1, 8192].
        world_to_camera: [4, 4] float64 rigid transform, world mm -> camera mm (OpenCV frame).
        fov_y_deg: vertical field of view in degrees, in (0, 180); fx = fy (square pixels).
        near, far: clip distances along the optical axis, mm; Gaussians whose centre is
            outside [near, far] are culled (the INRIA/gsplat frustum test).
        exposure: photographic exposure in stops: the rendered radiance is scaled by
            2 ** exposure before the background is added and the image is clipped to [0, 1].
    """

    width: int = 640
    height: int = 400
    world_to_camera: np.ndarray = field(default_factory=lambda: np.eye(4))  # [4, 4]
    fov_y_deg: float = 50.0
    near: float = 1.0
    far: float = 1.0e5
    exposure: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TactoflowError(f"Camera.{name}={v!r} is not an integer; pass a pixel count in [1, {MAX_RESOLUTION}]")
            if not 1 <= int(v) <= MAX_RESOLUTION:
                raise TactoflowError(
                    f"Camera.{name}={v} is outside [1, {MAX_RESOLUTION}]; pick a resolution such as 640x400 or 1600x1000"
                )
        if not (math.isfinite(self.fov_y_deg) and 0.0 < self.fov_y_deg < 180.0):
            raise TactoflowError(f"Camera.fov_y_deg={self.fov_y_deg} is outside (0, 180); use e.g. 50")
        if not (math.isfinite(self.near) and self.near > 0.0):
            raise TactoflowError(f"Camera.near={self.near} must be a positive distance in mm; use e.g. 1.0")
        if not (self.far > self.near):  # also rejects NaN; far may be +inf
            raise TactoflowError(f"Camera.far={self.far} must be greater than near={self.near}")
        if not math.isfinite(self.exposure):
            raise TactoflowError(f"Camera.exposure={self.exposure} must be a finite number of stops; use 0 for none")
        m = np.asarray(self.world_to_camera, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise TactoflowError("Camera.world_to_camera must be a finite [4, 4] matrix; build one with Camera.orbit(...)")
        rot = m[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0:
            raise TactoflowError("Camera.world_to_camera[:3, :3] is not a rotation; build the pose with Camera.orbit(...)")
        m = m.copy()
        m.setflags(write=False)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "world_to_camera", m)

    @classmethod
    def orbit(
        cls,
        *,
        azimuth_deg: float = 0.0,
        elevation_deg: float = 20.0,
        distance: float = 200.0,
        target: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        up: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0),
        width: int = 640,
        height: int = 400,
        fov_y_deg: float = 50.0,
        near: float = 1.0,
        far: float = 1.0e5,
        exposure: float = 0.0,
    ) -> "Camera":
        """A camera `distance` mm from `target`, looking at it, placed by azimuth about `up`
        (0 deg on the world +x side, counter-clockwise) and elevation above the plane normal to `up`."""
        target = np.asarray(target, dtype=np.float64).reshape(3)
        up = np.asarray(up, dtype=np.float64).reshape(3)
        values = (azimuth_deg, elevation_deg, distance, *target, *up)
        if not all(math.isfinite(float(v)) for v in values):
            raise TactoflowError("Camera.orbit: azimuth, elevation, distance, target and up must be finite numbers")
        if not distance > 0.0:
            raise TactoflowError(f"Camera.orbit: distance={distance} must be positive (mm from the target)")
        up_n = np.linalg.norm(up)
        if up_n == 0.0:
            raise TactoflowError("Camera.orbit: up=(0, 0, 0); pass a direction such as (0, 0, 1)")
        up = up / up_n
        # An orthonormal basis (e1, e2, up) of the world; azimuth turns in the e1-e2 plane.
        # For up = +z this is (x, y, z): azimuth 0 looks from the +x side.
        ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = ref - ref.dot(up) * up
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(up, e1)
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        offset = distance * (math.cos(el) * (math.cos(az) * e1 + math.sin(az) * e2) + math.sin(el) * up)
        position = target + offset
        forward = -offset / distance  # [3] camera +z
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:  # looking straight along up: keep the azimuth's sense
            right = -math.sin(az) * e1 + math.cos(az) * e2
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)  # camera +y
        rot = np.stack([right, down, forward])  # [3, 3] rows = camera axes in world
        m = np.eye(4)
        m[:3, :3] = rot
        m[:3, 3] = -rot @ position
        return cls(width=width, height=height, world_to_camera=m, fov_y_deg=fov_y_deg, near=near, far=far, exposure=exposure)

    @property
    def fy(self) -> float:
        """Focal length in pixels (fx == fy)."""
        return 0.5 * self.height / math.tan(math.radians(self.fov_y_deg) / 2.0)

    @property
    def fx(self) -> float:
        return self.fy

    @property
    def cx(self) -> float:
        return 0.5 * self.width

    @property
    def cy(self) -> float:
        return 0.5 * self.height

    @property
    def K(self) -> np.ndarray:
        """[3, 3] intrinsics, pixel centres at +0.5 (gsplat convention)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def position(self) -> np.ndarray:
        """[3] camera centre in world mm."""
        rot, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return -rot.T @ t

    @property
    def camera_to_world(self) -> np.ndarray:
        """[4, 4] inverse of world_to_camera."""
        return np.linalg.inv(self.world_to_camera)
