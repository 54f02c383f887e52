"""Benchmark of the TG-43 dose engine: pairs/s of ``dose_rate_matrix`` (float64/float32), ``dose_gy``, peak memory.

Run:  python scripts/bench_dose.py            (full: includes the 100 000 x 1 000 float32 case)
      python scripts/bench_dose.py --quick    (small sizes only)

``bench_dose_matrix()`` returns a dict of measurements (the lead's scripts/bench.py calls it).  Geometry is
realistic: dwells every 2.5 mm along curved channels in a ~6 cm implant, points uniformly in a box 1 cm larger.
Peak memory is the tracemalloc peak of numpy allocations during a separate, untimed call (numpy reports its
buffers to tracemalloc) -- the returned matrix included, and also shown with the result subtracted -- plus
``ru_maxrss`` of the process for reference.  ``load_avg_1min`` is printed because other processes on the machine
change the wall-clock numbers.
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from jointopt.dose import dose_gy, dose_rate_matrix  # noqa: E402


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


def bench_dose_matrix(quick: bool = False, repeat: int = 3) -> dict:
    """Measure dose-engine throughput; returns a dict of measurements (pairs/s, seconds, peak MB)."""
    out: dict = {"threads_env": os.environ.get("JOINTOPT_DOSE_THREADS", ""), "cpus": os.cpu_count(),
                 "load_avg_1min": os.getloadavg()[0]}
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    res = bench_dose_matrix(quick=args.quick, repeat=args.repeat)
    w = max(len(k) for k in res)
    print(f"{'measurement':<{w}}  value")
    for k, v in res.items():
        if isinstance(v, float):
            if k.endswith("pairs_per_s") or k.endswith("pairs_per_cpu_s"):
                s = f"{v / 1e6:10.1f} M pairs/s"
            elif k.endswith("_MB"):
                s = f"{v:10.1f} MB"
            elif k == "load_avg_1min":
                s = f"{v:10.2f}"
            else:
                s = f"{v:10.3f} s"
        else:
            s = str(v)
        print(f"{k:<{w}}  {s}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
