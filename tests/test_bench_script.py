"""scripts/bench.py --against: old and new code side by side in fresh subprocesses (on a small phantom)."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jointopt.case import load_case
from jointopt.testing import phantoms

from conftest import ROOT

BENCH = ROOT / "scripts" / "bench.py"
DRIVER = ROOT / "scripts" / "_bench_driver.py"


def _bench_module():
    spec = importlib.util.spec_from_file_location("_bench_under_test", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _has_git() -> bool:
    r = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "HEAD^{commit}"], capture_output=True)
    return r.returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _has_git(), reason="needs the git repository (git archive HEAD)")
def test_against_head_measures_both_sides(tmp_path):
    case = phantoms.write_narrow_case(tmp_path / "case")
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, str(BENCH), "--against", "HEAD", "--case", str(case), "--method", "rrt",
                        "--cores", "1", "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=170)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "old/new" in r.stdout and "total (load + solve)" in r.stdout
    res = json.loads(out.read_text())
    runs = res["runs"]
    assert sorted(x["side"] for x in runs) == ["new", "old"]
    old = next(x for x in runs if x["side"] == "old")
    new = next(x for x in runs if x["side"] == "new")
    assert Path(new["jointopt_file"]).resolve().is_relative_to(ROOT.resolve())
    assert not Path(old["jointopt_file"]).resolve().is_relative_to(ROOT.resolve())  # the archived tree's
    assert old["tree"] != new["tree"]
    for x in runs:
        assert x["timings_s"]["dose"] > 0 and x["metrics"]["dose_points_total"] > 0
        assert {k: x["metrics"][k] for k in ("status", "channels")} == {"status": "ok", "channels": 2}
    stages = res["summary"]["rrt"]["base"]["stages"]
    for name in ("load_case", "dose", "solve (wall)", "total (load + solve)"):
        ratio = stages[name]["old_over_new"]
        assert ratio is not None and math.isfinite(ratio) and ratio > 0, (name, stages[name])
    assert res["threads"]["JOINTOPT_DOSE_THREADS"] == "1"
    # both trees' kernels compiled before any timed run (the archived tree's numba cache starts cold)
    assert {s: (w["how"], w["ok"]) for s, w in res["warm_up"].items()} == {
        "old": ("jointopt.warmup", True), "new": ("jointopt.warmup", True)}
    assert "numba warm-up (untimed): old jointopt.warmup" in r.stdout


def test_driver_refuses_a_jointopt_from_another_tree(tmp_path):
    """PYTHONPATH points at the real package, --tree at a directory without one: the driver must not measure."""
    empty = tmp_path / "tree"
    (empty / "jointopt").mkdir(parents=True)  # a namespace-like directory with no code: never the real package
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(DRIVER), "--tree", str(empty), "--case", "x.yaml", "--method", "rrt"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    assert "not from" in r.stderr and "BENCH_RESULT" not in r.stdout


def test_scaled_case_scales_meshes_and_entry_about_the_implant_centroid(tmp_path):
    src = phantoms.write_narrow_case(tmp_path / "case")
    scaled = _bench_module().write_scaled_case(src, 1.5, tmp_path / "scaled")
    a, b = load_case(src), load_case(scaled)
    m0, m1 = a.implant.to_trimesh(), b.implant.to_trimesh()
    assert m1.volume == pytest.approx(1.5 ** 3 * m0.volume, rel=1e-4)
    c = m0.center_mass
    np.testing.assert_allclose(m1.center_mass, c, atol=1e-3)  # the fixed point of the scaling
    for s0, s1 in zip(a.targets + a.oars, b.targets + b.oars):
        assert s1.name == s0.name
        assert s1.mesh.to_trimesh().volume == pytest.approx(1.5 ** 3 * s0.mesh.to_trimesh().volume, rel=1e-4)
    np.testing.assert_allclose(b.entry.center_mm, c + 1.5 * (np.asarray(a.entry.center_mm) - c), atol=1e-4)
    assert b.entry.radius_mm == a.entry.radius_mm


def test_warm_up_compiles_a_tree_without_the_warmup_module_by_an_untimed_run(tmp_path):
    """A revision older than jointopt.warmup that uses numba gets one untimed run of the first measurement; one
    without numba gets nothing."""
    bench = _bench_module()
    tree = tmp_path / "tree"
    (tree / "jointopt").mkdir(parents=True)
    (tree / "jointopt" / "__init__.py").write_text("")
    driver = tmp_path / "driver.py"
    log = tmp_path / "ran.txt"
    driver.write_text("import json, sys\n"
                      f"open({str(log)!r}, 'a').write(' '.join(sys.argv[1:]) + '\\n')\n"
                      "tree = sys.argv[sys.argv.index('--tree') + 1]\n"
                      "print('BENCH_RESULT ' + json.dumps({'jointopt_file': tree + '/jointopt/__init__.py'}))\n")
    env = dict(os.environ)
    none = bench.warm_up(tree, env, driver, ["--case", "c.yaml", "--method", "rrt"], None)
    assert none["how"] == "none (no numba)" and not log.exists()
    (tree / "jointopt" / "k.py").write_text("import numba\n")
    ran = bench.warm_up(tree, env, driver, ["--case", "c.yaml", "--method", "rrt"], None)
    assert (ran["how"], ran["ok"]) == ("untimed run", True)
    assert log.read_text().split() == ["--tree", str(tree), "--case", "c.yaml", "--method", "rrt"]
