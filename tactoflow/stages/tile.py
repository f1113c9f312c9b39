"""The ``tile`` stage: frames of N patches -> one H x W ``TactileFrame`` from a layout.

Each input topic carries the frames of one or more patches (``dynamic_inputs``: wire
one topic per patch, e.g. ``inputs: [cal0, cal1]``). Frames are paired by their
timestamp (patches on the shared sync line start their scans together, and the source
maps each device clock to host time): a set is emitted once every patch has a frame
within ``tolerance_ms`` of the oldest pending one, or, when a patch is missing or late,
once data ``max_wait_ms`` newer has arrived from the others. A missing patch is then
``hold`` (its last frame repeated) or ``invalid`` (filled with ``fill_value``); either
way it is listed in ``TactileFrame.stale`` and counted, never silently misaligned.
A frame older than the last emitted set is dropped and counted ``late_frames``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import TactileFrame
from tactoflow.stage import Kind, Port, Stage, param

_ROTATIONS = (0, 90, 180, 270)


@dataclass(frozen=True)
class Placement:
    """Where one patch goes: top-left taxel (row, col) of the rotated patch, rotation CCW in degrees."""

    patch: int
    row: int
    col: int
    rotation: int


def parse_layout(layout: list[dict], patch_shape: tuple[int, int]) -> tuple[list[Placement], tuple[int, int]]:
    """Validate a layout; returns the placements and the bounding (H, W) of the tiled image."""
    if not layout:
        raise ValueError("tile: 'layout' is empty; give one entry per patch, e.g. [{patch: 0, row: 0, col: 0, rotation: 0}]")
    out: list[Placement] = []
    for i, e in enumerate(layout):
        if not isinstance(e, dict) or "patch" not in e:
            raise ValueError(f"tile: layout entry {i} {e!r} needs at least 'patch' (and row, col, rotation)")
        bad = set(e) - {"patch", "row", "col", "rotation"}
        if bad:
            raise ValueError(f"tile: layout entry {i} has unknown key(s) {sorted(bad)}; valid: patch, row, col, rotation")
        vals = {k: e.get(k, 0) for k in ("patch", "row", "col", "rotation")}
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in vals.values()):
            raise ValueError(f"tile: layout entry {i} {e!r}: patch, row, col, rotation must be non-negative integers")
        if vals["rotation"] not in _ROTATIONS:
            raise ValueError(f"tile: layout entry {i}: rotation {vals['rotation']} is not one of {list(_ROTATIONS)} (degrees CCW)")
        out.append(Placement(**vals))
    ids = [p.patch for p in out]
    if len(set(ids)) != len(ids):
        raise ValueError(f"tile: patch id(s) {sorted({i for i in ids if ids.count(i) > 1})} appear twice in the layout")
    occupied = {}
    h = w = 0
    for p in out:
        ph, pw = patch_shape if p.rotation in (0, 180) else patch_shape[::-1]
        h, w = max(h, p.row + ph), max(w, p.col + pw)
        for r in range(p.row, p.row + ph):
            for c in range(p.col, p.col + pw):
                if (r, c) in occupied:
                    raise ValueError(f"tile: patches {occupied[(r, c)]} and {p.patch} overlap at taxel ({r}, {c}); fix their row/col")
                occupied[(r, c)] = p.patch
    return out, (h, w)


class Tile(Stage):
    name = "tile"
    kind = Kind.FILTER
    summary = "assemble N patches into one H x W tactile frame from a layout, paired by timestamp; stale patches marked"
    dynamic_inputs = True
    outputs = (Port(
        "out", TactileFrame.type_name, "the tiled frame; TactileFrame.stale lists patches that were missing or late"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        layout: list[dict] = param(description="one entry per patch: {patch: ID, row: R, col: C, rotation: 0|90|180|270} "
                                               "(top-left taxel of the rotated patch in the tiled image; rotation CCW)")
        patch_shape: list[int] = param([10, 10], "rows, cols of every patch")
        tolerance_ms: float = param(1.0, "frames of different patches within this of each other belong together", minimum=0.0)
        max_wait_ms: float = param(20.0, "emit without a missing patch once other patches are this far ahead (data time)", minimum=0.0)
        missing: Literal["hold", "invalid"] = param("hold", "a missing patch repeats its last frame (hold) or is filled with fill_value (invalid)")
        fill_value: float = param(0.0, "value of invalid taxels (0 = rest; .nan marks them, but poisons an IIR downstream)")
        patch_id: int = param(0, "patch id stamped on the tiled frame", minimum=0)
        max_pending: int = param(64, "frames kept per patch while waiting for the others (oldest dropped, counted 'overflow')", minimum=1)

        def __post_init__(self) -> None:
            if len(self.patch_shape) != 2 or min(self.patch_shape) < 1:
                raise ValueError(f"tile: patch_shape {self.patch_shape!r} must be [rows, cols] >= 1")
            parse_layout(self.layout, tuple(self.patch_shape))

    def start(self, ctx) -> None:
        p = self.params
        topic_type = getattr(ctx, "topic_type", None)
        for port, topic in (ctx.input_topics().items() if ctx is not None else ()):
            tname = topic_type(topic) if topic_type else TactileFrame.type_name
            if tname != TactileFrame.type_name:
                raise TactoflowError(f"tile: input topic '{topic}' carries {tname}, tile takes {TactileFrame.type_name}; "
                                     "put a calibrate stage before it")
        self._shape = tuple(p.patch_shape)
        self._placements, self._out_shape = parse_layout(p.layout, self._shape)
        self._by_id = {pl.patch: pl for pl in self._placements}
        self._pending: dict[int, deque[TactileFrame]] = {pl.patch: deque() for pl in self._placements}
        self._last: dict[int, np.ndarray] = {}
        self._newest = -(1 << 62)
        self._emitted_t: int | None = None
        self._seq = 0
        self._tol = int(round(p.tolerance_ms * 1e6))
        self._wait = int(round(p.max_wait_ms * 1e6))

    def process(self, port: str, msg: TactileFrame, ctx) -> None:
        pl = self._by_id.get(msg.patch_id)
        if pl is None:
            ctx.count("unknown_patch")
            return
        if msg.values.shape != self._shape:
            raise TactoflowError(f"tile: patch {msg.patch_id} sent a {msg.values.shape} frame but patch_shape is "
                                 f"{list(self._shape)}; fix patch_shape")
        if self._emitted_t is not None and msg.time_ns <= self._emitted_t - self._tol:
            ctx.count("late_frames")
            return
        q = self._pending[msg.patch_id]
        q.append(msg)
        if len(q) > self.params.max_pending:
            q.popleft()
            ctx.count("overflow")
        self._newest = max(self._newest, msg.time_ns)
        while self._try_emit(ctx):
            pass

    def _try_emit(self, ctx) -> bool:
        heads = {pid: q[0] for pid, q in self._pending.items() if q}
        if not heads:
            return False
        t = min(f.time_ns for f in heads.values())
        group = {pid: f for pid, f in heads.items() if f.time_ns - t <= self._tol}
        if len(group) < len(self._pending) and self._newest - t <= self._wait:
            return False  # someone is missing; wait for it a little longer
        for pid in group:
            self._pending[pid].popleft()
        self._emit(group, ctx)
        return True

    def _emit(self, group: dict[int, TactileFrame], ctx) -> None:
        out = np.full(self._out_shape, np.float32(self.params.fill_value), np.float32)  # [H, W]
        stale = []
        for pl in self._placements:
            f = group.get(pl.patch)
            if f is not None:
                vals = f.values
                self._last[pl.patch] = vals
            else:
                stale.append(pl.patch)
                ctx.count("stale_patches")
                ctx.count(f"stale_patch{pl.patch}")
                vals = self._last.get(pl.patch) if self.params.missing == "hold" else None
                if vals is None:
                    continue
            rot = np.rot90(vals, pl.rotation // 90)  # CCW
            out[pl.row: pl.row + rot.shape[0], pl.col: pl.col + rot.shape[1]] = rot
        times = sorted(f.time_ns for f in group.values())
        t = times[len(times) // 2]
        self._emitted_t = max(times)
        ctx.count("tiles")
        ctx.emit("out", TactileFrame(patch_id=self.params.patch_id, time_ns=t, values=out, seq=self._seq, stale=tuple(stale)))
        self._seq += 1


STAGES = (Tile,)
