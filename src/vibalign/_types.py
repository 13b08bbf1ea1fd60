"""Small value types shared by every part of the package.

Conventions (see docs/architecture.md):

* Probe frame {p}: x = lateral (along the transducer array, image columns),
  y = elevation (normal to the image plane), z = axial (depth into tissue, image rows).
* Lengths in millimetres, angles in degrees, time in seconds, rates in Hz.
* A :class:`Pose` maps probe-frame coordinates to world coordinates.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Axis", "FrameBatch", "Pose", "ProbeMove", "Status"]


def _rotation():
    # scipy.spatial takes ~0.8 s to import: load it only when a pose is turned
    from scipy.spatial.transform import Rotation

    return Rotation


class Axis(str, enum.Enum):
    """The degree of freedom a restoration acts on."""

    TRANSLATION = "translation"  # mm along the probe's elevation axis (y)
    ROTATION = "rotation"  # deg about the probe's vertical axis (z)
    BOTH = "both"  # translation and rotation together (the combined restoration)

    @property
    def unit(self) -> str:
        return {"translation": "mm", "rotation": "deg"}.get(self.value, "mm, deg")

    @property
    def truth_key(self) -> str:
        """The simulator ground-truth key of the offset along this axis (``both``: the
        translation's; its rotation is ``Axis.ROTATION.truth_key``)."""
        return "rotation_deg" if self is Axis.ROTATION else "offset_mm"

    @property
    def single(self) -> tuple[Axis, ...]:
        """The one-axis components: ``(self,)``, or translation and rotation for BOTH."""
        return (Axis.TRANSLATION, Axis.ROTATION) if self is Axis.BOTH else (self,)


class Status(str, enum.Enum):
    """How a restoration, a recording or a live run ended (one vocabulary for all three).

    A ``str`` enum: ``Status.CONVERGED == "converged"`` and session files store the value.
    """

    RUNNING = "running"
    # restore
    CONVERGED = "converged"
    BUDGET = "budget"  # the window budget (max_positions) spent: at the best estimate
    MAX_ITERATIONS = "max_iterations"
    MAX_WALL_TIME = "max_wall_time"
    TRAVEL_LIMIT = "travel_limit"
    NO_SIGNAL = "no_signal"
    STOPPED = "stopped"  # the operator's Stop (StopRequested)
    # record and live
    OK = "ok"
    SOURCE_ENDED = "source_ended"
    INTERRUPTED = "interrupted"
    WRITE_ERROR = "write_error"
    # faults (any loop)
    ROBOT_FAULT = "robot_fault"
    FRAME_TIMEOUT = "frame_timeout"
    VIBRATOR_FAULT = "vibrator_fault"
    DEVICE_ERROR = "device_error"
    ERROR = "error"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)


@dataclass(frozen=True)
class ProbeMove:
    """A relative motion expressed in the probe frame.

    Parameters
    ----------
    translation_mm : (3,) array_like
        Translation (x lateral, y elevation, z axial) in mm.
    rotation_deg : (3,) array_like
        Rotation vector (axis * angle) in degrees about the probe axes, applied about
        the robot's configured pivot.
    """

    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        t = tuple(float(v) for v in self.translation_mm)
        r = tuple(float(v) for v in self.rotation_deg)
        if len(t) != 3 or len(r) != 3:
            raise ValueError("ProbeMove: translation_mm and rotation_deg need 3 components each")
        if not all(np.isfinite(t + r)):
            raise ValueError("ProbeMove: components must be finite")
        object.__setattr__(self, "translation_mm", t)
        object.__setattr__(self, "rotation_deg", r)

    @classmethod
    def along(cls, axis: Axis | str, amount: float) -> ProbeMove:
        """A move of ``amount`` (mm or deg) along one restoration axis."""
        axis = Axis(axis)
        if axis is Axis.BOTH:
            raise ValueError("ProbeMove.along: give one axis (use ProbeMove.combined for both)")
        if axis is Axis.TRANSLATION:
            return cls(translation_mm=(0.0, float(amount), 0.0))
        return cls(rotation_deg=(0.0, 0.0, float(amount)))

    @classmethod
    def combined(cls, mm: float, deg: float) -> ProbeMove:
        """``mm`` along the elevation axis and ``deg`` about the vertical axis at once."""
        return cls(translation_mm=(0.0, float(mm), 0.0), rotation_deg=(0.0, 0.0, float(deg)))

    def amount(self, axis: Axis | str) -> float:
        """The component of this move along one restoration axis."""
        axis = Axis(axis)
        if axis is Axis.BOTH:
            raise ValueError("ProbeMove.amount: give one axis, translation or rotation")
        return self.translation_mm[1] if axis is Axis.TRANSLATION else self.rotation_deg[2]

    @property
    def is_zero(self) -> bool:
        return not any(self.translation_mm) and not any(self.rotation_deg)


@dataclass(frozen=True)
class Pose:
    """A rigid pose: world position (mm) and orientation of the probe frame.

    ``rotation`` is a (3, 3) matrix whose columns are the probe axes in world coordinates.
    """

    position_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        p = np.asarray(self.position_mm, dtype=float).reshape(3).copy()
        r = np.asarray(self.rotation, dtype=float).reshape(3, 3).copy()
        p.flags.writeable = False
        r.flags.writeable = False
        object.__setattr__(self, "position_mm", p)
        object.__setattr__(self, "rotation", r)

    @classmethod
    def from_rotvec(cls, position_mm, rotvec_deg) -> Pose:
        return cls(
            position_mm,
            _rotation().from_rotvec(np.asarray(rotvec_deg, float), degrees=True).as_matrix(),
        )

    @property
    def rotvec_deg(self) -> np.ndarray:
        return _rotation().from_matrix(self.rotation).as_rotvec(degrees=True)

    def as_vector(self) -> np.ndarray:
        """``[x, y, z, rx, ry, rz]`` in mm and degrees (rotation vector)."""
        return np.concatenate([self.position_mm, self.rotvec_deg])

    def moved(self, move: ProbeMove, *, pivot_mm=(0.0, 0.0, 0.0)) -> Pose:
        """The pose after a relative ``move`` in this pose's probe frame.

        The rotation turns about ``pivot_mm`` (a point given in the probe frame).
        """
        pivot_world = self.position_mm + self.rotation @ np.asarray(pivot_mm, float)
        d_rot = _rotation().from_rotvec(np.asarray(move.rotation_deg), degrees=True).as_matrix()
        new_rot = self.rotation @ d_rot
        # rotate the probe origin about the pivot, then translate in the (old) probe frame
        origin = pivot_world + new_rot @ (-np.asarray(pivot_mm, float))
        origin = origin + self.rotation @ np.asarray(move.translation_mm)
        return Pose(origin, new_rot)

    def relative_to(self, other: Pose) -> np.ndarray:
        """``[dx, dy, dz, rx, ry, rz]`` of this pose in ``other``'s probe frame (mm, deg)."""
        r_rel = other.rotation.T @ self.rotation
        t_rel = other.rotation.T @ (self.position_mm - other.position_mm)
        return np.concatenate([t_rel, _rotation().from_matrix(r_rel).as_rotvec(degrees=True)])


@dataclass(frozen=True)
class FrameBatch:
    """A run of B-mode frames with their timing.

    Parameters
    ----------
    frames : (T, H, W) ndarray
        Grey-level frames as acquired (uint8, uint16 or float).
    fs : float
        Nominal frame rate in Hz.
    timestamps : (T,) ndarray of float or None
        Acquisition time of each frame in seconds, where known.
    meta : dict
        Source-specific facts (path, device, dropped-frame counts, pose...).
    """

    frames: np.ndarray
    fs: float
    timestamps: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.frames.ndim != 3:
            raise ValueError(f"FrameBatch: frames must be (T, H, W), got shape {self.frames.shape}")
        if not (np.isfinite(self.fs) and self.fs > 0):
            raise ValueError(f"FrameBatch: fs must be a positive frame rate in Hz, got {self.fs}")
        if self.timestamps is not None:
            ts = np.asarray(self.timestamps, dtype=float)
            if ts.shape != (self.frames.shape[0],):
                raise ValueError(
                    f"FrameBatch: {ts.shape[0]} timestamps for {self.frames.shape[0]} frames"
                )
            object.__setattr__(self, "timestamps", ts)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.frames.shape[1]), int(self.frames.shape[2]))
