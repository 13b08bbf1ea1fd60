"""A test double of the subset of ``ur_rtde`` that :class:`URProbeRobot` uses.

Same class names, constructor signatures, method names and semantics as
``rtde_control.RTDEControlInterface`` / ``rtde_receive.RTDEReceiveInterface``:

* poses are ``[x, y, z, rx, ry, rz]`` in metres and an axis-angle vector in radians;
* ``moveL(pose, speed=0.25, acceleration=1.2, asynchronous=False) -> bool``; with
  ``asynchronous=True`` it returns at once and ``getAsyncOperationProgress()`` is >= 0
  while the move runs and < 0 once it is done; it returns False (no motion) when the
  arm is protective- or emergency-stopped;
* ``stopL(a=10.0, asynchronous=False)`` decelerates and ends the running move;
* ``isConnected()``, ``reconnect()``, ``disconnect()``, ``stopScript()``,
  ``isProgramRunning()``, ``isSteady()``; ``getActualTCPPose()``,
  ``isProtectiveStopped()``, ``isEmergencyStopped()``, ``getSafetyMode()`` (1 normal,
  3 protective stop, 7 robot e-stop) and ``getRobotMode()`` (7 running);
* constructing an interface for an unknown host raises ``RuntimeError`` as the real
  library does when it cannot connect.

A :class:`FakeURController` holds the simulated arm; register it under a host name.
Its ``inject_*`` hooks make faults happen part-way through the next move.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

CONTROLLERS: dict[str, FakeURController] = {}


class FakeURController:
    """The simulated arm behind both interfaces."""

    def __init__(self, host: str, tcp_pose=(0.4, -0.1, 0.3, 0.0, np.pi, 0.0), *, steps=4):
        self.host = host
        self.tcp = np.asarray(tcp_pose, dtype=float)
        self.steps = steps  # progress polls a move takes
        self.connected = True
        self.protective_stop = False
        self.emergency_stop = False
        self.moves: list[tuple[list[float], float, float, bool]] = []
        self.stops: list[float] = []
        self.script_running = True
        self._motion: list[np.ndarray] | None = None
        # fault injection for the next move: after this many progress polls
        self.pstop_after: int | None = None
        self.disconnect_after: int | None = None
        self.shortfall = 0.0  # fraction of the move the arm silently does not do
        self.stall = False  # the move never finishes
        CONTROLLERS[host] = self

    # -- motion --------------------------------------------------------------------
    def start_motion(self, target) -> None:
        target = np.asarray(target, dtype=float)
        goal_frac = 1.0 - self.shortfall
        rots = Rotation.from_rotvec([self.tcp[3:], target[3:]])
        slerp = Slerp([0.0, 1.0], rots)
        path = []
        for k in range(1, self.steps + 1):
            s = goal_frac * k / self.steps
            p = self.tcp[:3] + s * (target[:3] - self.tcp[:3])
            r = slerp([s]).as_rotvec()[0]
            path.append(np.concatenate([p, r]))
        self._motion = path
        self._polls = 0

    def progress(self) -> int:
        if self._motion is None:
            return -1
        self._polls += 1
        if self.pstop_after is not None and self._polls > self.pstop_after:
            self.protective_stop, self._motion, self.pstop_after = True, None, None
            return -1
        if self.disconnect_after is not None and self._polls > self.disconnect_after:
            self.connected, self._motion, self.disconnect_after = False, None, None
            return -1
        if self.stall:
            return 0
        self.tcp = self._motion.pop(0)
        if not self._motion:
            self._motion = None
            return -1
        return self._polls

    def stop(self, a: float) -> None:
        self.stops.append(float(a))
        self._motion = None


def _controller(hostname: str) -> FakeURController:
    try:
        return CONTROLLERS[hostname]
    except KeyError:
        raise RuntimeError(f"Failed to connect to RTDE server at {hostname}") from None


def _pose6(pose) -> list[float]:
    v = [float(x) for x in pose]
    if len(v) != 6 or not all(np.isfinite(v)):
        raise TypeError("pose must be 6 finite floats")
    return v


class RTDEControlInterface:
    def __init__(self, hostname, frequency=-1.0, flags=0, ur_cap_port=50002, rt_priority=0):
        self._c = _controller(hostname)
        if not self._c.connected:
            raise RuntimeError(f"Failed to connect to RTDE server at {hostname}")

    def moveL(self, pose, speed=0.25, acceleration=1.2, asynchronous=False) -> bool:
        c = self._c
        pose = _pose6(pose)
        if not c.connected or c.protective_stop or c.emergency_stop:
            return False
        if not (0 < speed <= 3.0 and 0 < acceleration <= 150.0):
            return False
        c.moves.append((pose, float(speed), float(acceleration), bool(asynchronous)))
        c.start_motion(pose)
        if not asynchronous:
            while c.progress() >= 0:
                pass
            return not c.protective_stop and c.connected
        return True

    def getAsyncOperationProgress(self) -> int:
        return self._c.progress()

    def stopL(self, a=10.0, asynchronous=False) -> None:
        if not self._c.connected:
            raise RuntimeError("RTDE control interface is not connected")
        self._c.stop(a)

    def isConnected(self) -> bool:
        return self._c.connected

    def reconnect(self) -> bool:
        return self._c.connected

    def disconnect(self) -> None:
        self._c.script_running = False

    def stopScript(self) -> None:
        self._c.script_running = False

    def isProgramRunning(self) -> bool:
        return self._c.script_running

    def isSteady(self) -> bool:
        return self._c._motion is None


class RTDEReceiveInterface:
    def __init__(
        self,
        hostname,
        frequency=-1.0,
        variables=(),
        verbose=False,
        use_upper_range_registers=False,
        rt_priority=0,
    ):
        self._c = _controller(hostname)
        if not self._c.connected:
            raise RuntimeError(f"Failed to connect to RTDE server at {hostname}")

    def getActualTCPPose(self) -> list[float]:
        return [float(x) for x in self._c.tcp]

    def isProtectiveStopped(self) -> bool:
        return self._c.protective_stop

    def isEmergencyStopped(self) -> bool:
        return self._c.emergency_stop

    def getSafetyMode(self) -> int:
        if self._c.emergency_stop:
            return 7
        return 3 if self._c.protective_stop else 1

    def getRobotMode(self) -> int:
        return 7

    def isConnected(self) -> bool:
        return self._c.connected

    def reconnect(self) -> bool:
        return self._c.connected

    def disconnect(self) -> None:
        pass


INTERFACES = (RTDEControlInterface, RTDEReceiveInterface)
