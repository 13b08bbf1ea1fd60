"""Bounds on relative probe moves shared by the robot adapters (UR, ROS)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .._types import Pose, ProbeMove

__all__ = ["angle_deg", "bound_move", "move_between", "pose_error", "travel"]


def angle_deg(r: np.ndarray) -> float:
    """Rotation angle (deg) of a rotation matrix."""
    return float(np.linalg.norm(Rotation.from_matrix(r).as_rotvec(degrees=True)))


def travel(pose: Pose, reference: Pose) -> tuple[float, float]:
    """Distance (mm) and rotation angle (deg) of ``pose`` from ``reference``."""
    d = reference.rotation.T @ (pose.position_mm - reference.position_mm)
    return float(np.linalg.norm(d)), angle_deg(reference.rotation.T @ pose.rotation)


def pose_error(actual: Pose, target: Pose) -> tuple[float, float]:
    """Position error (mm) and rotation error (deg) between two poses."""
    return (
        float(np.linalg.norm(actual.position_mm - target.position_mm)),
        angle_deg(target.rotation.T @ actual.rotation),
    )


def move_between(start: Pose, end: Pose, *, pivot_mm=(0.0, 0.0, 0.0)) -> ProbeMove:
    """The :class:`ProbeMove` (about ``pivot_mm``) that takes ``start`` to ``end``.

    The inverse of :meth:`Pose.moved`: ``start.moved(move_between(start, end)) == end``.
    """
    pivot = np.asarray(pivot_mm, dtype=float)
    d_rot = start.rotation.T @ end.rotation
    t_rel = start.rotation.T @ (end.position_mm - start.position_mm)
    translation = t_rel - pivot + d_rot @ pivot
    rotvec = Rotation.from_matrix(d_rot).as_rotvec(degrees=True)
    return ProbeMove(tuple(translation), tuple(rotvec))


def bound_move(
    move: ProbeMove, start: Pose, reference: Pose, limits, *, pivot_mm=(0.0, 0.0, 0.0)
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
    nt, nr = float(np.linalg.norm(t)), float(np.linalg.norm(r))
    scale = 1.0
    if nt > limits.max_step_mm:
        scale = min(scale, limits.max_step_mm / nt)
    if nr > limits.max_step_deg:
        scale = min(scale, limits.max_step_deg / nr)
    t0, r0 = travel(start, reference)
    lim_t = max(limits.max_travel_mm, t0)
    lim_r = max(limits.max_travel_deg, r0)

    def fits(s: float) -> bool:
        p = start.moved(ProbeMove(tuple(t * s), tuple(r * s)), pivot_mm=pivot_mm)
        tt, rr = travel(p, reference)
        return tt <= lim_t + 1e-9 and rr <= lim_r + 1e-9

    reason = "step limit" if scale < 1.0 else ""
    if not fits(scale):
        lo, hi = 0.0, scale
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        scale, reason = lo, "travel limit"
    if scale >= 1.0:
        return move, ""
    if nt * scale < 1e-6 and nr * scale < 1e-6:
        return ProbeMove(), reason
    return ProbeMove(tuple(t * scale), tuple(r * scale)), reason
