"""The guides planned before the implant's channels (:func:`plan_guides`), and the tandem's pose as candidates (issue 28, part 1; case ``tandem.max_tilt_deg``, default 0 = the given pose).

With a tilt allowed, the candidates are the given direction and directions tilted about the os by
``TANDEM_TILT_STEP_DEG`` steps up to ``max_tilt_deg``, ``TANDEM_TILT_AZIMUTHS`` around it per step, each of the
case's ``length_mm`` (the verifiers' rule); a tilted pose whose tip lies inside an OAR or whose tissue part
re-enters the implant is no candidate (the given one neither). They are ranked by
what the tandem alone can do: the dose-volume LP sequence (the case's limits and V150 cap) on the tandem's dwell
positions, on the selection's subsample of the dose points (``selection.max_points``, the selection's seed);
ties go to the smaller tilt (the given pose first). The planner takes the best pose whose guide it can plan.
Deterministic.
"""
from __future__ import annotations

import igl
import numpy as np

from ..constants import RNG_SELECTION_POINTS, TANDEM_TILT_AZIMUTHS, TANDEM_TILT_STEP_DEG
from ..geometry import frozen, perpendicular
from ..records import Channel
from .guides import GuidePose, guide_dwell_positions, lead_length_mm, plan_guide, tandem_pose
from .environment import Environment
from .validity import ChannelObstacles
from .needles import OarTrees, reenters


def tilted_directions(direction: np.ndarray, max_tilt_deg: float) -> list[tuple[float, float, np.ndarray]]:
    """``(tilt deg, azimuth deg, unit direction)``: the direction itself, then per tilt step the azimuths."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    u = perpendicular(d)
    v = np.cross(d, u)
    out = [(0.0, 0.0, d)]
    n_steps = int(np.floor(max_tilt_deg / TANDEM_TILT_STEP_DEG + 1e-9))
    for k in range(1, n_steps + 1):
        th = np.radians(k * TANDEM_TILT_STEP_DEG)
        for a in range(TANDEM_TILT_AZIMUTHS):
            phi = 2 * np.pi * a / TANDEM_TILT_AZIMUTHS
            w = np.cos(th) * d + np.sin(th) * (np.cos(phi) * u + np.sin(phi) * v)
            out.append((k * TANDEM_TILT_STEP_DEG, float(np.degrees(phi)), w / np.linalg.norm(w)))
    return out


def tandem_pose_candidates(case, base: GuidePose, trees: OarTrees | None = None) -> list[tuple[float, float, GuidePose]]:
    """The candidate poses (module docstring) as ``(tilt deg, azimuth deg, pose)``, the given pose first."""
    spec = case.spec.tandem
    if spec.max_tilt_deg <= 0:
        return [(0.0, 0.0, base)]
    trees = trees if trees is not None else OarTrees(case)
    implant = case.implant.to_trimesh()
    inside = igl.FastWindingNumberBVH()
    inside.init(np.asarray(implant.vertices, np.float64), np.asarray(implant.faces, np.int64), 2)
    out = []
    for tilt, az, d in tilted_directions(base.direction, spec.max_tilt_deg):
        pose = GuidePose(base.kind, base.exit_mm, frozen(d), float(base.length_mm))
        if _valid(pose, trees, inside):
            out.append((tilt, az, pose))
    return out


def _valid(pose: GuidePose, trees: OarTrees, inside) -> bool:
    tip = np.asarray(pose.exit_mm + pose.length_mm * pose.direction)[None]
    if any(float(trees.winding_number(k, tip)[0]) > 0.5 for k in range(len(trees.names))):
        return False
    return not reenters(inside, pose)


def rank_tandem_poses(case, env, candidates, *, seed: int) -> list[tuple[float, float, GuidePose, float]]:
    """``candidates`` (from :func:`tandem_pose_candidates`) with the tandem-alone objective (the mean target
    V100 fraction of the LP sequence on the selection's subsample), best first (ties: the earlier). A single
    candidate is returned unranked (objective NaN): nothing to choose."""
    if len(candidates) == 1:
        t, a, p = candidates[0]
        return [(t, a, p, float("nan"))]
    from ..dose.optimize.lp_sequence import DVProblem, solve_dose_volume_lp
    from ..dose.points import dose_points, subsample
    from ..dose.stage import structures, v150_fraction
    from ..dose.tg43 import dose_rate_matrix

    sel, dspec = case.spec.selection, case.spec.dose
    dp, _ = subsample(dose_points(case), sel.max_points, np.random.default_rng([seed, RNG_SELECTION_POINTS]))
    wall = env.checker(ChannelObstacles(), case.planner.check_spacing_mm).wall_requirement_mm
    scored = []
    for t, a, pose in candidates:
        lead = lead_length_mm(env, pose, wall)
        if lead is None:
            continue
        P = guide_dwell_positions(pose, lead, case.dwell.step_mm)
        if not len(P):
            continue
        D = np.repeat(np.asarray(pose.direction)[None], len(P), 0)
        rates = [dose_rate_matrix(p, P, D, source=case.dwell.source,
                                  air_kerma_strength_U=case.dwell.air_kerma_strength_U) for p in dp.points_mm]
        st = structures(case, dp, rates)
        prob = DVProblem.from_structures([s for s in st if s.kind == "target"], [s for s in st if s.kind == "oar"],
                                         max_dwell_time_s=dspec.max_dwell_time_s,
                                         v150_max_fraction=v150_fraction(dspec))
        scored.append((t, a, pose, float(solve_dose_volume_lp(prob, rounds=dspec.lp_rounds).objective)))
    order = sorted(range(len(scored)), key=lambda i: (-round(scored[i][3], 9), i))
    return [scored[i] for i in order]


def plan_guides(case, env: Environment, *, seed: int) -> tuple[tuple[Channel, ...], tuple[str, ...],
                                                               tuple[tuple[str, str], ...]]:
    """The case's guides (today the tandem), planned before the implant's channels, each around the ones before
    it. Returns ``(channels, notes, unreached)``: unreached as ``(guide name, "<status>: <reason>")``."""
    base = tandem_pose(case)
    placed = ChannelObstacles()
    channels: list[Channel] = []
    notes: list[str] = []
    unreached: list[tuple[str, str]] = []
    if base is None:
        return (), (), ()
    ranked = rank_tandem_poses(case, env, tandem_pose_candidates(case, base), seed=seed)
    for k, (tilt, az, pose, score) in enumerate(ranked):
        res, lead = plan_guide(case, env, placed, pose, channel_id=len(channels), seed=seed)
        if not res.status.solved and k + 1 < len(ranked):
            continue  # the next best pose
        if len(ranked) > 1 and res.status.solved:
            given = next((r[3] for r in ranked if r[0] == 0.0), float("nan"))
            notes.append(f"tandem pose: tilt {tilt:g} deg (azimuth {az:g} deg), {pose.length_mm:g} mm: the tandem "
                         f"alone {100 * score:.1f} % mean target V100 on the selection's points (the given pose "
                         f"{100 * given:.1f} %; {len(ranked)} poses within tandem.max_tilt_deg, {k} not planned)")
        if res.status.solved:
            channels.append(res.channel)
            placed.add_polyline(res.channel.axis_mm)
            notes.append(f"{pose.kind}: exit at {np.round(pose.exit_mm, 2).tolist()} mm, {pose.length_mm:g} mm in "
                         f"tissue, lead {lead:g} mm, {len(res.channel.dwell_positions_mm)} dwell positions "
                         f"({res.reason})")
        else:
            unreached.append((pose.kind, f"{res.status.value}: {res.reason}"))
        break
    return tuple(channels), tuple(notes), tuple(unreached)


__all__ = ["plan_guides", "rank_tandem_poses", "tandem_pose_candidates", "tilted_directions"]
