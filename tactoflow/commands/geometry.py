"""Geometry verbs: `init-object`, `cage`, `labels`, `deform-mesh` (issue 4, points 1, 3, 5, 6).

    tactoflow init-object robot.stl --out robot.ply --count coarse
    tactoflow cage robot.stl --point 0,7.5,15 --out cage.json
    tactoflow labels frames/ --cage cage.json --out labels.safetensors
    tactoflow deform-mesh robot.stl --cage cage.json --labels labels.safetensors --out meshes/

All lengths are millimetres; cages travel as the cage config written by `tactoflow cage`.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import warnings
from pathlib import Path


def _floats(text: str, n: int | tuple[int, ...], what: str) -> list[float]:
    from tactoflow.errors import TactoflowError

    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise TactoflowError(f"{what} {text!r}: expected comma-separated numbers, e.g. 1,2,3") from None
    counts = (n,) if isinstance(n, int) else n
    if len(vals) not in counts:
        raise TactoflowError(f"{what} {text!r}: expected {' or '.join(map(str, counts))} comma-separated numbers")
    if not all(math.isfinite(v) for v in vals):
        raise TactoflowError(f"{what} {text!r}: expected finite numbers (no nan or inf)")
    return vals


def _capture_warnings():
    """Collect library warnings so the verb prints them once as 'warning:' lines."""
    ctx = warnings.catch_warnings(record=True)
    caught = ctx.__enter__()
    warnings.simplefilter("always")
    return ctx, caught


# ------------------------------------------------------------------------ init-object


def cmd_init_object(args: argparse.Namespace) -> int:
    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.mesh import LEVELS, init_object

    count: int | str = args.count
    if count not in LEVELS:
        try:
            count = int(float(count))
        except ValueError:
            raise TactoflowError(f"--count {args.count!r}: pass a number of Gaussians or one of {', '.join(LEVELS)}") from None
    color = _floats(args.color, 3, "--color")
    if any(c > 1 for c in color):
        color = [c / 255 for c in color]
    if any(not 0 <= c <= 1 for c in color):
        raise TactoflowError(f"--color {args.color}: pass R,G,B in [0, 1] or 0-255")
    ctx, caught = _capture_warnings()
    try:
        summary = init_object(args.mesh, args.out, count, args.units, color=tuple(color),
                              interior_fraction=args.interior_fraction, sh_degree=args.sh_degree, seed=args.seed)
    finally:
        ctx.__exit__(None, None, None)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    ext = summary["extent_mm"]
    print(f"{summary['out']}: {summary['count']:,} Gaussians ({summary['surface']:,} surface, "
          f"{summary['interior']:,} interior) from {summary['mesh']}")
    print(f"  mesh: {summary['faces']:,} triangles, extent {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm, "
          f"{'watertight' if summary['watertight'] else 'OPEN (surface only)'}"
          + (" after repair" if summary["repaired"] else "")
          + (f", volume {summary['volume_mm3']:.0f} mm^3" if summary["volume_mm3"] else ""))
    print(f"  median spacing {summary['median_spacing_mm']:.3f} mm, colour from "
          f"{'the mesh' if summary['mesh_colours'] else '--color'}, scale to mm x{summary['scale_to_mm']:g}")
    for w in summary["warnings"]:
        print(f"  warning: {w}")
    del caught
    return 0


# ------------------------------------------------------------------------------- cage


def cmd_cage(args: argparse.Namespace) -> int:
    import numpy as np

    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.cage import cage_from_fiducials, cage_from_mesh, make_cage, save_cage

    footprint = tuple(_floats(args.footprint, 2, "--footprint"))
    res = [int(v) for v in _floats(args.resolution, (1, 3), "--resolution")]
    resolution = res[0] if len(res) == 1 else tuple(res)
    tangent = _floats(args.tangent, 3, "--tangent") if args.tangent else None
    common = dict(footprint_mm=footprint, margin=args.margin, outward_mm=args.outward, resolution=resolution)
    mesh = None
    if args.mesh:
        from tactoflow.geometry.mesh import load_mesh

        ctx, caught = _capture_warnings()
        try:
            mesh = load_mesh(args.mesh, units=args.units, repair=False).mesh
        finally:
            ctx.__exit__(None, None, None)
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr)
    if args.fiducials:
        path = Path(args.fiducials)
        try:
            doc = json.loads(path.read_text())
            world, patch = np.asarray(doc["world"], float), np.asarray(doc["patch"], float)
        except FileNotFoundError:
            raise TactoflowError(f"--fiducials {path}: no such file") from None
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise TactoflowError(f"--fiducials {path}: expected JSON {{\"world\": [[x,y,z],...], \"patch\": [[x,y],...]}} "
                                 f"in mm ({type(e).__name__}: {e})") from None
        cage = cage_from_fiducials(world, patch, depth_mm=args.depth if args.depth is not None else 20.0, **common)
    elif args.point is None:
        raise TactoflowError("cage: pass --point X,Y,Z (a point near the patch centre, mm) or --fiducials FILE.json")
    else:
        point = _floats(args.point, 3, "--point")
        if args.normal:
            normal = _floats(args.normal, 3, "--normal")
            cage = make_cage(point, normal, tangent, depth_mm=args.depth if args.depth is not None else 20.0, **common)
        elif mesh is None:
            raise TactoflowError("cage: pass MESH to take the surface normal from the mesh, or give --normal NX,NY,NZ")
        else:
            cage = cage_from_mesh(mesh, point, tangent, depth_mm=args.depth, **common)
    save_cage(args.out, cage)
    d = cage.to_dict()
    ext = cage.hi - cage.lo
    print(f"{args.out}: {cage.shape[0]}x{cage.shape[1]}x{cage.shape[2]} cage ({cage.n_nodes} nodes, "
          f"{cage.edge_index.shape[1] // 2} edges), extent {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm, "
          f"spacing {', '.join(f'{s:.2f}' for s in cage.spacing)} mm")
    print(f"  origin {np.round(cage.origin, 3).tolist()} mm, normal (local z) {np.round(cage.rotation[:, 2], 4).tolist()}, "
          f"local x {np.round(cage.rotation[:, 0], 4).tolist()}")
    if mesh is not None:
        inside = int(cage.contains(mesh.vertices).sum())
        print(f"  {inside} of {len(mesh.vertices)} mesh vertices inside the cage")
        if inside == 0:
            print("  warning: no mesh vertex lies inside the cage; check --point, --depth and --units", file=sys.stderr)
    if args.json:
        print(json.dumps(d, indent=2))
    return 0


# ----------------------------------------------------------------------------- labels


def _read_sequence(path: Path, units: str):
    """SEQUENCE -> (rest [N, 3] mm, displacements [T, N, 3] mm, frames [T])."""
    import numpy as np

    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.ply import read_ply_sequence

    scale = 1000.0 if units == "m" else 1.0
    if path.is_dir():
        seq = read_ply_sequence(path, units=units)
        return seq.means[0], seq.displacements, seq.frames
    if path.suffix.lower() != ".npz":
        raise TactoflowError(f"{path}: SEQUENCE must be a folder of time_XXXXX.ply files or an .npz "
                             "with 'means' [T, N, 3] or 'rest' [N, 3] + 'displacements' [T, N, 3]")
    if not path.is_file():
        raise TactoflowError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise TactoflowError(f"{path}: not a readable .npz without pickles ({e})") from None
    if "means" in arrays:
        means = np.asarray(arrays["means"], np.float64) * scale
        if means.ndim != 3 or means.shape[2] != 3:
            raise TactoflowError(f"{path}: 'means' has shape {means.shape}, expected (T, N, 3)")
        rest, disp = means[0], means - means[:1]
    elif "rest" in arrays and "displacements" in arrays:
        rest = np.asarray(arrays["rest"], np.float64) * scale
        disp = np.asarray(arrays["displacements"], np.float64) * scale
        if rest.ndim != 2 or rest.shape[1] != 3 or disp.ndim != 3 or disp.shape[1:] != rest.shape:
            raise TactoflowError(f"{path}: 'rest' {rest.shape} and 'displacements' {disp.shape}; expected (N, 3) and (T, N, 3)")
    else:
        raise TactoflowError(f"{path}: needs 'means' [T, N, 3] or 'rest' [N, 3] + 'displacements' [T, N, 3]; "
                             f"found {sorted(arrays)}")
    frames = np.asarray(arrays.get("frames", np.arange(disp.shape[0])), dtype=np.int64)
    return rest, disp.astype(np.float32), frames


def cmd_labels(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.cage import load_cage
    from tactoflow.geometry.labels import save_labels, solve_cage_labels
    from tactoflow.geometry.propagators import IDWPropagator, TrilinearPropagator

    out = Path(args.out)
    if out.suffix.lower() not in (".safetensors", ".npz"):
        raise TactoflowError(f"--out {out}: labels are written as .safetensors or .npz (never pickle)")
    cage = load_cage(args.cage)
    t0 = time.perf_counter()
    rest, disp, frames = _read_sequence(Path(args.sequence), args.units)
    inside = int(cage.contains(rest).sum())
    if inside == 0:
        raise TactoflowError(f"no Gaussian of {args.sequence} lies inside the cage {args.cage}; "
                             "are the units right (--units m for metres) and is it the same object?")
    if args.region == "cage":  # the paper fits each sensed region's cage to the Gaussians of that region
        keep = cage.contains(rest)
        rest, disp = rest[keep], disp[:, keep]
    prop = IDWPropagator(k=args.k, eps=args.eps) if args.method == "idw" else TrilinearPropagator()
    binding = prop.bind(rest, cage).binding
    lab = solve_cage_labels(binding, disp, cage.edge_index, regularization=args.regularization, lam=args.lam,
                            grid_shape=tuple(cage.shape))
    dc_local = lab.dc @ cage.rotation.astype(np.float32)  # world -> cage-local frame (the message convention)
    save_labels(out, dc_local, cage, frames=frames, residual_rms=lab.residual_rms, residual_max=lab.residual_max,
                extra={"method": args.method, "k": str(args.k), "eps": str(args.eps), "region": args.region,
                       "regularization": args.regularization, "lam": str(args.lam), "sequence": str(args.sequence)})
    dt = time.perf_counter() - t0
    rms, mx = lab.residual_rms, lab.residual_max
    mag = np.linalg.norm(disp, axis=2).max(axis=1)  # [T]
    if args.json:
        print(json.dumps({"out": str(out), "frames": frames.tolist(), "gaussians": int(binding.n),
                          "inside_cage": inside, "unconstrained_nodes": lab.unconstrained,
                          "residual_rms_mm": rms.tolist(), "residual_max_mm": mx.tolist(), "seconds": dt}, indent=2))
        return 0
    print(f"{out}: cage labels for {len(frames)} frames x {cage.n_nodes} nodes ({args.method}, k={args.k}), "
          f"{binding.n:,} Gaussians fitted ({inside:,} inside the cage), {lab.unconstrained} unconstrained nodes, {dt:.1f} s")
    print(f"  residual rms per frame: median {np.median(rms):.4f} mm, max {rms.max():.4f} mm "
          f"(frame {int(frames[np.argmax(rms)])}); worst Gaussian {mx.max():.4f} mm")
    show = range(len(frames)) if len(frames) <= args.show or args.show < 0 else \
        sorted(set(range(3)) | {int(np.argmax(rms))} | set(range(len(frames) - 2, len(frames))))
    print(f"  {'frame':>6} {'max |dp| mm':>12} {'rms mm':>9} {'max mm':>9}")
    for t in show:
        print(f"  {int(frames[t]):>6} {mag[t]:>12.3f} {rms[t]:>9.4f} {mx[t]:>9.4f}")
    return 0


# ------------------------------------------------------------------------ deform-mesh


def cmd_deform_mesh(args: argparse.Namespace) -> int:
    import numpy as np
    import trimesh

    from tactoflow.errors import TactoflowError
    from tactoflow.geometry.cage import Cage, load_cage
    from tactoflow.geometry.labels import load_labels
    from tactoflow.geometry.mesh import load_mesh
    from tactoflow.geometry.propagators import PROPAGATORS

    cage = load_cage(args.cage)
    labels = load_labels(args.labels)
    if labels.get("cage") is not None and not Cage.from_dict(labels["cage"]).same_nodes(cage):
        print(f"warning: {args.labels} was solved on a different cage than {args.cage}; using {args.cage}", file=sys.stderr)
    dc_local = labels["dc"]  # [T, C, 3]
    if dc_local.shape[1] != cage.n_nodes:
        raise TactoflowError(f"{args.labels}: {dc_local.shape[1]} cage nodes but the cage {args.cage} has {cage.n_nodes} "
                             f"({cage.shape}); use the cage the labels were made with")
    ctx, caught = _capture_warnings()
    try:
        mesh = load_mesh(args.mesh, units=args.units, repair=False).mesh
    finally:
        ctx.__exit__(None, None, None)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    cls = PROPAGATORS[args.method]
    prop = cls(k=args.k) if args.method == "idw" else (cls(mode=args.mode) if args.method == "boundary_rigid" else cls())
    prop.bind(mesh.vertices, cage)
    world = np.ascontiguousarray(dc_local @ cage.rotation.T.astype(np.float32))  # [T, C, 3]
    verts = prop.propagate(world, base=mesh.vertices.astype(np.float32))  # [T, V, 3]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = np.asarray(labels["frames"])
    for t in range(verts.shape[0]):
        m = trimesh.Trimesh(vertices=verts[t].astype(np.float64), faces=mesh.faces, process=False)
        m.export(out / f"frame_{int(frames[t]):05d}.{args.format}")
    moved = np.linalg.norm(verts - mesh.vertices[None].astype(np.float32), axis=2).max(axis=1)
    print(f"{out}: {verts.shape[0]} deformed meshes ({len(mesh.vertices)} vertices, {len(mesh.faces)} triangles, "
          f".{args.format}) by {args.method}; largest vertex motion {moved.max():.3f} mm (frame "
          f"{int(frames[int(np.argmax(moved))])})")
    return 0


# ----------------------------------------------------------------------------- parser

#: so `--point -57.5,15,12` reads as a value, not an option (argparse only knows plain negative numbers)
_NEGATIVE_VECTOR = re.compile(r"^-\d*\.?\d+([eE][-+]?\d+)?(,[-+]?\d*\.?\d+([eE][-+]?\d+)?)*$")


def add_commands(sub) -> None:
    io = sub.add_parser(
        "init-object", help="sample canonical Gaussians on and inside a mesh (STL/OBJ/PLY) -> 3DGS PLY",
        description="Initialise an object's canonical Gaussians from its fabrication mesh (the paper's geometry "
                    "proxy): flat Gaussians on the surface, isotropic ones inside, scales from neighbour spacing. "
                    "Writes an INRIA-layout PLY that 3DGS viewers open. Example: "
                    "tactoflow init-object robot.stl --out robot.ply --count coarse")
    io.add_argument("mesh", help="STL (binary or ASCII), OBJ or PLY mesh")
    io.add_argument("--out", required=True, metavar="OBJECT.ply", help="output 3DGS PLY")
    io.add_argument("--count", default="coarse", help="number of Gaussians, or 'coarse' (20k) / 'high' (500k)")
    io.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m", "in"],
                    help="units of the mesh file; auto treats a mesh under 2 units across as metres (with a warning)")
    io.add_argument("--color", default="0.75,0.75,0.72", metavar="R,G,B",
                    help="material colour when the mesh has none, in [0, 1] or 0-255")
    io.add_argument("--interior-fraction", type=float, default=0.3, help="share of Gaussians inside a closed mesh")
    io.add_argument("--sh-degree", type=int, default=0, choices=[0, 1, 2, 3], help="SH degree of the output")
    io.add_argument("--seed", type=int, default=0)
    io.add_argument("--json", action="store_true", help="print the summary as JSON")
    io.set_defaults(func=cmd_init_object)

    c = sub.add_parser(
        "cage", help="build a regular-grid cage at a patch location and write its cage config (JSON/YAML)",
        description="Build the patch's cage: a regular grid in a frame with z along the outward surface normal, "
                    "taken from the mesh at the surface point nearest --point (or from --normal, or from the "
                    "Procrustes fit of fiducials). Extent: footprint x margin in x, y; -depth .. +outward in z. "
                    "Example: tactoflow cage finger.stl --point -50,7.5,15 --out cage.json")
    c.add_argument("mesh", nargs="?", help="the object's mesh (needed unless --normal or --fiducials)")
    c.add_argument("--point", metavar="X,Y,Z", help="a point near the patch centre (mm, mesh coordinates)")
    c.add_argument("--normal", metavar="NX,NY,NZ", help="outward normal at --point (default: from the mesh)")
    c.add_argument("--tangent", metavar="TX,TY,TZ", help="direction of the patch's x axis (projected onto the surface)")
    c.add_argument("--fiducials", metavar="FILE.json",
                   help='JSON {"world": [[x,y,z]...], "patch": [[x,y]...]} mm: fit the patch frame to >= 3 markers')
    c.add_argument("--footprint", default="30,30", metavar="W,H", help="patch footprint in mm (default 30,30)")
    c.add_argument("--margin", type=float, default=1.2, help="footprint enlargement factor (default 1.2)")
    c.add_argument("--depth", type=float, help="cage depth below the surface, mm (default: the object's thickness "
                                                "under the patch, or 20 without a mesh)")
    c.add_argument("--outward", type=float, default=2.0, help="cage height above the surface, mm (default 2)")
    c.add_argument("--resolution", default="15", metavar="N|NX,NY,NZ", help="nodes per axis (default 15)")
    c.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m", "in"], help="units of MESH")
    c.add_argument("--out", required=True, metavar="CAGE.json", help="cage config to write (.json or .yaml)")
    c.add_argument("--json", action="store_true", help="also print the cage config")
    c.set_defaults(func=cmd_cage)
    c._negative_number_matcher = _NEGATIVE_VECTOR  # private argparse hook; `--point=-1,2,3` works regardless

    lb = sub.add_parser(
        "labels", help="least-squares cage labels from a 4DGS sequence (one factorisation for all frames)",
        description="Solve min sum_t ||dp_t - W dc_t||^2 (+ a small graph-Laplacian term so nodes with no nearby "
                    "Gaussians stay defined) for every frame of Gaussian displacements, with W the IDW binding "
                    "of frame 0 to the cage. Labels are written in the cage's local frame (mm), as the deformer "
                    "emits them. Example: tactoflow labels frames/ --cage cage.json --out labels.safetensors")
    lb.add_argument("sequence", help="folder of 4DGS time_XXXXX.ply frames, or .npz with 'means' [T,N,3] "
                                     "or 'rest' [N,3] + 'displacements' [T,N,3]")
    lb.add_argument("--cage", required=True, metavar="CAGE.json", help="cage config from `tactoflow cage`")
    lb.add_argument("--out", required=True, metavar="LABELS", help="output .safetensors or .npz")
    lb.add_argument("--units", default="mm", choices=["mm", "m"], help="units of the sequence's coordinates")
    lb.add_argument("--method", default="idw", choices=["idw", "trilinear"], help="binding W (default: the paper's IDW)")
    lb.add_argument("--k", type=int, default=8, help="IDW nearest nodes (default 8)")
    lb.add_argument("--eps", type=float, default=1e-6, help="IDW epsilon, mm (default 1e-6)")
    lb.add_argument("--region", default="cage", choices=["cage", "all"],
                    help="fit to the Gaussians inside the cage (default) or to every Gaussian of the sequence")
    lb.add_argument("--lam", type=float, default=1e-3, help="regularisation weight (dimensionless, default 1e-3)")
    lb.add_argument("--regularization", default="second_difference", choices=["second_difference", "laplacian", "ridge"],
                    help="second_difference (default): zero for affine fields and twists, so the cage's ends keep "
                         "the strain the Gaussians show; laplacian: edge differences, flattens the field where few "
                         "Gaussians pull; ridge: unsupported nodes stay at zero")
    lb.add_argument("--show", type=int, default=20, help="print every frame when there are at most this many (-1: all)")
    lb.add_argument("--json", action="store_true", help="print the per-frame residuals as JSON")
    lb.set_defaults(func=cmd_labels)

    dm = sub.add_parser(
        "deform-mesh", help="export per-frame deformed meshes (PLY/STL) from cage labels and the same binding",
        description="Bind the mesh's vertices to the cage exactly as the Gaussians are and write one deformed "
                    "mesh per frame of cage displacements (for users and for volumetric IoU). Example: "
                    "tactoflow deform-mesh finger.stl --cage cage.json --labels labels.safetensors --out meshes/")
    dm.add_argument("mesh", help="the object's mesh (STL/OBJ/PLY)")
    dm.add_argument("--cage", required=True, metavar="CAGE.json")
    dm.add_argument("--labels", required=True, metavar="LABELS", help=".safetensors/.npz with 'dc' [T, C, 3] (cage-local mm)")
    dm.add_argument("--out", required=True, metavar="FOLDER", help="writes FOLDER/frame_XXXXX.FORMAT")
    dm.add_argument("--format", default="stl", choices=["stl", "ply"])
    dm.add_argument("--method", default="idw", choices=["idw", "trilinear", "boundary_rigid"])
    dm.add_argument("--mode", default="rigid", choices=["rigid", "affine"], help="boundary_rigid fit")
    dm.add_argument("--k", type=int, default=8, help="IDW nearest nodes (default 8)")
    dm.add_argument("--units", default="auto", choices=["auto", "mm", "cm", "m", "in"], help="units of MESH")
    dm.set_defaults(func=cmd_deform_mesh)
