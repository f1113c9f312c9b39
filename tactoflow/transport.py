"""The only module that imports zenoh.

One Zenoh peer session per process. By default everything stays on loopback: the hub
node's process listens on ``zenoh.listen`` (``tcp/127.0.0.1:7447``), every other process
connects to it and listens on an ephemeral loopback port, multicast scouting is off, and
peers find each other through the hub (gossip). Other endpoints are used only when the
pipeline names them.

Keys: ``tactoflow/@v1/<pipeline>/<topic>`` for data, and under the same prefix
``@param/<stage>/<name>`` (queryables for live parameters), ``@stats/<node>`` (health),
``@alive/<node>/<stage>`` (liveliness tokens).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import zenoh

from tactoflow.errors import TactoflowError
from tactoflow.pipeline import KEY_PREFIX, PipelineSpec, check_endpoint

_log_started = False
#: Zenoh's own log: errors, plus the TLS layer's warnings (a refused certificate is logged there)
_LOG_FILTER = "error,zenoh_link_tls=warn"


def _init_log() -> None:
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or(_LOG_FILTER)
        _log_started = True


RX_SPARE_WORKERS = 2  # Zenoh's default rx pool: what links that never block share
_rx_opened = False


def reserve_rx_workers(blocking_links: int) -> int | None:
    """Size Zenoh's receive thread pool so that ``blocking_links`` blocked links cannot stall the others.

    A ``policy: block`` input that is full makes its subscriber callback wait, and the
    callback runs on one of Zenoh's rx worker threads (2 by default, per process): with
    two links waiting, every other link of the process stops being read, so its stats
    and clock queries go unanswered and liveliness is not seen (measured: a hub with
    three blocked links answered no query in 3 s; with 6 workers, each at once). One
    worker per link that may block, plus the default two, keeps the rest live. Takes
    effect only before the process's first Zenoh session (``ZENOH_RUNTIME`` is read
    once); a ``ZENOH_RUNTIME`` set by the user is left alone. Returns the workers set, or None.
    """
    global _rx_opened
    if _rx_opened or blocking_links <= 0 or "ZENOH_RUNTIME" in os.environ:
        return None
    workers = RX_SPARE_WORKERS + blocking_links
    os.environ["ZENOH_RUNTIME"] = f"(rx: (worker_threads: {workers}))"
    return workers


def _is_wild(key_expr: str) -> bool:
    return "*" in key_expr or "$" in key_expr


def _open(conf: zenoh.Config) -> Any:
    global _rx_opened
    session = zenoh.open(conf)
    _rx_opened = True
    return session


@contextlib.contextmanager
def zenoh_log_to_stderr() -> Any:
    """While open, what is written to file descriptor 1 goes to stderr; Python's ``sys.stdout`` still reaches stdout.

    Zenoh's (Rust) logger writes its lines to fd 1 and its Python API offers no other
    target, so a CLI verb whose stdout is machine-read (``tactoflow run --json``) would
    get log lines mixed into its JSON. The CLI wraps every verb that opens Zenoh in
    this: fd 1 is pointed at stderr, and ``sys.stdout`` (when it is the process's real
    stdout, not a test's capture) is re-opened on a duplicate of the original fd 1.
    Both are restored on exit.
    """
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):
        yield  # no usable fd 1 (closed stdout): nothing to protect
        return
    rebind = sys.stdout is sys.__stdout__ and _fileno(sys.stdout) == 1
    old_stdout = sys.stdout
    try:
        os.dup2(2, 1)
        if rebind:
            sys.stdout = open(os.dup(saved), "w", buffering=1, encoding=old_stdout.encoding,  # noqa: SIM115
                              errors=old_stdout.errors)
        yield
    finally:
        if rebind:
            try:
                sys.stdout.flush()
            finally:
                sys.stdout.close()
                sys.stdout = old_stdout
        else:
            sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _fileno(stream: Any) -> int:
    try:
        return stream.fileno()
    except (OSError, ValueError, AttributeError):
        return -1


def make_config(listen: list[str], connect: list[str], extra: dict | None = None, *, lease_ms: int = 1000,
                keep_alive: int = 4) -> zenoh.Config:
    """A peer configuration: explicit endpoints, no multicast scouting, a short lease."""
    for e in listen:
        check_endpoint(e, "listen")
    for e in connect:
        check_endpoint(e, "connect")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # keep retrying a hub that is not up yet instead of failing at open
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    # a dead or frozen peer is dropped after one lease without traffic (keep-alives every lease/keep_alive)
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    conf.insert_json5("transport/link/tx/keep_alive", str(int(keep_alive)))
    for key, value in (extra or {}).items():
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise TactoflowError(f"zenoh refused configuration key {key}: {e}") from None
    return conf


def _node_path(value: Any, node: str, what: str) -> str:
    """A file named in the pipeline, with ``{node}`` replaced by the node name; it must exist."""
    path = str(value).replace("{node}", node)
    if not Path(path).is_file():
        raise TactoflowError(f"zenoh.{what}: file {path} not found (node '{node}'); create it or fix the path")
    return str(Path(path).resolve())


def read_dictionary(path: str) -> dict[str, str]:
    """Zenoh's user/password dictionary: one ``user:password`` a line."""
    out = {}
    for line in Path(path).read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            user, sep, pw = line.partition(":")
            if not sep:
                raise TactoflowError(f"{path}: line {line!r} is not 'user:password'")
            out[user.strip()] = pw.strip()
    return out


def _security_config(spec_extra: dict, node: str = "main") -> dict:
    """Translate the pipeline's ``zenoh.tls`` / ``zenoh.auth`` blocks to Zenoh 1.x configuration keys.

    The keys are those of Zenoh's ``DEFAULT_CONFIG.json5`` (``transport/link/tls/*``,
    ``transport/auth/usrpwd/*``). A peer both listens and connects, so it presents the
    same certificate both ways unless ``client_cert``/``client_key`` say otherwise.
    ``{node}`` in a path or in ``user`` is the node's name (one certificate, one user per node).
    """
    out: dict = {}
    tls = spec_extra.get("tls")  # keys already checked by tactoflow.pipeline (file:line errors)
    if tls:
        mapping = {"root_ca": "root_ca_certificate", "cert": "listen_certificate", "key": "listen_private_key",
                   "client_cert": "connect_certificate", "client_key": "connect_private_key"}
        for k, v in tls.items():
            if k == "mutual":
                out["transport/link/tls/enable_mtls"] = bool(v)
            elif k == "verify_name":
                out["transport/link/tls/verify_name_on_connect"] = bool(v)
            else:
                out[f"transport/link/tls/{mapping[k]}"] = _node_path(v, node, f"tls.{k}")
        if "cert" in tls and "client_cert" not in tls:
            out["transport/link/tls/connect_certificate"] = out["transport/link/tls/listen_certificate"]
        if "key" in tls and "client_key" not in tls:
            out["transport/link/tls/connect_private_key"] = out["transport/link/tls/listen_private_key"]
    auth = spec_extra.get("auth")
    if auth:
        user = str(auth.get("user", "{node}")).replace("{node}", node)
        out["transport/auth/usrpwd/user"] = user
        if "dictionary_file" in auth:
            dict_path = _node_path(auth["dictionary_file"], node, "auth.dictionary_file")
            out["transport/auth/usrpwd/dictionary_file"] = dict_path
        if "password" in auth:
            out["transport/auth/usrpwd/password"] = str(auth["password"])
        elif "dictionary_file" in auth:
            users = read_dictionary(out["transport/auth/usrpwd/dictionary_file"])
            if user not in users:
                raise TactoflowError(f"zenoh.auth: user '{user}' (node '{node}') is not in {auth['dictionary_file']}; "
                                     "add a line 'user:password' for it")
            out["transport/auth/usrpwd/password"] = users[user]
        else:
            raise TactoflowError("zenoh.auth needs 'password' or a 'dictionary_file' that holds this node's password")
    return out


def node_identity(spec: PipelineSpec, node: str) -> dict:
    """How the other nodes recognise ``node``: its user name (auth) or certificate CN (mutual TLS)."""
    auth = spec.zenoh.extra.get("auth")
    if auth:
        return {"usernames": [str(auth.get("user", "{node}")).replace("{node}", node)]}
    return {"cert_common_names": [node]}


def acl_config(spec: PipelineSpec, node: str) -> dict:
    """Zenoh access control for ``node``'s session, generated from the pipeline.

    Every other node may put (and delete) only the data keys of the topics its own
    stages output; puts from it on any other topic of the pipeline are denied at
    ingress. Everything else (subscriptions, queries, liveliness) stays allowed.
    """
    prefix = f"{KEY_PREFIX}/{spec.name}"
    produced: dict[str, set[str]] = {n: set() for n in spec.nodes}
    for s in spec.stages:
        produced[s.node].update(s.outputs.values())
    all_topics = set(spec.topics)
    rules, subjects, policies = [], [], []
    for other in spec.nodes:
        if other == node:
            continue
        foreign = sorted(all_topics - produced[other])
        if not foreign:
            continue
        rules.append({"id": f"not-{other}", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
                      "key_exprs": [f"{prefix}/{t}" for t in foreign]})
        subjects.append({"id": other, **node_identity(spec, other)})
        policies.append({"id": f"only-own-topics-{other}", "rules": [f"not-{other}"], "subjects": [other]})
    return {"enabled": True, "default_permission": "allow", "rules": rules, "subjects": subjects, "policies": policies}


class Transport:
    """A Zenoh session scoped to one pipeline's key prefix."""

    def __init__(self, spec: PipelineSpec, *, hub: bool, listen: list[str] | None = None, node: str | None = None,
                 blocking_links: int = 0):
        _init_log()
        self.rx_workers = reserve_rx_workers(blocking_links)
        self.prefix = f"{KEY_PREFIX}/{spec.name}"
        self.node = node or spec.zenoh.hub
        hub_listen = list(listen or spec.zenoh.listen)
        if hub:
            lst, con = hub_listen, list(spec.zenoh.connect)
        else:
            # listen where the pipeline says (multi-host), else on an ephemeral loopback port of the hub's protocol
            proto = hub_listen[0].split("/", 1)[0] if hub_listen else "tcp"
            lst = list(spec.zenoh.node_listen.get(self.node) or [f"{proto}/127.0.0.1:0"])
            con = hub_listen + list(spec.zenoh.connect)
        self.endpoints = {"listen": lst, "connect": con}
        self.hub = hub
        extra = _security_config(spec.zenoh.extra, self.node)
        if spec.zenoh.extra.get("access_control"):
            acl = acl_config(spec, self.node)
            if acl["rules"]:
                extra["access_control"] = acl
        self.security = sorted(k.rsplit("/", 1)[-1] for k in extra)
        try:
            self.session = _open(make_config(lst, con, extra, lease_ms=spec.zenoh.lease_ms,
                                             keep_alive=spec.zenoh.keep_alive))
        except zenoh.ZError as e:
            raise TactoflowError(
                f"zenoh could not open a session listening on {lst} (is another pipeline using the port?): {e}; "
                "pass --listen tcp/127.0.0.1:PORT or set zenoh.listen in the pipeline") from None
        self._closed = False
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}

    @classmethod
    def client(cls, name: str, connect: list[str], *, security: dict | None = None) -> "Transport":
        """A session for CLI tools (param, replay, top) that joins a running pipeline.

        ``security``: Zenoh configuration keys from :meth:`client_for` (tls / auth of the pipeline).
        """
        _init_log()
        self = cls.__new__(cls)
        self.prefix = f"{KEY_PREFIX}/{name}"
        self.endpoints = {"listen": [], "connect": connect}
        self.hub = False
        self.rx_workers = None
        self.node = None
        self.security = sorted(k.rsplit("/", 1)[-1] for k in (security or {}))
        try:
            self.session = _open(make_config([], connect, security))
        except zenoh.ZError as e:
            raise TactoflowError(f"zenoh could not connect to {connect}: {e}; is the pipeline running?") from None
        self._closed = False
        self._lock = threading.Lock()
        self._entities = []
        self._publishers = {}
        return self

    @classmethod
    def client_for(cls, spec: PipelineSpec, *, identity: str | None = None, connect: list[str] | None = None,
                   name: str | None = None) -> "Transport":
        """A CLI session joining pipeline ``spec``: its hub endpoint and its ``tls`` / ``auth`` blocks.

        The session presents the credentials of node ``identity`` (default: the hub), i.e.
        ``{node}`` in certificate paths and in ``auth.user`` is that name. ``connect``
        overrides the endpoints (default: the hub's ``zenoh.listen``); ``name`` the
        pipeline name (default: the spec's).
        """
        ident = identity or spec.zenoh.hub
        if ident not in spec.nodes:
            raise TactoflowError(f"--as {ident}: pipeline '{spec.name}' has no node '{ident}'; nodes: {', '.join(spec.nodes)}")
        security = _security_config(spec.zenoh.extra, ident)
        return cls.client(name or spec.name, list(connect or spec.zenoh.listen), security=security)

    def key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    def publisher(self, topic: str, *, reliable_block: bool = False) -> Callable[[bytes], None]:
        cc = zenoh.CongestionControl.BLOCK if reliable_block else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(self.key(topic), congestion_control=cc)
        self._entities.append(pub)
        self._publishers[topic] = pub

        def put(payload: bytes) -> None:
            if not self._closed:
                pub.put(payload)
        return put

    def wait_for_subscribers(self, topics: list[str], timeout: float, *, first: bool = False) -> list[str]:
        """Wait until every topic's publisher has a matching subscriber (``first``: until one has);
        return those still unmatched."""
        deadline = time.monotonic() + timeout
        pending = [t for t in topics if t in self._publishers]
        while True:  # looks at least once, so timeout 0 asks without waiting
            before = len(pending)
            pending = [t for t in pending if not self._publishers[t].matching_status.matching]
            if not pending or time.monotonic() >= deadline or (first and len(pending) < before):
                return pending
            time.sleep(0.02)

    def subscribe(self, topic: str, callback: Callable[[bytes], None]) -> None:
        def on_sample(sample: Any) -> None:
            callback(sample.payload.to_bytes())
        self._entities.append(self.session.declare_subscriber(self.key(topic), on_sample))

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        """Subscribe under the pipeline prefix with a key expression (e.g. ``**``)."""
        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr)[len(self.prefix) + 1:], sample.payload.to_bytes())
        self._entities.append(self.session.declare_subscriber(self.key(key_expr), on_sample))

    def queryable(self, key_expr: str, handler: Callable[[str, bytes | None], bytes | None]) -> None:
        """Serve ``key_expr``; ``handler(key_suffix, payload) -> reply bytes``, or None: not this node's to answer.

        The reply's key is concrete: the query's own key when it names one, else this queryable's.
        Replying on a wildcard query's key (``@stats/*``) gave every node's answer that same key,
        and Zenoh's default consolidation keeps one reply per key: a client asking every node
        heard one of them."""
        own = key_expr if not _is_wild(key_expr) else None

        def on_query(query: Any) -> None:
            # the query may name the pipeline with a wildcard: take the suffix after
            # tactoflow/@v1/<pipeline>/ (pipeline names contain no '/')
            parts = str(query.key_expr).split("/", 3)
            suffix = parts[3] if len(parts) == 4 else ""
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = handler(suffix, payload)
            except TactoflowError as e:
                reply = json.dumps({"error": str(e)}).encode()
            except (ValueError, KeyError, TypeError) as e:  # a malformed query must still get an answer
                reply = json.dumps({"error": f"bad request {suffix!r}: {type(e).__name__}: {e}"}).encode()
            if reply is not None:
                query.reply(f"{self.prefix}/{own if own is not None and _is_wild(suffix) else suffix}", reply)
        self._entities.append(self.session.declare_queryable(self.key(key_expr), on_query))

    def get(self, key_expr: str, payload: bytes | None = None, timeout: float = 2.0) -> list[tuple[str, bytes]]:
        out = []
        kwargs = {"timeout": timeout}
        if payload is not None:
            kwargs["payload"] = payload
        for reply in self.session.get(self.key(key_expr), **kwargs):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr)[len(self.prefix) + 1:], reply.ok.payload.to_bytes()))
        return out

    def clock_sample(self, key_expr: str, timeout: float = 0.5) -> tuple[int, int, int] | None:
        """One clock exchange with a ``@clock`` queryable: (local send ns, remote ns, local receive ns), or None."""
        t0 = time.time_ns()
        try:
            for reply in self.session.get(self.key(key_expr), timeout=timeout):
                t2 = time.time_ns()
                if reply.ok is not None:
                    try:
                        return t0, int(json.loads(reply.ok.payload.to_bytes())["t_ns"]), t2
                    except (ValueError, KeyError, TypeError):
                        return None
        except zenoh.ZError:
            return None
        return None

    def liveliness_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens alive now under the prefix (relative to it)."""
        out = []
        for reply in self.session.liveliness().get(self.key(key_expr), timeout=timeout):
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                out.append(key.split("/", 3)[3] if key.count("/") >= 3 else key)
        return out

    def liveliness_subscriber(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        """Call ``callback(key_suffix, alive)`` when a token under ``key_expr`` appears or goes (also for those alive now)."""
        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr)[len(self.prefix) + 1:], sample.kind == zenoh.SampleKind.PUT)
        self._entities.append(self.session.liveliness().declare_subscriber(self.key(key_expr), on_sample, history=True))

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session has a live link with."""
        return [str(z) for z in self.session.info.peers_zid()]

    def liveliness_token(self, suffix: str) -> Any:
        token = self.session.liveliness().declare_token(self.key(suffix))
        self._entities.append(token)
        return token

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass  # already gone with the session
        self.session.close()
