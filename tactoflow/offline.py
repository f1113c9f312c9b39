"""Run a pipeline's stages synchronously in one thread, with no transport: for evaluation.

`tactoflow eval` and benchmarks need every message processed, in order, with the same
stage code the live runtime runs, and no dependence on thread timing. An
:class:`OfflineChain` instantiates the stages of a pipeline spec (minus its sources and,
by default, its sinks), lets the caller inject messages on topics, delivers each emitted
message depth-first to its consumers, and collects the topics asked for.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from typing import Any, Iterable

from tactoflow.errors import TactoflowError
from tactoflow.pipeline import PipelineSpec, StageSpec
from tactoflow.stage import Kind


class _Ctx:
    def __init__(self, chain: "OfflineChain", spec: StageSpec):
        self._chain = chain
        self._spec = spec
        self.stage_id = spec.id
        self.stopping = threading.Event()
        self.pipeline = chain.spec
        self.node = None
        self.counters: dict[str, int] = defaultdict(int)

    def emit(self, port: str, msg: Any) -> None:
        self._chain._call_emitted[-1] = True  # this stage's call (the innermost one running) produced output
        topic = self._spec.outputs.get(port)
        if topic is not None:
            self._chain.publish(topic, msg)

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] += n

    def log(self, text: str) -> None:
        self._chain.logs.append(f"{self.stage_id}: {text}")

    def input_topics(self) -> dict[str, str]:
        return {i.port: i.topic for i in self._spec.inputs}

    def topic_type(self, topic: str) -> str:
        return self._chain.spec.topics[topic]

    def request_stop(self) -> None:
        self.stopping.set()

    def stale_inputs(self) -> set[str]:
        return set()  # every input is fed directly: none is stale

    def fail(self, reason: str) -> None:
        raise TactoflowError(reason)


class OfflineChain:
    """The non-source stages of ``spec``, wired topic to port, called synchronously."""

    def __init__(self, spec: PipelineSpec, *, include_sinks: bool = False, skip: Iterable[str] = ()):
        self.spec = spec
        skip = set(skip)
        self.specs = [s for s in spec.stages if Kind(s.cls.kind) != Kind.SOURCE and s.id not in skip
                      and (include_sinks or Kind(s.cls.kind) != Kind.SINK)]
        self.stages = {s.id: s.cls(s.params) for s in self.specs}
        self.ctx = {s.id: _Ctx(self, s) for s in self.specs}
        self.consumers: dict[str, list[tuple[str, str]]] = defaultdict(list)
        for s in self.specs:
            for i in s.inputs:
                self.consumers[i.topic].append((s.id, i.port))
        self.collected: dict[str, list[Any]] = defaultdict(list)
        self.collect: set[str] = set()
        self.timings: dict[str, list[float]] = defaultdict(list)  # seconds per process() call, own time only
        self.emitted: dict[str, list[bool]] = defaultdict(list)  # per call: did it emit (False: dropped, buffered)
        self.logs: list[str] = []
        self._nested: list[float] = []
        self._call_emitted: list[bool] = [False]  # one flag per running process() call; the bottom one is the feed's
        self._started = False

    def source_topics(self) -> dict[str, str]:
        """Topics the skipped sources would have produced: topic -> message type."""
        kept = {s.id for s in self.specs}
        return {t: self.spec.topics[t] for s in self.spec.stages if s.id not in kept for t in s.outputs.values()}

    def start(self) -> "OfflineChain":
        for s in self.specs:
            self.stages[s.id].start(self.ctx[s.id])
        self._started = True
        return self

    def publish(self, topic: str, msg: Any) -> None:
        if topic in self.collect:
            self.collected[topic].append(msg)
        for sid, port in self.consumers.get(topic, ()):
            self._nested.append(0.0)
            self._call_emitted.append(False)
            t0 = time.perf_counter()
            try:
                self.stages[sid].process(port, msg, self.ctx[sid])
            finally:
                spent = time.perf_counter() - t0
                inner = self._nested.pop()
                emitted = self._call_emitted.pop()
            # a stage's own time excludes the downstream stages its emits ran synchronously
            self.timings[sid].append(spent - inner)
            self.emitted[sid].append(emitted)
            if self._nested:
                self._nested[-1] += spent

    def run(self, feed: Iterable[tuple[str, Any]], collect: Iterable[str]) -> dict[str, list[Any]]:
        """Inject ``(topic, msg)`` pairs in order; return the collected topics' messages."""
        if not self._started:
            self.start()
        self.collect = set(collect)
        unknown = self.collect - set(self.spec.topics)
        if unknown:
            raise TactoflowError(f"pipeline '{self.spec.name}' has no topic '{sorted(unknown)[0]}'; "
                                 f"topics: {', '.join(sorted(self.spec.topics))}")
        for topic, msg in feed:
            self.publish(topic, msg)
        return dict(self.collected)

    def stop(self) -> None:
        for s in self.specs:
            self.stages[s.id].stop(self.ctx[s.id])

    def __enter__(self) -> "OfflineChain":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
