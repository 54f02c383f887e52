"""Interstitial needles: guides (see :mod:`jointopt.channels.guides`) whose straight tissue part runs from an exit
hole in the implant surface into a target. This module makes the candidates and checks the rules in tissue;
which needles a plan uses is the joint selection's choice (:mod:`jointopt.select`).

Rules in tissue (case ``interstitial`` block): straight; length <= ``max_depth_mm``; every point at least
``oar_margin_mm`` from every OAR surface; the tip outside every OAR; at least ``separation_mm`` from every other
needle's and the tandem's tissue part; the angle between the needle and the implant's outward surface normal at
its exit at most ``max_exit_angle_deg``. Distances to OAR surfaces are exact (libigl) at points every
``NEEDLE_CHECK_SPACING_MM`` along the needle; a straight line's distance is 1-Lipschitz, so the margin is
required plus half that spacing.
"""
from __future__ import annotations

import igl
import numpy as np
import trimesh

from ..constants import (NEEDLE_CHECK_SPACING_MM, NEEDLE_DIRECTIONS_PER_EXIT, NEEDLE_EXITS_PER_TARGET,
                         NEEDLE_TARGET_GRID_MM, TIP_TO_FIRST_DWELL_MM)
from ..geometry import frozen, segment_segment_distance
from ..geometry.meshes import grid_points_in_mesh
from .guides import KIND_NEEDLE, GuidePose


class OarTrees:
    """Each OAR's libigl queries, built once per case and asked for every candidate needle: an AABB tree (exact
    distances to the surface: what ``igl.signed_distance`` with the unsigned sign type computes, without
    rebuilding its tree per call) and the fast winding-number hierarchy (``igl.fast_winding_number``'s, order 2,
    accuracy 2). The same numbers as the one-off calls, bit for bit (tests/test_needles.py)."""

    def __init__(self, case):
        self.names: list[str] = []
        self._arrays, self._aabb, self._fwn = [], [], []
        for o in case.oars:
            V = np.asarray(o.mesh.vertices_mm, dtype=np.float64)
            F = np.asarray(o.mesh.faces, dtype=np.int64)
            aabb, fwn = igl.AABB(), igl.FastWindingNumberBVH()
            aabb.init(V, F)
            fwn.init(V, F, 2)
            self.names.append(o.name)
            self._arrays.append((V, F))
            self._aabb.append(aabb)
            self._fwn.append(fwn)

    def winding_number(self, k: int, points: np.ndarray) -> np.ndarray:
        return np.asarray(self._fwn[k].winding_number(np.asarray(points, dtype=np.float64), 2.0))

    def distance_mm(self, k: int, points: np.ndarray) -> np.ndarray:
        V, F = self._arrays[k]
        sq, _, _ = self._aabb[k].squared_distance(V, F, np.asarray(points, dtype=np.float64))
        return np.sqrt(np.asarray(sq))


def tissue_points(pose: GuidePose, spacing_mm: float = NEEDLE_CHECK_SPACING_MM) -> np.ndarray:
    """Points (k, 3) every ``spacing_mm`` along the tissue part, from the exit to the tip (both included)."""
    n = max(2, int(np.ceil(pose.length_mm / spacing_mm)) + 1)
    return pose.exit_mm + np.linspace(0.0, pose.length_mm, n)[:, None] * pose.direction


def tissue_violations(case, pose: GuidePose, *, spec=None, others: tuple[GuidePose, ...] = (),
                      trees: OarTrees | None = None) -> list[str]:
    """The tissue rules a needle (or, with its own limits, the tandem) breaks, one line each. ``trees``: the
    case's :class:`OarTrees` where many poses are checked (built here otherwise)."""
    spec = spec if spec is not None else case.spec.interstitial
    trees = trees if trees is not None else OarTrees(case)
    out: list[str] = []
    if pose.kind == KIND_NEEDLE and pose.length_mm > spec.max_depth_mm + 1e-9:
        out.append(f"length in tissue {pose.length_mm:.2f} mm exceeds interstitial.max_depth_mm {spec.max_depth_mm:g}")
    pts = tissue_points(pose)
    tip = pts[-1:]
    for k, name in enumerate(trees.names):
        if float(trees.winding_number(k, tip)[0]) > 0.5:
            out.append(f"the tip lies inside {name}")
        if pose.kind == KIND_NEEDLE:
            d = float(np.min(trees.distance_mm(k, pts)))
            need = spec.oar_margin_mm + NEEDLE_CHECK_SPACING_MM / 2
            if d < need - 1e-9:
                out.append(f"{d:.2f} mm from {name}, below interstitial.oar_margin_mm {spec.oar_margin_mm:g}")
    if pose.kind == KIND_NEEDLE:
        for other in others:
            dist = _tissue_distance(pose, other)
            if dist < spec.separation_mm - 1e-9:
                out.append(f"{dist:.2f} mm from the {other.kind} at {np.round(other.exit_mm, 1).tolist()} in tissue, "
                           f"below interstitial.separation_mm {spec.separation_mm:g}")
    return out


def _tissue_distance(a: GuidePose, b: GuidePose) -> float:
    a1 = a.exit_mm + a.length_mm * a.direction
    b1 = b.exit_mm + b.length_mm * b.direction
    return float(segment_segment_distance(a.exit_mm[None], a1[None], b.exit_mm[None], b1[None])[0])


def exit_angle_deg(implant: trimesh.Trimesh, pose: GuidePose) -> float:
    """Angle between the guide's direction and the implant's outward normal at the exit (deg)."""
    _, _, fi = trimesh.proximity.closest_point(implant, pose.exit_mm[None])
    n = implant.face_normals[int(fi[0])]
    return float(np.degrees(np.arccos(np.clip(n @ pose.direction, -1.0, 1.0))))


def _farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points spread over ``points`` (deterministic farthest-point sampling from the first)."""
    if len(points) <= k:
        return np.arange(len(points))
    chosen = [0]
    d = np.linalg.norm(points - points[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.array(chosen)


def needle_candidates(case, *, tandem: GuidePose | None = None, trees: OarTrees | None = None) -> list[GuidePose]:
    """Candidate needles for every target: exit points on the implant surface facing the target (spread by
    farthest-point sampling, the entry base excluded), directions through the target within the exit cone
    (towards its centroid and towards points spread over it), each as long as needed to cross the target plus
    the tip-to-first-dwell distance, at most ``max_depth_mm``; only those that keep every tissue rule (the
    separation from the tandem included). Deterministic. ``trees``: the case's :class:`OarTrees` (built here
    otherwise)."""

    spec = case.spec.interstitial
    implant = case.implant.to_trimesh()
    cos_exit = np.cos(np.radians(spec.max_exit_angle_deg))
    entry_n = np.asarray(case.entry.normal)
    centres, normals = implant.triangles_center, implant.face_normals
    trees = trees if trees is not None else OarTrees(case)
    implant_inside = igl.FastWindingNumberBVH()  # igl.fast_winding_number's hierarchy, built once
    implant_inside.init(np.asarray(implant.vertices, np.float64), np.asarray(implant.faces, np.int64), 2)
    out: list[GuidePose] = []
    for t in case.targets:
        tm = t.mesh.to_trimesh()
        q = grid_points_in_mesh(tm, NEEDLE_TARGET_GRID_MM)
        rel_c = tm.centroid - centres
        dist_c = np.linalg.norm(rel_c, axis=1)
        facing = (np.einsum("ij,ij->i", rel_c, normals) >= cos_exit * dist_c) & (normals @ entry_n < 0.5)
        near = facing & (dist_c <= spec.max_depth_mm + np.max(tm.extents))
        idx = np.nonzero(near)[0]
        if len(idx) == 0:
            continue
        picks = idx[_farthest_points(centres[idx], NEEDLE_EXITS_PER_TARGET)]
        aims = np.vstack([tm.centroid[None], q[_farthest_points(q, NEEDLE_DIRECTIONS_PER_EXIT - 1)]])
        for f in picks:
            p, n = centres[f], normals[f]
            for a in aims:
                d = a - p
                L0 = float(np.linalg.norm(d))
                if L0 < 1e-6:
                    continue
                d = d / L0
                if d @ n < cos_exit:
                    continue
                length = _length_through(tm, p, d, spec.max_depth_mm)
                if length is None:
                    continue
                pose = GuidePose(KIND_NEEDLE, frozen(p), frozen(d), length)
                if _reenters(implant_inside, pose) or tissue_violations(
                        case, pose, others=(tandem,) if tandem is not None else (), trees=trees):
                    continue
                out.append(pose)
    return out


def _length_through(target: trimesh.Trimesh, p: np.ndarray, d: np.ndarray, max_depth_mm: float) -> float | None:
    """The tissue length that crosses the target along the ray: its far side plus the tip-to-first-dwell
    distance, capped at ``max_depth_mm``; None when the ray misses the target within reach."""
    locs, _, _ = target.ray.intersects_location(p[None], d[None], multiple_hits=True)
    if len(locs) == 0:
        return None
    t = (locs - p) @ d
    t = t[t > 0]
    if len(t) == 0 or t.min() >= max_depth_mm:
        return None
    return float(min(max_depth_mm, t.max() + TIP_TO_FIRST_DWELL_MM))


def _reenters(inside: "igl.FastWindingNumberBVH", pose: GuidePose) -> bool:
    """Whether the tissue part passes back through the implant (``inside``: the implant's winding-number
    hierarchy, built once per case)."""
    pts = tissue_points(pose)[1:]
    pts = pts[(pts - pose.exit_mm) @ pose.direction > 0.5]
    if len(pts) == 0:
        return False
    w = inside.winding_number(np.ascontiguousarray(pts, dtype=np.float64), 2.0)
    return bool(np.any(np.asarray(w) > 0.5))
