"""merge_gaussians: several cages on one object, merged per Gaussian by binding weight; a silent region holds."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.cage import load_cage
from tactoflow.geometry.ply import read_ply
from tactoflow.messages import GaussianState
from tactoflow.stages.merge import region_weights
from tactoflow.testing import HarnessContext, make_stage

from .helpers import REPO_ROOT

ASSETS = REPO_ROOT / "pipelines" / "multipatch"
REGIONS = [{"input": f"g{i}", "cage": str(ASSETS / f"cage{i}.json")} for i in range(4)]


class _Ctx(HarnessContext):
    stale: set[str] = set()

    def stale_inputs(self) -> set[str]:
        return set(self.stale)


def _merge(**params):
    stage = make_stage("merge_gaussians", {"object": str(ASSETS / "pneunet.ply"), "regions": REGIONS, **params})
    ctx = _Ctx("merge", {f"g{i}": f"g{i}" for i in range(4)}, {f"g{i}": GaussianState.type_name for i in range(4)})
    stage.start(ctx)
    return stage, ctx


def _cages():
    return [load_cage(ASSETS / f"cage{i}.json") for i in range(4)]


def _reference_weights(means, cages, falloff):
    """One Gaussian at a time: distance to each box, linear falloff, normalised when the sum passes 1."""
    out = np.zeros((len(cages), len(means)))
    for n, p in enumerate(means):
        for r, c in enumerate(cages):
            loc = (p - c.origin) @ c.rotation
            d = np.linalg.norm(np.maximum(c.lo - loc, 0) + np.maximum(loc - c.hi, 0))
            out[r, n] = max(0.0, 1.0 - d / falloff)
        out[:, n] /= max(1.0, out[:, n].sum())
    return out


def test_merge_weights_match_the_reference_on_random_points():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-120, -5, -20], [5, 35, 15], size=(300, 3))
    w = region_weights(pts, _cages(), 10.0)
    np.testing.assert_allclose(w, _reference_weights(pts, _cages(), 10.0), rtol=1e-5, atol=1e-6)
    assert (w.sum(axis=0) <= 1 + 1e-6).all()


def test_merge_nearest_gives_every_gaussian_a_region():
    means = read_ply(ASSETS / "pneunet.ply").means
    rest = region_weights(means, _cages(), 5.0, "rest")
    near = region_weights(means, _cages(), 5.0, "nearest")
    assert (rest.sum(axis=0) == 0).sum() > 100  # the ends of the actuator are far from every cage
    np.testing.assert_allclose(near.sum(axis=0), 1.0, atol=1e-6)


def test_merge_combines_regions_and_a_stale_region_holds_its_last_value():
    stage, ctx = _merge()
    base = stage._base
    w = stage._w
    shift = [np.array([0, 0, 1.0 + r], np.float32) for r in range(4)]  # region r moves everything by 1 + r mm in z
    for r in range(4):
        stage.process(f"g{r}", GaussianState(time_ns=r, means=base + shift[r]), ctx)
    out = ctx.outputs["gaussians"][-1]
    want = base + (w[:, :, None] * np.stack([np.broadcast_to(s, base.shape) for s in shift])).sum(axis=0)
    np.testing.assert_allclose(out.means, want, atol=1e-5)
    assert out.frame_id == "object" and out.gaussians.means is out.means

    # region 2 goes silent (marked stale by the runtime); region 0 keeps moving: region 2 holds
    ctx.stale = {"g2"}
    only2 = (w[2] > 0) & (np.delete(w, 2, axis=0).sum(axis=0) == 0)
    only0 = (w[0] > 0) & (np.delete(w, 0, axis=0).sum(axis=0) == 0)
    held = []
    for k in range(3):
        stage.process("g0", GaussianState(time_ns=10 + k, means=base + np.float32(k)), ctx)
        held.append(ctx.outputs["gaussians"][-1])
    assert all(g.frame_id == "object?stale=2" for g in held)
    np.testing.assert_array_equal(held[0].means[only2], held[2].means[only2])
    np.testing.assert_allclose(held[2].means[only2], (base + w[2][:, None] * shift[2])[only2], atol=1e-5)
    assert not np.allclose(held[0].means[only0], held[2].means[only0])
    assert ctx.counters["stale_g2"] == 3


@pytest.mark.parametrize("regions,fix", [
    ([{"input": "g0", "cage": "c.json"}], "input 'g1' has no entry in regions"),
    ([{"input": "gx", "cage": "c.json"}], "names input 'gx', which is not wired"),
    ([{"input": "g0"}], "expected {input: PORT, cage: CAGE.json}"),
], ids=["unbound-input", "unknown-input", "no-cage"])
def test_merge_bad_regions_name_the_fix(regions, fix):
    stage = make_stage("merge_gaussians", {"object": str(ASSETS / "pneunet.ply"), "regions": regions})
    ctx = _Ctx("merge", {"g0": "g0", "g1": "g1"}, {})
    with pytest.raises(TactoflowError) as e:
        stage.start(ctx)
    assert fix in str(e.value)


def test_merge_refuses_another_object():
    stage, ctx = _merge()
    with pytest.raises(TactoflowError, match="propagate the same object PLY"):
        stage.process("g0", GaussianState(time_ns=0, means=np.zeros((10, 3), np.float32)), ctx)


def test_merge_incremental_sum_equals_the_full_weighted_sum(monkeypatch):
    """The running sum (one region updated per message, recomputed every _REFRESH) stays the
    weighted sum of every region's latest displacement."""
    from tactoflow.stages.merge import MergeGaussians

    monkeypatch.setattr(MergeGaussians, "_REFRESH", 7)
    stage, ctx = _merge()
    base, w = stage._base, stage._w
    rng = np.random.default_rng(2)
    last = np.zeros((4,) + base.shape, np.float32)
    for k in range(40):  # crosses the refresh point several times
        r = int(rng.integers(4))
        last[r] = rng.normal(0, 5, base.shape).astype(np.float32)
        stage.process(f"g{r}", GaussianState(time_ns=k, means=base + last[r]), ctx)
        want = base + np.einsum("rn,rnc->nc", w.astype(np.float64), (base + last) - base)
        np.testing.assert_allclose(ctx.outputs["gaussians"][-1].means, want, atol=2e-5)
