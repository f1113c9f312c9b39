"""`tactoflow bench`: per-stage latency, end-to-end latency, throughput, render FPS, memory.

Measured side by side in one run on this machine; medians and p99 (never asserted).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from tactoflow.commands import number


def _pct(values, q):
    import numpy as np

    return float(np.percentile(np.asarray(values) * 1e3, q)) if len(values) else None


def _stage_stats(times: list[float], emitted: list[bool], warm: int = 5) -> dict:
    """A stage's latency over its calls that emitted, after the first ``warm`` (kernels compile,
    caches fill). A call that emits nothing (a frame the renderer's max_fps drops, a baseline
    frame calibration only stores) does no work a consumer waits for, so it is counted but
    not timed; with no emitting call at all, every call is timed."""
    if len(times) <= warm:
        warm = 0
    t, e = times[warm:], emitted[warm:]
    work = [x for x, flag in zip(t, e) if flag] or t
    return {"p50_ms": _pct(work, 50), "p99_ms": _pct(work, 99), "calls": len(times),
            "emitting_calls": int(sum(emitted)), "timed_calls": len(work),
            "all_calls_p50_ms": _pct(t, 50)}


def _feed_from(args, spec):
    """RawFrames to inject: a dataset sequence (rest then motion) or the simulated patch."""
    from tactoflow.messages import RawFrame

    if args.data:
        from tactoflow.sim.dataset import load_dataset

        ds = load_dataset(args.data)
        ds = ds[0] if isinstance(ds, list) else ds
        frames = list(ds.rest_adc) + list(ds.raw_adc)
        n_rest = len(ds.rest_adc)
    else:
        from tactoflow.testing import run_stage

        out = run_stage("sim_patch", {"frames": args.frames + 50, "realtime": False, "model": "simple"})
        frames = [m.adc for m in out["raw"]]
        n_rest = 50
    period = 1 / 200
    t0 = time.time_ns()
    msgs = [RawFrame(patch_id=0, seq=i, device_time_us=int(i * period * 1e6), host_time_ns=t0 + int(i * period * 1e9),
                     adc=a) for i, a in enumerate(frames)]
    return msgs, n_rest, (ds if args.data else None)


def bench_offline(args) -> dict:
    from tactoflow.evaluation import _override_params, cage_for_patch, pipeline_cage_template
    from tactoflow.messages import CageDisplacement, GaussianState, Image, RawFrame
    from tactoflow.offline import OfflineChain
    from tactoflow.pipeline import load_pipeline

    sets = list(args.set)
    base = load_pipeline(args.pipeline, sets)
    msgs, n_rest, ds = _feed_from(args, base)
    if ds is not None:
        import tempfile

        from tactoflow.geometry.cage import save_cage
        from tactoflow.geometry.ply import write_ply

        tmp = Path(tempfile.mkdtemp())
        write_ply(tmp / "object.ply", ds.gaussians)
        save_cage(tmp / "cage.json", cage_for_patch(ds.patch, pipeline_cage_template(base)))
        sets += _override_params(base, str(tmp / "object.ply"), str(tmp / "cage.json"), n_rest, float(ds.r_ref_ohm))
    else:
        sets += [f"{s.id}.baseline_frames={n_rest}" for s in base.stages if s.plugin == "calibrate"]
    spec = load_pipeline(args.pipeline, sets)
    chain = OfflineChain(spec)
    raw = [t for t, ty in chain.source_topics().items() if ty == RawFrame.type_name]
    if len(raw) != 1:
        from tactoflow.errors import TactoflowError

        raise TactoflowError(f"{args.pipeline}: bench needs one source producing RawFrame, found {raw or 'none'}")
    marks = {}
    watch = {t: ty for t, ty in spec.topics.items() if ty in (CageDisplacement.type_name, GaussianState.type_name, Image.type_name)}
    original = chain.publish

    def publish(topic, msg):
        if topic in watch and topic not in marks:
            marks[topic] = time.perf_counter()
        original(topic, msg)

    chain.publish = publish
    e2e = {t: [] for t in watch}
    with chain:
        for i, m in enumerate(msgs):
            marks.clear()
            t0 = time.perf_counter()
            chain.publish(raw[0], m)
            if i >= n_rest + 5:  # after the baseline and warm-up
                for t, tm in marks.items():
                    e2e[t].append(tm - t0)
    stages = {sid: _stage_stats(v, chain.emitted[sid]) for sid, v in chain.timings.items()}
    return {"frames": len(msgs) - n_rest, "stages": stages,
            "end_to_end": {f"{t} ({watch[t].rsplit('.', 1)[-1]})": {"p50_ms": _pct(v, 50), "p99_ms": _pct(v, 99)}
                           for t, v in e2e.items() if v}}


def bench_live(args, rate: float) -> dict:
    from tactoflow.pipeline import load_pipeline
    from tactoflow.runtime import run_pipeline

    spec = load_pipeline(args.pipeline, list(args.set))
    src = [s for s in spec.stages if s.plugin == "sim_patch"]
    if not src:
        return {"skipped": "the pipeline has no sim_patch source to drive at a set rate"}
    sets = list(args.set) + [f"{s.id}.rate_hz={rate}" for s in src] + [
        f"{s.id}.sample_rate_hz={rate}" for s in spec.stages if s.plugin == "iir_lowpass"]
    spec = load_pipeline(args.pipeline, sets)
    spec.stages = [s for s in spec.stages if s.plugin not in ("record", "rerun", "web_panel")]
    final = run_pipeline(spec, duration=args.seconds, install_signals=False, use_transport=False)
    out = {}
    for sid, s in final["stages"].items():
        out[sid] = {"processed": s["processed"], "emitted": s["emitted"], "dropped": s["dropped"],
                    "rate_hz": (s["processed"] or s["emitted"]) / args.seconds}
    return out


def bench_render(args) -> dict:
    try:
        from tactoflow_renderer_splat import render
        from tactoflow_renderer_splat.synthetic import benchmark_scene
    except ImportError:
        return {"skipped": "renderer_splat plugin not installed"}
    import numpy as np

    res = {}
    for label, n, (w, h) in (("coarse_100k_640x400", 100_000, (640, 400)), ("high_1M_1600x1000", 1_000_000, (1600, 1000))):
        if args.quick and n > 100_000:
            continue
        g, cam = benchmark_scene(n, w, h)  # the same scene as benchmarks/bench_render.py
        render(g, cam, backend="cpu")  # compile / warm
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            render(g, cam, backend="cpu")
            times.append(time.perf_counter() - t0)
        med = float(np.median(times))
        res[label] = {"median_ms": med * 1e3, "fps": 1 / med}
    return res


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what the platform module knows: timings name their machine."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name") and ":" in line:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cmd_bench(args: argparse.Namespace) -> int:
    import os

    doc = {"machine": {"cpu": cpu_model(), "cpus": os.cpu_count(), "load_avg": os.getloadavg()}, "pipeline": args.pipeline}
    print(f"tactoflow bench: {args.pipeline} (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs, "
          f"{doc['machine']['cpu']})", file=sys.stderr)
    doc["offline"] = bench_offline(args)
    if not args.quick:
        doc["live"] = {f"{int(r)}Hz": bench_live(args, r) for r in (200.0, 500.0)}
    doc["render"] = bench_render(args)
    doc["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.json:
        print(json.dumps(doc, indent=1, default=float))
        return 0
    print("per-stage latency (offline, ms; over the calls that emitted):")
    for sid, s in doc["offline"]["stages"].items():
        skipped = s["calls"] - s["emitting_calls"]
        note = f"  ({s['emitting_calls']} of {s['calls']} calls emitted)" if skipped else ""
        print(f"  {sid:<14} p50 {s['p50_ms']:.3f}  p99 {s['p99_ms']:.3f}{note}")
    print("end-to-end from sensor frame (ms):")
    for t, s in doc["offline"]["end_to_end"].items():
        print(f"  -> {t:<30} p50 {s['p50_ms']:.3f}  p99 {s['p99_ms']:.3f}")
    for rate, stats in doc.get("live", {}).items():
        if "skipped" in stats:
            print(f"live @{rate}: skipped ({stats['skipped']})")
            continue
        print(f"live @{rate}: " + ", ".join(f"{sid} {s['rate_hz']:.0f} Hz (drops {s['dropped']})" for sid, s in stats.items()))
    for label, r in doc["render"].items():
        print(f"render {label}: " + (r if isinstance(r, str) else f"{r['median_ms']:.1f} ms = {r['fps']:.1f} FPS"))
    print(f"peak RSS {doc['peak_rss_mb']:.0f} MB")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("bench", help="benchmark a pipeline: per-stage and end-to-end latency, throughput, render FPS",
                       description="Per-stage latency p50/p99 and end-to-end latency (sensor frame -> cage -> Gaussians "
                                   "-> image) offline, throughput at 200 and 500 Hz live, coarse and high-res render FPS, "
                                   "peak memory. Medians, measured side by side on this machine.")
    p.add_argument("pipeline", help="pipeline YAML (its RawFrame source is replaced by --data or simulated frames)")
    p.add_argument("--data", help="a dataset sequence to feed (default: simulated patch frames)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE")
    p.add_argument("--frames", type=number(int, 1), default=300, help="simulated frames when no --data")
    p.add_argument("--seconds", type=number(float, 0, strict=True), default=5.0, help="seconds per live throughput run")
    p.add_argument("--repeats", type=number(int, 1), default=5, help="render repetitions per case")
    p.add_argument("--quick", action="store_true", help="skip the live runs and the 1M render")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
