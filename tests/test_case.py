"""Case validation: every bad input is one line naming the field, exit code 2, no traceback, nothing written."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from jointopt.case import load_case
from jointopt.status import CaseError

from conftest import GYN1, _DELETE, box_mesh, write_case


def _tumor(offset=7.5):
    t = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    t.apply_translation([20 + offset, 0, 40])
    return t


def _case(tmp_path, **kw):
    kw.setdefault("implant", box_mesh([40, 40, 60], [0, 0, 30]))
    kw.setdefault("targets", {"tumor": (_tumor(), 7.0)})
    return write_case(tmp_path, **kw)


def test_gyn1_loads():
    case = load_case(GYN1)
    assert case.name == "gyn1" and len(case.targets) == 2 and len(case.oars) == 2
    assert case.channel.clearance_mm == pytest.approx(2.25) and case.channel.separation_mm == pytest.approx(3.5)
    assert not case.entry.center_mm.flags.writeable


#: a clinical channel (two dwell positions in the implant's box, 5 mm apart)
_CLIN = {"number": 1, "kind": "tandem", "dwell_positions_mm": [[0, 0, 30], [0, 0, 35]], "dwell_times_s": [1.0, 2.0]}

BAD = [
    ({"channel.colour": "red"}, "channel.colour: unknown key"),
    ({"bogus": 1}, "bogus: unknown key"),
    ({"channel.diameter_mm": -2.5}, "channel.diameter_mm"),
    ({"channel.diameter_mm": 0}, "channel.diameter_mm"),
    ({"entry.radius_mm": 0}, "entry.radius_mm"),
    ({"dwell.step_mm": -5}, "dwell.step_mm"),
    ({"dose": {"lp_starts": ["warm"]}}, "dose.lp_starts.0"),
    ({"dose": {"lp_starts": []}}, "dose.lp_starts"),
    ({"channel.min_bend_radius_mm": 1.0}, "channel.min_bend_radius_mm"),
    ({"entry.normal": [0, 0, -2]}, "entry.normal: expected a unit vector"),
    ({"entry.normal": [0, 0, 0]}, "entry.normal: expected a unit vector"),
    ({"entry.normal": [0, 0, 1]}, "entry.normal: expected the outward normal"),
    ({"entry.center_mm": [0, 0, 5]}, "entry.center_mm"),
    ({"entry.center_mm": [0, 0, float("nan")]}, "entry.center_mm"),
    ({"channel.wall_mm": float("inf")}, "channel.wall_mm"),
    ({"dwell.air_kerma_strength_U": float("nan")}, "dwell.air_kerma_strength_U"),
    ({"implant.mesh": "boxcase/missing.stl"}, "implant.mesh: mesh file not found"),
    ({"entry": _DELETE}, "entry: missing required key"),
    ({"dwell.source": "NoSuchSource"}, "dwell.source"),
    ({"channel.max_entry_angle_deg": 95}, "channel.max_entry_angle_deg"),
    # the robust block (docs/case-format.md, robust)
    ({"robust": {"shift_mm": -1}}, "robust.shift_mm"),
    ({"robust": {"rotate_deg": 45}}, "robust.rotate_deg"),
    ({"robust": {"mode": "worst"}}, "robust.mode"),
    ({"robust": {"confidence": 1.0}}, "robust.confidence"),
    ({"robust": {"scenarios": 0}}, "robust.scenarios"),
    ({"robust": {"scenarios": 2.5}}, "robust.scenarios"),
    ({"robust": {"seed": -1}}, "robust.seed"),
    ({"robust": {"shift": 2}}, "robust.shift: unknown key"),
    ({"robust": {"shift_mm": 0, "rotate_deg": 0}, "dose": {"optimizer": "dose_volume"}},
     "robust: shift_mm, rotate_deg and needle_tip_mm are all 0"),
    ({"robust": {}, "dose": {"optimizer": "lp"}}, "robust: needs dose.optimizer: dose_volume"),
    ({"robust": {}, "dose": {"optimizer": "dose_volume", "dose_volume_method": "milp"}},
     "robust: needs dose.optimizer: dose_volume with dose.dose_volume_method: lp_sequence"),
    ({"robust": {}, "dose": {"optimizer": "dose_volume"}, "selection": {"strategy": "milp"}},
     "robust: needs selection.strategy: column_generation"),
    # the clinic's plan (docs/case-format.md, clinical_plan)
    ({"interstitial": {"choose": "worst"}}, "interstitial.choose"),
    ({"interstitial": {"choose": {"smallest_within": -1}}}, "interstitial.choose"),
    ({"interstitial": {"choose": {"within": 1}}}, "interstitial.choose"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "channels": []}}, "clinical_plan.channels"),
    ({"clinical_plan": {"channels": [_CLIN]}}, "clinical_plan.air_kerma_strength_U: missing required key"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "channels": [{**_CLIN, "dwell_times_s": [1.0]}]}},
     "clinical_plan.channels.0: dwell_times_s: expected one per dwell position (2), got 1"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "channels": [{**_CLIN, "dwell_times_s": [1.0, -2.0]}]}},
     "clinical_plan.channels.0.dwell_times_s.1"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "channels": [_CLIN, _CLIN]}},
     "clinical_plan: channels: expected unique channel numbers, got 1 twice"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "treatment_datetime": "yesterday", "channels": [_CLIN]}},
     "clinical_plan.treatment_datetime: expected an ISO 8601 date"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "source": "Co60", "channels": [_CLIN]}},
     "clinical_plan.source: expected one of"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "channels": [{**_CLIN, "kind": "spoon"}]}},
     "clinical_plan.channels.0.kind"),
    ({"clinical_plan": {"air_kerma_strength_U": 40700.0, "channels": [{**_CLIN, "dwell_directions": [[0, 0, 0]] * 2}]}},
     "dwell_directions: expected unit vectors"),
]


@pytest.mark.parametrize("override,expected", BAD, ids=[b[1][:40] for b in BAD])
def test_bad_input_names_the_field(tmp_path, override, expected):
    path = _case(tmp_path, overrides=override)
    with pytest.raises(CaseError) as err:
        load_case(path)
    msg = str(err.value)
    assert expected in msg and "\n" not in msg


def test_open_mesh_rejected(tmp_path):
    m = box_mesh([40, 40, 60], [0, 0, 30])
    m.update_faces(np.arange(len(m.faces)) != 3)
    with pytest.raises(CaseError, match="implant.mesh: expected a closed"):
        load_case(_case(tmp_path, implant=m))


def test_inverted_mesh_rejected(tmp_path):
    m = box_mesh([40, 40, 60], [0, 0, 30])
    m.invert()
    with pytest.raises(CaseError, match="implant.mesh: expected outward-facing normals"):
        load_case(_case(tmp_path, implant=m))


def test_unreadable_mesh_rejected(tmp_path):
    path = _case(tmp_path)
    (tmp_path / "boxcase" / "implant.stl").write_bytes(b"solid junk\n this is not an stl\n")
    with pytest.raises(CaseError, match="implant.mesh"):
        load_case(path)


def test_target_overlapping_implant_rejected(tmp_path):
    with pytest.raises(CaseError, match="targets.0.mesh: expected tissue outside the implant"):
        load_case(_case(tmp_path, targets={"tumor": (_tumor(offset=2.0), 7.0)}))


def test_invalid_yaml_rejected(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(CaseError, match="not valid YAML"):
        load_case(p)


def test_cli_bad_input_exit_2_no_traceback_no_output(tmp_path):
    path = _case(tmp_path, overrides={"channel.diameter_mm": -1})
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "jointopt.cli", "solve", str(path), "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr + r.stdout
    assert "channel.diameter_mm" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()
