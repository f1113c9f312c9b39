"""Pluggy discovery: built-ins through the same hook, a third-party package via entry points, env switches."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import tactoflow
from tactoflow.errors import TactoflowError
from tactoflow.plugins import build_plugins
from tactoflow.stage import Kind, Port, Stage

from .helpers import REPO_ROOT, cli, write


def _install_example_dist(site: Path) -> None:
    """Register tests/example_plugin through entry-point metadata (a .dist-info), as pip would."""
    pkg = REPO_ROOT / "tests" / "example_plugin"
    (site / "tactoflow_example").symlink_to(pkg / "tactoflow_example")
    dist = site / "tactoflow_example-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: tactoflow-example\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text("[tactoflow]\nexample = tactoflow_example\n")


@pytest.fixture()
def example_site(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    _install_example_dist(site)
    return site


def test_plugins_builtins_register_through_the_hook():
    plugins = build_plugins()
    names = plugins.stages.names()
    for expected in ("sim_patch", "calibrate", "iir_lowpass", "median", "record", "mcap_replay", "rerun"):
        assert expected in names
        assert plugins.stages.owner(expected) == "builtin"
    impls = [plugins.manager.get_name(i.plugin) for i in plugins.manager.hook.tactoflow_register_stages.get_hookimpls()]
    assert "builtin" in impls


def test_plugins_cli_lists_declarations_as_json():
    proc = cli("plugins", "--json", check=True)
    doc = json.loads(proc.stdout)
    by_name = {s["name"]: s for s in doc["stages"]}
    lp = by_name["iir_lowpass"]
    assert lp["kind"] == "filter"
    assert lp["inputs"] == [{"name": "in", "type_name": "tactoflow.TactileFrame", "description": "tactile frames"}]
    cutoff = next(p for p in lp["params"] if p["name"] == "cutoff_hz")
    assert cutoff["live"] is True and cutoff["default"] == 10.0 and cutoff["type"] == "float"
    assert "tactoflow.RawFrame" in doc["messages"]


def test_plugins_third_party_package_runs_in_a_pipeline(tmp_path, example_site):
    pipe = write(tmp_path / "p.yaml", textwrap.dedent("""\
        name: ext
        stages:
          - id: patch
            plugin: sim_patch
            params: {frames: 80, realtime: false}
            outputs: {raw: raw}
          - id: calib
            plugin: calibrate
            params: {baseline_frames: 5}
            inputs: {raw: {topic: raw, policy: block}}
            outputs: {out: calibrated}
          - id: scale
            plugin: example_scale
            params: {factor: 3.0}
            inputs: {in: {topic: calibrated, policy: block}}
            outputs: {out: scaled}
          - id: rec
            plugin: record
            params: {path: out.mcap}
            inputs: {scaled: {topic: scaled, policy: block}}
        """))
    env = {"PYTHONPATH": str(example_site)}
    listed = json.loads(cli("plugins", "--json", env=env, check=True).stdout)
    ex = next(s for s in listed["stages"] if s["name"] == "example_scale")
    assert ex["plugin"] == "example"
    proc = cli("run", str(pipe), "--listen", "tcp/127.0.0.1:0", "--json", "--status-interval", "0", cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)
    assert stats["stages"]["scale"]["processed"] == 75
    assert stats["stages"]["rec"]["counters"]["recorded"] == 75

    blocked = cli("validate", str(pipe), env={**env, "TACTOFLOW_BLOCK_PLUGINS": "example"})
    assert blocked.returncode == 2 and "unknown plugin 'example_scale'" in blocked.stderr
    no_auto = cli("validate", str(pipe), env={**env, "TACTOFLOW_DISABLE_PLUGIN_AUTOLOAD": "1"})
    assert no_auto.returncode == 2 and "unknown plugin 'example_scale'" in no_auto.stderr
    chosen = cli("validate", str(pipe), env={**env, "TACTOFLOW_DISABLE_PLUGIN_AUTOLOAD": "1", "TACTOFLOW_PLUGINS": "example"})
    assert chosen.returncode == 0, chosen.stderr


class _Dup(Stage):
    name = "median"
    kind = Kind.FILTER
    inputs = (Port("in", "tactoflow.TactileFrame", ""),)


class _DupPlugin:
    __name__ = "dupplugin"

    @tactoflow.hookimpl
    def tactoflow_register_stages(self, registry):
        registry.add(_Dup)


def test_plugins_duplicate_stage_name_names_both_plugins():
    with pytest.raises(TactoflowError, match="'median' is registered by both plugin .* and plugin"):
        build_plugins(extra=[_DupPlugin()])


def test_plugins_bad_kind_is_refused():
    class Bad(Stage):
        name = "bad"
        kind = "transformer"

    class P:
        @tactoflow.hookimpl
        def tactoflow_register_stages(self, registry):
            registry.add(Bad)

    with pytest.raises(TactoflowError, match="kind 'transformer'"):
        build_plugins(extra=[P()])


def test_plugins_third_party_verb_runs_and_is_listed(example_site):
    env = {"PYTHONPATH": str(example_site)}
    assert cli("example-hello", "lab", env=env, check=True).stdout == "hello from tactoflow-example, lab\n"
    assert cli("-v", "example-hello", env=env, check=True).stdout == "hello from tactoflow-example, world\n"
    assert "example-hello" in cli("--help", env=env, check=True).stdout


PROBE = """\
import sys
from tactoflow.cli import main
rc = main(sys.argv[1:])
print("plugins loaded" if "tactoflow.plugins" in sys.modules else "plugins not loaded", rc)
"""


def test_plugins_builtin_verb_does_not_load_the_plugins(tmp_path, example_site):
    """`tactoflow inspect` / `top` start without importing every plugin (scipy, numba, the renderer)."""
    probe = write(tmp_path / "probe.py", PROBE)

    def run(*args: str) -> list[str]:
        env = {**os.environ, "PYTHONPATH": str(example_site)}
        return subprocess.run([sys.executable, str(probe), *args], capture_output=True, text=True, timeout=120,
                              env=env).stdout.splitlines()

    assert run("inspect", str(tmp_path / "none.mcap")) == ["plugins not loaded 2"]
    assert run("example-hello") == ["hello from tactoflow-example, world", "plugins loaded 0"]
