"""Plan evaluation: rule verification with exact distances, and the seed's coverage metric Q(n, delta).

Coverage (Garg et al. 2013, eqs. 1-2): ``cover(dT, delta)`` is the set of dwell positions within ``delta`` of
the target point ``dT``; ``Q(n, delta)`` is the share of target points with at least ``n`` of them. The
smallest delta with ``Q(n, delta) = 100 %`` is, exactly, the largest over target points of the distance to the
n-th nearest dwell position.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .constants import TOL
from .geometry import bend_radius_ok, densify_polyline, points_to_polyline_distance, polyline_polyline_distance, turning_radii
from .channels.validity import build_wall_model

COVERAGE_NS = (1, 5, 12, 20)
#: verification resamples each axis at this spacing for the exact clearance query (mm)
VERIFY_SPACING_MM = 0.1


# --------------------------------------------------------------------------------------------- coverage
def grid_points_in_mesh(mesh: trimesh.Trimesh, spacing_mm: float) -> np.ndarray:
    """Points of a regular grid (spacing ``spacing_mm``, cell-centred on the mesh's box) inside a closed mesh.

    Returns (k, 3). A mesh smaller than one cell still yields its centroid, so no target is ever empty.
    """
    lo, hi = mesh.bounds
    n = np.maximum(1, np.floor((hi - lo) / spacing_mm).astype(int))
    start = 0.5 * (lo + hi) - 0.5 * (n - 1) * spacing_mm
    axes = [start[i] + spacing_mm * np.arange(n[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    import igl

    inside = np.asarray(igl.fast_winding_number(np.asarray(mesh.vertices, dtype=np.float64),
                                                np.asarray(mesh.faces, dtype=np.int64), grid)) > 0.5
    pts = grid[inside]
    if len(pts) == 0:
        pts = np.asarray(mesh.centroid)[None]
    return pts


def coverage_radii(target_points_mm: np.ndarray, dwell_positions_mm: np.ndarray,
                   ns=COVERAGE_NS) -> dict[int, float | None]:
    """Smallest delta (mm) with Q(n, delta) = 100 % for each n; ``None`` when there are fewer than n dwells."""
    out: dict[int, float | None] = {}
    m = len(dwell_positions_mm)
    if m == 0:
        return {int(n): None for n in ns}
    tree = cKDTree(dwell_positions_mm)
    kmax = min(max(ns), m)
    d, _ = tree.query(target_points_mm, k=kmax)
    d = d.reshape(len(target_points_mm), -1)
    for n in ns:
        out[int(n)] = float(d[:, n - 1].max()) if n <= m else None
    return out


def coverage_curve(target_points_mm: np.ndarray, dwell_positions_mm: np.ndarray, n: int,
                   deltas_mm: np.ndarray) -> np.ndarray:
    """Q(n, delta) in percent for each delta (monotone non-decreasing)."""
    if len(dwell_positions_mm) < n:
        return np.zeros(len(deltas_mm))
    d, _ = cKDTree(dwell_positions_mm).query(target_points_mm, k=n)
    dn = np.sort(d.reshape(len(target_points_mm), -1)[:, n - 1])
    return 100.0 * np.searchsorted(dn, deltas_mm, side="right") / len(dn)


# --------------------------------------------------------------------------------------------- verification
@dataclass(frozen=True, slots=True)
class ChannelCheck:
    channel_id: int
    min_clearance_mm: float
    min_bend_radius_mm: float
    entry_angle_deg: float
    length_mm: float


def verify_channels(case, channels, *, check_spacing_mm: float = VERIFY_SPACING_MM):
    """Re-check every geometric rule of the case format with exact mesh distances.

    channels : records with ``id``, ``axis_mm`` (k, 3) and ``dwell_positions_mm`` (d, 3): :class:`Channel`, or
    :class:`ChannelAxis` read back from a plan.
    Returns ``(violations, checks)``: one line per violated rule, and per-channel measured values.
    """
    ch = case.channel
    walls = build_wall_model(case.implant, case.voids, case.entry, ch.clearance_mm)
    entry = case.entry
    cos_alpha = np.cos(np.radians(ch.max_entry_angle_deg + TOL.verify_entry_angle_deg))
    viol: list[str] = []
    checks: list[ChannelCheck] = []
    axes = []
    for c in channels:
        cid = int(c.id)
        axis = np.asarray(c.axis_mm, dtype=float)
        axes.append((cid, axis))
        if axis.ndim != 2 or axis.shape[1] != 3 or len(axis) < 2 or not np.all(np.isfinite(axis)):
            viol.append(f"channel {cid}: axis_mm must be a list of at least two finite [x, y, z] points")
            continue
        seg_len = np.linalg.norm(np.diff(axis, axis=0), axis=1)
        if seg_len.max() > TOL.axis_spacing_mm + 1e-9:
            viol.append(f"channel {cid}: axis spacing {seg_len.max():.3f} mm exceeds {TOL.axis_spacing_mm} mm")
        if np.any(seg_len < 1e-9):
            viol.append(f"channel {cid}: axis has repeated points")
        # entry
        p0 = axis[0]
        h0 = float((p0 - entry.center_mm) @ entry.inward)
        r0 = float(np.linalg.norm((p0 - entry.center_mm) - h0 * entry.inward))
        if abs(h0) > TOL.entry_plane_mm or r0 > entry.radius_mm + TOL.entry_plane_mm:
            viol.append(f"channel {cid}: entry point is not on E (height {h0:.3g} mm, radius {r0:.3f} mm "
                        f"> {entry.radius_mm} mm)" if r0 > entry.radius_mm else
                        f"channel {cid}: entry point is {h0:.3g} mm off the base plane")
        t0 = (axis[1] - axis[0]) / np.linalg.norm(axis[1] - axis[0])
        ang = float(np.degrees(np.arccos(np.clip(t0 @ entry.inward, -1, 1))))
        if t0 @ entry.inward < cos_alpha:
            viol.append(f"channel {cid}: entry angle {ang:.2f} deg exceeds {ch.max_entry_angle_deg} deg")
        # bend radius
        radii = turning_radii(axis)
        rmin = float(radii.min()) if len(radii) else np.inf
        bend_ok = bend_radius_ok(axis, ch.min_bend_radius_mm, rel_tol=TOL.verify_bend_radius_rel)
        if not bend_ok.all():
            k = int(np.argmin(np.where(bend_ok, np.inf, radii)))
            viol.append(f"channel {cid}: bend radius {radii[k]:.3f} mm below {ch.min_bend_radius_mm} mm "
                        f"at {np.round(axis[k + 1], 2).tolist()}")
        # clearance from the implant surface and voids, exact, on a dense resampling of the axis
        dense = densify_polyline(axis, check_spacing_mm)
        clear = walls.clearance_mm(dense)
        height = walls.height_mm(dense)
        cmin = float(clear.min())
        if cmin < ch.clearance_mm - TOL.verify_distance_mm:
            k = int(np.argmin(clear))
            viol.append(f"channel {cid}: clearance {cmin:.3f} mm below {ch.clearance_mm} mm "
                        f"(diameter/2 + wall) at {np.round(dense[k], 2).tolist()}")
        if height.min() < -TOL.entry_plane_mm:
            viol.append(f"channel {cid}: axis leaves the implant through the base ({height.min():.3f} mm)")
        # self-clearance: parts of the same channel farther apart along it than pi/2 * sep keep sep
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        pairs = cKDTree(dense).query_pairs(ch.separation_mm - TOL.verify_distance_mm, output_type="ndarray")
        if len(pairs) and np.any(np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) > np.pi / 2 * ch.separation_mm):
            viol.append(f"channel {cid}: the channel comes closer than {ch.separation_mm} mm to itself")
        # dwell positions on the axis
        dw = np.asarray(c.dwell_positions_mm if c.dwell_positions_mm is not None else np.zeros((0, 3)),
                        dtype=float).reshape(-1, 3)
        if len(dw):
            dd = points_to_polyline_distance(dw, axis)
            if dd.max() > TOL.dwell_on_axis_mm:
                viol.append(f"channel {cid}: a dwell position lies {dd.max():.3g} mm off the channel axis")
        checks.append(ChannelCheck(cid, cmin, rmin, ang, float(seg_len.sum())))
    # separation between channels
    for i in range(len(axes)):
        for j in range(i + 1, len(axes)):
            (ci, ai), (cj, aj) = axes[i], axes[j]
            d = polyline_polyline_distance(ai, aj)
            if d < ch.separation_mm - TOL.verify_distance_mm:
                viol.append(f"channels {ci} and {cj}: axes {d:.3f} mm apart, below {ch.separation_mm} mm "
                            f"(diameter + wall)")
    return viol, checks
