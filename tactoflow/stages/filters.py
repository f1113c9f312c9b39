"""Calibration and denoising of tactile frames (paper, "Flexible Array Sensor Design").

``calibrate``: ADC counts -> resistance through the voltage divider, per-channel
two-point correction, baseline R0 from a calibration file (`tactoflow calibrate`) or
the first frames at rest, output the normalised change (R0 - R) / R0: 0 at rest,
towards 1 under pressure. The formulas are in :func:`adc_to_resistance` and
``docs/sensor_path.md``.
``iir_lowpass``: a Butterworth low-pass per taxel (paper: 8-12 Hz cut-off), designed
for the nominal or the measured frame rate.
``median``: the 3x3 spatial median.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import ndimage, signal

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.stage import Kind, Port, Stage, param

ADC_MAX = 4095
CALIBRATION_FORMAT = "tactoflow-calibration"
CALIBRATION_VERSION = 1
#: divider settings a calibration file records; the stage must use the same ones
DIVIDER_KEYS = ("r_ref_ohm", "vcc_v", "vref_v", "divider")


def adc_to_resistance(adc: np.ndarray, r_ref_ohm: float, divider: str = "sensor_high", *,
                      vcc_v: float = 3.3, vref_v: float = 3.3) -> np.ndarray:
    """12-bit counts [H, W] -> sensor resistance [H, W] (ohm) for the divider the firmware reads.

    The ADC gives ``V = vref_v * counts / 4095`` (``vref_v``: the ADC's full-scale
    voltage); the divider is fed by ``vcc_v``. With ``x = V / vcc_v``:

    - ``sensor_high`` (Vcc - R - node - R_ref - GND): ``x = R_ref / (R_ref + R)``, so
      ``R = R_ref * (1 / x - 1)``; ratiometric (vref = vcc) this is ``R_ref * (4095 / counts - 1)``.
    - ``sensor_low`` (the two swapped): ``x = R / (R_ref + R)``, so ``R = R_ref * x / (1 - x)``.

    ``x`` is clipped to [1/4095, 4094/4095] so a railed channel gives a finite resistance.
    """
    x = np.asarray(adc, np.float64) * (vref_v / (ADC_MAX * vcc_v))
    x = np.clip(x, 1.0 / ADC_MAX, (ADC_MAX - 1.0) / ADC_MAX)
    if divider == "sensor_high":
        return r_ref_ohm * (1.0 / x - 1.0)
    return r_ref_ohm * x / (1.0 - x)


def resistance_to_adc(r_ohm: np.ndarray, r_ref_ohm: float, divider: str = "sensor_high", *,
                      vcc_v: float = 3.3, vref_v: float = 3.3) -> np.ndarray:
    """The ideal (unrounded) counts of a resistance: the inverse of :func:`adc_to_resistance`."""
    r = np.asarray(r_ohm, np.float64)
    x = r_ref_ohm / (r_ref_ohm + r) if divider == "sensor_high" else r / (r_ref_ohm + r)
    return x * vcc_v * ADC_MAX / vref_v


def two_point(counts_a: np.ndarray, r_a_ohm: float, counts_b: np.ndarray, r_b_ohm: float, *, r_ref_ohm: float,
              divider: str = "sensor_high", vcc_v: float = 3.3, vref_v: float = 3.3) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel gain and offset [H, W] from two known loads.

    Every channel reads ``counts_a`` [H, W] with a known resistance ``r_a_ohm`` in place of
    its taxel, and ``counts_b`` with ``r_b_ohm``. With ``e = resistance_to_adc(r)`` the
    ideal counts, ``gain = (e_b - e_a) / (counts_b - counts_a)`` and
    ``offset = e_a - gain * counts_a``; the stage then converts ``gain * counts + offset``.
    """
    ca, cb = np.asarray(counts_a, np.float64), np.asarray(counts_b, np.float64)
    if ca.shape != cb.shape or ca.ndim != 2:
        raise TactoflowError(f"two-point calibration: reading shapes {ca.shape} and {cb.shape}; both must be the same [H, W]")
    flat = np.argwhere(np.abs(cb - ca) < 0.5)
    if len(flat):
        r, c = flat[0]
        raise TactoflowError(f"two-point calibration: channel (row {r}, col {c}) reads the same for {r_a_ohm:g} and "
                             f"{r_b_ohm:g} ohm; use two loads further apart or check that channel's wiring")
    kw = dict(divider=divider, vcc_v=vcc_v, vref_v=vref_v)
    ea, eb = resistance_to_adc(r_a_ohm, r_ref_ohm, **kw), resistance_to_adc(r_b_ohm, r_ref_ohm, **kw)
    gain = (eb - ea) / (cb - ca)
    return gain, ea - gain * ca


@dataclass
class PatchCalibration:
    """What a calibration file holds for one patch (arrays [H, W]; None = not calibrated)."""

    gain: np.ndarray | None = None
    offset: np.ndarray | None = None
    r0_ohm: np.ndarray | None = None
    dead: tuple[tuple[int, int], ...] = ()


@dataclass
class Calibration:
    """A calibration file: per-patch data plus the divider settings it was captured with."""

    patches: dict[int, PatchCalibration]
    settings: dict[str, Any]
    #: applies to a patch id not listed in ``patches`` (files written by hand, flat layout)
    default: PatchCalibration | None = None

    def for_patch(self, patch_id: int) -> PatchCalibration | None:
        return self.patches.get(patch_id, self.default)

    def to_json(self) -> dict[str, Any]:
        def arr(a):
            return None if a is None else np.asarray(a, np.float64).tolist()

        doc: dict[str, Any] = {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, **self.settings, "patches": {}}
        for pid, pc in sorted(self.patches.items()):
            entry = {k: arr(getattr(pc, k)) for k in ("gain", "offset", "r0_ohm") if getattr(pc, k) is not None}
            entry["dead"] = [list(d) for d in pc.dead]
            doc["patches"][str(pid)] = entry
        return doc

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")


def _patch_from_json(doc: dict, where: str) -> PatchCalibration:
    out = PatchCalibration()
    shapes = set()
    for key in ("gain", "offset", "r0_ohm"):
        if doc.get(key) is not None:
            a = np.asarray(doc[key], np.float64)
            if a.ndim != 2 or not np.all(np.isfinite(a)):
                raise TactoflowError(f"{where}: '{key}' must be an H x W list of finite numbers; re-create the file with `tactoflow calibrate`")
            if key == "r0_ohm" and np.any(a <= 0):
                raise TactoflowError(f"{where}: 'r0_ohm' has values <= 0 ohm; re-capture the baseline at rest")
            setattr(out, key, a)
            shapes.add(a.shape)
    if len(shapes) > 1:
        raise TactoflowError(f"{where}: gain/offset/r0_ohm have different shapes {sorted(shapes)}; re-create the file")
    out.dead = tuple((int(r), int(c)) for r, c in doc.get("dead", ()))
    return out


def _read_json(p: Path, kind: str, make: str, command: str) -> Any:
    """The JSON document of a ``kind`` file ("calibration", "sensitivity"), with one-line errors naming
    how to ``make`` one and the ``command`` that re-creates a broken one."""
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise TactoflowError(f"{kind} file {p} not found; {make} or leave {kind}_file empty") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TactoflowError(f"{kind} file {p} is not valid JSON ({type(e).__name__}); re-create it with "
                             f"`{command}`") from None


def _patch_entries(doc: dict, where: str):
    """(patch id, entry) of a file's ``patches`` object; a key that is not an integer is an error."""
    for pid, entry in (doc.get("patches") or {}).items():
        try:
            key = int(pid)
        except ValueError:
            raise TactoflowError(f"{where}: patch key {pid!r} is not an integer patch id") from None
        yield key, entry


def load_calibration(path: str) -> Calibration:
    """Read a calibration file (JSON, never pickle): ``patches: {id: {gain, offset, r0_ohm, dead}}``.

    A flat file with top-level ``gain``/``offset``/``r0_ohm`` (H x W lists) applies to every patch.
    """
    p = Path(path)
    doc = _read_json(p, "calibration", "record one with `tactoflow calibrate`", "tactoflow calibrate")
    if not isinstance(doc, dict):
        raise TactoflowError(f"calibration file {p}: expected a JSON object; re-create it with `tactoflow calibrate`")
    if doc.get("format", CALIBRATION_FORMAT) != CALIBRATION_FORMAT or doc.get("version", 1) != CALIBRATION_VERSION:
        raise TactoflowError(f"calibration file {p}: format {doc.get('format')!r} version {doc.get('version')!r}, "
                             f"expected {CALIBRATION_FORMAT!r} version {CALIBRATION_VERSION}; re-create it with `tactoflow calibrate`")
    settings = {k: doc[k] for k in DIVIDER_KEYS if k in doc}
    patches = {key: _patch_from_json(entry, f"calibration file {p}, patch {key}")
               for key, entry in _patch_entries(doc, f"calibration file {p}")}
    flat = {k: doc[k] for k in ("gain", "offset", "r0_ohm", "dead") if k in doc}
    default = _patch_from_json(flat, f"calibration file {p}") if flat else None
    return Calibration(patches=patches, settings=settings, default=default)


SENSITIVITY_FORMAT = "tactoflow-sensitivity"
SENSITIVITY_VERSION = 1


def _hw_map(value, where: str, key: str) -> np.ndarray:
    a = np.asarray(value, np.float64)
    if a.ndim != 2 or not np.all(np.isfinite(a)):
        raise TactoflowError(f"{where}: '{key}' must be an H x W list of finite numbers; re-create the file with "
                             "`tactoflow equilibrate`")
    return a


def load_sensitivity(path: str | Path, *, need_map: bool = True) -> dict[str, Any]:
    """Read a `tactoflow equilibrate` file (JSON): ``press_kpa``, ``reference``, ``patches: {id: {response,
    sensitivity}}`` with H x W lists. ``response``: the patch's calibrated output (R0 - R) / R0 under the
    press; ``sensitivity``: that over the reference patch's (absent in a reference file itself). With
    ``need_map`` every patch must have a sensitivity (what the calibrate stage divides by)."""
    p = Path(path)
    doc = _read_json(p, "sensitivity", "make one with `tactoflow equilibrate PRESS.mcap --reference REF.json -o FILE.json`",
                     "tactoflow equilibrate")
    if not isinstance(doc, dict) or doc.get("format") != SENSITIVITY_FORMAT or doc.get("version") != SENSITIVITY_VERSION:
        got = (doc.get("format"), doc.get("version")) if isinstance(doc, dict) else type(doc).__name__
        raise TactoflowError(f"sensitivity file {p}: {got} is not {SENSITIVITY_FORMAT!r} version {SENSITIVITY_VERSION}; "
                             "re-create it with `tactoflow equilibrate`")
    patches = {}
    for key, entry in _patch_entries(doc, f"sensitivity file {p}"):
        where = f"sensitivity file {p}, patch {key}"
        if not isinstance(entry, dict) or "response" not in entry:
            raise TactoflowError(f"{where}: no 'response'; re-create the file with `tactoflow equilibrate`")
        got = {"response": _hw_map(entry["response"], where, "response")}
        if entry.get("sensitivity") is not None:
            sens = _hw_map(entry["sensitivity"], where, "sensitivity")
            if sens.shape != got["response"].shape or np.any(sens <= 0):
                raise TactoflowError(f"{where}: 'sensitivity' must be positive and the shape of 'response'; "
                                     "re-create the file with `tactoflow equilibrate`")
            got["sensitivity"] = sens
        elif need_map:
            raise TactoflowError(f"{where}: a reference response without a sensitivity map; equilibrate this patch "
                                 f"against it (`tactoflow equilibrate PRESS.mcap --reference {p} -o FILE.json`)")
        patches[key] = got
    if not patches:
        raise TactoflowError(f"sensitivity file {p} lists no patches; re-create it with `tactoflow equilibrate`")
    try:
        press = float(doc["press_kpa"])
    except (KeyError, TypeError, ValueError):
        raise TactoflowError(f"sensitivity file {p}: no numeric 'press_kpa'; re-create it with `tactoflow equilibrate`") from None
    return {"press_kpa": press, "reference": doc.get("reference"), "patches": patches,
            "settings": {k: doc[k] for k in DIVIDER_KEYS if k in doc}}


class Calibrate(Stage):
    name = "calibrate"
    kind = Kind.FILTER
    summary = "ADC counts -> resistance (two-point, voltage divider, Vref) -> (R0 - R) / R0 per taxel"
    inputs = (Port("raw", RawFrame.type_name, "raw ADC frames of one or more patches"),)
    outputs = (Port("out", TactileFrame.type_name, "normalised resistance change (R0 - R) / R0, 0 at rest"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        r_ref_ohm: float = param(10_000.0, "reference resistor of the divider (ohm)", minimum=1.0)
        divider: Literal["sensor_high", "sensor_low"] = param("sensor_high", "which side of the divider the Velostat taxel sits on")
        vcc_v: float = param(3.3, "supply voltage across the divider (V)", minimum=0.01)
        vref_v: float = param(3.3, "ADC full-scale voltage (V); = vcc_v for a ratiometric ADC", minimum=0.01)
        baseline_frames: int = param(50, "frames at rest averaged into the per-channel baseline R0 (ignored for patches whose calibration file has r0_ohm)", minimum=1)
        calibration_file: str = param("", "JSON from `tactoflow calibrate`: per-channel gain/offset (two-point) and r0_ohm; empty = ideal divider",
                                       reads="file")
        clip: float = param(1.0, "clip the output to [-clip, clip]", minimum=0.0)
        sensitivity_file: str = param("", "JSON from `tactoflow equilibrate`: each taxel's sensitivity relative to the patch the "
                                          "checkpoints were fitted with; the output is divided by it (empty: that patch)",
                                      reads="file")

    def start(self, ctx) -> None:
        p = self.params
        self._sens = ({pid: e["sensitivity"] for pid, e in load_sensitivity(p.sensitivity_file)["patches"].items()}
                      if p.sensitivity_file else None)  # patch id -> [H, W] map
        self._cal = load_calibration(p.calibration_file) if p.calibration_file else None
        if self._cal is not None:
            for key, value in self._cal.settings.items():
                if value != getattr(p, key):
                    raise TactoflowError(f"calibration file {p.calibration_file} was captured with {key}={value!r} but this "
                                         f"stage has {key}={getattr(p, key)!r}; set {key}: {value!r} or re-run `tactoflow calibrate`")
        self._acc: dict[int, list[np.ndarray]] = {}
        self._r0: dict[int, np.ndarray] = {}
        self._pc: dict[int, PatchCalibration | None] = {}
        self._kw = dict(divider=p.divider, vcc_v=p.vcc_v, vref_v=p.vref_v)

    def _patch(self, patch_id: int, ctx) -> PatchCalibration | None:
        if patch_id not in self._pc:
            pc = self._cal.for_patch(patch_id) if self._cal is not None else None
            self._pc[patch_id] = pc
            if pc is not None and pc.r0_ohm is not None:
                self._r0[patch_id] = pc.r0_ohm
            elif self._cal is not None:
                ctx.log(f"patch {patch_id}: no r0_ohm in {self.params.calibration_file}; "
                        f"taking the baseline from the first {self.params.baseline_frames} frames")
        return self._pc[patch_id]

    def resistance(self, adc: np.ndarray, pc: PatchCalibration | None) -> np.ndarray:
        """Counts [H, W] -> ohm [H, W] with this stage's two-point correction and divider."""
        counts = adc.astype(np.float64)
        if pc is not None and pc.gain is not None:
            if pc.gain.shape != counts.shape:
                raise TactoflowError(f"frame is {counts.shape} but the calibration gain is {pc.gain.shape}; "
                                     "use the calibration file of this patch")
            counts = counts * pc.gain + (pc.offset if pc.offset is not None else 0.0)
        return adc_to_resistance(counts, self.params.r_ref_ohm, **self._kw)

    def process(self, port: str, msg: RawFrame, ctx) -> None:
        pc = self._patch(msg.patch_id, ctx)
        r = self.resistance(msg.adc, pc)
        r0 = self._r0.get(msg.patch_id)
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
        y = (r0 - r) / r0
        if self._sens is not None:
            sens = self._sens.get(msg.patch_id)
            if sens is None:
                raise TactoflowError(f"patch {msg.patch_id} has no sensitivity map in {self.params.sensitivity_file} (it lists "
                                     f"{sorted(self._sens)}); equilibrate this patch too (`tactoflow equilibrate`)")
            if sens.shape != y.shape:
                raise TactoflowError(f"patch {msg.patch_id}: frame is {y.shape} but the sensitivity map is "
                                     f"{sens.shape}; use the sensitivity file of this patch")
            y = y / sens
        out = np.clip(y, -self.params.clip, self.params.clip).astype(np.float32)
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.host_time_ns, values=out, seq=msg.seq))


class IIRLowPass(Stage):
    name = "iir_lowpass"
    kind = Kind.FILTER
    summary = "Butterworth low-pass per taxel (paper: 8-12 Hz cut-off), state kept per patch and channel"
    inputs = (Port("in", TactileFrame.type_name, "tactile frames"),)
    outputs = (Port("out", TactileFrame.type_name, "low-passed tactile frames"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        cutoff_hz: float = param(10.0, "cut-off frequency (Hz)", live=True, minimum=0.01)
        sample_rate_hz: float = param(200.0, "frame rate of the input (Hz); with measure_rate only reported against", minimum=1.0)
        order: int = param(2, "filter order", minimum=1, maximum=8)
        measure_rate: bool = param(False, "design for the rate measured from the first measure_frames timestamps of each patch "
                                          "(median interval); those frames are held, then filtered and emitted")
        measure_frames: int = param(20, "frames per patch used to measure the rate", minimum=3)

    def start(self, ctx) -> None:
        self._rate: dict[int, float] = {}  # measured rate per patch
        self._sos_cache: dict[float, np.ndarray] = {}
        self._held: dict[int, list[TactileFrame]] = {}
        self._zi: dict[int, np.ndarray] = {}
        if not self.params.measure_rate:
            self._sos = self._design(self.params.sample_rate_hz)

    def _design(self, rate_hz: float) -> np.ndarray:
        nyq = rate_hz / 2
        if self.params.cutoff_hz >= nyq:
            raise TactoflowError(f"iir_lowpass: cutoff_hz {self.params.cutoff_hz} must be below half the sample rate ({nyq:g} Hz)")
        if rate_hz not in self._sos_cache:
            self._sos_cache[rate_hz] = signal.butter(self.params.order, self.params.cutoff_hz, fs=rate_hz, output="sos")
        return self._sos_cache[rate_hz]

    def set_param(self, name: str, value: Any) -> Any:
        old = self.params
        try:
            return super().set_param(name, value)
        except TactoflowError:
            self.params = old  # a refused cut-off leaves the running filter as it was
            raise

    def on_param_change(self, name: str) -> None:
        old = self._sos_cache
        self._sos_cache = {}
        try:
            if self.params.measure_rate:
                for rate in self._rate.values():
                    self._design(rate)
            else:
                self._sos = self._design(self.params.sample_rate_hz)
        except TactoflowError:
            self._sos_cache = old
            raise
        self._zi = {}  # restart from the next frame, steady-state initialised

    def _sos_for(self, patch_id: int) -> np.ndarray:
        return self._design(self._rate[patch_id]) if self.params.measure_rate else self._sos

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        if self.params.measure_rate and msg.patch_id not in self._rate:
            held = self._held.setdefault(msg.patch_id, [])
            held.append(msg)
            if len(held) < self.params.measure_frames:
                return
            dt = np.diff(np.array([m.time_ns for m in held], np.float64))
            step = float(np.median(dt))
            if step <= 0:
                raise TactoflowError(f"iir_lowpass: patch {msg.patch_id} frames do not advance in time; "
                                     "check the source's timestamps or set measure_rate: false")
            rate = round(1e9 / step, 3)
            self._design(rate)
            self._rate[msg.patch_id] = rate
            nominal = self.params.sample_rate_hz
            note = "" if abs(rate - nominal) <= 0.1 * nominal else f" (sample_rate_hz says {nominal:g})"
            ctx.log(f"patch {msg.patch_id}: measured {rate:.1f} Hz over {len(held)} frames{note}; "
                    f"Butterworth order {self.params.order}, cut-off {self.params.cutoff_hz:g} Hz")
            del self._held[msg.patch_id]
            for m in held:
                self._filter(m, ctx)
            return
        self._filter(msg, ctx)

    def _filter(self, msg: TactileFrame, ctx) -> None:
        sos = self._sos_for(msg.patch_id)
        x = msg.values.reshape(1, -1).astype(np.float64)  # [1, H*W]
        zi = self._zi.get(msg.patch_id)
        if zi is None or zi.shape[-1] != x.shape[1]:
            zi = signal.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]  # [S, 2, H*W]
        y, self._zi[msg.patch_id] = signal.sosfilt(sos, x, axis=0, zi=zi)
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
        mode: Literal["nearest", "reflect", "mirror", "constant"] = param(
            "nearest", "border handling; 'constant' pads with 0 (= scipy.signal.medfilt2d)")

    def start(self, ctx) -> None:
        if self.params.size % 2 == 0:
            raise TactoflowError(f"median: size must be odd, got {self.params.size}")

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        out = ndimage.median_filter(msg.values, size=self.params.size, mode=self.params.mode)
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.time_ns, seq=msg.seq, stale=msg.stale, values=out))


STAGES = (Calibrate, IIRLowPass, MedianFilter,)
