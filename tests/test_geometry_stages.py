"""Propagator stages: one YAML word swaps the method, the local-frame convention, dims checks,
covariance update against a closed-form rotation, and a real pipeline run over Zenoh."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.cage import make_cage, save_cage
from tactoflow.geometry.gaussians import Gaussians
from tactoflow.geometry.ply import write_ply
from tactoflow.geometry.propagators import (
    BoundaryRigidPropagator,
    IDWPropagator,
    TrilinearPropagator,
    idw_weight_gradients,
    idw_weight_gradients_reference,
    update_covariances,
    update_covariances_reference,
)
from tactoflow.geometry.rotations import quat_to_rotmat
from tactoflow.messages import CageDisplacement, GaussianState
from tactoflow.recording import Recorder, read_messages
from tactoflow.stages.propagators import cage_message
from tactoflow.testing import run_stage

from .helpers import cli, free_port, write


def rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A tilted 7x6x5 cage on a box of Gaussians (some outside the cage), both on disk."""
    d = tmp_path_factory.mktemp("scene")
    rng = np.random.default_rng(3)
    cage = make_cage([10, -5, 2], [0, 1, 1], [1, 0, 0], footprint_mm=(20, 16), depth_mm=8, resolution=(7, 6, 5))
    local = rng.uniform([-20, -12, -9], [20, 12, 1], size=(3000, 3))
    q = rng.normal(size=(3000, 4))
    g = Gaussians(means=cage.to_world(local).astype(np.float32), scales=rng.uniform(0.1, 1, (3000, 3)).astype(np.float32),
                  quats=(q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32),
                  opacities=np.full(3000, 0.8, np.float32), sh=np.zeros((3000, 1, 3), np.float32))
    write_ply(d / "obj.ply", g)
    save_cage(d / "cage.json", cage)
    return dict(dir=d, cage=cage, g=g, obj=str(d / "obj.ply"), cage_path=str(d / "cage.json"))


def local_field(cage, rot):
    """Displacement, in the cage's local frame, of a rigid rotation about the patch centre."""
    nodes = cage.nodes_local
    return nodes @ rot.T - nodes


@pytest.mark.parametrize("plugin,cls", [("idw", IDWPropagator), ("trilinear", TrilinearPropagator),
                                        ("boundary_rigid", BoundaryRigidPropagator)], ids=["idw", "trilinear", "boundary_rigid"])
def test_geometry_stages_swap_by_name_and_rotate_local_to_world(scene, plugin, cls):
    cage, g = scene["cage"], scene["g"]
    rng = np.random.default_rng(0)
    d_local = rng.normal(scale=0.5, size=(cage.n_nodes, 3))
    msgs = [("cage", cage_message(cage, d_local * s, 1000 + i)) for i, s in enumerate((1.0, -0.5))]
    params = {"object": scene["obj"], "cage": scene["cage_path"]}
    out = run_stage(plugin, params, inputs=msgs)["gaussians"]
    assert [m.time_ns for m in out] == [1000, 1001] and all(isinstance(m, GaussianState) for m in out)
    # the same propagation by hand: local -> world with the cage pose, then the library propagator
    truth = g.means + cls().bind(g.means, cage).propagate(d_local @ cage.rotation.T)
    np.testing.assert_allclose(out[0].means, truth, atol=2e-4)
    assert out[0].gaussians.n == g.n and out[0].gaussians.means is out[0].means
    np.testing.assert_allclose(out[0].gaussians.quats, g.quats, atol=1e-6)  # paper: covariances fixed by default
    np.testing.assert_allclose(out[0].gaussians.scales, g.scales, rtol=1e-6)
    assert not np.allclose(out[1].means, out[0].means)  # fresh arrays per frame, not one reused buffer


def test_geometry_stage_batches_frames_and_flushes_on_stop(scene):
    cage = scene["cage"]
    msgs = [("cage", cage_message(cage, np.tile([0.0, 0.0, i], (cage.n_nodes, 1)), i)) for i in range(5)]
    params = {"object": scene["obj"], "cage": scene["cage_path"], "batch_frames": 2}
    out = run_stage("idw", params, inputs=msgs)["gaussians"]
    assert [m.time_ns for m in out] == [0, 1, 2, 3, 4]
    shift = np.array([[0, 0, 4.0]]) @ cage.rotation.T  # +4 mm along the local normal
    np.testing.assert_allclose(out[4].means - scene["g"].means, np.repeat(shift, scene["g"].n, 0), atol=1e-4)


def test_geometry_stage_refuses_mismatched_dims_and_nodes(scene):
    cage = scene["cage"]
    params = {"object": scene["obj"], "cage": scene["cage_path"]}
    other = make_cage([0, 0, 0], [0, 0, 1], resolution=(7, 6, 6))
    with pytest.raises(TactoflowError, match=r"dims \(7, 6, 6\) do not match the cage config .* dims \(7, 6, 5\)"):
        run_stage("trilinear", params, inputs=[("cage", cage_message(other, np.zeros((other.n_nodes, 3)), 0))])
    wider = make_cage([0, 0, 0], [0, 0, 1], footprint_mm=(30, 16), depth_mm=8, resolution=(7, 6, 5))
    with pytest.raises(TactoflowError, match="rest nodes differ"):
        run_stage("idw", params, inputs=[("cage", cage_message(wider, np.zeros((wider.n_nodes, 3)), 0))])


def test_geometry_stage_counts_nonfinite_messages_and_checks_k(scene):
    cage = scene["cage"]
    bad = np.zeros((cage.n_nodes, 3))
    bad[3, 1] = np.nan
    out, ctx = run_stage("idw", {"object": scene["obj"], "cage": scene["cage_path"]},
                         inputs=[("cage", cage_message(cage, bad, 0))], return_context=True)
    assert "gaussians" not in out and ctx.counters["dropped_nonfinite"] == 1
    with pytest.raises(TactoflowError, match="larger than the cage's 210 nodes"):
        run_stage("idw", {"object": scene["obj"], "cage": scene["cage_path"], "k": 500})


@pytest.mark.parametrize("plugin", ["trilinear", "boundary_rigid"])
def test_geometry_stage_covariance_update_matches_closed_form_rotation(scene, plugin):
    """A rigid rotation Q of the whole cage: every Gaussian's new rotation is Q R, scales unchanged."""
    cage, g = scene["cage"], scene["g"]
    q_local = rotation([0.2, -0.4, 1.0], 0.35)
    out = run_stage(plugin, {"object": scene["obj"], "cage": scene["cage_path"], "update_covariance": True},
                    inputs=[("cage", cage_message(cage, local_field(cage, q_local), 0))])["gaussians"][0].gaussians
    q_world = cage.rotation @ q_local @ cage.rotation.T
    sel = cage.contains(g.means) if plugin == "trilinear" else np.ones(g.n, bool)  # trilinear is rigid only inside
    np.testing.assert_allclose(quat_to_rotmat(out.quats[sel]), q_world @ quat_to_rotmat(g.quats[sel]), atol=2e-5)
    np.testing.assert_allclose(out.scales[sel], g.scales[sel], rtol=2e-5)
    centre = cage.origin
    np.testing.assert_allclose(out.means[sel], (g.means[sel] - centre) @ q_world.T + centre, atol=2e-3)


def test_geometry_idw_covariance_is_identity_for_translation_and_gradients_match_reference(scene):
    cage, g = scene["cage"], scene["g"]
    prop = IDWPropagator(k=8).bind(g.means, cage, gradients=True)
    f = prop.deformation_gradient(np.tile([1.0, -2.0, 0.5], (cage.n_nodes, 1)))
    np.testing.assert_allclose(f, np.broadcast_to(np.eye(3), f.shape), atol=1e-4)  # sum_a grad w_a = 0
    fast = idw_weight_gradients(g.means[:300], cage.nodes, IDWPropagator().bind(g.means[:300], cage).binding, 1e-6)
    ref = idw_weight_gradients_reference(g.means[:300], cage.nodes, IDWPropagator().bind(g.means[:300], cage).binding, 1e-6)
    np.testing.assert_allclose(fast, ref, rtol=1e-3, atol=1e-5)


def test_geometry_update_covariances_matches_reference_on_random_gradients():
    rng = np.random.default_rng(7)
    n = 2000
    f = np.eye(3) + rng.normal(scale=0.25, size=(n, 3, 3))
    f[np.linalg.det(f) <= 0.05] = np.eye(3)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = rng.uniform(0.05, 3, (n, 3))
    q1, s1, bad = update_covariances(f.astype(np.float32), q.astype(np.float32), s.astype(np.float32))
    q2, s2 = update_covariances_reference(f, q, s)
    assert bad == 0
    np.testing.assert_allclose(np.abs((q1 * q2).sum(axis=1)), 1.0, atol=1e-5)  # same rotation up to sign
    np.testing.assert_allclose(s1, s2, rtol=1e-5, atol=1e-6)
    f[0] = np.diag([1.0, 1.0, -1.0])  # a reflection cannot rotate a Gaussian: left unchanged, counted
    q3, s3, bad = update_covariances(f[:5].astype(np.float32), q[:5].astype(np.float32), s[:5].astype(np.float32))
    assert bad == 1 and np.allclose(q3[0], q[0], atol=1e-6) and np.allclose(s3[0], s[0], atol=1e-6)


def _pipeline_yaml(port: int, plugin: str, replay: str, rec: str, scene) -> str:
    return textwrap.dedent(f"""\
        name: geo{port}
        zenoh: {{listen: tcp/127.0.0.1:{port}}}
        stages:
          - id: cage_in
            plugin: mcap_replay
            params: {{path: {replay}, rate: 0}}
            outputs: {{cage: cage}}
          - id: propagate
            plugin: {plugin}
            params: {{object: {scene['obj']}, cage: {scene['cage_path']}}}
            inputs: {{cage: {{topic: cage, queue: 64, policy: block}}}}
            outputs: {{gaussians: gaussians}}
          - id: rec
            plugin: record
            params: {{path: {rec}}}
            inputs: {{gaussians: {{topic: gaussians, queue: 64, policy: block}}}}
        """)


def test_geometry_stages_run_in_a_real_pipeline_and_swap_by_one_word(scene, tmp_path):
    cage, g = scene["cage"], scene["g"]
    replay = tmp_path / "cage.mcap"
    rec = Recorder(replay)
    rec.add_topic("cage", CageDisplacement)
    for i in range(6):
        m = cage_message(cage, local_field(cage, rotation([0, 1, 0], 0.05 * i)), 1_000_000 * (i + 1))
        rec.write("cage", m.encode(), m.time_ns, m.time_ns)
    rec.close()
    results = {}
    for plugin in ("idw", "trilinear"):
        out = tmp_path / f"{plugin}.mcap"
        port = free_port()
        pipe = write(tmp_path / f"{plugin}.yaml", _pipeline_yaml(port, plugin, replay, out, scene))
        proc = cli("run", str(pipe), "--json", "--status-interval", "0", "--listen", f"tcp/127.0.0.1:{port}",
                   "--duration", "30", cwd=tmp_path, timeout=90)
        assert proc.returncode == 0, proc.stderr
        stats = json.loads(proc.stdout)
        assert stats["stages"]["rec"]["counters"]["recorded"] == 6, stats
        results[plugin] = [GaussianState.decode(m.data).means for m in read_messages(out, topics=["gaussians"])]
    assert len(results["idw"]) == len(results["trilinear"]) == 6
    inside = cage.contains(g.means)
    q_world = cage.rotation @ rotation([0, 1, 0], 0.25) @ cage.rotation.T
    truth = (g.means - cage.origin) @ q_world.T + cage.origin
    np.testing.assert_allclose(results["trilinear"][5][inside], truth[inside], atol=2e-3)  # exact inside the cage
    assert np.abs(results["idw"][5] - results["trilinear"][5]).max() > 1e-3  # the swap really changed the method
