"""`tactoflow sim`: every scene writes readable datasets, the directory form writes one
MCAP per sequence, a seed gives the same bytes, and bad input is one clear error line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactoflow.sim.dataset import load_dataset

from .helpers import REPO_ROOT, cli

SMALL = ("--points", "200", "--key-poses", "3", "--between", "1")


def _sim(*args, cwd=REPO_ROOT):
    """In a fresh interpreter, as a user runs it (SMALL first: a later flag wins)."""
    return cli("sim", *SMALL, *args, cwd=cwd)


def _sim_here(*args) -> int:
    """In this process through the same entry point (saves an interpreter start per call)."""
    from tactoflow.cli import main

    return main(["sim", *SMALL, *args])


@pytest.mark.parametrize(
    "scene,extra,obj,motion",
    [
        ("pneunet-bend", (), "pneunet", "bend"),
        ("finger-twist", (), "fibre_tube", "twist"),
        ("wallet", (), "wallet", "press"),
        ("fabric", ("--motion", "twist", "--orientation", "45", "--mechanics", "closed_form"), "fabric", "twist"),
    ],
    ids=["pneunet", "finger", "wallet", "fabric"],
)
def test_sim_scene_writes_a_dataset(tmp_path, scene, extra, obj, motion):
    out = tmp_path / "d.mcap"
    assert _sim_here(scene, "--out", str(out), *extra) == 0
    d = load_dataset(out)
    # the fabric rig's round trip (flat -> -max -> +max -> flat) has 4 m + 1 key poses, m = round(3 / 4)
    T = 9 if scene == "fabric" else 5
    assert (d.object, d.motion) == (obj, motion) and d.n_frames == T and d.points.shape == (T, 200, 3)
    assert d.split == ("custom" if scene == "fabric" else "test")


def test_sim_robot_takes_a_user_mesh(tmp_path, assets_dir):
    out = tmp_path / "finger.mcap"
    assert _sim_here("robot", "--robot", str(assets_dir / "robots" / "soft_finger.stl"), "--out", str(out)) == 0
    d = load_dataset(out)
    assert d.object == "soft_finger_twist" and d.motion == "twist" and d.twist_angle_deg[-1] > 90
    # the Gaussians come from the STL alone: every tracked point lies in the mesh's bounds
    lo, hi = d.rest_mesh_vertices.min(0), d.rest_mesh_vertices.max(0)
    assert np.all(d.gaussians.means >= lo - 1e-3) and np.all(d.gaussians.means <= hi + 1e-3)


def test_sim_directory_form_writes_one_file_per_sequence(tmp_path):
    out = tmp_path / "val"
    assert _sim_here("fabric-val", "--motion", "bend", "--mechanics", "closed_form", "--mounts", "0",
                     "--out", f"{out}/") == 0
    names = sorted(p.name for p in out.glob("*.mcap"))
    assert names == ["fabric_bend_orient015.mcap", "fabric_bend_orient075.mcap", "fabric_bend_orient135.mcap"]
    ds = load_dataset(out)
    assert [d.orientation_deg for d in ds] == [15.0, 75.0, 135.0] and {d.split for d in ds} == {"val"}
    assert not np.array_equal(ds[0].raw_adc, ds[1].raw_adc)


def test_sim_fabric_split_with_two_curved_mounts_per_sequence(tmp_path):
    out = tmp_path / "val"
    assert _sim_here("fabric-val", "--motion", "bend", "--mechanics", "closed_form", "--mounts", "2",
                     "--out", f"{out}/") == 0
    names = sorted(p.name for p in out.glob("*.mcap"))
    assert len(names) == 9 and "fabric_bend_orient075_mount1.mcap" in names
    flat, m0, m1 = (load_dataset(out / f"fabric_bend_orient075{s}.mcap") for s in ("", "_mount0", "_mount1"))
    # the same motion and ground truth, read by a patch resting curved: other raw frames
    assert np.array_equal(flat.points, m0.points) and np.array_equal(flat.points, m1.points)
    assert not np.array_equal(flat.raw_adc, m0.raw_adc) and not np.array_equal(m0.raw_adc, m1.raw_adc)


def test_sim_beam_rig_at_the_angles_given(tmp_path):
    """--angles: the beam rig's sequences at those patch angles instead of its own six, named by them."""
    assert _sim_here("beam-train", "--motion", "twist", "--angles=-45,15", "--out", str(tmp_path) + "/") == 0
    names = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert len(names) == 5 * 2 * 2 and {n.rsplit("_", 1)[1] for n in names} == {"angle-45.mcap", "angle+15.mcap"}
    seq = load_dataset(tmp_path / names[0])
    assert seq.name.endswith(("/angle-45", "/angle+15"))


def test_sim_beam_rig_with_a_strain_limiting_layer(tmp_path):
    """--neutral-offset: the same beams bent about a neutral line 1 mm inside the patch face (a bending
    actuator's strain-limiting layer) are named for it, stretch the patch face far less, and read a
    larger change for the same bend: the patch feels the face's curvature per unstretched length."""
    plain, layer = tmp_path / "plain", tmp_path / "layer"
    for out, extra in ((plain, ()), (layer, ("--neutral-offset", "1"))):
        assert _sim_here("beam-val", "--motion", "bend", "--angles", "0", "--points", "600", "--key-poses", "6",
                         *extra, "--out", str(out) + "/") == 0
    names = sorted(p.name for p in layer.glob("*.mcap"))
    assert names == ["beam_box25x14-sl1_bendn_angle+00.mcap", "beam_box25x14-sl1_bendp_angle+00.mcap",
                     "beam_cyl12-sl1_bendn_angle+00.mcap", "beam_cyl12-sl1_bendp_angle+00.mcap"]
    for body in ("box25x14", "cyl12"):
        a, b = (load_dataset(d / f"beam_{body}{tag}_bendp_angle+00.mcap") for d, tag in ((plain, ""), (layer, "-sl1")))
        top = [int(np.argmax(np.abs(s.bend_angle_deg - s.bend_angle_deg[0]))) for s in (a, b)]  # the ramp's peak
        bend = [abs(s.bend_angle_deg[t] - s.bend_angle_deg[0]) for s, t in zip((a, b), top)]
        assert bend[0] > 30 and abs(bend[1] - bend[0]) < 0.1 * bend[0], bend  # the same bend ...
        change = [np.abs(s.raw_adc[t].astype(float) - s.rest_adc.mean(0)).mean() for s, t in zip((a, b), top)]
        assert change[1] > 1.15 * change[0], (body, change)  # ... read larger with the layer


def test_sim_same_seed_same_bytes(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p in (a, b):
        proc = _sim("finger-twist", "--seed", "11", "--out", str(p))
        assert proc.returncode == 0, proc.stderr
    da, db = load_dataset(a), load_dataset(b)
    for name in ("raw_adc", "rest_adc", "points", "mesh_vertices", "centreline", "fiducials"):
        assert getattr(da, name).tobytes() == getattr(db, name).tobytes(), name
    assert a.read_bytes() == b.read_bytes()


def _mesh_variant(tmp_path, assets_dir, kind):
    import trimesh

    m = trimesh.load(assets_dir / "robots" / "soft_finger.stl")
    if kind == "open":
        m.update_faces(np.arange(len(m.faces)) > 3)
    else:
        m.apply_scale(0.001)
    path = tmp_path / f"{kind}.stl"
    m.export(path)
    return str(path)


@pytest.mark.parametrize(
    "args,match",
    [
        (("fabric", "--seed", "-1"), "0..4294967295"),
        (("fabric", "--seed", str(2**32)), "0..4294967295"),
        (("fabric", "--points", "5"), "16..200000"),
        (("fabric", "--orientation", "200"), "0 <= DEG < 180"),
        (("fabric", "--rate-hz", "1000"), "200..500"),
        (("fabric", "--key-poses", "1"), "2..200"),
        (("fabric-train",), "--out DIR/"),
        (("robot",), "needs --robot MESH"),
        (("pneunet-bend", "--patch-at=-60,-8,0"), "off the surface"),
        (("pneunet-bend", "--patch-at", "5"), "off the 120 mm body"),
        (("robot", "--robot", "OPEN"), "not watertight"),
        (("robot", "--robot", "METRES"), "metres"),
        (("fabric", "--laminated", "flat"), "robot scenes only"),
        (("fabric", "--patch-angle", "45"), "robot scenes only"),
        (("finger-twist", "--patch-angle", "-90"), "-90 < DEG <= 90"),
        (("finger-twist", "--mounts", "1"), "fabric scenes only"),
        (("fabric", "--mount-axis", "any"), "add --mounts M"),
        (("fabric", "--mounts", "1", "--mount-radius", "40,10"), "1 <= LO <= HI <= 1000"),
        (("fabric", "--gravity", "0,0,0"), "robot scenes only"),
        (("pneunet-bend", "--gravity", "0,-200,0"), "at most 100"),
        (("pneunet-bend", "--gravity", "0,-90,0"), "too strong for this body's stiffness; lower it"),
        (("pneunet-bend", "--sensor", "hysteresis=0"), "use one of adc_noise_lsb"),
        (("pneunet-bend", "--sensor", "alpha=soft"), "alpha takes a number"),
        (("pneunet-bend", "--sensor", "directions=2.5"), "directions takes a whole number"),
        (("pneunet-bend", "--sensor", "alpha=-1"), "SensorParams.alpha=-1.0 must be > 0"),
        (("pneunet-bend", "--sensor", "hysteresis_mix=2"), "is a share; use 0..1"),
        (("pneunet-bend", "--sensor", "adc_noise_lsb=-3"), "must be >= 0"),
        (("pneunet-bend", "--sensor", "alpha"), "give KEY=VALUE"),
        (("pneunet-bend", "--sensor", "r_ref_ohm=4700"), "use --r-ref-ohm"),
        (("fabric", "--angles", "15"), "beam rig (beam-train, beam-val) and robot-val only"),
        (("beam-train", "--angles", "15,22.5"), "distinct whole-degree patch angles"),
        (("beam-train", "--angles=15,15"), "distinct whole-degree patch angles"),
        (("beam-val", "--angles", "120"), "distinct whole-degree patch angles"),
        (("pneunet-bend", "--neutral-offset", "1"), "beam rig (beam-train, beam-val) only"),
        (("beam-train", "--neutral-offset", "1"), "add --motion bend"),
        (("beam-val", "--motion", "bend", "--neutral-offset", "5"), "give 0 < MM < 5"),
        (("robot-val",), "makes 4 sequences; pass --out DIR/ (one MCAP each), or choose one with --motion and --angles"),
        (("beam-val",), "makes 24 sequences; pass --out DIR/ (one MCAP each)"),
        (("robot-val", "--patch-angle", "30"), "robot scenes only"),
    ],
    ids=["seed-neg", "seed-big", "points", "orientation", "rate", "key-poses", "many-to-file", "no-mesh",
         "patch-off-surface", "patch-off-body", "open-mesh", "tiny-mesh", "laminated-fabric",
         "angle-fabric", "angle-range", "mounts-robot", "mount-axis-alone", "mount-radius-order", "gravity-fabric", "gravity-long", "gravity-too-strong",
         "sensor-unknown", "sensor-not-a-number", "sensor-not-whole", "sensor-range", "sensor-mix", "sensor-negative", "sensor-no-value",
         "sensor-r-ref", "angles-fabric", "angles-fraction", "angles-twice", "angles-range",
         "neutral-offset-robot", "neutral-offset-twist", "neutral-offset-range", "robot-val-to-file", "beam-val-to-file",
         "robot-val-patch-angle"],
)
def test_sim_bad_input_is_one_clear_line(tmp_path, assets_dir, capsys, args, match):
    from tactoflow.cli import main  # in-process: the same entry point, without a second interpreter start

    args = tuple(_mesh_variant(tmp_path, assets_dir, a.lower()) if a in ("OPEN", "METRES") else a for a in args)
    capsys.readouterr()
    rc = main(["sim", *SMALL, *args, "--out", str(tmp_path / "x.mcap")])
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("tactoflow: warning")]
    assert len(lines) == 1 and lines[0].startswith("tactoflow: error:"), err
    assert match in lines[0], lines[0]
    assert not (tmp_path / "x.mcap").exists()


def test_sim_gravity_none_removes_the_sag_the_calibration_cannot_see(tmp_path):
    """At zero pressure the default cantilever already hangs bent under its weight (the rest frames,
    hence R0, are taken there); --gravity 0,0,0 leaves the body in its mesh's shape."""
    sag, none = tmp_path / "sag.mcap", tmp_path / "none.mcap"
    assert _sim_here("pneunet-bend", "--out", str(sag)) == 0
    assert _sim_here("pneunet-bend", "--gravity", "0,0,0", "--out", str(none)) == 0
    a, b = load_dataset(sag), load_dataset(none)
    assert a.actuation[0] == b.actuation[0] == 0.0
    assert a.bend_angle_deg[0] > 5.0  # measured 16 deg on this body
    assert abs(b.bend_angle_deg[0]) < 0.1 and np.abs(b.displacements[0]).max() < 1e-3
    assert np.abs(a.displacements[0]).max() > 5.0  # mm: the sag, in the ground truth only
    assert b.bend_angle_deg[-1] > a.bend_angle_deg[-1] - a.bend_angle_deg[0]  # no weight to lift
    assert json.loads(b.meta["scene_meta"])["rod"]["gravity_m_s2"] == [0.0, 0.0, 0.0]
    assert json.loads(a.meta["scene_meta"])["rod"]["gravity_m_s2"] == [0.0, -9.81, 0.0]


def test_sim_sensor_override_changes_the_frames_not_the_motion(tmp_path):
    base, off = tmp_path / "base.mcap", tmp_path / "off.mcap"
    assert _sim_here("pneunet-bend", "--out", str(base)) == 0
    assert _sim_here("pneunet-bend", "--sensor", "hysteresis_mix=0", "--sensor", "creep_ln=0", "--out", str(off)) == 0
    a, b = load_dataset(base), load_dataset(off)
    assert (a.sensor["hysteresis_mix"], a.sensor["creep_ln"]) == (0.5, 0.03)
    assert (b.sensor["hysteresis_mix"], b.sensor["creep_ln"]) == (0.0, 0.0)
    assert a.points.tobytes() == b.points.tobytes()  # same body, same motion
    assert not np.array_equal(a.raw_adc, b.raw_adc)  # read by a patch without play or creep


def test_sim_malformed_gravity_is_refused_by_the_parser(tmp_path, capsys):
    from tactoflow.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["sim", "pneunet-bend", "--gravity", "0,-9.81", "--out", str(tmp_path / "x.mcap")])
    assert exc.value.code == 2
    assert "give X,Y,Z in m/s^2" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_sim_bad_input_from_the_shell_exits_2_without_traceback(tmp_path):
    proc = _sim("fabric", "--seed", "-1", "--out", str(tmp_path / "x.mcap"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "0..4294967295" in proc.stderr


def test_sim_help_lists_the_scenes():
    proc = cli("sim", "--help")
    assert proc.returncode == 0
    for scene in ("fabric-train", "fabric-val", "beam-train", "beam-val", "robot-val", "pneunet-bend", "finger-twist", "robot", "wallet"):
        assert scene in proc.stdout
