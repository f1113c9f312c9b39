"""`tactoflow sim SCENE --out FILE.mcap|DIR/`: simulated datasets (docs/datasets.md)."""

from __future__ import annotations

import argparse
import sys
import time

_SCENES = ("fabric", "fabric-train", "fabric-val", "beam-train", "beam-val", "robot-val", "pneunet-bend", "finger-twist", "robot", "wallet", "flat-press")

_EPILOG = """\
scenes:
  fabric        fabric rig, train orientations 0..170 deg (or --orientation DEG), bend and twist (or --motion)
  fabric-train  training split: 18 orientations x bend, twist (36 sequences; x (1 + M) with --mounts M)
  fabric-val    validation split: held-out orientations 15, 75, 135 deg x bend, twist (6 sequences)
  beam-train    second training rig: 5 plain silicone beams x bend, twist, each both ways x 6 patch
                angles (120 sequences; --motion picks one motion; docs/training.md, "A beam rig")
  beam-val      its validation split: 2 held-out beams x the same motions x patch angles 15, 75,
                -45 deg (24 sequences)
  robot-val     validation robots: a chambered bender and a fibre tube in other sizes than the
                test robots x patch angles 0, 45 deg (4 sequences; --angles, --motion pick)
  pneunet-bend  test: procedural PneuNet-like chambered bending actuator under a pressure ramp
  finger-twist  test: procedural fibre-reinforced twisting tube under a pressure ramp
  robot         test: your mesh (--robot MESH, watertight, mm), bend or twist (--motion)
  wallet        test: a wallet-sized slab pressed by a fingertip, patch on its face
  flat-press    the patch lying flat, 40 frames at rest then 40 under a uniform --press-kpa
                (default 1): a raw recording (no ground truth) for `tactoflow equilibrate`; --seed
                picks the patch (docs/sensor_path.md, "Equilibration")

--out FILE.mcap writes one sequence; --out DIR/ writes one MCAP per sequence into DIR
(a scene with several sequences needs the directory form). Same --seed, same bytes.
--mounts M adds, per fabric sequence, M re-readings of the same motion by a patch that
rests curved (wrapped round a 10-40 mm radius along u or v; --mount-radius LO,HI and
--mount-axis any change that); --laminated flat has a robot's patch read
the body's own rest curvature too (made flat, wrapped on) instead of only its change;
--patch-angle DEG turns a robot's patch about its normal (docs/sensor_model.md, "Rest
curvature", and docs/training.md, "Twist about the patch's own axes"; docs/results.md
evaluates 45 as a second mount). --neutral-offset MM bends the beam rig's beams about a
strain-limiting layer MM inside the patch face (docs/training.md, "A strain-limiting layer on
the rig's beams"). --gravity sets a robot's dead load (0,0,0: none) and
--sensor KEY=VALUE one patch model parameter (docs/training.md, "Where the robots'
bending error comes from", uses both).

examples:
  tactoflow sim fabric-train --out data/train/
  tactoflow sim fabric --motion bend --orientation 30 --out bend30.mcap
  tactoflow sim robot --robot ../shared/assets/robots/soft_finger.stl --motion twist --out finger.mcap
"""


def _floats(text: str) -> tuple[float, ...]:
    """'a,b,c' (spaces allowed) -> its numbers; () when a part is not a number."""
    try:
        return tuple(float(p) for p in text.replace(" ", "").split(",") if p)
    except ValueError:
        return ()


def _pair(text: str) -> tuple[float, float]:
    vals = _floats(text)
    if len(vals) != 2:
        raise argparse.ArgumentTypeError(f"{text!r} is not LO,HI; give two numbers in mm, e.g. 5,40")
    return vals


def _patch_at(text: str):
    vals = _floats(text)
    if len(vals) == 1:
        return vals[0]
    if len(vals) == 3:
        return vals
    raise argparse.ArgumentTypeError(f"{text!r}: give S (mm from the base) or X,Y,Z (mm)")


def _vector3(text: str):
    vals = _floats(text)
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: give X,Y,Z in m/s^2, e.g. 0,-9.81,0 (0,0,0 for none)")
    return vals


def _angles(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give patch angles in degrees, comma-separated, e.g. 15,45,-45") from None


def cmd_sim(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tactoflow.errors import TactoflowError
    from tactoflow.sim.catalogue import MOUNT_RADIUS_MM, SimOptions, check_options, count, generate, sensor_overrides
    from tactoflow.sim.dataset import file_name, write_sequence

    o = SimOptions(seed=args.seed, points=args.points, key_poses=args.key_poses, between=args.between,
                   rate_hz=args.rate_hz, r_ref_ohm=args.r_ref_ohm, motion=args.motion, orientation_deg=args.orientation,
                   robot=args.robot, patch_side=args.patch_side, patch_at=args.patch_at, mechanics=args.mechanics,
                   mounts=args.mounts, mount_radius_mm=args.mount_radius or MOUNT_RADIUS_MM, mount_axis=args.mount_axis,
                   laminated=args.laminated, patch_angle_deg=args.patch_angle, angles_deg=args.angles, gravity=args.gravity,
                   neutral_offset_mm=args.neutral_offset,
                   sensor=sensor_overrides(args.sensor))
    check_options(args.scene, o)
    if args.press_kpa is not None and args.scene != "flat-press":
        raise TactoflowError(f"--press-kpa applies to the flat-press scene only (not {args.scene}); drop it")
    if args.scene == "flat-press":
        return _flat_press(args, o)
    out = Path(args.out)
    as_dir = args.out.endswith(("/", "\\")) or out.is_dir()
    n = count(args.scene, o)
    if not as_dir:
        if out.suffix != ".mcap":
            raise TactoflowError(f"--out {args.out}: give FILE.mcap or a folder ending in / (DIR/)")
        if n > 1:
            pick = "--orientation" if args.scene.startswith("fabric") else "--angles" if args.scene == "robot-val" else ""
            raise TactoflowError(f"scene {args.scene} makes {n} sequences; pass --out DIR/ (one MCAP each)"
                                 + (f", or choose one with --motion and {pick}" if pick else ""))
        if not out.parent.exists():
            raise TactoflowError(f"--out {out}: folder {out.parent} does not exist; create it first")
    else:
        out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    for i, item in enumerate(generate(args.scene, o), 1):
        path = out / file_name(item.sequence.name) if as_dir else out
        t0 = time.perf_counter()
        write_sequence(path, item)
        s = item.sequence
        print(f"[{i}/{n}] {path}: {s.name}, split {item.split}, {s.n_frames} frames + {s.rest_adc.shape[0]} rest, "
              f"{s.canonical_points.shape[0]} Gaussians, written in {time.perf_counter() - t0:.1f} s", flush=True)
    print(f"{n} sequence(s) in {time.perf_counter() - t_all:.1f} s", file=sys.stderr)
    return 0


def _flat_press(args: argparse.Namespace, o) -> int:
    from pathlib import Path

    from tactoflow.errors import TactoflowError
    from tactoflow.sim.catalogue import patch_model
    from tactoflow.sim.press import flat_press_recording

    out = Path(args.out)
    if out.suffix != ".mcap":
        raise TactoflowError(f"--out {args.out}: flat-press writes one recording; give FILE.mcap")
    if not out.parent.exists():
        raise TactoflowError(f"--out {out}: folder {out.parent} does not exist; create it first")
    kpa = 1.0 if args.press_kpa is None else float(args.press_kpa)
    n = flat_press_recording(out, patch_model(o), kpa, rate_hz=o.rate_hz, meta={"seed": o.seed, "r_ref_ohm": f"{o.r_ref_ohm:g}"})
    print(f"{out}: patch seed {o.seed}, {n} raw frames (40 at rest, then 40 under {kpa:g} kPa)")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser(
        "sim", help="simulate a scene (fabric rig, robots, wallet) into MCAP datasets with ground truth",
        description="Simulate the fabric training rig, an unseen robot or the wallet press through the Velostat "
                    "patch model, and write MCAP datasets: raw frames, a rest calibration segment, ground-truth "
                    "Gaussian centres, mesh and centreline per frame, metadata and the canonical Gaussians "
                    "(layout: docs/datasets.md).",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", choices=_SCENES, metavar="SCENE", help="one of: " + ", ".join(_SCENES))
    p.add_argument("--out", required=True, help="FILE.mcap (one sequence) or DIR/ (one MCAP per sequence)")
    p.add_argument("--seed", type=int, default=0, help="seed: patch spreads, noise, Gaussian sampling (0..2**32-1)")
    p.add_argument("--robot", metavar="MESH", help="robot scene: watertight STL/OBJ/PLY in mm, long axis = body axis")
    p.add_argument("--orientation", type=float, metavar="DEG", help="fabric: clamp axis orientation, 0 <= DEG < 180")
    p.add_argument("--motion", choices=("bend", "twist"), help="fabric, beam-train, beam-val: one motion (default both); robot: bend or twist")
    p.add_argument("--points", type=int, default=20_000, metavar="N", help="canonical Gaussians tracked (16..200000; default 20000)")
    p.add_argument("--key-poses", type=int, default=20, metavar="K", help="key poses per motion (2..200; paper 20)")
    p.add_argument("--between", type=int, default=8, metavar="B", help="frames between key poses (0..64; paper 8-16)")
    p.add_argument("--rate-hz", type=float, default=200.0, help="sensor scan rate (200..500 Hz)")
    p.add_argument("--r-ref-ohm", type=float, default=10_000.0, help="divider reference resistor (default 10000, the firmware board)")
    p.add_argument("--patch-side", choices=("+x", "-x", "+y", "-y", "+z", "-z"), help="robots: face carrying the patch")
    p.add_argument("--patch-at", type=_patch_at, metavar="S|X,Y,Z",
                   help="robots: patch centre, mm from the base along the body, or a surface point x,y,z (mm)")
    p.add_argument("--mechanics", default="sheet", choices=("sheet", "closed_form"),
                   help="fabric: sheet statics (default) or the closed-form oracle (fast)")
    p.add_argument("--mounts", type=int, default=0, metavar="M",
                   help="fabric: curved-rest re-readings per sequence (0..4; default 0)")
    p.add_argument("--mount-radius", type=_pair, metavar="LO,HI",
                   help="fabric, with --mounts: the wrap radii in mm, drawn uniformly in curvature (default 10,40)")
    p.add_argument("--mount-axis", default="uv", choices=("uv", "any"),
                   help="fabric, with --mounts: bend the mounts along u or v (default) or along any direction")
    p.add_argument("--patch-angle", type=float, default=0.0, metavar="DEG",
                   help="robots: patch turned about its normal, -90 < DEG <= 90 (default 0: rows along the body)")
    p.add_argument("--angles", type=_angles, metavar="DEG,DEG,...",
                   help="beam-train, beam-val: the patch angles to simulate instead of the scene's own (0: rows along "
                        "the beam; negative first: --angles=-15,-45,-75)")
    p.add_argument("--neutral-offset", type=float, default=0.0, metavar="MM",
                   help="beam-train, beam-val with --motion bend: beams with a strain-limiting layer on the patch face, "
                        "their neutral line MM inside it (0 < MM < 5; the bending robots' is 1; default 0: none, the "
                        "section's centre)")
    p.add_argument("--laminated", default="body", choices=("body", "flat"),
                   help="robots: the patch laminated in the body's rest shape, reading only the change of curvature "
                        "(default), or made flat and wrapped on, reading the body's rest curvature too")
    p.add_argument("--gravity", type=_vector3, metavar="X,Y,Z",
                   help="robots: the dead load in m/s^2, mesh frame (default 0,-9.81,0: a horizontal cantilever sags "
                        "under its weight; 0,0,0 for none; along the long axis: hanging)")
    p.add_argument("--sensor", action="append", default=[], metavar="KEY=VALUE",
                   help="a patch model parameter other than its default, e.g. hysteresis_mix=0 (repeatable; "
                        "names and meanings: docs/sensor_model.md; stored in each dataset's metadata)")
    p.add_argument("--press-kpa", type=float, metavar="KPA",
                   help="flat-press: the uniform press on every taxel, 0 < KPA <= 100 (default 1: a light plate)")
    p.set_defaults(func=cmd_sim)
