"""Regenerate docs/results.md: every table and figure, from scratch, on this machine.

    python docs/make_results.py [--points 20000] [--quick]

1. simulates the zero-shot test robots (never the training rig): the PneuNet bending
   actuator and the fibre-reinforced twisting tube, plus the real STL meshes of
   ../shared/assets/robots/ when present; then the same robots with the patch turned
   MOUNT_DEG (45) about its normal;
2. evaluates the full pipeline and every ablation (pipelines/ablation/*.yaml) on them
   with `tactoflow eval --compare`, and the full and continuation pipelines on the turned
   mounts; the continuation pipeline with checkpoints/gat_beams (fabric + beam rigs) on both
   mounts; the ground-truth-cage bound of each propagator on both mounts; the validation robots;
   the test robots read by a second simulated patch (seed 1), with R0 calibration only and
   equilibrated (`tactoflow sim flat-press`, `tactoflow equilibrate`);
3. benchmarks the full pipeline with `tactoflow bench`, and the demo pipeline live at 200 and 500 Hz;
4. writes docs/results.md (tables, the paper's numbers beside ours) and docs/images/results_*.png.

Everything here is simulated data: the numbers say how the method behaves on our physics
and sensor model, not on the paper's fabricated robots.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

from tactoflow.commands.bench import cpu_model

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
ASSETS = ROOT.parent / "shared" / "assets" / "robots"
BEAMS_CHECKPOINT = "gat_beams"  # configs/train_beams.yaml's run (fabric + beam rigs), scored beside gat_small
STRAIN_READOUT = "strain_beams12qr"  # `tactoflow fit-strain` on the beam rig (pipelines/ablation/strain_continuation.yaml)
MOUNT_DEG = 45  # the second mount evaluated: the patch turned about its normal (the report argues for 45 deg)
PAPER = {"iou": 0.67, "ssim": 0.65, "chamfer_mm": 3.48, "bend_deg": 4.7, "twist_deg": 4.9, "fps_coarse": 30, "fps_high": 5}


def tf(*args: str, out: Path | None = None) -> str:
    cmd = [sys.executable, "-m", "tactoflow.cli", *args]
    print("$ tactoflow " + " ".join(args), flush=True)
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode not in (0, 1):
        sys.exit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr}")
    return proc.stdout


def _val_loss(kind: str) -> float | None:
    """The fabric validation loss stored in a shipped checkpoint's JSON (its best epoch's)."""
    path = ROOT / "checkpoints" / f"{kind}_small.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text()).get("extra", {}).get("val_loss")


def _per_robot(evals: dict) -> str:
    """Per test robot and mount, full body, mean over its frames (`tactoflow eval`'s by_sequence): IoU,
    Chamfer and the angle error of its own motion, IDW and continuation. ``evals``: mount label ->
    (IDW results.json, continuation's)."""
    lines = ["| robot | mount | IoU, IDW | IoU, continuation | Chamfer (mm), IDW | Chamfer (mm), continuation "
             "| angle err (deg), IDW | angle err (deg), continuation |", "|---|---|---|---|---|---|---|---|"]

    def mean(r, name, key, d):
        x = r.get("by_sequence", {}).get(name, {}).get(key)
        return "--" if x is None else f"{x:.{d}f}"

    first = next(iter(evals.values()))[0]
    for seq in first["sequences"]:
        name = seq["name"]
        err = "bend_err_deg" if seq["motion"] == "bending" else "twist_err_deg"
        for mount, pair in evals.items():
            cells = [mean(r, name, k, d) for k, d in (("iou/full", 3), ("chamfer_mm/full", 2), (err, 1)) for r in pair]
            lines.append(f"| {name} | {mount} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _mount_reading(c: dict, c45: dict) -> str:
    """What turning the patch changed for the continuation pipeline, computed from the two evaluations."""
    if not c or not c45:
        return ""
    a, b = c["average_full"], c45["average_full"]
    ea, eb = c["angle_errors"], c45["angle_errors"]

    def iou(r, name):
        return r.get("by_sequence", {}).get(name, {}).get("iou/full")

    moves = []
    for seq in c["sequences"]:
        x, y = iou(c, seq["name"]), iou(c45, seq["name"])
        if x is not None and y is not None:
            moves.append(f"{seq['name']} {x:.3f} -> {y:.3f}")
    return (f"Turning the patch to {MOUNT_DEG} deg moves the continuation pipeline's full-body average IoU from "
            f"{a['iou/full']:.2f} to {b['iou/full']:.2f}, Chamfer from {a['chamfer_mm/full']:.2f} to "
            f"{b['chamfer_mm/full']:.2f} mm, the bending error from {ea['bending_err_deg']:.1f} to "
            f"{eb['bending_err_deg']:.1f} deg and the twisting error from {ea['twisting_err_deg']:.1f} to "
            f"{eb['twisting_err_deg']:.1f} deg. Per robot, IoU: " + "; ".join(moves) + ".")


def _reading(docs: dict, docs45: dict | None = None) -> str:
    """Plain statements of what the tables show, computed from them (no hand-written figures)."""
    def full(name, key):
        return docs.get(name, {}).get("average_full", {}).get(key)

    def ang(name, key):
        return docs.get(name, {}).get("angle_errors", {}).get(key)

    out = []
    f_ch, s_ch = full("full", "chamfer_mm/full"), full("static", "chamfer_mm/full")
    if f_ch is not None and s_ch is not None:
        verdict = "beats" if f_ch < s_ch else "does not beat"
        out.append(f"- With IDW (the paper's propagator) the full model ({f_ch:.2f} mm Chamfer) {verdict} the "
                   f"no-deformation baseline ({s_ch:.2f} mm): IDW gives every Gaussian outside the 30 mm cage "
                   "the displacement of its nearest cage nodes, so the body beyond the patch barely moves.")
    vals = {k: _val_loss(k) for k in ("gat", "mlp", "direct")}
    if all(v is not None for v in vals.values()):
        out.append(f"- Fabric validation losses of the shipped checkpoints (1.0 is what predicting zero scores): "
                   f"GAT {vals['gat']:.3f}, cage + MLP {vals['mlp']:.3f}, direct {vals['direct']:.3f}.")
    pairs = [("IDW", "full", "mlp"), ("continuation", "propagator_continuation", "mlp_continuation")]
    missed = []
    for prop, gat, mlp in pairs:
        rows = {"full": gat, "cage + MLP": mlp, "direct": "direct"}
        iou = {k: full(r, "iou/full") for k, r in rows.items()}
        ch = {k: full(r, "chamfer_mm/full") for k, r in rows.items()}
        if None in iou.values() or None in ch.values():
            continue
        held = iou["full"] > iou["cage + MLP"] > iou["direct"] and ch["full"] < ch["cage + MLP"] < ch["direct"]
        out.append(f"- Paper's ordering full > cage + MLP > direct with the {prop} propagator: "
                   f"{'reproduced' if held else 'not reproduced'} (IoU " +
                   ", ".join(f"{k} {v:.3f}" for k, v in iou.items()) + "; Chamfer " +
                   ", ".join(f"{k} {v:.2f} mm" for k, v in ch.items()) + ").")
        if not held:
            missed.append(prop)
    if missed:
        out.append(f"- Why the ordering is not reproduced with {' and '.join(missed)} (measured, with the GAT's seed "
                   "spread and the 45 deg mount): docs/training.md, \"The ablation ordering\".")
    if len(missed) < len(pairs):
        out.append("- Each network here is one training run (seed 0). Whether the ordering holds over three seeds of "
                   "the GAT and of cage + MLP: docs/training.md, \"The rig's twist sags\", \"Ablations on the same "
                   "data\".")
    b_idw, b_rig = ang("full", "bending_err_deg"), ang("propagator_boundary_rigid", "bending_err_deg")
    b_con = ang("propagator_continuation", "bending_err_deg")
    if b_idw is not None and b_rig is not None:
        line = (f"- Bending angle errors are large because the test robots bend far beyond the patch "
                f"(up to about 170 deg) and IDW only translates the unsensed body: the structure-aware "
                f"boundary_rigid propagator, which rotates it, gives {b_rig:.1f} deg instead of {b_idw:.1f} deg "
                f"with the same network")
        if b_con is not None:
            line += (f", and the continuation propagator, which carries the sensed curvature along the body at "
                     f"constant strain, {b_con:.1f} deg. Fed the ground-truth cage labels instead of the network's "
                     f"(the table above), the continuation propagator recovers most of the bend and twist: what is "
                     f"missing is the deformer's fit")
            tw = [(docs_.get("propagator_continuation", {}).get("by_motion", {}).get("twisting", {}), mount)
                  for docs_, mount in ((docs, "with the rows along the body"), (docs45 or {}, f"at {MOUNT_DEG} deg"))]
            said = [f"{mount} {t['twist_pred_deg']['mean']:.1f} deg" for t, mount in tw
                    if "twist_pred_deg" in t and "twist_gt_deg" in t]
            if said:
                gt = next(t["twist_gt_deg"]["mean"] for t, _ in tw if "twist_gt_deg" in t)
                line += (f". The twisting robots turn {gt:.1f} deg on average over their frames; the network "
                         f"with the continuation propagator turns them " + " and ".join(said) +
                         " (why the aligned mount reads less of it: docs/training.md, \"The rig's twist sags\")")
        out.append(line + ".")
    def twisting(name, key):
        return docs.get(name, {}).get("by_motion", {}).get("twisting", {}).get(key, {}).get("mean")

    t_idw, t_con = twisting("full", "iou/full"), twisting("propagator_continuation", "iou/full")
    tb_pred, tb_gt = twisting("propagator_continuation", "bend_pred_deg"), twisting("propagator_continuation", "bend_gt_deg")
    if None not in (t_idw, t_con, tb_pred, tb_gt) and t_con < t_idw:
        out.append(f"- On the twisting robots the continuation propagator lowers the full-body IoU ({t_idw:.2f} with "
                   f"IDW, {t_con:.2f} with continuation): there the network predicts a concave bend along the body, "
                   f"which the continuation propagator carries along it (mean bend {tb_pred:.1f} deg where the "
                   f"robots bend {tb_gt:.1f} deg); IDW leaves the body beyond the cage unbent (docs/training.md, "
                   f"\"Twisting robots read as diagonal bends\").")
    out.append("- Shapes are compared in the patch's rest frame (`tactoflow eval --frame patch`, the default): "
               "a camera-free sensor cannot know where its patch went in the world. SSIM compares the renders "
               "of prediction and ground truth from the same camera on a black background, which is why it is "
               "high for every row.")
    return "\n".join(out)


def cell(doc: dict, src: str, key: str, d: int) -> str:
    """doc[src][key] with d decimals, or -- where a run did not produce it."""
    x = doc.get(src, {}).get(key)
    return "--" if x is None else f"{x:.{d}f}"


def _strain_section(runs: dict) -> list[str]:
    """Each checkpoint with the beyond-cage rates read from its cage and from the strain readout, both mounts."""
    if not runs:
        return [f"(checkpoints/{STRAIN_READOUT} not found: the strain readout's section is skipped.)", ""]
    keys = (("average_full", "iou/full", 3), ("average_full", "ssim/full", 3), ("average_full", "chamfer_mm/full", 2),
            ("angle_errors", "bending_err_deg", 2), ("angle_errors", "twisting_err_deg", 2))
    return [
        "## A strain readout: the beyond-cage rates read straight from the patch",
        "",
        "On the beam rig one patch reading stands for one bending or twist rate on every beam but for different cage "
        "labels on differently shaped beams (docs/training.md, \"A strain readout\"). `checkpoints/" + STRAIN_READOUT +
        "` (`tactoflow fit-strain` on the beam rig at 12 patch mounts 15 deg apart, its bending beams also with a "
        "strain-limiting layer on the patch face: one ridge map per mount from "
        "each taxel's value and magnitude and the signed squares, square roots and fourth roots of the patch's row "
        "and column means to the rates "
        "the continuation propagator reads from each beam's own motion) gives the deformer's cage messages those rates, "
        "and the continuation propagator carries them along the whole body from the cage's middle slab "
        "(`pipelines/ablation/strain_continuation.yaml`: `strain_readout` on the deformer, `strain: message`, "
        "`carry: body` and `shear: none` (the cage's shear dropped) on the propagator; `carry`, `shear` and the "
        "readout's features chosen on the validation robots, `tactoflow sim robot-val`, docs/training.md, "
        "\"Validation robots\", \"Dropping the cage's shear\", \"A square-root readout\" and \"A fourth-root readout\"). "
        "Same test files:",
        "",
        "| deformer | beyond-cage rates | mount | IoU | SSIM | Chamfer (mm) | bending err (deg) | twisting err (deg) |",
        "|---|---|---|---|---|---|---|---|",
        *[f"| `{ck}` | {rates} | {mount} | " + " | ".join(cell(doc, src, k, d) for src, k, d in keys) + " |"
          for (ck, rates, mount), doc in runs.items()],
        "| target (issue 8) | | | >= 0.80 | >= 0.85 | <= 2.0 | <= 3 | <= 3 |",
        "",
    ]


def _validation_section(val: dict) -> list[str]:
    """The continuation pipelines on the validation robots, per mount: what chose strain_continuation's carry."""
    if not val:
        return []
    out = [
        "## The validation robots",
        "",
        "`tactoflow sim robot-val` (docs/datasets.md): the test robots' two kinds, a chambered bender and a fibre "
        "tube, in other sizes, with the patch at 0 and 45 deg. Nothing is trained on them; "
        "`strain_continuation.yaml`'s `carry: body`, `shear: none` and its readout's features were chosen on them "
        "(docs/training.md, \"Validation robots\", \"Dropping the cage's shear\", \"A square-root readout\" and "
        "\"A fourth-root readout\"), "
        "not on the test robots above. Cells: full-body IoU / Chamfer mm / bending err deg (bender) / twisting err "
        "deg (tube):",
        "",
        "| pipeline | rows along the body | 45 deg | mean angle error (deg) |",
        "|---|---|---|---|",
    ]
    for name, doc in val.items():
        seqs, cells, angles = doc.get("by_sequence", {}), [], []
        for tag in ("+00", f"+{MOUNT_DEG:02d}"):
            b = next((v for k, v in seqs.items() if k.endswith(tag) and v["motion"] == "bending"), None)
            t = next((v for k, v in seqs.items() if k.endswith(tag) and v["motion"] == "twisting"), None)
            if b is None or t is None:
                cells.append("--")
                continue
            cells.append(f"{(b['iou/full'] + t['iou/full']) / 2:.3f} / {(b['chamfer_mm/full'] + t['chamfer_mm/full']) / 2:.2f}"
                         f" / {b['bend_err_deg']:.2f} / {t['twist_err_deg']:.2f}")
            angles += [b["bend_err_deg"], t["twist_err_deg"]]
        mean = f"{sum(angles) / len(angles):.2f}" if len(angles) == 4 else "--"
        out.append(f"| `{name}` | {cells[0]} | {cells[1]} | {mean} |")
    return out + [""]


def _beam_section(c: dict, c45: dict, beams: dict) -> list[str]:
    """The fabric-only checkpoint against the fabric + beams one, continuation pipeline, both mounts."""
    if not beams:
        return [f"(checkpoints/{BEAMS_CHECKPOINT} not found: the second rig's section is skipped.)", ""]

    cols = ((c, "fabric rig, rows along the body"), (beams["rows"], "fabric + beams, rows along the body"),
            (c45, f"fabric rig, {MOUNT_DEG} deg"), (beams["45"], f"fabric + beams, {MOUNT_DEG} deg"))
    rows = (("IoU", "average_full", "iou/full", 3, ">= 0.80"), ("SSIM", "average_full", "ssim/full", 3, ">= 0.85"),
            ("Chamfer (mm)", "average_full", "chamfer_mm/full", 2, "<= 2.0"),
            ("bending angle error (deg)", "angle_errors", "bending_err_deg", 2, "<= 3"),
            ("twisting angle error (deg)", "angle_errors", "twisting_err_deg", 2, "<= 3"))
    per = []
    for name in beams["rows"].get("by_sequence", {}):
        motion = beams["rows"]["by_sequence"][name]["motion"]
        key = "bend_err_deg" if motion == "bending" else "twist_err_deg"
        per.append(f"| {name} | " + " | ".join(cell({"s": doc.get("by_sequence", {}).get(name, {})}, "s", k, d)
                                               for doc, _ in cols for k, d in (("iou/full", 3), (key, 1))) + " |")
    return [
        "## A second training rig: plain silicone beams",
        "",
        "The network above trains on the fabric rig alone, as the paper's does. `configs/train_beams.yaml` adds a "
        "second rig (`tactoflow sim beam-train`, docs/datasets.md): five plain solid silicone beams, boxes and "
        "cylinders, none of them a test robot, bent both ways and twisted both ways with the patch at 0, +-30, "
        "+-60 and 90 deg, their labels fitted as the fabric's (docs/training.md, \"A beam rig\"). "
        f"Still zero-shot: no test robot, mesh or mount is trained on. `checkpoints/{BEAMS_CHECKPOINT}` (seed 0) in "
        "the continuation pipeline (`--set deformer.checkpoint=checkpoints/" + BEAMS_CHECKPOINT + "`), on the "
        "same test files:",
        "",
        "| full body, average | " + " | ".join(label for _, label in cols) + " | target (issue 8) |",
        "|---|---|---|---|---|---|",
        *[f"| {label} | " + " | ".join(cell(doc, src, key, d) for doc, _ in cols) + f" | {tgt} |"
          for label, src, key, d, tgt in rows],
        "",
        "Per robot, IoU and its motion's angle error (deg). The beams help the STL bender and both twisting robots "
        "and cost the PneuNet preset IoU on both mounts (docs/training.md, \"A beam rig\"):",
        "",
        "| robot | " + " | ".join(f"{label}: IoU | angle" for _, label in cols) + " |",
        "|---|" + "---|---|" * len(cols),
        *per,
        "",
    ]


def _patch_cells(doc: dict) -> tuple[str, list[float]]:
    """'IoU / Chamfer mm / bend deg / twist deg' over a run's full body, and its two angle errors."""
    avg, ang = doc.get("average_full", {}), doc.get("angle_errors", {})
    if not avg or not ang:
        return "--", []
    angles = [ang["bending_err_deg"], ang["twisting_err_deg"]]
    return f"{avg['iou/full']:.3f} / {avg['chamfer_mm/full']:.2f} / {angles[0]:.2f} / {angles[1]:.2f}", angles


def _patch_section(rows: dict, sensitivity: str) -> list[str]:
    """strain_continuation on the test robots read by the training patch and by another, per mount."""
    if not rows:
        return []
    out = [
        "## Another patch: the test robots read by a second simulated patch",
        "",
        "Every checkpoint here was fitted with one simulated patch (`tactoflow sim --seed 0`: its per-taxel "
        "preloads, gains and drift). A lab's second patch is another draw. The same test robots and motions "
        "(ground truth identical), read by the seed-1 patch (`tactoflow sim ... --seed 1`), evaluated with "
        "`pipelines/ablation/strain_continuation.yaml` as it ships (R0 calibration only) and equilibrated: "
        "`tactoflow sim flat-press --seed 1` (the patch flat, at rest, then under a uniform 1 kPa), "
        "`tactoflow equilibrate ... --reference checkpoints/patch_press_seed0.json` (each taxel's response "
        "over the training patch's; docs/sensor_path.md, \"Equilibration\"), and `--set "
        "calib.sensitivity_file=...`. " + sensitivity + " Cells: full-body IoU / Chamfer mm / bending err deg / "
        "twisting err deg (each averaged over the bending and twisting robots):",
        "",
        "| patch | calibration | rows along the body | 45 deg | mean angle error (deg) |",
        "|---|---|---|---|---|",
    ]
    for (patch, calib), (doc, doc45) in rows.items():
        c0, a0 = _patch_cells(doc)
        c1, a1 = _patch_cells(doc45)
        mean = f"{sum(a0 + a1) / 4:.2f}" if len(a0 + a1) == 4 else "--"
        out.append(f"| {patch} | {calib} | {c0} | {c1} | {mean} |")
    return out + ["", "How a per-taxel gain breaks the readout, and what the press recovers: docs/training.md, "
                  "\"Another patch\".", ""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=20000, help="Gaussians per test robot")
    ap.add_argument("--quick", action="store_true", help="fewer key poses per test robot (for a smoke run)")
    ap.add_argument("--work", default=str(ROOT / "build" / "results"), help="scratch folder")
    args = ap.parse_args()
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    (work / "test").mkdir(parents=True)
    t0 = time.time()
    kp = ["--key-poses", "6", "--between", "4"] if args.quick else []
    robots = [("pneunet_bend", ["pneunet-bend"]), ("fibre_tube_twist", ["finger-twist"])]
    if (ASSETS / "pneunet_bending.stl").is_file():
        robots.append(("stl_pneunet_bend", ["robot", "--robot", str(ASSETS / "pneunet_bending.stl"), "--motion", "bend"]))
    if (ASSETS / "soft_finger.stl").is_file():
        robots.append(("stl_finger_twist", ["robot", "--robot", str(ASSETS / "soft_finger.stl"), "--motion", "twist"]))
    # each robot twice: the patch's rows along the body, then turned MOUNT_DEG about its normal (a twist
    # about the body is then an anticlastic bend along the patch's rows and columns, whose sign it reads)
    data, data45 = [], []
    for folder, files, mount in (("test", data, []), ("test45", data45, ["--patch-angle", str(MOUNT_DEG)])):
        (work / folder).mkdir(exist_ok=True)
        for name, scene in robots:
            files.append(work / folder / f"{name}.mcap")
            tf("sim", *scene, "--out", str(files[-1]), "--points", str(args.points), *kp, *mount)

    ablations = sorted((ROOT / "pipelines" / "ablation").glob("*.yaml"))
    data_args = [a for d in data for a in ("--data", str(d))]
    tf("eval", "--compare", *map(str, ablations), *data_args, "--out", str(work / "eval"), "--json")
    docs = {p.stem: json.loads((work / "eval" / p.stem / "results.json").read_text()) for p in ablations}
    comparison = (work / "eval" / "comparison.md").read_text()
    mounted = [ROOT / "pipelines" / "ablation" / f"{n}.yaml" for n in ("full", "propagator_continuation")]
    tf("eval", "--compare", *map(str, mounted), *[a for d in data45 for a in ("--data", str(d))],
       "--out", str(work / "eval45"), "--json")
    docs45 = {p.stem: json.loads((work / "eval45" / p.stem / "results.json").read_text()) for p in mounted}
    # the second training rig (fabric + plain beams, configs/train_beams.yaml): the same continuation pipeline
    # and test files, only the checkpoint swapped
    beams = {}
    if (ROOT / "checkpoints" / f"{BEAMS_CHECKPOINT}.safetensors").is_file():
        cont = ROOT / "pipelines" / "ablation" / "propagator_continuation.yaml"
        for key, files in (("rows", data), ("45", data45)):
            tf("eval", str(cont), "--set", f"deformer.checkpoint=checkpoints/{BEAMS_CHECKPOINT}",
               *[a for d in files for a in ("--data", str(d))], "--out", str(work / f"eval_beams_{key}"), "--json",
               "--no-plots")
            beams[key] = json.loads((work / f"eval_beams_{key}" / "results.json").read_text())
    # the strain readout: the continuation pipeline's beyond-cage rates from the patch instead of the cage
    strain = {}
    if (ROOT / "checkpoints" / f"{STRAIN_READOUT}.safetensors").is_file():
        sc = ROOT / "pipelines" / "ablation" / "strain_continuation.yaml"
        for ck in ("gat_small", BEAMS_CHECKPOINT):
            for mount, files, key in (("rows along the body", data, "rows"), (f"{MOUNT_DEG} deg", data45, "45")):
                if ck == "gat_small":
                    strain[(ck, "the cage's end slabs", mount)] = (docs if key == "rows" else docs45)["propagator_continuation"]
                else:
                    strain[(ck, "the cage's end slabs", mount)] = beams.get(key, {})
                if ck == "gat_small" and key == "rows":  # the ablation comparison above ran it
                    strain[(ck, "the strain readout", mount)] = docs["strain_continuation"]
                    continue
                out = work / f"eval_strain_{ck}_{key}"
                tf("eval", str(sc), "--set", f"deformer.checkpoint=checkpoints/{ck}",
                   *[a for d in files for a in ("--data", str(d))], "--out", str(out), "--json", "--no-plots")
                strain[(ck, "the strain readout", mount)] = json.loads((out / "results.json").read_text())
    # the validation robots (never trained on): the continuation pipelines there, as strain_continuation's carry
    # was chosen on them
    val_dir = work / "robot-val"
    tf("sim", "robot-val", "--out", f"{val_dir}/", "--points", str(args.points), *kp)
    conts = [ROOT / "pipelines" / "ablation" / f"{n}.yaml" for n in ("propagator_continuation", "strain_continuation")]
    tf("eval", "--compare", *map(str, conts), *[a for f in sorted(val_dir.glob("*.mcap")) for a in ("--data", str(f))],
       "--out", str(work / "eval_val"), "--json", "--no-plots")
    val = {p.stem: json.loads((work / "eval_val" / p.stem / "results.json").read_text()) for p in conts}
    # another patch: the test robots read by the seed-1 patch, R0 only and equilibrated against the training patch
    patches, sensitivity = {}, ""
    if strain:  # sc: strain_continuation.yaml, as above
        patches[("seed 0 (the training patch)", "R0")] = (docs["strain_continuation"],
                                                          strain[("gat_small", "the strain readout", f"{MOUNT_DEG} deg")])
        other = {}
        for folder, mount in (("test_patch1", []), ("test45_patch1", ["--patch-angle", str(MOUNT_DEG)])):
            (work / folder).mkdir(exist_ok=True)
            other[folder] = [work / folder / f"{name}.mcap" for name, _ in robots]
            for (name, scene), path in zip(robots, other[folder]):
                tf("sim", *scene, "--seed", "1", "--out", str(path), "--points", str(args.points), *kp, *mount)
        press, sens = work / "flat_press_seed1.mcap", work / "sensitivity_seed1.json"
        tf("sim", "flat-press", "--seed", "1", "--out", str(press))
        sensitivity = tf("equilibrate", str(press), "--reference", "checkpoints/patch_press_seed0.json",
                         "-o", str(sens))
        sensitivity = next((ln.strip() for ln in sensitivity.splitlines() if "sensitivity" in ln), "")
        sensitivity = f"`tactoflow equilibrate` printed: \"{sensitivity}\"."
        for calib, extra in (("R0", []), ("R0 + equilibration", ["--set", f"calib.sensitivity_file={sens}"])):
            pair = []
            for folder in ("test_patch1", "test45_patch1"):
                out = work / f"eval_patch1_{folder}_{'eq' if extra else 'r0'}"
                tf("eval", str(sc), *extra, *[a for d in other[folder] for a in ("--data", str(d))], "--out", str(out),
                   "--json", "--no-plots")
                pair.append(json.loads((out / "results.json").read_text()))
            patches[("seed 1", calib)] = tuple(pair)
    oracle45 = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "oracle_propagators.py"), "--no-timing",
                               *map(str, data45)], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    oracle = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "oracle_propagators.py"), "--no-timing",
                             "--figure", str(DOCS / "images" / "results_oracle_propagators.png"), *map(str, data)],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    # latency on a test robot, the render FPS (the 1M render too) and memory: about a minute; its live runs
    # skip, because the ablation pipelines replay a file and have no rate to set
    bench = json.loads(tf("bench", str(ROOT / "pipelines" / "ablation" / "full.yaml"), "--data", str(data[0]), "--json"))
    # throughput at the sensor's rates needs a source that runs at a set rate: the demo's simulated patch
    # (--repeats 1: this run's render figures are not used)
    live = json.loads(tf("bench", str(ROOT / "pipelines" / "demo.yaml"), "--json", "--repeats", "1")).get("live", {})

    images = DOCS / "images"
    images.mkdir(exist_ok=True)
    # the paper's pipeline (IDW) and the same network with the continuation propagator
    figures = {"full": "results_", "propagator_continuation": "results_continuation_"}
    heatmaps = {}  # pipeline -> its heat-map file names, as copied
    for name, prefix in figures.items():
        for kind in ("heatmap_", "per_frame_"):
            for stale in images.glob(f"{prefix}{kind}*.png"):
                stale.unlink()  # a sequence no longer evaluated leaves no figure behind
        for png in (work / "eval" / name).glob("*.png"):
            shutil.copy(png, images / f"{prefix}{png.name}")
        heatmaps[name] = sorted(png.name for png in (work / "eval" / name).glob("heatmap_*.png"))

    f = docs["full"]
    avg, ang = f["average_full"], f["angle_errors"]
    c = docs.get("propagator_continuation", {})
    cavg, cang = c.get("average_full", {}), c.get("angle_errors", {})
    c45 = docs45.get("propagator_continuation", {})
    c45avg, c45ang = c45.get("average_full", {}), c45.get("angle_errors", {})

    def v(x, d=2):
        return "--" if x is None else f"{x:.{d}f}"

    render = bench.get("render", {})
    coarse = render.get("coarse_100k_640x400", {}).get("fps")
    high = render.get("high_1M_1600x1000", {}).get("fps")
    lines = [
        "# Results",
        "",
        f"Regenerated by `python docs/make_results.py{''.join(' ' + a for a in sys.argv[1:])}` "
        f"on {time.strftime('%Y-%m-%d')} ({cpu_model()}, {platform.machine()}, {os.cpu_count()} CPUs, no GPU; "
        f"{time.time() - t0:.0f} s).",
        "",
        "**All numbers below are on simulated data** (our fabric rig, pneumatic robots and Velostat sensor model, "
        "see docs/sensor_model.md and docs/datasets.md), not on the paper's fabricated robots. The model is trained "
        "on the simulated fabric rig only (its sheet and closed-form mechanics, docs/datasets.md) and evaluated "
        "zero-shot on robots it never saw. The network figures come from one training run (`checkpoints/gat_small`, "
        "seed 0; two more seeds of the same recipe are in docs/training.md, \"The rig's twist sags\"). Each deformer is told the body's axis in its patch frame "
        "(`model.axis_input`): 0 deg with the patch's rows along the body, -45 deg with the patch turned 45 deg; "
        "`tactoflow eval` takes it from each test sequence's mount, as a live pipeline's `body_axis_deg` gives it.",
        "",
        "## Zero-shot reconstruction (Table I shape), full model",
        "",
        "GAT + cage + IDW (`pipelines/ablation/full.yaml`, the paper's method):",
        "",
        f["table_one_markdown"],
        "",
        "The same network with the continuation propagator (`pipelines/ablation/propagator_continuation.yaml`):",
        "",
        c.get("table_one_markdown", "--"),
        "",
        "| | ours, IDW (paper's propagator) | ours, continuation propagator | ours, continuation, patch at "
        f"{MOUNT_DEG} deg (below) | paper | target (issue 8) |",
        "|---|---|---|---|---|---|",
        f"| IoU, full body, average | {v(avg.get('iou/full'))} | {v(cavg.get('iou/full'))} | {v(c45avg.get('iou/full'))} "
        f"| {PAPER['iou']} | >= 0.80 |",
        f"| SSIM, full body, average | {v(avg.get('ssim/full'), 3)} | {v(cavg.get('ssim/full'), 3)} | "
        f"{v(c45avg.get('ssim/full'), 3)} | {PAPER['ssim']} | >= 0.85 |",
        f"| Chamfer (mm), full body, average | {v(avg.get('chamfer_mm/full'))} | {v(cavg.get('chamfer_mm/full'))} | "
        f"{v(c45avg.get('chamfer_mm/full'))} | {PAPER['chamfer_mm']} | <= 2.0 |",
        f"| bending angle error (deg) | {v(ang.get('bending_err_deg'))} | {v(cang.get('bending_err_deg'))} | "
        f"{v(c45ang.get('bending_err_deg'))} | {PAPER['bend_deg']} | <= 3 |",
        f"| twisting angle error (deg) | {v(ang.get('twisting_err_deg'))} | {v(cang.get('twisting_err_deg'))} | "
        f"{v(c45ang.get('twisting_err_deg'))} | {PAPER['twist_deg']} | <= 3 |",
        f"| render FPS, coarse (100k @ 640x400) | {v(coarse, 1)} (CPU) | | | {PAPER['fps_coarse']} (RTX 3070 Ti) | |",
        f"| render FPS, high (1M @ 1600x1000) | {v(high, 1)} (CPU) | | | {PAPER['fps_high']} (RTX 3070 Ti) | |",
        "",
        f"## The patch mounted at {MOUNT_DEG} deg to the body",
        "",
        "The paper attaches the patch \"to the central region of each robot\" and gives no orientation; the "
        "tables above mount it with its rows along the body. There a twist about the body is a saddle about the "
        "patch's own axes, which this sensor reads nearly the same for either sign (docs/sensor_model.md, \"Rest "
        "curvature\", measured on the rig; how much of it the network reads there: docs/training.md, "
        "\"The rig's twist sags\"). Turned by 45 deg, the same twist is an anticlastic bend along the "
        "patch's rows and columns, whose sign it reads, and a bend along the body is a bend about the patch's "
        "diagonal, which the rig covers (its clamps turn through 0-170 deg in 10 deg steps); which diagonal, the "
        "sensor cannot tell (the same symmetry), and the body axis given to the network does. The same robots, network and "
        f"pipelines, the patch turned {MOUNT_DEG} deg about its normal (`tactoflow sim ... --patch-angle "
        f"{MOUNT_DEG}`); the deformer is given the body axis at -{MOUNT_DEG} deg in the patch frame (from each "
        "test sequence) and the continuation propagator follows the body's axis across the cage:",
        "",
        docs45["propagator_continuation"]["table_one_markdown"],
        "",
        "| full body, average | IDW, rows along the body | continuation, rows along the body | "
        f"IDW, patch at {MOUNT_DEG} deg | continuation, patch at {MOUNT_DEG} deg | target (issue 8) |",
        "|---|---|---|---|---|---|",
        *[f"| {label} | " + " | ".join(v(r.get(src, {}).get(key), d) for r in (f, c, *docs45.values())) + f" | {tgt} |"
          for label, src, key, d, tgt in (("IoU", "average_full", "iou/full", 2, ">= 0.80"),
                                          ("SSIM", "average_full", "ssim/full", 3, ">= 0.85"),
                                          ("Chamfer (mm)", "average_full", "chamfer_mm/full", 2, "<= 2.0"),
                                          ("bending angle error (deg)", "angle_errors", "bending_err_deg", 2, "<= 3"),
                                          ("twisting angle error (deg)", "angle_errors", "twisting_err_deg", 2, "<= 3"))],
        "",
        "Per robot (mean over its frames):",
        "",
        _per_robot({"rows along the body": (f, c),
                    f"{MOUNT_DEG} deg": (docs45["full"], docs45["propagator_continuation"])}),
        "",
        _mount_reading(c, c45) + " Which curvature terms this sensor reads "
        "at each mount, and what telling the network the body axis adds: docs/training.md, \"The patch at 45 deg\" "
        "and \"The body axis as an input\".",
        "",
        f"With the ground-truth cage labels, patch at {MOUNT_DEG} deg (`python benchmarks/oracle_propagators.py`, "
        "as above):",
        "",
        oracle45,
        "",
        *_beam_section(c, c45, beams),
        *_strain_section(strain),
        *_validation_section(val),
        *_patch_section(patches, sensitivity),
        "## Ablations (Table II shape, full robot)",
        "",
        comparison,
        "",
        "## With ground-truth cage labels (what a perfect deformer would give)",
        "",
        "`python benchmarks/oracle_propagators.py`: the cage labels fitted to the ground truth inside the cage "
        "(patch frame; second-difference regulariser, docs/geometry.md, \"Label files\"), no network, propagated "
        "to the whole body; every 5th frame. The gap between this and the "
        "tables above is the deformer's; the gap between this and the targets is the propagator's. "
        "`continuation_trilinear` is the continuation propagator with its slabs moved by trilinear interpolation "
        "of the cage (`slabs: trilinear`, the only reading before 2026-12-24) instead of through the IDW the "
        "labels are fitted through (docs/geometry.md, \"Propagator stages\").",
        "",
        oracle,
        "",
        "![the PneuNet at 167 deg: ground truth and each propagator fed the ground-truth cage]"
        "(images/results_oracle_propagators.png)",
        "",
        "## Reading these numbers",
        "",
        _reading(docs, docs45),
        "",
        "## Figures",
        "",
        "Per frame: full-body Chamfer, IoU and angle error along each test sequence (rest to full actuation). "
        "Heat maps: each Gaussian's error (mm) averaged over the sequence, drawn on the rest body.",
        "",
    ]
    for name, prefix in figures.items():
        lines += [f"### `pipelines/ablation/{name}.yaml`", "",
                  f"![per-frame errors, {name}](images/{prefix}per_frame_errors.png)", ""]
        for png in heatmaps[name]:
            label = png.removeprefix("heatmap_").removesuffix(".png")
            lines += [f"![per-Gaussian error, {label}, {name}](images/{prefix}{png})", ""]
    lines += ["## Latency (tactoflow bench, offline, ms)", "",
              "A stage's own time in the calls that emitted, after its first 5: the renderer's `max_fps` drops "
              "frames and calibration stores its baseline frames without emitting; those calls are counted, not "
              "timed. End to end: from injecting a sensor frame to the first message on that topic.", "",
              "| stage | p50 | p99 | calls timed / all |", "|---|---|---|---|"]
    for sid, s in bench["offline"]["stages"].items():
        lines.append(f"| {sid} | {v(s['p50_ms'], 3)} | {v(s['p99_ms'], 3)} | {s['timed_calls']} / {s['calls']} |")
    for t, s in bench["offline"]["end_to_end"].items():
        lines.append(f"| sensor frame -> {t} | {v(s['p50_ms'], 3)} | {v(s['p99_ms'], 3)} | |")
    lines += ["", f"Peak resident memory of the bench: {bench['peak_rss_mb']:.0f} MB; load average during the bench: "
              f"{bench['machine']['load_avg'][0]:.1f}.", ""]
    rates = [r for r, st in live.items() if "skipped" not in st]
    if rates:
        lines += ["## Throughput (tactoflow bench pipelines/demo.yaml, live)", "",
                  "The demo pipeline (a simulated patch emitting at the set rate, the shipped GAT + cage, IDW, the "
                  "renderer capped at its `max_fps`) run live for 5 s at each sensor rate, in one process. Per stage: "
                  "messages handled per second, and messages its bounded input queue dropped; a stage that keeps up "
                  "drops none. The renderer handles every message it gets but draws at most `max_fps` images a "
                  "second, and the propagator and renderer read through short queues (2 and 1) that keep the newest "
                  "message, so they drop by design while a render runs. Calibration emits nothing for the frames it "
                  "keeps for its baseline, so the stages after it count fewer in the 5 s.", "",
                  "| stage | " + " | ".join(f"{r[:-2]} Hz in: handled / s | {r[:-2]} Hz in: dropped" for r in rates) + " |",
                  "|---|" + "---|---|" * len(rates)]
        for sid in live[rates[0]]:
            cells = [c for r in rates for c in (f"{live[r][sid]['rate_hz']:.0f}", str(live[r][sid]['dropped']))]
            lines.append(f"| {sid} | " + " | ".join(cells) + " |")
        lines.append("")
    (DOCS / "results.md").write_text("\n".join(lines))
    print(f"wrote {DOCS / 'results.md'}")


if __name__ == "__main__":
    main()
