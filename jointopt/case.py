"""YAML case file + meshes -> frozen :class:`Case`. All input validation happens here, once.

Every problem is reported as a one-line :class:`~jointopt.status.CaseError` that names the field and what was
expected; the CLI turns it into exit code 2. Paths in the YAML are relative to the YAML file; lengths in mm.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import trimesh
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .constants import (DOSE_TIME_LIMIT_S, LP_SEQUENCE_ROUNDS, PENALTY_MAX_TARGET_FACTOR, PENALTY_W_MODULATION,
                        PENALTY_W_OAR_OVER, PENALTY_W_TARGET_OVER, PENALTY_W_TARGET_UNDER, SELECTION_MIP_REL_GAP,
                        SELECTION_TIME_LIMIT_S)
from .constants import (RRT_CHECK_SPACING_MM, RRT_ENTRY_CONNECT_ATTEMPTS, RRT_ENTRY_SAMPLE_PROBABILITY,
                        RRT_MAX_ITERATIONS, RRT_STEP_MM, RRT_TIME_LIMIT_S)
from .constants import (REFINE_BEND_WEIGHT_MM2, REFINE_CLEARANCE_WEIGHT, REFINE_CONSTR_VIOL_TOL,
                        REFINE_EXTRA_CLEARANCE_MM, REFINE_JOINT_MAX_PAIRS, REFINE_JOINT_SEED, REFINE_MAX_ITER,
                        REFINE_MAX_PIECE_LENGTH_MM, REFINE_MAX_ROUNDS, REFINE_MIN_PIECE_LENGTH_MM,
                        REFINE_PIECE_LENGTH_MM, REFINE_TIME_LIMIT_S, REFINE_TOL)
from .constants import MAX_OVERLAP_DEPTH_MM, MAX_OVERLAP_PERCENT, TOL
from .geometry import frozen
from .contours import MeshCleaning, Overlap, _cleaning_note, _contours, _intersection_volume, _load_mesh
from .records import EntryZone, MeshData, Structure
from .status import CaseError

#: structure and case names become file and folder names (out/<case>/, coverage_<target>.png): a letter or
#: digit, then letters, digits, "_", "-" or "." (the import's own renaming), at most 64 characters
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
Name = Annotated[str, Field(pattern=NAME_PATTERN)]
PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Block(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class ImplantSpec(_Block):
    mesh: str
    voids: list[str] = []


class EntrySpec(_Block):
    center_mm: Vec3
    normal: Vec3
    radius_mm: PosFloat


class TargetSpec(_Block):
    name: Name
    mesh: str
    prescription_gy: PosFloat


class OarSpec(_Block):
    name: Name
    mesh: str
    d2cc_limit_gy: PosFloat


class ChannelSpec(_Block):
    diameter_mm: PosFloat = 2.5  # w
    min_bend_radius_mm: PosFloat = 10.0  # r_min
    max_entry_angle_deg: Annotated[float, Field(ge=0, lt=90)] = 30.0  # alpha
    wall_mm: PosFloat = 1.0

    @property
    def clearance_mm(self) -> float:
        """Least distance from a channel axis to the implant surface or a void."""
        return self.diameter_mm / 2 + self.wall_mm

    @property
    def separation_mm(self) -> float:
        """Least distance between two channel axes."""
        return self.diameter_mm + self.wall_mm


class DwellSpec(_Block):
    step_mm: PosFloat = 5.0
    source: str = "GammaMedPlus-HDR"
    air_kerma_strength_U: PosFloat = 40700.0
    # when the source had that strength (ISO 8601, e.g. "2026-12-01T09:00:00"): the RT Plan's source strength
    # reference date/time; the dose is computed with air_kerma_strength_U as given (no decay)
    air_kerma_reference_datetime: str | None = None

    @field_validator("air_kerma_reference_datetime")
    @classmethod
    def _when(cls, v: str | None) -> str | None:
        return _iso_datetime(v)


class PlannerSpec(_Block):
    """Tunables of the seed's Channel Layout Algorithm (defaults documented in docs/case-format.md)."""

    seed: Annotated[int, Field(ge=0)] = 0
    # arc-RRT (seed Section IV)
    step_mm: PosFloat = RRT_STEP_MM  # Delta: longest arc added per extension
    max_iterations: Annotated[int, Field(gt=0)] = RRT_MAX_ITERATIONS  # per channel (and per orientation tried)
    time_limit_s: PosFloat = RRT_TIME_LIMIT_S  # per channel: a safety net; the iteration limit is the budget
    entry_sample_probability: Annotated[float, Field(ge=0, le=1)] = RRT_ENTRY_SAMPLE_PROBABILITY  # bias 1
    entry_connect_attempts: Annotated[int, Field(ge=1)] = RRT_ENTRY_CONNECT_ATTEMPTS  # bias 2: tries into E
    check_spacing_mm: PosFloat = RRT_CHECK_SPACING_MM  # clearance checked along arcs at this spacing
    try_reversed: bool = True  # if a segment cannot be reached, try it travelled the other way
    reserve_segments: bool = True  # channels also keep clear of segments not yet planned (addition to the seed)
    # clearance field
    sdf_spacing_mm: PosFloat = 0.75  # signed-distance grid spacing; its measured error is added to margins
    extra_margin_mm: NonNegFloat = 0.05  # added to the planner's clearance margin on top of the grid error
    # candidate dwell segments (seed generate_dwell_segments)
    mark_range_mm: PosFloat = 30.0  # a surface triangle is marked when its normal ray meets a tumor within this
    segment_inset_mm: NonNegFloat = 1.0  # segments lie this much deeper than the least clearance (room to bend)
    cover_tolerance_mm: PosFloat | None = None  # a voxel is covered within this of a segment; default w
    min_dwells_per_segment: Annotated[int, Field(ge=1)] = 2
    max_segment_length_mm: PosFloat = 40.0
    max_segments: Annotated[int, Field(gt=0)] = 40


class RingSpec(_Block):
    """The standard ring applicator (current practice; seed Section V). Defaults after a common commercial
    ring CT/MR set (ring outer diameters 26 / 30 / 34 mm, intrauterine tandem lengths 20-60 mm); the source path
    runs ``source_path_inset_mm`` inside the ring's outer edge. Simplification: the ring plane is perpendicular
    to the tandem, and the tandem runs along the cavity axis (the entry normal) through the ring's centre."""

    ring_diameter_mm: PosFloat = 30.0
    source_path_inset_mm: PosFloat = 3.5
    ring_tube_diameter_mm: PosFloat = 6.0
    tandem_length_mm: PosFloat = 40.0  # beyond the ring plane, into the uterine canal
    parallel_catheters: Annotated[int, Field(ge=0)] = 0  # the optional vaginal catheters (usually 6)
    cervix_mm: Vec3 | None = None  # ring centre on the cervix; default: where the cavity axis leaves the implant


class LinearSpec(_Block):
    """Straight channels (skew lines) from E (seed Section V): a greedy maximum-coverage choice."""

    reach_tolerance_mm: PosFloat = 1.0  # a candidate dwell position is reached within this of a channel axis
    entry_grid_mm: PosFloat = 1.5  # entry points tried on this grid over E


class DoseSpec(_Block):
    """Dose evaluation and dwell-time optimization (defaults documented in docs/case-format.md)."""

    target_grid_mm: PosFloat = 1.0  # dose points inside each target on this grid
    oar_grid_mm: PosFloat = 2.0  # ... and inside each OAR
    body_grid_mm: PosFloat = 2.0  # tissue sample for COIN (outside the implant and the targets)
    body_margin_mm: PosFloat = 15.0  # the tissue sample covers the targets' and implant's box plus this
    optimizer: str = "lp"  # "lp" (IPSA penalty LP, Alterovitz 2006) or "dose_volume" (IPIP MILP, hard D2cc)
    solver: str = "HIGHS"  # HIGHS (LP and MILP) or CLARABEL (LP only)
    w_target_under: NonNegFloat = PENALTY_W_TARGET_UNDER
    w_target_over: NonNegFloat = PENALTY_W_TARGET_OVER
    w_oar_over: NonNegFloat = PENALTY_W_OAR_OVER
    w_modulation: NonNegFloat = PENALTY_W_MODULATION  # dwell-time modulation restriction between neighbours in a channel
    max_target_factor: Annotated[float, Field(ge=1)] = PENALTY_MAX_TARGET_FACTOR  # target dose above this x prescription is penalized
    max_dwell_time_s: PosFloat = 60.0  # upper bound per dwell (T_max of the dose-volume model)
    max_optimization_points: Annotated[int, Field(gt=0)] = 3000  # per structure, in the dose-volume MILP
    v150_max_percent: Annotated[float, Field(gt=0, le=100)] | None = None  # dose-volume: hot-spot cap per target
    dose_volume_method: str = "lp_sequence"  # "lp_sequence" (all dose points, jointopt.dose.optimize.lp_sequence) or "milp"
    lp_rounds: Annotated[int, Field(gt=0)] = LP_SEQUENCE_ROUNDS  # rounds of the LP sequence
    lp_polish: NonNegFloat = 0.5  # final LP counts target dose up to (1 + this) x prescription (lifts D90); 0 = off
    # the LP sequence's starts, the best plan kept: "zero" (t = 0) and / or "uniform" (the points hottest under
    # equal dwell times released first); a plan with needles also starts from the plan without its last needle
    lp_starts: Annotated[list[Literal["zero", "uniform"]], Field(min_length=1)] = ["zero"]
    time_limit_s: PosFloat = DOSE_TIME_LIMIT_S
    export_grid_mm: PosFloat = 2.0  # RT Dose grid spacing (jointopt export-dicom / solve --dicom)

    @field_validator("optimizer")
    @classmethod
    def _opt(cls, v: str) -> str:
        if v not in ("lp", "dose_volume"):
            raise ValueError("expected 'lp' or 'dose_volume'")
        return v

    @field_validator("solver")
    @classmethod
    def _solver(cls, v: str) -> str:
        if v not in ("HIGHS", "CLARABEL"):
            raise ValueError("expected 'HIGHS' or 'CLARABEL'")
        return v

    @field_validator("dose_volume_method")
    @classmethod
    def _dvm(cls, v: str) -> str:
        if v not in ("lp_sequence", "milp"):
            raise ValueError("expected 'lp_sequence' or 'milp'")
        return v


class SelectionSpec(_Block):
    """Joint dose-and-channel optimization (``--method optimized``)."""

    strategy: str = "column_generation"  # or "milp" (one IPIP selection MILP over the superset, no-good cuts)
    max_candidates: Annotated[int, Field(gt=0)] = 200  # superset of dwell segments
    layers: Annotated[int, Field(ge=1, le=6)] = 3  # superset layers under the marked triangles (1 = the seed's)
    max_channels: Annotated[int, Field(gt=0)] = 16  # channel budget
    max_points: Annotated[int, Field(gt=0)] = 1000  # dose points per structure while selecting (subsampled)
    price_top: Annotated[int, Field(gt=0)] = 4  # column generation: best-priced candidates evaluated per round
    min_gain_percent: NonNegFloat = 0.1  # ... a channel is added only if it lifts the objective (the mean of the targets' V100) by this much
    time_limit_s: PosFloat = SELECTION_TIME_LIMIT_S  # per MILP solve
    mip_gap: Annotated[float, Field(ge=0, lt=1)] = SELECTION_MIP_REL_GAP
    max_iterations: Annotated[int, Field(gt=0)] = 4  # joint loop: MILP -> channels -> no-good cuts
    precheck_iterations: Annotated[int, Field(gt=0)] = 400  # quick obstacle-free RRT: reachable at all?
    refine: bool = True  # CasADi refinement of all channels (joint, sequential fallback)
    # the final needle program (jointopt.select.needle_milp): column generation's needles chosen again by one MILP
    # over a priced pool; off by default (measured on the cervix phantoms: it chose column generation's set or a
    # set the LP sequence scored lower, at 10-40 s per IC/IS plan)
    needle_program: bool = False

    @field_validator("strategy")
    @classmethod
    def _strategy(cls, v: str) -> str:
        if v not in ("column_generation", "milp"):
            raise ValueError("expected 'column_generation' or 'milp'")
        return v


class ContoursSpec(_Block):
    """How much a structure may overlap the implant (a wall-sharing contour): thinner and smaller overlaps are
    clipped to the implant's outside, others are refused."""

    max_overlap_depth_mm: NonNegFloat = MAX_OVERLAP_DEPTH_MM
    max_overlap_percent: Annotated[float, Field(ge=0, le=100)] = MAX_OVERLAP_PERCENT  # of the structure's volume


class RefineSpec(_Block):
    """CasADi/IPOPT refinement of the channels (``--method optimized`` with ``selection.refine``); the options a
    user may set (the rest of ``jointopt.channels.refine.RefineOptions`` is internal). Defaults in constants.py."""

    time_limit_s: PosFloat = REFINE_TIME_LIMIT_S  # IPOPT wall time per program (one channel, or the joint program)
    max_iter: Annotated[int, Field(gt=0)] = REFINE_MAX_ITER  # IPOPT iterations per solve (per trust-region round)
    max_rounds: Annotated[int, Field(gt=0)] = REFINE_MAX_ROUNDS  # trust-region rounds per program
    piece_length_mm: PosFloat = REFINE_PIECE_LENGTH_MM  # arc pieces of the initial guess
    min_piece_length_mm: PosFloat = REFINE_MIN_PIECE_LENGTH_MM  # piece-length bounds while optimising
    # (validated even when left out: the order check below runs on it)
    max_piece_length_mm: Annotated[float, Field(gt=0, validate_default=True)] = REFINE_MAX_PIECE_LENGTH_MM
    tol: PosFloat = REFINE_TOL  # IPOPT tol
    constr_viol_tol: PosFloat = REFINE_CONSTR_VIOL_TOL  # IPOPT constr_viol_tol
    extra_clearance_mm: NonNegFloat = REFINE_EXTRA_CLEARANCE_MM  # on top of the rule's clearance and the margin
    bend_weight_mm2: NonNegFloat = REFINE_BEND_WEIGHT_MM2  # objective: weight of the bending energy
    clearance_weight: NonNegFloat = REFINE_CLEARANCE_WEIGHT  # objective: reward for clearance above the minimum
    joint_max_pairs: Annotated[int, Field(ge=0)] = REFINE_JOINT_MAX_PAIRS  # joint program skipped above this
    joint_seed: str = REFINE_JOINT_SEED  # the joint program starts from "sequential" (its fallback) or "rrt"

    @field_validator("max_piece_length_mm")
    @classmethod
    def _piece_order(cls, v: float, info) -> float:
        lo, mid = info.data.get("min_piece_length_mm"), info.data.get("piece_length_mm")
        if lo is not None and mid is not None and not lo <= mid <= v:
            raise ValueError(f"expected min_piece_length_mm ({lo:g}) <= piece_length_mm ({mid:g}) <= "
                             "max_piece_length_mm")
        return v

    @field_validator("joint_seed")
    @classmethod
    def _joint_seed(cls, v: str) -> str:
        if v not in ("sequential", "rrt"):
            raise ValueError("expected 'sequential' or 'rrt'")
        return v


class BaselinesSpec(_Block):
    ring: RingSpec = RingSpec()
    linear: LinearSpec = LinearSpec()


class TandemSpec(_Block):
    """An intrauterine tandem: a straight tube that leaves the implant through the cervical os into the uterine
    canal (a guide: docs/case-format.md). Its lumen has the channel diameter."""

    length_mm: PosFloat = 40.0  # beyond the os
    os_mm: Vec3 | None = None  # on the implant surface; default: where the cavity axis leaves the distal end
    direction: Vec3 | None = None  # unit vector into the uterus; default: the cavity axis (inward entry normal)
    diameter_mm: PosFloat | None = None  # the tube's; at most channel.diameter_mm (the guide is printed at that)
    # the planner may tilt the tandem about the os by up to this (deg), in 5 deg steps, 8 azimuths per step, the
    # pose the tandem alone covers best taken (jointopt.channels.tandem_poses); 0 = the given direction
    max_tilt_deg: Annotated[float, Field(ge=0, le=45)] = 0.0


class SmallestWithin(_Block):
    """``interstitial.choose: {smallest_within: X}``."""

    smallest_within: Annotated[float, Field(ge=0, le=100)]


class InterstitialSpec(_Block):
    """Interstitial needles: a curvature-constrained guide inside the implant, then straight in tissue
    (docs/case-format.md). Their lumens have the channel diameter."""

    max_needles: Annotated[int, Field(ge=0)] = 6  # the budget, separate from selection.max_channels
    max_depth_mm: PosFloat = 40.0  # needle length beyond the implant surface
    oar_margin_mm: NonNegFloat = 5.0  # least distance from a needle's axis (in tissue) to any OAR surface
    separation_mm: PosFloat = 5.0  # least distance between two needles (and a needle and the tandem) in tissue
    max_exit_angle_deg: Annotated[float, Field(ge=0, lt=90)] = 45.0  # to the outward surface normal at the exit
    diameter_mm: PosFloat | None = None  # the needle's (a 6F plastic needle is 2 mm); at most channel.diameter_mm
    # which plan of the needle-count trade-off is written: the best row (the highest V100 summed over the targets),
    # or the fewest needles whose every target's V100 is within this many percentage points of the best row's
    choose: Literal["best"] | SmallestWithin = "best"


class DicomSpec(_Block):
    """Where a case came from when ``jointopt import-dicom`` wrote it: what the export needs so that its RT Plan,
    RT Structure Set and RT Dose belong to the patient's own study and overlay the CT (docs/case-format.md)."""

    source: str = ""  # the structure set file imported (informative)
    patient: dict[str, str] = {}  # DICOM keyword -> value: PatientName, PatientID, IssuerOfPatientID, PatientBirthDate, PatientSex
    study: dict[str, str] = {}  # StudyInstanceUID, StudyDate, StudyTime, StudyID, StudyDescription, AccessionNumber, ReferringPhysicianName
    frame_of_reference_uid: str
    structure_set_sop_instance_uid: str
    referenced_series_uid: str | None = None  # the image series the contours were drawn on
    roi_numbers: dict[str, int] = {}  # case structure name (targets, oars, "implant") -> ROI number in the source
    roi_names: dict[str, str] = {}  # case structure name -> ROI name in the source

    @field_validator("patient", "study")
    @classmethod
    def _keywords(cls, v: dict[str, str], info) -> dict[str, str]:
        from .dicom.common import PATIENT_ATTRIBUTES, STUDY_ATTRIBUTES, valid_value

        allowed = PATIENT_ATTRIBUTES if info.field_name == "patient" else STUDY_ATTRIBUTES
        for k, val in v.items():
            if k not in allowed:
                raise ValueError(f"unknown attribute {k!r}; expected one of {', '.join(allowed)}")
            if not valid_value(k, allowed[k], val):
                raise ValueError(f"{k}: {val!r} is not a valid DICOM {allowed[k]} value")
        return v

    @field_validator("frame_of_reference_uid", "structure_set_sop_instance_uid", "referenced_series_uid")
    @classmethod
    def _uid(cls, v: str | None) -> str | None:
        from .dicom.common import valid_value

        if v is not None and (not v or not valid_value("", "UI", v)):
            raise ValueError(f"expected a DICOM UID (digits and dots, at most 64 characters), got {v!r}")
        return v


class ExternalBeamSpec(_Block):
    total_gy: PosFloat
    fractions: Annotated[int, Field(ge=1)]


class ProtocolSpec(_Block):
    """Plan in the clinic's language (docs/case-format.md, "protocol"): aims and limits in total EQD2 over the
    external beam and every brachytherapy fraction; the optimizer plans one fraction (jointopt/protocol)."""

    preset: Literal["embrace2", "none"] = "none"
    fractions: Annotated[int, Field(ge=1, le=20)]
    external_beam: ExternalBeamSpec | None = None  # default: the preset's (EMBRACE II: 45 Gy in 25 fractions)
    alpha_beta_gy: dict[str, PosFloat] = {}  # targets, oars, or a structure's own
    delivered: list[dict[Literal["D98", "D90", "D50", "D2cc", "D1cc", "D0.1cc", "dose"], dict[str, NonNegFloat]]] = []
    roles: dict[str, str] = {}  # protocol name (HR-CTV, Bladder, ...) -> the case's structure name
    aims: dict[str, dict[str, PosFloat]] = {}  # structure or role -> {"D90_gte": Gy, "D2cc_lte": Gy, ...}
    limits: dict[str, dict[str, PosFloat]] = {}
    points: dict[Literal["point A left", "point A right", "recto-vaginal point"], Vec3] = {}  # given points (mm)


class RobustSpec(_Block):
    """Plans that hold when the implant moves (docs/case-format.md, "robust"): the D2cc limits hold in sampled
    rigid displacements of the implant (and needle-tip errors) as well as in the planned geometry."""

    shift_mm: Annotated[float, Field(ge=0, le=20)] = 2.0  # rigid shift, uniform in the ball of this radius
    rotate_deg: Annotated[float, Field(ge=0, le=30)] = 3.0  # about the implant's volume centroid, uniform angle
    needle_tip_mm: Annotated[float, Field(ge=0, le=20)] = 0.0  # each needle's tip displaced (its exit fixed)
    scenarios: Annotated[int, Field(ge=1, le=200)] = 24  # sampled scenarios (plus the nominal one)
    mode: Literal["all", "cvar"] = "all"  # every scenario within every limit, or the CVaR of the worst tail
    confidence: Annotated[float, Field(gt=0, lt=1)] = 0.9  # cvar: the tail is the worst (1 - confidence)
    seed: Annotated[int, Field(ge=0)] = 0
    pool: Annotated[int, Field(ge=0, le=2000)] = 200  # all: further displacements the dwell times are checked on
    pool_within: Annotated[float, Field(gt=0, le=1)] = 0.98  # ... and the share of them that must keep every limit
    evaluation_samples: Annotated[int, Field(ge=0, le=5000)] = 200  # independent displacements in the report


def _iso_datetime(v: str | None) -> str | None:
    if v is not None:
        from datetime import datetime

        try:
            datetime.fromisoformat(v)
        except ValueError:
            raise ValueError("expected an ISO 8601 date and time such as 2026-12-01T09:00:00") from None
    return v


class ClinicalChannelSpec(_Block):
    """One channel of the clinic's plan: its dwell positions (patient coordinates) and the times delivered."""

    number: Annotated[int, Field(ge=0)]  # ChannelNumber of the RT Plan
    name: str = ""  # SourceApplicatorName / ID, as the clinic named it
    kind: Literal["tandem", "ovoid", "ring", "needle", "catheter", "other"] = "other"
    dwell_positions_mm: list[Vec3] = Field(min_length=1)
    dwell_times_s: list[NonNegFloat]  # one per dwell position (0: an activated position given no time)
    path_mm: list[Vec3] | None = None  # the applicator's source path, connector first, tip last (optional)
    dwell_directions: list[Vec3] | None = None  # the source's axis at each dwell, towards the tip (optional)

    @model_validator(mode="after")
    def _same_length(self):
        for key in ("dwell_times_s", "dwell_directions"):
            v = getattr(self, key)
            if v is not None and len(v) != len(self.dwell_positions_mm):
                raise ValueError(f"{key}: expected one per dwell position ({len(self.dwell_positions_mm)}), "
                                 f"got {len(v)}")
        if self.dwell_directions is not None and any(not 0.5 < np.linalg.norm(d) < 2 for d in self.dwell_directions):
            raise ValueError("dwell_directions: expected unit vectors")
        if self.path_mm is not None and len(self.path_mm) < 2:
            raise ValueError("path_mm: expected at least 2 points")
        return self


class ClinicalPlanSpec(_Block):
    """The clinic's own plan of this patient (``jointopt import-dicom --plan RP.dcm`` writes it from the RT Plan):
    the baseline of the methods ``clinical`` (as delivered) and ``clinical_reoptimized`` (its dwell positions,
    jointopt's dose optimizer). docs/case-format.md."""

    source: str | None = None  # its source model in jointopt's registry (None: the case's dwell.source)
    source_description: str = ""  # as the RT Plan names it (SourceModelID, manufacturer)
    air_kerma_strength_U: PosFloat  # ReferenceAirKermaRate (uGy h^-1 at 1 m = U)
    reference_datetime: str | None = None  # SourceStrengthReferenceDate/Time
    treatment_datetime: str | None = None  # the date/time its dwell times are for (RTPlanDate/Time)
    rtplan: dict[str, str] = {}  # informative: file, SOPInstanceUID, RTPlanLabel
    channels: list[ClinicalChannelSpec] = Field(min_length=1)

    @field_validator("reference_datetime", "treatment_datetime")
    @classmethod
    def _when(cls, v: str | None) -> str | None:
        return _iso_datetime(v)

    @model_validator(mode="after")
    def _unique(self):
        nums = [c.number for c in self.channels]
        dup = sorted({n for n in nums if nums.count(n) > 1})
        if dup:
            raise ValueError(f"channels: expected unique channel numbers, got {dup[0]} twice")
        return self


class CaseSpec(_Block):
    name: Name
    description: str = ""
    implant: ImplantSpec
    entry: EntrySpec
    targets: list[TargetSpec] = Field(min_length=1)
    oars: list[OarSpec] = []
    channel: ChannelSpec = ChannelSpec()
    dwell: DwellSpec = DwellSpec()
    planner: PlannerSpec = PlannerSpec()
    baselines: BaselinesSpec = BaselinesSpec()
    dose: DoseSpec = DoseSpec()
    selection: SelectionSpec = SelectionSpec()
    contours: ContoursSpec = ContoursSpec()
    refine: RefineSpec = RefineSpec()
    tandem: TandemSpec | None = None
    interstitial: InterstitialSpec | None = None
    dicom: DicomSpec | None = None
    protocol: ProtocolSpec | None = None
    robust: RobustSpec | None = None
    clinical_plan: ClinicalPlanSpec | None = None



@dataclass(frozen=True, slots=True)
class Case:
    """A validated case. ``spec`` keeps the normalised options; meshes are loaded and checked."""

    name: str
    description: str
    path: Path
    spec: CaseSpec
    implant: MeshData
    voids: tuple[MeshData, ...]
    entry: EntryZone
    targets: tuple[Structure, ...]
    oars: tuple[Structure, ...]
    notes: tuple[str, ...] = ()  # one human sentence each: what loading changed or accepted (clips, cleaning)
    overlaps: tuple[Overlap, ...] = ()
    cleaning: tuple[MeshCleaning, ...] = ()
    #: SHA-256 of the case file's bytes and its mesh files' (implant, voids, targets, OARs, in that order): what
    #: plan.json records, and what ``jointopt verify`` compares
    content_sha256: str = ""
    #: the resolved ``protocol`` block (jointopt.protocol.resolve.Protocol): aims and limits in EQD2 and the
    #: per-fraction values it set in ``targets`` / ``oars``; None without one
    protocol: object = None

    @property
    def channel(self) -> ChannelSpec:
        return self.spec.channel

    @property
    def dwell(self) -> DwellSpec:
        return self.spec.dwell

    @property
    def planner(self) -> PlannerSpec:
        return self.spec.planner

    def without_guides(self) -> "Case":
        """The same case without its tandem and needles (the implant's own channels only)."""
        from dataclasses import replace

        return replace(self, spec=self.spec.model_copy(update={"tandem": None, "interstitial": None}))

    def without_robust(self) -> "Case":
        """The same case planned nominally (no ``robust`` block): what robustness is measured against."""
        from dataclasses import replace

        return replace(self, spec=self.spec.model_copy(update={"robust": None}))

    def with_seed(self, seed: int) -> "Case":
        from dataclasses import replace

        spec = self.spec.model_copy(update={"planner": self.spec.planner.model_copy(update={"seed": seed})})
        return replace(self, spec=spec)


def load_case(path: str | Path) -> Case:
    """Read, validate and load a case file. Raises :class:`CaseError` (one line) on any bad input."""
    path = Path(path)
    label = path.name
    raw = read_yaml_mapping(path, "case")
    try:
        spec = CaseSpec.model_validate(raw)
    except ValidationError as exc:
        raise CaseError(f"{label}: {first_error(exc)}") from None
    from .limits import check_ranges

    check_ranges(spec, label)
    _check_robust(spec, label)
    return _build(spec, path)


def _check_robust(spec: CaseSpec, label: str) -> None:
    """The robust model is the LP sequence's (scenario D2cc rows): the other dwell-time optimizers have none."""
    if spec.robust is None:
        return
    d = spec.dose
    if d.optimizer != "dose_volume" or d.dose_volume_method != "lp_sequence":
        raise CaseError(f"{label}: robust: needs dose.optimizer: dose_volume with dose.dose_volume_method: "
                        f"lp_sequence (got optimizer {d.optimizer!r}, method {d.dose_volume_method!r})")
    if spec.selection.strategy != "column_generation":
        raise CaseError(f"{label}: robust: needs selection.strategy: column_generation (the robust model prices the "
                        f"candidates; got {spec.selection.strategy!r})")
    if spec.robust.shift_mm == 0 and spec.robust.rotate_deg == 0 and spec.robust.needle_tip_mm == 0:
        raise CaseError(f"{label}: robust: shift_mm, rotate_deg and needle_tip_mm are all 0 (expected at least "
                        "one displacement > 0, or no robust block)")


def read_yaml_mapping(path: Path, what: str) -> dict:
    """The top-level mapping of the YAML file ``path`` (a ``what`` file: "case", "study"); CaseError (one line)
    for a directory, a missing file, invalid YAML or anything but a mapping."""
    label = path.name
    if path.is_dir():
        raise CaseError(f"{path}: is a directory; expected a {what} YAML file")
    if not path.is_file():
        raise CaseError(f"{path}: {what} file not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CaseError(f"{label}: not valid YAML ({first})") from None
    if not isinstance(raw, dict):
        raise CaseError(f"{label}: expected a mapping of keys at the top level")
    return raw


def first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{loc}: unknown key"
    if kind == "missing":
        return f"{loc}: missing required key"
    if kind == "string_pattern_mismatch" and str(err["loc"][-1]) == "name":
        return (f"{loc}: expected a file-safe name (a letter or digit, then letters, digits, _ - or ., at most 64 "
                f"characters), got {err.get('input')!r}")
    if kind in ("finite_number",):
        return f"{loc}: expected a finite number, got {err.get('input')!r}"
    msg = err["msg"]
    msg = msg.replace("Input should be", "expected").replace("Value error, ", "")
    got = err.get("input")
    got_s = "" if isinstance(got, dict) else f", got {got!r}"
    return f"{loc}: {msg}{got_s}"


def _build(spec: CaseSpec, path: Path) -> Case:
    base = path.parent
    label = path.name
    ch = spec.channel
    if ch.min_bend_radius_mm < ch.diameter_mm / 2:
        raise CaseError(f"{label}: channel.min_bend_radius_mm: expected at least the channel radius "
                        f"diameter_mm/2 = {ch.diameter_mm / 2:g}, got {ch.min_bend_radius_mm:g}")
    names = [t.name for t in spec.targets] + [o.name for o in spec.oars]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise CaseError(f"{label}: targets/oars: expected unique names, got duplicate {sorted(dup)[0]!r}")
    from .dose import available_sources  # the dose package owns the source names

    if spec.dwell.source not in available_sources():
        raise CaseError(f"{label}: dwell.source: expected one of {', '.join(available_sources())}, "
                        f"got {spec.dwell.source!r}")

    cp = spec.clinical_plan
    if cp is not None and cp.source is not None and cp.source not in available_sources():
        raise CaseError(f"{label}: clinical_plan.source: expected one of {', '.join(available_sources())}, "
                        f"got {cp.source!r}")

    cleaning: list[MeshCleaning] = []

    def load(rel: str, field: str) -> MeshData:
        mesh, report = _load_mesh(base, rel, field, label)
        cleaning.append(report)
        return mesh

    implant = load(spec.implant.mesh, "implant.mesh")
    from .limits import check_extent

    check_extent(float(np.ptp(np.asarray(implant.vertices_mm), axis=0).max()), label)
    voids = tuple(load(v, f"implant.voids.{i}") for i, v in enumerate(spec.implant.voids))
    targets = tuple(Structure(t.name, load(t.mesh, f"targets.{i}.mesh"), prescription_gy=t.prescription_gy)
                    for i, t in enumerate(spec.targets))
    oars = tuple(Structure(o.name, load(o.mesh, f"oars.{i}.mesh"), d2cc_limit_gy=o.d2cc_limit_gy)
                 for i, o in enumerate(spec.oars))

    normal = np.asarray(spec.entry.normal, dtype=float)
    nn = float(np.linalg.norm(normal))
    if not abs(nn - 1.0) <= TOL.unit_normal:
        raise CaseError(f"{label}: entry.normal: expected a unit vector, got length {nn:.6g}")
    normal = normal / nn
    center = np.asarray(spec.entry.center_mm, dtype=float)
    tm = implant.to_trimesh()
    bodies = int(tm.body_count)
    if bodies != 1:
        raise CaseError(f"{label}: implant.mesh: expected one closed body, {spec.implant.mesh} has {bodies} (an "
                        f"implant prints as one piece; give a cavity inside it as implant.voids)")
    _, dist, _ = trimesh.proximity.closest_point(tm, center[None])
    if dist[0] > TOL.entry_center_surface_mm:
        raise CaseError(f"{label}: entry.center_mm: expected a point on the implant surface (within "
                        f"{TOL.entry_center_surface_mm} mm), got one {dist[0]:.3g} mm away")
    probe = np.array([center - 1.0 * normal, center + 1.0 * normal])
    inside = tm.contains(probe)
    if not (inside[0] and not inside[1]):
        raise CaseError(f"{label}: entry.normal: expected the outward normal of the implant base at entry.center_mm")
    for i, v in enumerate(voids):
        if _intersection_volume(tm, v.to_trimesh(), f"implant.voids.{i}", label) < v.volume_mm3 * 0.999:
            raise CaseError(f"{label}: implant.voids.{i}: expected a closed mesh inside the implant")
    targets, oars, overlaps = _contours(targets, oars, tm, spec.contours, label)
    notes = tuple(n for n in (_cleaning_note(c) for c in cleaning) if n) + tuple(o_.note for o_ in overlaps)
    entry = EntryZone(frozen(center), frozen(normal), float(spec.entry.radius_mm))
    if spec.tandem is not None:
        _check_tandem(spec.tandem, tm, entry, label)
    for block in ("tandem", "interstitial"):
        g = getattr(spec, block)
        if g is not None and g.diameter_mm is not None and g.diameter_mm > ch.diameter_mm:
            raise CaseError(f"{label}: {block}.diameter_mm: expected at most channel.diameter_mm = {ch.diameter_mm:g} "
                            f"(guides are printed and checked at the channel diameter), got {g.diameter_mm:g}")
    protocol = None
    if spec.protocol is not None:
        from .protocol.resolve import resolve

        protocol, targets, oars = resolve(spec.protocol, targets, oars, label, tandem=spec.tandem is not None)
        notes = notes + protocol.notes
    return Case(spec.name, spec.description, path.resolve(), spec, implant, voids, entry, targets, oars,
                notes, tuple(o_.record for o_ in overlaps), tuple(cleaning), _content_sha256(path, spec), protocol)


def _content_sha256(path: Path, spec: CaseSpec) -> str:
    import hashlib

    h = hashlib.sha256(path.read_bytes())
    for rel in [spec.implant.mesh, *spec.implant.voids, *(t.mesh for t in spec.targets), *(o.mesh for o in spec.oars)]:
        h.update(b"\0" + (path.parent / rel).read_bytes())
    return h.hexdigest()


def _check_tandem(spec: TandemSpec, implant: trimesh.Trimesh, entry: EntryZone, label: str) -> None:
    """The tandem's direction is a unit vector, its os on the implant surface, and it points out of the implant
    there (the default os is where the cavity axis leaves the implant)."""
    if spec.direction is not None:
        n = float(np.linalg.norm(spec.direction))
        if not abs(n - 1.0) <= TOL.unit_normal:
            raise CaseError(f"{label}: tandem.direction: expected a unit vector, got length {n:.6g}")
    d = entry.inward if spec.direction is None else np.asarray(spec.direction, dtype=float) / n
    if spec.os_mm is None:
        from .channels.guides import axis_exit

        try:
            os_mm = axis_exit(implant, entry.center_mm, entry.inward)
        except ValueError:
            raise CaseError(f"{label}: tandem.os_mm: the cavity axis never leaves the implant; give os_mm") from None
    else:
        os_mm = np.asarray(spec.os_mm, dtype=float)
        _, dist, _ = trimesh.proximity.closest_point(implant, os_mm[None])
        if dist[0] > TOL.entry_center_surface_mm:
            raise CaseError(f"{label}: tandem.os_mm: expected a point on the implant surface (within "
                            f"{TOL.entry_center_surface_mm} mm), got one {dist[0]:.3g} mm away")
    inside = implant.contains(np.array([os_mm - 1.0 * d, os_mm + 1.0 * d]))
    if not (inside[0] and not inside[1]):
        raise CaseError(f"{label}: tandem.direction: expected a direction out of the implant at the os")
