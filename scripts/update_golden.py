#!/usr/bin/env python
"""Rewrite tests/golden/*.json from fresh runs of the bundled cases. The only way golden files change:
review the diff like code. Tolerances are kept from the existing file (or the defaults below)."""
from __future__ import annotations

import json
from pathlib import Path

from jointopt.case import load_case
from jointopt.compare import run_compare

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TOL = {"segments": 1, "reached": 2, "dwell_positions": 6}
#: coverage-radius tolerance (mm) per method: the RRT's paths vary across platforms, the baselines are exact
CELL_TOL = {"ring": 0.5, "linear": 0.5, "rrt": 4.0}


def main() -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        res = run_compare(load_case(ROOT / "cases" / "gyn1.yaml"), ["ring", "linear", "rrt"], Path(tmp))
    _write_counts(res["plans"]["rrt"])
    _write_table(res)


def _write_counts(plan) -> None:
    path = ROOT / "tests" / "golden" / "gyn1_rrt.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    st = plan["stats"]
    rrt = {k: {"value": st[k], "tolerance": old.get("rrt", {}).get(k, {}).get("tolerance", t)}
           for k, t in DEFAULT_TOL.items()}
    doc = {"rrt": rrt, "note": "written by scripts/update_golden.py; tolerances: seed-to-seed and platform "
                               "variation of the RRT"}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}: {json.dumps(rrt)}")


def _write_table(res) -> None:
    path = ROOT / "tests" / "golden" / "gyn1_compare.json"
    header = res["header"]
    cells = {}
    for r in res["table_rows"]:
        if r[0] in ("dwell positions", "channels"):
            continue
        cells[f"{r[0]}|{r[1]}"] = {m: {"value": None if r[header.index(m)] == "N/A" else float(r[header.index(m)]),
                                       "tolerance": CELL_TOL.get(m, 2.0)} for m in header[2:]}
    doc = {"cells": cells, "note": "gyn1 `jointopt compare` Table I (mm); written by scripts/update_golden.py; "
                                   "tolerances per method in CELL_TOL"}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
