"""Mesh booleans and channel lumens with manifold3d (float64 meshes; mm)."""
from __future__ import annotations

import igl
import manifold3d
import numpy as np
import trimesh


#: facets of the spheres whose hulls make a lumen (multiple of 4); 24 keeps the radius error < 1 %
LUMEN_SPHERE_SEGMENTS = 24
#: the printed lumen follows the axis by chords that stay within this of it (mm; well below printer resolution)
LUMEN_MAX_SAGITTA_MM = 0.05


def to_manifold(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    m = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.asarray(mesh.vertices, dtype=np.float64),
                                              tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))
    if m.status() != manifold3d.Error.NoError:
        raise ValueError(f"mesh is not an oriented 2-manifold ({m.status()})")
    return m


def from_manifold(m: manifold3d.Manifold) -> trimesh.Trimesh:
    mesh = m.to_mesh64()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts), process=False)


def simplify_axis(axis_mm: np.ndarray, *, max_sagitta_mm: float = LUMEN_MAX_SAGITTA_MM) -> np.ndarray:
    """Drop axis points where the polyline stays within ``max_sagitta_mm`` of the chord (for tube building)."""
    axis_mm = np.asarray(axis_mm, dtype=float)
    keep = [0]
    i = 0
    n = len(axis_mm)
    while i < n - 1:
        j = i + 1
        while j + 1 < n:
            a, b = axis_mm[i], axis_mm[j + 1]
            ab = b - a
            L2 = float(ab @ ab)
            mid = axis_mm[i + 1:j + 1]
            s = np.clip((mid - a) @ ab / L2, 0, 1)
            dev = np.linalg.norm(mid - (a + s[:, None] * ab), axis=1).max()
            if dev > max_sagitta_mm:
                break
            j += 1
        keep.append(j)
        i = j
    return axis_mm[keep]


def lumen_manifold(axis_mm: np.ndarray, diameter_mm: float, *, base_overshoot_mm: float,
                   sphere_segments: int = LUMEN_SPHERE_SEGMENTS) -> manifold3d.Manifold:
    """The lumen of one channel: a ball of diameter ``diameter_mm`` swept along the axis (chain of hulls of
    spheres: constant radius, closed round tip), extended ``base_overshoot_mm`` beyond the entry point along
    the entry tangent so that it opens through the base.

    axis_mm : (k, 3), entry point first, closed tip last.
    """
    axis_mm = np.asarray(axis_mm, dtype=float)
    t0 = axis_mm[1] - axis_mm[0]
    t0 /= np.linalg.norm(t0)
    pts = np.vstack([axis_mm[0] - base_overshoot_mm * t0, simplify_axis(axis_mm)])
    r = diameter_mm / 2
    # polygon-circle inscribed radius correction so the lumen is never narrower than w
    sph = manifold3d.Manifold.sphere(r / np.cos(np.pi / sphere_segments), sphere_segments)
    balls = [sph.translate(tuple(p)) for p in pts]
    hulls = [manifold3d.Manifold.batch_hull([a, b]) for a, b in zip(balls[:-1], balls[1:])]
    return manifold3d.Manifold.batch_boolean(hulls, manifold3d.OpType.Add)



# --- mesh cleaning and clipping for case loading (pure functions; jointopt.case calls them) -------------------


def triangle_min_angles_deg(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smallest interior angle of each triangle (deg); 0 for a zero-area triangle."""
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces, dtype=np.int64)]
    with np.errstate(invalid="ignore", divide="ignore"):
        ang = trimesh.triangles.angles(tri)
    return np.degrees(np.nan_to_num(ang, nan=0.0).min(axis=1)) if len(tri) else np.zeros(0)


def min_triangle_angle_deg(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Smallest interior angle over all triangles (deg); 180 for no triangles."""
    a = triangle_min_angles_deg(vertices, faces)
    return float(a.min()) if len(a) else 180.0


def weld_vertices(vertices: np.ndarray, faces: np.ndarray, tolerance_mm: float):
    """Merge vertices closer than ``tolerance_mm`` (each cluster onto its lowest-index vertex, which keeps its
    position) and drop the triangles that lose a corner. Returns ``(vertices, faces, n_merged, n_dropped)``; the
    input arrays themselves when nothing changes."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    pairs = cKDTree(v).query_pairs(tolerance_mm, output_type="ndarray") if tolerance_mm > 0 else np.zeros((0, 2))
    rep = np.arange(len(v))
    if len(pairs):
        g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(v), len(v)))
        _, label = connected_components(g, directed=False)
        first = np.full(label.max() + 1, len(v))
        np.minimum.at(first, label, np.arange(len(v)))
        rep = first[label]
    f2 = rep[f]
    keep = (f2[:, 0] != f2[:, 1]) & (f2[:, 1] != f2[:, 2]) & (f2[:, 0] != f2[:, 2])
    n_merged = int((rep != np.arange(len(v))).sum())
    if n_merged == 0 and keep.all():
        return vertices, faces, 0, 0
    v3, f3 = _compact(v, f2[keep])
    return v3, f3, n_merged, int((~keep).sum())


def _compact(v: np.ndarray, f: np.ndarray):
    used = np.unique(f)
    new = np.full(len(v), -1, dtype=np.int64)
    new[used] = np.arange(len(used))
    return v[used], new[f]


class _SliverRepair:
    """Edge collapses and edge flips on a closed, oriented triangle mesh (half-edge map), each checked to keep
    the surface a closed oriented 2-manifold and to move it at most ``tolerance_mm``."""

    def __init__(self, vertices, faces, bound_deg: float, tolerance_mm: float, flip_tolerance_mm: float):
        self.V = np.array(vertices, dtype=float)
        self.V.flags.writeable = False
        self.F = [list(map(int, t)) for t in np.asarray(faces)]
        self.alive = np.ones(len(self.F), dtype=bool)
        self.he: dict[tuple[int, int], int] = {}
        self.vf: dict[int, set[int]] = {}
        for fi, t in enumerate(self.F):
            self._link(fi)
        self.bound = bound_deg
        self.tol = tolerance_mm
        self.flip_tol = flip_tolerance_mm
        self.collapsed = 0
        self.flipped = 0
        self._angles: dict[tuple, float] = {}
        self._normals: dict[tuple, np.ndarray] = {}

    def _link(self, fi):
        t = self.F[fi]
        for k in range(3):
            self.he[(t[k], t[(k + 1) % 3])] = fi
            self.vf.setdefault(t[k], set()).add(fi)

    def _unlink(self, fi):
        t = self.F[fi]
        for k in range(3):
            self.he.pop((t[k], t[(k + 1) % 3]), None)
            self.vf[t[k]].discard(fi)

    # vertices never move (a collapse removes one, a flip moves none), so a triangle's smallest angle and normal
    # depend on its corner indices alone: cached by them (on a staircase import the repair asked 43 000 times
    # for 6 000 triangles)
    def _angle(self, t) -> float:
        key = tuple(t)
        a = self._angles.get(key)
        if a is None:
            a = self._angles[key] = float(triangle_min_angles_deg(self.V, np.asarray([t]))[0])
        return a

    def _normal(self, t) -> np.ndarray:
        key = tuple(t)
        n = self._normals.get(key)
        if n is None:
            a, b, c = self.V[t]
            n = self._normals[key] = np.cross(b - a, c - a)
            n.flags.writeable = False
        return n

    def repair(self, max_passes: int = 20) -> None:
        for _ in range(max_passes):
            ang = triangle_min_angles_deg(self.V, np.asarray(self.F))
            bad = np.flatnonzero(self.alive & (ang < self.bound))
            changed = False
            for fi in bad:
                if self.alive[fi] and self._angle(self.F[fi]) < self.bound:
                    changed |= self._collapse_short_edge(fi) or self._flip_long_edge(fi)
            if not changed:
                return

    def _collapse_short_edge(self, fi) -> bool:
        t = self.F[fi]
        lengths = [np.linalg.norm(self.V[t[(k + 1) % 3]] - self.V[t[k]]) for k in range(3)]
        k = int(np.argmin(lengths))
        if lengths[k] > self.tol:
            return False
        u, w = t[k], t[(k + 1) % 3]
        return self._collapse(max(u, w), min(u, w)) or self._collapse(min(u, w), max(u, w))

    def _ring(self, x) -> set[int]:
        return {y for fi in self.vf[x] for y in self.F[fi]} - {x}

    def _collapse(self, r: int, k: int) -> bool:
        """Remove vertex ``r`` by moving its faces onto ``k`` (edge r-k collapses; k keeps its position)."""
        f1, f2 = self.he.get((r, k)), self.he.get((k, r))
        if f1 is None or f2 is None:
            return False
        x = next(y for y in self.F[f1] if y not in (r, k))
        z = next(y for y in self.F[f2] if y not in (r, k))
        if x == z or self._ring(r) & self._ring(k) != {x, z}:
            return False  # link condition: the collapse would pinch the surface
        moved = [g for g in self.vf[r] if g not in (f1, f2)]
        for g in moved:
            t = self.F[g]
            new = [k if y == r else y for y in t]
            if float(self._normal(new) @ self._normal(t)) <= 0:
                return False  # a face would fold over
        for g in (f1, f2):
            self._unlink(g)
            self.alive[g] = False
        for g in moved:
            self._unlink(g)
            self.F[g] = [k if y == r else y for y in self.F[g]]
            self._link(g)
        self.collapsed += 1
        return True

    def _flip_long_edge(self, fi) -> bool:
        t = self.F[fi]
        lengths = [np.linalg.norm(self.V[t[(k + 1) % 3]] - self.V[t[k]]) for k in range(3)]
        k = int(np.argmax(lengths))
        p, q, c = t[k], t[(k + 1) % 3], t[(k + 2) % 3]
        g = self.he.get((q, p))
        if g is None:
            return False
        d = next(y for y in self.F[g] if y not in (p, q))
        if d == c or (c, d) in self.he or (d, c) in self.he:
            return False
        new_f, new_g = [c, p, d], [d, q, c]
        n_old = self._normal(t) + self._normal(self.F[g])
        if self._normal(new_f) @ n_old <= 0 or self._normal(new_g) @ n_old <= 0:
            return False
        if min(self._angle(new_f), self._angle(new_g)) <= min(self._angle(t), self._angle(self.F[g])):
            return False
        # surface change: the tetrahedron (p, q, c, d) spread over the quad's area
        vol6 = abs(float(np.linalg.det(np.array([self.V[q] - self.V[p], self.V[c] - self.V[p],
                                                  self.V[d] - self.V[p]]))))
        area2 = max(np.linalg.norm(n_old), np.linalg.norm(self._normal(new_f) + self._normal(new_g)))
        if area2 <= 0 or vol6 / area2 > self.flip_tol:
            return False
        self._unlink(fi)
        self._unlink(g)
        self.F[fi], self.F[g] = new_f, new_g
        self._link(fi)
        self._link(g)
        self.flipped += 1
        return True

    def result(self):
        f = np.asarray([t for t, a in zip(self.F, self.alive) if a], dtype=np.int64).reshape(-1, 3)
        return _compact(self.V, f)


def repair_slivers(vertices: np.ndarray, faces: np.ndarray, *, min_angle_deg: float, tolerance_mm: float,
                   flip_tolerance_mm: float | None = None):
    """Repair needle and cap triangles (smallest angle below ``min_angle_deg``) of a closed oriented mesh: a
    needle's short edge (at most ``tolerance_mm`` long) is collapsed; a cap's long edge is flipped when that
    lifts both triangles' smallest angle and moves the surface at most ``flip_tolerance_mm`` (default
    ``tolerance_mm``). Vertices keep their
    positions (a collapse removes one). Returns ``(vertices, faces, n_collapsed, n_flipped)``; the input arrays
    themselves when nothing changes."""
    if not np.any(triangle_min_angles_deg(np.asarray(vertices, dtype=float), np.asarray(faces)) < min_angle_deg):
        return vertices, faces, 0, 0  # nothing to repair: no half-edge map to build
    r = _SliverRepair(vertices, faces, min_angle_deg, tolerance_mm,
                      tolerance_mm if flip_tolerance_mm is None else flip_tolerance_mm)
    r.repair()
    if r.collapsed == 0 and r.flipped == 0:
        return vertices, faces, 0, 0
    v, f = r.result()
    return v, f, r.collapsed, r.flipped


def overlap_depth_mm(region: trimesh.Trimesh, surface: trimesh.Trimesh) -> float:
    """How deep an overlap region (e.g. structure ∩ implant) reaches below ``surface``: the largest unsigned
    distance (libigl, exact point-triangle) from ``surface`` of any vertex of ``region``. The overlap is a
    polyhedron whose vertices include its deepest corners; for the thin shells this is used on it is the depth
    of the shell (for a region with a deep interior it is a lower bound, and such regions fail the volume-share
    check anyway)."""
    import igl

    if len(region.vertices) == 0:
        return 0.0
    d, *_ = igl.signed_distance(np.asarray(region.vertices, dtype=np.float64),
                                np.asarray(surface.vertices, dtype=np.float64),
                                np.asarray(surface.faces, dtype=np.int64),
                                sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED)
    return float(np.max(np.abs(d)))


def clip_outside(mesh: trimesh.Trimesh, body: trimesh.Trimesh, *, min_piece_mm3: float):
    """``mesh`` minus ``body`` (manifold3d), as a list of closed outward pieces; pieces below ``min_piece_mm3``
    (zero-volume slivers and needles the boolean leaves) are dropped. Returns ``(pieces, n_dropped)``."""
    rest = to_manifold(mesh) - to_manifold(body)
    pieces, dropped = [], 0
    for part in rest.decompose():
        if part.volume() >= min_piece_mm3:
            pieces.append(from_manifold(part))
        else:
            dropped += 1
    return pieces, dropped


def body_count(mesh: trimesh.Trimesh) -> int:
    """Number of separate closed bodies (connected components) of a closed mesh."""
    return len(to_manifold(mesh).decompose())


def grid_points_in_mesh(mesh: trimesh.Trimesh, spacing_mm: float) -> np.ndarray:
    """Points of a regular grid (spacing ``spacing_mm``, cell-centred on the mesh's box) inside a closed mesh.

    Returns (k, 3). A mesh smaller than one cell still yields its centroid, so no target is ever empty.
    """
    lo, hi = mesh.bounds
    n = np.maximum(1, np.floor((hi - lo) / spacing_mm).astype(int))
    start = 0.5 * (lo + hi) - 0.5 * (n - 1) * spacing_mm
    axes = [start[i] + spacing_mm * np.arange(n[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    inside = np.asarray(igl.fast_winding_number(np.asarray(mesh.vertices, dtype=np.float64),
                                                np.asarray(mesh.faces, dtype=np.int64), grid)) > 0.5
    pts = grid[inside]
    if len(pts) == 0:
        pts = np.asarray(mesh.centroid)[None]
    return pts


def _segments_cross_triangles(p0: np.ndarray, p1: np.ndarray, tri: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Does segment ``p0[i] -> p1[i]`` meet triangle ``tri[i]`` (k, 3, 3)? (Moller-Trumbore, vectorized; touching
    the triangle's edge or with an end point within ``eps`` counts; a segment in the triangle's plane does not.)"""
    d = p1 - p0
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d, e2)
    a = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(a) > eps
    f = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
    s = p0 - tri[:, 0]
    u = f * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    v = f * np.einsum("ij,ij->i", d, q)
    t = f * np.einsum("ij,ij->i", e2, q)
    tol = 1e-9
    return ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t >= -tol) & (t <= 1 + tol)


def self_intersections(vertices: np.ndarray, faces: np.ndarray, *, max_report: int = 10) -> np.ndarray:
    """Pairs of triangles of a mesh that cross each other (no shared corner), ``(k, 2)`` face indices, at most
    ``max_report``. Broad phase: triangles whose bounding spheres overlap (a KD-tree on the centres); narrow
    phase: an edge of one crossing the other (exact for triangles that are not coplanar)."""
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    tri = V[F]
    c = tri.mean(axis=1)
    r = np.linalg.norm(tri - c[:, None], axis=2).max(axis=1)
    # (the few large triangles, such as a trimmed flat face's fan, each query their own neighbourhood; the
    # many small ones are paired among themselves)
    big = r > 4.0 * float(np.median(r))
    tree = cKDTree(c)
    small_r = float(r[~big].max()) if (~big).any() else 0.0
    pairs = [tree.query_pairs(2.0 * small_r, output_type="ndarray")] if small_r > 0 else []
    for i in np.flatnonzero(big):
        j = np.asarray(tree.query_ball_point(c[i], r[i] + float(r.max())), dtype=np.int64)
        j = j[j != i]
        pairs.append(np.column_stack([np.minimum(i, j), np.maximum(i, j)]))
    pairs = np.unique(np.vstack(pairs), axis=0) if pairs else np.zeros((0, 2), dtype=np.int64)
    if len(pairs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    a, b = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(c[a] - c[b], axis=1) <= r[a] + r[b]
    shared = (F[a][:, :, None] == F[b][:, None, :]).any(axis=(1, 2))
    pairs = pairs[near & ~shared]
    out = []
    for s in range(0, len(pairs), 200_000):
        p = pairs[s:s + 200_000]
        hit = np.zeros(len(p), dtype=bool)
        for x, y in ((p[:, 0], p[:, 1]), (p[:, 1], p[:, 0])):
            for i, j in ((0, 1), (1, 2), (2, 0)):
                hit |= _segments_cross_triangles(tri[x, i], tri[x, j], tri[y])
        out.append(p[hit])
        if sum(len(o) for o in out) >= max_report:
            break
    return np.vstack(out)[:max_report] if out else np.zeros((0, 2), dtype=np.int64)
