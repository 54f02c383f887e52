"""The clearance interpolant of the refinement NLP: the planner's clearance grid restricted to a box around the
channels, as a CasADi function, with the position bounds that keep points inside its valid part and its
measured clearance margin.

Default ``interpolation="cubic"``: ``casadi.Function.bspline`` of degree 3 whose coefficients are the grid
values (a C2 smoothing that reproduces linear fields; no fit, so it builds in milliseconds); its margin is its
largest over-estimate of the exact wall distance at ``margin_samples`` sample points of the box (x 1.25, as the
planner does for its grid), at least the grid's error, plus the case's extra margin. ``"linear"`` is CasADi's
trilinear interpolant, identical to the planner's lookup (and its margin). Sign convention: positive inside the
free space (``jointopt.channels.validity``).
"""
from __future__ import annotations

import numpy as np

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
    return casadi


class ClearanceGrid:
    """The clearance interpolant on the planner's grid restricted to a box around some channels (+ padding),
    the position bounds that keep check points inside it, and its clearance margin. Built once and shared by
    every program on the same channels (CasADi caches the interpolant's derivative functions, and the margin
    is measured once)."""

    def __init__(self, env, points, options: RefineOptions):
        """env : the planning Environment; points : sequence of (k, 3) float arrays (mm, case frame) the box must
        hold (the channels' axes or initial nodes)."""
        self.ca = casadi_module()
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
        approx = np.asarray(self.clr.map(len(pts))(pts.T)).ravel()
        exact = env.walls.clearance_mm(pts, band_mm=fld.band_mm)
        over = float(np.max(approx - exact))
        return max(float(fld.error_mm), 1.25 * over) + extra


__all__ = ["ClearanceGrid", "casadi_module"]
