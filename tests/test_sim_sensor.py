"""Sensor model: monotone and saturating, quantised to 12 bits, ghosting through the
passive matrix (fast solve == reference twin), deterministic per seed, invertible divider."""

import numpy as np
import pytest

from tactoflow.sim.sensor import (
    ADC_MAX,
    SensorModel,
    SensorParams,
    adc_to_resistance,
    matrix_readout_v,
    matrix_readout_v_reference,
    quantise,
    resistance_to_adc,
    velostat_resistance_ohm,
)


def _fields(T, curv=0.0, press=0.0):
    c = np.zeros((T, 10, 10, 2, 2), np.float32)
    c[..., 0, 0] = curv
    return np.zeros_like(c), c, np.full((T, 10, 10), press, np.float32)


def test_velostat_resistance_is_monotone_and_saturates():
    p = SensorParams()
    P = np.logspace(-1, 4, 200)
    R = velostat_resistance_ohm(p, P)
    assert np.all(np.diff(R) < 0)
    assert R[-1] < 1.1 * p.r_floor_ohm and R[0] > 0.9 * (p.r_floor_ohm + p.r_span_ohm)


@pytest.mark.parametrize("idle", ["floating", "grounded"], ids=["floating", "grounded"])
def test_matrix_readout_matches_reference(idle):
    p = SensorParams(idle_lines=idle)
    rng = np.random.default_rng(1)
    R = np.exp(rng.uniform(np.log(200), np.log(6e4), (2, 10, 10)))
    np.testing.assert_allclose(matrix_readout_v(p, R), matrix_readout_v_reference(p, R), rtol=1e-10, atol=1e-12)


def test_pressing_one_taxel_ghosts_its_row_and_column():
    p = SensorParams()
    R = np.full((1, 10, 10), 20_000.0)
    base = matrix_readout_v(p, R)
    R[0, 4, 4] = 300.0
    v = matrix_readout_v(p, R)
    assert v[0, 4, 4] > base[0, 4, 4]
    ghost_row = v[0, 4, 0] - base[0, 4, 0]
    far = v[0, 0, 0] - base[0, 0, 0]
    assert ghost_row > 0 and ghost_row > abs(far)


def test_quantise_is_12_bit_uint16_and_clips():
    p = SensorParams()
    adc = quantise(p, np.array([-1.0, 0.0, 1.65, 3.3, 5.0]))
    assert adc.dtype == np.uint16
    assert adc.tolist() == [0, 0, 2048, ADC_MAX, ADC_MAX]


def test_divider_inverse_round_trips():
    R = np.array([300.0, 2_000.0, 4_700.0, 20_000.0])
    back = adc_to_resistance(resistance_to_adc(R))
    np.testing.assert_allclose(back, R, rtol=0.01)


def test_more_convex_curvature_gives_higher_adc_and_saturates():
    m = SensorModel(SensorParams(adc_noise_lsb=0, contact_noise_ln=0, drift_ln_per_min=0, drift_ou_ln=0), seed=3)
    times = np.arange(60) / 200.0
    curv = np.linspace(0, 2.0, 60)[:, None, None]  # up to 2 /mm (sharp crease)
    s, c, pr = _fields(60)
    c[..., 0, 0] = curv
    adc = m.simulate(s, c, pr, times).astype(int)
    assert np.all(np.diff(adc[:, 4, 4]) >= 0) and adc[-1, 4, 4] > adc[0, 4, 4] + 300
    assert adc[-1, 4, 4] - adc[-5, 4, 4] < adc[5, 4, 4] - adc[0, 4, 4]  # saturating


def test_sensor_is_deterministic_per_seed_and_differs_across_seeds():
    times = np.arange(20) / 200.0
    f = _fields(20, curv=0.01)
    a = SensorModel(seed=7).simulate(*f, times)
    b = SensorModel(seed=7).simulate(*f, times)
    c = SensorModel(seed=8).simulate(*f, times)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    assert a.shape == (20, 10, 10) and a.dtype == np.uint16


def test_hysteresis_loading_differs_from_unloading():
    p = SensorParams(adc_noise_lsb=0, contact_noise_ln=0, drift_ln_per_min=0, drift_ou_ln=0, creep_ln=0)
    m = SensorModel(p, seed=0)
    ramp = np.concatenate([np.linspace(0, 20, 50), np.linspace(20, 0, 50)])
    s, c, pr = _fields(100)
    pr[:] = ramp[:, None, None]
    adc = m.simulate(s, c, pr, np.arange(100) / 200.0).astype(int)
    up, down = adc[25, 4, 4], adc[74, 4, 4]  # same pressure, loading vs unloading
    assert down > up


def test_bad_shape_is_a_user_error():
    from tactoflow.errors import TactoflowError

    with pytest.raises(TactoflowError, match="expected"):
        SensorModel().simulate(np.zeros((3, 10, 10, 2, 2)), np.zeros((3, 10, 10, 2, 2)), np.zeros((3, 9, 10)), np.arange(3) / 200)


# --- directional (shear-lag) transduction --------------------------------------------------


def _pe(p, k, profiles):
    """Effective pressure map [10, 10] for one uniform curvature tensor k [2, 2]."""
    from tactoflow.sim.sensor import effective_pressure_kpa

    K = np.broadcast_to(np.asarray(k, np.float64), (1, 10, 10, 2, 2))
    return effective_pressure_kpa(p, None, K, np.zeros((1, 10, 10)), p.preload_kpa, profiles)[0]


def test_shear_lag_profile_is_zero_at_the_free_edges_and_follows_the_chord():
    from tactoflow.sim.sensor import shear_lag_profiles

    uv = np.array([[-15.0, 0.0], [15.0, 0.0], [0.0, 0.0], [0.0, 15.0], [10.0, 10.0], [10.0, -10.0]])
    d, s = shear_lag_profiles(6.0, 8, uv, 15.0)
    assert d.shape == (8, 2) and s.shape == (8, 6)
    assert np.allclose(d[0], [1, 0]) and np.allclose(d[4], [0, 1], atol=1e-12)
    assert s[0, 0] == pytest.approx(0.0, abs=1e-12) and s[0, 1] == pytest.approx(0.0, abs=1e-12)  # u edges, along u
    assert s[0, 2] == pytest.approx(1 - 1 / np.cosh(15 / 6))  # centre of a 30 mm chord
    assert s[0, 3] == pytest.approx(s[0, 2])  # along u, a point on the v edge sees the full u chord
    assert s[4, 3] == pytest.approx(0.0, abs=1e-12)
    # (10, 10): the 45 deg chord is the long diagonal, the 135 deg one a short corner cut
    assert s[2, 4] > s[6, 4] + 0.2
    assert s[2, 5] == pytest.approx(s[6, 4]) and s[6, 5] == pytest.approx(s[2, 4])  # mirror v -> -v
    # a vanishing shear-lag length carries the full tension everywhere inside
    _, s_short = shear_lag_profiles(1e-3, 8, uv[2:3], 15.0)
    assert np.allclose(s_short, 1.0)


def test_directional_sensor_tells_the_bend_axis_and_the_twist_sign():
    m = SensorModel(SensorParams(), seed=0)
    p, prof = m.p, m.profiles
    assert prof is not None  # the default patch is directional
    bu, bv = _pe(p, [[0.02, 0], [0, 0]], prof), _pe(p, [[0, 0], [0, 0.02]], prof)
    assert np.allclose(bv, bu.T)  # the same bend about the other axis: the transposed map
    assert np.abs(bu - bv).max() > 1.0  # ... which a uniform reading could not tell apart
    tp, tm = _pe(p, [[0, 0.01], [0.01, 0]], prof), _pe(p, [[0, -0.01], [-0.01, 0]], prof)
    assert np.allclose(tm, tp[::-1])  # twist of the other sign: mirrored about the u axis
    assert np.abs(tp - tm).max() > 0.5  # so the sign of a twist shows
    # concave curvature relieves the Velostat (below its lamination preload), convex presses it
    assert _pe(p, [[-0.02, 0], [0, 0]], prof).max() < p.preload_kpa < _pe(p, [[0.02, 0], [0, 0]], prof).min()


def test_isotropic_sensor_reads_the_curvature_invariants():
    p = SensorParams(shear_lag_mm=0.0)
    m = SensorModel(p, seed=0)
    assert m.profiles is None
    bu, bv = _pe(p, [[0.02, 0], [0, 0]], None), _pe(p, [[0, 0], [0, 0.02]], None)
    assert np.allclose(bu, bv) and np.ptp(bu) == 0.0
    assert bu[0, 0] == pytest.approx(p.preload_kpa + p.convex_kpa_mm * 0.01 + p.bend_kpa_mm * 0.02)


@pytest.mark.parametrize("kw", [dict(shear_lag_mm=-1.0), dict(directions=1), dict(strain_transfer=1.5)])
def test_bad_directional_parameters_are_refused(kw):
    from tactoflow.errors import TactoflowError

    with pytest.raises(TactoflowError, match="out of range"):
        SensorParams(**kw)


def test_strain_transfer_scales_the_membrane_strain_term():
    from tactoflow.sim.sensor import strain_log_factor

    e = np.zeros((1, 10, 10, 2, 2))
    e[..., 0, 0] = 0.03
    full = strain_log_factor(SensorParams(strain_transfer=1.0), e)
    tenth = strain_log_factor(SensorParams(strain_transfer=0.1), e)
    assert np.allclose(tenth, 0.1 * full) and full.min() > 0
