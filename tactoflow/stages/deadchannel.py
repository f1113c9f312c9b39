"""The ``dead_channel`` stage: mask broken taxels and fill them from their neighbours.

A dead channel (an open electrode reads ~0 counts, a short reads full scale, a broken
solder joint gives NaN after calibration) is replaced by the mean of its valid
neighbours in the 3x3 (``connectivity: 8``) or plus-shaped (``4``) window; clusters are
filled from the outside in, one ring per pass. Channels come from the parameters, the
calibration file's ``dead`` list (`tactoflow calibrate`), and, per frame, any
non-finite value.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import ndimage

from tactoflow.errors import TactoflowError
from tactoflow.messages import TactileFrame
from tactoflow.stage import Kind, Port, Stage, param

_KERNELS = {
    8: np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.float64),
    4: np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float64),
}


def interpolate_dead(values: np.ndarray, dead: np.ndarray, connectivity: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Fill ``dead`` [H, W] bool cells of ``values`` [H, W] with the mean of valid neighbours.

    Repeats until every dead cell that touches valid data is filled (a cluster fills
    from its rim inwards). Returns (filled [H, W] float64, unfilled [H, W] bool: cells
    with no valid cell connected to them, left as 0).
    """
    k = _KERNELS[connectivity]
    v = np.where(dead, 0.0, np.asarray(values, np.float64))  # [H, W]
    todo = np.asarray(dead, bool).copy()
    while todo.any():
        valid = (~todo).astype(np.float64)
        s = ndimage.convolve(v * valid, k, mode="constant", cval=0.0)
        n = ndimage.convolve(valid, k, mode="constant", cval=0.0)
        ready = todo & (n > 0)
        if not ready.any():
            break
        v[ready] = s[ready] / n[ready]
        todo &= ~ready
    v[todo] = 0.0
    return v, todo


def interpolate_dead_reference(values: np.ndarray, dead: np.ndarray, connectivity: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Loop twin of :func:`interpolate_dead`, cell by cell (slow, obviously correct)."""
    h, w = values.shape
    offs = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)
            and (connectivity == 8 or dr == 0 or dc == 0)]
    v = [[0.0 if dead[r][c] else float(values[r][c]) for c in range(w)] for r in range(h)]
    todo = {(r, c) for r in range(h) for c in range(w) if dead[r][c]}
    while todo:
        fill = {}
        for r, c in todo:
            nb = [v[r + dr][c + dc] for dr, dc in offs
                  if 0 <= r + dr < h and 0 <= c + dc < w and (r + dr, c + dc) not in todo]
            if nb:
                fill[(r, c)] = sum(nb) / len(nb)
        if not fill:
            break
        for (r, c), x in fill.items():
            v[r][c] = x
        todo -= set(fill)
    for r, c in todo:
        v[r][c] = 0.0
    left = np.zeros((h, w), bool)
    for r, c in todo:
        left[r, c] = True
    return np.array(v), left


class DeadChannelMask(Stage):
    name = "dead_channel"
    kind = Kind.FILTER
    summary = "mask dead taxels (listed, from the calibration file, or non-finite) and fill them from their neighbours"
    inputs = (Port("in", TactileFrame.type_name, "tactile frames"),)
    outputs = (Port("out", TactileFrame.type_name, "tactile frames with dead channels interpolated"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        channels: list[list[int]] = param([], "dead channels as [row, col] pairs (all patches), e.g. [[3, 4], [0, 9]]")
        calibration_file: str = param("", "also mask the 'dead' channels the calibration file lists per patch",
                                       reads="file")
        connectivity: Literal[4, 8] = param(8, "neighbours averaged: 8 (3x3 window) or 4 (up/down/left/right)")
        nonfinite: bool = param(True, "treat NaN/inf values as dead in that frame")

        def __post_init__(self) -> None:
            for ch in self.channels:
                if len(ch) != 2 or min(ch) < 0:
                    raise ValueError(f"dead_channel: channel {ch!r} is not a [row, col] pair of non-negative integers")

    def start(self, ctx) -> None:
        self._per_patch: dict[int, tuple[tuple[int, int], ...]] = {}
        self._default: tuple[tuple[int, int], ...] = ()
        if self.params.calibration_file:
            from tactoflow.stages.filters import load_calibration

            cal = load_calibration(self.params.calibration_file)
            self._per_patch = {pid: pc.dead for pid, pc in cal.patches.items()}
            self._default = cal.default.dead if cal.default is not None else ()
        self._masks: dict[tuple[int, tuple[int, int]], np.ndarray] = {}

    def _static_mask(self, patch_id: int, shape: tuple[int, int]) -> np.ndarray:
        key = (patch_id, shape)
        if key not in self._masks:
            m = np.zeros(shape, bool)
            for r, c in [tuple(ch) for ch in self.params.channels] + list(self._per_patch.get(patch_id, self._default)):
                if r >= shape[0] or c >= shape[1]:
                    raise TactoflowError(f"dead_channel: channel [{r}, {c}] is outside patch {patch_id}'s "
                                         f"{shape[0]}x{shape[1]} grid; fix 'channels' or the calibration file")
                m[r, c] = True
            self._masks[key] = m
        return self._masks[key]

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        values = msg.values
        dead = self._static_mask(msg.patch_id, values.shape)
        if self.params.nonfinite:
            bad = ~np.isfinite(values)
            if bad.any():
                ctx.count("nonfinite", int(bad.sum()))
                dead = dead | bad
        if dead.any():
            filled, left = interpolate_dead(values, dead, self.params.connectivity)
            ctx.count("interpolated", int(dead.sum() - left.sum()))
            if left.any():
                ctx.count("unfillable", int(left.sum()))
            values = filled.astype(np.float32)
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.time_ns, seq=msg.seq, stale=msg.stale, values=values))


STAGES = (DeadChannelMask,)
