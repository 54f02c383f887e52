"""Compiled (numba) validity queries of the planners' inner loop: what ``ValidityChecker`` and
``ChannelObstacles`` compute, without numpy's per-call overhead (an RRT iteration makes a few such queries on
5-64 points each; each numpy/cKDTree call cost 25-100 us, the compiled ones 1-3 us).

* The obstacle points sit in a uniform hash grid (CSR: points sorted by cell). :func:`min_distance` returns,
  per query point, the exact distance to the nearest obstacle point when that is below the query radius and
  ``inf`` otherwise (what ``cKDTree.query(distance_upper_bound=r)`` returns), then applies the point-sampling
  correction ``sqrt(max(d^2 - (s/2)^2, 0))`` as ``ChannelObstacles.min_distance`` always did.
* :func:`mask` fuses the checker's three rules per point (grid clearance >= the wall requirement, height above
  the base plane >= a threshold, separation from the obstacles) and queries the obstacles only for points that
  passed the first two, as the numpy version did.

The arithmetic per point is the numpy version's (the same trilinear lookup, ``(p - c) @ n`` summed in index
order, squared differences summed x, y, z), so decisions differ only where a value ties its threshold to the
last bit.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..geometry._trilinear import _one

_JIT = dict(cache=True, nogil=True)


def build_grid(points_mm: np.ndarray, cell_mm: float):
    """The hash grid of obstacle points (k, 3): ``(lo, dims, starts, sorted_points)``; cell ``c`` holds
    ``sorted_points[starts[c]:starts[c + 1]]`` (C order over ``dims``)."""
    P = np.ascontiguousarray(points_mm, dtype=np.float64)
    lo = P.min(axis=0) - cell_mm
    idx = np.floor((P - lo) / cell_mm).astype(np.int64)
    dims = idx.max(axis=0) + 2
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    order = np.argsort(key, kind="stable")
    starts = np.searchsorted(key[order], np.arange(int(np.prod(dims)) + 1)).astype(np.int64)
    return lo, dims.astype(np.int64), starts, np.ascontiguousarray(P[order])


@njit(**_JIT)
def _nearest2(x, y, z, lo, dims, starts, pts, cell, radius):  # pragma: no cover - compiled
    """Squared distance to the nearest grid point within ``radius`` of (x, y, z); inf if none."""
    best = np.inf
    r2 = radius * radius
    fx = (x - lo[0]) / cell
    fy = (y - lo[1]) / cell
    fz = (z - lo[2]) / cell
    reach = radius / cell
    if not (fx + reach >= 0.0 and fy + reach >= 0.0 and fz + reach >= 0.0
            and fx - reach <= dims[0] and fy - reach <= dims[1] and fz - reach <= dims[2]):
        return best
    i0 = max(int(math.floor(fx - reach)), 0)
    i1 = min(int(math.floor(fx + reach)), dims[0] - 1)
    j0 = max(int(math.floor(fy - reach)), 0)
    j1 = min(int(math.floor(fy + reach)), dims[1] - 1)
    k0 = max(int(math.floor(fz - reach)), 0)
    k1 = min(int(math.floor(fz + reach)), dims[2] - 1)
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            base = (i * dims[1] + j) * dims[2]
            for m in range(starts[base + k0], starts[base + k1 + 1]):
                dx = x - pts[m, 0]
                dy = y - pts[m, 1]
                dz = z - pts[m, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < best:
                    best = d2
    return best if best < r2 else np.inf


@njit(**_JIT)
def _corrected(d2, half2):  # pragma: no cover - compiled
    if d2 == np.inf:
        return np.inf
    d = math.sqrt(d2)
    return math.sqrt(max(d * d - half2, 0.0))


@njit(**_JIT)
def min_distance(points, lo, dims, starts, pts, cell, radius, half2, out):  # pragma: no cover - compiled
    for k in range(points.shape[0]):
        out[k] = _corrected(_nearest2(points[k, 0], points[k, 1], points[k, 2], lo, dims, starts, pts, cell,
                                      radius), half2)
    return out


@njit(**_JIT)
def _point_ok(points, k, values, origin, spacing, cval, wall_req, center, inward, h_min,
              lo, dims, starts, pts, cell, radius, half2, sep_req):  # pragma: no cover - compiled
    x = points[k, 0]
    y = points[k, 1]
    z = points[k, 2]
    if not (_one(values, (x - origin[0]) / spacing, (y - origin[1]) / spacing, (z - origin[2]) / spacing, cval)
            >= wall_req):
        return False
    h = (x - center[0]) * inward[0] + (y - center[1]) * inward[1] + (z - center[2]) * inward[2]
    if not (h >= h_min):
        return False
    if pts.shape[0] == 0:
        return True
    return _corrected(_nearest2(x, y, z, lo, dims, starts, pts, cell, radius), half2) >= sep_req


@njit(**_JIT)
def mask(points, values, origin, spacing, cval, wall_req, center, inward, h_min,
         lo, dims, starts, pts, cell, radius, half2, sep_req, out):  # pragma: no cover - compiled
    """Per-point validity into ``out`` (bool)."""
    for k in range(points.shape[0]):
        out[k] = _point_ok(points, k, values, origin, spacing, cval, wall_req, center, inward, h_min,
                           lo, dims, starts, pts, cell, radius, half2, sep_req)
    return out


@njit(**_JIT)
def first_ok(points, values, origin, spacing, cval, wall_req, center, inward, h_min,
             lo, dims, starts, pts, cell, radius, half2, sep_req):  # pragma: no cover - compiled
    """Index of the first valid point, -1 if none."""
    for k in range(points.shape[0]):
        if _point_ok(points, k, values, origin, spacing, cval, wall_req, center, inward, h_min,
                     lo, dims, starts, pts, cell, radius, half2, sep_req):
            return k
    return -1


@njit(**_JIT)
def all_ok(points, values, origin, spacing, cval, wall_req, center, inward, h_min,
           lo, dims, starts, pts, cell, radius, half2, sep_req):  # pragma: no cover - compiled
    for k in range(points.shape[0]):
        if not _point_ok(points, k, values, origin, spacing, cval, wall_req, center, inward, h_min,
                         lo, dims, starts, pts, cell, radius, half2, sep_req):
            return False
    return True
