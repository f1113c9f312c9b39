"""`tactoflow align`: fit the patch's pose on the object from four fiducial markers."""

from __future__ import annotations

import argparse

HELP = """\
Place the patch frame on the object's surface from fiducial markers (Procrustes/Umeyama).

Give the markers as a JSON file ({"patch": [[x, y], ...], "object": [[x, y, z], ...]}, mm)
or on the command line, once per marker and in the same order on both sides. Prints the
rotation, translation (mm), scale and the residual of each marker in mm; exits 1 when
the RMS residual exceeds --max-rms-mm. Duplicate or collinear markers are refused.
Write a negative first coordinate as --patch=-12,5 (argparse reads -12 as an option).

  tactoflow align --patch=-12,-12 --patch=12,-12 --patch=12,12 --patch=-12,12 \\
      --object 40.1,3.0,9.8 --object 64.0,3.2,10.1 --object 64.2,27.1,9.9 --object 40.0,27.0,10.0
  tactoflow align --markers markers.json --scale -o pose.json
"""


def _point(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y or X,Y,Z in mm") from None
    if len(vals) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{text!r}: give X,Y or X,Y,Z in mm")
    return vals


def add_commands(subparsers) -> None:
    p = subparsers.add_parser("align", help="fit the patch pose on the object from fiducial markers (residual in mm)",
                              description=HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--markers", metavar="FILE.json", help="JSON with 'patch' and 'object' marker lists (mm)")
    p.add_argument("--patch", action="append", type=_point, default=[], metavar="X,Y[,Z]", help="a marker in the patch frame (mm; repeat)")
    p.add_argument("--object", action="append", type=_point, default=[], metavar="X,Y,Z", help="the same marker on the object (mm; repeat)")
    p.add_argument("--scale", action="store_true", help="also fit a uniform scale (Umeyama); default rigid")
    p.add_argument("--max-rms-mm", type=float, default=1.0, help="exit 1 when the RMS residual is larger (default 1.0 mm)")
    p.add_argument("-o", "--output", metavar="FILE.json", help="write the pose and residuals as JSON")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_align)


def cmd_align(args) -> int:
    import json

    import numpy as np

    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.fiducials import fit_fiducials, load_markers

    if args.markers and (args.patch or args.object):
        raise TactoflowError("give the markers either with --markers FILE or with --patch/--object, not both")
    if args.markers:
        patch, obj = load_markers(args.markers)
    elif args.patch or args.object:
        if any(len(o) != 3 for o in args.object):
            raise TactoflowError("--object markers need X,Y,Z (mm)")
        if len({len(p) for p in args.patch}) > 1:
            raise TactoflowError("--patch markers mix X,Y and X,Y,Z; give them all the same way")
        patch, obj = np.array(args.patch, float), np.array(args.object, float)
    else:
        raise TactoflowError("no markers; give --markers FILE.json, or three or more --patch X,Y and as many --object X,Y,Z")
    fit = fit_fiducials(patch, obj, scale=args.scale)
    doc = fit.to_json()
    if args.output:
        try:
            with open(args.output, "w") as f:
                json.dump(doc, f, indent=1)
        except OSError as e:
            raise TactoflowError(f"cannot write {args.output}: {e.strerror}; choose another --output") from None
    if args.json:
        print(json.dumps(doc, indent=1))
    else:
        r = fit.rotation
        print("object = scale * R @ patch + t   (mm)")
        for i in range(3):
            print(f"  R[{i}] = [{r[i, 0]: .6f} {r[i, 1]: .6f} {r[i, 2]: .6f}]")
        print(f"  t = [{fit.translation[0]:.3f} {fit.translation[1]:.3f} {fit.translation[2]:.3f}] mm")
        print(f"  scale = {fit.scale:.6f}" + ("" if args.scale else " (rigid; --scale fits it)"))
        print("  residuals: " + ", ".join(f"marker {i + 1} {d:.3f} mm" for i, d in enumerate(fit.residuals_mm)))
        print(f"  RMS {fit.rms_mm:.3f} mm, max {fit.max_mm:.3f} mm")
    if fit.rms_mm > args.max_rms_mm:
        print(f"tactoflow align: RMS residual {fit.rms_mm:.3f} mm exceeds --max-rms-mm {args.max_rms_mm:g}; "
              "re-measure the markers or check their order")
        return 1
    return 0
