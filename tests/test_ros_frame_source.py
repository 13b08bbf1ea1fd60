"""RosFrameSource's windows, fed by hand (no ROS needed; tests_ros/ drives it over DDS)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from vibalign import ConfigError, FrameTimeoutError
from vibalign.hardware.ros import RosFrameSource


class Clock:
    def __init__(self, now: float) -> None:
        self.now = now

    def __call__(self) -> float:
        return self.now


def _acquire_while_feeding(source, n, stamps):
    """``acquire(n)`` in a thread while frames ``k`` stamped ``stamps[k]`` arrive."""
    with ThreadPoolExecutor(1) as pool:
        window = pool.submit(source.acquire, n)
        deadline = time.monotonic() + 5.0
        while source._collect is None and time.monotonic() < deadline:
            time.sleep(0.001)  # the window is open once acquire() holds its list
        for k, s in enumerate(stamps):
            source.feed(np.full((2, 3), k, np.uint8), float(s))
        return window.result(timeout=5.0)


def test_frames_stamped_before_the_window_was_asked_for_are_skipped():
    clock = Clock(1_000.0)
    source = RosFrameSource(fs=20.0, clock=clock)
    # three frames queued during the move (stamped before the call), then fresh ones
    stamps = [999.80, 999.85, 999.95, 1000.00, 1000.05, 1000.10, 1000.15]
    batch = _acquire_while_feeding(source, 3, stamps)
    assert [int(f[0, 0]) for f in batch.frames] == [3, 4, 5]
    np.testing.assert_allclose(batch.timestamps, [1000.00, 1000.05, 1000.10])
    assert batch.meta["frames_stale"] == 3
    assert batch.meta["stale_filter"] == "on"
    assert batch.meta["frames_lost"] == 0


def test_without_a_clock_every_arriving_frame_counts():
    source = RosFrameSource(fs=20.0)
    batch = _acquire_while_feeding(source, 3, [5.0, 5.05, 5.10, 5.15])
    assert [int(f[0, 0]) for f in batch.frames] == [0, 1, 2]
    assert batch.meta["frames_stale"] == 0 and batch.meta["stale_filter"] == "none"


@pytest.mark.parametrize("first", [0.0, 12.5, 1_000.0 + 3.0])
def test_stamps_on_another_clock_turn_the_filter_off(first):
    # unset stamps, a scanner's own clock since boot, or one running well ahead
    source = RosFrameSource(fs=20.0, clock=Clock(1_000.0))
    batch = _acquire_while_feeding(source, 2, [first, first + 0.05, first + 0.10])
    assert [int(f[0, 0]) for f in batch.frames] == [0, 1]
    assert batch.meta["stale_filter"] == "off" and batch.meta["frames_stale"] == 0


def test_only_stale_frames_time_out_with_a_count():
    source = RosFrameSource(fs=20.0, timeout_s=0.2, clock=Clock(1_000.0))
    with pytest.raises(FrameTimeoutError, match=r"0/2 frames of the window; 3 stale"):
        _acquire_while_feeding(source, 2, [999.0, 999.05, 999.10])


def test_bad_clock_tolerances_are_refused():
    with pytest.raises(ConfigError, match="max_stale_s"):
        RosFrameSource(fs=20.0, max_stale_s=-1.0)
    with pytest.raises(ConfigError, match="max_clock_skew_s"):
        RosFrameSource(fs=20.0, max_clock_skew_s=float("nan"))
