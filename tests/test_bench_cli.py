"""`tactoflow bench`: the JSON it prints has every figure the issue asks for, measured."""

from __future__ import annotations

import json

from .helpers import REPO_ROOT, cli


def test_bench_quick_json_has_stage_latencies_end_to_end_and_render_fps():
    proc = cli("bench", "pipelines/ablation/full.yaml", "--quick", "--json", "--frames", "40", "--repeats", "1",
               cwd=REPO_ROOT, timeout=600, check=True)
    doc = json.loads(proc.stdout)
    stages = doc["offline"]["stages"]
    assert {"deformer", "propagate", "render"} <= set(stages)
    for s in stages.values():
        assert 0.0 <= s["p50_ms"] <= s["p99_ms"]
        assert 0 < s["timed_calls"] <= s["calls"] and s["emitting_calls"] <= s["calls"]
    # the pipeline renders at most 20 of the 200 frames a second: the dropped calls are counted,
    # not timed, so the render latency is that of a render, not of a dropped frame
    r = stages["render"]
    assert 0 < r["emitting_calls"] < r["calls"] / 2 and r["timed_calls"] <= r["emitting_calls"]
    assert r["p50_ms"] > 10 * r["all_calls_p50_ms"]
    ends = doc["offline"]["end_to_end"]
    assert any(k.startswith("image") for k in ends) and any(k.startswith("cage") for k in ends)
    render = doc["render"]["coarse_100k_640x400"]
    assert render["median_ms"] > 0 and abs(render["fps"] * render["median_ms"] - 1e3) < 1e-6
    assert "high_1M_1600x1000" not in doc["render"]  # --quick skips the 1M render
    assert "live" not in doc and doc["peak_rss_mb"] > 0
    # timings name the machine they came from
    assert doc["machine"]["cpus"] >= 1 and isinstance(doc["machine"]["cpu"], str) and doc["machine"]["cpu"].strip()
