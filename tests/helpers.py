"""Helpers shared by the runtime tests: free ports, running the CLI, temp pipelines."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def load_script(path: Path):
    """A script that is not a package module (benchmarks/*.py), imported from its file."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(*args: str, cwd: str | os.PathLike | None = None, env: dict | None = None, timeout: float = 120,
        check: bool = False) -> subprocess.CompletedProcess:
    """Run `python -m tactoflow.cli ARGS` and capture its output."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    proc = subprocess.run([sys.executable, "-m", "tactoflow.cli", *args], cwd=cwd, env=full_env,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"tactoflow {' '.join(args)} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def popen_cli(*args: str, cwd=None, env: dict | None = None) -> subprocess.Popen:
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.Popen([sys.executable, "-m", "tactoflow.cli", *args], cwd=cwd, env=full_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def wait_running(client, node: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Until every stage of ``node`` reports running over ``client`` (a Transport), or its process exits."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        replies = client.get(f"@stats/{node}", timeout=2.0)
        if replies and all(s["state"] == "running" for s in json.loads(replies[0][1])["stages"].values()):
            return
        time.sleep(0.2)
    raise AssertionError(f"{node} did not start running within {timeout} s (exit code {proc.poll()})")
