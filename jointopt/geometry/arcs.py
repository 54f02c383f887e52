"""Pure geometry on numpy arrays (lengths in mm, case frame).

Circular-arc steering follows Garg et al. 2013, eqs. 3-6 (after Patil & Alterovitz 2010). A state is a
position ``p`` and a unit tangent ``t``; the twist ``phi`` of the seed's SE(3) frames is implicit because a
channel is rotationally symmetric about its axis, so the next arc's plane is simply the plane spanned by ``t``
and the target point. In the seed's local frame (z = tangent) with ``q = (x, y, z)``:

* ``a = z`` is the distance along the tangent and ``b = sqrt(x^2 + y^2)`` the distance off it;
* eq. 3: ``r = (a^2 + b^2) / (2 b)``, written here as the curvature ``kappa = 1 / r = 2 b / (a^2 + b^2)``;
* eq. 5: ``theta = atan2(a, r - b) = atan2(a kappa, 1 - b kappa)`` and ``l = r theta``;
* eq. 6: the reachability distance is ``l`` when ``r >= r_min`` and ``theta >= 0``, infinity otherwise.

A straight line is the ``kappa = 0`` arc; every formula below has its small-curvature series so that
straight and nearly straight arcs are exact.
"""
from __future__ import annotations

import numpy as np

from ._arcs_kernel import _KAPPA_SERIES  # below this curvature (1/mm) the series forms are used
from ._arcs_kernel import sample_arc as _sample_arc_compiled
from .vectors import any_perpendicular



def steer(p_mm: np.ndarray, t: np.ndarray, q_mm: np.ndarray):
    """Circular arc from states ``(p, t)`` to the point ``q`` (seed eqs. 3-5), vectorized over states.

    p_mm : (n, 3) float, start positions
    t : (n, 3) float, unit start tangents
    q_mm : (3,) or (n, 3) float, target point(s)

    Returns ``(kappa, theta, length_mm, normal)``: curvature (1/mm, 0 for a straight line), turning angle (rad,
    may be negative = behind), arc length (mm, ``inf`` where theta < 0) and the unit bending direction
    (n, 3) (perpendicular to ``t``, towards the centre; any perpendicular for a straight line).
    """
    p_mm = np.atleast_2d(np.asarray(p_mm, dtype=float))
    t = np.atleast_2d(np.asarray(t, dtype=float))
    d = np.asarray(q_mm, dtype=float) - p_mm
    a = np.einsum("ij,ij->i", d, t)
    perp = d - a[:, None] * t
    b = np.linalg.norm(perp, axis=1)
    dist2 = a * a + b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = np.where(dist2 > 0, 2.0 * b / np.where(dist2 > 0, dist2, 1.0), 0.0)
        theta = np.arctan2(a * kappa, 1.0 - b * kappa)
        length = np.where(kappa > _KAPPA_SERIES, theta / np.where(kappa > 0, kappa, 1.0),
                          a / np.maximum(1.0 - b * kappa, 1e-300))
        normal = perp / np.where(b > 0, b, 1.0)[:, None]
    straight = b <= 0
    if straight.any():
        normal[straight] = any_perpendicular(t[straight])
    length = np.where(theta >= 0, length, np.inf)
    return kappa, theta, length, normal


def reachability_distance(p_mm, t, q_mm, min_bend_radius_mm: float) -> np.ndarray:
    """Seed eq. 6: arc length from each state to ``q`` if reachable with radius >= r_min, else ``inf``.

    Returns (n,) float. The start point itself (``q == p``) is at distance 0.
    """
    kappa, theta, length, _ = steer(p_mm, t, q_mm)
    ok = (kappa <= 1.0 / min_bend_radius_mm * (1 + 1e-12)) & (theta >= 0)
    return np.where(ok, length, np.inf)


def arc_states(p_mm, t, normal, kappa: float, s_mm: np.ndarray):
    """Positions and unit tangents at arc lengths ``s_mm`` along one arc.

    p_mm, t, normal : (3,) float; kappa : 1/mm; s_mm : (k,) float. Returns ``(points (k, 3), tangents (k, 3))``.
    Exact for every kappa >= 0 (series below 1e-6 / mm).
    """
    s = np.asarray(s_mm, dtype=float)[:, None]
    ks = kappa * s
    if kappa > _KAPPA_SERIES:
        f_t = np.sin(ks) / kappa
        f_n = (1.0 - np.cos(ks)) / kappa
    else:
        f_t = s * (1.0 - ks * ks / 6.0)
        f_n = s * ks / 2.0 * (1.0 - ks * ks / 12.0)
    points = p_mm[None, :] + f_t * t[None, :] + f_n * normal[None, :]
    tangents = np.cos(ks) * t[None, :] + np.sin(ks) * normal[None, :]
    return points, tangents


def arc_end(p_mm, t, normal, kappa: float, length_mm: float):
    """End state ``(p, t)`` of one arc (see :func:`arc_states`)."""
    pts, tans = arc_states(p_mm, t, normal, kappa, np.array([length_mm]))
    return pts[0], tans[0] / np.linalg.norm(tans[0])


def sample_arc(p_mm, t, normal, kappa: float, length_mm: float, spacing_mm: float):
    """Points along an arc, both ends included, spacing <= ``spacing_mm``. Returns ``(points, tangents)``.

    Compiled (:func:`._arcs_kernel.sample_arc`): ``np.linspace(0, length, n + 1)`` and :func:`arc_states`,
    operation for operation, without numpy's per-call overhead (the planners call this tens of thousands of
    times per plan)."""
    return _sample_arc_compiled(_vec3(p_mm), _vec3(t), _vec3(normal), float(kappa), float(length_mm), float(spacing_mm))


def _vec3(v) -> np.ndarray:
    return np.ascontiguousarray(v, dtype=np.float64).reshape(3)


def _chords_and_angles(polyline_mm: np.ndarray):
    d = np.diff(np.asarray(polyline_mm, dtype=float), axis=0)
    ln = np.linalg.norm(d, axis=1)
    u = d / np.where(ln > 0, ln, 1.0)[:, None]
    cosang = np.clip(np.einsum("ij,ij->i", u[:-1], u[1:]), -1.0, 1.0)
    sinang = np.linalg.norm(np.cross(u[:-1], u[1:]), axis=1)
    return ln, np.arctan2(sinang, cosang)


def turning_radii(polyline_mm: np.ndarray) -> np.ndarray:
    """Discrete bend radius at each interior vertex: ``c / (2 sin(angle / 2))`` with ``c`` the mean of the two
    adjacent chords and ``angle`` the turning angle between them (mm). Returns (k - 2,), ``inf`` where straight.

    Exact for points evenly spaced on a circle; with unequal chords it errs low (never reports a bend gentler
    than it is). Use :func:`bend_radius_ok` to *decide* whether a polyline respects a minimum radius.
    """
    ln, ang = _chords_and_angles(polyline_mm)
    mean_len = 0.5 * (ln[:-1] + ln[1:])
    with np.errstate(divide="ignore"):
        return np.where(ang > 1e-12, mean_len / (2.0 * np.sin(0.5 * ang)), np.inf)


def bend_radius_ok(polyline_mm: np.ndarray, min_bend_radius_mm: float, *, rel_tol: float = 1e-9) -> np.ndarray:
    """Per interior vertex: is the turning angle achievable with curvature <= 1 / r_min?

    For a curve of circular arcs with arc junctions at vertices, each chord's direction is the tangent at its
    arc midpoint, so the turning angle at a vertex is at most the curvature integral between the two chord
    midpoints. An arc of radius >= r_min over a chord ``c`` is at most ``2 r_min asin(c / (2 r_min))`` long,
    hence the exact test ``angle <= asin(c1 / 2 r_min) + asin(c2 / 2 r_min)``.
    """
    ln, ang = _chords_and_angles(polyline_mm)
    r = min_bend_radius_mm
    limit = np.arcsin(np.clip(ln[:-1] / (2 * r), 0, 1)) + np.arcsin(np.clip(ln[1:] / (2 * r), 0, 1))
    return ang <= limit * (1 + rel_tol) + 1e-12
