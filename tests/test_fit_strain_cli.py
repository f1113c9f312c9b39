"""`tactoflow fit-strain`: fits a strain readout on simulated bodies, one map per mount, that a
deformer stage loads; bad input gets one line."""

from __future__ import annotations

from tactoflow.learn.strain import StrainReadout

from .helpers import REPO_ROOT, cli


def test_fit_strain_fits_one_map_per_mount_that_reads_the_twist(tmp_path, assets_dir):
    robot = assets_dir / "robots" / "soft_finger.stl"
    data = tmp_path / "data"
    data.mkdir()
    for angle in ("0", "30"):
        proc = cli("sim", "robot", "--robot", str(robot), "--motion", "twist", "--points", "1500", "--key-poses", "3",
                   "--between", "2", "--patch-angle", angle, "--out", str(data / f"finger_{angle}.mcap"))
        assert proc.returncode == 0, proc.stderr
    out = tmp_path / "sr"
    proc = cli("fit-strain", "--data", str(data), "--config", str(REPO_ROOT / "configs" / "train_beams.yaml"),
               "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "fitted 2 sequence(s) at 2 mount(s) (0, 150 deg)" in proc.stdout  # patch at 30 deg: the body at -30 = 150
    # each mount's in-sample gain on the rates its sequences move: twist only here (no bending sequence)
    assert "| mount (deg) | in-sample gain, bending | in-sample gain, twist |" in proc.stdout
    row = next(ln for ln in proc.stdout.splitlines() if ln.startswith("| 150 | - | "))
    assert 0.8 < float(row.split("|")[3]) < 1.2, row
    r = StrainReadout.load(out)
    assert r.angles_deg.tolist() == [0.0, 150.0] and r.sensor_hw == (10, 10)
    assert r.info["noise"] == 0.05 and r.info["datasets"] == [str(data)]
    # in sample, the twist rate it reads follows the body's (a linear map of 100 taxels on ~17 frames)
    from tactoflow.commands.train import load_train_config, preprocess_frames
    from tactoflow.sim.dataset import load_dataset

    cfg = load_train_config(REPO_ROOT / "configs" / "train_beams.yaml")
    seq = load_dataset(data / "finger_0.mcap")
    rates = r.predict(preprocess_frames(seq, cfg["preprocess"]), 0.0)
    assert rates.shape == (seq.n_frames, 2)
    assert abs(rates[-1, 1]) > 5 * abs(rates[0, 1]) and abs(rates[-1, 1]) > 3 * abs(rates[-1, 0])
    # --features abs --val: the magnitudes too, and the readout scored on the sequences given (here in sample)
    proc = cli("fit-strain", "--data", str(data), "--config", str(REPO_ROOT / "configs" / "train_beams.yaml"),
               "--features", "abs", "--val", str(data / "finger_0.mcap"), "--out", str(tmp_path / "sra"))
    assert proc.returncode == 0, proc.stderr
    ra = StrainReadout.load(tmp_path / "sra")
    assert ra.features == "abs" and ra.weights.shape == (2, 201, 2)
    row = next(ln for ln in proc.stdout.splitlines() if ln.startswith("| 0 | twist | 1 |"))
    gain, mae = (float(v) for v in row.strip("| ").split(" | ")[3:5])
    assert 0.8 < gain < 1.2 and mae >= 0, row
    assert "held out: 1 sequence(s), mean |gain - 1|" in proc.stdout
    # --features quad: the row and column profiles' signed squares too (40 more inputs on a 10 x 10 patch)
    proc = cli("fit-strain", "--data", str(data), "--config", str(REPO_ROOT / "configs" / "train_beams.yaml"),
               "--features", "quad", "--out", str(tmp_path / "srq"))
    assert proc.returncode == 0, proc.stderr
    rq = StrainReadout.load(tmp_path / "srq")
    assert rq.features == "quad" and rq.weights.shape == (2, 241, 2)


def test_fit_strain_bad_input_is_one_line(tmp_path):
    proc = cli("fit-strain", "--data", str(tmp_path / "none"), "--config", str(REPO_ROOT / "configs" / "train_beams.yaml"),
               "--out", str(tmp_path / "sr"))
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "dataset not found; simulate bodies with an axis with `tactoflow sim beam-train --points 5000" in proc.stderr
    assert not (tmp_path / "sr.json").exists()
    proc = cli("fit-strain", "--data", str(tmp_path), "--val", str(tmp_path / "noval"), "--config",
               str(REPO_ROOT / "configs" / "train_beams.yaml"), "--out", str(tmp_path / "sr"))
    assert proc.returncode != 0 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "noval: dataset not found; simulate bodies with an axis with `tactoflow sim beam-val" in proc.stderr


def test_fit_strain_refuses_a_sheet_whose_rates_are_not_about_its_axis(tmp_path):
    out = tmp_path / "sheet.mcap"
    proc = cli("sim", "fabric", "--orientation", "40", "--motion", "bend", "--key-poses", "3", "--between", "2",
               "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    proc = cli("fit-strain", "--data", str(out), "--config", str(REPO_ROOT / "configs" / "train_beams.yaml"),
               "--out", str(tmp_path / "sr"))
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "deg off this body's axis (40 deg in the patch frame)" in proc.stderr
    assert "fit on bodies with an axis (tactoflow sim beam-train)" in proc.stderr
    assert not (tmp_path / "sr.json").exists()
