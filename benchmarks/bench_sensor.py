"""Sensor-path benchmark (issue 3 targets): wire parser throughput and per-frame filter cost.

Run: python benchmarks/bench_sensor.py [--frames 20000] [--repeat 7]
Reports medians over --repeat runs; targets: parser >= 50x the data rate of 4 patches at
500 Hz (2000 frames/s, 448 kB/s on the wire), calibrate + iir_lowpass + median
<= 0.2 ms per 10x10 frame (the stages' own process() calls, as the runtime makes them).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tactoflow.messages import RawFrame
from tactoflow.testing import HarnessContext, make_stage
from tactoflow_sensor_esp32 import protocol as P

PATCHES, RATE_HZ = 4, 500


def median_time(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def bench_parser(n_frames: int, repeat: int) -> None:
    rng = np.random.default_rng(0)
    wire = b"".join(P.encode_data(rng.integers(0, 4096, (10, 10), dtype=np.uint16), patch_id=i % PATCHES,
                                  sequence=i // PATCHES, timestamp_us=(i // PATCHES) * 2000) for i in range(n_frames))
    chunks = [wire[i: i + 4096] for i in range(0, len(wire), 4096)]  # what one serial read returns

    def run() -> None:
        dec = P.FrameDecoder()
        n = sum(len(dec.feed(c)) for c in chunks)
        if n != n_frames:
            raise RuntimeError(f"decoded {n} of {n_frames}")

    t = median_time(run, repeat)
    fps = n_frames / t
    need = PATCHES * RATE_HZ
    print(f"parser: {fps:,.0f} frames/s ({len(wire) / t / 1e6:.1f} MB/s) over {n_frames} frames in 4 KiB reads; "
          f"need {need} frames/s ({need * len(wire) / n_frames / 1e3:.0f} kB/s) -> {fps / need:.0f}x (target >= 50x)")


def bench_filters(n_frames: int, repeat: int) -> None:
    rng = np.random.default_rng(1)
    stages = [make_stage("calibrate", {"baseline_frames": 1}), make_stage("iir_lowpass", {"cutoff_hz": 10, "sample_rate_hz": 500}),
              make_stage("median", {"size": 3})]
    ctxs = [HarnessContext(s.name, {}, {}) for s in stages]
    ports = ["raw", "in", "in"]
    for s, c in zip(stages, ctxs):
        s.start(c)
    frames = [RawFrame(patch_id=0, seq=i, device_time_us=i * 2000, host_time_ns=i * 2_000_000,
                       adc=rng.integers(1200, 1500, (10, 10), dtype=np.uint16)) for i in range(n_frames)]
    stages[0].process("raw", frames[0], ctxs[0])  # takes the baseline

    def run() -> None:
        for f in frames:
            msg = f
            for s, c, port in zip(stages, ctxs, ports):
                c.outputs.clear()
                s.process(port, msg, c)
                msg = c.outputs["out"][0]

    per = median_time(run, repeat) / n_frames
    parts = []
    for s, c, port in zip(stages, ctxs, ports):
        sample = frames[0] if port == "raw" else ctxs[0].outputs["out"][0]

        def one(s=s, c=c, port=port, sample=sample) -> None:
            for _ in range(n_frames):
                c.outputs.clear()
                s.process(port, sample, c)

        parts.append(f"{s.name} {median_time(one, repeat) / n_frames * 1e3:.3f}")
    print(f"calibrate + iir_lowpass + median: {per * 1e3:.3f} ms per 10x10 frame (median of {repeat} x {n_frames} frames; "
          f"target <= 0.2 ms) [{', '.join(parts)} ms]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20_000, help="frames per parser run")
    ap.add_argument("--filter-frames", type=int, default=2_000, help="frames per filter run")
    ap.add_argument("--repeat", type=int, default=7)
    a = ap.parse_args()
    bench_parser(a.frames, a.repeat)
    bench_filters(a.filter_frames, a.repeat)


if __name__ == "__main__":
    main()
