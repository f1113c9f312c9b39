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
        inputs: {raw: raw}           # or {raw: {topic: raw, queue: 8, policy: block}}
        outputs: {out: calibrated}
        on_error: continue           # or stop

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

from tactoflow.errors import TactoflowError
from tactoflow.plugins import Plugins, get_plugins
from tactoflow.stage import ParamError, Port, Stage, build_params, param_infos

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


@dataclass
class ZenohSpec:
    hub: str
    listen: list[str]
    connect: list[str] = field(default_factory=list)
    #: the TLS / auth block passed through to Zenoh's configuration (security issue).
    extra: dict = field(default_factory=dict)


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


def load_pipeline(path: str | Path, overrides: list[str] | None = None, plugins: Plugins | None = None) -> PipelineSpec:
    """Read, validate and resolve a pipeline file. Raises PipelineError (file:line: message)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TactoflowError(f"pipeline file {path} not found; pass a path such as pipelines/demo.yaml") from None
    except OSError as e:
        raise TactoflowError(f"cannot read pipeline file {path}: {e.strerror}") from None
    return parse_pipeline(text, str(path), overrides=overrides, plugins=plugins)


def parse_pipeline(text: str, path: str = "<string>", overrides: list[str] | None = None,
                   plugins: Plugins | None = None) -> PipelineSpec:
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
    allowed_stage_keys = {"id", "plugin", "node", "params", "inputs", "outputs", "on_error", "description"}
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
            loc = at(pdoc, e.param_name) if e.param_name and isinstance(pdoc, _LineDict) and e.param_name in pdoc else at(sd, "params" if "params" in sd else "plugin")
            raise PipelineError(loc, str(e)) from None

        node = sd.get("node", DEFAULT_NODE)
        if not isinstance(node, str) or not _NAME_RE.match(node):
            raise PipelineError(at(sd, "node"), f"stage '{sid}': 'node' must be a simple identifier, got {node!r}")
        on_error = sd.get("on_error", "continue")
        if on_error not in ("continue", "stop"):
            raise PipelineError(at(sd, "on_error"), f"stage '{sid}': on_error must be 'continue' or 'stop', got {on_error!r}")

        out_ports = {p.name: p for p in cls.resolve_outputs(params)}
        outputs_doc = sd.get("outputs") or {}
        if cls.dynamic_outputs and isinstance(outputs_doc, list):
            outputs_doc = {t: t for t in outputs_doc}
        if not isinstance(outputs_doc, dict):
            raise PipelineError(at(sd, "outputs"), f"stage '{sid}': 'outputs' maps ports to topics, e.g. {{out: filtered}}")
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
        if cls.kind != "sink" and cls.resolve_outputs(params) and not outputs:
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
                bad = set(value) - {"topic", "queue", "policy"}
                if bad:
                    raise PipelineError(iwhere, f"input '{port}': unknown key '{sorted(bad)[0]}'; valid: topic, queue, policy")
                topic = value.get("topic")
                queue = value.get("queue", 16)
                policy = value.get("policy", "drop_oldest")
            else:
                topic, queue, policy = value, 16, "drop_oldest"
            _check_topic(topic, iwhere)
            if not isinstance(queue, int) or isinstance(queue, bool) or queue < 1:
                raise PipelineError(iwhere, f"input '{port}': queue must be a positive integer, got {queue!r}")
            if policy not in ("drop_oldest", "block"):
                raise PipelineError(iwhere, f"input '{port}': policy must be 'drop_oldest' or 'block', got {policy!r}")
            inputs.append(InputSpec(port=port, topic=topic, queue=queue, policy=policy))
        required_missing = [p for p in in_ports if p not in {i.port for i in inputs}]
        if required_missing and not cls.dynamic_inputs:
            raise PipelineError(where, f"stage '{sid}' ({plugin}) input '{required_missing[0]}' is not wired; "
                                       f"add 'inputs: {{{required_missing[0]}: TOPIC}}'")
        specs.append(StageSpec(id=sid, plugin=plugin, cls=cls, params=params, node=node, inputs=inputs, outputs=outputs,
                               in_ports=in_ports, out_ports=out_ports, on_error=on_error, where=where))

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
            if inp.port in spec.in_ports:
                want = spec.in_ports[inp.port].type_name
                if topic_types[inp.topic] != want:
                    raise PipelineError(iwhere, f"input {spec.id}.{inp.port} expects {want} but topic '{inp.topic}' carries "
                                                f"{topic_types[inp.topic]} ({topic_where[inp.topic]}); wire it to a {want} topic")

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


def _parse_zenoh(z: Any, nodes: list[str], path: str, at: Any, doc: Any) -> ZenohSpec:
    if z is None:
        return ZenohSpec(hub=nodes[0], listen=[DEFAULT_LISTEN])
    if not isinstance(z, dict):
        raise PipelineError(at(doc, "zenoh"), "'zenoh' is a mapping: {hub, listen, connect, tls, auth}")
    allowed = {"hub", "listen", "connect", "tls", "auth", "access_control"}
    for key in z:
        if key not in allowed:
            raise PipelineError(at(z, key), f"unknown zenoh key '{key}'; valid: {', '.join(sorted(allowed))}")
    hub = z.get("hub", nodes[0])
    if hub not in nodes:
        raise PipelineError(at(z, "hub"), f"zenoh hub '{hub}' is not a node of this pipeline; nodes: {', '.join(dict.fromkeys(nodes))}")
    listen = z.get("listen", [DEFAULT_LISTEN])
    listen = [listen] if isinstance(listen, str) else list(listen)
    connect = z.get("connect", [])
    connect = [connect] if isinstance(connect, str) else list(connect)
    for ep in listen + connect:
        if not isinstance(ep, str) or "/" not in ep:
            raise PipelineError(at(z, "listen"), f"zenoh endpoint {ep!r} is not valid; use e.g. tcp/127.0.0.1:7447")
    extra = {k: v for k, v in z.items() if k in ("tls", "auth", "access_control")}
    return ZenohSpec(hub=hub, listen=listen, connect=connect, extra=extra)


def replace_params(spec: StageSpec, **changes: Any) -> StageSpec:
    return dataclasses.replace(spec, params=dataclasses.replace(spec.params, **changes))
