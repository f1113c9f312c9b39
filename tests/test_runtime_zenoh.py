"""The runtime over real Zenoh on loopback: two processes, queues, errors, live parameters, shutdown."""

from __future__ import annotations

import json
import signal
import textwrap
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

import tactoflow
from tactoflow.errors import TactoflowError
from tactoflow.messages import TactileFrame
from tactoflow.pipeline import load_pipeline, parse_pipeline
from tactoflow.plugins import build_plugins
from tactoflow.recording import inspect_file, read_messages
from tactoflow.runtime import NodeRuntime, run_pipeline
from tactoflow.stage import Kind, Port, Stage, param
from tactoflow.transport import Transport

from .helpers import cli, free_port, popen_cli, write


def _split_yaml(name: str, port: int, source: str, hub: str, node: str, rec_path: str, rec_topics: tuple[str, ...]) -> str:
    """A source on node ``hub`` (one YAML flow line), and on ``node`` calibration and a recorder of ``rec_topics``."""
    rec_inputs = ", ".join(f"{t}: {{topic: {t}, queue: 1000, policy: block}}" for t in rec_topics)
    return textwrap.dedent(f"""\
        name: {name}
        zenoh: {{hub: {hub}, listen: tcp/127.0.0.1:{port}}}
        stages:
          - {source}
          - id: calib
            node: {node}
            plugin: calibrate
            params: {{baseline_frames: 1}}
            inputs: {{raw: {{topic: raw, queue: 1000, policy: block}}}}
            outputs: {{out: tactile}}
          - id: rec
            node: {node}
            plugin: record
            params: {{path: {rec_path}}}
            inputs: {{{rec_inputs}}}
        """)


def _two_node_yaml(port: int, frames: int) -> str:
    return _split_yaml(f"split{port}", port, "{id: patch, node: sense, plugin: sim_patch, "
                       f"params: {{frames: {frames}, rate_hz: 500}}, outputs: {{raw: raw}}}}",
                       "sense", "compute", "split.mcap", ("raw", "tactile"))


def test_runtime_same_pipeline_split_over_two_processes(tmp_path):
    port = free_port()
    pipe = write(tmp_path / "split.yaml", _two_node_yaml(port, 400))
    compute = popen_cli("run", str(pipe), "--node", "compute", "--duration", "6", "--json", "--status-interval", "0", cwd=tmp_path)
    time.sleep(1.5)  # the consumer subscribes before the source starts
    sense = cli("run", str(pipe), "--node", "sense", "--json", "--status-interval", "0", cwd=tmp_path, timeout=60)
    out, err = compute.communicate(timeout=60)
    assert sense.returncode == 0, sense.stderr
    assert compute.returncode == 0, err
    s_stats, c_stats = json.loads(sense.stdout), json.loads(out)
    assert set(s_stats["stages"]) == {"patch"} and set(c_stats["stages"]) == {"calib", "rec"}
    assert s_stats["stages"]["patch"]["emitted"] == 400
    info = inspect_file(tmp_path / "split.mcap")
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts == {"raw": 400, "tactile": 399}
    seqs = [RawFrameSeq(m.data) for m in read_messages(tmp_path / "split.mcap", topics=["raw"])]
    assert seqs == list(range(400))

    # the same file runs in one process, changing nothing else
    one = cli("run", str(pipe), "--json", "--status-interval", "0", "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=tmp_path)
    assert one.returncode == 0, one.stderr
    assert json.loads(one.stdout)["stages"]["rec"]["counters"]["recorded"] == 799


def RawFrameSeq(data: bytes) -> int:
    from tactoflow.messages import RawFrame

    return RawFrame.decode(data).seq


# ----------------------------------------------------------------- in-process behaviour


class Slow(Stage):
    name = "t_slow"
    kind = Kind.FILTER
    inputs = (Port("in", TactileFrame.type_name, ""),)
    outputs = (Port("out", TactileFrame.type_name, ""),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        delay: float = param(0.002, "")
        fail_every: int = param(0, "raise on every n-th message (0 = never)")
        fail_start: bool = param(False, "start() raises a plain RuntimeError (a plugin's own failure)")

    def start(self, ctx):
        if self.params.fail_start:
            raise RuntimeError("device busy")
        self.n = 0

    def process(self, port, msg, ctx):
        self.n += 1
        if self.params.fail_every and self.n % self.params.fail_every == 0:
            raise RuntimeError(f"synthetic failure {self.n}")
        time.sleep(self.params.delay)
        ctx.emit("out", msg)


class Collect(Stage):
    name = "t_collect"
    kind = Kind.SINK
    inputs = (Port("in", TactileFrame.type_name, ""),)
    got: list = []

    def process(self, port, msg, ctx):
        Collect.got.append(msg.seq)


class _P:
    @tactoflow.hookimpl
    def tactoflow_register_stages(self, registry):
        registry.add(Slow)
        registry.add(Collect)


def _spec(policy: str, fail_every: int = 0, on_error: str = "continue", queue: int = 4, fail_start: bool = False):
    plugins = build_plugins(extra=[_P()])
    text = textwrap.dedent(f"""\
        name: q
        stages:
          - id: patch
            plugin: sim_patch
            params: {{frames: 200, realtime: false}}
            outputs: {{raw: raw}}
          - id: calib
            plugin: calibrate
            params: {{baseline_frames: 1}}
            inputs: {{raw: {{topic: raw, queue: 1000, policy: block}}}}
            outputs: {{out: t}}
          - id: slow
            plugin: t_slow
            params: {{delay: 0.002, fail_every: {fail_every}, fail_start: {str(fail_start).lower()}}}
            on_error: {on_error}
            inputs: {{in: {{topic: t, queue: {queue}, policy: {policy}}}}}
            outputs: {{out: out}}
          - id: sink
            plugin: t_collect
            inputs: {{in: {{topic: out, queue: 1000, policy: block}}}}
        """)
    return parse_pipeline(text, "q.yaml", plugins=plugins)


def test_runtime_drop_oldest_counts_drops():
    Collect.got = []
    final = run_pipeline(_spec("drop_oldest"), use_transport=False, install_signals=False, duration=30)
    s = final["stages"]["slow"]
    assert s["dropped"] > 0
    assert s["processed"] + s["dropped"] == 199
    assert len(Collect.got) == s["processed"]
    assert Collect.got == sorted(Collect.got)


def test_runtime_block_policy_loses_nothing():
    Collect.got = []
    final = run_pipeline(_spec("block"), use_transport=False, install_signals=False, duration=30)
    assert final["stages"]["slow"]["dropped"] == 0
    assert Collect.got == list(range(1, 200))


def test_runtime_stage_whose_start_raises_stops_the_run_with_one_line():
    with pytest.raises(TactoflowError) as e:
        run_pipeline(_spec("block", fail_start=True), use_transport=False, install_signals=False, duration=30)
    assert str(e.value).startswith("stage 'slow' (t_slow) could not start: RuntimeError: device busy; ")
    assert "\n" not in str(e.value) and isinstance(e.value.__cause__, RuntimeError)


def test_runtime_error_in_process_is_counted_and_pipeline_continues():
    Collect.got = []
    final = run_pipeline(_spec("block", fail_every=10), use_transport=False, install_signals=False, duration=30)
    s = final["stages"]["slow"]
    assert s["errors"] == 19
    assert "synthetic failure" in s["last_error"]
    assert len(Collect.got) == 199 - 19
    assert final["stop_reason"] == "every source finished"


def test_runtime_on_error_stop_stops_the_pipeline():
    final = run_pipeline(_spec("block", fail_every=10, on_error="stop"), use_transport=False, install_signals=False, duration=30)
    assert "on_error policy is 'stop'" in final["stop_reason"]
    assert final["stages"]["slow"]["errors"] >= 1
    assert final["stages"]["slow"]["processed"] < 199


def test_runtime_undecodable_bytes_are_counted_and_dropped():
    port = free_port()
    text = textwrap.dedent(f"""\
        name: dec{port}
        zenoh: {{listen: tcp/127.0.0.1:{port}}}
        topics: {{tactile: TactileFrame}}
        stages:
          - id: med
            plugin: median
            inputs: {{in: tactile}}
            outputs: {{out: filtered}}
        """)
    spec = parse_pipeline(text)
    rt = NodeRuntime(spec)
    rt.start()
    client = Transport.client(spec.name, [f"tcp/127.0.0.1:{port}"])
    try:
        pub = client.publisher("tactile", reliable_block=True)
        time.sleep(1.0)
        good = TactileFrame(patch_id=0, time_ns=1, values=np.ones((10, 10), np.float32)).encode()
        for payload in (b"\x00garbage\xff" * 3, good, b"\x08\x96\x01junk", good):
            pub(payload)
        deadline = time.time() + 5
        while time.time() < deadline and rt.by_id["med"].stats.processed < 2:
            time.sleep(0.05)
    finally:
        client.close()
        final = rt.shutdown()
    assert final["stages"]["med"]["processed"] == 2
    assert final["stages"]["med"]["decode_errors"] == 2
    assert final["decode_errors"] == {"tactile": 2}


def _demo(tmp_path, repo_root, *args: str):
    """pipelines/demo.yaml from the repository root (its checkpoint path is relative to it), outputs in tmp_path."""
    return popen_cli("run", str(repo_root / "pipelines" / "demo.yaml"), "--set", f"rec.path={tmp_path / 'demo.mcap'}",
                     "--set", f"viewer.path={tmp_path / 'demo.rrd'}", "--status-interval", "0", *args, cwd=repo_root)


def test_runtime_live_param_get_set_over_zenoh(tmp_path, repo_root):
    port = free_port()
    proc = _demo(tmp_path, repo_root, "--duration", "20", "--listen", f"tcp/127.0.0.1:{port}")
    try:
        ep = f"tcp/127.0.0.1:{port}"
        got = cli("param", "get", "lowpass.cutoff_hz", "--connect", ep, "--timeout", "10")
        assert got.returncode == 0, got.stderr
        assert got.stdout.strip() == "lowpass.cutoff_hz = 10.0"
        setp = cli("param", "set", "lowpass.cutoff_hz", "8", "--connect", ep)
        assert setp.returncode == 0 and setp.stdout.strip() == "lowpass.cutoff_hz = 8.0", setp.stderr
        assert cli("param", "get", "lowpass.cutoff_hz", "--connect", ep).stdout.strip() == "lowpass.cutoff_hz = 8.0"
        refused = cli("param", "set", "lowpass.order", "4", "--connect", ep)
        assert refused.returncode == 2 and "not live-settable" in refused.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    assert proc.returncode == 0


def _wait_all_running(ep: str, proc, timeout: float = 90.0) -> None:
    """Poll `tactoflow top` until every stage of the pipeline behind ``ep`` reports running."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the pipeline exited before all its stages started"
        top = cli("top", "--once", "--connect", ep, "--timeout", "5")
        rows = [line.split() for line in top.stdout.strip().splitlines()[1:]] if top.returncode == 0 else []
        if rows and all(r[2] == "running" and r[3] == "yes" for r in rows):
            return
        time.sleep(0.5)
    raise AssertionError(f"not every stage was running after {timeout:.0f} s")


def test_runtime_sigterm_shuts_down_cleanly_and_finalises_recording(tmp_path, repo_root):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = _demo(tmp_path, repo_root, "--listen", ep)
    _wait_all_running(ep, proc)  # the deformer loads its model first (seconds on a loaded machine)
    time.sleep(3)  # then ~3 s of frames (the simulated patch runs at 200 Hz)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    assert time.monotonic() - t0 < 10
    assert proc.returncode == 0, err
    assert "received SIGTERM" in err
    info = inspect_file(tmp_path / "demo.mcap")
    assert info["complete"] and info["summary"] and not info["problems"]
    assert info["message_count"] > 100


def test_runtime_top_shows_live_stages(tmp_path, repo_root):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = _demo(tmp_path, repo_root, "--duration", "300", "--listen", ep)
    try:
        deadline = time.monotonic() + 90
        while True:  # the deformer loads its model first; tokens are declared once every stage has started
            top = cli("top", "--once", "--connect", ep, "--timeout", "10")
            assert top.returncode == 0, top.stderr
            rows = {line.split()[1]: line.split() for line in top.stdout.strip().splitlines()[1:]}
            if all(r[2] == "running" and r[3] == "yes" for r in rows.values()) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert set(rows) == {s.id for s in load_pipeline(repo_root / "pipelines" / "demo.yaml").stages}
        assert all(r[0] == "main" and r[2] == "running" and r[3] == "yes" for r in rows.values())
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    gone = cli("top", "--once", "--connect", ep, "--timeout", "1")
    assert gone.returncode == 2 and "is it running?" in gone.stderr


def test_runtime_one_stats_query_is_answered_by_every_node(tmp_path):
    """`tactoflow top` asks ``@stats/*`` once: each node's reply has its own key (a reply on the query's
    wildcard key was consolidated with the others' by Zenoh, and only one node was heard)."""
    port = free_port()
    spec = parse_pipeline(textwrap.dedent(f"""\
        name: st{port}
        zenoh: {{hub: hub, listen: tcp/127.0.0.1:{port}}}
        stages:
          - {{id: patch, node: a, plugin: sim_patch, outputs: {{raw: raw}}}}
          - {{id: patch_b, node: b, plugin: sim_patch, params: {{patch_id: 1}}, outputs: {{raw: raw_b}}}}
          - {{id: rec, node: hub, plugin: record, params: {{path: st.mcap}}, inputs: {{raw: raw, raw_b: raw_b}}}}
        """), "st.yaml", plugins=build_plugins())
    nodes = {name: Transport(spec, hub=name == "hub", node=name) for name in ("hub", "a", "b")}
    client = Transport.client(spec.name, [f"tcp/127.0.0.1:{port}"])
    try:
        for name, t in nodes.items():
            t.queryable(f"@stats/{name}", lambda suffix, payload, name=name: json.dumps({"node": name}).encode())
        deadline, heard = time.monotonic() + 20, []
        while time.monotonic() < deadline:  # the client meets the other peers through the hub (gossip)
            heard = sorted(json.loads(data)["node"] for _, data in client.get("@stats/*", timeout=2.0))
            if heard == ["a", "b", "hub"]:
                break
            time.sleep(0.2)
        assert heard == ["a", "b", "hub"]
        keys = sorted(key for key, _ in client.get("@stats/*", timeout=2.0))
        assert keys == ["@stats/a", "@stats/b", "@stats/hub"]
    finally:
        client.close()
        for t in nodes.values():
            t.close()


def test_runtime_param_with_wildcard_pipeline_name_of_any_length(tmp_path):
    port = free_port()
    pipe = write(tmp_path / "long.yaml", textwrap.dedent(f"""\
        name: a_much_longer_pipeline_name
        zenoh: {{listen: tcp/127.0.0.1:{port}}}
        stages:
          - id: patch
            plugin: sim_patch
            params: {{model: simple}}
            outputs: {{raw: raw}}
          - id: calib
            plugin: calibrate
            inputs: {{raw: raw}}
            outputs: {{out: tactile}}
          - id: lowpass
            plugin: iir_lowpass
            inputs: {{in: tactile}}
            outputs: {{out: smooth}}
        """))
    proc = popen_cli("run", str(pipe), "--duration", "20", "--status-interval", "0", cwd=tmp_path)
    try:
        ep = f"tcp/127.0.0.1:{port}"
        got = cli("param", "set", "lowpass.cutoff_hz", "9", "--connect", ep, "--timeout", "10")
        assert got.returncode == 0, got.stderr
        assert got.stdout.strip() == "lowpass.cutoff_hz = 9.0"
        bad = cli("param", "get", "nosuch.thing", "--connect", ep)
        assert bad.returncode == 2 and "has no stage 'nosuch'" in bad.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)


def test_runtime_param_reaches_the_node_that_runs_the_stage(tmp_path):
    """Every node serves @param/**; only the one running the stage answers (a bystander's 'not here' error
    on the same key could be the one reply Zenoh kept)."""
    port = free_port()
    pipe = write(tmp_path / "two.yaml", textwrap.dedent(f"""\
        name: two{port}
        zenoh: {{hub: hub, listen: tcp/127.0.0.1:{port}}}
        stages:
          - {{id: patch, node: a, plugin: sim_patch, params: {{rate_hz: 200}}, outputs: {{raw: raw}}}}
          - {{id: calib, node: a, plugin: calibrate, inputs: {{raw: raw}}, outputs: {{out: tactile}}}}
          - {{id: lowpass, node: hub, plugin: iir_lowpass, inputs: {{in: tactile}}, outputs: {{out: smooth}}}}
        """))
    ep = f"tcp/127.0.0.1:{port}"
    procs = [popen_cli("run", str(pipe), "--node", n, "--listen", ep, "--duration", "60", "--status-interval", "0",
                       cwd=tmp_path) for n in ("hub", "a")]
    try:
        for _ in range(5):  # asked five times: each answer comes from the node that runs the stage
            hub_side = cli("param", "get", "lowpass.cutoff_hz", "--connect", ep, "--timeout", "20")
            assert hub_side.returncode == 0 and hub_side.stdout.strip() == "lowpass.cutoff_hz = 10.0", hub_side.stderr
            a_side = cli("param", "get", "patch.rate_hz", "--connect", ep, "--timeout", "20")
            assert a_side.returncode == 0 and a_side.stdout.strip() == "patch.rate_hz = 200.0", a_side.stderr
        bad = cli("param", "get", "nosuch.thing", "--connect", ep, "--timeout", "5")
        assert bad.returncode == 2 and "has no stage 'nosuch'" in bad.stderr
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            p.communicate(timeout=30)


def test_runtime_json_stdout_carries_only_json_while_zenoh_logs(tmp_path):
    """Zenoh's (Rust) logger writes to fd 1; `run --json` keeps it off stdout (it goes to stderr)."""
    port = free_port()
    pipe = write(tmp_path / "p.yaml", _two_node_yaml(port, 200))
    # RUST_LOG=info: Zenoh logs its id, its listening endpoint and the closing session
    proc = cli("run", str(pipe), "--json", "--duration", "3", "--status-interval", "0", env={"RUST_LOG": "info"},
               cwd=tmp_path)  # its recorder writes split.mcap where it runs
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)  # the whole of stdout is one JSON document
    assert stats["stages"]["patch"]["emitted"] == 200
    assert "Zenoh can be reached at" in proc.stderr and "zenoh" not in proc.stdout.lower().replace('"zenoh', "")
    assert "invalid" not in proc.stdout


def test_runtime_max_hz_throttles_an_input_and_counts_the_rest():
    spec = parse_pipeline(textwrap.dedent("""\
        name: thr
        stages:
          - {id: patch, plugin: sim_patch, params: {frames: 500, rate_hz: 500}, outputs: {raw: raw}}
          - id: calib
            plugin: calibrate
            params: {baseline_frames: 1}
            inputs: {raw: {topic: raw, queue: 64, policy: block, max_hz: 20}}
            outputs: {out: cal}
        """), "thr.yaml")
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=10)
    calib = final["stages"]["calib"]
    # 1 s of frames at 500 Hz, at most 20 a second taken: about 20 processed, the rest counted
    assert 10 <= calib["processed"] <= 25 and calib["processed"] + calib["counters"]["throttled"] == 500, calib
    assert calib["dropped"] == 0


@pytest.mark.parametrize("value", [0, -1, "fast", True], ids=["zero", "negative", "string", "bool"])
def test_runtime_max_hz_must_be_positive(value):
    from tactoflow.pipeline import PipelineError

    with pytest.raises(PipelineError) as e:
        parse_pipeline("name: x\nstages:\n  - {id: p, plugin: sim_patch, outputs: {raw: raw}}\n"
                       f"  - {{id: c, plugin: calibrate, inputs: {{raw: {{topic: raw, max_hz: {json.dumps(value)}}}}}, "
                       "outputs: {out: o}}\n", "x.yaml")
    assert "max_hz is messages a second > 0" in str(e.value)


def _replay_split_yaml(port: int) -> str:
    return _split_yaml(f"replay{port}", port, "{id: replay, node: rig, plugin: mcap_replay, "
                       "params: {path: raw.mcap, rate: 0}, outputs: {raw: raw}}", "rig", "host", "host.mcap", ("tactile",))


def test_runtime_replay_on_one_host_consumers_on_another_that_lacks_the_recording(tmp_path):
    """`run --node host` needs no copy of the rig's recording: the replayed topics take the
    types the host's stages expect (before, loading the pipeline opened the recording on every host)."""
    rig, host = tmp_path / "rig", tmp_path / "host"
    rig.mkdir(), host.mkdir()
    make = write(rig / "make.yaml", "name: make\nstages:\n  - {id: p, plugin: sim_patch, params: {frames: 300, rate_hz: 500}, "
                                    "outputs: {raw: raw}}\n  - {id: r, plugin: record, params: {path: raw.mcap}, "
                                    "inputs: {raw: {topic: raw, queue: 1000, policy: block}}}\n")
    assert cli("run", str(make), "--listen", f"tcp/127.0.0.1:{free_port()}", cwd=rig).returncode == 0
    port = free_port()
    pipe = write(tmp_path / "split.yaml", _replay_split_yaml(port))
    assert cli("validate", str(pipe), "--node", "host", cwd=host).returncode == 0
    whole = cli("validate", str(pipe), cwd=host)  # every node's stages: the rig's recording is missing here
    assert whole.returncode == 2 and "raw.mcap" in whole.stderr and "Traceback" not in whole.stderr, whole.stderr
    consumer = popen_cli("run", str(pipe), "--node", "host", "--duration", "6", "--json", "--status-interval", "0", cwd=host)
    time.sleep(1.5)  # the consumer subscribes before the replay starts
    source = cli("run", str(pipe), "--node", "rig", "--json", "--status-interval", "0", cwd=rig, timeout=60)
    out, err = consumer.communicate(timeout=60)
    assert source.returncode == 0, source.stderr
    assert consumer.returncode == 0, err
    assert json.loads(source.stdout)["stages"]["replay"]["emitted"] == 300
    counts = {t["topic"]: t["count"] for t in inspect_file(host / "host.mcap")["topics"]}
    assert counts == {"tactile": 299}
