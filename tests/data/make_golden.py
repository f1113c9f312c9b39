"""Regenerate the golden-replay data (run from the repo root: python tests/data/make_golden.py).

golden_raw.mcap: 400 raw frames of the simulated patch (seeded, device-clocked, not realtime).
golden_expected.json: SHA-256 of the tactile output of pipelines/replay.yaml on it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(ROOT))

from tests.test_golden_replay import tactile_digest  # noqa: E402


def main() -> None:
    golden = HERE / "golden_raw.mcap"
    with tempfile.TemporaryDirectory() as tmp:
        pipe = Path(tmp) / "g.yaml"
        pipe.write_text(f"""\
name: golden
stages:
  - id: patch
    plugin: sim_patch
    params: {{frames: 400, realtime: false, rate_hz: 200, seed: 7, start_time_ns: 1700000000000000000, pattern: press}}
    outputs: {{raw: raw}}
  - id: rec
    plugin: record
    params: {{path: {golden}}}
    inputs: {{raw: {{topic: raw, queue: 1000, policy: block}}}}
""")
        subprocess.run([sys.executable, "-m", "tactoflow.cli", "run", str(pipe), "--listen", "tcp/127.0.0.1:0",
                        "--status-interval", "0"], check=True)
        out = Path(tmp) / "out.mcap"
        subprocess.run([sys.executable, "-m", "tactoflow.cli", "run", str(ROOT / "pipelines" / "replay.yaml"),
                        "--set", f"replay.path={golden}", "--set", f"rec.path={out}", "--listen", "tcp/127.0.0.1:0",
                        "--status-interval", "0"], check=True, cwd=ROOT)
        (HERE / "golden_expected.json").write_text(json.dumps(tactile_digest(out), indent=2) + "\n")


if __name__ == "__main__":
    main()
