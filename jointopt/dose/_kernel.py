"""Compiled (numba) TG-43 kernel: float64 throughout, every pair (point, dwell) computed on its own.

The formalism, the tables and the floor rule are documented in :mod:`jointopt.dose.tg43`, which builds the table
tuple (``tg43._kernel_tables``) and is the only caller; :func:`rows` is the entry point.  A value depends on its
own pair's inputs only, never on the block, the thread or the order of evaluation, so the results are bit for
bit the same for any number of threads.

Two passes per point and chunk of 256 dwells: :func:`_pass_cells` computes the geometry, both angles (two
arctangents, :func:`atan2_nonneg`: a branch-free polynomial, no libm call) and the table cell of every pair in a
loop that LLVM vectorizes (AVX2: 4 pairs per instruction); :func:`_pass_tables` then looks the F and g_L tables
up pair by pair and applies the floor rule / the g_L extrapolation to the few pairs that need them.  Array
indices that are known to be >= 0 are cast to uint64, which drops numba's negative-index wraparound code (with
it, the loads of the vectorized loop became per-lane gathers; ~30 % of the time).

Compiled with ``cache=True`` (machine code stored in ``__pycache__`` beside this file, or numba's user cache
when that is read-only), ``nogil=True`` (tg43 runs row blocks in threads), ``error_model="numpy"`` (no
Python-style zero-division checks; no division by zero can occur) and ``fastmath={"contract"}``: only the
fusion of a multiply and an add into one FMA (one rounding instead of two) is allowed -- no re-association, no
assumption about NaN/inf/signed zeros -- so the arithmetic is IEEE, results are deterministic for a given machine
code, and may differ from a machine without FMA in the last bits only.

Table tuple ``tab``::

    (fnodes, gtab, n_r, nr, theta_scale, nt, half_len2, length, r_floor, r_floor2, rg_max, g_ext_slope)
      0       1     2    3      4        5      6         7       8         9        10        11

``fnodes`` the F node values on the uniform grid, flat (2, nr + 1, nt + 1): half 0 = tip side (theta = theta'),
half 1 = cable side (theta = 180 deg - theta'), edge-padded by one row and column; ``gtab`` (nr, 2) the scaled
g_L at r node i and its increment to node i + 1; ``n_r`` r nodes per cm; ``nr``/``nt`` the numbers of r /
folded-angle nodes; ``theta_scale`` = 180 / pi * (theta nodes per degree); lengths in cm.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True, fastmath={"contract"}, error_model="numpy")
_INLINE = dict(_JIT, inline="always")  # numba-IR inlining: scalar helpers of the vectorized loop

_TINY_Y_CM = 1e-30  # y floor for the on-axis limit of G_L (any y below behaves as the axis)
_TINY_Y2_CM2 = _TINY_Y_CM * _TINY_Y_CM
_ZERO_R_CM = 1e-12  # below this the direction of a point seen from the dwell is undefined (theta := 90 deg)

# atan on [0, 1] by reduction to |t| <= tan(pi/16) around the centres 0, tan(pi/8), 1
_PI = math.pi
_HALF_PI = 0.5 * math.pi
_QUARTER_PI = 0.25 * math.pi
_TAN_PI_8 = math.tan(math.pi / 8.0)
_ATAN_TAN_PI_8 = math.atan(_TAN_PI_8)  # atan of the rounded centre (not pi/8 rounded)
_TAN_PI_16 = math.tan(math.pi / 16.0)
_TAN_3PI_16 = math.tan(3.0 * math.pi / 16.0)
# atan(t) = t + t z P(z), z = t^2 <= tan(pi/16)^2: P is the degree-6 Chebyshev interpolant of
# (atan(sqrt z) / sqrt z - 1) / z on [0, tan(pi/16)^2] (computed in extended precision); relative error of atan
# 1.3e-16 (rounding level; tests/test_tg43_kernel.py checks atan2_nonneg against numpy's arctan2)
_P0 = -0.3333333333333324
_P1 = 0.19999999999765908
_P2 = -0.14285714190005383
_P3 = 0.11111096478885266
_P4 = -0.09089842655250042
_P5 = 0.0765223195110398
_P6 = -0.059106744830086155


@njit(**_INLINE)
def atan2_nonneg(n, x):
    """atan2(n, x) for n > 0 (any x), in (0, pi): a few ulp of the result (relative) where it is below pi/16,
    a few ulp of pi above.  One division, no libm call, no branch (selects), so loops over it vectorize."""
    ax = abs(x)
    swap = n > ax
    num = ax if swap else n
    den = n if swap else ax
    c = _TAN_PI_8 if num > _TAN_PI_16 * den else 0.0  # selects, not branches (unpredictable)
    base = _ATAN_TAN_PI_8 if num > _TAN_PI_16 * den else 0.0
    c = 1.0 if num > _TAN_3PI_16 * den else c
    base = _QUARTER_PI if num > _TAN_3PI_16 * den else base
    t = (num - c * den) / (den + c * num)  # c = 0: exactly num / den
    z = t * t
    p = _P6
    p = p * z + _P5
    p = p * z + _P4
    p = p * z + _P3
    p = p * z + _P2
    p = p * z + _P1
    p = p * z + _P0
    res = base + (t + (t * z) * p)
    res = _HALF_PI - res if swap else res
    return _PI - res if x < 0.0 else res


@njit(**_INLINE)
def _cell(r2, z, y, n_r, nr, theta_scale, nt, length, half_len2):
    """The table-free part of a pair: (kf, fi, a, b, gl).  The cell of the uniform (r, theta') grid: r node
    fi = floor(min(r n_r, nr - 1)) (clamped: F constant and g_L extrapolated beyond the table), folded angle
    theta' = atan2(y, |z|) in [0, 90] deg, node fj = floor(theta' n_t), half 1 (cable side) for z < 0 (incl.
    -0.0); kf = (half (nr + 1) + fi) (nt + 1) + min(fj, nt - 1), the flat index of the cell's first node in
    the padded node table (as a float); a, b the fractions in the cell; gl = G_L = atan2(L y, r^2 - L^2/4) /
    (L y).  Scalar code without calls or branches (it vectorizes)."""
    ar = min(math.sqrt(r2) * n_r, nr - 1.0)
    fi = np.floor(ar)
    bt = atan2_nonneg(y, abs(z)) * theta_scale
    fj = np.floor(bt)
    half = nr + 1.0 if math.copysign(1.0, z) < 0.0 else 0.0
    ly = y * length
    return ((half + fi) * (nt + 1.0) + min(fj, nt - 1.0), fi, ar - fi, bt - fj,
            atan2_nonneg(ly, r2 - half_len2) / ly)


@njit(**_JIT)
def _from_tables(r2, kf, fi, a, b, gl, fnodes, gtab, nt, rg_max, g_ext_slope):
    """Un-floored rate of a pair from r^2 and its :func:`_cell` values: G_L times F, bilinear in the cell's four
    nodes (F = c0 + a c1 + b (c2 + a c3)), times g_L, linear in r (log-linear beyond the last node)."""
    k = np.uint64(int(kf))  # unsigned indices (a free reinterpretation): no negative-index wraparound code
    i = np.uint64(int(fi))
    row = np.uint64(nt + 1)
    f00 = fnodes[k]
    f01 = fnodes[k + np.uint64(1)]
    f10 = fnodes[k + row]
    f11 = fnodes[k + row + np.uint64(1)]
    f = (((f11 - f10) - f01 + f00) * a + (f01 - f00)) * b + (f10 - f00) * a + f00
    g = gtab[i, np.uint64(1)] * a + gtab[i, np.uint64(0)]
    val = gl * (f * g)
    if r2 > rg_max * rg_max:
        r = math.sqrt(r2)
        if r > rg_max:
            val *= math.exp(g_ext_slope * (r - rg_max))
    return val


@njit(**_JIT)
def _core(r2, z, y, tab):
    """Un-floored TG-43 rate at r^2 (cm^2), z (cm, signed), y (cm, >= _TINY_Y_CM); meaningless for r < r_floor."""
    fnodes, gtab, n_r, nr, theta_scale, nt, half_len2, length, _rf, _rf2, rg_max, g_ext_slope = tab
    kf, fi, a, b, gl = _cell(r2, z, y, n_r, nr, theta_scale, nt, length, half_len2)
    return _from_tables(r2, kf, fi, a, b, gl, fnodes, gtab, nt, rg_max, g_ext_slope)


@njit(**_JIT)
def rate(r2, z, y, tab):
    """TG-43 rate with the floor rule: r >= r_floor -> the formalism; inside, the blend of the floor-sphere value
    at the same theta and the transverse floor value, weight r / r_floor.  ``y`` >= _TINY_Y_CM."""
    rf = tab[8]
    rf2 = tab[9]
    if not (r2 < rf2):
        return _core(r2, z, y, tab)
    r = math.sqrt(r2)
    if r > _ZERO_R_CM:
        s = rf / r
        zf = z * s
        yf = max(y * s, _TINY_Y_CM)
    else:
        zf = 0.0
        yf = rf
    w = min(r / rf, 1.0)
    return w * _core(rf2, zf, yf, tab) + (1.0 - w) * _core(rf2, 0.0, rf, tab)


_CHUNK = 256  # dwells per pass


@njit(**_JIT)
def _zy2(px, py, pz, dw, j):
    """(z, y^2) of point (px, py, pz) and dwell j (uint64; ``dw`` (6, n): centred positions, cm, and unit axes):
    d = p - q, z = d . u, y^2 = |d x u|^2 (no cancellation next to the axis)."""
    dx = px - dw[0, j]
    dy = py - dw[1, j]
    dz = pz - dw[2, j]
    ux = dw[3, j]
    uy = dw[4, j]
    uz = dw[5, j]
    wx = dy * uz - dz * uy
    wy = dz * ux - dx * uz
    wz = dx * uy - dy * ux
    return dx * ux + dy * uy + dz * uz, wx * wx + wy * wy + wz * wz


@njit(**_JIT)
def _pass_cells(px, py, pz, dw, j0, cnt, n_r, nr, theta_scale, nt, length, half_len2, w):
    """Pass 1, point (px, py, pz) and dwells j0:j0+cnt: r^2 and :func:`_cell` into w[0:6, :cnt].  No table
    look-up and no branch: LLVM vectorizes this loop (the two atan2 are most of the work)."""
    uj0 = np.uint64(j0)
    for k in range(cnt):
        z, y2 = _zy2(px, py, pz, dw, uj0 + np.uint64(k))  # unsigned: no negative-index code, vector loads
        r2 = z * z + y2
        kf, fi, a, b, gl = _cell(r2, z, math.sqrt(max(y2, _TINY_Y2_CM2)), n_r, nr, theta_scale, nt, length,
                                 half_len2)
        w[0, k] = r2
        w[1, k] = kf
        w[2, k] = fi
        w[3, k] = a
        w[4, k] = b
        w[5, k] = gl


@njit(**_JIT)
def _pass_tables(px, py, pz, dw, j0, cnt, w, tab, dst, off):
    """Pass 2: dst[off + k] = rate of slot k: the tables, or the floor rule for the (rare) pairs inside the floor
    sphere (their z and y again by :func:`_zy2`: the same operations, the same values)."""
    fnodes, gtab, nt, rf2, rg_max, g_ext_slope = tab[0], tab[1], tab[5], tab[9], tab[10], tab[11]
    uoff = np.uint64(off)
    for k in range(cnt):
        r2 = w[0, k]
        if r2 < rf2:
            z, y2 = _zy2(px, py, pz, dw, np.uint64(j0 + k))
            dst[uoff + np.uint64(k)] = rate(r2, z, math.sqrt(max(y2, _TINY_Y2_CM2)), tab)
        else:
            dst[uoff + np.uint64(k)] = _from_tables(r2, w[1, k], w[2, k], w[3, k], w[4, k], w[5, k], fnodes, gtab, nt, rg_max,
                                        g_ext_slope)


@njit(**_JIT)
def rows(p, dw, t, i0, i1, tab, out, res):
    """The kernel's entry point: points i0:i1 of ``p`` ((m, 3), centred cm) against all dwells of ``dw`` ((6, n):
    centred positions, cm, then unit axes).  Matrix mode (``res`` empty): out[i, j] = rate (``out`` (m, n),
    float64 or float32, each value rounded once).  Dose mode (``out`` empty): res[i] = sum_j rate * t[j],
    summed in dwell order."""
    n = dw.shape[1]
    n_r, nr, theta_scale, nt, half_len2, length = tab[2], float(tab[3]), tab[4], float(tab[5]), tab[6], tab[7]
    w = np.empty((6, _CHUNK))
    vals = np.empty(_CHUNK)
    matrix = res.size == 0
    for i in range(i0, i1):
        px = p[i, 0]
        py = p[i, 1]
        pz = p[i, 2]
        acc = 0.0
        for j0 in range(0, n, _CHUNK):
            cnt = min(n - j0, _CHUNK)
            _pass_cells(px, py, pz, dw, j0, cnt, n_r, nr, theta_scale, nt, length, half_len2, w)
            if matrix:
                _pass_tables(px, py, pz, dw, j0, cnt, w, tab, out[i], j0)
            else:
                _pass_tables(px, py, pz, dw, j0, cnt, w, tab, vals, 0)
                uj0 = np.uint64(j0)
                for k in range(cnt):
                    acc += vals[k] * t[uj0 + np.uint64(k)]
        if not matrix:
            res[i] = acc
