"""Calibration and denoising of tactile frames (paper, "Flexible Array Sensor Design").

``calibrate``: ADC counts -> resistance through the voltage divider, per-channel
two-point correction, baseline R0 from the first frames at rest (or a file), output
the normalised change (R0 - R) / R0: 0 at rest, towards 1 under pressure.
``iir_lowpass``: a Butterworth low-pass per taxel (paper: 8-12 Hz cut-off).
``median``: the 3x3 spatial median.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import ndimage, signal

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.stage import Kind, Port, Stage, param

ADC_MAX = 4095


def adc_to_resistance(adc: np.ndarray, r_ref_ohm: float, divider: str = "sensor_high") -> np.ndarray:
    """12-bit counts -> sensor resistance (ohm) for the divider the firmware reads.

    ``sensor_high``: Vcc - R_sensor - node - R_ref - GND, so counts = 4095 * R_ref / (R_ref + R)
    and R = R_ref * (4095 / counts - 1). ``sensor_low`` swaps the two resistors.
    Counts are clipped to [1, 4094] so a railed channel gives a finite resistance.
    """
    c = np.clip(np.asarray(adc, np.float64), 1.0, ADC_MAX - 1.0)
    if divider == "sensor_high":
        return r_ref_ohm * (ADC_MAX / c - 1.0)
    return r_ref_ohm * c / (ADC_MAX - c)


def load_calibration(path: str) -> dict[str, np.ndarray]:
    """A calibration file: JSON with optional ``gain``, ``offset``, ``r0_ohm`` (H x W lists)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise TactoflowError(f"calibration file {p} not found; record one with `tactoflow calibrate` or leave calibration_file empty") from None
    except json.JSONDecodeError as e:
        raise TactoflowError(f"calibration file {p} is not valid JSON ({e}); re-create it") from None
    return {k: np.asarray(v, np.float64) for k, v in doc.items() if k in ("gain", "offset", "r0_ohm")}


class Calibrate(Stage):
    name = "calibrate"
    kind = Kind.FILTER
    summary = "ADC counts -> resistance (two-point, voltage divider) -> (R0 - R) / R0 per taxel"
    inputs = (Port("raw", RawFrame.type_name, "raw ADC frames of one or more patches"),)
    outputs = (Port("out", TactileFrame.type_name, "normalised resistance change, 0 at rest"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        r_ref_ohm: float = param(10_000.0, "reference resistor of the divider (ohm)", minimum=1.0)
        divider: Literal["sensor_high", "sensor_low"] = param("sensor_high", "which side of the divider the Velostat taxel sits on")
        baseline_frames: int = param(50, "frames at rest averaged into the per-channel baseline R0 (ignored with a calibration file that has r0_ohm)", minimum=1)
        calibration_file: str = param("", "JSON with per-channel gain/offset (two-point) and r0_ohm; empty = ideal divider")
        clip: float = param(1.0, "clip the output to [-clip, clip]", minimum=0.0)

    def start(self, ctx) -> None:
        self._cal = load_calibration(self.params.calibration_file) if self.params.calibration_file else {}
        self._acc: dict[int, list[np.ndarray]] = {}
        self._r0: dict[int, np.ndarray] = {}
        if "r0_ohm" in self._cal:
            self._fixed_r0 = self._cal["r0_ohm"]
        else:
            self._fixed_r0 = None

    def process(self, port: str, msg: RawFrame, ctx) -> None:
        counts = msg.adc.astype(np.float64)
        if "gain" in self._cal:
            counts = counts * self._cal["gain"] + self._cal.get("offset", 0.0)
        r = adc_to_resistance(counts, self.params.r_ref_ohm, self.params.divider)
        r0 = self._fixed_r0 if self._fixed_r0 is not None else self._r0.get(msg.patch_id)
        if r0 is None:
            acc = self._acc.setdefault(msg.patch_id, [])
            acc.append(r)
            ctx.count("baseline_frames")
            if len(acc) == self.params.baseline_frames:
                self._r0[msg.patch_id] = r0 = np.median(np.stack(acc), axis=0)
                del self._acc[msg.patch_id]
                ctx.log(f"patch {msg.patch_id}: baseline R0 from {len(acc)} frames, median {np.median(r0):.0f} ohm")
            return
        if r0.shape != r.shape:
            raise TactoflowError(f"patch {msg.patch_id}: frame is {r.shape} but the baseline is {r0.shape}; fix the calibration file")
        out = np.clip((r0 - r) / r0, -self.params.clip, self.params.clip).astype(np.float32)
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.host_time_ns, values=out, seq=msg.seq))


class IIRLowPass(Stage):
    name = "iir_lowpass"
    kind = Kind.FILTER
    summary = "Butterworth low-pass per taxel (paper: 8-12 Hz cut-off), state kept per patch"
    inputs = (Port("in", TactileFrame.type_name, "tactile frames"),)
    outputs = (Port("out", TactileFrame.type_name, "low-passed tactile frames"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        cutoff_hz: float = param(10.0, "cut-off frequency (Hz)", live=True, minimum=0.01)
        sample_rate_hz: float = param(200.0, "frame rate of the input (Hz)", minimum=1.0)
        order: int = param(2, "filter order", minimum=1, maximum=8)

    def start(self, ctx) -> None:
        self._design()
        self._zi: dict[int, np.ndarray] = {}

    def _design(self) -> None:
        nyq = self.params.sample_rate_hz / 2
        if self.params.cutoff_hz >= nyq:
            raise TactoflowError(f"iir_lowpass: cutoff_hz {self.params.cutoff_hz} must be below half the sample rate ({nyq} Hz)")
        self._sos = signal.butter(self.params.order, self.params.cutoff_hz, fs=self.params.sample_rate_hz, output="sos")

    def on_param_change(self, name: str) -> None:
        self._design()
        self._zi = {}  # restart from the next frame, steady-state initialised

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        x = msg.values.reshape(1, -1).astype(np.float64)  # [1, H*W]
        zi = self._zi.get(msg.patch_id)
        if zi is None or zi.shape[-1] != x.shape[1]:
            zi = signal.sosfilt_zi(self._sos)[:, :, None] * x[0][None, None, :]  # [S, 2, H*W]
        y, self._zi[msg.patch_id] = signal.sosfilt(self._sos, x, axis=0, zi=zi)
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.time_ns, seq=msg.seq, stale=msg.stale,
                                     values=y.reshape(msg.values.shape).astype(np.float32)))


class MedianFilter(Stage):
    name = "median"
    kind = Kind.FILTER
    summary = "spatial median filter (paper: 3x3)"
    inputs = (Port("in", TactileFrame.type_name, "tactile frames"),)
    outputs = (Port("out", TactileFrame.type_name, "median-filtered tactile frames"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        size: int = param(3, "window size (odd)", minimum=1, maximum=15)
        mode: Literal["nearest", "reflect", "mirror", "constant"] = param("nearest", "border handling")

    def start(self, ctx) -> None:
        if self.params.size % 2 == 0:
            raise TactoflowError(f"median: size must be odd, got {self.params.size}")

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        out = ndimage.median_filter(msg.values, size=self.params.size, mode=self.params.mode)
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.time_ns, seq=msg.seq, stale=msg.stale, values=out))


STAGES = (Calibrate, IIRLowPass, MedianFilter,)
