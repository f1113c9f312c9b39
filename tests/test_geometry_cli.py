"""The geometry verbs on the real robot STLs and the real donut splat, as a newcomer runs them,
and the issue's bad inputs (one line, exit 2, the fix)."""

from __future__ import annotations

import contextlib
import io
import json
import struct
import subprocess

import numpy as np
import plyfile
import pytest
import trimesh

from tactoflow.geometry.cage import load_cage
from tactoflow.geometry.labels import load_labels
from tactoflow.geometry.ply import read_ply, write_ply, write_ply_sequence

from tactoflow.cli import main

from .helpers import cli as subprocess_cli

ROBOTS = {"pneunet_bending": "-57.5,15,12", "soft_finger": "-50,7.5,16"}


def cli(*args: str, check: bool = False) -> subprocess.CompletedProcess:
    """`tactoflow ARGS` in this process (the verbs' real parser and error handling, without a
    2 s interpreter start per call); a few tests below also go through the subprocess."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    proc = subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())
    if check and rc != 0:
        raise AssertionError(f"tactoflow {' '.join(args)} exited {rc}:\n{proc.stdout}\n{proc.stderr}")
    return proc


def one_line_error(proc, needle: str) -> None:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tactoflow: error:"), proc.stderr
    assert needle in lines[0], lines[0]
    assert "Traceback" not in proc.stderr


def bend(p, kappa, zn):
    """Closed-form bend about y (curvature kappa 1/mm), neutral axis z = zn, clamped at x = 0."""
    r0, th, zc = 1 / kappa, kappa * p[:, 0], p[:, 2] - zn
    return np.stack([(r0 - zc) * np.sin(th), p[:, 1], zn + r0 - (r0 - zc) * np.cos(th)], 1)


@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_geometry_cli_init_object_writes_a_ply_other_readers_open(assets_dir, tmp_path, robot):
    out = tmp_path / f"{robot}.ply"
    proc = subprocess_cli("init-object", str(assets_dir / "robots" / f"{robot}.stl"), "--out", str(out), "--count", "3000",
                          "--color", "200,80,60", "--json", check=True)
    summary = json.loads(proc.stdout)
    assert summary["count"] == 3000 and summary["watertight"] and summary["interior"] > 0
    g = read_ply(out)
    assert g.n == 3000
    lo, hi = np.array(summary["bounds_mm"])
    assert np.all(g.means >= lo - 1e-3) and np.all(g.means <= hi + 1e-3)
    v = plyfile.PlyData.read(str(out))["vertex"]  # an independent PLY reader
    assert v.count == 3000
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), g.means)
    rgb = 0.5 + 0.28209479177387814 * np.stack([v["f_dc_0"], v["f_dc_1"], v["f_dc_2"]], 1)
    np.testing.assert_allclose(rgb, np.tile([200 / 255, 80 / 255, 60 / 255], (3000, 1)), atol=1e-5)
    q = np.stack([v[f"rot_{i}"] for i in range(4)], 1)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)


def test_geometry_cli_donut_roundtrips_through_plyfile_in_metres(assets_dir, tmp_path):
    g = read_ply(assets_dir / "splats" / "donut.ply", units="m")
    assert g.n == 45_624 and g.sh_degree == 0
    out = tmp_path / "donut_mm.ply"
    write_ply(out, g)
    v = plyfile.PlyData.read(str(out))["vertex"]
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), g.means)
    np.testing.assert_allclose(np.exp(np.stack([v[f"scale_{i}"] for i in range(3)], 1)), g.scales, rtol=1e-5)
    back = read_ply(out)
    np.testing.assert_allclose(back.quats, g.quats, atol=1e-6)


@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_geometry_cli_cage_from_the_mesh_surface(assets_dir, tmp_path, robot):
    out = tmp_path / "cage.json"
    proc = cli("cage", str(assets_dir / "robots" / f"{robot}.stl"), "--point", ROBOTS[robot], "--tangent", "1,0,0",
               "--out", str(out), check=True)
    assert "15x15x15 cage (3375 nodes" in proc.stdout and "mesh vertices inside the cage" in proc.stdout
    cage = load_cage(out)
    mesh = trimesh.load(assets_dir / "robots" / f"{robot}.stl")
    np.testing.assert_allclose(cage.rotation[:, 2], [0, 0, 1], atol=1e-6)  # the top face's normal
    assert abs(cage.origin[2] - mesh.bounds[1][2]) < 1e-6
    assert cage.contains(mesh.vertices).sum() > 20
    assert json.loads(out.read_text())["format"] == "tactoflow.cage/1"


def test_geometry_cli_cage_from_a_normal_or_fiducials_in_yaml(tmp_path):
    cli("cage", "--point", "0,0,0", "--normal", "0,0,1", "--footprint", "30,20", "--depth", "10",
        "--resolution", "5,4,3", "--out", str(tmp_path / "c.yaml"), check=True)
    cage = load_cage(tmp_path / "c.yaml")
    assert cage.shape == (5, 4, 3) and cage.footprint_mm == pytest.approx((30, 20))
    np.testing.assert_allclose(cage.hi - cage.lo, [36, 24, 12])
    (tmp_path / "fid.json").write_text(json.dumps({"world": [[0, 0, 5], [10, 0, 5], [0, 10, 5], [10, 10, 5]],
                                                   "patch": [[-5, -5], [5, -5], [-5, 5], [5, 5]]}))
    cli("cage", "--fiducials", str(tmp_path / "fid.json"), "--out", str(tmp_path / "f.json"), check=True)
    np.testing.assert_allclose(load_cage(tmp_path / "f.json").origin, [5, 5, 5], atol=1e-9)


@pytest.fixture(scope="module")
def finger(assets_dir, tmp_path_factory):
    """The soft finger: coarse Gaussians, a cage on its top face, a 6-frame bend as a 4DGS folder."""
    d = tmp_path_factory.mktemp("finger")
    stl = assets_dir / "robots" / "soft_finger.stl"
    cli("init-object", str(stl), "--out", str(d / "finger.ply"), "--count", "6000", check=True)
    cli("cage", str(stl), "--point", ROBOTS["soft_finger"], "--tangent", "1,0,0", "--out", str(d / "cage.json"), check=True)
    g = read_ply(d / "finger.ply")
    kappas = np.linspace(1e-9, 1 / 250, 6)
    means = np.stack([bend(g.means.astype(np.float64), k, 7.5) for k in kappas])
    write_ply_sequence(d / "frames", g, means)
    return dict(dir=d, stl=stl, g=g, kappas=kappas, means=means)


def test_geometry_cli_labels_from_a_4dgs_folder_fit_and_save_safetensors(finger):
    d = finger["dir"]
    proc = cli("labels", str(d / "frames"), "--cage", str(d / "cage.json"), "--out", str(d / "labels.safetensors"),
               check=True)
    assert "cage labels for 6 frames x 3375 nodes" in proc.stdout and "residual rms per frame" in proc.stdout
    lab = load_labels(d / "labels.safetensors")
    assert lab["dc"].shape == (6, 3375, 3) and list(lab["dims"]) == [15, 15, 15]
    assert np.all(lab["residual_rms"] < 0.05) and lab["residual_rms"][0] < 1e-4
    from safetensors import safe_open

    with safe_open(str(d / "labels.safetensors"), framework="numpy") as f:  # the fit's recipe rides along
        meta = f.metadata()
    assert meta["regularization"] == "second_difference" and float(meta["lam"]) == 1e-3
    cage = load_cage(d / "cage.json")
    # labels are in the cage's LOCAL frame: back to world they reproduce the bend inside the cage
    from tactoflow.geometry.propagators import IDWPropagator

    inside = cage.contains(finger["g"].means)
    prop = IDWPropagator().bind(finger["g"].means[inside], cage)
    dp = prop.propagate(lab["dc"][5] @ cage.rotation.T)
    truth = finger["means"][5][inside] - finger["g"].means[inside]
    assert np.sqrt(((dp - truth) ** 2).sum(1).mean()) < 0.05


def test_geometry_cli_labels_from_npz_in_metres_match_the_folder(finger):
    d = finger["dir"]
    np.savez(d / "seq.npz", means=finger["means"] / 1000.0)
    proc = cli("labels", str(d / "seq.npz"), "--units", "m", "--cage", str(d / "cage.json"), "--out",
               str(d / "labels.npz"), "--json", check=True)
    doc = json.loads(proc.stdout)
    assert len(doc["residual_rms_mm"]) == 6 and max(doc["residual_rms_mm"]) < 0.05
    with np.load(d / "labels.npz", allow_pickle=False) as z:
        assert z["dc"].shape == (6, 3375, 3)
    one_line_error(cli("labels", str(d / "seq.npz"), "--cage", str(d / "cage.json"), "--out", str(d / "x.npz")),
                   "--units m")


def test_geometry_cli_labels_on_the_donut_splat(assets_dir, tmp_path):
    g = read_ply(assets_dir / "splats" / "donut.ply", units="m")
    top = g.means[np.argmax(g.means[:, 2])]
    cli("cage", "--point", ",".join(map(str, top)), "--normal", "0,0,1", "--footprint", "40,40", "--depth", "40",
        "--resolution", "8", "--out", str(tmp_path / "cage.json"), check=True)
    means = np.stack([g.means + [0.0, 0.0, 0.5 * t] for t in range(3)]) / 1000.0  # metres, like the file
    np.savez(tmp_path / "seq.npz", means=means)
    doc = json.loads(cli("labels", str(tmp_path / "seq.npz"), "--units", "m", "--cage", str(tmp_path / "cage.json"),
                         "--out", str(tmp_path / "l.safetensors"), "--json", check=True).stdout)
    assert doc["inside_cage"] > 100 and max(doc["residual_rms_mm"]) < 1e-3
    lab = load_labels(tmp_path / "l.safetensors")
    np.testing.assert_allclose(np.median(lab["dc"][2], axis=0), [0, 0, 1.0], atol=1e-3)  # a lift along the normal


@pytest.mark.parametrize("fmt,method", [("stl", "boundary_rigid"), ("ply", "idw")])
def test_geometry_cli_deform_mesh_exports_frames_that_follow_the_bend(finger, tmp_path, fmt, method):
    d = finger["dir"]
    if not (d / "labels.safetensors").exists():
        cli("labels", str(d / "frames"), "--cage", str(d / "cage.json"), "--out", str(d / "labels.safetensors"), check=True)
    out = tmp_path / "meshes"
    proc = cli("deform-mesh", str(finger["stl"]), "--cage", str(d / "cage.json"), "--labels", str(d / "labels.safetensors"),
               "--out", str(out), "--format", fmt, "--method", method, check=True)
    assert "6 deformed meshes" in proc.stdout
    files = sorted(out.glob(f"frame_*.{fmt}"))
    assert len(files) == 6
    rest = trimesh.load(finger["stl"])
    last = trimesh.load(files[-1], process=False)
    first = trimesh.load(files[0], process=False)
    assert len(last.faces) == len(rest.faces)
    np.testing.assert_allclose(first.bounds, rest.bounds, atol=1e-3)  # frame 0 is the rest shape
    cage = load_cage(d / "cage.json")
    v = np.asarray(last.vertices)
    # vertices near the cage follow the closed-form bend; the far tip is bent, not merely translated
    truth = bend(np.asarray(first.vertices), finger["kappas"][-1], 7.5)
    near = cage.contains(np.asarray(first.vertices))
    motion = np.linalg.norm(truth[near] - np.asarray(first.vertices)[near], axis=1).max()
    assert np.abs(v[near] - truth[near]).max() < 0.1 * motion  # ~12 mm of motion, < 1.2 mm error
    if method == "boundary_rigid":  # the far tip rotates with the cage's end instead of stopping
        tip = np.argmin(np.asarray(first.vertices)[:, 0])
        err = np.linalg.norm(v[tip] - truth[tip])
        assert err < 0.3 * np.linalg.norm(truth[tip] - np.asarray(first.vertices)[tip])


# ------------------------------------------------------------------------------ bad input


def _stl_ascii(tris) -> str:
    body = "".join("facet normal 0 0 1\nouter loop\n" + "".join(f"vertex {x} {y} {z}\n" for x, y, z in t)
                   + "endloop\nendfacet\n" for t in tris)
    return f"solid bad\n{body}endsolid bad\n"


def test_geometry_cli_bad_meshes_fail_in_one_line(tmp_path):
    (tmp_path / "empty.stl").write_bytes(b"")
    (tmp_path / "nan.stl").write_text(_stl_ascii([[(0, 0, 0), (1, 0, 0), ("nan", 1, 0)], [(0, 0, 0), (0, 1, 0), (0, 0, 1)]]))
    huge = tmp_path / "huge.stl"
    with open(huge, "wb") as f:  # a binary STL header claiming 10M triangles, body sparse (never read)
        f.write(b"\0" * 80 + struct.pack("<I", 10_000_000))
        f.truncate(84 + 50 * 10_000_000)
    out = str(tmp_path / "o.ply")
    one_line_error(subprocess_cli("init-object", str(tmp_path / "empty.stl"), "--out", out), "empty")
    one_line_error(cli("init-object", str(tmp_path / "nan.stl"), "--out", out), "NaN or infinite")
    one_line_error(cli("init-object", str(huge), "--out", out), "decimate")
    one_line_error(cli("init-object", str(tmp_path / "missing.stl"), "--out", out), "no such mesh file")
    one_line_error(cli("init-object", str(tmp_path / "nan.stl"), "--out", out, "--count", "lots"), "coarse, high")


def test_geometry_cli_open_mesh_warns_and_samples_the_surface(tmp_path):
    box = trimesh.creation.box(extents=(20, 10, 5))
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)  # two triangles short: a hole
    open_box.export(tmp_path / "open.stl")
    proc = cli("init-object", str(tmp_path / "open.stl"), "--out", str(tmp_path / "o.ply"), "--count", "500", check=True)
    assert "warning:" in proc.stdout and "open or non-manifold" in proc.stdout
    assert read_ply(tmp_path / "o.ply").n == 500


def test_geometry_cli_bad_cages_and_plys_fail_in_one_line(finger, tmp_path):
    d = finger["dir"]
    stl = str(finger["stl"])
    one_line_error(cli("cage", stl, "--point", "-50,7.5,16", "--footprint", "0,30", "--out", str(tmp_path / "c.json")),
                   "zero or negative")
    one_line_error(cli("cage", stl, "--out", str(tmp_path / "c.json")), "--point")
    (tmp_path / "bad.json").write_text(json.dumps({**json.loads((d / "cage.json").read_text()), "depth_mm": 0,
                                                   "outward_mm": 0}))
    one_line_error(cli("labels", str(d / "frames"), "--cage", str(tmp_path / "bad.json"), "--out", str(tmp_path / "l.npz")),
                   "zero or negative")
    one_line_error(cli("labels", str(d / "frames"), "--cage", str(d / "cage.json"), "--out", str(tmp_path / "l.pkl")),
                   "never pickle")
    one_line_error(cli("labels", str(d / "frames"), "--cage", str(d / "cage.json"), "--k", "5000", "--out",
                       str(tmp_path / "l.npz")), "larger than the cage's 3375 nodes")
    frames = tmp_path / "frames"
    frames.mkdir()
    (frames / "time_00000.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                           "property float y\nproperty float z\nend_header\n0 0 0\n")
    one_line_error(cli("labels", str(frames), "--cage", str(d / "cage.json"), "--out", str(tmp_path / "l.npz")),
                   "missing 3DGS field(s)")
    one_line_error(cli("deform-mesh", stl, "--cage", str(d / "cage.json"), "--labels", str(tmp_path / "none.npz"),
                       "--out", str(tmp_path / "m")), "no such labels file")
