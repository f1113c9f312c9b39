"""A linear read of the beyond-cage strain from the patch: the bending and twist rates (1 / mm)
that the continuation propagator carries past the cage, straight from the preprocessed taxels.

Why (docs/training.md, "A strain readout"): on the beam
rig one patch reading stands for one bending or twist rate on every beam, but for different
cage labels on differently shaped beams, so a deformer trained on the labels carries a
shrunken twist to a body it has not seen. The rate itself transfers.

The readout is one ridge map per patch mount of the rig it is fitted on (the body axis in the
patch frame, ``body_axis_deg``, modulo 180 deg: the patch reads the same turned half a turn),
from the H x W taxels plus a constant to (bending rate, twist rate). Its targets are the rates
the continuation propagator reads from each training body's own ground-truth motion
(``ContinuationPropagator.body_frames``: the mean end strain over its last ``span`` slabs). Its
penalty is what the training's input noise costs a linear map in expectation (``noise`` x each
taxel's standard deviation, as ``train.noise_std``). A mount between two fitted ones reads the
two maps' predictions interpolated linearly in the angle.

``features: abs`` reads each taxel's magnitude beside its value; ``quad`` adds a second-order read of
the patch's profile: the signed square ``p |p|`` of each of its 40 row and column means of the
taxels and of their magnitudes; ``quad_sqrt`` adds beside those their signed square roots
``sign(p) |p|^(1/2)``, a read of the patch's profile that is steep where the taxels barely respond
(a small bend moves them less than in proportion: docs/training.md, "A square-root readout");
``quad_roots`` adds to ``quad_sqrt`` their signed fourth roots ``sign(p) |p|^(1/4)``, steeper still
there (docs/training.md, "A fourth-root readout").
FEATURES and :func:`strain_features` list them.

Files: ``NAME.safetensors`` (``weights`` [A, F + 1, 2] float32, ``angles_deg`` [A]) and
``NAME.json`` (what it was fitted on). ``tactoflow fit-strain`` writes them; the deformer stages'
``strain_readout`` parameter reads them and stamps the rates on each ``CageDisplacement``, which
the ``continuation`` propagator (``strain: message``) carries past the cage.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tactoflow.errors import TactoflowError

KIND = "strain_ridge"
#: what the ridge reads of each taxel: its value ("linear"); its value and its magnitude ("abs": a
#: piecewise-linear read, as the patch's convex, concave and sign-free terms are; docs/sensor_model.md);
#: or those and the signed squares of the patch's row and column profiles ("quad": a second-order read
#: of the profile, docs/training.md, "A second-order readout"); or "quad" and the signed square roots of
#: the same profiles ("quad_sqrt": steep at the small responses of a small bend, docs/training.md,
#: "A square-root readout"); or "quad_sqrt" and the signed fourth roots of the same profiles ("quad_roots",
#: docs/training.md, "A fourth-root readout")
FEATURES = ("linear", "abs", "quad", "quad_sqrt", "quad_roots")


#: the two rates a readout reads, in its output's order
RATES = ("bending", "twist")
#: an in-sample gain under this marks a rate the patch barely carries at a mount (StrainReadout.weak_rates)
WEAK_GAIN = 0.85


def rate_gain(pred: np.ndarray, rate: np.ndarray) -> float:
    """The least-squares gain p.y / y.y of a predicted rate on the true one (1: the right amount)."""
    return float(pred @ rate / max(rate @ rate, 1e-18))


def _in_sample_gains(pred: np.ndarray, rates: list[np.ndarray]) -> dict[str, float]:
    """Per rate (RATES), the least-squares gain p.y / y.y of the fitted map's prediction ``pred`` [T, 2]
    on that rate, pooled over the mount's sequences that move it (whose largest |rate| is that one);
    a rate none of them moves is left out."""
    out, at = {}, 0
    pooled: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for r in rates:
        r = np.asarray(r, np.float64)
        i = int(np.argmax(np.abs(r).max(0)))
        pooled.setdefault(i, []).append((pred[at:at + len(r), i], r[:, i]))
        at += len(r)
    for i, pairs in sorted(pooled.items()):
        p, y = (np.concatenate(v) for v in zip(*pairs))
        if y @ y > 0:
            out[RATES[i]] = round(rate_gain(p, y), 4)
    return out


def profile_means(x: np.ndarray) -> np.ndarray:
    """Frames [T, H, W] -> [T, 2 (H + W)]: the mean of each taxel column and row, of the values then of
    their magnitudes."""
    a = np.abs(x)
    return np.hstack([x.mean(1), x.mean(2), a.mean(1), a.mean(2)])


def strain_features(x: np.ndarray, features: str = "linear") -> np.ndarray:
    """Frames [T, H, W] -> [T, F + 1] float64: the readout's inputs and a constant."""
    x = np.asarray(x, np.float64)
    if features not in FEATURES:
        raise TactoflowError(f"strain readout features {features!r}; use one of {', '.join(FEATURES)}")
    if x.ndim != 3:
        raise TactoflowError(f"strain readout: frames of shape {x.shape}; give [T, H, W] taxel frames")
    flat = x.reshape(len(x), -1)
    parts = [flat] if features == "linear" else [flat, np.abs(flat)]
    if features in ("quad", "quad_sqrt", "quad_roots"):
        p = profile_means(x)
        ap = np.abs(p)
        parts.append(p * ap)
        if features != "quad":
            root = np.sqrt(ap)
            parts.append(np.sign(p) * root)
            if features == "quad_roots":
                parts.append(np.sign(p) * np.sqrt(root))
    return np.hstack([*parts, np.ones((len(x), 1))])


def n_features(sensor_hw: tuple[int, int], features: str) -> int:
    """F: the readout's inputs per frame of an H x W sensor, without the constant."""
    return strain_features(np.zeros((1, *sensor_hw)), features).shape[1] - 1


def noise_ridge(x: np.ndarray, y: np.ndarray, noise: float, rel: float = 1e-6) -> np.ndarray:
    """[F + 1, K] least squares of y [T, K] on x [T, F] plus a constant, penalised as input noise of
    ``noise`` x each feature's std would penalise it in expectation (T sigma_i^2 w_i^2; the constant
    is not), plus ``rel`` x the mean diagonal for conditioning."""
    x = np.asarray(x, np.float64)
    xa = np.hstack([x, np.ones((len(x), 1))])
    gram = xa.T @ xa
    pen = np.append(len(x) * (float(noise) * x.std(0)) ** 2, 0.0)
    return np.linalg.solve(gram + np.diag(pen) + rel * np.trace(gram) / len(gram) * np.eye(len(gram)),
                           xa.T @ np.asarray(y, np.float64))


def mount_deg(body_axis_deg: float) -> float:
    """The mount a body axis (deg in the patch frame) reads as: modulo 180 deg, in [0, 180)."""
    return float(np.round(float(body_axis_deg) % 180.0, 6) % 180.0)


@dataclass
class StrainReadout:
    """Per-mount ridge maps: ``weights`` [A, F + 1, 2] (F: :func:`n_features`) for ``angles_deg`` [A] (sorted, in [0, 180))."""

    weights: np.ndarray
    angles_deg: np.ndarray
    sensor_hw: tuple[int, int]
    info: dict

    @property
    def features(self) -> str:
        return str(self.info.get("features", "linear"))

    @classmethod
    def fit(cls, frames: dict[float, list[np.ndarray]], rates: dict[float, list[np.ndarray]], noise: float,
            info: dict | None = None, features: str = "linear") -> "StrainReadout":
        """frames[mount] : [T, H, W] preprocessed sequences, rates[mount]: their [T, 2] rates (bend, twist; 1 / mm);
        ``features``: one of FEATURES."""
        if not frames:
            raise TactoflowError("strain readout: no training sequences; give datasets of bodies with an axis "
                                 "(tactoflow sim beam-train)")
        if not noise >= 0:
            raise TactoflowError(f"strain readout: noise {noise} is not valid; give a share of each taxel's std >= 0")
        angles = sorted(frames)
        hw = tuple(int(s) for s in frames[angles[0]][0].shape[1:])
        ws, gains = [], {}
        for a in angles:
            shapes = {tuple(np.shape(f)[1:]) for f in frames[a]}
            if shapes != {hw}:
                bad = next(s for s in shapes if s != hw)
                raise TactoflowError(f"strain readout: frames of {'x'.join(map(str, bad))} taxels at {a:g} deg; "
                                     f"expected {hw[0]}x{hw[1]}")
            x = np.concatenate([np.asarray(f, np.float64) for f in frames[a]])
            feats = strain_features(x, features)
            ws.append(noise_ridge(feats[:, :-1], np.concatenate(rates[a]), noise))
            gains[f"{a:g}"] = _in_sample_gains(feats @ ws[-1], rates[a])
        return cls(np.stack(ws).astype(np.float32), np.asarray(angles, np.float64), hw,
                   {**(info or {}), "noise": float(noise), "features": features, "frames_per_mount": {f"{a:g}": int(sum(len(f) for f in frames[a]))
                                                                                for a in angles},
                    "in_sample_gain": gains})

    def gain_at(self, body_axis_deg: float) -> dict[str, float]:
        """The in-sample gains (:data:`RATES` -> gain, 1: the right amount) of the maps that read
        ``body_axis_deg``, blended as :meth:`mount_weights` blends them; a rate no fitted mount saw moving,
        or a file fitted before the gains were stored, is left out."""
        per = self.info.get("in_sample_gain") or {}
        out: dict[str, float] = {}
        for rate in RATES:
            parts = [(w, (per.get(f"{self.angles_deg[i]:g}") or {}).get(rate)) for i, w in self.mount_weights(body_axis_deg)]
            if all(g is not None for _, g in parts):
                out[rate] = float(sum(w * g for w, g in parts))
        return out

    def weak_rates(self, body_axis_deg: float, below: float = WEAK_GAIN) -> str:
        """'' or one clause naming the rates the maps at ``body_axis_deg`` read with an in-sample gain under
        ``below``: the patch barely carries them at that mount (for a log line)."""
        weak = {r: g for r, g in self.gain_at(body_axis_deg).items() if g < below}
        if not weak:
            return ""
        names = " and ".join(weak)
        gains = " and ".join(f"{g:.2f}" for g in weak.values())
        hint = "; turn the patch 45 deg to the body for twisting robots" if "twist" in weak else ""
        return (f"at {mount_deg(body_axis_deg):g} deg the map reads its own training sequences' {names} with an "
                f"in-sample gain of only {gains} (1: the right amount): the patch barely carries "
                f"{'them' if len(weak) > 1 else 'it'} there{hint}")

    def predict(self, x: np.ndarray, body_axis_deg: float) -> np.ndarray:
        """x [H, W] or [T, H, W] preprocessed frames -> [2] or [T, 2] (bending rate, twist rate; 1 / mm)."""
        x = np.asarray(x, np.float64)
        one = x.ndim == 2
        x = x.reshape(-1, *x.shape[-2:])
        if tuple(x.shape[1:]) != self.sensor_hw:
            raise TactoflowError(f"strain readout: frames are {x.shape[1]}x{x.shape[2]} but it was fitted on "
                                 f"{self.sensor_hw[0]}x{self.sensor_hw[1]}; fit one for this sensor grid (tactoflow fit-strain)")
        out = strain_features(x, self.features) @ self.weights_at(body_axis_deg)
        return out[0] if one else out

    def weights_at(self, body_axis_deg: float) -> np.ndarray:
        """[F + 1, 2] float64 (F: :func:`n_features`): the map that reads ``body_axis_deg`` (:meth:`mount_weights`' blend of the
        fitted ones); a stage at a fixed mount computes it once."""
        return sum(w * self.weights[i].astype(np.float64) for i, w in self.mount_weights(body_axis_deg))

    def mount_weights(self, body_axis_deg: float) -> list[tuple[int, float]]:
        """The fitted mounts that read ``body_axis_deg`` and their weights: the two around it, linear in the
        angle (modulo 180 deg); one alone when it was fitted there or only one was."""
        a, angs = mount_deg(body_axis_deg), self.angles_deg
        if len(angs) == 1:
            return [(0, 1.0)]
        hi = int(np.searchsorted(angs, a, side="left")) % len(angs)
        lo = (hi - 1) % len(angs)
        if abs(angs[hi] - a) < 1e-6:
            return [(hi, 1.0)]
        gap = (angs[hi] - angs[lo]) % 180.0
        t = ((a - angs[lo]) % 180.0) / gap
        return [(lo, 1.0 - t), (hi, t)]

    def save(self, stem: str | Path) -> tuple[Path, Path]:
        from safetensors.numpy import save_file

        from tactoflow.learn.paths import checkpoint_paths

        st, js = checkpoint_paths(stem)
        st.parent.mkdir(parents=True, exist_ok=True)
        save_file({"weights": self.weights, "angles_deg": self.angles_deg}, str(st))
        js.write_text(json.dumps({"kind": KIND, "sensor_hw": list(self.sensor_hw),
                                  "angles_deg": [float(a) for a in self.angles_deg], **self.info}, indent=2) + "\n")
        return st, js

    @classmethod
    def load(cls, path: str | Path) -> "StrainReadout":
        from safetensors.numpy import load_file

        from tactoflow.learn.paths import checkpoint_paths

        st, js = checkpoint_paths(path)
        if not st.is_file() or not js.is_file():
            raise TactoflowError(f"strain readout {path}: {st.name} and {js.name} not both found; make them with "
                                 "`tactoflow fit-strain --data DATA/ --out NAME`")
        info: dict[str, Any] = json.loads(js.read_text())
        if info.get("kind") != KIND:
            raise TactoflowError(f"strain readout {js}: kind {info.get('kind')!r} is not {KIND!r}; give a file from "
                                 "`tactoflow fit-strain`")
        t = load_file(str(st))
        w, angs = np.asarray(t["weights"], np.float32), np.asarray(t["angles_deg"], np.float64)
        hw = tuple(int(v) for v in info["sensor_hw"])
        feats = info.get("features", "linear")
        if feats not in FEATURES:
            raise TactoflowError(f"strain readout {js}: features {feats!r} is not one of {', '.join(FEATURES)}; fit it "
                                 "again (tactoflow fit-strain)")
        n_in = n_features(hw, feats)
        if w.ndim != 3 or w.shape[0] != len(angs) or w.shape[1:] != (n_in + 1, 2):
            raise TactoflowError(f"strain readout {st}: weights {w.shape} do not fit {len(angs)} mounts of a "
                                 f"{hw[0]}x{hw[1]} sensor; fit it again (tactoflow fit-strain)")
        gains = info.get("in_sample_gain", {})
        if not isinstance(gains, dict) or not all(
                isinstance(g, dict) and all(r in RATES and isinstance(v, (int, float)) for r, v in g.items())
                for g in gains.values()):
            raise TactoflowError(f"strain readout {js}: in_sample_gain is not mount -> {{bending, twist}} -> gain; fit "
                                 "it again (tactoflow fit-strain)")
        return cls(w, angs, hw, {k: v for k, v in info.items() if k not in ("kind", "sensor_hw", "angles_deg")})
