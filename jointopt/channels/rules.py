"""The planners' own check of every geometric rule of the case format, with exact distances (libigl, exact
segment-segment distances, an exact chord/turning-angle bend test) on a 0.1 mm resampling of each axis.

It shares the planners' wall model (:func:`jointopt.channels.validity.build_wall_model`) and their tissue rules
(:mod:`jointopt.channels.needles`); the independent second check that shares none of their code is
:mod:`jointopt.verifier` (python-fcl). ``solve`` and ``verify`` run both."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..constants import TOL
from ..geometry import bend_radius_ok, densify_polyline, points_to_polyline_distance, polyline_polyline_distance, turning_radii
from ..records import ChannelKind
from .validity import build_wall_model

#: verification resamples each axis at this spacing for the exact clearance query (mm)
VERIFY_SPACING_MM = 0.1


# --------------------------------------------------------------------------------------------- verification
@dataclass(frozen=True, slots=True)
class ChannelCheck:
    channel_id: int
    min_clearance_mm: float
    min_bend_radius_mm: float
    entry_angle_deg: float
    length_mm: float


def verify_channels(case, channels, *, check_spacing_mm: float = VERIFY_SPACING_MM, walls=None):
    """Re-check every geometric rule of the case format with exact mesh distances.

    channels : records with ``id``, ``axis_mm`` (k, 3) and ``dwell_positions_mm`` (d, 3): :class:`Channel`, or
    :class:`ChannelAxis` read back from a plan.
    Returns ``(violations, checks)``: one line per violated rule, and per-channel measured values. ``walls``: the
    case's wall model when the caller has it (``Environment.walls``, built by the same call), else built here.
    """
    ch = case.channel
    if walls is None:
        walls = build_wall_model(case.implant, case.voids, case.entry, ch.clearance_mm)
    entry = case.entry
    cos_alpha = np.cos(np.radians(ch.max_entry_angle_deg + TOL.verify_entry_angle_deg))
    viol: list[str] = []
    checks: list[ChannelCheck] = []
    axes = []
    # the exact clearance of every channel's dense axis in one query (one distance tree, not one per channel)
    dense_of = {}
    for c in channels:
        axis = np.asarray(c.axis_mm, dtype=float)
        if axis.ndim == 2 and axis.shape[1] == 3 and len(axis) >= 2 and np.all(np.isfinite(axis)):
            dense = densify_polyline(axis, check_spacing_mm)
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
            walled = inside = np.ones(len(dense), dtype=bool)
            gv: list[str] = []
            wall_end = np.zeros((0, 3))
            if getattr(c, "kind", ChannelKind.IMPLANT) != ChannelKind.IMPLANT:
                gv, walled, inside, wall_end = _guide_rules(case, c, dense, s)
            dense_of[id(c)] = (dense, s, walled, inside, gv, np.vstack([dense[walled], wall_end]))
    walled_pts = [d[5] for d in dense_of.values()]
    all_clear = walls.clearance_mm(np.vstack(walled_pts)) if sum(len(w) for w in walled_pts) else np.zeros(0)
    clear_of, k0 = {}, 0
    for key, w in zip(dense_of, walled_pts):
        clear_of[key] = all_clear[k0:k0 + len(w)]
        k0 += len(w)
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
        # clearance from the implant surface and voids, exact, on a dense resampling of the axis (a guide: up to
        # its lead; the lead pierces the wall at the exit by design, the tissue part has its own rules)
        dense, s, walled, inside, gv, wpts = dense_of[id(c)]
        kind = getattr(c, "kind", ChannelKind.IMPLANT)
        viol += [f"channel {cid} ({kind}): {v}" for v in gv]
        clear = clear_of[id(c)] if len(wpts) else np.full(1, np.inf)
        height = walls.height_mm(dense[inside])
        cmin = float(clear.min())
        if cmin < ch.clearance_mm - TOL.verify_distance_mm:
            k = int(np.argmin(clear))
            viol.append(f"channel {cid}: clearance {cmin:.3f} mm below {ch.clearance_mm} mm "
                        f"(diameter/2 + wall) at {np.round(wpts[k], 2).tolist()}")
        if height.min() < -TOL.entry_plane_mm:
            viol.append(f"channel {cid}: axis leaves the implant through the base ({height.min():.3f} mm)")
        # self-clearance: parts of the same channel farther apart along it than pi/2 * sep keep sep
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
    viol += guide_separation_violations(case, channels)
    # separation between channels
    for i in range(len(axes)):
        for j in range(i + 1, len(axes)):
            (ci, ai), (cj, aj) = axes[i], axes[j]
            d = polyline_polyline_distance(ai, aj)
            if d < ch.separation_mm - TOL.verify_distance_mm:
                viol.append(f"channels {ci} and {cj}: axes {d:.3f} mm apart, below {ch.separation_mm} mm "
                            f"(diameter + wall)")
    return viol, checks


def _guide_rules(case, c, dense: np.ndarray, s: np.ndarray):
    """The rules of a guide (tandem, needle) beyond the implant's: the exit lies on the axis and on the implant
    surface, pointing out of it; from the start of the lead on, the axis is straight; beyond the exit it lies in
    tissue, its length is the case's, its tip outside every OAR. Returns ``(violations, walled, inside, wall_end)``:
    the masks of the dense axis points the wall-clearance rule and the base-plane rule apply to, and the lead's
    start itself ((1, 3); the rule holds up to it exactly, not only up to the last resampled point before it)."""
    import igl

    out: list[str] = []
    exit_mm = None if getattr(c, "exit_mm", None) is None else np.asarray(c.exit_mm, dtype=float).reshape(3)
    if exit_mm is None:
        return ["a guide without exit_mm"], np.ones(len(dense), bool), np.ones(len(dense), bool), np.zeros((0, 3))
    lead = float(getattr(c, "lead_mm", 0.0))
    if points_to_polyline_distance(exit_mm[None], dense)[0] > TOL.dwell_on_axis_mm:
        out.append(f"exit_mm {np.round(exit_mm, 3).tolist()} is not on the axis")
    k = int(np.argmin(np.linalg.norm(dense - exit_mm, axis=1)))
    s_exit = s[k] + float((exit_mm - dense[k]) @ _unit(dense[min(k + 1, len(dense) - 1)] - dense[max(k - 1, 0)]))
    walled = s <= s_exit - lead + 1e-9
    inside = s <= s_exit + 1e-9
    s_end = min(max(s_exit - lead, 0.0), float(s[-1]))
    wall_end = np.array([[np.interp(s_end, s, dense[:, j]) for j in range(3)]])
    V = np.asarray(case.implant.vertices_mm, dtype=np.float64)
    F = np.asarray(case.implant.faces, dtype=np.int64)
    d_exit, fi, _, _ = igl.signed_distance(exit_mm[None], V, F)
    if abs(float(d_exit[0])) > TOL.entry_center_surface_mm:
        out.append(f"the exit lies {abs(float(d_exit[0])):.3g} mm off the implant surface")
    tip = dense[-1]
    direction = (tip - exit_mm) / max(np.linalg.norm(tip - exit_mm), 1e-12)
    normal = np.cross(V[F[fi[0], 1]] - V[F[fi[0], 0]], V[F[fi[0], 2]] - V[F[fi[0], 0]])
    normal /= np.linalg.norm(normal)
    if direction @ normal <= 0:
        out.append("the tissue part does not point out of the implant at the exit")
    run = dense[s >= s_exit - lead - 1e-9]
    off = points_to_polyline_distance(run, np.array([run[0], run[-1]])) if len(run) > 2 else np.zeros(1)
    if off.max() > TOL.dwell_on_axis_mm:
        out.append(f"the lead and tissue part are not straight (a point {off.max():.3g} mm off the line)")
    tissue = dense[s > s_exit + 0.05]
    if len(tissue):
        w = np.asarray(igl.fast_winding_number(V, F, np.ascontiguousarray(tissue)))
        if np.any(w > 0.5):
            out.append("the tissue part re-enters the implant")
    length = float(s[-1] - s_exit)
    expected = _guide_length_mm(case, c.kind)
    if expected is not None and abs(length - expected) > TOL.verify_distance_mm:
        out.append(f"tissue length {length:.3f} mm, the case says {expected:g} mm")
    from .guides import GuidePose
    from .needles import exit_angle_deg, tissue_violations

    pose = GuidePose(c.kind, exit_mm, direction, float(length))
    out += tissue_violations(case, pose, spec=case.spec.interstitial) if c.kind == ChannelKind.NEEDLE or case.oars else []
    if c.kind == ChannelKind.NEEDLE:
        spec = case.spec.interstitial
        ang = exit_angle_deg(case.implant.to_trimesh(), pose)
        if spec is None:
            out.append("a needle in a case without an interstitial block")
        elif ang > spec.max_exit_angle_deg + TOL.verify_entry_angle_deg:
            out.append(f"exit angle {ang:.2f} deg exceeds interstitial.max_exit_angle_deg {spec.max_exit_angle_deg:g}")
    return out, walled, inside, wall_end


def _guide_length_mm(case, kind: str) -> float | None:
    if kind == ChannelKind.TANDEM:
        return None if case.spec.tandem is None else float(case.spec.tandem.length_mm)
    return None


def guide_separation_violations(case, channels) -> list[str]:
    """Needles keep ``interstitial.separation_mm`` in tissue from each other and from the tandem."""
    from .guides import pose_of
    from .needles import tissue_distance_mm

    guides = []
    for c in channels:
        if getattr(c, "kind", ChannelKind.IMPLANT) == ChannelKind.IMPLANT or getattr(c, "exit_mm", None) is None:
            continue
        guides.append((int(c.id), c.kind, pose_of(c)))
    out = []
    spec = case.spec.interstitial
    for i in range(len(guides)):
        for j in range(i + 1, len(guides)):
            (ci, ki, pi), (cj, kj, pj) = guides[i], guides[j]
            if ChannelKind.NEEDLE not in (ki, kj) or spec is None:
                continue
            d = tissue_distance_mm(pi, pj)
            if d < spec.separation_mm - TOL.verify_distance_mm:
                out.append(f"channels {ci} and {cj} ({ki}, {kj}): {d:.3f} mm apart in tissue, below "
                           f"interstitial.separation_mm {spec.separation_mm:g}")
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v
