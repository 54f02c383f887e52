"""DICOM export of a plan: RT Plan (brachy), RT Structure Set and RT Dose in one study and one frame of
reference (``jointopt export-dicom``, ``jointopt solve --dicom``). pydicom 3 writes them under strict validation,
little-endian explicit VR with file meta.

Modules: :mod:`.study` (patient, study, UIDs, shared modules, writer), :mod:`.rtstruct`, :mod:`.rtplan`,
:mod:`.rtdose`."""
from __future__ import annotations

import math
from datetime import datetime
from pathlib import Path

from ...dicom.common import strict_validation
from ...status import CaseError
from .rtdose import build_rtdose
from .rtplan import build_rtplan
from .rtstruct import build_rtstruct, roi_table
from .study import study_context, write

RTPLAN_FILE = "rtplan.dcm"
RTSTRUCT_FILE = "rtstruct.dcm"
RTDOSE_FILE = "rtdose.dcm"
FILES = (RTPLAN_FILE, RTSTRUCT_FILE, RTDOSE_FILE)

__all__ = ["FILES", "RTDOSE_FILE", "RTPLAN_FILE", "RTSTRUCT_FILE", "check_exportable", "export_dicom"]


def check_exportable(plan: dict, case) -> None:
    """CaseError (one line) when ``plan`` cannot be exported with ``case``."""
    channels = plan.get("channels") or []
    if not channels:
        raise CaseError("plan has no channels; nothing to export")
    if (plan.get("case") or {}).get("name", case.name) != case.name:
        raise CaseError(f"plan case.name {plan['case']['name']!r} is not the case's name {case.name!r}")
    dwell = plan.get("dwell") or {}
    for key in ("source", "air_kerma_strength_U"):
        got, want = dwell.get(key), getattr(case.spec.dwell, key)
        if not (got == want or (isinstance(got, (int, float)) and math.isclose(got, want, rel_tol=1e-9))):
            raise CaseError(f"plan dwell.{key} = {got!r} differs from the case ({want!r})")
    total = 0.0
    for k, ch in enumerate(channels):
        times = ch.get("dwell_times_s")
        if times is None:
            raise CaseError("plan has no dwell times; solve with dose")
        n = len(ch.get("dwell_positions_mm") or [])
        if len(times) != n or len(ch.get("dwell_directions") or []) != n:
            raise CaseError(f"plan channels.{k}.dwell_times_s: expected one time per dwell position and direction")
        if len(ch.get("axis_mm") or []) < 2:
            raise CaseError(f"plan channels.{k}.axis_mm: expected at least two points")
        for j, t in enumerate(times):
            if isinstance(t, bool) or not (isinstance(t, (int, float)) and math.isfinite(t) and t >= 0):
                raise CaseError(f"plan channels.{k}.dwell_times_s.{j} = {t!r}: expected a finite time >= 0 s")
            total += t
    if total <= 0:
        raise CaseError("plan has no dwell time (every dwell time is 0 s); solve with dose")


def export_dicom(plan: dict, case, out_dir: Path, *, created: datetime | None = None) -> dict:
    """Write ``rtplan.dcm``, ``rtstruct.dcm`` and ``rtdose.dcm`` of ``plan`` (of ``case``) into the existing
    directory ``out_dir``; returns a JSON-able record (files, UIDs, dose grid, notes). ``created``: the export
    time (default now); it becomes the instance dates and, when the case has none, the source strength
    reference date/time."""
    check_exportable(plan, case)
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise CaseError(f"{out_dir}: the DICOM output directory does not exist")
    ctx = study_context(plan, case, created)
    notes = list(ctx.notes)
    if plan.get("status", "ok") != "ok":
        notes.append(f"the plan's status is {plan.get('status')!r} ({'; '.join(plan.get('failures') or [])})")
    with strict_validation():
        rois = roi_table(plan, case)
        roi_numbers = {(("channel", r.key) if r.kind == "channel" else r.key): r.number for r in rois}
        try:
            rs, rs_record = build_rtstruct(plan, case, ctx, rois)
            rp, rp_record, plan_notes = build_rtplan(plan, case, ctx, roi_numbers)
            rd, rd_record = build_rtdose(plan, case, ctx, roi_numbers)
        except ValueError as exc:  # pydicom refused a value (e.g. a case name that is not a valid PN)
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CaseError(f"cannot export the plan to DICOM: {first}") from None
        notes += plan_notes
        for d, name in ((rp, RTPLAN_FILE), (rs, RTSTRUCT_FILE), (rd, RTDOSE_FILE)):
            write(d, out_dir / name)
    notes.append("ChannelLength is the channel's length in the implant (entry to closed tip); add the transfer "
                 "tube's length on the afterloader console")
    if rd_record["cap"]["saturated_voxels"]:
        notes.append(f"RT Dose: {rd_record['cap']['saturated_voxels']} voxel(s) next to the sources above "
                     f"{rd_record['cap']['cap_gy']:.4g} Gy are stored at that cap")
    return {
        "files": list(FILES),
        "sop_instance_uids": dict(ctx.sop_uids),
        "series_instance_uids": dict(ctx.series_uids),
        "study_instance_uid": ctx.study_uid,
        "frame_of_reference_uid": ctx.frame_of_reference_uid,
        "imported_patient": ctx.imported,
        "patient": {k: str(v) for k, v in ctx.patient.items()},
        "rtplan": rp_record,
        "rtstruct": rs_record,
        "dose_grid": rd_record,
        "notes": notes,
    }
