"""A simulated tactile patch: raw ADC frames at the sensor's rate, no hardware needed.

The frames come from a simple closed-form sensor model (a travelling press and a slow
bend across a 10x10 Velostat grid, read through the same voltage divider as the
firmware). The physical simulation (``tactoflow.sim``) replaces it where present.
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
        seed: int = param(0, "random seed (per-channel spread and noise)")
        start_time_ns: int = param(0, "device epoch for host stamps when not realtime (0 = now)")

    def start(self, ctx) -> None:
        self._rng = np.random.default_rng(self.params.seed)
        p = self.params
        self._r0 = p.r_rest_ohm * (1 + 0.08 * self._rng.standard_normal((p.rows, p.cols)))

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
            ctx.emit("raw", RawFrame(patch_id=p.patch_id, seq=i & 0xFFFFFFFF, device_time_us=int(round(i * period * 1e6)),
                                     host_time_ns=host_ns, adc=self.frame(i)))
            i += 1


STAGES = (SimPatch,)
