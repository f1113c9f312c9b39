"""A stage's latency in `top` / `@stats` is that of its calls that produced output."""

from __future__ import annotations

import textwrap
import time

import tactoflow
from tactoflow.messages import TactileFrame
from tactoflow.pipeline import parse_pipeline
from tactoflow.plugins import build_plugins
from tactoflow.runtime import run_pipeline
from tactoflow.stage import Kind, Port, Stage

from .test_distributed_health import Ticks  # numbered frames, then stop

WORK_S = 0.005  # what an emitting call of the filter, and every call of the sink, spends


class EveryTenth(Stage):
    """Drops nine frames in ten at once (as the renderer's max_fps does) and works on the tenth."""

    name = "t_lat_every_tenth"
    kind = Kind.FILTER
    inputs = (Port("in", TactileFrame.type_name, ""),)
    outputs = (Port("out", TactileFrame.type_name, ""),)

    def process(self, port, msg, ctx):
        if msg.seq % 10:
            return
        time.sleep(WORK_S)
        ctx.emit("out", msg)


class SlowSink(Stage):
    name = "t_lat_sink"
    kind = Kind.SINK
    inputs = (Port("in", TactileFrame.type_name, ""),)

    def process(self, port, msg, ctx):
        time.sleep(WORK_S)


class _P:
    @tactoflow.hookimpl
    def tactoflow_register_stages(self, registry):
        for cls in (Ticks, EveryTenth, SlowSink):
            registry.add(cls)


def test_runtime_latency_times_the_calls_that_emitted_and_every_call_of_a_sink():
    spec = parse_pipeline(textwrap.dedent("""\
        name: latency
        stages:
          - {id: src, plugin: t_ticks, params: {frames: 100, period: 0.001}, outputs: {out: a}}
          - {id: thin, plugin: t_lat_every_tenth, inputs: {in: {topic: a, queue: 1000, policy: block}}, outputs: {out: b}}
          - {id: sink, plugin: t_lat_sink, inputs: {in: {topic: b, queue: 1000, policy: block}}}
        """), "latency.yaml", plugins=build_plugins(extra=[_P()]))
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=30)
    thin, sink = final["stages"]["thin"], final["stages"]["sink"]
    assert thin["processed"] == 100 and thin["emitted"] == 10 and sink["processed"] == 10
    # timing every call would put the median on an instant drop (9 calls in 10)
    assert thin["latency_p50_ms"] >= WORK_S * 1e3
    assert sink["latency_p50_ms"] >= WORK_S * 1e3
