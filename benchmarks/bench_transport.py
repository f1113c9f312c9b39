"""Runtime and transport benchmarks (issue: core runtime, "Speed").

    python benchmarks/bench_transport.py [--hop-frames 5000] [--record-seconds 60] [--json]

1. One hop between two processes over loopback Zenoh, a 10x10 float32 TactileFrame at
   500 Hz, through the real runtime on both sides (source stage in one process, sink
   stage in another): latency = receive wall clock - send wall clock (same host clock).
2. In-process stage-call overhead: a chain of pass-through stages in one process; the
   per-hop latency (queue + thread hand-off + process call) is the chain latency / hops.
3. 4 patches x 500 Hz recorded for N s: count emitted vs count in the MCAP file.

Reports medians and p99; asserts nothing (the closing note compares with the targets).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import tactoflow
from tactoflow.messages import TactileFrame
from tactoflow.pipeline import parse_pipeline
from tactoflow.plugins import build_plugins
from tactoflow.runtime import run_pipeline
from tactoflow.stage import Kind, Port, Stage, param


class BenchTx(Stage):
    name = "bench_tx"
    kind = Kind.SOURCE
    outputs = (Port("out", TactileFrame.type_name, "stamped frames"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        rate_hz: float = param(500.0, "")
        frames: int = param(5000, "")

    def run(self, ctx):
        values = np.random.default_rng(0).random((10, 10), dtype=np.float32)
        period = 1.0 / self.params.rate_hz
        t0 = time.perf_counter()
        for i in range(self.params.frames):
            delay = t0 + i * period - time.perf_counter()
            if delay > 0:
                ctx.stopping.wait(delay)
            if ctx.stopping.is_set():
                return
            ctx.emit("out", TactileFrame(patch_id=0, time_ns=time.time_ns(), values=values, seq=i))


class BenchPass(Stage):
    name = "bench_pass"
    kind = Kind.FILTER
    inputs = (Port("in", TactileFrame.type_name, ""),)
    outputs = (Port("out", TactileFrame.type_name, ""),)

    def process(self, port, msg, ctx):
        ctx.emit("out", msg)


class BenchRx(Stage):
    name = "bench_rx"
    kind = Kind.SINK
    inputs = (Port("in", TactileFrame.type_name, ""),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        out: str = param("", "JSON file for the latencies")

    def start(self, ctx):
        self.lat = []
        self.seqs = []

    def process(self, port, msg, ctx):
        self.lat.append((time.time_ns() - msg.time_ns) / 1e6)
        self.seqs.append(msg.seq)

    def stop(self, ctx):
        Path(self.params.out).write_text(json.dumps({"latency_ms": self.lat, "seqs": self.seqs}))


class _Plugin:
    @tactoflow.hookimpl
    def tactoflow_register_stages(self, registry):
        for cls in (BenchTx, BenchPass, BenchRx):
            registry.add(cls)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _hop_yaml(port: int, frames: int, out: str) -> str:
    return textwrap.dedent(f"""\
        name: benchhop
        zenoh: {{hub: rx, listen: tcp/127.0.0.1:{port}}}
        stages:
          - id: tx
            node: tx
            plugin: bench_tx
            params: {{frames: {frames}}}
            outputs: {{out: frames}}
          - id: rx
            node: rx
            plugin: bench_rx
            params: {{out: {out}}}
            inputs: {{in: {{topic: frames, queue: 4096, policy: block}}}}
        """)


def _role(role: str, yaml_text: str, duration: float | None) -> None:
    spec = parse_pipeline(yaml_text, "bench.yaml", plugins=build_plugins(extra=[_Plugin()]))
    import tactoflow.plugins as tp

    tp.get_plugins.cache_clear()
    run_pipeline(spec, role, duration=duration)


def _pct(values, q):
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def bench_hop(frames: int) -> dict:
    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "lat.json")
        text = _hop_yaml(port, frames, out)
        env = dict(os.environ)
        rx = subprocess.Popen([sys.executable, __file__, "--role", "rx", "--yaml", text,
                               "--duration", str(frames / 500 + 8)], env=env)
        time.sleep(1.0)
        tx = subprocess.run([sys.executable, __file__, "--role", "tx", "--yaml", text], env=env)
        rx.wait(timeout=frames / 500 + 60)
        doc = json.loads(Path(out).read_text())
    lat = doc["latency_ms"][50:]  # drop connection warm-up
    return {"frames_sent": frames, "frames_received": len(doc["seqs"]), "lost": frames - len(doc["seqs"]),
            "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99), "max_ms": max(lat) if lat else None,
            "tx_rc": tx.returncode, "rx_rc": rx.returncode}


def bench_inprocess(hops: int = 10, frames: int = 3000) -> dict:
    plugins = build_plugins(extra=[_Plugin()])
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "lat.json")
        stages = [f"""  - id: tx
    plugin: bench_tx
    params: {{frames: {frames}}}
    outputs: {{out: t0}}"""]
        for i in range(hops):
            stages.append(f"""  - id: p{i}
    plugin: bench_pass
    inputs: {{in: {{topic: t{i}, queue: 1024, policy: block}}}}
    outputs: {{out: t{i + 1}}}""")
        stages.append(f"""  - id: rx
    plugin: bench_rx
    params: {{out: {out}}}
    inputs: {{in: {{topic: t{hops}, queue: 1024, policy: block}}}}""")
        text = "name: benchchain\nstages:\n" + "\n".join(stages) + "\n"
        spec = parse_pipeline(text, "chain.yaml", plugins=plugins)
        final = run_pipeline(spec, use_transport=False, install_signals=False, duration=frames / 500 + 30)
        lat = json.loads(Path(out).read_text())["latency_ms"][50:]
    per_hop_us = np.asarray(lat) * 1000 / (hops + 1)
    call_us = [final["stages"][f"p{i}"]["latency_p50_ms"] * 1000 for i in range(hops)]
    return {"hops": hops + 1, "frames": frames, "per_hop_p50_us": float(np.median(per_hop_us)),
            "per_hop_p99_us": float(np.percentile(per_hop_us, 99)),
            "process_call_p50_us": float(np.median(call_us))}


def bench_record(seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "four.mcap")
        stages = []
        for p in range(4):
            stages.append(f"""  - id: patch{p}
    plugin: sim_patch
    params: {{rate_hz: 500, patch_id: {p}, seed: {p}}}
    outputs: {{raw: raw{p}}}""")
        ins = ", ".join(f"raw{p}: {{topic: raw{p}, queue: 8192, policy: block}}" for p in range(4))
        stages.append(f"""  - id: rec
    plugin: record
    params: {{path: {path}}}
    inputs: {{{ins}}}""")
        text = "name: benchrec\nstages:\n" + "\n".join(stages) + "\n"
        spec = parse_pipeline(text, "rec.yaml")
        final = run_pipeline(spec, use_transport=False, install_signals=False, duration=seconds)
        from tactoflow.recording import inspect_file

        info = inspect_file(path)
    emitted = sum(final["stages"][f"patch{p}"]["emitted"] for p in range(4))
    return {"seconds": seconds, "emitted": emitted, "in_file": info["message_count"],
            "lost": emitted - info["message_count"], "rate_hz_total": emitted / seconds,
            "file_bytes": info["size_bytes"], "recorder_dropped": final["stages"]["rec"]["dropped"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hop-frames", type=int, default=5000)
    ap.add_argument("--record-seconds", type=float, default=60.0, help="0 skips the recording benchmark")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--yaml", help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role:
        _role(args.role, args.yaml, args.duration)
        return
    res = {"hop_two_processes_500hz": bench_hop(args.hop_frames), "in_process_chain": bench_inprocess(),
           "record_4x500hz": bench_record(args.record_seconds) if args.record_seconds > 0 else None,
           "load_average_1min": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        h, c, r = res["hop_two_processes_500hz"], res["in_process_chain"], res["record_4x500hz"]
        print(f"two-process hop @500 Hz: p50 {h['p50_ms']:.3f} ms  p99 {h['p99_ms']:.3f} ms  "
              f"(targets 0.5 / 2 ms)  lost {h['lost']}/{h['frames_sent']}")
        print(f"in-process hop: p50 {c['per_hop_p50_us']:.1f} us  p99 {c['per_hop_p99_us']:.1f} us  "
              f"process() call p50 {c['process_call_p50_us']:.1f} us  (target 50 us)")
        if r is not None:
            print(f"4 patches x 500 Hz for {r['seconds']:.0f} s: emitted {r['emitted']}, in file {r['in_file']}, "
                  f"lost {r['lost']} (target 0)")
        print(f"load average (1 min) at the end: {res['load_average_1min']:.2f}")


if __name__ == "__main__":
    main()
