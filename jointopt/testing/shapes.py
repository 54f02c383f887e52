"""Closed meshes of the phantoms' shapes: lofted tubes (cavities, tubular organs), ellipsoids and lenses that hug
a loft's wall. Lengths in mm; every mesh watertight, winding-consistent and outward oriented."""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Sequence

import numpy as np
import trimesh


# ---------------------------------------------------------------------------
# Lofted tubes (cavities and tubular organs)
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Loft:
    """A tube swept along a centre line with elliptical cross-sections.

    ``centre(s) -> (n, 3)``, ``frame(s) -> (U, V, T)`` each ``(n, 3)`` orthonormal
    and right-handed (``U x V = T``), ``semi(s) -> (a, b)`` each ``(n,)``: the
    cross-section at arc parameter ``s`` (mm) is the ellipse
    ``centre + a cos(theta) U + b sin(theta) V``. The callables must accept
    ``s`` slightly outside ``[0, length_mm]`` (finite differences).
    """

    length_mm: float
    centre: Callable[[np.ndarray], np.ndarray]
    frame: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
    semi: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]

    def wall(self, theta: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Wall points ``(n, 3)`` at angles ``theta (n,)`` and parameters ``s (n,)``."""
        theta = np.asarray(theta, dtype=float).ravel()
        s = np.asarray(s, dtype=float).ravel()
        u, v, _ = self.frame(s)
        a, b = self.semi(s)
        return self.centre(s) + (a * np.cos(theta))[:, None] * u + (b * np.sin(theta))[:, None] * v

    def wall_normal(self, theta: np.ndarray, s: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """Outward unit normals ``(n, 3)`` of the wall, by central differences."""
        theta = np.asarray(theta, dtype=float).ravel()
        s = np.asarray(s, dtype=float).ravel()
        d_theta = self.wall(theta + h, s) - self.wall(theta - h, s)
        d_s = self.wall(theta, s + h) - self.wall(theta, s - h)
        n = np.cross(d_theta, d_s)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def metric(self, theta: float, s: float) -> tuple[float, float]:
        """Lengths (mm per unit) of d(wall)/d(theta) and d(wall)/ds at one point."""
        h = 1e-4
        th, ss = np.array([theta], dtype=float), np.array([s], dtype=float)
        d_theta = (self.wall(th + h, ss) - self.wall(th - h, ss)) / (2 * h)
        d_s = (self.wall(th, ss + h) - self.wall(th, ss - h)) / (2 * h)
        return float(np.linalg.norm(d_theta)), float(np.linalg.norm(d_s))


def _bent_loft(
    semi: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    *,
    straight_mm: float,
    bend_radius_mm: float = 50.0,
    bend_angle: float = 0.0,
    tail_mm: float = 0.0,
) -> _Loft:
    """Centre line along +z from the origin, then an arc bending towards +x in the
    x-z plane (radius ``bend_radius_mm``, angle ``bend_angle`` rad), then straight.
    With ``bend_angle = 0`` it is a straight tube of length ``straight_mm + tail_mm``."""
    arc = bend_radius_mm * bend_angle
    s1 = straight_mm + arc
    c1 = np.array(
        [bend_radius_mm * (1 - math.cos(bend_angle)), 0.0, straight_mm + bend_radius_mm * math.sin(bend_angle)]
    )

    def heading(s: np.ndarray) -> np.ndarray:
        if arc == 0.0:
            return np.zeros_like(s)
        return np.clip((s - straight_mm) / bend_radius_mm, 0.0, bend_angle)

    def centre(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        out = np.zeros((s.size, 3))
        first = s < straight_mm
        out[first, 2] = s[first]
        in_arc = (~first) & (s < s1)
        if arc > 0.0:
            psi = (s[in_arc] - straight_mm) / bend_radius_mm
            out[in_arc, 0] = bend_radius_mm * (1 - np.cos(psi))
            out[in_arc, 2] = straight_mm + bend_radius_mm * np.sin(psi)
        last = (~first) & (~in_arc)
        out[last] = c1 + (s[last] - s1)[:, None] * np.array([math.sin(bend_angle), 0.0, math.cos(bend_angle)])
        return out

    def frame(s: np.ndarray):
        psi = heading(np.asarray(s, dtype=float))
        zero = np.zeros_like(psi)
        u = np.stack([np.cos(psi), zero, -np.sin(psi)], axis=1)
        v = np.stack([zero, np.ones_like(psi), zero], axis=1)
        t = np.stack([np.sin(psi), zero, np.cos(psi)], axis=1)
        return u, v, t

    return _Loft(length_mm=s1 + tail_mm, centre=centre, frame=frame, semi=semi)


def _sheared_loft(
    semi: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    centre_xy: Callable[[np.ndarray], np.ndarray],
    *,
    z0_mm: float,
    length_mm: float,
) -> _Loft:
    """Tube with horizontal cross-sections (``U = x``, ``V = y``, ``T = z``) whose
    centre at height ``z0_mm + s`` is ``centre_xy(s) (n, 2)``; used for organs."""

    def centre(s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        xy = centre_xy(s)
        return np.column_stack([xy, z0_mm + s])

    def frame(s: np.ndarray):
        n = np.asarray(s).size
        eye = np.eye(3)
        return np.tile(eye[0], (n, 1)), np.tile(eye[1], (n, 1)), np.tile(eye[2], (n, 1))

    return _Loft(length_mm=length_mm, centre=centre, frame=frame, semi=semi)


def _cosine_profile(start: float, end: float, length_mm: float) -> Callable[[np.ndarray], np.ndarray]:
    """Smooth monotone profile from ``start`` (s = 0) to ``end`` (s >= length),
    with zero slope at both ends."""

    def f(s: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(s, dtype=float) / length_mm, 0.0, 1.0)
        return start + (end - start) * 0.5 * (1.0 - np.cos(math.pi * t))

    return f


def _semi(fa: Callable, fb: Callable) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    return lambda s: (fa(s), fb(s))


def _constant(value: float) -> Callable[[np.ndarray], np.ndarray]:
    return lambda s: np.full(np.asarray(s).size, float(value))


def _loft_mesh(
    loft: _Loft,
    *,
    n_theta: int,
    n_wall: int,
    n_base: int,
    n_cap: int,
    cap_height_mm: float,
    base_height_mm: float = 0.0,
    recess_depth_mm: float = 0.0,
    recess_radius_mm: float = 0.0,
) -> trimesh.Trimesh:
    """Closed mesh of a lofted tube.

    The start (``s = 0``) is closed by a flat elliptical disk in the plane of the
    first cross-section when ``base_height_mm == 0`` (its centre is a vertex), or
    by a dome of that height. The end (``s = length``) is closed by a dome whose
    highest point is exactly ``cap_height_mm`` beyond the last cross-section along
    its axis ``T``; optionally a smooth central recess of depth ``recess_depth_mm``
    and radius ``recess_radius_mm`` (profile ``D (1 - (r/R)^2)^2``) is carved in it.
    ``n_theta`` must be a multiple of 4 so that ring vertices lie on the extremes.
    """
    if n_theta % 4:
        raise ValueError("n_theta must be a multiple of 4")
    theta = 2.0 * math.pi * np.arange(n_theta) / n_theta
    cos_t, sin_t = np.cos(theta), np.sin(theta)

    def section(s: float):
        ss = np.array([s])
        c = loft.centre(ss)[0]
        u, v, t = (x[0] for x in loft.frame(ss))
        a, b = (x[0] for x in loft.semi(ss))
        radial = (a * cos_t)[:, None] * u + (b * sin_t)[:, None] * v  # (n_theta, 3)
        return c, t, radial

    rings: list[np.ndarray] = []
    c0, t0, radial0 = section(0.0)
    if base_height_mm == 0.0:
        bottom_pole = c0
        for j in range(1, n_base):
            rings.append(c0 + (j / n_base) * radial0)
    else:
        bottom_pole = c0 - base_height_mm * t0
        for k in range(n_base - 1, 0, -1):
            phi = 0.5 * math.pi * k / n_base
            rings.append(c0 + math.cos(phi) * radial0 - base_height_mm * math.sin(phi) * t0)

    for s in np.linspace(0.0, loft.length_mm, n_wall):
        c, _, radial = section(float(s))
        rings.append(c + radial)

    c1, t1, radial1 = section(loft.length_mm)
    rim_r = np.linalg.norm(radial1, axis=1)  # (n_theta,)
    phis = 0.5 * math.pi * np.arange(1, n_cap) / n_cap

    def recess(r: np.ndarray) -> np.ndarray:
        if recess_depth_mm == 0.0:
            return np.zeros_like(r)
        q = np.clip(1.0 - (r / recess_radius_mm) ** 2, 0.0, None)
        return recess_depth_mm * q**2

    heights = [np.sin(p) * cap_height_mm - recess(np.cos(p) * rim_r) for p in phis]
    pole_height = cap_height_mm - recess_depth_mm
    scale = cap_height_mm / max(max(float(h.max()) for h in heights), pole_height)
    for p, h in zip(phis, heights):
        rings.append(c1 + math.cos(p) * radial1 + (scale * h)[:, None] * t1)
    top_pole = c1 + scale * pole_height * t1

    n_rings = len(rings)
    vertices = np.vstack([bottom_pole[None, :], *rings, top_pole[None, :]])
    m = np.arange(n_theta)
    m1 = (m + 1) % n_theta
    faces = []
    first = 1
    faces.append(np.column_stack([np.zeros(n_theta, int), first + m1, first + m]))
    for i in range(n_rings - 1):
        a0, a1 = 1 + i * n_theta + m, 1 + i * n_theta + m1
        b0, b1 = a0 + n_theta, a1 + n_theta
        faces.append(np.column_stack([a0, a1, b1]))
        faces.append(np.column_stack([a0, b1, b0]))
    last = 1 + (n_rings - 1) * n_theta
    pole = len(vertices) - 1
    faces.append(np.column_stack([last + m, last + m1, np.full(n_theta, pole)]))
    return _finish(vertices, np.vstack(faces))


def _finish(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """Trimesh from arrays, oriented outward; raises if not a closed manifold."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64), process=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent):
        raise RuntimeError("phantom mesh is not a closed, consistently wound surface")
    if mesh.volume < 0:
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[:, ::-1].copy(), process=False)
    return mesh


# ---------------------------------------------------------------------------
# Organs
# ---------------------------------------------------------------------------


def ellipsoid_mesh(
    semi_axes_mm: Sequence[float],
    centre_mm: Sequence[float] = (0.0, 0.0, 0.0),
    rotation: np.ndarray | None = None,
    *,
    subdivisions: int = 3,
) -> trimesh.Trimesh:
    """Closed ellipsoid: an icosphere scaled by ``semi_axes_mm (3,)``, rotated by
    ``rotation (3, 3)`` (about its centre) and moved to ``centre_mm (3,)``.
    Faces: ``20 * 4**subdivisions``."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    pts = sphere.vertices * np.asarray(semi_axes_mm, dtype=float)
    if rotation is not None:
        pts = pts @ np.asarray(rotation, dtype=float).T
    return _finish(pts + np.asarray(centre_mm, dtype=float), sphere.faces)


def _wall_lens(
    loft: _Loft,
    *,
    theta0: float,
    s0_mm: float,
    half_circumferential_mm: float,
    half_axial_mm: float,
    thickness_mm: float,
    gap_mm: float,
    subdivisions: int,
) -> trimesh.Trimesh:
    """A lens-shaped tumour hugging the outside of a loft's wall.

    A unit icosphere point ``(u, v, w)`` maps to the wall point at
    ``(theta0 + alpha u, s0 + beta v)`` moved along the wall's outward normal by
    ``gap + thickness ((w + 1) / 2)^3``: the inner face stays between ``gap`` and
    ``gap + thickness / 8`` off the wall, the thickness peaks at the centre.
    """
    m_theta, m_s = loft.metric(theta0, s0_mm)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    u, v, w = sphere.vertices.T
    theta = theta0 + (half_circumferential_mm / m_theta) * u
    s = s0_mm + (half_axial_mm / m_s) * v
    offset = gap_mm + thickness_mm * ((w + 1.0) / 2.0) ** 3
    pts = loft.wall(theta, s) + offset[:, None] * loft.wall_normal(theta, s)
    return _finish(pts, sphere.faces)
