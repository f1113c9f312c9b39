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
        path: str = param(description="the .mcap recording", reads="file")
        topics: list[str] = param([], "recorded topics to replay (empty = every tactoflow topic)")
        rate: float = param(1.0, "playback speed: 1 = original timing, 0 = as fast as possible", live=True, minimum=0.0)
        loop: bool = param(False, "start again at the end")
        rename: dict = param({}, "recorded topic -> output port, e.g. {calib/rest: raw} to send a dataset's resting "
                                 "frames on the raw port first (topics merged into one port keep log-time order)")

    @classmethod
    def _plan(cls, params) -> tuple[dict[str, str], dict[str, str]]:
        """(recorded topic -> output port, port -> message type)."""
        types = topic_types(params.path)
        if not types:
            raise TactoflowError(f"{params.path} has no tactoflow topics to replay (foreign file?); "
                                 "inspect it with `tactoflow inspect`")
        chosen = list(params.topics or sorted(types))
        for t in params.rename:
            if t not in chosen:
                chosen.append(t)
        missing = [t for t in chosen if t not in types]
        if missing:
            raise TactoflowError(f"{params.path} has no topic '{missing[0]}'; recorded: {', '.join(sorted(types))}")
        port_of = {t: str(params.rename.get(t, t)) for t in chosen}
        port_type: dict[str, str] = {}
        for t, port in port_of.items():
            if port_type.setdefault(port, types[t]) != types[t]:
                raise TactoflowError(f"mcap_replay: topics renamed to '{port}' carry different types "
                                     f"({port_type[port]} and {types[t]}); rename only topics of one type together")
        return port_of, port_type

    @classmethod
    def resolve_outputs(cls, params) -> tuple[Port, ...]:
        port_of, port_type = cls._plan(params)
        sources = {p: [t for t, q in port_of.items() if q == p] for p in port_type}
        return tuple(Port(p, ty, f"recorded topic(s) {', '.join(sources[p])}") for p, ty in port_type.items())

    def start(self, ctx) -> None:
        self._port_of, port_type = self._plan(self.params)
        registry = get_plugins().messages
        self._cls = {t: registry.get(port_type[p]) for t, p in self._port_of.items()}

    def run(self, ctx) -> None:
        offset = 0
        while not ctx.stopping.is_set():
            first = last = None
            wall0 = time.perf_counter()
            for rm in read_messages(self.params.path, topics=list(self._port_of)):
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
                ctx.emit(self._port_of[rm.topic], msg)
            if not self.params.loop or first is None:
                return
            offset += (last - first) + 1


def _shift_time(msg, offset_ns: int) -> None:
    for attr in ("host_time_ns", "time_ns"):
        if attr in getattr(msg, "__dataclass_fields__", {}):
            setattr(msg, attr, getattr(msg, attr) + offset_ns)
            return


STAGES = (McapReplay,)
