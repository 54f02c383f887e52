"""Compiled (numba) nearest-node query of the arc RRT: :func:`arcs.reachability_distance` over the tree's
nodes and its argmin, in one call (the numpy version runs ~15 array operations per iteration; ~90 us at a
few hundred nodes, this ~2 us).

Per node the arithmetic is :func:`arcs.steer`'s, operation for operation (``a = d . t`` summed as numpy's
``einsum`` sums three terms: ``(x + z) + y``;
``b = |d - a t|``; ``kappa = 2 b / (a^2 + b^2)``; ``theta = atan2(a kappa, 1 - b kappa)``; the series below
``_KAPPA_SERIES``), and ties go to the first node as ``np.argmin``'s do.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .arcs import _KAPPA_SERIES


@njit(cache=True, nogil=True)
def nearest_reachable(P, T, n, q, kappa_max):  # pragma: no cover - compiled
    """``(i, d_i)``: the first node of ``P[:n], T[:n]`` with the least reachability distance to ``q``
    (``kappa <= kappa_max`` and ``theta >= 0``, else inf); ``(0, inf)`` when none is reachable."""
    best = np.inf
    best_i = 0
    for i in range(n):
        d0 = q[0] - P[i, 0]
        d1 = q[1] - P[i, 1]
        d2 = q[2] - P[i, 2]
        a = (d0 * T[i, 0] + d2 * T[i, 2]) + d1 * T[i, 1]  # einsum's order (numpy 2.x: lanes 0 and 2 first)
        p0 = d0 - a * T[i, 0]
        p1 = d1 - a * T[i, 1]
        p2 = d2 - a * T[i, 2]
        b = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        dist2 = a * a + b * b
        kappa = 2.0 * b / dist2 if dist2 > 0 else 0.0
        theta = math.atan2(a * kappa, 1.0 - b * kappa)
        if not (kappa <= kappa_max and theta >= 0):
            continue
        if kappa > _KAPPA_SERIES:
            length = theta / kappa
        else:
            length = a / max(1.0 - b * kappa, 1e-300)
        if length < best:
            best = length
            best_i = i
    return best_i, best
