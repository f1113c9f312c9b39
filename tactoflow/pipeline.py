"""YAML -> validated pipeline spec. Every load-time error carries file:line and the fix.

A pipeline file::

    name: demo                       # the Zenoh namespace: tactoflow/@v1/demo/<topic>
    zenoh:                           # optional; loopback-only by default
      hub: main                      # node whose process listens on `listen`
      listen: tcp/127.0.0.1:7447
      connect: []                    # extra endpoints (other hosts) only when named here
    topics:                          # optional: topics produced outside this pipeline
      raw: RawFrame
    stages:
      - id: patch
        plugin: sim_patch
        node: main                   # optional; which process/host runs it
        params: {rate_hz: 200}
        outputs: {raw: raw}          # port -> topic
      - id: calib
        plugin: calibrate
        inputs: {raw: raw}           # or {raw: {topic: raw, queue: 8, policy: block, stale_after: 0.5, max_hz: 20}}
        outputs: {out: calibrated}
        on_error: continue           # or stop
        restart: never               # or on-failure, or {policy: on-failure, backoff: 0.5, max_backoff: 10, max_restarts: 0}
        watchdog: 10                 # seconds a process() call may take before the stage is 'hung' (0 = off)

``zenoh:`` also takes ``lease_ms`` (how fast a dead or frozen node is noticed), ``nodes``
(per-node listen endpoints for multi-host), ``tls``, ``auth``, ``access_control`` and
``clock_sync``; see docs/distributed.md. Endpoints beyond loopback are refused unless
the pipeline also configures ``tls`` or ``auth`` (or says ``insecure: true``).

The YAML is safe-loaded; nothing in it is executed.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from tactoflow.errors import TactoflowError, where_relative
from tactoflow.plugins import Plugins, get_plugins
from tactoflow.stage import Kind, ParamError, Port, Stage, build_params, param_infos

KEY_PREFIX = "tactoflow/@v1"
DEFAULT_NODE = "main"
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
_TOPIC_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_\-]*(/[A-Za-z0-9_][A-Za-z0-9_\-]*)*$")


class PipelineError(TactoflowError):
    """A load-time error in a pipeline file, located at file:line."""

    def __init__(self, where: str, message: str):
        super().__init__(f"{where}: {message}")
        self.where = where


# ----------------------------------------------------------------- YAML with line numbers


class _LineDict(dict):
    """A mapping that remembers the line of each key (1-based)."""

    line: int = 0
    key_lines: dict

    def line_of(self, key: str) -> int:
        return self.key_lines.get(key, self.line)


class _LineList(list):
    line: int = 0
    item_lines: list


class _Loader(yaml.SafeLoader):
    pass


def _construct_mapping(loader: _Loader, node: yaml.MappingNode) -> _LineDict:
    loader.flatten_mapping(node)
    d = _LineDict()
    d.line = node.start_mark.line + 1
    d.key_lines = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in d:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
        d[key] = loader.construct_object(value_node, deep=True)
        d.key_lines[key] = key_node.start_mark.line + 1
    return d


def _construct_sequence(loader: _Loader, node: yaml.SequenceNode) -> _LineList:
    out = _LineList(loader.construct_object(n, deep=True) for n in node.value)
    out.line = node.start_mark.line + 1
    out.item_lines = [n.start_mark.line + 1 for n in node.value]
    return out


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_sequence)


def load_yaml(text: str, path: str) -> Any:
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        line = mark.line + 1 if mark else 0
        raise PipelineError(f"{path}:{line}", f"YAML syntax error: {e.problem or e}; fix the YAML at that line") from None
    except yaml.YAMLError as e:
        raise PipelineError(path, f"YAML error: {e}") from None


# ----------------------------------------------------------------- the spec


@dataclass(frozen=True)
class InputSpec:
    port: str
    topic: str
    queue: int = 16
    policy: Literal["drop_oldest", "block"] = "drop_oldest"
    #: seconds without a message after which the input is reported stale (None: only liveliness decides)
    stale_after: float | None = None
    #: take at most this many messages a second on this input, skipping (and counting, ``throttled``) the rest
    max_hz: float | None = None


@dataclass(frozen=True)
class RestartSpec:
    """What the runtime does when a stage fails (raises in run()/start(), or with on_error: stop, or hangs)."""

    policy: Literal["never", "on-failure"] = "never"
    backoff: float = 0.5       # seconds before the first restart; doubles each consecutive failure
    max_backoff: float = 10.0  # cap of the doubling
    max_restarts: int = 0      # 0 = unlimited


@dataclass
class StageSpec:
    id: str
    plugin: str
    cls: type[Stage]
    params: Any
    node: str
    inputs: list[InputSpec]
    outputs: dict[str, str]  # port -> topic
    in_ports: dict[str, Port]
    out_ports: dict[str, Port]
    on_error: Literal["continue", "stop"] = "continue"
    where: str = ""
    restart: RestartSpec = field(default_factory=RestartSpec)
    #: seconds one process() call may take before the stage is reported 'hung' (0 = no watchdog)
    watchdog: float = 10.0


@dataclass
class ZenohSpec:
    hub: str
    listen: list[str]
    connect: list[str] = field(default_factory=list)
    #: the tls / auth / access_control blocks, translated to Zenoh's configuration by transport.py.
    extra: dict = field(default_factory=dict)
    #: link lease (ms): a node that dies or freezes is noticed within about this long
    lease_ms: int = 1000
    #: keep-alive messages per lease
    keep_alive: int = 4
    #: per-node listen endpoints (multi-host); nodes not named listen on an ephemeral loopback port
    node_listen: dict = field(default_factory=dict)
    #: estimate each producer node's clock offset and map its timestamps to the consumer's clock
    clock_sync: bool = True


@dataclass
class PipelineSpec:
    name: str
    path: str
    stages: list[StageSpec]
    topics: dict[str, str]  # topic -> message type name
    zenoh: ZenohSpec

    @property
    def nodes(self) -> list[str]:
        seen: list[str] = []
        for s in self.stages:
            if s.node not in seen:
                seen.append(s.node)
        return seen

    def stage(self, stage_id: str) -> StageSpec:
        for s in self.stages:
            if s.id == stage_id:
                return s
        raise TactoflowError(f"pipeline '{self.name}' has no stage '{stage_id}'; stages: {', '.join(s.id for s in self.stages)}")

    def key(self, topic: str) -> str:
        return f"{KEY_PREFIX}/{self.name}/{topic}"


def _parse_value(text: str) -> Any:
    """`--set` values are YAML scalars: 200, 0.5, true, [1, 2], name."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def parse_overrides(items: list[str]) -> dict[tuple[str, str], Any]:
    out: dict[tuple[str, str], Any] = {}
    for item in items:
        target, eq, value = item.partition("=")
        stage_id, dot, name = target.partition(".")
        if not eq or not dot or not stage_id or not name:
            raise TactoflowError(f"--set {item!r}: expected STAGE.PARAM=VALUE, e.g. --set patch.rate_hz=500")
        out[(stage_id, name)] = _parse_value(value)
    return out


_ELSEWHERE = "(resolved on its node)"  # the type of a topic whose producer, on another host, reads it from a file


def check_stage_files(spec: PipelineSpec, node: str | None = None) -> None:
    """Every file that a stage of ``node`` (default: every node) names in a parameter declared
    with ``reads`` exists here, as the stage will open it: relative to the current folder.

    Raises PipelineError at the stage's line naming the parameter and the missing file.
    """
    from tactoflow.learn.paths import checkpoint_paths

    for s in spec.stages:
        if node is not None and s.node != node:
            continue
        for info in param_infos(type(s.params)):
            value = getattr(s.params, info.name, None)
            if not info.reads or not value:
                continue
            for v in value if isinstance(value, (list, tuple)) else [value]:
                if not isinstance(v, str) or not v:
                    continue
                for f in checkpoint_paths(v) if info.reads == "checkpoint" else (Path(v),):
                    if f.is_file():
                        continue
                    on = f" on node '{s.node}'" if len(spec.nodes) > 1 else ""
                    what = "is a folder, not a file" if f.is_dir() else f"not found{where_relative(f)}"
                    fix = "fix the path" + ("" if f.is_absolute() else ", or run from the folder it is relative to")
                    if len(spec.nodes) > 1 and node is None:
                        fix += f", or check one host's stages with --node (this one runs on '{s.node}')"
                    raise PipelineError(s.where, f"stage '{s.id}'{on}: parameter '{info.name}' = {v!r}: {f} {what}; {fix}")


def load_pipeline(path: str | Path, overrides: list[str] | None = None, plugins: Plugins | None = None,
                  node: str | None = None) -> PipelineSpec:
    """Read, validate and resolve a pipeline file. Raises PipelineError (file:line: message).

    ``node``: the host's node (``run --node``). A stage on another node whose outputs depend
    on a file it reads (an ``mcap_replay`` recording) need not find that file here: its
    topics take the types that this host's consumers expect.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TactoflowError(f"pipeline file {path} not found; pass a path such as pipelines/demo.yaml") from None
    except IsADirectoryError:
        raise TactoflowError(f"{path} is a folder; pass a pipeline YAML in it, such as pipelines/demo.yaml") from None
    except OSError as e:
        raise TactoflowError(f"cannot read pipeline file {path}: {e.strerror}") from None
    return parse_pipeline(text, str(path), overrides=overrides, plugins=plugins, node=node)


def parse_pipeline(text: str, path: str = "<string>", overrides: list[str] | None = None,
                   plugins: Plugins | None = None, node: str | None = None) -> PipelineSpec:
    plugins = plugins or get_plugins()
    doc = load_yaml(text, path)
    if not isinstance(doc, dict):
        raise PipelineError(f"{path}:1", "a pipeline is a mapping with 'name' and 'stages'")
    at = lambda d, key=None: f"{path}:{d.line_of(key) if key is not None and isinstance(d, _LineDict) else getattr(d, 'line', 0)}"  # noqa: E731

    known_top = {"name", "description", "zenoh", "topics", "stages"}
    for key in doc:
        if key not in known_top:
            close = difflib.get_close_matches(str(key), known_top, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(sorted(known_top))}"
            raise PipelineError(at(doc, key), f"unknown top-level key '{key}'{hint}")
    name = doc.get("name")
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise PipelineError(at(doc, "name"), f"'name' must be a simple identifier (letters, digits, _ . -), got {name!r}")

    stages_doc = doc.get("stages")
    if not isinstance(stages_doc, list) or not stages_doc:
        raise PipelineError(at(doc, "stages"), "'stages' must be a non-empty list of stages")

    topic_types: dict[str, str] = {}
    topic_where: dict[str, str] = {}
    external = doc.get("topics") or {}
    if not isinstance(external, dict):
        raise PipelineError(at(doc, "topics"), "'topics' maps topic names to message types, e.g. {raw: RawFrame}")
    for topic, tname in external.items():
        try:
            topic_types[topic] = plugins.messages.get(str(tname)).type_name
        except TactoflowError as e:
            raise PipelineError(at(external, topic), str(e)) from None
        topic_where[topic] = f"topics: at {at(external, topic)}"
    external_topics = set(topic_types)

    ov = parse_overrides(overrides or [])
    ids = [s.get("id") for s in stages_doc if isinstance(s, dict)]
    for (sid, pname) in ov:
        if sid not in ids:
            close = difflib.get_close_matches(sid, [i for i in ids if isinstance(i, str)], n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; stages: {', '.join(map(str, ids))}"
            raise TactoflowError(f"--set {sid}.{pname}: no stage '{sid}' in {path}{hint}")

    specs: list[StageSpec] = []
    seen_ids: set[str] = set()
    allowed_stage_keys = {"id", "plugin", "node", "params", "inputs", "outputs", "on_error", "description",
                          "restart", "watchdog"}
    for i, sd in enumerate(stages_doc):
        line = stages_doc.item_lines[i] if isinstance(stages_doc, _LineList) else 0
        where = f"{path}:{line}"
        if not isinstance(sd, dict):
            raise PipelineError(where, "each stage is a mapping with 'id' and 'plugin'")
        for key in sd:
            if key not in allowed_stage_keys:
                close = difflib.get_close_matches(str(key), allowed_stage_keys, n=1)
                hint = f"; did you mean '{close[0]}'?" if close else f"; valid keys: {', '.join(sorted(allowed_stage_keys))}"
                raise PipelineError(at(sd, key), f"unknown stage key '{key}'{hint}")
        sid = sd.get("id")
        if not isinstance(sid, str) or not _NAME_RE.match(sid):
            raise PipelineError(at(sd, "id"), f"stage 'id' must be a simple identifier, got {sid!r}")
        if sid in seen_ids:
            raise PipelineError(at(sd, "id"), f"stage id '{sid}' is used twice; give each stage its own id")
        seen_ids.add(sid)
        plugin = sd.get("plugin")
        if not isinstance(plugin, str):
            raise PipelineError(at(sd, "plugin"), f"stage '{sid}' needs 'plugin: NAME' (see `tactoflow plugins`)")
        try:
            cls = plugins.stages.get(plugin)
        except TactoflowError as e:
            raise PipelineError(at(sd, "plugin"), str(e)) from None

        raw_params = dict(sd.get("params") or {})
        pdoc = sd.get("params") or _LineDict()
        for (osid, pname), value in ov.items():
            if osid == sid:
                raw_params[pname] = value
        try:
            params = build_params(cls.Params, raw_params, where=f"stage '{sid}' ({plugin}): ")
        except ParamError as e:
            if (sid, e.param_name) in ov:  # the value came from the command line, not the file
                raise PipelineError(f"--set {sid}.{e.param_name}", str(e)) from None
            loc = at(pdoc, e.param_name) if e.param_name and isinstance(pdoc, _LineDict) and e.param_name in pdoc else at(sd, "params" if "params" in sd else "plugin")
            raise PipelineError(loc, str(e)) from None

        stage_node = sd.get("node", DEFAULT_NODE)
        if not isinstance(stage_node, str) or not _NAME_RE.match(stage_node):
            raise PipelineError(at(sd, "node"), f"stage '{sid}': 'node' must be a simple identifier, got {stage_node!r}")
        on_error = sd.get("on_error", "continue")
        if on_error not in ("continue", "stop"):
            raise PipelineError(at(sd, "on_error"), f"stage '{sid}': on_error must be 'continue' or 'stop', got {on_error!r}")
        restart = _parse_restart(sd.get("restart"), sid, at(sd, "restart"))
        watchdog = sd.get("watchdog", 10.0)
        if isinstance(watchdog, bool) or not isinstance(watchdog, (int, float)) or watchdog < 0:
            raise PipelineError(at(sd, "watchdog"), f"stage '{sid}': watchdog is seconds >= 0 (0 = off), got {watchdog!r}")

        outputs_doc = sd.get("outputs") or {}
        if cls.dynamic_outputs and isinstance(outputs_doc, list):
            outputs_doc = {t: t for t in outputs_doc}
        if not isinstance(outputs_doc, dict):
            raise PipelineError(at(sd, "outputs"), f"stage '{sid}': 'outputs' maps ports to topics, e.g. {{out: filtered}}")
        try:
            resolved = cls.resolve_outputs(params)
        except TactoflowError as e:
            if not (cls.dynamic_outputs and node is not None and stage_node != node):
                raise
            # another host's stage (its recording is there, not here): its wired ports stand,
            # typed by what this host's consumers expect (second pass)
            resolved = tuple(Port(str(p), _ELSEWHERE, f"resolved on node '{stage_node}' ({e})") for p in outputs_doc)
        out_ports = {p.name: p for p in resolved}
        outputs: dict[str, str] = {}
        for port, topic in outputs_doc.items():
            if port not in out_ports:
                raise PipelineError(at(outputs_doc, port), f"stage '{sid}' ({plugin}) has no output port '{port}'; "
                                                           f"outputs: {', '.join(out_ports) or '(none)'}")
            _check_topic(topic, at(outputs_doc, port))
            outputs[port] = topic
            tname = out_ports[port].type_name
            if topic in topic_types and topic_types[topic] != tname:
                raise PipelineError(at(outputs_doc, port), f"topic '{topic}' carries {topic_types[topic]} ({topic_where[topic]}) "
                                                           f"but {sid}.{port} produces {tname}; use another topic name")
            if topic in external_topics:
                raise PipelineError(at(outputs_doc, port), f"topic '{topic}' is declared external under 'topics:' but "
                                                           f"stage '{sid}' produces it; remove it from 'topics:'")
            if topic in topic_where and not topic_where[topic].startswith("topics:"):
                raise PipelineError(at(outputs_doc, port), f"topic '{topic}' already has a producer ({topic_where[topic]}); "
                                                           "give each output its own topic")
            topic_types[topic] = tname
            topic_where[topic] = f"{sid}.{port} at {at(outputs_doc, port)}"
        if cls.kind != "sink" and resolved and not outputs:
            raise PipelineError(where, f"stage '{sid}' ({plugin}) wires none of its outputs "
                                       f"({', '.join(out_ports)}); add 'outputs: {{{next(iter(out_ports))}: TOPIC}}'")

        in_ports = {p.name: p for p in cls.inputs}
        inputs_doc = sd.get("inputs") or {}
        if isinstance(inputs_doc, list):
            if not cls.dynamic_inputs:
                raise PipelineError(at(sd, "inputs"), f"stage '{sid}': 'inputs' maps ports to topics, e.g. {{raw: raw}}")
            inputs_doc_map = _LineDict({t: t for t in inputs_doc})
            inputs_doc_map.line = getattr(inputs_doc, "line", 0)
            inputs_doc_map.key_lines = {t: l for t, l in zip(inputs_doc, getattr(inputs_doc, "item_lines", []))}
            inputs_doc = inputs_doc_map
        if not isinstance(inputs_doc, dict):
            raise PipelineError(at(sd, "inputs"), f"stage '{sid}': 'inputs' maps ports to topics")
        inputs: list[InputSpec] = []
        for port, value in inputs_doc.items():
            iwhere = at(inputs_doc, port)
            if port not in in_ports and not cls.dynamic_inputs:
                raise PipelineError(iwhere, f"stage '{sid}' ({plugin}) has no input port '{port}'; "
                                            f"inputs: {', '.join(in_ports) or '(none)'}")
            if isinstance(value, dict):
                bad = set(value) - {"topic", "queue", "policy", "stale_after", "max_hz"}
                if bad:
                    raise PipelineError(iwhere, f"input '{port}': unknown key '{sorted(bad)[0]}'; "
                                                "valid: topic, queue, policy, stale_after, max_hz")
                topic = value.get("topic")
                queue = value.get("queue", cls.default_queue)
                policy = value.get("policy", cls.default_policy)
                stale_after = value.get("stale_after")
                max_hz = value.get("max_hz")
            else:
                topic, queue, policy, stale_after, max_hz = value, cls.default_queue, cls.default_policy, None, None
            for key, v, what in (("stale_after", stale_after, "seconds"), ("max_hz", max_hz, "messages a second")):
                if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0):
                    raise PipelineError(iwhere, f"input '{port}': {key} is {what} > 0, got {v!r}")
            _check_topic(topic, iwhere)
            if not isinstance(queue, int) or isinstance(queue, bool) or queue < 1:
                raise PipelineError(iwhere, f"input '{port}': queue must be a positive integer, got {queue!r}")
            if policy not in ("drop_oldest", "block"):
                raise PipelineError(iwhere, f"input '{port}': policy must be 'drop_oldest' or 'block', got {policy!r}")
            inputs.append(InputSpec(port=port, topic=topic, queue=queue, policy=policy,
                                    stale_after=None if stale_after is None else float(stale_after),
                                    max_hz=None if max_hz is None else float(max_hz)))
        required_missing = [p for p in in_ports if p not in {i.port for i in inputs}]
        if required_missing and not cls.dynamic_inputs:
            raise PipelineError(where, f"stage '{sid}' ({plugin}) input '{required_missing[0]}' is not wired; "
                                       f"add 'inputs: {{{required_missing[0]}: TOPIC}}'")
        specs.append(StageSpec(id=sid, plugin=plugin, cls=cls, params=params, node=stage_node, inputs=inputs, outputs=outputs,
                               in_ports=in_ports, out_ports=out_ports, on_error=on_error, where=where,
                               restart=restart, watchdog=float(watchdog)))

    for (osid, pname) in ov:
        spec = next(s for s in specs if s.id == osid)
        if pname not in {p.name for p in param_infos(spec.cls.Params)}:
            pass  # build_params already raised for unknown names

    # second pass: every input has a producer of the right type
    for spec in specs:
        for inp in spec.inputs:
            iwhere = _input_where(spec, inp, stages_doc, path)
            if inp.topic not in topic_types:
                close = difflib.get_close_matches(inp.topic, list(topic_types), n=1)
                hint = f"; did you mean '{close[0]}'?" if close else (
                    "; wire a stage output to it or declare it under 'topics:' if it comes from outside")
                raise PipelineError(iwhere, f"input {spec.id}.{inp.port} reads topic '{inp.topic}', which nobody produces{hint}")
            if topic_types[inp.topic] == _ELSEWHERE:
                if inp.port in spec.in_ports:
                    topic_types[inp.topic] = spec.in_ports[inp.port].type_name
                elif node is None or spec.node == node:
                    raise PipelineError(iwhere, f"input {spec.id}.{inp.port} reads topic '{inp.topic}' of "
                                                f"{topic_where[inp.topic]}, whose type only its file tells, and that file "
                                                f"is not on this host; copy it here too, or run {spec.id} on that node")
            if inp.port in spec.in_ports:
                want = spec.in_ports[inp.port].type_name
                if topic_types[inp.topic] != want:
                    raise PipelineError(iwhere, f"input {spec.id}.{inp.port} expects {want} but topic '{inp.topic}' carries "
                                                f"{topic_types[inp.topic]} ({topic_where[inp.topic]}); wire it to a {want} topic")

    _check_patch_ids(specs, stages_doc, path)
    zenoh = _parse_zenoh(doc.get("zenoh"), [s.node for s in specs], path, at, doc)
    return PipelineSpec(name=name, path=path, stages=specs, topics=topic_types, zenoh=zenoh)


def _input_where(spec: StageSpec, inp: InputSpec, stages_doc: Any, path: str) -> str:
    for sd in stages_doc:
        if isinstance(sd, _LineDict) and sd.get("id") == spec.id:
            idoc = sd.get("inputs")
            if isinstance(idoc, _LineDict) and inp.port in idoc:
                return f"{path}:{idoc.line_of(inp.port)}"
            if isinstance(idoc, _LineList) and inp.port in idoc:
                return f"{path}:{idoc.item_lines[idoc.index(inp.port)]}"
            return f"{path}:{sd.line}"
    return spec.where


def _check_topic(topic: Any, where: str) -> None:
    if not isinstance(topic, str) or not _TOPIC_RE.match(topic):
        raise PipelineError(where, f"topic name {topic!r} is not valid; use letters, digits, _ and - (and / for levels)")


def _parse_restart(value: Any, sid: str, where: str) -> RestartSpec:
    if value is None:
        return RestartSpec()
    if isinstance(value, str):
        value = {"policy": value}
    if not isinstance(value, dict):
        raise PipelineError(where, f"stage '{sid}': restart is 'never', 'on-failure' or "
                                   "{policy: on-failure, backoff: 0.5, max_backoff: 10, max_restarts: 0}")
    bad = set(value) - {"policy", "backoff", "max_backoff", "max_restarts"}
    if bad:
        raise PipelineError(where, f"stage '{sid}': restart has unknown key '{sorted(bad)[0]}'; "
                                   "valid: policy, backoff, max_backoff, max_restarts")
    policy = value.get("policy", "on-failure")
    if policy not in ("never", "on-failure"):
        raise PipelineError(where, f"stage '{sid}': restart policy must be 'never' or 'on-failure', got {policy!r}")
    nums = {}
    for key, default in (("backoff", 0.5), ("max_backoff", 10.0), ("max_restarts", 0)):
        v = value.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
            raise PipelineError(where, f"stage '{sid}': restart.{key} must be a number >= 0, got {v!r}")
        nums[key] = v
    if not float(nums["max_restarts"]).is_integer():
        raise PipelineError(where, f"stage '{sid}': restart.max_restarts must be an integer, got {nums['max_restarts']!r}")
    return RestartSpec(policy=policy, backoff=float(nums["backoff"]), max_backoff=float(max(nums["max_backoff"], nums["backoff"])),
                       max_restarts=int(nums["max_restarts"]))


def _check_patch_ids(specs: list[StageSpec], stages_doc: Any, path: str) -> None:
    """Two sources stamping the same patch id would be merged downstream: refuse at load."""
    seen: dict[int, StageSpec] = {}
    for spec in specs:
        if spec.cls.kind != Kind.SOURCE:
            continue
        pid = getattr(spec.params, "patch_id", None)
        if not isinstance(pid, int) or isinstance(pid, bool):
            continue
        if pid in seen:
            raise PipelineError(spec.where, f"patch id {pid} is used by stages '{seen[pid].id}' ({seen[pid].where}) and "
                                            f"'{spec.id}'; give each patch its own patch_id")
        seen[pid] = spec


_LOOPBACK_RE = re.compile(r"^[a-z0-9\-]+/(127\.\d+\.\d+\.\d+|localhost|\[::1\])(:\d+)?([#?].*)?$")


def is_loopback_endpoint(ep: str) -> bool:
    """``tcp/127.0.0.1:7447`` and friends (any 127.0.0.0/8 address, localhost, [::1]); unix sockets too."""
    return ep.startswith(("unixsock-stream/", "unixpipe/")) or bool(_LOOPBACK_RE.match(ep))


_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_PATH_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z-]+)/(?P<addr>[^?#\s]+)(?:[?#]\S*)?$")
_HOST_PORT_RE = re.compile(r"^(?:\[[0-9A-Fa-f:.]+(?:%[0-9A-Za-z._-]+)?\]|[^:\[\]]+):(?P<port>\d{1,5})$")


def check_endpoint(endpoint: str, what: str = "zenoh") -> None:
    """Refuse a Zenoh locator that is not PROTOCOL/ADDRESS (tcp/127.0.0.1:7447), in one line.

    Zenoh's own parse error is a multi-line Rust message that blames the port; this names the
    shape instead. The address is checked, not resolved.
    """
    m = _ENDPOINT_RE.match(str(endpoint))
    hp = _HOST_PORT_RE.match(m["addr"]) if m and m["proto"] in _HOST_PORT_PROTOCOLS else None
    ok = bool(m) and (m["proto"] in _PATH_PROTOCOLS or (hp is not None and int(hp["port"]) <= 65535))
    if not ok:
        raise TactoflowError(f"{what} endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT (port 0-65535), e.g. tcp/127.0.0.1:7447 "
                             f"(protocols: {', '.join(_HOST_PORT_PROTOCOLS + _PATH_PROTOCOLS)})")


def _endpoints(value: Any, where: str, what: str) -> list[str]:
    eps = [value] if isinstance(value, str) else value
    if not isinstance(eps, list):
        raise PipelineError(where, f"{what} is an endpoint or a list of endpoints, e.g. tcp/127.0.0.1:7447")
    for ep in eps:
        if not isinstance(ep, str):
            raise PipelineError(where, f"zenoh endpoint {ep!r} is not valid; use e.g. tcp/127.0.0.1:7447")
        try:
            check_endpoint(ep, what)
        except TactoflowError as e:
            raise PipelineError(where, str(e)) from None
    return list(eps)


_TLS_KEYS = {"root_ca", "cert", "key", "client_cert", "client_key", "mutual", "verify_name"}
_AUTH_KEYS = {"user", "password", "dictionary_file"}


def _parse_zenoh(z: Any, nodes: list[str], path: str, at: Any, doc: Any) -> ZenohSpec:
    if z is None:
        return ZenohSpec(hub=nodes[0], listen=[DEFAULT_LISTEN])
    if not isinstance(z, dict):
        raise PipelineError(at(doc, "zenoh"), "'zenoh' is a mapping: {hub, listen, connect, nodes, lease_ms, tls, auth, "
                                              "access_control}")
    allowed = {"hub", "listen", "connect", "tls", "auth", "access_control", "lease_ms", "keep_alive", "nodes",
               "insecure", "clock_sync"}
    for key in z:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ""
            raise PipelineError(at(z, key), f"unknown zenoh key '{key}'; {hint}valid: {', '.join(sorted(allowed))}")
    hub = z.get("hub", nodes[0])
    if hub not in nodes:
        raise PipelineError(at(z, "hub"), f"zenoh hub '{hub}' is not a node of this pipeline; nodes: {', '.join(dict.fromkeys(nodes))}")
    listen = _endpoints(z.get("listen", [DEFAULT_LISTEN]), at(z, "listen"), "zenoh.listen")
    connect = _endpoints(z.get("connect", []), at(z, "connect"), "zenoh.connect")
    node_listen: dict[str, list[str]] = {}
    nd = z.get("nodes") or {}
    if not isinstance(nd, dict):
        raise PipelineError(at(z, "nodes"), "zenoh.nodes maps node names to {listen: ENDPOINT}")
    for name, conf in nd.items():
        where = at(nd, name)
        if name not in nodes:
            raise PipelineError(where, f"zenoh.nodes: '{name}' is not a node of this pipeline; nodes: {', '.join(dict.fromkeys(nodes))}")
        if not isinstance(conf, dict) or set(conf) - {"listen"}:
            raise PipelineError(where, f"zenoh.nodes.{name} takes only 'listen', e.g. {{listen: tcp/192.168.1.20:7448}}")
        node_listen[name] = _endpoints(conf.get("listen", []), where, f"zenoh.nodes.{name}.listen")
    for key, default, lo in (("lease_ms", 1000, 100), ("keep_alive", 4, 1)):
        v = z.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise PipelineError(at(z, key), f"zenoh.{key} must be an integer >= {lo}, got {v!r}")
    for key in ("insecure", "clock_sync"):
        if key in z and not isinstance(z[key], bool):
            raise PipelineError(at(z, key), f"zenoh.{key} must be true or false, got {z[key]!r}")
    tls, auth, acl = z.get("tls"), z.get("auth"), z.get("access_control")
    for name, block, keys in (("tls", tls, _TLS_KEYS), ("auth", auth, _AUTH_KEYS)):
        if block is None:
            continue
        if not isinstance(block, dict):
            raise PipelineError(at(z, name), f"zenoh.{name} is a mapping with keys {', '.join(sorted(keys))}")
        for k in block:
            if k not in keys:
                raise PipelineError(at(block, k), f"zenoh.{name}: unknown key '{k}'; valid: {', '.join(sorted(keys))}")
    if tls is not None and not tls.get("root_ca"):
        raise PipelineError(at(z, "tls"), "zenoh.tls needs root_ca (the CA that signed every node's certificate), cert and key")
    if auth is not None and not auth.get("dictionary_file"):
        raise PipelineError(at(z, "auth"), "zenoh.auth needs dictionary_file (lines 'user:password'; every node checks "
                                           "its peers against it)")
    if acl is not None and not isinstance(acl, bool):
        raise PipelineError(at(z, "access_control"), "zenoh.access_control is true or false (the rules are generated "
                                                     "from the pipeline: each node may put only the topics its stages output)")
    if acl and not auth and not (tls and tls.get("mutual")):
        raise PipelineError(at(z, "access_control"), "zenoh.access_control needs to know who is who: configure zenoh.auth "
                                                     "(one user per node) or zenoh.tls with mutual: true (certificate CN = node)")
    secured = bool(tls) or bool(auth)
    if not secured and not z.get("insecure", False):
        for ep in listen + connect + [e for eps in node_listen.values() for e in eps]:
            if not is_loopback_endpoint(ep):
                raise PipelineError(at(z, "listen" if ep in listen else ("connect" if ep in connect else "nodes")),
                                    f"zenoh endpoint {ep} leaves loopback without authentication; configure zenoh.tls "
                                    "and/or zenoh.auth (docs/distributed.md), or set zenoh.insecure: true on a trusted network")
    extra = {k: v for k, v in z.items() if k in ("tls", "auth", "access_control") and v}
    return ZenohSpec(hub=hub, listen=listen, connect=connect, extra=extra, lease_ms=int(z.get("lease_ms", 1000)),
                     keep_alive=int(z.get("keep_alive", 4)), node_listen=node_listen,
                     clock_sync=bool(z.get("clock_sync", True)))


def replace_params(spec: StageSpec, **changes: Any) -> StageSpec:
    return dataclasses.replace(spec, params=dataclasses.replace(spec.params, **changes))
