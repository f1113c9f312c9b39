"""The Python codec against the checked-in vectors shared with the C tests (firmware/test_vectors)."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from tactoflow_sensor_esp32 import protocol as P

REPO = Path(__file__).resolve().parent.parent
VECTOR_DIR = REPO / "firmware" / "test_vectors"
VECTORS = sorted(VECTOR_DIR.glob("*.hex"))


def load_vector(path: Path) -> tuple[dict[str, str], bytes]:
    fields: dict[str, str] = {}
    wire = bytearray()
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            key, sep, val = line[1:].partition(":")
            if sep:
                fields[key.strip()] = val.strip()
        elif line.strip():
            wire += bytes.fromhex(line.strip())
    return fields, bytes(wire)


def frame_of(f: dict[str, str]) -> P.Frame:
    return P.Frame(int(f["type"]), int(f["patch_id"]), int(f["sequence"]), int(f["timestamp_us"]),
                   int(f["rows"]), int(f["cols"]), int(f["flags"]), bytes.fromhex(f["payload"]))


def test_vectors_present_and_cover_every_packet_type_and_defect():
    kinds = {load_vector(p)[0]["expect"] for p in VECTORS}
    types = {int(load_vector(p)[0]["type"]) for p in VECTORS if load_vector(p)[0]["expect"] == "ok"}
    assert len(VECTORS) >= 15
    assert kinds == {"ok", "crc", "version", "length", "cobs"}
    assert types == {int(t) for t in P.PacketType}


@pytest.mark.parametrize("path", VECTORS, ids=[p.stem for p in VECTORS])
def test_vector_roundtrip_matches_c_bytes(path: Path):
    fields, wire = load_vector(path)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]
    if fields["expect"] == "ok":
        frame = frame_of(fields)
        assert P.encode_frame(frame) == wire
        assert P.decode_wire(wire) == frame
    else:
        with pytest.raises(P.ProtocolError) as info:
            P.decode_wire(wire)
        assert info.value.reason == fields["expect"]


def test_vector_fields_parse_as_documented():
    get = {p.stem: P.decode_wire(load_vector(p)[1]) for p in VECTORS if load_vector(p)[0]["expect"] == "ok"}
    ramp = get["data_ramp"].values()
    assert ramp.shape == (10, 10) and ramp.dtype == np.dtype("<u2")
    np.testing.assert_array_equal(ramp.ravel(), np.arange(100) * 41)
    dead = get["status_dead_channel"].status()
    assert dead.code == P.StatusCode.DEAD_CHANNEL and dead.count == 2
    assert set(zip(*np.nonzero(dead.mask))) == {(0, 5), (9, 9)}
    ident = get["ident"].ident()
    assert (ident.i2c_address, ident.rate_hz, ident.name, ident.running) == (0x43, 500, "tactoflow-esp32", True)
    ack = get["ack_set_rate_bad_arg"].ack()
    assert (ack.command, ack.result, ack.command_sequence) == (P.PacketType.SET_RATE, P.AckResult.BAD_ARG, 9)


@pytest.mark.parametrize(
    ("name", "kwargs"),
    [("cmd_start_broadcast", dict(command=P.PacketType.START, sequence=1)),
     ("cmd_stop", dict(command=P.PacketType.STOP, patch_id=3, sequence=2)),
     ("cmd_set_rate_500", dict(command=P.PacketType.SET_RATE, patch_id=3, sequence=3, rate_hz=500)),
     ("cmd_identify", dict(command=P.PacketType.IDENTIFY, patch_id=3, sequence=4))],
    ids=["start", "stop", "set_rate", "identify"],
)
def test_command_encoder_matches_vectors(name: str, kwargs: dict):
    _, wire = load_vector(VECTOR_DIR / f"{name}.hex")
    assert P.encode_command(kwargs.pop("command"), **kwargs) == wire


def test_command_encoder_rejects_device_packet_and_missing_rate():
    with pytest.raises(ValueError):
        P.encode_command(P.PacketType.DATA)
    with pytest.raises(ValueError):
        P.encode_command(P.PacketType.SET_RATE)


def test_crc16_known_answer_and_reference_twin():
    assert P.crc16(b"123456789") == 0x29B1 == P.crc16_reference(b"123456789")
    rng = random.Random(3)
    for n in [0, 1, 2, 17, 255, 600]:
        data = bytes(rng.randrange(256) for _ in range(n))
        assert P.crc16(data) == P.crc16_reference(data)


def _payloads(rng: random.Random):
    for n in [0, 1, 253, 254, 255, 508, 509, 532, 700]:
        yield bytes(rng.randrange(1, 256) for _ in range(n))  # no zeros: block boundaries
        yield bytes(rng.randrange(3) for _ in range(n))  # mostly zeros
    for _ in range(200):
        yield bytes(rng.randrange(256) for _ in range(rng.randrange(600)))


def test_cobs_matches_reference_twin_on_random_inputs():
    rng = random.Random(7)
    for data in _payloads(rng):
        enc = P.cobs_encode(data)
        assert b"\x00" not in enc
        assert len(enc) <= len(data) + len(data) // 254 + 1
        assert P.cobs_decode(enc) == data == P.cobs_decode_reference(enc)


@pytest.mark.parametrize("body", [b"\x05\x11\x22", b"\x03\x11\x00", b"\x00"], ids=["overrun", "zero", "zero_code"])
def test_cobs_decode_rejects_malformed(body: bytes):
    with pytest.raises(P.ProtocolError):
        P.cobs_decode(body)
    with pytest.raises(P.ProtocolError):
        P.cobs_decode_reference(body)


def test_encode_data_roundtrip():
    v = np.arange(100, dtype=np.uint16).reshape(10, 10) * 40
    f = P.decode_wire(P.encode_data(v, patch_id=2, sequence=9, timestamp_us=2**32 - 1, flags=P.Flags.SYNC))
    np.testing.assert_array_equal(f.values(), v)
    assert (f.patch_id, f.sequence, f.timestamp_us, f.flags) == (2, 9, 2**32 - 1, P.Flags.SYNC)
