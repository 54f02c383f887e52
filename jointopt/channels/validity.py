"""Clearance of channel axes: a signed-distance grid for planning, exact distances for checks.

Sign convention (written once): ``clearance_mm(p) > 0`` inside the free space, equal to the distance to the
nearest wall (implant surface outside the entry exemption, or a void); negative outside.

The entry exemption: lumens pierce the base inside E, so the part of the base within
``entry.radius_mm + clearance`` of the entry centre is not a wall. Points in a thin slab just below that disk
count as inside, so the field is smooth across E; the planner separately requires every axis point to be on
or above the base plane.
"""
from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import trimesh
from scipy import ndimage

from ..constants import (BASE_NORMAL_DEG, BASE_PLANE_TOLERANCE_MM, ENTRY_EXEMPT_EXTRA_CLEARANCES,
                         GRID_ERROR_SAFETY_FACTOR, OBSTACLE_SPACING_MM)
from ..geometry._trilinear import trilinear_at
from ..records import EntryZone, MeshData
from ._kernels import all_ok as _all_ok, build_grid as _build_grid, first_ok as _first_ok, mask as _mask
from ._kernels import min_distance as _min_distance

_BIG = 1e3
#: at most this many draws of candidate points for the grid's error measurement
ERROR_SAMPLE_ROUNDS = 8


@dataclass(frozen=True, slots=True)
class WallModel:
    """Exact clearance queries (slow-ish, batched): the walls of the free space as triangle soups."""

    implant_vertices: np.ndarray
    implant_faces: np.ndarray
    wall_vertices: np.ndarray  # implant surface minus the entry exemption disk (an open soup)
    wall_faces: np.ndarray
    void_meshes: tuple[tuple[np.ndarray, np.ndarray], ...]
    entry: EntryZone
    exempt_radius_mm: float
    slab_mm: float

    def clearance_mm(self, points_mm: np.ndarray, *, band_mm: float = np.inf,
                     grid_shape: tuple[int, int, int] | None = None) -> np.ndarray:
        """Exact clearance of points (k, 3) -> (k,), clipped to +-``band_mm``.

        Exact distances are only computed within the band (libigl's bounded queries); beyond it the sign is
        found by the winding number or, when ``grid_shape`` says the points are a C-ordered grid, by
        flood-filling the far region from its neighbours (much faster).
        """
        P = np.ascontiguousarray(points_mm, dtype=np.float64)
        if len(P) == 0:
            return np.zeros(0)
        B = float(band_mm) if np.isfinite(band_mm) else 1e6
        value = _signed_bounded(P, self.implant_vertices, self.implant_faces, B, grid_shape)
        # near the entry the exempt disk is not a wall: use the distance to the rest of the surface
        h = (P - self.entry.center_mm) @ self.entry.inward
        radial = np.linalg.norm((P - self.entry.center_mm) - h[:, None] * self.entry.inward, axis=1)
        near = (radial <= self.exempt_radius_mm + B) & (h <= B) & (h >= -self.slab_mm)
        if near.any():
            Pn = P[near]
            d_wall = _unsigned(Pn, self.wall_vertices, self.wall_faces, B)
            # the slab under the exempt disk, up to BASE_PLANE_TOLERANCE_MM above the entry plane, counts as inside:
            # points on the plane despite round-off (a rigid transform), and between the plane and a base surface
            # that lies a little inside it (a mesh flat only to within that tolerance)
            in_slab = (h[near] <= BASE_PLANE_TOLERANCE_MM) & (radial[near] <= self.exempt_radius_mm)
            value[near] = np.where((value[near] > -1e-6) | in_slab, d_wall, value[near])
        for V, F in self.void_meshes:
            lo = V.min(axis=0) - B
            hi = V.max(axis=0) + B
            sel = np.all((P >= lo) & (P <= hi), axis=1)
            if sel.any():
                dv = -_signed_bounded(P[sel], V, F, B, None)  # positive outside the void
                value[sel] = np.minimum(value[sel], dv)
        return np.clip(value, -B, B)

    def height_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """Signed height above the base plane at E (positive into the implant)."""
        return (np.asarray(points_mm) - self.entry.center_mm) @ self.entry.inward


def build_wall_model(implant: MeshData, voids: tuple[MeshData, ...], entry: EntryZone, clearance_mm: float,
                     *, slab_mm: float = 3.0) -> WallModel:
    """Cut the entry exemption disk out of the implant surface (base faces near E are subdivided to 0.25 mm
    first, so the disk edge is resolved to that size; the cut is conservative: a face is removed only when
    all of it lies inside the exemption radius)."""
    exempt = entry.radius_mm + ENTRY_EXEMPT_EXTRA_CLEARANCES * clearance_mm
    V = np.asarray(implant.vertices_mm, dtype=np.float64)
    F = np.asarray(implant.faces, dtype=np.int64)
    tm = trimesh.Trimesh(V, F, process=False)
    fn = tm.face_normals
    c = entry.center_mm
    fh = ((V[F] - c) @ entry.inward)  # (f, 3) heights of face vertices
    # the base: faces facing out along the entry normal (within BASE_NORMAL_DEG) with every corner within
    # BASE_PLANE_TOLERANCE_MM of the entry plane: a mesh from a segmentation is flat there only to a few
    # hundredths or tenths of a millimetre, and its faces tilt by degrees; an exactly flat base is the special case
    on_base = ((fn @ entry.normal > np.cos(np.radians(BASE_NORMAL_DEG)))
               & (np.abs(fh).max(axis=1) <= BASE_PLANE_TOLERANCE_MM))
    near = on_base.copy()
    if on_base.any():
        closest = trimesh.triangles.closest_point(V[F[on_base]], np.repeat(c[None], int(on_base.sum()), 0))
        near[on_base] = np.linalg.norm(closest - c, axis=1) < exempt + 1.0
    base_sub_v, base_sub_f = trimesh.remesh.subdivide_to_size(V, F[near], max_edge=0.25)
    r_sub = np.linalg.norm((base_sub_v - c) - ((base_sub_v - c) @ entry.inward)[:, None] * entry.inward, axis=1)
    keep_sub = r_sub[base_sub_f].max(axis=1) > exempt
    rest = F[~near]
    wall_v = np.vstack([V, base_sub_v])
    wall_f = np.vstack([rest, base_sub_f[keep_sub] + len(V)])
    voids_ = tuple((np.asarray(v.vertices_mm, dtype=np.float64), np.asarray(v.faces, dtype=np.int64)) for v in voids)
    return WallModel(V, F, wall_v, wall_f, voids_, entry, float(exempt), float(slab_mm))


@dataclass(frozen=True, slots=True)
class ClearanceField:
    """Trilinear lookup in a clearance grid computed exactly at its nodes.

    ``error_mm`` is the largest interpolation error measured against exact values near the walls; the planner
    adds it to every clearance requirement.
    """

    origin_mm: np.ndarray
    spacing_mm: float
    values_mm: np.ndarray  # (nx, ny, nz), clipped to +-band
    band_mm: float
    error_mm: float
    walls: WallModel

    def __call__(self, points_mm: np.ndarray) -> np.ndarray:
        """Trilinear lookup (``map_coordinates(order=1, mode="constant")``, bit for bit; outside: -band)."""
        return trilinear_at(self.values_mm, points_mm, self.origin_mm, self.spacing_mm, -self.band_mm)

    @property
    def bounds_mm(self) -> np.ndarray:
        hi = self.origin_mm + (np.array(self.values_mm.shape) - 1) * self.spacing_mm
        return np.array([self.origin_mm, hi])


def grid_nodes(walls: WallModel, spacing_mm: float) -> int:
    """How many nodes :func:`build_clearance_field` puts in the grid of this spacing."""
    lo = walls.implant_vertices.min(axis=0) - 2 * spacing_mm
    hi = walls.implant_vertices.max(axis=0) + 2 * spacing_mm
    return int(np.prod(np.ceil((hi - lo) / spacing_mm).astype(int) + 1))


def build_clearance_field(walls: WallModel, *, spacing_mm: float, band_mm: float,
                          rng: np.random.Generator, n_error_samples: int = 4000,
                          decision_mm: float | None = None) -> ClearanceField:
    """Grid over the implant's box (+2 nodes), exact values at the nodes, error measured near the walls: where
    the grid can change a decision, i.e. where it reads at least ``decision_mm`` (the least clearance any
    planner asks of it) less one spacing. Deeper in the walls (a thin wedge of a mould, the slab under the
    entry disk) an error changes nothing: every planner rejects those points whatever the grid reads."""
    lo = walls.implant_vertices.min(axis=0) - 2 * spacing_mm
    hi = walls.implant_vertices.max(axis=0) + 2 * spacing_mm
    shape = np.ceil((hi - lo) / spacing_mm).astype(int) + 1
    axes = [lo[i] + spacing_mm * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = walls.clearance_mm(grid, band_mm=band_mm, grid_shape=tuple(shape)).reshape(shape)
    field = ClearanceField(lo, float(spacing_mm), values, float(band_mm), 0.0, walls)
    # measure the interpolation error where it matters: points whose clearance is near the band's inner part
    # (only where axes may go: on or above the base plane; below it the slab is a deliberate discontinuity), and
    # where the grid can change a decision; up to ERROR_SAMPLE_ROUNDS draws until there are n_error_samples
    found = []
    for _ in range(ERROR_SAMPLE_ROUNDS):
        pts = lo + rng.random((n_error_samples * 4, 3)) * (hi - lo)
        approx = field(pts)
        sel = (np.abs(approx) < band_mm - spacing_mm) & (walls.height_mm(pts) >= 0)
        if decision_mm is not None:
            sel &= approx >= decision_mm - spacing_mm
        found.append(pts[sel])
        if sum(len(f) for f in found) >= n_error_samples:
            break
    pts = np.vstack(found)[:n_error_samples]
    err = float(np.abs(field(pts) - walls.clearance_mm(pts, band_mm=band_mm)).max()) if len(pts) else spacing_mm
    # a sample maximum underestimates the true maximum: keep a safety factor
    return ClearanceField(lo, float(spacing_mm), values, float(band_mm), GRID_ERROR_SAFETY_FACTOR * err, walls)


class ChannelObstacles:
    """Axes of channels already placed (and reserved segments), as points at <= ``spacing_mm`` in a hash grid
    (:mod:`._kernels`; built when first queried after a change).

    ``min_distance`` is a lower bound on the distance to the true polylines after the point-sampling
    correction sqrt(d^2 - (s/2)^2)."""

    CELL_MM = 4.0  # about the separation queries' radius (separation + sampling correction + spacing)

    def __init__(self, spacing_mm: float = OBSTACLE_SPACING_MM):
        self.spacing_mm = spacing_mm
        self._chunks: list[np.ndarray] = []
        self._grid: tuple | None = None

    def add_polyline(self, polyline_mm: np.ndarray) -> None:
        from ..geometry import densify_polyline

        self._chunks.append(densify_polyline(np.asarray(polyline_mm, dtype=float), self.spacing_mm))
        self._grid = None

    def copy_with(self, polyline_mm: np.ndarray | None) -> "ChannelObstacles":
        out = ChannelObstacles(self.spacing_mm)
        out._chunks = list(self._chunks)
        if polyline_mm is not None:
            out.add_polyline(polyline_mm)
        else:
            out._grid = self._grid
        return out

    def grid(self) -> tuple:
        """``(lo, dims, starts, points, cell_mm)`` of the hash grid (an empty grid without obstacles)."""
        if self._grid is None:
            if self._chunks:
                P = np.vstack(self._chunks)
                cell = self.CELL_MM
                while np.prod(np.ceil(np.ptp(P, axis=0) / cell) + 3) > 4e6:  # a sparse, far-spread set
                    cell *= 2
                self._grid = (*_build_grid(P, cell), float(cell))
            else:
                self._grid = (np.zeros(3), np.ones(3, np.int64), np.zeros(2, np.int64), np.zeros((0, 3)), 1.0)
        return self._grid

    def min_distance(self, points_mm: np.ndarray, *, upper_bound_mm: float = np.inf) -> np.ndarray:
        """Lower bound on the distance to the obstacle polylines; ``inf`` beyond ``upper_bound_mm`` (faster)."""
        P = np.ascontiguousarray(np.atleast_2d(points_mm), dtype=np.float64)
        if self.empty:
            return np.full(len(P), np.inf)
        lo, dims, starts, pts, cell = self.grid()
        radius = float(upper_bound_mm) + self.spacing_mm
        if not np.isfinite(radius):
            radius = float(np.linalg.norm(np.ptp(np.vstack([pts, P]), axis=0))) + 1.0
        return _min_distance(P, lo, dims, starts, pts, cell, radius, (self.spacing_mm / 2) ** 2, np.empty(len(P)))

    @property
    def empty(self) -> bool:
        return not self._chunks


def _unsigned(P, V, F, ub) -> np.ndarray:
    """Unsigned distance to a triangle soup, values beyond ``ub`` reported as ``ub``."""
    d, *_ = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED,
                                lower_bound=-ub, upper_bound=ub)
    return np.where(np.isfinite(d), np.abs(d), ub)


def _signed_bounded(P, V, F, B, grid_shape) -> np.ndarray:
    """Distance to a closed mesh, positive inside, exact within +-B, +-B beyond.

    The sign comes from the (fast) winding number, not the pseudonormal: next to the needle triangles that
    booleans leave, pseudonormal signs flip (a measured grid error of 3.8 mm on one such implant); the winding
    number does not depend on local normals. (libigl's own FAST_WINDING_NUMBER sign type also changes the
    bounded distances by up to 0.03 mm, so the distance stays the pseudonormal query's and only the sign is
    replaced.) On a grid the sign is asked of the winding number only where it can change: see
    :func:`_grid_inside`."""
    d, *_ = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
                                lower_bound=-B, upper_bound=B)
    d = -np.asarray(d, dtype=float)
    near = np.isfinite(d)
    if grid_shape is not None:
        inside = _grid_inside(P, V, F, np.abs(d), grid_shape)
        if inside is not None:
            return np.where(near, np.where(inside, np.abs(d), -np.abs(d)), np.where(inside, B, -B))
    if near.any():
        w = np.asarray(igl.fast_winding_number(V, F, np.ascontiguousarray(P[near])))
        d[near] = np.where(w > 0.5, np.abs(d[near]), -np.abs(d[near]))
    far = ~np.isfinite(d)
    if far.any():
        if grid_shape is not None:
            d[far] = _flood_sign(d, far, grid_shape) * B
        else:
            w = np.asarray(igl.fast_winding_number(V, F, P[far]))
            d[far] = np.where(w > 0.5, B, -B)
    return d


_SIGN_AUDIT_NODES = 2000  # confident grid nodes whose propagated sign is checked against their own winding number


def _grid_inside(P, V, F, dist, shape) -> np.ndarray | None:
    """Inside (winding number > 1/2) at every node of a C-ordered grid, asking the winding number only near the
    surface.

    A grid edge of length h cannot cross the surface when either end is farther than h from it (a crossing point
    would be within h of both ends), so the nodes farther than the longest edge from the surface (``dist``: the
    exact unsigned distance, inf beyond the band) have one sign per connected region: it is read at the region's
    node farthest from the surface. The nodes within h get their own winding number. ``_SIGN_AUDIT_NODES`` nodes
    spread over the regions are checked against their own winding number; on any disagreement (a mesh that is
    not closed) returns None and the caller asks every node."""
    n = len(P)
    strides = (shape[1] * shape[2], shape[2], 1)
    h = max(float(np.linalg.norm(P[k] - P[0])) for k in strides if k < n)
    unsure = dist <= h
    labels, n_regions = ndimage.label(~unsure.reshape(shape))
    labels = labels.reshape(-1)
    inside = np.zeros(n, dtype=bool)
    if unsure.any():
        inside[unsure] = np.asarray(igl.fast_winding_number(V, F, np.ascontiguousarray(P[unsure]))) > 0.5
    if n_regions:
        sure = np.nonzero(~unsure)[0]
        lab = labels[sure]
        order = np.argsort(-np.minimum(dist[sure], 1e300), kind="stable")  # farthest from the surface first
        _, first = np.unique(lab[order], return_index=True)
        rep = sure[order[first]]
        audit = sure[np.linspace(0, len(sure) - 1, min(_SIGN_AUDIT_NODES, len(sure))).astype(np.int64)]
        w = np.asarray(igl.fast_winding_number(V, F, np.ascontiguousarray(P[np.concatenate([rep, audit])]))) > 0.5
        region_inside = np.zeros(n_regions + 1, dtype=bool)
        region_inside[labels[rep]] = w[:len(rep)]
        inside[sure] = region_inside[lab]
        if not np.array_equal(inside[audit], w[len(rep):]):
            return None
    return inside


def _flood_sign(d: np.ndarray, far: np.ndarray, shape) -> np.ndarray:
    """Sign of far grid nodes: each connected far region takes the sign of the near nodes bordering it."""
    far3 = far.reshape(shape)
    labels, n = ndimage.label(far3)
    near_sign = np.where(far, 0.0, np.sign(d)).reshape(shape)
    sign = np.zeros(n + 1)
    for axis in range(3):
        for shift in (1, -1):
            nb = np.roll(near_sign, shift, axis=axis)
            lab = labels
            # ignore wrap-around
            sl = [slice(None)] * 3
            sl[axis] = slice(0, 1) if shift == 1 else slice(-1, None)
            nb = nb.copy()
            nb[tuple(sl)] = 0
            m = (lab > 0) & (nb != 0)
            np.add.at(sign, lab[m], nb[m])
    out = np.sign(sign)[labels.reshape(-1)]
    out[out == 0] = -1.0  # an isolated far region with no near neighbour lies outside (box corners)
    return out[far]


class ValidityChecker:
    """Is a sampled channel-axis piece valid? Clearance from walls and voids (grid + measured error + margin),
    on or above the base plane, and separated from the obstacle channels.

    Points are checked at spacing ``check_spacing_mm`` (s); a set of points at spacing s whose distances to an
    obstacle all exceed sqrt(D^2 + (s/2)^2) guarantees the whole polyline between them keeps distance D.
    """

    def __init__(self, field: ClearanceField, *, clearance_mm: float, separation_mm: float, margin_mm: float,
                 obstacles: ChannelObstacles, check_spacing_mm: float):
        self.field = field
        self.clearance_mm = clearance_mm
        self.separation_mm = separation_mm
        self.margin_mm = margin_mm
        self.obstacles = obstacles
        self.check_spacing_mm = check_spacing_mm
        half = check_spacing_mm / 2
        self._wall_req = float(np.hypot(clearance_mm + margin_mm, half))
        self._sep_req = float(np.hypot(separation_mm, half))

    @property
    def wall_requirement_mm(self) -> float:
        """The grid clearance a sampled point needs (clearance + margin, with the sampling correction)."""
        return self._wall_req

    def with_obstacles(self, obstacles: ChannelObstacles) -> "ValidityChecker":
        return ValidityChecker(self.field, clearance_mm=self.clearance_mm, separation_mm=self.separation_mm,
                               margin_mm=self.margin_mm, obstacles=obstacles,
                               check_spacing_mm=self.check_spacing_mm)

    def _args(self, h_min: float) -> tuple:
        """The compiled kernels' arguments after the points (:mod:`._kernels`)."""
        f = self.field
        lo, dims, starts, pts, cell = self.obstacles.grid()
        e = f.walls.entry
        return (f.values_mm, f.origin_mm, f.spacing_mm, -f.band_mm, self._wall_req, e.center_mm, e.inward, h_min,
                lo, dims, starts, pts, cell, self._sep_req + self.obstacles.spacing_mm,
                (self.obstacles.spacing_mm / 2) ** 2, self._sep_req)

    @staticmethod
    def _points(points_mm) -> np.ndarray:
        return np.ascontiguousarray(np.atleast_2d(points_mm), dtype=np.float64)

    def points_ok(self, points_mm: np.ndarray) -> bool:
        """Is every point valid? (grid clearance >= the wall requirement, on or above the base plane, separated
        from the obstacles)"""
        return bool(_all_ok(self._points(points_mm), *self._args(-1e-9)))

    def points_mask(self, points_mm: np.ndarray) -> np.ndarray:
        """Per-point validity (same rules as :meth:`points_ok`)."""
        P = self._points(points_mm)
        return _mask(P, *self._args(-1e-9), np.empty(len(P), dtype=np.bool_))

    def free_mask(self, points_mm: np.ndarray) -> np.ndarray:
        """Which sample points lie in the free space (for RRT sampling: strictly on the base plane or above)."""
        P = self._points(points_mm)
        return _mask(P, *self._args(0.0), np.empty(len(P), dtype=np.bool_))

    def first_free(self, points_mm: np.ndarray) -> int:
        """Index of the first point :meth:`free_mask` accepts, -1 if none."""
        return int(_first_ok(self._points(points_mm), *self._args(0.0)))
