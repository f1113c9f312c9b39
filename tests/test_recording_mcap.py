"""MCAP: inspect any file (foreign, damaged), recover killed recordings, Rerun's loader reads ours."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from tactoflow.messages import RawFrame, TactileFrame
from tactoflow.recording import Recorder, inspect_file, read_messages, recover, RecordingError

from .helpers import cli, free_port, popen_cli, write


def _make_recording(path: Path, n: int = 500, chunk_size: int = 4096) -> Path:
    rec = Recorder(path, chunk_size=chunk_size, flush_interval=10.0)
    rec.add_topic("raw", RawFrame)
    rec.add_topic("tactile", TactileFrame)
    rng = np.random.default_rng(1)
    for i in range(n):
        rec.write("raw", RawFrame(patch_id=0, seq=i, device_time_us=i * 2000, host_time_ns=10**9 + i * 2_000_000,
                                  adc=rng.integers(0, 4096, (10, 10)).astype(np.uint16)).encode(), 10**9 + i * 2_000_000)
        if i % 2 == 0:
            rec.write("tactile", TactileFrame(patch_id=0, time_ns=10**9 + i * 2_000_000,
                                              values=rng.random((10, 10), dtype=np.float32)).encode(), 10**9 + i * 2_000_000)
    rec.close()
    return path


def _conformance_files(assets_dir):
    return sorted((assets_dir / "mcap" / "foxglove_conformance").rglob("*.mcap"))


def test_recording_inspect_every_foxglove_conformance_file(assets_dir):
    files = _conformance_files(assets_dir)
    assert len(files) > 100
    for f in files:
        expected = json.loads(f.with_suffix(".json").read_text())
        n_messages = sum(1 for r in expected["records"] if r["type"] == "Message")
        topics = {dict(r["fields"])["topic"] for r in expected["records"] if r["type"] == "Channel"}
        info = inspect_file(f)
        assert info["message_count"] == n_messages, f
        assert {t["topic"] for t in info["topics"]} == topics, f


def test_recording_inspect_rerun_assets_and_cli_never_tracebacks(assets_dir):
    for f in sorted((assets_dir / "mcap" / "rerun").glob("*.mcap")):
        info = inspect_file(f)
        assert info["message_count"] > 0 and info["topics"], f
        proc = cli("inspect", str(f), "--json")
        assert "Traceback" not in proc.stderr
        assert json.loads(proc.stdout)["message_count"] == info["message_count"]
    ros = inspect_file(assets_dir / "mcap" / "rerun" / "rosbag2_2025_09_10-13_03_56_0.mcap")
    assert len(ros["topics"]) >= 10


def _damage(src: Path, dst: Path, kind: str) -> Path:
    data = bytearray(src.read_bytes())
    if kind == "truncated":
        data = data[: len(data) * 2 // 3]
    elif kind == "flipped_chunk_byte":
        # flip a byte in the middle of the compressed payload of the second chunk
        from mcap.reader import make_reader

        with open(src, "rb") as f:
            chunks = make_reader(f).get_summary().chunk_indexes
        second = chunks[1]
        data[second.chunk_start_offset + second.chunk_length // 2] ^= 0xFF
    elif kind == "bad_magic":
        data[0:8] = b"NOTMCAP!"
    dst.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("kind", ["truncated", "flipped_chunk_byte", "bad_magic"])
def test_recording_damaged_file_is_reported_not_raised(tmp_path, kind):
    good = _make_recording(tmp_path / "good.mcap")
    bad = _damage(good, tmp_path / f"{kind}.mcap", kind)
    info = inspect_file(bad)
    assert info["problems"], info
    proc = cli("inspect", str(bad))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and "problem:" in proc.stdout
    if kind == "bad_magic":
        assert "not an MCAP file" in info["problems"][0]
        return
    assert 0 < info["message_count"] < 750
    fixed = tmp_path / f"{kind}-fixed.mcap"
    res = recover(bad, fixed)
    after = inspect_file(fixed)
    assert after["complete"] and not after["problems"]
    assert after["message_count"] == res["messages"] > 0
    # every recovered message decodes
    for m in read_messages(fixed):
        (RawFrame if m.topic == "raw" else TactileFrame).decode(m.data)


def test_recording_recover_after_sigkill_loses_at_most_the_last_flush(tmp_path):
    port = free_port()
    pipe = write(tmp_path / "k.yaml", f"""\
name: kill{port}
zenoh: {{listen: tcp/127.0.0.1:{port}}}
stages:
  - id: patch
    plugin: sim_patch
    params: {{rate_hz: 500}}
    outputs: {{raw: raw}}
  - id: rec
    plugin: record
    params: {{path: killed.mcap, flush_interval: 0.2}}
    inputs: {{raw: {{topic: raw, queue: 4096, policy: block}}}}
""")
    proc = popen_cli("run", str(pipe), "--status-interval", "0", cwd=tmp_path)
    killed = tmp_path / "killed.mcap"
    # kill once 500 messages are on disk (flushed chunks, read while the recorder writes): how long that takes
    # depends on the machine's load (start-up, 500 Hz or less), and is not what this checks
    on_disk, deadline = 0, time.monotonic() + 90
    while on_disk < 500 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
        on_disk = inspect_file(killed)["message_count"] if killed.exists() else 0
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    assert on_disk >= 500, f"the recorder had flushed {on_disk} messages when the test gave up (exit {proc.returncode})"
    info = inspect_file(killed)
    assert not info["complete"]
    assert any("no footer" in p for p in info["problems"])
    proc2 = cli("recover", str(killed), str(tmp_path / "fixed.mcap"))
    assert proc2.returncode == 0, proc2.stderr
    fixed = inspect_file(tmp_path / "fixed.mcap")
    seqs = [RawFrame.decode(m.data).seq for m in read_messages(tmp_path / "fixed.mcap")]
    assert seqs == list(range(len(seqs)))  # a gap-free prefix
    # everything flushed before the kill survives: at least what was on disk at the last look
    assert fixed["message_count"] >= on_disk
    assert (fixed["end_ns"] - fixed["start_ns"]) / 1e9 >= 499 / 500  # 500 frames of a 500 Hz source span ~1 s


def _replay_into_recorder(tmp_path, src, *replay_args: str) -> tuple[subprocess.CompletedProcess, list[int]]:
    """`tactoflow replay SRC` into a running pipeline that records its topic raw; the replay and the recorded seqs."""
    port = free_port()
    pipe = write(tmp_path / "r.yaml", f"""\
name: rp{port}
zenoh: {{listen: tcp/127.0.0.1:{port}}}
topics: {{raw: RawFrame}}
stages:
  - id: rec
    plugin: record
    params: {{path: got.mcap}}
    inputs: {{raw: {{topic: raw, queue: 4096, policy: block}}}}
""")
    proc = popen_cli("run", str(pipe), "--duration", "300", "--status-interval", "0", cwd=tmp_path)
    try:
        # no fixed head start: replay waits (--wait, up to 60 s here) until the pipeline subscribes
        rp = cli("replay", str(src), "--pipeline", f"rp{port}", "--rate", "0", "--connect", f"tcp/127.0.0.1:{port}",
                 "--wait", "60", *replay_args)
        time.sleep(1.0)  # the last frames reach the recorder
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
    return rp, [RawFrame.decode(m.data).seq for m in read_messages(tmp_path / "got.mcap")]


def test_recording_replay_cli_publishes_to_a_running_pipeline(tmp_path):
    src = _make_recording(tmp_path / "src.mcap", n=200)
    rp, got = _replay_into_recorder(tmp_path, src, "--topic", "raw")
    assert rp.returncode == 0, rp.stderr
    assert "warning" not in rp.stderr, rp.stderr
    assert got == list(range(200))


def test_recording_replay_cli_with_no_pipeline_sends_nothing_and_names_the_fix(tmp_path):
    src = _make_recording(tmp_path / "src.mcap", n=20)
    ep = f"tcp/127.0.0.1:{free_port()}"
    rp = cli("replay", str(src), "--pipeline", "nobody", "--rate", "0", "--connect", ep, "--wait", "1")
    assert rp.returncode == 2
    assert rp.stderr.strip().splitlines()[-1] == (
        f"tactoflow: error: nothing subscribes to raw, tactile of pipeline 'nobody' at {ep} after 1 s; "
        "start the pipeline first, or check --pipeline / --connect")
    assert "replayed" not in rp.stderr


def test_recording_replay_cli_warns_about_a_topic_nobody_reads(tmp_path):
    src = _make_recording(tmp_path / "src.mcap", n=50)
    rp, got = _replay_into_recorder(tmp_path, src)
    assert rp.returncode == 0, rp.stderr
    assert "tactoflow: warning: nothing subscribes to topic 'tactile'; its messages go nowhere" in rp.stderr
    assert got == list(range(50))


def test_recording_opens_in_rerun_mcap_loader(tmp_path):
    rerun = shutil.which("rerun")
    if rerun is None:
        pytest.skip("the rerun CLI (from rerun-sdk) is not on PATH")
    src = _make_recording(tmp_path / "ours.mcap", n=50)
    out = tmp_path / "ours.rrd"
    proc = subprocess.run([rerun, "mcap", "convert", str(src), "-o", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "/raw" in proc.stderr + proc.stdout and "/tactile" in proc.stderr + proc.stdout
    verify = subprocess.run([rerun, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr


def test_recording_bad_paths_are_one_line_errors(tmp_path):
    with pytest.raises(RecordingError, match="does not exist; create it first"):
        Recorder(tmp_path / "nope" / "x.mcap")
    proc = cli("inspect", str(tmp_path / "missing.mcap"))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "not found" in proc.stderr
    proc = cli("recover", str(tmp_path / "missing.mcap"), str(tmp_path / "o.mcap"))
    assert proc.returncode == 2 and "not found" in proc.stderr
    # a relative path names the folder it was read from (a pipeline run from the wrong directory)
    proc = cli("inspect", "missing.mcap", cwd=tmp_path)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert f"relative paths are read from {tmp_path}" in proc.stderr


def test_recording_file_without_summary_is_scanned(tmp_path):
    """A valid file whose writer wrote no summary (footer summary_start = 0) is counted by scanning."""
    import struct

    from mcap.reader import make_reader

    good = _make_recording(tmp_path / "good.mcap")
    data = good.read_bytes()
    with open(good, "rb") as f:
        footer = make_reader(f).get_summary()  # noqa: F841 - proves the original is indexed
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    body = data[:summary_start]
    footer_rec = bytes([0x02]) + struct.pack("<Q", 20) + struct.pack("<QQI", 0, 0, 0)
    nosum = tmp_path / "nosummary.mcap"
    nosum.write_bytes(body + footer_rec + data[:8])
    info = inspect_file(nosum)
    assert not info["summary"] and info["complete"]
    assert info["message_count"] == 750
    assert {t["topic"]: t["count"] for t in info["topics"]} == {"raw": 500, "tactile": 250}
    assert any("no summary" in n for n in info["notes"])


def test_recording_replay_rename_merges_topics_in_time_order(tmp_path):
    from tactoflow.errors import TactoflowError
    from tactoflow.testing import run_stage

    path = tmp_path / "ds.mcap"
    rec = Recorder(path)
    rec.add_topic("calib/rest", RawFrame)
    rec.add_topic("raw", RawFrame)
    adc = np.zeros((10, 10), np.uint16)
    for i in range(5):
        rec.write("calib/rest", RawFrame(patch_id=0, seq=i, device_time_us=i, host_time_ns=i, adc=adc).encode(), i)
    for i in range(5, 12):
        rec.write("raw", RawFrame(patch_id=0, seq=i, device_time_us=i, host_time_ns=i, adc=adc).encode(), i)
    rec.close()
    out = run_stage("mcap_replay", {"path": str(path), "rate": 0, "topics": ["raw"], "rename": {"calib/rest": "raw"}})
    assert [m.seq for m in out["raw"]] == list(range(12))
    mixed = _make_recording(tmp_path / "mixed.mcap", n=4)
    with pytest.raises(TactoflowError, match="carry different types"):
        run_stage("mcap_replay", {"path": str(mixed), "rename": {"tactile": "raw"}})
