"""Runs the stages of one node: threads, queues, routing, health, live parameters, shutdown.

Within a node, messages go from producer to consumers by reference (no encoding). A
topic with a consumer on another node, or declared external, crosses Zenoh: it is
encoded once with the message type's codec and published under the pipeline's prefix.

Each non-source stage has one worker thread and one bounded queue per input; the
policy is ``drop_oldest`` (count the drop) or ``block`` (the producer waits). Sources
run in their own threads. Shutdown (Ctrl-C, SIGTERM, ``--duration`` or every source
finished): sources stop, queues drain (bounded), every stage's ``stop()`` runs in
pipeline order, the Zenoh session closes.

Health (docs/distributed.md): every stage holds a liveliness token
``@alive/<node>/<stage>``; a consumer watches the tokens of the producers of its remote
inputs, so an input whose producer died or froze (one Zenoh lease) is flagged stale,
and clears when the producer returns. A per-input ``stale_after`` also flags an input
that stops receiving data. A watchdog reports a stage stuck in ``process()`` longer
than its ``watchdog`` seconds as ``hung``; ``restart: on-failure`` restarts failed and
hung stages with exponential backoff. Non-hub nodes estimate their clock offset to
the hub (NTP-style, over a Zenoh queryable) and timestamps travel in hub time.
"""

from __future__ import annotations

import collections
import dataclasses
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

#: seconds between health checks (liveliness, stale inputs, watchdog)
HEALTH_PERIOD = 0.05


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
    restarts: int = 0
    hangs: int = 0
    #: messages a failed stage received and discarded
    discarded: int = 0
    counters: dict = field(default_factory=dict)
    started_at: float = field(default_factory=time.monotonic)
    state: str = "created"
    last_error: str = ""
    _rate_t: float = field(default_factory=time.monotonic)
    _rate_n: int = 0
    _rate_value: float | None = None

    def as_dict(self, latency: _LatencyWindow, queues: dict[str, "InputQueue"], inputs: dict | None = None) -> dict:
        p50, p99 = latency.percentiles()
        now = time.monotonic()
        count = self.processed or self.emitted
        # rate over the last window (at least 1 s), not since start
        if now - self._rate_t >= 1.0:
            self._rate_value = (count - self._rate_n) / (now - self._rate_t)
            self._rate_t, self._rate_n = now, count
        elif self._rate_value is None:
            self._rate_value = count / max(now - self.started_at, 1e-9)
        inputs = inputs or {}
        return {
            "state": self.state, "processed": self.processed, "emitted": self.emitted, "errors": self.errors,
            "dropped": self.dropped + sum(q.dropped for q in queues.values()), "decode_errors": self.decode_errors,
            "restarts": self.restarts, "hangs": self.hangs, "discarded": self.discarded,
            "rate_hz": self._rate_value,
            "latency_p50_ms": None if p50 is None else p50 * 1e3, "latency_p99_ms": None if p99 is None else p99 * 1e3,
            "queue_depth": {k: len(q) for k, q in queues.items()}, "counters": dict(self.counters),
            "last_error": self.last_error,
            "inputs": inputs, "stale_inputs": sorted(p for p, h in inputs.items() if h["state"] == "stale"),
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


class ClockEstimator:
    """The offset of this host's clock to a reference host's, NTP-style.

    One sample is a query sent at local ``t0``, answered with the reference clock ``t1``,
    received at local ``t2``: ``offset = (t0 + t2) / 2 - t1`` (local minus reference),
    uncertain by half the round trip ``t2 - t0``. The estimate is the sample with the
    smallest round trip among the last ``window`` (queueing delay only ever adds). A
    clock step (NTP step, manual set, a device reset) shows as samples far from the
    estimate: ``confirm`` such samples in a row replace the window and count a jump.
    """

    def __init__(self, window: int = 16, jump_ns: int = 20_000_000, confirm: int = 2):
        self.window = window
        self.jump_ns = jump_ns
        self.confirm = confirm
        self._samples: collections.deque = collections.deque(maxlen=window)  # (rtt, offset)
        self._suspect: list[tuple[int, int]] = []
        self.jumps = 0
        self.count = 0
        self.last_jump_ns = 0
        #: the current estimate (local minus reference, ns) and its round trip; None before the first sample
        self.offset_ns: int | None = None
        self.rtt_ns: int | None = None

    def _update(self) -> None:
        best = min(self._samples) if self._samples else (None, None)
        self.rtt_ns, self.offset_ns = best

    def add(self, t0: int, t1: int, t2: int) -> bool:
        """Add one exchange; True when it confirmed a clock jump.

        An exchange that came back before it left (``t2 < t0``) straddled a backward step of
        the local clock: its offset is half a step off, and its round trip would read as the
        fastest yet, so it is dropped.
        """
        if t2 < t0:
            return False
        rtt = t2 - t0
        offset = (t0 + t2) // 2 - t1
        self.count += 1
        est = self.offset_ns
        if est is not None and abs(offset - est) > self.jump_ns + rtt + (self.rtt_ns or 0):
            self._suspect.append((rtt, offset))
            if len(self._suspect) < self.confirm:
                return False
            self.last_jump_ns = offset - est
            self._samples.clear()
            self._samples.extend(self._suspect)
            self._suspect = []
            self.jumps += 1
            self._update()
            return True
        self._suspect = []
        self._samples.append((rtt, offset))
        self._update()
        return False

    def shift(self, delta_ns: int) -> None:
        """This host's clock stepped by ``delta_ns`` (seen against the monotonic clock): move every sample with it."""
        self._samples = collections.deque(((rtt, off + delta_ns) for rtt, off in self._samples), maxlen=self.window)
        self._suspect = []
        self.jumps += 1
        self.last_jump_ns = delta_ns
        self._update()

    def as_dict(self) -> dict:
        off, rtt = self.offset_ns, self.rtt_ns
        return {"offset_ms": None if off is None else off / 1e6, "rtt_ms": None if rtt is None else rtt / 1e6,
                "samples": self.count, "jumps": self.jumps, "last_jump_ms": self.last_jump_ns / 1e6}


def _time_field(cls: type) -> str | None:
    """The dataclass field holding a message's data time (``host_time_ns`` or ``time_ns``), if any."""
    cached = _TIME_FIELDS.get(cls)
    if cached is None and cls not in _TIME_FIELDS:
        names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
        cached = "host_time_ns" if "host_time_ns" in names else ("time_ns" if "time_ns" in names else None)
        _TIME_FIELDS[cls] = cached
    return cached


_TIME_FIELDS: dict[type, str | None] = {}


class _TopicClock:
    """Moves each topic's data times between this node's clock and the hub's, keeping their order.

    The offset estimate changes while it converges (a faster exchange gives a better one) or when
    a clock steps; shifted by the new offset, a frame could then read earlier than the frame before
    it and a recorder would log the stream out of order. Where a topic's own times went forwards,
    its shifted times never go backwards: such a frame is stamped 1 ns after the one before, until
    the clock catches up (at most the offset's change)."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, int]] = {}  # topic -> (its last own time, its last shifted time)

    def shift(self, topic: str, msg: Any, delta_ns: int) -> Any:
        name = _time_field(type(msg))
        if name is None:
            return msg
        t = getattr(msg, name)
        out = t + delta_ns
        last = self._last.get(topic)
        if last is not None and t > last[0] and out <= last[1]:
            out = last[1] + 1
        self._last[topic] = (t, out)
        return msg if out == t else dataclasses.replace(msg, **{name: out})


class StageContext:
    """What a running stage sees: emit, counters, logging, the stop flag, its inputs' health."""

    def __init__(self, runner: "StageRunner", generation: int = 0):
        self._runner = runner
        self._generation = generation
        self.stage_id = runner.spec.id
        self.stopping = runner.stopping
        self.pipeline = runner.node.spec
        self.node = runner.node

    def emit(self, port: str, msg: Any) -> None:
        if self._generation != self._runner.generation:
            # an instance the watchdog replaced (it hung) came back: its outputs are stale
            self.count("late_emits")
            return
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

    def stale_inputs(self) -> set[str]:
        """Input ports whose producer is gone (liveliness) or silent past ``stale_after``, now."""
        return {port for port, h in self._runner.health.items() if h.state == "stale"}

    def input_health(self) -> dict[str, dict]:
        """Per input port: topic, state (``ok``, ``waiting``, ``stale``), producer, seconds since the last message."""
        return {port: h.as_dict() for port, h in self._runner.health.items()}

    def fail(self, reason: str) -> None:
        """This stage cannot go on (e.g. its disk is full): mark it failed, keep the rest of the pipeline running.

        Its later input is discarded and counted. No restart (the stage said it cannot
        go on); with ``on_error: stop`` the whole node stops.
        """
        self._runner.fail(reason)

    def request_stop(self) -> None:
        """Ask the whole node to shut down (a finite source that is done)."""
        self._runner.node.request_stop(f"stage '{self.stage_id}' asked to stop")


class InputHealth:
    """Whether one input port of one stage is receiving live data."""

    def __init__(self, spec: InputSpec, producer: tuple[str, str] | None, remote: bool):
        self.spec = spec
        self.producer = producer  # (node, stage) or None for external topics
        self.remote = remote
        self.last_t: float | None = None  # monotonic time of the last message
        self.created = time.monotonic()
        self.state = "waiting"  # until the first message or the producer's token
        self.reason = ""
        self.since = time.monotonic()
        self.stale_events = 0
        self.seen_alive = False
        self.alive_since: float | None = None  # monotonic time its producer's token (last) appeared

    def as_dict(self) -> dict:
        now = time.monotonic()
        return {"topic": self.spec.topic, "state": self.state, "reason": self.reason,
                "producer": "/".join(self.producer) if self.producer else None,
                "age_s": None if self.last_t is None else now - self.last_t,
                "stale_events": self.stale_events, "for_s": now - self.since}


class StageRunner:
    def __init__(self, spec: StageSpec, node: "NodeRuntime"):
        self.spec = spec
        self.node = node
        self.generation = 0
        self.stage: Stage = spec.cls(spec.params)
        self.stopping = threading.Event()
        self.cond = threading.Condition()
        self.lock = threading.RLock()  # process() vs set_param()
        self.queues = {i.port: InputQueue(i, self.cond, self.stopping) for i in spec.inputs}
        self.health: dict[str, InputHealth] = {}
        self.stats = StageStats()
        self.latency = _LatencyWindow()
        self.ctx = StageContext(self)
        self.thread: threading.Thread | None = None
        self.finished = threading.Event()
        self._seq = itertools.count()
        #: monotonic time the current process() call began (None: not in process())
        self.busy_since: float | None = None
        self.busy_port = ""
        self._hang_reported = False
        self._failed_permanently = False
        self._stage_stopped = False
        self._consecutive = 0
        self._last_restart = 0.0
        #: per throttled input (max_hz): monotonic time from which the next message is taken
        self._next_accept = {i.port: 0.0 for i in spec.inputs if i.max_hz}

    @property
    def is_source(self) -> bool:
        return Kind(self.spec.cls.kind) == Kind.SOURCE or not self.spec.inputs

    def emit(self, port: str, msg: Any) -> None:
        topic = self.spec.outputs.get(port)
        self.stats.emitted += 1
        if topic is not None:
            if self.is_source:
                self.node.check_patch_id(topic, msg)
            self.node.route(topic, msg)

    def deliver(self, port: str, msg: Any) -> None:
        h = self.health.get(port)
        if h is not None:
            h.last_t = time.monotonic()
            if h.state != "ok":
                self.node._health_wake.set()  # data again: re-check now, not at the next tick
        if self._failed_permanently:
            self.stats.discarded += 1
            return
        due = self._next_accept.get(port)
        if due is not None:
            now = time.monotonic()
            if now < due:
                c = self.stats.counters
                c["throttled"] = c.get("throttled", 0) + 1
                return
            period = 1.0 / self.queues[port].spec.max_hz
            # keep the average at max_hz under a steady stream; after a pause, count from now
            self._next_accept[port] = due + period if due + period > now else now + period
        self.queues[port].put(next(self._seq), msg)

    def idle(self) -> bool:
        return all(len(q) == 0 for q in self.queues.values())

    # -- failures -----------------------------------------------------------------------
    def _error(self, where: str, exc: BaseException) -> bool:
        """Count and log; apply the policy. True when the stage should be restarted now."""
        self.stats.errors += 1
        self.stats.last_error = f"{type(exc).__name__}: {exc}"
        log.error("stage '%s' (%s) %s raised %s: %s", self.spec.id, self.spec.plugin, where, type(exc).__name__, exc)
        if not isinstance(exc, TactoflowError):
            log.debug("%s", "".join(traceback.format_exception(exc)))
        failure = self.spec.on_error == "stop" or where in ("run()", "start()")
        if not failure or where == "stop()":
            return False
        if self._may_restart():
            return True
        if self.spec.on_error == "stop":
            self.stats.state = "failed"
            self.stopping.set()
            self.node.request_stop(f"stage '{self.spec.id}' failed and its on_error policy is 'stop'", failure=True)
        return False

    def _may_restart(self) -> bool:
        r = self.spec.restart
        if r.policy != "on-failure" or self.node.stop_event.is_set():
            return False
        if r.max_restarts and self.stats.restarts >= r.max_restarts:
            log.error("stage '%s': giving up after %d restarts (restart.max_restarts)", self.spec.id, self.stats.restarts)
            return False
        return True

    def _backoff(self) -> float:
        r = self.spec.restart
        now = time.monotonic()
        if now - self._last_restart > max(10 * r.max_backoff, 30.0):
            self._consecutive = 0  # it ran well for a while: start the doubling again
        delay = min(r.max_backoff, r.backoff * (2 ** self._consecutive))
        self._consecutive += 1
        return delay

    def _restart(self, reason: str, *, wait: bool = True) -> bool:
        """Replace the stage instance by a fresh one (after the backoff); False if it could not start."""
        delay = self._backoff() if wait else 0.0
        self.stats.state = "restarting"
        log.warning("stage '%s': %s; restarting in %.2f s (restart %d)", self.spec.id, reason, delay, self.stats.restarts + 1)
        self.node.event(self.spec.id, "", "", "restarting", reason)
        if delay and self.stopping.wait(delay):
            return False
        while not self.stopping.is_set():
            self.stats.restarts += 1
            self._last_restart = time.monotonic()
            self.stage = self.spec.cls(self.spec.params)
            self.lock = threading.RLock()
            try:
                self.stage.start(self.ctx)
            except Exception as exc:  # noqa: BLE001 - a start() that fails again is counted and retried
                if not self._error("start()", exc):
                    self.stats.state = "failed"
                    return False
                if self.stopping.wait(self._backoff()):
                    return False
                continue
            self.stats.state = "running"
            self._hang_reported = False
            self.node.event(self.spec.id, "", "", "restarted", f"restart {self.stats.restarts}")
            return True
        return False

    def fail(self, reason: str) -> None:
        if self._failed_permanently:
            return
        self._failed_permanently = True
        self.stats.state = "failed"
        self.stats.last_error = reason
        log.error("stage '%s' (%s) failed: %s; the rest of the pipeline keeps running", self.spec.id, self.spec.plugin, reason)
        self.node.event(self.spec.id, "", "", "failed", reason)
        if self.spec.on_error == "stop":
            self.node.request_stop(f"stage '{self.spec.id}' failed and its on_error policy is 'stop'", failure=True)

    def check_hang(self, now: float) -> None:
        """Called by the node's health thread: report (and per policy restart) a process() that does not return."""
        since = self.busy_since
        if since is None or self.spec.watchdog <= 0 or self._hang_reported:
            return
        stuck = now - since
        if stuck < self.spec.watchdog:
            return
        self._hang_reported = True
        self.stats.hangs += 1
        self.stats.state = "hung"
        reason = f"process() has not returned for {stuck:.1f} s (watchdog {self.spec.watchdog:g} s, input '{self.busy_port}')"
        log.error("stage '%s' (%s) is hung: %s", self.spec.id, self.spec.plugin, reason)
        self.node.event(self.spec.id, self.busy_port, "", "hung", reason)
        if self._may_restart():
            # a thread cannot be killed: abandon it (its later emits are dropped) and start a fresh instance
            self.generation += 1
            self.ctx = StageContext(self, self.generation)
            self.busy_since = None
            if self._restart("hung in process()", wait=False):
                self._start_thread()
        elif self.spec.on_error == "stop":
            self.node.request_stop(f"stage '{self.spec.id}' hung and its on_error policy is 'stop'", failure=True)

    # -- threads ------------------------------------------------------------------------
    def start(self) -> None:
        self.stats.state = "starting"
        try:
            self.stage.start(self.ctx)
        except Exception as exc:
            self.stats.state = "failed"
            if isinstance(exc, TactoflowError):
                raise
            # a plugin's own exception: one line naming the stage; the traceback with -vv
            log.debug("stage '%s' (%s) start() raised", self.spec.id, self.spec.plugin, exc_info=True)
            raise TactoflowError(f"stage '{self.spec.id}' ({self.spec.plugin}) could not start: {type(exc).__name__}: "
                                 f"{exc}; check its params (`tactoflow plugins` lists them), -vv shows the traceback") from exc
        self.stats.state = "running"
        self.stats.started_at = self.stats._rate_t = time.monotonic()
        self._start_thread()

    def _start_thread(self) -> None:
        target = self._run_source if self.is_source else self._run_worker
        self.thread = threading.Thread(target=target, args=(self.generation,), name=f"tf-{self.spec.id}", daemon=True)
        self.thread.start()

    def _run_source(self, generation: int) -> None:
        try:
            while True:
                try:
                    self.stage.run(self.ctx)
                    break
                except Exception as exc:  # noqa: BLE001 - a source crash is reported, counted, policy applied
                    if not (self._error("run()", exc) and self._restart("run() raised")):
                        break
        finally:
            if self.stats.state not in ("failed",):
                self.stats.state = "finished" if not self.stats.errors else "failed"
            self.finished.set()
            self.node.source_finished()

    def _next(self, generation: int) -> tuple[str, Any] | None:
        with self.cond:
            while True:
                if generation != self.generation:
                    return None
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

    def _run_worker(self, generation: int) -> None:
        try:
            while True:
                item = self._next(generation)
                if item is None:
                    break
                port, msg = item
                if self._failed_permanently:
                    self.stats.discarded += 1
                    continue
                t0 = time.perf_counter()
                restart = False
                stage, ctx = self.stage, self.ctx
                self.busy_port = port
                self.busy_since = time.monotonic()
                skipped = False
                emitted_before = self.stats.emitted
                try:
                    with self.lock:
                        if self._stage_stopped:
                            skipped = True  # taken after stop(): not processed, counted as discarded
                            self.stats.discarded += 1
                        else:
                            stage.process(port, msg, ctx)
                except Exception as exc:  # noqa: BLE001 - counted, logged with the stage id; policy decides
                    if generation == self.generation:
                        restart = self._error("process()", exc)
                finally:
                    if generation == self.generation:
                        self.busy_since = None
                    if generation == self.generation and not skipped:
                        self.stats.processed += 1
                        # latency is that of the calls that produced output (a frame the renderer's
                        # max_fps drops, or a baseline frame calibration stores, costs no consumer a
                        # wait); a sink, with no outputs, is timed on every call
                        if self.stats.emitted > emitted_before or not self.spec.outputs:
                            self.latency.add(time.perf_counter() - t0)
                        if self._hang_reported and self.stats.state == "hung":
                            log.warning("stage '%s': process() returned after %.1f s", self.spec.id, time.perf_counter() - t0)
                            self.stats.state = "running"
                            self._hang_reported = False
                if generation != self.generation:
                    log.warning("stage '%s': an abandoned (hung) instance returned; it is not used again", self.spec.id)
                    return
                if restart:
                    try:
                        stage.stop(ctx)
                    except Exception as exc:  # noqa: BLE001 - stop() of the failed instance: logged, counted
                        self._error("stop()", exc)
                    if not self._restart("process() raised and on_error is 'stop'"):
                        break
                if self.stats.state == "failed" and not self._failed_permanently:
                    break
        finally:
            if generation == self.generation:
                self.finished.set()

    def stop_stage(self) -> None:
        # a worker still busy (its queue did not drain in time) must not call process() on a stopped stage:
        # take the stage's lock (waiting a little for the current call), and have the worker discard the rest
        self._stage_stopped = True
        locked = self.lock.acquire(timeout=2.0)
        try:
            self.stage.stop(self.ctx)
        except Exception as exc:  # noqa: BLE001 - stop() of every stage must run
            self._error("stop()", exc)
        finally:
            if locked:
                self.lock.release()
        if self.stats.state in ("running", "finished"):
            self.stats.state = "stopped"

    def summary(self) -> dict:
        return self.stats.as_dict(self.latency, self.queues, {p: h.as_dict() for p, h in self.health.items()})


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
        self.missing_frames: dict[str, int] = collections.defaultdict(int)  # source topics, from sequence gaps
        self._last_seq: dict[str, int] = {}
        self.transport = None
        self.stop_event = threading.Event()
        self.stop_reason = ""
        self._failed = False
        self._sources_left = 0
        self._lock = threading.Lock()
        # health
        self.producer: dict[str, tuple[str, str]] = {t: (s.node, s.id) for s in spec.stages for t in s.outputs.values()}
        self.remote_publish, self.remote_subscribe, self.lossless_publish = self._remote_topics()
        self.source_topics = {t for s in spec.stages if Kind(s.cls.kind) == Kind.SOURCE for t in s.outputs.values()}
        self.alive: set[str] = set()  # "node/stage" of the liveliness tokens alive now
        self.events: collections.deque = collections.deque(maxlen=200)
        self.patch_topics: dict[int, str] = {}
        self.patch_conflicts: dict[str, int] = collections.defaultdict(int)
        self.is_hub = spec.zenoh.hub in self.node_names
        self.clock = ClockEstimator()
        self._clock_synced = not self.is_hub and bool(spec.zenoh.clock_sync)
        self._to_hub, self._from_hub = _TopicClock(), _TopicClock()  # one stream's times keep their order
        self._clock_wake = threading.Event()
        self._health_wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self._joined_warned = False
        self._started_at = time.monotonic()

    # -- routing ------------------------------------------------------------------------
    def route(self, topic: str, msg: Any) -> None:
        for runner, port in self.local_consumers.get(topic, ()):
            runner.deliver(port, msg)
        pub = self.publishers.get(topic)
        if pub is not None:
            if self._clock_synced:  # data times go out in hub time
                msg = self._to_hub.shift(topic, msg, -self.clock_offset_ns())
            pub(msg.encode())

    def clock_offset_ns(self) -> int:
        """This node's clock minus the hub's (0 on the hub, or before the first estimate)."""
        if self.is_hub or not self.spec.zenoh.clock_sync:
            return 0
        return self.clock.offset_ns or 0

    def check_patch_id(self, topic: str, msg: Any) -> None:
        """Two sources sending the same patch id (a misconfigured device) are counted and reported."""
        pid = getattr(msg, "patch_id", None)
        if pid is None:
            return
        first = self.patch_topics.setdefault(pid, topic)
        if first != topic:
            key = f"{pid}:{first},{topic}"
            self.patch_conflicts[key] += 1
            if self.patch_conflicts[key] == 1:
                log.error("patch id %d arrives on topics '%s' and '%s': two patches share an id; give each device its own "
                          "patch id (frames of both are still delivered, counted as patch_id_conflicts)", pid, first, topic)
                self.event("", "", topic, "patch_id_conflict", f"patch id {pid} also on '{first}'")

    def check_seq(self, topic: str, msg: Any) -> None:
        """Frames missing from a source topic's sequence numbers, as received here (lost at the device, on
        the serial line, or on the Zenoh link: a consumer stalled for longer than a lease loses its link).
        A sequence that starts again lower is a restarted producer, not a loss."""
        seq = getattr(msg, "seq", None)
        if not isinstance(seq, int):
            return
        last = self._last_seq.get(topic)
        self._last_seq[topic] = seq
        if last is None or seq <= last + 1:
            return
        before = self.missing_frames[topic]
        self.missing_frames[topic] += seq - last - 1
        if before == 0 or before // 1000 != self.missing_frames[topic] // 1000:
            log.warning("topic '%s': %d frames missing so far (sequence jumped %d -> %d): lost before they reached "
                        "this node; if a consumer's queue was full, give it a longer queue", topic,
                        self.missing_frames[topic], last, seq)

    def _remote_topics(self) -> tuple[set[str], set[str], set[str]]:
        """(topics to publish, topics to subscribe, published topics a remote ``policy: block``
        input consumes) for this node; computed once at construction.

        ``block`` promises no loss, so the third set's Zenoh publishers use BLOCK congestion
        control (back-pressure) instead of DROP, which sheds samples when the link's queue is full.
        """
        here = set(self.node_names)
        publish, subscribe, lossless = set(), set(), set()
        for s in self.spec.stages:
            for i in s.inputs:
                src = self.producer.get(i.topic, (None, None))[0]
                if s.node in here and (src is None or src not in here):
                    subscribe.add(i.topic)
                if s.node not in here and src in here:
                    publish.add(i.topic)
                    if i.policy == "block":
                        lossless.add(i.topic)
        return publish, subscribe, lossless

    def _blocking_producers(self) -> set[str]:
        """The other nodes (or ``external``: a replay, a bridge) whose samples a ``policy: block`` input of
        this node waits to take: each such link can hold one of Zenoh's rx workers (see reserve_rx_workers)."""
        here = set(self.node_names)
        out = set()
        for s in self.spec.stages:
            if s.node in here:
                for i in s.inputs:
                    src = self.producer.get(i.topic, (None, None))[0]
                    if i.policy == "block" and src not in here:
                        out.add(src or "external")
        return out

    def _make_remote_callback(self, topic: str) -> Callable[[bytes], None]:
        cls = get_plugins().messages.get(self.spec.topics[topic])
        consumers = self.local_consumers[topic]
        from_source = topic in self.source_topics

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
            if self._clock_synced:
                msg = self._from_hub.shift(topic, msg, self.clock_offset_ns())  # hub time -> this node's clock
            if from_source:
                self.check_patch_id(topic, msg)
                self.check_seq(topic, msg)
            for runner, port in consumers:
                runner.deliver(port, msg)
        return on_bytes

    # -- control plane ------------------------------------------------------------------
    def _param_handler(self, suffix: str, payload: bytes | None) -> bytes | None:
        _, stage_id, name = suffix.split("/", 2)
        runner = self.by_id.get(stage_id)
        if runner is None:
            # every node serves @param/**: the node that runs the stage answers; the hub says so if none does
            # (several answers on one key would be consolidated into one, maybe an error from a bystander)
            if any(s.id == stage_id for s in self.spec.stages) or not self.is_hub:
                return None
            raise TactoflowError(f"pipeline '{self.spec.name}' has no stage '{stage_id}'; stages: "
                                 f"{', '.join(s.id for s in self.spec.stages)}")
        if payload:
            new = self.set_param(stage_id, name, json.loads(payload.decode()))
            return json.dumps({"stage": stage_id, "param": name, "value": new}).encode()
        if name not in {f for f in type(runner.stage.params).__dataclass_fields__}:
            raise TactoflowError(f"stage '{stage_id}' has no parameter '{name}'")
        return json.dumps({"stage": stage_id, "param": name, "value": getattr(runner.stage.params, name)}, default=str).encode()

    def set_param(self, stage_id: str, name: str, value: Any) -> Any:
        """Change a live parameter of a stage on this node (validated, under the stage's lock)."""
        runner = self.by_id.get(stage_id)
        if runner is None:
            raise TactoflowError(f"no stage '{stage_id}' on node '{self.name}'; stages: {', '.join(self.by_id)}")
        with runner.lock:
            new = runner.stage.set_param(name, value)
        log.info("stage '%s': parameter %s set to %r", stage_id, name, new)
        return new

    def _clock_handler(self, suffix: str, payload: bytes | None) -> bytes:
        return json.dumps({"node": self.name, "t_ns": time.time_ns()}).encode()

    def event(self, stage: str, port: str, topic: str, what: str, reason: str) -> None:
        self.events.append({"time": time.time(), "stage": stage, "port": port, "topic": topic, "event": what,
                            "reason": reason})

    def stats(self) -> dict:
        out = {"pipeline": self.spec.name, "node": self.name, "time": time.time(),
               "stages": {r.spec.id: r.summary() for r in self.runners},
               "decode_errors": dict(self.decode_errors), "missing_frames": dict(self.missing_frames),
               "events": list(self.events), "patch_id_conflicts": dict(self.patch_conflicts)}
        if self.transport is not None:
            out["clock"] = {"reference": self.spec.zenoh.hub, "hub": self.is_hub, **self.clock.as_dict()}
            out["peers"] = len(self.transport.peers())
            out["security"] = self.transport.security
            out["zenoh_rx_workers"] = self.transport.rx_workers  # None: Zenoh's default (or the user's ZENOH_RUNTIME)
        return out

    # -- health -------------------------------------------------------------------------
    def _on_liveliness(self, suffix: str, alive: bool) -> None:
        key = suffix.split("@alive/", 1)[-1]
        with self._lock:
            if alive:
                self.alive.add(key)
            else:
                self.alive.discard(key)
        self._health_wake.set()

    def _setup_health(self) -> None:
        here = set(self.node_names)
        for r in self.runners:
            for i in r.spec.inputs:
                prod = self.producer.get(i.topic)
                remote = prod is None or prod[0] not in here
                if remote or i.stale_after is not None:
                    r.health[i.port] = InputHealth(i, prod, remote and self.transport is not None)

    def _update_health(self, now: float) -> None:
        for r in self.runners:
            for port, h in r.health.items():
                reason = ""
                key = "/".join(h.producer) if h.producer else None
                if h.remote and key is not None:
                    if key in self.alive:
                        if h.alive_since is None:
                            h.alive_since = now
                        h.seen_alive = True
                    else:
                        h.alive_since = None
                        if h.seen_alive:
                            reason = f"producer {key} lost its liveliness token (died, froze or disconnected)"
                if not reason and h.spec.stale_after is not None:
                    # silent since its last message, or since its producer (re)appeared if later
                    refs = [t for t in (h.last_t, h.alive_since) if t is not None]
                    if not h.remote and h.last_t is None:
                        refs = [h.created]
                    ref = max(refs) if refs else None
                    if ref is not None and now - ref > h.spec.stale_after:
                        reason = f"no message for {now - ref:.2f} s (stale_after {h.spec.stale_after:g} s)"
                if reason:
                    new = "stale"
                elif h.last_t is not None or h.seen_alive:
                    new = "ok"
                else:
                    new = "waiting"
                if new != h.state:
                    old, was_for = h.state, now - h.since
                    h.state, h.since, h.reason = new, now, reason
                    if new == "stale":
                        h.stale_events += 1
                        r.stats.counters["stale_events"] = r.stats.counters.get("stale_events", 0) + 1
                        log.warning("stage '%s' input '%s' (topic '%s') is stale: %s", r.spec.id, port, h.spec.topic, reason)
                        self.event(r.spec.id, port, h.spec.topic, "stale", reason)
                    elif old == "stale":
                        log.warning("stage '%s' input '%s' (topic '%s') is live again after %.2f s", r.spec.id, port,
                                    h.spec.topic, was_for)
                        self.event(r.spec.id, port, h.spec.topic, "rejoined", f"after {was_for:.2f} s")

    def _health_loop(self) -> None:
        while not self.stop_event.is_set():
            self._health_wake.wait(HEALTH_PERIOD)
            self._health_wake.clear()
            now = time.monotonic()
            try:
                self._update_health(now)
                for r in self.runners:
                    if not r.is_source:
                        r.check_hang(now)
                self._check_joined(now)
            except Exception as exc:  # noqa: BLE001 - the health thread must survive; a bug here is logged
                log.error("health check failed: %s: %s", type(exc).__name__, exc)
                log.debug("%s", traceback.format_exc())

    def _check_joined(self, now: float) -> None:
        if self.transport is None or self.is_hub or self._joined_warned or now - self._started_at < 3.0:
            return
        if not self.transport.peers():
            self._joined_warned = True
            log.error("node '%s' has not joined the hub at %s after 3 s: the hub is not running, or it refused this node "
                      "(wrong certificate or password: check zenoh.tls / zenoh.auth)", self.name,
                      ", ".join(self.transport.endpoints["connect"]))
            self.event("", "", "", "not_joined", "no link to the hub after 3 s")

    def _clock_loop(self) -> None:
        """Non-hub nodes: sample the offset to the hub's clock (fast at first), and follow a local clock step at once."""
        fast_left, next_sample = 8, 0.0
        last = (time.time_ns(), time.monotonic_ns())
        while not self.stop_event.is_set():
            self._clock_wake.wait(HEALTH_PERIOD)
            self._clock_wake.clear()
            last, stepped = self._follow_clock_step(last)
            if stepped:
                fast_left = 8
            if time.monotonic() < next_sample:
                continue
            sample = self.transport.clock_sample(f"@clock/{self.spec.zenoh.hub}", timeout=0.5)
            next_sample = time.monotonic() + (0.0 if fast_left > 0 else 0.5)
            # a step while the exchange was in flight spoils it: follow the step, drop the sample
            last, stepped = self._follow_clock_step(last)
            if stepped:
                fast_left = 8
                continue
            if sample is None:
                continue
            fast_left -= 1
            if self.clock.add(*sample):
                log.warning("node '%s': clock offset to the hub jumped by %.1f ms", self.name, self.clock.last_jump_ns / 1e6)
                self.event("", "", "", "clock_jump", f"{self.clock.last_jump_ns / 1e6:.1f} ms")

    def _follow_clock_step(self, last: tuple[int, int]) -> tuple[tuple[int, int], bool]:
        """Compare the wall clock with the monotonic one since ``last``; a step (NTP, a manual set) moves the estimate."""
        wall, mono = time.time_ns(), time.monotonic_ns()
        step = (wall - last[0]) - (mono - last[1])
        if abs(step) <= self.clock.jump_ns:
            return (wall, mono), False
        self.clock.shift(step)
        log.warning("node '%s': the host clock stepped by %.1f ms; timestamps follow it", self.name, step / 1e6)
        self.event("", "", "", "clock_step", f"{step / 1e6:.1f} ms")
        return (wall, mono), True

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    # -- lifecycle ----------------------------------------------------------------------
    def request_stop(self, reason: str = "", failure: bool = False) -> None:
        """Ask the node to shut down; a failure's reason replaces an orderly one."""
        if not self.stop_event.is_set() or (failure and not self._failed):
            self.stop_reason = reason
            self._failed = self._failed or failure
            self.stop_event.set()
            self._clock_wake.set()

    def source_finished(self) -> None:
        with self._lock:
            self._sources_left -= 1
            done = self._sources_left <= 0
        if done and self._has_only_local_inputs():
            self.request_stop("every source finished")

    def _has_only_local_inputs(self) -> bool:
        return not self.remote_subscribe

    def start(self) -> None:
        if not self.runners:
            raise TactoflowError(f"node '{self.name}' of pipeline '{self.spec.name}' runs no stage")
        self._started_at = time.monotonic()
        if self.use_transport:
            from tactoflow.transport import Transport

            self.transport = Transport(self.spec, hub=self.is_hub, listen=self.listen,
                                       node=self.node_names[0] if len(self.node_names) == 1 else self.spec.zenoh.hub,
                                       blocking_links=len(self._blocking_producers()))
            for topic in sorted(self.remote_publish):
                self.publishers[topic] = self.transport.publisher(topic, reliable_block=topic in self.lossless_publish)
            self.transport.queryable("@param/**", self._param_handler)
            self.transport.queryable(f"@stats/{self.name}", lambda s, p: json.dumps(self.stats(), default=str).encode())
            self.transport.queryable(f"@clock/{self.name}", self._clock_handler)
        self._setup_health()
        sources = [r for r in self.runners if r.is_source]
        self._sources_left = len(sources)
        started: list[StageRunner] = []
        try:
            # consumers first, and before their remote topics are subscribed: a stage whose start()
            # takes seconds (a model loading) neither loses nor blocks on data that arrives meanwhile
            for r in self.runners:
                if not r.is_source:
                    r.start()
                    started.append(r)
            if self.transport is not None:
                self._join()
            self._spawn(self._health_loop, "tf-health")
            if self.transport is not None and not self.is_hub and self.spec.zenoh.clock_sync:
                self._spawn(self._clock_loop, "tf-clock")
            self._wait_for_peers()
            for r in sources:
                r.start()
                started.append(r)
        except BaseException:
            self.stop_event.set()
            for r in started:
                r.stopping.set()
            for r in started:
                r.stop_stage()
            if self.transport:
                self.transport.close()
            raise

    def _join(self) -> None:
        """Subscribe the remote inputs and declare every stage's liveliness token (the stages have started)."""
        for topic in sorted(self.remote_subscribe):
            self.transport.subscribe(topic, self._make_remote_callback(topic))
        for r in self.runners:
            self.transport.liveliness_token(f"@alive/{self.name}/{r.spec.id}")
        if self.remote_subscribe:
            self.transport.liveliness_subscriber("@alive/**", self._on_liveliness)

    def _wait_for_peers(self) -> None:
        """Before sources start: consumers on other nodes subscribed, and a first clock offset to the hub."""
        if self.transport is not None and self.publishers and self.startup_wait > 0:
            missing = self.transport.wait_for_subscribers(sorted(self.publishers), self.startup_wait)
            if missing:
                log.warning("no subscriber on other nodes yet for %s after %.1f s; starting anyway",
                            ", ".join(missing), self.startup_wait)
            if not self.is_hub and self.spec.zenoh.clock_sync:
                deadline = time.monotonic() + self.startup_wait
                while self.clock.offset_ns is None and time.monotonic() < deadline and not self.stop_event.is_set():
                    time.sleep(0.01)  # timestamps go out in hub time: have an offset before the first one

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
        # drain in pipeline order: upstream stages first, so their outputs reach sinks. A finite
        # run (every source finished) drains completely, as long as the stages make progress;
        # a stop by signal or --duration drains for at most drain_timeout seconds.
        complete = self.stop_reason == "every source finished"
        stall_s = 30.0
        deadline = time.monotonic() + drain_timeout
        for r in self.runners:
            if r.is_source:
                continue
            last_n, last_t = r.stats.processed, time.monotonic()
            while not r.idle() and r.stats.state != "hung":
                now = time.monotonic()
                if r.stats.processed != last_n:
                    last_n, last_t = r.stats.processed, now
                if (not complete and now >= deadline) or (complete and now - last_t > stall_s):
                    break
                time.sleep(0.005)
            r.stopping.set()
            with r.cond:
                r.cond.notify_all()
            if r.thread is not None:
                r.thread.join(timeout=stall_s if complete else max(0.1, deadline - time.monotonic()))
        self.stop_event.set()
        self._clock_wake.set()
        for r in self.runners:
            if r.stats.state == "hung":
                log.warning("stage '%s' is still hung in process(); its stop() runs anyway", r.spec.id)
            r.stop_stage()
        final = self.stats()
        for t in self._threads:
            t.join(timeout=1.0)
        if self.transport is not None:
            if self.lossless_publish and not self.is_hub:
                self._flush_to_hub(max(drain_timeout, 5.0))
            self.transport.close()
            self.transport = None
        return final

    def _flush_to_hub(self, timeout: float) -> None:
        """Before closing Zenoh, one query round trip to the hub: it travels the link behind every
        sample this node published, so its reply means the hub has taken them all. Without it,
        closing the session drops what still waits in its queues: on a loaded machine, seconds
        of frames that a ``policy: block`` consumer (a recorder) was promised."""
        if self.transport.clock_sample(f"@clock/{self.spec.zenoh.hub}", timeout=timeout) is None:
            log.warning("node '%s': the hub did not confirm within %.1f s that it took every published sample; "
                        "the last ones may be lost (is the hub running?)", self.name, timeout)


def format_summary(stats: dict) -> str:
    lines = [f"pipeline '{stats['pipeline']}' node '{stats['node']}':"]
    lines.append(f"  {'stage':<16} {'state':<9} {'in':>8} {'out':>8} {'drops':>6} {'errors':>6} {'decode':>6} {'p50 ms':>8} {'p99 ms':>8}")
    health = []
    for sid, s in stats["stages"].items():
        p50 = "-" if s["latency_p50_ms"] is None else f"{s['latency_p50_ms']:.3f}"
        p99 = "-" if s["latency_p99_ms"] is None else f"{s['latency_p99_ms']:.3f}"
        lines.append(f"  {sid:<16} {s['state']:<9} {s['processed']:>8} {s['emitted']:>8} {s['dropped']:>6} {s['errors']:>6} "
                     f"{s['decode_errors']:>6} {p50:>8} {p99:>8}")
        extra = {k: v for k, v in s["counters"].items() if v}
        extra.update({k: s[k] for k in ("restarts", "hangs", "discarded") if s.get(k)})
        if extra:
            lines.append("    " + ", ".join(f"{k}={v}" for k, v in sorted(extra.items())))
        if s.get("stale_inputs"):
            lines.append("    stale inputs: " + ", ".join(s["stale_inputs"]))
        if s["state"] == "failed" and s.get("last_error"):
            health.append(f"  {sid} failed: {s['last_error']}")
    clock = stats.get("clock")
    if clock and not clock.get("hub") and clock.get("offset_ms") is not None:
        lines.append(f"  clock: offset to hub '{clock['reference']}' {clock['offset_ms']:+.3f} ms (rtt {clock['rtt_ms']:.3f} ms, "
                     f"{clock['samples']} samples, {clock['jumps']} jumps)")
    for conflict, n in (stats.get("patch_id_conflicts") or {}).items():
        lines.append(f"  patch id conflict {conflict}: {n} frames")
    return "\n".join(lines + health)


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
