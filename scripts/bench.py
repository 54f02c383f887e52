#!/usr/bin/env python
"""Per-stage wall time and peak memory of `jointopt solve` on gyn1, against the speed targets.

Targets (2 cores): whole `--method rrt` solve < 20 s; median RRT time per channel < 0.5 s; whole
`--method optimized` (the default) solve < 180 s.
Usage: python scripts/bench.py [--method rrt] [--case cases/gyn1.yaml] [--no-dose]
"""
from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGETS = {"rrt": {"total_s": 20.0, "median_channel_s": 0.5}, "optimized": {"total_s": 180.0}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default=str(ROOT / "cases" / "gyn1.yaml"))
    ap.add_argument("--method", default="rrt")
    ap.add_argument("--dose", action="store_true", help="also run the dose-engine benchmark")
    args = ap.parse_args()
    from jointopt.case import load_case
    from jointopt.pipeline import solve

    t0 = time.perf_counter()
    case = load_case(args.case)
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    plan, _ = solve(case, method=args.method)
    total = time.perf_counter() - t1 + t_load
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"case {case.name}, method {args.method}")
    print(f"{'stage':<14}{'wall s':>10}")
    print(f"{'load_case':<14}{t_load:>10.2f}")
    for k, v in plan["timings_s"].items():
        print(f"{k:<14}{v:>10.2f}")
    per = [p["time_s"] for p in plan["planner"]]
    solved = [p["time_s"] for p in plan["planner"] if p["status"] == "exact_solution"]
    med = statistics.median(solved) if solved else float("nan")
    print(f"{'total':<14}{total:>10.2f}")
    print(f"RRT per segment: median {statistics.median(per):.3f} s over {len(per)}; "
          f"median over solved {med:.3f} s; max {max(per):.2f} s")
    print(f"peak memory (process max RSS): {rss_mb:.0f} MiB")
    ok = True
    tg = TARGETS.get(args.method)
    if tg:
        for name, val in (("total_s", total), ("median_channel_s", med)):
            if name not in tg:
                continue
            lim = tg[name]
            flag = "ok" if val <= lim else "MISSED"
            ok &= val <= lim
            print(f"target {name}: {val:.2f} <= {lim} {flag}")
    if args.dose:
        sys.path.insert(0, str(ROOT / "scripts"))
        from bench_dose import bench_dose_matrix

        bench_dose_matrix()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
