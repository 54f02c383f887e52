"""ArcRRT: the seed's backward RRT of circular arcs (Garg et al. 2013, Algorithm 1 and Section IV).

The tree is rooted at the dwell segment's end pose (its proximal end, tangent pointing *away* from the
segment) and grows towards the entry zone E. Each iteration samples a point in the free space (with
probability ``entry_sample_probability`` a point of E instead: bias 1), picks the nearest node by the
reachability distance (seed eq. 6; unreachable = infinite), and adds the arc of seed eqs. 3-5 limited to
``step_mm``. After each new node it tries ``entry_connect_attempts`` arcs from that node straight into E
(bias 2): the first to the point of E straight ahead along the node's tangent (when that lies in E), the others
to uniformly random points of E. A connection succeeds when the arc is collision free, bends no tighter than
r_min and arrives with the travel direction within ``max_entry_angle_deg`` of the inward normal. The channel is
then read back from the tree and checked for self-clearance.

Statuses: EXACT_SOLUTION, INVALID_START (the dwell segment itself is not a valid channel piece),
TIME_LIMIT, ITERATION_LIMIT, each with a reason.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..constants import (RRT_CHECK_SPACING_MM, RRT_ENTRY_CONNECT_ATTEMPTS, RRT_ENTRY_SAMPLE_PROBABILITY,
                         RRT_MAX_ITERATIONS, RRT_STEP_MM, RRT_TIME_LIMIT_S, TOL)
from ..geometry._arcs_kernel import nearest_reachable, steer_one
from ..geometry import any_perpendicular, arc_states, frozen, normalize, perpendicular, sample_arc
from ..records import ArcPiece, Channel, DwellSegment, EntryZone, PlanResult
from ..status import Status
from .validity import ValidityChecker


@dataclass(frozen=True, slots=True)
class ArcSpace:
    """Curvature-constrained space of channel axes: the curvature limit belongs to the space (OMPL style)."""

    min_bend_radius_mm: float

    def nearest(self, P_mm, T, n: int, q_mm) -> tuple[int, float]:
        """The first of the states ``P_mm[:n], T[:n]`` nearest to ``q_mm`` by the reachability distance (seed eq.
        6, :func:`geometry.reachability_distance`, compiled) and that distance (``(0, inf)`` when none reaches it)."""
        i, d = nearest_reachable(P_mm, T, n, np.asarray(q_mm, dtype=np.float64),
                                 1.0 / self.min_bend_radius_mm * (1 + 1e-12))
        return int(i), float(d)

    def steer(self, p_mm, t, q_mm, max_length_mm: float = np.inf):
        """Arc from one state towards ``q``: (kappa, normal, length) or None when q is unreachable (compiled
        :func:`geometry.steer` for one state)."""
        kappa, theta, length, n0, n1, n2, straight = steer_one(_f64(p_mm), _f64(t), _f64(q_mm))
        if not (theta >= 0 and kappa <= (1 + 1e-12) / self.min_bend_radius_mm and np.isfinite(length)):
            return None
        normal = any_perpendicular(np.asarray(t, dtype=float)[None])[0] if straight else np.array([n0, n1, n2])
        return float(kappa), normal, float(min(length, max_length_mm))


def _f64(v) -> np.ndarray:
    return np.ascontiguousarray(v, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class RRTOptions:
    """Tunables of one arc-RRT run; the defaults are the case's ``planner`` defaults (constants.RRT_*)."""

    step_mm: float = RRT_STEP_MM
    max_iterations: int = RRT_MAX_ITERATIONS
    time_limit_s: float = RRT_TIME_LIMIT_S
    entry_sample_probability: float = RRT_ENTRY_SAMPLE_PROBABILITY
    entry_connect_attempts: int = RRT_ENTRY_CONNECT_ATTEMPTS
    check_spacing_mm: float = RRT_CHECK_SPACING_MM
    output_spacing_mm: float = TOL.axis_spacing_mm  # internal: the axis spacing plan.json promises

    @classmethod
    def from_planner_spec(cls, spec) -> "RRTOptions":
        return cls(step_mm=spec.step_mm, max_iterations=spec.max_iterations, time_limit_s=spec.time_limit_s,
                   entry_sample_probability=spec.entry_sample_probability,
                   entry_connect_attempts=spec.entry_connect_attempts, check_spacing_mm=spec.check_spacing_mm)


class _Tree:
    def __init__(self, capacity: int):
        self.P = np.empty((capacity, 3))
        self.T = np.empty((capacity, 3))
        self.parent = np.full(capacity, -1, dtype=np.int64)
        self.kappa = np.zeros(capacity)
        self.normal = np.zeros((capacity, 3))  # bending direction at the *parent* for the arc parent -> node
        self.length = np.zeros(capacity)
        self.n = 0

    def add(self, p, t, parent=-1, kappa=0.0, normal=None, length=0.0) -> int:
        i = self.n
        self.P[i], self.T[i], self.parent[i] = p, t, parent
        self.kappa[i], self.length[i] = kappa, length
        self.normal[i] = normal if normal is not None else 0.0
        self.n += 1
        return i


class ArcRRT:
    """Plans one channel from E to a dwell segment (backwards, from the segment)."""

    def __init__(self, space: ArcSpace, validity: ValidityChecker, entry: EntryZone, *, max_entry_angle_deg: float,
                 separation_mm: float, options: RRTOptions):
        self.space = space
        self.validity = validity
        self.entry = entry
        self.cos_alpha = float(np.cos(np.radians(max_entry_angle_deg)))
        self.separation_mm = separation_mm
        self.options = options
        self._kappa_max = 1.0 / space.min_bend_radius_mm
        lo, hi = validity.field.bounds_mm
        self._lo, self._hi = lo, hi
        e1 = np.cross(entry.normal, [1.0, 0, 0])
        if np.linalg.norm(e1) < 0.1:
            e1 = np.cross(entry.normal, [0, 1.0, 0])
        self._e1 = normalize(e1)
        self._e2 = np.cross(entry.normal, self._e1)

    # -- sampling ------------------------------------------------------------------------------------------
    def _sample_entry(self, rng: np.random.Generator) -> np.ndarray:
        r = self.entry.radius_mm * np.sqrt(rng.random())
        a = 2 * np.pi * rng.random()
        return self.entry.center_mm + r * (np.cos(a) * self._e1 + np.sin(a) * self._e2)

    def _sample_free(self, rng: np.random.Generator) -> np.ndarray | None:
        for _ in range(8):
            pts = self._lo + rng.random((64, 3)) * (self._hi - self._lo)
            k = self.validity.first_free(pts)
            if k >= 0:
                return pts[k]
        return None

    # -- planning --------------------------------------------------------------------------------------------
    def plan(self, segment: DwellSegment, rng: np.random.Generator, *, channel_id: int = 0) -> PlanResult:
        o = self.options
        t0 = time.perf_counter()
        seg_pts = segment.start_mm + np.linspace(0, 1, max(2, int(np.ceil(segment.length_mm / o.check_spacing_mm)) + 1))[:, None] * (segment.tip_mm - segment.start_mm)
        if not self.validity.points_ok(seg_pts):
            return PlanResult(Status.INVALID_START, None, "dwell segment lacks clearance or meets another channel",
                              0, time.perf_counter() - t0, 0)
        tree = _Tree(o.max_iterations + 2)
        root_t = -np.asarray(segment.direction, dtype=float)
        tree.add(np.asarray(segment.start_mm, dtype=float), root_t)
        # the root itself may already see E
        found = self._connect(tree, 0, rng, segment)
        it = 0
        while found is None:
            if it >= o.max_iterations:
                return self._fail(Status.ITERATION_LIMIT, f"no path to E within {o.max_iterations} iterations",
                                  it, t0, tree)
            if time.perf_counter() - t0 > o.time_limit_s:
                return self._fail(Status.TIME_LIMIT, f"no path to E within {o.time_limit_s:g} s", it, t0, tree)
            it += 1
            q = self._sample_entry(rng) if rng.random() < o.entry_sample_probability else self._sample_free(rng)
            if q is None:
                continue
            i, d_i = self.space.nearest(tree.P, tree.T, tree.n, q)
            if not np.isfinite(d_i) or d_i < 1e-6:
                continue
            arc = self.space.steer(tree.P[i], tree.T[i], q, o.step_mm)
            if arc is None:
                continue
            kappa, normal, length = arc
            pts, tans = sample_arc(tree.P[i], tree.T[i], normal, kappa, length, o.check_spacing_mm)
            ok = self.validity.points_mask(pts[1:])
            if not ok.all() and kappa < self._kappa_max * 0.999:
                # addition to the seed: turn as hard as allowed towards the sample instead (kept only when it
                # gets further; the node then records that arc's curvature, else the steered one's: the channel
                # is rebuilt from the recorded arcs, so they must be the arcs that were checked)
                pts2, tans2 = sample_arc(tree.P[i], tree.T[i], normal, self._kappa_max, o.step_mm,
                                         o.check_spacing_mm)
                ok2 = self.validity.points_mask(pts2[1:])
                if np.argmin(np.append(ok2, False)) > np.argmin(np.append(ok, False)):
                    pts, tans, ok, length, kappa = pts2, tans2, ok2, o.step_mm, self._kappa_max
            if not ok.all():
                # extend until collision: keep the valid prefix when it is long enough to be worth a node
                k = int(np.argmin(ok))  # first invalid sample (index into pts[1:])
                if k < 4:
                    continue
                length = length * k / (len(pts) - 1)
                pts, tans = pts[:k + 1], tans[:k + 1]
            j = tree.add(pts[-1], normalize(tans[-1]), i, kappa, normal, length)
            found = self._connect(tree, j, rng, segment)
        channel = self._build_channel(tree, found, segment, channel_id)
        return PlanResult(Status.EXACT_SOLUTION, channel, "", it, time.perf_counter() - t0, tree.n,
                          frozen(tree.P[:tree.n]))

    def _fail(self, status, reason, it, t0, tree) -> PlanResult:
        return PlanResult(status, None, reason, it, time.perf_counter() - t0, tree.n, frozen(tree.P[:tree.n]))

    def _connect(self, tree: _Tree, j: int, rng, segment):
        """Try arcs from node j into E; returns (j, kappa, normal, length) or None."""
        p, t = tree.P[j], tree.T[j]
        targets = []
        # straight ahead: where the tangent line meets the base plane
        denom = float(t @ self.entry.normal)
        if denom > 1e-9:
            s = float((self.entry.center_mm - p) @ self.entry.normal) / denom
            q = p + s * t
            if s > 0 and np.linalg.norm(q - self.entry.center_mm) <= self.entry.radius_mm:
                targets.append(q)
        while len(targets) < self.options.entry_connect_attempts:
            targets.append(self._sample_entry(rng))
        for q in targets:
            arc = self.space.steer(p, t, q)
            if arc is None:
                continue
            kappa, normal, length = arc
            pts, tans = sample_arc(p, t, normal, kappa, length, self.options.check_spacing_mm)
            t_end = normalize(tans[-1])
            if t_end @ self.entry.normal < self.cos_alpha:  # travel direction -t_end vs inward normal -n
                continue
            if not self.validity.points_ok(pts[1:]):
                continue
            pieces = self._pieces(tree, j, (kappa, normal, length, p, t))
            axis = _sample_pieces(pieces, self.options.output_spacing_mm)
            # the entry angle as verification measures it: on the first chord of the output axis
            chord = normalize(axis[1] - axis[0])
            if chord @ self.entry.inward < self.cos_alpha:
                continue
            # the whole channel, its dwell segment included (a segment near E may reach back toward the start)
            if not _self_clear(np.vstack([axis, segment.tip_mm]), self.separation_mm):
                continue
            return pieces
        return None

    def _pieces(self, tree: _Tree, j: int, last) -> list[ArcPiece]:
        """Arcs in travel order (E -> segment start), each reversed from its tree direction."""
        kappa, normal, length, p, t = last
        rev = [_reverse(p, t, normal, kappa, length)]
        k = j
        while tree.parent[k] >= 0:
            par = tree.parent[k]
            rev.append(_reverse(tree.P[par], tree.T[par], tree.normal[k], tree.kappa[k], tree.length[k]))
            k = par
        return rev

    def _build_channel(self, tree, pieces: list[ArcPiece], segment: DwellSegment, channel_id: int) -> Channel:
        straight = ArcPiece(frozen(segment.start_mm), frozen(segment.direction), frozen(perpendicular(segment.direction)),
                            0.0, segment.length_mm)
        return make_channel(channel_id, segment, [*pieces, straight], self.options.output_spacing_mm, origin="rrt")


def make_channel(channel_id: int, segment: DwellSegment, pieces: list[ArcPiece], spacing_mm: float,
                 *, origin: str) -> Channel:
    axis = _sample_pieces(pieces, spacing_mm)
    axis[-1] = segment.tip_mm  # exact closed tip
    pos = np.asarray(segment.dwell_positions_mm)
    dirs = np.repeat(np.asarray(segment.direction)[None], len(pos), axis=0)
    return Channel(channel_id, segment.id, frozen(axis), frozen(pos), frozen(dirs), tuple(pieces), origin)


def _reverse(p_parent, t_parent, normal, kappa, length) -> ArcPiece:
    """The arc parent -> child, travelled child -> parent."""
    pts, tans = arc_states(p_parent, t_parent, normal, kappa, np.array([length]))
    ks = kappa * length
    n_end = -np.sin(ks) * t_parent + np.cos(ks) * normal
    return ArcPiece(frozen(pts[0]), frozen(normalize(-tans[0])), frozen(normalize(n_end)), float(kappa), float(length))


def _sample_pieces(pieces: list[ArcPiece], spacing_mm: float) -> np.ndarray:
    chunks = []
    for k, pc in enumerate(pieces):
        if pc.length_mm <= 1e-9:
            continue
        pts, _ = sample_arc(pc.start_mm, pc.tangent, pc.normal, pc.curvature_per_mm, pc.length_mm, spacing_mm)
        chunks.append(pts if not chunks else pts[1:])
    return np.vstack(chunks)


def _self_clear(axis_mm: np.ndarray, separation_mm: float) -> bool:
    """Points farther apart along the axis than pi/2 * separation must be at least ``separation`` apart."""
    from scipy.spatial import cKDTree

    from ..geometry import densify_polyline

    axis_mm = densify_polyline(axis_mm, 0.1)  # the resolution verification uses
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(axis_mm, axis=0), axis=1))])
    pairs = cKDTree(axis_mm).query_pairs(separation_mm, output_type="ndarray")
    if len(pairs) == 0:
        return True
    return bool(np.all(np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) <= np.pi / 2 * separation_mm))
