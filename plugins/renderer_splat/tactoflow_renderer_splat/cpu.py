"""The fast CPU backend: INRIA 3DGS's tile rasterizer as numba kernels, tiles in parallel.

Three passes, none of which allocates anything N x H x W:
1. `_project` (parallel over Gaussians): frustum test, EWA covariance, conic, per-view SH
   colour, and the pixel box outside which alpha < 1/255 for sure (the box comes from the
   opacity, as in gsplat >= 1.4, so a low-opacity splat touches fewer tiles).
2. `_sort_by_depth` (a stable radix sort of the visible splats by camera z; returns their ids
   and boxes in that order) and `_bin` (parallel over chunks: per-chunk tile histograms, a
   prefix sum, a stable scatter), which together give per-tile lists sorted by (tile, depth).
3. `_rasterize` (parallel over 16x16 tiles): each tile gathers its list a batch at a time and
   composites it front to back with `_blend_block`, a branch-free loop over the whole tile rows
   a splat's box covers that LLVM vectorises (8 float32 lanes; exp as a polynomial), skipping
   saturated rows at either end and leaving the tile once all of its pixels are saturated.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from .api import ALPHA_MAX, ALPHA_MIN, EPS2D, T_MIN, TILE, Prepared
from .camera import Camera
from .sh import eval_sh_point

_BOX_MARGIN = 1.001  # widen the alpha >= 1/255 box a hair so float32 rounding never clips it

# fast-math without nnan / ninf: the frustum and determinant tests must still see NaN and inf
@njit(parallel=True, fastmath={"contract", "arcp", "afn", "reassoc", "nsz"}, cache=True)
def _project(
    means, scales, quats, opacities, sh, degree,  # [N, 3], [N, 3], [N, 4], [N], [N, K, 3]
    view, campos, fx, fy, cx, cy, width, height, near, far,  # [4, 4], [3], camera
    splat, box, ntiles, in_frustum,  # outputs: [N, 10] float32, [N, 4] int32, [N], [N]
):
    n = means.shape[0]
    tan_x = 0.5 * width / fx
    tan_y = 0.5 * height / fy
    lim_xn = cx / fx + 0.3 * tan_x
    lim_xp = (width - cx) / fx + 0.3 * tan_x
    lim_yn = cy / fy + 0.3 * tan_y
    lim_yp = (height - cy) / fy + 0.3 * tan_y
    for i in prange(n):
        ntiles[i] = 0
        in_frustum[i] = 0
        px = float(means[i, 0])
        py = float(means[i, 1])
        pz = float(means[i, 2])
        x = view[0, 0] * px + view[0, 1] * py + view[0, 2] * pz + view[0, 3]
        y = view[1, 0] * px + view[1, 1] * py + view[1, 2] * pz + view[1, 3]
        z = view[2, 0] * px + view[2, 1] * py + view[2, 2] * pz + view[2, 3]
        if not (z >= near and z <= far):
            continue
        in_frustum[i] = 1
        o = float(opacities[i])
        if o < ALPHA_MIN:
            continue  # can never reach alpha >= 1/255
        # Sigma = R S S^T R^T in world, then W Sigma W^T in camera (Kerbl et al. eq. 6).
        qw, qx, qy, qz = float(quats[i, 0]), float(quats[i, 1]), float(quats[i, 2]), float(quats[i, 3])
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)  # > 0: prepare() dropped zero quats
        iq = 1.0 / qn
        qw *= iq; qx *= iq; qy *= iq; qz *= iq
        r00 = 1 - 2 * (qy * qy + qz * qz); r01 = 2 * (qx * qy - qw * qz); r02 = 2 * (qx * qz + qw * qy)
        r10 = 2 * (qx * qy + qw * qz); r11 = 1 - 2 * (qx * qx + qz * qz); r12 = 2 * (qy * qz - qw * qx)
        r20 = 2 * (qx * qz - qw * qy); r21 = 2 * (qy * qz + qw * qx); r22 = 1 - 2 * (qx * qx + qy * qy)
        sx, sy, sz = float(scales[i, 0]), float(scales[i, 1]), float(scales[i, 2])
        # M = W R S (camera-frame axes of the ellipsoid), Sigma_cam = M M^T
        a0 = r00 * sx; a1 = r01 * sy; a2 = r02 * sz
        b0 = r10 * sx; b1 = r11 * sy; b2 = r12 * sz
        c0 = r20 * sx; c1 = r21 * sy; c2 = r22 * sz
        m00 = view[0, 0] * a0 + view[0, 1] * b0 + view[0, 2] * c0
        m01 = view[0, 0] * a1 + view[0, 1] * b1 + view[0, 2] * c1
        m02 = view[0, 0] * a2 + view[0, 1] * b2 + view[0, 2] * c2
        m10 = view[1, 0] * a0 + view[1, 1] * b0 + view[1, 2] * c0
        m11 = view[1, 0] * a1 + view[1, 1] * b1 + view[1, 2] * c1
        m12 = view[1, 0] * a2 + view[1, 1] * b2 + view[1, 2] * c2
        m20 = view[2, 0] * a0 + view[2, 1] * b0 + view[2, 2] * c0
        m21 = view[2, 0] * a1 + view[2, 1] * b1 + view[2, 2] * c1
        m22 = view[2, 0] * a2 + view[2, 1] * b2 + view[2, 2] * c2
        # Perspective Jacobian at the centre clamped to 1.3x the view (INRIA computeCov2D).
        iz = 1.0 / z
        txz = min(max(x * iz, -lim_xn), lim_xp)
        tyz = min(max(y * iz, -lim_yn), lim_yp)
        j00 = fx * iz; j02 = -fx * txz * iz
        j11 = fy * iz; j12 = -fy * tyz * iz
        # T = J M  [2, 3]; cov2d = T T^T
        t00 = j00 * m00 + j02 * m20; t01 = j00 * m01 + j02 * m21; t02 = j00 * m02 + j02 * m22
        t10 = j11 * m10 + j12 * m20; t11 = j11 * m11 + j12 * m21; t12 = j11 * m12 + j12 * m22
        ca = t00 * t00 + t01 * t01 + t02 * t02 + EPS2D
        cb = t00 * t10 + t01 * t11 + t02 * t12
        cc = t10 * t10 + t11 * t11 + t12 * t12 + EPS2D
        det = ca * cc - cb * cb
        if not (det > 0.0) or not math.isfinite(det):
            continue
        u = fx * x * iz + cx
        v = fy * y * iz + cy
        # alpha >= 1/255 needs d^2 <= 2 ln(255 o); that ellipse spans sqrt(k cov_xx) in x.
        k = 2.0 * math.log(o / ALPHA_MIN)
        rx = math.sqrt(k * ca) * _BOX_MARGIN
        ry = math.sqrt(k * cc) * _BOX_MARGIN
        fx0 = math.ceil(u - rx - 0.5); fx1 = math.floor(u + rx - 0.5)
        fy0 = math.ceil(v - ry - 0.5); fy1 = math.floor(v + ry - 0.5)
        if not (fx1 >= 0.0 and fx0 <= width - 1 and fy1 >= 0.0 and fy0 <= height - 1):
            continue  # off screen (also catches non-finite u, v)
        bx0 = int(max(fx0, 0.0)); bx1 = int(min(fx1, width - 1.0))
        by0 = int(max(fy0, 0.0)); by1 = int(min(fy1, height - 1.0))
        box[i, 0] = bx0; box[i, 1] = bx1; box[i, 2] = by0; box[i, 3] = by1
        ntiles[i] = (bx1 // TILE - bx0 // TILE + 1) * (by1 // TILE - by0 // TILE + 1)
        # splat row: u, v, conic (a, b, c), opacity, r, g, b, camera z
        idet = 1.0 / det
        splat[i, 0] = u
        splat[i, 1] = v
        splat[i, 2] = cc * idet
        splat[i, 3] = -cb * idet
        splat[i, 4] = ca * idet
        splat[i, 5] = o
        splat[i, 9] = z
        dx = px - campos[0]; dy = py - campos[1]; dz = pz - campos[2]
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dn > 0.0:
            idn = 1.0 / dn
            dx *= idn; dy *= idn; dz *= idn
        eval_sh_point(sh, i, degree, dx, dy, dz, splat, i, 6)


@njit(parallel=True, cache=True)
def _sort_by_depth(splat_bits, box, ntiles, n_chunks):
    """Ids [M] of the Gaussians that touch a tile, sorted front to back: a stable LSD radix
    sort on the float32 bit pattern of the depth (positive floats order like their bits;
    `splat_bits` is the splat table viewed as uint32), 12 bits a pass on keys minus their
    minimum (two passes for depths within 4 binades), and their boxes [M, 4] in that order."""
    n = splat_bits.shape[0]
    m = 0
    for i in range(n):
        if ntiles[i] > 0:
            m += 1
    ids = np.empty(m, dtype=np.int32)
    keys = np.empty(m, dtype=np.uint32)
    k = 0
    lo = np.uint32(0xFFFFFFFF)
    for i in range(n):
        if ntiles[i] > 0:
            ids[k] = i
            key = splat_bits[i, 9]
            keys[k] = key
            lo = min(lo, key)
            k += 1
    hi = np.uint32(0)
    for j in range(m):
        keys[j] -= lo  # range reduction: fewer digits when depths span a few binades
        hi = max(hi, keys[j])
    ids_tmp = np.empty_like(ids)
    keys_tmp = np.empty_like(keys)
    step = (m + n_chunks - 1) // n_chunks
    shift = 0
    while shift < 32 and (hi >> shift) > 0:
        hist = np.zeros((n_chunks, 4096), dtype=np.int64)
        for c in prange(n_chunks):
            for j in range(c * step, min(m, (c + 1) * step)):
                hist[c, (keys[j] >> shift) & 4095] += 1
        start = np.empty((n_chunks, 4096), dtype=np.int64)
        total = 0
        for d in range(4096):
            for c in range(n_chunks):
                start[c, d] = total
                total += hist[c, d]
        for c in prange(n_chunks):
            cursor = start[c]
            for j in range(c * step, min(m, (c + 1) * step)):
                d = (keys[j] >> shift) & 4095
                keys_tmp[cursor[d]] = keys[j]
                ids_tmp[cursor[d]] = ids[j]
                cursor[d] += 1
        keys, keys_tmp = keys_tmp, keys
        ids, ids_tmp = ids_tmp, ids
        shift += 12
    box_s = np.empty((m, 4), dtype=np.int32)
    for j in prange(m):
        for c in range(4):
            box_s[j, c] = box[ids[j], c]
    return ids, box_s


@njit(parallel=True, cache=True)
def _bin(order, box_s, tiles_x, n_tiles, n_chunks):
    """Per-tile lists over the depth-sorted `order` (boxes `box_s` in that order): offsets
    [n_tiles + 1] and Gaussian ids [instances], each tile's ids front to back: a stable
    counting sort of (tile, depth)."""
    n = order.shape[0]
    step = (n + n_chunks - 1) // n_chunks
    hist = np.zeros((n_chunks, n_tiles), dtype=np.int64)
    for c in prange(n_chunks):
        for j in range(c * step, min(n, (c + 1) * step)):
            for ty in range(box_s[j, 2] // TILE, box_s[j, 3] // TILE + 1):
                for tx in range(box_s[j, 0] // TILE, box_s[j, 1] // TILE + 1):
                    hist[c, ty * tiles_x + tx] += 1
    # Exclusive prefix sum, tile-major then chunk: chunk c of tile t starts after chunks < c.
    offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    start = np.empty((n_chunks, n_tiles), dtype=np.int64)
    total = 0
    for t in range(n_tiles):
        offsets[t] = total
        for c in range(n_chunks):
            start[c, t] = total
            total += hist[c, t]
    offsets[n_tiles] = total
    ids = np.empty(total, dtype=np.int32)
    for c in prange(n_chunks):
        cursor = start[c]
        for j in range(c * step, min(n, (c + 1) * step)):
            for ty in range(box_s[j, 2] // TILE, box_s[j, 3] // TILE + 1):
                for tx in range(box_s[j, 0] // TILE, box_s[j, 1] // TILE + 1):
                    t = ty * tiles_x + tx
                    ids[cursor[t]] = order[j]
                    cursor[t] += 1
    return offsets, ids


# exp(p) on [-6, 0] as (q(p / 8))^8, q a degree-5 near-minimax fit of exp on [-0.75, 0]: relative
# error <= 2.7e-6 in float32 (libm's expf: ~1e-7), and plain multiply-adds, so the blend loop
# vectorises (numba has no vector exp here: SVML is unavailable).
_E0, _E1, _E2, _E3, _E4, _E5 = 0.9999999, 0.99998933, 0.4998452, 0.1658197, 0.039512817, 0.0056939404
_P_FLOOR = -6.0  # exp(-6) = 2.5e-3 < 1/255: any p below it gives alpha < 1/255, so clamping is exact
_T, _R, _G, _B, _D, _PX, _PY = 0, 1, 2, 3, 4, 5, 6  # rows of a tile's pixel buffer
_BATCH = 32  # splats gathered ahead of blending


@njit(fastmath=True, cache=True, inline="always")
def _blend_block(buf, lo, hi, mx, my, hca, ncb, hcc, o, cr, cg, cbl, z):
    """Composite one splat over the tile pixels lo..hi-1 (whole tile rows): buf[_T] is each pixel's
    transmittance, stored negated once the pixel is saturated (so |T| is its final value), buf[_R.._D]
    the premultiplied radiance and depth, buf[_PX], buf[_PY] the pixel centres. Branch-free over the
    pixels, with uint64 indices (no wrap-around test), so LLVM vectorises it. Returns how many
    pixels this splat saturated."""
    n_sat = np.float32(0.0)
    for li in range(lo, hi):
        dx = buf[_PX, li] - mx
        dy = buf[_PY, li] - my
        p = max((hca * dx + ncb * dy) * dx + hcc * dy * dy, np.float32(_P_FLOOR))  # -d^T conic d / 2
        q = p * np.float32(0.125)
        e = np.float32(_E4) + q * np.float32(_E5)
        e = np.float32(_E3) + q * e
        e = np.float32(_E2) + q * e
        e = np.float32(_E1) + q * e
        e = np.float32(_E0) + q * e
        e = e * e
        e = e * e
        e = e * e
        a = min(np.float32(ALPHA_MAX), o * e)
        a = a if a >= np.float32(ALPHA_MIN) else np.float32(0.0)  # INRIA: alpha < 1/255 is skipped
        t_now = buf[_T, li]
        t_next = t_now - a * t_now
        blend = t_next >= np.float32(T_MIN)  # false for saturated pixels (t_now < 0) too
        w = a * t_now if blend else np.float32(0.0)
        buf[_R, li] += w * cr
        buf[_G, li] += w * cg
        buf[_B, li] += w * cbl
        buf[_D, li] += w * z
        # a live pixel this splat would take below T_MIN stops, without this splat (INRIA)
        buf[_T, li] = t_next if blend else -abs(t_now)
        n_sat += np.float32(1.0) if (t_now > np.float32(0.0)) & ~blend else np.float32(0.0)
    return n_sat


@njit(parallel=True, fastmath=True, cache=True)
def _rasterize(offsets, ids, splat, box, width, height, tiles_x, out_rgb, out_alpha, out_depth):
    n_tiles = offsets.shape[0] - 1
    for t in prange(n_tiles):
        start, end = offsets[t], offsets[t + 1]
        if end == start:
            continue  # outputs are pre-zeroed: no radiance, alpha 0, depth 0
        x0 = (t % tiles_x) * TILE
        y0 = (t // tiles_x) * TILE
        x1 = min(x0 + TILE, width) - 1
        y1 = min(y0 + TILE, height) - 1
        buf = np.zeros((7, TILE * TILE), dtype=np.float32)
        row_live = np.zeros(TILE, dtype=np.int64)  # pixels of each tile row still accumulating
        for r in range(TILE):
            for c in range(TILE):
                li = r * TILE + c
                buf[_PX, li] = np.float32(x0 + c) + np.float32(0.5)
                buf[_PY, li] = np.float32(y0 + r) + np.float32(0.5)
                inside = y0 + r <= y1 and x0 + c <= x1
                buf[_T, li] = np.float32(1.0) if inside else np.float32(-1.0)  # off-image: never drawn
                row_live[r] += 1 if inside else 0
        rec = np.empty((_BATCH, 10), dtype=np.float32)  # the batch's splat rows
        rows = np.empty((_BATCH, 2), dtype=np.int64)  # and the tile rows their boxes cover
        for k0 in range(start, end, _BATCH):  # front to back, _BATCH splats at a time
            nb = min(_BATCH, end - k0)
            # Gather the batch first: independent loads the CPU overlaps, where reading each splat
            # just before blending it would wait on one cache miss after another (1M Gaussians).
            for b in range(nb):
                g = ids[k0 + b]
                for c in range(10):
                    rec[b, c] = splat[g, c]
                rows[b, 0] = max(box[g, 2], y0) - y0  # the tile rows the alpha >= 1/255 box covers
                rows[b, 1] = min(box[g, 3], y1) - y0
            for b in range(nb):
                r0, r1 = rows[b, 0], rows[b, 1]
                while r0 <= r1 and row_live[r0] == 0:  # skip saturated rows at either end
                    r0 += 1
                while r1 >= r0 and row_live[r1] == 0:
                    r1 -= 1
                if r0 > r1:
                    continue
                # every pixel of those rows: evaluating the few outside the ellipse costs less
                # than finding where each row's span starts
                n_sat = _blend_block(
                    buf, np.uint64(r0 * TILE), np.uint64((r1 + 1) * TILE), rec[b, 0], rec[b, 1],
                    np.float32(-0.5) * rec[b, 2], -rec[b, 3], np.float32(-0.5) * rec[b, 4],
                    rec[b, 5], rec[b, 6], rec[b, 7], rec[b, 8], rec[b, 9],
                )
                if n_sat > np.float32(0.0):
                    for r in range(r0, r1 + 1):  # recount the live pixels of the rows it touched
                        cnt = 0
                        for c in range(TILE):
                            cnt += 1 if buf[_T, r * TILE + c] > np.float32(0.0) else 0
                        row_live[r] = cnt
            if row_live.sum() == 0:
                break  # every pixel of the tile is saturated
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                li = (py - y0) * TILE + (px - x0)
                out_rgb[py, px, 0] = buf[_R, li]
                out_rgb[py, px, 1] = buf[_G, li]
                out_rgb[py, px, 2] = buf[_B, li]
                out_alpha[py, px] = np.float32(1.0) - abs(buf[_T, li])
                out_depth[py, px] = buf[_D, li]


def render_cpu(prep: Prepared, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Premultiplied radiance [H, W, 3], alpha [H, W], accumulated depth [H, W], frustum count."""
    n, w, h = prep.n, camera.width, camera.height
    tiles_x, tiles_y = (w + TILE - 1) // TILE, (h + TILE - 1) // TILE
    splat = np.empty((n, 10), dtype=np.float32)  # [N, 10] u, v, conic a b c, opacity, rgb, z
    box = np.empty((n, 4), dtype=np.int32)  # [N, 4] pixel box x0, x1, y0, y1 (inclusive)
    ntiles = np.empty(n, dtype=np.int32)  # [N] tiles touched, 0 = culled
    in_frustum = np.empty(n, dtype=np.uint8)  # [N]
    view = np.ascontiguousarray(camera.world_to_camera, dtype=np.float64)
    campos = np.ascontiguousarray(camera.position, dtype=np.float64)
    _project(
        prep.means, prep.scales, prep.quats, prep.opacities, prep.sh, prep.sh_degree,
        view, campos, camera.fx, camera.fy, camera.cx, camera.cy, w, h, camera.near, camera.far,
        splat, box, ntiles, in_frustum,
    )
    n_chunks = max(1, min(4 * numba.get_num_threads(), n // 4096 + 1))
    order, box_s = _sort_by_depth(splat.view(np.uint32), box, ntiles, n_chunks)  # [M] ids, [M, 4] front to back
    offsets, ids = _bin(order, box_s, tiles_x, tiles_x * tiles_y, n_chunks)  # [tiles + 1], [instances]
    out_rgb = np.zeros((h, w, 3), dtype=np.float32)
    out_alpha = np.zeros((h, w), dtype=np.float32)
    out_depth = np.zeros((h, w), dtype=np.float32)
    with numba.parallel_chunksize(4):  # dynamic-ish schedule: busy tiles cluster on the object
        _rasterize(offsets, ids, splat, box, w, h, tiles_x, out_rgb, out_alpha, out_depth)
    return out_rgb, out_alpha, out_depth, int(in_frustum.sum())
