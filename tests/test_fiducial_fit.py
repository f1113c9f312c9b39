"""Fiducial alignment: Umeyama fit recovers the pose, reports mm residuals, refuses degenerate markers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.fiducials import fit_fiducials
from tactoflow.geometry.rotations import quat_to_rotmat

from .helpers import cli

SQUARE = np.array([[-12.0, -12.0], [12.0, -12.0], [12.0, 12.0], [-12.0, 12.0]])  # [4, 2] mm, the patch's markers


def _umeyama_reference(src: np.ndarray, dst: np.ndarray, with_scale: bool):
    """Umeyama 1991 eqs. 40-42 written out directly: [M, 3], [M, 3] -> s, R [3, 3], t [3]."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    sig = ((src - mu_s) ** 2).sum(1).mean()
    cov = (dst - mu_d).T @ (src - mu_s) / len(src)
    u, d, vt = np.linalg.svd(cov)
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1
    r = u @ s_fix @ vt
    c = np.trace(np.diag(d) @ s_fix) / sig if with_scale else 1.0
    return c, r, mu_d - c * r @ mu_s


def _pose(seed: int):
    rng = np.random.default_rng(seed)
    q = rng.standard_normal(4)
    return quat_to_rotmat(q / np.linalg.norm(q)), rng.uniform(-100, 100, 3), rng.uniform(0.5, 2.0)


@pytest.mark.parametrize("seed,scale", [(0, False), (1, True), (2, False), (3, True)], ids=["rigid0", "scaled1", "rigid2", "scaled3"])
def test_fiducial_fit_recovers_pose_and_matches_reference(seed, scale):
    r, t, s = _pose(seed)
    s = s if scale else 1.0
    rng = np.random.default_rng(seed + 10)
    patch = np.concatenate([SQUARE + rng.uniform(-2, 2, SQUARE.shape), np.zeros((4, 1))], 1)
    obj = s * patch @ r.T + t
    fit = fit_fiducials(patch[:, :2], obj, scale=scale)
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)
    np.testing.assert_allclose(fit.translation, t, atol=1e-9)
    assert fit.scale == pytest.approx(s, rel=1e-12) and fit.rms_mm < 1e-9
    noisy = obj + rng.normal(0, 0.2, obj.shape)
    fit = fit_fiducials(patch, noisy, scale=scale)
    cs, cr, ct = _umeyama_reference(patch, noisy, scale)
    np.testing.assert_allclose(fit.rotation, cr, atol=1e-10)
    np.testing.assert_allclose(fit.translation, ct, atol=1e-9)
    assert fit.scale == pytest.approx(cs, rel=1e-10)
    assert 0.02 < fit.rms_mm < 0.6 and np.linalg.det(fit.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(fit.residuals_mm, np.linalg.norm(fit.apply(patch) - noisy, axis=1), atol=1e-12)


def test_fiducial_fit_gives_the_cage_on_the_object():
    r, t, _ = _pose(4)
    obj = np.concatenate([SQUARE, np.zeros((4, 1))], 1) @ r.T + t
    cage = fit_fiducials(SQUARE, obj).cage(resolution=5)
    np.testing.assert_allclose(cage.origin, t, atol=1e-9)
    np.testing.assert_allclose(cage.rotation, r, atol=1e-9)


@pytest.mark.parametrize("patch,obj,needle", [
    (SQUARE[[0, 1, 1, 3]], None, "markers 2 and 3 are the same point"),
    (np.array([[0, 0], [5, 5], [10, 10], [20, 20.0]]), None, "patch markers are collinear"),
    (SQUARE, np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]]), "object markers are collinear"),
    (SQUARE[:3], None, "3 patch markers but 4 object markers"),
    (SQUARE[:2], "same", "a pose needs at least 3"),
    (np.array([[0, 0], [1, np.nan], [0, 1], [1, 1.0]]), None, "NaN"),
], ids=["duplicate", "collinear-patch", "collinear-object", "count-mismatch", "too-few", "nan"])
def test_fiducial_degenerate_markers_are_refused(patch, obj, needle):
    if obj is None:
        obj = np.concatenate([SQUARE, np.zeros((4, 1))], 1) + 50
    elif isinstance(obj, str):
        obj = np.concatenate([patch, np.zeros((len(patch), 1))], 1)
    with pytest.raises(TactoflowError, match=needle):
        fit_fiducials(patch, obj)


def test_fiducial_cli_from_file_and_flags(tmp_path):
    r, t, _ = _pose(5)
    obj = np.concatenate([SQUARE, np.zeros((4, 1))], 1) @ r.T + t
    markers = tmp_path / "m.json"
    markers.write_text(json.dumps({"patch": SQUARE.tolist(), "object": obj.tolist()}))
    proc = cli("align", "--markers", str(markers), "--json", "-o", str(tmp_path / "pose.json"))
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    np.testing.assert_allclose(doc["translation_mm"], t, atol=1e-9)
    assert doc["rms_mm"] < 1e-9 and json.loads((tmp_path / "pose.json").read_text()) == doc
    moved = obj.copy()
    moved[0, 2] += 3.0  # one marker measured 3 mm off
    flags = [f"--patch={x:g},{y:g}" for x, y in SQUARE] + [f"--object={a:.9f},{b:.9f},{c:.9f}" for a, b, c in moved]
    proc = cli("align", *flags, "--max-rms-mm", "0.5")
    assert proc.returncode == 1 and "exceeds --max-rms-mm 0.5" in proc.stdout and "RMS" in proc.stdout
    bad = cli("align", "--patch=0,0", "--patch=1,1", "--patch=2,2", "--object=0,0,0", "--object=1,1,0", "--object=5,2,0")
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "collinear" in bad.stderr and "Traceback" not in bad.stderr
