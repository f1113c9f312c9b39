"""The emulator on stdout: divider model, field files, real-rate timestamps, CLI errors."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tactoflow_sensor_esp32 import protocol as P

REPO = Path(__file__).resolve().parent.parent
EMU = REPO / "firmware" / "build" / "tactoflow-emu"


@pytest.fixture(scope="module")
def emulator() -> Path:
    if shutil.which("gcc") is None or shutil.which("make") is None:
        pytest.skip("gcc/make not installed: cannot build firmware/build/tactoflow-emu")
    r = subprocess.run(["make", "-C", str(REPO / "firmware"), "emulator"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return EMU


def run(emu: Path, *args: str, stdin: bytes | None = None) -> tuple[list[P.Frame], P.FrameDecoder, str]:
    r = subprocess.run([str(emu), *args], input=stdin, capture_output=True, timeout=30)
    assert r.returncode == 0, r.stderr.decode()
    dec = P.FrameDecoder()
    return dec.feed(r.stdout), dec, r.stderr.decode()


def test_emulator_field_file_follows_divider_formula(emulator: Path, tmp_path: Path):
    r = np.array([[1e3 * (1 + i + 10 * j) for i in range(10)] for j in range(10)])  # ohms
    r2 = r * 2
    r2[3, 4] = np.inf  # open electrode
    r2[0, 0] = 0.0  # short
    f = tmp_path / "field.txt"
    f.write_text("# two frames, ohms, row-major\n" + "\n".join(" ".join(f"{x:g}" for x in row) for row in r)
                 + "\n\n" + "\n".join(" ".join("inf" if np.isinf(x) else f"{x:g}" for x in row) for row in r2) + "\n")
    frames, dec, _ = run(emulator, "--field", str(f), "--noise", "0", "--frames", "4", "--r-ref", "4700")
    data = [fr for fr in frames if fr.type == P.PacketType.DATA]
    assert len(data) == 4 and dec.stats.resyncs == 0
    expect = np.floor(4095 * 4700 / (4700 + r) + 0.5)
    np.testing.assert_array_equal(data[0].values(), expect)
    np.testing.assert_array_equal(data[2].values(), expect)  # the file loops
    v1 = data[1].values()
    assert v1[3, 4] == 0 and v1[0, 0] == 4095 and data[1].flags & P.Flags.SATURATED
    status = [fr.status() for fr in frames if fr.type == P.PacketType.STATUS]
    assert status and status[0].code == P.StatusCode.SATURATION and status[0].mask[0, 0]


def test_emulator_stdin_stream_field(emulator: Path):
    ohms = " ".join(["10000"] * 100) + "\n"
    frames, _, _ = run(emulator, "--field", "-", "--noise", "0", "--frames", "3", stdin=ohms.encode())
    data = [fr for fr in frames if fr.type == P.PacketType.DATA]
    assert len(data) == 3
    assert (data[-1].values() == 2048).all()  # R = R_ref: half scale


@pytest.mark.parametrize("rate", [200, 500], ids=["200Hz", "500Hz"])
def test_emulator_stamps_frames_at_the_requested_rate(emulator: Path, rate: int):
    frames, dec, _ = run(emulator, "--rate", str(rate), "--frames", str(rate // 4), "--patch-id", "5")
    data = [fr for fr in frames if fr.type == P.PacketType.DATA]
    assert [fr.sequence for fr in data] == list(range(rate // 4))
    assert {fr.patch_id for fr in data} == {5} and data[0].flags & P.Flags.FIRST
    dt = np.diff([fr.timestamp_us for fr in data])
    assert abs(np.median(dt) - 1e6 / rate) <= 0.05 * 1e6 / rate
    assert dec.stats.sequence_gaps == 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [(["--rate", "600"], "use 200..500 Hz"), (["--rate", "500", "--baud", "921600"], "baud"),
     (["--bogus"], "unknown option"), (["--field", "/nonexistent/f.txt"], "No such file")],
    ids=["rate", "bandwidth", "option", "field"],
)
def test_emulator_rejects_bad_arguments_with_one_line(emulator: Path, args: list[str], needle: str):
    r = subprocess.run([str(emulator), *args], capture_output=True, text=True, timeout=10)
    assert r.returncode == 2 and needle in r.stderr and r.stderr.count("\n") == 1


def test_emulator_rejects_partial_field_file(emulator: Path, tmp_path: Path):
    f = tmp_path / "short.txt"
    f.write_text(" ".join(["1000"] * 150))
    r = subprocess.run([str(emulator), "--field", str(f)], capture_output=True, text=True, timeout=10)
    assert r.returncode == 2 and "multiple of 100" in r.stderr
