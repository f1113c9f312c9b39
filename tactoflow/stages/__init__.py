"""Built-in generic stages. They register through the same hook as any third-party plugin."""

from __future__ import annotations

from tactoflow import hookimpl
from tactoflow.messages import BUILTIN_MESSAGES


@hookimpl
def tactoflow_register_messages(registry) -> None:
    for cls in BUILTIN_MESSAGES:
        registry.add(cls)


@hookimpl
def tactoflow_register_stages(registry) -> None:
    from tactoflow.stages.filters import Calibrate, IIRLowPass, MedianFilter
    from tactoflow.stages.record import Record
    from tactoflow.stages.replay import McapReplay
    from tactoflow.stages.rerun_sink import RerunSink
    from tactoflow.stages.sim_patch import SimPatch

    for cls in (SimPatch, McapReplay, Calibrate, IIRLowPass, MedianFilter, Record, RerunSink):
        registry.add(cls)
