"""Mesh booleans and channel lumens with manifold3d (float64 meshes; mm)."""
from __future__ import annotations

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


def carve(implant: trimesh.Trimesh, lumens: list[manifold3d.Manifold]) -> trimesh.Trimesh:
    """Implant minus every lumen, ready for a float32 STL (see :func:`to_stl_ready`)."""
    body = to_manifold(implant)
    if lumens:
        body = manifold3d.Manifold.batch_boolean([body, *lumens], manifold3d.OpType.Subtract)
    return to_stl_ready(body)


def to_stl_ready(m: manifold3d.Manifold) -> trimesh.Trimesh:
    """A mesh that stays watertight after the float32 rounding of STL files.

    Booleans leave edges of 1e-8 mm; STL stores float32 coordinates, which merges such vertices and breaks the
    2-manifold. So snap the vertices to float32 first, merge coincident ones, drop the triangles that became
    degenerate, and rebuild the manifold (manifold3d checks it is still an oriented 2-manifold). If it is not,
    the unsnapped mesh is returned and the caller's watertight check reports the problem.
    """
    mesh = m.to_mesh64()
    v = np.asarray(mesh.vert_properties)[:, :3].astype(np.float32)
    uniq, inv = np.unique(v, axis=0, return_inverse=True)
    tv = inv.reshape(-1)[np.asarray(mesh.tri_verts)]
    keep = (tv[:, 0] != tv[:, 1]) & (tv[:, 1] != tv[:, 2]) & (tv[:, 0] != tv[:, 2])
    snapped = manifold3d.Manifold(manifold3d.Mesh(vert_properties=uniq, tri_verts=tv[keep].astype(np.uint32)))
    if snapped.status() != manifold3d.Error.NoError:
        return from_manifold(m)
    out = snapped.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties)[:, :3].astype(np.float64), np.asarray(out.tri_verts),
                           process=False)

