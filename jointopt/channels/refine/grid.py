"""The clearance interpolant of the refinement NLP: the planner's clearance grid restricted to a box around the
channels, with the position bounds that keep points inside its valid part and its measured clearance margin.

Default ``interpolation="cubic"``: a tensor-product B-spline of degree 3 whose coefficients are the grid values
(a C2 smoothing that reproduces linear fields; no fit, so it builds in milliseconds); its margin is its largest
over-estimate of the exact wall distance at ``margin_samples`` sample points of the box (x 1.25, as the planner
does for its grid), at least the grid's error, plus the case's extra margin. ``"linear"`` is the trilinear
interpolant, identical to the planner's lookup (and its margin). Sign convention: positive inside the free
space (``jointopt.channels.validity``).

The NLP evaluates it in compiled code (:class:`TensorSpline`: value, gradient and Hessian at all its check
points in one call, far cheaper than CasADi's B-spline derivatives), through a CasADi callback
(:meth:`ClearanceGrid.callback`); :attr:`ClearanceGrid.clr` is the same interpolant as a CasADi function
(``Function.bspline`` / ``interpolant``), equal to round-off, for checks.
"""
from __future__ import annotations

import functools

import numpy as np

from .kernels import spline_eval
from .options import CHECK_POINT_INSET_MM, NODE_INSET_MM, RefineOptions

#: slack of the grid-index rounding when the clearance grid is cut to a box (in grid cells)
_GRID_INDEX_EPS = 1e-9


def casadi_module():
    """CasADi, imported when a refinement is built (a core dependency; only the refinement needs it)."""
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - casadi is a core dependency
        raise ImportError(f"channel refinement needs CasADi, which could not be imported ({exc}): "
                          "pip install casadi") from exc
    _one_blas_thread(casadi.__file__)
    return casadi


#: the threads of the OpenBLAS that CasADi's wheel bundles for IPOPT's MUMPS (one: see _one_blas_thread)
CASADI_BLAS_THREADS = 1


@functools.cache
def _one_blas_thread(casadi_file: str) -> None:
    """Run the OpenBLAS bundled with CasADi (``libcasadi-tp-openblas``, MUMPS's dense fronts) on
    CASADI_BLAS_THREADS thread(s). With its default (one thread per core) a program's result depended on the
    machine's core count (the joint program of tests/test_select.py's small case: 290 IPOPT iterations on two
    threads, 296 on one, lengths differing at 1e-10 mm), and its idle threads spin in ``sched_yield``: 9-11 s
    of system CPU in that 17 s program, taken from whatever else runs (the second refinement worker, a parallel
    test), for no shorter wall time. Only CasADi's copy is set (numpy's and scipy's OpenBLAS are their own
    libraries); where the library or its symbol is missing, nothing is done."""
    import ctypes
    from pathlib import Path

    for lib in sorted(Path(casadi_file).parent.glob("libcasadi-tp-openblas*")):
        try:
            ctypes.CDLL(str(lib)).openblas_set_num_threads(CASADI_BLAS_THREADS)
        except (OSError, AttributeError):  # pragma: no cover - another build of CasADi
            continue
        return


class ClearanceGrid:
    """The clearance interpolant on the planner's grid restricted to a box around some channels (+ padding),
    the position bounds that keep check points inside it, and its clearance margin. Built once and shared by
    every program on the same channels (the margin is measured once; the callbacks are made once per number of
    points)."""

    def __init__(self, env, points, options: RefineOptions):
        """env : the planning Environment; points : sequence of (k, 3) float arrays (mm, case frame) the box must
        hold (the channels' axes or initial nodes)."""
        self.ca = casadi_module()
        self.env, self.o = env, options
        self._box(np.vstack(points))
        self.clr = self._interpolant()
        axes, vals = self.grid_values()
        self.spline = TensorSpline(axes, vals, 3 if options.interpolation == "cubic" else 1)
        self._callbacks: dict = {}
        self.programs: dict = {}  # derivative functions of one-channel programs by shape (ChannelNLP.assemble)
        self.margin_mm = self._grid_margin()

    def fgh(self, points_mm):
        """Value (k,), gradient (k, 3) and Hessian (k, 6: xx, xy, xz, yy, yz, zz) of the interpolant at
        points (k, 3) (numpy; the NLP's interpolant, equal to :attr:`clr` up to round-off)."""
        return self.spline(points_mm)

    def callback(self, n_points: int, derivatives: bool = True):
        """CasADi function: the interpolant at ``n_points`` points, ``vec(Q)`` (3 n, point after point) ->
        ``[F; vec(G); vec(H6)]`` (10 n; gradient and Hessian point after point), evaluated by :meth:`fgh`
        (without ``derivatives``: G and H6 are zero, for the values of f and g at IPOPT's trial points). The
        last result is cached, so the IPOPT callbacks at one iterate evaluate the spline once."""
        key = (n_points, derivatives)
        cb = self._callbacks.get(key)
        if cb is None:
            name = f"clearance_{'fgh' if derivatives else 'f'}_{n_points}"
            cb = self._callbacks[key] = _spline_function(name, self.spline, n_points, derivatives)
        return cb

    def _box(self, pts):
        fld = self.env.field
        pad = self.o.box_padding_mm
        lo = np.maximum(pts.min(axis=0) - pad, fld.bounds_mm[0])
        hi = np.minimum(pts.max(axis=0) + pad, fld.bounds_mm[1])
        i0 = np.floor((lo - fld.origin_mm) / fld.spacing_mm + _GRID_INDEX_EPS).astype(int)
        i1 = np.ceil((hi - fld.origin_mm) / fld.spacing_mm - _GRID_INDEX_EPS).astype(int)
        shape = np.array(fld.values_mm.shape)
        i0 = np.clip(i0, 0, shape - 6)
        i1 = np.clip(i1, i0 + 5, shape - 1)
        self.grid_index = (i0, i1)
        self.grid_lo = fld.origin_mm + i0 * fld.spacing_mm
        self.grid_hi = fld.origin_mm + i1 * fld.spacing_mm
        # nodes stay inside the grid's valid part (the cubic B-spline sums to one from the second node on)
        # with 0.5 mm to spare: an arc between two nodes bulges out by at most h_max^2 kappa_max / 8
        inset = fld.spacing_mm + NODE_INSET_MM
        self.pos_lo = self.grid_lo + inset
        self.pos_hi = np.maximum(self.grid_hi - inset, self.pos_lo)
        # (interior check points, which are variables)
        self.valid_lo = self.grid_lo + fld.spacing_mm + CHECK_POINT_INSET_MM
        self.valid_hi = np.maximum(self.grid_hi - fld.spacing_mm - CHECK_POINT_INSET_MM, self.valid_lo)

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
        approx = self.spline.value(pts)
        exact = env.walls.clearance_mm(pts, band_mm=fld.band_mm)
        over = float(np.max(approx - exact))
        return max(float(fld.error_mm), 1.25 * over) + extra


class TensorSpline:
    """The clearance interpolant in compiled code (:func:`.kernels.spline_eval`): a tensor-product B-spline of
    degree 3 (uniform knots, basis ``j`` centred on grid node ``j``, coefficients = the grid values; CasADi's
    ``Function.bspline`` above) or 1 (trilinear), with its gradient and Hessian. Basis functions beyond the
    grid count with coefficient zero (as in CasADi's B-spline)."""

    def __init__(self, axes, values, degree: int):
        if degree not in (1, 3):  # pragma: no cover - ClearanceGrid passes 1 or 3
            raise ValueError("degree must be 1 or 3")
        self.degree = degree
        self.lo = np.array([a[0] for a in axes], dtype=float)
        self.h = float(axes[0][1] - axes[0][0])
        self.pad = 2 if degree == 3 else 0
        padded = np.pad(np.asarray(values, dtype=float), self.pad)
        self.shape = np.array(padded.shape, dtype=np.int64)
        self.coef = np.ascontiguousarray(padded).ravel()

    def value(self, points_mm) -> np.ndarray:
        """The interpolant's value at points (k, 3) -> (k,)."""
        return self(points_mm, derivatives=False)[0]

    def __call__(self, points_mm, derivatives: bool = True):
        """Value (k,), gradient (k, 3) and Hessian (k, 6: xx, xy, xz, yy, yz, zz) at points (k, 3) (without
        ``derivatives``: the value and None, None)."""
        P = np.array(np.atleast_2d(points_mm), dtype=float, order="C")  # (a writable copy: one compiled kernel)
        k = len(P)
        F = np.empty(k)
        G = np.empty((k, 3)) if derivatives else np.empty((0, 3))
        H6 = np.empty((k, 6)) if derivatives else np.empty((0, 6))
        spline_eval(self.coef, self.shape, self.lo, self.h, self.degree, self.pad, P, F, G, H6, derivatives)
        return (F, G, H6) if derivatives else (F, None, None)


def numeric_function(name: str, sizes_in, size_out: int, fn):
    """A CasADi function of dense column vectors (lengths ``sizes_in``) -> one dense column (``size_out``),
    evaluated in Python by ``fn(*inputs, out)`` on numpy views of CasADi's buffers (no copies). Keep the
    returned object alive while CasADi may call it."""
    global _CALLBACK_CLASS
    if _CALLBACK_CLASS is None:
        _CALLBACK_CLASS = _numeric_callback_class()
    return _CALLBACK_CLASS(name, [int(n) for n in sizes_in], int(size_out), fn)


def _numeric_callback_class():
    ca = casadi_module()

    class NumericCallback(ca.Callback):
        def __init__(self, name, sizes_in, size_out, fn):
            ca.Callback.__init__(self)
            self.sizes_in, self.size_out, self.fn = sizes_in, size_out, fn
            self.construct(name, {})

        def get_n_in(self):
            return len(self.sizes_in)

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(self.sizes_in[i], 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(self.size_out, 1)

        def has_eval_buffer(self):
            return True

        def eval_buffer(self, arg, res):
            self.fn(*[np.frombuffer(a, dtype=np.float64) for a in arg], np.frombuffer(res[0], dtype=np.float64))
            return 0

    return NumericCallback


def _spline_function(name, spline: TensorSpline, n: int, derivatives: bool):
    """:class:`TensorSpline` at n points as a CasADi function ``vec(Q)`` (3 n) -> ``[F; vec(G); vec(H6)]``
    (10 n; without ``derivatives`` G and H6 are zero), caching its last evaluation (IPOPT asks for f, g and
    their derivatives at one iterate in turn)."""
    last = {"key": None, "out": None}

    def fn(q, out):
        key = q.tobytes()
        if key != last["key"]:
            F, G, H6 = spline(q.reshape(n, 3), derivatives)
            last["out"] = np.concatenate([F, G.ravel(), H6.ravel()]) if derivatives else np.concatenate(
                [F, np.zeros(9 * n)])
            last["key"] = key
        out[:] = last["out"]

    return numeric_function(name, [3 * n], 10 * n, fn)


_CALLBACK_CLASS = None

__all__ = ["ClearanceGrid", "TensorSpline", "casadi_module", "numeric_function"]
