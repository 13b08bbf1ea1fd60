"""The run loop: acquire, measure, decide, move (bounded), record.

One driver (:func:`_drive`) runs both :func:`restore` (with the controller) and
:func:`record` (no controller, nothing moves): the same acquisition, the same
measurement (:func:`vibalign.energy.measure`), the same records and fault handling.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from .. import __version__
from .._errors import (
    DeviceError,
    FrameTimeoutError,
    InputError,
    RobotFaultError,
    SourceEndedError,
    StopRequested,
    VibratorFaultError,
)
from .._types import Axis, Pose, ProbeMove, Status
from ..energy import (
    Measurement,
    MeasureSettings,
    bandpass_energy,
    energy_metric,
    locate_needle,
    measure,
    needle_echo,
    validate_band,
)
from ..session import Acquisition, Session
from ._combined import (
    CombinedObservation,
    combined_step,
    initial_combined_state,
    shaft_view,
)
from ._config import RestoreConfig, clip_move
from ._controller import Observation, initial_state, step

__all__ = ["axis_position", "measure_settings", "record", "restore", "split_window_spread"]

#: An outcome of a plan's decision: status, message, and whether to stop the robot.
_Outcome = tuple[Status, str, bool]


def axis_position(pose: Pose, start: Pose, axis: Axis | str) -> float:
    """Displacement of ``pose`` from ``start`` along the restoration axis (mm or deg)."""
    rel = pose.relative_to(start)
    axis = Axis(axis)
    if axis is Axis.BOTH:
        raise InputError("axis_position: give one axis, translation or rotation")
    return float(rel[1] if axis is Axis.TRANSLATION else rel[5])


def measure_settings(config: RestoreConfig) -> MeasureSettings:
    """The measurement a restoration (and its calibration) makes of every window."""
    region_px = 0.0
    if config.region is not None:
        if config.pixel_mm is None:
            raise InputError(
                "region 'shaft' needs the image's pixel size: set pixel_mm (mm per pixel; "
                "--pixel-mm on the command line)"
            )
        region_px = config.region_mm / config.pixel_mm
    return MeasureSettings(
        region=config.region,
        region_px=region_px,
        band=config.band,
        roi=config.roi,
        trim=config.trim,
        noise_band=config.noise_band,
        window=config.window_frames,
        metric=config.metric,
        motion=config.motion,
        normalise=config.normalise_amplitude,
        amplitude_exponent=config.amplitude_exponent,
    )


def split_window_spread(
    frames, *, fs: float, band=(1.5, 2.5), roi=None, trim: float = 0.0, mask=None
) -> float:
    """Standard deviation of a window's E_avg estimated from its two halves.

    E_avg is computed on each half of the window (scaled by two: the band energy sums
    over time); for two estimates of equal variance the full window's standard
    deviation is half their difference.  One degree of freedom: a rough, per-window
    figure that adds within-window disturbances (tissue motion, noise bursts) to the
    calibrated repeatability, never replaces it.

    Parameters
    ----------
    frames : (T, H, W) ndarray
    fs : float
        Frame rate in Hz.
    band : (2,) tuple of float
        Hz.
    roi : (4,) tuple of int or None
    trim : float
        As for :func:`vibalign.energy.energy_metric`.
    mask : (H, W) ndarray of bool, optional
        The measurement's region (:func:`vibalign.energy.shaft_region`): the halves' E
        is the mean over it instead.

    Returns
    -------
    spread : float
        ``nan`` when a half window holds no bin of ``band``.
    """
    x = np.asarray(frames)
    if x.ndim != 3:
        raise InputError(f"split_window_spread: frames must be (T, H, W), got shape {x.shape}")
    half = x.shape[0] // 2
    freqs = np.fft.rfftfreq(half, d=1.0 / fs) if half > 1 else np.array([])
    if not np.any((freqs > band[0]) & (freqs < band[1])):
        return math.nan
    heats = [bandpass_energy(x[k * half : (k + 1) * half], fs=fs, band=band) for k in (0, 1)]
    if mask is not None:
        parts = [2.0 * float(np.mean(h[mask])) for h in heats]
    else:
        parts = [2.0 * energy_metric(h, roi=roi, trim=trim) for h in heats]
    return 0.5 * abs(parts[0] - parts[1])


def _window_spread(batch, cfg: RestoreConfig, m: Measurement) -> float:
    """The split-half spread of a window, over the pixels its E averages."""
    return split_window_spread(
        batch.frames,
        fs=batch.fs,
        band=cfg.band,
        roi=cfg.roi,
        trim=cfg.trim,
        mask=m.region,
    )


def _safe_stop(robot) -> str:
    if robot is None:
        return ""
    try:
        robot.stop()
    except Exception as exc:  # stopping must never hide the original fault
        return f" (robot.stop() also failed: {exc})"
    return ""


# Stops decided by the controller that end the run where it stands (robot stopped).
_HALTS: dict[Status, Callable[[RestoreConfig, float, float], str]] = {
    Status.NO_SIGNAL: lambda c, e, f: (
        f"no vibration signal: E={e:.3g} is within {c.signal_snr:g}x the off-band noise "
        f"floor {f:.3g} at the start, the probe step and the other side; check that the "
        "needle vibrates and is in the field of view"
    ),
    Status.MAX_WALL_TIME: lambda c, e, f: f"stopped after {c.max_wall_s:g} s (max_wall_s)",
}


class _Controlled:
    """The restoration's plan: ask the pure controller, clip, move."""

    def __init__(self, config: RestoreConfig, robot, clock) -> None:
        self.config, self.robot, self.clock = config, robot, clock
        self.state = initial_state(config)
        self.command = None
        self.pending: _Outcome | None = None  # the run ended; one more window to measure
        self.start_pose = Pose()
        self.t0 = 0.0

    def start(self, start_pose: Pose, t0: float) -> None:
        self.start_pose, self.t0 = start_pose, t0
        self.robot.set_reference(start_pose)  # the robot's travel limit counts from here

    def before(self, index: int, frames_done: int) -> _Outcome | None:
        return None

    @property
    def phase(self) -> str:
        return self.state.phase.value

    def position(self, pose: Pose) -> float:
        return axis_position(pose, self.start_pose, self.config.axis)

    def decide(self, acq: Acquisition, m: Measurement, batch) -> _Outcome | None:
        if self.pending is not None:  # the final check at the final position
            self.command = None
            return self.pending
        cfg, axis = self.config, self.config.axis
        # what the controller sees besides E: the off-band floor, the window's own
        # split-half spread and the elapsed time (recorded, so replay feeds them back)
        spread = _window_spread(batch, cfg, m)
        elapsed = float(self.clock() - self.t0)
        acq.extra["spread"] = spread
        acq.extra["elapsed_s"] = elapsed
        acq.extra["stderr"] = m.stderr
        line = None
        if cfg.region is not None:  # whether the heatmap shows the shaft's line
            line = acq.extra["line_confidence"] = float(m.line_confidence)
        echo = _echo_view(cfg, self.state.echo_line, m, batch, acq)
        self.state, command = step(
            self.state,
            Observation(
                energy=m.energy,
                position=acq.position,
                noise_floor=m.noise_floor,
                spread=spread,
                elapsed_s=elapsed,
                stderr=m.stderr,
                line_confidence=line,
                line_px=echo["line_px"],
                echo=echo["echo"],
                echo_contrast=echo["echo_contrast"],
            ),
        )
        self.command = command
        acq.note = command.note
        acq.command_requested = float(command.move)
        halt = Status(command.status) if command.done and command.status else None
        if halt in _HALTS:  # a stop decided in step that ends the run where it stands
            return halt, _HALTS[halt](cfg, m.energy, m.noise_floor), True
        sent, clipped = clip_move(command.move, acq.position, axis=axis, limits=cfg.limits)
        acq.command_sent, acq.clipped = sent, clipped
        if sent != 0.0:
            made = self.robot.move(ProbeMove.along(axis, sent))
            acq.move_made = float(made.amount(axis))
        if command.done:
            status = Status(command.status or Status.CONVERGED)
            outcome = (
                status,
                f"{status} after {acq.index + 1} positions at "
                f"{acq.position + acq.move_made:+.3f} {axis.unit} from the start",
                False,
            )
            if acq.move_made != 0.0:
                self.pending = outcome  # one more window at the final position
                return None
            return outcome
        if clipped and sent == 0.0:
            return (
                Status.TRAVEL_LIMIT,
                f"the controller asked to go beyond the travel limit "
                f"({cfg.limits.max_travel(axis):g} {axis.unit}); stopped",
                True,
            )
        return None


def _echo_view(cfg: RestoreConfig, echo_line, m: Measurement, batch, acq: Acquisition) -> dict:
    """Under ``echo_refine``: the shaft's segment in this window's heatmap, and (in
    phase "echo") the needle's echo in the controller's band; recorded in
    ``acq.extra`` (``line_px``, ``echo_line_confidence``, ``echo``, ``echo_contrast``,
    ``echo_sd``) so that a replay feeds the same observation back."""
    out: dict[str, Any] = dict(line_px=None, echo=None, echo_contrast=None)
    if not cfg.uses_echo:
        return out
    if cfg.region is not None:  # the measurement located the shaft for its region
        conf, line = m.line_confidence, m.line_px
    else:  # a debiased lock-in heatmap can dip below 0 where there is no vibration
        heat = np.clip(np.asarray(m.heatmap, dtype=np.float64), 0.0, None)
        est = locate_needle(heat, roi=cfg.roi)
        conf = est.confidence
        line = tuple(tuple(map(float, q)) for q in est.line_px) if conf > 0 else None
    acq.extra["echo_line_confidence"] = float(conf)
    if line is not None:
        out["line_px"] = line
        acq.extra["line_px"] = [list(q) for q in line]
    if echo_line is not None:
        out.update(_read_echo(cfg, echo_line, batch, acq))
    return out


def _read_echo(cfg: RestoreConfig, echo_line, batch, acq: Acquisition) -> dict:
    """The needle's echo in the controller's band (``echo``, ``echo_contrast``,
    ``echo_sd``: :class:`~vibalign.energy.NeedleEcho` level, contrast, level_sd),
    recorded in ``acq.extra``."""
    e = needle_echo(batch.frames, echo_line, half_width_px=cfg.echo_half_width_mm / cfg.pixel_mm)
    got = dict(echo=float(e.level), echo_contrast=float(e.contrast), echo_sd=float(e.level_sd))
    acq.extra.update(got)
    return got


class _CombinedControlled(_Controlled):
    """The combined restoration's plan (axis "both"): both axes measured, decided by the
    pure :func:`~vibalign.control._combined.combined_step`, each clipped by its own
    limits, moved at once.

    Each record holds the translation in ``position`` (and ``command_*``, ``move_made``)
    and both axes in ``extra``: ``position_deg``, ``shaft_mm`` (what the controller saw of
    the shaft), ``profile`` and ``profile_along`` (``"own"``: this window's line;
    ``"earlier"``: no line here, read along the brightest earlier window's shaft),
    ``move_requested``, ``move_sent``, ``move_made_both`` (``[mm, deg]``).
    """

    def __init__(self, config: RestoreConfig, robot, clock) -> None:
        super().__init__(config, robot, clock)
        self.state = initial_combined_state(config)
        # the brightest window's shaft: where later windows that show no line are read
        self.along, self.along_energy = None, -math.inf

    @property
    def phase(self) -> str:
        return self.state.phase

    def position(self, pose: Pose) -> float:
        return axis_position(pose, self.start_pose, Axis.TRANSLATION)

    def _echo(self, est, batch, acq: Acquisition) -> dict:
        """Under ``echo_refine``: this window's located segment, and (in phase "echo")
        the needle's echo in the controller's band; recorded in ``acq.extra``."""
        cfg = self.config
        out: dict[str, Any] = dict(line_px=None, echo=None, echo_contrast=None, echo_sd=None)
        if not cfg.uses_echo:
            return out
        if est is not None and est.line_px is not None:
            out["line_px"] = tuple(tuple(map(float, q)) for q in est.line_px)
            acq.extra["line_px"] = [list(q) for q in out["line_px"]]
        if self.state.echo_line is not None and self.state.phase == "echo":
            out.update(_read_echo(cfg, self.state.echo_line, batch, acq))
        return out

    def decide(self, acq: Acquisition, m: Measurement, batch) -> _Outcome | None:
        if self.pending is not None:
            self.command = None
            return self.pending
        cfg, lim = self.config, self.config.limits
        deg = axis_position(acq.pose, self.start_pose, Axis.ROTATION)
        spread = _window_spread(batch, cfg, m)
        found, profile, est = shaft_view(m.heatmap, pixel_mm=cfg.pixel_mm, along=self.along)
        if est is not None and m.energy > self.along_energy:
            self.along, self.along_energy = est, float(m.energy)
        acq.extra["profile_along"] = (
            "own" if found is not None else ("earlier" if profile is not None else None)
        )
        shaft = None if found is None else [found[0], found[1]]
        profile = None if profile is None else [list(v) for v in profile]
        elapsed = float(self.clock() - self.t0)
        acq.extra.update(
            spread=spread, elapsed_s=elapsed, position_deg=deg, shaft_mm=shaft, profile=profile
        )
        echo = self._echo(est, batch, acq)
        self.state, command = combined_step(
            self.state,
            CombinedObservation(
                energy=m.energy,
                position_mm=acq.position,
                position_deg=deg,
                noise_floor=m.noise_floor,
                spread=spread,
                elapsed_s=elapsed,
                shaft_mm=None if shaft is None else (shaft[0], shaft[1]),
                profile=None if profile is None else tuple(map(tuple, profile)),
                **echo,
            ),
        )
        self.command = command
        acq.note = command.note
        acq.command_requested = float(command.move_mm)
        acq.extra["move_requested"] = [float(command.move_mm), float(command.move_deg)]
        halt = Status(command.status) if command.done and command.status else None
        if halt in _HALTS:
            return halt, _HALTS[halt](cfg, m.energy, m.noise_floor), True
        sent_mm, clip_mm = clip_move(command.move_mm, acq.position, axis="translation", limits=lim)
        sent_deg, clip_deg = clip_move(command.move_deg, deg, axis="rotation", limits=lim)
        acq.command_sent, acq.clipped = sent_mm, clip_mm or clip_deg
        acq.extra["move_sent"] = [sent_mm, sent_deg]
        made_mm = made_deg = 0.0
        if sent_mm != 0.0 or sent_deg != 0.0:
            made = self.robot.move(ProbeMove.combined(sent_mm, sent_deg))
            made_mm, made_deg = float(made.amount("translation")), float(made.amount("rotation"))
        acq.move_made = made_mm
        acq.extra["move_made_both"] = [made_mm, made_deg]
        if command.done:
            status = Status(command.status or Status.CONVERGED)
            outcome = (
                status,
                f"{status} after {acq.index + 1} positions at "
                f"{acq.position + made_mm:+.3f} mm, {deg + made_deg:+.3f} deg from the start",
                False,
            )
            if made_mm != 0.0 or made_deg != 0.0:
                self.pending = outcome
                return None
            return outcome
        asked = not command.is_zero
        if asked and sent_mm == 0.0 and sent_deg == 0.0 and (clip_mm or clip_deg):
            return (
                Status.TRAVEL_LIMIT,
                f"the controller asked to go beyond the travel limits ({lim.max_travel_mm:g} mm, "
                f"{lim.max_travel_deg:g} deg); stopped",
                True,
            )
        return None


class _Uncontrolled:
    """The recording's plan: measure until the duration, the count or the source ends."""

    phase = ""
    command = None

    def __init__(self, *, fs: float, duration: float | None, max_acquisitions: int | None):
        self.fs, self.duration, self.max_acquisitions = fs, duration, max_acquisitions

    def start(self, start_pose: Pose, t0: float) -> None:
        pass

    def before(self, index: int, frames_done: int) -> _Outcome | None:
        if self.max_acquisitions is not None and index >= self.max_acquisitions:
            return Status.OK, f"{index} acquisitions recorded", False
        if self.duration is not None and frames_done / self.fs >= self.duration:
            return (
                Status.OK,
                f"{frames_done / self.fs:.3g} s recorded ({index} acquisitions)",
                False,
            )
        return None

    def position(self, pose: Pose) -> float:
        return 0.0

    def decide(self, acq: Acquisition, m: Measurement, batch) -> _Outcome | None:
        return None


class _WriteError(Exception):
    """A sink (the session file) could not be written."""


def _drive(
    source,
    settings: MeasureSettings,
    plan,
    *,
    robot,
    vibrator,
    vibration: dict[str, float] | None,
    readback=None,
    sinks: Iterable[Any],
    meta: dict[str, Any],
    config: dict[str, Any],
    clock: Callable[[], float],
    sleep: Callable[[float], None],
    settle_s: float,
    truth: Callable[[], dict[str, float]] | None,
    keep_frames: bool,
    session_frames: bool,
    progress: Callable[[Acquisition, Any], None] | None,
    recording: bool,
) -> Session:
    """Acquire, measure, ask ``plan``, record; map faults to statuses (robot stopped first).

    ``recording``: a source that ends after the first window, Ctrl-C and sink write
    errors end the session with a status instead of an exception.
    """
    sinks = list(sinks)
    session = Session()
    for sink in [session, *sinks]:
        sink.begin(dict(meta), dict(config))

    def emit(acq: Acquisition, command) -> None:
        try:
            for sink in sinks:
                sink.add(acq)
        except OSError as exc:
            if not recording:
                raise
            raise _WriteError(str(exc)) from exc
        session.add(acq if session_frames else dataclasses.replace(acq, frames=None))
        if progress is not None:
            progress(acq, command)

    status, message = Status.ERROR, ""
    started_vibrator = False
    index = frames_done = 0
    try:
        if vibrator is not None and not vibrator.running:
            vibrator.start(**(vibration or {}))
            started_vibrator = True
        plan.start(robot.pose() if robot is not None else Pose(), clock())
        while True:
            outcome = plan.before(index, frames_done)
            if outcome is not None:
                status, message = outcome[0], outcome[1]
                break
            if index > 0 and settle_s > 0:
                sleep(settle_s)
            try:
                batch = source.acquire(settings.window)
            except SourceEndedError:
                if recording and index > 0:
                    status, message = Status.OK, f"source ended after {index} acquisitions"
                    break
                raise
            pose = robot.pose() if robot is not None else Pose()
            reference = None
            read_motor = getattr(readback, "readback", None)
            if read_motor is not None and batch.timestamps is not None:
                try:
                    reference = read_motor(float(batch.timestamps[0]) - 1.0 / batch.fs)
                except DeviceError:
                    readback = None  # this vibrator has no readback: record without one
                if reference is not None and len(reference[0]) < 4:
                    reference = None
            m = measure(batch, settings, reference=reference)
            acq = Acquisition(
                index=index,
                pose=pose,
                position=plan.position(pose),
                energy=m.energy,
                heatmap=m.heatmap,
                frames=batch if keep_frames else None,
                state=plan.phase,
                timestamp=float(clock()),
                truth=dict(truth()) if truth is not None else None,
                noise_floor=m.noise_floor,
                n_frames=m.n_frames,
                extra={"fs": m.fs},
                reference=reference,
            )
            outcome = plan.decide(acq, m, batch)
            emit(acq, plan.command)
            index += 1
            frames_done += len(batch)
            if outcome is not None:
                status, message, stop_robot = outcome
                if stop_robot:
                    message += _safe_stop(robot)
                break
    except _WriteError as exc:
        status, message = Status.WRITE_ERROR, str(exc)
    except StopRequested as exc:
        status, message = Status.STOPPED, f"stopped: {exc}" + _safe_stop(robot)
    except RobotFaultError as exc:
        status, message = Status.ROBOT_FAULT, f"robot fault: {exc}" + _safe_stop(robot)
    except FrameTimeoutError as exc:
        status = Status.FRAME_TIMEOUT
        message = f"frame source timed out: {exc}" + _safe_stop(robot)
    except VibratorFaultError as exc:
        status, message = Status.VIBRATOR_FAULT, f"vibrator fault: {exc}" + _safe_stop(robot)
    except DeviceError as exc:
        status, message = Status.DEVICE_ERROR, f"device error: {exc}" + _safe_stop(robot)
    except BaseException as exc:
        if recording and isinstance(exc, KeyboardInterrupt):
            status = Status.INTERRUPTED
            message = f"stopped by the user after {index} acquisitions"
        else:
            _safe_stop(robot)
            for sink in [session, *sinks]:
                try:
                    sink.end(Status.ERROR, f"{type(exc).__name__}: {exc}".splitlines()[0])
                except Exception:
                    pass
            raise
    finally:
        if started_vibrator:
            try:
                vibrator.stop()
            except Exception as exc:
                message += f" (vibrator.stop() failed: {exc})"
    for sink in [session, *sinks]:
        try:
            sink.end(status, message)
        except OSError as exc:
            if not recording or sink is session:
                raise
            session.message += f" (closing the file failed: {exc})"
    return session


def restore(
    robot,
    source,
    vibrator,
    config: RestoreConfig,
    *,
    sinks: Iterable[Any] = (),
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
    progress: Callable[[Acquisition, Any], None] | None = None,
    truth: Callable[[], dict[str, float]] | None = None,
    meta: dict[str, Any] | None = None,
    keep_frames: bool = True,
) -> Session:
    """Restore the needle plane along one axis, or both, using only the vibration energy.

    ``config.axis = "both"`` restores an unknown combined translation and rotation
    (:mod:`vibalign.control._combined`; needs ``config.width`` and ``config.pixel_mm``),
    each axis bounded by its own step and travel limits.

    Parameters
    ----------
    robot : ProbeRobot
    source : FrameSource
    vibrator : Vibrator
        Started with ``config.vibration_hz`` / ``vibration_amplitude_deg`` when it is not
        running, and then stopped at the end (left alone otherwise).
    config : RestoreConfig
    sinks : sequence of SessionSink
        Each gets ``begin``, one ``add`` per acquisition (as soon as it is complete) and
        ``end``.
    sleep : callable
        ``sleep(seconds)`` used for the settle time (a no-op for the simulator).
    clock : callable
        Seconds, for timestamps and the ``max_wall_s`` limit (the simulator's clock in
        simulation).
    progress : callable or None
        ``progress(acquisition, command)`` after each acquisition (``command`` is None
        for the final check acquisition).
    truth : callable or None
        Ground truth for the records (simulator only; the controller never sees it).
        Defaults to ``source.truth`` / ``robot.truth`` when they exist.
    meta : dict or None
        Extra session metadata.
    keep_frames : bool
        Keep each window of frames in its record.

    Returns
    -------
    session : Session
        With ``status`` (a :class:`~vibalign.Status`) one of "converged", "budget"
        (strategy "model": the window budget spent, at its best estimate),
        "max_iterations", "max_wall_time", "travel_limit", "no_signal", "robot_fault",
        "frame_timeout", "vibrator_fault", "device_error", "stopped" (a
        :class:`~vibalign.StopRequested` from a device or ``progress``: the operator's Stop)
        and a one-line ``message``.

    Notes
    -----
    Each window is measured by :func:`vibalign.energy.measure` under
    :func:`measure_settings` ``(config)``. Every move is clipped by :func:`clip_move` (step
    and travel limits); clipped moves are flagged in the records. On a device fault the
    robot is stopped first, then the session ends with the fault's status; the exception is
    not re-raised. Every stop but the faults and the travel limit is decided by the pure
    :func:`step` from the observation (E, position, noise floor, split-window spread,
    elapsed time), so a replay reproduces it: when neither the start, the probe step nor
    the other side of the start exceeds ``signal_snr`` times the off-band noise floor, the
    run stops with ``"no_signal"`` instead of wandering. Any other exception stops the
    robot, ends the session with status "error" and is re-raised.
    """
    if not isinstance(config, RestoreConfig):
        raise InputError("restore: config must be a RestoreConfig (see RestoreConfig.from_toml)")
    axis = config.axis
    known = getattr(source, "pixel_mm", None)  # a source that knows its image's pixels
    if config.pixel_mm is None and config.needs_pixel_mm and known is not None:
        config = config.replace(pixel_mm=float(known[1]))  # the columns, mm
    if axis is Axis.BOTH and config.pixel_mm is None:
        raise InputError(
            "axis 'both' needs the image's lateral pixel size: set pixel_mm (mm per column; "
            "--pixel-mm on the command line)"
        )
    echo_off = None
    if config.uses_echo and config.pixel_mm is None:
        # the echo band is sized in mm; without the pixel size the run is the energy's
        # alone (as before the echo), and the session's meta says so
        echo_off = "echo_refine off: the pixel size is unknown (set pixel_mm, --pixel-mm)"
        config = config.replace(echo_refine=False)
    if truth is None:
        truth = getattr(source, "truth", None) or getattr(robot, "truth", None)
        truth = truth if callable(truth) else None
    session_meta = {
        "axis": axis.value,
        "unit": axis.unit,
        "strategy": config.strategy,
        "vibalign_version": __version__,
        "numpy_version": np.__version__,
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **({"echo": echo_off} if echo_off else {}),
        **(meta or {}),
    }
    return _drive(
        source,
        measure_settings(config),
        (_CombinedControlled if axis is Axis.BOTH else _Controlled)(config, robot, clock),
        robot=robot,
        vibrator=vibrator,
        readback=vibrator,
        vibration={
            "frequency_hz": config.vibration_hz,
            "amplitude_deg": config.vibration_amplitude_deg,
        },
        sinks=sinks,
        meta=session_meta,
        config=config.to_dict(),
        clock=clock,
        sleep=sleep,
        settle_s=config.settle_s,
        truth=truth,
        keep_frames=keep_frames,
        session_frames=True,
        progress=progress,
        recording=False,
    )


def record(
    source,
    *,
    sinks: Iterable[Any] = (),
    window: int = 60,
    duration: float | None = None,
    max_acquisitions: int | None = None,
    band=(1.5, 2.5),
    roi=None,
    trim: float = 0.0,
    robot=None,
    truth: Callable[[], dict[str, float]] | None = None,
    meta: dict[str, Any] | None = None,
    vibrator=None,
    clock: Callable[[], float] = time.monotonic,
    progress: Callable[[Acquisition], None] | None = None,
) -> Session:
    """Record windows of frames with their energy, without moving anything.

    A restoration with no controller: the same driver as :func:`restore` acquires and
    measures each window (:func:`vibalign.energy.measure`) and records it.

    Parameters
    ----------
    source : FrameSource
        Connected (or connectable) frame source; the vibrator, if any, is already on.
    sinks : sequence of SessionSink
        Each gets ``begin``, one ``add`` per window as soon as it is complete, ``end``.
    window : int
        Frames per acquisition.
    duration : float, optional
        Seconds of frames to record (``frames / fs``).  None: until the source ends,
        ``max_acquisitions`` or Ctrl-C.
    max_acquisitions : int, optional
    band : (2,) tuple of float
        Pass band (Hz) of the energy stored with each window.
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)`` of the energy metric.
    trim : float
        Fraction of the most energetic pixels left out of E_avg.
    robot : ProbeRobot, optional
        Its pose is stored with each window.
    truth : callable, optional
        Simulator ground truth stored with each window.
    meta : dict, optional
        Extra session metadata (source description, notes...).
    vibrator : Vibrator, optional
        Its motor readback over each window is recorded with it (the ``lockin`` metric
        replays from it); a vibrator without a readback is recorded without.  It is not
        started or stopped here.
    clock : callable
        Seconds for the acquisitions' timestamps.
    progress : callable, optional
        ``progress(acquisition)`` after each window.

    Returns
    -------
    Session
        The in-memory record (without frames, which went to the sinks), ``status``
        ``"ok"`` (duration or count reached, or a finite source ended), ``"interrupted"``,
        ``"frame_timeout"``, ``"write_error"`` or a device fault.
    """
    window = int(window)
    if window < 2:
        raise InputError(f"--window must be at least 2 frames, got {window}")
    if duration is not None and not duration > 0:
        raise InputError(f"--duration must be positive seconds, got {duration}")
    settings = MeasureSettings(band=validate_band(band), roi=roi, trim=trim, window=window)
    fs = float(source.fs)
    session_meta = {
        "kind": "record",
        "fs": fs,
        "frame_shape": list(source.frame_shape),
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **(meta or {}),
    }
    return _drive(
        source,
        settings,
        _Uncontrolled(fs=fs, duration=duration, max_acquisitions=max_acquisitions),
        robot=robot,
        vibrator=None,
        vibration=None,
        readback=vibrator,
        sinks=sinks,
        meta=session_meta,
        config=settings.to_config(),
        clock=clock,
        sleep=time.sleep,
        settle_s=0.0,
        truth=truth,
        keep_frames=True,
        session_frames=False,
        progress=None if progress is None else (lambda acq, _command: progress(acq)),
        recording=True,
    )
