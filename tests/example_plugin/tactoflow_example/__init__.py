"""A tiny third-party plugin: one filter stage that scales tactile frames.

Shaped like a package a stranger could publish: its pyproject.toml registers this module
under the `tactoflow` entry-point group; tactoflow itself knows nothing about it.
"""

from dataclasses import dataclass

import tactoflow
from tactoflow.messages import TactileFrame
from tactoflow.stage import Kind, Port, Stage, param


class Scale(Stage):
    name = "example_scale"
    kind = Kind.FILTER
    summary = "multiply tactile values by a factor (example third-party stage)"
    inputs = (Port("in", TactileFrame.type_name, "tactile frames"),)
    outputs = (Port("out", TactileFrame.type_name, "scaled tactile frames"),)

    @dataclass(frozen=True, kw_only=True)
    class Params:
        factor: float = param(2.0, "multiplier", live=True)

    def process(self, port, msg, ctx):
        ctx.emit("out", TactileFrame(patch_id=msg.patch_id, time_ns=msg.time_ns, seq=msg.seq,
                                     values=msg.values * self.params.factor))


@tactoflow.hookimpl
def tactoflow_register_stages(registry):
    registry.add(Scale)


def _cmd_hello(args):
    print(f"hello from tactoflow-example, {args.who}")
    return 0


@tactoflow.hookimpl
def tactoflow_add_commands(subparsers):
    p = subparsers.add_parser("example-hello", help="say hello (example third-party verb)")
    p.add_argument("who", nargs="?", default="world")
    p.set_defaults(func=_cmd_hello)
