"""Property-based fuzz of the wire parser (hypothesis): never crashes, never emits a frame that
fails its CRC, and recovers every valid frame interleaved in garbage, for any chunking.

Derandomised (a fixed example sequence) so CI is reproducible; raise max_examples in
SETTINGS locally to search longer.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tactoflow_sensor_esp32 import protocol as P

SETTINGS = settings(max_examples=250, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def data_frames(draw) -> P.Frame:
    rows = draw(st.integers(1, 16))
    cols = draw(st.integers(1, 16))
    vals = draw(st.lists(st.integers(0, 4095), min_size=rows * cols, max_size=rows * cols))
    return P.Frame(P.PacketType.DATA, draw(st.integers(0, 254)), draw(st.integers(0, 2**32 - 1)),
                   draw(st.integers(0, 2**32 - 1)), rows, cols, draw(st.integers(0, 255)),
                   np.array(vals, "<u2").tobytes())


garbage = st.binary(min_size=0, max_size=700)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    return [data[a:b] for a, b in zip([0, *points], [*points, len(data)])]


def _is_valid(f: P.Frame) -> bool:
    packet = P.build_packet(f)
    return P.parse_packet(packet) == f and P.crc16(packet[:-2]) == int.from_bytes(packet[-2:], "little")


@SETTINGS
@given(st.binary(max_size=4000), st.lists(st.integers(0, 10_000), max_size=20))
def test_fuzz_random_bytes_never_crash_and_emit_only_valid_frames(data, cuts):
    dec = P.FrameDecoder()
    out = [f for c in _chunks(data, cuts) for f in dec.feed(c)]
    assert all(_is_valid(f) for f in out)
    s = dec.stats
    assert s.decoded == len(out)
    assert s.bytes_dropped <= len(data)


@SETTINGS
@given(st.lists(st.tuples(garbage, data_frames()), min_size=1, max_size=12), garbage,
       st.lists(st.integers(0, 100_000), max_size=30))
def test_fuzz_recovers_every_frame_between_delimited_garbage(items, tail, cuts):
    # A line glitch ends at the next frame's delimiter at the latest; the sender's 0x00 after
    # each frame is what the receiver resynchronises on.
    items = _numbered(items)
    stream = b"".join(g + b"\x00" + P.encode_frame(f) for g, f in items) + tail
    dec = P.FrameDecoder()
    out = [f for c in _chunks(stream, cuts) for f in dec.feed(c)]
    sent = [f for _, f in items]
    # garbage can never forge a frame in these sizes (magic + version + length + CRC-16); each sent one comes out, in order
    assert [f for f in out if f in sent] == sent
    assert all(_is_valid(f) for f in out)


def _numbered(items):
    """Give each frame its own sequence number so equal payloads stay distinguishable."""
    return [(g, dataclasses.replace(f, sequence=i)) for i, (g, f) in enumerate(items)]


@SETTINGS
@given(st.lists(st.tuples(garbage, data_frames()), min_size=1, max_size=10), st.lists(st.integers(0, 100_000), max_size=30))
def test_fuzz_undelimited_garbage_costs_at_most_the_next_frame(items, cuts):
    items = _numbered(items)
    stream = b"".join(g + P.encode_frame(f) for g, f in items)  # glitches with no 0x00 of their own
    dec = P.FrameDecoder()
    out = [f for c in _chunks(stream, cuts) for f in dec.feed(c)]
    sent = [f for _, f in items]
    for i, (g, f) in enumerate(items):
        if not g or g.endswith(b"\x00"):  # the receiver was in sync when this frame started
            assert f in out, f"frame {i} after {len(g)} B of garbage ending in 0x00 was lost"
    assert all(_is_valid(f) for f in out)
    got = [f for f in out if f in sent]
    assert got == sorted(got, key=lambda f: f.sequence)  # order kept, nothing duplicated


@SETTINGS
@given(data_frames(), st.integers(0, 10_000), st.integers(0, 7))
def test_fuzz_single_bit_flip_is_never_accepted(frame, pos, bit):
    wire = bytearray(P.encode_frame(frame))
    i = pos % (len(wire) - 1)  # any byte but the delimiter
    wire[i] ^= 1 << bit
    dec = P.FrameDecoder()
    out = dec.feed(bytes(wire) + P.encode_frame(frame))
    assert out[-1:] == [frame]  # the next good frame always comes through
    assert frame not in out[:-1] and len(out) == 1  # CRC-16 catches every single-bit error
