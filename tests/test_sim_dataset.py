"""Simulated datasets: the MCAP layout of docs/datasets.md, written and read back exactly,
deterministic for a seed; procedural bodies are watertight; the wallet press is physical;
the streaming sensor state and the stage's physical mode."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import Centreline, GaussianState, RawFrame
from tactoflow.recording import read_attachment, read_messages, read_metadata, topic_types
from tactoflow.sim.catalogue import SimOptions, generate
from tactoflow.sim.dataset import EPOCH_NS, TOPICS, load_dataset, write_sequence

SMALL = dict(points=300, key_poses=4, between=2)


def _write(tmp_path, scene, name="a.mcap", **kw):
    item = next(generate(scene, SimOptions(**{**SMALL, **kw})))
    path = tmp_path / name
    write_sequence(path, item)
    return path, item


def _payload_digest(path) -> str:
    h = hashlib.sha256()
    for m in read_messages(path):
        h.update(m.topic.encode())
        h.update(m.log_time_ns.to_bytes(8, "little"))
        cls = {"tactoflow.RawFrame": RawFrame, "tactoflow.GaussianState": GaussianState, "tactoflow.Centreline": Centreline}[m.type_name]
        msg = cls.decode(m.data)
        arr = msg.adc if cls is RawFrame else (msg.points if cls is Centreline else msg.means)
        h.update(np.ascontiguousarray(arr).tobytes())
    for name in ("object.ply", "object_mesh.ply"):
        h.update(read_attachment(path, name))
    return h.hexdigest()


@pytest.mark.parametrize("scene", ["fabric", "pneunet-bend", "wallet"], ids=["fabric", "pneunet", "wallet"])
def test_dataset_round_trip_matches_the_sequence(tmp_path, scene):
    kw = dict(motion="twist", orientation_deg=60.0) if scene == "fabric" else {}
    path, item = _write(tmp_path, scene, **kw)
    seq = item.sequence
    d = load_dataset(path)
    assert topic_types(path) == TOPICS
    np.testing.assert_array_equal(d.raw_adc, seq.adc)
    np.testing.assert_array_equal(d.rest_adc, seq.rest_adc)
    np.testing.assert_array_equal(d.points, seq.points)
    np.testing.assert_array_equal(d.gaussians.means, seq.canonical_points)  # object.ply means = tracked points, in order
    np.testing.assert_array_equal(d.mesh_vertices, seq.mesh_vertices)
    np.testing.assert_array_equal(d.centreline, seq.centreline)
    np.testing.assert_array_equal(d.mesh_faces, seq.mesh_faces)
    np.testing.assert_allclose(d.patch["fiducials"], seq.patch.fiducials)
    assert d.split == item.split and d.n_frames == seq.n_frames and d.r_ref_ohm == 10_000.0
    # raw stamps: sequence time on the fixed epoch; the rest segment lies before the motion
    np.testing.assert_array_equal(d.host_time_ns, EPOCH_NS + np.rint(seq.times * 1e9).astype(np.int64))
    rest = [RawFrame.decode(m.data) for m in read_messages(path, ["calib/rest"])]
    raw = [RawFrame.decode(m.data) for m in read_messages(path, ["raw"])]
    assert rest[-1].host_time_ns < raw[0].host_time_ns
    dev = np.array([f.device_time_us for f in rest + raw])
    np.testing.assert_allclose(np.diff(dev), 1e6 / d.rate_hz, atol=1)
    assert [f.seq for f in rest + raw] == list(range(len(rest) + len(raw)))


def test_dataset_metadata_has_the_documented_fields(tmp_path):
    import json

    path, item = _write(tmp_path, "fabric", motion="bend", orientation_deg=30.0, r_ref_ohm=4700.0)
    meta = read_metadata(path)["tactoflow.dataset"]
    for key in ("object", "motion", "orientation_deg", "split", "seed", "units", "rate_hz", "n_frames", "patch_centre",
                "patch_normal", "patch_u", "patch_v", "patch_fiducials", "sensor", "r_ref_ohm", "sequence", "key_frames",
                "actuation", "bend_angle_deg", "twist_angle_deg"):
        assert key in meta, key
    assert meta["units"] == "mm" and meta["split"] == "train" and meta["object"] == "fabric"
    assert json.loads(meta["sensor"])["r_ref_ohm"] == 4700.0 and json.loads(meta["r_ref_ohm"]) == 4700.0
    assert len(json.loads(meta["patch_fiducials"])) == 4
    assert len(json.loads(meta["bend_angle_deg"])) == int(meta["n_frames"])


def test_dataset_is_deterministic_for_a_seed_and_differs_across_seeds(tmp_path):
    a, _ = _write(tmp_path, "finger-twist", "a.mcap", seed=3)
    b, _ = _write(tmp_path, "finger-twist", "b.mcap", seed=3)
    c, _ = _write(tmp_path, "finger-twist", "c.mcap", seed=4)
    assert _payload_digest(a) == _payload_digest(b)
    assert _payload_digest(a) != _payload_digest(c)


def test_load_dataset_refuses_a_recording_without_ground_truth(tmp_path):
    from tactoflow.recording import Recorder

    path = tmp_path / "plain.mcap"
    rec = Recorder(path)
    rec.add_topic("raw", RawFrame)
    rec.write("raw", RawFrame(patch_id=0, seq=0, device_time_us=0, host_time_ns=1, adc=np.zeros((10, 10), np.uint16)).encode(), 1)
    rec.close()
    with pytest.raises(TactoflowError, match="no ground truth"):
        load_dataset(path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TactoflowError, match="no .mcap files"):
        load_dataset(tmp_path / "empty")


def test_procedural_bodies_are_watertight_and_sized_in_mm():
    from tactoflow.sim.bodies import pneunet_body, twist_tube_body, wallet_slab

    pn, tube, wallet = pneunet_body(), twist_tube_body(), wallet_slab()
    for m in (pn, tube, wallet):
        assert m.is_watertight and m.volume > 0
    assert np.allclose(pn.extents, [120, 18, 34]) and len(pn.split(only_watertight=False)) == 2  # skin + chamber cavity
    box = np.prod(pn.extents)
    assert 0.4 * box < pn.volume < 0.9 * box  # hollow chambers and slits
    assert np.isclose(tube.extents[0], 110) and tube.volume < np.pi * 11.5**2 * 110  # a bore inside
    assert np.allclose(wallet.extents, [110, 12, 90])


def test_wallet_press_force_and_deflection_grow_and_stay_local():
    from tactoflow.sim.press import wallet_sequence

    s = wallet_sequence(n_points=400, key_poses=5, between=1)
    force, depth = np.array(s.meta["force_n"]), np.array(s.meta["max_deflection_mm"])
    assert force[0] == 0 and np.all(np.diff(force) > 0) and 2.0 < force[-1] < 40.0
    assert np.all(np.diff(depth) > 0) and depth[-1] <= s.meta["wallet"]["max_indent_mm"] * 1.01
    assert s.pressure[-1].max() > 10.0 and s.pressure[0].max() == 0.0
    corner = np.abs(s.canonical_points[:, 0]) > 45  # far from the fingertip
    assert np.abs(s.points[-1, corner] - s.canonical_points[corner]).max() < 1e-3
    bottom = s.canonical_points[:, 1] < 1e-3  # on the table
    assert np.abs(s.points[:, bottom] - s.canonical_points[bottom]).max() < 1e-6
    centre = s.adc[-1, 3:7, 3:7].astype(float).mean()
    assert centre > s.rest_adc[:, 3:7, 3:7].astype(float).mean() + 100  # pressing lowers R: counts rise


def test_patch_position_is_the_users_choice_and_off_surface_is_an_error():
    from tactoflow.sim.scenes import robot_sequences

    kw = dict(n_points=100, key_poses=3, between=0)
    s = next(robot_sequences("pneunet", patch_side="+z", **kw))
    np.testing.assert_allclose(s.patch.normal, [0, 0, 1], atol=1e-6)
    s = next(robot_sequences("pneunet", patch_at=40.0, **kw))
    assert np.isclose(s.patch.centre[0], -40.0, atol=1e-3)
    s = next(robot_sequences("pneunet", patch_at=(-60.0, 0.0, 3.0), **kw))
    np.testing.assert_allclose(s.patch.centre, [-60, 0, 3], atol=0.2)
    with pytest.raises(TactoflowError, match="off the surface"):
        next(robot_sequences("pneunet", patch_at=(-60.0, -8.0, 0.0), **kw))
    with pytest.raises(TactoflowError, match="off the 120 mm body"):
        next(robot_sequences("pneunet", patch_at=5.0, **kw))


def test_sensor_streaming_carries_state_and_one_call_equals_its_own_stream():
    from tactoflow.sim.sensor import SensorModel

    m = SensorModel(seed=1)
    T = 40
    z = np.zeros((T, 10, 10, 2, 2), np.float32)
    curv = z.copy()
    curv[:, :, :, 0, 0] = np.linspace(0, 0.03, T)[:, None, None]
    times = np.arange(T) / 200.0
    st = m.new_state()
    one = m.simulate(z, curv, np.zeros((T, 10, 10)), times, m.new_state())
    a = m.simulate(z[:20], curv[:20], np.zeros((20, 10, 10)), times[:20], st)
    assert st.frames == 20 and st.play is not None
    b = m.simulate(z[20:], curv[20:], np.zeros((20, 10, 10)), times[20:], st)
    assert st.frames == 40
    # chunked != one call only through the noise draw order: the means agree closely
    assert abs(np.concatenate([a, b]).astype(float).mean() - one.astype(float).mean()) < 5
    np.testing.assert_array_equal(m.simulate(z, curv, np.zeros((T, 10, 10)), times), m.simulate(z, curv, np.zeros((T, 10, 10)), times))


def test_stage_physical_mode_streams_raw_frames_and_responds_to_the_motion():
    from tactoflow.testing import run_stage

    out = run_stage("sim_patch", {"model": "physical", "scene": "fabric", "motion": "bend", "frames": 500, "realtime": False,
                                  "rate_hz": 200, "period_s": 2.0, "rest_s": 0.5, "key_poses": 3})
    frames = out["raw"] if isinstance(out, dict) else out
    adc = np.stack([f.adc for f in frames]).astype(float)
    assert adc.shape == (500, 10, 10) and [f.seq for f in frames] == list(range(500))
    rest, peak = adc[:100].mean(), adc[100:300].mean(axis=(1, 2)).max()
    assert peak > rest + 100  # the convex half-cycle presses the Velostat
    assert adc[:100].std(axis=0).mean() < 10  # at rest: noise only


def test_stage_physical_mode_refuses_a_non_10x10_patch():
    from tactoflow.testing import run_stage

    with pytest.raises(TactoflowError, match="10x10"):
        run_stage("sim_patch", {"model": "physical", "rows": 8, "frames": 5, "realtime": False})
