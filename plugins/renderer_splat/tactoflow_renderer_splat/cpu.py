"""The fast CPU backend: INRIA 3DGS's tile rasterizer as numba kernels, tiles in parallel.

Three passes, none of which allocates anything N x H x W:
1. `_project` (parallel over Gaussians): frustum test, EWA covariance, conic, per-view SH
   colour, and the pixel box outside which alpha < 1/255 for sure (the box comes from the
   opacity, as in gsplat >= 1.4, so a low-opacity splat touches fewer tiles).
2. `_sort_by_depth` (a stable radix sort of the visible splats by camera z, gathering them
   into one packed row each) and `_bin` (parallel over chunks: per-chunk tile histograms, a
   prefix sum, a stable scatter), which together give per-tile lists sorted by (tile, depth).
3. `_rasterize` (parallel over 16x16 tiles): each tile composites its list front to back,
   visiting only the pixels of each row where the splat can reach alpha >= 1/255, skipping
   saturated rows and leaving the tile once all of its pixels are saturated.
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

@njit(parallel=True, cache=True)
def _project(
    means, scales, quats, opacities, sh, degree,  # [N, 3], [N, 3], [N, 4], [N], [N, K, 3]
    view, campos, fx, fy, cx, cy, width, height, near, far,  # [4, 4], [3], camera
    splat, box, ntiles, in_frustum,  # outputs: [N, 12] float32, [N, 4] int32, [N], [N]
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
        qw /= qn; qx /= qn; qy /= qn; qz /= qn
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
        txz = min(max(x / z, -lim_xn), lim_xp)
        tyz = min(max(y / z, -lim_yn), lim_yp)
        j00 = fx / z; j02 = -fx * txz / z
        j11 = fy / z; j12 = -fy * tyz / z
        # T = J M  [2, 3]; cov2d = T T^T
        t00 = j00 * m00 + j02 * m20; t01 = j00 * m01 + j02 * m21; t02 = j00 * m02 + j02 * m22
        t10 = j11 * m10 + j12 * m20; t11 = j11 * m11 + j12 * m21; t12 = j11 * m12 + j12 * m22
        ca = t00 * t00 + t01 * t01 + t02 * t02 + EPS2D
        cb = t00 * t10 + t01 * t11 + t02 * t12
        cc = t10 * t10 + t11 * t11 + t12 * t12 + EPS2D
        det = ca * cc - cb * cb
        if not (det > 0.0) or not math.isfinite(det):
            continue
        u = fx * x / z + cx
        v = fy * y / z + cy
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
        # splat row: u, v, conic (a, b, c), opacity, r, g, b, camera z, 2 ln(255 o), exp(-conic a)
        splat[i, 0] = u
        splat[i, 1] = v
        splat[i, 2] = cc / det
        splat[i, 3] = -cb / det
        splat[i, 4] = ca / det
        splat[i, 5] = o
        splat[i, 9] = z
        splat[i, 10] = k
        splat[i, 11] = math.exp(-cc / det)
        dx = px - campos[0]; dy = py - campos[1]; dz = pz - campos[2]
        dn = math.sqrt(dx * dx + dy * dy + dz * dz)
        if dn > 0.0:
            dx /= dn; dy /= dn; dz /= dn
        eval_sh_point(sh, i, degree, dx, dy, dz, splat[i, 6:9])


@njit(parallel=True, cache=True)
def _sort_by_depth(splat, box, ntiles, n_chunks):
    """Ids of the Gaussians that touch a tile, sorted front to back: a stable LSD radix
    sort on the float32 bit pattern of the depth (positive floats order like their bits),
    12 bits a pass on keys minus their minimum (two passes for depths within 4 binades). Returns the
    splat rows and boxes gathered in that order, so later passes read memory in sequence."""
    n = splat.shape[0]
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
            key = splat[i, 9:10].view(np.uint32)[0]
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
        for c in range(n_chunks):  # serial: ~1 ms per 100k keys, and a parallel launch costs more on a busy CPU
            for j in range(c * step, min(m, (c + 1) * step)):
                hist[c, (keys[j] >> shift) & 4095] += 1
        start = np.empty((n_chunks, 4096), dtype=np.int64)
        total = 0
        for d in range(4096):
            for c in range(n_chunks):
                start[c, d] = total
                total += hist[c, d]
        for c in range(n_chunks):  # serial: ~1 ms per 100k keys, and a parallel launch costs more on a busy CPU
            cursor = start[c]
            for j in range(c * step, min(m, (c + 1) * step)):
                d = (keys[j] >> shift) & 4095
                keys_tmp[cursor[d]] = keys[j]
                ids_tmp[cursor[d]] = ids[j]
                cursor[d] += 1
        keys, keys_tmp = keys_tmp, keys
        ids, ids_tmp = ids_tmp, ids
        shift += 12
    splat_s = np.empty((m, splat.shape[1]), dtype=np.float32)
    box_s = np.empty((m, 4), dtype=np.int32)
    for j in prange(m):
        i = ids[j]
        for c in range(splat.shape[1]):
            splat_s[j, c] = splat[i, c]
        for c in range(4):
            box_s[j, c] = box[i, c]
    return splat_s, box_s


@njit(parallel=True, cache=True)
def _bin(box, tiles_x, n_tiles, n_chunks):
    """Per-tile lists over depth-sorted splats: offsets [n_tiles + 1] and ids [instances],
    each tile's ids increasing, i.e. front to back: a stable counting sort of (tile, depth)."""
    n = box.shape[0]
    step = (n + n_chunks - 1) // n_chunks
    hist = np.zeros((n_chunks, n_tiles), dtype=np.int64)
    for c in prange(n_chunks):
        for j in range(c * step, min(n, (c + 1) * step)):
            for ty in range(box[j, 2] // TILE, box[j, 3] // TILE + 1):
                for tx in range(box[j, 0] // TILE, box[j, 1] // TILE + 1):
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
            for ty in range(box[j, 2] // TILE, box[j, 3] // TILE + 1):
                for tx in range(box[j, 0] // TILE, box[j, 1] // TILE + 1):
                    t = ty * tiles_x + tx
                    ids[cursor[t]] = j
                    cursor[t] += 1
    return offsets, ids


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
        row_len = x1 - x0 + 1
        full = (np.int64(1) << row_len) - 1
        rows_left = y1 - y0 + 1
        trans = np.ones(TILE * TILE, dtype=np.float32)
        acc = np.zeros((TILE * TILE, 4), dtype=np.float32)  # r, g, b, depth (premultiplied)
        done = np.zeros(TILE, dtype=np.int64)  # per tile row, bit c: pixel x0 + c is saturated
        for k in range(start, end):  # front to back
            g = ids[k]
            gx0 = max(box[g, 0], x0); gx1 = min(box[g, 1], x1)
            gy0 = max(box[g, 2], y0); gy1 = min(box[g, 3], y1)
            mx = splat[g, 0]; my = splat[g, 1]
            ca = splat[g, 2]; cb = splat[g, 3]; cc = splat[g, 4]
            o = splat[g, 5]
            cr = splat[g, 6]; cg = splat[g, 7]; cbl = splat[g, 8]; z = splat[g, 9]
            # Row span where alpha >= 1/255: ca dx^2 + 2 cb dy dx + cc dy^2 - 2 ln(255 o) <= 0.
            lm2 = splat[g, 10]
            step2 = splat[g, 11]
            inv_ca = np.float32(1.0) / ca
            for py in range(gy0, gy1 + 1):
                r = py - y0
                dm = done[r]
                if dm == full:
                    continue
                dy = np.float32(py) + np.float32(0.5) - my
                disc = cb * cb * dy * dy - ca * (cc * dy * dy - lm2)
                if disc < 0.0:
                    continue
                sq = math.sqrt(disc)
                lo = mx + (-cb * dy - sq) * inv_ca - np.float32(0.5)
                hi = mx + (-cb * dy + sq) * inv_ca - np.float32(0.5)
                sx0 = max(gx0, int(math.floor(lo)))  # floor/ceil widen by up to a pixel: safe
                sx1 = min(gx1, int(math.ceil(hi)))
                if sx0 > sx1:
                    continue
                span = ((np.int64(1) << (sx1 - x0 + 1)) - 1) ^ ((np.int64(1) << (sx0 - x0)) - 1)
                if dm & span == span:
                    continue  # every pixel this splat reaches in the row is saturated
                base = r * TILE - x0
                # exp(power) along the row by recurrence: power is quadratic in dx, so
                # G(dx + 1) = G(dx) * e1 with e1 multiplied by exp(-ca) each step (<= 16 steps,
                # float32 relative error ~1e-6; the span starts near the ellipse, so no underflow).
                dx = np.float32(sx0) + np.float32(0.5) - mx
                gauss = math.exp(np.float32(-0.5) * (ca * dx * dx + cc * dy * dy) - cb * dx * dy)
                step1 = math.exp(-ca * dx - np.float32(0.5) * ca - cb * dy)
                for px in range(sx0, sx1 + 1):
                    g_here = gauss
                    gauss *= step1
                    step1 *= step2
                    bit = np.int64(1) << (px - x0)
                    if dm & bit:
                        continue
                    alpha = min(np.float32(ALPHA_MAX), o * np.float32(g_here))
                    if alpha < np.float32(ALPHA_MIN):
                        continue
                    li = base + px
                    t_now = trans[li]
                    t_next = t_now * (np.float32(1.0) - alpha)
                    if t_next < np.float32(T_MIN):
                        dm |= bit
                        continue
                    w = alpha * t_now
                    acc[li, 0] += w * cr
                    acc[li, 1] += w * cg
                    acc[li, 2] += w * cbl
                    acc[li, 3] += w * z
                    trans[li] = t_next
                if dm != done[r]:
                    done[r] = dm
                    if dm == full:
                        rows_left -= 1
            if rows_left == 0:
                break  # every pixel of the tile is saturated
        for py in range(y0, y1 + 1):
            for px in range(x0, x1 + 1):
                li = (py - y0) * TILE + (px - x0)
                out_rgb[py, px, 0] = acc[li, 0]
                out_rgb[py, px, 1] = acc[li, 1]
                out_rgb[py, px, 2] = acc[li, 2]
                out_alpha[py, px] = np.float32(1.0) - trans[li]
                out_depth[py, px] = acc[li, 3]


def render_cpu(prep: Prepared, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Premultiplied radiance [H, W, 3], alpha [H, W], accumulated depth [H, W], frustum count."""
    n, w, h = prep.n, camera.width, camera.height
    tiles_x, tiles_y = (w + TILE - 1) // TILE, (h + TILE - 1) // TILE
    splat = np.empty((n, 12), dtype=np.float32)  # [N, 12] u, v, conic a b c, opacity, rgb, z, 2 ln(255 o), exp(-a)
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
    splat_s, box_s = _sort_by_depth(splat, box, ntiles, n_chunks)  # [M, 12], [M, 4] front to back
    offsets, ids = _bin(box_s, tiles_x, tiles_x * tiles_y, n_chunks)
    out_rgb = np.zeros((h, w, 3), dtype=np.float32)
    out_alpha = np.zeros((h, w), dtype=np.float32)
    out_depth = np.zeros((h, w), dtype=np.float32)
    with numba.parallel_chunksize(4):  # dynamic-ish schedule: busy tiles cluster on the object
        _rasterize(offsets, ids, splat_s, box_s, w, h, tiles_x, out_rgb, out_alpha, out_depth)
    return out_rgb, out_alpha, out_depth, int(in_frustum.sum())
