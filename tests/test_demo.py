"""The README's demo runs on a fresh machine with no hardware: the full chain into a recording and a Rerun file."""

from __future__ import annotations

from tactoflow.recording import inspect_file

from .helpers import REPO_ROOT, cli, free_port


def test_demo_runs_the_full_chain_and_records(tmp_path):
    # run from the repository root, as the README does (the checkpoint paths are relative to it)
    proc = cli("run", "pipelines/demo.yaml", "--duration", "8", "--listen", f"tcp/127.0.0.1:{free_port()}",
               "--status-interval", "0", "--set", f"rec.path={tmp_path / 'demo.mcap'}",
               "--set", f"viewer.path={tmp_path / 'demo.rrd'}", cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "stopped: --duration 8 s elapsed" in proc.stderr
    info = inspect_file(tmp_path / "demo.mcap")
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts["raw"] >= 400  # 200 Hz, less start-up
    # live stages drop the oldest frame when the machine is busy (counted); a recording of the chain still fills
    assert counts["tactile"] >= 200
    assert counts["cage"] > 20 and counts["image"] > 5 and counts["camera"] == counts["image"]
    assert (tmp_path / "demo.rrd").stat().st_size > 10_000


def test_demo_run_with_record_flag_records_chosen_topics(tmp_path):
    extra = tmp_path / "extra.mcap"
    proc = cli("run", "pipelines/demo.yaml", "--duration", "4", "--listen", f"tcp/127.0.0.1:{free_port()}",
               "--status-interval", "0", "--set", f"rec.path={tmp_path / 'demo.mcap'}",
               "--set", f"viewer.path={tmp_path / 'demo.rrd'}", "--record", str(extra),
               "--record-topic", "calibrated", cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    info = inspect_file(extra)
    assert [t["topic"] for t in info["topics"]] == ["calibrated"]
    assert info["topics"][0]["tactoflow_type"] == "tactoflow.TactileFrame"
    assert info["message_count"] > 100
    bad = cli("run", "pipelines/demo.yaml", "--duration", "1", "--record", str(tmp_path / "x.mcap"),
              "--record-topic", "nosuch", cwd=REPO_ROOT)
    assert bad.returncode == 2 and "not a topic of pipeline 'demo'" in bad.stderr
