"""The meshes of a case on load: read (one-line errors for missing, truncated or open files), cleaned (welds,
needle slivers), and the contours checked against the implant and each other (thin overlaps clipped, deep ones
refused). Called by :mod:`jointopt.case`; every problem is a one-line :class:`CaseError` naming the field."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from .constants import (CLIP_MIN_PIECE_MM3, MESH_CLEAN_TOLERANCE_MM, MESH_CLEAN_VOLUME_REL, MESH_COLLAPSE_MAX_EDGE_MM, TOL,
                        MESH_SLIVER_ANGLE_DEG, MESH_WELD_TOLERANCE_REL)
from .geometry import frozen
from .records import MeshData, Structure
from .status import CaseError


@dataclass(frozen=True, slots=True)
class Overlap:
    """A structure overlapping the implant (``with_`` = "implant"; clipped) or another structure (kept)."""

    structure: str
    with_: str
    volume_mm3: float
    depth_mm: float | None  # below the implant surface; None for structure-structure overlaps
    action: str  # "clipped" | "kept"
    pieces: int = 1  # bodies left after clipping
    pieces_dropped: int = 0  # zero-volume pieces the clip left and that were dropped


@dataclass(frozen=True, slots=True)
class MeshCleaning:
    """What loading did to one mesh file (weld, degenerate faces, sliver repair)."""

    field: str
    file: str
    faces_before: int
    faces_after: int
    min_angle_before_deg: float
    min_angle_after_deg: float
    vertices_welded: int = 0
    faces_dropped: int = 0
    edges_collapsed: int = 0
    edges_flipped: int = 0
    reverted: str = ""  # why a cleaning result was discarded (the mesh was kept as read), or ""

    @property
    def changed(self) -> bool:
        return bool(self.vertices_welded or self.faces_dropped or self.edges_collapsed or self.edges_flipped)

    @property
    def noticeable(self) -> bool:
        return self.changed or self.min_angle_before_deg < MESH_SLIVER_ANGLE_DEG or bool(self.reverted)


@dataclass(frozen=True, slots=True)
class _Noted:
    record: Overlap
    note: str


def _contours(targets, oars, implant: trimesh.Trimesh, opts, label: str):  # opts: case.ContoursSpec
    """Clip structures that overlap the implant by a thin shell (refuse deeper / larger overlaps), then note the
    structures that overlap each other (kept as drawn)."""
    noted: list[_Noted] = []
    fields = [f"targets.{i}.mesh" for i in range(len(targets))] + [f"oars.{i}.mesh" for i in range(len(oars))]
    out = []
    for field, s in zip(fields, (*targets, *oars)):
        s, n = _clip_to_outside(s, implant, opts, field, label)
        out.append(s)
        noted.extend(n)
    for a in range(len(out)):
        for b in range(a + 1, len(out)):
            vol = _intersection_volume(out[a].mesh.to_trimesh(), out[b].mesh.to_trimesh(), fields[a], label)
            if vol > TOL.overlap_volume_mm3:
                rec = Overlap(out[a].name, out[b].name, vol, None, "kept")
                noted.append(_Noted(rec, f"{out[a].name} and {out[b].name} overlap by {vol:.3g} mm^3; both kept as "
                                         "drawn (dose points there count for both)"))
    return tuple(out[:len(targets)]), tuple(out[len(targets):]), noted


def _clip_to_outside(s: Structure, implant: trimesh.Trimesh, opts, field: str, label: str):
    """``s`` clipped to the implant's outside when it overlaps the implant by a thin shell; CaseError when the
    overlap is deeper than ``opts.max_overlap_depth_mm`` or larger than ``opts.max_overlap_percent``."""
    from .geometry.meshes import body_count, clip_outside, from_manifold, overlap_depth_mm

    sm = s.mesh.to_trimesh()
    inter = _intersection(implant, sm, field, label)
    vol = 0.0 if inter is None else float(inter.volume())
    if vol <= TOL.overlap_volume_mm3:
        return s, []
    pct = 100.0 * vol / float(sm.volume)
    depth = overlap_depth_mm(from_manifold(inter), implant)
    if depth > opts.max_overlap_depth_mm or pct > opts.max_overlap_percent:
        raise CaseError(f"{label}: {field}: expected tissue outside the implant (an overlap at most "
                        f"{opts.max_overlap_depth_mm:g} mm deep and {opts.max_overlap_percent:g} % of the structure, "
                        f"contours.max_overlap_depth_mm / max_overlap_percent), but {s.name!r} overlaps it by "
                        f"{vol:.3g} mm^3 ({pct:.3g} % of its volume), {depth:.3g} mm deep")
    pieces, dropped = clip_outside(sm, implant, min_piece_mm3=CLIP_MIN_PIECE_MM3)
    if not pieces:
        raise CaseError(f"{label}: {field}: expected tissue outside the implant, but nothing of {s.name!r} is left "
                        "outside it")
    clipped = trimesh.util.concatenate(pieces) if len(pieces) > 1 else pieces[0]
    v, f, _ = _repair(clipped)
    mesh = MeshData(s.mesh.name, frozen(v), frozen(f, dtype=np.int64), s.mesh.source_path)
    split = len(pieces) > body_count(sm)
    note = (f"{s.name} overlapped the implant by {vol:.3g} mm^3 (at most {depth:.2g} mm deep); clipped to the "
            f"implant's outside" + (f", which split it into {len(pieces)} pieces (all kept)" if split else ""))
    rec = Overlap(s.name, "implant", vol, depth, "clipped", len(pieces), dropped)
    return Structure(s.name, mesh, s.prescription_gy, s.d2cc_limit_gy), [_Noted(rec, note)]


def _check_stl(p: Path, rel: str, field: str, label: str) -> None:
    """Refuse a truncated binary STL or a 'solid' file without facets before trimesh sees it (its fallbacks raise
    unrelated errors). Binary STL: 80-byte header, uint32 triangle count n, then 50 bytes per triangle."""
    if p.suffix.lower() != ".stl":
        return
    size = p.stat().st_size
    with p.open("rb") as fh:
        head = fh.read(4096)
    if size >= 84:
        n = int(np.frombuffer(head[80:84], dtype="<u4")[0])
        if size == 84 + 50 * n:
            return  # a complete binary STL (its header may start with 'solid' too)
    if head[:5].lower() == b"solid":
        if b"facet" not in head.lower():
            raise CaseError(f"{label}: {field}: cannot read mesh {rel}: it starts with 'solid' but has no 'facet' "
                            "(neither an ASCII nor a binary STL)")
        return
    if size < 84:
        raise CaseError(f"{label}: {field}: truncated binary STL {rel}: {size} bytes, shorter than the 84-byte header")
    if size < 84 + 50 * n:
        raise CaseError(f"{label}: {field}: truncated binary STL {rel}: header says {n} triangles "
                        f"({84 + 50 * n} bytes), the file has {size} bytes")


def _load_mesh(base: Path, rel: str, field: str, label: str) -> tuple[MeshData, MeshCleaning]:
    """Read, check and clean one mesh file (see :func:`_clean`)."""
    p = (base / rel)
    if p.is_dir():
        raise CaseError(f"{label}: {field}: {rel} is a directory; expected a mesh file (looked for {p.resolve()})")
    if not p.is_file():
        raise CaseError(f"{label}: {field}: mesh file not found: {rel} (looked for {p.resolve()})")
    _check_stl(p, rel, field, label)
    try:
        m = trimesh.load(str(p), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds on corrupt files
        raise CaseError(f"{label}: {field}: cannot read mesh {rel} ({type(exc).__name__})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise CaseError(f"{label}: {field}: expected a triangle mesh in {rel}, found none")
    if not np.all(np.isfinite(m.vertices)):
        raise CaseError(f"{label}: {field}: expected finite vertex coordinates in {rel}")
    m.remove_unreferenced_vertices()
    v, f, report = _clean(m, rel, field, label)
    return MeshData(Path(rel).stem, frozen(v), frozen(f, dtype=np.int64), str(p.resolve())), report


def _check_closed(m: trimesh.Trimesh, rel: str, field: str, label: str) -> None:
    if not m.is_watertight:
        raise CaseError(f"{label}: {field}: expected a closed (watertight) mesh, {rel} is open")
    if not m.is_winding_consistent:
        raise CaseError(f"{label}: {field}: expected consistently oriented faces in {rel}")
    if m.volume <= 0:
        raise CaseError(f"{label}: {field}: expected outward-facing normals, {rel} is inverted (negative volume)")


def _clean(m: trimesh.Trimesh, rel: str, field: str, label: str):
    """Weld coincident vertices (within MESH_WELD_TOLERANCE_REL of the mesh's size) and drop the faces that lose
    a corner, check the mesh is closed and outward, then repair slivers (needles collapsed, caps flipped; see
    :func:`jointopt.meshops.repair_slivers`). A mesh without welds or slivers is returned as read (same arrays)."""
    from .geometry.meshes import min_triangle_angle_deg, weld_vertices

    v0, f0 = np.asarray(m.vertices), np.asarray(m.faces)
    before = min_triangle_angle_deg(v0, f0)
    scale = float(np.linalg.norm(np.ptp(v0, axis=0)))
    v1, f1, welded, dropped = weld_vertices(v0, f0, MESH_WELD_TOLERANCE_REL * scale)
    reverted = ""
    if welded or dropped:
        wm = trimesh.Trimesh(v1, f1, process=False)
        if m.is_watertight and not (wm.is_watertight and wm.is_winding_consistent):
            v1, f1, welded, dropped = v0, f0, 0, 0
            reverted = "welding would open the mesh"
        else:
            m = wm
    _check_closed(m, rel, field, label)
    v2, f2, why = _repair(m)
    coll, flip = why if isinstance(why, tuple) else (0, 0)
    if isinstance(why, str):
        reverted = why
    report = MeshCleaning(field, rel, len(f0), len(f2), before, min_triangle_angle_deg(v2, f2), welded, dropped,
                          coll, flip, reverted)
    return v2, f2, report


def _repair(m: trimesh.Trimesh):
    """Sliver repair of a closed outward mesh, kept only if the result is still closed, consistently wound, an
    oriented 2-manifold and of the same volume (within MESH_CLEAN_VOLUME_REL). Returns ``(vertices, faces,
    (collapsed, flipped))``, or the input arrays and the reason the repair was discarded."""
    from .geometry.meshes import repair_slivers, to_manifold

    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    v2, f2, coll, flip = repair_slivers(v, f, min_angle_deg=MESH_SLIVER_ANGLE_DEG,
                                        tolerance_mm=MESH_COLLAPSE_MAX_EDGE_MM,
                                        flip_tolerance_mm=MESH_CLEAN_TOLERANCE_MM)
    if not (coll or flip):
        return v, f, (0, 0)
    out = trimesh.Trimesh(v2, f2, process=False)
    ok = out.is_watertight and out.is_winding_consistent and abs(out.volume - m.volume) <= MESH_CLEAN_VOLUME_REL * abs(m.volume)
    if ok:
        try:
            to_manifold(out)
        except ValueError:
            ok = False
    if not ok:
        return v, f, "the sliver repair would not keep the mesh closed with its volume"
    return v2, f2, (coll, flip)


def _cleaning_note(c: MeshCleaning) -> str:
    if not c.noticeable:
        return ""
    what = []
    if c.vertices_welded:
        what.append(f"{c.vertices_welded} coincident vertices welded")
    if c.faces_dropped:
        what.append(f"{c.faces_dropped} degenerate faces dropped")
    if c.edges_collapsed:
        what.append(f"{c.edges_collapsed} needle edges collapsed")
    if c.edges_flipped:
        what.append(f"{c.edges_flipped} cap edges flipped")
    done = ", ".join(what) if what else "left as read"
    tail = f" ({c.reverted})" if c.reverted else ""
    return (f"{c.field} {c.file}: mesh cleaned on load: {done}{tail}; smallest triangle angle "
            f"{c.min_angle_before_deg:.3g} -> {c.min_angle_after_deg:.3g} deg, {c.faces_before} -> {c.faces_after} faces")


def _intersection(a: trimesh.Trimesh, b: trimesh.Trimesh, field: str, label: str):
    """a ∩ b as a manifold3d Manifold, or None when the bounding boxes do not overlap."""
    lo = np.maximum(a.bounds[0], b.bounds[0])
    hi = np.minimum(a.bounds[1], b.bounds[1])
    if np.any(lo >= hi):
        return None
    from .geometry.meshes import to_manifold

    try:
        return to_manifold(a) ^ to_manifold(b)
    except ValueError as exc:
        raise CaseError(f"{label}: {field}: expected an oriented 2-manifold mesh ({exc})") from None


def _intersection_volume(a: trimesh.Trimesh, b: trimesh.Trimesh, field: str = "mesh", label: str = "case") -> float:
    """Volume of a ∩ b (mm^3), by manifold3d booleans; bounding boxes first."""
    inter = _intersection(a, b, field, label)
    return 0.0 if inter is None else float(inter.volume())
