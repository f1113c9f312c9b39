"""A simulated tactile patch: raw ADC frames at the sensor's rate, no hardware needed.

``model: physical`` (the demo's default): a looping simulated scene of ``tactoflow.sim``
(the fabric rig, a procedural robot, any robot mesh or the wallet press) through the full
Velostat patch model (crosstalk, spread, drift, hysteresis, 12-bit divider readout),
streamed with its state carried across loops. It starts with ``rest_s`` at rest, so the
calibrate stage's baseline R0 sees the patch unloaded, as on the real rig.

``model: simple``: the original closed-form field (a travelling press and a slow bend
read through the voltage divider); kept bit-identical for the golden recordings.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tactoflow.messages import RawFrame
from tactoflow.stage import Kind, Port, Stage, param

ADC_MAX = 4095


def simple_pressure_field(t: float, rows: int, cols: int, pattern: str) -> np.ndarray:
    """A smooth, periodic load map [rows, cols] in [0, 1] at time t (s)."""
    yy, xx = np.mgrid[0:rows, 0:cols].astype(np.float64)
    yy /= max(rows - 1, 1)
    xx /= max(cols - 1, 1)
    if pattern == "press":
        cx, cy = 0.5 + 0.3 * np.cos(2 * np.pi * 0.25 * t), 0.5 + 0.3 * np.sin(2 * np.pi * 0.25 * t)
        amp = 0.5 * (1 - np.cos(2 * np.pi * 0.5 * t))
        return amp * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 0.12**2))
    if pattern == "bend":
        amp = 0.5 * (1 - np.cos(2 * np.pi * 0.2 * t))
        return amp * (0.6 + 0.4 * np.cos(np.pi * (xx - 0.5)))
    # twist: opposite corners load in anti-phase
    amp = np.sin(2 * np.pi * 0.2 * t)
    return np.clip(0.5 + 0.5 * amp * (xx - 0.5) * (yy - 0.5) * 4, 0, 1)


class SimPatch(Stage):
    name = "sim_patch"
    kind = Kind.SOURCE
    summary = "simulated 10x10 Velostat patch: raw ADC frames at 200-500 Hz (no hardware)"
    outputs = (Port("raw", RawFrame.type_name, "raw 12-bit ADC frames, as the ESP32 sends them"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        rate_hz: float = param(200.0, "frame rate (Hz); the patch runs at 200-500 Hz", minimum=1.0, maximum=2000.0)
        patch_id: int = param(0, "patch id (I2C address) stamped on every frame", minimum=0, maximum=255)
        rows: int = param(10, "taxel rows", minimum=1, maximum=64)
        cols: int = param(10, "taxel columns", minimum=1, maximum=64)
        pattern: Literal["press", "bend", "twist"] = param("press", "the load pattern")
        frames: int = param(0, "stop after this many frames (0 = run until stopped)", minimum=0)
        realtime: bool = param(True, "pace frames at rate_hz; false = as fast as possible (device clock still advances at rate_hz)")
        r_ref_ohm: float = param(10_000.0, "divider reference resistor (ohm)", minimum=1.0)
        r_rest_ohm: float = param(20_000.0, "taxel resistance at rest (ohm)", minimum=1.0)
        noise: float = param(0.004, "relative resistance noise (std)", live=True, minimum=0.0)
        seed: int = param(0, "random seed (per-channel spread and noise)", minimum=0, maximum=2**32 - 1)
        start_time_ns: int = param(0, "device epoch for host stamps when not realtime (0 = now)")
        model: Literal["simple", "physical"] = param(
            "simple", "simple: closed-form field (golden data); physical: a tactoflow.sim scene through the Velostat model")
        scene: Literal["fabric", "pneunet-bend", "finger-twist", "robot", "wallet"] = param(
            "fabric", "physical: the simulated scene to loop (robot needs robot_mesh)")
        motion: Literal["bend", "twist"] = param("bend", "physical, fabric or robot: bend or twist")
        orientation_deg: float = param(30.0, "physical, fabric: clamp axis orientation (deg)", minimum=0.0, maximum=179.999)
        robot_mesh: str = param("", "physical, robot: watertight robot mesh in mm (e.g. ../shared/assets/robots/soft_finger.stl)",
                                 reads="file")
        period_s: float = param(4.0, "physical: seconds per actuation cycle (full range and back)", minimum=0.5, maximum=600.0)
        rest_s: float = param(0.5, "physical: seconds at rest before the first cycle (calibration baseline)", minimum=0.0, maximum=60.0)
        key_poses: int = param(8, "physical: key poses solved for the cycle (more: slower start)", minimum=2, maximum=40)

    def start(self, ctx) -> None:
        p = self.params
        if p.model == "physical":
            self._start_physical(ctx)
            return
        self._rng = np.random.default_rng(self.params.seed)
        self._r0 = p.r_rest_ohm * (1 + 0.08 * self._rng.standard_normal((p.rows, p.cols)))

    # --- physical model -------------------------------------------------------------------
    def _start_physical(self, ctx) -> None:
        from tactoflow.errors import TactoflowError
        from tactoflow.sim.catalogue import SimOptions, generate
        from tactoflow.sim.sensor import SensorModel, SensorParams

        p = self.params
        if (p.rows, p.cols) != (10, 10):
            raise TactoflowError(f"sim_patch model=physical simulates the 10x10 patch; set rows: 10, cols: 10 (got {p.rows}x{p.cols})")
        if not 200.0 <= p.rate_hz <= 500.0:
            raise TactoflowError(f"sim_patch model=physical: rate_hz={p.rate_hz} is out of range; the patch scans at 200..500 Hz")
        o = SimOptions(seed=p.seed, points=16, key_poses=p.key_poses, between=8, rate_hz=p.rate_hz, r_ref_ohm=p.r_ref_ohm,
                       motion=p.motion if p.scene in ("fabric", "robot") else None,
                       orientation_deg=p.orientation_deg if p.scene == "fabric" else None,
                       robot=p.robot_mesh or None,
                       extra={"sweep": "across"})  # the fabric rig's monotone -max..+max sweep: the stage cycles it
        seq = next(generate(p.scene, o)).sequence
        act = seq.actuation.astype(np.float64)  # [T] monotone: -1..1 (fabric) or 0..1
        if np.any(np.diff(act) <= 0):
            raise TactoflowError("sim_patch model=physical: the scene's actuation is not monotone (internal error)")
        self._symmetric = act[0] < 0
        self._act = act
        self._fields = (seq.strain.astype(np.float64), seq.curvature.astype(np.float64), seq.pressure.astype(np.float64))
        self._sensor = SensorModel(SensorParams(r_ref_ohm=p.r_ref_ohm), seed=p.seed)
        self._state = self._sensor.new_state(0.0)
        self._n_rest = int(round(p.rest_s * p.rate_hz))
        self._buf: list[np.ndarray] = []
        ctx.log(f"physical patch: {seq.name}, {act.size} solved frames, cycle {p.period_s:g} s, rest {p.rest_s:g} s")

    def actuation_at(self, i: int) -> float:
        """Actuation of frame i: rest, then a cosine cycle over the scene's range."""
        p = self.params
        k = i - self._n_rest
        if k < 0:
            return 0.0
        phase = 2 * np.pi * (k / p.rate_hz) / p.period_s
        return float(np.sin(phase)) if self._symmetric else float(0.5 * (1 - np.cos(phase)))

    def _fields_at(self, a: np.ndarray):
        x = np.interp(a, self._act, np.arange(self._act.size))
        j = np.minimum(np.floor(x).astype(int), self._act.size - 2)
        f = (x - j)[:, None, None]
        out = []
        for F in self._fields:
            ff = f.reshape(f.shape + (1,) * (F.ndim - 3))
            out.append((1 - ff) * F[j] + ff * F[j + 1])
        return out

    def physical_frames(self, i0: int, n: int) -> np.ndarray:
        """[n, 10, 10] uint16 frames i0..i0+n-1 (call in order: the patch state carries on)."""
        p = self.params
        idx = np.arange(i0, i0 + n)
        a = np.array([self.actuation_at(int(i)) for i in idx])
        strain, curv, press = self._fields_at(a)
        return self._sensor.simulate(strain, curv, press, idx / p.rate_hz, self._state)

    def _next_physical(self, i: int) -> np.ndarray:
        if not self._buf:
            self._buf = list(self.physical_frames(i, 20))
        return self._buf.pop(0)

    def frame(self, i: int) -> np.ndarray:
        p = self.params
        t = i / p.rate_hz
        load = simple_pressure_field(t, p.rows, p.cols, p.pattern)
        r = self._r0 / (1 + 4.0 * load) * (1 + p.noise * self._rng.standard_normal(load.shape))
        return np.clip(np.rint(ADC_MAX * p.r_ref_ohm / (p.r_ref_ohm + r)), 0, ADC_MAX).astype(np.uint16)

    def run(self, ctx) -> None:
        p = self.params
        period = 1.0 / p.rate_hz
        t0 = time.perf_counter()
        host0 = p.start_time_ns or time.time_ns()
        i = 0
        while not ctx.stopping.is_set() and (p.frames == 0 or i < p.frames):
            if p.realtime:
                delay = t0 + i * period - time.perf_counter()
                if delay > 0:
                    ctx.stopping.wait(delay)
                host_ns = time.time_ns()
            else:
                host_ns = host0 + int(round(i * period * 1e9))
            adc = self._next_physical(i) if p.model == "physical" else self.frame(i)
            ctx.emit("raw", RawFrame(patch_id=p.patch_id, seq=i & 0xFFFFFFFF, device_time_us=int(round(i * period * 1e6)),
                                     host_time_ns=host_ns, adc=adc))
            i += 1


STAGES = (SimPatch,)
