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

import contextlib
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from .._errors import DeviceError, InputError

__all__ = ["TaskPool", "check_scheduler", "map_tasks", "run_quietly", "task_pool"]

_TCP = re.compile(r"^tcp://[^\s:/]+:\d{1,5}$")
#: Seconds to wait for a remote scheduler to answer.
CONNECT_TIMEOUT_S = 20.0


#: glibc's trim threshold, which Dask's nannies set for their workers (see _dask_client)
TRIM_VARIABLE = "MALLOC_TRIM_THRESHOLD_"
_NANNY_ENV = "distributed.nanny.pre-spawn-environ"


def exit_with_parent(parent_pid: int, *, poll_s: float = 1.0) -> None:
    """A pool worker's initializer: end the worker once its parent process is gone.

    A pool's workers wait on their task queue and do not notice a parent that was killed
    (SIGTERM from a job scheduler, SIGKILL): they would stay, idle, until the machine
    restarts.  A daemon thread checks every ``poll_s`` seconds whether the worker's parent
    is still ``parent_pid`` and ends the worker when it is not.
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="vibalign-exit-with-parent", daemon=True).start()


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


class TaskPool:
    """Workers kept for several :func:`map_tasks` calls, so that they start once.

    Made by :func:`task_pool`; ``map(fn, *iterables)`` is :func:`map_tasks` on these
    workers.  A benchmark's reference calibrations and its trials share one pool: each
    new worker process pays its imports, the compiled kernels and the beam table again
    (about 2 s).
    """

    def __init__(self, *, workers: int, scheduler: str | None, retries: int, executor, client):
        self.workers, self.scheduler, self.retries = workers, scheduler, retries
        self._executor, self._client = executor, client

    def map(self, fn: Callable[..., Any], *iterables: Iterable[Any]) -> Iterator[Any]:
        args = list(zip(*iterables, strict=True))
        if not args:
            return
        if self._client is not None:
            futures = self._client.map(
                run_quietly, [fn] * len(args), *zip(*args, strict=True), pure=False,
                retries=self.retries,
            )  # fmt: skip
            for fut in futures:
                yield fut.result()
        elif self._executor is None or len(args) <= 1:
            for a in args:
                yield run_quietly(fn, *a)
        else:
            yield from self._executor.map(
                run_quietly, [fn] * len(args), *zip(*args, strict=True), chunksize=1
            )


@contextlib.contextmanager
def task_pool(*, workers: int = 1, scheduler: str | None = None, retries: int = 2):
    """A :class:`TaskPool`: this process (``workers=1``), a spawn-started process pool,
    or a Dask client (``scheduler``, see the module notes); closed on exit.

    Parameters
    ----------
    workers : int
        Processes: 1 runs in this process (no scheduler), more use a process pool, or
        the size of a ``"local"`` Dask cluster.
    scheduler : None, "local" or "tcp://HOST:PORT"
        Run on Dask instead of the process pool.
    retries : int
        Dask only: how often a task that raised is run again.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers: need a whole number >= 1, got {workers!r}")
    scheduler = check_scheduler(scheduler)
    if scheduler is not None:
        client, cluster = _dask_client(workers, scheduler)
        try:
            yield TaskPool(
                workers=workers, scheduler=scheduler, retries=retries, executor=None, client=client
            )
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    elif workers == 1:
        yield TaskPool(workers=1, scheduler=None, retries=retries, executor=None, client=None)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=workers,
            mp_context=ctx,
            initializer=exit_with_parent,
            initargs=(os.getpid(),),
        ) as executor:
            yield TaskPool(
                workers=workers, scheduler=None, retries=retries, executor=executor, client=None
            )


def map_tasks(
    fn: Callable[..., Any],
    *iterables: Iterable[Any],
    workers: int = 1,
    scheduler: str | None = None,
    retries: int = 2,
    pool: TaskPool | None = None,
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
    pool : TaskPool, optional
        Workers from :func:`task_pool` to run on (``workers``, ``scheduler`` and
        ``retries`` are then the pool's); without one, a pool lives for this call.

    Yields
    ------
    result
        ``fn(*args)`` for each set of arguments, in order.
    """
    if pool is not None:
        yield from pool.map(fn, *iterables)
        return
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers: need a whole number >= 1, got {workers!r}")
    scheduler = check_scheduler(scheduler)
    args = list(zip(*iterables, strict=True))
    if not args:
        return
    if scheduler is None and (workers == 1 or len(args) <= 1):
        for a in args:
            yield run_quietly(fn, *a)
        return
    with task_pool(workers=workers, scheduler=scheduler, retries=retries) as own:
        yield from own.map(fn, *zip(*args, strict=True))


def _dask_client(workers: int, scheduler: str):
    """A Dask client on a new ``LocalCluster`` or a running scheduler, and the cluster."""
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    try:
        if scheduler == "local":
            # Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536, which also
            # fixes glibc's mmap threshold: every large numpy temporary is then mapped
            # and page-faulted afresh, and a restoration ran 2-3x slower on a worker
            # than in a process pool (measured).  None unsets it for these workers.
            with dask.config.set({f"{_NANNY_ENV}.{TRIM_VARIABLE}": None}):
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
            _warn_if_trimmed(client)
    except (OSError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        raise DeviceError(
            f"scheduler {scheduler}: cannot connect ({exc}); start one with "
            "`dask scheduler` and `dask worker ADDRESS`, or use --scheduler local"
        ) from None
    return client, cluster


def _trim_threshold() -> str | None:
    import os

    return os.environ.get(TRIM_VARIABLE)


def _warn_if_trimmed(client) -> None:
    """Warn when the cluster's workers run with Dask's malloc trim (see _dask_client)."""
    import warnings

    from .._errors import VibalignWarning

    try:
        found = client.run(_trim_threshold)
    except Exception:  # advisory only: a worker that cannot answer runs the tasks anyway
        return
    trimmed = sum(v is not None for v in found.values())
    if trimmed:
        warnings.warn(
            f"{trimmed} Dask worker(s) run with {TRIM_VARIABLE} set (Dask's nanny "
            "default), which makes simulations 2-3x slower; start them with "
            f"distributed.nanny.pre-spawn-environ.{TRIM_VARIABLE}: null (docs/scaling.md)",
            VibalignWarning,
            stacklevel=2,
        )
