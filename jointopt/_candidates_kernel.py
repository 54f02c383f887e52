"""Compiled (numba) inner query of the candidate packing (:func:`jointopt.candidates._run_along`): the free
representatives near a line and the contiguous run of them around the seed. The packing asks it about 2 000
times per placed segment; numpy spent ~40 us a call on array overhead, this ~3 us.

Per point the arithmetic is the numpy version's order (``s = rel . d`` summed x, y, z; ``perp = |rel - s d|``);
the run is read from the points sorted by ``s`` with a stable sort (ties keep index order).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def run_along(reps, free, si, d, tol, w, max_len):  # pragma: no cover - compiled
    """``(members, s_lo, s_hi)``: the run of free points (indices into ``reps``) within ``tol`` of the line
    through ``reps[si]`` along ``d``, gaps <= 1.5 w and span <= ``max_len``; empty ``members`` when none."""
    n = free.shape[0]
    idx = np.empty(n, dtype=np.int64)
    s_all = np.empty(n)
    m = 0
    x0 = reps[si, 0]
    y0 = reps[si, 1]
    z0 = reps[si, 2]
    for k in range(n):
        j = free[k]
        r0 = reps[j, 0] - x0
        r1 = reps[j, 1] - y0
        r2 = reps[j, 2] - z0
        s = r0 * d[0] + r1 * d[1] + r2 * d[2]
        p0 = r0 - s * d[0]
        p1 = r1 - s * d[1]
        p2 = r2 - s * d[2]
        if math.sqrt(p0 * p0 + p1 * p1 + p2 * p2) <= tol:
            idx[m] = j
            s_all[m] = s
            m += 1
    if m == 0:
        return idx[:0], 0.0, 0.0
    order = np.argsort(s_all[:m], kind="mergesort")
    s = s_all[:m][order]
    members = idx[:m][order]
    k0 = 0
    while k0 < m and s[k0] < 0.0:  # np.searchsorted(s, 0.0), left side
        k0 += 1
    k0 = min(max(k0, 0), m - 1)
    lo = k0
    hi = k0
    gap = 1.5 * w
    while lo > 0 and s[lo] - s[lo - 1] <= gap and s[hi] - s[lo - 1] <= max_len:
        lo -= 1
    while hi < m - 1 and s[hi + 1] - s[hi] <= gap and s[hi + 1] - s[lo] <= max_len:
        hi += 1
    return members[lo:hi + 1].copy(), s[lo], s[hi]
