"""numba kernel for GATConv message passing on a fixed neighbour table (CPU inference path).

One parallel pass over the nodes does what :func:`tactoflow.learn.models._attend` does with
torch ops (gather of logits, LeakyReLU, masked softmax, sparse CSR product): for node i and
head h, alpha_ij = softmax_j(LeakyReLU(s_j + q_i)) over i's padded neighbour list, then
out_i = sum_j alpha_ij lin_j on that head's channels. float32 throughout, softmax with the
max subtracted, like torch.softmax.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(parallel=True, fastmath=True, cache=True)
def gat_aggregate(lin, att, nbr, valid, heads, slope, scratch, out):
    """lin [C, hid] f32, att [C, 2 heads] f32 (source then target logit parts), nbr [C, K] int,
    valid [C, K] bool, scratch [C, K] f32 (work space), out [C, hid] f32 (written)."""
    c, hid = lin.shape
    d = hid // heads
    k = nbr.shape[1]
    for i in prange(c):
        e = scratch[i]
        for h in range(heads):
            q = att[i, heads + h]
            m = np.float32(-np.inf)
            for j in range(k):
                if valid[i, j]:
                    v = att[nbr[i, j], h] + q
                    v = v if v > np.float32(0.0) else v * slope
                    e[j] = v
                    m = max(m, v)
            s = np.float32(0.0)
            for j in range(k):
                if valid[i, j]:
                    w = np.float32(math.exp(e[j] - m))
                    e[j] = w
                    s += w
            inv = np.float32(1.0) / s
            base = h * d
            for dd in range(d):
                out[i, base + dd] = np.float32(0.0)
            for j in range(k):
                if valid[i, j]:
                    a = e[j] * inv
                    row = nbr[i, j]
                    for dd in range(d):
                        out[i, base + dd] += a * lin[row, base + dd]
