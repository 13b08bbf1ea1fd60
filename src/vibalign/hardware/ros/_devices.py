"""Device adapters over ROS 2 topics: robot, frame source, and an external vibrator.

They take an existing ``rclpy`` node that some executor spins in another thread (the
``vibalign ros`` node uses a multi-threaded executor), and block on
:class:`threading.Condition` objects that the subscription callbacks notify.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..._errors import ConfigError, DeviceError, FrameTimeoutError, RobotFaultError
from ..._safety import SafetyLimits
from ..._types import FrameBatch, Pose, ProbeMove
from .._limits import bound_move, move_between, pose_error
from ..base import FrameSource, ProbeRobot, Vibrator
from ._convert import image_to_array, msg_to_pose, pose_to_msg, stamp_seconds

__all__ = ["ExternalVibrator", "RosFrameSource", "RosProbeRobot"]


class RosProbeRobot(ProbeRobot):
    """Moves the probe by publishing ``geometry_msgs/PoseStamped`` targets.

    The robot side (e.g. a MoveIt or ur_robot_driver bridge) listens on
    ``target_topic``, moves the probe there, and publishes the probe pose it reached on
    ``reached_topic`` (after each move, and preferably periodically).  Both poses are the
    probe frame {p} in ``frame_id`` (metres, quaternion).

    :meth:`move` bounds the move by ``limits`` (step and travel from the reference pose,
    as for the UR adapter), publishes ``start.moved(move, pivot_mm)`` and waits for a
    reached pose, received after the target went out, within tolerance of the target;
    after ``move_timeout_s`` it calls :meth:`stop` and raises
    :class:`~vibalign.RobotFaultError`.  :meth:`stop` publishes the last reached pose
    as the target (hold position).
    """

    def __init__(
        self,
        node,
        *,
        target_topic: str = "/vibalign/probe_target",
        reached_topic: str = "/vibalign/probe_pose",
        frame_id: str = "base_link",
        pivot_mm=(0.0, 0.0, 0.0),
        limits=None,
        move_timeout_s: float = 10.0,
        pose_tolerance_mm: float = 0.5,
        pose_tolerance_deg: float = 0.5,
        connect_timeout_s: float = 5.0,
        callback_group=None,
    ) -> None:
        from geometry_msgs.msg import PoseStamped

        if limits is None:
            limits = SafetyLimits()
        self.node = node
        self.frame_id = frame_id
        self.pivot_mm = np.asarray(pivot_mm, dtype=float).reshape(3)
        self.limits = limits
        self.move_timeout_s = float(move_timeout_s)
        self.pose_tolerance_mm = float(pose_tolerance_mm)
        self.pose_tolerance_deg = float(pose_tolerance_deg)
        self.connect_timeout_s = float(connect_timeout_s)
        self._msg = PoseStamped
        self._cond = threading.Condition()
        self._latest: Pose | None = None
        self._count = 0
        self.reference: Pose | None = None
        self.clip_events: list[dict[str, Any]] = []
        self._pub = node.create_publisher(PoseStamped, target_topic, 10)
        self._sub = node.create_subscription(
            PoseStamped, reached_topic, self._on_pose, 10, callback_group=callback_group
        )
        self._connected = False

    def _on_pose(self, msg) -> None:
        try:
            pose = msg_to_pose(msg)
        except Exception:  # a malformed pose is ignored, never crashes the executor
            return
        with self._cond:
            self._latest = pose
            self._count += 1
            self._cond.notify_all()

    # -- Device ------------------------------------------------------------------------
    def connect(self) -> None:
        with self._cond:
            ok = self._cond.wait_for(lambda: self._latest is not None, self.connect_timeout_s)
            if not ok:
                raise DeviceError(
                    f"no probe pose on {self._sub.topic_name} within "
                    f"{self.connect_timeout_s:g} s: is the robot bridge running?"
                )
            self.reference = self._latest
        self._connected = True

    def close(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    # -- ProbeRobot --------------------------------------------------------------------
    def pose(self) -> Pose:
        with self._cond:
            if self._latest is None:
                raise DeviceError("RosProbeRobot has no pose yet: call connect() first")
            return self._latest

    def set_reference(self, pose: Pose | None = None) -> None:
        """Measure travel from ``pose`` (the last reached pose when None) from now on."""
        self.reference = self.pose() if pose is None else pose

    def move(self, move: ProbeMove) -> ProbeMove:
        start = self.pose()
        ref = self.reference if self.reference is not None else start
        bounded, reason = bound_move(move, start, ref, self.limits, pivot_mm=self.pivot_mm)
        if reason:
            self.clip_events.append({"reason": reason, "requested": move, "sent": bounded})
            self.node.get_logger().warning(f"move clipped by the {reason}: sent {bounded}")
        if bounded.is_zero:
            return bounded
        target = start.moved(bounded, pivot_mm=self.pivot_mm)
        with self._cond:
            count0 = self._count
        self._publish(target)
        deadline = time.monotonic() + self.move_timeout_s
        last_err = None
        end = None
        with self._cond:
            while True:
                if self._count > count0:
                    last_err = pose_error(self._latest, target)
                    if (
                        last_err[0] <= self.pose_tolerance_mm
                        and last_err[1] <= self.pose_tolerance_deg
                    ):
                        end = self._latest
                        break
                    count0 = self._count
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.1))
        if end is None:
            self.stop()
            what = (
                "no reached pose arrived"
                if last_err is None
                else f"pose error {last_err[0]:.2f} mm / {last_err[1]:.2f} deg"
            )
            raise RobotFaultError(
                f"ROS robot: {what} within {self.move_timeout_s:g} s of the target; "
                "hold position sent"
            )
        return move_between(start, end, pivot_mm=self.pivot_mm)

    def stop(self) -> None:
        """Publish the last reached pose as the target (hold); safe at any time."""
        with self._cond:
            pose = self._latest
        if pose is not None:
            try:
                self._publish(pose)
            except Exception:  # stopping must never raise
                pass

    def _publish(self, pose: Pose) -> None:
        msg = pose_to_msg(
            pose, self._msg(), frame_id=self.frame_id, stamp=self.node.get_clock().now().to_msg()
        )
        self._pub.publish(msg)


class RosFrameSource(FrameSource):
    """A :class:`FrameSource` fed by an image subscription (the node calls :meth:`feed`).

    ``acquire(n)`` returns the next ``n`` frames that arrive after the call, with their
    header stamps; it raises :class:`~vibalign.FrameTimeoutError` when no frame arrives
    for ``timeout_s``.

    With ``clock`` (a callable giving the current time in seconds on the clock the
    scanner stamps its images with, e.g. the node's ROS clock) ``acquire`` also skips
    *stale* frames: those stamped before the call.  A frame captured before the probe
    reached its pose but still queued in DDS or the executor would otherwise open the
    window after a move, and the energy would mix two poses.  The count is reported as
    ``meta["frames_stale"]``.  When the stamps are on another clock (more than
    ``max_clock_skew_s`` ahead of ``clock`` or ``max_stale_s`` behind it, or unset),
    staleness cannot be judged: the filter turns itself off for that window, and
    ``meta["stale_filter"]`` says ``"off"`` (``"on"`` when it judged, ``"none"`` without a
    clock).
    """

    def __init__(
        self,
        *,
        fs: float,
        timeout_s: float = 5.0,
        clock: Callable[[], float] | None = None,
        max_clock_skew_s: float = 1.0,
        max_stale_s: float = 30.0,
    ) -> None:
        if not (math.isfinite(fs) and fs > 0):
            raise ConfigError(f"fs must be the positive frame rate in Hz, got {fs}")
        for name, value in (("max_clock_skew_s", max_clock_skew_s), ("max_stale_s", max_stale_s)):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a non-negative number of seconds, got {value}")
        self._fs = float(fs)
        self.timeout_s = float(timeout_s)
        self.clock = clock
        self.max_clock_skew_s = float(max_clock_skew_s)
        self.max_stale_s = float(max_stale_s)
        self._cond = threading.Condition()
        self._collect: list[tuple[np.ndarray, float]] | None = None
        self._shape: tuple[int, int] | None = None
        self.frames_seen = 0

    def feed(self, frame: np.ndarray, stamp_s: float) -> None:
        with self._cond:
            self.frames_seen += 1
            self._shape = (int(frame.shape[0]), int(frame.shape[1]))
            if self._collect is not None:
                self._collect.append((frame, stamp_s))
                self._cond.notify_all()

    def feed_msg(self, msg) -> np.ndarray:
        frame = image_to_array(msg)
        self.feed(frame, stamp_seconds(msg.header.stamp))
        return frame

    def connect(self) -> None:
        pass

    def close(self) -> None:
        with self._cond:
            self._collect = None

    @property
    def is_connected(self) -> bool:
        return True

    @property
    def fs(self) -> float:
        return self._fs

    @property
    def frame_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the last image received; ``(0, 0)`` before the first."""
        return self._shape if self._shape is not None else (0, 0)

    def acquire(self, n_frames: int) -> FrameBatch:
        n = int(n_frames)
        since = self.clock() if self.clock is not None else None
        stale, filter_state = 0, "on"
        with self._cond:
            self._collect = got = []
            try:
                while True:
                    # Stale frames can only come first (queued before the call): drop
                    # them until the first fresh one, then take frames as they come.
                    while since is not None and got:
                        stamp = got[0][1]
                        if not (since - self.max_stale_s <= stamp <= since + self.max_clock_skew_s):
                            filter_state, since = "off", None  # another clock
                        elif stamp < since:
                            del got[0]
                            stale += 1
                        else:
                            filter_state, since = "on", None
                    if len(got) >= n:
                        break
                    have = len(got)
                    if not self._cond.wait_for(lambda h=have: len(got) > h, self.timeout_s):
                        raise FrameTimeoutError(
                            f"no image for {self.timeout_s:g} s ({have}/{n} frames of the "
                            f"window; {stale} stale frames skipped)"
                        )
            finally:
                self._collect = None
        shapes = {f.shape for f, _ in got[:n]}
        if len(shapes) != 1:
            raise DeviceError(f"image size changed during a window: {sorted(shapes)}")
        frames = np.stack([f for f, _ in got[:n]])
        stamps = np.array([s for _, s in got[:n]])
        gaps = np.diff(stamps)
        # frames lost on the way show up as stamp gaps longer than the frame period
        lost = int(np.sum(np.maximum(np.round(gaps * self._fs) - 1, 0))) if n > 1 else 0
        meta = {
            "source": "ros",
            "max_gap_s": float(gaps.max()) if n > 1 else 0.0,
            "frames_lost": lost,
            "frames_stale": stale,
            "stale_filter": "none" if self.clock is None else filter_state,
        }
        return FrameBatch(frames=frames, fs=self._fs, timestamps=stamps, meta=meta)


class ExternalVibrator(Vibrator):
    """Stands for a vibrator that runs outside vibalign (always reported running)."""

    def __init__(self, frequency_hz: float = 2.0, amplitude_deg: float = 10.0) -> None:
        self._f, self._a = float(frequency_hz), float(amplitude_deg)

    def connect(self) -> None:
        pass

    def close(self) -> None:
        pass

    @property
    def is_connected(self) -> bool:
        return True

    @property
    def running(self) -> bool:
        return True

    @property
    def frequency_hz(self) -> float:
        return self._f

    @property
    def amplitude_deg(self) -> float:
        return self._a

    def start(self, *, frequency_hz: float = 2.0, amplitude_deg: float = 10.0) -> None:
        self._f, self._a = float(frequency_hz), float(amplitude_deg)

    def stop(self) -> None:
        pass
