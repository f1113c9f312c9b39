"""3DGS PLY I/O: the real donut splat, round trips at SH degrees 0-3, bad files, 4DGS folders."""

from __future__ import annotations

import numpy as np
import pytest

from tactoflow.errors import TactoflowError
from tactoflow.geometry.gaussians import Gaussians
from tactoflow.geometry.ply import read_ply, read_ply_sequence, write_ply, write_ply_sequence


def _random_gaussians(n: int, degree: int, seed: int = 0) -> Gaussians:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return Gaussians(
        means=rng.normal(size=(n, 3)).astype(np.float32) * 10,
        scales=np.exp(rng.normal(size=(n, 3))).astype(np.float32),
        quats=q,
        opacities=rng.uniform(0.01, 0.99, size=n).astype(np.float32),
        sh=rng.normal(size=(n, (degree + 1) ** 2, 3)).astype(np.float32),
    )


def _write_raw_ply(path, names, table, fmt="binary_little_endian"):
    header = f"ply\nformat {fmt} 1.0\nelement vertex {table.shape[0]}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode())
        if fmt == "ascii":
            f.write("\n".join(" ".join(f"{v:.9g}" for v in row) for row in table).encode() + b"\n")
        else:
            f.write(table.astype("<f4" if fmt.endswith("little_endian") else ">f4").tobytes())


INRIA_DEG0 = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
              "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def test_ply_reads_real_donut(assets_dir):
    g = read_ply(assets_dir / "splats" / "donut.ply")
    assert g.n == 45624
    assert g.sh_degree == 0
    np.testing.assert_allclose(np.linalg.norm(g.quats, axis=1), 1.0, atol=1e-5)
    assert np.all((g.opacities >= 0) & (g.opacities <= 1))
    assert np.all(g.scales > 0)
    assert np.all(np.isfinite(g.means))
    mm = read_ply(assets_dir / "splats" / "donut.ply", units="m")
    np.testing.assert_allclose(mm.means, g.means * 1000, rtol=1e-6)
    np.testing.assert_allclose(mm.scales, g.scales * 1000, rtol=1e-6)


def test_ply_donut_round_trip_is_lossless(assets_dir, tmp_path):
    g = read_ply(assets_dir / "splats" / "donut.ply")
    write_ply(tmp_path / "d.ply", g)
    h = read_ply(tmp_path / "d.ply")
    np.testing.assert_array_equal(h.means, g.means)
    np.testing.assert_allclose(h.scales, g.scales, rtol=1e-5)
    np.testing.assert_allclose(h.quats, g.quats, atol=1e-6)
    # logit(sigmoid(x)) loses precision only where the sigmoid saturates
    np.testing.assert_allclose(h.opacities, g.opacities, atol=1e-5)
    np.testing.assert_array_equal(h.sh, g.sh)


@pytest.mark.parametrize("degree", [0, 1, 2, 3], ids=lambda d: f"sh{d}")
def test_ply_round_trip_every_sh_degree(tmp_path, degree):
    g = _random_gaussians(257, degree, seed=degree)
    write_ply(tmp_path / "g.ply", g)
    h = read_ply(tmp_path / "g.ply")
    assert h.sh_degree == degree
    np.testing.assert_array_equal(h.means, g.means)
    np.testing.assert_array_equal(h.sh, g.sh)
    np.testing.assert_allclose(h.scales, g.scales, rtol=1e-5)
    np.testing.assert_allclose(h.opacities, g.opacities, rtol=1e-5)
    np.testing.assert_allclose(h.quats, g.quats, atol=1e-6)


def test_ply_f_rest_is_channel_major(tmp_path):
    """f_rest_0..(K-2) are all red coefficients, then green, then blue (INRIA save_ply)."""
    n, degree = 2, 1
    rest = np.arange(9, dtype=np.float32)  # R: 0 1 2, G: 3 4 5, B: 6 7 8
    names = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(9)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    row = np.concatenate([[0, 0, 0, 10, 20, 30], rest, [0, 0, 0, 0, 1, 0, 0, 0]])
    _write_raw_ply(tmp_path / "c.ply", names, np.tile(row, (n, 1)))
    g = read_ply(tmp_path / "c.ply")
    assert g.sh_degree == degree
    np.testing.assert_array_equal(g.sh[0, 0], [10, 20, 30])
    np.testing.assert_array_equal(g.sh[0, 1:, 0], [0, 1, 2])
    np.testing.assert_array_equal(g.sh[0, 1:, 2], [6, 7, 8])


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian"], ids=["ascii", "big-endian"])
def test_ply_reads_other_encodings(tmp_path, fmt):
    row = np.array([1, 2, 3, 0.1, 0.2, 0.3, 0.0, np.log(2), 0, 0, 2, 0, 0, 0], dtype=np.float32)
    _write_raw_ply(tmp_path / "e.ply", INRIA_DEG0, np.tile(row, (3, 1)), fmt=fmt)
    g = read_ply(tmp_path / "e.ply")
    np.testing.assert_allclose(g.means[2], [1, 2, 3])
    np.testing.assert_allclose(g.scales[0], [2, 1, 1], rtol=1e-6)
    np.testing.assert_allclose(g.opacities, 0.5)
    np.testing.assert_allclose(g.quats[1], [1, 0, 0, 0])  # normalised from norm 2


def test_ply_missing_field_names_the_field(tmp_path):
    names = [n for n in INRIA_DEG0 if n != "scale_1"]
    _write_raw_ply(tmp_path / "m.ply", names, np.ones((2, len(names))))
    with pytest.raises(TactoflowError, match="scale_1"):
        read_ply(tmp_path / "m.ply")


def test_ply_rejects_non_sh_rest_count(tmp_path):
    names = INRIA_DEG0[:6] + [f"f_rest_{i}" for i in range(5)] + INRIA_DEG0[6:]
    _write_raw_ply(tmp_path / "r.ply", names, np.ones((2, len(names))))
    with pytest.raises(TactoflowError, match="SH degree"):
        read_ply(tmp_path / "r.ply")


def test_ply_zero_quaternion_identity_or_error(tmp_path):
    table = np.tile(np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0], np.float32), (3, 1))
    table[1, 10:14] = 0
    _write_raw_ply(tmp_path / "q.ply", INRIA_DEG0, table)
    with pytest.warns(UserWarning, match="zero-norm"):
        g = read_ply(tmp_path / "q.ply")
    np.testing.assert_array_equal(g.quats[1], [1, 0, 0, 0])
    with pytest.raises(TactoflowError, match="zero-norm"):
        read_ply(tmp_path / "q.ply", zero_quat="error")


def test_ply_rejects_nan_and_truncation(tmp_path):
    table = np.ones((4, len(INRIA_DEG0)), np.float32)
    table[2, 0] = np.nan
    _write_raw_ply(tmp_path / "n.ply", INRIA_DEG0, table)
    with pytest.raises(TactoflowError, match="NaN"):
        read_ply(tmp_path / "n.ply")
    raw = (tmp_path / "n.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(raw[:-10])
    with pytest.raises(TactoflowError, match="truncated"):
        read_ply(tmp_path / "t.ply")
    (tmp_path / "x.ply").write_bytes(b"solid nope\n")
    with pytest.raises(TactoflowError, match="not a PLY"):
        read_ply(tmp_path / "x.ply")


def test_ply_sequence_reads_frames_in_index_order(tmp_path):
    g = _random_gaussians(50, 1)
    rng = np.random.default_rng(3)
    means = g.means[None] + rng.normal(size=(12, 50, 3)).astype(np.float32)
    write_ply_sequence(tmp_path, g.with_means(means[0]), means)
    seq = read_ply_sequence(tmp_path, with_quats=True)
    np.testing.assert_array_equal(seq.frames, np.arange(12))  # time_00010 after time_00009
    np.testing.assert_array_equal(seq.means, means)
    assert seq.quats.shape == (12, 50, 4)
    np.testing.assert_allclose(seq.displacements[5], means[5] - means[0], atol=1e-6)


def test_ply_sequence_rejects_mismatched_counts(tmp_path):
    write_ply(tmp_path / "time_00000.ply", _random_gaussians(10, 0))
    write_ply(tmp_path / "time_00001.ply", _random_gaussians(11, 0))
    with pytest.raises(TactoflowError, match="time_00001.ply"):
        read_ply_sequence(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(TactoflowError, match="no time_XXXXX"):
        read_ply_sequence(tmp_path / "empty")
