"""Shared fixtures: the bundled case, small synthetic cases written on the fly, hypothesis profile."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

if os.environ.get("PYTEST_XDIST_WORKER"):  # one core per worker: no oversubscription by BLAS or the dose kernel
    for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "JOINTOPT_DOSE_THREADS",
                 "JOINTOPT_WORKERS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest
import trimesh
import yaml
from hypothesis import settings

ROOT = Path(__file__).resolve().parents[1]
GYN1 = ROOT / "cases" / "gyn1.yaml"

settings.register_profile("ci", max_examples=60, deadline=None, derandomize=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def box_mesh(extents, center) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(center)
    return m


def write_case(tmp: Path, *, implant: trimesh.Trimesh, targets: dict, oars: dict | None = None,
               voids: list | None = None, entry=None, overrides: dict | None = None, name="boxcase") -> Path:
    """Write a case directory (STL + YAML) and return the YAML path. ``overrides`` update the YAML dict."""
    d = tmp / name
    d.mkdir(parents=True, exist_ok=True)
    implant.export(d / "implant.stl")
    doc = {
        "name": name,
        "implant": {"mesh": f"{name}/implant.stl", "voids": []},
        "entry": entry or {"center_mm": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, -1.0], "radius_mm": 8.0},
        "targets": [], "oars": [],
        "channel": {"diameter_mm": 2.5, "min_bend_radius_mm": 10, "max_entry_angle_deg": 30, "wall_mm": 1.0},
        "dwell": {"step_mm": 5.0, "source": "GammaMedPlus-HDR", "air_kerma_strength_U": 40700},
        "planner": {"seed": 0},
    }
    for i, v in enumerate(voids or []):
        v.export(d / f"void{i}.stl")
        doc["implant"]["voids"].append(f"{name}/void{i}.stl")
    for tname, (mesh, rx) in targets.items():
        mesh.export(d / f"{tname}.stl")
        doc["targets"].append({"name": tname, "mesh": f"{name}/{tname}.stl", "prescription_gy": rx})
    for oname, (mesh, lim) in (oars or {}).items():
        mesh.export(d / f"{oname}.stl")
        doc["oars"].append({"name": oname, "mesh": f"{name}/{oname}.stl", "d2cc_limit_gy": lim})
    for key, val in (overrides or {}).items():
        node = doc
        parts = key.split(".")
        for p in parts[:-1]:
            node = node[p]
        if val is _DELETE:
            node.pop(parts[-1], None)
        else:
            node[parts[-1]] = val
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


_DELETE = object()


def split_edges(mesh: trimesh.Trimesh, frac: float = 1e-5, *, dent_mm: float = 0.0) -> trimesh.Trimesh:
    """Split every edge of a matching (no two in one face) at ``frac`` of its length, splitting both faces, the
    new vertex moved ``dent_mm`` inwards: needle triangles (smallest angle ~1e-3 deg) on a watertight surface
    within ``dent_mm`` of the original, what booleans leave (with a dent, their normals point anywhere)."""
    V = list(np.asarray(mesh.vertices, dtype=float))
    F = [list(map(int, f)) for f in mesh.faces]
    vn = np.asarray(mesh.vertex_normals)
    half = {(f[k], f[(k + 1) % 3]): i for i, f in enumerate(F) for k in range(3)}
    used: set[int] = set()
    for (a, b), fi in list(half.items()):
        gi = half[(b, a)]
        if a > b or fi in used or gi in used:
            continue
        used.update((fi, gi))
        n = vn[a] + vn[b]
        V.append(V[a] + frac * (V[b] - V[a]) - dent_mm * n / max(np.linalg.norm(n), 1e-12))
        p = len(V) - 1
        c = next(x for x in F[fi] if x not in (a, b))
        d = next(x for x in F[gi] if x not in (a, b))
        F[fi], F[gi] = [a, p, c], [b, p, d]
        F += [[p, b, c], [p, a, d]]
    return trimesh.Trimesh(np.array(V), np.array(F), process=False)


def run_cli(*args, cwd=None) -> subprocess.CompletedProcess:
    """``jointopt ARGS`` through the console script's own entry point (:func:`jointopt.cli.main`: its exit codes
    and its bad-input safety net) in this process, stdout and stderr captured: the command's code without a new
    interpreter's ~1.6 s of imports. An exception that escapes ``main`` fails the calling test with its
    traceback (a user would have seen one). Each module that checks the command keeps at least one real
    subprocess (``[sys.executable, "-m", "jointopt.cli", ...]``), as a user runs it."""
    import contextlib
    import io

    from jointopt import cli

    out, err = io.StringIO(), io.StringIO()
    argv, here = sys.argv, os.getcwd()
    code = 0
    try:
        sys.argv = ["jointopt", *map(str, args)]
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                cli.main()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = argv
        os.chdir(here)
    return subprocess.CompletedProcess(["jointopt", *map(str, args)], code, out.getvalue(), err.getvalue())


@pytest.fixture
def box_case(tmp_path):
    """An open 40 x 40 x 60 mm box implant (base at z = 0) with a small target beside its +x wall."""
    implant = box_mesh([40, 40, 60], [0, 0, 30])
    target = trimesh.creation.icosphere(subdivisions=2, radius=6.0)
    target.apply_translation([20 + 7.5, 0, 40])
    return write_case(tmp_path, implant=implant, targets={"tumor": (target, 7.0)})


@pytest.fixture(scope="module")
def open_box(tmp_path_factory):
    """An open 40 x 40 x 60 mm box implant (base z = 0) with a small target beside its +x wall, and its planning
    environment (the planner and refinement conformance cases)."""
    from jointopt.case import load_case
    from jointopt.channels import build_environment

    tmp = tmp_path_factory.mktemp("open_box")
    target = box_mesh([5, 10, 10], [25, 0, 40])
    case = load_case(write_case(tmp, implant=box_mesh([40, 40, 60], [0, 0, 30]), targets={"t": (target, 7.0)}))
    return case, build_environment(case, np.random.default_rng(0))


@pytest.fixture(scope="session")
def gyn1_compare(tmp_path_factory):
    """One `jointopt compare` run of gyn1 (ring, linear, rrt, optimized), shared by the end-to-end tests."""
    from jointopt.case import load_case
    from jointopt.commands.compare import run_compare

    out = tmp_path_factory.mktemp("gyn1_compare")
    return run_compare(load_case(GYN1), ["ring", "linear", "rrt", "optimized"], out), out


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(12345)


#: the slowest modules' CPU seconds (``--durations``, 2026-12-17, this 2-core machine), only to start them first:
#: xdist hands whole groups to the worker that is free, in collection order, so the long ones go first and the
#: short ones fill the gaps at the end (longest-first scheduling); a module missing here just runs later
SLOW_MODULES_S = {"test_needles": 67, "test_clinical_dicom": 61, "test_dicom_import": 58, "test_compare": 55,
                  "test_refine": 48, "test_sweep": 46, "test_icis_gyn1": 33, "test_pipeline": 33,
                  "test_bench_script": 28, "test_refine_parallel": 21, "test_dicom_cli": 18, "test_slicer": 18,
                  "test_verify": 16, "test_select": 16, "test_printable": 14, "test_robustness": 13,
                  "test_report_html": 12, "test_tg43_independent": 11, "test_phantoms": 10, "test_guides": 8,
                  "test_robust_plan": 45, "test_clinical_plan": 30, "test_cervix_phantoms": 15,
                  "test_verifier_independent": 30}


def pytest_configure(config):
    # pytest-xdist (>= 3.6) reorders the groups by their number of tests (most first) unless told not to, which
    # undid the longest-first order below: the one-test clinical chain (50 s) started last, alone, at the end
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False
    # the xdist controller, before its workers start: compile the numba kernels once, in two processes, so that no
    # worker (nor a CLI subprocess or a Dask worker they start) compiles them again from a cold cache (a fresh
    # clone: ~27 s of compiling per process that plans; a warm cache: the imports, ~2 s)
    if getattr(config.option, "numprocesses", None) and not os.environ.get("PYTEST_XDIST_WORKER"):
        r = subprocess.run([sys.executable, "-m", "jointopt.warmup", "--processes", "2"], capture_output=True,
                           text=True)
        if r.returncode != 0:  # the tests then compile lazily, as without the warm-up; say why
            print(f"jointopt.warmup failed (exit {r.returncode}): {r.stderr.strip()[-500:]}", file=sys.stderr)


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (``-n 2 --dist loadgroup``, README's test command) every module runs on one worker, so
    its module fixtures are built once; the tests that share the session's gyn1 compare run together. The groups
    are ordered longest first (``SLOW_MODULES_S``), each keeping its tests' order."""
    groups = []
    for item in items:
        if item.get_closest_marker("own_group") is not None:  # a long test that shares no module fixture
            group = item.nodeid
        elif "gyn1_compare" in getattr(item, "fixturenames", ()):
            group = "gyn1_compare"
        else:
            group = item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))
        groups.append(group)
    weight: dict[str, float] = {}
    for item, group in zip(items, groups):
        mod = item.module.__name__.rsplit(".", 1)[-1]
        marker = item.get_closest_marker("own_group")
        w = marker.kwargs.get("seconds", 0.0) if marker is not None else SLOW_MODULES_S.get(mod, 0.0)
        weight[group] = max(weight.get(group, 0.0), float(w))
    order = sorted(range(len(items)), key=lambda k: (-weight[groups[k]], k))
    items[:] = [items[k] for k in order]


@pytest.fixture(scope="session")
def clinical_rtstruct() -> Path:
    """A clinical RT Structure Set (dicompyler-core's anonymized example; `.ci/run` fetches it from PyPI and sets
    JOINTOPT_CLINICAL_RTSTRUCT). Skipped where it is not set, except in CI, where it must be."""
    path = os.environ.get("JOINTOPT_CLINICAL_RTSTRUCT")
    if not path:
        if os.environ.get("CI"):
            pytest.fail("JOINTOPT_CLINICAL_RTSTRUCT is not set in CI (.ci/run fetches it)")
        pytest.skip("JOINTOPT_CLINICAL_RTSTRUCT not set: `python scripts/clinical_mould.py --fetch-only` fetches "
                    "a clinical RTSTRUCT and prints its path")
    return Path(path)
