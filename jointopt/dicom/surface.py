"""A smooth closed surface through a stack of planar contours (shape-based interpolation).

The slab stack (:mod:`.contour_mesh`, ``method="slabs"``) is a staircase: its face normals point along or across
the slice normal, never at what lies beside the structure. Here, per plane, the even-odd region of its contours
gets its 2D signed distance (exact distance to the contour edges, densely sampled, in a KD-tree; the sign from a
scanline raster, negative inside) at the nodes of a regular in-plane grid (computed at the nodes marching cubes
reads, a band around the surface; elsewhere only the sign matters, and the mesh is the one of the distance at
every node, bit for bit: ``exact_everywhere``); between neighbouring planes the signed
distance is interpolated linearly along the normal (so a boundary that moves steadily from plane to plane, an
oblique flat face say, becomes a flat face again); the end planes of each run of planes (the ends of the stack and
the planes beside a gap) reach half a spacing on their open side, as their slabs do, with a flat cap there; the
zero level set is extracted by marching cubes (scikit-image, Lewiner) in grid-index space and mapped to the
planes' true offsets (uneven spacing is exact); light Taubin smoothing removes the grid's ripple; finally the
vertices move along their normals by (V_stack - V) / area, twice, so that the volume equals the contour stack's.

Everything here works in the planes' local frame (x, y in-plane, z along the normal); the caller maps back."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

#: the in-plane (and along-normal) grid spacing is chosen for about this many triangles per structure
SURFACE_FACE_BUDGET = 12000
#: ... within these bounds (mm); the upper bound keeps small features, the lower one bounds the work
SURFACE_GRID_MIN_MM = 0.25
SURFACE_GRID_MAX_MM = 1.5
#: the grid spacing is at most this fraction of the structure's equivalent-sphere radius, and of the median
#: width of its contours (2 area / perimeter)
SURFACE_GRID_RADIUS_FRACTION = 0.1
SURFACE_GRID_WIDTH_FRACTION = 0.15
#: but coarse enough for at most about this many triangles (a whole BODY outline)
SURFACE_FACE_LIMIT = 150000
#: triangles per h^2 of estimated surface (measured on the gyn1 phantom's structures: 2.9-4.9)
SURFACE_FACES_PER_CELL = 4.5
#: Taubin smoothing (lambda, mu, iterations): removes the marching-cubes ripple, keeps the volume nearly
SURFACE_TAUBIN = (0.5, 0.53, 10)
#: volume-restoring passes (each moves every vertex along its normal by (V_target - V) / area)
SURFACE_VOLUME_PASSES = 3
#: the signed distance is computed only at the nodes marching cubes reads; the others hold this many cells with
#: the raster's sign (any value of that sign gives the same mesh; more than the node nudge below)
SURFACE_FAR_H = 4.0
#: grid values closer to the level than this fraction of a cell are pushed away from it, so that no mesh
#: vertex falls on a grid node (marching cubes' zero-area and needle triangles)
SURFACE_NODE_NUDGE = 0.02


@dataclass(frozen=True)
class Surface:
    """A reconstructed surface in the planes' local frame and how it was made."""
    mesh: trimesh.Trimesh  # local frame; closed, outward
    grid_mm: float
    grid_shape: tuple[int, int, int]
    volume_before_correction_mm3: float  # marching cubes + smoothing, before the volume correction
    volume_mm3: float


def _grid_spacing(planes: Sequence[Sequence[np.ndarray]], thickness_mm: np.ndarray, volume_mm3: float) -> float:
    """Grid spacing for about SURFACE_FACE_BUDGET triangles (the surface area estimated from the contours'
    perimeters x their slab thickness plus the end caps), within SURFACE_GRID_MIN_MM..SURFACE_GRID_MAX_MM, fine
    enough for the structure's size (SURFACE_GRID_RADIUS_FRACTION) and width (SURFACE_GRID_WIDTH_FRACTION), and
    coarse enough for at most SURFACE_FACE_LIMIT triangles."""
    perim = np.array([sum(float(np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1).sum()) for p in pl)
                      for pl in planes])
    areas = np.array([abs(sum(_polygon_area(p) for p in pl)) for pl in planes])
    surface = float((perim * thickness_mm).sum()) + areas[0] + areas[-1]
    h = np.sqrt(SURFACE_FACES_PER_CELL * surface / SURFACE_FACE_BUDGET)
    radius = (3.0 * max(volume_mm3, 1e-9) / (4.0 * np.pi)) ** (1.0 / 3.0)
    width = float(np.median(2.0 * areas / np.maximum(perim, 1e-12)))  # 2A/P: a disc's radius, a strip's width
    h = min(h, SURFACE_GRID_RADIUS_FRACTION * radius, SURFACE_GRID_WIDTH_FRACTION * width)
    h = float(np.clip(h, SURFACE_GRID_MIN_MM, SURFACE_GRID_MAX_MM))
    return max(h, float(np.sqrt(SURFACE_FACES_PER_CELL * surface / SURFACE_FACE_LIMIT)))


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _densify(polys: Sequence[np.ndarray], step_mm: float) -> np.ndarray:
    """Points along every edge of the closed polygons, at most ``step_mm`` apart (the corners included)."""
    out = []
    for p in polys:
        a = p
        b = np.roll(p, -1, axis=0)
        length = np.linalg.norm(b - a, axis=1)
        k = np.maximum(1, np.ceil(length / step_mm).astype(int))
        seg = np.repeat(np.arange(len(a)), k)
        t = (np.arange(k.sum()) - np.repeat(np.cumsum(k) - k, k)) / np.repeat(k, k)
        out.append(a[seg] + t[:, None] * (b - a)[seg])
    return np.concatenate(out)


def _plane_inside(polys: Sequence[np.ndarray], x0: np.ndarray, h: float, shape: tuple[int, int]) -> np.ndarray:
    """Whether each grid node ``x0 + (i, j) h`` lies in the even-odd region of one plane's polygons (scanline
    raster)."""
    from skimage.draw import polygon as raster_polygon

    inside = np.zeros(shape, dtype=bool)
    for p in polys:
        q = (p - x0) / h
        rr, cc = raster_polygon(q[:, 0], q[:, 1], shape=shape)
        inside[rr, cc] ^= True  # even-odd
    return inside


class _PlaneSdf:
    """One plane's 2D signed distance (mm, negative inside the even-odd region) at the grid nodes: the distance to
    the contour edges, densely sampled (``h / 16``), in a KD-tree, computed where asked (:meth:`need`) and at
    every node within one cell of the contours (the corners of the cells a contour sample lies in: every node
    nearer to the contours than a cell, a node exactly on them included). Beyond that band no node is nearer
    than a cell, and the raster's sign is the signed distance's sign: the nodes never asked hold
    ``+-SURFACE_FAR_H * h`` with it. :func:`reconstruct` asks for every node whose value marching cubes reads,
    so its mesh is the mesh of the signed distance computed at every node (``exact_everywhere=True``), bit for
    bit."""

    def __init__(self, polys: Sequence[np.ndarray], x0: np.ndarray, h: float, shape: tuple[int, int]):
        self.x0, self.h = x0, h
        self.inside = _plane_inside(polys, x0, h, shape)
        self.done = np.zeros(shape, dtype=bool)
        self.value = np.where(self.inside, -SURFACE_FAR_H * h, SURFACE_FAR_H * h).astype(np.float32)
        pts = _densify(polys, h / 16.0)
        self._tree = cKDTree(pts)
        cell = np.floor((pts - x0) / h).astype(np.int64)
        cell = np.clip(cell, 0, np.asarray(shape) - 2)
        band = np.zeros(shape, dtype=bool)
        for di in (0, 1):
            for dj in (0, 1):
                band[cell[:, 0] + di, cell[:, 1] + dj] = True
        self.need(band)

    def need(self, mask: np.ndarray) -> None:
        todo = mask & ~self.done
        if not todo.any():
            return
        i, j = np.nonzero(todo)
        d, _ = self._tree.query(self.x0 + self.h * np.column_stack([i, j]), workers=-1)
        self.value[i, j] = np.where(self.inside[i, j], -d, d)  # float64 -> float32, as a whole-grid cast does
        self.done |= todo


def _z_nodes(offsets: np.ndarray, below: np.ndarray, above: np.ndarray, gap_after: np.ndarray, h: float):
    """The grid's nodes along the normal: for each node its offset, the planes it lies between (k0, k1) and the
    weight of k1, and its cap distance (> 0 beyond an end plane: how far past its slab's reach, else -inf); and
    the caps, ``(offset, outward sign)``. Between planes, cells of at most ``h``; beyond an end plane, the cap
    (at the slab's reach) mid-cell."""
    z, k0, k1, w, cap = [], [], [], [], []
    caps: list[tuple[float, float]] = []

    def add(zz, a, b, ww, cc):
        z.extend(zz)
        k0.extend([a] * len(zz))
        k1.extend([b] * len(zz))
        w.extend(ww)
        cap.extend(cc)

    k = len(offsets)
    start = 0
    for i in range(k):
        run_end = i == k - 1 or gap_after[i]
        if not run_end:
            continue
        # a run of planes start..i
        e0, e1 = float(below[start]), float(above[i])
        caps += [(float(offsets[start]) - e0, -1.0), (float(offsets[i]) + e1, 1.0)]
        m0 = max(1, int(round(e0 / h)))
        c0 = e0 / (m0 + 0.5)
        t = c0 * np.arange(m0 + 2, 0, -1)  # beyond the first plane: e0 + 1.5 c0 ... c0
        add(list(offsets[start] - t), start, start, [0.0] * len(t), list(t - e0))
        for j in range(start, i):
            g = offsets[j + 1] - offsets[j]
            m = max(1, int(np.ceil(g / h - 1e-9)))
            s = np.arange(m) / m
            add(list(offsets[j] + s * g), j, j + 1, list(s), [-np.inf] * m)
        add([float(offsets[i])], i, i, [0.0], [-np.inf])
        m1 = max(1, int(round(e1 / h)))
        c1 = e1 / (m1 + 0.5)
        t = c1 * np.arange(1, m1 + 3)
        add(list(offsets[i] + t), i, i, [0.0] * len(t), list(t - e1))
        start = i + 1
    return (np.asarray(z), np.asarray(k0), np.asarray(k1), np.asarray(w), np.asarray(cap)), caps


def _volume(sdf: dict, shape, z, k0, k1, w, cap, h) -> np.ndarray:
    """The 3D grid of signed values: the planes' signed distances interpolated along the normal, the caps, the
    outside border, nudged off the level."""
    vol = np.empty((shape[0], shape[1], len(z)), dtype=np.float32)
    for n in range(len(z)):
        a = sdf[int(k0[n])].value
        val = a if w[n] == 0.0 else (1.0 - w[n]) * a + w[n] * sdf[int(k1[n])].value
        vol[:, :, n] = np.maximum(val, cap[n]) if np.isfinite(cap[n]) else val
    # the grid's outermost layers are outside
    vol[[0, -1], :, :] = np.maximum(vol[[0, -1], :, :], h)
    vol[:, [0, -1], :] = np.maximum(vol[:, [0, -1], :], h)
    vol[:, :, [0, -1]] = np.maximum(vol[:, :, [0, -1]], h)
    nudge = SURFACE_NODE_NUDGE * h
    small = np.abs(vol) < nudge
    vol[small] = np.where(vol[small] < 0, -nudge, nudge)
    return vol


def _crossed_cell_corners(positive: np.ndarray) -> np.ndarray:
    """The nodes that are a corner of a grid cell whose eight corners are not all of one sign."""
    lo = positive[:-1, :-1, :-1].copy()
    hi = lo.copy()
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                c = positive[di:positive.shape[0] - 1 + di, dj:positive.shape[1] - 1 + dj,
                             dk:positive.shape[2] - 1 + dk]
                lo &= c
                hi |= c
    crossed = hi & ~lo
    out = np.zeros(positive.shape, dtype=bool)
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                out[di:out.shape[0] - 1 + di, dj:out.shape[1] - 1 + dj, dk:out.shape[2] - 1 + dk] |= crossed
    return out


def reconstruct(planes: Sequence[Sequence[np.ndarray]], offsets_mm: np.ndarray, below_mm: np.ndarray,
                above_mm: np.ndarray, gap_after: np.ndarray, *, target_volume_mm3: float,
                grid_mm: float | None = None, taubin: tuple[float, float, int] | None = None,
                volume_passes: int | None = None, exact_everywhere: bool = False) -> Surface:
    """The smooth surface through the planes' even-odd regions ``planes[k]`` (polygons ``(m, 2)``, local x, y) at
    ``offsets_mm[k]`` (ascending); ``below_mm``/``above_mm``: how far plane k's slab reaches (the end caps);
    ``gap_after[k]``: a gap between planes k and k+1 (the runs either side are closed separately). The volume
    is restored to ``target_volume_mm3`` (the contour stack's). ``exact_everywhere``: the signed distance at
    every grid node (the reference; the default computes it only where marching cubes reads it, the same mesh)."""
    from skimage.measure import marching_cubes

    offsets = np.asarray(offsets_mm, dtype=float)
    thickness = np.asarray(below_mm) + np.asarray(above_mm)
    h = grid_mm or _grid_spacing(planes, thickness, target_volume_mm3)
    pts = np.concatenate([p for pl in planes for p in pl])
    pad = 3.0 * h
    x0 = pts.min(axis=0) - pad
    shape = tuple(int(s) for s in np.ceil((pts.max(axis=0) + pad - x0) / h).astype(int) + 1)
    (z, k0, k1, w, cap), caps = _z_nodes(offsets, np.asarray(below_mm), np.asarray(above_mm), np.asarray(gap_after), h)
    used = np.unique(np.concatenate([k0, k1]))
    sdf = {int(k): _PlaneSdf(planes[k], x0, h, shape[:2]) for k in used}
    mixed = w > 0.0
    if exact_everywhere:
        for p in sdf.values():
            p.need(np.ones(shape[:2], dtype=bool))
    else:
        # where neighbouring planes disagree on inside, the interpolated sign needs both distances
        for a, b in {(int(a), int(b)) for a, b in zip(k0[mixed], k1[mixed])}:
            differ = sdf[a].inside != sdf[b].inside
            sdf[a].need(differ)
            sdf[b].need(differ)
    vol = _volume(sdf, shape, z, k0, k1, w, cap, h)
    if not exact_everywhere:
        # every sign is now exact; marching cubes reads the corners of the cells whose corners differ in sign
        corners = _crossed_cell_corners(vol > 0)
        for n in range(len(z)):
            sdf[int(k0[n])].need(corners[:, :, n])
            if mixed[n]:
                sdf[int(k1[n])].need(corners[:, :, n])
        vol = _volume(sdf, shape, z, k0, k1, w, cap, h)
    verts, faces, _, _ = marching_cubes(vol, level=0.0, gradient_direction="ascent", allow_degenerate=False)
    xy = x0 + h * verts[:, :2]
    zz = np.interp(verts[:, 2], np.arange(len(z)), z)
    mesh = trimesh.Trimesh(np.column_stack([xy, zz]), faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    # the vertices on a flat end cap stay on it (smoothing moves them in its plane only, the volume correction
    # moves the whole cap)
    cap_z = np.full(len(mesh.vertices), np.nan)
    cap_sign = np.zeros(len(mesh.vertices))
    for zc, sign in caps:
        on = np.abs(mesh.vertices[:, 2] - zc) < 1e-6 * h
        cap_z[on], cap_sign[on] = zc, sign
    on_cap = np.isfinite(cap_z)
    lamb, mu, iters = SURFACE_TAUBIN if taubin is None else taubin
    if iters:
        trimesh.smoothing.filter_taubin(mesh, lamb=lamb, nu=mu, iterations=int(iters))
        v = np.array(mesh.vertices)
        v[on_cap, 2] = cap_z[on_cap]
        mesh.vertices = v
    before = float(mesh.volume)
    for _ in range(SURFACE_VOLUME_PASSES if volume_passes is None else volume_passes):
        delta = (target_volume_mm3 - float(mesh.volume)) / float(mesh.area)
        move = delta * np.asarray(mesh.vertex_normals)
        move[on_cap, 2] = delta * cap_sign[on_cap]
        mesh.vertices = mesh.vertices + move
    return Surface(mesh=mesh, grid_mm=float(h), grid_shape=(shape[0], shape[1], len(z)),
                   volume_before_correction_mm3=before, volume_mm3=float(mesh.volume))
