"""Health inside one node: watchdog (hung stages), restart policy with backoff, stale inputs, patch ids."""

from __future__ import annotations

import textwrap
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

import tactoflow
from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.pipeline import PipelineError, parse_pipeline
from tactoflow.plugins import build_plugins
from tactoflow.runtime import ClockEstimator, NodeRuntime, _TopicClock, run_pipeline
from tactoflow.stage import Kind, Port, Stage, param


class Ticks(Stage):
    """A source of numbered frames; may pause (a frozen patch) or raise (a crashing driver)."""

    name = "t_ticks"
    kind = Kind.SOURCE
    outputs = (Port("out", TactileFrame.type_name, ""),)
    starts = 0

    @dataclass(frozen=True, kw_only=True)
    class Params:
        frames: int = param(200, "")
        period: float = param(0.002, "")
        pause_at: int = param(-1, "sleep pause_s at this frame")
        pause_s: float = param(0.0, "")
        fail_starts: int = param(0, "the first n runs raise after 5 frames")
        patch_id: int = param(0, "")

    def run(self, ctx):
        Ticks.starts += 1
        run_no = Ticks.starts
        for i in range(self.params.frames):
            if ctx.stopping.is_set():
                return
            if run_no <= self.params.fail_starts and i == 5:
                raise RuntimeError(f"driver crashed (run {run_no})")
            if i == self.params.pause_at:
                ctx.stopping.wait(self.params.pause_s)
            ctx.emit("out", TactileFrame(patch_id=self.params.patch_id, time_ns=time.time_ns(),
                                         values=np.zeros((2, 2), np.float32), seq=i))
            ctx.stopping.wait(self.params.period)
        ctx.request_stop()


class Stuck(Stage):
    """Hangs in process() on one message (a driver call that never returns)."""

    name = "t_stuck"
    kind = Kind.FILTER
    inputs = (Port("in", TactileFrame.type_name, ""),)
    outputs = (Port("out", TactileFrame.type_name, ""),)
    release = threading.Event()
    instances = 0

    @dataclass(frozen=True, kw_only=True)
    class Params:
        hang_at: int = param(20, "")

    def start(self, ctx):
        Stuck.instances += 1
        self.first = Stuck.instances == 1

    def process(self, port, msg, ctx):
        if self.first and msg.seq == self.params.hang_at:
            Stuck.release.wait(30)
        ctx.emit("out", msg)


class Sink(Stage):
    name = "t_sink"
    kind = Kind.SINK
    inputs = (Port("in", TactileFrame.type_name, ""),)
    got: list = []
    stale_seen: list = []

    def process(self, port, msg, ctx):
        Sink.got.append(msg.seq)
        Sink.stale_seen.append(bool(ctx.stale_inputs()))


class _P:
    @tactoflow.hookimpl
    def tactoflow_register_stages(self, registry):
        for cls in (Ticks, Stuck, Sink):
            registry.add(cls)


def _spec(text: str):
    return parse_pipeline(textwrap.dedent(text), "health.yaml", plugins=build_plugins(extra=[_P()]))


def _reset():
    Ticks.starts, Stuck.instances = 0, 0
    Stuck.release.clear()
    Sink.got, Sink.stale_seen = [], []


def _hang_pipeline(restart: str) -> str:
    return f"""\
        name: hang
        stages:
          - {{id: src, plugin: t_ticks, params: {{frames: 300, period: 0.002}}, outputs: {{out: a}}}}
          - id: stuck
            plugin: t_stuck
            watchdog: 0.3
            restart: {restart}
            inputs: {{in: {{topic: a, queue: 1000, policy: block}}}}
            outputs: {{out: b}}
          - {{id: sink, plugin: t_sink, inputs: {{in: {{topic: b, queue: 1000, policy: block}}}}}}
        """


def test_distributed_watchdog_reports_hung_stage_and_restarts_it_on_failure():
    _reset()
    spec = _spec(_hang_pipeline("{policy: on-failure, backoff: 0.05}"))
    try:
        final = run_pipeline(spec, use_transport=False, install_signals=False, duration=20)
    finally:
        Stuck.release.set()
    s = final["stages"]["stuck"]
    assert s["hangs"] == 1 and s["restarts"] == 1
    assert Stuck.instances == 2
    # the message it hung on is lost with the abandoned instance; every later one gets through, in order
    assert Sink.got == [i for i in range(300) if i != 20]
    events = [e["event"] for e in final["events"] if e["stage"] == "stuck"]
    assert events[:3] == ["hung", "restarting", "restarted"]
    assert final["stop_reason"] == "stage 'src' asked to stop"


def test_distributed_watchdog_without_restart_reports_hung_until_it_returns():
    _reset()
    spec = _spec(_hang_pipeline("never"))
    rt = NodeRuntime(spec, use_transport=False)
    rt.start()
    try:
        deadline = time.monotonic() + 10
        while rt.by_id["stuck"].stats.state != "hung" and time.monotonic() < deadline:
            time.sleep(0.02)
        hung = rt.stats()["stages"]["stuck"]
        assert hung["state"] == "hung" and hung["hangs"] == 1 and hung["restarts"] == 0
        Stuck.release.set()  # the call returns: the same instance carries on
        deadline = time.monotonic() + 10
        while len(Sink.got) < 300 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert rt.by_id["stuck"].stats.state == "running"
    finally:
        Stuck.release.set()
        final = rt.shutdown()
    assert Sink.got == list(range(300)) and Stuck.instances == 1
    assert final["stages"]["stuck"]["hangs"] == 1


def test_distributed_source_restarts_on_failure_with_backoff():
    _reset()
    spec = _spec("""\
        name: rs
        stages:
          - {id: src, plugin: t_ticks, params: {frames: 30, period: 0.001, fail_starts: 2},
             restart: {policy: on-failure, backoff: 0.1, max_backoff: 1}, outputs: {out: a}}
          - {id: sink, plugin: t_sink, inputs: {in: {topic: a, queue: 1000, policy: block}}}
        """)
    t0 = time.monotonic()
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=20)
    elapsed = time.monotonic() - t0
    s = final["stages"]["src"]
    assert s["restarts"] == 2 and s["errors"] == 2 and Ticks.starts == 3
    assert "driver crashed (run 2)" in s["last_error"]
    assert Sink.got == list(range(5)) * 2 + list(range(30))
    assert elapsed >= 0.1 + 0.2  # backoff doubled: 0.1 s then 0.2 s


def test_distributed_restart_never_leaves_a_crashed_source_failed():
    _reset()
    spec = _spec("""\
        name: rn
        stages:
          - {id: src, plugin: t_ticks, params: {frames: 30, fail_starts: 1}, outputs: {out: a}}
          - {id: sink, plugin: t_sink, inputs: {in: {topic: a, queue: 1000, policy: block}}}
        """)
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=20)
    assert final["stages"]["src"]["state"] == "failed" and final["stages"]["src"]["restarts"] == 0
    assert Sink.got == list(range(5))


def test_distributed_restart_gives_up_after_max_restarts():
    _reset()
    spec = _spec("""\
        name: rg
        stages:
          - {id: src, plugin: t_ticks, params: {frames: 30, fail_starts: 10},
             restart: {policy: on-failure, backoff: 0.01, max_restarts: 2}, outputs: {out: a}}
          - {id: sink, plugin: t_sink, inputs: {in: {topic: a, queue: 1000, policy: block}}}
        """)
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=20)
    s = final["stages"]["src"]
    assert s["restarts"] == 2 and s["errors"] == 3 and s["state"] == "failed"


def test_distributed_silent_input_is_flagged_stale_and_recovers():
    _reset()
    spec = _spec("""\
        name: st
        stages:
          - {id: src, plugin: t_ticks, params: {frames: 100, period: 0.002, pause_at: 50, pause_s: 0.8}, outputs: {out: a}}
          - {id: sink, plugin: t_sink, inputs: {in: {topic: a, queue: 1000, policy: block, stale_after: 0.2}}}
        """)
    rt = NodeRuntime(spec, use_transport=False)
    rt.start()
    try:
        deadline = time.monotonic() + 10
        while len(Sink.got) < 50 and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.5)  # well into the 0.8 s pause: past stale_after plus a health tick
        during = rt.by_id["sink"].ctx.stale_inputs(), rt.stats()["stages"]["sink"]
        rt.wait(10)
    finally:
        final = rt.shutdown()
    assert during[0] == {"in"} and during[1]["stale_inputs"] == ["in"]
    assert during[1]["inputs"]["in"]["state"] == "stale" and "no message for" in during[1]["inputs"]["in"]["reason"]
    assert [(e["event"], e["port"]) for e in final["events"]] == [("stale", "in"), ("rejoined", "in")]
    assert final["stages"]["sink"]["inputs"]["in"]["stale_events"] == 1
    assert final["stages"]["sink"]["inputs"]["in"]["state"] == "ok"
    assert not any(Sink.stale_seen[:50]) and not any(Sink.stale_seen[60:]) and Sink.got == list(range(100))


def test_distributed_patch_id_used_twice_is_refused_at_load():
    with pytest.raises(PipelineError) as e:
        _spec("""\
            name: dup
            stages:
              - {id: p0, plugin: sim_patch, params: {patch_id: 1}, outputs: {raw: raw0}}
              - {id: p1, plugin: sim_patch, params: {patch_id: 1}, outputs: {raw: raw1}}
              - {id: rec, plugin: record, params: {path: x.mcap}, inputs: [raw0, raw1]}
            """)
    assert str(e.value).startswith("health.yaml:4: patch id 1 is used by stages 'p0'")
    assert "give each patch its own patch_id" in str(e.value)


def test_distributed_patch_id_used_twice_at_run_time_is_counted():
    _reset()
    # two devices that report the same id at run time (the YAML said 0 and 7: the id comes from the hardware)
    spec = _spec("""\
        name: dup2
        stages:
          - {id: a, plugin: t_ticks, params: {frames: 20, patch_id: 0}, outputs: {out: ta}}
          - {id: b, plugin: t_ticks, params: {frames: 20, patch_id: 7}, outputs: {out: tb}}
          - {id: sa, plugin: t_sink, inputs: {in: {topic: ta, queue: 100, policy: block}}}
          - {id: sb, plugin: t_sink, inputs: {in: {topic: tb, queue: 100, policy: block}}}
        """)
    rt = NodeRuntime(spec, use_transport=False)
    rt.runners[1].stage.params = type(rt.runners[1].stage.params)(frames=20, patch_id=0)  # the device says 0 too
    rt.start()
    rt.wait(10)
    final = rt.shutdown()
    conflicts = final["patch_id_conflicts"]
    assert list(conflicts) in (["0:ta,tb"], ["0:tb,ta"]) and list(conflicts.values())[0] >= 1
    assert any(e["event"] == "patch_id_conflict" for e in final["events"])


@pytest.mark.parametrize("restart,fix", [
    ("sometimes", "restart policy must be 'never' or 'on-failure'"),
    ("{policy: on-failure, backof: 1}", "unknown key 'backof'"),
    ("{policy: on-failure, backoff: -1}", "restart.backoff must be a number >= 0"),
], ids=["bad-policy", "typo", "negative"])
def test_distributed_bad_restart_key_names_the_fix(restart, fix):
    with pytest.raises(PipelineError) as e:
        _spec(f"""\
            name: bad
            stages:
              - {{id: src, plugin: t_ticks, restart: {restart}, outputs: {{out: a}}}}
              - {{id: sink, plugin: t_sink, inputs: {{in: a}}}}
            """)
    assert str(e.value).startswith("health.yaml:3:") and fix in str(e.value)


# ----------------------------------------------------------------- clock estimation


def _exchange(true_offset_ns: int, t_local: int, up_ns: int, down_ns: int) -> tuple[int, int, int]:
    """A query leaving at local t_local, ``up`` ns to the reference, ``down`` ns back."""
    t1 = t_local + up_ns - true_offset_ns
    return t_local, t1, t_local + up_ns + down_ns


def test_distributed_clock_estimate_takes_the_fastest_exchange():
    rng = np.random.default_rng(0)
    c = ClockEstimator(window=16)
    true = 2_500_000_000
    for i in range(16):
        # queueing delay only ever adds, and asymmetrically
        up, down = 100_000 + int(rng.exponential(2e6)), 100_000 + int(rng.exponential(2e6))
        c.add(*_exchange(true, i * 10**8, up, down))
    c.add(*_exchange(true, 17 * 10**8, 100_000, 120_000))  # one quiet exchange
    assert abs(c.offset_ns - true) <= 10_000  # within half its round trip's asymmetry
    assert c.rtt_ns == 220_000 and c.jumps == 0


def test_distributed_stream_keeps_its_order_in_hub_time_while_the_offset_estimate_converges():
    """A node's first exchange under load has a 10 ms round trip (offset 4.9 ms off); a quiet one
    then corrects the estimate. Shifted naively, the 500 Hz frames after it would read earlier than
    the ones before: a hub recorder logs them out of order (seen once in CI: frame 28 before 27)."""
    c = ClockEstimator(window=16)
    true = 3_000_000
    c.add(*_exchange(true, 0, 9_900_000, 100_000))
    clock = _TopicClock()
    period = 2_000_000
    naive, kept = [], []
    for i in range(40):
        if i == 10:
            c.add(*_exchange(true, i * period, 100_000, 100_000))
        frame = RawFrame(patch_id=0, seq=i, device_time_us=0, host_time_ns=10**12 + i * period,
                         adc=np.zeros((10, 10), np.uint16))
        naive.append(frame.host_time_ns - c.offset_ns)
        kept.append(clock.shift("raw", frame, -c.offset_ns).host_time_ns)
    assert abs(c.offset_ns - true) <= 100_000
    assert any(b <= a for a, b in zip(naive, naive[1:]))  # the scenario does reorder a naive shift
    assert all(b > a for a, b in zip(kept, kept[1:]))  # one stream keeps its order
    assert kept[:10] == naive[:10] and kept[-1] == naive[-1]  # and its times are the estimate's once it catches up
    # a source whose own times go back (a replay that loops) is shifted as it is, not held
    back = RawFrame(patch_id=0, seq=0, device_time_us=0, host_time_ns=10**12, adc=np.zeros((10, 10), np.uint16))
    assert clock.shift("raw", back, -c.offset_ns).host_time_ns == 10**12 - c.offset_ns
    assert clock.shift("other", TactileFrame(patch_id=0, time_ns=5, values=np.zeros((10, 10), np.float32)), 7).time_ns == 12


def test_distributed_clock_jump_is_confirmed_then_followed():
    c = ClockEstimator(window=16, jump_ns=20_000_000, confirm=2)
    for i in range(10):
        c.add(*_exchange(1_000_000, i * 10**8, 200_000, 200_000))
    assert c.offset_ns == 1_000_000
    # one wild sample is not a jump
    assert not c.add(*_exchange(900_000_000, 11 * 10**8, 200_000, 200_000))
    assert c.offset_ns == 1_000_000
    c.add(*_exchange(1_000_000, 12 * 10**8, 200_000, 200_000))
    # two in a row are: the estimate follows the new clock at once
    assert not c.add(*_exchange(-700_000_000, 13 * 10**8, 200_000, 200_000))
    assert c.add(*_exchange(-700_000_000, 14 * 10**8, 250_000, 200_000))
    assert c.offset_ns == -700_000_000 and c.jumps == 1
    assert c.as_dict()["last_jump_ms"] == pytest.approx(-701.0, abs=0.1)


def test_distributed_clock_exchange_across_a_backward_step_is_dropped():
    """Sent before the local clock stepped back 700 ms, received after: it would read as the fastest exchange yet."""
    c = ClockEstimator(window=16, jump_ns=20_000_000, confirm=2)
    for i in range(10):
        c.add(*_exchange(1_000_000, i * 10**8, 200_000, 200_000))
    t0 = 11 * 10**8
    t1 = t0 + 200_000 - 1_000_000
    assert not c.add(t0, t1, t0 + 400_000 - 700_000_000)  # t2 < t0
    assert c.offset_ns == 1_000_000 and c.rtt_ns == 400_000 and c.count == 10


class _SteppingTransport:
    """A hub that answers with a clock 0 ns off; the local wall clock steps by ``step_ns`` during exchange ``at``."""

    def __init__(self, clock: dict, step_ns: int, at: int, stop: threading.Event, samples: int = 20):
        self.clock, self.step_ns, self.at, self.stop, self.samples, self.n = clock, step_ns, at, stop, samples, 0

    def clock_sample(self, key_expr, timeout=0.5):
        self.n += 1
        if self.n >= self.samples:
            self.stop.set()
        t0 = time.time_ns()
        hub = t0 - self.clock["step"] + 100_000
        if self.n == self.at:
            self.clock["step"] = self.step_ns  # the host clock steps while the reply is on its way
        return t0, hub, time.time_ns() + 200_000


@pytest.mark.parametrize("step_ns", [-700_000_000, 700_000_000])
def test_distributed_clock_step_during_an_exchange_is_followed_once(monkeypatch, step_ns):
    """The clock loop itself (NodeRuntime._clock_loop) on a host clock that steps mid-exchange: one step, no jump."""
    clock = {"step": 0}
    real = time.time_ns
    monkeypatch.setattr(time, "time_ns", lambda: real() + clock["step"])
    stop, events = threading.Event(), []
    wake = threading.Event()
    wake.set()
    node = type("N", (), {})()
    node.stop_event, node._clock_wake, node.name = stop, wake, "patch1"
    node.transport = _SteppingTransport(clock, step_ns, at=12, stop=stop)
    node.spec = type("S", (), {"zenoh": type("Z", (), {"hub": "recon"})()})()
    node.clock = ClockEstimator()
    node.event = lambda *a: events.append(a[3])
    node._follow_clock_step = NodeRuntime._follow_clock_step.__get__(node)
    monkeypatch.setattr("tactoflow.runtime.HEALTH_PERIOD", 0.001)
    NodeRuntime._clock_loop(node)
    assert events == ["clock_step"], events
    assert node.clock.jumps == 1 and node.clock.last_jump_ns == pytest.approx(step_ns, abs=5_000_000)
    assert node.clock.offset_ns == pytest.approx(step_ns, abs=1_000_000)  # local minus hub, after the step


def test_distributed_fail_keeps_the_rest_running():
    """ctx.fail(): the stage is failed, later input discarded, the pipeline goes on."""
    _reset()

    class Breaks(Stage):
        name = "t_breaks"
        kind = Kind.SINK
        inputs = (Port("in", TactileFrame.type_name, ""),)

        def process(self, port, msg, ctx):
            if msg.seq == 10:
                ctx.fail("disk full; free disk space")

    class _Q:
        @tactoflow.hookimpl
        def tactoflow_register_stages(self, registry):
            registry.add(Breaks)

    spec = parse_pipeline(textwrap.dedent("""\
        name: fl
        stages:
          - {id: src, plugin: t_ticks, params: {frames: 100, period: 0.001}, outputs: {out: a}}
          - {id: brk, plugin: t_breaks, inputs: {in: {topic: a, queue: 1000, policy: block}}}
          - {id: sink, plugin: t_sink, inputs: {in: {topic: a, queue: 1000, policy: block}}}
        """), "fl.yaml", plugins=build_plugins(extra=[_P(), _Q()]))
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=20)
    b = final["stages"]["brk"]
    assert b["state"] == "failed" and b["last_error"] == "disk full; free disk space"
    assert b["processed"] == 11 and b["discarded"] == 89
    assert Sink.got == list(range(100))
