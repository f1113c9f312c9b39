"""The fabric rig's sweep: a round trip that loads and relaxes both signs (the robots load
their bends from flat, a branch a one-way -max..+max sweep never shows the hysteretic patch)."""

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.sim.scenes import MAX_BEND_CURVATURE, MAX_TWIST_RATE, fabric_sequence


def _amount(seq):
    return seq.actuation.astype(np.float64)  # the fabric's actuation: jaw position in units of the max, signed


def test_round_trip_goes_flat_to_minus_max_to_plus_max_to_flat():
    seq = fabric_sequence("bend", 0.0, key_poses=8, between=2, mechanics="closed_form",
                          points=np.zeros((4, 3), np.float32))
    a = _amount(seq)
    assert seq.n_frames == (4 * 2) * 3 + 1  # 4 m + 1 key poses, m = 2, 2 frames between
    assert a[0] == pytest.approx(0.0, abs=1e-6) and a[-1] == pytest.approx(0.0, abs=1e-6)
    i_min, i_max = int(np.argmin(a)), int(np.argmax(a))
    assert a[i_min] == pytest.approx(-1.0, abs=1e-6) and a[i_max] == pytest.approx(1.0, abs=1e-6)
    assert 0 < i_min < i_max < seq.n_frames - 1
    assert np.all(np.diff(a[: i_min + 1]) < 0) and np.all(np.diff(a[i_min : i_max + 1]) > 0)
    assert np.all(np.diff(a[i_max:]) < 0)
    # the simulated curvature under the patch follows the jaws, sign included
    kuu = seq.curvature[:, 4:6, 4:6, 0, 0].mean((1, 2))
    assert kuu[i_min] < -0.5 * MAX_BEND_CURVATURE and kuu[i_max] > 0.5 * MAX_BEND_CURVATURE


def test_across_sweep_is_the_monotone_one_and_a_bad_sweep_is_refused():
    seq = fabric_sequence("twist", 0.0, key_poses=5, between=1, mechanics="closed_form",
                          points=np.zeros((4, 3), np.float32), sweep="across")
    a = _amount(seq)
    assert a[0] == pytest.approx(-1.0) and a[-1] == pytest.approx(1.0) and np.all(np.diff(a) > 0)
    kuv = seq.curvature[:, 4:6, 4:6, 0, 1].mean((1, 2))  # twist rate under the patch, sign included
    assert abs(kuv[0]) > 0.5 * MAX_TWIST_RATE and np.sign(kuv[0]) == -np.sign(kuv[-1])
    with pytest.raises(TactoflowError, match="sweep='zigzag' is not valid"):
        fabric_sequence("bend", 0.0, mechanics="closed_form", points=np.zeros((4, 3), np.float32), sweep="zigzag")
