"""The tactoflow wire protocol (firmware/PROTOCOL.md), byte-for-byte the C in firmware/core/tf_proto.c.

A packet is an 18-byte little-endian header, a payload and a CRC-16/CCITT-FALSE; on the
wire it is COBS-encoded and ended by one 0x00. :class:`FrameDecoder` turns any chunking
of a byte stream into :class:`Frame` objects and counts everything it throws away.
"""

from __future__ import annotations

import binascii
import enum
import struct
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"TF"
VERSION = 1
HEADER = struct.Struct("<2sBBBBBBIIH")  # magic ver type patch rows cols flags seq ts len
HEADER_LEN = HEADER.size  # 18
CRC_LEN = 2
MAX_ROWS = MAX_COLS = 16
MAX_PAYLOAD = 512
MAX_PACKET = HEADER_LEN + MAX_PAYLOAD + CRC_LEN
MAX_COBS = MAX_PACKET + MAX_PACKET // 254 + 1  # longest COBS body, delimiter excluded
BROADCAST = 0xFF
ADC_MAX = 4095


class PacketType(enum.IntEnum):
    DATA = 0x01
    STATUS = 0x02
    IDENT = 0x03
    ACK = 0x04
    START = 0x10
    STOP = 0x11
    SET_RATE = 0x12
    IDENTIFY = 0x13


class Flags(enum.IntFlag):
    SATURATED = 0x01  # a channel at full scale in this frame
    DEAD = 0x02  # a channel currently flagged dead (open circuit)
    SYNC = 0x04  # frame start latched by the shared sync line
    OVERRUN = 0x08  # frames were dropped on the device before this one
    FIRST = 0x10  # first frame since boot or START


class StatusCode(enum.IntEnum):
    SATURATION = 1
    DEAD_CHANNEL = 2
    OVERRUN = 3


class AckResult(enum.IntEnum):
    OK = 0
    BAD_ARG = 1
    UNKNOWN = 2
    BAD_LENGTH = 3


class ProtocolError(ValueError):
    """A packet that is not valid protocol; `reason` is one of cobs/short/magic/version/length/crc."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def crc16(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, unreflected); b"123456789" -> 0x29B1."""
    return binascii.crc_hqx(data, crc)


def crc16_reference(data: bytes, crc: int = 0xFFFF) -> int:
    """Bitwise twin of :func:`crc16`, the same loop as tf_crc16_update in C."""
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode `data` (no 0x00 in the result, no delimiter appended); mirrors tf_cobs_encode."""
    out = bytearray()
    n = len(data)
    start = 0
    while True:
        zero = data.find(b"\x00", start, start + 254)
        if zero < 0:
            chunk = data[start : start + 254]
            if len(chunk) == 254:
                out.append(0xFF)
                out += chunk
                start += 254
                continue
            out.append(len(chunk) + 1)
            out += chunk
            return bytes(out)
        out.append(zero - start + 1)
        out += data[start:zero]
        start = zero + 1
        if start > n:
            return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises ProtocolError("cobs") on a malformed body."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise ProtocolError("cobs", f"COBS code {code} at offset {i} runs past the end ({n} bytes)")
        block = data[i + 1 : end]
        if 0 in block:
            raise ProtocolError("cobs", f"0x00 inside a COBS block at offset {i}")
        out += block
        if code != 0xFF and end < n:
            out.append(0)
        i = end
    return bytes(out)


def cobs_decode_reference(data: bytes) -> bytes:
    """Byte-at-a-time twin of :func:`cobs_decode`, the same loop as tf_cobs_decode in C."""
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        i += 1
        if code == 0 or i + code - 1 > len(data):
            raise ProtocolError("cobs", "bad COBS code")
        for _ in range(code - 1):
            if data[i] == 0:
                raise ProtocolError("cobs", "0x00 inside a COBS block")
            out.append(data[i])
            i += 1
        if code != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


@dataclass(frozen=True)
class Frame:
    """One decoded packet. `payload` is raw; `values()`, `status()`, `ident()`, `ack()` parse it."""

    type: int
    patch_id: int
    sequence: int
    timestamp_us: int  # device micros() at frame start, wraps at 2**32
    rows: int
    cols: int
    flags: int
    payload: bytes

    def values(self) -> np.ndarray:
        """Raw 12-bit ADC counts, uint16 [H, W], row-major (row = driven electrode)."""
        if self.type != PacketType.DATA:
            raise ValueError(f"frame type {self.type:#x} is not DATA")
        if len(self.payload) != 2 * self.rows * self.cols:
            raise ValueError(f"DATA payload {len(self.payload)} B does not hold {self.rows}x{self.cols} uint16")
        return np.frombuffer(self.payload, dtype="<u2").reshape(self.rows, self.cols)

    def status(self) -> StatusInfo:
        if self.type != PacketType.STATUS or len(self.payload) < 4:
            raise ValueError(f"frame type {self.type:#x} is not a STATUS packet")
        code, _, count = struct.unpack_from("<BBH", self.payload)
        bits = np.unpackbits(np.frombuffer(self.payload[4:], np.uint8), bitorder="little")
        n = self.rows * self.cols
        mask = bits[:n].astype(bool).reshape(self.rows, self.cols)  # [H, W]
        return StatusInfo(code=code, count=count, mask=mask)

    def ident(self) -> IdentInfo:
        if self.type != PacketType.IDENT or len(self.payload) < 12:
            raise ValueError(f"frame type {self.type:#x} is not an IDENT packet")
        major, minor, i2c, sync, rate, rs, cs, bits, running = struct.unpack_from("<BBBBHHHBB", self.payload)
        name = self.payload[12:].split(b"\x00", 1)[0].decode("ascii", "replace")
        return IdentInfo(major, minor, i2c, sync, rate, rs, cs, bits, bool(running), name)

    def ack(self) -> AckInfo:
        if self.type != PacketType.ACK or len(self.payload) != 6:
            raise ValueError(f"frame type {self.type:#x} is not an ACK packet")
        cmd, result, seq = struct.unpack("<BBI", self.payload)
        return AckInfo(command=cmd, result=result, command_sequence=seq)


@dataclass(frozen=True)
class StatusInfo:
    code: int  # StatusCode
    count: int  # channels in `mask`, or frames dropped for OVERRUN
    mask: np.ndarray  # bool [H, W]


@dataclass(frozen=True)
class IdentInfo:
    fw_major: int
    fw_minor: int
    i2c_address: int
    sync_mode: int  # 0 none, 1 master, 2 slave
    rate_hz: int
    row_settle_us: int
    col_settle_us: int
    adc_bits: int
    running: bool
    name: str


@dataclass(frozen=True)
class AckInfo:
    command: int
    result: int  # AckResult
    command_sequence: int


def build_packet(frame: Frame) -> bytes:
    """Header | payload | CRC, before COBS (tf_packet_build)."""
    if len(frame.payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(frame.payload)} B exceeds {MAX_PAYLOAD} B")
    head = HEADER.pack(MAGIC, VERSION, frame.type, frame.patch_id, frame.rows, frame.cols, frame.flags,
                       frame.sequence & 0xFFFFFFFF, frame.timestamp_us & 0xFFFFFFFF, len(frame.payload))
    body = head + frame.payload
    return body + struct.pack("<H", crc16(body))


def encode_frame(frame: Frame) -> bytes:
    """The wire bytes of one packet: COBS body plus the 0x00 delimiter (tf_wire_encode)."""
    return cobs_encode(build_packet(frame)) + b"\x00"


def parse_packet(packet: bytes) -> Frame:
    """Check and unpack a raw (COBS-decoded) packet; raises ProtocolError with the reason."""
    if len(packet) < HEADER_LEN + CRC_LEN:
        raise ProtocolError("short", f"packet of {len(packet)} B is shorter than header + CRC")
    magic, ver, typ, patch, rows, cols, flags, seq, ts, plen = HEADER.unpack_from(packet)
    if magic != MAGIC:
        raise ProtocolError("magic", f"magic {magic!r} is not {MAGIC!r}")
    if ver != VERSION:
        raise ProtocolError("version", f"protocol version {ver}; this host speaks {VERSION}")
    if plen > MAX_PAYLOAD or plen + HEADER_LEN + CRC_LEN != len(packet):
        raise ProtocolError("length", f"payload_len {plen} disagrees with a {len(packet)} B packet")
    end = HEADER_LEN + plen
    if crc16(packet[:end]) != packet[end] | (packet[end + 1] << 8):
        raise ProtocolError("crc", "CRC mismatch")
    return Frame(typ, patch, seq, ts, rows, cols, flags, bytes(packet[HEADER_LEN:end]))


def decode_wire(wire: bytes) -> Frame:
    """One COBS body (with or without its trailing 0x00) -> Frame."""
    if wire.endswith(b"\x00"):
        wire = wire[:-1]
    return parse_packet(cobs_decode(wire))


def encode_data(values: np.ndarray, *, patch_id: int, sequence: int, timestamp_us: int, flags: int = 0) -> bytes:
    """Wire bytes of a DATA frame from uint16 counts [H, W] (what the firmware sends)."""
    values = np.asarray(values)
    if values.ndim != 2 or values.shape[0] > MAX_ROWS or values.shape[1] > MAX_COLS:
        raise ValueError(f"values of shape {values.shape}: expected [H, W] with H, W <= 16")
    h, w = values.shape
    return encode_frame(Frame(PacketType.DATA, patch_id, sequence, timestamp_us, h, w, flags,
                              values.astype("<u2").tobytes()))


def encode_command(command: PacketType, *, patch_id: int = BROADCAST, sequence: int = 0,
                   rate_hz: int | None = None) -> bytes:
    """Wire bytes of a host -> device command (START, STOP, SET_RATE with `rate_hz`, IDENTIFY)."""
    command = PacketType(command)
    if command < PacketType.START:
        raise ValueError(f"{command.name} is a device -> host packet, not a command")
    if (command == PacketType.SET_RATE) != (rate_hz is not None):
        raise ValueError("rate_hz is required for SET_RATE and only for it")
    payload = struct.pack("<H", rate_hz) if rate_hz is not None else b""
    return encode_frame(Frame(command, patch_id, sequence, 0, 0, 0, 0, payload))


@dataclass
class DecoderStats:
    """What the decoder saw and what it dropped; every discarded byte is in one of these."""

    decoded: int = 0  # valid packets returned
    crc_failures: int = 0  # well-formed packets whose CRC did not match
    resyncs: int = 0  # times bytes were thrown away up to the next 0x00 (any bad chunk)
    cobs_errors: int = 0
    bad_version: int = 0
    bad_length: int = 0  # length field wrong, packet too short, or chunk longer than any frame
    bad_magic: int = 0
    bytes_dropped: int = 0
    sequence_gaps: int = 0  # DATA frames whose sequence was not previous + 1
    frames_lost: int = 0  # sum of the missing sequence numbers over those gaps
    device_resets: int = 0  # sequence went backwards (device rebooted or was restarted)
    unknown_patch: int = 0  # valid frames from a patch id the decoder was not told to accept

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


@dataclass
class FrameDecoder:
    """Streaming decoder: `feed(bytes) -> list[Frame]` for any chunking of the byte stream.

    After garbage it resynchronises on the next 0x00. `patch_ids`, when given, restricts
    which patches are returned (others are counted in `stats.unknown_patch`). Sequence
    continuity is tracked per patch on DATA frames.
    """

    patch_ids: frozenset[int] | None = None
    stats: DecoderStats = field(default_factory=DecoderStats)
    _buf: bytearray = field(default_factory=bytearray, repr=False)
    _discarding: bool = field(default=False, repr=False)
    _last_seq: dict[int, int] = field(default_factory=dict, repr=False)

    def reset_sequence(self) -> None:
        """Forget the last sequence per patch (after a reconnect, so no false gap is counted)."""
        self._last_seq.clear()

    def pending(self) -> bool:
        """Whether bytes already fed hold a complete packet (a 0x00) that feed() has not decoded yet."""
        return 0 in self._buf

    def feed(self, data: bytes, max_data: int | None = None) -> list[Frame]:
        """Decode every complete packet in the bytes fed so far. ``max_data``: stop after that many DATA
        frames and keep the rest buffered, undecoded and uncounted, for the next call (``feed(b"")``)."""
        frames: list[Frame] = []
        buf = self._buf
        buf += data
        start = 0
        n_data = 0
        while max_data is None or n_data < max_data:
            end = buf.find(0, start)
            if end < 0:
                break
            chunk = bytes(buf[start:end])
            start = end + 1
            if self._discarding:
                self._discarding = False
                self.stats.bytes_dropped += len(chunk) + 1
                continue
            if chunk:
                frame = self._decode_chunk(chunk)
                if frame is not None:
                    frames.append(frame)
                    n_data += frame.type == PacketType.DATA
        del buf[:start]
        if len(buf) > MAX_COBS and 0 not in buf:
            # No delimiter within the longest possible frame: drop it, skip to the next 0x00.
            self.stats.bytes_dropped += len(buf)
            self.stats.bad_length += 1
            self.stats.resyncs += 1
            self._discarding = True
            buf.clear()
        return frames

    def _decode_chunk(self, chunk: bytes) -> Frame | None:
        st = self.stats
        try:
            if len(chunk) > MAX_COBS:
                raise ProtocolError("length", "chunk longer than any frame")
            frame = parse_packet(cobs_decode(chunk))
        except ProtocolError as e:
            st.resyncs += 1
            st.bytes_dropped += len(chunk) + 1
            if e.reason == "crc":
                st.crc_failures += 1
            elif e.reason == "cobs":
                st.cobs_errors += 1
            elif e.reason == "version":
                st.bad_version += 1
            elif e.reason == "magic":
                st.bad_magic += 1
            else:
                st.bad_length += 1
            return None
        if self.patch_ids is not None and frame.patch_id not in self.patch_ids:
            st.unknown_patch += 1
            return None
        st.decoded += 1
        if frame.type == PacketType.DATA:
            last = self._last_seq.get(frame.patch_id)
            if last is not None:
                delta = (frame.sequence - last) & 0xFFFFFFFF
                if delta == 0 or delta >= 0x80000000 or frame.flags & Flags.FIRST and delta != 1:
                    st.device_resets += 1
                elif delta != 1:
                    st.sequence_gaps += 1
                    st.frames_lost += delta - 1
            self._last_seq[frame.patch_id] = frame.sequence
        return frame
