"""Device micros() -> host time, with drift correction and reset/wrap handling.

Each frame carries the device time `t_dev` of its scan start; the host notes when it
arrived, `t_host`. Transport only ever adds delay, so the offset `t_host - t_dev` is the
true clock offset plus a non-negative latency: its lower envelope is the clock offset.
We keep the minimum offset per window of `window_s` device seconds and fit a line
through those minima (slope = drift) over the last `history` windows.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

WRAP = 1 << 32


@dataclass
class DeviceClock:
    """Map device timestamps (uint32 us, wrapping) to host seconds.

    `update(timestamp_us, host_s)` takes each received frame and returns its estimated
    host time. A 2**32 wrap is unwrapped; a device reset (timestamp jumps backwards, or
    forwards by far more than the host saw elapse) restarts the estimate and is counted.
    Returned host times never go backwards: while the minimum is still converging a
    new, lower offset would pull an estimate before its predecessor, so it is held.
    """

    window_s: float = 1.0
    history: int = 30
    reset_tolerance_s: float = 0.5
    resets: int = 0
    wraps: int = 0
    _epoch: int = field(default=0, repr=False)  # wraps * 2**32 since the last reset
    _last_raw: int | None = field(default=None, repr=False)
    _last_host: float = field(default=0.0, repr=False)
    _t0_dev: float = field(default=0.0, repr=False)  # device seconds at the last reset
    _windows: deque = field(default_factory=deque, repr=False)  # (t_dev, min offset)
    _cur_start: float = field(default=0.0, repr=False)
    _cur_min: tuple[float, float] | None = field(default=None, repr=False)
    _fit: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), repr=False)  # ref, a, b
    _last_out: float = field(default=float("-inf"), repr=False)

    def reset(self) -> None:
        """Forget everything (a new device or a reconnect to a rebooted one)."""
        self._last_raw = None
        self._windows.clear()
        self._cur_min = None

    def unwrap(self, timestamp_us: int, host_s: float) -> float | None:
        """Device seconds since the last reset, or None when this sample started a new epoch."""
        raw = int(timestamp_us) & (WRAP - 1)
        if self._last_raw is None:
            self._start(raw, host_s)
            return None
        delta = (raw - self._last_raw) & (WRAP - 1)
        host_elapsed = host_s - self._last_host
        if delta >= WRAP // 2 or delta * 1e-6 > host_elapsed + self.reset_tolerance_s:
            self.resets += 1
            self._start(raw, host_s)
            return None
        if raw < self._last_raw:
            self.wraps += 1
            self._epoch += WRAP
        self._last_raw = raw
        self._last_host = host_s
        return (self._epoch + raw) * 1e-6

    def _start(self, raw: int, host_s: float) -> None:
        self._epoch = 0
        self._last_raw = raw
        self._last_host = host_s
        self._windows.clear()
        self._cur_min = (raw * 1e-6, host_s - raw * 1e-6)
        self._cur_start = raw * 1e-6
        self._refit()

    def update(self, timestamp_us: int, host_s: float) -> float:
        """Feed one frame (device us, host receive time in s); returns its host-time estimate."""
        t_dev = self.unwrap(timestamp_us, host_s)
        if t_dev is None:
            return self._monotonic(self.to_host_s(self._last_raw * 1e-6))
        off = host_s - t_dev
        if t_dev - self._cur_start >= self.window_s:
            self._windows.append(self._cur_min)
            while len(self._windows) > self.history:
                self._windows.popleft()
            self._cur_start = t_dev
            self._cur_min = (t_dev, off)
            self._refit()
        elif self._cur_min is None or off < self._cur_min[1]:
            self._cur_min = (t_dev, off)
            if len(self._windows) < 2:  # the fit still leans on the running window
                self._refit()
        return self._monotonic(self.to_host_s(t_dev))

    def _monotonic(self, t: float) -> float:
        self._last_out = max(self._last_out, t)
        return self._last_out

    def _refit(self) -> None:
        pts = list(self._windows)
        if self._cur_min is not None and len(pts) < 2:
            pts.append(self._cur_min)
        if len(pts) == 1:
            self._fit = (pts[0][0], pts[0][1], 0.0)
            return
        n = len(pts)
        mx = sum(p[0] for p in pts) / n
        my = sum(p[1] for p in pts) / n
        sxx = sum((p[0] - mx) ** 2 for p in pts)
        b = sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx > 0 else 0.0
        # The line must stay under every minimum: shift it down to the lowest residual.
        a = min(p[1] - b * (p[0] - mx) for p in pts)
        self._fit = (mx, a, b)

    def to_host_s(self, t_dev_s: float) -> float:
        """Host seconds of an unwrapped device time (seconds since the last reset)."""
        ref, a, b = self._fit
        return t_dev_s + a + b * (t_dev_s - ref)

    @property
    def drift_ppm(self) -> float:
        """Estimated host-vs-device rate difference, parts per million (device fast: negative)."""
        return self._fit[2] * 1e6
