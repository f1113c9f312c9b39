"""The renderer's pipeline stages: render_splat (image + camera from Gaussians, live orbit
controls, frame dropping), splat_sequence (a closed-form bend), and the render_demo
pipeline end to end: MCAP images usable for SSIM, and `tactoflow param set` on a running render."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.messages import CameraInfo, GaussianState, Image
from tactoflow.recording import inspect_file, read_messages
from tactoflow.testing import make_stage, run_stage
from tactoflow.geometry.ply import write_ply
from tactoflow_renderer_splat import Camera, render
from tactoflow_renderer_splat.bend import bend, bend_frame
from tactoflow_renderer_splat.png import to_rgb8
from tactoflow_renderer_splat.synthetic import torus_gaussians

from .helpers import cli, free_port, popen_cli

SMALL = {"width": 48, "height": 32, "distance": 150.0, "elevation": 30.0, "backend": "cpu"}


def state(g, t=1_000) -> GaussianState:
    return GaussianState(time_ns=t, means=g.means, gaussians=g)


@pytest.fixture(scope="module")
def torus():
    return torus_gaussians(3000, seed=1)


def test_render_splat_stage_image_matches_render_and_camera_has_same_time(torus):
    out = run_stage("render_splat", SMALL, inputs=[("gaussians", state(torus, 42))])
    (img,), (cam,) = out["image"], out["camera"]
    assert isinstance(img, Image) and isinstance(cam, CameraInfo)
    assert img.rgb.shape == (32, 48, 3) and img.rgb.dtype == np.uint8
    assert img.time_ns == cam.time_ns == 42
    expect = Camera.orbit(azimuth_deg=30.0, elevation_deg=30.0, distance=150.0, width=48, height=32)
    np.testing.assert_array_equal(img.rgb, to_rgb8(render(torus, expect, "cpu").rgb))
    np.testing.assert_allclose(cam.K, expect.K)
    np.testing.assert_allclose(cam.camera_to_world, expect.camera_to_world, atol=1e-12)
    # the messages survive their codec (what the record sink writes)
    back = Image.decode(img.encode())
    np.testing.assert_array_equal(back.rgb, img.rgb)
    np.testing.assert_allclose(CameraInfo.decode(cam.encode()).camera_to_world, cam.camera_to_world)


@pytest.mark.parametrize("name,value", [("azimuth", 120.0), ("elevation", -40.0), ("distance", 90.0),
                                        ("fov", 25.0), ("exposure", 1.5)], ids=lambda v: str(v))
def test_render_splat_live_params_change_the_next_frame(torus, name, value):
    stage = make_stage("render_splat", SMALL)
    from tactoflow.testing import HarnessContext

    ctx = HarnessContext("render", {"gaussians": "g"}, {"gaussians": GaussianState.type_name})
    stage.start(ctx)
    stage.process("gaussians", state(torus), ctx)
    assert stage.set_param(name, value) == value
    stage.process("gaussians", state(torus), ctx)
    stage.stop(ctx)
    a, b = (m.rgb.astype(int) for m in ctx.outputs["image"])
    assert np.abs(a - b).mean() > 1.0


def test_render_splat_only_declared_params_are_live():
    stage = make_stage("render_splat", SMALL)
    with pytest.raises(TactoflowError, match="not live-settable.*azimuth, elevation, distance, fov, exposure, max_fps"):
        stage.set_param("width", 100)
    with pytest.raises(TactoflowError, match="below its minimum"):
        stage.set_param("distance", 0.0)


def test_render_splat_centres_only_use_the_object_ply(tmp_path, torus):
    ply = tmp_path / "torus.ply"
    write_ply(ply, torus)
    bent = bend(torus, bend_frame(torus.means), 40.0)
    centres_only = GaussianState(time_ns=5, means=bent.means)  # as it arrives over Zenoh
    with_ply = run_stage("render_splat", {**SMALL, "object": str(ply)}, inputs=[("gaussians", centres_only)])
    full = run_stage("render_splat", SMALL, inputs=[("gaussians", state(torus.with_means(bent.means), 5))])
    np.testing.assert_array_equal(with_ply["image"][0].rgb, full["image"][0].rgb)
    with pytest.raises(TactoflowError, match="carries only centres; set render_splat.object"):
        run_stage("render_splat", SMALL, inputs=[("gaussians", centres_only)])
    wrong = GaussianState(time_ns=5, means=bent.means[:10])
    with pytest.raises(TactoflowError, match="10 centres but the object .* has 3000 Gaussians"):
        run_stage("render_splat", {**SMALL, "object": str(ply)}, inputs=[("gaussians", wrong)])
    with pytest.raises(TactoflowError, match="not found"):
        run_stage("render_splat", {**SMALL, "object": str(tmp_path / "missing.ply")})


def test_render_splat_threads_apply_to_its_render_only(torus):
    # numba's thread count is per calling thread: an offline run (eval, bench) calls every stage
    # from one thread, so the stage must not leave its `threads` behind for whoever renders next.
    numba = pytest.importorskip("numba")
    before = numba.get_num_threads()
    out = run_stage("render_splat", {**SMALL, "threads": 1}, inputs=[("gaussians", state(torus, 1))])
    assert len(out["image"]) == 1
    assert numba.get_num_threads() == before


def test_render_splat_max_fps_drops_and_counts(torus):
    msgs = [("gaussians", state(torus, i)) for i in range(6)]
    out, ctx = run_stage("render_splat", {**SMALL, "max_fps": 0.5}, inputs=msgs, return_context=True)
    assert len(out["image"]) == 1 and ctx.counters["dropped_max_fps"] == 5 and ctx.counters["rendered"] == 1
    out, ctx = run_stage("render_splat", SMALL, inputs=msgs, return_context=True)
    assert len(out["image"]) == 6 and "dropped_max_fps" not in ctx.counters


def test_render_splat_bad_settings_fail_at_start():
    with pytest.raises(TactoflowError, match="far=.* must be greater than near"):
        run_stage("render_splat", {**SMALL, "near": 50.0, "far": 10.0})
    with pytest.raises(TactoflowError, match="above its maximum 1600"):
        run_stage("render_splat", {**SMALL, "width": 4000})
    with pytest.raises(TactoflowError, match="not one of"):
        run_stage("render_splat", {**SMALL, "backend": "vulkan"})


def test_splat_sequence_bends_a_mesh_into_an_arc(assets_dir):
    out = run_stage("splat_sequence", {"object": str(assets_dir / "robots" / "pneunet_bending.stl"), "count": 3000,
                                       "frames": 3, "realtime": False, "period_s": 0.0, "bend_deg": 90.0})
    msgs = out["gaussians"]
    assert len(msgs) == 3 and all(m.gaussians is not None and m.gaussians.n == 3000 for m in msgs)
    m = msgs[0].means
    # 115 x 30 x 20 mm, bent 90 deg about y over its x length toward +z: the tip now points up
    ext = m.max(0) - m.min(0)
    assert ext[2] > 60.0 and ext[0] < 100.0
    np.testing.assert_array_equal(msgs[0].means, msgs[2].means)  # period 0 holds the bend


def test_bend_keeps_lengths_on_the_neutral_layer_and_turns_the_tangent():
    n = 101
    means = np.zeros((n, 3), np.float32)
    means[:, 0] = np.linspace(0, 100, n)
    g = torus_gaussians(n, seed=0).with_means(means)
    frame = bend_frame(means, along="x", toward="z")
    b = bend(g, frame, 90.0)
    seg = np.linalg.norm(np.diff(b.means, axis=0), axis=1)
    np.testing.assert_allclose(seg, 1.0, rtol=1e-4)  # arc length preserved
    r = 100.0 / (np.pi / 2)
    np.testing.assert_allclose(b.means[-1], [r, 0.0, r], atol=1e-3)  # quarter circle, centre (0, 0, r)
    # the rotation turns local +x (along the body) to the tangent at the tip, +z
    w, x, y, z = b.quats[-1] / np.linalg.norm(b.quats[-1])
    q0 = g.quats[-1] / np.linalg.norm(g.quats[-1])
    rot = lambda q: np.array([[1 - 2 * (q[2] ** 2 + q[3] ** 2), 2 * (q[1] * q[2] - q[0] * q[3]), 2 * (q[1] * q[3] + q[0] * q[2])],
                              [2 * (q[1] * q[2] + q[0] * q[3]), 1 - 2 * (q[1] ** 2 + q[3] ** 2), 2 * (q[2] * q[3] - q[0] * q[1])],
                              [2 * (q[1] * q[3] - q[0] * q[2]), 2 * (q[2] * q[3] + q[0] * q[1]), 1 - 2 * (q[1] ** 2 + q[2] ** 2)]])
    turn = rot(np.array([w, x, y, z])) @ rot(q0).T
    np.testing.assert_allclose(turn @ [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], atol=1e-5)
    assert bend(g, frame, 0.0) is g
    with pytest.raises(TactoflowError, match="same axis"):
        bend_frame(means, along="x", toward="x")


# ------------------------------------------------------------------ the demo pipeline, end to end


def _demo_args(tmp_path: Path, repo_root: Path, *extra: str) -> list[str]:
    return ["run", str(repo_root / "pipelines" / "render_demo.yaml"),
            "--set", f"robot.object={repo_root.parent / 'shared' / 'assets' / 'robots' / 'pneunet_bending.stl'}",
            "--set", "robot.count=4000", "--set", "render.width=160", "--set", "render.height=100",
            "--set", "panel.port=0", "--set", "view.path=demo.rrd", "--set", "rec.path=render.mcap", *extra]


def test_render_demo_pipeline_records_images_and_cameras(tmp_path, repo_root, assets_dir):
    proc = cli(*_demo_args(tmp_path, repo_root, "--set", "robot.frames=12", "--set", "robot.realtime=false",
                           "--json", "--status-interval", "0", "--listen", f"tcp/127.0.0.1:{free_port()}"),
               cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)["stages"]
    assert stats["render"]["counters"]["rendered"] + stats["render"]["dropped"] == 12
    info = inspect_file(tmp_path / "render.mcap")
    counts = {t["topic"]: t["count"] for t in info["topics"]}
    assert counts["image"] == counts["camera"] == stats["render"]["counters"]["rendered"] > 0
    images = [Image.decode(m.data) for m in read_messages(tmp_path / "render.mcap", topics=["image"])]
    cams = [CameraInfo.decode(m.data) for m in read_messages(tmp_path / "render.mcap", topics=["camera"])]
    assert images[0].rgb.shape == (100, 160, 3) and [i.time_ns for i in images] == [c.time_ns for c in cams]
    # usable for SSIM: the robot is on screen and moves between the first and the last frame
    from skimage.metrics import structural_similarity

    assert images[0].rgb.std() > 10
    assert structural_similarity(images[0].rgb, images[0].rgb, channel_axis=2) == pytest.approx(1.0)
    assert structural_similarity(images[0].rgb, images[-1].rgb, channel_axis=2) < 0.99
    assert (tmp_path / "demo.rrd").stat().st_size > 0


def _rendered(ep: str, at_least: int, timeout: float = 60.0) -> int:
    """Frames the running demo's render stage has drawn, from its node's stats queryable."""
    from tactoflow.transport import Transport

    client = Transport.client("render_demo", [ep])
    n, deadline = 0, time.monotonic() + timeout
    try:
        while n < at_least and time.monotonic() < deadline:
            for _, data in client.get("@stats/main", timeout=1.0):
                n = json.loads(data)["stages"]["render"]["processed"]
            time.sleep(0.1)
    finally:
        client.close()
    return n


def test_render_demo_param_set_over_zenoh_changes_the_camera(tmp_path, repo_root, assets_dir):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = popen_cli(*_demo_args(tmp_path, repo_root, "--set", "robot.period_s=0", "--set", "robot.rate_hz=10",
                                 "--duration", "40", "--listen", ep, "--status-interval", "0"), cwd=tmp_path)
    try:
        # --pipeline names it: with the default "*" the runtime's queryable mis-slices the key of
        # any pipeline whose name is not 4 characters long (reported to the lead with issue 7)
        pipe = ("--pipeline", "render_demo", "--connect", ep)
        got = cli("param", "get", "render.azimuth", *pipe, "--timeout", "30")
        assert got.stdout.strip() == "render.azimuth = -60.0", got.stderr
        assert _rendered(ep, at_least=3) >= 3  # frames from the YAML's view first
        setp = cli("param", "set", "render.azimuth", "123", *pipe)
        assert setp.returncode == 0 and setp.stdout.strip() == "render.azimuth = 123.0", setp.stderr
        assert cli("param", "set", "render.exposure", "0.5", *pipe).returncode == 0
        done = _rendered(ep, at_least=0)
        assert _rendered(ep, at_least=done + 3) >= done + 3  # a few frames with the new view
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    cams = [CameraInfo.decode(m.data) for m in read_messages(tmp_path / "render.mcap", topics=["camera"])]
    want = Camera.orbit(azimuth_deg=123.0, elevation_deg=25.0, distance=190.0, target=(0.0, 0.0, 15.0))
    np.testing.assert_allclose(cams[-1].camera_to_world[:3, 3], want.position, atol=1e-6)
    assert not np.allclose(cams[0].camera_to_world[:3, 3], want.position)


def test_render_splat_max_fps_follows_data_time_so_replays_render_the_same_frames(torus):
    """Frames 0.1 s apart at max_fps 5: every other one, however fast they arrive; a loop restarts."""
    times = [int(k * 0.1e9) for k in range(8)] + [int(k * 0.1e9) for k in range(4)]  # then the replay loops
    msgs = [("gaussians", state(torus, t)) for t in times]
    for _ in range(2):
        out, ctx = run_stage("render_splat", {**SMALL, "max_fps": 5.0}, inputs=msgs, return_context=True)
        assert [m.time_ns for m in out["image"]] == [0, 200_000_000, 400_000_000, 600_000_000, 0, 200_000_000]
        assert ctx.counters["dropped_max_fps"] == 6
