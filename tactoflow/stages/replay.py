"""The ``mcap_replay`` source: republish recorded topics with their original timing.

Output ports are the recording's topic names; wire them with ``outputs: {raw: raw}``
(recorded topic -> pipeline topic). ``rate: 1`` keeps the original timing, ``2`` plays
twice as fast, ``0`` as fast as possible. Messages keep their recorded timestamps; with
``loop`` each pass is shifted by the recording's length.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from tactoflow.errors import TactoflowError
from tactoflow.plugins import get_plugins
from tactoflow.recording import read_messages, topic_types
from tactoflow.stage import Kind, Port, Stage, param


class McapReplay(Stage):
    name = "mcap_replay"
    kind = Kind.SOURCE
    summary = "replay topics of an MCAP recording (original timing, scaled, or as fast as possible)"
    dynamic_outputs = True

    @dataclass(frozen=True, kw_only=True)
    class Params:
        path: str = param(description="the .mcap recording")
        topics: list[str] = param([], "recorded topics to replay (empty = every tactoflow topic)")
        rate: float = param(1.0, "playback speed: 1 = original timing, 0 = as fast as possible", live=True, minimum=0.0)
        loop: bool = param(False, "start again at the end")

    @classmethod
    def resolve_outputs(cls, params) -> tuple[Port, ...]:
        types = topic_types(params.path)
        if not types:
            raise TactoflowError(f"{params.path} has no tactoflow topics to replay (foreign file?); "
                                 "inspect it with `tactoflow inspect`")
        chosen = params.topics or sorted(types)
        missing = [t for t in chosen if t not in types]
        if missing:
            raise TactoflowError(f"{params.path} has no topic '{missing[0]}'; recorded: {', '.join(sorted(types))}")
        return tuple(Port(t, types[t], f"recorded topic '{t}'") for t in chosen)

    def start(self, ctx) -> None:
        self._ports = {p.name: p for p in self.resolve_outputs(self.params)}
        registry = get_plugins().messages
        self._cls = {t: registry.get(p.type_name) for t, p in self._ports.items()}

    def run(self, ctx) -> None:
        offset = 0
        while not ctx.stopping.is_set():
            first = last = None
            wall0 = time.perf_counter()
            for rm in read_messages(self.params.path, topics=list(self._ports)):
                if ctx.stopping.is_set():
                    return
                if first is None:
                    first = rm.log_time_ns
                last = rm.log_time_ns
                rate = self.params.rate
                if rate > 0:
                    delay = wall0 + (rm.log_time_ns - first) * 1e-9 / rate - time.perf_counter()
                    if delay > 0:
                        ctx.stopping.wait(delay)
                msg = self._cls[rm.topic].decode(rm.data)
                if offset:
                    _shift_time(msg, offset)
                ctx.emit(rm.topic, msg)
            if not self.params.loop or first is None:
                return
            offset += (last - first) + 1


def _shift_time(msg, offset_ns: int) -> None:
    for attr in ("host_time_ns", "time_ns"):
        if attr in getattr(msg, "__dataclass_fields__", {}):
            setattr(msg, attr, getattr(msg, attr) + offset_ns)
            return


STAGES = (McapReplay,)
