"""The `tactoflow` command line. Every verb has --help; user errors print one line, exit 2."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NoReturn

from tactoflow import __version__
from tactoflow.commands import number
from tactoflow.errors import TactoflowError, where_relative

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def _fmt_time(ns: int | None) -> str:
    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + "Z"


# ------------------------------------------------------------------------------ verbs


def cmd_plugins(args: argparse.Namespace) -> int:
    from tactoflow.plugins import get_plugins

    plugins = get_plugins()
    rows = []
    for cls in plugins.stages:
        d = cls.describe()
        d["plugin"] = plugins.stages.owner(cls.name)
        rows.append(d)
    if args.json:
        print(json.dumps({"stages": rows, "messages": plugins.messages.names()}, indent=2))
        return 0
    for d in rows:
        print(f"{d['name']}  [{d['kind']}]  from {d['plugin']}")
        if d["summary"]:
            print(f"    {d['summary']}")
        for p in d["inputs"]:
            print(f"    in   {p['name']:<10} {p['type_name']:<28} {p['description']}")
        if d["dynamic_inputs"]:
            print("    in   (any topics, one port per topic)")
        for p in d["outputs"]:
            print(f"    out  {p['name']:<10} {p['type_name']:<28} {p['description']}")
        if d["dynamic_outputs"]:
            print("    out  (decided by the parameters: one port per recorded topic)")
        for p in d["params"]:
            default = "(required)" if p["required"] else repr(p["default"])
            live = " [live]" if p["live"] else ""
            print(f"    --set {d['name']}.{p['name']}: {p['type']} = {default}{live}  {p['description']}")
        print()
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from tactoflow.pipeline import check_stage_files, load_pipeline

    spec = load_pipeline(args.pipeline, args.set, node=args.node)
    if args.node is not None and args.node not in spec.nodes:
        raise TactoflowError(f"--node {args.node}: pipeline '{spec.name}' has nodes {', '.join(spec.nodes)}")
    check_stage_files(spec, args.node)
    print(f"{args.pipeline}: ok: pipeline '{spec.name}', {len(spec.stages)} stages on nodes {', '.join(spec.nodes)}, "
          f"{len(spec.topics)} topics")
    return 0


def _add_record(spec: Any, path: str, topics: list[str] | None, node: str | None) -> None:
    from tactoflow.pipeline import InputSpec, StageSpec
    from tactoflow.plugins import get_plugins
    from tactoflow.stage import build_params

    cls = get_plugins().stages.get("record")
    here = [node] if node else spec.nodes
    produced_here = [t for s in spec.stages if s.node in here for t in s.outputs.values()]
    chosen = topics or produced_here
    for t in chosen:
        if t not in spec.topics:
            raise TactoflowError(f"--record-topic '{t}' is not a topic of pipeline '{spec.name}'; topics: {', '.join(sorted(spec.topics))}")
    if not chosen:
        raise TactoflowError("--record: this node produces no topic; name some with --record-topic")
    spec.stages.append(StageSpec(
        id="_record", plugin="record", cls=cls, params=build_params(cls.Params, {"path": path}),
        node=here[0], inputs=[InputSpec(port=t, topic=t, queue=4096, policy="block") for t in chosen],
        outputs={}, in_ports={}, out_ports={}, where="--record"))


def cmd_run(args: argparse.Namespace) -> int:
    from tactoflow.pipeline import check_stage_files, load_pipeline
    from tactoflow.runtime import format_summary, run_pipeline

    spec = load_pipeline(args.pipeline, args.set, node=args.node)
    if args.node is None or args.node in spec.nodes:  # an unknown --node: run_pipeline names the nodes
        check_stage_files(spec, args.node)
    if args.record:
        _add_record(spec, args.record, args.record_topic, args.node)
    listen = [args.listen] if args.listen else None
    where = f"node '{args.node}'" if args.node else f"all nodes ({', '.join(spec.nodes)})"
    print(f"tactoflow: running pipeline '{spec.name}' from {args.pipeline}, {where}; Ctrl-C stops", file=sys.stderr)
    final = run_pipeline(spec, args.node, duration=args.duration, listen=listen, status_interval=args.status_interval)
    if args.json:
        print(json.dumps(final, indent=2, default=str))
    else:
        print(format_summary(final), file=sys.stderr)
        print(f"stopped: {final['stop_reason']}", file=sys.stderr)
    failed = [sid for sid, s in final["stages"].items() if s["state"] == "failed"]
    return 1 if failed else 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from tactoflow.recording import inspect_file

    info = inspect_file(args.file)
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0 if not info["problems"] else 1
    print(f"{info['path']}: {info['size_bytes']} bytes, {info['message_count']} messages, "
          f"{'complete' if info['complete'] else 'INCOMPLETE'}, summary {'present' if info['summary'] else 'absent'}")
    print(f"  time: {_fmt_time(info['start_ns'])} .. {_fmt_time(info['end_ns'])}"
          + (f" ({(info['end_ns'] - info['start_ns']) / 1e9:.3f} s)" if info["start_ns"] is not None else ""))
    if info["topics"]:
        print(f"  {'topic':<32} {'count':>8}  {'schema':<28} type")
        for t in info["topics"]:
            print(f"  {t['topic']:<32} {t['count']:>8}  {t['schema'] or '(none)':<28} {t['tactoflow_type'] or '-'}")
    for n in info.get("notes", []):
        print(f"  note: {n}")
    for p in info["problems"]:
        print(f"  problem: {p}")
    return 0 if not info["problems"] else 1


def cmd_recover(args: argparse.Namespace) -> int:
    from tactoflow.recording import inspect_file, recover

    info = recover(args.input, args.output)
    after = inspect_file(args.output)
    print(f"recovered {info['messages']} messages from {info['chunks_recovered']} chunks of {args.input} into {args.output}"
          + (f"; skipped {info['chunks_damaged']} damaged chunks" if info["chunks_damaged"] else ""))
    for p in info["problems"]:
        print(f"  note: {p}")
    if not info["messages"]:
        print(f"tactoflow: warning: {args.input} held no complete chunk, so {args.output} has no messages "
              f"(`tactoflow inspect {args.input}` shows what is damaged)", file=sys.stderr)
    return 0 if after["complete"] else 1


def add_client_args(p: argparse.ArgumentParser, default_name: str, name_help: str) -> None:
    """--pipeline / --connect / --pipeline-file / --as: how a CLI tool joins a running pipeline."""
    p.add_argument("--pipeline", default=None, help=f"{name_help} (default: the --pipeline-file's name, else {default_name!r})")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help=f"zenoh endpoint of the hub (default: the --pipeline-file's zenoh.listen, else {DEFAULT_CONNECT})")
    p.add_argument("--pipeline-file", metavar="PIPELINE.yaml",
                   help="take the pipeline name, the hub endpoint and the zenoh tls/auth blocks from this file "
                        "(needed to join a pipeline that uses TLS or passwords)")
    p.add_argument("--as", dest="identity", metavar="NODE",
                   help="with --pipeline-file: present this node's certificate / user (default: the hub node)")
    p.set_defaults(client_default_name=default_name)


def open_client(args: argparse.Namespace) -> Any:
    """The Zenoh client session of `top`, `param` and `replay`, from their --pipeline/--connect/--pipeline-file/--as."""
    from tactoflow.transport import Transport

    connect = [args.connect] if args.connect else None
    if args.pipeline_file:
        from tactoflow.pipeline import load_pipeline

        spec = load_pipeline(args.pipeline_file)
        transport = Transport.client_for(spec, identity=args.identity, connect=connect, name=args.pipeline)
    else:
        if args.identity:
            raise TactoflowError("--as NODE needs --pipeline-file (the credentials of NODE come from the pipeline)")
        transport = Transport.client(args.pipeline or args.client_default_name, connect or [DEFAULT_CONNECT])
    args.pipeline = transport.prefix.rsplit("/", 1)[-1]
    args.connect = ",".join(transport.endpoints["connect"])
    return transport


def cmd_replay(args: argparse.Namespace) -> int:
    from tactoflow.plugins import get_plugins
    from tactoflow.recording import inspect_file, read_messages

    info = inspect_file(args.file)
    types = {t["topic"]: t["tactoflow_type"] for t in info["topics"] if t["tactoflow_type"]}
    if not types:
        raise TactoflowError(f"{args.file} has no tactoflow topics to replay; `tactoflow inspect {args.file}` shows what it holds")
    chosen = args.topic or sorted(types)
    for t in chosen:
        if t not in types:
            raise TactoflowError(f"{args.file} has no tactoflow topic '{t}'; recorded: {', '.join(sorted(types))}")
    registry = get_plugins().messages
    for t in chosen:
        registry.get(types[t])
    transport = open_client(args)
    pubs = {t: transport.publisher(t, reliable_block=True) for t in chosen}
    # until the pipeline subscribes to one of the topics (up to --wait), then briefly for the others:
    # a topic it does not read at all would otherwise hold the replay for the whole --wait
    unmatched = transport.wait_for_subscribers(chosen, args.wait, first=True)
    if unmatched and len(unmatched) < len(chosen):
        unmatched = transport.wait_for_subscribers(unmatched, 2.0)
    if len(unmatched) == len(chosen):  # sent now, every message would go nowhere
        transport.close()
        raise TactoflowError(f"nothing subscribes to {', '.join(chosen)} of pipeline '{args.pipeline}' at {args.connect} "
                             f"after {args.wait:g} s; start the pipeline first, or check --pipeline / --connect")
    for t in unmatched:
        print(f"tactoflow: warning: nothing subscribes to topic '{t}'; its messages go nowhere", file=sys.stderr)
    time.sleep(args.warmup)
    sent = 0
    try:
        while True:
            first = None
            wall0 = time.perf_counter()
            for rm in read_messages(args.file, topics=chosen):
                if first is None:
                    first = rm.log_time_ns
                if args.rate > 0:
                    delay = wall0 + (rm.log_time_ns - first) * 1e-9 / args.rate - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                pubs[rm.topic](rm.data)
                sent += 1
            if not args.loop:
                break
    except KeyboardInterrupt:
        pass
    finally:
        transport.close()
    print(f"replayed {sent} messages of {', '.join(chosen)} onto tactoflow/@v1/{args.pipeline}/", file=sys.stderr)
    return 0


def cmd_param(args: argparse.Namespace) -> int:
    stage, dot, name = args.target.partition(".")
    if not dot or not stage or not name:
        raise TactoflowError(f"{args.target!r}: expected STAGE.PARAM, e.g. lowpass.cutoff_hz")
    transport = open_client(args)
    try:
        payload = None
        if args.action == "set":
            if args.value is None:
                raise TactoflowError("param set needs a VALUE, e.g. `tactoflow param set lowpass.cutoff_hz 8`")
            import yaml

            payload = json.dumps(yaml.safe_load(args.value)).encode()
        replies: list = []
        deadline = time.monotonic() + args.timeout
        while not replies and time.monotonic() < deadline:
            replies = transport.get(f"@param/{stage}/{name}", payload=payload, timeout=min(1.0, args.timeout))
        if not replies:
            raise TactoflowError(f"no running pipeline answered for {args.target} at {args.connect}; "
                                 "is it running, and is the stage id right?")
        for _, data in replies:
            doc = json.loads(data)
            if "error" in doc:
                raise TactoflowError(doc["error"])
            print(f"{doc['stage']}.{doc['param']} = {json.dumps(doc['value'])}")
    finally:
        transport.close()
    return 0


# ------------------------------------------------------------------------------ parser


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's one-line errors: a bad option prints what is wrong and where the
    options are listed, not the whole usage block (subcommand parsers inherit the class)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}; `{self.prog} --help` lists the options\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The CLI's parser. Given ``argv`` whose verb is built in, plugin verbs are not loaded.

    Loading them imports every plugin (scipy, numba, the renderer: seconds on a busy machine),
    which `tactoflow top` or `inspect` should not wait for; any other verb, no verb and
    ``--help`` load them.
    """
    p = _Parser(
        prog="tactoflow",
        description="Camera-free 3D deformation reconstruction from tactile arrays: run, record, replay and inspect pipelines.")
    p.add_argument("--version", action="version", version=f"tactoflow {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = p.add_subparsers(dest="verb", metavar="VERB")

    r = sub.add_parser("run", help="run a pipeline (all nodes, or one with --node)",
                       description="Run a YAML pipeline. Stages on other nodes run in other processes started with --node.")
    r.add_argument("pipeline", help="pipeline YAML, e.g. pipelines/demo.yaml")
    r.add_argument("--node", help="run only the stages of this node (the others run elsewhere)")
    r.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE", help="override a parameter (repeatable)")
    r.add_argument("--duration", type=number(float, 0, strict=True), help="stop after this many seconds")
    r.add_argument("--record", metavar="FILE.mcap", help="also record topics of this node to an MCAP file")
    r.add_argument("--record-topic", action="append", metavar="TOPIC", help="topic to record (repeatable; default: all produced here)")
    r.add_argument("--listen", metavar="ENDPOINT", help="zenoh endpoint of the hub, overriding the pipeline (e.g. tcp/127.0.0.1:7450)")
    r.add_argument("--status-interval", type=number(float, 0), default=5.0, help="seconds between status lines on stderr (0 = none)")
    r.add_argument("--json", action="store_true",
                   help="print the final stats as JSON on stdout (the only thing on stdout: Zenoh's log lines go to stderr)")
    r.set_defaults(func=cmd_run, uses_zenoh=True)

    v = sub.add_parser("validate", help="load and check a pipeline without running it",
                       description="Load a YAML pipeline and check it without running it: keys, plugins, "
                                   "parameters, topics, and that the files its stages read exist here.")
    v.add_argument("pipeline", help="pipeline YAML, e.g. pipelines/demo.yaml")
    v.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="override a parameter, as `tactoflow run --set` (repeatable)")
    v.add_argument("--node", help="check the files of this node's stages only (a multi-host pipeline's other nodes "
                                  "read theirs on their own machines)")
    v.set_defaults(func=cmd_validate)

    pl = sub.add_parser("plugins", help="list every stage with its kind, ports and parameters")
    pl.add_argument("--json", action="store_true", help="machine-readable output")
    pl.set_defaults(func=cmd_plugins)

    i = sub.add_parser("inspect", help="summarise an MCAP file (topics, schemas, counts, time range, damage)")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_inspect)

    rc = sub.add_parser("recover", help="salvage every complete chunk of a damaged or unfinished MCAP file")
    rc.add_argument("input")
    rc.add_argument("output")
    rc.set_defaults(func=cmd_recover)

    rp = sub.add_parser("replay", help="republish recorded topics over Zenoh to a running pipeline")
    rp.add_argument("file")
    add_client_args(rp, "replay", "pipeline name (Zenoh namespace) to publish under")
    rp.add_argument("--topic", action="append", help="topic to replay (repeatable; default: all)")
    rp.add_argument("--rate", type=number(float, 0), default=1.0, help="1 = original timing, 2 = twice as fast, 0 = as fast as possible")
    rp.add_argument("--loop", action="store_true", help="start again at the end (Ctrl-C stops)")
    rp.add_argument("--wait", type=number(float, 0), default=10.0, help="seconds to wait for the pipeline to subscribe to the topics")
    rp.add_argument("--warmup", type=number(float, 0), default=0.5, help="seconds to wait after that before sending")
    rp.set_defaults(func=cmd_replay, uses_zenoh=True)

    pa = sub.add_parser("param", help="read or change a live parameter of a running pipeline")
    pa.add_argument("action", choices=["get", "set"])
    pa.add_argument("target", metavar="STAGE.PARAM")
    pa.add_argument("value", nargs="?", help="new value (YAML scalar) for set")
    add_client_args(pa, "*", "pipeline name ('*': any running pipeline)")
    pa.add_argument("--timeout", type=number(float, 0, strict=True), default=3.0)
    pa.set_defaults(func=cmd_param, uses_zenoh=True)
    _add_plugin_commands(sub, _first_positional(argv))
    return p


def _first_positional(argv: list[str] | None) -> str | None:
    """The verb of a command line: its first token that is not an option (-v, --version)."""
    return next((a for a in (sys.argv[1:] if argv is None else argv) if not a.startswith("-")), None)


def _add_plugin_commands(sub: Any, verb: str | None = None) -> None:
    """Verbs from tactoflow/commands/*.py (each has ``add_commands(subparsers)``) and from plugins."""
    import importlib
    import pkgutil

    from tactoflow import commands

    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"tactoflow.commands.{info.name}")
        module.add_commands(sub)
    if verb in sub.choices:  # a built-in verb: the plugins' verbs are not needed
        return
    try:
        from tactoflow.plugins import get_plugins

        get_plugins().manager.hook.tactoflow_add_commands(subparsers=sub)
    except TactoflowError as e:
        print(f"tactoflow: warning: plugin commands unavailable: {e}", file=sys.stderr)


def _path_fix(e: OSError) -> str:
    """What a file-system error on a path the user gave means, and the fix, in a few words."""
    if isinstance(e, IsADirectoryError):
        return "is a folder; give a file path"
    if isinstance(e, (FileExistsError, NotADirectoryError)):
        return "a file is in the way of a folder; give a folder path, or move the file"
    if isinstance(e, FileNotFoundError):
        return f"not found{where_relative(e.filename)}; check the path (its folder must exist)"
    if isinstance(e, PermissionError):
        return "permission denied; pick a path you may read or write"
    return f"{e.strerror or e}; check the path"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = logging.WARNING if args.verbose == 0 else (logging.INFO if args.verbose == 1 else logging.DEBUG)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.verb is None:
        parser.print_help()
        return 2
    try:
        if getattr(args, "uses_zenoh", False):
            from tactoflow.transport import zenoh_log_to_stderr

            # Zenoh's logger writes to fd 1: keep stdout for our output (`run --json`, `top`, `param`)
            with zenoh_log_to_stderr():
                return int(args.func(args) or 0)
        return int(args.func(args) or 0)
    except TactoflowError as e:
        print(f"tactoflow: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `tactoflow inspect F | head`: the reader left
        return 0
    except OSError as e:
        if e.filename is None:  # not about a path the user gave: a bug, keep the traceback
            raise
        print(f"tactoflow: error: {e.filename}: {_path_fix(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
