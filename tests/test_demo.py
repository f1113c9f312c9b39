"""The README's demo runs on a fresh machine with no hardware and leaves a recording and a Rerun file."""

from __future__ import annotations

from tactoflow.recording import inspect_file

from .helpers import REPO_ROOT, cli, free_port


def test_demo_runs_and_records(tmp_path):
    proc = cli("run", str(REPO_ROOT / "pipelines" / "demo.yaml"), "--duration", "3", "--listen",
               f"tcp/127.0.0.1:{free_port()}", "--status-interval", "0", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "stopped: --duration 3 s elapsed" in proc.stderr
    info = inspect_file(tmp_path / "demo.mcap")
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts["raw"] >= 400  # 200 Hz for 3 s, less start-up
    assert counts["tactile"] >= counts["raw"] - 60
    assert (tmp_path / "demo.rrd").stat().st_size > 10_000


def test_demo_run_with_record_flag_records_chosen_topics(tmp_path):
    proc = cli("run", str(REPO_ROOT / "pipelines" / "demo.yaml"), "--duration", "2", "--listen",
               f"tcp/127.0.0.1:{free_port()}", "--status-interval", "0", "--record", "extra.mcap",
               "--record-topic", "calibrated", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    info = inspect_file(tmp_path / "extra.mcap")
    assert [t["topic"] for t in info["topics"]] == ["calibrated"]
    assert info["topics"][0]["tactoflow_type"] == "tactoflow.TactileFrame"
    assert info["message_count"] > 100
    bad = cli("run", str(REPO_ROOT / "pipelines" / "demo.yaml"), "--duration", "1", "--record", "x.mcap",
              "--record-topic", "nosuch", cwd=tmp_path)
    assert bad.returncode == 2 and "not a topic of pipeline 'demo'" in bad.stderr
