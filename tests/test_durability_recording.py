"""Durability of recordings: SIGKILL mid-recording at 4 patches x 500 Hz, recover, replay; a full disk.

The disk-full test mounts a real 256 KiB tmpfs (root only; skipped elsewhere) so the
recorder meets a genuine ENOSPC, not a mock.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from tactoflow.messages import RawFrame
from tactoflow.pipeline import parse_pipeline
from tactoflow.recording import inspect_file, read_messages
from tactoflow.runtime import run_pipeline
from tactoflow.transport import Transport

from .helpers import REPO_ROOT, cli, free_port, popen_cli, write

RATE, PATCHES = 500, 4


def _four_patches(name: str, recorders: dict[str, str], extra: str = "") -> str:
    stages = [f"  - {{id: patch{p}, plugin: sim_patch, params: {{rate_hz: {RATE}, patch_id: {p}, seed: {p}}}, "
              f"outputs: {{raw: raw{p}}}}}" for p in range(PATCHES)]
    ins = ", ".join(f"raw{p}: {{topic: raw{p}, queue: 8192, policy: block}}" for p in range(PATCHES))
    for rid, path in recorders.items():
        stages.append(f"  - {{id: {rid}, plugin: record, params: {{path: {path}}}, inputs: {{{ins}}}}}")
    return f"name: {name}\n{extra}stages:\n" + "\n".join(stages) + "\n"


def _seqs(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {f"raw{p}": [] for p in range(PATCHES)}
    for m in read_messages(path):
        out[m.topic].append(RawFrame.decode(m.data).seq)
    return out


def test_durability_sigkill_loses_at_most_the_last_chunk_and_recover_restores_the_rest(tmp_path):
    port = free_port()
    pipe = write(tmp_path / "four.yaml", _four_patches(f"kill{port}", {"rec": "four.mcap"},
                                                      f"zenoh: {{listen: tcp/127.0.0.1:{port}}}\n"))
    proc = popen_cli("run", str(pipe), "--status-interval", "0", cwd=tmp_path)
    client = Transport.client(f"kill{port}", [f"tcp/127.0.0.1:{port}"])
    last = None
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            replies = client.get("@stats/main", timeout=0.5)
            if replies:
                last = json.loads(replies[0][1])["stages"]["rec"]["counters"].get("recorded", 0)
                if last > 6000:  # about 3 s of 4 x 500 Hz
                    break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)  # right after the recorder said how much it had written
        proc.communicate(timeout=30)
    finally:
        client.close()
    assert last and last > 6000

    src = tmp_path / "four.mcap"
    before = inspect_file(src)
    assert not before["complete"] and any("no footer" in p for p in before["problems"])
    rec = cli("recover", str(src), str(tmp_path / "fixed.mcap"), cwd=tmp_path)
    assert rec.returncode == 0, rec.stderr
    after = inspect_file(tmp_path / "fixed.mcap")
    assert after["complete"] and after["summary"] and not after["problems"]
    seqs = _seqs(tmp_path / "fixed.mcap")
    recovered = sum(len(s) for s in seqs.values())
    # one chunk is 64 KiB of ~300-byte frames (~220), flushed at least every 0.2 s (400 frames at 2 kHz)
    bound = int(0.2 * RATE * PATCHES) + 50
    print(f"recorder had written {last} messages when killed; recovered {recovered} "
          f"({recovered - last:+d}); bound on the loss: {bound}; {rec.stdout.strip()}")
    assert recovered >= last - bound
    for topic, s in seqs.items():
        assert s == list(range(len(s))), f"{topic}: a gap inside the recovered data"
    # every patch's stream survived, not only some (the four sources keep about the same pace; on a
    # starved CPU they drift apart by a few hundred frames over 3 s, so the bound is relative)
    assert min(len(s) for s in seqs.values()) > 0.5 * max(len(s) for s in seqs.values())

    # the recovered file replays through a pipeline (the mcap_replay source)
    replay = write(tmp_path / "replay.yaml", textwrap.dedent(f"""\
        name: again
        zenoh: {{listen: tcp/127.0.0.1:{free_port()}}}
        stages:
          - {{id: replay, plugin: mcap_replay, params: {{path: {tmp_path / 'fixed.mcap'}, rate: 0, topics: [raw1]}}, outputs: {{raw1: raw1}}}}
          - {{id: calib, plugin: calibrate, params: {{baseline_frames: 20}}, inputs: {{raw: {{topic: raw1, queue: 64, policy: block}}}}, outputs: {{out: t}}}}
          - {{id: rec, plugin: record, params: {{path: {tmp_path / 'replayed.mcap'}}}, inputs: {{t: {{topic: t, queue: 64, policy: block}}}}}}
        """))
    out = cli("run", str(replay), "--json", "--status-interval", "0", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    final = json.loads(out.stdout)
    assert final["stages"]["replay"]["emitted"] == len(seqs["raw1"])
    assert inspect_file(tmp_path / "replayed.mcap")["message_count"] == len(seqs["raw1"]) - 20  # calibrate's baseline


@pytest.fixture
def small_disk(tmp_path):
    """A real 256 KiB tmpfs: writes past it fail with ENOSPC."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_durability_full_disk_stops_the_recorder_and_the_rest_keeps_running(tmp_path, small_disk, caplog):
    text = _four_patches("full", {"rec_small": str(small_disk / "small.mcap"), "rec_big": str(tmp_path / "big.mcap")})
    final = run_pipeline(parse_pipeline(text, "full.yaml"), use_transport=False, install_signals=False, duration=5)
    small, big = final["stages"]["rec_small"], final["stages"]["rec_big"]
    assert small["state"] == "failed"
    assert "No space left on device" in small["last_error"] and "free disk space or record elsewhere" in small["last_error"]
    assert small["counters"]["not_recorded"] == 1 and small["discarded"] > 1000
    assert any("rec_small" in r.message and "the rest of the pipeline keeps running" in r.message for r in caplog.records)
    # everything else ran to the end: every frame emitted reached the other recorder
    emitted = sum(final["stages"][f"patch{p}"]["emitted"] for p in range(PATCHES))
    # the sources went on after the disk filled (throughput at 4 x 500 Hz is `tactoflow bench`'s to
    # measure; a CPU shared with other guests emitted 5839 of the nominal 8000 here)
    assert emitted > 2000
    assert big["state"] == "stopped" and big["counters"]["recorded"] == emitted
    assert final["stop_reason"] == "--duration 5 s elapsed"
    assert inspect_file(tmp_path / "big.mcap")["message_count"] == emitted

    # what reached the small disk before it filled is recoverable, and has no gap
    info = inspect_file(small_disk / "small.mcap")
    assert not info["complete"]
    r = cli("recover", str(small_disk / "small.mcap"), str(tmp_path / "salvaged.mcap"))
    assert r.returncode == 0, r.stderr
    seqs = _seqs(tmp_path / "salvaged.mcap")
    assert sum(len(s) for s in seqs.values()) > 100
    assert all(s == list(range(len(s))) for s in seqs.values())
