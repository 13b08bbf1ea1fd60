"""Simulated devices: the robot, the frame source and the vibrator of a :class:`SimWorld`.

Each subclasses its base class from :mod:`vibalign.hardware.base` and shares the world's
clock.  They start connected (the world is live) and support fault injection for tests.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .._errors import (
    DeviceError,
    FrameTimeoutError,
    InputError,
    RobotFaultError,
    VibratorFaultError,
)
from .._safety import scale_to_fit
from .._types import FrameBatch, Pose, ProbeMove
from ..hardware.base import FrameSource, ProbeRobot, Vibrator

if TYPE_CHECKING:
    from ._world import SimWorld

__all__ = ["SimFrameSource", "SimProbeRobot", "SimVibrator"]


class _SimDevice:
    _name = "device"

    def __init__(self, world: SimWorld):
        self._world = world
        self._connected = True

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _require(self) -> None:
        if not self._connected:
            raise DeviceError(f"simulated {self._name} is closed; call connect() first")


class SimProbeRobot(_SimDevice, ProbeRobot):
    """A robot holding the probe: bounded relative moves in the probe frame.

    Moves turn about the configured pivot (``RobotConfig.pivot_mm``).  A move longer than
    ``max_step_mm`` / ``max_step_deg`` or leaving the workspace is scaled down, and the
    move actually made is returned.  Moves take simulated time.
    """

    _name = "robot"

    def __init__(self, world: SimWorld):
        super().__init__(world)
        self._fault: str | None = None
        self.moves: list[tuple[ProbeMove, ProbeMove]] = []  # (requested, made)
        self.stops = 0
        self.reference: Pose = world.pose

    def pose(self) -> Pose:
        self._require()
        return self._world.pose

    def set_reference(self, pose: Pose | None = None) -> None:
        """Record the pose travel is measured from (the current pose when None).

        The simulated robot bounds its moves by its workspace around the aligned pose
        (``RobotConfig.workspace_mm``/``_deg``), not by travel; the reference is kept for
        inspection (``robot.reference``) and :func:`vibalign.control.restore`'s own
        travel limit.
        """
        self._require()
        self.reference = self._world.pose if pose is None else pose

    def inject_fault(self, message: str = "protective stop") -> None:
        """Make the next :meth:`move` raise :class:`~vibalign.RobotFaultError`."""
        self._fault = str(message)

    def _inside(self, pose: Pose) -> bool:
        rc = self._world.robot_config
        piv = self._world.pivot_world(pose)
        drift = self._world._drift_mm()
        off = piv - np.array([0.0, drift, 0.0]) - np.asarray(rc.pivot_mm)
        tilt = np.degrees(np.linalg.norm(Pose(rotation=pose.rotation).rotvec_deg) * np.pi / 180)
        return bool(np.linalg.norm(off) <= rc.workspace_mm + 1e-9 and tilt <= rc.workspace_deg)

    def move(self, move: ProbeMove) -> ProbeMove:
        """Execute ``move`` (clipped to the step and workspace limits); return what was made."""
        self._require()
        if not isinstance(move, ProbeMove):
            raise InputError(f"move: expected a ProbeMove, got {type(move).__name__}")
        if self._fault is not None:
            msg, self._fault = self._fault, None
            self.stop()
            raise RobotFaultError(f"simulated robot fault: {msg}")
        rc = self._world.robot_config
        t = np.asarray(move.translation_mm)
        r = np.asarray(move.rotation_deg)

        def target(sc: float) -> Pose:
            m = ProbeMove(tuple(t * sc), tuple(r * sc))
            return self._world.pose.moved(m, pivot_mm=rc.pivot_mm)

        scale, _ = scale_to_fit(
            move,
            max_step_mm=rc.max_step_mm,
            max_step_deg=rc.max_step_deg,
            fits=lambda sc: self._inside(target(sc)),
        )
        made = ProbeMove(tuple(t * scale), tuple(r * scale))
        self._world.set_pose(target(scale))
        dur = max(
            float(np.linalg.norm(made.translation_mm)) / rc.speed_mm_s,
            float(np.linalg.norm(made.rotation_deg)) / rc.speed_deg_s,
        )
        self._world.advance(dur + (rc.settle_s if not made.is_zero else 0.0))
        self.moves.append((move, made))
        return made

    def stop(self) -> None:
        """Halt motion (moves are atomic here, so this only counts); always safe."""
        self.stops += 1


class SimFrameSource(_SimDevice, FrameSource):
    """Frames of the simulated probe at its current pose."""

    _name = "frame source"

    def __init__(self, world: SimWorld):
        super().__init__(world)
        self._timeout = False

    @property
    def fs(self) -> float:
        return float(self._world.imaging.fs)

    @property
    def frame_shape(self) -> tuple[int, int]:
        return tuple(self._world.imaging.shape)  # type: ignore[return-value]

    @property
    def pixel_mm(self) -> tuple[float, float]:
        dz, dx = self._world.imaging.pixel_mm
        return (float(dz), float(dx))

    def inject_timeout(self) -> None:
        """Make the next :meth:`acquire` raise :class:`~vibalign.FrameTimeoutError`."""
        self._timeout = True

    def acquire(self, n_frames: int) -> FrameBatch:
        self._require()
        if self._timeout:
            self._timeout = False
            self._world.advance(1.0)
            raise FrameTimeoutError("simulated frame source: no frame within 1.0 s")
        return self._world.acquire(n_frames)


class SimVibrator(_SimDevice, Vibrator):
    """The needle vibrator: turns the shaft +-amplitude_deg at frequency_hz."""

    _name = "vibrator"

    def __init__(self, world: SimWorld):
        super().__init__(world)
        self._running = False
        self._f = 2.0
        self._amp = 10.0
        self._fault: str | None = None

    @property
    def running(self) -> bool:
        return self._running

    @property
    def frequency_hz(self) -> float:
        return self._f

    @property
    def amplitude_deg(self) -> float:
        return self._amp

    def inject_fault(self, message: str = "motor controller not answering") -> None:
        """Make the next :meth:`start` raise :class:`~vibalign.VibratorFaultError`."""
        self._fault = str(message)

    def start(self, *, frequency_hz: float = 2.0, amplitude_deg: float = 10.0) -> None:
        self._require()
        if self._fault is not None:
            msg, self._fault = self._fault, None
            self._running = False
            raise VibratorFaultError(f"simulated vibrator fault: {msg}")
        f, a = float(frequency_hz), float(amplitude_deg)
        if not (math.isfinite(f) and 0.0 < f <= 50.0):
            raise InputError(f"vibrator: frequency_hz must be in (0, 50] Hz, got {frequency_hz}")
        if not (math.isfinite(a) and 0.0 < a <= 45.0):
            raise InputError(
                f"vibrator: amplitude_deg must be in (0, 45] degrees, got {amplitude_deg}"
            )
        self._f, self._amp, self._running = f, a, True
        self._world.log_motor(self._world.clock, f, a)

    def stop(self) -> None:
        if self._running:
            self._world.log_motor(self._world.clock, 0.0, 0.0)
        self._running = False

    readback_hz = 100.0  # samples per second of the simulated encoder readout

    def readback(self, since: float) -> tuple[np.ndarray, np.ndarray]:
        """The motor angle actually turned (deg) since ``since`` (s, world clock).

        Sampled at :attr:`readback_hz` on the world clock (the frames' clock); it shows
        what the motor did, frequency and amplitude jitter included (0 while stopped).
        """
        self._require()
        return self._world.motor_readback(since, rate_hz=self.readback_hz)
