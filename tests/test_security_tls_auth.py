"""TLS with mutual authentication, user/password authentication and generated access control, on loopback.

Certificates are generated here with the ``openssl`` command line (a CA, one certificate
per node with CN = node name and SAN 127.0.0.1, and a second, untrusted CA); a node with
a certificate or password the hub does not accept is refused, and the refusal is logged.
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import textwrap
import time
from pathlib import Path

import pytest

from tactoflow.messages import RawFrame
from tactoflow.pipeline import parse_pipeline
from tactoflow.recording import inspect_file
from tactoflow.transport import Transport, acl_config

from .helpers import free_port, popen_cli, write

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command line")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
             "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _cert(d: Path, name: str, ca: str, out: str | None = None) -> None:
    out = out or name
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{out}.key", "-out", f"{out}.csr", "-subj", f"/CN={name}", cwd=d)
    (d / f"{out}.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                                  "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", f"{out}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{out}.pem", "-days", "2", "-extfile", f"{out}.ext", cwd=d)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    _ca(d, "ca")
    _ca(d, "rogue_ca")
    for node in ("hub", "edge"):
        _cert(d, node, "ca")
    (d / "rogue").mkdir()
    _cert(d, "edge", "rogue_ca", out="rogue/edge")  # the right name, signed by a CA nobody trusts
    return d


def _yaml(port: int, proto: str, security: str, frames: int = 300) -> str:
    """A two-node pipeline (a patch on 'edge', the recorder on 'hub'); ``security`` goes under ``zenoh:``."""
    return (f"name: sec{port}\nzenoh:\n  hub: hub\n  listen: {proto}/127.0.0.1:{port}\n"
            + textwrap.indent(security, "  ")
            + textwrap.dedent(f"""\
                stages:
                  - {{id: patch, node: edge, plugin: sim_patch, params: {{frames: {frames}, rate_hz: 500}}, outputs: {{raw: raw}}}}
                  - id: rec
                    node: hub
                    plugin: record
                    params: {{path: sec.mcap}}
                    inputs: {{raw: {{topic: raw, queue: 1000, policy: block}}}}
                """))


def _run_pair(tmp_path: Path, hub_yaml: str, edge_yaml: str, *, hub_s: float = 9, edge_s: float = 5) -> tuple[str, str, dict]:
    hub_file = write(tmp_path / "hub.yaml", hub_yaml)
    edge_file = write(tmp_path / "edge.yaml", edge_yaml)
    hub = popen_cli("run", str(hub_file), "--node", "hub", "--duration", str(hub_s), "--status-interval", "0", cwd=tmp_path)
    time.sleep(1.0)
    edge = popen_cli("run", str(edge_file), "--node", "edge", "--duration", str(edge_s), "--status-interval", "0", cwd=tmp_path)
    edge_out, edge_err = edge.communicate(timeout=60)
    hub_out, hub_err = hub.communicate(timeout=60)
    assert hub.returncode == 0, hub_err
    # Zenoh's own (Rust) log lines go to stderr with tactoflow's (the CLI keeps fd 1 off stdout)
    assert "zenoh" not in hub_out + edge_out, hub_out + edge_out
    counts = {t["topic"]: t["count"] for t in inspect_file(tmp_path / "sec.mcap")["topics"]}
    return hub_err, edge_err, counts


TLS = """\
tls:
  root_ca: {d}/ca.pem
  cert: {d}/{{node}}.pem
  key: {d}/{{node}}.key
  mutual: true
"""


def test_security_mutual_tls_connects_nodes_with_trusted_certificates(tmp_path, certs):
    port = free_port()
    text = _yaml(port, "tls", TLS.format(d=certs))
    _, edge_err, counts = _run_pair(tmp_path, text, text)
    assert counts == {"raw": 300}, edge_err


def test_security_wrong_certificate_is_refused_and_logged(tmp_path, certs):
    port = free_port()
    good = _yaml(port, "tls", TLS.format(d=certs))
    rogue = _yaml(port, "tls", TLS.format(d=certs).replace(f"{certs}/{{node}}", f"{certs}/rogue/{{node}}"))
    hub_err, edge_err, counts = _run_pair(tmp_path, good, rogue)
    assert counts == {"raw": 0}
    assert "invalid peer certificate" in hub_err  # the hub logs whom it refused (Zenoh's TLS layer)
    assert "has not joined the hub" in edge_err and "wrong certificate or password" in edge_err


def test_security_tls_without_client_certificate_is_refused(tmp_path, certs):
    """mutual: the hub demands a client certificate; a node that presents none gets nothing through."""
    port = free_port()
    good = _yaml(port, "tls", TLS.format(d=certs))
    # the edge trusts the CA but its client side presents a certificate of the rogue CA
    rogue = _yaml(port, "tls", TLS.format(d=certs) + f"  client_cert: {certs}/rogue/edge.pem\n  client_key: {certs}/rogue/edge.key\n")
    hub_err, edge_err, counts = _run_pair(tmp_path, good, rogue)
    assert counts == {"raw": 0} and "has not joined the hub" in edge_err


AUTH = """\
auth:
  dictionary_file: {users}
"""


def _users(tmp_path: Path) -> Path:
    return write(tmp_path / "users.txt", "hub:hub-secret\nedge:edge-secret\n")


def test_security_user_password_authentication_connects(tmp_path):
    port = free_port()
    text = _yaml(port, "tcp", AUTH.format(users=_users(tmp_path)))
    _, edge_err, counts = _run_pair(tmp_path, text, text)
    assert counts == {"raw": 300}, edge_err


def test_security_wrong_password_is_refused_and_logged(tmp_path):
    port = free_port()
    users = _users(tmp_path)
    good = _yaml(port, "tcp", AUTH.format(users=users))
    rogue = _yaml(port, "tcp", AUTH.format(users=users) + "  password: guessed\n")
    _, edge_err, counts = _run_pair(tmp_path, good, rogue)
    assert counts == {"raw": 0}
    assert "has not joined the hub" in edge_err and "wrong certificate or password" in edge_err


def test_security_access_control_lets_a_node_put_only_its_own_topics(tmp_path):
    """An authenticated node ('edge') that tries to publish a topic of another node is denied by the hub."""
    port = free_port()
    users = write(tmp_path / "users.txt", "hub:hub-secret\nedge:edge-secret\nedge2:edge2-secret\n")
    text = textwrap.dedent(f"""\
        name: acl{port}
        zenoh:
          hub: hub
          listen: tcp/127.0.0.1:{port}
          auth: {{dictionary_file: {users}}}
          access_control: true
        stages:
          - {{id: p0, node: edge, plugin: sim_patch, params: {{patch_id: 0}}, outputs: {{raw: raw0}}}}
          - {{id: p1, node: edge2, plugin: sim_patch, params: {{patch_id: 1}}, outputs: {{raw: raw1}}}}
          - id: rec
            node: hub
            plugin: record
            params: {{path: acl.mcap}}
            inputs: {{raw0: {{topic: raw0, queue: 1000, policy: block}}, raw1: {{topic: raw1, queue: 1000, policy: block}}}}
        """)
    pipe = write(tmp_path / "acl.yaml", text)
    spec = parse_pipeline(text, str(pipe))
    acl = acl_config(spec, "hub")
    assert {r["id"]: r["key_exprs"] for r in acl["rules"]} == {
        "not-edge": [f"tactoflow/@v1/acl{port}/raw1"], "not-edge2": [f"tactoflow/@v1/acl{port}/raw0"]}
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {"edge": ["edge"], "edge2": ["edge2"]}

    hub = popen_cli("run", str(pipe), "--node", "hub", "--duration", "8", "--status-interval", "0", cwd=tmp_path)
    time.sleep(1.5)
    # the rogue: node edge's credentials, publishing its own topic and edge2's
    edge = Transport(spec, hub=False, node="edge")
    try:
        own, foreign = edge.publisher("raw0"), edge.publisher("raw1")
        assert not edge.wait_for_subscribers(["raw0", "raw1"], 5.0)
        for i in range(50):
            frame = RawFrame(patch_id=1, seq=i, device_time_us=i, host_time_ns=time.time_ns(),
                             adc=__import__("numpy").zeros((10, 10), "uint16"))
            own(frame.encode())
            foreign(frame.encode())
            time.sleep(0.002)
        time.sleep(0.5)
    finally:
        edge.close()
    _, err = hub.communicate(timeout=60)
    assert hub.returncode == 0, err
    counts = {t["topic"]: t["count"] for t in inspect_file(tmp_path / "acl.mcap")["topics"]}
    assert counts == {"raw0": 50, "raw1": 0}


@pytest.mark.parametrize("block,fix", [
    ("tls: {cert: a.pem}", "zenoh.tls needs root_ca"),
    ("tls: {root_ca: ca.pem, certificate: a.pem}", "zenoh.tls: unknown key 'certificate'"),
    ("auth: {user: a, password: b}", "zenoh.auth needs dictionary_file"),
    ("access_control: true", "zenoh.access_control needs to know who is who"),
], ids=["tls-no-ca", "tls-typo", "auth-no-dictionary", "acl-no-identity"])
def test_security_bad_security_block_names_the_fix(block, fix):
    from tactoflow.pipeline import PipelineError

    with pytest.raises(PipelineError) as e:
        parse_pipeline(f"name: x\nzenoh:\n  {block}\nstages:\n  - {{id: p, plugin: sim_patch, outputs: {{raw: raw}}}}\n"
                       "  - {id: r, plugin: record, params: {path: x.mcap}, inputs: [raw]}\n", "x.yaml")
    assert str(e.value).startswith("x.yaml:3:") and fix in str(e.value)


def test_security_missing_certificate_file_names_the_node_and_path(tmp_path, certs):
    from tactoflow.errors import TactoflowError
    from tactoflow.transport import _security_config

    with pytest.raises(TactoflowError) as e:
        _security_config({"tls": {"root_ca": str(certs / "ca.pem"), "cert": str(tmp_path / "{node}.pem")}}, "edge")
    assert f"file {tmp_path}/edge.pem not found (node 'edge')" in str(e.value)


def test_security_cli_tools_join_a_tls_pipeline_with_pipeline_file(tmp_path, certs):
    """`top`, `param` and `replay` take the hub endpoint and the tls block from --pipeline-file."""
    import numpy as np

    from tactoflow.recording import Recorder

    from .helpers import cli

    port = free_port()
    pipe = write(tmp_path / "p.yaml", _yaml(port, "tls", TLS.format(d=certs)))
    src = tmp_path / "src.mcap"
    rec = Recorder(src)
    rec.add_topic("raw", RawFrame)
    for i in range(40):
        f = RawFrame(patch_id=0, seq=i, device_time_us=i, host_time_ns=1_000_000_000 + i * 2_000_000,
                     adc=np.full((10, 10), i, np.uint16))
        rec.write("raw", f.encode(), f.host_time_ns)
    rec.close()
    hub = popen_cli("run", str(pipe), "--node", "hub", "--duration", "300", "--status-interval", "0", cwd=tmp_path)
    try:
        deadline = time.monotonic() + 90  # the hub's start-up takes seconds on a loaded machine
        while True:
            top = cli("top", "--once", "--pipeline-file", str(pipe), "--timeout", "8", cwd=tmp_path)
            running = any(line.split()[:3] == ["hub", "rec", "running"] for line in top.stdout.splitlines())
            if running or time.monotonic() > deadline or hub.poll() is not None:
                break
            time.sleep(0.5)
        assert top.returncode == 0, top.stderr
        assert running, top.stdout
        got = cli("param", "get", "rec.path", "--pipeline-file", str(pipe), "--timeout", "8", cwd=tmp_path)
        assert got.returncode == 0 and got.stdout.strip() == 'rec.path = "sec.mcap"', got.stdout + got.stderr
        sent = cli("replay", str(src), "--pipeline-file", str(pipe), "--as", "edge", "--rate", "0", "--warmup", "1.0",
                   cwd=tmp_path)
        assert sent.returncode == 0 and "replayed 40 messages" in sent.stderr, sent.stderr
        # without the file the tools speak plain TCP to a TLS endpoint: nobody answers
        plain = cli("top", "--once", "--connect", f"tls/127.0.0.1:{port}", "--pipeline", f"sec{port}",
                    "--timeout", "2", cwd=tmp_path)
        assert plain.returncode == 2 and "answered" in plain.stderr
        bad = cli("top", "--once", "--pipeline-file", str(pipe), "--as", "nobody", cwd=tmp_path)
        assert bad.returncode == 2 and "has no node 'nobody'" in bad.stderr
    finally:
        hub.send_signal(signal.SIGINT)  # done: finalise the recording
        _, err = hub.communicate(timeout=60)
    assert hub.returncode == 0, err
    counts = {t["topic"]: t["count"] for t in inspect_file(tmp_path / "sec.mcap")["topics"]}
    assert counts == {"raw": 40}
