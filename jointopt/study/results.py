"""The results of a sweep: one row per task (the inputs, the status, the dose and geometry metrics, the timings),
written as results.csv and results.parquet (pyarrow) with summary plots (each metric against each grid parameter,
one line per method), all into one staged output directory ``DIR/results/``."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

RESULTS_DIR = "results"
RESULTS_CSV = "results.csv"
RESULTS_PARQUET = "results.parquet"
#: the columns that differ between two runs of the same inputs (excluded when two result tables are compared)
TIMING_PREFIX = "time_"

#: the plotted metrics: column, axis label
PLOT_METRICS = (("V100_min_percent", "V100, least over targets (%)"),
                ("D90_min_rx", "D90 / prescription, least over targets"),
                ("D2cc_max_limit", "D2cc / limit, largest over OARs"),
                ("total_dwell_time_s", "total dwell time (s)"),
                ("total_length_mm", "total channel length (mm)"),
                ("channels", "channels"))


def _plain(value: Any) -> Any:
    from .task import thaw

    return thaw(value)


def _cell(value: Any) -> Any:
    """A grid value as a table cell: scalars as they are, anything else as JSON."""
    v = _plain(value)
    return v if v is None or isinstance(v, (bool, int, float, str)) else json.dumps(v, sort_keys=True)


def record_row(rec: dict, study) -> dict:
    """The results-table row of one task.json record (or the record of a task that could not be written)."""
    inputs = rec.get("inputs") or {}
    params = dict((k, v) for k, v in inputs.get("params") or [])
    case_file = inputs.get("case_file", "")
    try:
        case_rel = os.path.relpath(case_file, study.path.parent) if case_file else ""
    except ValueError:  # pragma: no cover - another drive on Windows
        case_rel = case_file
    m = rec.get("metrics") or {}
    targets, oars = m.get("targets") or {}, m.get("oars") or {}
    row: dict = {"case": rec.get("case") or Path(case_file).stem, "case_file": case_rel}
    for key in study.grid_keys:
        row[key] = _cell(params.get(key))
    row.update({"method": inputs.get("method"), "seed": inputs.get("seed"), "hash": rec.get("dir", ""),
                "status": rec.get("status"), "error": rec.get("error", ""), "verified": bool(rec.get("verified"))})
    for name, t in sorted(targets.items()):
        row[f"V100.{name}"] = t.get("V100")
        row[f"D90_gy.{name}"] = t.get("D90")
    for name, o in sorted(oars.items()):
        row[f"D2cc_gy.{name}"] = o.get("D2cc")
    v100 = [t["V100"] for t in targets.values() if t.get("V100") is not None]
    d90 = [t["D90"] / t["prescription_gy"] for t in targets.values()
           if t.get("D90") is not None and t.get("prescription_gy")]
    d2cc = [o["D2cc"] / o["d2cc_limit_gy"] for o in oars.values()
            if o.get("D2cc") is not None and o.get("d2cc_limit_gy")]
    row["V100_min_percent"] = min(v100) if v100 else None
    row["D90_min_rx"] = min(d90) if d90 else None
    row["D2cc_max_limit"] = max(d2cc) if d2cc else None
    for key in ("channels", "needles", "unreached", "total_length_mm", "total_dwell_time_s"):
        row[key] = m.get(key)
    row["warnings"] = len(m.get("warnings") or [])
    t = rec.get("timings_s") or {}
    for key in ("task", "load", "solve", "verify"):
        row[f"{TIMING_PREFIX}{key}_s"] = t.get(key)
    return row


_FIXED_STR = ("case", "case_file", "method", "hash", "status", "error")
_FIXED_INT = ("seed", "channels", "needles", "unreached", "warnings")


def _column_type(name: str, values: list, grid_keys: Sequence[str]):
    import pyarrow as pa

    if name in _FIXED_STR:
        return pa.string()
    if name in _FIXED_INT:
        return pa.int64()
    if name == "verified":
        return pa.bool_()
    present = [v for v in values if v is not None]
    if name in grid_keys:
        if present and all(isinstance(v, bool) for v in present):
            return pa.bool_()
        if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
            return pa.int64()
        if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
            return pa.float64()
        return pa.string()
    return pa.float64()


def results_table(rows: Sequence[dict], study):
    """The rows as a pyarrow Table: the union of the rows' columns in a stable order (inputs, status, per-target
    and per-OAR metrics sorted by name, summary metrics, timings), one explicit type per column."""
    import pyarrow as pa

    names: list[str] = []
    for r in rows:
        for k in r:
            if k not in names:
                names.append(k)
    fixed = ["case", "case_file", *study.grid_keys, "method", "seed", "hash", "status", "error", "verified"]
    per = sorted(n for n in names if n.startswith(("V100.", "D90_gy.", "D2cc_gy.")))
    timing = [n for n in names if n.startswith(TIMING_PREFIX)]
    rest = [n for n in names if n not in fixed and n not in per and n not in timing]
    order = fixed + per + rest + timing
    cols = {}
    for n in order:
        values = [r.get(n) for r in rows]
        typ = _column_type(n, values, study.grid_keys)
        if typ == pa.string():
            values = [None if v is None else (v if isinstance(v, str) else json.dumps(v)) for v in values]
        elif typ == pa.float64():
            values = [None if v is None or (isinstance(v, float) and math.isnan(v)) else float(v) for v in values]
        cols[n] = pa.array(values, type=typ)
    return pa.table(cols)


def write_results(directory: Path, rows: Sequence[dict], study) -> list[str]:
    """results.csv, results.parquet and the summary plots into ``directory``; returns the file names."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    table = results_table(rows, study)
    pacsv.write_csv(table, directory / RESULTS_CSV)
    pq.write_table(table, directory / RESULTS_PARQUET)
    return [RESULTS_CSV, RESULTS_PARQUET, *write_plots(directory, rows, study)]


def _sort_key(v: Any):
    return (0, float(v), "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0.0, str(v))


def write_plots(directory: Path, rows: Sequence[dict], study) -> list[str]:
    """One figure per grid parameter (``plot_<key>.png``; ``plot_methods.png`` without a grid): each metric of
    :data:`PLOT_METRICS` against the parameter's values, every ok task a dot, one line per method through the
    means over cases and seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if r.get("status") == "ok"]
    keys = list(study.grid_keys) or ["method"]
    methods = list(study.methods)
    written = []
    for key in keys:
        xs = sorted({r[key] for r in rows if r.get(key) is not None}, key=_sort_key)
        numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs) and key != "method"
        pos = {x: (float(x) if numeric else i) for i, x in enumerate(xs)}
        fig, axes = plt.subplots(2, 3, figsize=(13, 7), squeeze=False)
        for ax, (metric, label) in zip(axes.flat, PLOT_METRICS):
            for j, method in enumerate(methods):
                pts = [(pos[r[key]], r[metric]) for r in ok if r["method"] == method and r.get(metric) is not None
                       and r.get(key) in pos]
                if not pts:
                    continue
                color = f"C{j}"
                ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=14, alpha=0.5, color=color)
                mean_x = sorted({p[0] for p in pts})
                mean_y = [sum(p[1] for p in pts if p[0] == x) / sum(1 for p in pts if p[0] == x) for x in mean_x]
                ax.plot(mean_x, mean_y, "-o", color=color, label=method, ms=4)
            ax.set_ylabel(label, fontsize=8)
            ax.set_xlabel(key, fontsize=8)
            ax.set_xticks(list(pos.values()), [f"{x:g}" if numeric else str(x) for x in xs], fontsize=7)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        handles, labels = axes.flat[0].get_legend_handles_labels()
        if handles:
            fig.legend(handles, labels, loc="upper right", fontsize=8)
        n_fail = len(rows) - len(ok)
        fig.suptitle(f"{study.path.name}: {len(ok)} ok task(s) of {len(rows)}"
                     + (f" ({n_fail} not ok, not shown)" if n_fail else "") + f"; mean per {key} and method",
                     fontsize=9)
        fig.tight_layout(rect=(0, 0, 0.93, 0.95))
        name = f"plot_{key}.png" if key != "method" or study.grid_keys else "plot_methods.png"
        fig.savefig(directory / name, dpi=90)
        plt.close(fig)
        written.append(name)
    return written
