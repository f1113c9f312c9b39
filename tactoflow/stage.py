"""The stage contract: kinds, typed ports, typed parameters, lifecycle.

A stage is a class that declares, in code, what it consumes, what it produces and what
it can be configured with; the CLI (`tactoflow plugins`) and the docs are generated from
these declarations. Configuration is a frozen, keyword-only dataclass validated at load
time; state is created in ``start()``.

Lifecycle, driven by :mod:`tactoflow.runtime` (or :mod:`tactoflow.testing`):

- ``start(ctx)`` once, before any message;
- sources: ``run(ctx)`` in their own thread, emitting with ``ctx.emit(port, msg)`` until
  ``ctx.stopping`` is set;
- other kinds: ``process(port, msg, ctx)`` for every input message, emitting zero or more
  outputs;
- ``stop(ctx)`` once, always, even after an error.
"""

from __future__ import annotations

import dataclasses
import enum
import threading
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, get_args, get_origin

from tactoflow.errors import TactoflowError


class Kind(str, enum.Enum):
    SOURCE = "source"
    FILTER = "filter"
    DEFORMER = "deformer"
    PROPAGATOR = "propagator"
    SINK = "sink"


@dataclass(frozen=True)
class Port:
    """A typed input or output. ``type_name`` is a registered message type name."""

    name: str
    type_name: str
    description: str


def param(default: Any = dataclasses.MISSING, description: str = "", *, live: bool = False,
          minimum: float | None = None, maximum: float | None = None,
          reads: Literal["file", "checkpoint"] | None = None) -> Any:
    """Declare one stage parameter (a dataclass field with documentation).

    ``live=True`` means it may be changed while the pipeline runs (`tactoflow param set`).
    ``reads`` marks a path (or list of paths) the stage reads at start: ``"file"`` must exist,
    ``"checkpoint"`` names NAME(.safetensors|.json) whose two files must exist. `tactoflow
    validate` and `tactoflow run` check them before anything starts (an empty value is skipped).
    """
    meta = {"description": description, "live": live, "minimum": minimum, "maximum": maximum, "reads": reads}
    if isinstance(default, (list, dict, set)):
        value = default
        return field(default_factory=lambda: type(value)(value), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True, kw_only=True)
class NoParams:
    """A stage with nothing to configure."""


@dataclass(frozen=True)
class ParamInfo:
    name: str
    type: str
    default: Any
    description: str
    live: bool
    required: bool
    choices: tuple | None
    minimum: float | None
    maximum: float | None
    reads: str | None = None


def _type_label(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def param_infos(params_cls: type) -> list[ParamInfo]:
    """Describe a Params dataclass for docs, `tactoflow plugins` and validation."""
    hints = typing.get_type_hints(params_cls)
    out = []
    for f in dataclasses.fields(params_cls):
        tp = hints[f.name]
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        choices = get_args(tp) if get_origin(tp) is Literal else None
        out.append(ParamInfo(
            name=f.name, type=_type_label(tp), default=default,
            description=f.metadata.get("description", ""), live=bool(f.metadata.get("live", False)),
            required=required, choices=choices,
            minimum=f.metadata.get("minimum"), maximum=f.metadata.get("maximum"),
            reads=f.metadata.get("reads"),
        ))
    return out


class ParamError(TactoflowError):
    """A parameter value that does not fit its declaration."""

    def __init__(self, message: str, param_name: str | None = None):
        super().__init__(message)
        self.param_name = param_name


def coerce_value(name: str, tp: Any, value: Any) -> Any:
    """Check ``value`` against annotation ``tp``; convert the lossless cases (int -> float).

    Raises ParamError with the expected type and the offending value.
    """
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ParamError(f"parameter '{name}' = {value!r} is not one of {list(choices)}", name)
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce_value(name, a, value)
            except ParamError as e:
                errors.append(str(e))
        raise ParamError(f"parameter '{name}' = {value!r} does not fit {_type_label(tp)}", name)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ParamError(f"parameter '{name}' expects a list ({_type_label(tp)}), got {value!r}", name)
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ParamError(f"parameter '{name}' expects {len(args)} items, got {len(value)}", name)
            return tuple(coerce_value(name, a, v) for a, v in zip(args, value))
        inner = args[0] if args else Any
        items = [coerce_value(name, inner, v) for v in value]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ParamError(f"parameter '{name}' expects a mapping, got {value!r}", name)
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ParamError(f"parameter '{name}' expects true or false, got {value!r}", name)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ParamError(f"parameter '{name}' expects an integer, got {value!r}", name)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamError(f"parameter '{name}' expects a number, got {value!r}", name)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ParamError(f"parameter '{name}' expects a string, got {value!r}", name)
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ParamError(f"parameter '{name}' expects {tp.__name__}, got {value!r}", name)
    return value


def build_params(params_cls: type, values: dict[str, Any], *, where: str = "") -> Any:
    """Validate a mapping against a Params dataclass and build the frozen instance."""
    infos = {p.name: p for p in param_infos(params_cls)}
    hints = typing.get_type_hints(params_cls)
    unknown = [k for k in values if k not in infos]
    if unknown:
        valid = ", ".join(sorted(infos)) or "(none)"
        raise ParamError(f"{where}unknown parameter '{unknown[0]}'; valid parameters: {valid}", unknown[0])
    missing = [n for n, p in infos.items() if p.required and n not in values]
    if missing:
        raise ParamError(f"{where}missing required parameter '{missing[0]}'", missing[0])
    kwargs = {}
    for key, value in values.items():
        v = coerce_value(key, hints[key], value)
        info = infos[key]
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if info.minimum is not None and v < info.minimum:
                raise ParamError(f"{where}parameter '{key}' = {v} is below its minimum {info.minimum}", key)
            if info.maximum is not None and v > info.maximum:
                raise ParamError(f"{where}parameter '{key}' = {v} is above its maximum {info.maximum}", key)
        kwargs[key] = v
    try:
        return params_cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ParamError(f"{where}{e}") from None


class Context(typing.Protocol):
    """What a stage sees of the runtime (or of the test harness)."""

    stage_id: str
    stopping: threading.Event

    def emit(self, port: str, msg: Any) -> None: ...

    def count(self, counter: str, n: int = 1) -> None: ...

    def log(self, text: str) -> None: ...

    def input_topics(self) -> dict[str, str]: ...

    def stale_inputs(self) -> set[str]:
        """Input ports whose producer is gone or silent past ``stale_after`` (none offline)."""
        ...

    def fail(self, reason: str) -> None:
        """This stage cannot go on: the runtime marks it failed and keeps the rest running;
        the test harness and offline runs raise ``TactoflowError(reason)``."""
        ...


class Stage:
    """Base class of every stage. Subclasses set the class attributes below."""

    name: ClassVar[str]
    kind: ClassVar[Kind]
    summary: ClassVar[str] = ""
    inputs: ClassVar[tuple[Port, ...]] = ()
    outputs: ClassVar[tuple[Port, ...]] = ()
    Params: ClassVar[type] = NoParams
    #: accepts any number of inputs, one per topic, of any registered type (recorders).
    dynamic_inputs: ClassVar[bool] = False
    #: outputs are decided by the parameters (replay): see :meth:`resolve_outputs`.
    dynamic_outputs: ClassVar[bool] = False
    #: queue size and policy of an input the YAML does not configure. Live stages drop the
    #: oldest message when behind; a recorder blocks instead, so it never loses data.
    default_queue: ClassVar[int] = 16
    default_policy: ClassVar[str] = "drop_oldest"

    def __init__(self, params: Any):
        self.params = params

    # -- declarations -------------------------------------------------------------------
    @classmethod
    def resolve_outputs(cls, params: Any) -> tuple[Port, ...]:
        """The output ports for these parameters (static stages: :attr:`outputs`)."""
        return cls.outputs

    @classmethod
    def describe(cls) -> dict[str, Any]:
        """The machine-readable declaration that `tactoflow plugins --json` prints."""
        return {
            "name": cls.name,
            "kind": Kind(cls.kind).value,
            "summary": cls.summary,
            "inputs": [dataclasses.asdict(p) for p in cls.inputs],
            "outputs": [dataclasses.asdict(p) for p in cls.outputs],
            "dynamic_inputs": cls.dynamic_inputs,
            "dynamic_outputs": cls.dynamic_outputs,
            "params": [_jsonable(dataclasses.asdict(p)) for p in param_infos(cls.Params)],
        }

    # -- lifecycle ----------------------------------------------------------------------
    def start(self, ctx: Context) -> None:
        """Create state. Called once before any message."""

    def run(self, ctx: Context) -> None:
        """Sources only: produce messages until ``ctx.stopping`` is set."""
        raise NotImplementedError(f"stage '{self.name}' is a source but has no run()")

    def process(self, port: str, msg: Any, ctx: Context) -> None:
        """Handle one input message; emit outputs with ``ctx.emit``."""
        raise NotImplementedError(f"stage '{self.name}' has inputs but no process()")

    def stop(self, ctx: Context) -> None:
        """Release resources. Called once, also after errors."""

    # -- live parameters ----------------------------------------------------------------
    def set_param(self, name: str, value: Any) -> Any:
        """Change one live-settable parameter; returns the coerced value."""
        infos = {p.name: p for p in param_infos(type(self.params))}
        if name not in infos:
            raise ParamError(f"stage '{self.name}' has no parameter '{name}'; valid: {', '.join(sorted(infos))}", name)
        if not infos[name].live:
            live = [n for n, p in infos.items() if p.live]
            raise ParamError(
                f"parameter '{name}' of '{self.name}' is not live-settable; live ones: {', '.join(live) or '(none)'}; "
                "change it in the YAML or with --set and restart", name)
        current = dataclasses.asdict(self.params)
        current[name] = value
        previous = self.params
        self.params = build_params(type(self.params), current)
        try:
            self.on_param_change(name)
        except BaseException:
            self.params = previous  # a refused value leaves the stage as it was
            raise
        return getattr(self.params, name)

    def on_param_change(self, name: str) -> None:
        """Hook for stages that derive state from a live parameter (filter coefficients)."""


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)
