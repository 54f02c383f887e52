"""A clinical structure set (real contours from a planning system: dicompyler-core's anonymized breast example,
hundreds of contours per ROI, several per plane), rigidly rotated so its planes are oblique, goes through
`jointopt import-dicom` -> `jointopt solve --dicom` -> dciodvfy, drtdump and the independent TG-43
recomputation, as a user runs it (scripts/clinical_mould.py designs the surface mould from the BODY)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_clinical_structure_set_import_solve_export(clinical_rtstruct, tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "clinical_mould.py"), "--work", str(tmp_path / "w"),
                        "--rtstruct", str(clinical_rtstruct), "--rotate-deg", "25"],
                       capture_output=True, text=True, timeout=600)
    rec = json.loads(r.stdout.strip().splitlines()[-1]) if r.stdout.strip() else {}
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert rec["status"] == "ok" and rec["dicom_exported"] is True
    assert rec["structures"]["Lt Lung"]["contours"] >= 100
    for name, s in rec["structures"].items():
        if s["volume_error_percent"] is not None:
            assert abs(s["volume_error_percent"]) < 3.0, name
    assert rec["dciodvfy_errors"] == {"rtplan.dcm": 0, "rtstruct.dcm": 0, "rtdose.dcm": 0}
    assert rec["drtdump_exit"] == {"rtplan.dcm": 0, "rtstruct.dcm": 0, "rtdose.dcm": 0}
    assert rec["tg43_exit"] == 0 and rec["tg43_independent"].startswith("PASS")
    # the exported files belong to the patient's own frame of reference
    import pydicom

    src = pydicom.dcmread(tmp_path / "w" / "RS_rotated.dcm")
    frame = src.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID
    for name in ("rtplan.dcm", "rtstruct.dcm", "rtdose.dcm"):
        ds = pydicom.dcmread(tmp_path / "w" / "plan" / name)
        assert ds.FrameOfReferenceUID == frame and ds.PatientID == src.PatientID
