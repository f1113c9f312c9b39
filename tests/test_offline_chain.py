"""The offline executor runs a pipeline's stages synchronously and matches the live runtime."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import RawFrame
from tactoflow.offline import OfflineChain
from tactoflow.pipeline import load_pipeline
from tactoflow.recording import read_messages

from .helpers import REPO_ROOT
from .test_golden_replay import DATA, tactile_digest


def test_offline_chain_reproduces_the_golden_replay(tmp_path):
    spec = load_pipeline(REPO_ROOT / "pipelines" / "replay.yaml", [f"replay.path={DATA / 'golden_raw.mcap'}"])
    chain = OfflineChain(spec)
    assert chain.source_topics() == {"raw": "tactoflow.RawFrame"}
    feed = (("raw", RawFrame.decode(m.data)) for m in read_messages(DATA / "golden_raw.mcap", topics=["raw"]))
    with chain:
        out = chain.run(feed, collect=["tactile"])
    import hashlib
    import json

    h = hashlib.sha256()
    for f in out["tactile"]:
        h.update(f.values.tobytes())
    expected = json.loads((DATA / "golden_expected.json").read_text())
    assert len(out["tactile"]) == expected["frames"]
    assert h.hexdigest() == expected["sha256"]
    assert set(chain.timings) == {"calib", "lowpass", "median"}
    # per call, whether the stage emitted: calibration stores its baseline frames and emits
    # nothing for them; every later call of every stage emits one frame
    n_in = len(chain.timings["calib"])
    assert [len(chain.emitted[s]) for s in ("calib", "lowpass", "median")] == [n_in, len(out["tactile"]), len(out["tactile"])]
    assert chain.emitted["calib"] == [False] * (n_in - len(out["tactile"])) + [True] * len(out["tactile"])
    assert all(chain.emitted["lowpass"]) and all(chain.emitted["median"])
    assert n_in > len(out["tactile"])


def test_offline_chain_unknown_topic_is_an_error():
    spec = load_pipeline(REPO_ROOT / "pipelines" / "replay.yaml", [f"replay.path={DATA / 'golden_raw.mcap'}"])
    with OfflineChain(spec) as chain, pytest.raises(TactoflowError, match="no topic 'nope'"):
        chain.run([], collect=["nope"])
