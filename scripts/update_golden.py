#!/usr/bin/env python
"""Rewrite tests/golden/*.json from fresh runs of the bundled cases. The only way golden files change:
review the diff like code. Tolerances are kept from the existing file (or the defaults below)."""
from __future__ import annotations

import json
from pathlib import Path

from jointopt.case import load_case
from jointopt.pipeline import solve

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_TOL = {"segments": 1, "reached": 2, "dwell_positions": 6}


def main() -> None:
    path = ROOT / "tests" / "golden" / "gyn1_rrt.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    plan, _ = solve(load_case(ROOT / "cases" / "gyn1.yaml"), method="rrt")
    st = plan["stats"]
    rrt = {k: {"value": st[k], "tolerance": old.get("rrt", {}).get(k, {}).get("tolerance", t)}
           for k, t in DEFAULT_TOL.items()}
    doc = {"rrt": rrt, "note": "written by scripts/update_golden.py; tolerances: seed-to-seed and platform "
                               "variation of the RRT"}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {path}: {json.dumps(rrt)}")


if __name__ == "__main__":
    main()
