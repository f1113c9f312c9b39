"""The sensor_esp32 source in real pipelines: firmware emulator -> pty -> pyserial -> record (MCAP).

Real bytes end to end: the emulator runs the firmware's C core and writes frames to a
pseudo-terminal at the real rate; the stage reads it with the same SerialFrameReader as
a USB port. Checks sequence continuity in the recording, that the stage's counters match
what the recording shows, and that unplugging and replugging the device (killing and
restarting the emulator behind the same --link path) leaves the pipeline running.
"""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.pipeline import PipelineError, load_pipeline, parse_pipeline
from tactoflow.recording import inspect_file, read_messages
from tactoflow.runtime import NodeRuntime, run_pipeline

from .helpers import REPO_ROOT, cli, free_port

EMU = REPO_ROOT / "firmware" / "build" / "tactoflow-emu"
pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def emulator_bin() -> Path:
    if shutil.which("gcc") is None or shutil.which("make") is None:
        pytest.skip("gcc/make not installed: cannot build firmware/build/tactoflow-emu")
    r = subprocess.run(["make", "-C", str(REPO_ROOT / "firmware"), "emulator"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return EMU


def _pipeline(tmp_path: Path, patch_params: dict, name: str = "sens") -> str:
    return textwrap.dedent(f"""\
        name: {name}
        stages:
          - id: patch
            plugin: sensor_esp32
            params: {json.dumps(patch_params)}
            outputs: {{raw: raw}}
          - id: calib
            plugin: calibrate
            params: {{baseline_frames: 10}}
            inputs: {{raw: {{topic: raw, queue: 256, policy: block}}}}
            outputs: {{out: tactile}}
          - id: rec
            plugin: record
            params: {{path: {json.dumps(str(tmp_path / 'out.mcap'))}}}
            inputs: {{raw: {{topic: raw, queue: 4096, policy: block}}, tactile: {{topic: tactile, queue: 4096, policy: block}}}}
        """)


def _raw(path: Path) -> list[RawFrame]:
    return [RawFrame.decode(m.data) for m in read_messages(path, topics=["raw"])]


def test_sensor_emulated_pipeline_records_continuous_frames(emulator_bin, tmp_path):
    spec = parse_pipeline(_pipeline(tmp_path, {"emulate": True, "rate_hz": 500, "patch_id": 3, "frames": 600}))
    t0 = time.time_ns()
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=30)
    t1 = time.time_ns()
    assert final["stop_reason"] == "every source finished"
    patch = final["stages"]["patch"]
    assert patch["state"] != "failed" and patch["emitted"] == 600
    c = patch["counters"]
    assert c.get("crc_failures", 0) == 0 and c.get("sequence_gaps", 0) == 0 and c["connects"] == 1
    raw = _raw(tmp_path / "out.mcap")
    assert len(raw) == 600 and final["stages"]["rec"]["counters"]["recorded"] == 600 + 590
    seqs = [f.seq for f in raw]
    assert seqs == list(range(seqs[0], seqs[0] + 600))
    assert {f.patch_id for f in raw} == {3}
    dev = np.diff([f.device_time_us for f in raw])
    assert abs(np.median(dev) - 2000) <= 20  # 500 Hz on the device clock (the emulator's real micros())
    host = np.array([f.host_time_ns for f in raw])
    assert np.all(np.diff(host) >= 0) and t0 - 1e9 < host[0] and host[-1] < t1
    # host time follows the device clock (drift-corrected), not the arrival jitter
    assert np.median(np.diff(host)) == pytest.approx(2e6, rel=0.02)
    tactile = [TactileFrame.decode(m.data) for m in read_messages(tmp_path / "out.mcap", topics=["tactile"])]
    assert len(tactile) == 590 and all(t.values.shape == (10, 10) for t in tactile)


def test_sensor_counts_crc_failures_and_gaps_that_the_recording_shows(emulator_bin, tmp_path):
    params = {"emulate": True, "rate_hz": 400, "frames": 400,
              "emulator_args": ["--garbage-every", "9", "--corrupt-every", "11", "--seed", "5"]}
    spec = parse_pipeline(_pipeline(tmp_path, params))
    final = run_pipeline(spec, use_transport=False, install_signals=False, duration=30)
    c = final["stages"]["patch"]["counters"]
    seqs = [f.seq for f in _raw(tmp_path / "out.mcap")]
    missing = (seqs[-1] - seqs[0] + 1) - len(seqs)
    assert c["crc_failures"] >= 25
    assert c["resyncs"] >= c["crc_failures"] + 30  # each garbage burst and each bad frame
    assert c["frames_lost"] == missing  # every hole in the recording was counted, nothing else
    assert c["sequence_gaps"] == sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
    assert abs(c["crc_failures"] - missing) <= 1  # a corrupted frame is the only way to lose one


class _Emulator:
    def __init__(self, binary: Path, link: Path, *args: str):
        self.binary, self.link, self.args = binary, link, args
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen([str(self.binary), "--pty", "--link", str(self.link), *self.args],
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        assert self.proc.stdout.readline().decode().startswith("/dev/")

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        if self.link.is_symlink():
            self.link.unlink()


def _wait(cond, timeout: float = 15.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError("condition not met before the deadline")
        time.sleep(0.02)


def test_sensor_pipeline_survives_unplug_and_replug(emulator_bin, tmp_path, caplog):
    link = tmp_path / "ttyTACTO0"
    emu = _Emulator(emulator_bin, link, "--rate", "300", "--patch-id", "1")
    emu.start()
    spec = parse_pipeline(_pipeline(tmp_path, {"port": str(link), "patch_id": 1, "rate_hz": 300, "backoff_max_s": 0.2}))
    rt = NodeRuntime(spec, use_transport=False)
    caplog.set_level(logging.INFO)
    rt.start()
    try:
        patch, calib = rt.by_id["patch"], rt.by_id["calib"]
        _wait(lambda: patch.stats.emitted >= 150)
        emu.kill()  # unplug
        _wait(lambda: patch.stats.counters.get("disconnects", 0) == 1)
        before = calib.stats.processed
        time.sleep(0.6)  # device gone: the source keeps retrying, nothing fails
        assert patch.stats.counters.get("reconnect_attempts", 0) >= 1
        assert patch.stats.state == "running" and not rt.stop_event.is_set()
        assert calib.stats.processed == before
        emu.start()  # replug: a new pty behind the same path, the device counts from 0
        _wait(lambda: patch.stats.counters.get("connects", 0) == 2)
        _wait(lambda: calib.stats.processed >= before + 150)
    finally:
        final = rt.shutdown()
        emu.kill()
    s = final["stages"]["patch"]
    assert s["state"] == "stopped" and s["errors"] == 0
    assert s["counters"]["connects"] == 2 and s["counters"]["disconnects"] == 1
    assert s["counters"].get("sequence_gaps", 0) == 0
    text = caplog.text
    assert "lost" in text and "the pipeline stays up" in text and "reconnected" in text
    seqs = [f.seq for f in _raw(tmp_path / "out.mcap")]
    restart = [i for i, (a, b) in enumerate(zip(seqs, seqs[1:])) if b != a + 1]
    assert len(restart) == 1  # one break: the replugged device started again from 0
    first, second = seqs[: restart[0] + 1], seqs[restart[0] + 1:]
    assert first == list(range(first[0], first[0] + len(first)))
    assert second == list(range(second[0], second[0] + len(second))) and second[0] < 50
    host = [f.host_time_ns for f in _raw(tmp_path / "out.mcap")]
    assert all(b >= a for a, b in zip(host, host[1:]))  # host time stays monotonic across the replug


def test_sensor_shipped_emulated_pipeline_runs_and_differs_from_live_by_one_line(emulator_bin, tmp_path, repo_root):
    live = (repo_root / "pipelines" / "live.yaml").read_text().splitlines()
    emulated = (repo_root / "pipelines" / "emulated.yaml").read_text().splitlines()
    strip = lambda lines: [ln for ln in lines if not ln.startswith("#")]  # noqa: E731
    extra = [ln for ln in strip(emulated) if ln not in strip(live)]
    assert extra == ["      emulate: true"] and [ln for ln in strip(emulated) if ln != extra[0]] == strip(live)
    assert load_pipeline(repo_root / "pipelines" / "live.yaml").stage("patch").params.port == "/dev/ttyUSB0"
    port = free_port()
    proc = cli("run", str(repo_root / "pipelines" / "emulated.yaml"), "--duration", "3", "--listen",
               f"tcp/127.0.0.1:{port}", "--json", "--status-interval", "0", cwd=tmp_path, timeout=50)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)
    assert stats["stages"]["patch"]["emitted"] >= 400  # 200 Hz for 3 s
    info = inspect_file(tmp_path / "sensor.mcap")
    assert info["complete"] and {t["topic"] for t in info["topics"]} == {"raw", "tactile"}
    seqs = [f.seq for f in _raw(tmp_path / "sensor.mcap")]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_sensor_live_pipeline_without_device_names_the_fix(tmp_path, caplog):
    spec = parse_pipeline(_pipeline(tmp_path, {"port": str(tmp_path / "ttyUSB7")}))
    with pytest.raises(TactoflowError, match="not found; plug the patch in"):
        run_pipeline(spec, use_transport=False, install_signals=False, duration=5)
    # the one error is the whole story: stopping the stage that never opened its port raises nothing
    assert not [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]


@pytest.mark.parametrize("params,needle", [
    ({}, "no port; set port: /dev/ttyUSB0"),
    ({"port": "/dev/ttyUSB0", "vid": 4292, "pid": 60000}, "either port or vid/pid"),
    ({"vid": 4292}, "give both vid and pid"),
    ({"port": "/dev/ttyUSB0", "rate_hz": 1000}, "above its maximum 500"),
], ids=["no-port", "port-and-usb", "vid-only", "rate"])
def test_sensor_bad_parameters_fail_at_load_time(tmp_path, params, needle):
    with pytest.raises(PipelineError, match=needle):
        parse_pipeline(_pipeline(tmp_path, params), "s.yaml")


def test_sensor_emulate_without_firmware_names_the_fix(tmp_path):
    spec = parse_pipeline(_pipeline(tmp_path, {"emulate": True, "firmware_dir": str(tmp_path)}))
    with pytest.raises(TactoflowError, match="no emulator/tf_emu.c there; point it at the checkout's firmware/"):
        run_pipeline(spec, use_transport=False, install_signals=False, duration=5)
