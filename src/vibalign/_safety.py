"""Bounds on every commanded probe motion, shared by the run loop, the simulator and the
robot adapters.

A bottom-layer module (it imports only :mod:`vibalign._types`, :mod:`vibalign._errors`
and :mod:`vibalign._settings`) so that hardware and simulator code can bound moves
without importing the control layer:

* :class:`SafetyLimits` -- max step and max travel from the restoration's start;
* :func:`clip_move` -- one scalar move along the restoration axis (the run loop);
* :func:`bound_move` -- a full 6-DoF :class:`~vibalign.ProbeMove` (the robot adapters);
* :func:`scale_to_fit` -- the step-then-bisect rule both use, for any admissible region
  (the simulator's workspace, an adapter's travel limit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated, ClassVar

import numpy as np
from pydantic import Field

from ._settings import Settings
from ._types import Axis, Pose, ProbeMove

_Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]

__all__ = [
    "SafetyLimits",
    "angle_deg",
    "bound_move",
    "clip_move",
    "scale_to_fit",
    "travel",
]


class SafetyLimits(Settings):
    """Hard bounds on every commanded move, whatever the controller asks for.

    Parameters
    ----------
    max_step_mm, max_step_deg : float
        Largest single move along the restoration axis.
    max_travel_mm, max_travel_deg : float
        Largest excursion from the start pose of the restoration.
    """

    error_prefix: ClassVar[str] = "limits."

    max_step_mm: _Positive = 2.0
    max_step_deg: _Positive = 5.0
    max_travel_mm: _Positive = 10.0
    max_travel_deg: _Positive = 20.0

    def max_step(self, axis: Axis | str) -> float:
        return self.max_step_mm if _one_axis(axis) is Axis.TRANSLATION else self.max_step_deg

    def max_travel(self, axis: Axis | str) -> float:
        return self.max_travel_mm if _one_axis(axis) is Axis.TRANSLATION else self.max_travel_deg


def _one_axis(axis: Axis | str) -> Axis:
    axis = Axis(axis)
    if axis is Axis.BOTH:  # never pick one unit's limit for a two-axis move by accident
        raise ValueError("axis 'both' has one limit per axis: ask for translation or rotation")
    return axis


def clip_move(
    move: float, position: float, *, axis: Axis | str, limits: SafetyLimits
) -> tuple[float, bool]:
    """Bound a requested move by the step and travel limits.

    Parameters
    ----------
    move : float
        Requested relative move along ``axis`` (mm or deg).
    position : float
        Current measured displacement from the start pose (mm or deg).
    axis : Axis
    limits : SafetyLimits

    Returns
    -------
    sent : float
        The move to send: ``|sent| <= max_step`` and the target stays within
        ``+-max_travel`` (a probe already outside is never pushed further out).
        ``sent`` has the sign of ``move`` or is 0.
    clipped : bool
        True when ``sent`` differs from ``move``.
    """
    move = float(move)
    if not math.isfinite(move):
        return 0.0, True
    step = limits.max_step(axis)
    reach = limits.max_travel(axis)
    sent = min(max(move, -step), step)
    lo, hi = min(-reach, position), max(reach, position)
    target = min(max(position + sent, lo), hi)
    sent = target - position
    if abs(sent) > abs(move):  # rounding guard
        sent = move
    return sent, not math.isclose(sent, move, rel_tol=0.0, abs_tol=1e-12)


def angle_deg(r: np.ndarray) -> float:
    """Rotation angle (deg) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return float(np.linalg.norm(Rotation.from_matrix(r).as_rotvec(degrees=True)))


def travel(pose: Pose, reference: Pose) -> tuple[float, float]:
    """Distance (mm) and rotation angle (deg) of ``pose`` from ``reference``."""
    d = reference.rotation.T @ (pose.position_mm - reference.position_mm)
    return float(np.linalg.norm(d)), angle_deg(reference.rotation.T @ pose.rotation)


def scale_to_fit(
    move: ProbeMove, *, max_step_mm: float, max_step_deg: float, fits: Callable[[float], bool]
) -> tuple[float, str]:
    """The largest scale ``s <= 1`` of ``move`` within the step limits and ``fits(s)``.

    The step limits bound the norm of the translation (mm) and the rotation angle (deg);
    ``fits(s)`` says whether the target reached by ``s * move`` is admissible (assumed
    true at ``s = 0`` and admissible scales to form an interval from 0).  The scale is
    found by bisection (40 halvings) when the step-limited move does not fit.

    Returns
    -------
    scale : float
        In ``[0, 1]``.
    reason : str
        "" (``scale == 1``), "step limit" or "travel limit" (``fits`` cut it).
    """
    nt = float(np.linalg.norm(move.translation_mm))
    nr = float(np.linalg.norm(move.rotation_deg))
    scale = 1.0
    if nt > max_step_mm:
        scale = min(scale, max_step_mm / nt)
    if nr > max_step_deg:
        scale = min(scale, max_step_deg / nr)
    reason = "step limit" if scale < 1.0 else ""
    if not fits(scale):
        lo, hi = 0.0, scale
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        scale, reason = lo, "travel limit"
    return scale, reason


def bound_move(
    move: ProbeMove, start: Pose, reference: Pose, limits: SafetyLimits, *, pivot_mm=(0.0, 0.0, 0.0)
) -> tuple[ProbeMove, str]:
    """Shorten ``move`` to the step and travel limits; ``(bounded, reason)``.

    The step limit bounds the norm of the translation (``limits.max_step_mm``) and the
    rotation angle (``limits.max_step_deg``) of one move; the travel limit bounds the
    target's distance and angle from ``reference`` (``max_travel_mm`` / ``max_travel_deg``;
    a probe already outside may move, but not further out).  The move is scaled down as a
    whole, so its direction is kept.  ``reason`` is "" (unchanged), "step limit" or
    "travel limit"; a move scaled to (almost) nothing becomes the zero move.
    """
    t = np.asarray(move.translation_mm)
    r = np.asarray(move.rotation_deg)
    t0, r0 = travel(start, reference)
    lim_t = max(limits.max_travel_mm, t0)
    lim_r = max(limits.max_travel_deg, r0)

    def fits(s: float) -> bool:
        p = start.moved(ProbeMove(tuple(t * s), tuple(r * s)), pivot_mm=pivot_mm)
        tt, rr = travel(p, reference)
        return tt <= lim_t + 1e-9 and rr <= lim_r + 1e-9

    scale, reason = scale_to_fit(
        move, max_step_mm=limits.max_step_mm, max_step_deg=limits.max_step_deg, fits=fits
    )
    if scale >= 1.0:
        return move, ""
    if float(np.linalg.norm(t)) * scale < 1e-6 and float(np.linalg.norm(r)) * scale < 1e-6:
        return ProbeMove(), reason
    return ProbeMove(tuple(t * scale), tuple(r * scale)), reason
