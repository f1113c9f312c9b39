"""The record sink: chosen topics into a zstd MCAP file that survives a crash.

Chunks are small and flushed at least every ``flush_interval`` s, so a SIGKILL loses at
most that much (``tactoflow recover`` restores the rest); SIGINT/SIGTERM finalise the
file through the runtime's orderly shutdown. A write failure (disk full) stops this
stage with one clear error (state ``failed``, ``ctx.fail``) while the rest of the
pipeline keeps running; the message it could not write is counted as ``not_recorded``
and what arrives after it as the stage's ``discarded``. Whatever was flushed before the
failure stays readable: ``tactoflow recover`` salvages it.

Long runs: ``max_bytes`` and/or ``split_every_s`` split the recording into complete,
independently readable files ``<stem>-000.mcap``, ``<stem>-001.mcap``, ... (each with
its own schemas, channels and summary). Besides keeping files a manageable size, this
bounds the recorder's memory: an MCAP writer keeps one index entry per chunk for the
summary it writes at the end, which grows with the file.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from tactoflow.plugins import get_plugins
from tactoflow.recording import Recorder, RecordingError, part_path
from tactoflow.stage import Kind, Stage, param


class Record(Stage):
    name = "record"
    kind = Kind.SINK
    summary = "record the input topics to an MCAP file (zstd, small chunks, crash-safe)"
    dynamic_inputs = True
    default_queue = 4096
    default_policy = "block"

    @dataclass(frozen=True, kw_only=True)
    class Params:
        path: str = param(description="output .mcap file")
        chunk_size: int = param(64 * 1024, "bytes per chunk before compression", minimum=1024)
        flush_interval: float = param(0.2, "seconds between forced chunk flushes (bounds what a crash loses)", minimum=0.01)
        compression: Literal["zstd", "lz4", "none"] = param("zstd", "chunk compression")
        max_bytes: int = param(0, "start a new file <stem>-NNN.mcap once this one has this many bytes (0 = one file)",
                               minimum=0)
        split_every_s: float = param(0.0, "start a new file <stem>-NNN.mcap every this many seconds (0 = never)",
                                     minimum=0.0)

    def start(self, ctx) -> None:
        self._split = bool(self.params.max_bytes or self.params.split_every_s)
        self._part = 0
        self._topics = ctx.input_topics()
        registry = get_plugins().messages
        self._types = {topic: registry.get(ctx.topic_type(topic)) for topic in self._topics.values()}
        self._meta = {"pipeline": getattr(getattr(ctx, "pipeline", None), "name", ""), "stage": ctx.stage_id}
        self._rec = self._open()
        self._failed = False

    def _open(self) -> Recorder:
        path = part_path(self.params.path, self._part) if self._split else self.params.path
        meta = dict(self._meta, part=str(self._part)) if self._split else self._meta
        rec = Recorder(path, chunk_size=self.params.chunk_size, flush_interval=self.params.flush_interval,
                       compression=self.params.compression, metadata=meta)
        for topic, cls in self._types.items():
            rec.add_topic(topic, cls)
        return rec

    def _rotate(self, ctx) -> None:
        """Finish this file (its summary written) and go on in the next part."""
        self._rec.close()
        self._part += 1
        self._rec = self._open()
        ctx.count("files")

    def process(self, port: str, msg, ctx) -> None:
        if self._failed:
            ctx.count("not_recorded")
            return
        try:
            self._rec.write(self._topics[port], msg.encode(), msg.time_ns, time.time_ns())
            ctx.count("recorded")
            p = self.params
            if self._split and ((p.max_bytes and self._rec.bytes_written >= p.max_bytes)
                                or (p.split_every_s and time.monotonic() - self._rec.opened >= p.split_every_s)):
                self._rotate(ctx)
        except RecordingError as e:
            self._failed = True
            ctx.count("not_recorded")
            # the recorder stops with one clear error; the rest of the pipeline keeps running
            ctx.fail(f"recording stopped: {e}")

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
