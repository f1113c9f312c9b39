"""A hub whose lossless (``policy: block``) consumers are full still answers, over real Zenoh on loopback.

A full ``block`` input makes its Zenoh subscriber callback wait, and that callback holds
one of Zenoh's receive worker threads (two per process by default). Three patch links
waiting on a stuck consumer used to take both, so the hub stopped reading every other
link: ``tactoflow top`` and the test's stats queries went unanswered, clock exchanges and
liveliness stalled. The runtime now sizes the pool (one worker per link that may block,
plus two): ``tactoflow.transport.reserve_rx_workers``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from tactoflow.messages import RawFrame
from tactoflow.pipeline import parse_pipeline
from tactoflow.plugins import build_plugins
from tactoflow.runtime import NodeRuntime
from tactoflow.transport import RX_SPARE_WORKERS, Transport

from .helpers import REPO_ROOT, free_port

PATCHES = 3
RATE_HZ = 500

# one process per node; the hub's sinks wait in process() until the release file exists (a recorder on a stalled disk)
LAUNCHER = textwrap.dedent("""\
    import json, os, sys, time
    import tactoflow
    from tactoflow.messages import RawFrame
    from tactoflow.pipeline import parse_pipeline
    from tactoflow.plugins import build_plugins
    from tactoflow.runtime import run_pipeline
    from tactoflow.stage import Kind, Port, Stage

    class Gate(Stage):
        name = "t_gate"
        kind = Kind.SINK
        inputs = (Port("in", RawFrame.type_name, ""),)

        def process(self, port, msg, ctx):
            while not os.path.exists(os.environ["TF_RELEASE"]) and not ctx.stopping.is_set():
                time.sleep(0.05)

    class P:
        @tactoflow.hookimpl
        def tactoflow_register_stages(self, registry):
            registry.add(Gate)

    path, node = sys.argv[1], sys.argv[2]
    spec = parse_pipeline(open(path).read(), path, plugins=build_plugins(extra=[P()]))
    print(json.dumps(run_pipeline(spec, node, duration=float(sys.argv[3])), default=str))
    """)


def _pipeline(port: int) -> str:
    lines = [f"name: bp{port}", "zenoh: {hub: hub, listen: " + f"tcp/127.0.0.1:{port}" + "}", "stages:"]
    for i in range(PATCHES):
        lines.append(f"  - {{id: p{i}, node: p{i}, plugin: sim_patch, params: {{patch_id: {i}, rate_hz: {RATE_HZ}}}, "
                     f"outputs: {{raw: raw{i}}}}}")
        lines.append(f"  - {{id: gate{i}, node: hub, plugin: t_gate, inputs: {{in: {{topic: raw{i}, queue: 4, policy: block}}}}}}")
    return "\n".join(lines) + "\n"


def _launch(tmp_path: Path, pipe: Path, node: str, duration: float, env_extra: dict) -> subprocess.Popen:
    launcher = tmp_path / "launch.py"
    launcher.write_text(LAUNCHER)
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    env.update(TF_RELEASE=str(tmp_path / "release"), **env_extra)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, str(launcher), str(pipe), node, str(duration)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _run_stuck(tmp_path: Path, hub_env: dict, stall_s: float = 3.0) -> dict:
    """Three patches streaming into a hub whose gates hold their first frame for ``stall_s`` after their queues
    fill: how many stats queries the hub answered meanwhile, and the nodes' final stats."""
    port = free_port()
    pipe = tmp_path / f"bp{port}.yaml"
    pipe.write_text(_pipeline(port))
    (tmp_path / "release").unlink(missing_ok=True)
    hub = _launch(tmp_path, pipe, "hub", 300, hub_env)
    patches: list[subprocess.Popen] = []
    client = Transport.client(f"bp{port}", [f"tcp/127.0.0.1:{port}"])
    out: dict = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not client.get("@stats/hub", timeout=1.0):
            assert hub.poll() is None, hub.communicate()[1][-3000:]
            time.sleep(0.2)
        patches = [_launch(tmp_path, pipe, f"p{i}", 300, {}) for i in range(PATCHES)]
        # the gates hold their first frame: queues of 4 fill, then each link's callback waits (a hub held to two
        # rx threads may go silent before the last gate is seen full: that silence is the state under test)
        deadline, seen_full = time.monotonic() + 60, False
        while time.monotonic() < deadline:
            replies = client.get("@stats/hub", timeout=2.0)
            if not replies and seen_full:
                break
            full = [json.loads(replies[0][1])["stages"][f"gate{i}"]["queue_depth"]["in"] >= 4
                    for i in range(PATCHES)] if replies else []
            seen_full = seen_full or any(full)
            if full and all(full):
                break
            time.sleep(0.2)
        else:
            raise AssertionError("the hub's gates did not fill within 60 s")
        t_full = time.monotonic()
        time.sleep(1.0)  # every link now has a sample waiting in its callback
        out["asked"] = 5
        out["answered"] = sum(bool(client.get("@stats/hub", timeout=2.0)) for _ in range(out["asked"]))
        time.sleep(max(0.0, stall_s - (time.monotonic() - t_full)))
        (tmp_path / "release").touch()
        # the links that were given up come back, and the next frame shows the gap; a frame lost last, with
        # none after it, could not be counted
        def taken() -> dict | None:
            replies = client.get("@stats/hub", timeout=2.0)
            return {sid: st["processed"] for sid, st in json.loads(replies[0][1])["stages"].items()} if replies else None

        deadline, at_release = time.monotonic() + 30, None
        while time.monotonic() < deadline and at_release is None:
            at_release = taken()
        while time.monotonic() < deadline:  # one more second of frames on every link
            now = taken()
            if now and all(now[sid] > n + RATE_HZ for sid, n in at_release.items()):
                break
            time.sleep(0.2)
    finally:
        (tmp_path / "release").touch()
        client.close()
        # patches first: each waits until the hub took what it sent; then the hub drains its gates
        for group in (patches, [hub]):
            for p in group:
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            for p in group:
                stdout, stderr = p.communicate(timeout=90)
                out.setdefault("stderr", []).append(stderr)
                out.setdefault("final", []).append(json.loads(stdout.strip().splitlines()[-1]) if stdout.strip() else None)
    return out


def test_distributed_hub_with_stuck_lossless_consumers_still_answers_and_counts_what_it_lost(tmp_path):
    run = _run_stuck(tmp_path, {})
    *patches, hub = run["final"]
    assert run["answered"] == run["asked"], run["stderr"][-1][-3000:]
    assert hub["zenoh_rx_workers"] == RX_SPARE_WORKERS + PATCHES
    # a consumer stalled for longer than a lease (1 s) can lose its link, and with it frames: never silently.
    # Every frame a patch emitted was either taken by its gate or counted missing from the sequence
    for i, patch in enumerate(patches):
        emitted = patch["stages"][f"p{i}"]["emitted"]
        taken = hub["stages"][f"gate{i}"]["processed"]
        missing = hub["missing_frames"].get(f"raw{i}", 0)
        print(f"raw{i}: emitted {emitted}, taken {taken}, counted missing {missing}")
        assert taken + missing == emitted


def test_distributed_stuck_lossless_consumers_starve_zenohs_default_two_rx_workers(tmp_path):
    """The control: the same hub held to Zenoh's default pool answers nothing (the test above can fail)."""
    run = _run_stuck(tmp_path, {"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"}, stall_s=0)
    assert run["answered"] == 0, run
    assert run["final"][-1]["zenoh_rx_workers"] is None  # the user's ZENOH_RUNTIME is left alone


def test_distributed_sequence_gaps_of_a_source_topic_are_counted_and_a_restart_is_not():
    spec = parse_pipeline((REPO_ROOT / "pipelines" / "multipatch.yaml").read_text(), "multipatch.yaml",
                          plugins=build_plugins())
    rt = NodeRuntime(spec, "recon", use_transport=False)
    for seq in (0, 1, 2, 5, 6, 10, 0, 1, 3):  # 2 and 3 missing, a restarted patch (0), then 1 more missing
        rt.check_seq("raw0", RawFrame(patch_id=0, seq=seq, device_time_us=0, host_time_ns=0,
                                      adc=np.zeros((10, 10), np.uint16)))
    assert rt.stats()["missing_frames"] == {"raw0": 6}


def test_distributed_rx_workers_counted_per_link_that_may_block():
    """The multipatch hub waits on 4 patch nodes and the shape node; a patch node on nobody."""
    spec = parse_pipeline((REPO_ROOT / "pipelines" / "multipatch.yaml").read_text(), "multipatch.yaml",
                          plugins=build_plugins())
    assert NodeRuntime(spec, "recon")._blocking_producers() == {"patch0", "patch1", "patch2", "patch3", "shape"}
    assert NodeRuntime(spec, "patch0")._blocking_producers() == set()
    assert RX_SPARE_WORKERS == 2


def test_distributed_top_lists_frames_missing_on_a_node():
    from tactoflow.commands.top import _table

    text = _table([{"node": "recon", "stages": {}, "missing_frames": {"raw0": 1329, "raw1": 0}}], set())
    assert "recon: 1329 frames missing on raw0" in text and "raw1" not in text
