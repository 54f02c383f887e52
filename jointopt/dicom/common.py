"""Helpers every DICOM reader and writer here uses: strict pydicom validation, DS formatting that never exceeds
16 characters, sanitizing of copied patient/study attributes, and deterministic UIDs.

pydicom 3 traps (../shared/docs/traps.md): ``writing_validation_mode = RAISE`` alone does not stop over-long DS
values, so both modes are set; ``format_number_as_ds(9.999999999999998)`` returns 17 characters, so numbers are
rounded to a number of significant digits first."""
from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Iterator

import numpy as np
import pydicom
from pydicom import config
from pydicom.dataelem import DataElement, RawDataElement
from pydicom.dataset import Dataset
from pydicom.tag import Tag
from pydicom.uid import generate_uid
from pydicom.valuerep import format_number_as_ds, validate_value

#: the patient and study attributes a case's ``dicom`` block may carry (DICOM keywords) and their VRs
PATIENT_ATTRIBUTES = {"PatientName": "PN", "PatientID": "LO", "IssuerOfPatientID": "LO",
                      "PatientBirthDate": "DA", "PatientSex": "CS"}
STUDY_ATTRIBUTES = {"StudyInstanceUID": "UI", "StudyDate": "DA", "StudyTime": "TM", "StudyID": "SH",
                    "StudyDescription": "LO", "AccessionNumber": "SH", "ReferringPhysicianName": "PN"}
_ENUMS = {"PatientSex": ("M", "F", "O")}

#: root of the UIDs jointopt generates (pydicom's registered root for generated UIDs)
UID_PREFIX = "1.2.826.0.1.3680043.8.498."


@contextmanager
def strict_validation() -> Iterator[None]:
    """pydicom raises on invalid values while reading values in and writing them out (restored afterwards)."""
    old = (config.settings.reading_validation_mode, config.settings.writing_validation_mode)
    config.settings.reading_validation_mode = config.RAISE
    config.settings.writing_validation_mode = config.RAISE
    try:
        yield
    finally:
        config.settings.reading_validation_mode, config.settings.writing_validation_mode = old


def ds(x: float, sig: int = 7) -> str:
    """A DS string of at most 16 characters: ``x`` rounded to ``sig`` significant digits, then formatted
    (pydicom's ``format_number_as_ds``, which is ``str(x)`` whenever that fits)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"DS value must be finite, got {x!r}")
    if x != 0.0:
        x = round(x, sig - 1 - math.floor(math.log10(abs(x))))
    if x == 0.0:
        return "0"
    s = str(x)
    if len(s) > 16:
        s = format_number_as_ds(x)
        if len(s) > 16:  # pragma: no cover - guarded by the rounding above
            s = format_number_as_ds(float(f"{x:.{sig - 2}g}"))
    return s


def ds_list(values, sig: int = 7) -> list[str]:
    """:func:`ds` of every value of an array of any shape, flattened in C order."""
    return [ds(v, sig) for v in np.asarray(values, dtype=float).reshape(-1).tolist()]


def set_encoded_ds(item: Dataset, tag: int, values: list[str]) -> None:
    """Set the DS attribute ``tag`` of ``item`` to DS strings (e.g. from :func:`ds_list`) as its encoded value
    (backslash-separated, space-padded to even length, as pydicom writes them), in ``item``'s original encoding
    (set to explicit VR little endian, the files jointopt writes, where it has none): pydicom writes such an
    element as it is, where it would otherwise build and re-validate one DSfloat per number (~6 us each; a
    clinical structure set's contours hold ~600 000). A value too long for explicit VR's 16-bit length is set
    the usual way."""
    text = "\\".join(values)
    raw = (text + " " * (len(text) % 2)).encode("ascii")
    if len(raw) > 0xFFFE:
        item[tag] = DataElement(tag, "DS", values)
        return
    if None in item.original_encoding:
        item.set_original_encoding(False, True, item._character_set)
    implicit, little = item.original_encoding
    item[tag] = RawDataElement(Tag(tag), "DS", len(raw), raw, 0, implicit, little)


def valid_value(keyword: str, vr: str, value: str) -> bool:
    """Whether ``value`` is a valid ``vr`` value (pydicom's validators, plus the enumerated values of a few
    attributes, e.g. PatientSex M/F/O)."""
    if keyword in _ENUMS and value not in _ENUMS[keyword] and value != "":
        return False
    try:
        validate_value(vr, value, config.RAISE)
    except (ValueError, TypeError):
        return False
    if vr == "DA" and value:
        return len(value) == 8 and value.isdigit() and 1 <= int(value[4:6]) <= 12 and 1 <= int(value[6:8]) <= 31
    if vr == "TM" and value:
        return value.replace(".", "").isdigit() and len(value.split(".")[0]) in (2, 4, 6)
    return True


def sanitize(attributes: dict[str, str], allowed: dict[str, str], what: str) -> tuple[dict[str, str], list[str]]:
    """Keep the attributes whose values are valid DICOM; an invalid one (a birth date "UNKNOWN", say) is emptied
    with a note naming it, so that an export that copies them stays valid."""
    out: dict[str, str] = {}
    notes: list[str] = []
    for key, vr in allowed.items():
        if key not in attributes or attributes[key] is None:
            continue
        value = str(attributes[key]).strip()
        if valid_value(key, vr, value):
            out[key] = value
        else:
            out[key] = ""
            notes.append(f"{what} {key} {value!r} is not a valid DICOM {vr} value; exported empty")
    return out, notes


def uid(*parts: object) -> str:
    """A deterministic UID under jointopt's root from ``parts`` (same inputs, same UID; different, different)."""
    return str(generate_uid(prefix=UID_PREFIX, entropy_srcs=[str(p) for p in parts]))


def read_dataset(path, what: str = "DICOM file") -> pydicom.Dataset:
    """Read a DICOM file (with or without a preamble); ValueError with one line if it is not one."""
    try:
        return pydicom.dcmread(str(path), force=False)
    except (pydicom.errors.InvalidDicomError, OSError, EOFError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: not a readable {what} ({first})") from None
