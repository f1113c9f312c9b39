"""The mechanics respond to their boundary conditions: clamps hold, gravity sags the right
way, more actuation bends more, and a uniform sheet under bend clamps is the pure bend."""

import numpy as np
import pytest

from tactoflow.sim.rod import KirchhoffRod, RodParams, bend_and_twist_deg
from tactoflow.sim.sheet import FabricSheet, SheetParams

COARSE = dict(nodes_per_side=13)


def test_sheet_clamped_nodes_stay_on_the_jaws():
    fs = FabricSheet(SheetParams(**COARSE), orientation_deg=30)
    x = fs.solve("bend", 0.02)
    target = fs.clamp_positions("bend", 0.02)
    np.testing.assert_allclose(x[fs.clamped], target[fs.clamped], atol=1e-9)
    assert fs.clamped.sum() > 0 and (~fs.clamped).sum() > 0


def test_sheet_gravity_sags_down_and_flips_with_gravity():
    down = FabricSheet(SheetParams(**COARSE)).solve("bend", 0.0)
    up = FabricSheet(SheetParams(**COARSE, gravity=(0, 0, 9.81))).solve("bend", 0.0)
    c = down.shape[0] // 2
    assert down[c, 2] < -0.05
    assert up[c, 2] == pytest.approx(-down[c, 2], rel=1e-6)


def test_sheet_uniform_no_gravity_matches_pure_bend():
    p = SheetParams(nodes_per_side=25, gravity=(0, 0, 0), bending_patch=0.06, membrane_patch=0.5)
    fs = FabricSheet(p)
    k = 0.03
    x = fs.solve("bend", k)
    oracle = fs.clamp_positions("bend", k)  # the pure bend continued rigidly into the jaws
    assert np.max(np.linalg.norm(x - oracle, axis=1)) < 0.5  # mm, on a 100 mm sheet (free-edge effects)


def test_sheet_more_clamp_rotation_bends_centre_more():
    fs = FabricSheet(SheetParams(**COARSE, gravity=(0, 0, 0)))
    x, depth = None, []
    for k in (0.0, 0.01, 0.02, 0.03):
        x = fs.solve("bend", k, x)
        depth.append(-fs.clamp_positions("bend", k)[0, 2])
        n = fs.n
        P = x.reshape(n, n, 3)
        c = n // 2
        depth[-1] = float(2 * P[c, c, 2] - P[c, c - 2, 2] - P[c, c + 2, 2])  # centre curvature proxy
    assert np.all(np.diff(depth) > 0)


def _frame():
    return np.stack([np.array([0, -1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])], axis=1)


def test_rod_cantilever_sags_towards_gravity():
    rod = KirchhoffRod(RodParams(length_mm=100, stiffness=(2000, 2000, 1200), mass_kg=0.02, gravity=(0, -9.81, 0)), np.zeros(3), _frame())
    st = rod.solve(np.zeros((80, 3)))
    assert st.r[-1, 1] < -1.0  # tip goes down
    np.testing.assert_allclose(st.r[0], 0.0)  # clamped base stays put
    np.testing.assert_allclose(st.R[0], _frame())


def test_rod_more_pressure_bends_monotonically():
    rod = KirchhoffRod(RodParams(length_mm=100, stiffness=(2000, 2000, 1200), mass_kg=0.02, gravity=(0, -9.81, 0)), np.zeros(3), _frame())
    angles = []
    for a in np.linspace(0, 1, 6):
        kh = np.zeros((80, 3))
        kh[:, 1] = a * 0.03
        angles.append(bend_and_twist_deg(rod.solve(kh))[0])
    assert np.all(np.diff(angles) > 0)


class _StallingSheet(FabricSheet):
    """A sheet whose Newton stalls on jumps larger than ``limit`` (as near a buckling point)."""

    limit = 0.0
    calls: list

    def solve(self, motion, amount, x_init=None, prev_amount=None, **kw):
        self.calls.append((prev_amount, amount))
        if prev_amount is not None and abs(amount - prev_amount) > self.limit:
            raise RuntimeError("fabric sheet Newton did not converge in 200 iterations")
        return super().solve(motion, amount, x_init, prev_amount=prev_amount, **kw)


def test_sheet_path_splits_a_stalled_step_into_a_continuation():
    from tactoflow.sim.scenes import MAX_TWIST_RATE

    fs = _StallingSheet(SheetParams(nodes_per_side=13), 20.0)
    fs.calls = []
    x0 = FabricSheet.solve(fs, "twist", 0.0)
    a = -0.5 * MAX_TWIST_RATE
    fs.limit = abs(a) / 3  # the whole jump and its halves stall; quarters converge
    x = fs.continue_to("twist", a, x0, 0.0)
    solved = [c for c in fs.calls if abs(c[1] - c[0]) <= fs.limit]
    assert [round(c[1] / a, 3) for c in solved] == [0.25, 0.5, 0.75, 1.0]  # four quarter steps, in order
    y, prev = x0, 0.0
    for f in (0.25, 0.5, 0.75, 1.0):  # the same continuation by hand (a direct jump may land on another branch)
        y = FabricSheet.solve(fs, "twist", f * a, y, prev_amount=prev, tol=1e-6)
        prev = f * a
    np.testing.assert_allclose(x, y, atol=1e-9)
    _, g = fs.energy_grad(x.reshape(-1))
    assert np.abs(g[fs.free]).max() < 1e-6  # an equilibrium
    np.testing.assert_allclose(x[fs.clamped], fs.clamp_positions("twist", a)[fs.clamped], atol=1e-9)


def test_sheet_path_that_never_converges_is_a_one_line_error():
    from tactoflow.errors import TactoflowError

    fs = _StallingSheet(SheetParams(nodes_per_side=9), 20.0)
    fs.calls, fs.limit = [], -1.0  # every step stalls
    with pytest.raises(TactoflowError, match=r"no equilibrium found for twist .*orientation 20 deg.*--key-poses"):
        fs.continue_to("twist", 0.01, fs.X0, 0.0)
    assert len(fs.calls) == 7  # the step and its halves down to 1/64, each tried once before giving up
