"""The paper's everyday-object proof of concept: a wallet pressed by a fingertip, with
the patch on its face (paper, Discussion and Fig. 7: pressure-induced deformation).

Mechanics: the wallet's top skin (leather + the patch laminate) is a Kirchhoff plate of
bending stiffness D on a Winkler foundation of stiffness k (the compressible stack of
leather folds, cards and notes), resting on a rigid table; a rigid spherical fingertip
indents it. Contact is the linear complementarity problem

    (D lap^2 + k) w = p,   w >= f,   p >= 0,   p (w - f) = 0,

with w the downward deflection, f the fingertip's depth profile and p the contact
pressure, solved by a primal-dual active set on a finite-difference grid (Hintermueller,
Ito & Kunisch 2002). Points inside the slab move down by ``w * height / thickness`` (the
foundation compresses uniformly through the thickness, the bottom stays on the table).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from tactoflow.errors import TactoflowError
from tactoflow.sim.sensor import SensorModel
from tactoflow.sim.sequence import H, PATCH_SIZE_MM, W, PatchPose, Sequence, actuation_schedule, sample_times, taxel_offsets
from tactoflow.sim.surface import fields_from_stencil, stencil_uv


@dataclass(frozen=True, kw_only=True)
class WalletParams:
    """Wallet and fingertip constants (mm, N, MPa). See docs/sensor_model.md section 7."""

    length_mm: float = 110.0
    width_mm: float = 90.0
    thickness_mm: float = 12.0
    skin_youngs_mpa: float = 50.0  # leather, tens of MPa
    skin_thickness_mm: float = 1.2
    skin_poisson: float = 0.4
    foundation_youngs_mpa: float = 0.3  # the compressible stack, through its thickness
    finger_radius_mm: float = 8.0  # adult fingertip pad
    max_indent_mm: float = 3.0
    press_uv_mm: tuple[float, float] = (4.0, -3.0)  # press point on the patch (u, v) from its centre
    grid_mm: float = 1.0
    window_mm: float = 64.0  # solved window around the press point (w = 0 beyond)

    @property
    def bending_nmm(self) -> float:
        return self.skin_youngs_mpa * self.skin_thickness_mm**3 / (12.0 * (1.0 - self.skin_poisson**2))

    @property
    def foundation_n_mm3(self) -> float:
        return self.foundation_youngs_mpa / self.thickness_mm


class PlateContact:
    """Plate-on-foundation contact with a rigid sphere on an n x n grid (w = 0 outside)."""

    def __init__(self, p: WalletParams, centre_xz: np.ndarray):
        self.p = p
        h = p.grid_mm
        n = int(round(p.window_mm / h)) + 1
        self.n, self.h = n, h
        self.x = centre_xz[0] + (np.arange(n) - (n - 1) / 2) * h  # [n]
        self.z = centre_xz[1] + (np.arange(n) - (n - 1) / 2) * h
        e = np.ones(n)
        d2 = sp.diags([e[:-1], -2 * e, e[:-1]], [-1, 0, 1]) / h**2  # Dirichlet 1D second difference
        I = sp.identity(n)
        lap = sp.kron(d2, I) + sp.kron(I, d2)  # [n*n, n*n], index = ix * n + iz
        self.A = (p.bending_nmm * (lap @ lap) + p.foundation_n_mm3 * sp.identity(n * n)).tocsr()
        X, Z = np.meshgrid(self.x, self.z, indexing="ij")
        self.r2 = ((X - centre_xz[0]) ** 2 + (Z - centre_xz[1]) ** 2).ravel()
        self.active = np.zeros(n * n, bool)
        self._G: np.ndarray | None = None

    def profile(self, indent_mm: float) -> np.ndarray:
        """[n*n] depth of the fingertip surface below the undeformed top face (mm)."""
        R = self.p.finger_radius_mm
        cap = R - np.sqrt(np.maximum(R * R - self.r2, 0.0))
        cap[self.r2 >= R * R] = R * 10.0  # beyond the sphere's silhouette: never in contact
        return indent_mm - cap

    def _green(self) -> np.ndarray:
        """[n*n, Nc] deflection under a unit nodal force at each candidate contact node
        (columns of A^-1): contact then needs only small dense solves (a Schur complement)."""
        if self._G is None:
            R = self.p.finger_radius_mm
            self.cand = np.flatnonzero(self.r2 < R * R)
            E = np.zeros((self.n * self.n, self.cand.size))
            E[self.cand, np.arange(self.cand.size)] = 1.0
            self._G = splu(self.A.tocsc()).solve(E)
        return self._G

    def solve(self, indent_mm: float, max_iter: int = 60) -> tuple[np.ndarray, np.ndarray]:
        """Deflection w [n, n] (mm, down) and contact pressure p [n, n] (MPa) at one indentation.

        Primal-dual active set over the candidate nodes under the fingertip: on the active
        set C, w = f and the nodal pressures solve G_CC p_C = f_C (G = A^-1 restricted)."""
        N = self.n * self.n
        if indent_mm <= 0:
            self.active[:] = False
            return np.zeros((self.n, self.n)), np.zeros((self.n, self.n))
        G = self._green()
        f = self.profile(indent_mm)[self.cand]  # [Nc]
        act = self.active[self.cand].copy()
        if not act.any():
            act = f > 0
        pc = np.zeros(self.cand.size)
        for _ in range(max_iter):
            pc = np.zeros(self.cand.size)
            if act.any():
                Gcc = G[self.cand[act]][:, act]
                pc[act] = np.linalg.solve(Gcc, f[act])
            wc = G[self.cand] @ pc
            new = (act & (pc >= 0)) | (~act & (wc < f - 1e-9))
            if np.array_equal(new, act):
                break
            act = new
        else:
            raise TactoflowError(f"fingertip contact did not converge at {indent_mm:.2f} mm; lower max_indent_mm")
        self.active[:] = False
        self.active[self.cand[act]] = True
        w = G @ pc  # [N]
        pr = np.zeros(N)
        pr[self.cand] = np.maximum(pc, 0.0) / self.h**2  # nodal force -> pressure (MPa)
        return w.reshape(self.n, self.n), pr.reshape(self.n, self.n)

    def sample(self, field: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Bilinear field [n, n] at world (x, z) [...] (0 outside the window)."""
        fx = (x - self.x[0]) / self.h
        fz = (z - self.z[0]) / self.h
        inside = (fx >= 0) & (fx <= self.n - 1) & (fz >= 0) & (fz <= self.n - 1)
        fx = np.clip(fx, 0, self.n - 1 - 1e-9)
        fz = np.clip(fz, 0, self.n - 1 - 1e-9)
        i, k = np.floor(fx).astype(int), np.floor(fz).astype(int)
        a, b = fx - i, fz - k
        v = (field[i, k] * (1 - a) * (1 - b) + field[i + 1, k] * a * (1 - b)
             + field[i, k + 1] * (1 - a) * b + field[i + 1, k + 1] * a * b)
        return np.where(inside, v, 0.0)


def wallet_sequence(
    points: np.ndarray | None = None,  # [N, 3] canonical points in the slab (mm)
    *,
    mesh=None,  # the rest slab trimesh (default: tactoflow.sim.bodies.wallet_slab)
    n_points: int = 20_000,
    key_poses: int = 20,
    between: int = 8,
    seed: int = 0,
    rate_hz: float = 200.0,
    sensor: SensorModel | None = None,
    params: WalletParams | None = None,
    sweep: str = "up",
    noise_key: int | None = None,
) -> Sequence:
    """A fingertip pressing the patch on a wallet's face, 0 -> ``max_indent_mm`` through
    ``key_poses`` key poses (frames between them are solved too: contact is cheap).

    Slab: x along its length, y up (top face y = thickness carries the patch, centred),
    z across. Patch axes: u = +x, v = -z, normal +y.
    """
    from tactoflow.sim.bodies import wallet_slab
    from tactoflow.sim.scenes import FIDUCIAL_UV, REST_FRAMES, _check_seed, _sensor_frames

    _check_seed(seed)
    p = params or WalletParams()
    if not 0.0 < p.max_indent_mm <= 0.5 * p.thickness_mm:
        raise TactoflowError(f"max_indent_mm={p.max_indent_mm} is out of range; use 0..{0.5 * p.thickness_mm:g} mm (half the slab)")
    if min(p.length_mm, p.width_mm) < PATCH_SIZE_MM + 10:
        raise TactoflowError(f"wallet {p.length_mm} x {p.width_mm} mm is too small for the 30 mm patch; use >= 40 mm sides")
    mesh = mesh if mesh is not None else wallet_slab(p.length_mm, p.width_mm, p.thickness_mm)
    if points is None:
        import trimesh

        pts0, _ = trimesh.sample.sample_surface(mesh, n_points, seed=int(seed) % (2**31))
        points = pts0.astype(np.float32)
    points = np.asarray(points, np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise TactoflowError(f"canonical points have shape {points.shape}; expected [N, 3]")
    top = p.thickness_mm
    u_ax, v_ax, n_ax = np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), np.array([0, 1.0, 0])
    centre = np.array([0.0, top, 0.0])

    def on_top(uv):  # [..., 2] patch coordinates -> world [..., 3] on the rest top face
        return centre + uv[..., :1] * u_ax + uv[..., 1:2] * v_ax

    press_xz = on_top(np.asarray(p.press_uv_mm, np.float64))[[0, 2]]
    plate = PlateContact(p, press_xz)
    act, key_idx, is_key = actuation_schedule(key_poses, between, sweep)
    T = act.size
    times = sample_times(T, rate_hz)
    hst = 1.5
    st_uv = stencil_uv(hst)  # [H, W, 3, 3, 2]
    st0 = on_top(st_uv)  # [H, W, 3, 3, 3]
    tax0 = on_top(taxel_offsets())  # [H, W, 3]
    fid0 = on_top(FIDUCIAL_UV)  # [4, 3]
    X0 = np.asarray(mesh.vertices, np.float64)
    cl_x = np.linspace(-p.length_mm / 2, p.length_mm / 2, 56)
    cl0 = np.stack([cl_x, np.full_like(cl_x, top), np.full_like(cl_x, press_xz[1])], -1)  # [M, 3]

    def moved(P, w):  # P [..., 3] rest points -> deformed (down by w * y / thickness)
        d = plate.sample(w, P[..., 0], P[..., 2]) * np.clip(P[..., 1] / top, 0.0, 1.0)
        out = np.array(P, np.float64, copy=True)
        out[..., 1] -= d
        return out

    pts = np.empty((T, points.shape[0], 3), np.float32)
    verts = np.empty((T, X0.shape[0], 3), np.float32)
    st_def = np.empty((T, *st0.shape))
    tax = np.empty((T, H, W, 3), np.float32)
    fid = np.empty((T, 4, 3), np.float32)
    cl = np.empty((T, cl0.shape[0], 3), np.float32)
    press = np.empty((T, H, W), np.float32)
    force = np.empty(T, np.float32)
    depth = np.empty(T, np.float32)
    # taxel pressure: nodal contact pressure averaged over a 3 x 3 mm taxel footprint
    box = (np.arange(-1, 2) * 1.0)
    fu, fv = np.meshgrid(box, box)
    foot = taxel_offsets()[:, :, None, :] + np.stack([fu.ravel(), fv.ravel()], -1)[None, None]  # [H, W, 9, 2]
    foot_w = on_top(foot)
    for t in range(T):
        w, pr = plate.solve(float(act[t]) * p.max_indent_mm)
        pts[t] = moved(points, w)
        verts[t] = moved(X0, w)
        st_def[t] = moved(st0, w)
        tax[t] = moved(tax0, w)
        fid[t] = moved(fid0, w)
        cl[t] = moved(cl0, w)
        press[t] = 1000.0 * plate.sample(pr, foot_w[..., 0], foot_w[..., 2]).mean(-1)  # MPa -> kPa
        force[t] = float(pr.sum() * plate.h**2)
        depth[t] = float(w.max())
    strain, curv, _ = fields_from_stencil(st_def, np.broadcast_to(st0, st_def.shape), hst)
    sensor = sensor or SensorModel(seed=seed)
    adc, rest_adc = _sensor_frames(sensor, strain, curv, press, times, REST_FRAMES, rest_index=0, noise_key=noise_key)
    patch = PatchPose(
        centre=centre.astype(np.float32), normal=n_ax.astype(np.float32), u=u_ax.astype(np.float32),
        v=v_ax.astype(np.float32), taxels=tax0.astype(np.float32), fiducials=fid0.astype(np.float32),
    )
    zeros = np.zeros(T, np.float32)
    return Sequence(
        name="wallet/press",
        object="wallet",
        motion="press",
        orientation_deg=0.0,
        times=times,
        actuation=act,
        key_pose=key_idx,
        is_key=is_key,
        canonical_points=points,
        points=pts,
        mesh_vertices=verts,
        mesh_faces=np.asarray(mesh.faces, np.int32),
        centreline=cl,
        patch=patch,
        taxels=tax,
        fiducials=fid,
        strain=strain,
        curvature=curv,
        pressure=press,
        adc=adc,
        bend_angle_deg=zeros,
        twist_angle_deg=zeros,
        rest_adc=rest_adc,
        meta={
            "units": "mm, s, kPa, 1/mm, N",
            "seed": int(seed),
            "mesh": "procedural:wallet",
            "indent_mm": (act * p.max_indent_mm).tolist(),
            "force_n": force.tolist(),
            "max_deflection_mm": depth.tolist(),
            "press_xz_mm": press_xz.tolist(),
            "wallet": {k: getattr(p, k) for k in p.__dataclass_fields__},
            "sensor": sensor.p.to_dict(),
            "split": "test (everyday object)",
        },
    )


def flat_press_recording(path, sensor, press_kpa: float = 1.0, *, rest_frames: int = 40, press_frames: int = 40,
                         rate_hz: float = 200.0, patch_id: int = 0, meta: dict | None = None) -> int:
    """The equilibration press (docs/sensor_path.md, "Equilibration"): the patch lying flat, ``rest_frames``
    at rest, then ``press_frames`` under ``press_kpa`` on every taxel (a flat plate with a weight on it), as
    raw ADC frames on one ``raw`` topic, the way a live patch records it. Returns the frames written."""
    from tactoflow.messages import RawFrame
    from tactoflow.recording import Recorder

    if not (np.isfinite(press_kpa) and 0.0 < press_kpa <= 100.0):
        raise TactoflowError(f"press {press_kpa} kPa is out of range; give 0 < KPA <= 100 (a light plate: 1)")
    T, (nh, nw) = rest_frames + press_frames, sensor.shape
    zero = np.zeros((T, nh, nw, 2, 2))
    kpa = np.concatenate([np.zeros((rest_frames, nh, nw)), np.full((press_frames, nh, nw), float(press_kpa))])
    adc = sensor.simulate(zero, zero, kpa, np.arange(T) / float(rate_hz))
    rec = Recorder(path, metadata={"source": "tactoflow sim flat-press", "rest_frames": rest_frames,
                                   "press_kpa": f"{press_kpa:g}", **(meta or {})})
    rec.add_topic("raw", RawFrame)
    period_ns = int(round(1e9 / rate_hz))
    for i, a in enumerate(adc):
        t = (i + 1) * period_ns
        msg = RawFrame(patch_id=patch_id, seq=i, device_time_us=t // 1000, host_time_ns=t, adc=a)
        rec.write("raw", msg.encode(), t, t)
    rec.close()
    return T
