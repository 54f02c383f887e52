"""Write synthetic DICOM RT Structure Sets from meshes, for tests (no patient data in the repository).

The meshes are sliced like a planning CT (:func:`jointopt.dicom.slicing.slice_mesh`: parallel planes, axial or
oblique, even or uneven spacing) and written as CLOSED_PLANAR contours, with the modules a clinical RTSTRUCT
has (patient, study, series, structure set, ROI contour, RT ROI observations, referenced frame of reference with
the image series). Options inject the faults clinical files have: an invalid patient attribute, an ROI without
contours, an open contour, a second frame of reference, the wrong modality."""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import numpy as np
import pydicom
import trimesh
from pydicom import config
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import ExplicitVRLittleEndian, PYDICOM_IMPLEMENTATION_UID

from ..dicom.common import ds, uid
from ..dicom.slicing import slice_mesh

RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"

DEFAULT_PATIENT = {"PatientName": "Phantom^Gyn", "PatientID": "JOINTOPT-TEST-1", "PatientBirthDate": "19700101",
                   "PatientSex": "F"}
DEFAULT_STUDY = {"StudyDate": "20240102", "StudyTime": "101500", "StudyID": "S1", "AccessionNumber": "A1",
                 "StudyDescription": "synthetic gyn phantom", "ReferringPhysicianName": "Doe^Jane"}


@contextmanager
def _unvalidated() -> Iterator[None]:
    """Let pydicom store invalid values (to write the faults of clinical files)."""
    old = (config.settings.reading_validation_mode, config.settings.writing_validation_mode)
    config.settings.reading_validation_mode = config.settings.writing_validation_mode = config.IGNORE
    try:
        yield
    finally:
        config.settings.reading_validation_mode, config.settings.writing_validation_mode = old


def _contour_item(points_mm: np.ndarray, geometric_type: str, image_uid: str | None) -> Dataset:
    c = Dataset()
    if image_uid is not None:
        ref = Dataset()
        ref.ReferencedSOPClassUID = CT_IMAGE_STORAGE
        ref.ReferencedSOPInstanceUID = image_uid
        c.ContourImageSequence = DicomSequence([ref])
    c.ContourGeometricType = geometric_type
    c.NumberOfContourPoints = len(points_mm)
    # 0.01 mm, as clinical systems store them (short DS strings keep the file small)
    c.ContourData = [ds(round(float(v), 2)) for v in np.asarray(points_mm, dtype=float).reshape(-1)]
    return c


def resample_contour(points_mm: np.ndarray, spacing_mm: float) -> np.ndarray:
    """Keep about one point every ``spacing_mm`` along a closed contour (the first point of each arc-length bin),
    as clinical systems store them; slicing a mesh leaves very uneven spacing (points where every edge is cut)."""
    p = np.asarray(points_mm, dtype=float)
    seg = np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
    keep = np.unique(np.floor(s / spacing_mm).astype(int), return_index=True)[1]
    return p[np.sort(keep)] if len(keep) >= 3 else p


def write_rtstruct(path: Path, meshes: Mapping[str, trimesh.Trimesh], *, normal=(0.0, 0.0, 1.0),
                   spacing_mm: float = 2.5, point_spacing_mm: float | None = 1.0, offsets_mm: Sequence[float] | None = None, origin_mm=(0.0, 0.0, 0.0),
                   line_rois: Mapping[str, np.ndarray] | None = None, line_type: str = "OPEN_NONPLANAR",
                   patient: Mapping[str, str] | None = None, study: Mapping[str, str] | None = None,
                   frame_of_reference_uid: str | None = None, series_uid: str | None = None,
                   interpreted_types: Mapping[str, str] | None = None, empty_rois: Sequence[str] = (),
                   open_contour_roi: str | None = None, second_frame_roi: str | None = None,
                   modality: str = "RTSTRUCT", sop_class_uid: str = RT_STRUCTURE_SET_STORAGE,
                   sop_instance_uid: str | None = None) -> Path:
    """Write an RTSTRUCT at ``path`` with one ROI per mesh (sliced on planes ``normal``, every ``spacing_mm``
    or at ``offsets_mm`` from ``origin_mm``; contour points about ``point_spacing_mm`` apart, None = every cut
    edge), one per line in ``line_rois`` (``(k, 3)`` points, one
    ``line_type`` contour; POINT writes one contour per point), and one without contours per name in
    ``empty_rois``. Faults: ``open_contour_roi`` gets one OPEN_PLANAR contour among its closed ones;
    ``second_frame_roi`` refers to another frame of reference; ``patient`` values are written unvalidated."""
    path = Path(path)
    line_rois = dict(line_rois or {})
    interpreted_types = dict(interpreted_types or {})
    patient = dict(DEFAULT_PATIENT if patient is None else patient)
    study = dict(DEFAULT_STUDY if study is None else study)
    key = (path.name, tuple(meshes), tuple(np.round(np.asarray(normal, dtype=float), 6)))
    frame = frame_of_reference_uid or uid("test-frame", *key)
    series = series_uid or uid("test-ct-series", *key)
    study_uid = study.pop("StudyInstanceUID", None) or uid("test-study", *key)
    sop_uid = sop_instance_uid or uid("test-rtstruct", *key)
    other_frame = uid("test-other-frame", *key)

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class_uid
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    d = Dataset()
    d.file_meta = meta
    d.SpecificCharacterSet = "ISO_IR 100"
    d.SOPClassUID = sop_class_uid
    d.SOPInstanceUID = sop_uid
    d.Modality = modality
    d.Manufacturer = "jointopt test writer"
    d.StudyInstanceUID = study_uid
    d.SeriesInstanceUID = uid("test-rtstruct-series", *key)
    d.SeriesNumber = 99
    d.InstanceNumber = 1
    d.OperatorsName = ""
    d.FrameOfReferenceUID = frame
    d.PositionReferenceIndicator = ""
    d.StructureSetLabel = "TEST"
    d.StructureSetDate = study.get("StudyDate", "20240102")
    d.StructureSetTime = study.get("StudyTime", "101500")
    with _unvalidated():
        for k, v in {**patient, **study}.items():
            setattr(d, k, v)

    # the CT series the contours were "drawn on": one image UID per plane offset
    image_uids: dict[float, str] = {}

    def image_uid(offset: float) -> str:
        k = round(float(offset), 3)
        return image_uids.setdefault(k, uid("test-ct-image", *key, k))

    roi_items, contour_items, obs_items = [], [], []
    names = list(meshes) + list(line_rois) + list(empty_rois)
    for number, name in enumerate(names, start=1):
        r = Dataset()
        r.ROINumber = number
        r.ReferencedFrameOfReferenceUID = other_frame if name == second_frame_roi else frame
        r.ROIName = name
        r.ROIGenerationAlgorithm = "MANUAL"
        roi_items.append(r)
        rc = Dataset()
        rc.ROIDisplayColor = [(37 * number) % 256, (91 * number) % 256, (151 * number) % 256]
        rc.ReferencedROINumber = number
        items: list[Dataset] = []
        if name in meshes:
            planes = slice_mesh(meshes[name], normal=normal, spacing_mm=spacing_mm, offsets_mm=offsets_mm,
                                origin_mm=origin_mm)
            for plane in planes:
                for poly in plane.polygons_mm:
                    if point_spacing_mm is not None:
                        poly = resample_contour(poly, point_spacing_mm)
                    items.append(_contour_item(poly, "CLOSED_PLANAR", image_uid(plane.offset_mm)))
            if name == open_contour_roi and items:
                items[len(items) // 2].ContourGeometricType = "OPEN_PLANAR"
            kind = interpreted_types.get(name, "ORGAN")
        elif name in line_rois:
            pts = np.asarray(line_rois[name], dtype=float).reshape(-1, 3)
            if line_type == "POINT":
                items.extend(_contour_item(p[None], "POINT", None) for p in pts)
            else:
                items.append(_contour_item(pts, line_type, None))
            kind = interpreted_types.get(name, "BRACHY_CHANNEL")
        else:
            kind = interpreted_types.get(name, "ORGAN")
        for k, it in enumerate(items, start=1):
            it.ContourNumber = k
        if items:
            rc.ContourSequence = DicomSequence(items)
        contour_items.append(rc)
        o = Dataset()
        o.ObservationNumber = number
        o.ReferencedROINumber = number
        o.RTROIInterpretedType = kind
        o.ROIInterpreter = ""
        obs_items.append(o)

    def referenced_frame(frame_uid: str, with_images: bool) -> Dataset:
        f = Dataset()
        f.FrameOfReferenceUID = frame_uid
        st = Dataset()
        st.ReferencedSOPClassUID = "1.2.840.10008.3.1.2.3.1"  # Detached Study Management (retired; customary)
        st.ReferencedSOPInstanceUID = study_uid
        se = Dataset()
        se.SeriesInstanceUID = series
        imgs = []
        for u in (image_uids.values() if with_images else ()):
            im = Dataset()
            im.ReferencedSOPClassUID = CT_IMAGE_STORAGE
            im.ReferencedSOPInstanceUID = u
            imgs.append(im)
        se.ContourImageSequence = DicomSequence(imgs)
        st.RTReferencedSeriesSequence = DicomSequence([se])
        f.RTReferencedStudySequence = DicomSequence([st])
        return f

    frames = [referenced_frame(frame, True)]
    if second_frame_roi is not None:
        frames.append(referenced_frame(other_frame, False))
    d.ReferencedFrameOfReferenceSequence = DicomSequence(frames)
    d.StructureSetROISequence = DicomSequence(roi_items)
    d.ROIContourSequence = DicomSequence(contour_items)
    d.RTROIObservationsSequence = DicomSequence(obs_items)
    d.ApprovalStatus = "UNAPPROVED"
    with _unvalidated():
        pydicom.dcmwrite(str(path), d, enforce_file_format=True)
    return path
