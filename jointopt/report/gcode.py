"""FDM G-code as extruded segments, and the check that no extrusion enters a channel lumen.

Pure functions: a G-code text (as written by PrusaSlicer, Marlin/RepRap dialect) becomes the straight
extrusion moves it contains, as ``(n, 2, 3)`` arrays of start and end points (mm, printer frame); those are
then measured against channel axes (mm, same frame) to find extrusion inside a lumen of radius ``radius_mm``.

Conventions: all lengths mm; a lumen is the ball of radius ``radius_mm`` swept along the channel axis (entry
point first, closed tip last), extended ``base_overshoot_mm`` beyond the entry point along the entry tangent,
where it opens through the base (see :func:`jointopt.meshops.lumen_manifold`).
"""
from __future__ import annotations

import re
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ..constants import LUMEN_BASE_OVERSHOOT_MM

__all__ = [
    "extrusion_segments",
    "layer_heights_mm",
    "lumen_axis_mm",
    "segment_axis_distance_mm",
    "lumen_intrusions",
    "base_down_transform",
]

_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
#: G-code feature-type comment written by PrusaSlicer before each extrusion role
_TYPE_PREFIX = ";TYPE:"


def extrusion_segments(gcode_text: str, *, with_types: bool = False):
    """The extrusion moves of a G-code program as straight segments.

    Understands ``G0``/``G1`` moves, ``G90``/``G91`` (absolute/relative XYZ, and E unless overridden),
    ``M82``/``M83`` (absolute/relative E) and ``G92`` (set position, e.g. ``G92 E0``); a move extrudes when
    its E advances (``dE > 0``) while X or Y changes. Travel moves, retractions/primes (E only) and Z moves
    are not segments. Units must be mm (``G20``, inches, and arc moves ``G2``/``G3`` raise ``ValueError``
    rather than being silently ignored).

    Returns ``segments`` ``(n, 2, 3)`` float (start and end point of each extrusion move, mm), and with
    ``with_types=True`` also ``types`` ``(n,)`` str: the last ``;TYPE:`` comment before the move (PrusaSlicer's
    feature role, e.g. ``"Perimeter"``, ``"Support material"``, ``"Skirt/Brim"``; ``""`` if none).
    """
    pos = np.zeros(3)
    e = 0.0
    abs_xyz = True
    abs_e = True
    role = ""
    starts: list[tuple[float, float, float]] = []
    ends: list[tuple[float, float, float]] = []
    roles: list[str] = []
    for raw in gcode_text.splitlines():
        line = raw.strip()
        if line.startswith(_TYPE_PREFIX):
            role = line[len(_TYPE_PREFIX):].strip()
            continue
        code = line.split(";", 1)[0].strip()
        if not code:
            continue
        words = _WORD.findall(code)
        if not words:
            continue
        letter, number = words[0][0].upper(), words[0][1]
        cmd = f"{letter}{int(float(number))}"
        args = {k.upper(): float(v) for k, v in words[1:]}
        if cmd in ("G0", "G1"):
            new = pos.copy()
            for i, axis in enumerate("XYZ"):
                if axis in args:
                    new[i] = args[axis] if abs_xyz else pos[i] + args[axis]
            de = 0.0
            if "E" in args:
                new_e = args["E"] if abs_e else e + args["E"]
                de = new_e - e
                e = new_e
            if de > 0 and (new[0] != pos[0] or new[1] != pos[1]):
                starts.append(tuple(pos))
                ends.append(tuple(new))
                roles.append(role)
            pos = new
        elif cmd == "G92":
            for i, axis in enumerate("XYZ"):
                if axis in args:
                    pos[i] = args[axis]
            if "E" in args:
                e = args["E"]
            elif not args:
                pos[:] = 0.0
                e = 0.0
        elif cmd == "G90":
            abs_xyz = abs_e = True
        elif cmd == "G91":
            abs_xyz = abs_e = False
        elif cmd == "M82":
            abs_e = True
        elif cmd == "M83":
            abs_e = False
        elif cmd in ("G2", "G3"):
            raise ValueError(f"arc moves are not supported (disable arc fitting): {raw!r}")
        elif cmd == "G20":
            raise ValueError("G-code in inches (G20) is not supported")
    segments = np.empty((len(starts), 2, 3))
    if starts:
        segments[:, 0] = starts
        segments[:, 1] = ends
    if with_types:
        return segments, np.asarray(roles, dtype=str)
    return segments


def layer_heights_mm(segments_mm: np.ndarray, *, decimals: int = 3) -> np.ndarray:
    """The distinct heights of extrusion (mm, ascending, rounded to ``decimals``): the printed layers.

    segments_mm : (n, 2, 3). Returns (k,)."""
    segments_mm = np.asarray(segments_mm, dtype=float).reshape(-1, 2, 3)
    return np.unique(np.round(segments_mm[:, :, 2], decimals))


def lumen_axis_mm(axis_mm: np.ndarray, *, base_overshoot_mm: float = LUMEN_BASE_OVERSHOOT_MM) -> np.ndarray:
    """The axis of the whole lumen: the channel axis ``(k, 3)`` (entry point first) preceded by its extension
    ``base_overshoot_mm`` beyond the entry point along the entry tangent (the lumen opens through the base
    there). Returns ``(k + 1, 3)``."""
    axis_mm = np.asarray(axis_mm, dtype=float)
    t0 = axis_mm[1] - axis_mm[0]
    t0 = t0 / np.linalg.norm(t0)
    return np.vstack([axis_mm[0] - base_overshoot_mm * t0, axis_mm])


def _densify(polyline_mm: np.ndarray, step_mm: float) -> np.ndarray:
    """Points along a polyline ``(k, 3)`` no more than ``step_mm`` apart, vertices included. Returns (m, 3)."""
    out = [polyline_mm[:1]]
    for a, b in zip(polyline_mm[:-1], polyline_mm[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_mm)))
        s = np.arange(1, n + 1)[:, None] / n
        out.append(a + s * (b - a))
    return np.vstack(out)


def segment_axis_distance_mm(segments_mm: np.ndarray, polyline_mm: np.ndarray, *, step_mm: float = 0.1,
                             max_distance_mm: float = np.inf) -> np.ndarray:
    """For each segment, the smallest distance of its points to a polyline (mm).

    Each segment is sampled every ``step_mm`` or closer (end points included) and the polyline is densified
    to ``step_mm / 2``; the result overestimates the exact segment-to-polyline distance ``d`` by at most about
    ``(step / 2)^2 / (2 d)`` (~1 um for the default step at a lumen radius). Segments farther than
    ``max_distance_mm`` everywhere get ``inf`` (a cheap prefilter: use a finite bound on large G-code).

    segments_mm : (n, 2, 3); polyline_mm : (k, 3). Returns (n,).
    """
    segments_mm = np.asarray(segments_mm, dtype=float).reshape(-1, 2, 3)
    dense = _densify(np.asarray(polyline_mm, dtype=float), step_mm / 2)
    tree = cKDTree(dense, leafsize=64)  # collinear points: small leaves make queries slow
    out = np.full(len(segments_mm), np.inf)
    if not len(segments_mm):
        return out
    a, b = segments_mm[:, 0], segments_mm[:, 1]
    half_mm = np.linalg.norm(b - a, axis=1) / 2
    near = np.arange(len(segments_mm))
    if np.isfinite(max_distance_mm):
        # prefilter 1: the segment's bounding box, grown by max_distance_mm, meets the polyline's
        lo, hi = dense.min(axis=0) - max_distance_mm, dense.max(axis=0) + max_distance_mm
        near = np.flatnonzero(np.all((np.maximum(a, b) >= lo) & (np.minimum(a, b) <= hi), axis=1))
        # prefilter 2: the midpoint's distance minus the half length bounds every point's distance from below
        d_mid, _ = tree.query((a[near] + b[near]) / 2)
        near = near[d_mid - half_mm[near] <= max_distance_mm]
    if not len(near):
        return out
    n_pts = np.maximum(1, np.ceil(2 * half_mm[near] / step_mm).astype(int)) + 1
    seg_of = np.repeat(np.arange(len(near)), n_pts)
    first = np.cumsum(n_pts) - n_pts
    k = np.arange(len(seg_of)) - first[seg_of]
    s = (k / (n_pts[seg_of] - 1))[:, None]
    pts = a[near][seg_of] + s * (b[near] - a[near])[seg_of]
    d, _ = tree.query(pts, distance_upper_bound=max_distance_mm * (1 + 1e-9))
    dmin = np.full(len(near), np.inf)
    np.minimum.at(dmin, seg_of, d)
    dmin[dmin > max_distance_mm] = np.inf
    out[near] = dmin
    return out


def lumen_intrusions(segments_mm: np.ndarray, axes_mm: Sequence[np.ndarray], radius_mm: float, *,
                     tolerance_mm: float = 0.25, step_mm: float = 0.1,
                     base_overshoot_mm: float = LUMEN_BASE_OVERSHOOT_MM) -> list[np.ndarray]:
    """The extrusion segments that enter each lumen.

    A segment intrudes the lumen of a channel when some point of its centre line lies closer than
    ``radius_mm - tolerance_mm`` to the lumen axis (:func:`lumen_axis_mm`: the channel axis with its
    extension through the base). Every layer counts, the first included. ``tolerance_mm`` absorbs what a
    correct slice still does within the lumen's radius: the slice is taken at mid-layer but the move is
    written at the layer top (up to half a layer height), polygon simplification and the slicer's rounding
    (a few 0.01 mm); a perimeter round an open lumen has its centre line half an extrusion width *outside*
    the radius, so a correct print keeps a clearance of about ``radius + width / 2``.

    segments_mm : (n, 2, 3), printer frame; axes_mm : per channel (k_i, 3) in the same frame, entry point
    first. Returns per channel the indices (ascending, int) of the intruding segments.
    """
    limit_mm = radius_mm - tolerance_mm
    if limit_mm <= 0:
        raise ValueError("tolerance_mm must be smaller than radius_mm")
    out = []
    for axis in axes_mm:
        d = segment_axis_distance_mm(segments_mm, lumen_axis_mm(axis, base_overshoot_mm=base_overshoot_mm),
                                     step_mm=step_mm, max_distance_mm=radius_mm + 1.0)
        out.append(np.flatnonzero(d < limit_mm))
    return out


def base_down_transform(vertices_mm: np.ndarray, entry_normal: np.ndarray,
                        bed_centre_xy_mm: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """The rigid transform that puts a part base-down on the bed: the entry face's outward normal turned to
    ``-z`` (the smallest rotation; a half turn about ``x`` if the normal is ``+z``), then the bounding box's
    ``x``/``y`` centre moved to ``bed_centre_xy_mm`` and its lowest point to ``z = 0``.

    vertices_mm : (n, 3); entry_normal : (3,). Returns (4, 4), acting on column vectors ``[x, y, z, 1]``.
    """
    n = np.asarray(entry_normal, dtype=float)
    n = n / np.linalg.norm(n)
    down = np.array([0.0, 0.0, -1.0])
    v = np.cross(n, down)
    c = float(n @ down)
    if c < -1 + 1e-12:  # normal is +z: half turn about x
        R = np.diag([1.0, -1.0, -1.0])
    else:
        K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        R = np.eye(3) + K + K @ K / (1 + c)
    p = np.asarray(vertices_mm, dtype=float) @ R.T
    lo, hi = p.min(axis=0), p.max(axis=0)
    T = np.eye(4)
    T[:3, :3] = R
    T[:2, 3] = np.asarray(bed_centre_xy_mm, dtype=float) - (lo[:2] + hi[:2]) / 2
    T[2, 3] = -lo[2]
    return T
