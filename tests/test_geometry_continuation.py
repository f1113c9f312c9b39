"""The continuation propagator continues a cage's constant curvature / twist along the body exactly."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.cage import make_cage
from tactoflow.geometry.continuation import ContinuationPropagator, end_rates
from tactoflow.geometry.propagators import PROPAGATORS, BoundaryRigidPropagator, IDWPropagator
from tactoflow.geometry.rotations import kabsch
from tactoflow.testing import run_stage

from .test_geometry_propagators import beam, bend, twist  # noqa: F401 (the 120 mm beam fixture and exact fields)


@pytest.mark.parametrize("field", [bend, twist], ids=["bend", "twist"])
@pytest.mark.parametrize("turn", [0.0, 90.0, 45.0, 120.0], ids=["along-cage-x", "along-cage-y", "oblique-45", "oblique-120"])
def test_continuation_reproduces_a_constant_strain_field_beyond_the_cage(beam, field, turn):
    """The cage nodes follow an exact bend / twist; every point of the 120 mm beam, up to 42 mm
    past the cage's end, lands within 0.5 mm (about 0.15 mm on average at the far ends), where
    IDW and boundary_rigid miss by 2-22 mm. ``axis: auto`` finds the body along either cage axis,
    and along a diagonal (a patch mounted at an angle to the body)."""
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])  # cage-local x = world x
    a = np.radians(turn)  # the same beam and field turned about z: the body lies at `turn` deg from cage x
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    pts, f = beam @ rot.T, lambda p: field(p @ rot) @ rot.T
    dc = f(cage.nodes) - cage.nodes
    truth = f(pts) - pts
    outside = ~cage.contains(pts)
    prop = ContinuationPropagator().bind(pts, cage)
    assert prop.axis_angle_deg == pytest.approx(turn, abs=1.0)
    assert prop.axis_index == {0.0: 0, 90.0: 1}.get(turn)
    err = np.linalg.norm(prop.propagate(dc) - truth, axis=1)
    far = np.abs(pts @ rot[:, 0]) > 50  # along the body, beyond the cage's reach
    assert err[outside].max() < 0.5, err[outside].max()
    idw = np.linalg.norm(IDWPropagator().bind(pts, cage).propagate(dc) - truth, axis=1)
    rig = np.linalg.norm(BoundaryRigidPropagator().bind(pts, cage).propagate(dc) - truth, axis=1)
    assert idw[far].mean() > 1.5 and rig[far].mean() > 1, (idw[far].mean(), rig[far].mean())
    assert err[far].mean() < 0.2 and err[far].mean() < 0.1 * min(idw[far].mean(), rig[far].mean())
    np.testing.assert_array_equal(err[~outside], idw[~outside])  # inside: the inner IDW, untouched


def test_continuation_on_an_oblique_body_uses_whole_cross_sections_only(beam):
    """A body at 45 deg leaves the square cage through its sides: the slabs at the corners hold
    only part of a cross-section, and the fit keeps those whose whole section lies in the cage
    (all of them for a body too wide to have one)."""
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    a = np.radians(45.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    prop = ContinuationPropagator().bind(beam @ rot.T, cage)
    half = np.sqrt(2) * cage.hi[0] - 8.0  # the beam is 16 mm wide: whole sections up to here
    assert prop._xs.min() >= -half - 1e-6 and prop._xs.max() <= half + 1e-6
    assert len(prop._xs) >= 10
    square = ContinuationPropagator().bind(beam, cage)  # along a cage axis every node plane counts
    assert len(square._xs) == cage.shape[0]
    # a body 52 mm wide has no whole section across the 36 mm cage at 45 deg: partial ones then
    rng = np.random.default_rng(2)
    wide = np.stack([rng.uniform(-60, 60, 12000), rng.uniform(-26, 26, 12000), rng.uniform(-16, 0, 12000)], 1) @ rot.T
    prop = ContinuationPropagator().bind(wide, cage)
    assert len(prop._xs) > 10
    f = lambda p: bend(p @ rot) @ rot.T  # noqa: E731
    err = np.linalg.norm(prop.propagate(f(cage.nodes) - cage.nodes) - (f(wide) - wide), axis=1)
    assert err[~cage.contains(wide)].mean() < 0.5


def test_continuation_axis_snaps_to_a_near_cage_axis_and_falls_back_on_a_sheet(beam):
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    a = np.radians(3.0)  # within SNAP_DEG of cage x: node planes, as an aligned body
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    assert ContinuationPropagator().bind(beam @ rot.T, cage).axis_index == 0
    rng = np.random.default_rng(1)  # a square sheet, wider than the cage along y only by its margin
    sheet = np.stack([rng.uniform(-20, 20, 4000), rng.uniform(-50, 50, 4000) * 0.45, rng.uniform(-2, 0, 4000)], 1)
    prop = ContinuationPropagator().bind(sheet, cage)
    assert prop.axis_index == 1  # not elongated enough for a principal axis: the cage axis it leaves by


@pytest.mark.parametrize("turn", [0.0, 45.0, 120.0], ids=["along-cage-x", "oblique-45", "oblique-120"])
@pytest.mark.parametrize("slabs", ["inner", "trilinear"])
def test_continuation_at_rest_and_under_rigid_motion(beam, slabs, turn):
    """A rigid motion of the cage moves the body outside it rigidly, with either slab reading:
    the inner IDW has no linear precision, so its slabs rest at their IDW-weighted node positions.
    The body's own rigid motion reads as the rest strain (body_frames fits the points' true rest)."""
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    b = np.radians(turn)
    pts = beam @ np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]]).T
    prop = ContinuationPropagator(slabs=slabs).bind(pts, cage)
    np.testing.assert_allclose(prop.propagate(np.zeros((cage.n_nodes, 3))), 0, atol=1e-9)
    a = np.deg2rad(25)
    r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    dc = cage.nodes @ r.T + [3.0, -2.0, 1.0] - cage.nodes
    truth = pts @ r.T + [3.0, -2.0, 1.0] - pts
    out = ~cage.contains(pts)
    np.testing.assert_allclose(prop.propagate(dc)[out], truth[out], atol=1e-4)
    _, _, xi = prop.body_frames(truth[None])
    _, _, xi_rest = prop.body_frames(np.zeros_like(truth)[None])  # the rest frames' own spacing along the axis
    np.testing.assert_allclose(xi, xi_rest, atol=1e-8)


def test_continuation_batches_base_and_deformation_gradient(beam):
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    dc = np.stack([bend(cage.nodes, k) - cage.nodes for k in (1 / 80, 1 / 40)])
    prop = ContinuationPropagator().bind(beam, cage, gradients=True)
    both = prop.propagate(dc, base=beam.astype(np.float32))
    assert both.shape == (2, len(beam), 3) and both.dtype == np.float32
    np.testing.assert_allclose(both[1] - beam, prop.propagate(dc[1]), atol=1e-4)
    f = prop.deformation_gradient(dc[1])
    out = np.flatnonzero(~cage.contains(beam))
    # outside, F is the section's rotation: about y by kappa * x
    j = out[np.argmax(beam[out, 0])]
    th = beam[j, 0] / 40
    expect = np.array([[np.cos(th), 0, -np.sin(th)], [0, 1, 0], [np.sin(th), 0, np.cos(th)]])
    off = np.degrees(np.arccos(np.clip((np.trace(f[j] @ expect.T) - 1) / 2, -1, 1)))
    assert off < 1.5, off  # of an 86 deg rotation at the tip
    np.testing.assert_allclose(f[j] @ f[j].T, np.eye(3), atol=1e-5)


def test_continuation_bad_input(beam):
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    with pytest.raises(TactoflowError, match="axis='z'"):
        ContinuationPropagator(axis="z")
    with pytest.raises(TactoflowError, match="span=0"):
        ContinuationPropagator(span=0)
    with pytest.raises(TactoflowError, match="min_points=2; a rigid fit needs at least 3"):
        ContinuationPropagator(min_points=2)
    with pytest.raises(TactoflowError, match="slabs='nodes'; use 'inner'"):
        ContinuationPropagator(slabs="nodes")
    # a long span is clamped to the slabs there are
    assert ContinuationPropagator(span=20).bind(beam, cage)._span == 14
    # an object that does not fill the cage along its axis: no slabs to fit
    far_away = beam[np.abs(beam[:, 0]) > 30]
    with pytest.raises(TactoflowError, match="only 0 slab"):
        ContinuationPropagator().bind(far_away, cage)
    with pytest.raises(TactoflowError, match="call bind"):
        ContinuationPropagator().propagate(np.zeros((cage.n_nodes, 3)))


def test_continuation_stage_runs_in_a_pipeline(tmp_path, beam):
    from tactoflow.geometry.cage import save_cage
    from tactoflow.geometry.gaussians import Gaussians
    from tactoflow.geometry.ply import write_ply
    from tactoflow.stages.propagators import cage_message

    assert "continuation" in PROPAGATORS
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    save_cage(tmp_path / "cage.json", cage)
    n = len(beam)
    g = Gaussians(means=beam.astype(np.float32), scales=np.full((n, 3), 0.5, np.float32),
                  quats=np.tile(np.float32([1, 0, 0, 0]), (n, 1)), opacities=np.full(n, 0.8, np.float32),
                  sh=np.zeros((n, 1, 3), np.float32))
    write_ply(tmp_path / "beam.ply", g)
    dc_local = cage.vectors_to_local(bend(cage.nodes) - cage.nodes)
    out = run_stage("continuation", {"object": str(tmp_path / "beam.ply"), "cage": str(tmp_path / "cage.json")},
                    inputs=[("cage", cage_message(cage, dc_local, 1))])
    (g,) = out["gaussians"]
    direct = beam + ContinuationPropagator().bind(beam, cage).propagate(bend(cage.nodes) - cage.nodes)
    np.testing.assert_allclose(g.means, direct, atol=1e-3)  # the stage is the propagator
    out = ~cage.contains(beam)
    np.testing.assert_allclose(g.means[out], bend(beam)[out], atol=0.5)
    # `slabs` reaches the propagator: the trilinear reading moves the body beyond the cage otherwise
    tri = run_stage("continuation", {"object": str(tmp_path / "beam.ply"), "cage": str(tmp_path / "cage.json"),
                                     "slabs": "trilinear"}, inputs=[("cage", cage_message(cage, dc_local, 1))])
    (gt,) = tri["gaussians"]
    direct_tri = beam + ContinuationPropagator(slabs="trilinear").bind(beam, cage).propagate(bend(cage.nodes) - cage.nodes)
    np.testing.assert_allclose(gt.means, direct_tri, atol=1e-3)
    assert np.abs(direct_tri - direct)[out].max() > 1e-2
    # strain: message carries each message's (bend, twist) rates past the cage; a message without them is an error
    params = {"object": str(tmp_path / "beam.ply"), "cage": str(tmp_path / "cage.json"), "strain": "message"}
    msg = cage_message(cage, dc_local, 1, strain=(1 / 30, 0.0))
    (gs,) = run_stage("continuation", params, inputs=[("cage", msg)])["gaussians"]
    expect = beam + ContinuationPropagator().bind(beam, cage).propagate(bend(cage.nodes) - cage.nodes, strain=[1 / 30, 0])
    np.testing.assert_allclose(gs.means, expect, atol=1e-3)
    assert np.abs(gs.means - g.means)[out].max() > 1.0  # not the cage's own 1/60
    # carry: body reaches the propagator: the rates then set the frames inside the cage too
    (gb,) = run_stage("continuation", {**params, "carry": "body"}, inputs=[("cage", msg)])["gaussians"]
    expect_b = beam + ContinuationPropagator(carry="body").bind(beam, cage).propagate(bend(cage.nodes) - cage.nodes,
                                                                                      strain=[1 / 30, 0])
    np.testing.assert_allclose(gb.means, expect_b, atol=1e-3)
    assert np.abs(gb.means - gs.means)[out].max() > 1.0
    # shear: none reaches the propagator: a cage sheared sideways is then continued without its shear
    dc_sh = np.stack([np.zeros(cage.n_nodes), 0.2 * cage.nodes[:, 0], np.zeros(cage.n_nodes)], 1)
    msg_sh = cage_message(cage, cage.vectors_to_local(dc_sh), 1, strain=(0.0, 0.0))
    (gn,) = run_stage("continuation", {**params, "carry": "body", "shear": "none"}, inputs=[("cage", msg_sh)])["gaussians"]
    expect_n = beam + ContinuationPropagator(carry="body", shear="none").bind(beam, cage).propagate(dc_sh, strain=[0, 0])
    np.testing.assert_allclose(gn.means, expect_n, atol=1e-3)
    keep_n = beam + ContinuationPropagator(carry="body").bind(beam, cage).propagate(dc_sh, strain=[0, 0])
    assert np.abs(expect_n - keep_n)[out].max() > 1.0
    with pytest.raises(TactoflowError, match="strain: message, but a cage message carries no strain; give the deformer"):
        run_stage("continuation", params, inputs=[("cage", cage_message(cage, dc_local, 1))])


def _full_pressure_labels(tmp_path, scene: str, *sim_args: str):
    """A simulated robot (1500 Gaussians, a short ramp) at full pressure: its patch-frame ground truth,
    the shipped cage on its patch, rest points, which lie in the cage, and cage labels fitted to the
    ground truth inside the cage through IDW (Laplacian, lam 1e-3)."""
    from pathlib import Path

    from tactoflow.evaluation import cage_for_patch, patch_frame_ground_truth
    from tactoflow.geometry.cage import load_cage
    from tactoflow.geometry.labels import solve_cage_labels
    from tactoflow.sim.dataset import load_dataset

    from .helpers import cli

    out = tmp_path / f"{scene}.mcap"
    proc = cli("sim", scene, "--out", str(out), "--points", "1500", "--key-poses", "3", "--between", "2", *sim_args)
    assert proc.returncode == 0, proc.stderr
    ds = load_dataset(out)
    gt = patch_frame_ground_truth(ds)[-1]
    root = Path(__file__).resolve().parent.parent
    cage = cage_for_patch(ds.patch, load_cage(root / "checkpoints" / "fabric_cage.json"))
    rest = ds.gaussians.means.astype(np.float64)
    inside = cage.contains(rest)
    binding = IDWPropagator(k=8).bind(rest[inside], cage).binding
    dc = solve_cage_labels(binding, (gt[None, inside] - rest[inside]).astype(np.float32), cage.edge_index,
                           regularization="laplacian", lam=1e-3).dc[0]
    return gt, cage, rest, inside, dc


def test_continuation_follows_a_robot_whose_patch_is_mounted_at_45_deg(tmp_path):
    """End to end on a simulated robot: the fibre tube with its patch turned 45 deg, cage labels
    fitted to its ground truth at full pressure. ``axis: auto`` finds the tube's axis across the
    cage and carries the twist along it; forced along a cage axis, the body beyond the cage is
    three times further off and the twist falls short."""
    from tactoflow.metrics import twist_angle

    gt, cage, rest, inside, dc = _full_pressure_labels(tmp_path, "finger-twist", "--patch-angle", "45")
    truth = twist_angle(gt, canonical=rest)
    assert abs(truth) > 100  # the tube's full twist
    res = {}
    for axis in ("auto", "x", "y"):
        prop = ContinuationPropagator(axis=axis).bind(rest, cage)
        pred = (rest + prop.propagate(dc)).astype(np.float32)
        res[axis] = (prop.axis_angle_deg, np.linalg.norm(pred - gt, axis=1)[~inside].mean(),
                     abs(twist_angle(pred, canonical=rest) - truth))
    angle, err, twist_err = res["auto"]
    assert min(abs(angle - 45), abs(angle - 135)) < 3, angle
    assert err < 1.5 and twist_err < 10, res
    for axis in ("x", "y"):
        assert res[axis][1] > 2 * err and res[axis][2] > 2 * twist_err, res


def test_continuation_reads_fitted_labels_through_the_inner_idw(tmp_path):
    """Cage labels are a least-squares fit of the body's motion through the inner IDW. On the
    simulated PneuNet at full pressure, the slabs read through the same IDW (the default) carry
    the bend beyond the cage; read by trilinear interpolation of the same labels they fall short
    (measured: 0.61 mm off beyond the cage against 1.99, bend error 5.7 deg against 19.6)."""
    from tactoflow.metrics import bending_angle

    gt, cage, rest, inside, dc = _full_pressure_labels(tmp_path, "pneunet-bend")
    truth = bending_angle(gt, canonical=rest)
    assert truth > 140  # the PneuNet's full bend
    res = {}
    for slabs in ("inner", "trilinear"):
        pred = (rest + ContinuationPropagator(slabs=slabs).bind(rest, cage).propagate(dc)).astype(np.float32)
        res[slabs] = (np.linalg.norm(pred - gt, axis=1)[~inside].mean(), abs(bending_angle(pred, canonical=rest) - truth))
        # inside the cage both are the inner IDW, untouched
        np.testing.assert_array_equal(pred[inside], (rest + IDWPropagator(k=8).bind(rest, cage).propagate(dc))[inside].astype(np.float32))
    assert res["inner"][0] < 0.8 and res["inner"][1] < 8, res
    assert res["inner"][0] < 0.5 * res["trilinear"][0] and res["inner"][1] < 0.5 * res["trilinear"][1], res


def test_continuation_carries_a_given_strain_past_the_cage_instead_of_the_cages(beam):
    """``propagate(strain=...)``: the (bend, twist) rates carried past both ends replace the ones the
    end slabs read; the slabs still move with the cage. The cage's own rates given back change
    nothing; a twice-faster twist turns the body beyond the end slabs at that rate."""
    from .test_geometry_propagators import ZN

    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    tau = np.deg2rad(1.0)
    dc = twist(cage.nodes, tau) - cage.nodes
    prop = ContinuationPropagator().bind(beam, cage)
    _, _, xi = prop.cage_frames(dc[None])
    own = np.array([[xi[0, -2:, 1].mean(), xi[0, -2:, 0].mean()]])
    assert own[0, 1] == pytest.approx(tau, rel=0.02) and abs(own[0, 0]) < 1e-3 * tau
    # the two ends read 1.3 % apart here and both get their mean: 0.06 mm at the tips
    np.testing.assert_allclose(prop.propagate(dc, strain=own), prop.propagate(dc), atol=0.1)
    got = prop.propagate(dc, strain=[0.0, 2 * tau]) + beam
    lo, hi = prop._xs[0], prop._xs[-1]
    x = beam[:, 0]
    angle = np.where(x > hi, tau * hi + 2 * tau * (x - hi), np.where(x < lo, tau * lo + 2 * tau * (x - lo), tau * x))
    y, z = beam[:, 1], beam[:, 2] - ZN
    truth = np.stack([x, np.cos(angle) * y - np.sin(angle) * z, ZN + np.sin(angle) * y + np.cos(angle) * z], 1)
    beyond = (x > hi + 5) | (x < lo - 5)
    err = np.linalg.norm(got - truth, axis=1)
    assert err[beyond].max() < 0.5, err[beyond].max()
    assert np.linalg.norm(prop.propagate(dc) + beam - truth, axis=1)[beyond].max() > 5  # the cage's own rate: elsewhere
    with pytest.raises(TactoflowError, match="strain must be 2 finite rates"):
        prop.propagate(dc, strain=[0.0, np.nan])
    with pytest.raises(TactoflowError, match="strain must be 2 finite rates"):
        prop.propagate(np.stack([dc, dc]), strain=np.zeros((3, 2)))


def test_continuation_carries_a_given_strain_along_the_whole_body(beam):
    """``carry="body"``: the given rates set every slab's frame from the middle slab outward, inside
    the cage too, and the Gaussians inside the cage follow their slabs, so the body twists at the
    given rate from the middle slab on, with no step where the cage ends. The cage's own rate given
    back changes (almost) nothing."""
    from .test_geometry_propagators import ZN

    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    tau = np.deg2rad(1.0)
    dc = twist(cage.nodes, tau) - cage.nodes
    prop = ContinuationPropagator(carry="body").bind(beam, cage)
    np.testing.assert_allclose(prop.propagate(dc, strain=[0.0, tau]), prop.propagate(dc), atol=0.15)
    got = prop.propagate(dc, strain=[0.0, 2 * tau]) + beam
    xm = prop._xs[len(prop._xs) // 2]
    x = beam[:, 0]
    angle = tau * xm + 2 * tau * (x - xm)
    y, z = beam[:, 1], beam[:, 2] - ZN
    truth = np.stack([x, np.cos(angle) * y - np.sin(angle) * z, ZN + np.sin(angle) * y + np.cos(angle) * z], 1)
    err = np.linalg.norm(got - truth, axis=1)
    inside = cage.contains(beam)
    assert err[~inside].max() < 0.5, err[~inside].max()
    assert err[inside].max() < 0.5, err[inside].max()
    ends = ContinuationPropagator(carry="ends").bind(beam, cage).propagate(dc, strain=[0.0, 2 * tau]) + beam
    assert np.linalg.norm(ends - truth, axis=1)[inside].max() > 2  # past the ends only: the cage's twist inside
    with pytest.raises(TactoflowError, match="continuation carry='middle'; use 'ends'"):
        ContinuationPropagator(carry="middle")


def _rigid_residual(before: np.ndarray, after: np.ndarray) -> float:
    """Largest distance (mm) of ``after`` from the best rigid motion of ``before`` (Kabsch)."""
    r, t = kabsch(before, after)
    return float(np.linalg.norm(before @ r.T + t - after, axis=1).max())


def test_continuation_without_shear_continues_a_sideways_sheared_cage_rigidly(beam):
    """``shear="none"``: where rates are given, the strains they set carry no lateral or normal shear
    (the slab frames' origin line stays unsheared). A cage sheared sideways along the body (each section translated
    by 0.2 mm per mm, not turned) with zero rates given: with the cage's shear the body past the cage
    follows it (1.8 mm off any rigid motion past one end); without it, it moves (nearly) rigidly with
    the end slab (``carry="ends"``) or the middle one (``"body"``, both ends as one body). An exact
    bend has no shear, so dropping it there changes nothing."""
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    dc = np.stack([np.zeros(cage.n_nodes), 0.2 * cage.nodes[:, 0], np.zeros(cage.n_nodes)], 1)
    outside = ~cage.contains(beam)
    far = outside & (beam[:, 0] > 0)  # past one end
    for carry in ("body", "ends"):
        keep = beam + ContinuationPropagator(carry=carry).bind(beam, cage).propagate(dc, strain=[0.0, 0.0])
        prop = ContinuationPropagator(carry=carry, shear="none").bind(beam, cage)
        drop = beam + prop.propagate(dc, strain=[0.0, 0.0])
        kept, dropped = _rigid_residual(beam[far], keep[far]), _rigid_residual(beam[far], drop[far])
        assert kept > 1.5 and dropped < 0.3 and dropped < 0.2 * kept, (carry, kept, dropped)
        if carry == "body":
            _, (_, _, xi) = prop._body_frames(dc[None], np.zeros((1, 2)))
            np.testing.assert_array_equal(xi[..., 4:6], 0.0)
            both = (_rigid_residual(beam[outside], keep[outside]), _rigid_residual(beam[outside], drop[outside]))
            assert both[1] < 0.25 * both[0], both  # both ends move as one body
    dc = bend(cage.nodes) - cage.nodes
    rates = np.stack(end_rates(ContinuationPropagator().bind(beam, cage).cage_frames(dc[None])[2]), 1)[0]
    keep = ContinuationPropagator(carry="body").bind(beam, cage).propagate(dc, strain=rates)
    drop = ContinuationPropagator(carry="body", shear="none").bind(beam, cage).propagate(dc, strain=rates)
    np.testing.assert_allclose(drop, keep, atol=0.15)
    with pytest.raises(TactoflowError, match="continuation shear='free'; use 'cage'"):
        ContinuationPropagator(shear="free")


def _rotation_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    r = np.zeros((len(a), 3, 3))
    r[:, 0, 0] = 1
    r[:, 1, 1], r[:, 1, 2], r[:, 2, 1], r[:, 2, 2] = c, -s, s, c
    return r


def test_continuation_deformation_gradient_follows_the_given_rates(beam):
    """With rates given, F is the rotation of the frames they build: past the ends only (``carry="ends"``),
    or inside the cage too (``carry="body"``), where the inner F is turned by the slab's correction. A
    cage twisted at 1 deg/mm given 2 deg/mm: outside, F about the axis by the given twist, within 1.5 deg;
    inside, as close to it as the inner IDW's own F is to the cage's twist."""
    cage = make_cage([0, 0, 0], [0, 0, 1], [1, 0, 0])
    tau = np.deg2rad(1.0)
    dc = twist(cage.nodes, tau) - cage.nodes
    x = beam[:, 0]

    def off(f, expect):  # deg between each F's rotation part and the expected rotation
        u, _, vt = np.linalg.svd(f.astype(np.float64))
        r = u @ vt
        return np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", r, expect) - 1) / 2, -1, 1)))

    inside = cage.contains(beam)
    ends = ContinuationPropagator(carry="ends").bind(beam, cage, gradients=True)
    lo, hi = ends._xs[0], ends._xs[-1]
    far = (x > hi + 5) | (x < lo - 5)
    angle_e = np.where(x > hi, tau * hi + 2 * tau * (x - hi), np.where(x < lo, tau * lo + 2 * tau * (x - lo), tau * x))
    fe = ends.deformation_gradient(dc, strain=[0.0, 2 * tau])
    assert off(fe, _rotation_x(angle_e))[far].max() < 1.5
    assert off(ends.deformation_gradient(dc), _rotation_x(angle_e))[far].max() > 5  # the cage's own 1 deg/mm
    body = ContinuationPropagator(carry="body").bind(beam, cage, gradients=True)
    xm = body._xs[len(body._xs) // 2]
    angle_b = tau * xm + 2 * tau * (x - xm)
    fb = body.deformation_gradient(dc, strain=[0.0, 2 * tau])
    assert off(fb, _rotation_x(angle_b))[~inside].max() < 1.5
    # inside, the inner IDW's own F is off the cage's exact twist by ~6 deg (median): carried, it stays that close to
    # the given twist, where the cage's own F (carry ends) is 24 deg off it away from the middle slab
    own = np.median(off(ends.deformation_gradient(dc), _rotation_x(tau * x))[inside])
    got = np.median(off(fb, _rotation_x(angle_b))[inside])
    assert got < own + 0.5, (got, own)
    assert np.median(off(fe, _rotation_x(angle_b))[inside & (np.abs(x - xm) > 10)]) > own + 10


def test_continuation_stage_refuses_carry_body_without_message_rates(tmp_path, beam):
    from tactoflow.stages.propagators import ContinuationStage

    with pytest.raises(ValueError, match="carry: body carries the message's rates; set strain: message"):
        ContinuationStage.Params(object="o.ply", cage="c.json", carry="body")
    assert ContinuationStage.Params(object="o.ply", cage="c.json", carry="body", strain="message").carry == "body"
    with pytest.raises(ValueError, match="shear: none drops the cage's shear where the message's rates take over; set "
                                         "strain: message"):
        ContinuationStage.Params(object="o.ply", cage="c.json", shear="none")
    assert ContinuationStage.Params(object="o.ply", cage="c.json", shear="none", strain="message").shear == "none"
