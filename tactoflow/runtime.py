"""Runs the stages of one node: threads, queues, routing, live parameters, shutdown.

Within a node, messages go from producer to consumers by reference (no encoding). A
topic with a consumer on another node, or declared external, crosses Zenoh: it is
encoded once with the message type's codec and published under the pipeline's prefix.

Each non-source stage has one worker thread and one bounded queue per input; the
policy is ``drop_oldest`` (count the drop) or ``block`` (the producer waits). Sources
run in their own threads. Shutdown (Ctrl-C, SIGTERM, ``--duration`` or every source
finished): sources stop, queues drain (bounded), every stage's ``stop()`` runs in
pipeline order, the Zenoh session closes.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.messages import MessageDecodeError
from tactoflow.pipeline import InputSpec, PipelineSpec, StageSpec
from tactoflow.plugins import get_plugins
from tactoflow.stage import Kind, Stage

log = logging.getLogger("tactoflow")


class _LatencyWindow:
    """The last ``size`` samples in seconds, for p50/p99."""

    def __init__(self, size: int = 2048):
        self._buf = collections.deque(maxlen=size)

    def add(self, seconds: float) -> None:
        self._buf.append(seconds)

    def percentiles(self) -> tuple[float | None, float | None]:
        if not self._buf:
            return None, None
        arr = np.fromiter(self._buf, dtype=np.float64)
        return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


@dataclass
class StageStats:
    processed: int = 0
    emitted: int = 0
    errors: int = 0
    dropped: int = 0
    decode_errors: int = 0
    counters: dict = field(default_factory=dict)
    started_at: float = field(default_factory=time.monotonic)
    state: str = "created"
    last_error: str = ""
    _rate_t: float = field(default_factory=time.monotonic)
    _rate_n: int = 0
    _rate_value: float | None = None

    def as_dict(self, latency: _LatencyWindow, queues: dict[str, "InputQueue"]) -> dict:
        p50, p99 = latency.percentiles()
        now = time.monotonic()
        count = self.processed or self.emitted
        # rate over the last window (at least 1 s), not since start
        if now - self._rate_t >= 1.0:
            self._rate_value = (count - self._rate_n) / (now - self._rate_t)
            self._rate_t, self._rate_n = now, count
        elif self._rate_value is None:
            self._rate_value = count / max(now - self.started_at, 1e-9)
        return {
            "state": self.state, "processed": self.processed, "emitted": self.emitted, "errors": self.errors,
            "dropped": self.dropped + sum(q.dropped for q in queues.values()), "decode_errors": self.decode_errors,
            "rate_hz": self._rate_value,
            "latency_p50_ms": None if p50 is None else p50 * 1e3, "latency_p99_ms": None if p99 is None else p99 * 1e3,
            "queue_depth": {k: len(q) for k, q in queues.items()}, "counters": dict(self.counters),
            "last_error": self.last_error,
        }


class InputQueue:
    """A bounded queue for one input port, sharing its stage's condition variable."""

    def __init__(self, spec: InputSpec, cond: threading.Condition, stopping: threading.Event):
        self.spec = spec
        self.items: collections.deque = collections.deque()
        self.cond = cond
        self.stopping = stopping
        self.dropped = 0

    def __len__(self) -> int:
        return len(self.items)

    def put(self, seq: int, msg: Any) -> None:
        with self.cond:
            if len(self.items) >= self.spec.queue:
                if self.spec.policy == "drop_oldest":
                    self.items.popleft()
                    self.dropped += 1
                else:
                    while len(self.items) >= self.spec.queue and not self.stopping.is_set():
                        self.cond.wait(0.05)
            self.items.append((seq, msg))
            self.cond.notify_all()


class StageContext:
    """What a running stage sees: emit, counters, logging, the stop flag."""

    def __init__(self, runner: "StageRunner"):
        self._runner = runner
        self.stage_id = runner.spec.id
        self.stopping = runner.stopping
        self.pipeline = runner.node.spec
        self.node = runner.node

    def emit(self, port: str, msg: Any) -> None:
        self._runner.emit(port, msg)

    def count(self, counter: str, n: int = 1) -> None:
        c = self._runner.stats.counters
        c[counter] = c.get(counter, 0) + n

    def log(self, text: str) -> None:
        log.info("%s: %s", self.stage_id, text)

    def input_topics(self) -> dict[str, str]:
        return {i.port: i.topic for i in self._runner.spec.inputs}

    def topic_type(self, topic: str) -> str:
        return self.pipeline.topics[topic]

    def request_stop(self) -> None:
        """Ask the whole node to shut down (a finite source that is done)."""
        self._runner.node.request_stop(f"stage '{self.stage_id}' asked to stop")


class StageRunner:
    def __init__(self, spec: StageSpec, node: "NodeRuntime"):
        self.spec = spec
        self.node = node
        self.stage: Stage = spec.cls(spec.params)
        self.stopping = threading.Event()
        self.cond = threading.Condition()
        self.lock = threading.RLock()  # process() vs set_param()
        self.queues = {i.port: InputQueue(i, self.cond, self.stopping) for i in spec.inputs}
        self.stats = StageStats()
        self.latency = _LatencyWindow()
        self.ctx = StageContext(self)
        self.thread: threading.Thread | None = None
        self.finished = threading.Event()
        self._seq = itertools.count()

    @property
    def is_source(self) -> bool:
        return Kind(self.spec.cls.kind) == Kind.SOURCE or not self.spec.inputs

    def emit(self, port: str, msg: Any) -> None:
        topic = self.spec.outputs.get(port)
        self.stats.emitted += 1
        if topic is not None:
            self.node.route(topic, msg)

    def deliver(self, port: str, msg: Any) -> None:
        self.queues[port].put(next(self._seq), msg)

    def idle(self) -> bool:
        return all(len(q) == 0 for q in self.queues.values())

    def _error(self, where: str, exc: BaseException) -> None:
        self.stats.errors += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"
        log.error("stage '%s' (%s) %s raised %s: %s", self.spec.id, self.spec.plugin, where, type(exc).__name__, exc)
        if not isinstance(exc, TactoflowError):
            log.debug("%s", "".join(traceback.format_exception(exc)))
        if self.spec.on_error == "stop":
            self.stats.state = "failed"
            self.stopping.set()
            self.node.request_stop(f"stage '{self.spec.id}' failed and its on_error policy is 'stop'", failure=True)

    def start(self) -> None:
        self.stats.state = "starting"
        self.stage.start(self.ctx)
        self.stats.state = "running"
        self.stats.started_at = self.stats._rate_t = time.monotonic()
        target = self._run_source if self.is_source else self._run_worker
        self.thread = threading.Thread(target=target, name=f"tf-{self.spec.id}", daemon=True)
        self.thread.start()

    def _run_source(self) -> None:
        try:
            self.stage.run(self.ctx)
        except Exception as exc:  # noqa: BLE001 - a source crash is reported, counted, policy applied
            self._error("run()", exc)
        finally:
            self.stats.state = "finished" if not self.stats.errors else "failed"
            self.finished.set()
            self.node.source_finished()

    def _next(self) -> tuple[str, Any] | None:
        with self.cond:
            while True:
                best = None
                for port, q in self.queues.items():
                    if q.items and (best is None or q.items[0][0] < best[1]):
                        best = (port, q.items[0][0])
                if best is not None:
                    _, msg = self.queues[best[0]].items.popleft()
                    self.cond.notify_all()
                    return best[0], msg
                if self.stopping.is_set():
                    return None
                self.cond.wait(0.1)

    def _run_worker(self) -> None:
        try:
            while True:
                item = self._next()
                if item is None:
                    break
                port, msg = item
                t0 = time.perf_counter()
                try:
                    with self.lock:
                        self.stage.process(port, msg, self.ctx)
                except Exception as exc:  # noqa: BLE001 - counted, logged with the stage id; policy decides
                    self._error("process()", exc)
                finally:
                    self.stats.processed += 1
                    self.latency.add(time.perf_counter() - t0)
                if self.stats.state == "failed":
                    break
        finally:
            self.finished.set()

    def stop_stage(self) -> None:
        try:
            self.stage.stop(self.ctx)
        except Exception as exc:  # noqa: BLE001 - stop() of every stage must run
            self._error("stop()", exc)
        if self.stats.state in ("running", "finished"):
            self.stats.state = "stopped"

    def summary(self) -> dict:
        return self.stats.as_dict(self.latency, self.queues)


class NodeRuntime:
    """The stages of one node of a pipeline, and the Zenoh session they share."""

    def __init__(self, spec: PipelineSpec, node: str | None = None, *, listen: list[str] | None = None,
                 use_transport: bool = True, startup_wait: float = 5.0):
        self.spec = spec
        #: seconds to wait for consumers on other nodes before sources start
        self.startup_wait = startup_wait
        nodes = spec.nodes
        if node is None:
            self.node_names = nodes
        else:
            if node not in nodes:
                raise TactoflowError(f"pipeline '{spec.name}' has no node '{node}'; nodes: {', '.join(nodes)}")
            self.node_names = [node]
        self.name = node or ",".join(nodes)
        self.listen = listen
        self.use_transport = use_transport
        self.runners = [StageRunner(s, self) for s in spec.stages if s.node in self.node_names]
        self.by_id = {r.spec.id: r for r in self.runners}
        self.local_consumers: dict[str, list[tuple[StageRunner, str]]] = collections.defaultdict(list)
        for r in self.runners:
            for i in r.spec.inputs:
                self.local_consumers[i.topic].append((r, i.port))
        self.publishers: dict[str, Callable[[bytes], None]] = {}
        self.decode_errors: dict[str, int] = collections.defaultdict(int)
        self.transport = None
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self._failed = False
        self._sources_left = 0
        self._lock = threading.Lock()

    # -- routing ------------------------------------------------------------------------
    def route(self, topic: str, msg: Any) -> None:
        for runner, port in self.local_consumers.get(topic, ()):
            runner.deliver(port, msg)
        pub = self.publishers.get(topic)
        if pub is not None:
            pub(msg.encode())

    def _remote_topics(self) -> tuple[set[str], set[str]]:
        """(topics to publish, topics to subscribe) for this node."""
        here = set(self.node_names)
        producer_node = {t: s.node for s in self.spec.stages for t in s.outputs.values()}
        publish, subscribe = set(), set()
        for s in self.spec.stages:
            for i in s.inputs:
                src = producer_node.get(i.topic)
                if s.node in here and (src is None or src not in here):
                    subscribe.add(i.topic)
                if s.node not in here and src in here:
                    publish.add(i.topic)
        return publish, subscribe

    def _make_remote_callback(self, topic: str) -> Callable[[bytes], None]:
        cls = get_plugins().messages.get(self.spec.topics[topic])
        consumers = self.local_consumers[topic]

        def on_bytes(data: bytes) -> None:
            try:
                msg = cls.decode(data)
            except MessageDecodeError as e:
                self.decode_errors[topic] += 1
                for runner, _ in consumers:
                    runner.stats.decode_errors += 1
                if self.decode_errors[topic] in (1, 10, 100, 1000):
                    log.warning("topic '%s': dropped undecodable message (%d so far): %s", topic, self.decode_errors[topic], e)
                return
            for runner, port in consumers:
                runner.deliver(port, msg)
        return on_bytes

    # -- control plane ------------------------------------------------------------------
    def _param_handler(self, suffix: str, payload: bytes | None) -> bytes:
        _, stage_id, name = suffix.split("/", 2)
        runner = self.by_id.get(stage_id)
        if runner is None:
            raise TactoflowError(f"no stage '{stage_id}' on this node")
        if payload:
            value = json.loads(payload.decode())
            with runner.lock:
                new = runner.stage.set_param(name, value)
            log.info("stage '%s': parameter %s set to %r", stage_id, name, new)
            return json.dumps({"stage": stage_id, "param": name, "value": new}).encode()
        if name not in {f for f in type(runner.stage.params).__dataclass_fields__}:
            raise TactoflowError(f"stage '{stage_id}' has no parameter '{name}'")
        return json.dumps({"stage": stage_id, "param": name, "value": getattr(runner.stage.params, name)}, default=str).encode()

    def stats(self) -> dict:
        return {"pipeline": self.spec.name, "node": self.name, "time": time.time(),
                "stages": {r.spec.id: r.summary() for r in self.runners},
                "decode_errors": dict(self.decode_errors)}

    # -- lifecycle ----------------------------------------------------------------------
    def request_stop(self, reason: str = "", failure: bool = False) -> None:
        """Ask the node to shut down; a failure's reason replaces an orderly one."""
        if not self.stop_event.is_set() or (failure and not self._failed):
            self.stop_reason = reason
            self._failed = self._failed or failure
            self.stop_event.set()

    def source_finished(self) -> None:
        with self._lock:
            self._sources_left -= 1
            done = self._sources_left <= 0
        if done and self._has_only_local_inputs():
            self.request_stop("every source finished")

    def _has_only_local_inputs(self) -> bool:
        _, subscribe = self._remote_topics()
        return not subscribe

    def start(self) -> None:
        if not self.runners:
            raise TactoflowError(f"node '{self.name}' of pipeline '{self.spec.name}' runs no stage")
        if self.use_transport:
            from tactoflow.transport import Transport

            hub = self.spec.zenoh.hub in self.node_names
            self.transport = Transport(self.spec, hub=hub, listen=self.listen)
            publish, subscribe = self._remote_topics()
            for topic in sorted(publish):
                self.publishers[topic] = self.transport.publisher(topic)
            for topic in sorted(subscribe):
                self.transport.subscribe(topic, self._make_remote_callback(topic))
            self.transport.queryable("@param/**", self._param_handler)
            self.transport.queryable(f"@stats/{self.name}", lambda s, p: json.dumps(self.stats(), default=str).encode())
            for r in self.runners:
                self.transport.liveliness_token(f"@alive/{self.name}/{r.spec.id}")
        sources = [r for r in self.runners if r.is_source]
        self._sources_left = len(sources)
        if self.transport is not None and self.publishers and self.startup_wait > 0:
            missing = self.transport.wait_for_subscribers(sorted(self.publishers), self.startup_wait)
            if missing:
                log.warning("no subscriber on other nodes yet for %s after %.1f s; starting anyway",
                            ", ".join(missing), self.startup_wait)
        started: list[StageRunner] = []
        try:
            # consumers first, so nothing a source emits early is lost
            for r in [r for r in self.runners if not r.is_source] + sources:
                r.start()
                started.append(r)
        except BaseException:
            for r in started:
                r.stopping.set()
            for r in started:
                r.stop_stage()
            if self.transport:
                self.transport.close()
            raise

    def wait(self, duration: float | None = None, status_interval: float = 0.0,
             status: Callable[[dict], None] | None = None) -> None:
        deadline = None if duration is None else time.monotonic() + duration
        next_status = time.monotonic() + status_interval if status_interval > 0 else None
        while not self.stop_event.is_set():
            timeout = 0.1
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.request_stop(f"--duration {duration:g} s elapsed")
                    break
                timeout = min(timeout, remaining)
            self.stop_event.wait(timeout)
            if next_status is not None and time.monotonic() >= next_status:
                next_status += status_interval
                if status:
                    status(self.stats())

    def shutdown(self, drain_timeout: float = 3.0) -> dict:
        """Stop sources, drain queues, stop every stage, close Zenoh; return the final stats."""
        for r in self.runners:
            if r.is_source:
                r.stopping.set()
        for r in self.runners:
            if r.is_source and r.thread is not None:
                r.thread.join(timeout=drain_timeout)
                if r.thread.is_alive():
                    log.warning("source '%s' did not stop within %.1f s; its run() ignores ctx.stopping", r.spec.id, drain_timeout)
        # drain in pipeline order: upstream stages first, so their outputs reach sinks
        deadline = time.monotonic() + drain_timeout
        for r in self.runners:
            if r.is_source:
                continue
            while not r.idle() and time.monotonic() < deadline:
                time.sleep(0.005)
            r.stopping.set()
            with r.cond:
                r.cond.notify_all()
            if r.thread is not None:
                r.thread.join(timeout=max(0.1, deadline - time.monotonic()))
        for r in self.runners:
            r.stop_stage()
        final = self.stats()
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        return final


def format_summary(stats: dict) -> str:
    lines = [f"pipeline '{stats['pipeline']}' node '{stats['node']}':"]
    lines.append(f"  {'stage':<16} {'state':<9} {'in':>8} {'out':>8} {'drops':>6} {'errors':>6} {'decode':>6} {'p50 ms':>8} {'p99 ms':>8}")
    for sid, s in stats["stages"].items():
        p50 = "-" if s["latency_p50_ms"] is None else f"{s['latency_p50_ms']:.3f}"
        p99 = "-" if s["latency_p99_ms"] is None else f"{s['latency_p99_ms']:.3f}"
        lines.append(f"  {sid:<16} {s['state']:<9} {s['processed']:>8} {s['emitted']:>8} {s['dropped']:>6} {s['errors']:>6} "
                     f"{s['decode_errors']:>6} {p50:>8} {p99:>8}")
        extra = {k: v for k, v in s["counters"].items() if v}
        if extra:
            lines.append("    " + ", ".join(f"{k}={v}" for k, v in sorted(extra.items())))
    return "\n".join(lines)


def run_pipeline(spec: PipelineSpec, node: str | None = None, *, duration: float | None = None,
                 listen: list[str] | None = None, status_interval: float = 0.0, install_signals: bool = True,
                 use_transport: bool = True, startup_wait: float = 5.0) -> dict:
    """Run until Ctrl-C/SIGTERM, ``duration`` seconds, or every source finished."""
    rt = NodeRuntime(spec, node, listen=listen, use_transport=use_transport, startup_wait=startup_wait)
    previous = {}
    if install_signals and threading.current_thread() is threading.main_thread():
        def on_signal(signum: int, frame: Any) -> None:
            rt.request_stop(f"received {signal.Signals(signum).name}")
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        rt.start()
        rt.wait(duration, status_interval, lambda st: print(format_status_line(st), file=sys.stderr, flush=True))
    finally:
        final = rt.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    final["stop_reason"] = rt.stop_reason
    return final


def format_status_line(stats: dict) -> str:
    parts = []
    for sid, s in stats["stages"].items():
        part = f"{sid} {s['rate_hz']:.0f}Hz"
        if s["dropped"]:
            part += f" drop={s['dropped']}"
        if s["errors"]:
            part += f" err={s['errors']}"
        parts.append(part)
    return "[tactoflow] " + " | ".join(parts)
