"""The needle-count trade-off of a plan with interstitial needles: the plan for every needle count from 0 to the
needles placed, so that the marginal value of each needle (what a physician weighs against the trauma of one
more) is on the page.

Row k is the plan's own channels (implant channels and tandem) with its first k needles, in the order column
generation accepted them (each the one that raised the dose-volume objective most when it was added), and dwell
times from the case's dose optimizer (:func:`jointopt.dose.stage.nested_dose`: row k's optimizer also starts from
row k - 1's plan, so a needle added never lowers the objective), evaluated like every plan (target V100 and D90, OAR D2cc, total dwell
time). Counts above the needles placed are not planned: column generation found no further needle that raised the
objective by ``selection.min_gain_percent``; the record says so.

``interstitial.choose`` picks the plan written: ``best`` (the row with the highest V100 summed over the targets,
the fewest needles among equals: a needle that lowers the full plan's coverage is not written, as happens when
column generation's subsampled model and the full dose grid disagree) or ``{smallest_within: X}`` (the fewest
needles whose every target's V100 is within X percentage points of the best row's).
"""
from __future__ import annotations

import numpy as np

from ..dose.stage import nested_dose
from ..records import ChannelKind
from ..records.plan import NeedleCountRow, NeedleCounts


def needle_order(channels) -> list[int]:
    """Indices of the needle channels in ``channels``, in the order they were added (the layout's order)."""
    return [i for i, c in enumerate(channels) if c.kind == ChannelKind.NEEDLE]


def _row(k: int, channels, report) -> NeedleCountRow:
    ok = report.total_dwell_time_s is not None
    return NeedleCountRow(
        needles=k, channels=len(channels), status=report.optimizer.status,
        v100_percent={n: float(t.V100) for n, t in report.targets.items()} if ok else {},
        d90_gy={n: float(t.D90) for n, t in report.targets.items()} if ok else {},
        d2cc_gy={n: float(o.D2cc) for n, o in report.oars.items()} if ok else {},
        total_dwell_time_s=float(report.total_dwell_time_s) if ok else None)


def best_row(rows) -> int:
    """Index of the best row: the highest V100 summed over the targets (ties: fewer needles); a row whose
    optimizer failed is never best."""
    scores = [sum(r.v100_percent.values()) if r.v100_percent else -np.inf for r in rows]
    return int(np.argmax(scores))  # (argmax takes the first of equal scores: the fewest needles)


def choose_count(rows, spec) -> tuple[int, str]:
    """The needle count ``interstitial.choose`` asks for among ``rows``, and the rule in words: ``best`` the best
    row (:func:`best_row`), ``smallest_within X`` the fewest needles whose every target's V100 is within X
    percentage points of the best row's."""
    b = best_row(rows)
    best = rows[b]
    placed = rows[-1].needles
    if spec.choose == "best" or not best.v100_percent:
        why = ("no needle placed" if placed == 0 else "every needle placed" if b == len(rows) - 1
               else f"more needles lowered it: {placed} placed")
        return best.needles, f"best: the highest V100 summed over the targets ({why})"
    within = float(spec.choose.smallest_within)
    for r in rows:
        if r.v100_percent and all(r.v100_percent[t] >= v - within - 1e-9 for t, v in best.v100_percent.items()):
            return r.needles, (f"smallest_within {within:g}: the fewest needles with every target's V100 within "
                               f"{within:g} percentage points of the best plan's ({best.needles} needles)")
    return best.needles, f"smallest_within {within:g}: the best plan ({best.needles} needles)"


def needle_counts(case, channels) -> tuple[NeedleCounts, tuple, tuple]:
    """The trade-off table of ``channels`` (module docstring), the channels of the count chosen, and that plan's
    ``(dose report, dwell times)`` (the dose stage's result for them: nothing is optimized twice)."""
    spec = case.spec.interstitial
    n = len(needle_order(channels))
    results = nested_dose(case, channels, needle_order(channels))
    rows = [_row(k, chans, report) for k, (chans, report, _) in enumerate(results)]
    chosen, rule = choose_count(rows, spec)
    best_v = rows[-1].v100_percent
    notes = []
    if n < spec.max_needles:
        notes.append(f"{n} of interstitial.max_needles {spec.max_needles} placed: column generation found no further "
                     f"needle raising the objective by selection.min_gain_percent {case.spec.selection.min_gain_percent:g}")
    gains = [{t: rows[k].v100_percent.get(t, np.nan) - rows[k - 1].v100_percent.get(t, np.nan) for t in best_v}
             for k in range(1, n + 1)]
    record = NeedleCounts(rows=tuple(rows), chosen=chosen, rule=rule, max_needles=spec.max_needles,
                          marginal_v100_points=tuple({t: float(g) for t, g in d.items() if np.isfinite(g)}
                                                     for d in gains), notes=tuple(notes))
    chans, report, times = results[chosen]
    return record, chans, (report, times)


__all__ = ["best_row", "choose_count", "needle_counts", "needle_order"]
