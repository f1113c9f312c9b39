"""The record sink: chosen topics into a zstd MCAP file that survives a crash.

Chunks are small and flushed at least every ``flush_interval`` s, so a SIGKILL loses at
most that much (``tactoflow recover`` restores the rest); SIGINT/SIGTERM finalise the
file through the runtime's orderly shutdown. A write failure (disk full) stops this
stage with one clear error (state ``failed``, ``ctx.fail``) while the rest of the
pipeline keeps running; the message it could not write is counted as ``not_recorded``
and what arrives after it as the stage's ``discarded``. Whatever was flushed before the
failure stays readable: ``tactoflow recover`` salvages it.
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
            fail = getattr(ctx, "fail", None)
            if fail is None:  # a context without fail() (the test harness): the error is the report
                raise
            # the recorder stops with one clear error; the rest of the pipeline keeps running
            fail(f"recording stopped: {e}")

    def stop(self, ctx) -> None:
        rec = getattr(self, "_rec", None)
        if rec is not None:
            try:
                rec.close()
            except RecordingError as e:
                ctx.log(str(e))
            except OSError as e:  # closing flushes the last buffer: the disk may still be full
                ctx.log(f"closing {self.params.path} failed: {e.strerror}; run `tactoflow recover` on it")


STAGES = (Record,)
