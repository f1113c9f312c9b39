"""Soak and load: pipelines/multipatch.yaml, 4 patches x 500 Hz, one process per node, with recording.

    python benchmarks/soak.py [--pipeline FILE] [--duration 600] [--warmup 60] [--rate 500] [--out DIR] [--json] [--tracemalloc]

Starts the recon node (the Zenoh hub, which records), then the pipeline's other
non-patch nodes (multipatch.yaml: ``shape``, the deformers, propagators, merge and
renderer), each once its stages run, then one process per patch on loopback, lets the patches stream for ``--duration`` seconds, then stops the recon
node with SIGINT so the recording is finalised. Reports (asserts nothing):

- lost messages: each patch's emitted count against the frames of its topic in the
  recording (by sequence number: missing and duplicated), and the tiled output;
- resident memory of every process, sampled every 5 s: growth = median RSS of the last
  30 s against the median of the 30 s after ``--warmup`` (target <= 5 %);
- end-to-end latency from the recording: recorder write time - data time, for the raw
  frames (source -> Zenoh -> recorder) and the tiled, filtered map (source -> Zenoh ->
  calibrate -> tile -> low-pass -> recorder); data times are in the hub's clock.

``--tracemalloc`` runs the recon node under ``tracemalloc`` (slower: a diagnosis, not a
measurement): a snapshot after the warm-up and one at exit, diffed by allocation site,
top 25 written to ``recon_tracemalloc.txt`` in ``--out`` (and into the JSON).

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

# the recon node under tracemalloc: snapshot after the warm-up, diff at exit (what grows, by site)
TRACEMALLOC_LAUNCHER = """\
import atexit, sys, threading, tracemalloc
out, warm = sys.argv[1], float(sys.argv[2])
tracemalloc.start(8)
base = []
threading.Timer(warm, lambda: base.append((tracemalloc.take_snapshot(), tracemalloc.get_traced_memory()[0]))).start()
def dump():
    if not base:
        return
    snap, traced = tracemalloc.take_snapshot(), tracemalloc.get_traced_memory()[0]
    skip = [tracemalloc.Filter(False, tracemalloc.__file__)]
    diff = snap.filter_traces(skip).compare_to(base[0][0].filter_traces(skip), "traceback")
    with open(out, "w") as f:
        f.write(f"traced Python memory: {base[0][1] / 2**20:.2f} MiB after warm-up -> {traced / 2**20:.2f} MiB at exit\\n")
        for d in diff[:25]:
            f.write(f"{d.size_diff / 1024:+.1f} KiB ({d.count_diff:+d} blocks), now {d.size / 1024:.1f} KiB\\n")
            f.write("\\n".join("    " + line for line in d.traceback.format(limit=8)) + "\\n")
atexit.register(dump)
from tactoflow.cli import main
sys.exit(main(sys.argv[3:]))
"""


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


def _node(node: str, port: int, out: Path, rate: float, duration: float | None,
          trace_warmup: float | None = None, pipeline: Path = PIPELINE) -> subprocess.Popen:
    if trace_warmup is not None:
        launcher = out / "tracemalloc_launcher.py"
        launcher.write_text(TRACEMALLOC_LAUNCHER)
        head = [sys.executable, str(launcher), str(out / f"{node}_tracemalloc.txt"), str(trace_warmup)]
    else:
        head = [sys.executable, "-m", "tactoflow.cli"]
    args = [*head, "run", str(pipeline), "--node", node, "--listen",
            f"tcp/127.0.0.1:{port}", "--json", "--status-interval", "0", "--set", f"rec.path={out / 'soak.mcap'}",
            "--set", f"lowpass.sample_rate_hz={rate}"]
    args += [a for i in range(PATCHES) for a in ("--set", f"patch{i}.rate_hz={rate}")]
    if duration is not None:
        args += ["--duration", str(duration)]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # from the repository root: the pipeline's model, object and cage paths are relative to it
    # stderr to a file: a pipe nobody reads during a 10-minute run fills up and blocks the node
    err = open(out / f"{node}.stderr.txt", "w")  # noqa: SIM115 - lives as long as the process
    return subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=err, text=True)


def _stderr(out: Path, node: str) -> str:
    return (out / f"{node}.stderr.txt").read_text()[-3000:]


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _wait_ready(name: str, port: int, proc: subprocess.Popen, node: str = "recon", timeout: float = 180.0) -> float:
    """Seconds until every stage of ``node`` runs (models loaded)."""
    from tactoflow.transport import Transport

    t0 = time.monotonic()
    client = Transport.client(name, [f"tcp/127.0.0.1:{port}"])
    try:
        while time.monotonic() - t0 < timeout:
            if proc.poll() is not None:
                raise SystemExit(f"{node} exited {proc.returncode} while starting")
            replies = client.get(f"@stats/{node}", timeout=1.0)
            if replies and all(s["state"] == "running" for s in json.loads(replies[0][1])["stages"].values()):
                return time.monotonic() - t0
            time.sleep(0.2)
    finally:
        client.close()
    raise SystemExit(f"{node} did not start within {timeout:.0f} s")


def soak(duration: float, warmup: float, rate: float, out: Path, tracemalloc: bool = False,
         pipeline: Path = PIPELINE) -> dict:
    from tactoflow.messages import RawFrame, TactileFrame
    from tactoflow.pipeline import load_pipeline
    from tactoflow.recording import inspect_file, read_messages, recording_parts

    port = _free_port()
    recon = _node("recon", port, out, rate, None, trace_warmup=warmup + 2.0 if tracemalloc else None, pipeline=pipeline)
    spec = load_pipeline(pipeline)
    startup_s = {"recon": _wait_ready(spec.name, port, recon)}
    # the other non-patch nodes (multipatch.yaml: 'shape', the reconstruction), started after the hub
    others = {n: _node(n, port, out, rate, None, pipeline=pipeline) for n in spec.nodes
              if n != "recon" and not n.startswith("patch")}
    for n, p in others.items():
        startup_s[n] = _wait_ready(spec.name, port, p, n)
    patches = {i: _node(f"patch{i}", port, out, rate, duration, pipeline=pipeline) for i in range(PATCHES)}
    procs = {"recon": recon, **others, **{f"patch{i}": p for i, p in patches.items()}}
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
        so, _ = p.communicate(timeout=duration + 120)
        if p.returncode != 0:
            raise SystemExit(f"patch{i} exited {p.returncode}:\n{_stderr(out, f'patch{i}')}")
        outputs[f"patch{i}"] = json.loads(so)
    time.sleep(1.0)
    for n, p in others.items():
        p.send_signal(signal.SIGINT)
        so, _ = p.communicate(timeout=120)
        if p.returncode != 0:
            raise SystemExit(f"{n} exited {p.returncode}:\n{_stderr(out, n)}")
        outputs[n] = json.loads(so)
    recon.send_signal(signal.SIGINT)
    so, _ = recon.communicate(timeout=120)
    done.set()
    if recon.returncode != 0:
        raise SystemExit(f"recon exited {recon.returncode}:\n{_stderr(out, 'recon')}")
    outputs["recon"] = json.loads(so)
    wall = time.monotonic() - t0

    path = out / "soak.mcap"
    infos = [inspect_file(part) for part in recording_parts(path)]  # one file, or the parts of a split recording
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
    trace = out / "recon_tracemalloc.txt"
    return {
        "tracemalloc_recon": trace.read_text() if trace.exists() else None,
        "recon_startup_s": startup_s,
        "duration_s": duration, "warmup_s": warmup, "rate_hz": rate, "patches": PATCHES, "wall_s": wall,
        "recording": {"path": str(path), "files": [i["path"] for i in infos],
                      "bytes": sum(i["size_bytes"] for i in infos), "messages": sum(i["message_count"] for i in infos),
                      "complete": all(i["complete"] for i in infos), "problems": [p for i in infos for p in i["problems"]]},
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
        "other_nodes": {n: {sid: {k: st[k] for k in ("processed", "emitted", "dropped", "errors", "latency_p99_ms",
                                                     "counters")} for sid, st in outputs[n]["stages"].items()}
                        for n in others},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="seconds the patches stream (default 600)")
    ap.add_argument("--warmup", type=float, default=60.0, help="seconds excluded from memory and latency (default 60)")
    ap.add_argument("--rate", type=float, default=500.0, help="frame rate of every patch, Hz (default 500)")
    ap.add_argument("--out", help="folder for the recording (default: a temporary folder, removed)")
    ap.add_argument("--json", action="store_true", help="print the full result as JSON")
    ap.add_argument("--pipeline", default=str(PIPELINE), help="pipeline file (default pipelines/multipatch.yaml)")
    ap.add_argument("--tracemalloc", action="store_true",
                    help="diagnose: run the recon node under tracemalloc, diff warm-up vs exit by allocation site")
    args = ap.parse_args()
    warmup = min(args.warmup, args.duration / 3)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        res = soak(args.duration, warmup, args.rate, out, args.tracemalloc, Path(args.pipeline).resolve())
    else:
        with tempfile.TemporaryDirectory() as tmp:
            res = soak(args.duration, warmup, args.rate, Path(tmp), args.tracemalloc, Path(args.pipeline).resolve())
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
