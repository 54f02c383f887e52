"""Benchmark of the TG-43 dose engine: pairs/s of ``dose_rate_matrix`` (float64/float32), ``dose_gy``, peak memory.

Run:  python scripts/bench_dose.py            (full: includes the 100 000 x 1 000 float32 case)
      python scripts/bench_dose.py --quick    (small sizes only)
      python scripts/bench_dose.py --one-core --against-module /tmp/tg43_old.py
                                              (only the one-core kernel rate, side by side with a copy of another
                                              version of jointopt/dose/tg43.py, alternating; ratio new/old)
      python scripts/bench_dose.py --first-call   (also: the first call in a fresh process, without and with
                                              numba's compiled-code cache)

The one-core measurement (float64 ``dose_rate_matrix``, 20 000 x 500, ``JOINTOPT_DOSE_THREADS=1``, best of
``--repeat``) is printed as "M pairs/s (1 core)" and checked against the 60 M pairs/s target of issue 14.

``bench_dose_matrix()`` returns a dict of measurements (the lead's scripts/bench.py calls it).  Geometry is
realistic: dwells every 2.5 mm along curved channels in a ~6 cm implant, points uniformly in a box 1 cm larger.
Peak memory is the tracemalloc peak of numpy allocations during a separate, untimed call (numpy reports its
buffers to tracemalloc) -- the returned matrix included, and also shown with the result subtracted -- plus
``ru_maxrss`` of the process for reference.  ``load_avg_1min`` is printed because other processes on the machine
change the wall-clock numbers.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from contextlib import contextmanager

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from jointopt.dose import dose_gy, dose_rate_matrix  # noqa: E402

#: issue 14: the TG-43 kernel must reach this rate on one core (float64 dose_rate_matrix)
TARGET_ONE_CORE_PAIRS_PER_S = 60e6
ONE_CORE_SHAPE = (20000, 500)


def _case(m: int, n: int, seed: int = 0):
    """m points and n dwells (mm): n/24 curved channels with a dwell every 2.5 mm."""
    rng = np.random.default_rng(seed)
    per = 24
    nch = max(1, -(-n // per))
    dwells, dirs = [], []
    for c in range(nch):
        ang = 2 * np.pi * c / nch
        base = np.array([15 * np.cos(ang), 15 * np.sin(ang), -30.0])
        s = np.arange(per) * 2.5
        bend = 0.004 * (s - 30) ** 2
        pos = base + np.stack([bend * np.cos(ang), bend * np.sin(ang), s], axis=1)
        d = np.gradient(pos, axis=0)
        dwells.append(pos)
        dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
    dw = np.concatenate(dwells)[:n]
    du = np.concatenate(dirs)[:n]
    pts = rng.uniform(-40, 40, size=(m, 3))
    return pts, dw, du


def _time(fn, repeat: int, cpu: list | None = None):
    """Best wall time of ``repeat`` calls (and, in ``cpu``, the process CPU time of that call)."""
    best, best_cpu = np.inf, np.nan
    res = None
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        res = fn()
        t = time.perf_counter() - t0
        if t < best:
            best, best_cpu = t, time.process_time() - c0
    if cpu is not None:
        cpu.append(best_cpu)
    return best, res


@contextmanager
def _env(name: str, value: str):
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            del os.environ[name]
        else:
            os.environ[name] = old


def load_module_copy(path: str):
    """A copy of jointopt/dose/tg43.py (e.g. an older version kept outside the repo) imported as a module of
    the jointopt.dose package, so that its relative imports resolve; it must define ``dose_rate_matrix``."""
    spec = importlib.util.spec_from_file_location("jointopt.dose._bench_against", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def bench_one_core(repeat: int = 5, against=None) -> dict:
    """float64 ``dose_rate_matrix`` on one thread (JOINTOPT_DOSE_THREADS=1), best of ``repeat``; with
    ``against`` (a module with the same ``dose_rate_matrix``) both are timed alternately in this process and
    the ratio new/old of the rates is returned too."""
    m, n = ONE_CORE_SHAPE
    pts, dw, du = _case(m, n)
    sides = {"": dose_rate_matrix}  # the side under test (this tree), and "old_" for ``against``
    if against is not None:
        sides["old_"] = against.dose_rate_matrix
    out: dict = {}
    key = f"matrix_float64_{m}x{n}_1core"
    with _env("JOINTOPT_DOSE_THREADS", "1"):
        for side, fn in sides.items():
            t0 = time.perf_counter()
            fn(pts[:100], dw, du)  # first call: table caches (and the compiled kernel) loaded
            out[f"{side}first_call_s"] = time.perf_counter() - t0
        best = {side: np.inf for side in sides}
        cpu = {}
        for _ in range(repeat):  # alternating: both sides see the same machine state
            for side, fn in sides.items():
                c0 = time.process_time()
                t0 = time.perf_counter()
                fn(pts, dw, du)
                t = time.perf_counter() - t0
                if t < best[side]:
                    best[side], cpu[side] = t, time.process_time() - c0
    for side in sides:
        out[f"{side}{key}_s"] = best[side]
        out[f"{side}{key}_pairs_per_s"] = m * n / best[side]
        out[f"{side}{key}_cpu_per_wall"] = cpu[side] / best[side]
    if against is not None:
        out[f"{key}_speedup_new_over_old"] = best["old_"] / best[""]
    rate = m * n / best[""]
    out[f"{key}_target_met"] = bool(rate >= TARGET_ONE_CORE_PAIRS_PER_S)
    return out


_FIRST_CALL = """
import time
t0 = time.perf_counter()
import numpy as np
from jointopt.dose import dose_rate_matrix
t1 = time.perf_counter()
dose_rate_matrix(np.random.default_rng(0).uniform(-40, 40, (1000, 3)), [[0, 0, 0], [0, 0, 2.5]], [[0, 0, 1]] * 2)
t2 = time.perf_counter()
print(t1 - t0, t2 - t1)
"""


def bench_first_call() -> dict:
    """Import and first ``dose_rate_matrix`` call in fresh processes: with an empty numba cache (the kernel is
    compiled) and again with the cache that run wrote (the usual case after the first run on a machine)."""
    out = {}
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    with tempfile.TemporaryDirectory(prefix="jointopt-numba-cache-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
        for label in ("cold_cache", "warm_cache"):
            res = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True, text=True,
                                 check=True)
            t_import, t_call = (float(v) for v in res.stdout.split())
            out[f"first_call_{label}_import_s"] = t_import
            out[f"first_call_{label}_call_s"] = t_call
    return out


def bench_dose_matrix(quick: bool = False, repeat: int = 3) -> dict:
    """Measure dose-engine throughput; returns a dict of measurements (pairs/s, seconds, peak MB), the one-core
    kernel rate (:func:`bench_one_core`) included."""
    out: dict = {"threads_env": os.environ.get("JOINTOPT_DOSE_THREADS", ""), "cpus": os.cpu_count(),
                 "load_avg_1min": os.getloadavg()[0]}
    out.update(bench_one_core(repeat=max(3, repeat)))
    m, n = (4000, 250) if quick else (20000, 500)
    pts, dw, du = _case(m, n)
    dose_rate_matrix(pts[:100], dw, du)  # warm the table caches
    dose_rate_matrix(pts[:100], dw, du, dtype=np.float32)
    for name, dt in (("float64", np.float64), ("float32", np.float32)):
        cpu: list = []
        t, _ = _time(lambda: dose_rate_matrix(pts, dw, du, dtype=dt), repeat, cpu)
        out[f"matrix_{name}_{m}x{n}_s"] = t
        out[f"matrix_{name}_{m}x{n}_pairs_per_s"] = m * n / t
        out[f"matrix_{name}_{m}x{n}_pairs_per_cpu_s"] = m * n / cpu[0]
    times = np.linspace(0.5, 5.0, n)
    t, _ = _time(lambda: dose_gy(pts, dw, du, times), repeat)
    out[f"dose_gy_{m}x{n}_s"] = t
    out[f"dose_gy_{m}x{n}_pairs_per_s"] = m * n / t
    if not quick:
        mb, nb = 100_000, 1000
        pts, dw, du = _case(mb, nb, seed=1)
        times = np.linspace(0.5, 5.0, nb)
        # timing runs (tracemalloc off: it slows numpy's many small allocations down ~2x)
        t, mat = _time(lambda: dose_rate_matrix(pts, dw, du, dtype=np.float32), 1)
        out[f"matrix_float32_{mb}x{nb}_s"] = t
        out[f"matrix_float32_{mb}x{nb}_pairs_per_s"] = mb * nb / t
        out[f"matrix_float32_{mb}x{nb}_result_MB"] = mat.nbytes / 1e6
        del mat
        t, _ = _time(lambda: dose_gy(pts, dw, du, times), 1)
        out[f"dose_gy_{mb}x{nb}_s"] = t
        out[f"dose_gy_{mb}x{nb}_pairs_per_s"] = mb * nb / t
        # memory runs: tracemalloc peak of the call (numpy buffers are traced), result included
        for label, fn, res_bytes in (
                (f"matrix_float32_{mb}x{nb}", lambda: dose_rate_matrix(pts, dw, du, dtype=np.float32), mb * nb * 4),
                (f"matrix_float64_{mb}x{nb}", lambda: dose_rate_matrix(pts, dw, du), mb * nb * 8),
                (f"dose_gy_{mb}x{nb}", lambda: dose_gy(pts, dw, du, times), mb * 8)):
            tracemalloc.start()
            fn()  # the peak counts the returned array (alive when the call returns)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            out[f"{label}_peak_MB"] = peak / 1e6
            out[f"{label}_peak_minus_result_MB"] = (peak - res_bytes) / 1e6
    out["ru_maxrss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def _print(res: dict) -> None:
    w = max(len(k) for k in res)
    print(f"{'measurement':<{w}}  value")
    for k, v in res.items():
        if isinstance(v, bool):
            s = "yes" if v else "NO"
        elif isinstance(v, float):
            if k.endswith("pairs_per_s") or k.endswith("pairs_per_cpu_s"):
                s = f"{v / 1e6:10.1f} M pairs/s" + (" (1 core)" if "_1core" in k else "")
            elif k.endswith("_MB"):
                s = f"{v:10.1f} MB"
            elif k == "load_avg_1min" or k.endswith("_speedup_new_over_old") or k.endswith("_cpu_per_wall"):
                s = f"{v:10.2f}"
            else:
                s = f"{v:10.3f} s"
        else:
            s = str(v)
        print(f"{k:<{w}}  {s}")


def _print_one_core(res: dict) -> None:
    m, n = ONE_CORE_SHAPE
    key = f"matrix_float64_{m}x{n}_1core"
    rate = res[f"{key}_pairs_per_s"]
    print(f"\nTG-43 kernel, float64 {m} x {n}, one thread: {rate / 1e6:.1f} M pairs/s (1 core); target "
          f"{TARGET_ONE_CORE_PAIRS_PER_S / 1e6:.0f} M pairs/s: {'met' if res[f'{key}_target_met'] else 'NOT met'}")
    if f"old_{key}_pairs_per_s" in res:
        print(f"side by side, alternating in one process: old {res[f'old_{key}_pairs_per_s'] / 1e6:.1f} M pairs/s, "
              f"new {rate / 1e6:.1f} M pairs/s: new/old = {res[f'{key}_speedup_new_over_old']:.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--one-core", action="store_true", help="only the one-core kernel measurement")
    ap.add_argument("--against-module", metavar="TG43_PY",
                    help="a copy of another version of jointopt/dose/tg43.py to time side by side on one core")
    ap.add_argument("--first-call", action="store_true",
                    help="also time import + first call in fresh processes (empty and filled numba cache)")
    args = ap.parse_args(argv)
    against = load_module_copy(args.against_module) if args.against_module else None
    if args.one_core:
        res = {"load_avg_1min": os.getloadavg()[0]}
        res.update(bench_one_core(repeat=max(3, args.repeat), against=against))
    else:
        res = bench_dose_matrix(quick=args.quick, repeat=args.repeat)
        if against is not None:
            res.update(bench_one_core(repeat=max(3, args.repeat), against=against))
    if args.first_call:
        res.update(bench_first_call())
    _print(res)
    _print_one_core(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
