"""Channel refinement with CasADi/IPOPT, seeded from the RRT tree.

Formulation (one channel; the joint program stacks several and couples them by separation constraints):

* **Pieces.** The channel's arcs (every piece but the straight dwell segment) are cut into ``n`` circular arc
  pieces: each RRT arc is split into ``ceil(length / piece_length_mm)`` equal sub-arcs, so the initial guess
  is the RRT path *exactly* (it satisfies every dynamics equality). Piece ``i`` has a variable length
  ``h_i`` in ``[min_piece_length_mm, max_piece_length_mm]``.
* **States.** Node ``i`` carries a position ``p_i`` and a unit tangent ``t_i`` (variables for ``i < n``); the
  end node ``p_n = segment.start_mm``, ``t_n = segment.direction`` is fixed (the dwell segment is not
  optimised). A piece bends with the curvature vector ``u_i = kappa w_i`` (``w_i`` scaled, ``|w_i| <= 1``,
  ``w_i . t_i = 0``, ``kappa = (1 - curvature_safety) / r_min``).
* **Exact arc update** with ``x = |u|^2 h^2`` (no square root, smooth at ``u = 0``)::

      p_{i+1} = p_i + t_i h S(x) + u_i h^2 C(x),   t_{i+1} = t_i Cc(x) + u_i h S(x)

  where ``S(x) = sin(sqrt x)/sqrt x``, ``C(x) = (1 - cos sqrt x)/x``, ``Cc(x) = cos sqrt x`` are evaluated by
  their Taylor series (9 terms, exact to round-off for ``x <= 3``; the bounds keep ``x <= 3 kappa^2
  h_max^2 = 0.75``). ``|t| = 1`` is preserved by the update when ``u . t = 0``, and ``t_n`` is a unit vector,
  so every tangent is unit at a solution.
* **Entry.** ``p_0`` on the base plane (equality) inside the entry disk (``|p_0 - c|^2 <= r^2``); the tangent
  at ``s = 0`` and at ``s = 0.25 mm`` inside the entry cone. ``verify`` measures the entry angle on the first
  axis chord (<= 0.5 mm), whose direction is the arc's tangent at the chord midpoint (``s <= 0.25 mm``); the
  cone is geodesically convex, so both end tangents inside it keep that chord inside it too.
* **Check points.** Each piece is checked at ``m = checks_per_piece`` points (its start node and
  ``m - 1`` interior points at ``j h / m``), plus the fixed end node: consecutive check points are
  ``s = h / m`` apart along the arc. The interior points are *lifted* (variables tied to the arc by
  equalities), so each clearance and separation constraint depends on a handful of variables.
* **Clearance** through an interpolant of the planner's clearance grid restricted to a box around the
  channel(s); node positions are bounded to that box minus one cell + 0.5 mm and the lifted points to the
  interpolant's valid part. Default ``interpolation="cubic"``: ``casadi.Function.bspline`` of degree 3 whose
  coefficients are the grid values (a C2 smoothing that reproduces linear fields; no fit, so it builds in
  milliseconds); its margin is its largest over-estimate of the exact wall distance at 4 000 sample points
  of the box (x 1.25, as the planner does for its grid), at least the grid's error, plus the case's extra
  margin. ``"linear"`` is CasADi's trilinear interpolant, identical to the planner's lookup (and its
  margin); on gyn1 its kinks made IPOPT cycle to the iteration limit. With ``R = clearance_mm + margin +
  extra_clearance_mm`` each check point must have ``clearance >= sqrt(R^2 + (s/2)^2) + kappa s^2 / 8``: the
  wall-free balls around two consecutive check points cover their chord with radius ``R`` (the RRT's
  argument) and the arc lies within the sagitta ``kappa s^2 / 8`` of the chord. At a node ``s^2`` is the sum
  of the squares of both adjacent sub-intervals. The fixed end node uses the planner's own grid value.
* **Height** above the base ``>= kappa s^2 / 8`` at every check point but the entry point (``== 0``).
* **Separation**, node-to-segment: a check point ``a`` (sub-interval ``s_a``, sagitta ``sag_a`` including the
  0.5 mm output chords') and a chord ``c`` -- of a fixed axis (chords through its vertices, deviating at most
  ``fixed_chord_sag_mm`` from it, the exact deviation ``sag_c`` added) or between consecutive check points of
  another channel in the same program -- must satisfy ``dist(a, c)^2 >= (D + mu + sag_a + sag_c)^2 +
  s_a^2 / 4`` (``D = separation_mm``; ``mu = separation_margin_mm`` except on the last piece, next to the
  fixed dwell segment, where an RRT path may be tight). The squared point-segment distance is C1. One
  channel's check points against the other's chords bound the distance between the curves, so each pair of
  channels is constrained one way. Pairs are found with KD-trees.
* **Trust-region rounds.** Nodes stay within ``trust_region_mm`` of the round's start (more for nodes far
  from every other channel); pairs are those within the largest requirement + ``pair_reach_mm`` at the
  round's start; a round whose solution touches a trust radius, or violates a pair left out (all pairs are
  re-checked at the solution), starts another from there, warm-started (``max_rounds``). The derivatives of
  the parts that stay fixed are built once per program, and a solver is rebuilt only when the pair set grows.
  The Lagrangian's Hessian is assembled by hand for the interpolant (one 3 x 3 block per check point from one
  mapped value/gradient/Hessian call; CasADi's AD through a mapped interpolant cost ~0.25 s per Hessian on
  gyn1) and by AD for the rest.
* **Objective** (per channel): ``sum h_i + w_bend sum |u_i|^2 h_i - w_clear sum_k ds_k smin(clearance_k - R,
  cap) + w_h sum (h_{i+1} - h_i)^2`` -- length (mm), bending energy (``w_bend`` in mm^2: a 90 degree turn at
  r_min costs ``w_bend * pi / (2 r_min)`` = 1.6 mm of length), a reward for clearance above the minimum,
  smoothly capped at ``cap`` (``ds_k`` = the *initial* sub-interval lengths, so the reward cannot pay for
  extra length; at most ``w_clear * cap`` = 0.05 mm per mm of channel), and a tiny regulariser that removes
  the degeneracy of splitting a straight stretch between pieces. With ``keep_length`` the length may not
  exceed the seed's.

A refined channel is rebuilt as exact :class:`ArcPiece` records (curvature ``|u_i|``, normal ``u_i / |u_i|``,
straight below 1e-9 / mm) plus the unchanged dwell segment, sampled by :func:`make_channel`, and checked with
:func:`jointopt.evaluate.verify_channels` and exact polyline distances to the other channels; when it fails,
is not shorter, or IPOPT fails, the RRT channel is returned with ``replaced_by_rrt=True`` and the reason.

Statuses (``Status`` values): ``optimal``, ``optimal_inaccurate`` (IPOPT's acceptable level), ``infeasible``
(IPOPT's infeasibility detection or a failed restoration), ``iteration_limit``, ``time_limit``,
``solver_error``. An iterate stopped by a limit is still used when it is feasible and passes verification.

Measured (gyn1, 9 RRT channels, 2 shared cores): sequential refinement 26 s in all (0.7-9 s and 36-344 IPOPT
iterations per channel), total length 609.3 -> 555.8 mm, none replaced. See ``RefineOptions.joint_max_pairs``
for the joint program.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .constants import TOL
from .geometry import arc_states, densify_polyline, frozen, perpendicular, polyline_polyline_distance
from .channels.rrt import make_channel
from .records import ArcPiece, Channel, DwellSegment
from .status import Status

_N_SERIES = 9
_S_COEF = [(-1) ** k / math.factorial(2 * k + 1) for k in range(_N_SERIES)]  # sin(sqrt x) / sqrt x
_C_COEF = [(-1) ** k / math.factorial(2 * k + 2) for k in range(_N_SERIES)]  # (1 - cos sqrt x) / x
_CC_COEF = [(-1) ** k / math.factorial(2 * k) for k in range(_N_SERIES)]  # cos sqrt x
_ENTRY_CHORD_MID_MM = 0.25  # half the largest axis spacing (TOL.axis_spacing_mm = 0.5 mm)
_STRAIGHT_KAPPA = 1e-9  # below this curvature (1/mm) a rebuilt piece is straight
_OUT_CHORD_MM = TOL.axis_spacing_mm  # longest chord of the output axis (make_channel); its sagitta is a margin

_IPOPT_STATUS = {
    "Solve_Succeeded": Status.OPTIMAL,
    "Solved_To_Acceptable_Level": Status.OPTIMAL_INACCURATE,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Restoration_Failed": Status.INFEASIBLE,
    "Maximum_Iterations_Exceeded": Status.ITERATION_LIMIT,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
}


@dataclass(frozen=True, slots=True)
class RefineOptions:
    """Tunables of the refinement (lengths in mm). Defaults measured on gyn1 (see the module docstring)."""

    #: target length of one arc piece in the initial guess (each RRT arc is split into equal sub-arcs)
    piece_length_mm: float = 3.0
    #: bounds on the piece lengths during optimisation (kappa_max * max must stay <= 1 rad)
    min_piece_length_mm: float = 0.5
    max_piece_length_mm: float = 5.0
    #: check points per piece (its start node + checks_per_piece - 1 interior points)
    checks_per_piece: int = 4
    #: weight of the bending energy sum |u|^2 h (mm^2)
    bend_weight_mm2: float = 10.0
    #: weight of the clearance reward per mm of channel (dimensionless) and its cap above the minimum (mm)
    clearance_weight: float = 0.05
    clearance_cap_mm: float = 1.0
    #: smoothing width of the capped reward (mm)
    clearance_smooth_mm: float = 0.1
    #: weight of the piece-length regulariser sum (h_{i+1} - h_i)^2 (1/mm)
    length_regularization_per_mm: float = 1e-2
    #: clearance demanded on top of the environment's clearance + margin (mm)
    extra_clearance_mm: float = 0.0
    #: separation demanded on top of the case's separation (mm; not on the last piece), a safety margin on
    #: top of the exact chord and sagitta terms
    separation_margin_mm: float = 0.02
    #: the curvature bound used is (1 - curvature_safety) / r_min, so round-off never breaks verification
    curvature_safety: float = 1e-3
    #: the entry cone used is max_entry_angle_deg - entry_angle_margin_deg
    entry_angle_margin_deg: float = 0.01
    #: a channel's length may not exceed its seed's (the RRT path, or the sequential result in the joint
    #: program); a refined channel that is not shorter is not used
    keep_length: bool = True
    #: fixed axes enter the separation constraints as chords through their vertices, at most this long and
    #: deviating at most this much from the axis (the deviation is added to the requirement)
    fixed_chord_mm: float = 3.0
    fixed_chord_sag_mm: float = 0.005
    #: node positions stay within this distance of each round's start (mm; nodes far from the other channels
    #: get more) ...
    trust_region_mm: float = 4.0
    #: ... separation pairs are the check points and chords within the largest requirement + this (mm) at
    #: the round's start (the solution is re-checked against all pairs) ...
    pair_reach_mm: float = 2.0
    #: ... for at most this many rounds (a round whose solution touches a trust radius, or violates a pair
    #: left out, starts another, warm-started)
    max_rounds: int = 8
    #: the joint program starts from the sequential result ("sequential", which is then also the fallback)
    #: or from the RRT paths ("rrt"; on gyn1 this took > 300 s)
    joint_seed: str = "sequential"
    #: the joint program is skipped (the sequential result kept) when it would start with more separation
    #: pairs: pairs couple the channels where they crowd (at the entry), and the KKT factorisation grows
    #: with that cluster (gyn1, 9 channels, ~8 900 pairs: ~0.35 s per IPOPT iteration; forced, the joint
    #: program hit a 600 s limit after 2 rounds / 445 iterations, its first round gaining 0.6 % of objective)
    joint_max_pairs: int = 4000
    #: MUMPS fill-reducing ordering (IPOPT's mumps_pivot_order; 5 = METIS was 2x faster than the default on
    #: the joint program)
    mumps_pivot_order: int = 5
    #: positions stay in the clearance grid restricted to the channels' box + this padding (mm)
    box_padding_mm: float = 15.0
    #: clearance interpolant: "cubic" (C2 B-spline of the grid values, margin measured) or "linear"
    #: (trilinear, exactly the planner's grid lookup and margin; its kinks made IPOPT cycle on gyn1)
    interpolation: str = "cubic"
    #: sample points used to measure the cubic interpolant's over-estimate of the exact clearance
    margin_samples: int = 4000
    #: IPOPT, per solve; the time limit is per program (one channel in sequential mode, the joint program)
    max_iter: int = 300
    time_limit_s: float = 60.0
    tol: float = 1e-6
    constr_viol_tol: float = 1e-7

    def __post_init__(self):
        if self.checks_per_piece < 1:
            raise ValueError("checks_per_piece must be >= 1")
        if not 0 < self.min_piece_length_mm <= self.piece_length_mm <= self.max_piece_length_mm:
            raise ValueError("need 0 < min_piece_length_mm <= piece_length_mm <= max_piece_length_mm")
        if self.interpolation not in ("cubic", "linear"):
            raise ValueError("interpolation must be 'cubic' or 'linear'")
        if self.joint_seed not in ("sequential", "rrt"):
            raise ValueError("joint_seed must be 'sequential' or 'rrt'")


@dataclass(frozen=True, slots=True)
class RefineResult:
    """Outcome of refining one channel.

    In joint mode ``iterations``, ``time_s`` and ``status`` are those of the whole joint program;
    ``objective`` is this channel's share of it.
    """

    channel: Channel  # the channel to use: the refined one, or the RRT channel when replaced_by_rrt
    status: str  # a Status value
    reason: str
    iterations: int
    time_s: float
    objective: float
    initial_length_mm: float
    final_length_mm: float
    min_clearance_mm: float  # grid clearance along the returned channel's axis
    replaced_by_rrt: bool
    initial_min_clearance_mm: float = float("nan")  # grid clearance along the RRT channel's axis


# ------------------------------------------------------------------------------------------------ helpers
def _casadi():
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - optional dependency
        raise ImportError("channel refinement needs CasADi: pip install 'jointopt[opt]'") from exc
    return casadi




def _horner(x, coef):
    r = coef[-1]
    for c in reversed(coef[:-1]):
        r = r * x + c
    return r


def _segment_for(channel: Channel, segment: DwellSegment | None) -> DwellSegment:
    """The dwell segment the channel actually ends in (``segment`` or its reversal, or rebuilt from the
    channel's last piece when ``segment`` is None)."""
    last = channel.pieces[-1]
    if segment is None:
        return DwellSegment(channel.segment_id, frozen(last.start_mm), frozen(channel.axis_mm[-1]),
                            frozen(last.tangent), frozen(channel.dwell_positions_mm))
    for s in (segment, segment.reversed()):
        if np.allclose(s.start_mm, last.start_mm, atol=1e-6) and np.allclose(s.tip_mm, channel.axis_mm[-1],
                                                                          atol=1e-6):
            return s
    raise ValueError(f"channel {channel.id} does not end in dwell segment {segment.id}")


def _point_segment_distance(p, a, b) -> np.ndarray:
    """Distance of points p (k, 3) to segments [a, b] (k, 3) row by row."""
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    lam = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - a - lam[:, None] * ab, axis=1)


def _casadi_segment_d2(ca, P, A, B):
    """Squared distance of the columns of P (3 x k) to the segments [A, B] (3 x k): C1 in P (the clipped
    projection's derivative terms vanish where they switch)."""
    e = B - A
    lam = ca.fmin(ca.fmax(ca.sum1((P - A) * e) / ca.sum1(e * e), 0.0), 1.0)
    d = P - A - ca.repmat(lam, 3, 1) * e
    return ca.sum1(d * d)


def _coarse_chords(poly: np.ndarray, chord_mm: float, sag_mm: float):
    """Chords through the vertices of a polyline (k, 3), each at most ``chord_mm`` long and deviating at most
    ``sag_mm`` from the polyline between its ends (or one polyline segment), with that deviation (exact: it is
    attained at a vertex). Returns (c0 (c, 3), c1 (c, 3), sag (c,))."""
    poly = np.asarray(poly, dtype=float)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    if len(poly) < 2 or seg.sum() <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    if len(poly) == 2:  # a straight segment: split it evenly
        k = max(1, int(np.ceil(seg[0] / chord_mm)))
        f = np.linspace(0.0, 1.0, k + 1)[:, None]
        pts = poly[0] + f * (poly[1] - poly[0])
        return pts[:-1], pts[1:], np.zeros(k)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    c0, c1, sag = [], [], []
    i = 0
    while i < len(poly) - 1:
        j, dev = i + 1, 0.0
        while j + 1 < len(poly) and s[j + 1] - s[i] <= chord_mm:
            inner = poly[i + 1:j + 1]
            d = float(_point_segment_distance(inner, np.repeat(poly[i][None], len(inner), 0),
                                              np.repeat(poly[j + 1][None], len(inner), 0)).max())
            if d > sag_mm:
                break
            j, dev = j + 1, d
        c0.append(poly[i]), c1.append(poly[j]), sag.append(dev)
        i = j
    return np.array(c0), np.array(c1), np.array(sag)


@dataclass
class _Init:
    """Initial guess of one channel: n pieces, node states (n, 3) and curvature vectors (n, 3)."""

    P: np.ndarray
    T: np.ndarray
    U: np.ndarray
    H: np.ndarray

    @property
    def n(self) -> int:
        return len(self.H)


def _initial_guess(channel: Channel, piece_length_mm: float) -> _Init:
    P, T, U, H = [], [], [], []
    for pc in channel.pieces[:-1]:
        if pc.length_mm <= 1e-9:
            continue
        k = max(1, int(np.ceil(pc.length_mm / piece_length_mm - 1e-9)))
        s = np.arange(k) * (pc.length_mm / k)
        pts, tans = arc_states(pc.start_mm, pc.tangent, pc.normal, pc.curvature_per_mm, s)
        ks = pc.curvature_per_mm * s[:, None]
        nrm = -np.sin(ks) * pc.tangent[None] + np.cos(ks) * pc.normal[None]
        P.append(pts)
        T.append(tans / np.linalg.norm(tans, axis=1, keepdims=True))
        U.append(pc.curvature_per_mm * nrm)
        H.append(np.full(k, pc.length_mm / k))
    if not P:
        raise ValueError(f"channel {channel.id} has no arc before its dwell segment")
    return _Init(np.vstack(P), np.vstack(T), np.vstack(U), np.concatenate(H))


# ------------------------------------------------------------------------------------------------ the NLP
@dataclass
class _Block:
    """One channel inside the NLP (all SX). Variables, in order: node positions P (3 x n), tangents T (3 x n),
    scaled curvature vectors W (3 x n), piece lengths H (1 x n), and the lifted interior check points Z
    (3 x n (m - 1)): lifting makes every clearance and separation constraint a function of a few variables,
    so the Hessian stays small however many separation pairs there are."""

    channel: Channel
    segment: DwellSegment
    init: _Init
    n: int
    m: int
    x: object  # SX column of variables
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    Q: object  # SX 3 x K check points: column j n + i = piece i at j h_i / m; the last one = the fixed end node
    s2: object  # SX 1 x K squared sub-interval length at each check point
    hm2: object  # SX 1 x n squared sub-interval length of each piece, (h_i / m)^2
    g: list
    lbg: list
    ubg: list
    J: object  # SX objective share
    q_fn: object  # numeric x -> (Q, s2, hm2)
    j_fn: object  # numeric x -> J
    order: np.ndarray  # (K,) check-point columns in arc order (entry -> end node)
    mu: np.ndarray  # (K,) separation margin of each check point (mm)
    hess_info: dict  # what _hess_lag needs: the objective and clearance parts without the interpolant


class _Grid:
    """The clearance interpolant on the planner's grid restricted to a box around some channels (+ padding),
    the position bounds that keep check points inside it, and its clearance margin. Built once and shared by
    every program on the same channels (CasADi caches the interpolant's derivative functions, and the margin
    is measured once)."""

    def __init__(self, env, points, options: RefineOptions):
        self.ca = _casadi()
        self.env, self.o = env, options
        self._box(np.vstack(points))
        self.clr = self._interpolant()
        ca = self.ca
        xm = ca.MX.sym("x", 3)
        fv = self.clr(xm)
        # value, gradient and Hessian of the interpolant at one point (for the hand-assembled Lagrangian
        # Hessian: second derivatives of a mapped interpolant through CasADi's AD cost one map call per colour)
        self.gh = ca.Function("clearance_gh", [xm], [fv, ca.gradient(fv, xm), ca.vec(ca.hessian(fv, xm)[0])],
                              {"never_inline": True})
        self.margin_mm = self._grid_margin()

    def _box(self, pts):
        fld = self.env.field
        pad = self.o.box_padding_mm
        lo = np.maximum(pts.min(axis=0) - pad, fld.bounds_mm[0])
        hi = np.minimum(pts.max(axis=0) + pad, fld.bounds_mm[1])
        i0 = np.floor((lo - fld.origin_mm) / fld.spacing_mm + 1e-9).astype(int)
        i1 = np.ceil((hi - fld.origin_mm) / fld.spacing_mm - 1e-9).astype(int)
        shape = np.array(fld.values_mm.shape)
        i0 = np.clip(i0, 0, shape - 6)
        i1 = np.clip(i1, i0 + 5, shape - 1)
        self.grid_index = (i0, i1)
        self.grid_lo = fld.origin_mm + i0 * fld.spacing_mm
        self.grid_hi = fld.origin_mm + i1 * fld.spacing_mm
        # nodes stay inside the grid's valid part (the cubic B-spline sums to one from the second node on)
        # with 0.5 mm to spare: an arc between two nodes bulges out by at most h_max^2 kappa_max / 8
        inset = fld.spacing_mm + 0.5
        self.pos_lo = self.grid_lo + inset
        self.pos_hi = np.maximum(self.grid_hi - inset, self.pos_lo)
        self.valid_lo = self.grid_lo + fld.spacing_mm + 0.05  # (interior check points, which are variables)
        self.valid_hi = np.maximum(self.grid_hi - fld.spacing_mm - 0.05, self.valid_lo)

    def grid_values(self):
        fld = self.env.field
        i0, i1 = self.grid_index
        vals = np.asarray(fld.values_mm[i0[0]:i1[0] + 1, i0[1]:i1[1] + 1, i0[2]:i1[2] + 1], dtype=float)
        axes = [fld.origin_mm[d] + fld.spacing_mm * np.arange(i0[d], i1[d] + 1) for d in range(3)]
        return axes, vals

    def _interpolant(self):
        ca = self.ca
        axes, vals = self.grid_values()
        # casadi expects the values with the first axis varying fastest (Fortran order)
        data = vals.ravel(order="F")
        if self.o.interpolation == "linear":
            return ca.interpolant("clearance", "linear", axes, data)
        if self.o.interpolation == "cubic":
            # cubic B-spline whose basis function j is centred on grid node j, coefficients = node values: a
            # C2 smoothing of the grid that reproduces linear fields exactly; no fit, so it builds in ms
            h = self.env.field.spacing_mm
            knots = [list(np.concatenate([a[0] + h * np.arange(-2.0, 0.0), a, a[-1] + h * np.arange(1.0, 3.0)]))
                     for a in axes]
            spline = ca.Function.bspline("clearance_spline", knots, data, [3, 3, 3], 1, {})
            # a B-spline is an MX-only node: wrap it so SX expressions call it (a call node) instead of
            # inlining it, which keeps the whole NLP in SX (fast derivatives)
            xm = ca.MX.sym("x", 3)
            return ca.Function("clearance", [xm], [spline(xm)], {"never_inline": True})
        raise ValueError(f"unknown interpolation {self.o.interpolation!r}")

    def _grid_margin(self) -> float:
        """Clearance margin (mm) for the interpolant: the environment's for the trilinear lookup; for the cubic
        one, its largest over-estimate of the exact clearance measured at sample points of the box (x 1.25,
        like the planner's grid error), at least the grid's error, plus the environment's extra margin."""
        env = self.env
        if self.o.interpolation == "linear":
            return float(env.margin_mm)
        fld = env.field
        extra = float(env.margin_mm - fld.error_mm)
        rng = np.random.default_rng(0)
        lo, hi = self.pos_lo, self.pos_hi
        pts = lo + rng.random((4 * self.o.margin_samples, 3)) * (hi - lo)
        tri = fld(pts)
        sel = (np.abs(tri) < fld.band_mm - fld.spacing_mm) & (env.walls.height_mm(pts) >= 0)
        pts = pts[sel][:self.o.margin_samples]
        if len(pts) == 0:
            return float(env.margin_mm)
        approx = np.asarray(self.clr.map(len(pts))(pts.T)).ravel()
        exact = env.walls.clearance_mm(pts, band_mm=fld.band_mm)
        over = float(np.max(approx - exact))
        return max(float(fld.error_mm), 1.25 * over) + extra


class _Program:
    def __init__(self, case, env, channels, segments, fixed_polylines, options: RefineOptions, grid=None):
        self.ca = _casadi()
        self.case, self.env, self.o = case, env, options
        ch = case.channel
        self.kmax = (1.0 - options.curvature_safety) / ch.min_bend_radius_mm
        self.D_sep = float(env.separation_mm)  # (the margin is per check point: mu)
        self.inits = [_initial_guess(c, options.piece_length_mm) for c in channels]
        self.extra_ipopt: dict = {}  # IPOPT options merged last (debugging, e.g. print_level)
        self.grid = grid if grid is not None else _Grid(env, [i.P for i in self.inits], options)
        self.clr = self.grid.clr
        self.R_clear = env.clearance_mm + self.grid.margin_mm + options.extra_clearance_mm
        self.blocks = [self._block(b, c, s, init) for b, (c, s, init) in enumerate(zip(channels, segments,
                                                                                        self.inits))]
        # fixed chords for separation: external polylines + the dwell segments of the channels in the program
        chords = [(-1, poly) for poly in fixed_polylines if len(poly) >= 2]
        if len(self.blocks) > 1:
            chords += [(b, np.array([sg.start_mm, sg.tip_mm], dtype=float)) for b, sg in enumerate(segments)]
        F0, F1, Fsag, Fown = [], [], [], []
        for owner, poly in chords:
            c0, c1, sg = _coarse_chords(np.asarray(poly, dtype=float), options.fixed_chord_mm,
                                        options.fixed_chord_sag_mm)
            keep = np.linalg.norm(c1 - c0, axis=1) > 1e-9  # (repeated vertices)
            c0, c1, sg = c0[keep], c1[keep], sg[keep]
            F0.append(c0), F1.append(c1), Fsag.append(sg), Fown.append(np.full(len(sg), owner))
        self.F0 = np.vstack(F0) if F0 else np.zeros((0, 3))
        self.F1 = np.vstack(F1) if F1 else np.zeros((0, 3))
        self.Fsag = np.concatenate(Fsag) if Fsag else np.zeros(0)
        self.Fown = np.concatenate(Fown) if Fown else np.zeros(0, dtype=int)
        self.last_violation = np.inf
        self.n_pairs = 0

    # -- one channel -----------------------------------------------------------------------------------
    def _block(self, b: int, channel: Channel, seg: DwellSegment, init: _Init) -> _Block:
        ca, o = self.ca, self.o
        n, m = init.n, o.checks_per_piece
        kmax = self.kmax
        P = ca.SX.sym("p", 3, n)
        T = ca.SX.sym("t", 3, n)
        W = ca.SX.sym("w", 3, n)
        H = ca.SX.sym("h", 1, n)
        Z = ca.SX.sym("z", 3, n * (m - 1))
        x = ca.vertcat(ca.vec(P), ca.vec(T), ca.vec(W), ca.vec(H), ca.vec(Z))
        U = kmax * W
        k2 = ca.sum1(U * U)  # 1 x n
        xx = k2 * H ** 2

        def arc(frac):
            """Points and tangents at arc length frac * h along every piece (3 x n each)."""
            xf = xx * frac ** 2
            hs = H * frac
            S, C, Cc = _horner(xf, _S_COEF), _horner(xf, _C_COEF), _horner(xf, _CC_COEF)
            pts = P + T * ca.repmat(hs * S, 3, 1) + U * ca.repmat(hs ** 2 * C, 3, 1)
            tans = T * ca.repmat(Cc, 3, 1) + U * ca.repmat(hs * S, 3, 1)
            return pts, tans

        interior = ca.horzcat(*[arc(j / m)[0] for j in range(1, m)]) if m > 1 else ca.SX(3, 0)
        # initial guess: the RRT path exactly; the lifted points from the arcs
        x0_core = np.concatenate([init.P.ravel(), init.T.ravel(), (init.U / kmax).ravel(), init.H])
        z0 = np.asarray(ca.Function("z0", [ca.vertcat(ca.vec(P), ca.vec(T), ca.vec(W), ca.vec(H))],
                                    [ca.vec(interior)])(x0_core)).ravel()
        x0 = np.concatenate([x0_core, z0])
        h_lo = np.minimum(o.min_piece_length_mm, init.H)
        h_hi = np.maximum(o.max_piece_length_mm, init.H)
        nz = n * (m - 1)
        gr = self.grid
        lbx = np.concatenate([np.tile(gr.pos_lo, n), np.full(6 * n, -1.0), h_lo, np.tile(gr.valid_lo, nz)])
        ubx = np.concatenate([np.tile(gr.pos_hi, n), np.full(6 * n, 1.0), h_hi, np.tile(gr.valid_hi, nz)])
        x0 = np.clip(x0, lbx, ubx)

        g, lbg, ubg = [], [], []

        def add(expr, lo, hi):
            expr = ca.vec(expr)
            g.append(expr)
            lbg.append(np.broadcast_to(np.asarray(lo, dtype=float), (expr.shape[0],)).copy())
            ubg.append(np.broadcast_to(np.asarray(hi, dtype=float), (expr.shape[0],)).copy())

        p_end, t_end = arc(1.0)
        start = np.asarray(seg.start_mm, dtype=float)
        direction = np.asarray(seg.direction, dtype=float)
        P_next = ca.horzcat(P[:, 1:], ca.DM(start)) if n > 1 else ca.DM(start)
        T_next = ca.horzcat(T[:, 1:], ca.DM(direction)) if n > 1 else ca.DM(direction)
        add(p_end - P_next, 0.0, 0.0)  # exact arc update, positions
        add(t_end - T_next, 0.0, 0.0)  # ... and tangents
        add(ca.sum1(W * T), 0.0, 0.0)  # u perpendicular to t
        add(ca.sum1(W * W), -np.inf, 1.0)  # |u| <= kappa_max
        if m > 1:
            add(Z - interior, 0.0, 0.0)  # the lifted check points
        hm2 = (H / m) ** 2
        node_s2 = ca.horzcat(hm2[0], hm2[:-1] + hm2[1:]) if n > 1 else hm2
        Q = ca.horzcat(P, Z, ca.DM(start))
        s2 = ca.horzcat(node_s2, *([hm2] * (m - 1)), hm2[n - 1])
        K = n * m + 1
        sag = s2 * (kmax / 8.0)
        entry = self.case.entry
        inward = np.asarray(entry.inward, dtype=float)
        c = np.asarray(entry.center_mm, dtype=float)
        height = ca.mtimes(ca.DM(inward).T, Q - ca.repmat(ca.DM(c), 1, K))
        add(height[0], 0.0, 0.0)  # the entry point is on the base plane
        add(height[1:K - 1] - sag[1:K - 1], 0.0, np.inf)  # everything else on or above it
        d0 = P[:, 0] - c
        add(ca.dot(d0, d0), -np.inf, entry.radius_mm ** 2)
        cos_a = float(np.cos(np.radians(self.case.channel.max_entry_angle_deg - o.entry_angle_margin_deg)))
        add(ca.dot(T[:, 0], ca.DM(inward)), cos_a, np.inf)
        # the tangent at the first axis chord's midpoint (<= 0.25 mm; inside piece 0 when h_0 >= 0.5 mm)
        sig = _ENTRY_CHORD_MID_MM if h_lo[0] >= 2 * _ENTRY_CHORD_MID_MM else H[0] / 2
        x_e = k2[0] * sig ** 2
        t_e = T[:, 0] * _horner(x_e, _CC_COEF) + U[:, 0] * (sig * _horner(x_e, _S_COEF))
        add(ca.dot(t_e, ca.DM(inward)), cos_a, np.inf)
        if o.keep_length:
            add(ca.sum2(H), -np.inf, float(init.H.sum()))
        # clearance: the interpolant at the moving check points; the fixed end node takes the planner's own
        # (trilinear) value, which the RRT checked, so the interpolants' difference cannot make it infeasible
        f = ca.horzcat(self.clr.map(K - 1)(Q[:, :K - 1]), ca.DM(float(self.env.field(start[None])[0])))
        clr_rest = -ca.sqrt(self.R_clear ** 2 + s2 / 4.0) - sag  # the part of the constraint without f
        n_before = int(sum(len(v) for v in lbg))
        add(f + clr_rest, 0.0, np.inf)
        J = ca.sum2(H) + o.bend_weight_mm2 * ca.sum2(k2 * H)
        if n > 1 and o.length_regularization_per_mm > 0:
            J = J + o.length_regularization_per_mm * ca.sumsqr(H[1:] - H[:-1])
        J_rest = J
        ds0 = np.concatenate([np.tile(init.H / m, m), [0.0]])  # the initial sub-intervals (constants)
        if o.clearance_weight > 0:
            a = f - self.R_clear
            cap, eps = o.clearance_cap_mm, o.clearance_smooth_mm
            smin = 0.5 * (a + cap - ca.sqrt((a - cap) ** 2 + eps ** 2))
            J = J - o.clearance_weight * ca.mtimes(smin, ca.DM(ds0))
        # x index of the first coordinate of each moving check point (nodes in P, interior points in Z)
        cols = np.arange(K - 1)
        var0 = np.where(cols < n, 3 * cols, 10 * n + 3 * (cols - n))
        hess_info = {"J_rest": J_rest, "clr_rest": clr_rest, "clr_g0": n_before, "K": K, "var0": var0,
                     "ds0": ds0}
        q_fn = ca.Function(f"q{b}", [x], [Q, s2, hm2])
        j_fn = ca.Function(f"j{b}", [x], [J])
        # arc order of the check points, and the separation margin of each (none on the last piece, next to the
        # fixed dwell segment, so an RRT path that is tight there stays feasible)
        order = np.array([j * n + i for i in range(n) for j in range(m)] + [n * m])
        mu = np.full(K, o.separation_margin_mm)
        mu[order[(n - 1) * m:]] = 0.0
        return _Block(channel, seg, init, n, m, x, x0, lbx, ubx, Q, s2, hm2, g, lbg, ubg, J, q_fn, j_fn,
                      order, mu, hess_info)

    # -- separation ------------------------------------------------------------------------------------
    def _numeric(self, xs):
        out = [blk.q_fn(x) for blk, x in zip(self.blocks, xs)]
        return ([np.asarray(q).T for q, _, _ in out], [np.asarray(v).ravel() for _, v, _ in out],
                [np.asarray(v).ravel() for _, _, v in out])

    def _req_bound(self) -> float:
        """An upper bound on any separation requirement (mm)."""
        s2 = 2 * (self.o.max_piece_length_mm / self.o.checks_per_piece) ** 2  # (a node: two sub-intervals)
        sag = (s2 + _OUT_CHORD_MM ** 2) * self.kmax / 8
        return float(np.sqrt((self.D_sep + self.o.separation_margin_mm + 2 * sag
                              + self.Fsag.max(initial=0.0)) ** 2 + s2 / 2))

    def pairs_at(self, xs, extra: float):
        """Trust regions and the separation pairs near ``xs``.

        Each node gets the trust radius ``max(trust_region_mm, (d - R - 2 b) / 2)`` with ``d`` a lower bound on
        the distance of its pieces' check points to the other channels, ``R`` the largest separation
        requirement and ``b`` the largest change of an arc's bulge: nodes far from everything may move far,
        without meeting anything. A check point and a fixed chord (a check point of another channel) form a
        pair when they are within ``R + b + extra`` (``R + 2 b + extra``). Returns (fixed pairs, moving
        pairs, per-block node trust radii (n,))."""
        qs, _, _ = self._numeric(xs)
        o = self.o
        R = self._req_bound()
        # an interior check point moves at most as far as its piece's nodes plus the change of the arc's
        # bulge (<= h_max^2 kappa_max / 8); a pair of them twice that
        b2 = 2 * o.max_piece_length_mm ** 2 * self.kmax / 8
        nb = len(qs)
        fhalf = 0.5 * np.linalg.norm(self.F1 - self.F0, axis=1)
        fmid = 0.5 * (self.F0 + self.F1)
        trees = [cKDTree(q) for q in qs]
        # lower bound on each check point's distance to anything of the other channels
        dlow = []
        for a, q in enumerate(qs):
            d = np.full(len(q), np.inf)
            other = self.Fown != a
            if other.any():
                dd, _ = cKDTree(fmid[other]).query(q)
                d = np.minimum(d, dd - fhalf[other].max())
            for bb in range(nb):
                if bb != a:
                    d = np.minimum(d, trees[bb].query(q)[0])
            dlow.append(d)
        trusts, ptrust = [], []
        for blk, d in zip(self.blocks, dlow):
            n, m = blk.n, blk.m
            piece = np.append(np.tile(np.arange(n), m), n - 1)  # piece of each check-point column
            dp = np.full(n, np.inf)
            np.minimum.at(dp, piece, d)
            np.minimum.at(dp, np.arange(n - 1), d[1:n])  # each piece also ends at the next node
            dn = np.minimum(dp, np.concatenate([[np.inf], dp[:-1]]))  # node j: pieces j - 1 and j
            tr = np.maximum(o.trust_region_mm, np.where(np.isfinite(dn), (dn - R - b2) / 2, np.inf))
            tr = np.minimum(tr, 1e3)
            trusts.append(tr)
            pt = np.maximum(tr, np.append(tr[1:], 0.0))[piece]  # (the end node is fixed)
            pt[-1] = 0.0
            ptrust.append(pt)
        fixed, moving = [], []
        if len(self.F0):
            tree = cKDTree(fmid)
            for a, q in enumerate(qs):
                lim = np.full(len(q) - 1, R + b2 / 2 + extra)  # (the end node is fixed)
                cand = tree.query_ball_point(q[:-1], lim + fhalf.max())
                kk = np.repeat(np.arange(len(cand)), [len(c) for c in cand])
                ff = np.fromiter((f for c in cand for f in c), dtype=int, count=len(kk))
                keep = self.Fown[ff] != a
                kk, ff = kk[keep], ff[keep]
                d = _point_segment_distance(q[kk], self.F0[ff], self.F1[ff])
                keep = d <= lim[kk]
                order = np.lexsort((ff[keep], kk[keep]))
                fixed += [(a, int(k), int(f)) for k, f in zip(kk[keep][order], ff[keep][order])]
        for a in range(nb):
            for bb in range(a + 1, nb):
                B = self.blocks[bb]
                c0, c1 = qs[bb][B.order[:-1]], qs[bb][B.order[1:]]
                half = 0.5 * np.linalg.norm(c1 - c0, axis=1)
                lim = R + b2 + extra
                cand = cKDTree(0.5 * (c0 + c1)).query_ball_point(qs[a], lim + half.max())
                for k, cs in enumerate(cand):
                    if not cs:
                        continue
                    cs = np.asarray(sorted(cs))
                    d = _point_segment_distance(np.repeat(qs[a][k][None], len(cs), 0), c0[cs], c1[cs])
                    moving += [(a, k, bb, int(t)) for t in cs[d <= lim]]
        return fixed, moving, trusts

    def pair_values(self, xs, fixed, moving) -> np.ndarray:
        """The separation constraints ``fixed`` + ``moving`` evaluated at ``xs`` (>= 0: satisfied)."""
        qs, s2, hm2 = self._numeric(xs)
        kq = self.kmax / 8
        out_sag = _OUT_CHORD_MM ** 2 * kq
        out = []
        for a, k, f in fixed:
            d = _point_segment_distance(qs[a][k][None], self.F0[f][None], self.F1[f][None])[0]
            base = self.D_sep + self.blocks[a].mu[k] + out_sag + self.Fsag[f]
            out.append(d * d - ((base + s2[a][k] * kq) ** 2 + s2[a][k] / 4))
        for a, k, b, t in moving:
            B = self.blocks[b]
            i0, i1 = B.order[t], B.order[t + 1]
            d = _point_segment_distance(qs[a][k][None], qs[b][i0][None], qs[b][i1][None])[0]
            sb = hm2[b][t // B.m]
            base = self.D_sep + min(self.blocks[a].mu[k], B.mu[i1]) + 2 * out_sag
            out.append(d * d - ((base + (s2[a][k] + sb) * kq) ** 2 + s2[a][k] / 4))
        return np.asarray(out)

    def _pair_constraints(self, fixed, moving):
        """Separation constraints (SX, vectorised) with a check point ``a`` (sub-interval ``s_a``, sagitta
        ``sag_a`` including the output chords'): to a fixed chord ``c`` (deviating ``<= sag_c`` from its
        axis) or a chord between consecutive check points of another channel in the program (``sag_c`` = its
        arc's sagitta + the output chords'), ``dist(a, c)^2 >= (D + mu + sag_a + sag_c)^2 + s_a^2 / 4``
        (node-to-segment, C1 in the points). Checking one channel's check points against the other's chords
        bounds the distance between the two curves, so each pair of channels is constrained one way."""
        ca = self.ca
        kq = self.kmax / 8
        out_sag = _OUT_CHORD_MM ** 2 * kq
        blocks = self.blocks
        Qall = ca.horzcat(*[blk.Q for blk in blocks])
        s2all = ca.horzcat(*[blk.s2 for blk in blocks])
        offs = np.cumsum([0] + [blk.Q.shape[1] for blk in blocks])
        mu_all = np.concatenate([blk.mu for blk in blocks])
        out = []
        if fixed:
            ia = [int(offs[a] + k) for a, k, _ in fixed]
            ff = np.array([f for _, _, f in fixed])
            A = Qall[:, ia]
            sa = s2all[ia]
            d2 = _casadi_segment_d2(ca, A, ca.DM(self.F0[ff].T), ca.DM(self.F1[ff].T))
            base = ca.DM((self.D_sep + mu_all[ia] + out_sag + self.Fsag[ff])[None, :])
            out.append(ca.vec(d2 - ((base + sa * kq) ** 2 + sa / 4)))
        if moving:
            hm2all = ca.horzcat(*[blk.hm2 for blk in blocks])
            poffs = np.cumsum([0] + [blk.n for blk in blocks])
            ia = [int(offs[a] + k) for a, k, _, _ in moving]
            i0 = [int(offs[b] + blocks[b].order[t]) for _, _, b, t in moving]
            i1 = [int(offs[b] + blocks[b].order[t + 1]) for _, _, b, t in moving]
            pc = [int(poffs[b] + t // blocks[b].m) for _, _, b, t in moving]
            mub = np.array([blocks[b].mu[blocks[b].order[t + 1]] for _, _, b, t in moving])
            sa, sb = s2all[ia], hm2all[pc]
            d2 = _casadi_segment_d2(ca, Qall[:, ia], Qall[:, i0], Qall[:, i1])
            base = ca.DM((self.D_sep + np.minimum(mu_all[ia], mub) + 2 * out_sag)[None, :])
            out.append(ca.vec(d2 - ((base + (sa + sb) * kq) ** 2 + sa / 4)))
        return out

    def _hess_own(self, x):
        """The Hessian of the objective and the blocks' own constraints (upper triangle), as a function of
        (x, lam_f, lam_g_own): CasADi's AD for everything but the interpolant, whose second derivatives enter
        as one 3 x 3 block per check point (from one mapped value/gradient/Hessian call); AD through a mapped
        interpolant costs one map call per colour of the Hessian."""
        ca, o = self.ca, self.o
        n_g = sum(int(sum(len(v) for v in blk.lbg)) for blk in self.blocks)
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", n_g)
        L = 0
        rows, cols, vals = [], [], []
        g0, x0 = 0, 0
        cap, eps, w = o.clearance_cap_mm, o.clearance_smooth_mm, o.clearance_weight
        for blk in self.blocks:
            hi = blk.hess_info
            K, nb_g = hi["K"], int(sum(len(v) for v in blk.lbg))
            c0 = g0 + hi["clr_g0"]
            g_blk = ca.vertcat(*blk.g)
            # every own constraint but the clearance, whose interpolant part is added by hand below
            idx = [i for i in range(nb_g) if not c0 - g0 <= i < c0 - g0 + K]
            L = L + lam_f * hi["J_rest"] + ca.dot(lam_g[[g0 + i for i in idx]], g_blk[idx])
            lam_c = lam_g[c0:c0 + K]
            L = L + ca.dot(lam_c, ca.vec(hi["clr_rest"]))
            F, G, Hs = self.grid.gh.map(K - 1)(blk.Q[:, :K - 1])
            a = F - self.R_clear
            r = ca.sqrt((a - cap) ** 2 + eps ** 2)
            d1 = 0.5 * (1 - (a - cap) / r)  # smin'
            d2 = -0.5 * eps ** 2 / r ** 3  # smin''
            wk = w * ca.DM(hi["ds0"][:K - 1]).T
            c = lam_c[:K - 1].T - lam_f * wk * d1
            e = -lam_f * wk * d2
            for k in range(K - 1):
                v0 = x0 + int(hi["var0"][k])
                for i in range(3):
                    for j in range(i, 3):
                        rows.append(v0 + i), cols.append(v0 + j)
                        vals.append(c[k] * Hs[3 * j + i, k] + e[k] * G[i, k] * G[j, k])
            g0 += nb_g
            x0 += blk.x.shape[0]
        H = ca.triu(ca.hessian(L, x)[0])
        nx = x.shape[0]
        H = H + ca.SX.triplet(rows, cols, ca.vertcat(*vals), nx, nx)
        return ca.Function("hess_own", [x, lam_f, lam_g], [H])

    def _derivatives(self, x, c_par, g_own, f):
        """Derivative functions of the parts that stay the same in every round (built once)."""
        ca = self.ca
        p0 = ca.SX.sym("p", c_par.shape[0])  # (the objective does not depend on the trust centres)
        return {"grad_f": ca.Function("grad_f", [x, p0], [f, ca.gradient(f, x)], ["x", "p"], ["f", "grad_f_x"]),
                "jac_own": ca.Function("jac_own", [x], [g_own, ca.jacobian(g_own, x)]),
                "hess_own": self._hess_own(x), "f": ca.Function("f", [x], [f]),
                "g_own": ca.Function("g_own", [x], [g_own])}

    def _round_nlp(self, x, c_par, d, g_round):
        """The NLP of one round (MX): the fixed parts' derivative functions plus those of this round's trust
        region and separation constraints (``g_round``, SX in x and the centre parameter)."""
        ca = self.ca
        lam = ca.SX.sym("lam", g_round.shape[0])
        jac_r = ca.Function("jac_r", [x, c_par], [g_round, ca.jacobian(g_round, x)])
        hess_r = ca.Function("hess_r", [x, c_par, lam], [ca.triu(ca.hessian(ca.dot(lam, g_round), x)[0])])
        xm, pm = ca.MX.sym("x", x.shape[0]), ca.MX.sym("p", c_par.shape[0])
        lfm = ca.MX.sym("lam_f")
        n_own = d["g_own"].size1_out(0)
        lgm = ca.MX.sym("lam_g", n_own + g_round.shape[0])
        g_o, J_o = d["jac_own"](xm)
        g_r, J_r = jac_r(xm, pm)
        jac_g = ca.Function("jac_g", [xm, pm], [ca.vertcat(g_o, g_r), ca.vertcat(J_o, J_r)], ["x", "p"],
                            ["g", "jac_g_x"])
        H = d["hess_own"](xm, lfm, lgm[:n_own]) + hess_r(xm, pm, lgm[n_own:])
        hess_lag = ca.Function("hess_lag", [xm, pm, lfm, lgm], [H], ["x", "p", "lam_f", "lam_g"],
                               ["triu_hess_gamma_x_x"])
        g_fn = ca.Function("g_r", [x, c_par], [g_round])
        nlp = {"x": xm, "p": pm, "f": d["f"](xm), "g": ca.vertcat(d["g_own"](xm), g_fn(xm, pm))}
        return nlp, {"grad_f": d["grad_f"], "jac_g": jac_g, "hess_lag": hess_lag}

    # -- solve -----------------------------------------------------------------------------------------
    def solve(self, deadline: float):
        """Solve in trust-region rounds. Every node stays within its trust radius of the round's start (a
        constraint whose centre is a parameter); the separation pairs are those near the round's start, and a
        round whose solution touches a trust radius, or violates a pair left out, starts another from there,
        warm-started. A solver is rebuilt only when the pair set grows. Returns (status, reason, iterations,
        xs, objective per block)."""
        ca, o = self.ca, self.o
        xs = [blk.x0 for blk in self.blocks]
        iters = 0
        status, reason = Status.SOLVER_ERROR, "not solved"
        x = ca.vertcat(*[blk.x for blk in self.blocks])
        J = self.blocks[0].J
        for blk in self.blocks[1:]:
            J = J + blk.J
        g_own = [e for blk in self.blocks for e in blk.g]
        lbg_own = np.concatenate([a for blk in self.blocks for a in blk.lbg])
        ubg_own = np.concatenate([a for blk in self.blocks for a in blk.ubg])
        lbx = np.concatenate([b.lbx for b in self.blocks])
        ubx = np.concatenate([b.ubx for b in self.blocks])
        n_own = len(lbg_own)
        # trust regions |p_i - c_i|^2 <= r_i^2 on every node, the centres c a parameter
        c_par = ca.SX.sym("c", int(sum(3 * blk.n for blk in self.blocks)))
        g_tr, off = [], 0
        for blk in self.blocks:
            Pb = blk.x[:3 * blk.n].reshape((3, blk.n))
            g_tr.append(ca.vec(ca.sum1((Pb - c_par[off:off + 3 * blk.n].reshape((3, blk.n))) ** 2)))
            off += 3 * blk.n
        n_tr = int(sum(blk.n for blk in self.blocks))
        derivs = self._derivatives(x, c_par, ca.vertcat(*g_own), J)
        warm = None  # (lam_x, lam_g of the own constraints, {pair: lam_g}) of the previous round
        fixed, moving = [], []  # separation pairs, kept from round to round
        round_nlp, keys = None, []
        for rnd in range(max(1, o.max_rounds)):
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                status, reason = Status.TIME_LIMIT, "time limit reached before the solve"
                break
            new_f, new_m, trusts = self.pairs_at(xs, o.pair_reach_mm)
            add_f, add_m = set(new_f) - set(fixed), set(new_m) - set(moving)
            if add_f or add_m or round_nlp is None:  # (derivatives are rebuilt only for a new pair set)
                fixed, moving = sorted(set(fixed) | add_f), sorted(set(moving) | add_m)
                g_pairs = self._pair_constraints(fixed, moving)
                self.n_pairs = len(fixed) + len(moving)
                keys = [("f",) + p for p in fixed] + [("m",) + p for p in moving]
                round_nlp = self._round_nlp(x, c_par, derivs, ca.vertcat(*g_tr, *g_pairs))
            nlp, funcs = round_nlp
            ip = {"print_level": 0, "sb": "yes", "max_iter": int(o.max_iter), "tol": o.tol,
                  "mumps_pivot_order": int(o.mumps_pivot_order), "constr_viol_tol": o.constr_viol_tol,
                  "max_wall_time": float(remaining), "max_cpu_time": float(2 * remaining + 1.0)}
            if warm is not None:  # later rounds start from the previous solution and its multipliers
                ip.update({"warm_start_init_point": "yes", "mu_init": 1e-4, "warm_start_bound_push": 1e-6,
                           "warm_start_bound_frac": 1e-6, "warm_start_slack_bound_push": 1e-6,
                           "warm_start_slack_bound_frac": 1e-6, "warm_start_mult_bound_push": 1e-6})
            ip.update(self.extra_ipopt)
            try:
                solver = ca.nlpsol("refine", "ipopt", nlp,
                                   {"print_time": False, "error_on_fail": False, "ipopt": ip, **funcs})
            except RuntimeError as exc:
                return Status.SOLVER_ERROR, f"IPOPT setup failed: {str(exc).splitlines()[0][:200]}", iters, xs, None
            centres = np.concatenate([xb[:3 * blk.n] for blk, xb in zip(self.blocks, xs)])
            ub_tr = np.concatenate([np.where(tr < 1e3, tr ** 2, 1e12) for tr in trusts])
            lbg = np.concatenate([lbg_own, np.full(n_tr, -np.inf), np.zeros(self.n_pairs)])
            ubg = np.concatenate([ubg_own, ub_tr, np.full(self.n_pairs, np.inf)])
            args = {"x0": np.clip(np.concatenate(xs), lbx, ubx), "p": centres, "lbx": lbx, "ubx": ubx,
                    "lbg": lbg, "ubg": ubg}
            if warm is not None:
                lam_x, lam_own, lam_pairs = warm
                args["lam_x0"] = lam_x
                args["lam_g0"] = np.concatenate([lam_own, np.zeros(n_tr), [lam_pairs.get(k, 0.0) for k in keys]])
            try:
                sol = solver(**args)
            except RuntimeError as exc:
                return Status.SOLVER_ERROR, f"IPOPT raised: {str(exc).splitlines()[0][:200]}", iters, xs, None
            st = solver.stats()
            iters += int(st.get("iter_count", 0))
            ret = str(st.get("return_status", "unknown"))
            status = _IPOPT_STATUS.get(ret, Status.SOLVER_ERROR)
            reason = f"IPOPT: {ret}" + (f" (trust-region round {rnd + 1})" if rnd else "")
            xv = np.asarray(sol["x"]).ravel()
            gv = np.asarray(sol["g"]).ravel()
            self.last_violation = float(np.max(np.concatenate([[0.0], lbg - gv, gv - ubg])))
            xs = list(np.split(xv, np.cumsum([len(b.x0) for b in self.blocks])[:-1]))
            if status not in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE):
                break
            g_trv = gv[n_own:n_own + n_tr]
            touching = bool(np.any((ub_tr < 1e12) & (np.sqrt(np.maximum(g_trv, 0)) >= np.sqrt(ub_tr) - 1e-3)))
            # pairs left out (further than the reach at the round's start) that the solution violates
            f2, m2, _ = self.pairs_at(xs, 0.0)
            miss_f, miss_m = sorted(set(f2) - set(fixed)), sorted(set(m2) - set(moving))
            missing = bool(np.any(self.pair_values(xs, miss_f, miss_m) < 0)) if (miss_f or miss_m) else False
            if not touching and not missing:
                break
            if rnd + 1 == max(1, o.max_rounds):
                reason += "; stopped at the round limit (feasible, possibly not locally optimal)"
                if missing:
                    status, reason = Status.ITERATION_LIMIT, reason + "; a separation pair left out is violated"
            lam_g = np.asarray(sol["lam_g"]).ravel()
            warm = (np.asarray(sol["lam_x"]).ravel(), lam_g[:n_own],
                    dict(zip(keys, lam_g[n_own + n_tr:])))
        objs = [float(blk.j_fn(xb)) for blk, xb in zip(self.blocks, xs)]
        return status, reason, iters, xs, objs

    def channel_from(self, b: int, xv: np.ndarray) -> tuple[Channel, float]:
        """Exact arc pieces of block b at xv, as a Channel; and the largest continuity defect (mm)."""
        blk = self.blocks[b]
        n = blk.n
        P = xv[:3 * n].reshape(n, 3)
        T = xv[3 * n:6 * n].reshape(n, 3)
        U = xv[6 * n:9 * n].reshape(n, 3) * self.kmax
        H = xv[9 * n:]
        seg = blk.segment
        pieces, defect = [], 0.0
        for i in range(n):
            t = T[i] / np.linalg.norm(T[i])
            u = U[i] - (U[i] @ t) * t
            k = float(np.linalg.norm(u))
            kappa = min(k, self.kmax)
            nrm = u / k if k > _STRAIGHT_KAPPA else perpendicular(t)
            if k <= _STRAIGHT_KAPPA:
                kappa = 0.0
            pieces.append(ArcPiece(frozen(P[i]), frozen(t), frozen(nrm), float(kappa), float(H[i])))
            pe, _ = arc_states(P[i], t, nrm, kappa, np.array([H[i]]))
            nxt = P[i + 1] if i + 1 < n else np.asarray(seg.start_mm)
            defect = max(defect, float(np.linalg.norm(pe[0] - nxt)))
        straight = ArcPiece(frozen(seg.start_mm), frozen(seg.direction), frozen(perpendicular(seg.direction)), 0.0,
                            seg.length_mm)
        # (sampled a hair below the allowed spacing: piece lengths at their bounds are multiples of 0.5 mm,
        # and a junction's 1e-8 mm continuity defect must not push a chord over TOL.axis_spacing_mm)
        ch = make_channel(blk.channel.id, seg, [*pieces, straight], TOL.axis_spacing_mm - 1e-6, origin="refined")
        return ch, defect


# ------------------------------------------------------------------------------------------------ checks
def _verify(case, channels: list[Channel], other_axes) -> list[str]:
    """verify_channels on ``channels`` together, plus their separation from the fixed ``other_axes``."""
    from .evaluate import verify_channels

    viol, _ = verify_channels(case, channels)
    sep = case.channel.separation_mm - TOL.verify_distance_mm
    for c in channels:
        for j, ax in enumerate(other_axes):
            ax = np.asarray(ax, dtype=float)
            if len(ax) >= 2:
                d = polyline_polyline_distance(np.asarray(c.axis_mm), ax)
                if d < sep:
                    viol.append(f"channel {c.id}: {d:.3f} mm from fixed axis {j}, below "
                                f"{case.channel.separation_mm} mm")
    return viol


def _grid_min(env, ch: Channel) -> float:
    return float(env.field(densify_polyline(np.asarray(ch.axis_mm), 0.1)).min())


def _usable(status: Status) -> bool:
    return status in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE, Status.ITERATION_LIMIT, Status.TIME_LIMIT)


# ------------------------------------------------------------------------------------------------ public API
def refine_channel(case, env, channel: Channel, segment: DwellSegment | None, other_axes=(), *,
                   options: RefineOptions = RefineOptions()) -> RefineResult:
    """Refine one channel with the other channels' axes fixed.

    channel : the RRT channel (pieces in travel order, the last one the straight dwell segment)
    segment : its dwell segment (or its reversal; None = read it from the channel)
    other_axes : sequence of (k, 3) float axis polylines (mm) the channel must stay ``separation_mm`` from

    Never raises for an infeasible or failed solve: the RRT channel comes back with ``replaced_by_rrt``.
    """
    t0 = time.perf_counter()
    seg = _segment_for(channel, segment)
    return _refine_one(case, env, channel, seg, other_axes, options, None, t0)


def _refine_one(case, env, channel, seg, other_axes, options, grid, t0) -> RefineResult:
    other_axes = [np.asarray(a, dtype=float) for a in other_axes]
    try:
        prog = _Program(case, env, [channel], [seg], other_axes, options, grid)
    except ValueError as exc:  # e.g. a channel without an arc before its dwell segment
        c0 = _grid_min(env, channel)
        return RefineResult(channel, Status.SOLVER_ERROR.value, f"cannot refine: {exc}; kept the RRT path", 0,
                            time.perf_counter() - t0, float("nan"), channel.length_mm, channel.length_mm, c0,
                            True, c0)
    status, reason, iters, xs, objs = prog.solve(t0 + options.time_limit_s)
    return _result(case, env, prog, 0, channel, status, reason, iters, xs, objs, other_axes, t0)


def _result(case, env, prog, b, channel, status, reason, iters, xs, objs, other_axes, t0) -> RefineResult:
    L0 = channel.length_mm
    c0 = _grid_min(env, channel)
    obj = float("nan") if objs is None else objs[b]
    if _usable(status) and prog.last_violation <= 1e-5:
        ch, defect = prog.channel_from(b, xs[b])
        viol = [f"continuity defect {defect:.2e} mm"] if defect > 1e-5 else _verify(case, [ch], other_axes)
        if not viol and prog.o.keep_length and ch.length_mm > L0:
            # (within the solver's tolerance of the length bound: the RRT path was already as short)
            reason = (f"{reason}; refined length {ch.length_mm:.7f} mm is not below the RRT's {L0:.7f} mm; kept "
                      "the RRT path")
        elif not viol:
            return RefineResult(ch, status.value, reason, iters, time.perf_counter() - t0, obj, L0, ch.length_mm,
                                _grid_min(env, ch), False, c0)
        else:
            reason = f"{reason}; refined channel failed verification ({viol[0]}); kept the RRT path"
    elif _usable(status):
        reason = f"{reason}; constraint violation {prog.last_violation:.2e}; kept the RRT path"
    else:
        reason = f"{reason}; kept the RRT path"
    return RefineResult(channel, status.value, reason, iters, time.perf_counter() - t0, obj, L0, L0, c0, True, c0)


def refine_channels(case, env, channels, segments=None, *, options: RefineOptions = RefineOptions(),
                    joint: bool = True) -> tuple[list[RefineResult], dict]:
    """Refine every channel.

    Sequential refinement refines the channels in order, each against the current version of all the others
    (so every step keeps the whole set valid). With ``joint``, one NLP with all channels and every pairwise
    separation follows, seeded (``options.joint_seed = "sequential"``) with the sequential result, which is
    then also the fallback when the joint program fails or its result does not verify; with ``"rrt"`` the
    joint program starts from the RRT paths and the sequential pass runs only as the fallback.

    channels : sequence of Channel; segments : their dwell segments (matched by ``segment_id``; None = read
    them from the channels). Returns the per-channel results (same order) and stats: ``mode`` ("joint" or
    "sequential": whose channels are returned), ``time_s``, ``status``, ``iterations`` (all programs),
    ``replaced`` (channels left on their RRT path), ``initial_length_mm`` / ``final_length_mm`` (sums),
    ``notes`` (one line per channel kept on its RRT path, and why), and per stage ``sequential_*`` /
    ``joint_*`` (``time_s``, ``iterations``, ``length_mm``, ``status``, ``reason``).

    The joint program is skipped when it would start with more than ``options.joint_max_pairs`` separation
    pairs (see there); on gyn1 it is, and the sequential result is returned.
    """
    t0 = time.perf_counter()
    channels = list(channels)
    by_id = {} if segments is None else {s.id: s for s in segments}
    segs = [_segment_for(c, by_id.get(c.segment_id)) for c in channels]
    stats: dict = {"channels": len(channels)}
    if not channels:
        return [], {**stats, "mode": "joint" if joint else "sequential", "time_s": 0.0, "status": "optimal",
                    "iterations": 0, "replaced": 0, "initial_length_mm": 0.0, "final_length_mm": 0.0,
                    "notes": []}
    # one interpolant for every program on these channels (its derivatives are built once)
    grid = _Grid(env, [np.asarray(c.axis_mm) for c in channels], options)
    use_joint = joint and len(channels) > 1
    seq = None
    if not use_joint or options.joint_seed == "sequential":
        seq = _sequential(case, env, channels, segs, options, grid, stats)
    if use_joint:
        tj = time.perf_counter()
        seeds = [r.channel for r in seq] if seq is not None else channels
        seed_rrt = [r.replaced_by_rrt for r in seq] if seq is not None else [True] * len(channels)
        results, reason, iters = _joint(case, env, seeds, seed_rrt, channels, segs, options, grid, tj)
        stats.update(joint_time_s=time.perf_counter() - tj, joint_iterations=iters)
        if results is not None:
            stats.update(joint_status=results[0].status, joint_reason=results[0].reason,
                         joint_length_mm=float(sum(r.final_length_mm for r in results)))
            return results, _stats(stats, "joint", results, t0)
        stats.update(joint_status=reason.split(":", 1)[0], joint_reason=reason)
        if seq is None:
            seq = _sequential(case, env, channels, segs, options, grid, stats)
    return seq, _stats(stats, "sequential", seq, t0)


def _sequential(case, env, channels, segs, options, grid, stats) -> list[RefineResult]:
    ts = time.perf_counter()
    results = []
    current = list(channels)
    for i in range(len(channels)):
        others = [c.axis_mm for j, c in enumerate(current) if j != i]
        r = _refine_one(case, env, channels[i], segs[i], others, options, grid, time.perf_counter())
        results.append(r)
        current[i] = r.channel
    stats.update(sequential_time_s=time.perf_counter() - ts,
                 sequential_iterations=int(sum(r.iterations for r in results)),
                 sequential_length_mm=float(sum(r.final_length_mm for r in results)))
    return results


def _joint(case, env, seeds, seed_rrt, rrt, segs, options, grid, t0):
    """The joint program from ``seeds``; returns (results, "", iterations) or (None, "status: reason",
    iterations). A channel whose joint result fails verification on its own keeps its seed (when the set then
    verifies)."""
    try:
        prog = _Program(case, env, seeds, segs, [], options, grid)
    except ValueError as exc:
        return None, f"solver_error: cannot refine: {exc}", 0
    f0, m0, _ = prog.pairs_at([b.x0 for b in prog.blocks], options.pair_reach_mm)
    if len(f0) + len(m0) > options.joint_max_pairs:
        return None, (f"skipped: the joint program would start with {len(f0) + len(m0)} separation pairs "
                      f"(> joint_max_pairs = {options.joint_max_pairs})"), 0
    status, reason, iters, xs, objs = prog.solve(t0 + options.time_limit_s)
    if not _usable(status) or prog.last_violation > 1e-5:
        return None, f"{status.value}: {reason}", iters
    built = [prog.channel_from(b, xs[b]) for b in range(len(seeds))]
    if max(d for _, d in built) > 1e-5:
        return None, f"solver_error: {reason}; continuity defect {max(d for _, d in built):.2e} mm", iters
    new = [c for c, _ in built]
    viol = _verify(case, new, [])
    # channels that fail on their own, or (with keep_length) came out longer than their seed, keep the seed
    longer = {b for b, c in enumerate(new) if options.keep_length and c.length_mm > seeds[b].length_mm}
    kept = set()
    if viol or longer:
        kept = longer | {b for b, c in enumerate(new) if _verify(case, [c], [])}
        final = [seeds[b] if b in kept else c for b, c in enumerate(new)]
        viol_final = _verify(case, final, [])
        if viol_final or (viol and not kept):
            first = (viol_final or viol)[0]
            return None, f"{status.value}: {reason}; joint result failed verification ({first})", iters
        new = final
    dt = time.perf_counter() - t0
    out = []
    for b, ch in enumerate(rrt):
        c0 = _grid_min(env, ch)
        why = reason if b not in kept else f"{reason}; joint result failed verification or was not shorter, kept " \
                                           "the seed"
        on_rrt = b in kept and seed_rrt[b]
        if on_rrt:
            why += " (the RRT path)"
        out.append(RefineResult(new[b], status.value, why, iters, dt, objs[b], ch.length_mm, new[b].length_mm,
                                _grid_min(env, new[b]), on_rrt, c0))
    return out, "", iters


def _stats(stats, mode, results, t0) -> dict:
    notes = [f"channel {r.channel.id}: refinement {r.status}; kept the RRT path ({r.reason})"
             for r in results if r.replaced_by_rrt]
    statuses = sorted({r.status for r in results})
    return {**stats, "mode": mode, "time_s": time.perf_counter() - t0,
            "status": statuses[0] if len(statuses) == 1 else ",".join(statuses),
            "iterations": int(stats.get("sequential_iterations", 0) + stats.get("joint_iterations", 0)),
            "replaced": int(sum(r.replaced_by_rrt for r in results)),
            "initial_length_mm": float(sum(r.initial_length_mm for r in results)),
            "final_length_mm": float(sum(r.final_length_mm for r in results)),
            "notes": notes}


__all__ = ["RefineOptions", "RefineResult", "refine_channel", "refine_channels"]
