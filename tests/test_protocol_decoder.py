"""FrameDecoder: streaming, resynchronisation, counters, and a seeded fuzz of the parser."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from tactoflow_sensor_esp32 import protocol as P

REPO = Path(__file__).resolve().parent.parent


def data_wire(seq: int, patch: int = 0, flags: int = 0, rng: np.random.Generator | None = None) -> bytes:
    rng = rng or np.random.default_rng(seq)
    v = rng.integers(0, 4096, size=(10, 10), dtype=np.uint16)
    return P.encode_data(v, patch_id=patch, sequence=seq, timestamp_us=seq * 2000, flags=flags)


def chunked(data: bytes, rng: random.Random) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        n = rng.choice([1, 2, 7, 64, 300, 5000])
        out.append(data[i : i + n])
        i += n
    return out


def feed_all(dec: P.FrameDecoder, chunks: list[bytes]) -> list[P.Frame]:
    return [f for c in chunks for f in dec.feed(c)]


@pytest.mark.parametrize("seed", [0, 1, 2], ids=["seed0", "seed1", "seed2"])
def test_decoder_any_chunking_gives_every_frame(seed: int):
    stream = b"".join(data_wire(s) for s in range(50))
    dec = P.FrameDecoder()
    frames = feed_all(dec, chunked(stream, random.Random(seed)))
    assert [f.sequence for f in frames] == list(range(50))
    assert dec.stats.decoded == 50
    assert (dec.stats.resyncs, dec.stats.crc_failures, dec.stats.sequence_gaps, dec.stats.bytes_dropped) == (0, 0, 0, 0)


def test_decoder_starting_mid_frame_resyncs_once():
    stream = b"".join(data_wire(s) for s in range(5))
    dec = P.FrameDecoder()
    frames = dec.feed(stream[37:])
    assert [f.sequence for f in frames] == [1, 2, 3, 4]
    assert dec.stats.resyncs == 1 and dec.stats.bytes_dropped == data_wire(0).__len__() - 37


def test_decoder_max_data_leaves_the_rest_undecoded_and_uncounted():
    """A source that stops after N frames (`sensor_esp32 frames: N`) decodes no frame past the Nth:
    a gap and a bad packet after it are not counted, and the next feed returns them."""
    pkt = bytearray(P.build_packet(P.decode_wire(data_wire(5))))
    pkt[40] ^= 0x01
    bad = P.cobs_encode(bytes(pkt)) + b"\x00"
    stream = b"".join(data_wire(s) for s in range(4)) + bad + data_wire(7) + data_wire(8)
    dec = P.FrameDecoder()
    first = dec.feed(stream, max_data=4)
    assert [f.sequence for f in first] == [0, 1, 2, 3] and dec.pending()
    assert (dec.stats.decoded, dec.stats.crc_failures, dec.stats.sequence_gaps, dec.stats.frames_lost) == (4, 0, 0, 0)
    rest = dec.feed(b"", max_data=1)
    assert [f.sequence for f in rest] == [7] and dec.pending()
    assert (dec.stats.crc_failures, dec.stats.sequence_gaps, dec.stats.frames_lost) == (1, 1, 3)
    assert [f.sequence for f in dec.feed(b"")] == [8] and not dec.pending()


def test_decoder_counts_crc_failure_and_the_gap_it_leaves():
    good = [data_wire(s) for s in range(6)]
    pkt = bytearray(P.build_packet(P.decode_wire(good[3])))
    pkt[40] ^= 0x01
    bad = P.cobs_encode(bytes(pkt)) + b"\x00"
    dec = P.FrameDecoder()
    frames = dec.feed(b"".join(good[:3]) + bad + b"".join(good[4:]))
    assert [f.sequence for f in frames] == [0, 1, 2, 4, 5]
    s = dec.stats
    assert (s.crc_failures, s.resyncs, s.sequence_gaps, s.frames_lost) == (1, 1, 1, 1)


def test_decoder_wrong_version_and_huge_length_are_counted_not_returned():
    vec = {p.stem: p for p in (REPO / "firmware" / "test_vectors").glob("*.hex")}

    def wire_of(name: str) -> bytes:
        return bytes.fromhex("".join(l for l in vec[name].read_text().splitlines() if not l.startswith("#")))

    dec = P.FrameDecoder()
    frames = dec.feed(wire_of("bad_version") + wire_of("bad_length_field") + wire_of("bad_truncated") + data_wire(0))
    assert [f.sequence for f in frames] == [0]
    assert (dec.stats.bad_version, dec.stats.bad_length, dec.stats.resyncs) == (1, 2, 3)


def test_decoder_drops_runaway_chunk_without_delimiter_and_recovers():
    dec = P.FrameDecoder()
    junk = bytes(random.Random(1).randrange(1, 256) for _ in range(5000))
    assert dec.feed(junk) == []
    assert len(dec._buf) <= P.MAX_COBS  # bounded memory
    frames = dec.feed(b"\x00" + data_wire(0) + data_wire(1))
    assert [f.sequence for f in frames] == [0, 1]
    assert dec.stats.bad_length >= 1 and dec.stats.resyncs >= 1


def test_decoder_sequence_wrap_is_not_a_gap_and_backwards_is_a_reset():
    dec = P.FrameDecoder()
    seqs = [2**32 - 2, 2**32 - 1, 0, 1, 5, 0]
    for s in seqs:
        dec.feed(data_wire(s))
    s = dec.stats
    assert (s.sequence_gaps, s.frames_lost, s.device_resets) == (1, 3, 1)


def test_decoder_tracks_sequences_per_patch_and_filters_unknown_patch():
    dec = P.FrameDecoder(patch_ids=frozenset({1, 2}))
    stream = b"".join(data_wire(s, patch=p) for s in range(10) for p in (1, 2, 9))
    frames = dec.feed(stream)
    assert len(frames) == 20 and {f.patch_id for f in frames} == {1, 2}
    assert dec.stats.unknown_patch == 10 and dec.stats.sequence_gaps == 0


@pytest.mark.parametrize("seed", range(4), ids=[f"seed{i}" for i in range(4)])
def test_fuzz_recovers_every_valid_frame_interleaved_in_garbage(seed: int):
    """Never crashes, never emits a frame that fails its CRC, recovers every valid frame."""
    rng = random.Random(seed)
    stream = bytearray()
    sent = []
    for s in range(200):
        r = rng.random()
        if r < 0.3:  # random garbage, terminated so the next frame is aligned
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 600))) + b"\x00"
        elif r < 0.4:  # a frame with a single bit flipped somewhere on the wire
            w = bytearray(data_wire(10_000 + s))
            i = rng.randrange(len(w) - 1)
            w[i] ^= 1 << rng.randrange(8)
            stream += w + b"\x00"
        w = data_wire(s)
        sent.append(w)
        stream += w
    dec = P.FrameDecoder()
    frames = feed_all(dec, chunked(bytes(stream), rng))
    got = [P.encode_frame(f) for f in frames if f.sequence < 10_000]
    assert got == sent
    for f in frames:  # everything returned re-validates
        assert P.decode_wire(P.encode_frame(f)) == f
    assert dec.stats.resyncs > 0


def test_fuzz_random_bytes_never_crash_and_never_emit():
    rng = random.Random(11)
    dec = P.FrameDecoder()
    for _ in range(300):
        frames = dec.feed(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400))))
        assert frames == []
    assert dec.stats.decoded == 0 and dec.stats.resyncs > 100


def test_every_single_bit_flip_of_a_frame_is_rejected():
    wire = data_wire(3)
    bad = 0
    for bit in range((len(wire) - 1) * 8):
        w = bytearray(wire)
        w[bit // 8] ^= 1 << (bit % 8)
        dec = P.FrameDecoder()
        frames = dec.feed(bytes(w) + b"\x00")
        assert all(f == P.decode_wire(wire) for f in frames) or not frames
        bad += not frames
    assert bad == (len(wire) - 1) * 8
