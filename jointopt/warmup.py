"""Compile every numba kernel ahead of use, for exactly the argument types the package calls it with.

The kernels are compiled lazily (``cache=True``: the machine code is saved next to the sources and loaded by
later processes). A process that meets a kernel before its cache file exists compiles it itself: about 25 s
for an optimized plan with needles on this 2-core machine, paid by every process that starts before the first
one has written the cache (both pytest-xdist workers, the Dask sweep workers, the CLI subprocesses).
:func:`compile_kernels` compiles (or loads) the listed specialisations without running anything;
``python -m jointopt.warmup [--processes N]`` does it in N processes (the test suite's controller does it
before its workers start; the refinement compiles its own kernels this way before it forks its workers). With a
warm cache it costs the imports.

``SIGNATURES`` must list every specialisation the package uses: a missing one is compiled lazily as before
(correct, only slower); ``tests/test_needles.py`` checks the list against what a plan with needles compiled.
"""
from __future__ import annotations

import argparse
import importlib
import time

from numba import types as nt

_F = nt.float64
_I = nt.int64


def _a(ndim: int, dtype=_F, *, readonly: bool = False):
    return nt.Array(dtype, ndim, "C", readonly=readonly)


_A1, _A2, _A3 = _a(1), _a(2), _a(3)
_I1, _I2 = _a(1, _I), _a(2, _I)
_TABLES = nt.Tuple((_a(1, readonly=True), _a(2, readonly=True), _F, _I, _F, _I, _F, _F, _F, _F, _F, _F))
_VALIDITY = (_A3, _A1, _F, _F, _F, _a(1, readonly=True), _A1, _F, _A1, _I1, _I1, _A2, _F, _F, _F, _F)

#: (module, kernel, [argument types, ...]): the specialisations the package calls (the readonly variants come
#: from the frozen records' read-only arrays), longest to compile first (``--processes N`` deals them out in
#: turn: 6.7, 6.2, 3.8, 1.8, ... s from cold here, 27 s in all)
SIGNATURES = (
    ("jointopt.dose._kernel", "rows", [(_A2, _A2, _A1, _I, _I, _TABLES, _A2, _A1),
                                       (_A2, _A2, _A1, _I, _I, _TABLES, _a(2, nt.float32), _A1)]),
    ("jointopt._candidates_kernel", "run_along", [(_A2, _I1, _I, _A1, _F, _F, _F),
                                                  (_a(2, readonly=True), _I1, _I, _A1, _F, _F, _F)]),
    ("jointopt.channels.refine.kernels", "pairs_eval", [(_A1, _I2, _A2, nt.boolean, _A1, _A1, _A2, _A2, _I)]),
    ("jointopt.channels.refine.kernels", "spline_eval", [(_A1, _I1, _A1, _F, _I, _I, _A2, _A1, _A2, _A2,
                                                          nt.boolean)]),
    ("jointopt.geometry._arcs_kernel", "sample_arc", [(_A1, _A1, _A1, _F, _F, _F),
                                                      (_a(1, readonly=True), _A1, _A1, _F, _F, _F),
                                                      (_a(1, readonly=True),) * 3 + (_F, _F, _F)]),
    ("jointopt.geometry._trilinear", "_lookup_points", [(_A3, _A2, _A1, _F, _F, _A1),
                                                        (_A3, _a(2, readonly=True), _A1, _F, _F, _A1)]),
    ("jointopt.geometry._trilinear", "_lookup", [(_A3, _A1, _A1, _A1, _F, _A1),
                                                 (_a(3, readonly=True), _A1, _A1, _A1, _F, _A1)]),
    ("jointopt.channels._kernels", "mask", [(_A2, *_VALIDITY, _a(1, nt.boolean))]),
    ("jointopt.channels._kernels", "min_distance", [(_A2, _A1, _I1, _I1, _A2, _F, _F, _F, _A1)]),
    ("jointopt.geometry._arcs_kernel", "steer_one", [(_A1, _A1, _A1)]),
    ("jointopt.geometry._arcs_kernel", "nearest_reachable", [(_A2, _A2, _I, _A1, _F)]),
    ("jointopt.channels._kernels", "first_ok", [(_A2, *_VALIDITY)]),
    ("jointopt.channels._kernels", "all_ok", [(_A2, *_VALIDITY)]),
    ("jointopt.channels.refine.kernels", "scatter_add", [(_A1, _I1, _A1)]),
)


def kernels(module: str | None = None):
    """``[(dispatcher, [argument types, ...]), ...]`` of :data:`SIGNATURES` (of ``module`` only, when given),
    importing their modules."""
    return [(getattr(importlib.import_module(mod), name), sigs) for mod, name, sigs in SIGNATURES
            if module is None or mod == module]


def compile_kernels(part: int = 0, parts: int = 1, *, module: str | None = None) -> dict[str, float]:
    """Compile (or load from the cache) every listed specialisation of the kernels ``part``, ``part + parts``,
    ... of :data:`SIGNATURES` (of ``module`` only, when given); returns the seconds per kernel."""
    out = {}
    for k, (disp, sigs) in enumerate(kernels(module)):
        if k % parts != part:
            continue
        t = time.perf_counter()
        for sig in sigs:
            disp.compile(tuple(sig))
        out[f"{disp.py_func.__module__}.{disp.__name__}"] = time.perf_counter() - t
    return out


def main(argv=None) -> int:
    import subprocess
    import sys

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, default=1, help="compile in this many processes (default 1)")
    ap.add_argument("--part", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.processes < 1:
        ap.error(f"--processes: expected a count >= 1, got {a.processes}")
    if a.part is not None:
        compile_kernels(a.part, a.processes)
        return 0
    procs = [subprocess.Popen([sys.executable, "-m", "jointopt.warmup", "--processes", str(a.processes),
                               "--part", str(p)]) for p in range(a.processes)]
    return max(p.wait() for p in procs)


if __name__ == "__main__":
    raise SystemExit(main())
