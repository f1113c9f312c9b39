"""`tactoflow equilibrate`: each taxel's sensitivity under a light uniform press, relative to the patch
the checkpoints were fitted with (docs/sensor_path.md, "Equilibration")."""

from __future__ import annotations

import argparse

HELP = """\
Measure a patch's per-taxel sensitivity from a press recording: the patch lying flat, at rest
first (--rest-frames), then under one uniform press on every taxel (a flat plate with a known
weight: 1 kPa on the 30 x 30 mm patch is 92 g). Each taxel's response is the median of
(R0 - R) / R0 over the pressed frames (after --settle), R0 the median over the rest frames,
through the calibrate stage's divider formula.

Without --reference the file holds the responses only: a reference, recorded once with the
patch the checkpoints were fitted with (checkpoints/patch_press_seed0.json is the simulated
training patch's). With --reference the file also holds each taxel's sensitivity, its response
over the reference's, which the calibrate stage divides its output by:

  tactoflow sim flat-press --seed 1 --out press.mcap          # or record the real patch under a plate
  tactoflow equilibrate press.mcap --reference checkpoints/patch_press_seed0.json -o sens.json
  tactoflow run pipelines/live.yaml --set calib.sensitivity_file=sens.json
"""


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("equilibrate", help="a patch's per-taxel sensitivity from a uniform press, for the calibrate stage",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("press", help="MCAP recording of RawFrame frames: at rest, then under a uniform press")
    p.add_argument("-o", "--output", required=True, metavar="FILE.json", help="sensitivity file to write (JSON)")
    p.add_argument("--reference", metavar="REF.json",
                   help="the reference patch's file (same press); without it the output is a reference itself")
    p.add_argument("--rest-frames", type=int, default=40, help="frames at rest at the start (default 40)")
    p.add_argument("--settle", type=int, default=10, help="pressed frames skipped while the press settles (default 10)")
    p.add_argument("--press-kpa", type=float, default=1.0, help="the press, kPa (default 1); must match the reference's")
    p.add_argument("--topic", help="RawFrame topic of the recording (default: the only one)")
    p.add_argument("--r-ref-ohm", type=float, default=10_000.0, help="divider reference resistor (default 10000)")
    p.add_argument("--min-response", type=float, default=0.01,
                   help="smallest (R0 - R) / R0 a taxel must show under the press (default 0.01)")
    p.set_defaults(func=cmd_equilibrate)


def responses(frames: list, rest_frames: int, settle: int, r_ref_ohm: float):
    """[T, H, W] raw counts of one patch -> [H, W] median (R0 - R) / R0 over the pressed frames."""
    import numpy as np

    from tactoflow.errors import TactoflowError
    from tactoflow.stages.filters import adc_to_resistance

    a = np.stack(frames).astype(np.float64)
    if len(a) < rest_frames + settle + 5:
        raise TactoflowError(f"{len(a)} frames, but {rest_frames} at rest + {settle} settling + at least 5 pressed are "
                             "needed; record longer or lower --rest-frames/--settle")
    r = adc_to_resistance(a, r_ref_ohm)
    r0 = np.median(r[:rest_frames], axis=0)
    return np.median((r0 - r[rest_frames + settle:]) / r0, axis=0)


def cmd_equilibrate(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import numpy as np

    from tactoflow.commands.calibrate import _capture_mcap
    from tactoflow.errors import TactoflowError
    from tactoflow.stages.filters import SENSITIVITY_FORMAT, SENSITIVITY_VERSION, load_sensitivity

    if args.rest_frames < 1 or args.settle < 0:
        raise TactoflowError(f"--rest-frames {args.rest_frames} / --settle {args.settle}: give >= 1 and >= 0")
    if not (np.isfinite(args.press_kpa) and args.press_kpa > 0):
        raise TactoflowError(f"--press-kpa {args.press_kpa}: give the press in kPa, > 0")
    ref = load_sensitivity(args.reference, need_map=False) if args.reference else None
    if ref is not None and abs(ref["press_kpa"] - args.press_kpa) > 1e-9:
        raise TactoflowError(f"{args.reference} was pressed at {ref['press_kpa']:g} kPa, this recording at "
                             f"{args.press_kpa:g} (--press-kpa); press both patches alike")
    if ref is not None and ref["settings"].get("r_ref_ohm", args.r_ref_ohm) != args.r_ref_ohm:
        raise TactoflowError(f"{args.reference} was read with r_ref_ohm={ref['settings']['r_ref_ohm']:g}, this with "
                             f"{args.r_ref_ohm:g}; set --r-ref-ohm to the board's resistor")
    by_patch = _capture_mcap(args.press, 0, args.topic)
    if not by_patch:
        raise TactoflowError(f"{args.press} has no frames; record the patch at rest, then under the press")
    doc = {"format": SENSITIVITY_FORMAT, "version": SENSITIVITY_VERSION, "press_kpa": args.press_kpa,
           "r_ref_ohm": args.r_ref_ohm, "reference": args.reference, "recording": str(args.press), "patches": {}}
    for pid, frames in sorted(by_patch.items()):
        resp = responses(frames, args.rest_frames, args.settle, args.r_ref_ohm)
        weak = np.argwhere(resp < args.min_response)
        if len(weak):
            r, c = (int(v) for v in weak[0])
            raise TactoflowError(f"patch {pid}: taxel ({r}, {c}) changed by {resp[r, c]:.4f} under the press (and "
                                 f"{len(weak) - 1} more below {args.min_response:g}); press harder, or mask a dead taxel")
        entry = {"response": resp.tolist()}
        if ref is not None:
            refs = ref["patches"]
            base = refs.get(pid) or (next(iter(refs.values())) if len(refs) == 1 else None)
            if base is None:
                raise TactoflowError(f"patch {pid}: {args.reference} lists patches {sorted(refs)} and not {pid}; "
                                     "give a reference with one patch or with this id")
            if base["response"].shape != resp.shape:
                raise TactoflowError(f"patch {pid} is {resp.shape[0]}x{resp.shape[1]} taxels but {args.reference} is "
                                     f"{base['response'].shape[0]}x{base['response'].shape[1]}; use a reference of this sensor")
            sens = resp / base["response"]
            entry["sensitivity"] = sens.tolist()
        doc["patches"][str(pid)] = entry
        print(f"patch {pid}: {len(frames)} frames, response median {np.median(resp):.4f} "
              + (f"(range {resp.min():.4f}..{resp.max():.4f})" if ref is None else
                 f"sensitivity {sens.min():.3f}..{sens.max():.3f} (median {np.median(sens):.3f})"))
    out = Path(args.output)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {out}" + ("" if ref is not None else " (a reference: equilibrate other patches against it)"))
    return 0
