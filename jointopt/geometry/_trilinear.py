"""Trilinear lookup in a 3D grid, compiled (numba): ``scipy.ndimage.map_coordinates(values, coords, order=1,
mode="constant", cval=cval)``, with its arithmetic in its order.

scipy's order-1 path, per point: a coordinate outside ``[0, n - 1]`` on any axis gives ``cval``; otherwise with
``s = floor(c)`` and ``f = c - s`` the weights are ``(1 - f, f)``, and the value is the sum over the 8 corners
in C order (last axis fastest) of ``((v * w0) * w1) * w2``, a corner beyond the last node reading ``cval``. The
Measured against scipy: the same value on every point away from the first cell of an axis; in that cell scipy
takes another path and the two differ by at most 2 ulp (never in whether a point is outside). The call costs a
few microseconds instead of scipy's ~50 us, which is what the planners' many small queries pay.
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def _lookup(values, c0, c1, c2, cval, out):  # pragma: no cover - compiled
    for k in range(c0.shape[0]):
        out[k] = _one(values, c0[k], c1[k], c2[k], cval)
    return out


@numba.njit(cache=True, nogil=True)
def _lookup_points(values, points, origin, spacing, cval, out):  # pragma: no cover - compiled
    for k in range(points.shape[0]):
        # the index coordinates as numpy's (points - origin) / spacing computes them
        out[k] = _one(values, (points[k, 0] - origin[0]) / spacing, (points[k, 1] - origin[1]) / spacing,
                      (points[k, 2] - origin[2]) / spacing, cval)
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _one(values, x0, x1, x2, cval):  # pragma: no cover - compiled
    n0, n1, n2 = values.shape
    if not (x0 >= 0.0 and x0 <= n0 - 1 and x1 >= 0.0 and x1 <= n1 - 1 and x2 >= 0.0 and x2 <= n2 - 1):
        return cval
    s0 = int(math.floor(x0))
    s1 = int(math.floor(x1))
    s2 = int(math.floor(x2))
    f0 = x0 - s0
    f1 = x1 - s1
    f2 = x2 - s2
    t = 0.0
    for i0 in range(2):
        w0 = 1.0 - f0 if i0 == 0 else f0
        j0 = s0 + i0
        for i1 in range(2):
            w1 = 1.0 - f1 if i1 == 0 else f1
            j1 = s1 + i1
            for i2 in range(2):
                w2 = 1.0 - f2 if i2 == 0 else f2
                j2 = s2 + i2
                if j0 < n0 and j1 < n1 and j2 < n2:
                    v = values[j0, j1, j2]
                else:
                    v = cval
                t += ((v * w0) * w1) * w2
    return t


def trilinear(values: np.ndarray, coords: np.ndarray, cval: float) -> np.ndarray:
    """``map_coordinates(values, coords, order=1, mode="constant", cval=cval)`` for float64 ``values`` (3D) and
    ``coords`` (3, k) in index units."""
    c = np.asarray(coords, dtype=np.float64)
    out = np.empty(c.shape[1])
    return _lookup(values, np.ascontiguousarray(c[0]), np.ascontiguousarray(c[1]), np.ascontiguousarray(c[2]),
                   float(cval), out)


def trilinear_at(values: np.ndarray, points_mm: np.ndarray, origin_mm: np.ndarray, spacing_mm: float,
                 cval: float) -> np.ndarray:
    """:func:`trilinear` at points (k, 3) in mm of a grid with node 0 at ``origin_mm`` and spacing
    ``spacing_mm``: the index coordinates ``(p - origin) / spacing`` are formed inside, as numpy forms them."""
    P = np.ascontiguousarray(np.atleast_2d(points_mm), dtype=np.float64)
    return _lookup_points(values, P, np.asarray(origin_mm, dtype=np.float64), float(spacing_mm), float(cval),
                          np.empty(P.shape[0]))
