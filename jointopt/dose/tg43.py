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
Coordinates are centred at the dwell centroid and converted to cm in float64.  The kernel
(:mod:`jointopt.dose._kernel`, compiled by numba) computes every pair (point, dwell) on its own in float64:
``d = p - q``, ``z = d . u`` and ``y^2 = |d x u|^2`` (no cancellation next to the axis), ``r^2 = z^2 + y^2``;
``theta'`` and ``beta`` by a branch-free polynomial arctangent (reduction to |t| <= tan(pi/16), a degree-6
polynomial in t^2; within a few ulp of ``numpy.arctan2``), then the F and g_L look-ups (F from the four nodes of
its cell, the same bilinear arithmetic as on the published grid).  Per point, chunks of 256 dwells go through
two passes: geometry, both arctangents and the table cell in a loop that LLVM vectorizes (4 pairs per AVX2
instruction), then the table look-ups and, for the few pairs that need them, the floor rule (their z and y are
computed again by the same code, so they are the same numbers) and the g_L extrapolation.  Only multiply-add
contraction (FMA) is allowed beyond IEEE arithmetic (``fastmath={"contract"}``: no re-association, no NaN/inf
assumptions).  The float64 results agree with the earlier numpy kernel to < 1e-13 relative everywhere, the
floor region included; ``dtype=float32`` returns the float64 values rounded once (earlier: a float32 kernel,
~5e-7).  :func:`dose_gy` sums each point's rates over the dwells in order, without storing the matrix.

Speed (``python scripts/bench_dose.py --one-core --against-module OLD_TG43_PY``, 20 000 points x 500 dwells,
float64, one thread, AMD EPYC with AVX2): ~85 M pairs/s, 5.1-5.2x the numpy kernel it replaced (13-16 M pairs/s,
two ``numpy.arctan2`` per pair), measured side by side in one process (float32 4.2x, :func:`dose_gy` 4.7x);
~150 M pairs/s on 2 threads.  The kernel is compiled on the first call after an install (~4-5 s) and cached on disk
next to the module (numba's ``cache=True``); a new process then loads it in ~0.5 s, numba's import included,
on its first dose call (not on ``import jointopt``).

Rows of the matrix are computed in blocks of about 32k pairs distributed over threads (the compiled kernel
releases the GIL); as every pair is computed alone by the same machine code, results are deterministic, bit for
bit, whatever the number of threads.  ``JOINTOPT_DOSE_THREADS`` sets the number of threads (default: the CPUs
available to the process, at most 8).  Memory: the result plus a few kB of scratch per thread.
"""
from __future__ import annotations

import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..parallel import available_cpus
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

_BLOCK_PAIRS = 32768  # pairs per thread job (row blocks of about this many pairs)
_MAX_ABS_COORD_MM = 1e9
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


def _read_only(a) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _kernel_tables(src: TG43Source, scale: float) -> tuple:
    """The kernel's table tuple (layout in :mod:`jointopt.dose._kernel`); g includes ``scale`` (output unit per
    cGy h^-1 U^-1, times S_K)."""
    if scale == 1.0:
        return _base_tables(src)
    return _scaled_tables(src, scale)


@functools.lru_cache(maxsize=8)
def _scaled_tables(src: TG43Source, scale: float) -> tuple:
    base = _base_tables(src)
    return (base[0], _read_only(base[1] * scale)) + base[2:]


@functools.lru_cache(maxsize=None)
def _base_tables(src: TG43Source) -> tuple:
    """Uniform-grid tables of a source in cGy h^-1 U^-1 (cached per source)."""
    name = src.name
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
    # F nodes of both halves, (2, nr + 1, nt + 1): tip half (z >= 0) at theta = theta', cable half (z < 0) at
    # theta = 180 - theta'; edge padding, so that the last cell row/column has zero slope
    fnodes = np.stack([np.pad(np.array([np.interp(theta, tf, f_r[:, i]) for i in range(nr)]), ((0, 1), (0, 1)),
                              mode="edge") for theta in (tu, 180.0 - tu)])  # linear in theta after linear in r
    gu = np.interp(ru, rg, gg)
    k = src.dose_rate_constant / _g_line(src, _R0_CM, _THETA0_RAD)
    gp = np.append(gu, gu[-1]) * k
    gtab = np.stack([gp[:-1], gp[1:] - gp[:-1]], axis=1)  # (nr, 2): g_L at node i, increment to node i + 1
    return (_read_only(fnodes.ravel()), _read_only(gtab), float(n_r), nr, 180.0 / math.pi * n_t, nt,
            0.25 * src.active_length_cm ** 2, float(src.active_length_cm), float(src.r_floor_cm),
            float(src.r_floor_cm) ** 2, float(rg[-1]), float(math.log(gg[-1] / gg[-2]) / (rg[-1] - rg[-2])))


@functools.lru_cache(maxsize=1)
def _kernel_rows():
    """The compiled kernel's entry point, :func:`jointopt.dose._kernel.rows` (imported on first use: numba's
    import and the cached machine code cost ~1 s, which ``import jointopt`` should not pay)."""
    from ._kernel import rows

    return rows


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
    """THE mm -> cm conversion: coordinates centred at the dwell centroid, in cm."""
    origin = dwells_mm.mean(axis=0) if dwells_mm.shape[0] else np.zeros(3)
    return (points_mm - origin) / MM_PER_CM, (dwells_mm - origin) / MM_PER_CM


@dataclass(frozen=True, eq=False)
class _Geometry:
    """Centred cm coordinates in the kernel's layout."""

    m: int
    n: int
    p: np.ndarray  # (m, 3) points, cm, C-contiguous
    dw: np.ndarray  # (6, n) dwell positions (rows 0-2, cm) and unit source axes to the tip (rows 3-5)


def _geometry(points_mm, dwell_positions_mm, dwell_directions) -> _Geometry:
    pts = _as_xyz(points_mm, "points_mm")
    dw = _as_xyz(dwell_positions_mm, "dwell_positions_mm")
    u = _unit_directions(dwell_directions, dw.shape[0])
    p, q = _to_cm(pts, dw)
    return _Geometry(p.shape[0], q.shape[0], np.ascontiguousarray(p), np.ascontiguousarray(np.hstack([q, u]).T))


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
    return max(1, min(8, available_cpus()))


def _run_rows(m: int, n: int, job):
    """Run ``job(i0, i1)`` over row blocks of about _BLOCK_PAIRS pairs, in threads when there are several blocks
    (the kernel releases the GIL; each thread takes the next block when done).  Every pair is computed on its
    own, so the thread count never changes a bit of the result."""
    bm = max(1, _BLOCK_PAIRS // max(1, n))
    starts = list(range(0, m, bm))
    nthreads = min(_n_threads(), len(starts))
    if nthreads <= 1:
        for i0 in starts:
            job(i0, min(m, i0 + bm))
        return
    lock = threading.Lock()
    it = iter(starts)

    def worker():
        while True:
            with lock:
                i0 = next(it, None)
            if i0 is None:
                return
            job(i0, min(m, i0 + bm))

    with ThreadPoolExecutor(max_workers=nthreads) as ex:
        for fut in [ex.submit(worker) for _ in range(nthreads)]:
            fut.result()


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
        Output precision; the kernel computes in float64 and rounds each value once to ``dtype``.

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
    tab = _kernel_tables(src, sk * CGY_PER_H_TO_GY_PER_S)
    rows = _kernel_rows()
    none = np.empty(0)
    _run_rows(m, n, lambda i0, i1: rows(geo.p, geo.dw, none, i0, i1, tab, out, none))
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
    (m,) float64 ndarray, Gy.  Equals ``dose_rate_matrix(...) @ dwell_times_s`` to rounding (each point's sum
    runs over the dwells in order).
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
    tk = np.ascontiguousarray(t[keep])
    tab = _kernel_tables(src, sk * CGY_PER_H_TO_GY_PER_S)
    rows = _kernel_rows()
    none = np.empty((0, 0))
    _run_rows(m, geo.n, lambda i0, i1: rows(geo.p, geo.dw, tk, i0, i1, tab, none, res))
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
    # the source frame as a geometry: points (0, |y|, z) around one dwell at the origin pointing along +z
    # (z = d . u and y^2 = |d x u|^2 come out as z and y * y exactly)
    p = np.stack([np.zeros(z.size), np.abs(np.ravel(y)), np.ravel(z)], axis=1)
    dw = np.array([[0.0], [0.0], [0.0], [0.0], [0.0], [1.0]])
    out = np.empty((z.size, 1))
    none = np.empty(0)
    _kernel_rows()(p, dw, none, 0, z.size, _kernel_tables(src, 1.0), out, none)
    return out.reshape(z.shape)
