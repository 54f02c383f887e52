#!/usr/bin/env python
"""Per-stage wall time of `jointopt solve`: one run against the speed targets, or old code vs new side by side.

Targets (2 cores): whole `--method rrt` solve < 20 s; median RRT time per channel < 0.5 s; whole
`--method optimized` (the default) solve < 180 s; a robust solve (`--robust`: the case with a `robust:` block
of 2 mm / 3 deg, 24 scenarios, 200 evaluation samples) at most 3x the nominal one, measured side by side in
this process (nominal, robust, nominal, robust ... `--robust-repeat` times; the ratio of the medians):
    python scripts/bench.py --robust --method optimized [--case cases/gyn1.yaml]
an IC/IS solve (`--icis`: `optimized` on the clinical-like cervix phantom with four template needles,
jointopt.testing.cervix's cervix_icis_bilateral, written to a temporary directory) < 60 s with >= 500 needle
candidates (issue 28):
    python scripts/bench.py --icis

Single run (this tree, in this process):
    python scripts/bench.py [--method rrt] [--case cases/gyn1.yaml] [--dose]

Side by side (issue 14): the working tree as it is on disk against git revision REV, read with
`git archive REV` into a temporary directory (the repository is not touched). Every measurement is a fresh
`python scripts/_bench_driver.py` with PYTHONPATH and cwd set to its tree (the driver checks that jointopt
really comes from there), alternating old, new, old, new ...; prints per-stage medians and old/new ratios:
    python scripts/bench.py --against 67adafd --method rrt [--repeat 3] [--scale 1.5] [--json out.json]
        [--cores 1] [--env NAME=VALUE ...] [--dose [--dose-quick]]
Both sides get the same environment: this process's, plus --env, plus --cores N (JOINTOPT_DOSE_THREADS and the
BLAS/OpenMP thread variables set to N; without it the thread settings are left as they are). --scale S also
plans the case scaled by S about the implant's centroid (meshes and entry centre scaled, entry radius kept) on
both sides and prints the dose stage's growth next to the growth in dose points. Before the timed runs, each
tree's numba kernels are compiled into its own cache, untimed (`python -m jointopt.warmup` where the tree has
it, else one untimed run where it uses numba): the archived tree's cache always starts cold, and its first run
would otherwise pay the compilation inside its stages.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGETS = {"rrt": {"total_s": 20.0, "median_channel_s": 0.5}, "optimized": {"total_s": 180.0}, "robust_ratio": 3.0,
           "icis": {"total_s": 60.0, "needle_candidates": 500}}
DRIVER = Path(__file__).resolve().with_name("_bench_driver.py")
THREAD_VARS = ("JOINTOPT_DOSE_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "BLIS_NUM_THREADS")
SIDES = ("old", "new")
WRONG_TREE = 3  # _bench_driver.py's exit status when jointopt did not come from its tree
POINT_KEYS = ("center_mm", "cervix_mm", "os_mm")  # case points (mm) moved by --scale; directions and radii stay


# ---------------------------------------------------------------------------------------------------- single run
def single_run(args) -> int:
    from jointopt.case import load_case
    from jointopt.pipeline import solve

    ok = True
    for method in args.methods:
        t0 = time.perf_counter()
        case = load_case(args.case or ROOT / "cases" / "gyn1.yaml")
        t_load = time.perf_counter() - t0
        t1 = time.perf_counter()
        plan, _ = solve(case, method=method)
        total = time.perf_counter() - t1 + t_load
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"case {case.name}, method {method}")
        print(f"{'stage':<14}{'wall s':>10}")
        print(f"{'load_case':<14}{t_load:>10.2f}")
        for k, v in plan.timings_s.items():  # (this tree's solve: a Plan record)
            print(f"{k:<14}{v:>10.2f}")
        per = [p.time_s for p in plan.planner]
        solved = [p.time_s for p in plan.planner if p.status == "exact_solution"]
        med = statistics.median(solved) if solved else float("nan")
        print(f"{'total':<14}{total:>10.2f}")
        if per:
            print(f"RRT per segment: median {statistics.median(per):.3f} s over {len(per)}; "
                  f"median over solved {med:.3f} s; max {max(per):.2f} s")
        print(f"peak memory (process max RSS): {rss_mb:.0f} MiB")
        for name, val in (("total_s", total), ("median_channel_s", med)):
            lim = TARGETS.get(method, {}).get(name)
            if lim is None:
                continue
            ok &= val <= lim
            print(f"target {name}: {val:.2f} <= {lim} {'ok' if val <= lim else 'MISSED'}")
    if args.robust:
        ok &= robust_ratio(args)
    if args.icis:
        ok &= icis_run()
    if args.dose:
        sys.path.insert(0, str(ROOT / "scripts"))
        from bench_dose import bench_dose_matrix

        bench_dose_matrix(quick=args.dose_quick)
    return 0 if ok else 1


def icis_run() -> bool:
    """`optimized` on the cervix_icis_bilateral phantom: the whole solve's time and the needle candidates."""
    from jointopt.case import load_case
    from jointopt.pipeline import solve
    from jointopt.testing.cervix import write_cervix_case

    with tempfile.TemporaryDirectory() as tmp:
        case = load_case(write_cervix_case(tmp, "cervix_icis_bilateral"))
        t0 = time.perf_counter()
        plan, _ = solve(case, method="optimized")
        total = time.perf_counter() - t0
    n = plan.selection.detail.get("needle_candidates", 0)
    print(f"case {case.name}, method optimized (IC/IS)")
    for k, v in plan.timings_s.items():
        print(f"{k:<18}{v:>10.2f}")
    print(f"needles written {sum(c.kind == 'needle' for c in plan.channels)}, HR-CTV V100 "
          f"{plan.dose.targets['hr_ctv'].V100:.1f} %")
    ok = True
    for name, val, good in (("total_s", total, total <= TARGETS["icis"]["total_s"]),
                            ("needle_candidates", n, n >= TARGETS["icis"]["needle_candidates"])):
        ok &= good
        rel = "<=" if name == "total_s" else ">="
        print(f"target icis {name}: {val:.2f} {rel} {TARGETS['icis'][name]} {'ok' if good else 'MISSED'}")
    return ok


def robust_ratio(args) -> bool:
    """The robust solve against the nominal one on the same case, alternating (issue 29's target)."""
    from dataclasses import replace

    from jointopt.case import RobustSpec, load_case
    from jointopt.pipeline import solve

    ok = True
    case = load_case(args.case or ROOT / "cases" / "gyn1.yaml")
    robust = replace(case, spec=case.spec.model_copy(update={"robust": case.spec.robust or RobustSpec()}))
    nominal = replace(case, spec=case.spec.model_copy(update={"robust": None}))
    for method in args.methods:
        times: dict[str, list[float]] = {"nominal": [], "robust": []}
        for _ in range(args.robust_repeat):
            for name, c in (("nominal", nominal), ("robust", robust)):
                t0 = time.perf_counter()
                plan, _ = solve(c, method=method)
                times[name].append(time.perf_counter() - t0)
                if name == "robust" and plan.robustness is not None and plan.robustness.evaluation is not None:
                    ev = plan.robustness.evaluation
                    print(f"robust {method}: within every limit in {100 * ev.within:.1f} % of {ev.samples} "
                          f"displacements; robustness stage {plan.timings_s.get('robustness', float('nan')):.1f} s")
        med = {k: statistics.median(v) for k, v in times.items()}
        ratio = med["robust"] / med["nominal"]
        lim = TARGETS["robust_ratio"]
        ok &= ratio <= lim
        print(f"case {case.name}, method {method}: nominal {med['nominal']:.1f} s, robust {med['robust']:.1f} s "
              f"(medians of {args.robust_repeat}); target robust / nominal: {ratio:.2f} <= {lim} "
              f"{'ok' if ratio <= lim else 'MISSED'}")
    return ok


# ------------------------------------------------------------------------------------------------ side by side
def archive_revision(rev: str, dest: Path) -> str:
    """Extract ``git archive REV`` into ``dest`` (read-only use of the repository); returns the commit id."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"], check=True,
                         capture_output=True, text=True).stdout.strip()
    dest.mkdir(parents=True)
    git = subprocess.Popen(["git", "-C", str(ROOT), "archive", sha], stdout=subprocess.PIPE)
    tar = subprocess.run(["tar", "-x", "-C", str(dest)], stdin=git.stdout)
    git.stdout.close()
    if git.wait() != 0 or tar.returncode != 0:
        raise SystemExit(f"bench: git archive {rev} | tar -x failed")
    return sha


def side_env(tree: Path, args) -> dict:
    """The environment of one side's subprocess: ours, same thread settings for both, PYTHONPATH=tree."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["PYTHONHASHSEED"] = "0"
    if args.cores is not None:
        env.update({k: str(args.cores) for k in THREAD_VARS})
    for kv in args.env:
        k, _, v = kv.partition("=")
        env[k] = v
    env["PYTHONPATH"] = str(tree)
    return env


def _transform_points(node, c, s: float) -> None:
    if isinstance(node, dict):
        for k, v in node.items():
            if k in POINT_KEYS and isinstance(v, list) and len(v) == 3:
                node[k] = [float(ci + s * (vi - ci)) for vi, ci in zip(v, c)]
            else:
                _transform_points(v, c, s)
    elif isinstance(node, list):
        for v in node:
            _transform_points(v, c, s)


def write_scaled_case(src: Path, scale: float, out_dir: Path) -> Path:
    """Copy of case ``src`` scaled by ``scale`` about the implant's centroid: every mesh scaled (written to
    ``out_dir``), the entry centre (and the ring's cervix / tandem's os if given) moved the same way; radii,
    grids and limits are kept. Returns the new YAML path."""
    import numpy as np
    import trimesh
    import yaml

    doc = yaml.safe_load(src.read_text())
    implant = trimesh.load_mesh(src.parent / doc["implant"]["mesh"])  # processed: STL vertices merged
    c = np.asarray(implant.center_mass if implant.is_volume else implant.centroid, dtype=float)
    T = np.eye(4)
    T[:3, :3] *= scale
    T[:3, 3] = c - scale * c
    mesh_dir = out_dir / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}

    def scaled(rel: str) -> str:
        if rel not in written:
            m = trimesh.load_mesh(src.parent / rel, process=False)
            m.apply_transform(T)
            name = f"meshes/{len(written):02d}_{Path(rel).name}"
            m.export(out_dir / name)
            written[rel] = name
        return written[rel]

    def walk(node) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "mesh" and isinstance(v, str):
                    node[k] = scaled(v)
                elif k == "voids" and isinstance(v, list):
                    node[k] = [scaled(p) for p in v]
                else:
                    walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    _transform_points(doc, c, scale)
    doc["description"] = f"{src.name} scaled by {scale} about the implant centroid {np.round(c, 3).tolist()} mm " \
                         f"(scripts/bench.py --scale)"
    path = out_dir / f"{src.stem}_x{scale:g}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run_driver(driver: Path, tree: Path, env: dict, extra: list[str]) -> dict:
    """One fresh ``python driver`` in ``tree``: its BENCH_RESULT line as a dict, or ``{"error": ...}`` when the
    run failed (the working tree may be mid-edit; the other measurements are kept). Aborts when the run's
    jointopt did not come from ``tree``."""
    cmd = [sys.executable, str(driver), "--tree", str(tree), *extra]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("BENCH_RESULT ")]
    if p.returncode != 0 or len(lines) != 1:
        tail = "\n".join((p.stderr or p.stdout).strip().splitlines()[-15:])
        msg = f"bench: {' '.join(cmd)} (cwd {tree}) failed with status {p.returncode}:\n{tail}"
        if p.returncode == WRONG_TREE:
            raise SystemExit(msg)
        return {"error": msg, "process_wall_s": wall}
    res = json.loads(lines[0][len("BENCH_RESULT "):])
    if not Path(res["jointopt_file"]).resolve().is_relative_to(tree.resolve()):
        raise SystemExit(f"bench: the {tree} run imported jointopt from {res['jointopt_file']}")
    res["process_wall_s"] = wall
    return res


def _uses_numba(tree: Path) -> bool:
    return any("numba" in f.read_text(errors="replace") for f in (tree / "jointopt").rglob("*.py"))


def warm_up(tree: Path, env: dict, driver: Path, first_run: list[str], cores: int | None) -> dict:
    """Before any timed run, compile ``tree``'s numba kernels into its own cache, so that neither side pays
    compilation inside a timed stage (an archived tree's cache is always cold; the working tree's usually warm).
    ``python -m jointopt.warmup`` where the tree has it; otherwise, where the tree uses numba, one untimed run of
    the first measurement; otherwise nothing. Returns what was done and its wall time."""
    t0 = time.perf_counter()
    if (tree / "jointopt" / "warmup.py").is_file():
        how = "jointopt.warmup"
        p = subprocess.run([sys.executable, "-m", "jointopt.warmup", "--processes", str(max(1, min(2, cores or 2)))],
                           cwd=tree, env=env, capture_output=True, text=True)
        ok = p.returncode == 0
    elif _uses_numba(tree):
        how = "untimed run"
        ok = "error" not in run_driver(driver, tree, env, first_run)
    else:
        return {"how": "none (no numba)", "wall_s": 0.0, "ok": True}
    return {"how": how, "wall_s": time.perf_counter() - t0, "ok": ok}


def _ratio(old, new):
    if old is None or new is None or not (old > 0 and new > 0) or not math.isfinite(old / new):
        return None
    return old / new


def _median(vals):
    vals = [v for v in vals if v is not None]
    return statistics.median(vals) if vals else None


def stage_rows(runs: list[dict]) -> dict[str, dict]:
    """Per stage: the old and new medians and old/new (``load_case``, the solve's stages, solve, total)."""
    by = {s: [r for r in runs if r["side"] == s and "error" not in r] for s in SIDES}
    names = []
    for s in ("new", "old"):
        for r in by[s]:
            names += [k for k in r["timings_s"] if k not in names]
    rows = {}
    for label, get in ([("load_case", lambda r: r["load_s"])]
                       + [(k, (lambda r, k=k: r["timings_s"].get(k))) for k in names]
                       + [("solve (wall)", lambda r: r["solve_s"]), ("total (load + solve)", lambda r: r["total_s"]),
                          ("import jointopt", lambda r: r["import_s"]),
                          ("process (incl. start-up)", lambda r: r["process_wall_s"]),
                          ("peak RSS MiB (not s)", lambda r: r.get("max_rss_mib"))]):
        o, n = (_median([get(r) for r in by[s]]) for s in SIDES)
        rows[label] = {"old_s": o, "new_s": n, "old_over_new": _ratio(o, n),
                       "n_old": len(by["old"]), "n_new": len(by["new"])}
    return rows


def _fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def print_stage_table(title: str, rows: dict, repeat: int) -> None:
    what = f"median of {repeat}" if repeat > 1 else "one run"
    print(f"\n{title}  (wall s, {what} each side; old/new > 1: the new code is faster)")
    w = max(28, max(len(k) for k in rows) + 2)
    print(f"{'stage':<{w}}{'old s':>10}{'new s':>10}{'old/new':>10}")
    for k, r in rows.items():
        if k == "import jointopt":
            print("-" * (w + 30))
        print(f"{k:<{w}}{_fmt(r['old_s']):>10}{_fmt(r['new_s']):>10}{_fmt(r['old_over_new'], '.2f'):>10}")


def metric_rows(old: dict, new: dict) -> list[tuple[str, object, object]]:
    rows = [(k, old.get(k), new.get(k)) for k in ("status", "channels", "dwell_positions", "dose_points_total",
                                                  "total_dwell_time_s")]
    for grp, keys in (("targets", ("V100", "D90")), ("oars", ("D2cc",))):
        for name in sorted(set(old.get(grp, {})) | set(new.get(grp, {}))):
            for k in keys:
                rows.append((f"{name} {k}", old.get(grp, {}).get(name, {}).get(k),
                             new.get(grp, {}).get(name, {}).get(k)))
    return rows


def _same(a, b, rel: float = 1e-6) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=rel, abs_tol=rel)
    return a == b


def print_metric_table(rows) -> None:
    def f(v):
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    print(f"{'plan metric':<28}{'old':>12}{'new':>12}")
    for k, o, n in rows:
        print(f"{k:<28}{f(o):>12}{f(n):>12}{'' if o is None or n is None or _same(o, n) else '   (differs)'}")


def scale_summary(runs: list[dict], scale: float) -> dict:
    """Per side: dose stage and total scaled/unscaled (medians) and the growth in dose points."""
    out = {}
    for s in SIDES:
        base = [r for r in runs if r["side"] == s and r["variant"] == "base" and "error" not in r]
        big = [r for r in runs if r["side"] == s and r["variant"] == "scaled" and "error" not in r]
        d0, d1 = (_median([r["timings_s"].get("dose") for r in rs]) for rs in (base, big))
        t0, t1 = (_median([r["total_s"] for r in rs]) for rs in (base, big))
        p0, p1 = (rs[0]["metrics"]["dose_points_total"] if rs else None for rs in (base, big))
        out[s] = {"scale": scale, "dose_base_s": d0, "dose_scaled_s": d1, "dose_growth": _ratio(d1, d0),
                  "total_growth": _ratio(t1, t0), "dose_points_base": p0, "dose_points_scaled": p1,
                  "points_growth": _ratio(p1, p0) if p0 else None}
    return out


def print_scale_table(sc: dict) -> None:
    print(f"\nscaled x{sc['old']['scale']:g} vs unscaled (medians; the dose stage should grow no faster than the "
          f"dose points)")
    print(f"{'side':<6}{'dose s':>10}{'dose s x':>10}{'dose growth':>13}{'points':>10}{'points x':>10}"
          f"{'pt growth':>11}{'total growth':>14}")
    for s in SIDES:
        r = sc[s]
        print(f"{s:<6}{_fmt(r['dose_base_s']):>10}{_fmt(r['dose_scaled_s']):>10}{_fmt(r['dose_growth']):>13}"
              f"{_fmt(r['dose_points_base'], 'd'):>10}{_fmt(r['dose_points_scaled'], 'd'):>10}"
              f"{_fmt(r['points_growth']):>11}"
              f"{_fmt(r['total_growth']):>14}")


def dose_kernel_rows(runs: list[dict]) -> dict:
    """Per bench_dose measurement (seconds and pairs/s): old and new medians and the speed-up of the new code
    (old/new for times, new/old for rates)."""
    rows = {}
    for k in [k for k in runs[-1]["dose_bench"] if k.endswith("_s")]:
        o, n = (_median([r["dose_bench"].get(k) for r in runs if r["side"] == s]) for s in SIDES)
        rows[k] = {"old": o, "new": n, "speedup": _ratio(n, o) if "pairs_per" in k else _ratio(o, n)}
    return rows


def against(args) -> int:
    tmp = Path(tempfile.mkdtemp(prefix="jointopt-bench-"))
    try:
        old_tree = tmp / "old"
        sha = archive_revision(args.against, old_tree)
        trees = {"old": old_tree, "new": ROOT}
        driver = tmp / "driver" / DRIVER.name  # one copy of the driver for both sides, outside both trees
        driver.parent.mkdir()
        shutil.copy2(DRIVER, driver)
        for t in trees.values():  # byte-compile up front: no side pays compilation inside a timed stage
            subprocess.run([sys.executable, "-m", "compileall", "-q", "-j", "0", str(t / "jointopt")],
                           capture_output=True)
        envs = {s: side_env(t, args) for s, t in trees.items()}
        cases = {"base": {s: Path(args.case).resolve() if args.case else t / "cases" / "gyn1.yaml"
                          for s, t in trees.items()}}
        if args.case is None and cases["base"]["old"].read_bytes() != cases["base"]["new"].read_bytes():
            print("note: cases/gyn1.yaml differs between the two trees; each side plans its own")
        if args.scale is not None:
            scaled = write_scaled_case(cases["base"]["new"], args.scale, tmp / "scaled")
            cases["scaled"] = {s: scaled for s in SIDES}
        print(f"old: {args.against} = {sha[:12]} (git archive in {old_tree}); new: working tree {ROOT}")
        print("threads: " + ", ".join(f"{k}={envs['new'].get(k, 'unset')}" for k in THREAD_VARS)
              + f"; cpus {os.cpu_count()}; load avg {os.getloadavg()[0]:.2f}")
        plan = [(rep, m, v, s) for rep in range(args.repeat) for m in args.methods for v in cases for s in SIDES]
        warm = {s: warm_up(trees[s], envs[s], driver, ["--case", str(cases["base"][s]), "--method", args.methods[0]],
                           args.cores) for s in SIDES}
        print("numba warm-up (untimed): " + "; ".join(
            f"{s} {w['how']} {w['wall_s']:.1f} s{'' if w['ok'] else ' (FAILED: its first run may compile)'}"
            for s, w in warm.items()), flush=True)
        runs = []
        for i, (rep, m, v, s) in enumerate(plan, 1):
            extra = ["--case", str(cases[v][s]), "--method", m]
            r = run_driver(driver, trees[s], envs[s], extra)
            r.update(side=s, method=m, variant=v, repeat=rep)
            runs.append(r)
            if "error" in r:
                print(f"[{i}/{len(plan)}] {m:<9} {v:<6} {s}: FAILED (left out)\n{r['error']}", flush=True)
                continue
            print(f"[{i}/{len(plan)}] {m:<9} {v:<6} {s}: load {r['load_s']:.2f} s, solve {r['solve_s']:.2f} s, "
                  f"dose {_fmt(r['timings_s'].get('dose'))} s, status {r['metrics']['status']}", flush=True)
        dose_runs = []
        if args.dose:
            for rep in range(args.repeat):
                for s in SIDES:
                    r = run_driver(driver, trees[s], envs[s], ["--dose-bench", str(ROOT / "scripts" / "bench_dose.py"),
                                                                    *(["--quick"] if args.dose_quick else [])])
                    r.update(side=s, repeat=rep)
                    dose_runs.append(r)
                    if "error" in r:
                        print(f"dose benchmark {s}: FAILED (left out)\n{r['error']}", flush=True)
        summary: dict = {}
        for m in args.methods:
            summary[m] = {}
            for v in cases:
                rs = [r for r in runs if r["method"] == m and r["variant"] == v]
                rows = stage_rows(rs)
                first = {s: next((r["metrics"] for r in rs if r["side"] == s and "error" not in r), {})
                         for s in SIDES}
                summary[m][v] = {"stages": rows, "metrics": first}
                label = f"x{args.scale:g}" if v == "scaled" else "unscaled"
                print_stage_table(f"== method {m}, {label} case {cases[v]['new'].name} ==", rows, args.repeat)
                print_metric_table(metric_rows(first["old"], first["new"]))
            if args.scale is not None:
                summary[m]["scale"] = scale_summary([r for r in runs if r["method"] == m], args.scale)
                print_scale_table(summary[m]["scale"])
        if any("error" not in r for r in dose_runs):
            summary["dose_kernel"] = dose_kernel_rows([r for r in dose_runs if "error" not in r])
            print(f"\nTG-43 kernel (scripts/bench_dose.py, {'quick' if args.dose_quick else 'full'}; ratio > 1: "
                  f"the new code is faster)")
            print(f"{'measurement (s, or M pairs/s)':<44}{'old':>10}{'new':>10}{'speed-up':>10}")
            for k, r in summary["dose_kernel"].items():
                scale_ = 1e-6 if "pairs_per" in k else 1.0
                o, n = (None if x is None else x * scale_ for x in (r["old"], r["new"]))
                print(f"{k:<44}{_fmt(o, '.3f'):>10}{_fmt(n, '.3f'):>10}{_fmt(r['speedup']):>10}")
        if args.json:
            Path(args.json).write_text(json.dumps(
                {"against": args.against, "old_commit": sha, "new_tree": str(ROOT), "methods": args.methods,
                 "repeat": args.repeat, "scale": args.scale, "cases": {v: {s: str(p) for s, p in c.items()}
                                                                      for v, c in cases.items()},
                 "threads": {k: envs["new"].get(k) for k in THREAD_VARS}, "cpus": os.cpu_count(), "warm_up": warm,
                 "runs": runs, "dose_runs": dose_runs, "summary": summary}, indent=1))
            print(f"\nwrote {args.json}")
        failed = sum("error" in r for r in runs + dose_runs)
        if failed:
            print(f"\n{failed} run(s) FAILED and were left out of the medians (see above)")
        return 1 if failed else 0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--case", default=None, help="case YAML (default: cases/gyn1.yaml of each tree)")
    ap.add_argument("--method", action="append", default=None,
                    help="rrt, optimized, ... (repeatable or comma-separated; default rrt)")
    ap.add_argument("--dose", action="store_true", help="also run the dose-engine benchmark (scripts/bench_dose.py)")
    ap.add_argument("--dose-quick", action="store_true", help="--dose with small sizes only")
    ap.add_argument("--robust", action="store_true",
                    help="also measure a robust solve of the case against its nominal one (target: <= 3x)")
    ap.add_argument("--icis", action="store_true", help="also time an IC/IS solve (cervix phantom, 4 needles)")
    ap.add_argument("--robust-repeat", type=int, default=2, help="--robust: solves of each, alternating")
    ap.add_argument("--against", metavar="REV", help="git revision to measure side by side with the working tree")
    ap.add_argument("--repeat", type=int, default=1, help="runs per side, alternating old, new, old, new ...")
    ap.add_argument("--scale", type=float, default=None, help="also plan the case scaled by S (with --against)")
    ap.add_argument("--json", default=None, metavar="OUT", help="write every measurement to OUT (with --against)")
    ap.add_argument("--cores", type=int, default=None,
                    help="set JOINTOPT_DOSE_THREADS and the BLAS/OpenMP thread variables to N on both sides")
    ap.add_argument("--env", action="append", default=[], metavar="NAME=VALUE",
                    help="extra environment variable for both sides (repeatable)")
    args = ap.parse_args(argv)
    args.methods = [m.strip() for spec in (args.method or ["rrt"]) for m in spec.split(",") if m.strip()]
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    if args.scale is not None and not (args.scale > 0 and math.isfinite(args.scale)):
        ap.error("--scale must be a positive number")
    if args.cores is not None and args.cores < 1:
        ap.error("--cores must be at least 1")
    if any("=" not in kv or not kv.partition("=")[0] for kv in args.env):
        ap.error("--env takes NAME=VALUE")
    if args.against is not None and args.robust:
        ap.error("--robust is a single-run measurement (without --against)")
    if args.against is None:
        for opt, val in (("--scale", args.scale), ("--json", args.json), ("--env", args.env or None),
                         ("--repeat", None if args.repeat == 1 else args.repeat)):
            if val is not None:
                ap.error(f"{opt} needs --against")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.against is None:
        if args.cores is not None:  # before numpy / the dose engine is imported
            os.environ.update({k: str(args.cores) for k in THREAD_VARS})
        return single_run(args)
    return against(args)


if __name__ == "__main__":
    sys.exit(main())
