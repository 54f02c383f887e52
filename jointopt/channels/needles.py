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

from ..constants import (NEEDLE_CHECK_SPACING_MM, NEEDLE_CONE_RINGS, NEEDLE_EXIT_SPACING_MM, NEEDLE_MAX_CANDIDATES,
                         NEEDLE_RAY_STEP_MM, NEEDLE_TARGET_GRID_MM, TIP_TO_FIRST_DWELL_MM)
from ..geometry import frozen, segment_segment_distance
from ..geometry.polylines import points_to_polyline_distance
from ..geometry.meshes import grid_points_in_mesh
from .guides import KIND_NEEDLE, GuidePose


class OarTrees:
    """Each OAR's libigl queries, built once per case and asked for every candidate needle: an AABB tree (exact
    distances to the surface: what ``igl.signed_distance`` with the unsigned sign type computes, without
    rebuilding its tree per call) and the fast winding-number hierarchy (``igl.fast_winding_number``'s, order 2,
    accuracy 2). The same numbers as the one-off calls, bit for bit (tests/test_needles.py)."""

    def __init__(self, case):
        self.names: list[str] = []
        self._arrays, self._aabb, self._fwn, self._vertex_trees = [], [], [], []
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
            self._vertex_trees.append(None)

    def clear_of(self, k: int, points: np.ndarray, need_mm: float) -> np.ndarray:
        """Whether each point is at least ``need_mm`` from OAR ``k``'s surface, exactly: the distance to the
        nearest vertex (a k-d tree) less the longest edge is a lower bound on the distance to the surface (every
        point of a triangle lies within its longest edge of each of its vertices), and only the points that bound
        does not clear get the exact AABB distance."""
        if self._vertex_trees[k] is None:
            from scipy.spatial import cKDTree

            V, F = self._arrays[k]
            e = V[F] - V[np.roll(F, 1, axis=1)]
            self._vertex_trees[k] = (cKDTree(V), float(np.sqrt((e * e).sum(axis=2)).max()))
        tree, edge = self._vertex_trees[k]
        points = np.asarray(points, dtype=np.float64)
        dv, _ = tree.query(points, distance_upper_bound=need_mm + edge + 1e-6)
        out = dv - edge >= need_mm
        amb = np.flatnonzero(~out)
        if len(amb):
            out[amb] = self.distance_mm(k, points[amb]) >= need_mm
        return out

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
            dist = tissue_distance_mm(pose, other)
            if dist < spec.separation_mm - 1e-9:
                out.append(f"{dist:.2f} mm from the {other.kind} at {np.round(other.exit_mm, 1).tolist()} in tissue, "
                           f"below interstitial.separation_mm {spec.separation_mm:g}")
    return out


def tissue_distance_mm(a: GuidePose, b: GuidePose) -> float:
    """Least distance between two guides' tissue parts (mm)."""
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


def exit_grid(implant: trimesh.Trimesh, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Exit points on the implant surface about ``spacing_mm`` apart, with the outward normals of their faces:
    the centres of the faces of the mesh subdivided to edges <= ``spacing_mm``, one per cell of a grid of that
    spacing (the first face in index order). Deterministic."""
    V, F, idx = trimesh.remesh.subdivide_to_size(implant.vertices, implant.faces, spacing_mm, max_iter=20,
                                                  return_index=True)
    centres = V[F].mean(axis=1)
    normals = np.asarray(implant.face_normals)[idx]
    _, first = np.unique(np.floor(centres / spacing_mm).astype(np.int64), axis=0, return_index=True)
    first = np.sort(first)
    return centres[first], normals[first]


def cone_directions(normal: np.ndarray, max_angle_deg: float, rings: tuple[tuple[float, int], ...]) -> np.ndarray:
    """Unit directions within ``max_angle_deg`` of ``normal``: the normal, then per ring ``(fraction, count)``
    ``count`` directions at ``fraction x max_angle_deg`` from it, evenly around it (the first azimuth along a
    fixed perpendicular). (k, 3)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    out = [n]
    for frac, count in rings:
        th = np.radians(frac * max_angle_deg)
        phi = 2 * np.pi * np.arange(count) / count
        out.append(np.cos(th) * n + np.sin(th) * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))
    return np.vstack([np.atleast_2d(o) for o in out])


def needle_candidates(case, *, tandem: GuidePose | None = None, trees: OarTrees | None = None,
                      max_candidates: int = NEEDLE_MAX_CANDIDATES) -> list[GuidePose]:
    """Candidate needles at clinical scale (issue 28): exit points on a grid of the implant's outer surface
    (:func:`exit_grid`, ``NEEDLE_EXIT_SPACING_MM``; not the entry base) within ``max_depth_mm`` of a target;
    from each, the directions of a cone within ``max_exit_angle_deg`` of the outward normal
    (:func:`cone_directions`), the implant axis (the inward entry normal, a template's direction) and the
    directions to the nearest target point and the target's centroid, where they lie in the cone.

    Each ray is followed every ``NEEDLE_RAY_STEP_MM``; its needle is the longest prefix that keeps every tissue
    rule (OAR margin, no re-entry into the implant, at most ``max_depth_mm``, separation from the tandem), cut
    ``TIP_TO_FIRST_DWELL_MM`` beyond the last target point on it: the deepest depth in that prefix, which holds
    every shallower needle's dwell positions within a step (the optimizer leaves the deeper ones at zero). A
    ray that meets no target within the prefix is no candidate. The OAR margin and the separation are checked on the samples with
    half a step more and the check spacing (distance is 1-Lipschitz along a line, so every point between two
    samples keeps it): stricter than :func:`tissue_violations`, which every candidate passes (tested).

    Where more than ``max_candidates`` remain, farthest-point sampling on (exit, tip) keeps that many, spread
    over the candidates. Deterministic. ``trees``: the case's :class:`OarTrees` (built here otherwise)."""
    spec = case.spec.interstitial
    implant = case.implant.to_trimesh()
    trees = trees if trees is not None else OarTrees(case)
    entry_n = np.asarray(case.entry.normal, float)
    cos_exit = np.cos(np.radians(spec.max_exit_angle_deg))
    exits, normals = exit_grid(implant, NEEDLE_EXIT_SPACING_MM)
    base = normals @ entry_n >= 0.5
    tgt = [t.mesh.to_trimesh() for t in case.targets]
    tpts = np.vstack([grid_points_in_mesh(tm, NEEDLE_TARGET_GRID_MM) for tm in tgt])
    from scipy.spatial import cKDTree
    tree = cKDTree(tpts)
    dnear, inear = tree.query(exits)
    keep = ~base & (dnear <= spec.max_depth_mm)
    exits, normals, inear = exits[keep], normals[keep], inear[keep]
    if len(exits) == 0:
        return []
    # rays: (exit index, direction)
    ray_e, ray_d = [], []
    cen = np.vstack([tm.centroid for tm in tgt])
    for k, (p, n) in enumerate(zip(exits, normals)):
        extra = [-entry_n, tpts[inear[k]] - p, *(cen - p)]
        extra = [d / np.linalg.norm(d) for d in extra if np.linalg.norm(d) > 1e-9]
        dirs = np.vstack([cone_directions(n, spec.max_exit_angle_deg, NEEDLE_CONE_RINGS), np.vstack(extra)])
        dirs = dirs[dirs @ n >= cos_exit - 1e-12]
        ray_e.append(np.full(len(dirs), k))
        ray_d.append(dirs)
    ray_e, ray_d = np.concatenate(ray_e), np.vstack(ray_d)
    step = NEEDLE_RAY_STEP_MM
    s = np.arange(step, spec.max_depth_mm + 1e-9, step)  # samples beyond the exit
    pts = exits[ray_e][:, None, :] + s[None, :, None] * ray_d[:, None, :]  # (r, k, 3)
    flat = np.ascontiguousarray(pts.reshape(-1, 3))
    ok = np.ones(len(flat), bool)
    need = spec.oar_margin_mm + step / 2 + NEEDLE_CHECK_SPACING_MM
    for k in range(len(trees.names)):
        ok &= trees.clear_of(k, flat, need)
        if spec.oar_margin_mm <= 0:
            ok &= trees.winding_number(k, flat) <= 0.5
    inside = igl.FastWindingNumberBVH()
    inside.init(np.asarray(implant.vertices, np.float64), np.asarray(implant.faces, np.int64), 2)
    ok &= np.asarray(inside.winding_number(flat, 2.0)) <= 0.5
    if tandem is not None:  # the separation from the tandem's tissue part, with the same half step
        t1 = tandem.exit_mm + tandem.length_mm * tandem.direction
        ok &= points_to_polyline_distance(flat, np.vstack([tandem.exit_mm, t1])) >= spec.separation_mm + step / 2
    in_target = np.zeros(len(flat), bool)
    for tm in tgt:
        w = igl.FastWindingNumberBVH()
        w.init(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64), 2)
        in_target |= np.asarray(w.winding_number(flat, 2.0)) > 0.5
    ok, in_target = ok.reshape(len(ray_d), -1), in_target.reshape(len(ray_d), -1)
    prefix = np.where(ok.all(axis=1), len(s), np.argmin(ok, axis=1))  # samples kept before the first failure
    hit = in_target & (np.arange(len(s))[None, :] < prefix[:, None])
    last = np.where(hit.any(axis=1), len(s) - 1 - np.argmax(hit[:, ::-1], axis=1), -1)
    valid = last >= 0
    limit = np.where(prefix > 0, s[np.maximum(prefix - 1, 0)], 0.0)
    length = np.minimum(np.minimum(s[np.maximum(last, 0)] + TIP_TO_FIRST_DWELL_MM, limit), spec.max_depth_mm)
    valid &= length > TIP_TO_FIRST_DWELL_MM
    idx = np.flatnonzero(valid)
    if len(idx) > max_candidates:
        feat = np.hstack([exits[ray_e[idx]], exits[ray_e[idx]] + length[idx, None] * ray_d[idx]])
        idx = np.sort(idx[_farthest_points(feat, max_candidates)])
    return [GuidePose(KIND_NEEDLE, frozen(exits[ray_e[i]]), frozen(ray_d[i]), float(length[i])) for i in idx]


def reenters(inside: "igl.FastWindingNumberBVH", pose: GuidePose) -> bool:
    """Whether the tissue part passes back through the implant (``inside``: the implant's winding-number
    hierarchy, built once per case)."""
    pts = tissue_points(pose)[1:]
    pts = pts[(pts - pose.exit_mm) @ pose.direction > 0.5]
    if len(pts) == 0:
        return False
    w = inside.winding_number(np.ascontiguousarray(pts, dtype=np.float64), 2.0)
    return bool(np.any(np.asarray(w) > 0.5))
