"""The ``continuation`` propagator: constant-strain continuation of the cage along the body.

The cage covers the patch; an elongated soft robot extends far beyond it. IDW and
trilinear propagation can only translate the unsensed body with the cage's boundary, and
``boundary_rigid`` rotates it by the boundary's rotation, so a bend of the sensed section
never grows along the rest of the body. A soft bending or twisting actuator is, to first
order, a rod of constant curvature and twist (the piecewise-constant-curvature model of
soft-robot kinematics). This propagator makes that the structural prior:

1. Inside the cage: the inner linear propagator (IDW by default, the paper's), unchanged.
2. Along the body axis (``axis: auto``: the bound points' principal axis in the cage plane,
   at whatever angle the patch was mounted to the body, taken as the cage's x or y axis
   within SNAP_DEG), the Gaussians inside the cage are grouped in overlapping slabs, one per
   cage node plane across the axis (+- one node spacing; across an oblique axis, planes a
   node spacing apart, and only where the body's whole cross-section lies in the cage). Each
   frame, the inner propagator's weights move them (``slabs: inner``, the default) and a rigid
   fit (Kabsch) of each slab gives that cross-section's motion: a frame on the body axis.
   Fitting the Gaussians, not the cage nodes, keeps the measured rotation what the cage does
   to the body: nodes outside the body carry only the label solver's regularised guesses.
   Cage labels, and so trained deformers, are least-squares fits of the body's motion through
   the inner IDW (``tactoflow labels``), which the slabs therefore read through it: fed
   ground-truth labels of the simulated test robots, the bending and twisting errors fall
   from 3.4 / 4.0 deg (trilinear reading) to 0.9 / 1.4 deg (docs/training.md, "The slabs read
   through the labels' own IDW"). In the rigid fit each slab rests at ``W X``: the IDW weights
   of its Gaussians times the cage's rest node positions, not the points themselves. ``W (X +
   dc) = A W X + b`` for any affine node motion ``A x + b``, so a rigid cage still moves the
   body exactly rigidly. ``slabs: trilinear`` (also exact for affine node motions) is the
   reading before 2026-12-24.
3. Between consecutive slabs the motion is interpolated on SE(3) (``exp(s log(F_k^-1
   F_k+1))``); beyond the end slabs it is continued at the strain (curvature, twist and
   stretch per mm, an se(3) vector) measured over the last ``span`` slabs:
   ``F(x) = F_end exp((x - x_end) xi_end)``.
4. Every Gaussian outside the cage moves rigidly with the frame at its axial coordinate,
   keeping its lateral and normal offset from the axis (cross-sections stay rigid).
5. Given rates (``propagate(strain=...)``, a deformer's strain readout) replace the cage's past
   its end slabs (``carry="ends"``), or along the whole body (``carry="body"``): the slab frames
   are rebuilt from the middle slab outward, every segment at the given bending and twist rates
   and the cage's own stretch and shear (``shear="none"``: no lateral or normal shear, so the slab
   frames' origins, on the patch's side of the body's own axis, stay on an unsheared line), so the
   cage's twist inside the patch no longer adds to the rates' over the rest; the Gaussians inside
   the cage keep what the inner propagator does to them relative to their slab's frame (moved by
   each slab's change of frame, blended between the two slabs around them), so they meet the
   outside ones.

The outside Gaussians read a per-frame table of these frames every LUT_STEP_MM (0.05 mm) along
the axis (20 per mm: ~2,400 SE(3) exponentials, scipy's RigidTransform, for a 120 mm body),
however many Gaussians there are. A cage deformed by an exact circular arc or a uniform twist
is continued to within 0.5 mm 42 mm past the cage's end (tests/test_geometry_continuation.py);
a cage at rest moves nothing; a rigid motion of the cage moves the body rigidly.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.spatial.transform import RigidTransform  # scipy >= 1.16

from tactoflow.errors import TactoflowError
from tactoflow.geometry.binding import check_displacements
from tactoflow.geometry.cage import Cage
from tactoflow.geometry.rotations import kabsch

__all__ = ["ContinuationPropagator", "LUT_STEP_MM", "end_rates"]

#: components of an se(3) strain (rotation vector first, in the axial frame: along, lateral, normal)
#: that are the twist rate (about the body's axis) and the bending rate (about its lateral axis)
TWIST, BEND = 0, 1
#: the translation part's lateral and normal components: the shear (the axis leaving its cross-sections' normal)
SHEAR = slice(4, 6)


def end_rates(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Strains [T, S + 1, 6] (``cage_frames`` / ``body_frames``) -> (bending rate, twist rate) [T] (1 / mm)
    carried past the cage: the mean of its two ends' strains."""
    ends = np.asarray(xi)[:, -2:]  # the strain carried past the low end, and past the high end
    return ends[..., BEND].mean(1), ends[..., TWIST].mean(1)

#: axial spacing of the per-frame table of cross-section frames the outside Gaussians read
LUT_STEP_MM = 0.05


def _exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """se(3) exponential coordinates xi [..., 6] = (rotation vector, translation part) -> (R [..., 3, 3], t [..., 3])."""
    m = RigidTransform.from_exp_coords(xi.reshape(-1, 6)).as_matrix().reshape(*xi.shape[:-1], 4, 4)
    return m[..., :3, :3], m[..., :3, 3]


def _log(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(R [..., 3, 3], t [..., 3]) -> exponential coordinates [..., 6], the inverse of :func:`_exp`."""
    m = np.zeros(R.shape[:-2] + (4, 4))
    m[..., :3, :3], m[..., :3, 3], m[..., 3, 3] = R, t, 1.0
    return RigidTransform.from_matrix(m.reshape(-1, 4, 4)).as_exp_coords().reshape(*R.shape[:-2], 6)


#: a body whose in-plane principal axis lies within this of a cage axis is taken along that axis
SNAP_DEG = 5.0
#: below this ratio of in-plane principal extents (standard deviations) a body has no axis of its own
ELONGATED = 1.5


def _axis_angle_deg(local: np.ndarray, cage: Cage) -> float:
    """The body's axis in the cage plane, degrees from cage-local x in [0, 180): the principal
    axis of the bound points' in-plane coordinates, taken as the cage axis (0 or 90) when
    within SNAP_DEG of one. A body not elongated in the plane (a sheet) gets the cage axis it
    extends furthest beyond the cage along."""
    xy = local[:, :2] - local[:, :2].mean(0)
    evals, evecs = np.linalg.eigh(xy.T @ xy / max(len(xy), 1))
    if evals[1] > ELONGATED**2 * max(evals[0], 1e-12):
        ang = float(np.degrees(np.arctan2(evecs[1, 1], evecs[0, 1]))) % 180.0
        for axis_deg in (0.0, 90.0, 180.0):
            if abs(ang - axis_deg) <= SNAP_DEG:
                return axis_deg % 180.0
        return ang
    beyond = [max(0.0, local[:, a].max() - cage.hi[a]) + max(0.0, cage.lo[a] - local[:, a].min()) for a in (0, 1)]
    return 0.0 if beyond[0] >= beyond[1] else 90.0


class ContinuationPropagator:
    """Inner linear propagator inside the cage; outside, constant-strain continuation along the body.

    ``axis``: "auto" (the bound points' principal axis in the cage plane, any angle;
    ``axis_angle_deg`` after bind), "x" or "y" (cage-local). ``span``: slabs (node spacings) over which
    the end strain is measured, at least 1 (fewer slabs than that: all of them).
    ``inner``: "idw" or "trilinear"; ``k``, ``eps``: IDW's. ``min_points``: Gaussians a
    slab needs for its rigid fit (slabs with fewer are skipped). ``slabs``: how the slabs move
    with the cage, "inner" (through the inner propagator's weights, as cage labels are fitted)
    or "trilinear" (module docstring, step 2). ``carry``: where rates given to :meth:`propagate`
    take over, "ends" (past the cage's end slabs) or "body" (module docstring, step 5). ``shear``: the
    lateral and normal shear of the strains those rates set, "cage" (the cage's own) or "none" (an
    no lateral or normal shear there: a twist then turns the body about the line of the slab frames' origins,
    the mean of the Gaussians inside the cage; without rates the cage keeps its own).
    """

    name = "continuation"

    def __init__(self, axis: Literal["auto", "x", "y"] = "auto", span: int = 7,
                 inner: Literal["idw", "trilinear"] = "idw", k: int = 8, eps: float = 1e-6,
                 min_points: int = 6, slabs: Literal["inner", "trilinear"] = "inner",
                 carry: Literal["ends", "body"] = "ends", shear: Literal["cage", "none"] = "cage") -> None:
        from tactoflow.geometry.propagators import IDWPropagator, TrilinearPropagator

        if axis not in ("auto", "x", "y"):
            raise TactoflowError(f"continuation axis={axis!r}; use 'auto', 'x' or 'y'")
        if int(span) != span or span < 1:
            raise TactoflowError(f"continuation span={span}; pass a positive integer (node spacings)")
        if inner not in ("idw", "trilinear"):
            raise TactoflowError(f"continuation inner={inner!r}; use 'idw' or 'trilinear'")
        if int(min_points) != min_points or min_points < 3:
            raise TactoflowError(f"continuation min_points={min_points}; a rigid fit needs at least 3")
        if slabs not in ("inner", "trilinear"):
            raise TactoflowError(f"continuation slabs={slabs!r}; use 'inner' (cages fitted through the inner "
                                 "propagator, as labels and trained deformers are) or 'trilinear' (the reading before 2026-12-24)")
        if carry not in ("ends", "body"):
            raise TactoflowError(f"continuation carry={carry!r}; use 'ends' (given rates past the cage's ends) or "
                                 "'body' (given rates along the whole body, from the cage's middle slab)")
        if shear not in ("cage", "none"):
            raise TactoflowError(f"continuation shear={shear!r}; use 'cage' (the cage's own shear where rates are given) "
                                 "or 'none' (no shear there)")
        self.axis, self.span, self.min_points, self.slabs, self.carry = axis, int(span), int(min_points), slabs, carry
        self.shear = shear
        self.inner = IDWPropagator(k=k, eps=eps) if inner == "idw" else TrilinearPropagator()
        self.cage: Cage | None = None
        self.n = 0
        self.outside = np.zeros(0, np.int64)

    # the linear part, as the other propagators expose it
    @property
    def binding(self):
        return self.inner.binding

    @property
    def grad(self):
        return self.inner.grad

    def bind(self, points: np.ndarray, cage: Cage, *, gradients: bool = False) -> "ContinuationPropagator":
        self.inner.bind(points, cage, gradients=gradients)
        self.cage, self.n = cage, self.inner.n
        pts = np.asarray(points, np.float64)
        local = cage.to_local(pts)
        nx, ny, _ = (int(s) for s in cage.shape)
        self.axis_angle_deg = _axis_angle_deg(local, cage) if self.axis == "auto" else (0.0 if self.axis == "x" else 90.0)
        a = {0.0: 0, 90.0: 1}.get(self.axis_angle_deg)
        self.axis_index = a  # 0 / 1: along cage-local x / y; None: an oblique body
        # axial frame: a proper rotation taking cage-local coordinates to (along, lateral, normal)
        c, s = np.cos(np.radians(self.axis_angle_deg)), np.sin(np.radians(self.axis_angle_deg))
        self._axial = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        if a is not None:
            self._axial = np.rint(self._axial)  # exact for the two cage axes
        p_ax = local @ self._axial.T  # [N, 3]
        inside = cage.contains(pts)
        self.outside = np.flatnonzero(~inside)
        self._xs = np.zeros(0)
        if not len(self.outside):
            return self
        # slabs: one per node plane across the axis, +- one spacing, of the Gaussians inside the cage
        if a is not None:  # node planes across the axis
            n_along = (nx, ny)[a]
            lo, hi = (cage.lo @ self._axial.T)[0], (cage.hi @ self._axial.T)[0]
            lo, hi = min(lo, hi), max(lo, hi)
        else:  # planes across the oblique axis, a node spacing apart, over the cage's extent along it
            corners = np.array([[x, y, 0.0] for x in (cage.lo[0], cage.hi[0]) for y in (cage.lo[1], cage.hi[1])])
            along = corners @ self._axial[0]
            lo, hi = along.min(), along.max()
            n_along = int(np.ceil((hi - lo) / float(np.mean(cage.spacing[:2])))) + 1
        centres = np.linspace(lo, hi, n_along)
        h = (hi - lo) / max(n_along - 1, 1)
        idx_in = np.flatnonzero(inside)
        x_in = p_ax[idx_in, 0]
        members = [idx_in[np.abs(x_in - c) <= h + 1e-9] for c in centres]
        whole = np.ones(len(centres), bool)
        if a is None:  # an oblique body leaves the square cage through its sides: only whole cross-sections
            mid = np.abs(x_in - 0.5 * (lo + hi)) <= h
            lat = p_ax[idx_in[mid], 1]
            if lat.size:
                ends = np.array([[x, y, 0.0] for x in centres for y in (lat.min(), lat.max())])
                ends = (ends @ self._axial).reshape(len(centres), 2, 3)[..., :2]  # section ends, cage-local
                whole = np.all((ends >= cage.lo[:2] - 1e-6) & (ends <= cage.hi[:2] + 1e-6), axis=(1, 2))
        fit = [i for i, m in enumerate(members) if len(m) >= self.min_points
               and np.linalg.matrix_rank(p_ax[m] - p_ax[m].mean(0), tol=1e-6) >= 2]
        keep = [i for i in fit if whole[i]]
        if len(keep) < 2:  # a body too wide for a whole section across the cage: partial sections then
            keep = fit
        if len(keep) < 2:
            raise TactoflowError(f"continuation: only {len(keep)} slab(s) of the cage hold >= {self.min_points} "
                                 "Gaussians; the object must fill the cage along its axis (check the cage pose)")
        # each slab's axial coordinate is the mean of its Gaussians (the end slabs are one-sided)
        self._xs = np.array([p_ax[members[i], 0].mean() for i in keep])
        kmax = max(len(members[i]) for i in keep)
        self._slab_idx = np.zeros((len(keep), kmax), np.int64)
        self._slab_w = np.zeros((len(keep), kmax))
        for row, i in enumerate(keep):
            self._slab_idx[row, : len(members[i])] = members[i]
            self._slab_w[row, : len(members[i])] = 1.0
        self._ref = p_ax[idx_in].mean(0)  # common lateral / normal reference of the axis
        self._slab_rest = p_ax[self._slab_idx]  # [S, K, 3] the slabs' rest positions
        self._origins = np.stack([self._xs, np.full_like(self._xs, self._ref[1]),
                                  np.full_like(self._xs, self._ref[2])], 1)  # [S, 3] rest frame origins
        from tactoflow.geometry.binding import Binding
        from tactoflow.geometry.propagators import trilinear_binding

        flat = np.unique(self._slab_idx[self._slab_w > 0])
        self._slab_rows = np.searchsorted(flat, self._slab_idx)
        if self.slabs == "inner":  # as the inner propagator moves them: what a label fit matched to the body
            inner = self.inner.binding
            self._slab_binding = Binding(index=inner.index[flat], weight=inner.weight[flat], n_nodes=inner.n_nodes)
            # rest at the IDW-weighted mean of the nodes, W X, not at the points: W (X + dc) = A W X + b
            # for any affine motion A x + b of the nodes, so a rigid cage still moves the slabs rigidly
            centroid = self._slab_binding.matrix @ np.asarray(cage.nodes_local, np.float64)  # cage-local, float64
            self._slab_rest_cage = (centroid @ self._axial.T)[self._slab_rows]
        else:  # trilinear interpolation of the cage (exact for any affine motion of the nodes)
            self._slab_binding, _ = trilinear_binding(pts[flat], cage)
            self._slab_rest_cage = self._slab_rest
        self._span = min(self.span, len(self._xs) - 1)
        # outside points read a table of cross-section frames every LUT_STEP_MM along the axis:
        # per grid position, which slab frame k, the axial offset s from it and which strain
        xs, n_s = self._xs, len(self._xs)
        x = p_ax[self.outside, 0]
        g0 = np.floor(x.min() / LUT_STEP_MM)
        self._grid_idx = (np.rint(x / LUT_STEP_MM) - g0).astype(np.int64)  # [M]
        xg = (np.arange(int(self._grid_idx.max()) + 1) + g0) * LUT_STEP_MM  # [G] grid positions
        k = np.clip(np.searchsorted(xs, xg, side="right") - 1, 0, n_s - 2)
        below, above = xg < xs[0], xg > xs[-1]
        k = np.where(below, 0, np.where(above, n_s - 1, k))
        self._k, self._s = k, xg - xs[k]
        # strain ids: 0..S-2 the segments, S-1 the low end, S the high end
        self._strain_id = np.where(below, n_s - 1, np.where(above, n_s, k))
        q = p_ax[self.outside] - self._ref
        q[:, 0] = x - xg[self._grid_idx]  # within +-LUT_STEP_MM / 2 of its grid frame
        self._q = q  # [M, 3] offset from its grid frame's origin, in that frame at rest
        self._out_rest = p_ax[self.outside]  # [M, 3]
        # carry "body": the Gaussians inside the cage, their axial coordinates between which slabs
        self._inside = idx_in
        self._in_rest = p_ax[idx_in]
        ki = np.clip(np.searchsorted(xs, x_in, side="right") - 1, 0, n_s - 2)
        self._in_k, self._in_s = ki, np.clip((x_in - xs[ki]) / (xs[ki + 1] - xs[ki]), 0.0, 1.0)
        return self

    def cage_frames(self, dc_world: np.ndarray):
        """[T, C, 3] cage displacements (world) -> slab frames (R [T, S, 3, 3], origin [T, S, 3]) and
        strains [T, S + 1, 6], axial coordinates: what this propagator carries beyond the cage."""
        moved = self._slab_binding.propagate(dc_world.astype(np.float32))  # [T, U, 3]
        return self._slab_frames(moved[:, self._slab_rows], self._slab_rest_cage)

    def body_frames(self, disp_world: np.ndarray):
        """The bound Gaussians' own displacements [T, N, 3] (world mm) -> slab frames and strains, as
        :meth:`cage_frames` reads them from a cage: what a perfect cage would let this propagator read."""
        return self._slab_frames(np.asarray(disp_world)[:, self._slab_idx], self._slab_rest)

    def _slab_frames(self, d_world: np.ndarray, P: np.ndarray):
        """Displacements [T, S, K, 3] (world mm) of the slabs' points at rest P [S, K, 3] (axial) -> slab frames and strains."""
        d = (np.asarray(d_world, np.float64) @ self.cage.rotation) @ self._axial.T  # axial coordinates
        R, t = kabsch(np.broadcast_to(P, d.shape), P + d, self._slab_w)  # Q ~ R P + t
        c = np.einsum("tsij,sj->tsi", R, self._origins) + t  # deformed frame origins
        Rt = np.swapaxes(R[:, :-1], -1, -2)
        seg = _log(Rt @ R[:, 1:], np.einsum("tsij,tsj->tsi", Rt, c[:, 1:] - c[:, :-1])) / np.diff(self._xs)[None, :, None]
        n_s, m = len(self._xs), self._span

        def strain(i: int, j: int) -> np.ndarray:  # xi with F_j = F_i exp((x_j - x_i) xi)
            Rit = np.swapaxes(R[:, i], -1, -2)
            return _log(Rit @ R[:, j], np.einsum("tij,tj->ti", Rit, c[:, j] - c[:, i])) / (self._xs[j] - self._xs[i])

        xi = np.concatenate([seg, strain(m, 0)[:, None], strain(n_s - 1 - m, n_s - 1)[:, None]], 1)
        return R, c, xi

    def _body_frames(self, d: np.ndarray, strain: np.ndarray):
        """carry "body": the cage's slab frames (R, c) and the ones rebuilt from the middle slab outward, each
        segment at the given bending and twist rates and the cage's own stretch and shear, with their strains
        [T, S + 1, 6] (every segment's and end's rates set): ((Rc, cc), (R, c, xi))."""
        Rc, cc, xi = self.cage_frames(d)
        xi = xi.copy()
        self._take_rates(xi, strain)
        R, c = Rc.copy(), cc.copy()
        n_s, dx = len(self._xs), np.diff(self._xs)
        m = n_s // 2
        for k in range(m, n_s - 1):  # F_k+1 = F_k exp(dx_k xi_k)
            Re, te = _exp(dx[k] * xi[:, k])
            c[:, k + 1] = np.einsum("tij,tj->ti", R[:, k], te) + c[:, k]
            R[:, k + 1] = R[:, k] @ Re
        for k in range(m - 1, -1, -1):  # F_k = F_k+1 exp(-dx_k xi_k)
            Re, te = _exp(-dx[k] * xi[:, k])
            c[:, k] = np.einsum("tij,tj->ti", R[:, k + 1], te) + c[:, k + 1]
            R[:, k] = R[:, k + 1] @ Re
        return (Rc, cc), (R, c, xi)

    def _take_rates(self, xi: np.ndarray, strain: np.ndarray) -> None:
        """In place: strains xi [T, J, 6] where the given rates [T, 2] take over (bending and twist set;
        with ``shear="none"`` the lateral and normal shear dropped)."""
        xi[..., BEND] = strain[:, None, 0]
        xi[..., TWIST] = strain[:, None, 1]
        if self.shear == "none":
            xi[..., SHEAR] = 0.0

    def _outside_motion(self, dc_world: np.ndarray, strain: np.ndarray | None = None, frames=None) -> tuple[np.ndarray, np.ndarray]:
        """Deformed positions (axial coordinates) [T, M, 3] and rotations [T, M, 3, 3] of the outside points
        (``frames``: the slab frames and strains to continue, else the cage's with ``strain`` past its ends)."""
        R, c, xi = self.cage_frames(dc_world) if frames is None else frames
        if strain is not None and frames is None:  # the rates carried past both ends, as given, instead of the cage's
            xi = xi.copy()
            self._take_rates(xi[:, -2:], strain)
        Re, te = _exp(self._s[None, :, None] * xi[:, self._strain_id])  # [T, G, 3, 3], [T, G, 3]
        Rk = R[:, self._k]
        Rg = Rk @ Re  # the grid's frames
        cg = np.einsum("tgij,tgj->tgi", Rk, te) + c[:, self._k]
        Rm = Rg[:, self._grid_idx]  # [T, M, 3, 3]
        new = np.einsum("tmij,tmj->tmi", Rm, self._q[None]) + cg[:, self._grid_idx]
        return new, Rm

    def propagate(self, dc: np.ndarray, *, base: np.ndarray | None = None, out: np.ndarray | None = None,
                  strain: np.ndarray | None = None) -> np.ndarray:
        """dc [C, 3] or [T, C, 3] world mm -> dp (or base + dp) [N, 3] / [T, N, 3] float32.

        ``strain`` [2] or [T, 2] (1 / mm): the bending rate (about the body's lateral axis) and the
        twist rate (about its axis) to carry past both ends of the cage, in place of the ones the
        slabs read from it (:func:`end_rates` of :meth:`cage_frames`); the
        cage still moves the slabs themselves. With ``carry="body"`` they set every slab's frame
        instead, from the middle one outward (module docstring, step 5). None: the cage's own."""
        if self.cage is None:
            raise TactoflowError("continuation propagator: call bind(points, cage) before propagate()")
        d, batched = check_displacements(dc, self.cage.n_nodes)
        if strain is not None:
            strain = np.asarray(strain, np.float64).reshape(-1, 2) if np.size(strain) else np.zeros((0, 2))
            if strain.shape[0] not in (1, d.shape[0]) or not np.all(np.isfinite(strain)):
                raise TactoflowError(f"continuation propagator: strain must be 2 finite rates (bend, twist; 1/mm) per "
                                     f"frame for {d.shape[0]} frame(s); got shape {np.shape(strain)}")
            strain = np.broadcast_to(strain, (d.shape[0], 2))
        res = self.inner.propagate(d, out=out)  # [T, N, 3] displacements
        if len(self.outside) and strain is not None and self.carry == "body":
            cage, body = self._body_frames(d, strain)
            new, _ = self._outside_motion(d, frames=body)
            res[:, self.outside] = ((new - self._out_rest[None]) @ self._axial) @ self.cage.rotation.T
            self._reframe_inside(res, cage, body[:2])
        elif len(self.outside):
            new, _ = self._outside_motion(d, strain)
            res[:, self.outside] = ((new - self._out_rest[None]) @ self._axial) @ self.cage.rotation.T
        if base is not None:
            res += np.asarray(base, np.float32)[None]
        return res if batched else res[0]

    def _reframe_inside(self, res: np.ndarray, cage: tuple, body: tuple) -> None:
        """carry "body": the Gaussians inside the cage, as the inner propagator moved them, carried by each slab's
        correction from its cage frame to its rebuilt one (C_k = F_k F_cage,k^-1, blended linearly between
        the two slabs around a Gaussian; the identity at the middle slab), so they meet the outside ones."""
        (Rc, cc), (R, c) = cage, body
        Cr = R @ np.swapaxes(Rc, -1, -2)  # [T, S, 3, 3]
        Ct = c - np.einsum("tsij,tsj->tsi", Cr, cc)
        to_ax = self.cage.rotation @ self._axial.T  # world displacement -> axial: d @ to_ax
        moved = self._in_rest[None] + res[:, self._inside].astype(np.float64) @ to_ax  # [T, I, 3] axial
        k, s = self._in_k, self._in_s[None, :, None]
        p0 = np.einsum("tnij,tnj->tni", Cr[:, k], moved) + Ct[:, k]
        p1 = np.einsum("tnij,tnj->tni", Cr[:, k + 1], moved) + Ct[:, k + 1]
        res[:, self._inside] = (((1.0 - s) * p0 + s * p1 - self._in_rest[None]) @ to_ax.T).astype(res.dtype)

    def deformation_gradient(self, dc: np.ndarray, strain: np.ndarray | None = None) -> np.ndarray:
        """F [N, 3, 3] of one frame: the inner propagator's inside; outside, the rotation of the point's
        cross-section frame. ``strain`` [2] as in :meth:`propagate`: outside, the frames at the given rates;
        with ``carry="body"``, inside too, the inner F turned by the slabs' correction (blended as the
        positions are, the blend weights' own gradient left out)."""
        if self.inner.grad is None:
            raise TactoflowError("continuation propagator: bind(points, cage, gradients=True) to get deformation gradients")
        d, _ = check_displacements(dc, self.cage.n_nodes)
        f = self.inner.deformation_gradient(d[0])
        if not len(self.outside):
            return f
        M = self.cage.rotation @ self._axial.T  # axial -> world
        if strain is not None:
            strain = np.asarray(strain, np.float64).reshape(1, 2)
        if strain is not None and self.carry == "body":
            (Rc, _), body = self._body_frames(d[:1], strain)
            _, Rm = self._outside_motion(d[:1], frames=body)
            Cr = (body[0] @ np.swapaxes(Rc, -1, -2))[0]  # [S, 3, 3] axial
            s = self._in_s[:, None, None]
            C = M @ ((1.0 - s) * Cr[self._in_k] + s * Cr[self._in_k + 1]) @ M.T  # [I, 3, 3] world
            f[self._inside] = (C @ f[self._inside].astype(np.float64)).astype(np.float32)
        else:
            _, Rm = self._outside_motion(d[:1], strain)
        f[self.outside] = (M @ Rm[0] @ M.T).astype(np.float32)
        return f
