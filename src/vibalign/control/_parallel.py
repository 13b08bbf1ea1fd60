"""Where independent simulation tasks run: in this process, a process pool, or a Dask cluster.

One entry point, :func:`map_tasks`, so that the paper benchmark, ``vibalign sweep`` and
``vibalign study`` share it.  Every task runs with one BLAS thread and one FFT worker
wherever it runs: the tasks are small and many run at once, so extra threads only
compete for the cores, and the same threading everywhere keeps the results bit for bit
the same on a pool and on a cluster.

Dask (``pip install "vibalign[dask]"``): ``scheduler="local"`` starts a ``LocalCluster``
of ``workers`` single-threaded worker processes on 127.0.0.1; ``"tcp://HOST:PORT"``
connects to a running scheduler (``dask scheduler`` + ``dask worker``, or dask-jobqueue /
dask-kubernetes, see docs/scaling.md).  A task whose worker dies is run again on another
worker by the scheduler; a task that raises is retried ``retries`` times.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .._errors import DeviceError, InputError

__all__ = ["check_scheduler", "map_tasks", "run_quietly"]

_TCP = re.compile(r"^tcp://[^\s:/]+:\d{1,5}$")
#: Seconds to wait for a remote scheduler to answer.
CONNECT_TIMEOUT_S = 20.0


def check_scheduler(scheduler: str | None) -> str | None:
    """Validate a ``--scheduler`` value: None, ``"local"`` or ``"tcp://HOST:PORT"``."""
    if scheduler is None:
        return None
    value = str(scheduler).strip()
    if value != "local" and not _TCP.match(value):
        raise InputError(
            f"scheduler: expected 'local' or tcp://HOST:PORT (a dask scheduler), got {scheduler!r}"
        )
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise InputError(
            "scheduler: Dask is not installed; pip install 'vibalign[dask]' "
            "(or run without --scheduler to use local processes)"
        ) from None
    return value


def run_quietly(fn: Callable[..., Any], *args: Any) -> Any:
    """Call ``fn(*args)`` with one BLAS thread and one FFT worker (see the module notes).

    A full garbage collection follows each task: a simulated world and its devices
    refer to each other, so a finished task's world (some 100-300 MB of scatterer
    tables) waits for the cyclic collector, and a long-lived worker otherwise holds
    several of them (measured: 3.4 GB per worker after 100 restorations).  What was
    alive before the task is frozen for that collection (``gc.freeze``), so it scans the
    task's own objects only: 56 ms a task otherwise, most of it the modules' objects.
    """
    import gc

    from threadpoolctl import threadpool_limits

    from ..energy._core import one_fft_worker

    gc.freeze()
    try:
        with threadpool_limits(limits=1, user_api="blas"), one_fft_worker():
            return fn(*args)
    finally:
        gc.collect()
        gc.unfreeze()


def map_tasks(
    fn: Callable[..., Any],
    *iterables: Iterable[Any],
    workers: int = 1,
    scheduler: str | None = None,
    retries: int = 2,
) -> Iterator[Any]:
    """``fn`` over the zipped ``iterables``, results in input order (like ``map``).

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by reference to reach other processes).
    *iterables
        Its arguments, one iterable per positional argument.
    workers : int
        Processes: 1 runs in this process (no scheduler), more use a spawn-started
        process pool, or the size of a ``"local"`` Dask cluster.
    scheduler : None, "local" or "tcp://HOST:PORT"
        Run on Dask instead of the process pool (see the module notes).
    retries : int
        Dask only: how often a task that raised is run again.

    Yields
    ------
    result
        ``fn(*args)`` for each set of arguments, in order.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers: need a whole number >= 1, got {workers!r}")
    scheduler = check_scheduler(scheduler)
    args = list(zip(*iterables, strict=True))
    if not args:
        return
    if scheduler is not None:
        yield from _map_dask(fn, args, workers=workers, scheduler=scheduler, retries=retries)
    elif workers == 1 or len(args) <= 1:
        for a in args:
            yield run_quietly(fn, *a)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            yield from pool.map(
                run_quietly, [fn] * len(args), *zip(*args, strict=True), chunksize=1
            )


def _map_dask(fn, args, *, workers: int, scheduler: str, retries: int) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    cluster = None
    try:
        if scheduler == "local":
            cluster = LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
            )
            client = Client(cluster)
        else:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        raise DeviceError(
            f"scheduler {scheduler}: cannot connect ({exc}); start one with "
            "`dask scheduler` and `dask worker ADDRESS`, or use --scheduler local"
        ) from None
    try:
        futures = client.map(
            run_quietly, [fn] * len(args), *zip(*args, strict=True), pure=False, retries=retries
        )
        for fut in futures:
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
