"""The only module that imports mcap: record, read, inspect and recover MCAP files.

Recordings are zstd-compressed with small chunks, and the chunk in progress is flushed
to disk at least every ``flush_interval`` seconds, so a writer killed with SIGKILL loses
at most that much; :func:`recover` salvages every complete chunk of such a file. Each
channel's metadata names its tactoflow message type (``tactoflow_type``), which is how
replay knows what a topic carries; schemas are the Foxglove protobuf ones, so other
tools open the files too.
"""

from __future__ import annotations

import io
import json
import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from tactoflow.errors import TactoflowError

MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""
LIBRARY = "tactoflow"


class RecordingError(TactoflowError):
    """A recording that cannot be written or read."""


def part_path(path: str | Path, index: int) -> Path:
    """The ``index``-th file of a split recording: ``run.mcap`` -> ``run-000.mcap``, ``run-001.mcap``, ..."""
    p = Path(path)
    return p.with_name(f"{p.stem}-{index:03d}{p.suffix or '.mcap'}")


def recording_parts(path: str | Path) -> list[Path]:
    """The files of a recording: ``path`` itself if it exists, else its parts ``stem-NNN.mcap`` in order."""
    p = Path(path)
    if p.exists():
        return [p]
    parts = sorted(p.parent.glob(f"{p.stem}-[0-9][0-9][0-9]{p.suffix or '.mcap'}"))
    if not parts:
        raise RecordingError(f"recording {path} not found (nor its parts {part_path(p, 0).name}, ...); check the path")
    return parts


class Recorder:
    """Writes messages of typed topics to an MCAP file."""

    def __init__(self, path: str | Path, *, chunk_size: int = 64 * 1024, flush_interval: float = 0.2,
                 compression: str = "zstd", metadata: dict[str, str] | None = None):
        self.path = Path(path)
        if self.path.parent and not self.path.parent.exists():
            raise RecordingError(f"cannot record to {self.path}: folder {self.path.parent} does not exist; create it first")
        try:
            self._file = open(self.path, "wb")
        except OSError as e:
            raise RecordingError(f"cannot record to {self.path}: {e.strerror}; choose a writable path") from None
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise RecordingError(f"unknown compression {compression!r}; use zstd, lz4 or none")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=comp)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("tactoflow", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self.opened = time.monotonic()
        self.count = 0
        self.closed = False

    @property
    def bytes_written(self) -> int:
        """Bytes of the file so far (written and buffered)."""
        return self._file.tell()

    def add_topic(self, topic: str, msg_cls: Any) -> None:
        if topic in self._channels:
            return
        if msg_cls.schema_name not in self._schemas:
            self._schemas[msg_cls.schema_name] = self._writer.register_schema(
                name=msg_cls.schema_name, encoding=msg_cls.schema_encoding, data=msg_cls.schema_data())
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding=msg_cls.schema_encoding, schema_id=self._schemas[msg_cls.schema_name],
            metadata={"tactoflow_type": msg_cls.type_name})
        self._seq[topic] = 0

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """A named metadata record (dataset description: object, motion, units, ...)."""
        self._writer.add_metadata(name, {k: str(v) for k, v in values.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time_ns: int = 0) -> None:
        """An attached file (e.g. the object's canonical Gaussians as PLY)."""
        self._writer.add_attachment(create_time=log_time_ns, log_time=log_time_ns, name=name,
                                    media_type=media_type, data=data)

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if self.closed:
            raise RecordingError(f"recording {self.path} is already closed")
        if topic not in self._channels:
            raise RecordingError(f"topic '{topic}' was not added to recording {self.path}; call add_topic first")
        self._seq[topic] += 1
        try:
            self._writer.add_message(self._channels[topic], log_time=log_time_ns, data=data,
                                     publish_time=publish_time_ns if publish_time_ns is not None else log_time_ns,
                                     sequence=self._seq[topic] & 0xFFFFFFFF)
            self.count += 1
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval:
                self._writer.flush()
                self._last_flush = now
        except OSError as e:
            raise RecordingError(f"writing {self.path} failed: {e.strerror}; free disk space or record elsewhere") from None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            self._file.close()
        except OSError as e:
            raise RecordingError(f"finalising {self.path} failed: {e.strerror}; run `tactoflow recover` on it") from None
        finally:
            if not self._file.closed:
                try:
                    self._file.close()
                except OSError:
                    pass  # the RecordingError above already says the file is unfinished


@dataclass
class RecordedMessage:
    topic: str
    type_name: str | None  # the tactoflow type, None for foreign channels
    schema_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


def _open(path: str | Path) -> io.BufferedReader:
    try:
        return open(path, "rb")
    except FileNotFoundError:
        where = "" if Path(path).is_absolute() else f" (relative paths are read from {Path.cwd()})"
        raise RecordingError(f"recording {path} not found{where}; check the path, or run from the folder "
                             "the pipeline's paths start from (the repository root for pipelines/)") from None
    except OSError as e:
        raise RecordingError(f"cannot open recording {path}: {e.strerror}") from None


def _open_mcap(path: str | Path) -> io.BufferedReader:
    """:func:`_open`, refusing a file that does not start with the MCAP magic (not a recording)."""
    f = _open(path)
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise RecordingError(f"{path} is not an MCAP file (no MCAP magic at its start); give a recording "
                             "written by tactoflow (`tactoflow run`, `tactoflow sim`) or another MCAP writer")
    f.seek(0)
    return f


def read_messages(path: str | Path, topics: list[str] | None = None) -> Iterator[RecordedMessage]:
    """Messages in log-time order (through the index when the file has a summary).

    A recording split by the record sink (``max_bytes`` / ``split_every_s``) reads as one:
    name it by its path without the part number (``run.mcap`` for ``run-000.mcap`` ...).
    """
    if not Path(path).exists() and Path(path).suffix == ".mcap":  # a split recording (or a not-found error)
        for part in recording_parts(path):
            yield from read_messages(part, topics)
        return
    with _open_mcap(path) as f:
        try:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
                yield RecordedMessage(channel.topic, channel.metadata.get("tactoflow_type"),
                                      schema.name if schema else "", message.data, message.log_time, message.publish_time)
        except (McapError, struct.error, ValueError, EOFError) as e:
            raise RecordingError(f"recording {path} is damaged ({type(e).__name__}: {e}); "
                                 f"run `tactoflow recover {path} FIXED.mcap` and replay that") from None


def topic_types(path: str | Path) -> dict[str, str]:
    """topic -> tactoflow message type name, for the tactoflow channels of a recording."""
    info = inspect_file(path)
    return {t["topic"]: t["tactoflow_type"] for t in info["topics"] if t.get("tactoflow_type")}


# ----------------------------------------------------------------------------- inspect


def _salvage_records(f: io.BufferedReader, info: dict) -> Iterator[Any]:
    """Every readable record of an MCAP stream, chunks unpacked and CRC-checked.

    A damaged chunk is skipped and counted (``info["chunks_damaged"]``); the first record
    that cannot be parsed ends the stream. Problems are appended to ``info["problems"]``.
    """
    f.seek(0)
    records = StreamReader(f, emit_chunks=True, validate_crcs=True).records
    info["chunks_readable"] = info["chunks_damaged"] = 0
    while True:
        try:
            rec = next(records)
        except StopIteration:
            return
        except Exception as e:  # noqa: BLE001 - any parse failure ends the readable part; reported, not raised
            why = f"{type(e).__name__}: {e}" if str(e) else "the file ends inside a record (cut short)"
            info["problems"].append(f"unreadable from byte {f.tell()}: {why}")
            return
        if isinstance(rec, Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except Exception as e:  # noqa: BLE001 - a damaged chunk is skipped and counted
                info["chunks_damaged"] += 1
                info["problems"].append(f"chunk at log time {rec.message_start_time} is damaged "
                                        f"({type(e).__name__}: {e}); skipped")
                continue
            info["chunks_readable"] += 1
            yield from inner
        else:
            yield rec


def _scan_records(f: io.BufferedReader, info: dict) -> tuple[dict, dict, dict]:
    """Walk every record, chunk by chunk; stop at the first unreadable one and say where."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    stats: dict[int, dict] = {}

    def take(rec: Any) -> None:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            s = stats.setdefault(rec.channel_id, {"count": 0, "start": rec.log_time, "end": rec.log_time})
            s["count"] += 1
            s["start"] = min(s["start"], rec.log_time)
            s["end"] = max(s["end"], rec.log_time)

    for rec in _salvage_records(f, info):
        if isinstance(rec, Footer):
            info["complete"] = True
        else:
            take(rec)
    return schemas, channels, stats


def inspect_file(path: str | Path) -> dict:
    """Summarise any MCAP file: topics, schemas, counts, time range, and what is damaged.

    Uses the summary section when it is intact, otherwise scans every chunk. Never raises
    for damaged content: problems are listed under ``problems``.
    """
    path = Path(path)
    info: dict = {"path": str(path), "size_bytes": 0, "summary": False, "complete": False,
                  "problems": [], "notes": [], "topics": [], "message_count": 0, "start_ns": None, "end_ns": None,
                  "metadata": {}, "attachments": 0, "mcap": True}
    with _open(path) as f:
        info["size_bytes"] = os.fstat(f.fileno()).st_size
        head = f.read(len(MAGIC))
        if head != MAGIC:
            info["problems"].append(f"bad magic {head!r}: not an MCAP file")
            info["mcap"] = False
            return info
        summary = None
        f.seek(-min(len(MAGIC), info["size_bytes"]), os.SEEK_END)
        if f.read(len(MAGIC)) == MAGIC:  # no closing magic: cut short, no summary to read (the scan says so)
            try:
                f.seek(0)
                summary = make_reader(f).get_summary()
            except Exception as e:  # noqa: BLE001 - a damaged summary falls back to a scan
                info["problems"].append(f"summary unreadable ({type(e).__name__}: {e}); scanned the records instead")
        has_all_channels = summary is not None and summary.statistics is not None and all(
            cid in summary.channels for cid in summary.statistics.channel_message_counts)
        if has_all_channels:
            info["summary"] = True
            info["complete"] = True
            schemas, channels = summary.schemas, summary.channels
            st: Statistics = summary.statistics
            counts = st.channel_message_counts
            for cid, ch in sorted(channels.items()):
                sc = schemas.get(ch.schema_id)
                info["topics"].append({"topic": ch.topic, "count": int(counts.get(cid, 0)),
                                       "schema": sc.name if sc else "", "schema_encoding": sc.encoding if sc else "",
                                       "message_encoding": ch.message_encoding,
                                       "tactoflow_type": ch.metadata.get("tactoflow_type")})
            info["message_count"] = int(st.message_count)
            if st.message_count:
                info["start_ns"], info["end_ns"] = int(st.message_start_time), int(st.message_end_time)
            info["attachments"] = int(st.attachment_count)
            info["metadata_records"] = int(st.metadata_count)
            info["chunks"] = int(st.chunk_count)
            # the summary may be fine while a chunk is not: verify chunk CRCs, and count what is readable
            _verify_chunks(f, info)
            if info.get("chunks_damaged"):
                info["indexed_message_count"] = info["message_count"]
                scan_info: dict = {"problems": []}
                _, _, stats = _scan_records(f, scan_info)
                by_topic = {ch.topic: stats.get(cid, {"count": 0})["count"] for cid, ch in channels.items()}
                for t in info["topics"]:
                    t["count"] = by_topic.get(t["topic"], 0)
                info["message_count"] = sum(s["count"] for s in stats.values())
            return info
        if summary is None:
            info["notes"].append("no summary section; counted by scanning every record")
        elif summary.statistics is None:
            info["notes"].append("summary has no statistics record; counted by scanning")
        else:
            info["notes"].append("summary lists no channels; channels found by scanning")
        info["summary"] = summary is not None
        schemas, channels, stats = _scan_records(f, info)
        if not info["complete"]:
            info["problems"].append("no footer: the writer did not finish (killed or still writing); "
                                    f"`tactoflow recover {path} OUT.mcap` salvages the complete chunks")
        for cid, ch in sorted(channels.items()):
            sc = schemas.get(ch.schema_id)
            s = stats.get(cid, {"count": 0})
            info["topics"].append({"topic": ch.topic, "count": s["count"], "schema": sc.name if sc else "",
                                   "schema_encoding": sc.encoding if sc else "", "message_encoding": ch.message_encoding,
                                   "tactoflow_type": ch.metadata.get("tactoflow_type")})
        info["message_count"] = sum(s["count"] for s in stats.values())
        if stats:
            info["start_ns"] = min(s["start"] for s in stats.values())
            info["end_ns"] = max(s["end"] for s in stats.values())
        return info


def _verify_chunks(f: io.BufferedReader, info: dict) -> None:
    f.seek(0)
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
    except Exception:  # noqa: BLE001 - already reported
        return
    bad = 0
    for ci in summary.chunk_indexes if summary else []:
        f.seek(ci.chunk_start_offset)
        try:
            sr = StreamReader(f, skip_magic=True, emit_chunks=True, validate_crcs=True)
            rec = next(sr.records)
            if isinstance(rec, Chunk):
                breakup_chunk(rec, validate_crc=True)
        except Exception as e:  # noqa: BLE001 - counted and reported
            bad += 1
            info["problems"].append(f"chunk at byte {ci.chunk_start_offset} is damaged ({type(e).__name__}); "
                                    "its messages are unreadable")
    info["chunks_damaged"] = bad


# ----------------------------------------------------------------------------- recover


def recover(src: str | Path, dst: str | Path) -> dict:
    """Copy every readable schema, channel and message of ``src`` into a new, finished ``dst``."""
    if Path(src).resolve() == Path(dst).resolve():
        raise RecordingError("recover writes a new file: give an output path different from the input")
    info: dict = {"problems": []}
    with _open_mcap(src) as f:
        with open(dst, "wb") as out:
            w = Writer(out, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
            header_done = False
            schema_map: dict[int, int] = {}
            channel_map: dict[int, int] = {}
            n_msgs = 0

            def handle(rec: Any) -> None:
                nonlocal n_msgs
                if isinstance(rec, Schema) and rec.id not in schema_map:
                    schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel) and rec.id not in channel_map:
                    channel_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                             schema_map.get(rec.schema_id, 0), dict(rec.metadata))
                elif isinstance(rec, Message):
                    if rec.channel_id not in channel_map:
                        info["problems"].append(f"message on unknown channel {rec.channel_id} dropped")
                        return
                    w.add_message(channel_map[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    n_msgs += 1

            # channel definitions from an intact summary rescue messages whose chunk lost them
            known: list[Any] = []
            try:
                f.seek(0)
                summ = make_reader(f).get_summary()
                if summ is not None:
                    known = list(summ.schemas.values()) + list(summ.channels.values())
            except Exception:  # noqa: BLE001 - no usable summary: rely on the records alone
                known = []
            for rec in _salvage_records(f, info):
                if isinstance(rec, Header):
                    w.start(profile=rec.profile, library=rec.library or LIBRARY)
                    header_done = True
                    for k in known:
                        handle(k)
                    continue
                if not header_done:
                    w.start(profile=PROFILE, library=LIBRARY)
                    header_done = True
                    for k in known:
                        handle(k)
                handle(rec)
            if not header_done:
                w.start(profile=PROFILE, library=LIBRARY)
            w.finish()
    info.update({"messages": n_msgs, "chunks_recovered": info["chunks_readable"], "output": str(dst)})
    return info


def summary_json(info: dict) -> str:
    return json.dumps(info, indent=2, sort_keys=False, default=str)


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Every metadata record of a recording, by name."""
    with _open_mcap(path) as f:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
        except (McapError, struct.error, ValueError, EOFError) as e:
            raise RecordingError(f"recording {path}: metadata unreadable ({e}); run `tactoflow recover`") from None


def read_attachment(path: str | Path, name: str) -> bytes:
    """The data of the attachment called ``name``."""
    with _open_mcap(path) as f:
        try:
            for a in make_reader(f).iter_attachments():
                if a.name == name:
                    return bytes(a.data)
        except (McapError, struct.error, ValueError, EOFError) as e:
            raise RecordingError(f"recording {path}: attachments unreadable ({e}); run `tactoflow recover`") from None
    raise RecordingError(f"recording {path} has no attachment '{name}'; was it written by `tactoflow sim`?")
