"""tactoflow.learn.strain: the noise-penalised ridge, the per-mount readout, its files and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.learn.strain import StrainReadout, n_features, noise_ridge, strain_features


def test_noise_ridge_is_least_squares_over_the_noise_it_stands_for():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 8)) * np.arange(1, 9)
    y = x @ rng.normal(size=(8, 3)) + 0.5
    w = noise_ridge(x, y, 0.3, rel=0.0)
    # the same answer from many noisy copies of the inputs (what noise augmentation trains on)
    noisy = np.concatenate([x + rng.normal(size=x.shape) * 0.3 * x.std(0) for _ in range(400)])
    ref, *_ = np.linalg.lstsq(np.hstack([noisy, np.ones((len(noisy), 1))]), np.tile(y, (400, 1)), rcond=None)
    np.testing.assert_allclose(w, ref, atol=0.04)  # sampling error of the 400 copies: ~0.02
    exact = noise_ridge(x, y, 0.0, rel=0.0)
    assert np.abs(exact - ref).max() > 0.15  # without the noise term it is another fit: the term is what matches
    assert np.linalg.norm(w[:-1]) < np.linalg.norm(exact[:-1])


def _readout(noise=0.0):
    """Two mounts (0 and 90 deg) whose rates are known linear reads of 2 x 2 frames."""
    rng = np.random.default_rng(1)
    maps = {0.0: rng.normal(size=(4, 2)), 90.0: rng.normal(size=(4, 2))}
    frames = {a: [rng.normal(size=(50, 2, 2)) for _ in range(2)] for a in maps}
    rates = {a: [f.reshape(len(f), -1) @ maps[a] + [0.1, -0.2] for f in frames[a]] for a in maps}
    return StrainReadout.fit(frames, rates, noise, info={"note": "test"}), maps


def test_readout_reads_each_fitted_mount_and_interpolates_between_them(tmp_path):
    r, maps = _readout()
    x = np.random.default_rng(2).normal(size=(5, 2, 2))
    for a in (0.0, 90.0, 180.0, -90.0):  # a mount and the same mount half a turn on
        np.testing.assert_allclose(r.predict(x, a), x.reshape(5, -1) @ maps[a % 180] + [0.1, -0.2], atol=1e-4)
    mid = 0.5 * (r.predict(x, 0.0) + r.predict(x, 90.0))
    np.testing.assert_allclose(r.predict(x, 45.0), mid, atol=1e-9)
    np.testing.assert_allclose(r.predict(x, -45.0), mid, atol=1e-9)  # 135 deg: between 90 and 180 = 0
    assert r.mount_weights(30.0) == [(0, pytest.approx(2 / 3)), (1, pytest.approx(1 / 3))]
    assert r.predict(x[0], 10.0).shape == (2,)
    st, js = r.save(tmp_path / "sr")
    back = StrainReadout.load(tmp_path / "sr")
    np.testing.assert_allclose(back.predict(x, 45.0), r.predict(x, 45.0), atol=1e-6)  # float32 on disk
    assert back.info["note"] == "test" and back.info["frames_per_mount"] == {"0": 100, "90": 100}
    assert StrainReadout.load(js).sensor_hw == (2, 2) and StrainReadout.load(st).angles_deg.tolist() == [0.0, 90.0]


def test_readout_bad_input_names_the_fix(tmp_path):
    r, _ = _readout()
    with pytest.raises(TactoflowError, match="frames are 3x3 but it was fitted on 2x2"):
        r.predict(np.zeros((3, 3)), 0.0)
    with pytest.raises(TactoflowError, match="not both found; make them with `tactoflow fit-strain"):
        StrainReadout.load(tmp_path / "none")
    r.save(tmp_path / "sr")
    info = json.loads((tmp_path / "sr.json").read_text())
    (tmp_path / "sr.json").write_text(json.dumps({**info, "kind": "gat"}))
    with pytest.raises(TactoflowError, match="kind 'gat' is not 'strain_ridge'"):
        StrainReadout.load(tmp_path / "sr")
    (tmp_path / "sr.json").write_text(json.dumps({**info, "sensor_hw": [3, 3]}))
    with pytest.raises(TactoflowError, match="do not fit 2 mounts of a 3x3 sensor"):
        StrainReadout.load(tmp_path / "sr")
    with pytest.raises(TactoflowError, match="no training sequences"):
        StrainReadout.fit({}, {}, 0.05)
    with pytest.raises(TactoflowError, match="noise -1 is not valid"):
        StrainReadout.fit({0.0: [np.zeros((3, 2, 2))]}, {0.0: [np.zeros((3, 2))]}, -1)
    with pytest.raises(TactoflowError, match="frames of 3x3 taxels at 30 deg; expected 2x2"):
        StrainReadout.fit({0.0: [np.zeros((3, 2, 2))], 30.0: [np.zeros((3, 2, 2)), np.zeros((3, 3, 3))]},
                          {0.0: [np.zeros((3, 2))], 30.0: [np.zeros((3, 2))] * 2}, 0.05)


def test_abs_features_read_a_rate_that_a_linear_map_cannot():
    """features "abs": each taxel's value and magnitude. A taxel that reads a rate three times stronger
    one way than the other (a convex and a concave term) is read exactly; a linear map cannot.
    The features travel with the file; a bad name is one line."""
    rng = np.random.default_rng(3)
    rate = rng.uniform(-1, 1, size=(400, 1))
    x = np.hstack([rate + 0.5 * np.abs(rate), rng.normal(size=(400, 3))]).reshape(400, 2, 2)  # one taxel reads it
    y = np.hstack([rate, -rate])
    lin = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0)
    ab = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="abs")
    assert ab.features == "abs" and ab.weights.shape == (1, 9, 2) and lin.weights.shape == (1, 5, 2)
    np.testing.assert_allclose(ab.predict(x, 0.0), y, atol=1e-4)
    assert np.abs(lin.predict(x, 0.0) - y).max() > 0.05
    assert strain_features(x[:1], "abs").tolist() == [[*x[0].ravel(), *np.abs(x[0]).ravel(), 1.0]]
    with pytest.raises(TactoflowError, match="features 'square'; use one of linear, abs"):
        StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="square")


def _round_trips_and_refuses_other_features(readout, x, stem, other: str) -> dict:
    """Save ``readout`` (fitted on 2 x 2 frames ``x`` at one mount) to ``stem``; it loads back with its features
    and predictions, and the same file relabelled with features ``other`` is refused. Returns its JSON."""
    readout.save(stem)
    back = StrainReadout.load(stem)
    assert back.features == readout.features
    np.testing.assert_allclose(back.predict(x, 0.0), readout.predict(x, 0.0), atol=1e-5)
    js = stem.with_name(stem.name + ".json")
    info = json.loads(js.read_text())
    js.write_text(json.dumps({**info, "features": other}))
    with pytest.raises(TactoflowError, match="do not fit 1 mounts of a 2x2 sensor"):
        StrainReadout.load(stem)
    return info


def test_quad_features_read_a_squared_profile_that_abs_cannot(tmp_path):
    """features "quad": "abs" and the signed squares p |p| of the row and column means of the taxels
    and of their magnitudes. A rate the patch reads as the square of one column's mean is read exactly;
    the piecewise-linear "abs" read cannot. The features travel with the file."""
    rng = np.random.default_rng(5)
    u = rng.uniform(-1, 1, size=400)
    x = rng.normal(scale=0.3, size=(400, 2, 2))
    x[:, :, 0] = u[:, None]  # the first column reads u on both taxels
    y = np.stack([u * np.abs(u), -u * np.abs(u)], 1)
    ab = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="abs")
    qu = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="quad")
    assert qu.features == "quad" and qu.weights.shape == (1, 8 + 8 + 1, 2)
    np.testing.assert_allclose(qu.predict(x, 0.0), y, atol=1e-4)
    assert np.abs(ab.predict(x, 0.0) - y).max() > 0.05
    f = strain_features(x[:1], "quad")[0]
    cols, rows = x[0].mean(0), x[0].mean(1)
    np.testing.assert_allclose(f[8:12], np.concatenate([cols, rows]) * np.abs(np.concatenate([cols, rows])))
    acols, arows = np.abs(x[0]).mean(0), np.abs(x[0]).mean(1)
    np.testing.assert_allclose(f[12:16], np.concatenate([acols, arows]) ** 2)
    assert f[-1] == 1.0 and f[:8].tolist() == [*x[0].ravel(), *np.abs(x[0]).ravel()]
    _round_trips_and_refuses_other_features(qu, x, tmp_path / "sq", "abs")  # 17 weights per rate, not 9
    with pytest.raises(TactoflowError, match=r"frames of shape \(4,\); give \[T, H, W\] taxel frames"):
        strain_features(np.zeros(4), "quad")


def test_quad_sqrt_features_read_a_square_root_profile_that_quad_cannot(tmp_path):
    """features "quad_sqrt": "quad" and the signed square roots sign(p) |p|^(1/2) of the same 2 (H + W)
    profile means. A rate the patch reads as the square root of one column's mean (a response that grows
    faster than the rate, as a small bend's does) is read exactly; "quad" cannot. Features travel with the file."""
    rng = np.random.default_rng(6)
    u = rng.uniform(-1, 1, size=400)
    x = rng.normal(scale=0.3, size=(400, 2, 2))
    x[:, :, 0] = u[:, None]
    y = np.stack([np.sign(u) * np.sqrt(np.abs(u)), 0.5 * u], 1)
    qu = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="quad")
    qs = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="quad_sqrt")
    assert qs.features == "quad_sqrt" and qs.weights.shape == (1, 8 + 8 + 8 + 1, 2)
    assert n_features((2, 2), "quad_sqrt") == 24
    np.testing.assert_allclose(qs.predict(x, 0.0), y, atol=1e-4)
    assert np.abs(qu.predict(x, 0.0)[:, 0] - y[:, 0]).max() > 0.1
    f = strain_features(x[:1], "quad_sqrt")[0]
    np.testing.assert_array_equal(f[:16], strain_features(x[:1], "quad")[0][:16])
    p = np.concatenate([x[0].mean(0), x[0].mean(1), np.abs(x[0]).mean(0), np.abs(x[0]).mean(1)])
    np.testing.assert_allclose(f[16:24], np.sign(p) * np.sqrt(np.abs(p)))
    assert f[-1] == 1.0
    _round_trips_and_refuses_other_features(qs, x, tmp_path / "sqs", "quad")  # 25 weights per rate, not 17


def test_quad_roots_features_read_a_fourth_root_profile_that_quad_sqrt_cannot(tmp_path):
    """features "quad_roots": "quad_sqrt" and the signed fourth roots sign(p) |p|^(1/4) of the same 2 (H + W)
    profile means. A rate the patch reads as the fourth root of one column's mean (a response flatter still
    at its start) is read exactly; "quad_sqrt" cannot. The features travel with the file."""
    rng = np.random.default_rng(7)
    u = rng.uniform(-1, 1, size=400)
    x = rng.normal(scale=0.3, size=(400, 2, 2))
    x[:, :, 0] = u[:, None]
    y = np.stack([np.sign(u) * np.abs(u) ** 0.25, 0.5 * u], 1)
    qs = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="quad_sqrt")
    qr = StrainReadout.fit({0.0: [x]}, {0.0: [y]}, 0.0, features="quad_roots")
    assert qr.features == "quad_roots" and qr.weights.shape == (1, 8 + 8 + 8 + 8 + 1, 2)
    assert n_features((2, 2), "quad_roots") == 32
    np.testing.assert_allclose(qr.predict(x, 0.0), y, atol=1e-3)  # float32 weights
    assert np.abs(qs.predict(x, 0.0)[:, 0] - y[:, 0]).max() > 0.1
    f = strain_features(x[:1], "quad_roots")[0]
    np.testing.assert_array_equal(f[:24], strain_features(x[:1], "quad_sqrt")[0][:24])
    p = np.concatenate([x[0].mean(0), x[0].mean(1), np.abs(x[0]).mean(0), np.abs(x[0]).mean(1)])
    np.testing.assert_allclose(f[24:32], np.sign(p) * np.abs(p) ** 0.25)
    assert f[-1] == 1.0
    _round_trips_and_refuses_other_features(qr, x, tmp_path / "sqr", "quad_sqrt")  # 33 weights per rate, not 25


def test_abs_readout_round_trips_and_a_tampered_file_is_refused(tmp_path):
    rng = np.random.default_rng(4)
    x = rng.normal(size=(60, 2, 2))
    r = StrainReadout.fit({0.0: [x]}, {0.0: [rng.normal(size=(60, 2))]}, 0.05, features="abs")
    info = _round_trips_and_refuses_other_features(r, x, tmp_path / "sr", "linear")  # 9 weights per rate, not 5
    (tmp_path / "sr.json").write_text(json.dumps({**info, "features": "cubic"}))
    with pytest.raises(TactoflowError, match="features 'cubic' is not one of linear, abs"):
        StrainReadout.load(tmp_path / "sr")


def test_in_sample_gains_mark_a_rate_the_patch_cannot_tell_the_sign_of(tmp_path):
    """At one mount the frames carry the twist's sign, at the other only its magnitude (a mirror-symmetric
    patch: a twist and its mirror image read alike). The fit records each mount's in-sample gain; the weak
    one is named with the fix, a blend of mounts blends the gains, and a file without gains reads as none."""
    rng = np.random.default_rng(4)
    ramp = np.linspace(0.0, 1.0, 60)
    frames, rates = {}, {}
    for mount, signed in ((45.0, True), (0.0, False)):
        frames[mount], rates[mount] = [], []
        for motion in (0, 1):
            for sign in (1.0, -1.0):
                r = np.zeros((60, 2))
                r[:, motion] = sign * ramp
                f = rng.normal(scale=0.01, size=(60, 2, 2))
                f[:, 0, 0] += r[:, 0]  # the bend: signed at both mounts
                f[:, 1, 1] += r[:, 1] if signed else np.abs(r[:, 1])  # the twist: its sign only at 45 deg
                frames[mount].append(f)
                rates[mount].append(r)
    ro = StrainReadout.fit(frames, rates, 0.0)
    g0, g45 = ro.gain_at(0.0), ro.gain_at(45.0)
    assert g45["bending"] > 0.99 and g45["twist"] > 0.99 and g0["bending"] > 0.99
    assert abs(g0["twist"]) < 0.05  # a sign-free frame: the least-squares map reads no twist at all
    assert ro.gain_at(22.5)["twist"] == pytest.approx(0.5 * (g0["twist"] + g45["twist"]))
    assert ro.weak_rates(45.0) == "" and ro.weak_rates(-135.0) == ""
    note = ro.weak_rates(180.0)  # the same mount half a turn on
    assert note.startswith("at 0 deg the map reads its own training sequences' twist with an in-sample gain of only")
    assert "bending" not in note and note.endswith("turn the patch 45 deg to the body for twisting robots")
    ro.save(tmp_path / "sr")
    back = StrainReadout.load(tmp_path / "sr")
    assert back.gain_at(0.0) == pytest.approx(g0, abs=1e-4) and back.weak_rates(0.0) == note
    js = tmp_path / "sr.json"
    info = json.loads(js.read_text())
    del info["in_sample_gain"]  # a file fitted before the gains were stored
    js.write_text(json.dumps(info))
    old = StrainReadout.load(tmp_path / "sr")
    assert old.gain_at(0.0) == {} and old.weak_rates(0.0) == ""
    js.write_text(json.dumps({**info, "in_sample_gain": {"0": {"twist": "low"}}}))
    with pytest.raises(TactoflowError, match="in_sample_gain is not mount -> {bending, twist} -> gain; fit it again"):
        StrainReadout.load(tmp_path / "sr")
