"""`tactoflow calibrate`: capture the resting baseline R0 (and optionally two-point gains) into a JSON file.

The frames come from a running source (the source stage of a pipeline, run here for N
frames: the real patch, the emulator, the simulator) or from an MCAP recording. The file
is what the ``calibrate`` stage loads with ``calibration_file`` (formulas in
``docs/sensor_path.md``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = """\
Capture the per-channel resting resistance R0 of each patch into a calibration file.

Keep the patch at rest while it records. SOURCE is a pipeline YAML (its RawFrame source
stage runs here for --frames frames; nothing else of the pipeline runs) or an .mcap
recording (its RawFrame topic). R0 is the per-channel median of the resistance over the
frames, through the same divider formula and settings as the pipeline's calibrate stage.
With two --load R_OHM=SOURCE captures (every channel replaced by a known resistor) the
per-channel two-point gain/offset is fitted first and stored too. Channels stuck at an
ADC rail are listed as dead (masked by the dead_channel stage).

  tactoflow calibrate pipelines/live.yaml -o calib.json --frames 400
  tactoflow calibrate recording.mcap -o calib.json
  tactoflow run pipelines/live.yaml --set calib.calibration_file=calib.json
"""


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="capture the resting baseline R0 into a calibration file",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", help="pipeline YAML (runs its source stage) or .mcap recording")
    p.add_argument("-o", "--output", required=True, metavar="FILE.json", help="calibration file to write (JSON)")
    p.add_argument("--frames", type=int, default=200, help="frames per patch to capture (default 200)")
    p.add_argument("--skip", type=int, default=0, help="frames to drop first (settling after power-up)")
    p.add_argument("--stage", help="which source stage of the pipeline (default: the only RawFrame source)")
    p.add_argument("--calib-stage", help="calibrate stage whose divider settings to use (default: the pipeline's only one)")
    p.add_argument("--topic", help="RawFrame topic of the recording (default: the only one)")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE", help="override a pipeline parameter")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for the frames from a live source")
    p.add_argument("--load", action="append", default=[], metavar="R_OHM=SOURCE",
                   help="two-point calibration: a capture with every channel on a known resistor (give exactly two)")
    p.add_argument("--r-ref-ohm", type=float, help="divider reference resistor (default: from the pipeline, else 10000)")
    p.add_argument("--vcc-v", type=float, help="divider supply voltage (default: from the pipeline, else 3.3)")
    p.add_argument("--vref-v", type=float, help="ADC full-scale voltage (default: from the pipeline, else 3.3)")
    p.add_argument("--divider", choices=["sensor_high", "sensor_low"], help="divider orientation (default: from the pipeline)")
    p.add_argument("--dead-counts", type=int, default=8, help="a channel whose median is <= this, or >= 4095 - this, is dead")
    p.set_defaults(func=cmd_calibrate)


def _capture_pipeline(path: str, frames: int, args) -> tuple[dict, object]:
    import threading

    from tactoflow.errors import TactoflowError
    from tactoflow.messages import RawFrame
    from tactoflow.pipeline import load_pipeline
    from tactoflow.stage import Kind
    from tactoflow.testing import HarnessContext

    spec = load_pipeline(path, args.set)
    sources = [s for s in spec.stages if s.cls.kind == Kind.SOURCE
               and any(p.type_name == RawFrame.type_name for p in s.out_ports.values())]
    if args.stage:
        sources = [s for s in sources if s.id == args.stage]
        if not sources:
            raise TactoflowError(f"--stage {args.stage}: not a RawFrame source of {path}; sources: "
                                 + ", ".join(s.id for s in spec.stages if s.cls.kind == Kind.SOURCE))
    if len(sources) != 1:
        raise TactoflowError(f"{path} has {len(sources)} RawFrame sources ({', '.join(s.id for s in sources) or 'none'}); "
                             "pick one with --stage ID")
    src = sources[0]
    calibs = [s for s in spec.stages if s.plugin == "calibrate" and (not args.calib_stage or s.id == args.calib_stage)]
    ctx = HarnessContext(src.id, {}, {}, max_outputs=frames)
    stage = src.cls(src.params)
    print(f"tactoflow calibrate: capturing {frames} frames from stage '{src.id}' ({src.plugin}) of {path}; keep the patch at rest",
          file=sys.stderr)
    stage.start(ctx)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            stage.run(ctx)
        except BaseException as e:  # noqa: BLE001 - re-raised in the calling thread
            errors.append(e)

    t = threading.Thread(target=run, name="tf-calibrate-source", daemon=True)
    t.start()
    t.join(args.timeout)
    ctx.stopping.set()
    t.join(5)
    stage.stop(ctx)
    if errors:
        raise errors[0]
    got = ctx.outputs.get(next(p for p, port in src.out_ports.items() if port.type_name == RawFrame.type_name), [])
    if len(got) < frames:
        raise TactoflowError(f"stage '{src.id}' gave {len(got)} of {frames} frames in {args.timeout:g} s; "
                             "check that the patch is streaming, or raise --timeout")
    return _by_patch(got), (calibs[0] if len(calibs) == 1 else None)


def _capture_mcap(path: str, frames: int, topic: str | None) -> dict:
    from tactoflow.errors import TactoflowError
    from tactoflow.messages import RawFrame
    from tactoflow.recording import inspect_file, read_messages

    info = inspect_file(path)
    if not info["mcap"]:
        raise TactoflowError(f"{path} is not an MCAP file; give a recording with RawFrame frames "
                             "(`tactoflow run ... --record F.mcap`), or a pipeline YAML whose source is the live patch")
    raw_topics = [t["topic"] for t in info["topics"] if t["tactoflow_type"] == RawFrame.type_name]
    if not raw_topics:
        fix = (f"it is damaged ({info['problems'][0]}); `tactoflow recover {path} OUT.mcap` salvages what is complete"
               if info["problems"] else "record a live patch with `tactoflow run PIPELINE.yaml --record F.mcap`")
        raise TactoflowError(f"{path} has no RawFrame topic; {fix}")
    if topic is None:
        if len(raw_topics) != 1:
            raise TactoflowError(f"{path} has {len(raw_topics)} RawFrame topics ({', '.join(raw_topics)}); pick one with --topic")
        topic = raw_topics[0]
    elif topic not in raw_topics:
        raise TactoflowError(f"{path} has no RawFrame topic '{topic}'; RawFrame topics: {', '.join(raw_topics)}")
    got = []
    for m in read_messages(path, topics=[topic]):
        got.append(RawFrame.decode(m.data))
    return _by_patch(got)


def _by_patch(frames: list) -> dict:
    import numpy as np

    out: dict[int, list] = {}
    for f in frames:
        out.setdefault(f.patch_id, []).append(np.asarray(f.adc))
    return out


def _capture(source: str, args, frames: int) -> tuple[dict, object]:
    from tactoflow.errors import TactoflowError

    p = Path(source)
    if not p.is_file():
        what = "is a folder" if p.is_dir() else "no such file"
        raise TactoflowError(f"{source}: {what}; give a pipeline YAML or an .mcap recording")
    if p.suffix == ".mcap":
        data, calib = _capture_mcap(source, frames, args.topic), None
    elif p.suffix in (".yaml", ".yml"):
        data, calib = _capture_pipeline(source, frames, args)
    else:
        raise TactoflowError(f"{source}: expected a .yaml pipeline or an .mcap recording")
    trimmed = {}
    for pid, adcs in data.items():
        adcs = adcs[args.skip: args.skip + args.frames]
        if len(adcs) < max(1, min(args.frames, 3)):
            raise TactoflowError(f"{source}: patch {pid} has only {len(adcs)} frames after --skip {args.skip}; record longer")
        shapes = {a.shape for a in adcs}
        if len(shapes) != 1:
            raise TactoflowError(f"{source}: patch {pid} frames have several shapes {sorted(shapes)}; capture one patch layout")
        trimmed[pid] = adcs
    return trimmed, calib


def cmd_calibrate(args) -> int:
    import datetime
    import json
    import re

    import numpy as np

    from tactoflow.errors import TactoflowError
    from tactoflow.stages.filters import ADC_MAX, Calibrate, Calibration, PatchCalibration, two_point
    from tactoflow.stage import build_params

    if args.frames < 1 or args.skip < 0:
        raise TactoflowError("--frames must be >= 1 and --skip >= 0")
    if args.load and len(args.load) != 2:
        raise TactoflowError(f"--load given {len(args.load)} times; two-point calibration needs exactly two, "
                             "e.g. --load 2200=low.mcap --load 47000=high.mcap")
    data, calib_params = _capture(args.source, args, args.frames + args.skip)
    settings = {"r_ref_ohm": 10_000.0, "vcc_v": 3.3, "vref_v": 3.3, "divider": "sensor_high"}
    if calib_params is not None:
        settings.update({k: getattr(calib_params.params, k) for k in settings})
    for key in settings:
        if getattr(args, key) is not None:
            settings[key] = getattr(args, key)
    stage = Calibrate(build_params(Calibrate.Params, dict(settings), where="tactoflow calibrate: "))
    stage.start(None)

    gains: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if args.load:
        loads = []
        for item in args.load:
            m = re.fullmatch(r"\s*([0-9.eE+]+)\s*=(.+)", item)
            if not m:
                raise TactoflowError(f"--load {item!r}: expected R_OHM=SOURCE, e.g. --load 2200=low.mcap")
            ldata, _ = _capture(m.group(2), args, args.frames + args.skip)
            loads.append((float(m.group(1)), {pid: np.median(np.stack(a), axis=0) for pid, a in ldata.items()}))
        (ra, ma), (rb, mb) = loads
        for pid in data:
            if pid not in ma or pid not in mb:
                raise TactoflowError(f"patch {pid}: missing from a --load capture; capture both loads on every patch")
            gains[pid] = two_point(ma[pid], ra, mb[pid], rb, **{k: settings[k] for k in settings})

    patches = {}
    lines = []
    for pid, adcs in sorted(data.items()):
        stack = np.stack(adcs).astype(np.float64)  # [T, H, W]
        pc = PatchCalibration()
        if pid in gains:
            pc.gain, pc.offset = gains[pid]
        r = np.stack([stage.resistance(a, pc) for a in stack])  # [T, H, W] ohm
        pc.r0_ohm = np.median(r, axis=0)
        med_counts = np.median(stack, axis=0)
        dead = np.argwhere((med_counts <= args.dead_counts) | (med_counts >= ADC_MAX - args.dead_counts))
        pc.dead = tuple((int(a), int(b)) for a, b in dead)
        spread = float(np.median(np.std(r, axis=0) / pc.r0_ohm))
        patches[pid] = pc
        lines.append(f"  patch {pid}: {len(adcs)} frames {stack.shape[1]}x{stack.shape[2]}, R0 median {np.median(pc.r0_ohm):.0f} ohm "
                     f"(min {pc.r0_ohm.min():.0f}, max {pc.r0_ohm.max():.0f}), frame-to-frame spread {100 * spread:.2f} %, "
                     f"dead {list(pc.dead) or 'none'}" + (", two-point gain/offset fitted" if pid in gains else ""))
        if spread > 0.05:
            lines.append(f"  warning: patch {pid} varied by {100 * spread:.1f} % while recording; was it at rest?")
    cal = Calibration(patches=patches, settings=settings)
    doc = cal.to_json()
    doc["source"] = str(args.source)
    doc["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    out = Path(args.output)
    try:
        out.write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as e:
        raise TactoflowError(f"cannot write {out}: {e.strerror}; choose another --output") from None
    print(f"wrote {out}: {len(patches)} patch(es), r_ref {settings['r_ref_ohm']:g} ohm, vcc {settings['vcc_v']:g} V, "
          f"vref {settings['vref_v']:g} V, {settings['divider']}")
    print("\n".join(lines))
    calib_id = calib_params.id if calib_params is not None else "CALIB_STAGE"
    print(f"use it: --set {calib_id}.calibration_file={out}")
    return 0
