"""What a case may ask for, checked before any work: a plausible range for every physical quantity, and a memory
budget for the grids, point sets and dose matrices the case implies.

A value outside its range is a typo or a unit slip (metres for millimetres, cGy for Gy), never a plan: each
range is wide around clinical practice and says why. The memory estimate is made from the case alone (the
implant's box, the structures' volumes and the settings) in well under a second; a case whose estimate exceeds
the budget (``--max-memory-gb``; default :data:`MEMORY_FRACTION` of the machine's memory) is refused with one line
naming the largest item and the setting that drives it. Both are documented in docs/case-format.md (a test
keeps the table there equal to :data:`RANGES`).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Iterable

from .status import CaseError

#: field (dotted; ``*`` for every item of a list) -> (least, greatest, unit, why)
RANGES: dict[str, tuple[float, float, str, str]] = {
    "entry.radius_mm": (0.5, 200.0, "mm", "an entry disc on an implant's base"),
    "targets.*.prescription_gy": (0.1, 50.0, "Gy", "an HDR fraction is 3-20 Gy"),
    "oars.*.d2cc_limit_gy": (0.1, 100.0, "Gy", "a per-fraction D2cc limit"),
    "channel.diameter_mm": (0.5, 10.0, "mm", "afterloader catheters are 1-6 mm"),
    "channel.min_bend_radius_mm": (0.25, 1000.0, "mm", "catheters bend to 5-30 mm"),
    "channel.wall_mm": (0.1, 20.0, "mm", "a printed wall"),
    "dwell.step_mm": (0.5, 50.0, "mm", "afterloader steps are 1-10 mm"),
    "dwell.air_kerma_strength_U": (100.0, 100000.0, "U", "a new Ir-192 HDR source is about 40 000 U"),
    "planner.step_mm": (0.5, 200.0, "mm", "an RRT extension"),
    "planner.check_spacing_mm": (0.05, 10.0, "mm", "clearance checks along an arc"),
    "planner.sdf_spacing_mm": (0.1, 5.0, "mm", "the clearance grid; 0.5-1 mm resolves a channel"),
    "planner.mark_range_mm": (1.0, 200.0, "mm", "tumour within reach of the surface"),
    "planner.max_segment_length_mm": (1.0, 300.0, "mm", "a dwell segment"),
    "dose.target_grid_mm": (0.25, 10.0, "mm", "dose points in a target; 1-2 mm is clinical"),
    "dose.oar_grid_mm": (0.25, 20.0, "mm", "dose points in an OAR"),
    "dose.body_grid_mm": (0.5, 20.0, "mm", "the tissue sample"),
    "dose.body_margin_mm": (0.0, 200.0, "mm", "the tissue sample's margin"),
    "dose.export_grid_mm": (0.25, 10.0, "mm", "the RT Dose grid; 1-3 mm is clinical"),
    "dose.max_dwell_time_s": (0.1, 3600.0, "s", "one dwell"),
    "baselines.ring.ring_diameter_mm": (5.0, 200.0, "mm", "ring applicators are 26-34 mm"),
    "baselines.ring.tandem_length_mm": (1.0, 200.0, "mm", "tandems are 20-80 mm"),
    "tandem.length_mm": (1.0, 200.0, "mm", "tandems are 20-80 mm"),
    "tandem.diameter_mm": (0.5, 10.0, "mm", "a tandem tube"),
    "interstitial.max_depth_mm": (1.0, 200.0, "mm", "needles reach 20-60 mm into tissue"),
    "interstitial.oar_margin_mm": (0.0, 100.0, "mm", "a needle's distance to an OAR"),
    "interstitial.separation_mm": (0.5, 100.0, "mm", "between needles"),
    "interstitial.diameter_mm": (0.5, 10.0, "mm", "a needle (6F is 2 mm)"),
}

#: an implant's largest extent (mm): outside this the mesh is in other units
IMPLANT_EXTENT_MM = (5.0, 500.0)
#: the default memory budget: this share of the machine's memory
MEMORY_FRACTION = 0.75
#: bytes per clearance-grid node while it is built (exact distances, signs, the trilinear table): measured on
#: gyn1 at 0.35 mm (5.1e6 nodes), 154 bytes of peak RSS growth per node
GRID_BYTES_PER_NODE = 160
#: bytes per dose-matrix entry (float64) and per dose point (coordinates, flags): an upper bound (the dose
#: stages subsample and hold fewer)
DOSE_ENTRY_BYTES = 8
POINT_BYTES = 64
#: the rest of a plan (imports, meshes, solvers). gyn1 `optimized`, one worker: peak RSS 380 MiB measured,
#: 0.87 GiB estimated (the estimate errs high)
BASE_BYTES = 300 * 2**20


def _items(doc, parts: list[str], prefix: str = "") -> Iterable[tuple[str, object]]:
    if not parts:
        yield prefix, doc
        return
    head, rest = parts[0], parts[1:]
    if head == "*":
        for i, item in enumerate(doc or []):
            yield from _items(item, rest, f"{prefix}.{i}" if prefix else str(i))
    elif isinstance(doc, dict) and doc.get(head) is not None:
        yield from _items(doc[head], rest, f"{prefix}.{head}" if prefix else head)


def check_ranges(spec, label: str) -> None:
    """CaseError (one line naming the field, its range and why) for the first value outside :data:`RANGES`."""
    doc = spec.model_dump()
    for field, (lo, hi, unit, why) in RANGES.items():
        for where, value in _items(doc, field.split(".")):
            if not (lo <= float(value) <= hi):
                raise CaseError(f"{label}: {where}: expected {lo:g} to {hi:g} {unit} ({why}), got {value:g}")


def check_extent(extent_mm: float, label: str) -> None:
    """CaseError with a units hint for an implant far too small or large to be in mm."""
    lo, hi = IMPLANT_EXTENT_MM
    if extent_mm < lo or extent_mm > hi:
        hint = (" (a mesh in metres or cm? meshes are in mm)" if extent_mm < lo else
                " (a mesh in micrometres, or not an implant? meshes are in mm)")
        raise CaseError(f"{label}: implant.mesh: expected an implant {lo:g}-{hi:g} mm across, got {extent_mm:.4g} mm"
                        + hint)


def machine_memory_gb() -> float:
    """The memory this process may use (GiB): the cgroup's limit if there is one, else the machine's."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(p) as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit():
            total = min(total, int(text))
    return total / 2**30


def default_budget_gb() -> float:
    return MEMORY_FRACTION * machine_memory_gb()


@dataclass(frozen=True)
class MemoryItem:
    what: str
    bytes: float
    setting: str  # the case setting to change


def estimate_memory(case) -> list[MemoryItem]:
    """The largest allocations a plan of ``case`` makes, estimated from the case (the largest first)."""
    import numpy as np

    spec = case.spec
    v = np.asarray(case.implant.vertices_mm)
    lo, hi = v.min(axis=0), v.max(axis=0)
    s = float(spec.planner.sdf_spacing_mm)
    nodes = float(np.prod(np.ceil((hi - lo + 4 * s) / s) + 1))
    items = [MemoryItem(f"clearance grid ({nodes:.3g} nodes)", nodes * GRID_BYTES_PER_NODE, "planner.sdf_spacing_mm")]

    d = spec.dose
    tpts = sum(t.mesh.volume_mm3 for t in case.targets) / d.target_grid_mm ** 3
    opts = sum(o.mesh.volume_mm3 for o in case.oars) / d.oar_grid_mm ** 3
    boxes = [np.asarray(x.mesh.vertices_mm) for x in case.targets] + [v]
    allv = np.vstack(boxes)
    body = float(np.prod(allv.max(axis=0) - allv.min(axis=0) + 2 * d.body_margin_mm)) / d.body_grid_mm ** 3
    step = float(spec.dwell.step_mm)
    dwells = spec.planner.max_segments * (spec.planner.max_segment_length_mm / step + 1)
    dwells = max(dwells, spec.selection.max_candidates * (spec.planner.max_segment_length_mm / step + 1))
    if spec.tandem is not None:
        dwells += spec.tandem.length_mm / step + 1
    if spec.interstitial is not None:
        dwells += spec.interstitial.max_needles * (spec.interstitial.max_depth_mm / step + 1)
    # the dose matrices hold every target and OAR point (the body sample is subsampled to max points per
    # structure), for every candidate dwell position
    kept_body = min(body, float(spec.selection.max_points) * 4)
    entries = (tpts + opts + kept_body) * dwells
    which = ("dose.target_grid_mm" if tpts >= opts else "dose.oar_grid_mm") if step >= 1.0 else "dwell.step_mm"
    items.append(MemoryItem(f"dose matrices ({tpts + opts:.3g} dose points x {dwells:.3g} dwell positions)",
                            entries * DOSE_ENTRY_BYTES + (tpts + opts + body) * POINT_BYTES, which))
    ex = float(d.export_grid_mm)
    export = float(np.prod(allv.max(axis=0) - allv.min(axis=0) + 2 * 10.0)) / ex ** 3
    items.append(MemoryItem(f"RT Dose grid ({export:.3g} voxels)", export * (DOSE_ENTRY_BYTES + POINT_BYTES),
                            "dose.export_grid_mm"))
    items.sort(key=lambda it: -it.bytes)
    return items


def check_memory(case, budget_gb: float | None = None) -> float:
    """The estimated peak (GiB); CaseError naming the largest item and its setting when it exceeds the budget."""
    budget = default_budget_gb() if budget_gb is None else float(budget_gb)
    items = estimate_memory(case)
    total = (BASE_BYTES + sum(it.bytes for it in items)) / 2**30
    if not math.isfinite(total) or total > budget:
        top = items[0]
        raise CaseError(f"{case.path.name}: the plan would need about {total:.3g} GiB, more than the memory budget "
                        f"of {budget:.3g} GiB (--max-memory-gb): {top.what} takes {top.bytes / 2**30:.3g} GiB; "
                        f"raise {top.setting} (or the budget)")
    return total
