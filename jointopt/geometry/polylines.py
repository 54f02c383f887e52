"""Polylines in mm: length, resampling and exact distances between points, segments and polylines."""
from __future__ import annotations

import numpy as np

from ..constants import TIP_TO_FIRST_DWELL_MM
from .vectors import frozen


def polyline_length(polyline_mm: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(polyline_mm, axis=0), axis=1).sum())


def densify_polyline(polyline_mm: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Insert points on each segment so that no spacing exceeds ``spacing_mm``; original vertices kept."""
    pts = [polyline_mm[:1]]
    for a, b in zip(polyline_mm[:-1], polyline_mm[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing_mm - 1e-9)))
        f = np.linspace(0.0, 1.0, n + 1)[1:, None]
        pts.append(a + f * (b - a))
    return np.vstack(pts)


def segment_segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Exact distance between segments ``[p0, p1]`` and ``[q0, q1]``, vectorized over rows (k, 3) -> (k,)."""
    p0, p1, q0, q1 = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (p0, p1, q0, q1))
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    denom = a * e - b * b
    eps = 1e-18
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > eps * np.maximum(a * e, eps), np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        s = np.where(a <= eps, 0.0, s)
        tnum = b * s + f
        t = np.where(e > eps, tnum / np.where(e > eps, e, 1.0), 0.0)
        # clamp t and recompute s where needed
        t_lo = t < 0.0
        t_hi = t > 1.0
        t = np.clip(t, 0.0, 1.0)
        s = np.where(t_lo & (a > eps), np.clip(-c / np.where(a > eps, a, 1.0), 0.0, 1.0), s)
        s = np.where(t_hi & (a > eps), np.clip((b - c) / np.where(a > eps, a, 1.0), 0.0, 1.0), s)
    cp = p0 + s[:, None] * d1
    cq = q0 + t[:, None] * d2
    return np.linalg.norm(cp - cq, axis=1)


def polyline_polyline_distance(a_mm: np.ndarray, b_mm: np.ndarray) -> float:
    """Exact smallest distance between two polylines (k, 3) and (l, 3), by segment pairs pruned with a KD-tree."""
    from scipy.spatial import cKDTree

    a0, a1 = a_mm[:-1], a_mm[1:]
    b0, b1 = b_mm[:-1], b_mm[1:]
    if len(a0) == 0 or len(b0) == 0:
        pa = a_mm if len(a0) == 0 else a_mm
        return float(cKDTree(b_mm).query(pa)[0].min())
    # an upper bound from the vertices, then all segment pairs whose midpoints are close enough
    upper = float(cKDTree(b_mm).query(a_mm)[0].min())
    ha = 0.5 * np.linalg.norm(a1 - a0, axis=1).max()
    hb = 0.5 * np.linalg.norm(b1 - b0, axis=1).max()
    ma, mb = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
    pairs = cKDTree(ma).query_ball_tree(cKDTree(mb), upper + ha + hb + 1e-9)
    ii = np.repeat(np.arange(len(pairs)), [len(p) for p in pairs])
    jj = np.fromiter((j for p in pairs for j in p), dtype=int, count=len(ii))
    if len(ii) == 0:
        return upper
    return float(min(upper, segment_segment_distance(a0[ii], a1[ii], b0[jj], b1[jj]).min()))


def points_to_polyline_distance(points_mm: np.ndarray, polyline_mm: np.ndarray) -> np.ndarray:
    """Exact distance of each point (k, 3) to a polyline (l, 3)."""
    a = polyline_mm[:-1]
    b = polyline_mm[1:]
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    out = np.empty(len(points_mm))
    for i0 in range(0, len(points_mm), 256):
        p = points_mm[i0:i0 + 256, None, :]
        s = np.clip(np.einsum("kij,ij->ki", p - a[None], ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
        c = a[None] + s[..., None] * ab[None]
        out[i0:i0 + 256] = np.linalg.norm(p - c, axis=2).min(axis=1)
    return out


def dwell_positions_on_segment(start_mm, tip_mm, step_mm: float) -> np.ndarray:
    """Dwell positions (k, 3) on ``[start, tip]``, tip side first, every ``step_mm`` from the first one
    ``TIP_TO_FIRST_DWELL_MM`` before the tip."""
    start_mm = np.asarray(start_mm, dtype=float)
    tip_mm = np.asarray(tip_mm, dtype=float)
    L = float(np.linalg.norm(tip_mm - start_mm))
    if L < TIP_TO_FIRST_DWELL_MM - 1e-9:
        return frozen(np.zeros((0, 3)))
    d = (tip_mm - start_mm) / L
    k = int(np.floor((L - TIP_TO_FIRST_DWELL_MM) / step_mm + 1e-9)) + 1
    s = TIP_TO_FIRST_DWELL_MM + step_mm * np.arange(k)
    return frozen(tip_mm[None, :] - s[:, None] * d[None, :])
