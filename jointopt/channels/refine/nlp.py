"""The refinement NLP (CasADi SX): per-channel blocks, the clearance interpolant, variables, constraints,
separation pairs and the hand-assembled Hessian. The trust-region rounds that solve it are in :mod:`.rounds`.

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
  at ``s = 0`` and at ``s = 0.25 mm`` (``ENTRY_CHORD_MID_MM``) inside the entry cone. ``verify`` measures the
  entry angle on the first axis chord (<= 0.5 mm), whose direction is the arc's tangent at the chord midpoint
  (``s <= 0.25 mm``); the cone is geodesically convex, so both end tangents inside it keep that chord inside it.
* **Check points.** Each piece is checked at ``m = checks_per_piece`` points (its start node and
  ``m - 1`` interior points at ``j h / m``), plus the fixed end node: consecutive check points are
  ``s = h / m`` apart along the arc. The interior points are *lifted* (variables tied to the arc by
  equalities), so each clearance and separation constraint depends on a handful of variables.
* **Clearance** through an interpolant of the planner's clearance grid restricted to a box around the
  channel(s) (:class:`.grid.ClearanceGrid`); node positions are bounded to that box minus one cell + 0.5 mm and the
  lifted points to the interpolant's valid part. Default ``interpolation="cubic"``: ``casadi.Function.bspline``
  of degree 3 whose coefficients are the grid values (a C2 smoothing that reproduces linear fields; no fit, so
  it builds in milliseconds); its margin is its largest over-estimate of the exact wall distance at 4 000
  sample points of the box (x 1.25, as the planner does for its grid), at least the grid's error, plus the
  case's extra margin. ``"linear"`` is CasADi's trilinear interpolant, identical to the planner's lookup (and
  its margin); on gyn1 its kinks made IPOPT cycle to the iteration limit. With ``R = clearance_mm + margin +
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
  channels is constrained one way. Pairs are found with KD-trees (:meth:`ChannelNLP.pairs_at`); which pairs
  enter a round is the rounds loop's business.
* **Trust regions.** ``|p_i - c_i|^2 <= r_i^2`` on every node, the centres ``c`` a parameter of the NLP (set
  by the rounds loop to each round's start).
* **Derivatives.** The derivatives of the parts that stay fixed are built once per program
  (:meth:`ChannelNLP.assemble`); a round adds those of its trust-region and separation constraints
  (:meth:`ChannelNLP.round_problem`). The Lagrangian's Hessian is assembled by hand for the interpolant (one
  3 x 3 block per check point from one mapped value/gradient/Hessian call; CasADi's AD through a mapped
  interpolant cost ~0.25 s per Hessian on gyn1) and by AD for the rest.
* **Objective** (per channel): ``sum h_i + w_bend sum |u_i|^2 h_i - w_clear sum_k ds_k smin(clearance_k - R,
  cap) + w_h sum (h_{i+1} - h_i)^2`` -- length (mm), bending energy (``w_bend`` in mm^2: a 90 degree turn at
  r_min costs ``w_bend * pi / (2 r_min)`` = 1.6 mm of length), a reward for clearance above the minimum,
  smoothly capped at ``cap`` (``ds_k`` = the *initial* sub-interval lengths, so the reward cannot pay for
  extra length; at most ``w_clear * cap`` = 0.05 mm per mm of channel), and a tiny regulariser that removes
  the degeneracy of splitting a straight stretch between pieces. With ``keep_length`` the length may not
  exceed the seed's.

A solution is rebuilt (:meth:`ChannelNLP.channel_from`) as exact :class:`ArcPiece` records (curvature
``|u_i|``, normal ``u_i / |u_i|``, straight at or below ``STRAIGHT_CURVATURE_PER_MM``) plus the unchanged
dwell segment, sampled by :func:`make_channel`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ...constants import TOL
from ...geometry import arc_states, frozen, perpendicular
from ...records import ArcPiece, Channel, DwellSegment
from ..rrt import make_channel
from .grid import ClearanceGrid, casadi_module
from .options import (ENTRY_CHORD_MID_MM, INITIAL_PIECE_EPS_MM, MIN_CHORD_MM, OUT_CHORD_MM, SAMPLE_SPACING_SLACK_MM,
                      STRAIGHT_CURVATURE_PER_MM, TRUST_RADIUS_CAP_MM, RefineOptions)

_N_SERIES = 9
_S_COEF = [(-1) ** k / math.factorial(2 * k + 1) for k in range(_N_SERIES)]  # sin(sqrt x) / sqrt x
_C_COEF = [(-1) ** k / math.factorial(2 * k + 2) for k in range(_N_SERIES)]  # (1 - cos sqrt x) / x
_CC_COEF = [(-1) ** k / math.factorial(2 * k) for k in range(_N_SERIES)]  # cos sqrt x


def _horner(x, coef):
    """The polynomial sum_k coef[k] x^k (Horner's scheme; x numeric or SX)."""
    r = coef[-1]
    for c in reversed(coef[:-1]):
        r = r * x + c
    return r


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
        if pc.length_mm <= INITIAL_PIECE_EPS_MM:
            continue
        k = max(1, int(np.ceil(pc.length_mm / piece_length_mm - INITIAL_PIECE_EPS_MM)))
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
    hess_info: dict  # what _hess_own needs: the objective and clearance parts without the interpolant


@dataclass
class Assembly:
    """The parts of a program that stay the same in every round (built once by :meth:`ChannelNLP.assemble`).

    Constraint order of every round's NLP: the blocks' own constraints (``n_own``), one trust-region
    constraint per node (``n_tr``), then the round's separation pairs."""

    x: object  # SX column of all variables (the blocks' in order)
    c_par: object  # SX parameter: the trust-region centres (3 per node)
    g_tr: list  # SX trust-region constraints |p_i - c_i|^2, one column per block
    derivs: dict  # derivative functions of the fixed parts (grad_f, jac_own, hess_own, f, g_own)
    lbg_own: np.ndarray
    ubg_own: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray

    @property
    def n_own(self) -> int:
        return len(self.lbg_own)


class ChannelNLP:
    """The NLP of one program: one block per channel (:class:`_Block`), the fixed chords (other channels'
    axes, and in a joint program the dwell segments) for separation, the separation pairs near a point, and
    the CasADi functions IPOPT needs. Built from seeds; solved by :func:`jointopt.channels.refine.rounds.solve`.

    channels : the seeds (RRT channels, or the sequential result in the joint program)
    segments : their dwell segments, in the channels' travel direction
    fixed_polylines : (k, 3) float axis polylines (mm) every channel must stay ``separation_mm`` from
    grid : a :class:`ClearanceGrid` shared between programs (None = build one around the seeds)
    """

    def __init__(self, case, env, channels, segments, fixed_polylines, options: RefineOptions, grid=None):
        self.ca = casadi_module()
        self.case, self.env, self.o = case, env, options
        ch = case.channel
        self.kmax = (1.0 - options.curvature_safety) / ch.min_bend_radius_mm
        self.D_sep = float(env.separation_mm)  # (the margin is per check point: mu)
        self.inits = [_initial_guess(c, options.piece_length_mm) for c in channels]
        self.extra_ipopt: dict = {}  # IPOPT options merged last (debugging, e.g. print_level)
        self.grid = grid if grid is not None else ClearanceGrid(env, [i.P for i in self.inits], options)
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
            keep = np.linalg.norm(c1 - c0, axis=1) > MIN_CHORD_MM  # (repeated vertices)
            c0, c1, sg = c0[keep], c1[keep], sg[keep]
            F0.append(c0), F1.append(c1), Fsag.append(sg), Fown.append(np.full(len(sg), owner))
        self.F0 = np.vstack(F0) if F0 else np.zeros((0, 3))
        self.F1 = np.vstack(F1) if F1 else np.zeros((0, 3))
        self.Fsag = np.concatenate(Fsag) if Fsag else np.zeros(0)
        self.Fown = np.concatenate(Fown) if Fown else np.zeros(0, dtype=int)

    @property
    def x0(self) -> list[np.ndarray]:
        """The initial guess of every block (the seeds exactly)."""
        return [blk.x0 for blk in self.blocks]

    @property
    def n_nodes(self) -> int:
        """Moving nodes in all blocks (one trust-region constraint each)."""
        return int(sum(blk.n for blk in self.blocks))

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
        sig = ENTRY_CHORD_MID_MM if h_lo[0] >= 2 * ENTRY_CHORD_MID_MM else H[0] / 2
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
        sag = (s2 + OUT_CHORD_MM ** 2) * self.kmax / 8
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
            tr = np.minimum(tr, TRUST_RADIUS_CAP_MM)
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
        out_sag = OUT_CHORD_MM ** 2 * kq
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
        out_sag = OUT_CHORD_MM ** 2 * kq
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


    # -- the program ------------------------------------------------------------------------------------
    def assemble(self) -> Assembly:
        """All variables, the objective, the blocks' own constraints, the trust-region constraints
        ``|p_i - c_i|^2 <= r_i^2`` on every node (the centres ``c`` a parameter) and the derivative functions of
        the parts that stay the same in every round."""
        ca = self.ca
        x = ca.vertcat(*[blk.x for blk in self.blocks])
        J = self.blocks[0].J
        for blk in self.blocks[1:]:
            J = J + blk.J
        g_own = [e for blk in self.blocks for e in blk.g]
        lbg_own = np.concatenate([a for blk in self.blocks for a in blk.lbg])
        ubg_own = np.concatenate([a for blk in self.blocks for a in blk.ubg])
        lbx = np.concatenate([b.lbx for b in self.blocks])
        ubx = np.concatenate([b.ubx for b in self.blocks])
        c_par = ca.SX.sym("c", int(sum(3 * blk.n for blk in self.blocks)))
        g_tr, off = [], 0
        for blk in self.blocks:
            Pb = blk.x[:3 * blk.n].reshape((3, blk.n))
            g_tr.append(ca.vec(ca.sum1((Pb - c_par[off:off + 3 * blk.n].reshape((3, blk.n))) ** 2)))
            off += 3 * blk.n
        derivs = self._derivatives(x, c_par, ca.vertcat(*g_own), J)
        return Assembly(x, c_par, g_tr, derivs, lbg_own, ubg_own, lbx, ubx)

    def round_problem(self, asm: Assembly, fixed, moving):
        """The NLP of a round with the separation pairs ``fixed`` + ``moving`` (see :meth:`pairs_at`): returns
        (nlp dict, derivative functions for ``nlpsol``, the pairs' keys in constraint order)."""
        ca = self.ca
        g_pairs = self._pair_constraints(fixed, moving)
        keys = [("f",) + p for p in fixed] + [("m",) + p for p in moving]
        nlp, funcs = self._round_nlp(asm.x, asm.c_par, asm.derivs, ca.vertcat(*asm.g_tr, *g_pairs))
        return nlp, funcs, keys

    def centres(self, xs) -> np.ndarray:
        """The trust-region centre parameter at the blocks' points ``xs``: their node positions."""
        return np.concatenate([xb[:3 * blk.n] for blk, xb in zip(self.blocks, xs)])

    def split(self, xv: np.ndarray) -> list[np.ndarray]:
        """The column of all variables split into the blocks' points."""
        return list(np.split(xv, np.cumsum([len(b.x0) for b in self.blocks])[:-1]))

    def objectives(self, xs) -> list[float]:
        """Each block's share of the objective at ``xs``."""
        return [float(blk.j_fn(xb)) for blk, xb in zip(self.blocks, xs)]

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
            nrm = u / k if k > STRAIGHT_CURVATURE_PER_MM else perpendicular(t)
            if k <= STRAIGHT_CURVATURE_PER_MM:
                kappa = 0.0
            pieces.append(ArcPiece(frozen(P[i]), frozen(t), frozen(nrm), float(kappa), float(H[i])))
            pe, _ = arc_states(P[i], t, nrm, kappa, np.array([H[i]]))
            nxt = P[i + 1] if i + 1 < n else np.asarray(seg.start_mm)
            defect = max(defect, float(np.linalg.norm(pe[0] - nxt)))
        straight = ArcPiece(frozen(seg.start_mm), frozen(seg.direction), frozen(perpendicular(seg.direction)), 0.0,
                            seg.length_mm)
        # (sampled a hair below the allowed spacing: piece lengths at their bounds are multiples of 0.5 mm,
        # and a junction's 1e-8 mm continuity defect must not push a chord over TOL.axis_spacing_mm)
        ch = make_channel(blk.channel.id, seg, [*pieces, straight], TOL.axis_spacing_mm - SAMPLE_SPACING_SLACK_MM,
                          origin="refined")
        return ch, defect

