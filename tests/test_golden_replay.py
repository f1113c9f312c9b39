"""Golden replay: a checked-in recording through a deterministic pipeline gives identical outputs every run.

Regenerate the data with `python tests/data/make_golden.py` (only when the chain changes on purpose).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from tactoflow.messages import TactileFrame
from tactoflow.recording import read_messages

from .helpers import REPO_ROOT, cli

DATA = REPO_ROOT / "tests" / "data"


def tactile_digest(path: Path) -> dict:
    h = hashlib.sha256()
    n = 0
    times = []
    for m in read_messages(path, topics=["tactile"]):
        f = TactileFrame.decode(m.data)
        h.update(f.values.tobytes())
        times.append(f.time_ns)
        n += 1
    return {"frames": n, "sha256": h.hexdigest(), "first_ns": times[0], "last_ns": times[-1]}


def _replay(tmp_path: Path, name: str) -> dict:
    out = tmp_path / f"{name}.mcap"
    proc = cli("run", "pipelines/replay.yaml", "--set", f"rec.path={out}", "--listen", "tcp/127.0.0.1:0",
               "--status-interval", "0", "--json", cwd=REPO_ROOT)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["stop_reason"] == "every source finished"
    return tactile_digest(out)


def test_golden_replay_is_identical_every_run_and_matches_checked_in(tmp_path):
    expected = json.loads((DATA / "golden_expected.json").read_text())
    first = _replay(tmp_path, "a")
    second = _replay(tmp_path, "b")
    assert first == second
    assert first == expected
    assert first["frames"] == 400 - 20  # the baseline frames are consumed by calibration


def test_golden_replay_source_keeps_original_timing(tmp_path):
    # rate 1: 400 frames at 200 Hz take about 2 s of wall time (not asserted tightly: CI is shared)
    import time

    out = tmp_path / "timed.mcap"
    t0 = time.monotonic()
    proc = cli("run", "pipelines/replay.yaml", "--set", "replay.rate=1", "--set", f"rec.path={out}",
               "--listen", "tcp/127.0.0.1:0", "--status-interval", "0", cwd=REPO_ROOT)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr
    assert elapsed > 1.9
    assert tactile_digest(out)["frames"] == 380
