"""DeviceClock: device micros -> host seconds with drift, jitter, wrap and reset."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow_sensor_esp32.clock import DeviceClock


def simulate(clock: DeviceClock, *, seconds: float, rate: float, drift_ppm: float, t0_us: int, host0: float,
             seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Device runs drift_ppm fast; each frame arrives after 0.2..5 ms of jitter. Returns (estimate, truth)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    true_host = host0 + np.arange(n) / rate  # when each scan really started, host timebase
    dev_us = (t0_us + np.round((true_host - host0) * 1e6 * (1 + drift_ppm * 1e-6))).astype(np.int64) % 2**32
    arrive = true_host + 0.0002 + rng.exponential(0.0015, n).clip(0, 0.005)
    est = np.array([clock.update(int(d), float(a)) for d, a in zip(dev_us, arrive)])
    return est, true_host


@pytest.mark.parametrize("drift_ppm", [-80.0, 0.0, 120.0], ids=["slow", "exact", "fast"])
def test_clock_tracks_drift_to_well_under_a_millisecond(drift_ppm: float):
    c = DeviceClock()
    est, truth = simulate(c, seconds=60, rate=200, drift_ppm=drift_ppm, t0_us=1_000_000, host0=5000.0)
    err = est - truth
    late = err[len(err) // 4 :]  # after the fit has a few windows
    assert np.abs(late).max() < 0.0006
    assert abs(c.drift_ppm + drift_ppm) < 15  # device fast -> host-per-device slope negative
    # Naive arrival-time stamping would be off by the jitter, up to 5 ms.


def test_clock_unwraps_32bit_micros():
    c = DeviceClock()
    est, truth = simulate(c, seconds=10, rate=500, drift_ppm=30, t0_us=2**32 - 3_000_000, host0=100.0)
    assert c.wraps == 1 and c.resets == 0
    assert np.abs(est - truth)[len(est) // 2 :].max() < 0.001
    assert np.all(np.diff(est) > 0)


def test_clock_detects_device_reset_and_recovers():
    c = DeviceClock()
    simulate(c, seconds=5, rate=200, drift_ppm=0, t0_us=50_000_000, host0=10.0)
    est, truth = simulate(c, seconds=5, rate=200, drift_ppm=0, t0_us=1_000, host0=15.5, seed=1)
    assert c.resets == 1
    assert np.abs(est - truth)[200:].max() < 0.006  # within the first second: bounded by jitter
    assert np.abs(est - truth)[-200:].max() < 0.001


def test_clock_forward_jump_beyond_host_elapsed_is_a_reset():
    c = DeviceClock()
    c.update(1_000_000, 10.0)
    c.update(1_005_000, 10.005)
    c.update(900_000_000, 10.010)  # device time leapt 15 minutes in 5 ms: rebooted
    assert c.resets == 1 and c.wraps == 0
