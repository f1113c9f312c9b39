"""Loopback only by default: no socket of a running pipeline listens beyond 127.0.0.1 (checked with `ss`)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import textwrap
import time

import pytest

from tactoflow.pipeline import PipelineError, parse_pipeline
from tactoflow.transport import Transport

from .helpers import free_port, popen_cli, wait_running, write

needs_ss = pytest.mark.skipif(shutil.which("ss") is None, reason="needs `ss` (iproute2)")


def _listening(pids: set[int]) -> list[tuple[str, str]]:
    """(protocol, local address) of every listening TCP socket and bound UDP socket of these processes."""
    out = subprocess.run(["ss", "-H", "-l", "-n", "-p", "-t", "-u"], capture_output=True, text=True, check=True).stdout
    found = []
    for line in out.splitlines():
        owners = {int(p) for p in re.findall(r"pid=(\d+)", line)}
        if owners & pids:
            cols = line.split()
            found.append((cols[0], cols[4]))
    return found


@needs_ss
def test_security_pipeline_processes_listen_on_loopback_only(tmp_path):
    port = free_port()
    pipe = write(tmp_path / "two.yaml", textwrap.dedent(f"""\
        name: lo{port}
        zenoh: {{hub: sink, listen: tcp/127.0.0.1:{port}}}
        stages:
          - {{id: patch, node: sense, plugin: sim_patch, params: {{rate_hz: 200}}, outputs: {{raw: raw}}}}
          - {{id: calib, node: sink, plugin: calibrate, inputs: {{raw: raw}}, outputs: {{out: tactile}}}}
          - {{id: rec, node: sink, plugin: record, params: {{path: lo.mcap}}, inputs: [tactile]}}
        """))
    # the nodes run until stopped: on a loaded machine start-up alone can take longer than a fixed wait
    sink = popen_cli("run", str(pipe), "--node", "sink", "--duration", "300", "--status-interval", "0", cwd=tmp_path)
    sense = popen_cli("run", str(pipe), "--node", "sense", "--duration", "300", "--status-interval", "0", cwd=tmp_path)
    client = Transport.client(f"lo{port}", [f"tcp/127.0.0.1:{port}"])  # what `tactoflow top` / `param` open
    try:
        wait_running(client, "sink", sink, timeout=90)
        wait_running(client, "sense", sense, timeout=90)
        time.sleep(0.5)
        sockets = _listening({sink.pid, sense.pid, os.getpid()})
    finally:
        client.close()
        for p in (sense, sink):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in (sense, sink):
            p.communicate(timeout=60)
    assert sense.returncode == 0 and sink.returncode == 0
    # the hub's listener, the other node's ephemeral one; the CLI client listens on nothing
    tcp = [addr for proto, addr in sockets if proto == "tcp"]
    assert f"127.0.0.1:{port}" in tcp and len(tcp) == 2, sockets
    assert all(addr.startswith("127.0.0.1:") for _, addr in sockets), sockets
    assert not [a for p, a in _listening({os.getpid()}) if p == "tcp"]


def _pipeline(zenoh: str) -> str:
    return (f"name: x\nzenoh: {zenoh}\nstages:\n  - {{id: p, plugin: sim_patch, outputs: {{raw: raw}}}}\n"
            "  - {id: r, plugin: record, params: {path: x.mcap}, inputs: [raw]}\n")


@pytest.mark.parametrize("zenoh", [
    "{listen: tcp/0.0.0.0:7447}",
    "{connect: tcp/192.168.1.20:7447}",
    "{listen: 'tcp/[::]:7447'}",
    "{nodes: {main: {listen: tcp/10.0.0.2:7448}}}",
], ids=["any-address", "other-host", "ipv6-any", "per-node"])
def test_security_endpoint_beyond_loopback_needs_authentication(zenoh):
    with pytest.raises(PipelineError) as e:
        parse_pipeline(_pipeline(zenoh), "x.yaml")
    assert str(e.value).startswith("x.yaml:2:") and "leaves loopback without authentication" in str(e.value)
    assert "configure zenoh.tls" in str(e.value)


def test_security_endpoint_beyond_loopback_accepted_when_explicit(tmp_path):
    users = write(tmp_path / "users.txt", "main:pw\n")
    spec = parse_pipeline(_pipeline(f"{{listen: tcp/0.0.0.0:7447, auth: {{dictionary_file: {users}}}}}"), "x.yaml")
    assert spec.zenoh.listen == ["tcp/0.0.0.0:7447"]
    spec = parse_pipeline(_pipeline("{listen: tcp/0.0.0.0:7447, insecure: true}"), "x.yaml")
    assert spec.zenoh.listen == ["tcp/0.0.0.0:7447"]
    # loopback is the default, and any 127.0.0.0/8 address counts as loopback
    assert parse_pipeline(_pipeline("{listen: tcp/127.0.0.2:7447}"), "x.yaml").zenoh.listen == ["tcp/127.0.0.2:7447"]
    assert parse_pipeline(_pipeline("{}").replace("zenoh: {}\n", ""), "x.yaml").zenoh.listen == ["tcp/127.0.0.1:7447"]
