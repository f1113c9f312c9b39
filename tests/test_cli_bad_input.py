"""Bad input at the command line: one line naming the fix, exit status 2, no traceback.

Each case here was found by running the CLI as a newcomer would (a traceback, a nonsense
value accepted, or a message that named the wrong fix).
"""

from __future__ import annotations

import pytest

from tactoflow.errors import TactoflowError
from tactoflow.pipeline import PipelineError, check_endpoint, check_stage_files, parse_pipeline
from tactoflow.recording import RecordingError, inspect_file, read_messages

from .helpers import cli, write


def one_line_error(proc, *needles: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("tactoflow")]
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 1 and len(proc.stderr.strip().splitlines()) == len(lines), proc.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


# ------------------------------------------------------------------ files a pipeline's stages read


def test_validate_checks_the_files_stages_read_relative_to_the_current_folder(repo_root, tmp_path):
    demo = repo_root / "pipelines" / "demo.yaml"
    assert cli("validate", str(demo), cwd=repo_root).returncode == 0
    # from another folder the demo's relative checkpoint path does not resolve: named before anything runs
    err = one_line_error(cli("validate", str(demo), cwd=tmp_path), "stage 'deformer'", "parameter 'checkpoint'",
                         "checkpoints/gat_small.safetensors not found", f"relative to the current folder, {tmp_path}")
    assert err.startswith(f"tactoflow: error: {demo}:")
    one_line_error(cli("run", str(demo), "--duration", "1", cwd=tmp_path), "checkpoints/gat_small.safetensors not found")
    # a checkpoint needs both of its files
    (tmp_path / "ck.json").write_text("{}")
    one_line_error(cli("validate", str(demo), "--set", f"deformer.checkpoint={tmp_path}/ck", cwd=repo_root),
                   f"{tmp_path}/ck.safetensors not found")
    one_line_error(cli("validate", str(demo), "--set", f"propagate.object={tmp_path}", cwd=repo_root),
                   "parameter 'object'", "is a folder, not a file")


def test_check_stage_files_skips_empty_values_and_other_nodes(tmp_path):
    spec = parse_pipeline(
        "name: t\nstages:\n"
        "  - {id: patch, node: b, plugin: sim_patch, outputs: {raw: raw}}\n"
        "  - {id: cal, node: a, plugin: calibrate, params: {calibration_file: no.json}, inputs: {raw: raw}, outputs: {out: c}}\n"
        "  - {id: cal2, node: b, plugin: calibrate, params: {calibration_file: ''}, inputs: {raw: raw}, outputs: {out: d}}\n",
        "t.yaml")
    check_stage_files(spec, "b")  # node b's stages read nothing: cal2's calibration_file is empty
    with pytest.raises(PipelineError, match=r"t.yaml:4: stage 'cal' on node 'a': parameter 'calibration_file' = 'no.json'"
                                            r".*or check one host's stages with --node \(this one runs on 'a'\)"):
        check_stage_files(spec)
    with pytest.raises(PipelineError) as e:  # an absolute path: no "relative to" hint
        check_stage_files(parse_pipeline(
            "name: u\nstages:\n  - {id: p, plugin: sim_patch, outputs: {raw: raw}}\n"
            f"  - {{id: c, plugin: calibrate, params: {{calibration_file: {tmp_path}/no.json}}, inputs: {{raw: raw}}, "
            "outputs: {out: o}}\n", "u.yaml"))
    assert str(e.value).endswith(f"{tmp_path}/no.json not found; fix the path"), str(e.value)
    one_line_error(cli("validate", str(write(tmp_path / "t.yaml", "name: t\nstages:\n  - {id: p, plugin: sim_patch, "
                                                                 "outputs: {raw: raw}}\n")), "--node", "b"),
                   "--node b: pipeline 't' has nodes main")


def test_a_dotted_checkpoint_name_keeps_its_dots(tmp_path):
    from tactoflow.learn.paths import checkpoint_paths

    for given in ("gat.v2", "gat.v2.json", "gat.v2.safetensors"):
        assert checkpoint_paths(tmp_path / given) == (tmp_path / "gat.v2.safetensors", tmp_path / "gat.v2.json")


def test_an_override_error_names_the_set_option_not_the_file(repo_root):
    err = one_line_error(cli("validate", "pipelines/demo.yaml", "--set", "smooth.alpha=abc", cwd=repo_root))
    assert err == "tactoflow: error: --set smooth.alpha: parameter 'alpha' expects a number, got 'abc'"


# ------------------------------------------------------------------ option values


@pytest.mark.parametrize("args, needle", [
    (["run", "pipelines/demo.yaml", "--duration", "-1"], "argument --duration: '-1': give a finite number > 0"),
    (["run", "pipelines/demo.yaml", "--duration", "0"], "give a finite number > 0"),
    (["run", "pipelines/demo.yaml", "--status-interval", "nan"], "give a finite number >= 0"),
    (["bench", "pipelines/demo.yaml", "--frames", "-5"], "argument --frames: '-5': give an integer >= 1"),
    (["bench", "pipelines/demo.yaml", "--repeats", "0"], "give an integer >= 1"),
    (["replay", "x.mcap", "--rate", "-1"], "argument --rate"),
    (["top", "--interval", "0", "--once"], "argument --interval"),
    (["replay", "x.mcap", "--warmup", "inf"], "'inf': give a finite number >= 0"),
    (["run", "pipelines/demo.yaml", "--duration", "abc"], "'abc' is not a number"),
    (["nosuchverb"], "invalid choice: 'nosuchverb'"),
], ids=["neg-duration", "zero-duration", "nan-interval", "neg-frames", "zero-repeats", "neg-rate", "zero-top", "inf-warmup",
        "text-duration", "verb"])
def test_option_values_are_checked_in_one_line(repo_root, args, needle):
    err = one_line_error(cli(*args, cwd=repo_root), needle)
    assert err.endswith("--help` lists the options")


def test_a_nonfinite_point_is_refused(assets_dir, tmp_path):
    one_line_error(cli("cage", str(assets_dir / "robots" / "soft_finger.stl"), "--point", "nan,0,0",
                       "--out", str(tmp_path / "c.json")), "--point 'nan,0,0': expected finite numbers")


# ------------------------------------------------------------------ paths


def test_file_system_errors_on_given_paths_are_one_line(repo_root, tmp_path):
    rec = repo_root / "checkpoints" / "fabric_bend015_raw.mcap"
    one_line_error(cli("recover", str(rec), str(tmp_path)), f"{tmp_path}: is a folder; give a file path")
    one_line_error(cli("recover", str(rec), str(tmp_path / "no" / "out.mcap")), "not found; check the path")
    (tmp_path / "taken").write_text("")
    one_line_error(cli("train", str(repo_root / "configs" / "train_small.yaml"), "--out", str(tmp_path / "taken"),
                       cwd=repo_root), "a file is in the way of a folder")
    one_line_error(cli("align", "--markers", str(tmp_path)), "is a folder")
    assert not list(tmp_path.glob("*.mcap"))  # nothing half-written


def test_a_binary_file_is_not_a_cage_config(tmp_path):
    from tactoflow.geometry.cage import load_cage

    (tmp_path / "c.json").write_bytes(b"\x89\xff\xfe\x00")
    with pytest.raises(TactoflowError, match="not a text file, so not a cage config"):
        load_cage(tmp_path / "c.json")
    with pytest.raises(TactoflowError, match="a folder, not a cage config"):
        load_cage(tmp_path)


def test_a_file_that_is_not_mcap_is_named_so(repo_root, tmp_path):
    text = write(tmp_path / "notes.mcap", "not a recording\n")
    with pytest.raises(RecordingError, match="is not an MCAP file"):
        list(read_messages(text))
    one_line_error(cli("calibrate", str(text), "-o", str(tmp_path / "c.json")), "is not an MCAP file")
    # a recording cut short is damaged, not foreign: recover is the fix, and inspect says it ends mid-record
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((repo_root / "checkpoints" / "fabric_bend015_raw.mcap").read_bytes()[:3000])
    one_line_error(cli("calibrate", str(cut), "-o", str(tmp_path / "c.json")), "has no RawFrame topic; it is damaged",
                   "tactoflow recover")
    info = inspect_file(cut)
    assert info["mcap"] and not info["complete"]
    assert not any("summary unreadable" in p for p in info["problems"]), info["problems"]
    assert any("cut short" in p for p in info["problems"]), info["problems"]


# ------------------------------------------------------------------ zenoh endpoints


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/[::]:7447", "tcp/[fe80::fc:ff:fe00:1%4]:0", "tcp/localhost:0",
                                      "udp/10.0.0.1:7447?iface=lo", "tls/192.168.1.21:7447",
                                      "unixsock-stream//tmp/z.sock"])
def test_well_formed_endpoints_pass(endpoint):
    check_endpoint(endpoint)


@pytest.mark.parametrize("endpoint", ["garbage", "tcp/127.0.0.1", "tcp127.0.0.1:7447", "ftp/1.2.3.4:5", "tcp/:", "tcp/127.0.0.1:99999"])
def test_malformed_endpoints_are_refused_before_zenoh_sees_them(endpoint, tmp_path):
    with pytest.raises(TactoflowError, match="expected PROTOCOL/HOST:PORT"):
        check_endpoint(endpoint)
    with pytest.raises(PipelineError, match=r"t.yaml:2: zenoh.listen endpoint .*expected PROTOCOL/HOST:PORT"):
        parse_pipeline(f"name: t\nzenoh: {{listen: '{endpoint}'}}\nstages:\n"
                       "  - {id: p, plugin: sim_patch, outputs: {raw: raw}}\n", "t.yaml")


def test_a_malformed_endpoint_on_the_command_line_is_one_line(repo_root):
    one_line_error(cli("top", "--connect", "garbage", "--once"), "connect endpoint 'garbage'")
    one_line_error(cli("run", "pipelines/demo.yaml", "--listen", "garbage", "--duration", "1", cwd=repo_root),
                   "listen endpoint 'garbage'")


# ------------------------------------------------------------------ the README


def test_readme_layout_names_every_plugin_package_and_top_folder(repo_root):
    readme = (repo_root / "README.md").read_text()
    layout = readme[readme.index("## Layout"):]
    layout = layout[:layout.index("## Documentation")]
    for d in sorted((repo_root / "plugins").iterdir()):
        if d.is_dir() and (d / "pyproject.toml").is_file():
            assert d.name in layout, f"README layout misses plugins/{d.name}"
    import subprocess

    tracked = subprocess.run(["git", "ls-files"], cwd=repo_root, capture_output=True, text=True).stdout.split()
    if not tracked:
        pytest.skip("not a git checkout: the tracked top folders are unknown")
    for top in sorted({f.split("/")[0] for f in tracked if "/" in f and not f.startswith(".")}):
        assert f"\n{top}/" in layout, f"README layout misses the top folder {top}/"


@pytest.mark.parametrize("args, needle", [
    (["validate", "pipelines"], "pipelines is a folder; pass a pipeline YAML in it"),
    (["init-object", "pipelines", "--out", "o.ply"], "pipelines: is a folder; give a mesh file in it"),
    (["train", "configs", "--out", "run"], "configs: is a folder, not a training config"),
    (["calibrate", "configs", "-o", "c.json"], "configs: is a folder; give a pipeline YAML or an .mcap"),
], ids=["validate", "init-object", "train", "calibrate"])
def test_a_folder_given_for_a_file_is_named_a_folder(repo_root, args, needle):
    one_line_error(cli(*args, cwd=repo_root), needle)


def test_recover_warns_when_nothing_was_complete(repo_root, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes((repo_root / "checkpoints" / "fabric_bend015_raw.mcap").read_bytes()[:3000])
    proc = cli("recover", str(cut), str(tmp_path / "out.mcap"))
    assert "recovered 0 messages" in proc.stdout, proc.stdout
    assert f"warning: {cut} held no complete chunk" in proc.stderr, proc.stderr


def test_a_host_that_records_another_hosts_replayed_topic_is_told_to_copy_the_recording(tmp_path):
    text = ("name: t\nstages:\n  - {id: replay, node: rig, plugin: mcap_replay, params: {path: raw.mcap}, outputs: {raw: raw}}\n"
            "  - {id: rec, node: host, plugin: record, params: {path: r.mcap}, inputs: {raw: raw}}\n")
    with pytest.raises(PipelineError, match=r"t.yaml:4: input rec.raw reads topic 'raw' of replay.raw at t.yaml:3, whose "
                                            r"type only its file tells, and that file is not on this host; copy it here too"):
        parse_pipeline(text, "t.yaml", node="host")
    with pytest.raises(TactoflowError, match="raw.mcap"):  # on the rig's own node the recording must be here
        parse_pipeline(text, "t.yaml", node="rig")
