"""Procedural test bodies: a PneuNet-like chambered bender, a fibre-reinforced twisting
tube and a wallet-sized slab. Watertight triangle meshes in millimetres, built with no
CAD dependency (a rectilinear cell mesher and a parametric tube), so every run makes the
same bodies byte for byte.

Conventions shared with the robot STLs in ``../shared/assets/robots``: the long axis is
x, the body spans x in [-L, 0] with the clamped base at x = 0, and the patch face is -y.
"""

from __future__ import annotations

import numpy as np

from tactoflow.errors import TactoflowError

# axis-aligned quad corners (in cell-corner index offsets) of the +axis face of a cell,
# listed counter-clockwise seen from outside (+axis), for axis 0, 1, 2
_FACE_CORNERS = {
    0: ((1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1)),
    1: ((0, 1, 0), (0, 1, 1), (1, 1, 1), (1, 1, 0)),
    2: ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),
}


def _grid(*breaks_and_step: tuple[list[float], float]) -> list[np.ndarray]:
    """Per axis: the sorted breakpoints, each interval subdivided to at most ``step`` mm."""
    out = []
    for breaks, step in breaks_and_step:
        b = np.unique(np.round(np.asarray(breaks, np.float64), 6))
        pts = [b[:1]]
        for a, c in zip(b[:-1], b[1:]):
            n = max(1, int(np.ceil((c - a) / step - 1e-9)))
            pts.append(np.linspace(a, c, n + 1)[1:])
        out.append(np.concatenate(pts))
    return out


def cell_mesh(xs: np.ndarray, ys: np.ndarray, zs: np.ndarray, solid: np.ndarray):
    """Boundary surface of the solid cells of a rectilinear grid, as a watertight trimesh.

    ``xs, ys, zs`` are the cell-corner coordinates (mm); ``solid`` [nx-1, ny-1, nz-1] bool.
    Every face between a solid cell and an empty one (or the outside) becomes two
    triangles with the outward normal; corners are shared grid vertices, so the surface
    is closed wherever no two solid cells touch along an edge only.
    """
    import trimesh

    solid = np.asarray(solid, bool)
    nc = np.array(solid.shape)
    if tuple(nc) != (len(xs) - 1, len(ys) - 1, len(zs) - 1):
        raise TactoflowError(f"cell_mesh: solid has shape {solid.shape}; expected {(len(xs) - 1, len(ys) - 1, len(zs) - 1)}")
    pad = np.pad(solid, 1)  # [nx+1, ny+1, nz+1]
    vid = lambda i, j, k: (i * len(ys) + j) * len(zs) + k  # noqa: E731 - corner index
    quads = []
    for ax in range(3):
        lo = np.take(pad, np.arange(0, pad.shape[ax] - 1), axis=ax)
        hi = np.take(pad, np.arange(1, pad.shape[ax]), axis=ax)
        sl = [slice(1, -1)] * 3
        sl[ax] = slice(None)
        lo, hi = lo[tuple(sl)], hi[tuple(sl)]  # face between cell c (lo) and c+1 (hi) along ax
        for sign, mask in ((1, lo & ~hi), (-1, hi & ~lo)):
            idx = np.argwhere(mask)  # [F, 3] index of the lo cell (shifted by -1 along ax)
            cell = idx.copy()
            cell[:, ax] -= 1  # lo cell index in the unpadded grid (may be -1: outside)
            corners = []
            for off in _FACE_CORNERS[ax]:
                o = np.array(off)
                corners.append(vid(*(cell + o).T))
            q = np.stack(corners, 1)  # [F, 4], ccw seen from +ax
            quads.append(q if sign > 0 else q[:, ::-1])
    q = np.concatenate(quads)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    verts = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=True)
    mesh.remove_unreferenced_vertices()
    if not mesh.is_watertight:
        raise TactoflowError("cell_mesh: the solid has cells touching along an edge only; the surface is not closed")
    return mesh


def pneunet_body(
    length_mm: float = 120.0,
    width_mm: float = 34.0,
    base_mm: float = 5.0,
    height_mm: float = 18.0,
    chambers: int = 9,
    wall_mm: float = 2.0,
    gap_mm: float = 2.0,
    caps_mm: tuple[float, float] = (10.0, 6.0),
    step_mm: float = 2.0,
):
    """A PneuNet-like bender (Mosadegh et al. 2014): a solid strain-limiting base layer
    (the -y face, where the patch sits) under a row of hollow chambers separated by slits,
    joined by an inflation channel through the chamber walls. x in [-length, 0]."""
    L = float(length_mm)
    c_base, c_tip = caps_mm
    span = L - c_base - c_tip
    pitch = span / chambers
    cw = pitch - gap_mm  # chamber block length along x
    if cw <= 2 * wall_mm + 1.0 or base_mm < 1.0 or height_mm <= base_mm + 2 * wall_mm:
        raise TactoflowError("pneunet_body: chambers do not fit; use fewer chambers or a longer / taller body")
    xb = [-L, 0.0, -c_base, -L + c_tip]
    for k in range(chambers):
        x0 = -c_base - k * pitch  # chamber k spans [x0 - cw, x0] (towards the tip)
        xb += [x0, x0 - cw, x0 - wall_mm, x0 - cw + wall_mm]
    link = base_mm + 4.0  # top of the connecting layer that holds the channel
    if height_mm <= link + 2 * wall_mm:
        raise TactoflowError("pneunet_body: chambers do not fit above the base; use a taller body")
    yb = [0.0, base_mm, base_mm + 1.0, base_mm + 3.0, link, height_mm - wall_mm, height_mm]
    zb = [-width_mm / 2, width_mm / 2, -width_mm / 2 + wall_mm, width_mm / 2 - wall_mm, -2.0, 2.0]
    xs, ys, zs = _grid((xb, step_mm), (yb, step_mm), (zb, step_mm))
    xc, yc, zc = (0.5 * (a[1:] + a[:-1]) for a in (xs, ys, zs))
    X, Y, Z = np.meshgrid(xc, yc, zc, indexing="ij")
    solid = (Y < link) | (X > -c_base) | (X < -L + c_tip)  # base + connecting layer, end caps
    for k in range(chambers):
        x0 = -c_base - k * pitch
        solid |= (X < x0) & (X > x0 - cw)  # chamber block (slits of gap_mm between blocks)
    for k in range(chambers):
        x0 = -c_base - k * pitch
        cavity = (X < x0 - wall_mm) & (X > x0 - cw + wall_mm) & (Y > base_mm + 1.0) & (Y < height_mm - wall_mm)
        solid &= ~(cavity & (np.abs(Z) < width_mm / 2 - wall_mm))
    # the inflation channel (4 x 2 mm) joins the chambers inside the connecting layer
    chan = (Y > base_mm + 1.0) & (Y < base_mm + 3.0) & (np.abs(Z) < 2.0)
    chan &= (X < -c_base - wall_mm) & (X > -L + c_tip + wall_mm)
    solid &= ~chan
    mesh = cell_mesh(xs, ys, zs, solid)
    return mesh


def twist_tube_body(
    length_mm: float = 110.0,
    radius_mm: float = 11.0,
    bore_mm: float = 6.5,
    fibres: int = 6,
    fibre_pitch_deg: float = 30.0,
    fibre_height_mm: float = 0.5,
    caps_mm: tuple[float, float] = (8.0, 5.0),
    ring_mm: float = 1.5,
    around: int = 72,
):
    """A fibre-reinforced twisting actuator (Connolly et al. 2017): a thick silicone tube
    with a closed bore, wound with ``fibres`` helical fibres of one handedness (raised
    ridges on the surface at ``fibre_pitch_deg`` from the axis), which turn inflation into
    twist. Axis along x in [-length, 0]; the tube's centre line is y = radius, z = 0."""
    import trimesh

    L = float(length_mm)
    if not 0 < bore_mm < radius_mm - 2.0:
        raise TactoflowError(f"twist_tube_body: bore {bore_mm} mm leaves a wall under 2 mm in a {radius_mm} mm tube")
    nx = max(2, int(np.ceil(L / ring_mm)) + 1)
    x = np.linspace(-L, 0.0, nx)
    th = np.linspace(0.0, 2 * np.pi, around, endpoint=False)
    TH, XX = np.meshgrid(th, x)  # [nx, around]
    # helical ridges: phase th - x tan(pitch) / R; a raised cosine bump of 1/8 of the spacing
    phase = np.mod(fibres * (TH - XX * np.tan(np.radians(fibre_pitch_deg)) / radius_mm), 2 * np.pi)
    bump = np.clip(np.cos(phase), 0.0, None) ** 8
    r = radius_mm + fibre_height_mm * bump
    centre = np.array([0.0, radius_mm + fibre_height_mm, 0.0])

    def shell(rr, xx, outward: bool, x_end: tuple[float, float]):
        ny, na = rr.shape
        pts = np.stack([xx, centre[1] + rr * np.cos(TH[:ny]), centre[2] + rr * np.sin(TH[:ny])], -1).reshape(-1, 3)
        idx = np.arange(ny * na).reshape(ny, na)
        a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
        c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
        f = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
        # end caps: fans around an axis vertex
        c0, c1 = len(pts), len(pts) + 1
        pts = np.vstack([pts, [x_end[0], centre[1], centre[2]], [x_end[1], centre[1], centre[2]]])
        ring0, ring1 = idx[0], idx[-1]
        f0 = np.stack([np.full(na, c0), np.roll(ring0, -1), ring0], -1)
        f1 = np.stack([np.full(na, c1), ring1, np.roll(ring1, -1)], -1)
        faces = np.concatenate([f, f0, f1])
        m = trimesh.Trimesh(vertices=pts, faces=faces, process=True)
        if m.volume < 0:
            m.invert()
        if not outward:
            m.invert()
        return m

    outer = shell(r, XX, True, (-L, 0.0))
    c_base, c_tip = caps_mm
    xi = np.linspace(-L + c_tip, -c_base, max(2, int(np.ceil((L - c_base - c_tip) / ring_mm)) + 1))
    THi, XXi = np.meshgrid(th, xi)
    inner = shell(np.full(THi.shape, bore_mm), XXi, False, (-L + c_tip, -c_base))
    mesh = trimesh.util.concatenate([outer, inner])
    if not mesh.is_watertight:
        raise TactoflowError("twist_tube_body: the surface is not closed (internal error)")
    return mesh


def wallet_slab(
    length_mm: float = 110.0,
    width_mm: float = 90.0,
    thickness_mm: float = 12.0,
    step_mm: float = 2.0,
):
    """A wallet-sized slab lying on a table: x along its length, y up through its
    thickness (the top face y = thickness carries the patch), z across; centred in x, z."""
    xs, ys, zs = _grid(([-length_mm / 2, length_mm / 2], step_mm), ([0.0, thickness_mm], step_mm),
                       ([-width_mm / 2, width_mm / 2], step_mm))
    return cell_mesh(xs, ys, zs, np.ones((len(xs) - 1, len(ys) - 1, len(zs) - 1), bool))


BODIES = {"pneunet": pneunet_body, "fibre_tube": twist_tube_body, "wallet": wallet_slab}

#: The beam rig's bodies (``tactoflow sim beam-train``): plain solid silicone boxes (width x
#: thickness x length, mm; the patch on a width face) and cylinders (radius, length), long
#: axis z. None is a test robot: no chambers, no fibres, no taper.
BEAMS = {
    "box20x12": ("box", (20.0, 12.0, 100.0)),
    "box30x16": ("box", (30.0, 16.0, 110.0)),
    "box40x10": ("box", (40.0, 10.0, 90.0)),
    "cyl10": ("cylinder", (10.0, 100.0)),
    "cyl14": ("cylinder", (14.0, 110.0)),
}
#: The beam rig's held-out bodies (``tactoflow sim beam-val``): sizes in between the training
#: beams', for validation only.
BEAMS_VAL = {
    "box25x14": ("box", (25.0, 14.0, 105.0)),
    "cyl12": ("cylinder", (12.0, 105.0)),
}


def beam_body(name: str):
    """One of :data:`BEAMS` or :data:`BEAMS_VAL` as a watertight trimesh in mm."""
    import trimesh

    kind, dims = {**BEAMS, **BEAMS_VAL}[name]
    if kind == "box":
        return trimesh.creation.box(dims)
    return trimesh.creation.cylinder(radius=dims[0], height=dims[1], sections=48)
