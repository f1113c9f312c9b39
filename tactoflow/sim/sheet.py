"""The fabric training rig: a 100 x 100 mm compliant sheet, patch at its centre, held by two
clamp jaws that bend or twist it (paper, "Training platform on compliant substrate").

Mechanics: a discrete elastic shell on a regular node grid, solved quasi-statically by
sparse Newton iterations with a backtracking line search on the total energy

    E(x) = sum_springs k/2 (|x_i - x_j| - l0)^2                      (membrane)
         + sum_nodes D/2 h^2 (|x_uu|^2 + |x_vv|^2 + 2 |x_uv|^2)      (bending)
         - sum_nodes m_i g . x_i                                     (gravity)

The bending term is the quadratic bending energy of Bergou et al. 2006 ("A quadratic
bending model for inextensible surfaces"): for near-isometric deformations of a flat
sheet it equals the Kirchhoff plate energy int k1^2 + k2^2 (Poisson ratio 0), and its
Hessian is constant. Nodes under the clamp jaws are Dirichlet nodes moved rigidly; all
others are free. Units: mm, N, kg, N mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from tactoflow.errors import TactoflowError
from tactoflow.sim.closed_form import pure_bend_rigid_beyond, pure_twist


@dataclass(frozen=True, kw_only=True)
class SheetParams:
    """Fabric sheet and patch material (see docs/sensor_model.md, "Fabric rig")."""

    size_mm: float = 100.0
    nodes_per_side: int = 25  # odd, so a node sits at the patch centre
    patch_mm: float = 30.0
    membrane_fabric: float = 0.5  # N/mm, 2D tensile stiffness of a knit fabric
    membrane_patch: float = 5.0  # N/mm, TPU-encapsulated patch laminate
    bending_fabric: float = 0.06  # N mm, fabric bending rigidity (Kawabata B ~ 0.6 gf cm^2/cm)
    bending_patch: float = 0.12  # N mm, E t^3 / 12 of a ~0.4 mm TPU/Velostat/electrode laminate
    density_fabric: float = 2.0e-7  # kg/mm^2 (200 g/m^2)
    density_patch: float = 7.0e-7  # kg/mm^2 (700 g/m^2)
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)  # m/s^2
    clamp_half_span_mm: float = 30.0  # jaws grip everything with |s| >= this

    def __post_init__(self) -> None:
        if self.nodes_per_side % 2 == 0 or not 9 <= self.nodes_per_side <= 101:
            raise TactoflowError(f"nodes_per_side={self.nodes_per_side}; use an odd number in 9..101")
        if not 0 < self.clamp_half_span_mm < self.size_mm / 2:
            raise TactoflowError(
                f"clamp_half_span_mm={self.clamp_half_span_mm}; use 0..{self.size_mm / 2} (jaws must grip the sheet)"
            )

    @property
    def spacing(self) -> float:
        return self.size_mm / (self.nodes_per_side - 1)


class FabricSheet:
    """Quasi-static solver for the clamped sheet at one clamp orientation.

    ``orientation_deg`` rotates the clamps: the span direction b = (cos, sin, 0) joins the
    two jaws; a bend curves the sheet along b (bend axis along the jaws), a twist rotates
    the jaws about b. The patch stays aligned with the sheet's x, y axes.
    """

    def __init__(self, params: SheetParams | None = None, orientation_deg: float = 0.0):
        self.p = p = params or SheetParams()
        n, h = p.nodes_per_side, p.spacing
        self.n, self.h = n, h
        c = (np.arange(n) - (n - 1) / 2) * h
        xx, yy = np.meshgrid(c, c)  # row = y (v), col = x (u)
        self.X0 = np.stack([xx, yy, np.zeros_like(xx)], -1).reshape(-1, 3)  # [n*n, 3]
        self.orientation_deg = float(orientation_deg)
        th = np.deg2rad(orientation_deg)
        self.span = np.array([np.cos(th), np.sin(th), 0.0])
        s = self.X0 @ self.span
        self.clamped = np.abs(s) >= p.clamp_half_span_mm - 1e-9  # [n*n]
        in_patch = (np.abs(xx) <= p.patch_mm / 2 + 1e-9) & (np.abs(yy) <= p.patch_mm / 2 + 1e-9)
        in_patch = in_patch.reshape(-1)
        idx = np.arange(n * n).reshape(n, n)

        # membrane springs: structural + shear diagonals
        e = [
            (idx[:, :-1], idx[:, 1:], h),
            (idx[:-1, :], idx[1:, :], h),
            (idx[:-1, :-1], idx[1:, 1:], h * np.sqrt(2)),
            (idx[:-1, 1:], idx[1:, :-1], h * np.sqrt(2)),
        ]
        self.ei = np.concatenate([a.ravel() for a, _, _ in e])
        self.ej = np.concatenate([b.ravel() for _, b, _ in e])
        self.l0 = np.concatenate([np.full(a.size, l) for a, _, l in e])
        patch_edge = in_patch[self.ei] & in_patch[self.ej]
        diag = np.concatenate([np.full(a.size, l > h * 1.1) for a, _, l in e])
        self.k = np.where(patch_edge, p.membrane_patch, p.membrane_fabric) * np.where(diag, 0.5, 1.0)

        # bending: K_b = sum D^T diag(w) D, per coordinate
        D_node = np.where(in_patch, p.bending_patch, p.bending_fabric)
        rows, cols, vals, w = [], [], [], []
        r = 0
        for di, dj in ((0, 1), (1, 0)):  # x_uu, x_vv second differences
            centre = idx[di : n - di, dj : n - dj].ravel()
            minus = idx[: n - 2 * di, : n - 2 * dj].ravel()
            plus = idx[2 * di :, 2 * dj :].ravel()
            m = centre.size
            rr = r + np.arange(m)
            rows += [rr, rr, rr]
            cols += [minus, centre, plus]
            vals += [np.full(m, 1.0 / h**2), np.full(m, -2.0 / h**2), np.full(m, 1.0 / h**2)]
            w.append(D_node[centre] * h**2)
            r += m
        a, b, cc, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
        m = a.size
        rr = r + np.arange(m)
        rows += [rr] * 4
        cols += [a, b, cc, d]
        vals += [np.full(m, 1.0 / h**2), np.full(m, -1.0 / h**2), np.full(m, -1.0 / h**2), np.full(m, 1.0 / h**2)]
        Dcell = 0.25 * (D_node[a] + D_node[b] + D_node[cc] + D_node[d])
        w.append(2.0 * Dcell * h**2)
        r += m
        Dop = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(r, n * n))
        self.Kb = (Dop.T @ sp.diags(np.concatenate(w)) @ Dop).tocsr()  # [n*n, n*n]
        self.Kb3 = sp.kron(self.Kb, sp.eye(3)).tocsr()  # [3n*n, 3n*n], node-major DOFs

        # gravity: lumped nodal masses
        wgt = np.ones((n, n))
        wgt[0, :] *= 0.5
        wgt[-1, :] *= 0.5
        wgt[:, 0] *= 0.5
        wgt[:, -1] *= 0.5
        mass = wgt.ravel() * h**2 * np.where(in_patch, p.density_patch, p.density_fabric)  # [n*n] kg
        self.mass_kg = mass
        self.f_grav = (mass[:, None] * np.asarray(p.gravity)[None]).reshape(-1)  # [3n*n] N

        free_dof = np.repeat(~self.clamped, 3)
        self.free = np.nonzero(free_dof)[0]
        self.dof_map = -np.ones(3 * n * n, dtype=np.int64)
        self.dof_map[self.free] = np.arange(self.free.size)
        # block index pattern of each spring's 6x6 Hessian
        dofs = np.concatenate([3 * self.ei[:, None] + np.arange(3), 3 * self.ej[:, None] + np.arange(3)], 1)  # [E, 6]
        self._hr = np.repeat(dofs, 6, axis=1)  # [E, 36]
        self._hc = np.tile(dofs, (1, 6))
        kb = self.Kb3.tocoo()
        keep = (self.dof_map[kb.row] >= 0) & (self.dof_map[kb.col] >= 0)
        self._Kb_ff = sp.csr_matrix(
            (kb.data[keep], (self.dof_map[kb.row[keep]], self.dof_map[kb.col[keep]])), shape=(self.free.size,) * 2
        )
        self.last_iterations = 0

    # --- boundary conditions -------------------------------------------------------
    def clamp_positions(self, motion: str, amount: float) -> np.ndarray:
        """[n*n, 3] the rigid-jaw target of every node (only clamped rows are used).

        ``amount`` is the curvature k (1/mm) for ``bend`` or the twist rate tau (rad/mm) for
        ``twist``: the jaws sit where a pure bend / twist of the free span would put them.
        """
        sc = self.p.clamp_half_span_mm
        if motion == "bend":
            return pure_bend_rigid_beyond(self.X0, amount, sc, span=self.span).astype(np.float64)
        if motion == "twist":
            return pure_twist(self.X0, amount, axis=self.span, half_span=sc).astype(np.float64)
        raise TactoflowError(f"motion={motion!r} is not valid; use 'bend' or 'twist'")

    # --- energy ------------------------------------------------------------------------
    def energy_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """Total energy (N mm) and gradient [3n*n] (N) at node positions x [3n*n]."""
        P = x.reshape(-1, 3)
        d = P[self.ej] - P[self.ei]  # [E, 3]
        l = np.linalg.norm(d, axis=1)
        dl = l - self.l0
        e_s = 0.5 * np.sum(self.k * dl**2)
        fe = (self.k * dl / np.maximum(l, 1e-12))[:, None] * d  # [E, 3]
        g = np.zeros_like(P)
        np.add.at(g, self.ej, fe)
        np.add.at(g, self.ei, -fe)
        kbx = self.Kb3 @ x
        e_b = 0.5 * x @ kbx
        e_g = -self.f_grav @ x
        return e_s + e_b + e_g, g.reshape(-1) + kbx - self.f_grav

    def _hessian_ff(self, x: np.ndarray, project: bool) -> sp.csc_matrix:
        P = x.reshape(-1, 3)
        d = P[self.ej] - P[self.ei]
        l = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
        u = d / l[:, None]
        uu = u[:, :, None] * u[:, None, :]  # [E, 3, 3]
        t = 1.0 - self.l0 / l
        if project:  # PSD projection of compressed springs (always a descent direction)
            t = np.clip(t, 0.0, None)
        Ke = self.k[:, None, None] * (uu + t[:, None, None] * (np.eye(3) - uu))  # [E, 3, 3]
        B = np.empty((Ke.shape[0], 6, 6))
        B[:, :3, :3] = Ke
        B[:, 3:, 3:] = Ke
        B[:, :3, 3:] = -Ke
        B[:, 3:, :3] = -Ke
        r = self.dof_map[self._hr.ravel()]
        c = self.dof_map[self._hc.ravel()]
        v = B.reshape(-1)
        keep = (r >= 0) & (c >= 0)
        m = self.free.size
        Hs = sp.csr_matrix((v[keep], (r[keep], c[keep])), shape=(m, m))
        return (Hs + self._Kb_ff).tocsc()

    # --- solve ---------------------------------------------------------------------------
    def solve(
        self,
        motion: str,
        amount: float,
        x_init: np.ndarray | None = None,  # [n*n, 3] warm start (the previous frame)
        prev_amount: float | None = None,  # the amount x_init was solved for (predictor)
        tol: float = 1e-7,  # N, max free-node force residual
        max_iter: int = 200,
    ) -> np.ndarray:  # [n*n, 3]
        """Static equilibrium for the given jaw pose, by damped Newton on the free nodes."""
        target = self.clamp_positions(motion, amount)
        x = (self.X0 if x_init is None else np.asarray(x_init, dtype=np.float64)).copy()
        if x_init is not None and prev_amount is not None:  # predictor: move with the closed form
            x += target - self.clamp_positions(motion, prev_amount)
        x[self.clamped] = target[self.clamped]
        x = x.reshape(-1)
        E, g = self.energy_grad(x)
        it = 0
        for it in range(1, max_iter + 1):
            gf = g[self.free]
            if np.max(np.abs(gf)) < tol:
                break
            step = np.zeros_like(x)
            slope = 0.0
            for project in (False, True):  # exact Newton first; projected if not a descent step
                try:
                    step[self.free] = splu(self._hessian_ff(x, project), permc_spec="MMD_AT_PLUS_A").solve(-gf)
                except RuntimeError:  # singular factor
                    continue
                slope = gf @ step[self.free]
                if slope < 0 and np.all(np.isfinite(step)):
                    break
            if not slope < 0:
                step[self.free] = -gf
                slope = -gf @ gf
            alpha = 1.0
            while True:
                xn = x + alpha * step
                En, gn = self.energy_grad(xn)
                if En <= E + 1e-4 * alpha * slope or alpha < 1e-6:
                    break
                alpha *= 0.5
            x, E, g = xn, En, gn
        else:
            raise RuntimeError(f"fabric sheet Newton did not converge in {max_iter} iterations")
        self.last_iterations = it
        return x.reshape(-1, 3)

    def continue_to(self, motion: str, amount: float, x: np.ndarray, prev_amount: float, *,
                    tol: float = 1e-6, _depth: int = 0) -> np.ndarray:  # [n*n, 3]
        """The equilibrium at ``amount``, continued from ``x`` (solved at ``prev_amount``).

        Where Newton stalls on the jump (the twisted sheet near a buckling point), the jump is
        split in two and each half continued in turn, down to 1/64 of it; past that a
        one-line TactoflowError."""
        try:
            return self.solve(motion, amount, x, prev_amount=prev_amount, tol=tol)
        except RuntimeError:
            if _depth >= 6:
                raise TactoflowError(
                    f"fabric sheet: no equilibrium found for {motion} {amount:.4g} (orientation "
                    f"{self.orientation_deg:.0f} deg) even in 64 sub-steps; use other --key-poses or "
                    "--mechanics closed_form") from None
            mid = 0.5 * (prev_amount + amount)
            x = self.continue_to(motion, mid, x, prev_amount, tol=tol, _depth=_depth + 1)
            return self.continue_to(motion, amount, x, mid, tol=tol, _depth=_depth + 1)
