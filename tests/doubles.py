"""Test doubles implementing the device base classes over an analytic energy landscape.

:class:`AnalyticWorld` synthesises frames whose band energy E_avg (as computed by
``vibalign.energy``) follows ``landscape(x)`` of the true misalignment ``x`` along one
axis, plus white noise, so the restoration loop can be tested without the simulator.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from vibalign import Axis, FrameBatch, FrameTimeoutError, Pose, ProbeMove, RobotFaultError
from vibalign.hardware import FrameSource, ProbeRobot, Vibrator


def gaussian(width: float, *, peak: float = 1.0, center: float = 0.0, floor: float = 0.0):
    return lambda x: floor + peak * math.exp(-0.5 * ((x - center) / width) ** 2)


def lorentzian(width: float, *, peak: float = 1.0, center: float = 0.0):
    return lambda x: peak / (1.0 + ((x - center) / width) ** 2)


def plateau(half_width: float, edge: float, *, peak: float = 1.0):
    """Flat top of ``peak`` for ``|x| < half_width`` with Gaussian shoulders."""

    def f(x):
        d = max(abs(x) - half_width, 0.0)
        return peak * math.exp(-0.5 * (d / edge) ** 2)

    return f


def with_local_max(base, *, at: float, height: float, width: float = 0.3):
    """``base`` plus a narrow bump (a local maximum) at ``at``."""
    return lambda x: base(x) + height * math.exp(-0.5 * ((x - at) / width) ** 2)


class DoubleVibrator(Vibrator):
    def __init__(self, running: bool = True):
        self._running = running
        self.starts = 0
        self.stops = 0
        self._f, self._a = 2.0, 10.0

    def connect(self):
        pass

    def close(self):
        pass

    @property
    def is_connected(self):
        return True

    @property
    def running(self):
        return self._running

    @property
    def frequency_hz(self):
        return self._f

    @property
    def amplitude_deg(self):
        return self._a

    def start(self, *, frequency_hz=2.0, amplitude_deg=10.0):
        self._running, self._f, self._a = True, frequency_hz, amplitude_deg
        self.starts += 1

    def stop(self):
        self._running = False
        self.stops += 1


class DoubleRobot(ProbeRobot):
    """Records every move and stop; raises RobotFaultError on move number ``fault_on_move``."""

    def __init__(self, world: AnalyticWorld, fault_on_move: int | None = None):
        self.world = world
        self._pose = Pose()
        self.moves: list[ProbeMove] = []
        self.stops = 0
        self.fault_on_move = fault_on_move
        self.moving = False
        self.references: list[Pose] = []  # every set_reference, in order

    def connect(self):
        pass

    def close(self):
        pass

    @property
    def is_connected(self):
        return True

    def pose(self):
        return self._pose

    def set_reference(self, pose=None):
        self.references.append(self._pose if pose is None else pose)

    def move(self, move):
        if self.fault_on_move is not None and len(self.moves) + 1 >= self.fault_on_move:
            self.moving = True  # a fault mid-motion: only stop() ends it
            raise RobotFaultError("protective stop (test double)")
        self.moves.append(move)
        self._pose = self._pose.moved(move)
        self.world.clock += 0.2
        return move

    def stop(self):
        self.stops += 1
        self.moving = False


class DoubleSource(FrameSource):
    def __init__(self, world: AnalyticWorld, timeout_on: int | None = None):
        self.world = world
        self.calls = 0
        self.timeout_on = timeout_on

    def connect(self):
        pass

    def close(self):
        pass

    @property
    def is_connected(self):
        return True

    @property
    def fs(self):
        return self.world.fs

    @property
    def frame_shape(self):
        return self.world.shape

    def acquire(self, n_frames):
        self.calls += 1
        if self.timeout_on is not None and self.calls >= self.timeout_on:
            raise FrameTimeoutError("no frame within 1 s (test double)")
        return self.world.frames(n_frames)


class AnalyticWorld:
    """A world whose E_avg follows ``landscape(true misalignment)``.

    Parameters
    ----------
    landscape : callable
        Energy (E_avg) as a function of the true misalignment along ``axis``.
    axis : Axis
    offset : float
        Initial true misalignment (mm or deg).
    energy_noise : float
        Relative noise of the vibration amplitude per window.
    pixel_noise : float
        Standard deviation of white pixel noise (sets the off-band noise floor).
    vibrating : bool
        False: no vibration at all (no-signal tests).
    """

    def __init__(
        self,
        landscape: Callable[[float], float],
        *,
        axis: Axis | str = Axis.TRANSLATION,
        offset: float = 0.0,
        fs: float = 20.0,
        shape: tuple[int, int] = (16, 16),
        energy_noise: float = 0.02,
        pixel_noise: float = 0.02,
        seed: int = 0,
        vibrating: bool = True,
        fault_on_move: int | None = None,
        timeout_on: int | None = None,
        vibrator_running: bool = True,
    ):
        self.landscape = landscape
        self.axis = Axis(axis)
        self.offset = float(offset)
        self.fs = float(fs)
        self.shape = tuple(shape)
        self.energy_noise = energy_noise
        self.pixel_noise = pixel_noise
        self.rng = np.random.default_rng(seed)
        self.vibrating = vibrating
        self.clock = 0.0
        self.robot = DoubleRobot(self, fault_on_move)
        self.source = DoubleSource(self, timeout_on)
        self.vibrator = DoubleVibrator(vibrator_running)
        h = self.shape[0]
        self.mask = np.zeros(self.shape, bool)
        self.mask[: max(1, h // 4), :] = True

    @property
    def misalignment(self) -> float:
        rel = self.robot.pose().as_vector()
        moved = rel[1] if self.axis is Axis.TRANSLATION else rel[5]
        return self.offset + float(moved)

    def truth(self) -> dict[str, float]:
        x = self.misalignment
        if self.axis is Axis.TRANSLATION:
            return {"offset_mm": x, "rotation_deg": 0.0}
        return {"offset_mm": 0.0, "rotation_deg": x}

    def frames(self, n: int) -> FrameBatch:
        t = self.clock + np.arange(n) / self.fs
        e = max(self.landscape(self.misalignment), 0.0)
        e *= max(1.0 + self.energy_noise * self.rng.standard_normal(), 0.0)
        frac = self.mask.mean()
        # a sine at 2 Hz on masked pixels: per-pixel band energy a^2 T / 2
        amp = math.sqrt(2.0 * e / (frac * n)) if self.vibrating and self.vibrator.running else 0.0
        sig = amp * np.sin(2 * np.pi * 2.0 * t)
        frames = 0.5 + self.pixel_noise * self.rng.standard_normal((n, *self.shape))
        frames[:, self.mask] += sig[:, None]
        self.clock += n / self.fs
        return FrameBatch(frames=frames, fs=self.fs, timestamps=t)


class NoPixelSizeSource(FrameSource):
    """The simulator's frames from a source that does not know its pixel size."""

    def __init__(self, inner):
        self.inner = inner

    fs = property(lambda self: self.inner.fs)
    frame_shape = property(lambda self: self.inner.frame_shape)

    def connect(self):
        self.inner.connect()

    @property
    def is_connected(self):
        return self.inner.is_connected

    def close(self):
        self.inner.close()

    def acquire(self, n_frames):
        return self.inner.acquire(n_frames)
