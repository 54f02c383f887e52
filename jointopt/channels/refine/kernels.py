"""Compiled (numba) numerical kernels of the refinement NLP, called from CasADi callbacks inside IPOPT's
evaluations: the clearance B-spline with its gradient and Hessian (:class:`.grid.TensorSpline`), and the
separation pairs' values, gradients and Hessians scattered into a round's sparse Jacobian and Hessian
(:mod:`.pairs`). Pure functions of arrays; every formula is written out below and checked against CasADi's AD
and finite differences by the tests.

Pair constraint (see :mod:`.nlp`): ``c = |r|^2 - ((D + (s_a + s_b) kq)^2 + s_a / 4)`` with ``r = P - A - lam e``,
``e = B - A``, ``lam = clip(t, 0, 1)``, ``t = (P - A).e / e.e`` (the point P, the chord [A, B]),
``s_a = (h1 / m)^2 + w2 (h2 / m)^2`` and ``s_b = wb (hb / m)^2`` (``wb = 0`` for a fixed chord). Its gradient:
``2 r`` in P, ``-2 (1 - lam) r`` in A, ``-2 lam r`` in B. With ``w = P - A``, ``s = w.e``, ``E = e.e`` and
``t`` strictly inside (0, 1), ``|r|^2 = w.w - s^2 / E`` has the Hessian blocks ``H_ww = 2 I - 2 e e' / E``,
``H_we = -2 (e w' + s I - 2 s e e' / E) / E``, ``H_ee = -2 w w' / E + 4 s (w e' + e w') / E^2 + 2 s^2 I / E^2 -
8 s^2 e e' / E^3``, mapped to (P, A, B) by ``w = P - A``, ``e = B - A``; with ``t`` clipped it is ``|P - A|^2``
or ``|P - B|^2``.
"""
from __future__ import annotations

import math

import numba
import numpy as np

# local variables of a pair: P (0-2), A (3-5), B (6-8), h1 (9), h2 (10), hb (11); a fixed pair has P, h1, h2
#: upper-triangle entries of a moving pair's Hessian: the 9 x 9 point block, then the piece lengths' 3 x 3
MOVING_TRI = np.array([(i, j) for i in range(9) for j in range(i, 9)] + [(9, 9), (9, 10), (9, 11), (10, 10),
                                                                          (10, 11), (11, 11)], dtype=np.int64)
#: ... of a fixed pair (variables P, h1, h2 = 0-2, 3, 4): the point block and the piece lengths' block
FIXED_TRI = np.array([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2), (3, 3), (3, 4), (4, 4)], dtype=np.int64)


# ------------------------------------------------------------------------------------------------ the spline
@numba.njit(cache=True, nogil=True)
def spline_eval(coef, shape, lo, h, degree, pad, P, F, G, H6, derivatives):  # pragma: no cover - compiled
    """Tensor-product B-spline (degree 3: uniform cubic, basis j centred on node j; degree 1: trilinear) at
    points P (k, 3): value F (k,), and with ``derivatives`` gradient G (k, 3) and Hessian H6 (k, 6: xx, xy, xz,
    yy, yz, zz). ``coef``: the grid values zero-padded by ``pad`` on every side, C order; ``shape`` the padded
    shape."""
    nb = degree + 1
    shift = pad - 1 if degree == 3 else pad
    w = np.empty((3, 3, 4))  # axis, derivative order, basis
    for k in range(P.shape[0]):
        first = np.empty(3, dtype=np.int64)
        for d in range(3):
            u = (P[k, d] - lo[d]) / h
            f = int(math.floor(u)) + shift
            f = min(max(f, 0), shape[d] - nb)
            first[d] = f
            t = u - (f - shift)
            if degree == 3:
                s = 1.0 - t
                t2 = t * t
                t3 = t2 * t
                w[d, 0, 0] = s * s * s / 6.0
                w[d, 0, 1] = (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0
                w[d, 0, 2] = (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0
                w[d, 0, 3] = t3 / 6.0
                w[d, 1, 0] = -0.5 * s * s / h
                w[d, 1, 1] = (1.5 * t2 - 2.0 * t) / h
                w[d, 1, 2] = (-1.5 * t2 + t + 0.5) / h
                w[d, 1, 3] = 0.5 * t2 / h
                w[d, 2, 0] = s / (h * h)
                w[d, 2, 1] = (3.0 * t - 2.0) / (h * h)
                w[d, 2, 2] = (1.0 - 3.0 * t) / (h * h)
                w[d, 2, 3] = t / (h * h)
            else:
                w[d, 0, 0] = 1.0 - t
                w[d, 0, 1] = t
                w[d, 1, 0] = -1.0 / h
                w[d, 1, 1] = 1.0 / h
                w[d, 2, 0] = 0.0
                w[d, 2, 1] = 0.0
        f0 = 0.0
        g0 = g1 = g2 = 0.0
        hxx = hxy = hxz = hyy = hyz = hzz = 0.0
        for i in range(nb):
            for j in range(nb):
                base = ((first[0] + i) * shape[1] + first[1] + j) * shape[2] + first[2]
                # contract z first: value, d/dz, d2/dz2 of this (i, j) column
                c0 = c1 = c2 = 0.0
                for l in range(nb):
                    c = coef[base + l]
                    c0 += c * w[2, 0, l]
                    c1 += c * w[2, 1, l]
                    c2 += c * w[2, 2, l]
                wx0, wy0 = w[0, 0, i], w[1, 0, j]
                f0 += wx0 * wy0 * c0
                if derivatives:
                    wx1, wy1 = w[0, 1, i], w[1, 1, j]
                    wx2, wy2 = w[0, 2, i], w[1, 2, j]
                    g0 += wx1 * wy0 * c0
                    g1 += wx0 * wy1 * c0
                    g2 += wx0 * wy0 * c1
                    hxx += wx2 * wy0 * c0
                    hxy += wx1 * wy1 * c0
                    hxz += wx1 * wy0 * c1
                    hyy += wx0 * wy2 * c0
                    hyz += wx0 * wy1 * c1
                    hzz += wx0 * wy0 * c2
        F[k] = f0
        if derivatives:
            G[k, 0], G[k, 1], G[k, 2] = g0, g1, g2
            H6[k, 0], H6[k, 1], H6[k, 2], H6[k, 3], H6[k, 4], H6[k, 5] = hxx, hxy, hxz, hyy, hyz, hzz


# ------------------------------------------------------------------------------------------------ the pairs
@numba.njit(cache=True, nogil=True)
def pairs_eval(xa, V, D, moving, lam_g, out_val, out_grad, out_hess, mode):  # pragma: no cover - compiled
    """Per pair (columns of V: variable indices into ``xa`` = [x; constants]; D: data rows base, w2, wb, m, kq
    and, fixed pairs, the chord A (5-7), B (8-10)): ``mode`` 0 the values, 1 the gradients (pairs, nv), 2 the
    Hessian entries times ``lam_g`` (``MOVING_TRI`` / ``FIXED_TRI`` order, (pairs, entries))."""
    P = np.empty(3)
    A = np.empty(3)
    B = np.empty(3)
    r = np.empty(3)
    w = np.empty(3)
    e = np.empty(3)
    Hww = np.empty((3, 3))
    Hwe = np.empty((3, 3))
    Hee = np.empty((3, 3))
    Hb = np.empty((9, 9))
    ih = 9 if moving else 3
    for p in range(V.shape[1]):
        base, w2, wb, m, kq = D[0, p], D[1, p], D[2, p], D[3, p], D[4, p]
        for d in range(3):
            P[d] = xa[V[d, p]]
            if moving:
                A[d] = xa[V[3 + d, p]]
                B[d] = xa[V[6 + d, p]]
            else:
                A[d] = D[5 + d, p]
                B[d] = D[8 + d, p]
        h1, h2 = xa[V[ih, p]], xa[V[ih + 1, p]]
        hb = xa[V[11, p]] if moving else 0.0
        sa = (h1 / m) ** 2 + w2 * (h2 / m) ** 2
        sb = wb * (hb / m) ** 2
        bs = base + (sa + sb) * kq
        # the chord: r = P - A - lam e, lam = clip(t, 0, 1)
        E = 0.0
        s = 0.0
        for d in range(3):
            e[d] = B[d] - A[d]
            w[d] = P[d] - A[d]
            E += e[d] * e[d]
            s += w[d] * e[d]
        t = s / E
        lam = min(max(t, 0.0), 1.0)
        d2 = 0.0
        for d in range(3):
            r[d] = P[d] - A[d] - lam * e[d]
            d2 += r[d] * r[d]
        if mode == 0:
            out_val[p] = d2 - (bs * bs + sa / 4)
            continue
        Ra = 2.0 * kq * bs + 0.25  # dR / ds_a
        Rb = 2.0 * kq * bs  # dR / ds_b
        mm = m * m
        da1, da2, db = 2.0 * h1 / mm, 2.0 * w2 * h2 / mm, 2.0 * wb * hb / mm
        if mode == 1:
            for d in range(3):
                out_grad[p, d] = 2.0 * r[d]
                if moving:
                    out_grad[p, 3 + d] = -2.0 * (1.0 - lam) * r[d]
                    out_grad[p, 6 + d] = -2.0 * lam * r[d]
            out_grad[p, ih] = -Ra * da1
            out_grad[p, ih + 1] = -Ra * da2
            if moving:
                out_grad[p, 11] = -Rb * db
            continue
        lg = lam_g[p]
        Rss = 2.0 * kq * kq  # d2R / ds2 (any two of s_a, s_b)
        # the piece lengths' block: -(Rss (ds/dhi)(ds/dhj) + R_s d2s/dhi2), s = s_a + s_b
        if moving:
            out_hess[p, 45] = -lg * (Rss * da1 * da1 + Ra * 2.0 / mm)
            out_hess[p, 46] = -lg * (Rss * da1 * da2)
            out_hess[p, 47] = -lg * (Rss * da1 * db)
            out_hess[p, 48] = -lg * (Rss * da2 * da2 + Ra * 2.0 * w2 / mm)
            out_hess[p, 49] = -lg * (Rss * da2 * db)
            out_hess[p, 50] = -lg * (Rss * db * db + Rb * 2.0 * wb / mm)
        else:
            out_hess[p, 6] = -lg * (Rss * da1 * da1 + Ra * 2.0 / mm)
            out_hess[p, 7] = -lg * (Rss * da1 * da2)
            out_hess[p, 8] = -lg * (Rss * da2 * da2 + Ra * 2.0 * w2 / mm)
        # the point block in (w, e)
        interior = 0.0 < t < 1.0
        for i in range(3):
            for j in range(3):
                Hww[i, j] = 2.0 if i == j else 0.0
                Hwe[i, j] = 0.0
                Hee[i, j] = 0.0
        if interior:
            for i in range(3):
                for j in range(3):
                    Hww[i, j] -= 2.0 * e[i] * e[j] / E
                    Hwe[i, j] = -2.0 * (e[i] * w[j] / E - 2.0 * s * e[i] * e[j] / (E * E))
                    Hee[i, j] = (-2.0 * w[i] * w[j] / E + 4.0 * s * (w[i] * e[j] + e[i] * w[j]) / (E * E)
                                 - 8.0 * s * s * e[i] * e[j] / (E * E * E))
                Hwe[i, i] -= 2.0 * s / E
                Hee[i, i] += 2.0 * s * s / (E * E)
        if not moving:
            k = 0
            for i in range(3):
                for j in range(i, 3):
                    out_hess[p, k] = lg * Hww[i, j]
                    k += 1
            continue
        # (P, A, B) from (w, e) = (P - A, B - A); clipped: |P - A|^2 (lam = 0) or |P - B|^2 (lam = 1)
        for i in range(9):
            for j in range(9):
                Hb[i, j] = 0.0
        if interior:
            for i in range(3):
                for j in range(3):
                    Hb[i, j] = Hww[i, j]
                    Hb[i, 6 + j] = Hwe[i, j]
                    Hb[6 + i, 6 + j] = Hee[i, j]
                    Hb[i, 3 + j] = -(Hww[i, j] + Hwe[i, j])
                    Hb[3 + i, 6 + j] = -(Hwe[i, j] + Hee[i, j])
                    Hb[3 + i, 3 + j] = Hww[i, j] + Hwe[i, j] + Hwe[j, i] + Hee[i, j]
        else:
            o = 3 if lam == 0.0 else 6
            for i in range(3):
                Hb[i, i] = 2.0
                Hb[o + i, o + i] = 2.0
                Hb[i, o + i] = -2.0
        k = 0
        for i in range(9):
            for j in range(i, 9):
                out_hess[p, k] = lg * Hb[i, j]
                k += 1


@numba.njit(cache=True, nogil=True)
def scatter_add(values, index, out):  # pragma: no cover - compiled
    """out[index[k]] += values[k] for index[k] >= 0 (out zeroed first): kernel entries into nonzeros."""
    out[:] = 0.0
    for k in range(values.shape[0]):
        if index[k] >= 0:
            out[index[k]] += values[k]


__all__ = ["spline_eval", "pairs_eval", "scatter_add", "MOVING_TRI", "FIXED_TRI"]
