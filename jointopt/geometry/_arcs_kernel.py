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

_KAPPA_SERIES = 1e-6  # below this curvature (1/mm) the series forms are used (arcs.py uses it too)


@njit(cache=True, nogil=True, inline="always")
def _steer(px, py, pz, tx, ty, tz, q):  # pragma: no cover - compiled
    """:func:`arcs.steer` for one state, scalars: ``(kappa, theta, length, perp0, perp1, perp2, b)``, ``length``
    before the ``theta < 0`` rule (the callers apply it)."""
    d0 = q[0] - px
    d1 = q[1] - py
    d2 = q[2] - pz
    a = (d0 * tx + d2 * tz) + d1 * ty  # einsum's order (numpy 2.x: lanes 0 and 2 first)
    p0 = d0 - a * tx
    p1 = d1 - a * ty
    p2 = d2 - a * tz
    b = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    dist2 = a * a + b * b
    kappa = 2.0 * b / dist2 if dist2 > 0 else 0.0
    theta = math.atan2(a * kappa, 1.0 - b * kappa)
    if kappa > _KAPPA_SERIES:
        length = theta / kappa
    else:
        length = a / max(1.0 - b * kappa, 1e-300)
    return kappa, theta, length, p0, p1, p2, b


@njit(cache=True, nogil=True)
def nearest_reachable(P, T, n, q, kappa_max):  # pragma: no cover - compiled
    """``(i, d_i)``: the first node of ``P[:n], T[:n]`` with the least reachability distance to ``q``
    (``kappa <= kappa_max`` and ``theta >= 0``, else inf); ``(0, inf)`` when none is reachable."""
    best = np.inf
    best_i = 0
    for i in range(n):
        kappa, theta, length, _, _, _, _ = _steer(P[i, 0], P[i, 1], P[i, 2], T[i, 0], T[i, 1], T[i, 2], q)
        if kappa <= kappa_max and theta >= 0 and length < best:
            best = length
            best_i = i
    return best_i, best


@njit(cache=True, nogil=True)
def steer_one(p, t, q):  # pragma: no cover - compiled
    """:func:`arcs.steer` for one state: ``(kappa, theta, length, n0, n1, n2, straight)``; ``straight`` (b == 0)
    leaves the normal to the caller (``any_perpendicular``)."""
    kappa, theta, length, p0, p1, p2, b = _steer(p[0], p[1], p[2], t[0], t[1], t[2], q)
    if not theta >= 0:
        length = np.inf
    bb = b if b > 0 else 1.0
    return kappa, theta, length, p0 / bb, p1 / bb, p2 / bb, not (b > 0)


@njit(cache=True, nogil=True)
def sample_arc(p, t, normal, kappa, length, spacing):  # pragma: no cover - compiled
    """:func:`arcs.sample_arc` (``np.linspace`` and :func:`arcs.arc_states`, operation for operation)."""
    n = max(1, int(math.ceil(length / spacing - 1e-9)))
    step = length / n
    pts = np.empty((n + 1, 3))
    tans = np.empty((n + 1, 3))
    for i in range(n + 1):
        if i == n:
            s = length
        elif step == 0:
            s = i / n * length
        else:
            s = i * step + 0.0
        ks = kappa * s
        if kappa > _KAPPA_SERIES:
            f_t = math.sin(ks) / kappa
            f_n = (1.0 - math.cos(ks)) / kappa
        else:
            f_t = s * (1.0 - ks * ks / 6.0)
            f_n = s * ks / 2.0 * (1.0 - ks * ks / 12.0)
        c = math.cos(ks)
        sn = math.sin(ks)
        for j in range(3):
            pts[i, j] = p[j] + f_t * t[j] + f_n * normal[j]
            tans[i, j] = c * t[j] + sn * normal[j]
    return pts, tans
