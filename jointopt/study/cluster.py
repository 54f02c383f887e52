"""The one way studies get a Dask client: a ``LocalCluster`` (one worker process per core, one thread each, a
memory limit per worker) or an existing scheduler (``--scheduler tcp://HOST:PORT``). Same code path either way."""
from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Iterator

from ..status import CaseError

#: memory limit per local worker (Dask's format); a gyn1 optimized plan peaks well under this
LOCAL_MEMORY_LIMIT = "4GiB"


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def cluster_client(scheduler: str | None = None, *, n_workers: int | None = None,
                   memory_limit: str = LOCAL_MEMORY_LIMIT, dashboard_address: str | None = ":0") -> Iterator[object]:
    """A ``distributed.Client``: connected to ``scheduler`` when given, else to a fresh ``LocalCluster`` with
    ``n_workers`` (default: one per core) single-threaded worker processes, closed on exit. The dashboard gets a
    free port (``":0"``) unless told otherwise; ``client.dashboard_link`` says where. A scheduler that cannot
    be reached is bad input (CaseError, one line)."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise CaseError(f"--scheduler {scheduler}: cannot connect ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else 'no answer'})") from None
        try:
            yield client
        finally:
            client.close()
        return
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "JOINTOPT_DOSE_THREADS": "1",
           "JOINTOPT_WORKERS": "1"}
    cluster = LocalCluster(n_workers=n_workers or _cores(), threads_per_worker=1, processes=True,
                           memory_limit=memory_limit, dashboard_address=dashboard_address,
                           env=env)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()
