"""The dose stage: dose points, TG-43 dose-rate matrices, dwell-time optimization, DVH metrics.

Dwell times come from ``dose.optimizer``: ``lp`` (the IPSA-style penalty LP) or ``dose_volume`` (V100 maximized
with hard D2cc limits and the V150 cap: by the LP sequence on every dose point, ``dose_volume_method:
lp_sequence``, or by the MILP on ``dose.max_optimization_points`` per structure, started from the LP sequence on
the same points). All through :func:`jointopt.dose.optimize.optimize`. Every method's layout goes through
:func:`plan_dose`, so plans compare like with like.
"""
from __future__ import annotations

import time

import numpy as np

from ..records.codec import parse
from ..records.plan import DoseReport
from ..constants import RNG_DOSE_MILP_POINTS
from ..records import finite_or_none
from ..status import Status
from .dvh import coin, cumulative_dvh, d_percent_gy, dose_at_volume, oar_metrics, target_metrics
from .optimize import DoseProblem, DoseStructure, LPWeights, SelectionOptions, optimize
from .points import DosePoints, dose_points, subsample
from .scenarios import (NeedleTissue, Scenarios, implant_center_mm, needle_pose, pool_d2cc_gy, pool_discard,
                        pool_rounds, robust_scenarios, scenario_rate, scenario_rates)
from .tg43 import dose_gy, dose_rate_matrix

DVH_BINS = 200


def threshold_gy(case, name: str, kind: str) -> float:
    """The prescription of target ``name`` or the D2cc limit of OAR ``name``."""
    if kind == "target":
        return next(t.prescription_gy for t in case.targets if t.name == name)
    return next(o.d2cc_limit_gy for o in case.oars if o.name == name)


def structures(case, dp: DosePoints, rates) -> list[DoseStructure]:
    """One :class:`DoseStructure` per dose-point set of ``dp`` (same order) from its dose-rate matrix in ``rates``
    ((m_k, n) Gy/s at ``dp.points_mm[k]``), each point standing for ``dp.voxel_cm3[k]``."""
    out = []
    for name, kind, A, v, pts in zip(dp.names, dp.kinds, rates, dp.voxel_cm3, dp.points_mm):
        vol = np.full(len(pts), v)
        make = DoseStructure.target if kind == "target" else DoseStructure.oar
        out.append(make(A, vol, threshold_gy(case, name, kind), name=name))
    return out


def v150_fraction(dose_spec) -> float | None:
    """``dose.v150_max_percent`` as a fraction (None: no hot-spot cap)."""
    return None if dose_spec.v150_max_percent is None else dose_spec.v150_max_percent / 100.0


def dose_problem(case, structs, *, segments=(), modulation_pairs=None, scenario_oar_rates=()) -> DoseProblem:
    """The :class:`DoseProblem` of ``structs`` with the case's dwell-time bound and V150 cap (and, robust, the
    scenario OAR rates with the case's ``robust.mode`` / ``confidence``)."""
    spec = case.spec.dose
    rob = case.spec.robust
    extra = {} if not scenario_oar_rates else {"scenario_oar_rates": tuple(scenario_oar_rates),
                                               "robust_mode": rob.mode, "robust_confidence": rob.confidence}
    return DoseProblem(tuple(s for s in structs if s.kind == "target"), tuple(s for s in structs if s.kind == "oar"),
                       spec.max_dwell_time_s, v150_fraction(spec), tuple(segments), modulation_pairs, **extra)


def robust_rates(case, dp: DosePoints, positions_mm, directions, poses) -> tuple[Scenarios | None, tuple]:
    """The case's robust scenarios and, per scenario, the OAR dose-rate matrices of the displaced dwells at
    ``dp``'s OAR points (``poses``: per dwell block its needle pose or None, see
    :meth:`~jointopt.dose.scenarios.NeedleTissue.from_poses`); ``(None, ())`` without a ``robust`` block."""
    scen = robust_scenarios(case, implant_center_mm(case))
    if scen is None:
        return None, ()
    tissue = NeedleTissue.from_poses(positions_mm, poses)
    oar_pts = [p for p, k in zip(dp.points_mm, dp.kinds) if k == "oar"]
    return scen, scenario_rates(scen, oar_pts, positions_mm, directions, source=case.dwell.source,
                                air_kerma_strength_U=case.dwell.air_kerma_strength_U, tissue=tissue)


def plan_dose(case, channels, *, optimizer: str | None = None,
              start: list[np.ndarray] | None = None) -> tuple[DoseReport, list[np.ndarray] | None]:
    """Optimize dwell times for ``channels`` and evaluate the dose. ``start`` (dwell times per channel): one more
    start of the LP sequence (the dose-volume optimizer's ``lp_sequence``; ignored by the others).

    Returns ``(dose dict for plan.json, dwell times per channel or None)``. An optimizer that fails or finds
    the model infeasible is a status in the dict (``optimizer.status``), never an exception; solver warnings
    (e.g. an inaccurate solution) are listed in ``optimizer.warnings`` when there are any.
    """
    spec = case.spec.dose
    optimizer = optimizer or spec.optimizer
    dp = dose_points(case)
    pos = [np.asarray(c.dwell_positions_mm).reshape(-1, 3) for c in channels]
    dirs = [np.asarray(c.dwell_directions).reshape(-1, 3) for c in channels]
    n = int(sum(len(p) for p in pos))
    base = {"source": case.dwell.source, "air_kerma_strength_U": case.dwell.air_kerma_strength_U,
            "grid_mm": {"target": spec.target_grid_mm, "oar": spec.oar_grid_mm}}
    if n == 0:
        base.update({"targets": {}, "oars": {}, "total_dwell_time_s": 0.0,
                     "optimizer": {"name": optimizer, "solver": spec.solver, "status": Status.INFEASIBLE.value,
                                   "objective": None, "message": "no dwell positions"}})
        return parse(DoseReport, base), None
    P = np.vstack(pos)
    D = np.vstack(dirs)
    src, sk = case.dwell.source, case.dwell.air_kerma_strength_U
    rates = [dose_rate_matrix(p, P, D, source=src, air_kerma_strength_U=sk) for p in dp.points_mm]
    structs = structures(case, dp, rates)
    offsets = np.cumsum([0] + [len(p) for p in pos])
    weights = LPWeights.from_dose_spec(spec)
    if optimizer == "lp":
        pairs = np.array([(i, i + 1) for k in range(len(pos)) for i in range(offsets[k], offsets[k + 1] - 1)],
                         dtype=int).reshape(-1, 2)
        res = optimize(dose_problem(case, structs, modulation_pairs=pairs), "penalty_lp", solver=spec.solver,
                       weights=weights, time_limit_s=spec.time_limit_s)
        opt = {"name": "lp", "solver": res.solver, "status": res.status.value, "objective": res.objective,
               "time_s": res.solve_time_s, "message": res.message}
    elif spec.dose_volume_method == "lp_sequence":
        t_scen = time.perf_counter()
        poses = [(needle_pose(c), len(p)) for c, p in zip(channels, pos)]
        scen, srates = robust_rates(case, dp, P, D, poses)
        t_scen = time.perf_counter() - t_scen
        res = optimize(dose_problem(case, structs, scenario_oar_rates=srates), "dose_volume_lp",
                       lp_rounds=spec.lp_rounds, lp_polish=spec.lp_polish, lp_starts=tuple(spec.lp_starts),
                       start=None if start is None else np.concatenate([np.asarray(x, float).reshape(-1)
                                                                        for x in start]))
        pool = None
        if scen is not None and len(scen.pool) and res.dwell_times_s is not None:
            res, srates, pool = _pool_rounds(case, dp, structs, scen, srates, res, P, D, poses)
        opt = {"name": "dose_volume", "method": "lp_sequence", "solver": res.solver, "status": res.status.value,
               "objective": res.objective, "rounds": res.rounds, "v150_max_percent": spec.v150_max_percent,
               "time_s": res.solve_time_s, "message": res.message}
        if scen is not None:
            opt["robust"] = _robust_run(case, dp, scen, srates, res.dwell_times_s, t_scen)
            if pool is not None:
                opt["robust"]["pool"] = pool
    else:
        sub, kept = subsample(dp, spec.max_optimization_points, np.random.default_rng([case.planner.seed,
                                                                                         RNG_DOSE_MILP_POINTS]))
        sub_structs = structures(case, sub, [A[idx] for A, idx in zip(rates, kept)])
        segs = [np.arange(offsets[k], offsets[k + 1]) for k in range(len(pos)) if offsets[k + 1] > offsets[k]]
        res = optimize(dose_problem(case, sub_structs, segments=segs), "dose_volume_milp", solver="HIGHS",
                       lp_rounds=spec.lp_rounds, lp_polish=spec.lp_polish, lp_starts=tuple(spec.lp_starts),
                       milp_options=SelectionOptions(time_limit_s=spec.time_limit_s, start_weights=weights))
        opt = {"name": "dose_volume", "method": "milp", "solver": res.solver, "status": res.status.value,
               "objective": res.objective, "bound": res.bound, "gap": res.gap, "time_s": res.solve_time_s,
               "message": res.message}
    if res.warnings:
        opt["warnings"] = list(res.warnings)
    base["optimizer"] = opt
    if res.dwell_times_s is None:
        base.update({"targets": {}, "oars": {}, "total_dwell_time_s": None})
        return parse(DoseReport, base), None
    t = np.asarray(res.dwell_times_s, dtype=float)
    return _evaluated(case, dp, rates, P, D, t, base), [t[offsets[k]:offsets[k + 1]] for k in range(len(pos))]


def nested_dose(case, channels, needles: list[int]) -> list[tuple[tuple, DoseReport, list[np.ndarray] | None]]:
    """The plans of ``channels`` with none, then the first one, two, ... of the channels ``needles`` (indices into
    ``channels``, in that order; every other channel in every plan): ``[(channels, dose report, times)]`` per
    count. Each plan's optimizer also starts from the plan before it with the new needle at zero (``start`` of
    :func:`plan_dose`), so a needle added never lowers the objective that plan had."""
    out = []
    prev: dict[int, np.ndarray] | None = None
    for k in range(len(needles) + 1):
        drop = set(needles[k:])
        idx = [i for i in range(len(channels)) if i not in drop]
        chans = tuple(channels[i] for i in idx)
        start = None
        if prev is not None:
            start = [prev.get(i, np.zeros(len(np.asarray(channels[i].dwell_positions_mm).reshape(-1, 3))))
                     for i in idx]
        report, times = plan_dose(case, chans, start=start)
        out.append((chans, report, times))
        prev = None if times is None else dict(zip(idx, times))
    return out


def given_dose(case, channels, times, *, source: str, air_kerma_strength_U: float) -> DoseReport:
    """The dose of dwell times as given (the clinic's plan as delivered: ``times`` per channel, s) with ``source``
    at ``air_kerma_strength_U``: the same metrics as :func:`plan_dose`'s; the optimizer record says "given"."""
    spec = case.spec.dose
    dp = dose_points(case)
    P = np.vstack([np.asarray(c.dwell_positions_mm).reshape(-1, 3) for c in channels])
    D = np.vstack([np.asarray(c.dwell_directions).reshape(-1, 3) for c in channels])
    t = np.concatenate([np.asarray(x, dtype=float) for x in times])
    base = {"source": source, "air_kerma_strength_U": air_kerma_strength_U,
            "grid_mm": {"target": spec.target_grid_mm, "oar": spec.oar_grid_mm},
            "optimizer": {"name": "clinical", "solver": "none", "status": Status.GIVEN.value,
                          "message": "the clinic's dwell times as delivered (not optimized)"}}
    rates = [dose_rate_matrix(p, P, D, source=source, air_kerma_strength_U=air_kerma_strength_U)
             for p in dp.points_mm]
    return _evaluated(case, dp, rates, P, D, t, base)


def _evaluated(case, dp: DosePoints, rates, P, D, t: np.ndarray, base: dict) -> DoseReport:
    """The dose report of dwell times ``t`` (the metrics, DVHs and tissue sample of every structure)."""
    src, sk = base["source"], base["air_kerma_strength_U"]
    metrics_t, metrics_o, dvh = {}, {}, {}
    # the tissue sample's dose only (no matrix: it is the largest point set, and dwells with t = 0 are skipped)
    body_dose = dose_gy(dp.body_points_mm, P, D, t, source=src, air_kerma_strength_U=sk)
    for name, kind, A, v in zip(dp.names, dp.kinds, rates, dp.voxel_cm3):
        d = A @ t
        if kind == "target":
            rx = threshold_gy(case, name, kind)
            m = target_metrics(d, v, rx)
            m["COIN"] = coin(d, v, body_dose, dp.body_voxel_cm3, rx)
            if case.protocol is not None:  # ICRU 89 reports D50 too (absent without a protocol: plans bit for bit)
                m["D50"] = d_percent_gy(d, v, 50.0)
            metrics_t[name] = _jsonable(m)
        else:
            metrics_o[name] = _jsonable(oar_metrics(d, v, threshold_gy(case, name, kind)))
        bins = np.linspace(0, max(1e-9, float(d.max()) * 1.02), DVH_BINS)
        dd, vv = cumulative_dvh(d, v, bins)
        dvh[name] = {"dose_gy": np.round(dd, 4).tolist(), "volume_percent": np.round(vv, 3).tolist()}
    base.update({"targets": metrics_t, "oars": metrics_o, "total_dwell_time_s": float(t.sum()), "dvh": dvh,
                 "points": {nm: int(len(p)) for nm, p in zip(dp.names, dp.points_mm)}})
    return parse(DoseReport, base)


def _pool_rounds(case, dp: DosePoints, structs, scen: Scenarios, srates, res, P, D, poses):
    """Scenario generation against the check pool, with discarding: at the dwell times, rank the pool's
    displacements that exceed a limit by their largest D2cc / limit; the worst ``(1 - pool_within) P`` of them
    are discarded (sampling and discarding, Campi and Garatti 2011: without it the limits are forced on the most
    extreme of a few hundred displacements, far beyond the share asked for: measured on a corpus anatomy whose
    sigmoid lies at the tandem's tip, HR-CTV V100 76 % against 94 % nominal for every one of 224 displacements);
    the next ``POOL_ADD`` join the model's scenarios and the LP sequence is solved again, until at most the
    discarded ones exceed a limit (or ``POOL_ROUNDS``). The model stays small (the scenarios that matter).
    Returns the result, the scenario rates and the record."""
    spec = case.spec.dose
    oar_pts = [p for p, k in zip(dp.points_mm, dp.kinds) if k == "oar"]
    vols = [v for v, k in zip(dp.voxel_cm3, dp.kinds) if k == "oar"]
    limits = np.array([threshold_gy(case, n, "oar") for n, k in zip(dp.names, dp.kinds) if k == "oar"])
    tissue = NeedleTissue.from_poses(P, poses)
    args = {"source": case.dwell.source, "air_kerma_strength_U": case.dwell.air_kerma_strength_U}
    discard = pool_discard(scen, case.spec.robust.pool_within)
    t0 = time.perf_counter()
    if not len(limits):
        return res, srates, None
    state = {"res": res, "srates": tuple(srates)}

    def grow(worst) -> bool:
        more = tuple(scenario_rate(scen, scen.count + int(i), oar_pts, P, D, tissue=tissue, **args) for i in worst)
        nxt = optimize(dose_problem(case, structs, scenario_oar_rates=state["srates"] + more), "dose_volume_lp",
                       lp_rounds=spec.lp_rounds, lp_polish=spec.lp_polish)
        if nxt.dwell_times_s is None:
            return False
        state.update(res=nxt, srates=state["srates"] + more)
        return True

    rounds, added, ratio = pool_rounds(scen, limits, discard=discard, grow=grow, d2cc_at=lambda: pool_d2cc_gy(
        scen, oar_pts, vols, P, D, state["res"].dwell_times_s, tissue=tissue, **args))
    res, srates = state["res"], state["srates"]
    within = float(np.mean(ratio <= 1 + 1e-9))
    return res, srates, {"size": int(len(scen.pool)), "rounds": rounds, "added": len(added), "within": within,
                         "within_asked": float(case.spec.robust.pool_within), "discarded_at_most": discard,
                         "time_s": time.perf_counter() - t0}


def _robust_run(case, dp: DosePoints, scen: Scenarios, srates, t, matrices_s: float) -> dict:
    """What the robust optimizer saw: its scenarios and each OAR's D2cc over them at the plan's dwell times
    (the largest, and the CVaR the ``cvar`` mode limits)."""
    from .optimize.lp_sequence import cvar

    rob = case.spec.robust
    names = [n for n, k in zip(dp.names, dp.kinds) if k == "oar"]
    vols = [v for v, k in zip(dp.voxel_cm3, dp.kinds) if k == "oar"]
    out = {"scenarios": len(srates), "mode": rob.mode, "confidence": rob.confidence, "shift_mm": rob.shift_mm,
           "rotate_deg": rob.rotate_deg, "needle_tip_mm": rob.needle_tip_mm, "seed": rob.seed,
           "objective": "coverage and the V150 cap in the planned (nominal) geometry; every D2cc limit there and "
                        + ("in every scenario" if rob.mode == "all" else
                           f"as the CVaR over the worst {100 * (1 - rob.confidence):g} % of the scenarios"),
           "matrices_time_s": matrices_s}
    if t is not None and names:
        t = np.asarray(t, float)
        d2 = np.array([[dose_at_volume(A @ t, v, volume_cm3=2.0) for A, v in zip(per, vols)] for per in srates])
        out["scenario_d2cc_max_gy"] = {n: float(x) for n, x in zip(names, d2.max(axis=0))}
        out["scenario_d2cc_cvar_gy"] = {n: float(x) for n, x in zip(names, cvar(d2, rob.confidence))}
    return out


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, (bool, np.bool_)):
            out[k] = bool(v)
        elif isinstance(v, (int, float, np.floating, np.integer)):
            out[k] = finite_or_none(v)
        else:
            out[k] = v
    return out
