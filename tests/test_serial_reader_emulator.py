"""SerialFrameReader on a real pyserial port: firmware emulator -> pty -> reader."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import serial

from tactoflow.errors import TactoflowError
from tactoflow_sensor_esp32 import protocol as P
from tactoflow_sensor_esp32.serial_reader import SerialFrameReader, TimedFrame

REPO = Path(__file__).resolve().parent.parent
EMU = REPO / "firmware" / "build" / "tactoflow-emu"
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def emulator_bin() -> Path:
    if shutil.which("gcc") is None or shutil.which("make") is None:
        pytest.skip("gcc/make not installed: cannot build firmware/build/tactoflow-emu")
    r = subprocess.run(["make", "-C", str(REPO / "firmware"), "emulator"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return EMU


class Emulator:
    """One emulator process on a pty, reachable through a stable symlink."""

    def __init__(self, binary: Path, link: Path, *args: str):
        self.binary, self.link, self.args = binary, link, args
        self.proc: subprocess.Popen | None = None

    def start(self) -> str:
        self.proc = subprocess.Popen([str(self.binary), "--pty", "--link", str(self.link), *self.args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        line = self.proc.stdout.readline().decode().strip()
        assert line.startswith("/dev/"), self.proc.stderr.read().decode()
        return line

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if self.link.is_symlink():
            self.link.unlink()  # SIGKILL leaves it behind, as an unplugged USB device would not

    def stop(self) -> str:
        """SIGTERM; returns the emulator's summary line."""
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            _, err = self.proc.communicate(timeout=5)
            return err.decode()
        return ""


@pytest.fixture
def emu_factory(emulator_bin: Path, tmp_path: Path):
    made: list[Emulator] = []

    def make(*args: str) -> Emulator:
        e = Emulator(emulator_bin, tmp_path / "ttyTACTO0", *args)
        made.append(e)
        return e

    yield make
    for e in made:
        e.kill()


def collect(reader: SerialFrameReader, n: int, *, kind: int = P.PacketType.DATA, deadline_s: float = 15.0,
            until=None) -> list[TimedFrame]:
    out: list[TimedFrame] = []
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        out += [t for t in reader.poll() if kind is None or t.frame.type == kind]
        if until is not None and until(out):
            return out
        if until is None and len(out) >= n:
            return out
    raise AssertionError(f"only {len(out)} frames before the deadline; counters {reader.counters()}")


def test_reader_decodes_continuous_frames_from_emulator(emu_factory):
    emu = emu_factory("--rate", "500", "--patch-id", "2")
    emu.start()
    with SerialFrameReader(str(emu.link), baud=2_000_000, patch_id=2) as reader:
        assert reader.connected
        frames = collect(reader, 120)
        c = reader.counters()
    seqs = [t.frame.sequence for t in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(t.frame.values().shape == (10, 10) for t in frames)
    assert c["crc_failures"] == 0 and c["sequence_gaps"] == 0 and c["decoded"] >= 120
    assert c["resyncs"] <= 1  # at most the partial frame in flight when the port opened
    host = [t.host_s for t in frames]
    assert all(b >= a for a, b in zip(host, host[1:]))
    assert all(t.host_s <= t.host_rx_s + 1e-3 for t in frames)  # a scan happens before its bytes arrive


def test_reader_counts_injected_garbage_and_crc_failures(emu_factory):
    emu = emu_factory("--rate", "400", "--garbage-every", "7", "--corrupt-every", "10", "--seed", "3")
    emu.start()
    with SerialFrameReader(str(emu.link)) as reader:
        frames = collect(reader, 200)
        c = reader.counters()
    assert c["crc_failures"] >= 15
    assert c["resyncs"] >= c["crc_failures"] + 20  # every garbage burst and every bad frame
    # Each corrupted frame is one missing sequence number and nothing else is lost.
    assert c["frames_lost"] == c["sequence_gaps"]
    assert abs(c["frames_lost"] - c["crc_failures"]) <= 1
    for t in frames:  # nothing that came through fails its CRC
        assert P.decode_wire(P.encode_frame(t.frame)) == t.frame


def test_reader_max_data_decodes_and_counts_nothing_past_the_limit(emu_factory):
    """poll(max_data=N), as a source with `frames: N` stops: with a backlog of frames in the pty, the
    reader returns N, counts only the gaps among them, and keeps the rest for the next poll, which
    returns it without reading the port. Before, a whole read was decoded and its gaps counted, so
    the stage's frames_lost could exceed the holes in its recording (CI 2026-12-24)."""
    emu = emu_factory("--rate", "500", "--corrupt-every", "3", "--seed", "1")
    emu.start()
    with SerialFrameReader(str(emu.link)) as reader:
        time.sleep(0.4)  # a backlog: ~200 frames wait in the pty
        first = [t.frame for t in reader.poll(max_data=5)]
        data = [f for f in first if f.type == P.PacketType.DATA]
        assert len(data) == 5, first
        seqs = [f.sequence for f in data]
        c = reader.counters()
        assert c["frames_lost"] == sum(b - a - 1 for a, b in zip(seqs, seqs[1:]))
        assert reader.decoder.pending()
        read_before = c["bytes_read"]
        nxt = [t.frame for t in reader.poll(max_data=1) if t.frame.type == P.PacketType.DATA]
        assert len(nxt) == 1 and nxt[0].sequence > seqs[-1]
        assert reader.counters()["bytes_read"] == read_before  # from the buffer, not the port
        assert reader.counters()["frames_lost"] == c["frames_lost"] + nxt[0].sequence - seqs[-1] - 1


def test_reader_commands_identify_set_rate_stop_start(emu_factory):
    emu = emu_factory("--rate", "200", "--patch-id", "4", "--no-autostart")
    emu.start()
    with SerialFrameReader(str(emu.link), patch_id=4, send_start=False) as reader:
        reader.send_command(P.PacketType.IDENTIFY)
        ident = collect(reader, 1, kind=P.PacketType.IDENT)[0].frame.ident()
        assert (ident.i2c_address, ident.rate_hz, ident.running, ident.name) == (0x44, 200, False, "tactoflow-emu")
        bad = reader.send_command(P.PacketType.SET_RATE, rate_hz=600)
        good = reader.send_command(P.PacketType.SET_RATE, rate_hz=500)
        start = reader.send_command(P.PacketType.START)
        acks = collect(reader, 0, kind=P.PacketType.ACK,
                       until=lambda fs: {bad, good, start} <= {f.frame.ack().command_sequence for f in fs})
        by_seq = {a.frame.ack().command_sequence: a.frame.ack() for a in acks}
        assert by_seq[bad].result == P.AckResult.BAD_ARG and by_seq[good].result == P.AckResult.OK
        data = collect(reader, 100)
        dt = sorted(b.frame.timestamp_us - a.frame.timestamp_us for a, b in zip(data, data[1:]))
        assert abs(dt[len(dt) // 2] - 2000) <= 100  # now 500 Hz
        reader.send_command(P.PacketType.STOP)
        collect(reader, 0, kind=P.PacketType.ACK,
                until=lambda fs: any(f.frame.ack().command == P.PacketType.STOP for f in fs))
        time.sleep(0.1)
        reader.poll()
        assert [t for t in reader.poll() + reader.poll() if t.frame.type == P.PacketType.DATA] == []


def test_reader_survives_unplug_and_reconnects(emu_factory):
    emu = emu_factory("--rate", "300", "--patch-id", "1")
    emu.start()
    states: list[bool] = []
    reader = SerialFrameReader(str(emu.link), patch_id=1, backoff_initial_s=0.05, backoff_max_s=0.4,
                               on_state=lambda up, msg: states.append(up))
    with reader:
        collect(reader, 50)
        emu.kill()  # unplug
        end = time.monotonic() + 10
        while reader.connected and time.monotonic() < end:
            reader.poll()
        assert not reader.connected
        for _ in range(10):  # stays up while the port is gone, backing off
            assert reader.poll() == []
        assert reader.stats.reconnect_attempts >= 1
        emu.start()  # replug: a new pty behind the same link
        after = collect(reader, 50)
        c = reader.counters()
    assert reader.connected is False  # closed by the context manager
    assert states[:3] == [True, False, True]
    assert c["connects"] == 2 and c["disconnects"] == 1
    assert after[0].frame.sequence < 100  # the restarted device counts from 0 again
    assert c["sequence_gaps"] == 0


def test_reader_missing_port_names_the_fix(tmp_path: Path):
    with pytest.raises(TactoflowError, match="not found; plug the patch in"):
        SerialFrameReader(str(tmp_path / "ttyUSB9")).open()


def test_reader_unknown_vid_pid_names_the_fix():
    with pytest.raises(TactoflowError, match="no such device is plugged in"):
        SerialFrameReader(vid=0x1234, pid=0xFFFE).open()


def test_reader_permission_denied_names_dialout(monkeypatch, tmp_path: Path):
    # As root a chmod 000 port still opens, so the OS error is simulated here.
    def deny(*a, **k):
        raise serial.SerialException(13, f"could not open port {a[0]}: [Errno 13] Permission denied: '{a[0]}'")

    monkeypatch.setattr(serial, "Serial", deny)
    with pytest.raises(TactoflowError, match="permission denied; add your user to the dialout group"):
        SerialFrameReader("/dev/ttyUSB0").open()


@pytest.mark.parametrize("kwargs", [dict(), dict(port="/dev/x", vid=1, pid=2), dict(port="/dev/x", rate_hz=900)],
                         ids=["neither", "both", "rate"])
def test_reader_rejects_bad_configuration(kwargs):
    with pytest.raises(TactoflowError):
        SerialFrameReader(**kwargs)

