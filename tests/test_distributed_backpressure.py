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

from tactoflow.pipeline import parse_pipeline
from tactoflow.plugins import build_plugins
from tactoflow.runtime import NodeRuntime
from tactoflow.transport import RX_SPARE_WORKERS, Transport

from .helpers import REPO_ROOT, free_port

PATCHES = 3

# one process per node; the hub's sinks wait in process() until the release file exists (a recorder on a stalled disk)
LAUNCHER = textwrap.dedent("""\
    import os, sys, time
    from dataclasses import dataclass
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
    run_pipeline(spec, node, duration=float(sys.argv[3]))
    """)


def _pipeline(port: int) -> str:
    lines = [f"name: bp{port}", "zenoh: {hub: hub, listen: " + f"tcp/127.0.0.1:{port}" + "}", "stages:"]
    for i in range(PATCHES):
        lines.append(f"  - {{id: p{i}, node: p{i}, plugin: sim_patch, params: {{patch_id: {i}, rate_hz: 500}}, "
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


def _answered_while_stuck(tmp_path: Path, hub_env: dict) -> tuple[int, int, str]:
    """(stats queries the hub answered, queries asked) while every patch link waits on a stuck gate."""
    port = free_port()
    pipe = tmp_path / f"bp{port}.yaml"
    pipe.write_text(_pipeline(port))
    (tmp_path / "release").unlink(missing_ok=True)
    hub = _launch(tmp_path, pipe, "hub", 120, hub_env)
    procs = [hub]
    client = Transport.client(f"bp{port}", [f"tcp/127.0.0.1:{port}"])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not client.get("@stats/hub", timeout=1.0):
            assert hub.poll() is None, hub.communicate()[1][-3000:]
            time.sleep(0.2)
        procs += [_launch(tmp_path, pipe, f"p{i}", 120, {}) for i in range(PATCHES)]
        # the gates hold their first frame: queues of 4 fill, then each link's callback waits
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            replies = client.get("@stats/hub", timeout=2.0)
            if replies and all(json.loads(replies[0][1])["stages"][f"gate{i}"]["queue_depth"]["in"] >= 4
                               for i in range(PATCHES)):
                break
            time.sleep(0.2)
        else:
            raise AssertionError("the hub's gates did not fill within 60 s")
        time.sleep(1.0)  # every link now has a sample waiting in its callback
        asked = 5
        answered = sum(bool(client.get("@stats/hub", timeout=2.0)) for _ in range(asked))
        (tmp_path / "release").touch()
    finally:
        client.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        errs = [p.communicate(timeout=60)[1] for p in procs]
    return answered, asked, errs[0]


def test_distributed_hub_with_stuck_lossless_consumers_still_answers_queries(tmp_path):
    answered, asked, err = _answered_while_stuck(tmp_path, {})
    assert answered == asked, err[-3000:]


def test_distributed_stuck_lossless_consumers_starve_zenohs_default_two_rx_workers(tmp_path):
    """The control: the same hub held to Zenoh's default pool answers nothing (the test above can fail)."""
    answered, asked, _ = _answered_while_stuck(tmp_path, {"ZENOH_RUNTIME": "(rx: (worker_threads: 2))"})
    assert answered == 0


def test_distributed_rx_workers_counted_per_link_that_may_block():
    """The multipatch hub waits on 4 patch nodes and the shape node; a patch node on nobody."""
    spec = parse_pipeline((REPO_ROOT / "pipelines" / "multipatch.yaml").read_text(), "multipatch.yaml",
                          plugins=build_plugins())
    assert NodeRuntime(spec, "recon")._blocking_producers() == {"patch0", "patch1", "patch2", "patch3", "shape"}
    assert NodeRuntime(spec, "patch0")._blocking_producers() == set()
    assert RX_SPARE_WORKERS == 2
