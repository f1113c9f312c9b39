"""Piezoresistive (Velostat) 10x10 patch model: surface fields -> raw 12-bit ADC frames.

Chain, per frame (docs/sensor_model.md gives every parameter and where its value comes from):

1. effective through-thickness pressure under each taxel: lamination preload + contact
   pressure + curvature compaction (convex side presses the Velostat, concave relaxes it,
   any bending/twist compacts a little), floored at 0;
2. hysteresis (a Prandtl play operator on log pressure) and creep;
3. Velostat crossing resistance: a saturating power law R = R_floor + R_span (1 + P/P_c)^-alpha,
   times exp(strain sensitivity), per-channel gain spread, slow drift and contact noise;
4. the passive matrix: the selected row is driven to Vcc through the multiplexer, the
   selected column reads through the multiplexer into R_ref to ground, idle lines float
   (CD74HC4067) so current sneaks through neighbouring rows and columns (ghosting). The
   20-node resistor network is solved exactly for every (row, column);
5. ADC: V_adc = Vcc * (node voltage) / Vcc, plus ADC noise, 12-bit rounding, clip to 0..4095.

Host side, the inverse: :func:`adc_to_resistance` (divider inverse, the first calibration
point, R_ref) and :func:`baseline_r0` / :func:`relative_resistance` (the second, the rest
baseline R0), as the paper's "two-point calibration ... using per-channel baseline R0".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from tactoflow.errors import TactoflowError
from tactoflow.sim.sequence import PATCH_SIZE_MM, taxel_offsets

ADC_MAX = 4095  # 12-bit ESP32 ADC
DEFAULT_R_REF_OHM = 10_000.0  # divider reference: the firmware board's 10 kOhm (firmware/README.md)


@dataclass(frozen=True, kw_only=True)
class SensorParams:
    """Every constant of the patch model; units in the names. See docs/sensor_model.md."""

    vcc_v: float = 3.3
    r_ref_ohm: float = DEFAULT_R_REF_OHM
    r_mux_ohm: float = 70.0  # CD74HC4067 on-resistance at 3.3 V
    idle_lines: Literal["floating", "grounded"] = "floating"
    # Velostat crossing
    r_floor_ohm: float = 200.0
    r_span_ohm: float = 60_000.0
    p_c_kpa: float = 2.0
    alpha: float = 1.0
    preload_kpa: float = 5.0
    preload_spread: float = 0.25  # lognormal sigma, per channel
    gain_spread: float = 0.10  # lognormal sigma on resistance, per channel
    # transduction of the surface fields
    convex_kpa_mm: float = 700.0  # kPa per 1/mm of convex mean curvature
    concave_kpa_mm: float = 400.0  # kPa relief per 1/mm of concave mean curvature
    bend_kpa_mm: float = 100.0  # kPa per 1/mm of |curvature| (Frobenius; twist included)
    # anisotropy: 0 = every taxel reads the curvature tensor's isotropic invariants (mean,
    # Frobenius); > 0 = the laminate's tension along each in-plane direction builds up from
    # the patch's free edges over this shear-lag length and presses the Velostat in
    # proportion to the normal curvature along that direction (docs/sensor_model.md)
    shear_lag_mm: float = 6.0
    directions: int = 8  # in-plane directions the directional transduction sums over
    strain_transfer: float = 0.1  # share of the substrate's membrane strain the film sees
    strain_area_gain: float = 2.0  # d ln R / d(trace E)
    strain_shear_gain: float = 1.5  # d ln R / d |dev E|
    # time behaviour
    hysteresis_ln: float = 0.08  # play half-width in ln(P) units
    hysteresis_mix: float = 0.5  # share of the play branch
    creep_tau_s: float = 2.0  # first-order creep towards the loaded value
    creep_ln: float = 0.03  # ln R decrease at full creep per unit ln(P/P_pre)
    drift_ln_per_min: float = 0.02  # sigma of linear ln R drift rate, per channel
    drift_ou_ln: float = 0.01  # sigma of the Ornstein-Uhlenbeck ln R wander
    drift_ou_tau_s: float = 10.0
    # noise
    contact_noise_ln: float = 0.005  # per-sample ln R noise
    adc_noise_lsb: float = 3.0  # ESP32 ADC noise, counts rms

    def __post_init__(self) -> None:
        if self.shear_lag_mm < 0 or not 2 <= self.directions <= 64 or not 0 <= self.strain_transfer <= 1:
            raise TactoflowError(
                f"SensorParams: shear_lag_mm={self.shear_lag_mm} (>= 0), directions={self.directions} (2..64), "
                f"strain_transfer={self.strain_transfer} (0..1) out of range"
            )
        positive = ("vcc_v", "r_ref_ohm", "r_floor_ohm", "r_span_ohm", "p_c_kpa", "alpha", "creep_tau_s", "drift_ou_tau_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise TactoflowError(f"SensorParams.{name}={getattr(self, name)} must be > 0")
        nonnegative = ("r_mux_ohm", "preload_kpa", "preload_spread", "gain_spread", "convex_kpa_mm", "concave_kpa_mm",
                       "bend_kpa_mm", "hysteresis_ln", "creep_ln", "drift_ln_per_min", "drift_ou_ln", "contact_noise_ln",
                       "adc_noise_lsb")
        for name in nonnegative:
            if not getattr(self, name) >= 0:
                raise TactoflowError(f"SensorParams.{name}={getattr(self, name)} must be >= 0")
        if not 0 <= self.hysteresis_mix <= 1:
            raise TactoflowError(f"SensorParams.hysteresis_mix={self.hysteresis_mix} is a share; use 0..1")
        if self.idle_lines not in ("floating", "grounded"):
            raise TactoflowError(f"SensorParams.idle_lines={self.idle_lines!r}; use 'floating' or 'grounded'")

    def to_dict(self) -> dict:
        return asdict(self)


# --- transduction ------------------------------------------------------------------------


def shear_lag_profiles(
    shear_lag_mm: float, directions: int, uv: np.ndarray, half_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Directions [K, 2] (angles k pi / K) and the tension profile [K, ...] at points uv [..., 2].

    Along direction d the laminate's tension is zero at the patch's free edges and builds up
    by shear lag: on the chord through a point along d, of half-length c, at distance xi
    from the chord's middle, s = 1 - cosh(xi / lambda) / cosh(c / lambda) (the classic
    bonded-layer solution). Short chords (near corners, across the patch's narrow way) carry
    little tension, so the same curvature reads differently along different directions.
    """
    ang = np.pi * np.arange(directions) / directions
    d = np.stack([np.cos(ang), np.sin(ang)], -1)  # [K, 2]
    pos = np.asarray(uv, dtype=np.float64)[None]  # [1, ..., 2]
    dd = d.reshape((directions,) + (1,) * (pos.ndim - 2) + (2,))  # [K, 1.., 2]
    ad = np.abs(dd)
    moving = ad > 1e-12  # an axis the direction does not move along never reaches its edges

    def to_edge(sign):  # distance to the square's boundary going sign * d, per point [K, ...]
        gap = half_mm - sign * np.sign(dd) * pos  # room left along each axis
        return np.where(moving, gap / np.maximum(ad, 1e-12), np.inf).min(-1)

    fwd, back = to_edge(1.0), to_edge(-1.0)
    c, xi = 0.5 * (fwd + back), 0.5 * (fwd - back)
    lam = float(shear_lag_mm)
    a = np.abs(xi)  # cosh(xi / lam) / cosh(c / lam) without overflow (a <= c)
    s = 1.0 - np.exp((a - c) / lam) * (1.0 + np.exp(-2.0 * a / lam)) / (1.0 + np.exp(-2.0 * c / lam))
    return d, np.clip(s, 0.0, 1.0)


def effective_pressure_kpa(
    p: SensorParams,
    strain: np.ndarray,  # [T, H, W, 2, 2]
    curvature: np.ndarray,  # [T, H, W, 2, 2] 1/mm, convex positive
    pressure_kpa: np.ndarray,  # [T, H, W]
    preload_kpa: np.ndarray | float,  # [H, W]
    profiles: tuple[np.ndarray, np.ndarray] | None = None,  # shear_lag_profiles(...) at the taxels
) -> np.ndarray:  # [T, H, W]
    """Through-thickness pressure on the Velostat from contact and curvature (>= 0).

    Isotropic (``profiles`` None): convex / concave mean curvature and the Frobenius norm.
    Directional: the same three terms per direction d on the normal curvature d^T K d,
    weighted by that direction's tension profile and averaged over the K directions (for
    a uniform profile of 1 the convex and concave terms equal the isotropic ones on any
    curvature without a saddle)."""
    if profiles is None:
        mean_curv = 0.5 * (curvature[..., 0, 0] + curvature[..., 1, 1])  # [T, H, W]
        fro = np.sqrt((curvature**2).sum((-1, -2)))
        curv_term = (
            p.convex_kpa_mm * np.maximum(mean_curv, 0.0)
            - p.concave_kpa_mm * np.maximum(-mean_curv, 0.0)
            + p.bend_kpa_mm * fro
        )
    else:
        d, s = profiles  # [K, 2], [K, H, W]
        kn = np.einsum("ka,...ab,kb->...k", d, curvature.astype(np.float64), d)  # [T, H, W, K]
        g = p.convex_kpa_mm * np.maximum(kn, 0.0) - p.concave_kpa_mm * np.maximum(-kn, 0.0) + 2.0 * p.bend_kpa_mm * np.abs(kn)
        curv_term = (g * np.moveaxis(s, 0, -1)).mean(-1)
    return np.maximum(preload_kpa + pressure_kpa + curv_term, 0.0)


def strain_log_factor(p: SensorParams, strain: np.ndarray) -> np.ndarray:  # [T, H, W]
    """ln R change from membrane strain: area change and shear both raise R."""
    strain = p.strain_transfer * strain
    tr = strain[..., 0, 0] + strain[..., 1, 1]
    dev = strain - 0.5 * tr[..., None, None] * np.eye(2)
    return p.strain_area_gain * tr + p.strain_shear_gain * np.sqrt((dev**2).sum((-1, -2)))


def velostat_resistance_ohm(p: SensorParams, pressure_kpa: np.ndarray) -> np.ndarray:
    """Saturating power law: R_floor + R_span (1 + P/P_c)^-alpha; monotone decreasing in P."""
    return p.r_floor_ohm + p.r_span_ohm * (1.0 + np.asarray(pressure_kpa) / p.p_c_kpa) ** (-p.alpha)


def play_operator(x: np.ndarray, half_width: float, y0: np.ndarray | None = None) -> np.ndarray:
    """Prandtl play (backlash) hysteresis along axis 0: y follows x only when |x - y| > w."""
    y = np.empty_like(x)
    prev = x[0] if y0 is None else y0
    for t in range(x.shape[0]):
        prev = np.clip(prev, x[t] - half_width, x[t] + half_width)
        y[t] = prev
    return y


# --- passive matrix ------------------------------------------------------------------------


def matrix_readout_v(p: SensorParams, R: np.ndarray) -> np.ndarray:
    """ADC-node voltage [T, H, W] for crossing resistances R [T, H, W] (ohm), solving the
    row/column resistor network for every selected (row, column) at once."""
    R = np.asarray(R, dtype=np.float64)
    T, Hh, Ww = R.shape
    G = 1.0 / R  # [T, H, W]
    g_drive = 1.0 / p.r_mux_ohm
    g_read = 1.0 / (p.r_mux_ohm + p.r_ref_ohm)
    if p.idle_lines == "grounded":
        # idle rows/cols at 0 V: row i sees only its column j via G_ij; col j sees all rows
        Gi = G.sum(axis=2, keepdims=True)  # row i to all cols (idle cols grounded)
        Gj = G.sum(axis=1, keepdims=True)  # col j to all rows (idle rows grounded)
        # unknowns V_r (row i) and V_c (col j): 2x2 system per taxel
        a11 = g_drive + Gi
        a12 = -G
        a22 = g_read + Gj
        det = a11 * a22 - a12 * a12
        Vc = (-a12 * g_drive * p.vcc_v) / det
        return Vc * p.r_ref_ohm / (p.r_ref_ohm + p.r_mux_ohm)
    n = Hh + Ww
    L = np.zeros((T, n, n))
    L[:, :Hh, Hh:] = -G
    L[:, Hh:, :Hh] = -np.transpose(G, (0, 2, 1))
    idx = np.arange(n)
    L[:, idx[:Hh], idx[:Hh]] = G.sum(axis=2)
    L[:, idx[Hh:], idx[Hh:]] = G.sum(axis=1)
    # batch over (t, i, j): add drive conductance on row i and read conductance on col j
    A = np.broadcast_to(L[:, None, None], (T, Hh, Ww, n, n)).copy()
    ii, jj = np.meshgrid(np.arange(Hh), np.arange(Ww), indexing="ij")
    A[:, ii, jj, ii, ii] += g_drive
    A[:, ii, jj, Hh + jj, Hh + jj] += g_read
    b = np.zeros((T, Hh, Ww, n))
    b[:, ii, jj, ii] = g_drive * p.vcc_v
    V = np.linalg.solve(A, b[..., None])[..., 0]  # [T, H, W, n]
    Vc = np.take_along_axis(V, (Hh + jj)[None, :, :, None].repeat(T, 0), axis=-1)[..., 0]
    return Vc * p.r_ref_ohm / (p.r_ref_ohm + p.r_mux_ohm)


def matrix_readout_v_reference(p: SensorParams, R: np.ndarray) -> np.ndarray:
    """Slow, obviously correct twin of :func:`matrix_readout_v`: writes Kirchhoff's current
    law node by node (rows, columns, and the ADC node behind the read multiplexer)."""
    R = np.asarray(R, dtype=np.float64)
    T, Hh, Ww = R.shape
    out = np.zeros((T, Hh, Ww))
    for t in range(T):
        for i in range(Hh):
            for j in range(Ww):
                # nodes: rows 0..H-1, cols H..H+W-1, adc node H+W
                n = Hh + Ww + 1
                A = np.zeros((n, n))
                b = np.zeros(n)
                fixed = {}
                if p.idle_lines == "grounded":
                    fixed = {r: 0.0 for r in range(Hh) if r != i}
                    fixed.update({Hh + c: 0.0 for c in range(Ww) if c != j})

                def link(a, c, g):
                    A[a, a] += g
                    A[a, c] -= g
                    A[c, c] += g
                    A[c, a] -= g

                for r in range(Hh):
                    for c in range(Ww):
                        link(r, Hh + c, 1.0 / R[t, r, c])
                A[i, i] += 1.0 / p.r_mux_ohm  # drive through the row mux from Vcc
                b[i] += p.vcc_v / p.r_mux_ohm
                link(Hh + j, n - 1, 1.0 / p.r_mux_ohm)  # column mux to the ADC node
                A[n - 1, n - 1] += 1.0 / p.r_ref_ohm  # reference resistor to ground
                for k, v in fixed.items():
                    A[k, :] = 0.0
                    A[k, k] = 1.0
                    b[k] = v
                out[t, i, j] = np.linalg.solve(A, b)[n - 1]
    return out


def quantise(p: SensorParams, v_adc: np.ndarray) -> np.ndarray:
    """Volts -> uint16 counts: round(4095 V / Vcc), clipped to 0..4095."""
    return np.clip(np.rint(ADC_MAX * np.asarray(v_adc) / p.vcc_v), 0, ADC_MAX).astype(np.uint16)


# --- host-side inverse ---------------------------------------------------------------------


def adc_to_resistance(adc: np.ndarray, r_ref_ohm: float = DEFAULT_R_REF_OHM, adc_max: int = ADC_MAX) -> np.ndarray:
    """Apparent taxel resistance (ohm, float32) from raw counts: R = R_ref (adc_max / adc - 1).

    Inverse of the divider ADC = adc_max R_ref / (R_ref + R); counts are clipped to
    [1, adc_max] so an open taxel reads as a large finite value, not infinity. The result
    includes multiplexer resistance and passive-matrix ghosting, as the real patch does.
    """
    a = np.clip(np.asarray(adc, dtype=np.float64), 1.0, float(adc_max))
    return (r_ref_ohm * (adc_max / a - 1.0)).astype(np.float32)


def resistance_to_adc(r_ohm: np.ndarray, r_ref_ohm: float = DEFAULT_R_REF_OHM, adc_max: int = ADC_MAX) -> np.ndarray:
    """Ideal single-taxel divider (no matrix, no noise): round(adc_max R_ref / (R_ref + R))."""
    r = np.asarray(r_ohm, dtype=np.float64)
    return np.clip(np.rint(adc_max * r_ref_ohm / (r_ref_ohm + r)), 0, adc_max).astype(np.uint16)


def baseline_r0(rest_adc: np.ndarray, r_ref_ohm: float = DEFAULT_R_REF_OHM) -> np.ndarray:
    """[H, W] per-channel rest baseline R0 (ohm): median resistance over rest frames [T, H, W]."""
    if rest_adc.ndim != 3:
        raise TactoflowError(f"rest frames have shape {rest_adc.shape}; expected [T, H, W]")
    return np.median(adc_to_resistance(rest_adc, r_ref_ohm), axis=0).astype(np.float32)


def relative_resistance(adc: np.ndarray, r0: np.ndarray, r_ref_ohm: float = DEFAULT_R_REF_OHM) -> np.ndarray:
    """[..., H, W] R / R0 - 1 (the paper normalises each channel by its resting value)."""
    return (adc_to_resistance(adc, r_ref_ohm) / r0 - 1.0).astype(np.float32)


# --- the model -----------------------------------------------------------------------------


@dataclass
class SensorState:
    """What a patch remembers between calls of :meth:`SensorModel.simulate` (streaming):
    hysteresis branch, creep, drift wander, the noise generator and the clock origin."""

    rng: np.random.Generator
    t0: float  # s, the time drift is measured from
    last_t: float | None = None  # s, the last sample time processed
    play: np.ndarray | None = None  # [H, W] play-operator output (ln P)
    creep: np.ndarray | None = None  # [H, W] ln R creep
    ou: np.ndarray | None = None  # [H, W] ln R Ornstein-Uhlenbeck wander
    frames: int = field(default=0)


class SensorModel:
    """One physical patch: per-channel spreads drawn once from ``seed``; :meth:`simulate`
    runs a recording through it (state: hysteresis, creep and drift carry across frames)."""

    def __init__(self, params: SensorParams | None = None, seed: int = 0, shape: tuple[int, int] = (10, 10)):
        if not 0 <= seed < 2**32:
            raise TactoflowError(f"seed={seed} is out of range; use 0..2**32-1")
        self.p = p = params or SensorParams()
        self.seed = seed
        rng = np.random.default_rng([seed, 0x5E75])
        self.shape = shape
        self.preload = p.preload_kpa * np.exp(p.preload_spread * rng.standard_normal(shape))  # [H, W]
        self.gain = np.exp(p.gain_spread * rng.standard_normal(shape))  # [H, W]
        self.drift_rate = p.drift_ln_per_min / 60.0 * rng.standard_normal(shape)  # ln R per s
        self._noise_seed = int(rng.integers(2**31))
        self.profiles = None
        if p.shear_lag_mm > 0:
            uv = taxel_offsets()  # [H, W, 2] mm
            if shape != uv.shape[:2]:
                raise TactoflowError(f"shear_lag_mm > 0 needs the {uv.shape[:2]} patch layout, not {shape}")
            self.profiles = shear_lag_profiles(p.shear_lag_mm, p.directions, uv, PATCH_SIZE_MM / 2)

    def crossing_resistance_ohm(
        self,
        strain: np.ndarray,  # [T, H, W, 2, 2]
        curvature: np.ndarray,  # [T, H, W, 2, 2]
        pressure_kpa: np.ndarray,  # [T, H, W]
        times: np.ndarray,  # [T] s
        rng: np.random.Generator | None = None,
        state: SensorState | None = None,
    ) -> np.ndarray:  # [T, H, W] ohm
        p = self.p
        if state is not None:
            rng = state.rng
        rng = rng or np.random.default_rng(self._noise_seed)
        pe = effective_pressure_kpa(p, strain, curvature, pressure_kpa, self.preload, self.profiles)  # [T, H, W]
        lp = np.log(pe + 1e-3)
        play = play_operator(lp, p.hysteresis_ln, None if state is None else state.play)
        lp = (1 - p.hysteresis_mix) * lp + p.hysteresis_mix * play
        # creep: ln R relaxes (first order, tau) by creep_ln per unit ln(P / preload)
        first = times[0] if state is None or state.last_t is None else state.last_t
        dt = np.diff(times, prepend=first)
        target = -p.creep_ln * (lp - np.log(self.preload + 1e-3))
        creep = np.empty_like(lp)
        c = np.zeros(self.shape) if state is None or state.creep is None else state.creep
        for t in range(lp.shape[0]):
            a = 1.0 - np.exp(-dt[t] / p.creep_tau_s)
            c = c + a * (target[t] - c)
            creep[t] = c
        # drift: linear per-channel rate + OU wander
        ou = np.empty_like(lp)
        o = np.zeros(self.shape) if state is None or state.ou is None else state.ou
        for t in range(lp.shape[0]):
            phi = np.exp(-dt[t] / p.drift_ou_tau_s)
            o = phi * o + p.drift_ou_ln * np.sqrt(1 - phi**2) * rng.standard_normal(self.shape)
            ou[t] = o
        t_origin = times[0] if state is None else state.t0
        drift = self.drift_rate * (times - t_origin)[:, None, None] + ou
        if state is not None:
            state.play, state.creep, state.ou = play[-1].copy(), c.copy(), o.copy()
            state.last_t = float(times[-1])
            state.frames += int(times.shape[0])
        R = velostat_resistance_ohm(p, np.exp(lp))
        lnR = (
            np.log(R)
            + strain_log_factor(p, strain)
            + creep
            + drift
            + np.log(self.gain)
            + p.contact_noise_ln * rng.standard_normal(lp.shape)
        )
        return np.exp(lnR)

    def simulate(
        self,
        strain: np.ndarray,  # [T, H, W, 2, 2] Green-Lagrange, patch frame
        curvature: np.ndarray,  # [T, H, W, 2, 2] 1/mm, convex positive
        pressure_kpa: np.ndarray,  # [T, H, W]
        times: np.ndarray,  # [T] s
        state: SensorState | None = None,
    ) -> np.ndarray:  # [T, H, W] uint16
        """Raw ADC frames, exactly as the ESP32 firmware sends them.

        Without ``state`` each call is an independent recording (same seed, same noise).
        With a :meth:`new_state`, successive calls continue one recording: hysteresis,
        creep, drift and the noise stream carry over (the demo source streams this way).
        """
        T = times.shape[0]
        for name, arr, tail in (("strain", strain, (2, 2)), ("curvature", curvature, (2, 2)), ("pressure", pressure_kpa, ())):
            if arr.shape != (T, *self.shape, *tail):
                raise TactoflowError(f"sensor input {name} has shape {arr.shape}; expected {(T, *self.shape, *tail)}")
        rng = np.random.default_rng(self._noise_seed) if state is None else state.rng
        R = self.crossing_resistance_ohm(strain, curvature, pressure_kpa, times, rng, state)
        v = matrix_readout_v(self.p, R)
        v = v + self.p.adc_noise_lsb * self.p.vcc_v / ADC_MAX * rng.standard_normal(v.shape)
        return quantise(self.p, v)

    def new_state(self, t0: float = 0.0) -> SensorState:
        """A fresh streaming state for :meth:`simulate` (clock origin ``t0`` s)."""
        return SensorState(rng=np.random.default_rng(self._noise_seed), t0=float(t0))
