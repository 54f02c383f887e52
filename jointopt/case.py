"""YAML case file + meshes -> frozen :class:`Case`. All input validation happens here, once.

Every problem is reported as a one-line :class:`~jointopt.status.CaseError` that names the field and what was
expected; the CLI turns it into exit code 2. Paths in the YAML are relative to the YAML file; lengths in mm.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import trimesh
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from .constants import TOL
from .geometry import frozen
from .records import EntryZone, MeshData, Structure
from .status import CaseError

PosFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Block(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=False)


class ImplantSpec(_Block):
    mesh: str
    voids: list[str] = []


class EntrySpec(_Block):
    center_mm: Vec3
    normal: Vec3
    radius_mm: PosFloat


class TargetSpec(_Block):
    name: str
    mesh: str
    prescription_gy: PosFloat


class OarSpec(_Block):
    name: str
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


class PlannerSpec(_Block):
    """Tunables of the seed's Channel Layout Algorithm (defaults documented in docs/case-format.md)."""

    seed: Annotated[int, Field(ge=0)] = 0
    # arc-RRT (seed Section IV)
    step_mm: PosFloat = 6.0  # Delta: longest arc added per extension
    max_iterations: Annotated[int, Field(gt=0)] = 4000  # per channel (and per orientation tried)
    time_limit_s: PosFloat = 15.0  # per channel: a safety net; the iteration limit is the (deterministic) budget
    entry_sample_probability: Annotated[float, Field(ge=0, le=1)] = 0.15  # bias 1: sample E more often
    entry_connect_attempts: Annotated[int, Field(ge=1)] = 4  # bias 2: tries to connect each new node to E
    check_spacing_mm: PosFloat = 0.25  # clearance checked along arcs at this spacing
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
    w_target_under: NonNegFloat = 5.0
    w_target_over: NonNegFloat = 0.5
    w_oar_over: NonNegFloat = 5.0
    w_modulation: NonNegFloat = 0.05  # dwell-time modulation restriction between neighbours in a channel
    max_target_factor: Annotated[float, Field(ge=1)] = 1.5  # target dose above this x prescription is penalized
    max_dwell_time_s: PosFloat = 60.0  # upper bound per dwell (T_max of the dose-volume model)
    max_optimization_points: Annotated[int, Field(gt=0)] = 3000  # per structure, in the dose-volume MILP
    v150_max_percent: Annotated[float, Field(gt=0, le=100)] | None = None  # dose-volume: hot-spot cap per target
    dose_volume_method: str = "lp_sequence"  # "lp_sequence" (all dose points, jointopt.dvlp) or "milp"
    lp_rounds: Annotated[int, Field(gt=0)] = 8  # rounds of the LP sequence
    lp_polish: NonNegFloat = 0.5  # final LP counts target dose up to (1 + this) x prescription (lifts D90); 0 = off
    time_limit_s: PosFloat = 60.0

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
    min_gain_percent: NonNegFloat = 0.1  # ... a channel is added only if it lifts V100 (pooled) by this much
    time_limit_s: PosFloat = 30.0  # per MILP solve
    mip_gap: Annotated[float, Field(ge=0, lt=1)] = 1e-3
    max_iterations: Annotated[int, Field(gt=0)] = 4  # joint loop: MILP -> channels -> no-good cuts
    precheck_iterations: Annotated[int, Field(gt=0)] = 400  # quick obstacle-free RRT: reachable at all?
    refine: bool = True  # CasADi refinement of all channels (joint, sequential fallback)

    @field_validator("strategy")
    @classmethod
    def _strategy(cls, v: str) -> str:
        if v not in ("column_generation", "milp"):
            raise ValueError("expected 'column_generation' or 'milp'")
        return v


class BaselinesSpec(_Block):
    ring: RingSpec = RingSpec()
    linear: LinearSpec = LinearSpec()


class CaseSpec(_Block):
    name: str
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

    @field_validator("name")
    @classmethod
    def _name_ok(cls, v: str) -> str:
        if not v or any(c in v for c in "/\\ \t\n"):
            raise ValueError("expected a non-empty name without spaces or slashes")
        return v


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

    @property
    def channel(self) -> ChannelSpec:
        return self.spec.channel

    @property
    def dwell(self) -> DwellSpec:
        return self.spec.dwell

    @property
    def planner(self) -> PlannerSpec:
        return self.spec.planner

    def with_seed(self, seed: int) -> "Case":
        spec = self.spec.model_copy(update={"planner": self.spec.planner.model_copy(update={"seed": seed})})
        return Case(self.name, self.description, self.path, spec, self.implant, self.voids, self.entry,
                    self.targets, self.oars)


def load_case(path: str | Path) -> Case:
    """Read, validate and load a case file. Raises :class:`CaseError` (one line) on any bad input."""
    path = Path(path)
    label = path.name
    if not path.is_file():
        raise CaseError(f"{path}: case file not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CaseError(f"{label}: not valid YAML ({first})") from None
    if not isinstance(raw, dict):
        raise CaseError(f"{label}: expected a mapping of keys at the top level")
    try:
        spec = CaseSpec.model_validate(raw)
    except ValidationError as exc:
        raise CaseError(f"{label}: {_first_error(exc)}") from None
    return _build(spec, path)


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
    kind = err["type"]
    if kind == "extra_forbidden":
        return f"{loc}: unknown key"
    if kind == "missing":
        return f"{loc}: missing required key"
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

    implant = _load_mesh(base, spec.implant.mesh, "implant.mesh", label)
    voids = tuple(_load_mesh(base, v, f"implant.voids.{i}", label) for i, v in enumerate(spec.implant.voids))
    targets = tuple(Structure(t.name, _load_mesh(base, t.mesh, f"targets.{i}.mesh", label), prescription_gy=t.prescription_gy)
                    for i, t in enumerate(spec.targets))
    oars = tuple(Structure(o.name, _load_mesh(base, o.mesh, f"oars.{i}.mesh", label), d2cc_limit_gy=o.d2cc_limit_gy)
                 for i, o in enumerate(spec.oars))

    normal = np.asarray(spec.entry.normal, dtype=float)
    nn = float(np.linalg.norm(normal))
    if not abs(nn - 1.0) <= TOL.unit_normal:
        raise CaseError(f"{label}: entry.normal: expected a unit vector, got length {nn:.6g}")
    normal = normal / nn
    center = np.asarray(spec.entry.center_mm, dtype=float)
    tm = implant.to_trimesh()
    _, dist, _ = trimesh.proximity.closest_point(tm, center[None])
    if dist[0] > TOL.entry_center_surface_mm:
        raise CaseError(f"{label}: entry.center_mm: expected a point on the implant surface (within "
                        f"{TOL.entry_center_surface_mm} mm), got one {dist[0]:.3g} mm away")
    probe = np.array([center - 1.0 * normal, center + 1.0 * normal])
    inside = tm.contains(probe)
    if not (inside[0] and not inside[1]):
        raise CaseError(f"{label}: entry.normal: expected the outward normal of the implant base at entry.center_mm")
    for i, v in enumerate(voids):
        if _intersection_volume(tm, v.to_trimesh()) < v.volume_mm3 * 0.999:
            raise CaseError(f"{label}: implant.voids.{i}: expected a closed mesh inside the implant")
    for i, t in enumerate(targets):
        vol = _intersection_volume(tm, t.mesh.to_trimesh())
        if vol > TOL.overlap_volume_mm3:
            raise CaseError(f"{label}: targets.{i}.mesh: expected tissue outside the implant, but "
                            f"{t.name!r} overlaps it by {vol:.3g} mm^3")
    entry = EntryZone(frozen(center), frozen(normal), float(spec.entry.radius_mm))
    return Case(spec.name, spec.description, path.resolve(), spec, implant, voids, entry, targets, oars)


def _load_mesh(base: Path, rel: str, field: str, label: str) -> MeshData:
    p = (base / rel)
    if not p.is_file():
        raise CaseError(f"{label}: {field}: mesh file not found: {rel}")
    try:
        m = trimesh.load(str(p), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many kinds on corrupt files
        raise CaseError(f"{label}: {field}: cannot read mesh {rel} ({type(exc).__name__})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise CaseError(f"{label}: {field}: expected a triangle mesh in {rel}, found none")
    if not np.all(np.isfinite(m.vertices)):
        raise CaseError(f"{label}: {field}: expected finite vertex coordinates in {rel}")
    m.remove_unreferenced_vertices()
    if not m.is_watertight:
        raise CaseError(f"{label}: {field}: expected a closed (watertight) mesh, {rel} is open")
    if not m.is_winding_consistent:
        raise CaseError(f"{label}: {field}: expected consistently oriented faces in {rel}")
    if m.volume <= 0:
        raise CaseError(f"{label}: {field}: expected outward-facing normals, {rel} is inverted (negative volume)")
    return MeshData(Path(rel).stem, frozen(m.vertices), frozen(m.faces, dtype=np.int64), str(p.resolve()))


def _intersection_volume(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Volume of a ∩ b (mm^3), by manifold3d booleans; bounding boxes first."""
    lo = np.maximum(a.bounds[0], b.bounds[0])
    hi = np.minimum(a.bounds[1], b.bounds[1])
    if np.any(lo >= hi):
        return 0.0
    from .meshops import to_manifold

    inter = to_manifold(a) ^ to_manifold(b)
    return float(inter.volume())


def case_summary(case: Case) -> dict:
    """Small JSON-able description of a case (for plan.json)."""
    return {
        "name": case.name,
        "file": str(case.path),
        "targets": {t.name: {"prescription_gy": t.prescription_gy, "volume_cm3": t.mesh.volume_mm3 / 1000}
                    for t in case.targets},
        "oars": {o.name: {"d2cc_limit_gy": o.d2cc_limit_gy, "volume_cm3": o.mesh.volume_mm3 / 1000}
                 for o in case.oars},
        "entry": {"center_mm": case.entry.center_mm.tolist(), "normal": case.entry.normal.tolist(),
                  "radius_mm": case.entry.radius_mm},
    }

