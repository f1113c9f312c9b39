"""Scene generators: shapes, dtypes, timing and labels of fabric and robot sequences,
determinism for a seed, and clear errors for bad meshes and parameters."""

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.sim import fabric_sequence, robot_sequences
from tactoflow.sim.sequence import actuation_schedule, sample_times
from tactoflow.sim.sheet import SheetParams

SMALL = dict(key_poses=4, between=2, sheet=SheetParams(nodes_per_side=13))


def _check_shapes(s, N):
    T = s.n_frames
    assert s.points.shape == (T, N, 3) and s.points.dtype == np.float32
    assert s.mesh_vertices.shape[0] == T and s.mesh_faces.shape[1] == 3
    assert s.adc.shape == (T, 10, 10) and s.adc.dtype == np.uint16 and s.adc.max() <= 4095
    assert s.strain.shape == (T, 10, 10, 2, 2) and s.curvature.shape == (T, 10, 10, 2, 2)
    assert s.taxels.shape == (T, 10, 10, 3) and s.fiducials.shape == (T, 4, 3)
    assert s.rest_adc.shape[1:] == (10, 10)
    dt = np.diff(s.times)
    assert np.allclose(dt, dt[0]) and 1 / 500 <= dt[0] <= 1 / 200
    assert s.is_key.sum() == s.key_pose.max() + 1


def test_actuation_schedule_paper_counts():
    act, key, is_key = actuation_schedule(20, 8)
    assert act.size == 20 + 19 * 8 and is_key.sum() == 20 and key[-1] == 19
    assert np.all(np.diff(act) > 0) and act[0] == 0 and act[-1] == 1


def test_fabric_sequence_shapes_and_rest_frame():
    pts = np.array([[0, 0, 0.5], [40, -40, -0.5], [10, 5, 0.0]], np.float32)
    s = fabric_sequence("bend", 30.0, pts, **SMALL)
    _check_shapes(s, 3)
    mid = np.argmin(np.abs(s.actuation))  # near-flat frame: points near rest
    assert np.abs(s.points[mid] - pts).max() < 3.0


def test_fabric_closed_form_mode_is_exact_bend():
    s = fabric_sequence("bend", 0.0, np.zeros((1, 3), np.float32), mechanics="closed_form", **SMALL)
    k = s.meta["max_amount"] * s.actuation  # [T]
    # second-order finite differences on the (coarse, 8.3 mm) grid: O((k h)^2) error
    np.testing.assert_allclose(s.curvature[:, 4, 4, 0, 0], k, rtol=1e-2, atol=1e-6)


def test_fabric_deterministic_for_seed():
    a = fabric_sequence("twist", 60.0, None, seed=5, **SMALL)
    b = fabric_sequence("twist", 60.0, None, seed=5, **SMALL)
    np.testing.assert_array_equal(a.adc, b.adc)
    np.testing.assert_array_equal(a.points, b.points)


def test_fabric_points_off_sheet_is_a_user_error():
    with pytest.raises(TactoflowError, match="off the 100 mm fabric sheet"):
        fabric_sequence("bend", 0.0, np.array([[80.0, 0, 0]], np.float32), **SMALL)


@pytest.mark.parametrize("robot", ["pneunet_bending", "soft_finger_twist"], ids=["pneunet", "finger"])
def test_robot_sequence_shapes_and_motion(robot, assets_dir):
    s = next(robot_sequences(robot, n_points=500, key_poses=5, between=3, assets_dir=assets_dir / "robots"))
    _check_shapes(s, 500)
    angle = s.bend_angle_deg if s.motion == "bend" else s.twist_angle_deg
    assert np.all(np.diff(angle) > 0) and angle[-1] > 90
    # clamped base: points at the base end do not move
    base = s.canonical_points[:, 0] > s.canonical_points[:, 0].max() - 1e-4  # on the clamped face
    assert np.abs(s.points[-1, base] - s.canonical_points[base]).max() < 1e-3


def test_robot_metres_mesh_is_a_user_error(tmp_path, assets_dir):
    import trimesh

    m = trimesh.load(assets_dir / "robots" / "soft_finger.stl")
    m.apply_scale(0.001)
    path = tmp_path / "finger_m.stl"
    m.export(path)
    with pytest.raises(TactoflowError, match="metres"):
        next(robot_sequences("custom", path, motion="bend"))


def test_robot_open_mesh_is_a_user_error(tmp_path, assets_dir):
    import trimesh

    m = trimesh.load(assets_dir / "robots" / "soft_finger.stl")
    m.update_faces(np.arange(len(m.faces)) > 3)
    path = tmp_path / "open.stl"
    m.export(path)
    with pytest.raises(TactoflowError, match="not watertight"):
        next(robot_sequences("custom", path, motion="twist"))


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: sample_times(10, 1000.0), "200..500"),
        (lambda: actuation_schedule(20, 100), "0..64"),
        (lambda: fabric_sequence("bend", 0.0, seed=-1), "0..2\\*\\*32-1"),
        (lambda: fabric_sequence("shear", 0.0), "'bend' or 'twist'"),
    ],
    ids=["rate", "between", "seed", "motion"],
)
def test_out_of_range_parameters_name_the_range(call, match):
    with pytest.raises(TactoflowError, match=match):
        call()


# --- curved rest (remount) ---------------------------------------------------------------


def _twist_maps(seq):
    """ln(R / R0) maps [10, 10] at the most negative and the most positive twist of a sequence."""
    from tactoflow.sim.sensor import adc_to_resistance, baseline_r0

    r0 = baseline_r0(seq.rest_adc)
    lnr = np.log(adc_to_resistance(seq.adc.astype(np.float64)) / r0)
    return lnr[int(np.argmin(seq.actuation))], lnr[int(np.argmax(seq.actuation))]


def test_remount_with_a_flat_rest_replays_the_recording_and_keeps_the_ground_truth():
    from tactoflow.sim.scenes import remount
    from tactoflow.sim.sensor import SensorModel

    sensor = SensorModel(seed=0)
    seq = fabric_sequence("twist", 0.0, None, mechanics="closed_form", sensor=sensor, noise_key=7, **SMALL)
    same = remount(seq, sensor, np.zeros((2, 2)), "fabric/twist/orient000/mount0", noise_key=7)
    assert np.array_equal(same.adc, seq.adc) and np.array_equal(same.rest_adc, seq.rest_adc)
    curved = remount(seq, sensor, np.diag([0.0, 1 / 11.0]), "fabric/twist/orient000/mount1", noise_key=7)
    assert curved.points is seq.points and curved.name.endswith("mount1")
    assert curved.meta["mount_curvature_per_mm"][1][1] == pytest.approx(1 / 11.0)
    assert not np.array_equal(curved.adc, seq.adc)


def test_a_curved_rest_turns_the_twist_reading_from_even_to_odd_in_its_sign():
    """Flat, a twist presses both diagonals' Velostat about equally for either sign (the even part of the
    map dominates); wrapped round an 11 mm radius, both diagonals stay convex and the map follows the
    sign (the odd part grows fifty-fold): the same motion, read differently (docs/sensor_model.md, "Rest curvature")."""
    from tactoflow.sim.scenes import remount
    from tactoflow.sim.sensor import SensorModel

    sensor = SensorModel(seed=0)
    seq = fabric_sequence("twist", 0.0, None, mechanics="closed_form", sensor=sensor, noise_key=7, **SMALL)
    ratios = []
    for s in (seq, remount(seq, sensor, np.diag([0.0, 1 / 11.0]), "curved", noise_key=7)):
        neg, pos = _twist_maps(s)
        ratios.append(np.linalg.norm(pos - neg) / np.linalg.norm(pos + neg))  # |odd| / |even|
    flat, curved = ratios
    assert flat < 0.05 and curved > 0.5 and curved > 20 * flat, ratios  # measured: 0.015 and 0.80


@pytest.mark.parametrize("kw, match", [
    (dict(mount_curvature=np.zeros(3)), "2, 2"),
    (dict(mount_curvature=np.full((2, 2), np.nan)), "finite"),
])
def test_remount_bad_curvature_is_refused(kw, match):
    from tactoflow.sim.scenes import remount
    from tactoflow.sim.sensor import SensorModel

    seq = fabric_sequence("bend", 0.0, None, mechanics="closed_form", **SMALL)
    with pytest.raises(TactoflowError, match=match):
        remount(seq, SensorModel(seed=0), name="x", **kw)


def test_mount_curvatures_are_deterministic_convex_and_in_range():
    from tactoflow.sim.scenes import mount_curvatures

    a, b = mount_curvatures("fabric/bend/orient010", 4), mount_curvatures("fabric/bend/orient010", 4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert [int(np.argmax(np.diag(k))) for k in a] == [0, 1, 0, 1]
    assert all(1 / 40 <= k.max() <= 1 / 10 and np.count_nonzero(k) == 1 for k in a)
    assert not np.array_equal(a[0], mount_curvatures("fabric/bend/orient020", 1)[0])


def test_mount_curvatures_any_axis_wrap_one_direction_in_the_radius_range():
    """axis='any': each mount is a cylinder's curvature k d d^T along a drawn direction d, so
    rank 1, convex (trace k) with k in [1/HI, 1/LO]; the directions differ between mounts."""
    from tactoflow.sim.scenes import mount_curvatures

    ks = mount_curvatures("fabric/twist/orient030", 4, (5.0, 40.0), "any")
    for k in ks:
        w, v = np.linalg.eigh(k.astype(np.float64))
        assert np.allclose(k, k.T) and abs(w[0]) < 1e-7 and 1 / 40 - 1e-6 <= w[1] <= 1 / 5 + 1e-6
    dirs = [np.degrees(np.arctan2(np.linalg.eigh(k)[1][1, 1], np.linalg.eigh(k)[1][0, 1])) % 180 for k in ks]
    assert max(dirs) - min(dirs) > 10  # not all along one axis
    assert any(abs(k[0, 1]) > 1e-4 for k in ks)  # off the patch's own axes, unlike axis='uv'
    # the default draws are those of the datasets simulated before the option existed
    a0, a1 = mount_curvatures("a", 2)
    assert np.isclose(a0[0, 0], 0.06140189) and np.isclose(a1[1, 1], 0.08505574)
    with pytest.raises(TactoflowError, match="0 < LO <= HI"):
        mount_curvatures("a", 1, (40.0, 10.0))


def test_robot_patch_made_flat_reads_the_wrap_a_body_laminated_one_does_not():
    """laminated='flat': the patch is wrapped onto the tube, so its rest reading (R0) carries the
    tube's curvature; laminated='body' (default) reads only the change from the rest shape.
    The motion and ground truth are the same either way."""
    kw = dict(n_points=300, key_poses=3, between=1, seed=0, noise_key=5)
    flat = next(robot_sequences("fibre_tube", laminated="flat", **kw))
    body = next(robot_sequences("fibre_tube", **kw))
    np.testing.assert_array_equal(flat.points, body.points)
    assert flat.meta["laminated"] == "flat" and body.meta["laminated"] == "body"
    k_rest = np.asarray(flat.meta["patch_rest_curvature_per_mm"])
    assert 0.03 < k_rest[1, 1] < 0.2 and abs(k_rest[0, 0]) < 1e-3  # wrapped round the tube's hoop
    f, b = flat.rest_adc.astype(float), body.rest_adc.astype(float)
    noise = b.std(axis=0).mean()
    assert np.abs(f.mean(axis=0) - b.mean(axis=0)).mean() > 20 * noise, (np.abs(f.mean(0) - b.mean(0)).mean(), noise)
    with pytest.raises(TactoflowError, match="laminated"):
        next(robot_sequences("fibre_tube", laminated="glued", **kw))


def test_robot_patch_turned_about_its_normal():
    """patch_angle_deg turns the patch (and so its frame and cage) about its normal: at 45 deg its
    u axis lies half-way between the body axis and the hoop, and its taxel rows follow it."""
    kw = dict(n_points=300, key_poses=3, between=1, seed=0, noise_key=5, laminated="body")
    s0 = next(robot_sequences("fibre_tube", **kw))
    s45 = next(robot_sequences("fibre_tube", patch_angle_deg=45.0, **kw))
    u0, u45 = np.asarray(s0.patch.u, float), np.asarray(s45.patch.u, float)
    assert np.degrees(np.arccos(np.clip(u0 @ u45, -1, 1))) == pytest.approx(45.0, abs=0.1)
    assert abs(np.asarray(s45.patch.v, float) @ u45) < 1e-5 and np.asarray(s45.patch.normal) @ u45 == pytest.approx(0, abs=1e-5)
    row = np.asarray(s45.patch.taxels[5, 0] - s45.patch.taxels[5, -1], float)  # along a taxel row (u)
    assert abs(row @ u45) / np.linalg.norm(row) > 0.95
    assert s45.meta["patch_angle_deg"] == 45.0
    np.testing.assert_array_equal(s0.points, s45.points)  # the same body and motion
    assert not np.array_equal(s0.adc, s45.adc)
    with pytest.raises(TactoflowError, match="-90 < DEG <= 90"):
        next(robot_sequences("fibre_tube", patch_angle_deg=120.0, **kw))


def test_beam_rig_plans_every_body_both_ways_at_every_patch_angle_and_runs_each_way():
    from tactoflow.sim.bodies import BEAMS
    from tactoflow.sim.catalogue import BEAM_ANGLES_DEG, SimOptions, _beam_plan, count, generate

    o = SimOptions(points=64, key_poses=4, between=1)
    assert count("beam-train", o) == len(BEAMS) * 2 * 2 * len(BEAM_ANGLES_DEG) == 120
    assert count("beam-train", SimOptions(motion="twist")) == 60
    plan = _beam_plan("beam-train", o)
    assert len(set(plan)) == len(plan) and {p[0] for p in plan} == set(BEAMS)
    # the first body's first bend at angle 0 both ways, and a twist both ways (generate's order = the plan's)
    want = {("bend", 1.0, 0.0), ("bend", -1.0, 0.0), ("twist", 1.0, 30.0), ("twist", -1.0, 30.0)}
    items = {}
    for item, (body, motion, direction, tag, angle) in zip(generate("beam-train", o), plan):
        if body != "box20x12":
            break
        if (motion, direction, angle) in want:
            items[(motion, direction)] = item
    assert len(items) == 4
    for (motion, direction), item in items.items():
        s = item.sequence
        tag = "p" if direction > 0 else "n"
        assert s.name == f"beam/box20x12/{motion}{tag}/angle{'+00' if motion == 'bend' else '+30'}"
        assert item.split == "train" and item.scene == "beam-train" and s.motion == motion and s.meta["split"].startswith("train")
        assert np.all(s.actuation * direction >= 0) and abs(s.actuation).max() == 1.0  # loads and unloads
        assert s.n_frames == 2 * (4 - 1) * 2 + 1
    tw_p, tw_n = items[("twist", 1.0)].sequence.twist_angle_deg, items[("twist", -1.0)].sequence.twist_angle_deg
    assert tw_p.max() > 50 and np.allclose(tw_n, -tw_p, atol=1e-3)  # the other hand
    bp, bn = items[("bend", 1.0)].sequence, items[("bend", -1.0)].sequence
    peak = int(np.argmax(abs(bp.actuation)))
    for s in (bp, bn):  # the rest frames (R0) are taken at zero actuation, whichever way the beam then runs
        assert abs(s.adc[0].astype(float).mean() - s.rest_adc.astype(float).mean()) < 15
    # towards the patch face the patch is on the inside of the bend, away from it on the outside: they read apart
    assert bp.adc[peak].astype(float).mean() < bp.rest_adc.mean() - 50 and bn.adc[peak].astype(float).mean() > bn.rest_adc.mean() + 50
    with pytest.raises(TactoflowError, match="direction=0.5; use 1 or -1"):
        next(robot_sequences("pneunet", direction=0.5))


def test_beam_validation_split_holds_out_its_bodies_and_patch_angles():
    from tactoflow.sim.bodies import BEAMS, BEAMS_VAL
    from tactoflow.sim.catalogue import BEAM_ANGLES_DEG, BEAM_VAL_ANGLES_DEG, SimOptions, _beam_plan, count, generate

    o = SimOptions(points=64, key_poses=3, between=1)
    assert count("beam-val", o) == len(BEAMS_VAL) * 2 * 2 * len(BEAM_VAL_ANGLES_DEG) == 24
    plan = _beam_plan("beam-val", o)
    assert {p[0] for p in plan} == set(BEAMS_VAL) and not set(BEAMS_VAL) & set(BEAMS)  # no training body
    assert {p[4] for p in plan} == set(BEAM_VAL_ANGLES_DEG) and not set(BEAM_VAL_ANGLES_DEG) & set(BEAM_ANGLES_DEG)
    first = next(generate("beam-val", o))
    assert first.split == "val" and first.scene == "beam-val" and first.sequence.meta["split"] == "val (beam rig)"
    assert first.sequence.name == f"beam/{plan[0][0]}/{plan[0][1]}p/angle+15"
    # a held-out body of another size: its rest mesh is not a training beam's
    train_first = next(generate("beam-train", o))
    assert np.ptp(first.rest_vertices, axis=0).tolist() != np.ptp(train_first.rest_vertices, axis=0).tolist()


def test_validation_robots_are_the_test_robots_kinds_in_other_sizes_at_both_mounts():
    """robot-val: a chambered bender and a fibre tube that are not the test robots (other extents), each
    under a pressure ramp at patch angles 0 and 45 deg, split 'robot-val' (eval takes it, training does not)."""
    from tactoflow.sim.bodies import BODIES
    from tactoflow.sim.catalogue import ROBOT_VAL_ANGLES_DEG, SimOptions, count, generate
    from tactoflow.sim.scenes import ROBOTS, ROBOTS_VAL

    o = SimOptions(points=64, key_poses=3, between=1)
    assert count("robot-val", o) == len(ROBOTS_VAL) * len(ROBOT_VAL_ANGLES_DEG) == 4
    assert count("robot-val", SimOptions(motion="twist")) == 2
    assert count("robot-val", SimOptions(angles_deg=(30.0,))) == 2
    items = list(generate("robot-val", o))
    assert [i.sequence.name for i in items] == ["robot/pneunet_val/bend/angle+00", "robot/pneunet_val/bend/angle+45",
                                                 "robot/fibre_tube_val/twist/angle+00", "robot/fibre_tube_val/twist/angle+45"]
    for item in items:
        s = item.sequence
        assert item.split == "robot-val" == s.meta["split"] and item.scene == "robot-val"
        test_kind = {"bend": "pneunet", "twist": "fibre_tube"}[s.motion]
        assert ROBOTS_VAL[s.name.split("/")[1]].procedural == ROBOTS[test_kind].procedural  # the same kind ...
        test_rest = np.asarray(BODIES[test_kind]().vertices)
        assert not np.allclose(np.ptp(item.rest_vertices, axis=0), np.ptp(test_rest, axis=0), atol=1.0)  # ... other size
    bend0, bend45, twist0, _ = (i.sequence for i in items)
    assert np.ptp(bend0.bend_angle_deg) > 90 and np.ptp(twist0.twist_angle_deg) > 90  # they move as far as the test robots
    assert np.array_equal(bend0.bend_angle_deg, bend45.bend_angle_deg)  # one body, one ramp ...
    assert not np.array_equal(bend0.adc, bend45.adc)  # ... read by a patch turned 45 deg
