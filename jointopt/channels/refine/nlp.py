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
* **Derivatives.** The interpolant is evaluated in numpy (:class:`.grid.TensorSpline`: value, gradient and
  Hessian at every moving check point, one call per iterate) and enters the SX expressions as its second-order
  expansion around the current point (``F + G.dq + dq' H dq / 2`` with ``dq = 0`` at evaluation), so CasADi's AD
  of the rest gives the exact derivatives. The derivatives of the parts that stay the same in every round (the
  objective, the blocks' own constraints, the trust regions with their centres a parameter) are built once per
  program (:meth:`ChannelNLP.assemble`); the separation pairs of a round are mapped small kernels whose
  derivatives are built once per process and scattered into the sparse Jacobian and Hessian by constant
  matrices (:mod:`.pairs`), so a round costs no symbolic differentiation.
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
from functools import lru_cache

import numpy as np

from ...constants import TOL
from ...geometry import arc_states, frozen, perpendicular
from ...records import ArcPiece, Channel, DwellSegment
from ..rrt import make_channel
from .pairs import pair_terms, pair_values, pairs_at, point_segment_distance, requirement_bound
from .grid import ClearanceGrid, casadi_module
from .options import (ENTRY_CHORD_MID_MM, INITIAL_PIECE_EPS_MM, MIN_CHORD_MM, SAMPLE_SPACING_SLACK_MM,
                      STRAIGHT_CURVATURE_PER_MM, RefineOptions)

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


def _coarse_chords(poly: np.ndarray, chord_mm: float, sag_mm: float):
    """Chords through the vertices of a polyline (k, 3), each at most ``chord_mm`` long and deviating at most
    ``sag_mm`` from the polyline between its ends (or one polyline segment), with that deviation (exact: it is
    attained at a vertex). Returns (c0 (c, 3), c1 (c, 3), sag (c,)) (read-only; cached by the polyline's
    bytes, as the sequential pass meets every axis once per channel)."""
    poly = np.ascontiguousarray(poly, dtype=float)
    return _coarse_chords_cached(poly.tobytes(), poly.shape, float(chord_mm), float(sag_mm))


@lru_cache(maxsize=512)
def _coarse_chords_cached(data: bytes, shape, chord_mm: float, sag_mm: float):
    poly = np.frombuffer(data, dtype=float).reshape(shape)
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    if len(poly) < 2 or seg.sum() <= 0:
        return frozen(np.zeros((0, 3))), frozen(np.zeros((0, 3))), frozen(np.zeros(0))
    if len(poly) == 2:  # a straight segment: split it evenly
        k = max(1, int(np.ceil(seg[0] / chord_mm)))
        f = np.linspace(0.0, 1.0, k + 1)[:, None]
        pts = poly[0] + f * (poly[1] - poly[0])
        return frozen(pts[:-1]), frozen(pts[1:]), frozen(np.zeros(k))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    c0, c1, sag = [], [], []
    i = 0
    while i < len(poly) - 1:
        j, dev = i + 1, 0.0
        while j + 1 < len(poly) and s[j + 1] - s[i] <= chord_mm:
            inner = poly[i + 1:j + 1]
            d = float(point_segment_distance(inner, np.repeat(poly[i][None], len(inner), 0),
                                                    np.repeat(poly[j + 1][None], len(inner), 0)).max())
            if d > sag_mm:
                break
            j, dev = j + 1, d
        c0.append(poly[i]), c1.append(poly[j]), sag.append(dev)
        i = j
    return frozen(np.array(c0)), frozen(np.array(c1)), frozen(np.array(sag))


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


def _arc_points(lib, P, T, U, H, frac):
    """Points and tangents at arc length frac * h along every piece (3 x n each; ``lib`` = casadi for SX,
    None for numpy arrays (3, n))."""
    k2 = (U * U).sum(axis=0) if lib is None else lib.sum1(U * U)
    xf = k2 * H ** 2 * frac ** 2
    hs = H * frac
    S, C, Cc = _horner(xf, _S_COEF), _horner(xf, _C_COEF), _horner(xf, _CC_COEF)
    if lib is None:
        return P + T * (hs * S) + U * (hs ** 2 * C), T * Cc + U * (hs * S)
    rep = lib.repmat
    return P + T * rep(hs * S, 3, 1) + U * rep(hs ** 2 * C, 3, 1), T * rep(Cc, 3, 1) + U * rep(hs * S, 3, 1)


@dataclass
class _Block:
    """One channel inside the NLP (numeric; its SX is built by :meth:`ChannelNLP.assemble`). Variables, in
    order: node positions P (3 x n), tangents T (3 x n), scaled curvature vectors W (3 x n), piece lengths H
    (1 x n), and the lifted interior check points Z (3 x n (m - 1)): lifting makes every clearance and
    separation constraint a function of a few variables, so the Hessian stays small however many separation
    pairs there are. Check points Q (3 x K, K = n m + 1): column j n + i = piece i at j h_i / m (the nodes
    P first), the last one the fixed end node."""

    channel: Channel
    segment: DwellSegment
    init: _Init
    n: int
    m: int
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    order: np.ndarray  # (K,) check-point columns in arc order (entry -> end node)
    mu: np.ndarray  # (K,) separation margin of each check point (mm)
    end_clearance_mm: float  # the planner's grid value at the fixed end node

    @property
    def K(self) -> int:
        return self.n * self.m + 1

    def numeric(self, xb):
        """Check points (K, 3), their squared sub-interval lengths s2 (K,) and those of the pieces hm2 (n,)."""
        n, m = self.n, self.m
        Q = np.vstack([xb[:3 * n].reshape(n, 3), xb[10 * n:].reshape(-1, 3), np.asarray(self.segment.start_mm)[None]])
        hm2 = (xb[9 * n:10 * n] / m) ** 2
        node_s2 = np.concatenate([hm2[:1], hm2[:-1] + hm2[1:]])
        return Q, np.concatenate([node_s2, np.tile(hm2, m - 1), hm2[-1:]]), hm2

    def point_vars(self, cols):
        """For check-point columns ``cols``: the block-local variable indices of their coordinates (c, 3) (the
        fixed end node: -1) and of the piece lengths in their s2 = (h1 / m)^2 + w2 (h2 / m)^2 (h1, h2, w2)."""
        n, m = self.n, self.m
        cols = np.asarray(cols, dtype=np.int64)
        node, inner = cols < n, (cols >= n) & (cols < n * m)
        q = np.where(node, 3 * cols, 10 * n + 3 * (cols - n))[:, None] + np.arange(3)
        q[cols == n * m] = -1
        piece = np.where(node, cols, np.where(inner, (cols - n) % n, n - 1))
        first = node & (cols >= 1)  # a node after the first: the pieces before and after it
        h1 = 9 * n + np.where(first, cols - 1, piece)
        h2 = 9 * n + piece
        return q, h1, h2, first.astype(float)


@dataclass
class Assembly:
    """The parts of a program that stay the same in every round (built once by :meth:`ChannelNLP.assemble`):
    SX functions of (x, trust centres p, interpolant values ip, their points qs[, multipliers]), and the MX
    expressions that feed them (``ip`` from the numpy interpolant at ``qs``, a selection of ``x``).

    Constraint order of every round's NLP: the blocks' own constraints (``n_own``), one trust-region
    constraint per node (``n_tr``), then the round's separation pairs."""

    fns: dict  # SX functions: f, grad_f, g, jac_g, hess (own + trust-region constraints)
    xm: object  # MX symbols: variables and trust centres
    pm: object
    args: tuple  # MX (x, p, ip, qs, constants) for the SX functions
    args0: tuple  # ... with the interpolant's derivatives zero (values: f and g)
    lbg_own: np.ndarray
    ubg_own: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    n_tr: int
    constants: np.ndarray  # the blocks' constants (ChannelNLP.block_constants)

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
        self.R_clear = env.clearance_mm + self.grid.margin_mm + options.extra_clearance_mm
        self.blocks = [self._block(c, s, init) for c, s, init in zip(channels, segments, self.inits)]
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
        self.x_offsets = np.cumsum([0] + [len(b.x0) for b in self.blocks])

    @property
    def x0(self) -> list[np.ndarray]:
        """The initial guess of every block (the seeds exactly)."""
        return [blk.x0 for blk in self.blocks]

    @property
    def n_nodes(self) -> int:
        """Moving nodes in all blocks (one trust-region constraint each)."""
        return int(sum(blk.n for blk in self.blocks))

    # -- one channel -----------------------------------------------------------------------------------
    def _block(self, channel: Channel, seg: DwellSegment, init: _Init) -> _Block:
        o, kmax = self.o, self.kmax
        n, m = init.n, o.checks_per_piece
        # initial guess: the RRT path exactly; the lifted points from the arcs
        W0 = init.U / kmax
        P0, T0, U0, H0 = init.P.T, init.T.T, kmax * W0.T, init.H
        z0 = (np.hstack([_arc_points(None, P0, T0, U0, H0, j / m)[0] for j in range(1, m)]) if m > 1
              else np.zeros((3, 0)))
        x0 = np.concatenate([init.P.ravel(), init.T.ravel(), W0.ravel(), init.H, z0.T.ravel()])
        h_lo = np.minimum(o.min_piece_length_mm, init.H)
        h_hi = np.maximum(o.max_piece_length_mm, init.H)
        nz = n * (m - 1)
        gr = self.grid
        lbx = np.concatenate([np.tile(gr.pos_lo, n), np.full(6 * n, -1.0), h_lo, np.tile(gr.valid_lo, nz)])
        ubx = np.concatenate([np.tile(gr.pos_hi, n), np.full(6 * n, 1.0), h_hi, np.tile(gr.valid_hi, nz)])
        x0 = np.clip(x0, lbx, ubx)
        # arc order of the check points, and the separation margin of each (none on the last piece, next to the
        # fixed dwell segment, so an RRT path that is tight there stays feasible)
        K = n * m + 1
        order = np.array([j * n + i for i in range(n) for j in range(m)] + [n * m])
        mu = np.full(K, o.separation_margin_mm)
        mu[order[(n - 1) * m:]] = 0.0
        end_clr = float(self.env.field(np.asarray(seg.start_mm, dtype=float)[None])[0])
        return _Block(channel, seg, init, n, m, x0, lbx, ubx, order, mu, end_clr)

    def block_constants(self, blk: _Block) -> np.ndarray:
        """The channel's constants in its SX (a parameter, so that the derivative functions of one shape of
        program serve every channel of that shape): the end node (3), its direction (3), the planner's
        clearance there (1) and the initial sub-intervals of the check points (K)."""
        return np.concatenate([np.asarray(blk.segment.start_mm, dtype=float),
                               np.asarray(blk.segment.direction, dtype=float), [blk.end_clearance_mm],
                               np.tile(blk.init.H / blk.m, blk.m), [0.0]])

    def _block_key(self, blk: _Block) -> tuple:
        """What the structure of a block's SX depends on besides its constants (:meth:`block_constants`)."""
        h0 = min(self.o.min_piece_length_mm, float(blk.init.H[0]))
        return blk.n, blk.m, bool(h0 >= 2 * ENTRY_CHORD_MID_MM)

    def _block_sx(self, blk: _Block, ip, qs, cst):
        """The SX of one block: its variables, constraints (with bounds) and objective share. ``ip`` / ``qs``:
        the interpolant's value, gradient and Hessian (1 + 3 + 6 rows) at the points ``qs`` (3 rows), one
        column per moving check point, parameters of the expansion that stands for the interpolant; ``cst``
        the block's constants (:meth:`block_constants`)."""
        ca, o = self.ca, self.o
        n, m, init = blk.n, blk.m, blk.init
        kmax = self.kmax
        P = ca.SX.sym("p", 3, n)
        T = ca.SX.sym("t", 3, n)
        W = ca.SX.sym("w", 3, n)
        H = ca.SX.sym("h", 1, n)
        Z = ca.SX.sym("z", 3, n * (m - 1))
        x = ca.vertcat(ca.vec(P), ca.vec(T), ca.vec(W), ca.vec(H), ca.vec(Z))
        U = kmax * W
        k2 = ca.sum1(U * U)  # 1 x n
        interior = (ca.horzcat(*[_arc_points(ca, P, T, U, H, j / m)[0] for j in range(1, m)]) if m > 1
                    else ca.SX(3, 0))
        h_lo = np.minimum(o.min_piece_length_mm, init.H)
        g, lbg, ubg = [], [], []

        def add(expr, lo, hi):
            expr = ca.vec(expr)
            g.append(expr)
            lbg.append(np.broadcast_to(np.asarray(lo, dtype=float), (expr.shape[0],)).copy())
            ubg.append(np.broadcast_to(np.asarray(hi, dtype=float), (expr.shape[0],)).copy())

        p_end, t_end = _arc_points(ca, P, T, U, H, 1.0)
        start, direction, end_clearance, ds0 = cst[0:3], cst[3:6], cst[6], cst[7:].T
        P_next = ca.horzcat(P[:, 1:], start) if n > 1 else start
        T_next = ca.horzcat(T[:, 1:], direction) if n > 1 else direction
        add(p_end - P_next, 0.0, 0.0)  # exact arc update, positions
        add(t_end - T_next, 0.0, 0.0)  # ... and tangents
        add(ca.sum1(W * T), 0.0, 0.0)  # u perpendicular to t
        add(ca.sum1(W * W), -np.inf, 1.0)  # |u| <= kappa_max
        if m > 1:
            add(Z - interior, 0.0, 0.0)  # the lifted check points
        hm2 = (H / m) ** 2
        node_s2 = ca.horzcat(hm2[0], hm2[:-1] + hm2[1:]) if n > 1 else hm2
        Q = ca.horzcat(P, Z, start)
        s2 = ca.horzcat(node_s2, *([hm2] * (m - 1)), hm2[n - 1])
        K = blk.K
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
        # clearance: the interpolant at the moving check points (its second-order expansion around qs, exact
        # with its derivatives at qs = Q); the fixed end node takes the planner's own (trilinear) value, which
        # the RRT checked, so the interpolants' difference cannot make it infeasible
        dq = Q[:, :K - 1] - qs
        Hs = ip[4:10, :]
        quad = (Hs[0, :] * dq[0, :] ** 2 + Hs[3, :] * dq[1, :] ** 2 + Hs[5, :] * dq[2, :] ** 2
                + 2 * (Hs[1, :] * dq[0, :] * dq[1, :] + Hs[2, :] * dq[0, :] * dq[2, :] + Hs[4, :] * dq[1, :] * dq[2, :]))
        fhat = ip[0, :] + ca.sum1(ip[1:4, :] * dq) + 0.5 * quad
        f = ca.horzcat(fhat, end_clearance)
        add(f - ca.sqrt(self.R_clear ** 2 + s2 / 4.0) - sag, 0.0, np.inf)
        J = ca.sum2(H) + o.bend_weight_mm2 * ca.sum2(k2 * H)
        if n > 1 and o.length_regularization_per_mm > 0:
            J = J + o.length_regularization_per_mm * ca.sumsqr(H[1:] - H[:-1])
        if o.clearance_weight > 0:  # (ds0: the initial sub-intervals, constants)
            a = f - self.R_clear
            cap, eps = o.clearance_cap_mm, o.clearance_smooth_mm
            smin = 0.5 * (a + cap - ca.sqrt((a - cap) ** 2 + eps ** 2))
            J = J - o.clearance_weight * ca.mtimes(smin, ds0.T)
        return x, P, g, lbg, ubg, J

    # -- separation (see .pairs) -----------------------------------------------------------------------
    def _numeric(self, xs):
        out = [blk.numeric(x) for blk, x in zip(self.blocks, xs)]
        return [q for q, _, _ in out], [s for _, s, _ in out], [h for _, _, h in out]

    def _req_bound(self) -> float:
        return requirement_bound(self)

    def pairs_at(self, xs, extra: float):
        """Trust regions and the separation pairs near ``xs`` (:func:`.pairs.pairs_at`)."""
        return pairs_at(self, xs, extra)

    def pair_values(self, xs, fixed, moving) -> np.ndarray:
        """The separation constraints ``fixed`` + ``moving`` evaluated at ``xs`` (>= 0: satisfied)."""
        return pair_values(self, xs, fixed, moving)

    # -- the program ------------------------------------------------------------------------------------
    def moving_point_index(self) -> np.ndarray:
        """Indices into x of the moving check points' coordinates (every block's K - 1 points, point after
        point): the interpolant's input."""
        out = []
        for blk, off in zip(self.blocks, self.x_offsets):
            q, _, _, _ = blk.point_vars(np.arange(blk.K - 1))
            out.append(off + q.ravel())
        return np.concatenate(out)

    def assemble(self) -> Assembly:
        """All variables, the objective, the blocks' own constraints, the trust-region constraints
        ``|p_i - c_i|^2 <= r_i^2`` on every node (the centres ``c`` a parameter) and the derivative functions of
        the parts that stay the same in every round (one channel: shared by the programs of one shape through
        the grid's cache, the channel's constants a parameter)."""
        ca = self.ca
        n_pts = [blk.K - 1 for blk in self.blocks]
        N = int(sum(n_pts))
        ip = ca.SX.sym("ip", 10 * N)
        qs = ca.SX.sym("qs", 3 * N)
        csts = [self.block_constants(blk) for blk in self.blocks]
        cst = ca.SX.sym("cst", int(sum(len(c) for c in csts)))
        F, G, H6, Qs = ip[:N].T, ip[N:4 * N].reshape((3, N)), ip[4 * N:].reshape((6, N)), qs.reshape((3, N))
        ipm = ca.vertcat(F, G, H6)
        xs, g_own, lbg, ubg, g_tr, shares = [], [], [], [], [], []
        c_par = ca.SX.sym("c", 3 * self.n_nodes)
        off, poff, coff = 0, 0, 0
        for blk, k, cb in zip(self.blocks, n_pts, csts):
            x, P, g, lo, hi, Jb = self._block_sx(blk, ipm[:, off:off + k], Qs[:, off:off + k],
                                                 cst[coff:coff + len(cb)])
            xs.append(x), g_own.extend(g), lbg.extend(lo), ubg.extend(hi), shares.append(Jb)
            g_tr.append(ca.vec(ca.sum1((P - c_par[poff:poff + 3 * blk.n].reshape((3, blk.n))) ** 2)))
            off += k
            poff += 3 * blk.n
            coff += len(cb)
        entry = self.case.entry
        key = (tuple(self._block_key(b) for b in self.blocks), self.o, self.kmax, self.R_clear,
               tuple(np.asarray(entry.center_mm, dtype=float)), tuple(np.asarray(entry.inward, dtype=float)),
               float(entry.radius_mm), float(self.case.channel.max_entry_angle_deg))
        fns = self.grid.programs.get(key) if len(self.blocks) == 1 else None
        if fns is None:
            x = ca.vertcat(*xs)
            J = shares[0]
            for Jb in shares[1:]:
                J = J + Jb
            g = ca.vertcat(*g_own, *g_tr)
            lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", g.shape[0])
            Hl = ca.triu(ca.hessian(lam_f * J + ca.dot(lam_g, g), x)[0])
            a = [x, c_par, ip, qs, cst]
            fns = {"f": ca.Function("f", a, [J]), "grad_f": ca.Function("grad_f", a, [J, ca.gradient(J, x)]),
                   "g": ca.Function("g", a, [g]), "jac_g": ca.Function("jac_g", a, [g, ca.jacobian(g, x)]),
                   "hess": ca.Function("hess_own", a + [lam_f, lam_g], [Hl]),
                   "shares": ca.Function("shares", a, [ca.vertcat(*shares)])}
            if len(self.blocks) == 1:
                self.grid.programs[key] = fns
        nx = int(self.x_offsets[-1])
        xm, pm = ca.MX.sym("x", nx), ca.MX.sym("p", c_par.shape[0])
        qm = xm[self.moving_point_index().tolist()]
        ipv = self.grid.callback(N)(qm)
        ipv0 = self.grid.callback(N, derivatives=False)(qm)  # (f and g: values only)
        cm = ca.DM(np.concatenate(csts))
        lbx = np.concatenate([b.lbx for b in self.blocks])
        ubx = np.concatenate([b.ubx for b in self.blocks])
        return Assembly(fns, xm, pm, (xm, pm, ipv, qm, cm), (xm, pm, ipv0, qm, cm), np.concatenate(lbg),
                        np.concatenate(ubg), lbx, ubx, self.n_nodes, np.concatenate(csts))

    def round_problem(self, asm: Assembly, fixed, moving):
        """The NLP of a round with the separation pairs ``fixed`` + ``moving`` (see :meth:`pairs_at`): returns
        (nlp dict, derivative functions for ``nlpsol``, the pairs' keys in constraint order)."""
        ca = self.ca
        fns, xm, pm = asm.fns, asm.xm, asm.pm
        g_p, J_p, hess_p, keep = pair_terms(self, fixed, moving, xm)
        self._round_callbacks = keep  # (CasADi calls them while this round's solver lives)
        keys = [("f",) + p for p in fixed] + [("m",) + p for p in moving]
        n_base = asm.n_own + asm.n_tr
        lfm, lgm = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_base + len(keys))
        g_o, J_o = fns["jac_g"](*asm.args)
        f_o, gr = fns["grad_f"](*asm.args)
        H = fns["hess"](*asm.args, lfm, lgm[:n_base])
        if keys:
            H = H + hess_p(lgm[n_base:])
        funcs = {"grad_f": ca.Function("grad_f", [xm, pm], [f_o, gr], ["x", "p"], ["f", "grad_f_x"]),
                 "jac_g": ca.Function("jac_g", [xm, pm], [ca.vertcat(g_o, g_p), ca.vertcat(J_o, J_p)], ["x", "p"],
                                      ["g", "jac_g_x"]),
                 "hess_lag": ca.Function("hess_lag", [xm, pm, lfm, lgm], [H], ["x", "p", "lam_f", "lam_g"],
                                         ["triu_hess_gamma_x_x"])}
        nlp = {"x": xm, "p": pm, "f": fns["f"](*asm.args0), "g": ca.vertcat(fns["g"](*asm.args0), g_p)}
        return nlp, funcs, keys

    def centres(self, xs) -> np.ndarray:
        """The trust-region centre parameter at the blocks' points ``xs``: their node positions."""
        return np.concatenate([xb[:3 * blk.n] for blk, xb in zip(self.blocks, xs)])

    def split(self, xv: np.ndarray) -> list[np.ndarray]:
        """The column of all variables split into the blocks' points."""
        return list(np.split(xv, self.x_offsets[1:-1]))

    def objectives(self, asm: Assembly, xs) -> list[float]:
        """Each block's share of the objective at ``xs``."""
        xv = np.concatenate(xs)
        q = xv[self.moving_point_index()]
        F, G, H6 = self.grid.fgh(q.reshape(-1, 3))
        ip = np.concatenate([F, G.ravel(), H6.ravel()])
        return [float(v) for v in np.asarray(asm.fns["shares"](xv, np.zeros(3 * self.n_nodes), ip, q,
                                                                  asm.constants)).ravel()]

    def channel_from(self, b: int, xv: np.ndarray) -> tuple[Channel, float]:
        """Exact arc pieces of block b at xv, as a Channel; and the largest continuity defect (mm)."""
        blk = self.blocks[b]
        n = blk.n
        P = xv[:3 * n].reshape(n, 3)
        T = xv[3 * n:6 * n].reshape(n, 3)
        U = xv[6 * n:9 * n].reshape(n, 3) * self.kmax
        H = xv[9 * n:10 * n]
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
