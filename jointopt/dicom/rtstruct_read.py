"""Read a DICOM RT Structure Set (pydicom): its ROIs with their contours, the patient and study attributes, and
the UIDs an export needs. Every problem is a one-line :class:`~jointopt.status.CaseError` naming the attribute
or the ROI.

Attribute values are taken as stored (the raw text, not pydicom's validated conversion), so a clinical file
with an invalid value (a birth date "UNKNOWN") still reads; :func:`jointopt.dicom.common.sanitize` decides what
an export may copy."""
from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import pydicom
from pydicom import config
from pydicom.dataelem import RawDataElement

from ..status import CaseError
from .common import PATIENT_ATTRIBUTES, STUDY_ATTRIBUTES, read_dataset

#: SOP Class UID of the RT Structure Set Storage
RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
CLOSED_PLANAR = "CLOSED_PLANAR"
LINE_TYPES = ("OPEN_NONPLANAR", "OPEN_PLANAR", "POINT")


@dataclass(frozen=True)
class Contour:
    """One item of the ContourSequence: its ContourGeometricType and its points ``(k, 3)`` (mm, patient)."""
    geometric_type: str
    points_mm: np.ndarray


@dataclass(frozen=True)
class Roi:
    number: int
    name: str
    frame_of_reference_uid: str
    contours: tuple[Contour, ...]
    interpreted_type: str = ""  # RTROIInterpretedType ("" when absent)

    @property
    def geometric_types(self) -> tuple[str, ...]:
        return tuple(sorted({c.geometric_type for c in self.contours}))


@dataclass(frozen=True)
class StructureSet:
    path: Path
    sop_instance_uid: str
    patient: dict[str, str]  # DICOM keyword -> value as stored (PATIENT_ATTRIBUTES only)
    study: dict[str, str]  # STUDY_ATTRIBUTES as stored
    referenced_frame_of_reference_uids: tuple[str, ...]
    referenced_series_uid: str | None
    structure_set_label: str
    rois: tuple[Roi, ...] = field(default_factory=tuple)

    @property
    def label(self) -> str:
        return self.path.name

    def roi(self, name: str, what: str = "ROI") -> Roi:
        """The ROI called ``name`` (case-insensitive); CaseError listing the ROIs there are."""
        want = name.strip().casefold()
        hits = [r for r in self.rois if r.name.strip().casefold() == want]
        if not hits:
            there = ", ".join(repr(r.name) for r in self.rois) or "none"
            raise CaseError(f"{self.label}: {what} {name!r}: no such ROI in the structure set; it has {there}")
        if len(hits) > 1:
            raise CaseError(f"{self.label}: {what} {name!r}: {len(hits)} ROIs have this name (numbers "
                            f"{', '.join(str(r.number) for r in hits)}); rename one")
        return hits[0]

    def closed_contours(self, roi: Roi, what: str = "ROI") -> tuple[Contour, ...]:
        """The ROI's CLOSED_PLANAR contours; CaseError if it has none or has contours of another type."""
        if not roi.contours:
            raise CaseError(f"{self.label}: {what} {roi.name!r} (ROI number {roi.number}) has no contours "
                            "(ROIContourSequence has no ContourSequence for it)")
        other = sorted({c.geometric_type for c in roi.contours if c.geometric_type != CLOSED_PLANAR})
        if other:
            bad = sum(c.geometric_type != CLOSED_PLANAR for c in roi.contours)
            raise CaseError(f"{self.label}: {what} {roi.name!r}: expected CLOSED_PLANAR contours (a closed structure), "
                            f"but {bad} of its {len(roi.contours)} contours are {'/'.join(other)}")
        return roi.contours

    def check_one_frame(self, rois: Iterable[Roi]) -> str:
        """The one frame of reference UID of ``rois``; CaseError naming the ROIs and UIDs when they differ."""
        rois = list(rois)
        frames: dict[str, list[str]] = {}
        for r in rois:
            frames.setdefault(r.frame_of_reference_uid, []).append(r.name)
        if len(frames) > 1:
            parts = "; ".join(f"{', '.join(repr(n) for n in names)} on {uid or '(none)'}"
                              for uid, names in frames.items())
            raise CaseError(f"{self.label}: ReferencedFrameOfReferenceUID: expected one frame of reference for all "
                            f"ROIs used, got {len(frames)}: {parts}")
        uid = next(iter(frames)) if frames else ""
        if not uid:
            raise CaseError(f"{self.label}: ReferencedFrameOfReferenceUID: missing for ROI "
                            f"{rois[0].name if rois else '?'!r}")
        return uid


def _text(ds: pydicom.Dataset, keyword: str) -> str | None:
    """The stored text of a top-level attribute (raw bytes decoded; no value validation), or None if absent."""
    tag = pydicom.datadict.tag_for_keyword(keyword)
    if tag is None or tag not in ds:
        return None
    elem = ds.get_item(tag)
    value = elem.value if isinstance(elem, RawDataElement) else ds[tag].value
    if value is None:
        return ""
    if isinstance(value, bytes):
        encoding = getattr(ds, "_character_set", None) or ["iso8859"]
        if isinstance(encoding, str):  # pydicom gives one encoding as a str (a list of them otherwise)
            encoding = [encoding]
        try:
            return pydicom.charset.decode_bytes(value, list(encoding), set()).strip("\x00 ").strip()
        except Exception:  # an undecodable value: keep what is printable
            return value.decode("latin-1", errors="replace").strip("\x00 ").strip()
    return str(value).strip()


def _points(item: pydicom.Dataset) -> np.ndarray:
    """ContourData as ``(k, 3)`` floats, parsed from the raw text when possible (fast for large contours)."""
    tag = 0x30060050
    if tag not in item:
        return np.zeros((0, 3))
    elem = item.get_item(tag)
    if isinstance(elem, RawDataElement) and isinstance(elem.value, bytes):
        text = elem.value.replace(b"\x00", b" ").strip()
        values = np.array(text.split(b"\\"), dtype=float) if text else np.zeros(0)
    else:
        v = item[tag].value
        values = np.asarray([float(x) for x in (v if isinstance(v, Sequence) else [v])], dtype=float)
    if values.size % 3:
        raise ValueError(f"ContourData has {values.size} values, not a multiple of 3")
    return values.reshape(-1, 3)


@contextmanager
def _lenient_reading() -> Iterator[None]:
    """Clinical files carry over-long or invalid values (DS with 17 characters, a date "UNKNOWN"): read them
    without pydicom's validation warnings; what an export copies is sanitized separately."""
    old = config.settings.reading_validation_mode
    config.settings.reading_validation_mode = config.IGNORE
    try:
        yield
    finally:
        config.settings.reading_validation_mode = old


def read_structure_set(path: Path) -> StructureSet:
    """The structure set at ``path``; CaseError (one line) when it is not one or is malformed."""
    with _lenient_reading():
        return _read(Path(path))


def _read(path: Path) -> StructureSet:
    label = path.name
    try:
        ds = read_dataset(path, "DICOM RT Structure Set")
    except ValueError as exc:
        raise CaseError(str(exc)) from None
    modality = _text(ds, "Modality")
    sop_class = _text(ds, "SOPClassUID")
    if modality != "RTSTRUCT":
        raise CaseError(f"{label}: Modality: expected RTSTRUCT (an RT Structure Set), got {modality!r}")
    if sop_class != RT_STRUCTURE_SET_STORAGE:
        raise CaseError(f"{label}: SOPClassUID: expected {RT_STRUCTURE_SET_STORAGE} (RT Structure Set Storage), "
                        f"got {sop_class!r}")
    sop_uid = _text(ds, "SOPInstanceUID") or ""
    if "StructureSetROISequence" not in ds:
        raise CaseError(f"{label}: StructureSetROISequence: missing (a structure set without ROIs)")
    patient = {k: v for k in PATIENT_ATTRIBUTES if (v := _text(ds, k)) is not None}
    study = {k: v for k in STUDY_ATTRIBUTES if (v := _text(ds, k)) is not None}

    frames: list[str] = []
    series: str | None = None
    for fr in ds.get("ReferencedFrameOfReferenceSequence", []):
        if "FrameOfReferenceUID" in fr:
            frames.append(str(fr.FrameOfReferenceUID))
        for st in fr.get("RTReferencedStudySequence", []):
            for se in st.get("RTReferencedSeriesSequence", []):
                if series is None and "SeriesInstanceUID" in se:
                    series = str(se.SeriesInstanceUID)

    contours_by_number: dict[int, list[Contour]] = {}
    for rc in ds.get("ROIContourSequence", []):
        if "ReferencedROINumber" not in rc:
            raise CaseError(f"{label}: ROIContourSequence: an item without ReferencedROINumber")
        number = int(rc.ReferencedROINumber)
        items = contours_by_number.setdefault(number, [])
        for k, c in enumerate(rc.get("ContourSequence", [])):
            gtype = str(c.get("ContourGeometricType", "")).strip().upper()
            try:
                pts = _points(c)
            except ValueError as exc:
                raise CaseError(f"{label}: ROI number {number}: contour {k + 1}: {exc}") from None
            if len(pts):
                items.append(Contour(gtype, pts))
    interpreted = {int(o.ReferencedROINumber): str(o.get("RTROIInterpretedType", "") or "")
                   for o in ds.get("RTROIObservationsSequence", []) if "ReferencedROINumber" in o}

    rois: list[Roi] = []
    for item in ds.StructureSetROISequence:
        if "ROINumber" not in item:
            raise CaseError(f"{label}: StructureSetROISequence: an item without ROINumber")
        number = int(item.ROINumber)
        name = str(item.get("ROIName", "") or "").strip() or f"ROI_{number}"
        frame = str(item.get("ReferencedFrameOfReferenceUID", "") or "")
        rois.append(Roi(number, name, frame, tuple(contours_by_number.get(number, ())), interpreted.get(number, "")))
    return StructureSet(path=path, sop_instance_uid=sop_uid, patient=patient, study=study,
                        referenced_frame_of_reference_uids=tuple(frames), referenced_series_uid=series,
                        structure_set_label=_text(ds, "StructureSetLabel") or "", rois=tuple(rois))
