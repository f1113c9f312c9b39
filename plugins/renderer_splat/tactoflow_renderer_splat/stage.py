"""The renderer's pipeline stages: `render_splat`, `splat_sequence` and `web_panel`.

- `render_splat` (filter): GaussianState -> rendered Image + CameraInfo of the same time,
  from an orbit camera whose azimuth, elevation, distance, FOV and exposure are live.
- `splat_sequence` (source): a canonical splat (3DGS PLY, or sampled from a mesh) bent
  over time in closed form, for demos before a trained deformer exists.
- `web_panel` (sink): a loopback-only web page with the latest image and sliders for
  every live parameter of the node (see :mod:`tactoflow_renderer_splat.web_panel`).

Heavy imports (numba kernels, torch, gsplat, trimesh) happen in ``start()``, so listing
the plugins stays fast.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import CameraInfo, GaussianState, Image, now_ns
from tactoflow.stage import Kind, Port, Stage, param

from .png import to_rgb8
from .web_panel import WebPanel

_MESH_SUFFIXES = (".stl", ".obj", ".off", ".glb", ".gltf")


def load_object(path: str, units: str, *, count: int = 20_000, color=(0.8, 0.8, 0.8), interior_fraction: float = 0.3,
                seed: int = 0):
    """A canonical splat from a 3DGS PLY (units mm or m) or sampled from a mesh file
    (`count` Gaussians, `interior_fraction` of them inside the volume)."""
    p = Path(path)
    if not p.is_file():
        raise TactoflowError(f"object file {path} not found; pass a 3DGS .ply or a mesh (.stl, .obj), "
                             "e.g. ../shared/assets/robots/pneunet_bending.stl")
    if p.suffix.lower() in _MESH_SUFFIXES:
        from tactoflow.geometry.mesh import load_mesh, mesh_to_gaussians

        g, _summary = mesh_to_gaussians(load_mesh(p, units=units), count, color=tuple(color),
                                        interior_fraction=interior_fraction, seed=seed)
        return g
    from tactoflow.geometry.ply import read_ply

    if units not in ("auto", "mm", "m"):
        raise TactoflowError(f"object {path}: units={units!r} is for meshes; a 3DGS PLY is in 'mm' or 'm'")
    return read_ply(p, units="mm" if units == "auto" else units)


@contextmanager
def _numba_threads(n: int):
    """numba's thread count set to n (0: left alone) for the block, then the caller's again: the
    count belongs to the calling thread, and an offline run (eval, bench, tests) calls every
    stage from one thread."""
    if not n:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(before)


class RenderSplat(Stage):
    name = "render_splat"
    kind = Kind.FILTER
    summary = "render Gaussians (3DGS rasterizer: cpu/numba, cuda/gsplat, torch reference) to an RGB image + camera"
    inputs = (Port("gaussians", GaussianState.type_name,
                   "deformed Gaussians; the full splat in-process, or centres only with `object` set"),)
    outputs = (
        Port("image", Image.type_name, "the rendered view (rgb8)"),
        Port("camera", CameraInfo.type_name, "intrinsics and camera-to-world pose of that image (same time)"),
    )

    @dataclass(frozen=True, kw_only=True)
    class Params:
        backend: Literal["auto", "cpu", "cuda", "reference"] = param(
            "auto", "rasterizer: cpu (numba), cuda (gsplat), reference (slow torch), auto = cuda if present else cpu")
        object: str = param("", "canonical 3DGS PLY for messages that carry only centres (empty: need the full splat)",
                             reads="file")
        object_units: Literal["mm", "m"] = param("mm", "units of the `object` PLY's coordinates")
        width: int = param(640, "image width (px)", minimum=1, maximum=1600)
        height: int = param(400, "image height (px)", minimum=1, maximum=1000)
        azimuth: float = param(30.0, "orbit azimuth about +z (deg, 0 = from +x)", live=True, minimum=-360.0, maximum=360.0)
        elevation: float = param(20.0, "orbit elevation above the x-y plane (deg)", live=True, minimum=-90.0, maximum=90.0)
        distance: float = param(200.0, "camera distance from the target (mm)", live=True, minimum=1.0, maximum=5000.0)
        target: tuple[float, float, float] = param((0.0, 0.0, 0.0), "orbit centre (mm, world)")
        fov: float = param(50.0, "vertical field of view (deg)", live=True, minimum=5.0, maximum=150.0)
        near: float = param(1.0, "near clip distance (mm)", minimum=1e-3)
        far: float = param(1.0e5, "far clip distance (mm)", minimum=1e-3)
        exposure: float = param(0.0, "exposure in stops: radiance x 2**exposure", live=True, minimum=-8.0, maximum=8.0)
        background: tuple[float, float, float] = param((0.0, 0.0, 0.0), "background RGB in [0, 1]")
        threads: int = param(0, "CPU backend threads (numba); 0 = numba's default (all cores)", minimum=0, maximum=256)
        max_fps: float = param(0.0, "render at most this many frames per second of data time (message stamps), dropping (and counting) the rest; 0 = all",
                               live=True, minimum=0.0)
        frame_id: str = param("camera", "frame id of the image and camera messages")

    def start(self, ctx) -> None:
        from . import render
        from .cuda import cuda_available

        p = self.params
        self._render = render
        if p.backend == "auto":
            self._backend = "cuda" if cuda_available() else "cpu"
        elif p.backend == "cuda" and not cuda_available():
            raise TactoflowError("render_splat backend=cuda: no CUDA device or gsplat here; "
                                 "`pip install gsplat` on a CUDA machine, or set backend: cpu")
        else:
            self._backend = p.backend
        if p.threads:
            import numba

            if p.threads > numba.config.NUMBA_NUM_THREADS:
                raise TactoflowError(f"render_splat threads={p.threads} exceeds numba's pool of "
                                     f"{numba.config.NUMBA_NUM_THREADS}; set NUMBA_NUM_THREADS or lower threads")
        self._canonical = load_object(p.object, p.object_units) if p.object else None
        self.camera()  # impossible settings (near >= far, ...) fail here, not on the first frame
        self._next_due: int | None = None  # data time (ns) of the next frame max_fps lets through
        if self._backend == "cpu":
            self._warm_up()
        ctx.log(f"rendering {p.width}x{p.height} with the {self._backend} backend")

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) the CPU kernels now, before the sources start,
        so the first frame of a fresh install is not seconds late."""
        from .camera import Camera
        from .synthetic import random_gaussians

        g = random_gaussians(8, seed=0)
        self._render(g, Camera.orbit(distance=50.0, width=16, height=16), backend="cpu")

    def camera(self):
        """The Camera for the current (possibly live-changed) parameters."""
        from .camera import Camera

        p = self.params
        return Camera.orbit(azimuth_deg=p.azimuth, elevation_deg=p.elevation, distance=p.distance, target=p.target,
                            width=p.width, height=p.height, fov_y_deg=p.fov, near=p.near, far=p.far,
                            exposure=p.exposure)

    def _gaussians(self, msg: GaussianState):
        if msg.gaussians is not None:
            return msg.gaussians
        if self._canonical is None:
            raise TactoflowError(f"render_splat: the GaussianState on '{msg.frame_id}' carries only centres; "
                                 "set render_splat.object to the canonical PLY (or send the full splat in-process)")
        means = np.asarray(msg.means, np.float32)
        if means.shape != self._canonical.means.shape:
            raise TactoflowError(f"render_splat: {means.shape[0]} centres but the object {self.params.object} has "
                                 f"{self._canonical.n} Gaussians; pass the PLY the propagator was built from")
        return self._canonical.with_means(means)

    def process(self, port: str, msg: GaussianState, ctx) -> None:
        p = self.params
        if p.max_fps > 0:
            # by data time, not wall time: live, the two agree; replayed at any rate or evaluated
            # offline, the same frames are rendered every run (tactoflow eval's SSIM frames)
            now = int(msg.time_ns)
            period = int(round(1e9 / p.max_fps))  # ns
            due = self._next_due
            if due is not None and now < due - period:  # before the last rendered frame: a looped replay, a clock step
                due = None
            if due is not None and now < due:
                ctx.count("dropped_max_fps")
                return
            # The long-run rate stays <= max_fps; a frame half a period late may still catch up.
            self._next_due = now + period if due is None else max(due + period, now + period // 2)
        g = self._gaussians(msg)
        cam = self.camera()
        with _numba_threads(p.threads if self._backend == "cpu" else 0):
            frame = self._render(g, cam, self._backend, background=p.background)
        if frame.n_invalid:
            ctx.count("invalid_gaussians", frame.n_invalid)
        ctx.emit("image", Image(time_ns=msg.time_ns, rgb=to_rgb8(frame.rgb), frame_id=p.frame_id))
        ctx.emit("camera", CameraInfo(time_ns=msg.time_ns, width=cam.width, height=cam.height, K=cam.K,
                                      camera_to_world=cam.camera_to_world, frame_id=p.frame_id))
        ctx.count("rendered")


class SplatSequence(Stage):
    name = "splat_sequence"
    kind = Kind.SOURCE
    summary = "a splat (3DGS PLY or sampled from a mesh) bent over time in closed form: a deforming robot, no network"
    outputs = (Port("gaussians", GaussianState.type_name, "the bent Gaussians (full splat in-process)"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        object: str = param(description="3DGS .ply, or a mesh (.stl, .obj) sampled into Gaussians at start", reads="file")
        units: Literal["auto", "mm", "cm", "m", "in"] = param(
            "auto", "file units; a PLY takes mm (auto) or m, a mesh any (auto guesses from its size)")
        count: int = param(20_000, "Gaussians sampled from a mesh (ignored for a PLY)", minimum=1, maximum=2_000_000)
        color: tuple[float, float, float] = param((0.85, 0.48, 0.28), "RGB of Gaussians sampled from a mesh")
        interior_fraction: float = param(0.3, "share of a mesh's Gaussians sampled inside its volume (0 = surface only, "
                                         "the best look)", minimum=0.0, maximum=0.99)
        rate_hz: float = param(30.0, "frames per second", minimum=0.1, maximum=1000.0)
        frames: int = param(0, "frames to emit, 0 = until stopped", minimum=0)
        realtime: bool = param(True, "pace frames at rate_hz (false: as fast as consumers take them)")
        bend_deg: float = param(90.0, "tip angle at full bend (deg)", live=True, minimum=-360.0, maximum=360.0)
        period_s: float = param(4.0, "seconds per bend-and-release cycle (0 = hold the full bend)", live=True,
                                minimum=0.0)
        along: Literal["auto", "x", "y", "z"] = param("auto", "the body's long axis (auto: longest extent)")
        toward: Literal["auto", "x", "y", "z"] = param("auto", "the axis the tip curls toward (auto: thinnest extent)")
        sign: Literal[1, -1] = param(1, "curl toward +toward (1) or -toward (-1)")
        centre: bool = param(True, "move the object so its bounding-box centre is at the origin before bending")
        shading: float = param(0.7, "Lambert shading of Gaussians sampled from a mesh, 0 = flat colour "
                               "(a PLY's trained colours are kept as they are)", minimum=0.0, maximum=1.0)
        light: tuple[float, float, float] = param((0.4, -0.6, 1.0), "direction towards the light (world)")

    def start(self, ctx) -> None:
        from .bend import bend_frame

        p = self.params
        g = load_object(p.object, p.units, count=p.count, color=p.color, interior_fraction=p.interior_fraction)
        self._shaded = p.shading > 0 and Path(p.object).suffix.lower() in _MESH_SUFFIXES
        if self._shaded:
            from .sh import C0

            self._base_rgb = np.clip(0.5 + C0 * g.sh[:, 0].astype(np.float64), 0.0, 1.0)  # [N, 3]
            if not np.linalg.norm(p.light) > 0:
                raise TactoflowError("splat_sequence light=(0, 0, 0); pass a direction such as (0.4, -0.6, 1)")
        if p.centre and g.n:
            g = g.with_means(g.means - 0.5 * (g.means.min(0) + g.means.max(0)))
        self._g = g
        self._frame = bend_frame(g.means, p.along, p.toward, float(p.sign))
        ctx.log(f"loaded {g.n} Gaussians from {p.object}; bending along {'xyz'[self._frame.along]} "
                f"toward {'+-'[p.sign < 0]}{'xyz'[self._frame.toward]}")

    def angle_at(self, t: float) -> float:
        """Tip angle (deg) at time t (s): a smooth 0 -> bend_deg -> 0 cycle."""
        p = self.params
        if p.period_s <= 0:
            return p.bend_deg
        return p.bend_deg * 0.5 * (1.0 - math.cos(2.0 * math.pi * t / p.period_s))

    def run(self, ctx) -> None:
        from .bend import bend, shade

        p = self.params
        t0 = time.monotonic()
        i = 0
        while not ctx.stopping.is_set() and (p.frames == 0 or i < p.frames):
            t = i / p.rate_hz  # the animation follows the frame index: the same frames every run
            if p.realtime:
                wait = t0 + t - time.monotonic()
                if wait > 0 and ctx.stopping.wait(wait):
                    break
            g = bend(self._g, self._frame, self.angle_at(t))
            if self._shaded:
                g = shade(g, self._base_rgb, np.asarray(p.light), p.shading)
            ctx.emit("gaussians", GaussianState(time_ns=now_ns(), means=g.means, frame_id="object", gaussians=g))
            i += 1
        ctx.count("frames", i)


STAGES = (RenderSplat, SplatSequence, WebPanel)
