"""The record sink: chosen topics into a zstd MCAP file that survives a crash.

Chunks are small and flushed at least every ``flush_interval`` s, so a SIGKILL loses at
most that much (``tactoflow recover`` restores the rest); SIGINT/SIGTERM finalise the
file through the runtime's orderly shutdown. A write failure (disk full) stops this
stage with one clear error while the rest of the pipeline keeps running; every message
it could not write is counted as ``not_recorded``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from tactoflow.plugins import get_plugins
from tactoflow.recording import Recorder, RecordingError
from tactoflow.stage import Kind, Stage, param


class Record(Stage):
    name = "record"
    kind = Kind.SINK
    summary = "record the input topics to an MCAP file (zstd, small chunks, crash-safe)"
    dynamic_inputs = True

    @dataclass(frozen=True, kw_only=True)
    class Params:
        path: str = param(description="output .mcap file")
        chunk_size: int = param(64 * 1024, "bytes per chunk before compression", minimum=1024)
        flush_interval: float = param(0.2, "seconds between forced chunk flushes (bounds what a crash loses)", minimum=0.01)
        compression: Literal["zstd", "lz4", "none"] = param("zstd", "chunk compression")

    def start(self, ctx) -> None:
        meta = {"pipeline": getattr(getattr(ctx, "pipeline", None), "name", ""), "stage": ctx.stage_id}
        self._rec = Recorder(self.params.path, chunk_size=self.params.chunk_size,
                             flush_interval=self.params.flush_interval, compression=self.params.compression, metadata=meta)
        self._topics = ctx.input_topics()
        registry = get_plugins().messages
        for port, topic in self._topics.items():
            self._rec.add_topic(topic, registry.get(ctx.topic_type(topic)))
        self._failed = False

    def process(self, port: str, msg, ctx) -> None:
        if self._failed:
            ctx.count("not_recorded")
            return
        try:
            self._rec.write(self._topics[port], msg.encode(), msg.time_ns, time.time_ns())
            ctx.count("recorded")
        except RecordingError as e:
            self._failed = True
            ctx.count("not_recorded")
            ctx.log(f"recording stopped: {e}")
            raise

    def stop(self, ctx) -> None:
        rec = getattr(self, "_rec", None)
        if rec is not None:
            try:
                rec.close()
            except RecordingError as e:
                ctx.log(str(e))


STAGES = (Record,)
