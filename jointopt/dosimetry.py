"""The dose stage: dose points, TG-43 dose-rate matrices, dwell-time optimization, DVH metrics.

Dose points lie on regular grids inside each target (``dose.target_grid_mm``, 1 mm default) and OAR
(``dose.oar_grid_mm``, 2 mm), each weighted by its voxel volume; a tissue sample (outside the implant and the
targets, ``dose.body_grid_mm``) gives the volume receiving the prescription for COIN. Dwell times come from
``dose.optimizer``: ``lp`` (IPSA-style penalty LP) or ``dose_volume`` (IPIP-style MILP with hard D2cc limits);
both from :mod:`jointopt.selection`. Every method's layout goes through the same function, so plans compare
like with like.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import igl
import numpy as np

from . import dvlp, selection
from .dose import dose_rate_matrix
from .dose.dvh import coin, cumulative_dvh, oar_metrics, target_metrics
from .evaluate import grid_points_in_mesh
from .geometry import frozen

DVH_BINS = 200


@dataclass(frozen=True, slots=True)
class DosePoints:
    names: tuple[str, ...]
    kinds: tuple[str, ...]  # "target" or "oar"
    points_mm: tuple[np.ndarray, ...]
    voxel_cm3: tuple[float, ...]
    body_points_mm: np.ndarray
    body_voxel_cm3: float


def dose_points(case) -> DosePoints:
    """Grids inside every structure, and the COIN tissue sample."""
    spec = case.spec.dose
    names, kinds, pts, vox = [], [], [], []
    for t in case.targets:
        names.append(t.name)
        kinds.append("target")
        pts.append(frozen(grid_points_in_mesh(t.mesh.to_trimesh(), spec.target_grid_mm)))
        vox.append(spec.target_grid_mm**3 / 1000.0)
    for o in case.oars:
        names.append(o.name)
        kinds.append("oar")
        pts.append(frozen(grid_points_in_mesh(o.mesh.to_trimesh(), spec.oar_grid_mm)))
        vox.append(spec.oar_grid_mm**3 / 1000.0)
    # tissue sample: the box of targets + implant (+ margin), outside the implant and outside the targets
    boxes = [case.implant.vertices_mm] + [t.mesh.vertices_mm for t in case.targets]
    lo = np.min([b.min(axis=0) for b in boxes], axis=0) - spec.body_margin_mm
    hi = np.max([b.max(axis=0) for b in boxes], axis=0) + spec.body_margin_mm
    h = spec.body_grid_mm
    axes = [np.arange(lo[i], hi[i] + 1e-9, h) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = ~_inside(case.implant, grid)
    for t in case.targets:
        keep &= ~_inside(t.mesh, grid)
    return DosePoints(tuple(names), tuple(kinds), tuple(pts), tuple(vox), frozen(grid[keep]), h**3 / 1000.0)


def threshold_gy(case, name: str, kind: str) -> float:
    """The prescription of target ``name`` or the D2cc limit of OAR ``name``."""
    if kind == "target":
        return next(t.prescription_gy for t in case.targets if t.name == name)
    return next(o.d2cc_limit_gy for o in case.oars if o.name == name)


def structures(case, dp: DosePoints, rates, points_mm=None, voxel_cm3=None) -> list[selection.Structure]:
    """:class:`jointopt.selection.Structure` per dose-point set of ``dp`` (same order) from its dose-rate
    matrix in ``rates``; ``points_mm`` / ``voxel_cm3`` override ``dp``'s (for a subsample)."""
    points_mm = dp.points_mm if points_mm is None else points_mm
    voxel_cm3 = dp.voxel_cm3 if voxel_cm3 is None else voxel_cm3
    out = []
    for name, kind, A, v, pts in zip(dp.names, dp.kinds, rates, voxel_cm3, points_mm):
        vol = np.full(len(pts), v)
        make = selection.Structure.target if kind == "target" else selection.Structure.oar
        out.append(make(A, vol, threshold_gy(case, name, kind), name=name))
    return out


def v150_fraction(dose_spec) -> float | None:
    """``dose.v150_max_percent`` as a fraction (None: no hot-spot cap)."""
    return None if dose_spec.v150_max_percent is None else dose_spec.v150_max_percent / 100.0


def _inside(mesh, points) -> np.ndarray:
    w = igl.fast_winding_number(np.asarray(mesh.vertices_mm, dtype=np.float64),
                                np.asarray(mesh.faces, dtype=np.int64), np.ascontiguousarray(points))
    return np.asarray(w) > 0.5


def plan_dose(case, channels, *, optimizer: str | None = None) -> tuple[dict, list[np.ndarray] | None]:
    """Optimize dwell times for ``channels`` and evaluate the dose.

    Returns ``(dose dict for plan.json, dwell times per channel or None)``. An optimizer that fails or finds
    the model infeasible is a status in the dict (``optimizer.status``), never an exception.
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
                     "optimizer": {"name": optimizer, "solver": spec.solver, "status": "infeasible",
                                   "objective": None, "message": "no dwell positions"}})
        return base, None
    P = np.vstack(pos)
    D = np.vstack(dirs)
    rates = [dose_rate_matrix(p, P, D, source=case.dwell.source, air_kerma_strength_U=case.dwell.air_kerma_strength_U)
             for p in dp.points_mm]
    structs = structures(case, dp, rates)
    v150 = v150_fraction(spec)
    offsets = np.cumsum([0] + [len(p) for p in pos])
    pairs = np.array([(i, i + 1) for k in range(len(pos)) for i in range(offsets[k], offsets[k + 1] - 1)],
                     dtype=int).reshape(-1, 2)
    if optimizer == "lp":
        w = selection.LPWeights(w_target_under=spec.w_target_under, w_target_over=spec.w_target_over,
                                w_oar_over=spec.w_oar_over, w_modulation=spec.w_modulation,
                                max_factor=spec.max_target_factor)
        res = selection.optimize_dwell_times(structs, modulation_pairs=pairs, max_dwell_time_s=spec.max_dwell_time_s,
                                             weights=w, solver=spec.solver, time_limit_s=spec.time_limit_s)
        times = res.dwell_times_s
        opt = {"name": "lp", "solver": res.solver, "status": res.status,
               "objective": _num(res.objective), "time_s": res.solve_time_s, "message": res.message}
    elif spec.dose_volume_method == "lp_sequence":
        prob = dvlp.DVProblem.from_structures([s for s in structs if s.kind == "target"],
                                              [s for s in structs if s.kind == "oar"],
                                              max_dwell_time_s=spec.max_dwell_time_s, v150_max_fraction=v150)
        t0 = time.perf_counter()
        res = dvlp.solve_dose_volume_lp(prob, rounds=spec.lp_rounds, polish=spec.lp_polish)
        times = res.dwell_times_s if res.status == "optimal" else None
        opt = {"name": "dose_volume", "method": "lp_sequence", "solver": "HIGHS (scipy linprog)",
               "status": ("feasible" if res.feasible else "infeasible") if res.status == "optimal" else res.status,
               "objective": _num(res.objective), "rounds": res.rounds, "v150_max_percent": spec.v150_max_percent,
               "time_s": time.perf_counter() - t0,
               "message": "heuristic: a feasible point of the dose-volume model (hard D2cc, V150 cap), no bound"}
    else:
        tg = [selection.subsample_structure(s, spec.max_optimization_points, seed=case.planner.seed)
              for s in structs if s.kind == "target"]
        og = [selection.subsample_structure(s, spec.max_optimization_points, seed=case.planner.seed)
              for s in structs if s.kind == "oar"]
        segs = [np.arange(offsets[k], offsets[k + 1]) for k in range(len(pos)) if offsets[k + 1] > offsets[k]]
        # the LP sequence on the same points is the MIP start: the MILP can only improve on it
        start = dvlp.solve_dose_volume_lp(dvlp.DVProblem.from_structures(
            tg, og, max_dwell_time_s=spec.max_dwell_time_s, v150_max_fraction=v150), rounds=spec.lp_rounds,
            polish=spec.lp_polish)
        res = selection.optimize_dwell_times_dv(tg, og, max_dwell_time_s=spec.max_dwell_time_s, segments=segs,
                                                v150_max_fraction=v150, solver="HIGHS",
                                                warm_start_dwell_times_s=np.asarray(start.dwell_times_s),
                                                options=selection.SelectionOptions(time_limit_s=spec.time_limit_s))
        times = res.dwell_times_s
        opt = {"name": "dose_volume", "method": "milp", "solver": res.solver, "status": res.status,
               "objective": _num(res.objective), "bound": _num(res.bound), "gap": _num(res.gap),
               "time_s": res.solve_time_s, "message": res.message}
    base["optimizer"] = opt
    if times is None:
        base.update({"targets": {}, "oars": {}, "total_dwell_time_s": None})
        return base, None
    t = np.asarray(times, dtype=float)
    metrics_t, metrics_o, dvh = {}, {}, {}
    body_rate = dose_rate_matrix(dp.body_points_mm, P, D, source=case.dwell.source,
                                 air_kerma_strength_U=case.dwell.air_kerma_strength_U)
    body_dose = body_rate @ t
    for name, kind, A, v in zip(dp.names, dp.kinds, rates, dp.voxel_cm3):
        d = A @ t
        if kind == "target":
            rx = threshold_gy(case, name, kind)
            m = target_metrics(d, v, rx)
            m["COIN"] = coin(d, v, body_dose, dp.body_voxel_cm3, rx)
            metrics_t[name] = _jsonable(m)
        else:
            metrics_o[name] = _jsonable(oar_metrics(d, v, threshold_gy(case, name, kind)))
        bins = np.linspace(0, max(1e-9, float(d.max()) * 1.02), DVH_BINS)
        dd, vv = cumulative_dvh(d, v, bins)
        dvh[name] = {"dose_gy": np.round(dd, 4).tolist(), "volume_percent": np.round(vv, 3).tolist()}
    base.update({"targets": metrics_t, "oars": metrics_o, "total_dwell_time_s": float(t.sum()), "dvh": dvh,
                 "points": {nm: int(len(p)) for nm, p in zip(dp.names, dp.points_mm)}})
    return base, [t[offsets[k]:offsets[k + 1]] for k in range(len(pos))]


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, (bool, np.bool_)):
            out[k] = bool(v)
        elif isinstance(v, (int, float, np.floating, np.integer)):
            out[k] = _num(v)
        else:
            out[k] = v
    return out
