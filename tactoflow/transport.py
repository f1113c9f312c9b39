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

import json
import threading
import time
from typing import Any, Callable

import zenoh

from tactoflow.errors import TactoflowError
from tactoflow.pipeline import KEY_PREFIX, PipelineSpec

_log_started = False


def _init_log() -> None:
    global _log_started
    if not _log_started:
        zenoh.init_log_from_env_or("error")
        _log_started = True


def make_config(listen: list[str], connect: list[str], extra: dict | None = None) -> zenoh.Config:
    """A peer configuration: explicit endpoints, no multicast scouting."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # keep retrying a hub that is not up yet instead of failing at open
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _security_config(spec_extra: dict) -> dict:
    """Translate the pipeline's ``zenoh.tls`` / ``zenoh.auth`` blocks to Zenoh config keys."""
    out: dict = {}
    tls = spec_extra.get("tls")
    if tls:
        mapping = {"root_ca": "root_ca_certificate", "cert": "listen_certificate", "key": "listen_private_key",
                   "client_cert": "connect_certificate", "client_key": "connect_private_key"}
        for k, v in tls.items():
            if k == "mutual":
                out["transport/link/tls/enable_mtls"] = bool(v)
            elif k in mapping:
                out[f"transport/link/tls/{mapping[k]}"] = str(v)
            else:
                raise TactoflowError(f"zenoh.tls: unknown key '{k}'; valid: mutual, {', '.join(mapping)}")
    auth = spec_extra.get("auth")
    if auth:
        if "user" in auth:
            out["transport/auth/usrpwd/user"] = str(auth["user"])
            out["transport/auth/usrpwd/password"] = str(auth.get("password", ""))
        if "dictionary_file" in auth:
            out["transport/auth/usrpwd/dictionary_file"] = str(auth["dictionary_file"])
    return out


class Transport:
    """A Zenoh session scoped to one pipeline's key prefix."""

    def __init__(self, spec: PipelineSpec, *, hub: bool, listen: list[str] | None = None):
        _init_log()
        self.prefix = f"{KEY_PREFIX}/{spec.name}"
        if hub:
            lst, con = list(listen or spec.zenoh.listen), list(spec.zenoh.connect)
        else:
            lst, con = ["tcp/127.0.0.1:0"], list(listen or spec.zenoh.listen) + list(spec.zenoh.connect)
        self.endpoints = {"listen": lst, "connect": con}
        try:
            self.session = zenoh.open(make_config(lst, con, _security_config(spec.zenoh.extra)))
        except zenoh.ZError as e:
            raise TactoflowError(
                f"zenoh could not open a session listening on {lst} (is another pipeline using the port?): {e}; "
                "pass --listen tcp/127.0.0.1:PORT or set zenoh.listen in the pipeline") from None
        self._closed = False
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}

    @classmethod
    def client(cls, name: str, connect: list[str]) -> "Transport":
        """A session for CLI tools (param, replay, top) that joins a running pipeline."""
        _init_log()
        self = cls.__new__(cls)
        self.prefix = f"{KEY_PREFIX}/{name}"
        self.endpoints = {"listen": [], "connect": connect}
        try:
            self.session = zenoh.open(make_config([], connect))
        except zenoh.ZError as e:
            raise TactoflowError(f"zenoh could not connect to {connect}: {e}; is the pipeline running?") from None
        self._closed = False
        self._lock = threading.Lock()
        self._entities = []
        self._publishers = {}
        return self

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

    def wait_for_subscribers(self, topics: list[str], timeout: float) -> list[str]:
        """Wait until every topic's publisher has a matching subscriber; return those still unmatched."""
        deadline = time.monotonic() + timeout
        pending = [t for t in topics if t in self._publishers]
        while pending and time.monotonic() < deadline:
            pending = [t for t in pending if not self._publishers[t].matching_status.matching]
            if pending:
                time.sleep(0.02)
        return pending

    def subscribe(self, topic: str, callback: Callable[[bytes], None]) -> None:
        def on_sample(sample: Any) -> None:
            callback(sample.payload.to_bytes())
        self._entities.append(self.session.declare_subscriber(self.key(topic), on_sample))

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        """Subscribe under the pipeline prefix with a key expression (e.g. ``**``)."""
        def on_sample(sample: Any) -> None:
            callback(str(sample.key_expr)[len(self.prefix) + 1:], sample.payload.to_bytes())
        self._entities.append(self.session.declare_subscriber(self.key(key_expr), on_sample))

    def queryable(self, key_expr: str, handler: Callable[[str, bytes | None], bytes]) -> None:
        """Serve ``key_expr``; ``handler(key_suffix, payload) -> reply bytes``."""
        def on_query(query: Any) -> None:
            suffix = str(query.key_expr)[len(self.prefix) + 1:]
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = handler(suffix, payload)
            except TactoflowError as e:
                reply = json.dumps({"error": str(e)}).encode()
            query.reply(query.key_expr, reply)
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

    def liveliness_keys(self, key_expr: str, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens alive now under the prefix (relative to it)."""
        out = []
        for reply in self.session.liveliness().get(self.key(key_expr), timeout=timeout):
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                out.append(key.split("/", 3)[3] if key.count("/") >= 3 else key)
        return out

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
