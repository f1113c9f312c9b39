"""Soak and load: pipelines/multipatch.yaml, 4 patches x 500 Hz, one process per node, with recording.

    python benchmarks/soak.py [--duration 600] [--warmup 60] [--rate 500] [--out DIR] [--json]

Starts the recon node (the Zenoh hub, which records) and one process per patch on
loopback, lets the patches stream for ``--duration`` seconds, then stops the recon
node with SIGINT so the recording is finalised. Reports (asserts nothing):

- lost messages: each patch's emitted count against the frames of its topic in the
  recording (by sequence number: missing and duplicated), and the tiled output;
- resident memory of every process, sampled every 5 s: growth = median RSS of the last
  30 s against the median of the 30 s after ``--warmup`` (target <= 5 %);
- end-to-end latency from the recording: recorder write time - data time, for the raw
  frames (source -> Zenoh -> recorder) and the tiled, filtered map (source -> Zenoh ->
  calibrate -> tile -> low-pass -> recorder); data times are in the hub's clock.

Not part of the unit tests (it runs for minutes); the closing note of issue 9 quotes it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
PIPELINE = REPO / "pipelines" / "multipatch.yaml"
PATCHES = 4


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _node(node: str, port: int, out: Path, rate: float, duration: float | None) -> subprocess.Popen:
    args = [sys.executable, "-m", "tactoflow.cli", "run", str(PIPELINE), "--node", node, "--listen",
            f"tcp/127.0.0.1:{port}", "--json", "--status-interval", "0", "--set", f"rec.path={out / 'soak.mcap'}",
            "--set", f"lowpass.sample_rate_hz={rate}"]
    args += [a for i in range(PATCHES) for a in ("--set", f"patch{i}.rate_hz={rate}")]
    if duration is not None:
        args += ["--duration", str(duration)]
    return subprocess.Popen(args, cwd=out, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def soak(duration: float, warmup: float, rate: float, out: Path) -> dict:
    from tactoflow.messages import RawFrame, TactileFrame
    from tactoflow.recording import inspect_file, read_messages

    port = _free_port()
    recon = _node("recon", port, out, rate, None)
    time.sleep(2.0)
    patches = {i: _node(f"patch{i}", port, out, rate, duration) for i in range(PATCHES)}
    procs = {"recon": recon, **{f"patch{i}": p for i, p in patches.items()}}
    rss: dict[str, list[tuple[float, float]]] = {k: [] for k in procs}
    t0 = time.monotonic()
    done = threading.Event()

    def sample() -> None:
        while not done.wait(5.0):
            for name, p in procs.items():
                v = _rss_mib(p.pid)
                if v is not None and p.poll() is None:
                    rss[name].append((time.monotonic() - t0, v))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    outputs = {}
    for i, p in patches.items():
        so, se = p.communicate(timeout=duration + 120)
        if p.returncode != 0:
            raise SystemExit(f"patch{i} exited {p.returncode}:\n{se[-3000:]}")
        outputs[f"patch{i}"] = json.loads(so)
    time.sleep(1.0)
    recon.send_signal(signal.SIGINT)
    so, se = recon.communicate(timeout=120)
    done.set()
    if recon.returncode != 0:
        raise SystemExit(f"recon exited {recon.returncode}:\n{se[-3000:]}")
    outputs["recon"] = json.loads(so)
    wall = time.monotonic() - t0

    path = out / "soak.mcap"
    info = inspect_file(path)
    lost = {}
    lag_raw = []
    for i in range(PATCHES):
        emitted = outputs[f"patch{i}"]["stages"][f"patch{i}"]["emitted"]
        seqs, lags = [], []
        for m in read_messages(path, topics=[f"raw{i}"]):
            seqs.append(RawFrame.decode(m.data).seq)
            lags.append((m.publish_time_ns - m.log_time_ns) / 1e6)
        uniq = set(seqs)
        lost[f"patch{i}"] = {"emitted": emitted, "in_file": len(seqs), "missing": len(set(range(emitted)) - uniq),
                             "duplicates": len(seqs) - len(uniq)}
        lag_raw.append(np.asarray(lags[int(warmup * rate):]))
    lag_raw_all = np.concatenate(lag_raw) if lag_raw else np.zeros(0)
    tiled, stale_frames = [], 0
    first_ns = None
    for m in read_messages(path, topics=["smooth"]):
        first_ns = first_ns or m.log_time_ns
        if (m.log_time_ns - first_ns) / 1e9 < warmup:
            continue
        tiled.append((m.publish_time_ns - m.log_time_ns) / 1e6)
        stale_frames += bool(TactileFrame.decode(m.data).stale)
    tiled = np.asarray(tiled)
    r = outputs["recon"]["stages"]
    memory = {}
    for name, samples in rss.items():
        arr = np.asarray(samples)
        if not len(arr):
            continue
        after = arr[(arr[:, 0] >= warmup) & (arr[:, 0] < warmup + 30)][:, 1]
        end_t = arr[:, 0].max()
        last = arr[arr[:, 0] >= end_t - 30][:, 1]
        base = float(np.median(after)) if len(after) else float("nan")
        memory[name] = {"rss_after_warmup_mib": base, "rss_end_mib": float(np.median(last)),
                        "growth_pct": 100.0 * (float(np.median(last)) - base) / base if base == base else None,
                        "rss_max_mib": float(arr[:, 1].max()), "samples": len(arr),
                        "series_mib": [[round(t, 1), round(v, 2)] for t, v in arr.tolist()]}
    return {
        "duration_s": duration, "warmup_s": warmup, "rate_hz": rate, "patches": PATCHES, "wall_s": wall,
        "recording": {"path": str(path), "bytes": info["size_bytes"], "messages": info["message_count"],
                      "complete": info["complete"], "problems": info["problems"]},
        "lost": lost, "lost_total": sum(v["missing"] for v in lost.values()),
        "recorder": {"dropped": r["rec"]["dropped"], "errors": r["rec"]["errors"], "recorded": r["rec"]["counters"].get("recorded")},
        "decode_errors": outputs["recon"]["decode_errors"],
        "tile": r["tile"]["counters"], "tiled_frames_after_warmup": int(len(tiled)),
        "tiled_frames_with_a_stale_patch": stale_frames,
        "latency_raw_ms": {"p50": _pct(lag_raw_all, 50), "p99": _pct(lag_raw_all, 99), "max": float(lag_raw_all.max()) if len(lag_raw_all) else None},
        "latency_tiled_ms": {"p50": _pct(tiled, 50), "p99": _pct(tiled, 99), "max": float(tiled.max()) if len(tiled) else None},
        "memory": memory,
        "clock": {f"patch{i}": outputs[f"patch{i}"]["clock"] for i in range(PATCHES)},
        "stage_latency_p99_ms": {sid: s["latency_p99_ms"] for sid, s in r.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds the patches stream (default 600)")
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds excluded from memory and latency (default 60)")
    ap.add_argument("--rate", type=float, default=500.0, help="frame rate of every patch, Hz (default 500)")
    ap.add_argument("--out", help="folder for the recording (default: a temporary folder, removed)")
    ap.add_argument("--json", action="store_true", help="print the full result as JSON")
    args = ap.parse_args()
    warmup = min(args.warmup, args.duration / 3)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        res = soak(args.duration, warmup, args.rate, out)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            res = soak(args.duration, warmup, args.rate, Path(tmp))
    if args.json:
        print(json.dumps(res, indent=2, default=str))
        return
    print(f"soak: {res['patches']} patches x {res['rate_hz']:.0f} Hz for {res['duration_s']:.0f} s "
          f"(warm-up {res['warmup_s']:.0f} s), recording {res['recording']['messages']} messages, "
          f"{res['recording']['bytes'] / 1e6:.1f} MB, complete={res['recording']['complete']}")
    for name, v in res["lost"].items():
        print(f"  {name}: emitted {v['emitted']}, in file {v['in_file']}, missing {v['missing']}, duplicates {v['duplicates']}")
    print(f"  lost in the recording: {res['lost_total']} (target 0); recorder dropped {res['recorder']['dropped']}")
    lr, lt = res["latency_raw_ms"], res["latency_tiled_ms"]
    print(f"  end-to-end latency, raw frame -> recorder: p50 {lr['p50']:.2f} ms  p99 {lr['p99']:.2f} ms  max {lr['max']:.1f} ms")
    print(f"  end-to-end latency, source -> tiled+filtered -> recorder: p50 {lt['p50']:.2f} ms  p99 {lt['p99']:.2f} ms  "
          f"max {lt['max']:.1f} ms")
    for name, m in res["memory"].items():
        print(f"  {name}: RSS {m['rss_after_warmup_mib']:.1f} -> {m['rss_end_mib']:.1f} MiB "
              f"({m['growth_pct']:+.2f} %, target <= 5 %), max {m['rss_max_mib']:.1f} MiB")


if __name__ == "__main__":
    main()
