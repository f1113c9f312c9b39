"""Load-time errors: one line, file:line, the fix, non-zero exit, no traceback."""

from __future__ import annotations

import pytest

from tactoflow.errors import TactoflowError
from tactoflow.pipeline import PipelineError, load_pipeline, parse_pipeline

from .helpers import cli, write

GOOD = """\
name: t
stages:
  - id: patch
    plugin: sim_patch
    params: {rate_hz: 200}
    outputs: {raw: raw}
  - id: calib
    plugin: calibrate
    inputs: {raw: raw}
    outputs: {out: calibrated}
"""

CASES = {
    "yaml_syntax": (GOOD.replace("params: {rate_hz: 200}", "params: {rate_hz: 200"), ":6", "YAML syntax error"),
    "unknown_plugin": (GOOD.replace("plugin: calibrate", "plugin: calibrat"), ":8", "did you mean 'calibrate'"),
    "unknown_param": (GOOD.replace("rate_hz: 200", "rate: 200"), ":5", "valid parameters:"),
    "mistyped_param": (GOOD.replace("rate_hz: 200", "rate_hz: fast"), ":5", "expects a number"),
    "out_of_range": (GOOD.replace("rate_hz: 200", "rate_hz: -5"), ":5", "below its minimum"),
    "wrong_message_type": (GOOD + """\
  - id: lp
    plugin: iir_lowpass
    inputs: {in: raw}
    outputs: {out: lp}
""", ":13", "expects tactoflow.TactileFrame but topic 'raw' carries tactoflow.RawFrame"),
    "no_producer": (GOOD.replace("inputs: {raw: raw}", "inputs: {raw: raww}"), ":9", "nobody produces; did you mean 'raw'"),
    "unknown_port": (GOOD.replace("outputs: {raw: raw}", "outputs: {rwa: raw}"), ":6", "has no output port 'rwa'"),
    "duplicate_id": (GOOD.replace("id: calib", "id: patch"), ":7", "used twice"),
    "bad_choice": (GOOD.replace("rate_hz: 200", "rate_hz: 200, pattern: squeeze"), ":5", "is not one of"),
}


@pytest.mark.parametrize("text,line,needle", CASES.values(), ids=CASES.keys())
def test_pipeline_error_names_line_and_fix(tmp_path, text, line, needle):
    path = write(tmp_path / "p.yaml", text)
    with pytest.raises(PipelineError) as err:
        load_pipeline(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}{line}:"), msg
    assert needle in msg
    assert "\n" not in msg


def test_pipeline_error_cli_is_one_line_without_traceback(tmp_path):
    path = write(tmp_path / "p.yaml", CASES["unknown_plugin"][0])
    proc = cli("validate", str(path))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert lines[0].startswith(f"tactoflow: error: {path}:8:")


def test_pipeline_set_override_applies_and_validates(tmp_path):
    path = write(tmp_path / "p.yaml", GOOD)
    spec = load_pipeline(path, ["patch.rate_hz=500", "calib.baseline_frames=3"])
    assert spec.stage("patch").params.rate_hz == 500.0
    assert spec.stage("calib").params.baseline_frames == 3
    with pytest.raises(PipelineError, match="expects an integer"):
        load_pipeline(path, ["calib.baseline_frames=many"])
    with pytest.raises(TactoflowError, match="no stage 'pach'.*did you mean 'patch'"):
        load_pipeline(path, ["pach.rate_hz=500"])
    with pytest.raises(TactoflowError, match="expected STAGE.PARAM=VALUE"):
        load_pipeline(path, ["rate_hz=500"])


def test_pipeline_topics_map_to_versioned_zenoh_keys():
    spec = parse_pipeline(GOOD)
    assert spec.key("raw") == "tactoflow/@v1/t/raw"
    assert spec.topics == {"raw": "tactoflow.RawFrame", "calibrated": "tactoflow.TactileFrame"}
    assert spec.zenoh.listen == ["tcp/127.0.0.1:7447"]


def test_pipeline_yaml_is_safe_loaded(tmp_path):
    text = GOOD.replace("params: {rate_hz: 200}", "params: !!python/object/apply:os.system ['echo pwned']")
    with pytest.raises(PipelineError, match="YAML syntax error"):
        parse_pipeline(text, "evil.yaml")


def test_pipeline_every_shipped_yaml_validates(repo_root):
    files = sorted((repo_root / "pipelines").rglob("*.yaml"))
    assert files, "no pipelines shipped"
    for f in files:
        spec = load_pipeline(f)
        assert spec.stages
