"""Drive one stage with given input messages and collect its outputs, with no transport.

For plugin authors::

    from tactoflow.testing import run_stage
    out = run_stage("median", {"size": 3}, inputs=[("in", frame)])
    assert out["out"][0].values.shape == (10, 10)

Parameters are validated exactly as the pipeline loader does; sources run until they
return (give them a finite ``frames``) or ``max_outputs`` messages were emitted.
"""

from __future__ import annotations

import threading
from collections import defaultdict
from typing import Any, Iterable

from tactoflow.errors import TactoflowError
from tactoflow.plugins import get_plugins
from tactoflow.stage import Kind, Stage, build_params


class HarnessContext:
    """A Context that records emits and counters instead of routing them."""

    def __init__(self, stage_id: str, input_topics: dict[str, str], topic_types: dict[str, str],
                 max_outputs: int | None = None):
        self.stage_id = stage_id
        self.stopping = threading.Event()
        self.outputs: dict[str, list[Any]] = defaultdict(list)
        self.counters: dict[str, int] = defaultdict(int)
        self.logs: list[str] = []
        self._inputs = input_topics
        self._types = topic_types
        self._max = max_outputs
        self._n = 0

    def emit(self, port: str, msg: Any) -> None:
        self.outputs[port].append(msg)
        self._n += 1
        if self._max is not None and self._n >= self._max:
            self.stopping.set()

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] += n

    def log(self, text: str) -> None:
        self.logs.append(text)

    def input_topics(self) -> dict[str, str]:
        return dict(self._inputs)

    def topic_type(self, topic: str) -> str:
        return self._types[topic]

    def request_stop(self) -> None:
        self.stopping.set()

    def stale_inputs(self) -> set[str]:
        return set()  # every input is fed directly: none is stale

    def fail(self, reason: str) -> None:
        raise TactoflowError(reason)


def make_stage(plugin: str | type[Stage], params: dict[str, Any] | None = None) -> Stage:
    cls = get_plugins().stages.get(plugin) if isinstance(plugin, str) else plugin
    return cls(build_params(cls.Params, dict(params or {}), where=f"{cls.name}: "))


def run_stage(plugin: str | type[Stage], params: dict[str, Any] | None = None, *,
              inputs: Iterable[tuple[str, Any]] = (), input_types: dict[str, str] | None = None,
              max_outputs: int | None = None, return_context: bool = False) -> Any:
    """Start the stage, feed ``inputs`` in order (sources: run them), stop it; return outputs by port."""
    stage = make_stage(plugin, params)
    inputs = list(inputs)
    ports = {p for p, _ in inputs}
    declared = {p.name: p.type_name for p in stage.inputs}
    if not stage.dynamic_inputs:
        unknown = ports - set(declared)
        if unknown:
            raise TactoflowError(f"stage '{stage.name}' has no input port '{sorted(unknown)[0]}'; inputs: {', '.join(declared)}")
    types = dict(declared)
    for port, msg in inputs:
        types.setdefault(port, type(msg).type_name)
    types.update(input_types or {})
    ctx = HarnessContext(stage.name, {p: p for p in types}, types, max_outputs)
    stage.start(ctx)
    try:
        if Kind(stage.kind) == Kind.SOURCE:
            stage.run(ctx)
        for port, msg in inputs:
            stage.process(port, msg, ctx)
    finally:
        stage.stop(ctx)
    outputs = dict(ctx.outputs)
    return (outputs, ctx) if return_context else outputs
