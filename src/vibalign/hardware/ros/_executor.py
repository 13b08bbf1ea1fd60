"""The executor the ``vibalign`` node spins in (rclpy imported when called)."""

from __future__ import annotations

import functools
import logging
import time

from ._require import require_rclpy

__all__ = ["create_executor"]

_log = logging.getLogger("vibalign.ros")

# How long the spinning thread lets go of the GIL when the next piece of work is a
# callback still queued for a pool thread: long enough for that thread to start it.
_HAND_OVER_S = 1e-3


def create_executor(num_threads: int = 4):
    """A multi-threaded rclpy executor that does not spin on callbacks it has queued.

    rclpy 9's ``MultiThreadedExecutor`` hands a callback to its thread pool and, until a
    pool thread has started it, yields the same callback again at once (ros2/rclpy#1452,
    fixed upstream after the 9.x wheels).  The spinning thread then holds the GIL in a
    tight loop, and every other Python thread, the pool threads included, waits for it:
    measured here, an image stream stalled for up to 1.7 s while a restoration ran, at
    about 3,000 spins a second.  This executor submits each callback once and, when the
    queued one comes round again, sleeps for a millisecond instead.

    Parameters
    ----------
    num_threads : int
        Threads of the pool that runs the callbacks.

    Returns
    -------
    executor : rclpy.executors.MultiThreadedExecutor
    """
    require_rclpy()
    return _executor_class()(num_threads=int(num_threads))


@functools.cache
def _executor_class():
    from rclpy.exceptions import InvalidHandle
    from rclpy.executors import (
        ConditionReachedException,
        ExternalShutdownException,
        MultiThreadedExecutor,
        ShutdownException,
        TimeoutException,
    )

    class QueueOnceExecutor(MultiThreadedExecutor):
        def __init__(self, *, num_threads: int) -> None:
            super().__init__(num_threads=num_threads)
            self._queued: dict = {}  # rclpy task -> its pool future, until the task is done

        def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False) -> None:
            try:
                task, _entity, _node = self.wait_for_ready_callbacks(
                    timeout_sec, None, wait_condition
                )
            except (
                ExternalShutdownException,
                ShutdownException,
                TimeoutException,
                ConditionReachedException,
            ):
                return
            in_pool = self._queued.get(task)
            if in_pool is not None and not in_pool.done():
                time.sleep(_HAND_OVER_S)  # queued, not started yet: let its thread run
                return
            # a coroutine callback that awaits comes round again after its pool run ends
            self._queued[task] = self._executor.submit(task)
            for queued in [t for t in self._queued if t.done()]:
                del self._queued[queued]
                queued.result()  # raise what a callback raised, as rclpy does

        def shutdown(self, timeout_sec=None, **kwargs) -> bool:
            done = super().shutdown(timeout_sec, **kwargs)
            # A callback caught by its node's destruction raises InvalidHandle; that is
            # the shutdown itself, not news (rclpy would print it when the task is freed).
            for task in [t for t in self._queued if t.done()]:
                del self._queued[task]
                error = task.exception()
                if error is not None and not isinstance(error, InvalidHandle):
                    _log.error("a callback raised before the executor shut down: %r", error)
            return done

    return QueueOnceExecutor
