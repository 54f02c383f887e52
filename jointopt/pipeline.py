"""Runs the stages in order; the only module that knows the order. Called by :mod:`jointopt.commands` only.

load_case -> build_environment -> generate_candidates -> channels (method) -> refine -> verify (the planners'
rules and the independent verifier) -> coverage -> dose -> one :class:`~jointopt.records.plan.Plan` -> the
printable implant, plan.json, summary.md, dwells.csv, scene.glb, report.html, DICOM (written, reloaded,
checked)
"""
from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, fields, replace
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from .constants import GRID_ERROR_ALLOWANCE_SPACINGS, RNG_CANDIDATES, RNG_ENVIRONMENT

from .advice import plan_warnings
from .candidates import CandidateSet, generate_candidates
from .dose.stage import given_dose, nested_dose, plan_dose
from .case import Case
from .evaluate import COVERAGE_NS, coverage_radii, verify_channels
from .geometry.meshes import grid_points_in_mesh
from .records import METHODS, PRINTED, Method
from .records.plan import (Artifacts, CoveragePoints, IndependentVerification, Plan, RefinedChannel, Refinement,
                           Verification, evolve)
from .report.dicom import dicom_failure, export_checked
from .report.plan_json import layout_records, plan_channel, write_plan_json
from .report.summary import protocol_markdown, summary_markdown
from .report.dwell_table import dwell_table_markdown, write_dwell_csv
from .report.html import report_html
from .report.outdir import OutputTarget, check_target, staged_output
from .report.scene import check_scene, scene_glb, scene_record, write_scene
from .report.printable import (CHANNELS_STL, IMPLANT_3MF, IMPLANT_STL, build_printable, check_written, print_orientation,
                               printed_axis, write_printable)
from .channels import build_environment
from .channels.environment import Environment
from .parallel import Background
from .protocol.totals import protocol_totals
from .verifier import check_plan_geometry
from .channels.tandem_poses import plan_guides
from .channels.layout import plan_layout
from .channels.baselines import plan_linear, plan_ring
from .channels.clinical import clinical_needles, clinical_times, delivered_source, plan_clinical
from .select import plan_optimized
from .select.needle_counts import needle_counts as plan_needle_counts



#: files every written plan directory gets besides plan.json, summary.md and the printable files
DWELLS_CSV = "dwells.csv"
REPORT_HTML = "report.html"

#: target grid for the coverage metric (mm)
COVERAGE_GRID_MM = 1.0


class _Timer:
    def __init__(self, on_stage: Callable[[str], None] | None = None):
        self.timings: dict[str, float] = {}
        self._on_stage = on_stage

    @contextmanager
    def stage(self, name: str):
        if self._on_stage:
            self._on_stage(name)
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0


@dataclass(frozen=True)
class Prepared:
    """What every method starts from on one case: the planning environment and the candidate segments (functions
    of the case and its seed only), with the seconds each took to build. Built once by :func:`prepare` and
    passed to :func:`solve` for several methods on the same case (``jointopt compare``)."""

    case: Case
    env: Environment
    cands: CandidateSet
    timings_s: dict


def prepare(case: Case) -> Prepared:
    """The environment and candidates :func:`solve` builds first (the same streams of the case's seed)."""
    timer = _Timer()
    env, cands = _environment_and_candidates(case, timer)
    return Prepared(case, env, cands, dict(timer.timings))


def _environment_and_candidates(case: Case, timer: _Timer):
    seed = case.planner.seed
    with timer.stage("environment"):
        env = build_environment(case, np.random.default_rng([seed, RNG_ENVIRONMENT]))
    with timer.stage("candidates"):
        cands = generate_candidates(case, env, rng=np.random.default_rng([seed, RNG_CANDIDATES]))
    return env, cands


def solve(case: Case, *, method: str = "optimized", out_dir: Path | None = None, dose: bool = True,
          progress: Callable[[str, int, int, object], None] | None = None,
          force: bool = False, dicom: bool = False, prepared: Prepared | None = None,
          report: bool = True) -> tuple[Plan, Path | None]:
    """Plan one case with one method; returns ``(Plan, output directory or None)``.

    ``out_dir`` is written by :func:`jointopt.outdir.staged_output` (refused before any work if it holds files
    jointopt did not write; ``force`` replaces only jointopt's own files there). The printable implant is
    always written (to a temporary directory without ``out_dir``) and checked as written. ``plan.status``
    is ``"ok"`` or ``"failed"`` with ``plan.failures`` (one line each).

    With ``out_dir`` the plan's directory also gets summary.md, dwells.csv (the dwell table), scene.glb (the plan as
    a glTF scene, reloaded and checked: ``plan.scene``; a failed check fails the plan) and report.html
    (``report=False``: no report.html, ``artifacts.report`` null; its figures are most of an rrt solve's time);
    ``dicom=True`` adds rtplan.dcm, rtstruct.dcm and rtdose.dcm (read back and checked against the plan; a
    failed plan or one without dwell times is not exported, and ``plan.dicom`` says why).

    ``dose=False`` skips the dose stage (dwell times stay null), for geometry-only runs. ``progress(kind, k, n,
    obj)`` is called with ``("stage", 0, 0, name)`` when a stage starts, and for ``rrt`` with ``("start", 0,
    n_segments, None)`` and ``("segment", k, n_segments, PlanResult)`` per segment.

    ``prepared`` (:func:`prepare` of this very ``case``) supplies the environment and candidates instead of
    building them again: the same objects this call would build, so the same plan; the plan's
    ``timings_s`` then give their build times (what the stages cost this method)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    method = Method(method)
    if method.clinical and case.spec.clinical_plan is None:
        raise ValueError(f"method {method}: the case has no clinical_plan")
    target = OutputTarget(Path(out_dir), "plan", case.name, method, force) if out_dir is not None else None
    if target is not None:
        check_target(target)  # refuse before any work is done
    timer = _Timer((lambda name: progress("stage", 0, 0, name)) if progress else None)
    seed = case.planner.seed
    if prepared is not None:
        if prepared.case is not case:
            raise ValueError("solve(prepared=...): prepared for another case")
        env, cands = prepared.env, prepared.cands
        timer.timings.update(prepared.timings_s)
    else:
        env, cands = _environment_and_candidates(case, timer)
    if progress and method == "rrt":
        progress("start", 0, len(cands.segments), None)
    with timer.stage("channels"):
        guides, guide_notes, guide_unreached = ((), (), ())
        if method in PRINTED:
            guides, guide_notes, guide_unreached = plan_guides(case, env, seed=seed)
        if method == "rrt":
            layout = plan_layout(case, env, cands.segments, seed=seed, method=method,
                                 reserve_segments=case.planner.reserve_segments, fixed=guides,
                                 progress=(lambda k, r: progress("segment", k, len(cands.segments), r)) if progress else None)
        elif method == "optimized":
            layout, selection = plan_optimized(case, env, cands, seed=seed, fixed=guides)
        elif method == "linear":
            layout = plan_linear(case, env, cands, fixed=guides)
        elif method.clinical:
            layout = plan_clinical(case)
        else:
            layout = plan_ring(case, env)
        if guide_notes or guide_unreached:
            layout = replace(layout, notes=(*guide_notes, *(f"{g} not placed: {why}" for g, why in guide_unreached),
                                            *layout.notes))
    if method != "optimized":
        selection = None
    refinement = None
    if method == "optimized" and case.spec.selection.refine and layout.channels:
        with timer.stage("refine"):
            layout, refinement = _refine(case, env, layout)
    needle_counts = chosen_dose = None
    if dose and method in PRINTED and case.spec.interstitial is not None and layout.channels:
        # the plan for every needle count placed; interstitial.choose picks the one written (before verification
        # and printing: the layout may lose needles)
        with timer.stage("needle_counts"):
            needle_counts, kept, chosen_dose = plan_needle_counts(case, layout.channels)
        if len(kept) != len(layout.channels):
            layout = replace(layout, channels=kept, notes=(
                *layout.notes, f"interstitial.choose: {needle_counts.chosen} of {needle_counts.rows[-1].needles} "
                f"needles kept ({needle_counts.rule})"))
    printable = implant_job = None
    clearance_of: dict[int, float] = {}
    if method in PRINTED:
        printed = [printed_axis(c.axis_mm, c.exit_mm) for c in layout.channels]
        # the printable implant depends on the layout only: built in a second process beside verify, coverage
        # and dose (in this one when there is one worker); its stage time is the wait for it
        implant_job = Background(lambda: build_printable(case.implant.to_trimesh(), printed,
                                                         case.channel.diameter_mm, entry=case.entry,
                                                         wall_mm=case.channel.wall_mm))
        with timer.stage("verify"):
            viol, checks = verify_channels(case, layout.channels)
        with timer.stage("verify_independent"):
            independent = independent_verification(case, layout.channels)
        clearance_of = {c.channel_id: c.min_clearance_mm for c in checks}
        verification = Verification(passed=not viol and independent.passed, violations=tuple(viol),
                                    independent=independent)
    else:
        verification = Verification(passed=None, violations=(),
                                    note="applicator channels are not printed; the implant rules do not apply")
    with timer.stage("coverage"):
        coverage, coverage_points = _coverage(case, layout.channels)
    dose_report = times = None
    # the source the dwell times are for: the case's, or the one the clinic delivered its times with
    source, strength_U, when, source_note = case.dwell.source, case.dwell.air_kerma_strength_U, None, None
    if method == Method.CLINICAL:
        source, strength_U, when, source_note = delivered_source(case)
    if dose:
        with timer.stage("dose"):
            if method == Method.CLINICAL:
                times = clinical_times(case)
                dose_report = given_dose(case, layout.channels, times, source=source, air_kerma_strength_U=strength_U)
            elif chosen_dose is not None:  # (computed for the needle-count table: the same optimizer, same channels)
                dose_report, times = chosen_dose
            elif method == Method.CLINICAL_REOPTIMIZED and clinical_needles(case):
                # the clinic's needles added one by one, as the needle-count rows of a printed plan: the same
                # optimizer with the same starts (jointopt.dose.stage.nested_dose)
                _, dose_report, times = nested_dose(case, layout.channels, clinical_needles(case))[-1]
            else:
                dose_report, times = plan_dose(case, layout.channels)
    channels = tuple(plan_channel(c, min_clearance_mm=clearance_of.get(c.id),
                                  dwell_times_s=None if times is None else times[k])
                     for k, c in enumerate(layout.channels))
    protocol = protocol_totals(case, channels, dose_report, air_kerma_strength_U=strength_U)
    # the plan's records so far; its printable check, artifacts and status follow once the files are written
    records = dict(**layout_records(case, layout, cands, env), method=method, channels=channels,
                   notes=(*case.notes, *layout.notes, *grid_notes(env), *((source_note,) if source_note else ())),
                   coverage=coverage,
                   coverage_points=coverage_points, timings_s={}, selection=selection, refinement=refinement,
                   verification=verification, dose=dose_report, warnings=(), protocol=protocol,
                   needle_counts=needle_counts)
    if method == Method.CLINICAL:  # its times are for the clinic's source on the treatment date
        records["dwell"] = replace(records["dwell"], source=source, air_kerma_strength_U=strength_U,
                                   air_kerma_reference_datetime=when)
    if implant_job is not None:
        with timer.stage("implant"):
            printable = implant_job.result()
    written = None
    with (staged_output(target) if target is not None else tempfile.TemporaryDirectory()) as stage:
        stage = Path(stage)
        names = []
        print_check = None
        if printable is not None:
            with timer.stage("write"):
                names = write_printable(printable, stage)
                print_check = check_written(printable, stage, names, printed, [c.id for c in layout.channels],
                                            orientation=print_orientation(case.entry))
        artifacts = Artifacts(implant_mesh=IMPLANT_STL if IMPLANT_STL in names else None,
                              implant_3mf=IMPLANT_3MF if IMPLANT_3MF in names else None,
                              channels_mesh=CHANNELS_STL if CHANNELS_STL in names else None,
                              dwell_table=DWELLS_CSV if target is not None else None,
                              report=REPORT_HTML if target is not None and report else None)
        status, failures = plan_status(case, method, records["stats"], verification, print_check, env)
        plan = Plan(**records, printable=print_check, artifacts=artifacts, status=status, failures=tuple(failures))
        plan = evolve(plan, warnings=tuple(plan_warnings(case, plan)))
        if case.spec.robust is not None and plan.timed and method != Method.CLINICAL:
            with timer.stage("robustness"):
                plan = evolve(plan, robustness=_robustness(case, layout.channels, plan))
        if target is not None:
            if dicom:
                with timer.stage("dicom"):
                    plan = export_checked(plan, case, stage)
            with timer.stage("scene"):
                glb = scene_glb(plan, case)
                name = write_scene(plan, case, stage, data=glb)
                scene_check = scene_record(check_scene(stage / name, plan, case))
            # (after the DICOM export, so the scene's metadata carry its verdict)
            status, failures = plan_status(case, method, plan.stats, verification, print_check, env, scene_check,
                                           plan.dicom)
            plan = evolve(plan, scene=scene_check, artifacts=evolve(plan.artifacts, scene=name), status=status,
                          failures=tuple(failures))
            with timer.stage("report"):
                write_dwell_csv(plan, stage / DWELLS_CSV)
                if report:
                    for_report = evolve(plan, timings_s=dict(timer.timings))
                    html = report_html(for_report, case, scene_glb=glb)
                    (stage / REPORT_HTML).write_text(html, encoding="utf-8")
            plan = evolve(plan, timings_s=dict(timer.timings))
            (stage / "summary.md").write_text(summary_markdown(plan) + "\n" + protocol_markdown(plan)
                                              + ("\n" if plan.protocol is not None else "") + dwell_table_markdown(plan))
            write_plan_json(plan, stage)
            written = target.path
        else:
            plan = evolve(plan, timings_s=dict(timer.timings))
    return plan, written


def _robustness(case: Case, channels, plan: Plan):
    """The robust plan's ``robustness`` record, against the same channels with nominal dwell times."""
    from .study.robust_plan import robust_report

    dose_report, times = plan_dose(case.without_robust(), channels)
    nominal = None
    if times is not None:
        nominal = evolve(plan, dose=dose_report, channels=tuple(
            evolve(ch, dwell_times_s=tuple(float(x) for x in t)) for ch, t in zip(plan.channels, times)))
    return robust_report(plan, case, nominal)


def _refine(case: Case, env, layout):
    """CasADi refinement of every channel (joint, sequential fallback); unverified ones keep the RRT path."""
    from .channels.refine import RefineOptions, refine_channels
    from .status import Status

    segs = {s.id: s for s in layout.segments}
    guides = [c for c in layout.channels if c.kind != "implant"]  # fixed: only the implant's channels move
    chans = [c for c in layout.channels if c.kind == "implant"]
    results, stats = refine_channels(case, env, chans, [segs.get(c.segment_id) for c in chans],
                                     options=RefineOptions.from_spec(case.spec.refine), joint=True,
                                     fixed_axes=[g.axis_mm for g in guides])
    new = guides + [r.channel for r in results]
    # (statuses as their plan.json values)
    record = {k: (v.value if isinstance(v, Status) else v) for k, v in stats.items()}
    record["channels"] = [RefinedChannel(id=int(c.id), status=r.status.value, reason=r.reason,
                                         iterations=int(r.iterations), replaced_by_rrt=bool(r.replaced_by_rrt),
                                         initial_length_mm=float(r.initial_length_mm),
                                         final_length_mm=float(r.final_length_mm)) for c, r in zip(chans, results)]
    known = {f.name for f in fields(Refinement)} - {"detail"}
    refinement = Refinement(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in record.items() if k in known},
                            detail={k: v for k, v in record.items() if k not in known})
    return replace(layout, channels=tuple(new)), refinement


def _coverage(case: Case, channels) -> tuple[dict, CoveragePoints]:
    dwell = np.vstack([c.dwell_positions_mm for c in channels]) if channels else np.zeros((0, 3))
    cov, npts = {}, {}
    for t in case.targets:
        pts = grid_points_in_mesh(t.mesh.to_trimesh(), COVERAGE_GRID_MM)
        radii = coverage_radii(pts, dwell, COVERAGE_NS)
        cov[t.name] = {str(k): v for k, v in radii.items()}
        npts[t.name] = int(len(pts))
    return cov, CoveragePoints(grid_mm=COVERAGE_GRID_MM, points=npts)


def independent_verification(case: Case, channels) -> IndependentVerification:
    """The independent check (:mod:`jointopt.verifier`) of ``channels`` as a plan record."""
    rep = check_plan_geometry(case, channels)
    clear = [c.min_clearance_mm for c in rep.checks if np.isfinite(c.min_clearance_mm)]
    return IndependentVerification(passed=rep.passed, violations=tuple(rep.violations), engine=rep.engine,
                                   min_clearance_mm=min(clear) if clear else None)


def grid_notes(env) -> list[str]:
    """What the plan's notes say about the clearance grid: refined, or above its allowance on a valid mesh."""
    g = env.grid
    if g is None:
        return []
    out = []
    if g.refined:
        out.append(f"clearance grid refined from {g.spacings_mm[0]:.3g} to {g.spacings_mm[-1]:.3g} mm: its measured "
                   f"error {g.errors_mm[0]:.2f} mm was above the allowance {g.allowance_mm:.2f} mm "
                   f"({GRID_ERROR_ALLOWANCE_SPACINGS:g} x planner.sdf_spacing_mm); now {g.errors_mm[-1]:.2f} mm")
    if not g.within and not g.problems:
        out.append(f"clearance grid error {g.errors_mm[-1]:.2f} mm is above its allowance {g.allowance_mm:.2f} mm "
                   f"even at {g.spacings_mm[-1]:.3g} mm spacing (the finest within {g.budget_nodes:,} nodes); the "
                   "implant mesh is closed, consistently wound and does not intersect itself, so the plan stands: "
                   "channels keep that much extra clearance")
    return out


def plan_status(case: Case, method: str, stats, verification, print_check, env,
                scene_check=None, dicom=None) -> tuple[str, list[str]]:
    """``("ok", [])`` or ``("failed", reasons)``: a plan that places no dwell position, a clearance grid whose
    error (and so the planner's margin) is unusually large, a rule violation, a printable file or scene.glb that
    failed its check is a failure the user must see (exit code 3 from the CLI), not a quiet empty plan."""
    reasons: list[str] = []
    if stats.dwell_positions == 0:
        reasons.append("no dwell position placed: no candidate segment was reached by a channel"
                       + ("" if stats.segments else " (no candidate segment was found)"))
    grid = env.grid
    if grid is not None and not grid.within and grid.problems:
        reasons.append(f"clearance grid error {grid.errors_mm[-1]:.2f} mm above its allowance "
                       f"{grid.allowance_mm:.2f} mm even at {grid.spacings_mm[-1]:.3g} mm spacing (the finest within "
                       f"{grid.budget_nodes:,} nodes): the implant mesh is ambiguous: " + "; ".join(grid.problems))
    if method in PRINTED and verification.violations:
        reasons.append(f"{len(verification.violations)} rule violation(s) in the channels")
    ind = verification.independent
    if method in PRINTED and ind is not None and not ind.passed:
        reasons.append(f"{len(ind.violations)} rule violation(s) found by the independent check ({ind.engine})"
                       + ("" if verification.violations else ", none by the planners' own: "
                          + "; ".join(ind.violations[:3])))
    if print_check is not None and not print_check.passed:
        for name, rec in print_check.files.items():
            if not rec.passed:
                reasons.append(f"{name} as written: " + "; ".join(rec.problems))
    dicom_reason = dicom_failure(dicom)
    if dicom_reason:
        reasons.append(dicom_reason)
    if scene_check is not None and not scene_check.passed:
        reasons.append(f"{scene_check.file} as written: " + "; ".join(scene_check.problems))
    return ("failed" if reasons else "ok"), reasons
