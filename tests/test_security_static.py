"""Nothing a pipeline, a checkpoint or a calibration file holds is executed.

YAML is safe-loaded (a python tag is refused, not run); calibration files and checkpoints
are JSON / safetensors, so a pickle handed in their place is rejected without being
unpickled; and a scan of the sources finds no pickle, eval/exec, shell or unsafe loader.
"""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest

from tactoflow.errors import TactoflowError
from tactoflow.pipeline import PipelineError, load_pipeline

from .helpers import REPO_ROOT, write

SOURCES = sorted([*(REPO_ROOT / "tactoflow").rglob("*.py"), *(REPO_ROOT / "plugins").rglob("*.py")])


class _Marker:
    """Unpickling this creates a file: proof that a loader ran pickle."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


@pytest.mark.parametrize("tag", [
    "!!python/object/apply:builtins.open ['{marker}', 'w']",
    "!!python/object/new:builtins.open ['{marker}', 'w']",
    "!!python/name:os.system",
], ids=["apply", "new", "name"])
def test_security_pipeline_yaml_tags_are_refused_not_run(tmp_path, tag):
    marker = tmp_path / "ran"
    pipe = write(tmp_path / "evil.yaml", "name: evil\nstages:\n  - id: p\n    plugin: sim_patch\n"
                                         f"    params: {{seed: {tag.format(marker=marker)}}}\n    outputs: {{raw: raw}}\n")
    with pytest.raises(PipelineError) as e:
        load_pipeline(pipe)
    assert str(e.value).startswith(f"{pipe}:5: YAML syntax error")
    assert not marker.exists()


def test_security_calibration_file_is_never_unpickled(tmp_path):
    from tactoflow.stages.filters import load_calibration

    marker = tmp_path / "ran"
    bad = tmp_path / "calib.json"
    bad.write_bytes(pickle.dumps(_Marker(marker)))
    with pytest.raises(TactoflowError) as e:
        load_calibration(str(bad))
    assert "not valid JSON" in str(e.value) and not marker.exists()


def test_security_checkpoint_is_never_unpickled(tmp_path):
    pytest.importorskip("torch")
    from tactoflow.learn.checkpoint import load_checkpoint

    marker = tmp_path / "ran"
    (tmp_path / "model.safetensors").write_bytes(pickle.dumps(_Marker(marker)))
    (tmp_path / "model.json").write_text('{"format": "tactoflow-deformer", "version": 1}')
    with pytest.raises(TactoflowError):
        load_checkpoint(tmp_path / "model")
    # a torch-style pickle checkpoint under its usual name is not even looked at
    (tmp_path / "model.pt").write_bytes(pickle.dumps(_Marker(marker)))
    with pytest.raises(TactoflowError):
        load_checkpoint(tmp_path / "model.pt")
    assert not marker.exists()


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else (f.id if isinstance(f, ast.Name) else "")
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else ""
            yield node, owner, name


@pytest.mark.parametrize("path", SOURCES, ids=[str(p.relative_to(REPO_ROOT)) for p in SOURCES])
def test_security_source_runs_no_pickle_eval_or_shell(path):
    tree = ast.parse(path.read_text(), str(path))
    problems = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            if any(n.split(".")[0] in ("pickle", "cPickle", "dill", "shelve", "marshal") for n in names):
                problems.append(f"line {node.lineno}: imports a pickle-like module")
    for call, owner, name in _calls(tree):
        kw = {k.arg: k.value for k in call.keywords}
        where = f"line {call.lineno}: {owner + '.' if owner else ''}{name}()"
        if name in ("eval", "exec") and isinstance(call.func, ast.Name):
            problems.append(f"{where} runs code from a string")
        if (owner, name) in (("os", "system"), ("os", "popen")) or name in ("getoutput", "getstatusoutput"):
            problems.append(f"{where} runs a shell")
        if "shell" in kw and not (isinstance(kw["shell"], ast.Constant) and kw["shell"].value is False):
            problems.append(f"{where} with shell=")
        if owner == "subprocess" and call.args and not isinstance(call.args[0], (ast.List, ast.Tuple)):
            problems.append(f"{where}: the command must be an argument list, not a string")
        if owner == "yaml" and name in ("load", "load_all", "unsafe_load", "full_load"):
            loader = kw.get("Loader")
            if not (isinstance(loader, ast.Name) and loader.id in ("_Loader", "SafeLoader", "CSafeLoader")):
                problems.append(f"{where} without a safe loader")
        if owner == "torch" and name == "load":
            wo = kw.get("weights_only")
            if not (isinstance(wo, ast.Constant) and wo.value is True):
                problems.append(f"{where} without weights_only=True")
        if owner == "np" and name == "load":
            ap = kw.get("allow_pickle")
            if not (isinstance(ap, ast.Constant) and ap.value is False):
                problems.append(f"{where} without allow_pickle=False")
    assert not problems, f"{path.relative_to(REPO_ROOT)}: " + "; ".join(problems)


def test_security_pipeline_yaml_loader_is_a_safe_loader():
    import yaml

    from tactoflow.pipeline import _Loader

    assert issubclass(_Loader, yaml.SafeLoader)
