"""AAPM TG-43U1 2D line-source dose engine for HDR Ir-192 dwell positions.

Formalism
---------
For a dwell at ``q`` with unit direction ``u`` (channel tangent pointing to the source tip) and a point ``p``::

    d = p - q,   r = |d|,   z = d . u  (along the axis, + = tip side),   y = |d x u|  (away from the axis)
    theta = atan2(y, z)  in [0, 180] deg  (0 deg = tip side, 180 deg = cable side)

    D_rate(r, theta) = S_K * Lambda * G_L(r, theta) / G_L(r0, theta0) * g_L(r) * F(r, theta)
    r0 = 1 cm, theta0 = 90 deg

    G_L(r, theta) = beta / (L y)            beta = atan2(L y, r^2 - L^2/4)
                  -> 1 / (r^2 - L^2/4)      on the axis (y -> 0; same formula, evaluated with y >= 1e-30 cm)

``beta`` (the angle subtended by the active length) is computed as ``atan2(|a x b|, a . b)`` of the two end
vectors ``a, b`` (``|a x b| = L y``, ``a . b = r^2 - L^2/4``): no arccos, no difference of nearly equal angles, so
it keeps full relative precision near the axis and at large r.

Units
-----
Meshes, points and dwell positions are in **mm**; the TG-43 tables are in cm.  The mm -> cm conversion happens in
exactly one place, :func:`_to_cm`.  S_K in U (1 U = 1 uGy m^2 h^-1 = 1 cGy cm^2 h^-1), Lambda in cGy h^-1 U^-1, so
``S_K * Lambda * ...`` is cGy/h; :func:`dose_rate_matrix` returns Gy per second of dwell time (cGy/h / 360000).
:func:`along_away` returns cGy h^-1 U^-1 (dose rate per unit S_K) like the published QA tables.

Interpolation / extrapolation
-----------------------------
* g_L(r): linear in r between table nodes; constant (first value) below the first node; beyond the last node
  log-linear extrapolation through the last two nodes, ``g(r) = g_n * (g_n/g_{n-1})**((r - r_n)/(r_n - r_{n-1}))``.
* F(r, theta): bilinear in (r, theta) on the table grid (after the blank-cell fill of
  :mod:`jointopt.dose.sources`); constant (nearest column) for r below the first or beyond the last r column.
  Implementation: the tables are resampled once, exactly, onto a uniform grid whose spacing divides every table
  node (0.05 or 0.25 cm in r, 1 deg in theta); a piecewise-(bi)linear function is unchanged by inserting nodes, so
  the lookup is O(1) per pair and identical to bilinear interpolation on the published grid (to rounding).  The
  angle is looked up as theta' = atan2(y, |z|) in a tip-side (theta = theta') or cable-side (theta = 180 - theta')
  half of the table, which keeps full precision in theta next to both ends of the axis (matters for float32).

r -> 0 and inside the active length (the "floor")
-------------------------------------------------
G_L is singular only on the active segment, which lies inside the sphere r <= L/2.  Every source therefore has a
floor radius ``r_floor = L/2 + 0.05 cm`` (0.225 cm for L = 0.35 cm, 0.23 cm for mHDR-v2, 0.30 cm for VS2000;
:attr:`TG43Source.r_floor_cm`).  For r >= r_floor the formalism above is used unchanged.  For r < r_floor::

    D(r, theta) = w * D(r_floor, theta) + (1 - w) * D(r_floor, 90 deg),    w = r / r_floor

i.e. the point is projected radially onto the floor sphere (theta kept) and blended towards the transverse value
at the dwell.  The result is finite everywhere, continuous in the point and dwell position (also across the axis
and at r = 0, where it equals D(r_floor, 90 deg)), never NaN/inf.  Such points are inside the source capsule /
catheter in practice.  Points exactly on the axis (y = 0) use the on-axis limit of G_L.

Numerics and performance
------------------------
Coordinates are centred at the dwell centroid and converted to cm in float64.  For a block of (points x dwells)
four small float64 GEMMs give ``z = d . u`` and the three components of ``d x u`` (as ``p x u - q x u``), so
``y^2 = |d x u|^2`` and ``r^2 = z^2 + y^2`` are free of cancellation, also next to the axis (float64 results are
reproducible to ~1e-13 under rigid transforms).  The kernel then runs as numpy ufuncs in the requested dtype
(float64, or float32 after the float64 geometry stage; float32 agrees with float64 to < 1e-5 relative).  Pairs
with r < r_floor are collected (in float64), sorted and evaluated in one batch at the end.  Blocks of 32k pairs
keep the temporaries small (a few MB per thread, independent of the problem size) and are distributed over
threads (numpy releases the GIL); every block is computed by the same code whatever thread runs it, so results
are deterministic, bit for bit.  ``JOINTOPT_DOSE_THREADS`` sets the number of threads (default: the CPUs
available to the process, at most 8).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .sources import DEFAULT_SOURCE, TG43Source, available_sources, get_source

__all__ = [
    "CGY_PER_H_TO_GY_PER_S",
    "MM_PER_CM",
    "along_away",
    "available_sources",
    "dose_gy",
    "dose_rate_matrix",
    "get_source",
]

#: millimetres per centimetre (geometry is mm, TG-43 tables are cm)
MM_PER_CM = 10.0
#: 1 cGy/h = 1 / (100 * 3600) Gy/s
CGY_PER_H_TO_GY_PER_S = 1.0 / (100.0 * 3600.0)
#: default air-kerma strength (U), a fresh 10 Ci-class Ir-192 source
DEFAULT_AIR_KERMA_STRENGTH_U = 40700.0

_BLOCK_PAIRS = 32768  # pairs per block; keeps the K=4 GEMMs below OpenBLAS's threading threshold (M*N*K <= 262144)
_MAX_ABS_COORD_MM = 1e9
_TINY_Y_CM = 1e-30  # y floor for the on-axis limit of G_L (any y below behaves as the axis)
_ZERO_R_CM = 1e-12  # below this the direction of a point seen from the dwell is undefined (theta := 90 deg)
_R0_CM = 1.0
_THETA0_RAD = 0.5 * math.pi
_SUPPORTED_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))


# --------------------------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------------------------
def _nodes_per_unit(nodes: np.ndarray, what: str) -> int:
    for n in (1, 2, 4, 5, 10, 20, 40, 50, 100, 200):
        x = nodes * n
        if np.all(np.abs(x - np.round(x)) < 1e-7):
            return n
    raise ValueError(f"{what} nodes {nodes} do not fall on a uniform grid of spacing >= 1/200")


def _g_line(src: TG43Source, r_cm, theta_rad) -> float:
    """Scalar G_L (cm^-2), used for the reference value G_L(r0, theta0)."""
    y = r_cm * math.sin(theta_rad)
    c = r_cm * r_cm - 0.25 * src.active_length_cm ** 2
    u = src.active_length_cm * y
    return math.atan2(u, c) / u if u > 0 else 1.0 / c


@dataclass(frozen=True, eq=False)
class _Tables:
    """Uniform-grid lookup tables of one source for one dtype and one output scale (read-only arrays)."""

    dtype: np.dtype
    n_r_per_cm: float
    n_t_per_deg: float
    nr: int  # r nodes 0, 1/n_r, ..., last g_L node
    nt: int  # folded-angle nodes 0, 1/n_t, ..., 90 deg
    half_len2: float  # (L/2)^2, cm^2
    length: float  # L, cm
    r_floor: float
    r_floor2: float
    rg_max: float  # last g_L node, cm
    g_ext_slope: float  # d ln g / dr beyond rg_max, 1/cm
    # per cell, flat index (half * nr + i) * nt + j, half 0 = tip side (theta = theta'), 1 = cable side
    c0: np.ndarray  # F bilinear coefficients: F = c0 + a c1 + b (c2 + a c3), a/b = fractions in r/theta'
    c1: np.ndarray
    c2: np.ndarray
    c3: np.ndarray
    g0: np.ndarray  # scale * Lambda / G_L(r0,theta0) * g_L(r_i), repeated over theta'
    gs: np.ndarray  # increment of g0 to the next r node


def _tables(src: TG43Source, dtype_str: str, scale: float) -> _Tables:
    """Tables whose g coefficients include ``scale`` (output unit per cGy h^-1 U^-1, times S_K)."""
    if scale == 1.0:
        return _base_tables(src, dtype_str)
    return _scaled_tables(src, dtype_str, scale)


@functools.lru_cache(maxsize=8)
def _scaled_tables(src: TG43Source, dtype_str: str, scale: float) -> _Tables:
    base = _base_tables(src, dtype_str)

    def scaled(a):
        a = (a.astype(np.float64) * scale).astype(base.dtype)
        a.setflags(write=False)
        return a

    return dataclasses.replace(base, g0=scaled(base.g0), gs=scaled(base.gs))


@functools.lru_cache(maxsize=None)
def _base_tables(src: TG43Source, dtype_str: str) -> _Tables:
    """Uniform-grid tables of a source in cGy h^-1 U^-1 (cached per source and dtype)."""
    name = src.name
    dtype = np.dtype(dtype_str)
    rf, tf, ff = src.anisotropy_r_cm, src.anisotropy_theta_deg, src.anisotropy
    rg, gg = src.radial_r_cm, src.radial_dose
    if rf[-1] > rg[-1] + 1e-12:
        raise ValueError(f"{name}: F table extends beyond the g_L table; not supported")
    n_r = _nodes_per_unit(np.concatenate([rf, rg]), f"{name} r")
    n_t = _nodes_per_unit(tf, f"{name} theta")
    nr = int(round(rg[-1] * n_r)) + 1
    nt = int(round(90.0 * n_t)) + 1  # nodes of the folded angle theta' = min(theta, 180 - theta) in [0, 90]
    ru = np.arange(nr) / n_r
    tu = np.arange(nt) / n_t
    f_r = np.array([np.interp(ru, rf, row) for row in ff])  # (n_theta_table, nr): linear in r, constant outside
    halves = []
    for theta in (tu, 180.0 - tu):  # tip half (z >= 0), cable half (z < 0)
        fu = np.array([np.interp(theta, tf, f_r[:, i]) for i in range(nr)])  # (nr, nt): then linear in theta
        p = np.pad(fu, ((0, 1), (0, 1)), mode="edge")  # edge padding: the last cell row/column has zero slope
        halves.append((p[:-1, :-1], p[1:, :-1] - p[:-1, :-1], p[:-1, 1:] - p[:-1, :-1],
                       p[1:, 1:] - p[1:, :-1] - p[:-1, 1:] + p[:-1, :-1]))
    c0, c1, c2, c3 = (np.concatenate([h[i] for h in halves]) for i in range(4))  # (2 nr, nt), half-major
    gu = np.interp(ru, rg, gg)
    k = src.dose_rate_constant / _g_line(src, _R0_CM, _THETA0_RAD)
    gp = np.append(gu, gu[-1]) * k
    g0 = np.tile(np.repeat(gp[:-1, None], nt, axis=1), (2, 1))
    gs = np.tile(np.repeat((gp[1:] - gp[:-1])[:, None], nt, axis=1), (2, 1))

    def flat(a):
        a = np.ascontiguousarray(a, dtype=dtype).ravel()
        a.setflags(write=False)
        return a

    return _Tables(
        dtype=dtype, n_r_per_cm=float(n_r), n_t_per_deg=float(n_t), nr=nr, nt=nt,
        half_len2=0.25 * src.active_length_cm ** 2, length=src.active_length_cm,
        r_floor=src.r_floor_cm, r_floor2=src.r_floor_cm ** 2,
        rg_max=float(rg[-1]), g_ext_slope=float(math.log(gg[-1] / gg[-2]) / (rg[-1] - rg[-2])),
        c0=flat(c0), c1=flat(c1), c2=flat(c2), c3=flat(c3), g0=flat(g0), gs=flat(gs),
    )


# --------------------------------------------------------------------------------------------------------------
# kernel
# --------------------------------------------------------------------------------------------------------------
class _Work:
    """Per-thread scratch buffers (flat, reshaped to the block shape on use)."""

    _F = ("r", "a", "fi", "b", "fj", "t", "s")
    _D = ("r2d", "zd", "y2d")

    def __init__(self, size: int, dtype: np.dtype):
        self.size = size
        self.f = {k: np.empty(size, dtype) for k in self._F}
        self.d = {k: np.empty(size, np.float64) for k in self._D}
        self.f32 = {k: np.empty(size, dtype) for k in ("r2", "z", "y")} if dtype != np.float64 else None
        self.ik = np.empty(size, np.intp)
        self.mask = np.empty(size, bool)
        self.out = np.empty(size, dtype)
        self.near: list = []

    def get(self, shape):
        n = int(np.prod(shape))
        f = {k: v[:n].reshape(shape) for k, v in self.f.items()}
        d = {k: v[:n].reshape(shape) for k, v in self.d.items()}
        f32 = None if self.f32 is None else {k: v[:n].reshape(shape) for k, v in self.f32.items()}
        return f, d, f32, self.ik[:n].reshape(shape), self.mask[:n].reshape(shape), self.out[:n].reshape(shape)


def _core(tab: _Tables, r2, z, y, out, f, ik, mask):
    """Un-floored TG-43 rate for arrays r2 (cm^2), z (cm), y (cm, >= _TINY_Y_CM), written to ``out``.

    ``f`` holds scratch arrays of the same shape (keys of ``_Work._F``), ``ik`` an intp scratch, ``mask`` a bool
    scratch.  Values for r < r_floor are meaningless (finite or not) and must be replaced by the caller.
    """
    r, a, fi, b, fj, t, s = (f[k] for k in _Work._F)
    np.sqrt(r2, out=r)
    # r cell index and fraction on the uniform r grid (clamped: F constant, g handled below, beyond the table)
    np.multiply(r, tab.n_r_per_cm, out=a)
    np.minimum(a, tab.nr - 1, out=a)
    np.floor(a, out=fi)  # fi = nr-1 only with a = 0 (and that padded cell row is flat in r)
    np.subtract(a, fi, out=a)
    # folded angle theta' = atan2(y, |z|) in [0, 90] deg (full relative precision next to both axis ends);
    # z < 0 (cable side) selects the table half tabulated at theta = 180 - theta'
    np.abs(z, out=t)
    np.arctan2(y, t, out=b)
    np.multiply(b, 180.0 / math.pi * tab.n_t_per_deg, out=b)
    np.floor(b, out=fj)  # fj = nt-1 only at theta' = 90 (+ rounding); the padded cell column is flat in theta
    np.subtract(b, fj, out=b)
    np.signbit(z, out=mask)
    np.multiply(mask, tab.dtype.type(tab.nr), out=t)
    np.add(fi, t, out=fi)
    np.multiply(fi, tab.nt, out=fi)
    np.add(fi, fj, out=fi)
    np.copyto(ik, fi, casting="unsafe")
    # F = c0 + a c1 + b (c2 + a c3)
    np.take(tab.c3, ik, out=t, mode="clip")
    np.multiply(t, a, out=t)
    np.take(tab.c2, ik, out=s, mode="clip")
    np.add(t, s, out=t)
    np.multiply(t, b, out=t)
    np.take(tab.c1, ik, out=s, mode="clip")
    np.multiply(s, a, out=s)
    np.add(t, s, out=t)
    np.take(tab.c0, ik, out=s, mode="clip")
    np.add(t, s, out=t)
    # scaled g_L = g0 + a gs
    np.take(tab.gs, ik, out=s, mode="clip")
    np.multiply(s, a, out=s)
    np.take(tab.g0, ik, out=fj, mode="clip")
    np.add(s, fj, out=s)
    np.multiply(t, s, out=t)
    # G_L = atan2(L y, r^2 - L^2/4) / (L y)
    np.subtract(r2, tab.half_len2, out=s)
    np.multiply(y, tab.length, out=b)
    np.arctan2(b, s, out=fj)
    np.divide(fj, b, out=fj)
    np.multiply(fj, t, out=out)
    # log-linear g_L extrapolation beyond the last node
    np.greater(r, tab.rg_max, out=mask)
    if mask.any():
        sel = np.nonzero(mask)
        rr = r[sel].astype(np.float64)
        out[sel] *= np.exp(tab.g_ext_slope * (rr - tab.rg_max)).astype(out.dtype)


def _core_alloc(tab: _Tables, r2, z, y):
    """:func:`_core` on small 1D float64 arrays with freshly allocated scratch."""
    n = r2.size
    f = {k: np.empty(n, tab.dtype) for k in _Work._F}
    out = np.empty(n, tab.dtype)
    with np.errstate(all="ignore"):
        _core(tab, r2, z, y, out, f, np.empty(n, np.intp), np.empty(n, bool))
    return out


def _floored(tab64: _Tables, r, z, y):
    """Values for r < r_floor (1D float64 arrays r, z, y in cm): blend of the floor-sphere values (see module doc)."""
    rf = tab64.r_floor
    ok = r > _ZERO_R_CM
    s = rf / np.where(ok, r, 1.0)
    zf = np.where(ok, z * s, 0.0)
    yf = np.maximum(np.where(ok, y * s, rf), _TINY_Y_CM)
    n = r.size
    r2 = np.full(n + 1, tab64.r_floor2)
    vals = _core_alloc(tab64, r2, np.append(zf, 0.0), np.append(yf, rf))
    w = np.minimum(r / rf, 1.0)
    return w * vals[:n] + (1.0 - w) * vals[n]


# --------------------------------------------------------------------------------------------------------------
# geometry preparation
# --------------------------------------------------------------------------------------------------------------
def _as_xyz(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (k, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    if a.size and np.abs(a).max() > _MAX_ABS_COORD_MM:
        raise ValueError(f"{name}: |coordinate| above {_MAX_ABS_COORD_MM:g} mm")
    return a


def _unit_directions(dirs, n: int) -> np.ndarray:
    d = np.asarray(dirs, dtype=np.float64)
    if d.shape != (n, 3):
        raise ValueError(f"dwell_directions must have shape ({n}, 3), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError("dwell_directions contains non-finite values")
    norm = np.sqrt(np.einsum("ij,ij->i", d, d))
    bad = np.flatnonzero(~(norm > 1e-12))
    if bad.size:
        raise ValueError(f"dwell_directions has zero-length vectors at indices {bad[:10].tolist()}")
    return d / norm[:, None]


def _to_cm(points_mm: np.ndarray, dwells_mm: np.ndarray):
    """THE mm -> cm conversion: coordinates centred at the dwell centroid (for GEMM accuracy), in cm."""
    origin = dwells_mm.mean(axis=0) if dwells_mm.shape[0] else np.zeros(3)
    return (points_mm - origin) / MM_PER_CM, (dwells_mm - origin) / MM_PER_CM


@dataclass(frozen=True, eq=False)
class _Geometry:
    """Centred cm coordinates and the GEMM operands of the matrix path.

    With ``a = [p, 1]`` (m, 4): ``z = a @ b_z`` and ``(p - q) x u = (a @ b_wx, a @ b_wy, a @ b_wz)``, so that
    ``y^2 = |(p - q) x u|^2`` and ``r^2 = z^2 + y^2`` carry no cancellation (full relative precision also
    next to the axis).
    """

    m: int
    n: int
    a: np.ndarray  # (m, 4): [p, 1]
    b_z: np.ndarray  # (4, n): [u, -q.u]
    b_wx: np.ndarray  # (4, n): x component of p x u - q x u
    b_wy: np.ndarray
    b_wz: np.ndarray


def _geometry(points_mm, dwell_positions_mm, dwell_directions) -> _Geometry:
    pts = _as_xyz(points_mm, "points_mm")
    dw = _as_xyz(dwell_positions_mm, "dwell_positions_mm")
    u = _unit_directions(dwell_directions, dw.shape[0])
    p, q = _to_cm(pts, dw)
    m, n = p.shape[0], q.shape[0]
    a = np.empty((m, 4))
    a[:, :3] = p
    a[:, 3] = 1.0
    qu = np.cross(q, u)
    zero = np.zeros(n)
    ux, uy, uz = u.T
    b_z = np.ascontiguousarray(np.stack([ux, uy, uz, -np.einsum("ij,ij->i", q, u)]))
    b_wx = np.ascontiguousarray(np.stack([zero, uz, -uy, -qu[:, 0]]))
    b_wy = np.ascontiguousarray(np.stack([-uz, zero, ux, -qu[:, 1]]))
    b_wz = np.ascontiguousarray(np.stack([uy, -ux, zero, -qu[:, 2]]))
    return _Geometry(m, n, a, b_z, b_wx, b_wy, b_wz)


def _block_rates(tab: _Tables, geo: _Geometry, i0, i1, j0, j1, work: _Work, out):
    """Dose rates of points i0:i1 x dwells j0:j1 into ``out`` (shape (i1-i0, j1-j0), any strides).

    Pairs with r < r_floor get 0 in ``out`` and are appended to ``work.near`` as (i, j, r, z, y) arrays.
    """
    shape = (i1 - i0, j1 - j0)
    f, d, f32, ik, mask, _ = work.get(shape)
    r2d, zd, y2d = d["r2d"], d["zd"], d["y2d"]
    a = geo.a[i0:i1]
    np.matmul(a, geo.b_z[:, j0:j1], out=zd)
    np.matmul(a, geo.b_wx[:, j0:j1], out=y2d)
    np.multiply(y2d, y2d, out=y2d)
    np.matmul(a, geo.b_wy[:, j0:j1], out=r2d)
    np.multiply(r2d, r2d, out=r2d)
    np.add(y2d, r2d, out=y2d)
    np.matmul(a, geo.b_wz[:, j0:j1], out=r2d)
    np.multiply(r2d, r2d, out=r2d)
    np.add(y2d, r2d, out=y2d)
    np.multiply(zd, zd, out=r2d)
    np.add(r2d, y2d, out=r2d)
    np.maximum(y2d, _TINY_Y_CM * _TINY_Y_CM, out=y2d)
    np.less(r2d, tab.r_floor2, out=mask)
    near = None
    if mask.any():  # pairs inside the floor sphere: recorded now (float64), evaluated later in one batch
        flat = np.flatnonzero(mask)
        near = np.divmod(flat, shape[1])
        work.near.append((near[0] + i0, near[1] + j0, np.sqrt(r2d[near]), zd[near], np.sqrt(y2d[near])))
    if f32 is None:
        np.sqrt(y2d, out=y2d)
        r2, z, y = r2d, zd, y2d
    else:
        r2, z, y = f32["r2"], f32["z"], f32["y"]
        np.copyto(r2, r2d, casting="same_kind")
        np.copyto(z, zd, casting="same_kind")
        np.copyto(y, y2d, casting="same_kind")
        np.sqrt(y, out=y)
        np.maximum(y, _TINY_Y_CM, out=y)  # y2d's floor underflows in float32
    _core(tab, r2, z, y, out, f, ik, mask)
    if near is not None:
        out[near] = 0.0  # placeholder, replaced/added by _near_pairs


# --------------------------------------------------------------------------------------------------------------
# threading
# --------------------------------------------------------------------------------------------------------------
def _n_threads() -> int:
    env = os.environ.get("JOINTOPT_DOSE_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"JOINTOPT_DOSE_THREADS must be an integer, got {env!r}") from None
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        n = os.cpu_count() or 1
    return max(1, min(8, n))


def _block_shape(m: int, n: int) -> tuple[int, int]:
    bn = max(1, min(n, _BLOCK_PAIRS))
    bm = max(1, min(m, _BLOCK_PAIRS // bn))
    return bm, bn


def _run_rows(m: int, bm: int, job):
    """Run ``job(i0, i1, work_index)`` over row blocks, in threads when worthwhile; deterministic results."""
    starts = list(range(0, m, bm))
    nthreads = min(_n_threads(), len(starts))
    if nthreads <= 1:
        for i0 in starts:
            job(i0, min(m, i0 + bm), 0)
        return
    lock = threading.Lock()
    it = iter(starts)

    def worker(w):
        while True:
            with lock:
                i0 = next(it, None)
            if i0 is None:
                return
            job(i0, min(m, i0 + bm), w)

    with ThreadPoolExecutor(max_workers=nthreads) as ex:
        for fut in [ex.submit(worker, w) for w in range(nthreads)]:
            fut.result()


def _near_pairs(works, tab64: _Tables):
    """All recorded floor-sphere pairs, sorted by (point, dwell) for determinism, with their floored rates."""
    recs = [rec for w in works.values() for rec in w.near]
    if not recs:
        return None
    gi, gj, rr, zz, yy = (np.concatenate(c) for c in zip(*recs))
    order = np.lexsort((gj, gi))
    gi, gj, rr, zz, yy = gi[order], gj[order], rr[order], zz[order], yy[order]
    vals = np.empty(gi.size)
    for k0 in range(0, gi.size, _BLOCK_PAIRS):
        sl = slice(k0, k0 + _BLOCK_PAIRS)
        vals[sl] = _floored(tab64, rr[sl], zz[sl], yy[sl])
    return gi, gj, vals


def _check_dtype(dtype) -> np.dtype:
    dt = np.dtype(dtype)
    if dt not in _SUPPORTED_DTYPES:
        raise ValueError(f"dtype must be float64 or float32, got {dt}")
    return dt


def _check_strength(s) -> float:
    s = float(s)
    if not (math.isfinite(s) and s >= 0):
        raise ValueError(f"air_kerma_strength_U must be finite and >= 0, got {s}")
    return s


# --------------------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------------------
def dose_rate_matrix(points_mm, dwell_positions_mm, dwell_directions, source=DEFAULT_SOURCE,
                     air_kerma_strength_U=DEFAULT_AIR_KERMA_STRENGTH_U, dtype=np.float64):
    """Dose-rate influence matrix, Gy per second of dwell time.

    Parameters
    ----------
    points_mm : (m, 3) float
        Calculation points, mm.
    dwell_positions_mm : (n, 3) float
        Dwell positions (centre of the active source), mm.
    dwell_directions : (n, 3) float
        Source axis at each dwell pointing to the source tip (normalised here; zero vectors raise ValueError).
    source : str
        One of :func:`available_sources` (default ``"GammaMedPlus-HDR"``), or a :class:`TG43Source`.
    air_kerma_strength_U : float
        S_K in U (cGy cm^2 h^-1).
    dtype : numpy.float64 or numpy.float32
        Output (and kernel) precision; the geometry stage is float64 in both cases.

    Returns
    -------
    (m, n) ndarray of ``dtype``: ``D[i, j]`` = dose rate at point i from dwell j, Gy/s.
    """
    dt = _check_dtype(dtype)
    src = get_source(source)
    sk = _check_strength(air_kerma_strength_U)
    geo = _geometry(points_mm, dwell_positions_mm, dwell_directions)
    m, n = geo.m, geo.n
    out = np.empty((m, n), dt)
    if m == 0 or n == 0:
        return out
    scale = sk * CGY_PER_H_TO_GY_PER_S
    tab = _tables(src, dt.str, scale)
    tab64 = _tables(src, np.dtype(np.float64).str, scale)
    bm, bn = _block_shape(m, n)
    works: dict[int, _Work] = {}

    def job(i0, i1, w):
        work = works.get(w)
        if work is None:
            work = works[w] = _Work(bm * bn, dt)
        with np.errstate(all="ignore"):
            for j0 in range(0, n, bn):
                j1 = min(n, j0 + bn)
                _block_rates(tab, geo, i0, i1, j0, j1, work, out[i0:i1, j0:j1])

    _run_rows(m, bm, job)
    near = _near_pairs(works, tab64)
    if near is not None:
        out[near[0], near[1]] = near[2]
    return out


def dose_gy(points_mm, dwell_positions_mm, dwell_directions, dwell_times_s, source=DEFAULT_SOURCE,
            air_kerma_strength_U=DEFAULT_AIR_KERMA_STRENGTH_U):
    """Dose at points for given dwell times, Gy (float64), without building the full matrix.

    Parameters
    ----------
    points_mm : (m, 3) float
    dwell_positions_mm : (n, 3) float
    dwell_directions : (n, 3) float
    dwell_times_s : (n,) float
        Dwell times, s (linear: any real values are accepted; dwells with time exactly 0 are skipped).
    source, air_kerma_strength_U : see :func:`dose_rate_matrix`.

    Returns
    -------
    (m,) float64 ndarray, Gy.  Equals ``dose_rate_matrix(...) @ dwell_times_s`` to rounding.
    """
    src = get_source(source)
    sk = _check_strength(air_kerma_strength_U)
    t = np.asarray(dwell_times_s, dtype=np.float64)
    dw = np.asarray(dwell_positions_mm, dtype=np.float64)
    if dw.ndim != 2 or t.shape != (dw.shape[0],):
        raise ValueError(f"dwell_times_s must have shape (n,) matching dwell_positions_mm, got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("dwell_times_s contains non-finite values")
    geo_all = _geometry(points_mm, dw, dwell_directions)  # validates everything
    keep = np.flatnonzero(t != 0.0)
    m = geo_all.m
    res = np.zeros(m)
    if m == 0 or keep.size == 0:
        return res
    geo = _geometry(points_mm, dw[keep], np.asarray(dwell_directions, dtype=np.float64)[keep]) \
        if keep.size < t.size else geo_all
    tk = t[keep]
    n = tk.size
    scale = sk * CGY_PER_H_TO_GY_PER_S
    tab = _tables(src, np.dtype(np.float64).str, scale)
    bm, bn = _block_shape(m, n)
    works: dict[int, _Work] = {}

    def job(i0, i1, w):
        work = works.get(w)
        if work is None:
            work = works[w] = _Work(bm * bn, np.dtype(np.float64))
        acc = np.zeros(i1 - i0)
        with np.errstate(all="ignore"):
            for j0 in range(0, n, bn):
                j1 = min(n, j0 + bn)
                buf = work.out[: (i1 - i0) * (j1 - j0)].reshape(i1 - i0, j1 - j0)
                _block_rates(tab, geo, i0, i1, j0, j1, work, buf)
                acc += buf @ tk[j0:j1]
        res[i0:i1] = acc

    _run_rows(m, bm, job)
    near = _near_pairs(works, tab)
    if near is not None:
        np.add.at(res, near[0], near[2] * tk[near[1]])
    return res


def along_away(source, z_cm, y_cm):
    """TG-43 dose rate per unit air-kerma strength in an along-away grid, cGy h^-1 U^-1.

    Parameters
    ----------
    source : str
        One of :func:`available_sources` (or a :class:`TG43Source`).
    z_cm : array_like
        Distance along the source axis from the active centre, cm (+ = tip side).
    y_cm : array_like
        Distance away from the axis, cm (the sign is ignored).  ``z_cm`` and ``y_cm`` broadcast.

    Returns
    -------
    ndarray of the broadcast shape, float64.  ``along_away(s, 0, 1) == Lambda`` for every source.
    """
    src = get_source(source)
    z, y = np.broadcast_arrays(np.asarray(z_cm, dtype=np.float64), np.asarray(y_cm, dtype=np.float64))
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
        raise ValueError("z_cm and y_cm must be finite")
    shape = z.shape
    zf = np.ascontiguousarray(z).ravel()
    yf = np.abs(np.ascontiguousarray(y).ravel())
    tab = _tables(src, np.dtype(np.float64).str, 1.0)
    out = np.empty(zf.size)
    for i0 in range(0, zf.size, _BLOCK_PAIRS):
        sl = slice(i0, min(zf.size, i0 + _BLOCK_PAIRS))
        zz, yy = zf[sl], yf[sl]
        r2 = zz * zz + yy * yy
        out[sl] = _core_alloc(tab, r2, zz, np.maximum(yy, _TINY_Y_CM))
        near = np.flatnonzero(r2 < tab.r_floor2)
        if near.size:
            out[sl][near] = _floored(tab, np.sqrt(r2[near]), zz[near], yy[near])
    return out.reshape(shape)
