"""The three device families vibalign drives: abstract base classes and typing Protocols.

Implementations -- the simulator (:mod:`vibalign.sim`), the replayer
(:mod:`vibalign.session`), the real adapters (UR, VESC, remote vibrator, capture card,
ROS 2) and the test doubles -- subclass :class:`FrameSource`, :class:`ProbeRobot` or
:class:`Vibrator`.  These are :class:`abc.ABC` s: a class that forgets a method (say
``pose()``) cannot be instantiated, instead of inheriting an empty body that returns
``None``.  They also give the context-manager behaviour (``with device: ...`` connects
and closes), so one run loop serves live, simulated and replayed sessions.

For type hints on code that only *uses* a device, the structural Protocols
:class:`SupportsFrames`, :class:`SupportsProbeMoves` and :class:`SupportsVibration` accept
any object with the right methods (e.g. a third-party adapter that does not subclass).

Units: mm, degrees, seconds, Hz.  Moves are relative and expressed in the probe frame
(see :mod:`vibalign._types`).
"""

from __future__ import annotations

import abc
from typing import Protocol, runtime_checkable

import numpy as np

from .._types import FrameBatch, Pose, ProbeMove

__all__ = [
    "Device",
    "FrameSource",
    "ProbeRobot",
    "SupportsFrames",
    "SupportsProbeMoves",
    "SupportsVibration",
    "Vibrator",
]


class Device(abc.ABC):
    """Anything that must be connected before use and closed after."""

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the connection (idempotent)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the device; safe to call twice and after a fault."""

    @property
    @abc.abstractmethod
    def is_connected(self) -> bool:
        """Whether the device is usable now."""

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class FrameSource(Device):
    """Delivers B-mode frames at the probe's current pose.

    ``fs`` is the nominal frame rate (Hz) and ``frame_shape`` the ``(H, W)`` of each frame.
    ``acquire(n)`` blocks until ``n`` consecutive frames are in and returns them with their
    timestamps; it raises :class:`~vibalign.FrameTimeoutError` if the source stops
    delivering.
    """

    @property
    @abc.abstractmethod
    def fs(self) -> float:
        """Nominal frame rate (Hz)."""

    @property
    @abc.abstractmethod
    def frame_shape(self) -> tuple[int, int]:
        """``(H, W)`` of each frame."""

    @abc.abstractmethod
    def acquire(self, n_frames: int) -> FrameBatch:
        """The next ``n_frames`` consecutive frames and their timestamps."""

    @property
    def pixel_mm(self) -> tuple[float, float] | None:
        """``(row_mm, col_mm)``: the image's pixel size where the source knows it (the
        simulator does; a frame grabber does not), else ``None``."""
        return None


class ProbeRobot(Device):
    """A robot holding the probe.

    ``move(m)`` executes a relative move in the probe frame, waits until it is done and
    returns the move actually made (which may differ from ``m`` if the robot clipped or
    fell short).  ``stop()`` halts any motion at once and must be safe to call at any
    time, also after a fault.  ``set_reference(pose)`` sets the pose the robot's own
    travel limit is measured from: :func:`vibalign.control.restore` calls it with the
    start pose of each restoration, so travel counts from the restoration's start and not
    from ``connect()``.  Faults raise :class:`~vibalign.RobotFaultError`.
    """

    @abc.abstractmethod
    def pose(self) -> Pose:
        """The probe pose now (base frame, mm)."""

    @abc.abstractmethod
    def move(self, move: ProbeMove) -> ProbeMove:
        """Execute a relative move (probe frame); return the move actually made."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Halt any motion at once; never raises."""

    @abc.abstractmethod
    def set_reference(self, pose: Pose | None = None) -> None:
        """Measure travel from ``pose`` (the current pose when None) from now on."""


class Vibrator(Device):
    """The needle vibrator: turns the needle +-amplitude about its shaft at a frequency."""

    @property
    @abc.abstractmethod
    def running(self) -> bool:
        """Whether the needle is vibrating."""

    @property
    @abc.abstractmethod
    def frequency_hz(self) -> float:
        """Vibration frequency (Hz) last started with."""

    @property
    @abc.abstractmethod
    def amplitude_deg(self) -> float:
        """Vibration amplitude (deg, about the shaft) last started with."""

    @abc.abstractmethod
    def start(self, *, frequency_hz: float = 2.0, amplitude_deg: float = 10.0) -> None:
        """Start (or retune) the vibration."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop the vibration; safe at any time."""

    def readback(self, since: float) -> tuple[np.ndarray, np.ndarray]:
        """The motor angle the vibrator measured since ``since``: ``(t, angle_deg)``.

        ``t`` (s, strictly increasing) is on the clock of the frame timestamps
        (``time.monotonic()`` for live devices, the world clock in the simulator), so
        that :func:`~vibalign.energy.vibration_energy` can lock in to the motor's phase.
        A vibrator that cannot measure its angle raises :class:`~vibalign.DeviceError`.
        """
        from .._errors import DeviceError

        raise DeviceError(
            f"{type(self).__name__} reports no motor angle readback; use the 'tracked' metric"
        )


# -- typing only -------------------------------------------------------------------------
@runtime_checkable
class SupportsFrames(Protocol):
    """Structural type of a frame source (what :func:`vibalign.control.restore` uses)."""

    @property
    def fs(self) -> float: ...

    def acquire(self, n_frames: int) -> FrameBatch: ...


@runtime_checkable
class SupportsProbeMoves(Protocol):
    """Structural type of a probe robot (what :func:`vibalign.control.restore` uses)."""

    def pose(self) -> Pose: ...

    def move(self, move: ProbeMove) -> ProbeMove: ...

    def stop(self) -> None: ...

    def set_reference(self, pose: Pose | None = None) -> None: ...


@runtime_checkable
class SupportsVibration(Protocol):
    """Structural type of a vibrator (what :func:`vibalign.control.restore` uses)."""

    @property
    def running(self) -> bool: ...

    def start(self, *, frequency_hz: float = 2.0, amplitude_deg: float = 10.0) -> None: ...

    def stop(self) -> None: ...
