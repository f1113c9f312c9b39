"""The Rerun sink writes an .rrd that Rerun itself verifies, with the entities we logged."""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import CageDisplacement, GaussianState, Image, TactileFrame
from tactoflow.testing import run_stage


def test_rerun_sink_writes_a_verifiable_rrd(tmp_path):
    rerun = shutil.which("rerun")
    path = tmp_path / "t.rrd"
    rng = np.random.default_rng(0)
    nodes = np.stack(np.meshgrid(*[np.linspace(0, 10, 3)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    msgs = [("tactile", TactileFrame(patch_id=0, time_ns=i * 5_000_000, values=rng.random((10, 10), dtype=np.float32)))
            for i in range(20)]
    msgs.append(("image", Image(time_ns=1, rgb=rng.integers(0, 255, (8, 8, 3)).astype(np.uint8))))
    msgs.append(("cage", CageDisplacement(time_ns=2, dims=(3, 3, 3), nodes=nodes, displacement=np.zeros_like(nodes))))
    msgs.append(("gauss", GaussianState(time_ns=3, means=rng.random((50, 3), dtype=np.float32))))
    out, ctx = run_stage("rerun", {"mode": "rrd", "path": str(path), "max_hz": 0}, inputs=msgs, return_context=True)
    assert ctx.counters["logged"] == len(msgs)
    assert path.stat().st_size > 1000
    if rerun is None:
        pytest.skip("rerun CLI not on PATH; the .rrd was written but not verified")
    verify = subprocess.run([rerun, "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    stats = subprocess.run([rerun, "rrd", "stats", str(path)], capture_output=True, text=True, timeout=120)
    text = stats.stdout + stats.stderr
    for entity in ("/topics/tactile", "/topics/image", "/topics/cage/nodes", "/topics/gauss"):
        assert entity in text, text[-2000:]


def test_rerun_sink_rate_limits_per_entity(tmp_path):
    msgs = [("tactile", TactileFrame(patch_id=0, time_ns=i, values=np.zeros((10, 10), np.float32))) for i in range(50)]
    _, ctx = run_stage("rerun", {"mode": "rrd", "path": str(tmp_path / "r.rrd"), "max_hz": 1}, inputs=msgs,
                       return_context=True)
    assert ctx.counters["logged"] == 1
    assert ctx.counters["rate_limited"] == 49


def test_rerun_sink_into_a_missing_folder_names_the_fix(tmp_path):
    with pytest.raises(TactoflowError, match=r"^rerun: cannot write .*x\.rrd: folder .*nowhere does not exist; create it first$"):
        run_stage("rerun", {"mode": "rrd", "path": str(tmp_path / "nowhere" / "x.rrd")}, inputs=[])
