"""The cores of one machine for independent pieces of one plan: forked worker processes.

The planning stages hold meshes, libigl/embree structures, clearance grids and CasADi objects that do not pickle
(or not cheaply); a forked worker inherits them. Only the task's index goes to the worker and only its result
(small frozen records) comes back, so a result is the same whatever the number of workers, and the same as the
serial loop's: every task must take its own random stream (never one shared across tasks).

``JOINTOPT_WORKERS`` sets the number of workers (default: the CPUs available to the process, at most
:data:`MAX_WORKERS`); 1 runs everything in-process. The test runner and the Dask workers of ``jointopt sweep``
set it to 1 (they already run one task per core), and a daemonic process (which may not have children) runs
serially too.

No worker outlives its parent: each asks the kernel for SIGKILL when the parent dies (``PR_SET_PDEATHSIG``, so
a SIGKILL of the command takes its workers with it), and :func:`kill_workers` (the command's SIGTERM handler)
kills them before the command unwinds.
"""
from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Callable, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_WORKERS = 2
#: the task of the pool being created; a forked worker inherits it (the pool never pickles it)
_TASK: Callable | None = None


def can_fork() -> bool:
    """May this process have forked children? Not without ``fork``, and not in a daemonic process (a Dask or
    pool worker)."""
    return "fork" in mp.get_all_start_methods() and not mp.current_process().daemon


def available_cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def workers() -> int:
    """How many processes may work on one plan."""
    if not can_fork():
        return 1
    env = os.environ.get("JOINTOPT_WORKERS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            return 1
    return max(1, min(MAX_WORKERS, available_cpus()))


def _run(i: int):
    os.environ["JOINTOPT_WORKERS"] = "1"  # a worker does not fork again
    return _TASK(i)  # type: ignore[misc]


_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: SIGKILL when the parent dies (Linux), default signal handlers (not the command's)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def kill_workers() -> int:
    """SIGKILL every live child process of this one (the forked workers); how many."""
    children = mp.active_children()
    for p in children:
        p.kill()
    for p in children:
        p.join(timeout=5)
    return len(children)


def _pool(n: int, task: Callable) -> ProcessPoolExecutor:
    global _TASK
    _TASK = task
    return ProcessPoolExecutor(n, mp_context=mp.get_context("fork"), initializer=_die_with_parent,
                               initargs=(os.getpid(),))


def fork_map(fn: Callable[[T], R], items: Sequence[T], *, n_workers: int | None = None) -> list[R]:
    """``[fn(x) for x in items]``, spread over forked workers (in order)."""
    items = list(items)
    n = min(workers() if n_workers is None else n_workers, len(items))
    if n <= 1:
        return [fn(x) for x in items]
    with _pool(n, lambda i: fn(items[i])) as ex:
        return list(ex.map(_run, range(len(items))))


class Background:
    """``fn()`` in one forked worker while the caller goes on (``result()`` waits); in-process when there is
    only one worker (then ``fn`` runs at ``result()``)."""

    def __init__(self, fn: Callable[[], R]):
        self._fn = fn
        self._ex: ProcessPoolExecutor | None = None
        self._future: Future | None = None
        if workers() > 1:
            self._ex = _pool(1, lambda _i: fn())
            self._future = self._ex.submit(_run, 0)

    def result(self):
        if self._future is None:
            return self._fn()
        try:
            return self._future.result()
        finally:
            self._ex.shutdown()
