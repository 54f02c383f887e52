"""Separation pairs of the refinement NLP (:mod:`.nlp`): which check points and chords form a pair near a point,
the pairs' values, and their constraints with derivatives for a round.

A pair's constraint is a small kernel of a handful of variables (a check point, the piece lengths in its
sub-interval, and for a pair of moving channels the other channel's chord and piece length), evaluated with
its gradient and Hessian by compiled code (:func:`.kernels.pairs_eval`) for all the round's pairs at once and
scattered into the round's sparse Jacobian and Hessian (:func:`pair_terms`): no symbolic work per round.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .grid import casadi_module, numeric_function
from .kernels import FIXED_TRI, MOVING_TRI, pairs_eval, scatter_add
from .options import OUT_CHORD_MM, TRUST_RADIUS_CAP_MM

#: kernel variables: a fixed pair's check point (3) and its sub-interval's piece lengths (h1, h2); a moving pair
#: adds the other channel's chord ends (3 + 3) and the piece length of that chord (hb)
_N_FIXED, _N_MOVING = 5, 12


def point_segment_distance(p, a, b) -> np.ndarray:
    """Distance of points p (k, 3) to segments [a, b] (k, 3) row by row."""
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    lam = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - a - lam[:, None] * ab, axis=1)


def requirement_bound(nlp) -> float:
    """An upper bound on any separation requirement (mm)."""
    o = nlp.o
    s2 = 2 * (o.max_piece_length_mm / o.checks_per_piece) ** 2  # (a node: two sub-intervals)
    sag = (s2 + OUT_CHORD_MM ** 2) * nlp.kmax / 8
    return float(np.sqrt((nlp.D_sep + o.separation_margin_mm + 2 * sag + nlp.Fsag.max(initial=0.0)) ** 2 + s2 / 2))


def pairs_at(nlp, xs, extra: float):
    """Trust regions and the separation pairs near ``xs``.

    Each node gets the trust radius ``max(trust_region_mm, (d - R - 2 b) / 2)`` with ``d`` a lower bound on
    the distance of its pieces' check points to the other channels, ``R`` the largest separation
    requirement and ``b`` the largest change of an arc's bulge: nodes far from everything may move far,
    without meeting anything. A check point and a fixed chord (a check point of another channel) form a
    pair when they are within ``R + b + extra`` (``R + 2 b + extra``). Returns (fixed pairs ``(block, column,
    chord)``, moving pairs ``(block, column, other block, chord of its arc order)``, per-block node trust radii
    (n,))."""
    qs, _, _ = nlp._numeric(xs)
    o = nlp.o
    R = requirement_bound(nlp)
    # an interior check point moves at most as far as its piece's nodes plus the change of the arc's
    # bulge (<= h_max^2 kappa_max / 8); a pair of them twice that
    b2 = 2 * o.max_piece_length_mm ** 2 * nlp.kmax / 8
    nb = len(qs)
    F0, F1, Fown = nlp.F0, nlp.F1, nlp.Fown
    fhalf = 0.5 * np.linalg.norm(F1 - F0, axis=1)
    fmid = 0.5 * (F0 + F1)
    trees = [cKDTree(q) for q in qs]
    # lower bound on each check point's distance to anything of the other channels
    dlow = []
    for a, q in enumerate(qs):
        d = np.full(len(q), np.inf)
        other = Fown != a
        if other.any():
            dd, _ = cKDTree(fmid[other]).query(q)
            d = np.minimum(d, dd - fhalf[other].max())
        for bb in range(nb):
            if bb != a:
                d = np.minimum(d, trees[bb].query(q)[0])
        dlow.append(d)
    trusts = []
    for blk, d in zip(nlp.blocks, dlow):
        n, m = blk.n, blk.m
        piece = np.append(np.tile(np.arange(n), m), n - 1)  # piece of each check-point column
        dp = np.full(n, np.inf)
        np.minimum.at(dp, piece, d)
        np.minimum.at(dp, np.arange(n - 1), d[1:n])  # each piece also ends at the next node
        dn = np.minimum(dp, np.concatenate([[np.inf], dp[:-1]]))  # node j: pieces j - 1 and j
        tr = np.maximum(o.trust_region_mm, np.where(np.isfinite(dn), (dn - R - b2) / 2, np.inf))
        trusts.append(np.minimum(tr, TRUST_RADIUS_CAP_MM))
    fixed, moving = [], []
    if len(F0):
        tree = cKDTree(fmid)
        for a, q in enumerate(qs):
            lim = R + b2 / 2 + extra  # (the end node is fixed)
            cand = tree.query_ball_point(q[:-1], lim + fhalf.max())
            kk = np.repeat(np.arange(len(cand)), [len(c) for c in cand])
            ff = np.fromiter((f for c in cand for f in c), dtype=int, count=len(kk))
            keep = Fown[ff] != a
            kk, ff = kk[keep], ff[keep]
            d = point_segment_distance(q[kk], F0[ff], F1[ff])
            keep = d <= lim
            order = np.lexsort((ff[keep], kk[keep]))
            fixed += [(a, int(k), int(f)) for k, f in zip(kk[keep][order], ff[keep][order])]
    for a in range(nb):
        for bb in range(a + 1, nb):
            B = nlp.blocks[bb]
            c0, c1 = qs[bb][B.order[:-1]], qs[bb][B.order[1:]]
            half = 0.5 * np.linalg.norm(c1 - c0, axis=1)
            lim = R + b2 + extra
            cand = cKDTree(0.5 * (c0 + c1)).query_ball_point(qs[a], lim + half.max())
            kk = np.repeat(np.arange(len(cand)), [len(c) for c in cand])
            tt = np.fromiter((t for c in cand for t in sorted(c)), dtype=int, count=len(kk))
            d = point_segment_distance(qs[a][kk], c0[tt], c1[tt])
            keep = d <= lim
            moving += [(a, int(k), bb, int(t)) for k, t in zip(kk[keep], tt[keep])]
    return fixed, moving, trusts


def _requirements(nlp, fixed, moving):
    """Per pair: the constant part of the requirement (D + mu + the sagittas that do not vary) (mm)."""
    out_sag = OUT_CHORD_MM ** 2 * nlp.kmax / 8
    blocks = nlp.blocks
    bf = np.array([nlp.D_sep + blocks[a].mu[k] + out_sag + nlp.Fsag[f] for a, k, f in fixed])
    bm = np.array([nlp.D_sep + min(blocks[a].mu[k], blocks[b].mu[blocks[b].order[t + 1]]) + 2 * out_sag
                   for a, k, b, t in moving])
    return bf, bm


def pair_values(nlp, xs, fixed, moving) -> np.ndarray:
    """The separation constraints ``fixed`` + ``moving`` evaluated at ``xs`` (>= 0: satisfied)."""
    qs, s2, hm2 = nlp._numeric(xs)
    kq = nlp.kmax / 8
    bf, bm = _requirements(nlp, fixed, moving)
    out = []
    if fixed:
        a, k, f = (np.array(v) for v in zip(*fixed))
        p = np.array([qs[i][j] for i, j in zip(a, k)])
        sa = np.array([s2[i][j] for i, j in zip(a, k)])
        d = point_segment_distance(p, nlp.F0[f], nlp.F1[f])
        out.append(d * d - ((bf + sa * kq) ** 2 + sa / 4))
    if moving:
        blocks = nlp.blocks
        p = np.array([qs[a][k] for a, k, _, _ in moving])
        c0 = np.array([qs[b][blocks[b].order[t]] for _, _, b, t in moving])
        c1 = np.array([qs[b][blocks[b].order[t + 1]] for _, _, b, t in moving])
        sa = np.array([s2[a][k] for a, k, _, _ in moving])
        sb = np.array([hm2[b][t // blocks[b].m] for _, _, b, t in moving])
        d = point_segment_distance(p, c0, c1)
        out.append(d * d - ((bm + (sa + sb) * kq) ** 2 + sa / 4))
    return np.concatenate(out) if out else np.zeros(0)


# ------------------------------------------------------------------------------------------------ a round's terms
def _pair_inputs(nlp, fixed, moving):
    """Per kind ("fixed", "moving"): the kernel variables' indices into ``[x; every block's end node]``
    (nv, pairs: P, h1, h2 for a fixed pair; P, A, B, h1, h2, hb for a moving one) and the data (rows: the
    requirement's constant part, w2, wb, m, kappa_max / 8, and for a fixed pair its chord A, B)."""
    blocks, offs = nlp.blocks, nlp.x_offsets
    nx = int(offs[-1])
    kq, m = nlp.kmax / 8, float(nlp.o.checks_per_piece)
    bf, bm = _requirements(nlp, fixed, moving)

    def point(b, cols):
        q, h1, h2, w2 = blocks[b].point_vars(cols)
        q = np.where(q >= 0, offs[b] + q, nx + 3 * b + np.arange(3))  # (the end node: a constant)
        return q, offs[b] + h1, offs[b] + h2, w2

    def own_points(V, D, a, k, h_rows):
        """The pairs' own sample points (channel ``a``, column ``k``): P into V[:3], h1/h2 into ``h_rows``."""
        for b in np.unique(a):
            sel = a == b
            q, h1, h2, w = point(b, k[sel])
            V[:3, sel], V[h_rows[0], sel], V[h_rows[1], sel], D[1, sel] = q.T, h1, h2, w

    out = {}
    if fixed:
        a, k, f = (np.array(v) for v in zip(*fixed))
        V = np.zeros((_N_FIXED, len(a)), dtype=np.int64)
        D = np.zeros((11, len(a)))
        own_points(V, D, a, k, (3, 4))
        D[0], D[2], D[3], D[4], D[5:8], D[8:11] = bf, 0.0, m, kq, nlp.F0[f].T, nlp.F1[f].T
        out["fixed"] = (V, D)
    if moving:
        a, k, bb, t = (np.array(v) for v in zip(*moving))
        V = np.zeros((_N_MOVING, len(a)), dtype=np.int64)
        D = np.zeros((5, len(a)))
        own_points(V, D, a, k, (9, 10))
        for b in np.unique(bb):
            sel = bb == b
            blk = blocks[b]
            q0, _, _, _ = point(b, blk.order[t[sel]])
            q1, _, _, _ = point(b, blk.order[t[sel] + 1])
            V[3:6, sel], V[6:9, sel] = q0.T, q1.T
            V[11, sel] = offs[b] + 9 * blk.n + t[sel] // blk.m
        D[0], D[2], D[3], D[4] = bm, 1.0, m, kq
        out["moving"] = (V, D)
    return out


def _sparsity(ca, nrow, ncol, key):
    """CasADi sparsity of the sorted unique column-major keys ``col * nrow + row`` (built from compressed
    columns: CasADi's triplet and scipy conversions are slow)."""
    col, row = key // nrow, key % nrow
    colind = np.searchsorted(col, np.arange(ncol + 1))
    return ca.Sparsity(int(nrow), int(ncol), colind.tolist(), row.tolist())


def _scatter(V, tri, nx):
    """How the kernels' gradients (pair after pair, nv each) and Hessian entries (pair after pair, ``tri``)
    fill a round's sparse matrices: (Jacobian sparsity (pairs x nx), the gradient entry of each of its
    nonzeros, Hessian sparsity (upper triangle, nx x nx), the nonzero each Hessian entry adds to (-1: none)).
    Variables at or beyond nx (constants) are dropped, and so are the entries of a repeated variable (the
    second piece length of a sub-interval with one piece, whose weight w2 = 0 makes them zero); every other
    variable of a pair is distinct, so each Jacobian nonzero has one entry."""
    ca = casadi_module()
    nv, npair = V.shape
    dup = np.zeros(V.shape, dtype=bool)  # a variable equal to an earlier one of the same pair
    for i in range(1, nv):
        dup[i] = (V[:i] == V[i]).any(axis=0)
    ok = (V < nx) & ~dup
    rows = np.broadcast_to(np.arange(npair), V.shape)[ok]
    src = (np.arange(npair)[None, :] * nv + np.arange(nv)[:, None])[ok]
    key = V[ok] * npair + rows
    order = np.argsort(key, kind="stable")
    spJ = _sparsity(ca, npair, nx, key[order])
    gi, gj = V[tri[:, 0]], V[tri[:, 1]]  # (entries, pairs)
    okh = ok[tri[:, 0]] & ok[tri[:, 1]]
    r, c = np.minimum(gi, gj)[okh], np.maximum(gi, gj)[okh]
    srch = (np.arange(npair)[None, :] * len(tri) + np.arange(len(tri))[:, None])[okh]
    uh, inv = np.unique(c * nx + r, return_inverse=True)
    hidx = np.full(npair * len(tri), -1, dtype=np.int64)
    hidx[srch] = inv
    return spJ, src[order], _sparsity(ca, nx, nx, uh), hidx


def pair_terms(nlp, fixed, moving, xm):
    """The separation constraints of a round as MX in the variables ``xm``: (values (pairs x 1), Jacobian
    (pairs x nx), ``hess(lam)`` -> the upper triangle of sum lam_j Hessian_j (nx x nx), the callbacks to keep
    alive while they are used), fixed pairs first. Evaluated by the compiled kernels
    (:func:`.kernels.pairs_eval`)."""
    ca = nlp.ca
    nx = int(nlp.x_offsets[-1])
    ends = np.concatenate([np.asarray(b.segment.start_mm, dtype=float) for b in nlp.blocks])
    vals, jacs, hess_parts, keep = [], [], [], []
    for kind, (V, D) in _pair_inputs(nlp, fixed, moving).items():
        moving_kind = kind == "moving"
        tri = MOVING_TRI if moving_kind else FIXED_TRI
        nv, npair = V.shape
        spJ, jsel, spH, hidx = _scatter(V, tri, nx)
        V, D = np.ascontiguousarray(V), np.ascontiguousarray(D)
        scratch = {"grad": np.empty((npair, nv)), "hess": np.empty((npair, len(tri))), "none": np.empty(0),
                   "none2": np.empty((0, 0))}

        def xa_of(x, ends=ends):
            return np.concatenate([x, ends])

        def f_val(x, out, V=V, D=D, mk=moving_kind, sc=scratch):
            pairs_eval(xa_of(x), V, D, mk, sc["none"], out, sc["none2"], sc["none2"], 0)

        def f_jac(x, out, V=V, D=D, mk=moving_kind, sc=scratch, jsel=jsel):
            g = sc["grad"]
            pairs_eval(xa_of(x), V, D, mk, sc["none"], sc["none"], g, sc["none2"], 1)
            out[:] = g.ravel()[jsel]

        def f_hess(x, lam, out, V=V, D=D, mk=moving_kind, sc=scratch, hidx=hidx):
            h = sc["hess"]
            pairs_eval(xa_of(x), V, D, mk, np.array(lam), sc["none"], sc["none2"], h, 2)
            scatter_add(h.ravel(), hidx, out)

        cb_v = numeric_function(f"pairs_{kind}", [nx], npair, f_val)
        cb_j = numeric_function(f"pairs_{kind}_jac", [nx], spJ.nnz(), f_jac)
        cb_h = numeric_function(f"pairs_{kind}_hess", [nx, npair], spH.nnz(), f_hess)
        keep += [cb_v, cb_j, cb_h]
        vals.append(cb_v(xm))
        jacs.append(ca.MX(spJ, cb_j(xm)))
        hess_parts.append((cb_h, spH, npair))
    off = np.cumsum([0] + [n for _, _, n in hess_parts])

    def hess(lam):
        H = None
        for (cb_h, spH, npair), o0 in zip(hess_parts, off):
            h = ca.MX(spH, cb_h(xm, lam[int(o0):int(o0) + npair]))
            H = h if H is None else H + h
        return H

    g = ca.vertcat(*vals) if vals else ca.MX(0, 1)
    J = ca.vertcat(*jacs) if jacs else ca.MX(0, nx)
    return g, J, hess, keep


__all__ = ["pairs_at", "pair_values", "pair_terms", "point_segment_distance", "requirement_bound"]
