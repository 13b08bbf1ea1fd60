"""The restoration controller as a pure decision (paper section III, Algorithm 1).

``state, command = step(state, Observation(energy=E, position=p, ...))`` uses nothing but
the observation and the configuration: no clock, no I/O, no randomness, so a recorded
session can be replayed through it and must give the same commands and stops.  The
default strategy "flank" brackets the peak and probes its flanks; "model" (an option) is
an estimator (``_estimator.py``) and a policy (``_policy.py``); "paper" is Algorithm 1;
"refine" an earlier baseline.  See
docs/algorithm.md for the paper's text and the interpretation taken here.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass

from .._errors import InputError
from .._types import Axis
from ._config import RestoreConfig, relative_to_drift
from ._estimator import energy_sigma
from ._policy import bracketed, model_fit, next_position, seek_target

__all__ = [
    "Command",
    "ControllerState",
    "Observation",
    "Phase",
    "attenuation_peak",
    "flank_center",
    "global_peak",
    "initial_state",
    "parabolic_peak",
    "peak_estimate",
    "step",
]


def attenuation_model(x, floor, amplitude, center, width):
    """Gaussian attenuation curve ``floor + amplitude * exp(-(x - center)^2 / (2 width^2))``.

    Parameters
    ----------
    x : (N,) ndarray
        Offsets (mm or deg).
    floor, amplitude, center, width : float

    Returns
    -------
    energy : (N,) ndarray
    """
    import numpy as np

    x = np.asarray(x, dtype=float)
    return floor + amplitude * np.exp(-0.5 * ((x - center) / width) ** 2)


class Phase(enum.Enum):
    """Where the controller is; the phase *before* an observation labels that observation."""

    MEASURE_START = "measure_start"  # Phase 1: E0 at the start position
    PROBE_STEP = "probe_step"  # Phase 1: E1 after the predefined step S
    SEEK = "seek"  # Phase 2: proportional steps on the energy difference
    REFINE = "refine"  # beyond the paper: parabolic refinement around the peak
    ECHO = "echo"  # beyond the paper: the needle's own echo about the energy's estimate
    DONE = "done"


@dataclass(frozen=True)
class Observation:
    """One acquisition as the controller sees it.

    Parameters
    ----------
    energy : float
        E_avg of the window (>= 0).
    position : float
        Measured displacement along the axis from the start pose (mm or deg).
    noise_floor : float or None
        Off-band noise floor of the window (:func:`noise_floor`); ``None`` or ``nan``:
        unknown (no no-signal decision).
    spread : float or None
        Split-window spread of E_avg (:func:`split_window_spread`), an absolute
        standard deviation; ``None``: not measured.
    elapsed_s : float or None
        Time since the run started when the window was complete (s, the loop's
        clock); the controller stops with "max_wall_time" beyond ``max_wall_s``.
    stderr : float or None
        Standard error of ``energy`` from the window itself
        (:attr:`vibalign.energy.Measurement.stderr`, metrics ``tracked``/``lockin``);
        ``None`` or ``nan``: not measured.
    line_confidence : float or None
        Confidence of the shaft's line in the window's heatmap under ``region="shaft"``
        (:attr:`vibalign.energy.Measurement.line_confidence`; 0: no line);
        ``None``: not measured (see ``RestoreConfig.prefer_line``).
    line_px : ((c0, r0), (c1, r1)) or None
        Under ``echo_refine``: the shaft's segment located in the window's heatmap
        (:attr:`vibalign.energy.NeedleEstimate.line_px`); ``None``: none found.
    echo, echo_contrast : float or None
        Under ``echo_refine``, in phase "echo": the needle's brightness in this window
        within the band about :attr:`ControllerState.echo_line`
        (:class:`vibalign.energy.NeedleEcho` ``level`` and ``contrast``).
    """

    energy: float
    position: float
    noise_floor: float | None = None
    spread: float | None = None
    elapsed_s: float | None = None
    stderr: float | None = None
    line_confidence: float | None = None
    line_px: tuple[tuple[float, float], tuple[float, float]] | None = None
    echo: float | None = None
    echo_contrast: float | None = None

    @property
    def has_signal_info(self) -> bool:
        return self.noise_floor is not None and math.isfinite(self.noise_floor)


@dataclass(frozen=True)
class Command:
    """What to do after an observation.

    Attributes
    ----------
    move : float
        Requested relative move along the axis (mm or deg), *before* safety clipping.
    done : bool
        True when the run is over (after making ``move``, which is then usually 0 or a
        final move to the estimated peak).
    status : str or None
        Why the run ended ("converged", "max_iterations") when ``done``.
    note : str
        One human-readable word or phrase for displays ("probe step", "reverse"...).
    """

    move: float
    done: bool = False
    status: str | None = None
    note: str = ""


@dataclass(frozen=True)
class ControllerState:
    """Explicit, immutable controller state (see :func:`step`)."""

    config: RestoreConfig
    phase: Phase = Phase.MEASURE_START
    iteration: int = 0
    direction: int = 1
    origin: float = 0.0
    prev_energy: float | None = None
    prev_position: float | None = None
    e_max_seen: float = 0.0
    history: tuple[tuple[float, float], ...] = ()
    sigmas: tuple[float, ...] = ()
    # per window: its measured E and whether its heatmap showed a line (None: unknown);
    # ``history`` holds the energies the rules compare (see RestoreConfig.prefer_line)
    measured: tuple[tuple[float, bool | None], ...] = ()
    signal_seen: bool = False
    other_side_tried: bool = False
    last_move: float = 0.0
    refinements: int = 0
    center: float | None = None
    goal: float | None = None
    status: str | None = None
    # echo_refine: the most energetic window's line (and its E), the band the echo is
    # read in once phase "echo" starts, its centre, the windows read, the shifts made
    best_line: tuple[tuple[float, float], tuple[float, float]] | None = None
    best_line_energy: float = -1.0
    echo_line: tuple[tuple[float, float], tuple[float, float]] | None = None
    echo_center: float | None = None
    echo_points: tuple[tuple[float, float], ...] = ()
    echo_shifts: int = 0
    echo_tried: bool = False
    flanks_skipped: bool = False

    @property
    def e_ref(self) -> float:
        """E_max used for normalisation and the low-energy filter."""
        if self.config.e_max is not None:
            return self.config.e_max
        return self.e_max_seen

    @property
    def e_low(self) -> float:
        """The low-energy filter E_avg,low."""
        return self.config.low_energy_fraction * self.e_ref


def initial_state(config: RestoreConfig) -> ControllerState:
    """The state before the first acquisition."""
    if not isinstance(config, RestoreConfig):
        raise InputError("initial_state: config must be a RestoreConfig")
    return ControllerState(config=config)


def parabolic_peak(xs, ys, *, log: bool = True) -> float:
    """Abscissa of the vertex of the parabola through three points.

    Parameters
    ----------
    xs, ys : (3,) sequence of float
        Positions (strictly increasing) and energies; the middle energy is the largest.
    log : bool
        Fit the parabola to ``log(y)`` (exact for a Gaussian peak).

    Returns
    -------
    x : float
        The vertex, clipped to ``[xs[0], xs[2]]``; ``xs[1]`` when the points are not
        concave.
    """
    x1, x2, x3 = (float(v) for v in xs)
    y = [float(v) for v in ys]
    if log and min(y) > 0:
        y = [math.log(v) for v in y]
    y1, y2, y3 = y
    denom = (x1 - x2) * (x1 - x3) * (x2 - x3)
    if denom == 0:
        return x2
    a = (x3 * (y2 - y1) + x2 * (y1 - y3) + x1 * (y3 - y2)) / denom
    b = (x3 * x3 * (y1 - y2) + x2 * x2 * (y3 - y1) + x1 * x1 * (y2 - y3)) / denom
    if not a < 0:
        return x2
    xv = -b / (2 * a)
    return min(max(xv, x1), x3)


def _merged(history):
    pts: dict[float, list[float]] = {}
    for x, e in history:
        pts.setdefault(round(x, 6), []).append(e)
    xs = sorted(pts)
    return xs, [sum(pts[x]) / len(pts[x]) for x in xs]


def _bracket(history, e_low: float, margin: float = 0.0):
    """The best visited position and its neighbours, when a peak is bracketed.

    Bracketed: somewhere on each side of the best position a visited energy is lower by
    more than ``margin`` (so two equal energies within noise do not make a peak, and a
    flat top is bracketed by its falling edges).
    """
    xs, es = _merged(history)
    if len(xs) < 3:
        return None
    i = max(range(len(xs)), key=es.__getitem__)
    if i == 0 or i == len(xs) - 1 or es[i] <= e_low:
        return None
    if min(es[:i]) >= es[i] - margin or min(es[i + 1 :]) >= es[i] - margin:
        return None
    return xs[i - 1 : i + 2], es[i - 1 : i + 2]


def global_peak(history, *, fraction: float = 0.5) -> float | None:
    """Vertex of a least-squares parabola in log-energy over every visited position
    whose energy is at least ``fraction`` of the best (None when it is not concave or
    its vertex lies outside those positions).  Averages speckle-scale bumps of the
    energy landscape over all the points the run has measured."""
    import numpy as np

    xs, es = _merged(history)
    x = np.asarray(xs, float)
    e = np.asarray(es, float)
    if e.size == 0 or e.max() <= 0:
        return None
    keep = e >= fraction * e.max()
    if keep.sum() < 3 or np.ptp(x[keep]) == 0:
        return None
    a, b, _ = np.polyfit(x[keep], np.log(e[keep]), 2)
    if not a < 0:
        return None
    v = float(-b / (2 * a))
    if not (x[keep].min() <= v <= x[keep].max()):
        return None
    return v


def attenuation_peak(history, *, width: float) -> float | None:
    """Centre of the attenuation curve ``floor + A exp(-(x - c)^2 / (2 width^2))`` fitted
    to visited ``(position, energy)`` pairs, the width held at ``width``.

    The same model as the calibration (:func:`vibalign.control.attenuation_model`): with
    the width known, floor, amplitude and centre are fitted by least squares
    (scipy.optimize.curve_fit).  Unlike a parabola in log-energy it models the energy
    floor, which rotation landscapes have high (40-60 % of the peak).  ``None`` with
    fewer than 4 distinct positions, when the fit fails, or when the centre lands on
    the edge of the positions (an extrapolation, not an estimate).
    """
    import warnings

    import numpy as np
    from scipy.optimize import OptimizeWarning, curve_fit

    xs, es = _merged(history)
    x = np.asarray(xs, float)
    e = np.asarray(es, float)
    if x.size < 4 or not (width > 0) or e.max() <= 0:
        return None
    lo, hi = float(x.min()), float(x.max())

    def model(v, floor, amplitude, centre):
        return attenuation_model(v, floor, amplitude, centre, width)

    i = int(np.argmax(e))
    p0 = [0.8 * float(e.min()), float(e.max() - 0.8 * e.min()), float(x[i])]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OptimizeWarning)
            popt, _ = curve_fit(
                model, x, e, p0=p0, bounds=([0.0, 0.0, lo], [np.inf, np.inf, hi]), maxfev=2000
            )
    except (RuntimeError, ValueError):
        return None
    c = float(popt[2])
    edge = 1e-3 * max(hi - lo, 1e-12)
    if not (lo + edge < c < hi - edge) or popt[1] <= 0:
        return None
    return c


def peak_estimate(history, *, e_low: float = 0.0, margin: float = 0.0) -> float | None:
    """Estimated peak position from visited ``(position, energy)`` pairs.

    A least-squares parabola in log-energy through the best position, its two
    neighbours (the bracket) and up to one more point on each side whose energy is at
    least a quarter of the best (the log-Gaussian model holds near the peak only).
    The vertex is clipped to the bracket.  ``None`` when the best position is not
    bracketed by lower energies or is below ``e_low``.
    """
    xs, es = _merged(history)
    if _bracket(history, e_low, margin) is None:
        return None
    i = max(range(len(xs)), key=es.__getitem__)
    idx = [i - 1, i, i + 1]
    for j in (i - 2, i + 2):
        if 0 <= j < len(xs) and es[j] >= 0.25 * es[i]:
            idx.append(j)
    x = [xs[j] for j in sorted(idx)]
    y = [es[j] for j in sorted(idx)]
    if len(x) == 3 or min(y) <= 0:
        return parabolic_peak(
            x[:3] if len(x) == 3 else xs[i - 1 : i + 2], y[:3] if len(y) == 3 else es[i - 1 : i + 2]
        )
    import numpy as np

    a, b, _ = np.polyfit(np.asarray(x), np.log(np.asarray(y)), 2)
    if not a < 0:
        return xs[i]
    return float(min(max(-b / (2 * a), xs[i - 1]), xs[i + 1]))


def _done(state, obs, history, status, move=0.0, note=""):
    cap = state.config.max_step
    if abs(move) < 0.5 * state.config.min_step:
        move = 0.0  # not worth a move (and a check window)
    if abs(move) > cap * (1 + 1e-9):
        # the final move is longer than one step: go there step by step, then stop
        goal = obs.position + move
        new = _advanced(state, obs, history, phase=Phase.REFINE, goal=goal, status=status)
        return new, Command(move=math.copysign(cap, move), note=f"towards {note or status}")
    new = _advanced(state, obs, history, phase=Phase.DONE, status=status)
    return new, Command(move=move, done=True, status=status, note=note or status)


def _line_rule(cfg: RestoreConfig) -> bool:
    """``prefer_line`` applies: translation (on rotation it was measured no better),
    every strategy but the literal "paper"."""
    return cfg.prefer_line and cfg.strategy != "paper" and cfg.axis is Axis.TRANSLATION


def _no_line_yet(measured) -> bool:
    """Every window so far was measured for a line and showed none."""
    return bool(measured) and all(seen is False for _, seen in measured)


def _advanced(state, obs, history, **changes):
    """``state`` after taking ``obs`` into account, with ``changes`` on top."""
    return dataclasses.replace(
        state,
        iteration=state.iteration + 1,
        prev_energy=obs.energy,
        prev_position=obs.position,
        e_max_seen=max(state.e_max_seen, obs.energy),
        history=history,
        **changes,
    )


def observation_sigma(cfg: RestoreConfig, obs: Observation) -> float:
    """Standard deviation of one window's energy: the calibrated repeatability and the
    landscape's bumps (relative), the window's own uncertainty (the larger of its
    split-window spread and its estimator's standard error: both measure the same
    within-window disturbance) and the noise floor."""
    own = [v for v in (obs.spread, obs.stderr) if v is not None and math.isfinite(v)]
    return energy_sigma(
        obs.energy,
        relative=math.hypot(cfg.repeat_cv, cfg.landscape_cv),
        spread=max(own) if own else None,
        noise_floor=obs.noise_floor,
        floor_relative=cfg.floor_uncertainty,
    )


def sees_signal(cfg: RestoreConfig, obs: Observation) -> bool:
    """The window sees the vibration: energy above ``signal_snr`` times its noise floor
    (True when the floor is unknown: nothing to decide on)."""
    if not obs.has_signal_info:
        return True
    return obs.energy > cfg.signal_snr * float(obs.noise_floor)


def _ranked_by_line(state: ControllerState, obs: Observation, measured):
    """``(state, obs)`` with the energies the rules compare (``RestoreConfig.prefer_line``).

    Once a window has shown the shaft's line, each window that showed none counts at
    most the dimmest lined window's E less the calibrated threshold (``T * e_ref``, the
    change the rules take as real): it ranks below every window that shows the needle,
    and the model fits see it moved no further than that.  Recomputed from the measured
    energies at every step, so the windows before the first line are ranked too.
    """
    cfg = state.config
    energies = [e for e, _ in measured]
    lined_e = [e for e, seen in measured if seen]
    if _line_rule(cfg) and lined_e:
        e_ref = cfg.e_max if cfg.e_max is not None else max(lined_e)
        margin = cfg.threshold * e_ref if cfg.normalize else cfg.threshold
        cap = max(min(lined_e) - margin, 0.0)
        energies = [min(e, cap) if seen is False else e for e, seen in measured]
    ranked = tuple((p, e) for (p, _), e in zip(state.history, energies[:-1], strict=True))
    state = dataclasses.replace(
        state,
        measured=measured,
        history=ranked,
        prev_energy=energies[-2] if len(energies) > 1 else state.prev_energy,
        e_max_seen=max(energies[:-1], default=0.0),
    )
    return state, dataclasses.replace(obs, energy=energies[-1])


def step(state: ControllerState, observation: Observation) -> tuple[ControllerState, Command]:
    """Advance the controller by one observation (see :func:`_step` for the rules).

    Parameters
    ----------
    state : ControllerState
        From :func:`initial_state` or the previous call.
    observation : Observation
        Energy, measured position, noise floor, spread and elapsed time of the window
        just acquired.

    Returns
    -------
    state : ControllerState
        The new state (the input is not modified).
    command : Command
        The requested move (before safety clipping) and whether the run is over; every
        stop ("converged", "budget", "no_signal", "max_wall_time", "max_iterations",
        "travel_limit") is decided here, so a replay reproduces it.
    """
    if state.phase is Phase.DONE:
        raise InputError("step: the controller is done; start again with initial_state(config)")
    o = observation
    vals = [o.energy, o.position]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals) or o.energy < 0:
        raise InputError(
            "step: observation needs a finite energy >= 0 and a finite position, got "
            f"{o.energy}, {o.position}"
        )
    for name in ("noise_floor", "spread", "elapsed_s", "stderr", "line_confidence", "echo",
                 "echo_contrast"):  # fmt: skip
        v = getattr(o, name)
        if v is not None and not isinstance(v, (int, float)):
            raise InputError(f"step: observation {name} must be a number or None, got {v!r}")
    cfg = state.config
    conf = o.line_confidence
    line = _clean_line(o.line_px)
    if line is not None and o.energy > state.best_line_energy:
        state = dataclasses.replace(state, best_line=line, best_line_energy=float(o.energy))
    obs = Observation(
        energy=float(o.energy),
        position=relative_to_drift(cfg, float(o.position), o.elapsed_s),
        noise_floor=None if o.noise_floor is None else float(o.noise_floor),
        spread=None if o.spread is None else float(o.spread),
        elapsed_s=None if o.elapsed_s is None else float(o.elapsed_s),
        stderr=None if o.stderr is None else float(o.stderr),
        line_confidence=None if conf is None or not math.isfinite(conf) else float(conf),
        line_px=line,
        echo=_finite(o.echo),
        echo_contrast=_finite(o.echo_contrast),
    )
    signal = sees_signal(cfg, obs)
    state = dataclasses.replace(
        state,
        sigmas=(*state.sigmas, observation_sigma(cfg, obs)),
        signal_seen=state.signal_seen or signal,
    )
    lined = None if obs.line_confidence is None else obs.line_confidence > 0
    state, obs = _ranked_by_line(state, obs, (*state.measured, (obs.energy, lined)))
    history = (*state.history, (obs.position, obs.energy))
    if obs.elapsed_s is not None and obs.elapsed_s > cfg.max_wall_s:
        new = _advanced(state, obs, history, phase=Phase.DONE, status="max_wall_time")
        note = f"stopped after {cfg.max_wall_s:g} s (max_wall_s)"
        return new, Command(move=0.0, done=True, status="max_wall_time", note=note)
    if state.other_side_tried and not state.signal_seen:
        new = _advanced(state, obs, history, phase=Phase.DONE, status="no_signal")
        note = "no vibration signal on either side of the start"
        return new, Command(move=0.0, done=True, status="no_signal", note=note)
    if state.phase is Phase.PROBE_STEP and not state.signal_seen:
        # neither the start nor the probe step sees the vibration: look on the other
        # side of the start before giving up
        new = _advanced(state, obs, history, phase=Phase.SEEK, direction=-1)
        new = dataclasses.replace(new, other_side_tried=True)
        move = max((state.origin - cfg.probe_step) - obs.position, -cfg.max_step)
        return _moved(new, Command(move=move, note="no signal: other side"))
    new, cmd = _step(state, obs, history)
    return _moved(new, cmd)


def _finite(v) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _clean_line(line) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """A located segment as two (col, row) float pairs; None for none or a bad one."""
    if line is None:
        return None
    try:
        (c0, r0), (c1, r1) = line
        out = ((float(c0), float(r0)), (float(c1), float(r1)))
    except (TypeError, ValueError):
        raise InputError(
            f"step: observation line_px must be two (col, row) points, got {line!r}"
        ) from None
    if not all(math.isfinite(v) for q in out for v in q) or out[0] == out[1]:
        return None
    return out


def _moved(state: ControllerState, cmd: Command) -> tuple[ControllerState, Command]:
    return dataclasses.replace(state, last_move=float(cmd.move)), cmd


def _step(state: ControllerState, obs: Observation, history) -> tuple[ControllerState, Command]:
    """The strategies' rules, after the stops every strategy shares (see :func:`step`).

    Notes
    -----
    Phase 1 measures E0, steps by S and measures E1; the sign of ``E1 - E0`` gives the
    direction.  Phase 2 moves by ``Kp * |dE|`` (clipped to ``[min_step, max_step]``)
    with ``dE`` the difference between the current and the previous position, reversing
    when the energy fell; it stops when ``|dE| < T`` and ``E > E_low`` and keeps moving
    (by at least S) below the low-energy filter.  ``strategy="refine"`` takes steps of at
    least S until the peak is bracketed, then refines with a log-parabola;
    ``strategy="flank"`` probes both flanks of the bracketed peak and goes to the
    model's centre over the basin; ``strategy="model"`` is
    :func:`_model_step` (see docs/algorithm.md).
    """
    cfg = state.config
    e = obs.energy
    p = obs.position
    e_max_seen = max(state.e_max_seen, e)
    base = _advanced(state, obs, history)
    e_ref = cfg.e_max if cfg.e_max is not None else e_max_seen
    e_low = cfg.low_energy_fraction * e_ref
    margin = cfg.threshold * e_ref if cfg.normalize else cfg.threshold
    if any(abs(p - x) < cfg.min_step for x, _ in state.history):
        margin = 0.0  # back at a visited position: take the bracket there is (no cycles)

    def prop(diff: float) -> float:
        return min(max(cfg.kp * abs(diff), cfg.min_step), cfg.max_step)

    def last_call(new: ControllerState, cmd: Command):
        if not cmd.done and new.iteration >= cfg.max_iterations:
            return _done(state, obs, history, "max_iterations")
        if abs(cmd.move) > cfg.max_step:  # never ask for more than one step
            cmd = dataclasses.replace(cmd, move=math.copysign(cfg.max_step, cmd.move))
        return new, cmd

    if state.goal is not None:  # on the way to the final position
        remaining = state.goal - p
        if base.iteration >= cfg.max_iterations and abs(remaining) > cfg.max_step:
            return _done(state, obs, history, "max_iterations")
        final = state.status or "converged"
        return _done(dataclasses.replace(state, goal=None), obs, history, final, remaining)

    if state.phase is Phase.ECHO:
        return last_call(*_echo_step(base, state, obs, history))

    if state.phase is Phase.MEASURE_START:
        new = dataclasses.replace(base, phase=Phase.PROBE_STEP, origin=p, direction=1)
        return last_call(new, Command(move=cfg.probe_step, note="probe step"))

    if cfg.strategy == "model":
        return last_call(*_model_step(base, state, obs, history, e_low))

    # energy difference between the previous and the current position (gain > 0: better)
    gain = e - float(state.prev_energy)
    if cfg.normalize:
        gain = gain / e_ref if e_ref > 0 else 0.0

    if state.phase is Phase.PROBE_STEP:
        direction = 1 if gain >= 0 else -1
        blind = _line_rule(cfg) and _no_line_yet(state.measured)
        if blind:
            direction = -1  # neither window shows a line: E is the background's; look
        mag = prop(gain)
        if direction > 0:
            if cfg.strategy != "paper":
                mag = max(mag, cfg.probe_step)
            move, note = mag, "direction found"
        elif cfg.strategy != "paper":
            # go back past the start by S, so that start +- S bracket a peak at the start
            move = (state.origin - cfg.probe_step) - p
            note = "no line: other side" if blind else "reverse"
            move = max(move, -cfg.max_step)
        else:
            move, note = -mag, "reverse"
        new = dataclasses.replace(base, phase=Phase.SEEK, direction=direction)
        return last_call(new, Command(move=move, note=note))

    if state.phase is Phase.SEEK:
        converged = abs(gain) < cfg.threshold and e > e_low
        if cfg.strategy != "paper" and (converged or gain < 0):
            target = peak_estimate(history, e_low=e_low, margin=margin)
            if target is not None and cfg.strategy == "flank" and cfg.echo_in_place_of_flanks:
                if _echo_ready(base):  # the flanks decide where the echo cannot be read
                    skip = dataclasses.replace(base, flanks_skipped=True)
                    return last_call(*_converged(skip, state, obs, history, target, "to centre"))
            if target is not None and cfg.strategy == "flank":
                return last_call(*_flank_step(base, state, obs, history, target, 0))
            if target is not None:
                move = target - p
                if abs(move) < cfg.min_step or cfg.refine_iterations == 0:
                    if cfg.refine_iterations == 0:
                        return _done(state, obs, history, "converged", move, "to peak")
                    return _done(state, obs, history, "converged")
                new = dataclasses.replace(base, phase=Phase.REFINE, refinements=1)
                return last_call(new, Command(move=move, note="refine"))
        if converged and cfg.strategy == "paper":
            return _done(state, obs, history, "converged")
        # strategy "refine" never stops on a slope: it goes on until the peak is bracketed
        direction = state.direction
        if e <= e_low:
            # below the low-energy filter: never stop, move by at least S
            xs, es = _merged(history)
            i = max(range(len(xs)), key=es.__getitem__)
            if gain < 0 and 0 < i < len(xs) - 1 and es[i] <= e_low:
                # a local maximum below the filter lies behind: leave the explored
                # interval on the side whose edge energy is higher
                if es[0] >= es[-1]:
                    target, direction = xs[0] - cfg.probe_step, -1
                else:
                    target, direction = xs[-1] + cfg.probe_step, 1
                move, note = target - p, "escape local max"
            else:
                note = "escape low energy"
                if gain < 0 and abs(gain) >= cfg.threshold:
                    direction, note = -direction, "reverse"
                move = direction * max(cfg.probe_step, prop(gain))
            move = max(min(move, cfg.max_step), -cfg.max_step)
        else:
            note = "proportional"
            if gain < 0:
                direction, note = -direction, "reverse"
            mag = prop(gain)
            if cfg.strategy != "paper":
                # never creep: steps of at least S until the peak is bracketed, growing
                # by half while the energy keeps rising in the same direction
                grow = 1.5 * abs(p - float(state.prev_position)) if gain > 0 else 0.0
                mag = min(max(mag, cfg.probe_step, grow), cfg.max_step)
            move = direction * mag
        new = dataclasses.replace(base, direction=direction)
        return last_call(new, Command(move=move, note=note))

    # Phase.REFINE
    if cfg.strategy == "flank":
        return last_call(*_flank_step(base, state, obs, history, state.center, state.refinements))
    target = peak_estimate(history, e_low=e_low)
    if target is None:
        target = max(history, key=lambda h: h[1])[0]
    move = target - p
    if abs(move) < cfg.min_step:
        return _done(state, obs, history, "converged")
    if state.refinements >= cfg.refine_iterations:
        return _done(state, obs, history, "converged", move, "to peak")
    new = dataclasses.replace(base, refinements=state.refinements + 1)
    return last_call(new, Command(move=move, note="refine"))


def _flank_step(base, state, obs, history, center: float, refinements: int):
    """Measure both flanks ``center -+ flank``, then move to their centre of symmetry.

    A flank already measured within ``flank_reuse`` (30 %) of the flank distance of its
    target is reused, so a refinement that hardly moves the centre costs no new position.
    """
    cfg = base.config
    p = obs.position
    travel = cfg.limits.max_travel(cfg.axis)
    # symmetric flanks, closer in when one would lie beyond the travel limit
    d = max(min(cfg.flank_distance, travel - center, center + travel), cfg.min_step)
    moved = _outranked(base, state, obs, history, center, d, refinements)
    if moved is not None:
        return moved
    found, missing = [], []
    for target in (center - d, center + d):
        near = [h for h in history if abs(h[0] - target) <= cfg.flank_reuse * d]
        if near:
            found.append(min(near, key=lambda h: abs(h[0] - target)))
        else:
            missing.append(target)
    if missing:
        target = min(missing, key=lambda t: abs(t - p))
        new = dataclasses.replace(base, phase=Phase.REFINE, center=center, refinements=refinements)
        return new, Command(move=target - p, note="flank")
    lo, hi = min(found)[0], max(found)[0]
    basin = _basin(history, _margin(base))
    width = _width(cfg, history)
    c = attenuation_peak(basin, width=width)
    if c is None or not (lo <= c <= hi):
        c = global_peak(basin)
    if c is None or not (lo <= c <= hi):
        c = flank_center(found, width=width)
    if refinements + 1 >= cfg.refine_iterations or abs(c - center) < cfg.min_step:
        return _converged(base, state, obs, history, c, "to centre")
    return _flank_step(base, state, obs, history, c, refinements + 1)


def _margin(base) -> float:
    """The noise margin ``T`` in energy units."""
    cfg = base.config
    e_ref = cfg.e_max if cfg.e_max is not None else base.e_max_seen
    return cfg.threshold * e_ref if cfg.normalize else cfg.threshold


def _basin(history, margin: float):
    """The merged positions of the best one's basin: outwards from the best while the
    energy does not rise again by more than ``margin`` above its running minimum.
    A local maximum left behind beyond a dip (over the rotation's high floor, above
    half the best energy too) would otherwise pull the log-parabola off the peak."""
    xs, es = _merged(history)
    i = max(range(len(xs)), key=es.__getitem__)
    keep = [i]
    for way in (-1, 1):
        low, j = es[i], i + way
        while 0 <= j < len(xs) and es[j] <= low + margin:
            low = min(low, es[j])
            keep.append(j)
            j += way
    return [(xs[j], es[j]) for j in sorted(keep)]


def _outranked(base, state, obs, history, center: float, d: float, refinements: int):
    """Leave a bracket that was a local bump: the way to a flank found more energy.

    When the best visited position lies more than half a flank distance from the
    centre and beats every energy measured near the centre by more than the noise
    margin ``T``, the centre was a local maximum (a speckle bump, or two equal
    energies on a flat top): re-centre on the new best when it is bracketed (and
    its estimate lies far from the centre), else resume the seek towards it.  ``None``
    when the centre stands.
    """
    cfg = base.config
    xs, es = _merged(history)
    i = max(range(len(xs)), key=es.__getitem__)
    near = [e for x, e in zip(xs, es, strict=True) if abs(x - center) <= 0.5 * d]
    e_ref = cfg.e_max if cfg.e_max is not None else base.e_max_seen
    margin = _margin(base)
    if abs(xs[i] - center) <= 0.5 * d or not near or es[i] <= max(near) + margin:
        return None
    e_low = cfg.low_energy_fraction * e_ref
    p = obs.position
    target = peak_estimate(history, e_low=e_low, margin=margin)
    if target is not None:  # the best is bracketed: re-centre on it when it is far
        if abs(target - center) > 0.5 * d:
            return _flank_step(base, state, obs, history, target, refinements)
        return None
    direction = 1 if xs[i] > center else -1
    travel = cfg.limits.max_travel(cfg.axis)
    if abs(xs[i]) >= travel - cfg.min_step:
        return None  # the best lies at the travel limit: nothing beyond to seek
    new = dataclasses.replace(base, phase=Phase.SEEK, direction=direction, center=None)
    move = xs[i] + direction * cfg.probe_step - p
    return new, Command(move=move, note="resume seek")


def _width(cfg: RestoreConfig, history) -> float:
    """The attenuation width: calibrated, else a log-parabola over what was seen."""
    if cfg.width is not None:
        return cfg.width
    import numpy as np

    xs, es = _merged(history)
    if len(xs) >= 3 and min(es) > 0:
        a = np.polyfit(np.asarray(xs), np.log(np.asarray(es)), 2)[0]
        if a < 0:
            return float(math.sqrt(-1.0 / (2.0 * a)))
    return cfg.flank_distance


def flank_center(flanks, *, width: float) -> float:
    """Centre of a symmetric peak from the energies at two flank positions.

    For a Gaussian ``E = A exp(-(x - c)^2 / (2 w^2))`` the log-ratio of two flank
    energies is linear in ``c``, so ``c`` follows from the two flanks alone, whatever
    happens at the top of the peak (a dip when the image plane is inside the needle,
    speckle bumps).

    Parameters
    ----------
    flanks : sequence of two (position, energy) pairs
        At distinct positions.
    width : float
        Attenuation width ``w`` (axis units).

    Returns
    -------
    c : float
        Clipped to the interval between the two flanks.
    """
    (x1, e1), (x2, e2) = flanks[0], flanks[1]
    if x1 == x2:
        return x1
    tiny = 1e-300
    lr = math.log(max(e2, tiny)) - math.log(max(e1, tiny))
    c = ((x1 * x1 - x2 * x2) - 2.0 * width * width * lr) / (2.0 * (x1 - x2))
    return min(max(c, min(x1, x2)), max(x1, x2))


def _model_step(base, state, obs, history, e_low: float):
    """Strategy "model": bracket the peak, then narrow its interval (see _policy.py).

    Bracketed: the best window has significantly lower ones on both sides and the
    model's centre lies inside the positions seen.  Until then the probe seeks outwards.
    The budget counts every window still needed, including the steps of a final move
    longer than ``max_step`` and the final check.
    """
    cfg = base.config
    p = obs.position
    sigmas = base.sigmas
    used = base.iteration  # windows taken, this one included

    def windows(a: float, b: float) -> int:  # windows a move from a to b costs
        d = abs(b - a)
        return 0 if d < 0.5 * cfg.min_step else math.ceil(d / cfg.max_step - 1e-9)

    fit = model_fit(cfg, history, sigmas)
    if (
        fit is not None
        and fit.inside
        and bracketed(history, sigmas, z=cfg.bracket_z, e_low=e_low, landscape_cv=cfg.landscape_cv)
    ):
        half = fit.half_width(cfg.confidence_z)
        if half <= cfg.peak_tolerance:
            return _converged(base, state, obs, history, fit.center, "to peak")
        x = next_position(cfg, fit, history, sigmas, floor=obs.noise_floor)
        if used + windows(p, x) + max(windows(x, fit.center), 1) > cfg.max_positions:
            return _done(state, obs, history, "budget", fit.center - p, "to estimate")
        repeat = any(abs(x - h[0]) < 1e-6 for h in history)
        new = dataclasses.replace(base, phase=Phase.REFINE, center=fit.center)
        return new, Command(move=x - p, note="repeat" if repeat else "narrow")
    best = max(history, key=lambda h: h[1])[0]
    # not bracketed yet: on budget, the model's centre (inside the positions seen) beats
    # the single best window (measured on drawn landscapes, docs/algorithm.md)
    estimate = fit.center if fit is not None and fit.inside else best
    target, note = seek_target(cfg, history, sigmas, state.last_move, state.origin)
    if note == "travel limit":  # the energy rises beyond the travel, or both sides explored
        return _done(state, obs, history, "travel_limit", best - p, "to best")
    if used + windows(p, target) + max(windows(target, estimate), 1) > cfg.max_positions:
        return _done(state, obs, history, "budget", estimate - p, "to estimate")
    new = dataclasses.replace(base, phase=Phase.SEEK, direction=1 if target >= p else -1)
    return new, Command(move=target - p, note=note)


# -- the needle's echo (RestoreConfig.echo_refine) ---------------------------------------
def _echo_ready(st: ControllerState) -> bool:
    """The echo can be read: ``echo_refine`` applies, a window showed the shaft's line,
    and this run has not tried the echo yet."""
    return st.config.uses_echo and st.best_line is not None and not st.echo_tried


def _converged(base, state, obs, history, center: float, note: str):
    """The energy's estimate is ``center``: end there, or (``echo_refine``, a line seen)
    read the needle's echo about it first (:func:`_echo_step`)."""
    if _echo_ready(base):
        new = dataclasses.replace(
            base, phase=Phase.ECHO, echo_line=base.best_line, echo_center=float(center),
            echo_points=(), echo_shifts=0, echo_tried=True,
        )  # fmt: skip
        return _echo_next(new, state, obs, history)
    return _done(state, obs, history, "converged", center - obs.position, note)


def _echo_gone(new, state, obs, history, note: str):
    """The echo cannot decide: the energy's estimate, or (``echo_in_place_of_flanks``)
    strategy "flank" measures the flanks the echo phase took the place of."""
    c = float(new.echo_center)
    if new.flanks_skipped:
        back = dataclasses.replace(new, phase=Phase.REFINE)
        return _flank_step(back, state, obs, history, c, 0)
    return _done(state, obs, history, "converged", c - obs.position, note)


def _echo_targets(cfg: RestoreConfig, center: float) -> list[float]:
    """The three echo windows about ``center``, inside the travel."""
    travel = cfg.limits.max_travel(cfg.axis)
    d = cfg.echo_step
    return [min(max(center + k * d, -travel), travel) for k in (-1, 0, 1)]


def _echo_read(cfg: RestoreConfig, points, target: float):
    """The echo window read closest to ``target`` (within ``flank_reuse`` echo steps)."""
    near = [q for q in points if abs(q[0] - target) <= cfg.flank_reuse * cfg.echo_step]
    return min(near, key=lambda q: abs(q[0] - target)) if near else None


def _echo_next(new, state, obs, history):
    """Go to the nearest echo window not read yet, or decide from the three."""
    cfg = new.config
    p = obs.position
    targets = _echo_targets(cfg, new.echo_center)
    read = [_echo_read(cfg, new.echo_points, t) for t in targets]
    missing = [t for t, r in zip(targets, read, strict=True) if r is None]
    if missing:
        target = min(missing, key=lambda t: abs(t - p))
        return new, Command(move=target - p, note="echo")
    (xl, yl), (xm, ym), (xh, yh) = read
    if len({xl, xm, xh}) < 3:  # squeezed by the travel limit: the energy's estimate
        return _echo_gone(new, state, obs, history, "to centre")
    if max(yl, ym, yh) - min(yl, ym, yh) < cfg.echo_min_span:  # flat: it tells nothing
        return _echo_gone(new, state, obs, history, "to centre (flat echo)")
    if ym >= yl and ym >= yh:
        # a log-compressed Gaussian echo is a parabola in grey levels
        v = parabolic_peak([xl, xm, xh], [yl, ym, yh], log=False)
        v = min(max(v, xl), xh)
        return _done(state, obs, history, "converged", v - p, "to echo peak")
    best = (xl, yl) if yl > yh else (xh, yh)
    if new.echo_shifts < cfg.echo_shifts:  # the echo rises beyond an end: move the three
        moved = dataclasses.replace(new, echo_center=best[0], echo_shifts=new.echo_shifts + 1)
        return _echo_next(moved, state, obs, history)
    return _done(state, obs, history, "converged", best[0] - p, "to echo best")


def _echo_step(base, state, obs, history):
    """Phase "echo": take the window's echo, then the next window or the decision.

    A window whose echo is missing or does not stand out of the tissue beside it
    (``echo_min_contrast``) hands the decision back to the energy (:func:`_echo_gone`):
    the needle is not seen well enough to trust its brightness over the energy.
    """
    cfg = base.config
    ok = obs.echo is not None and (
        obs.echo_contrast is not None and obs.echo_contrast >= cfg.echo_min_contrast
    )
    if not ok:
        return _echo_gone(base, state, obs, history, "to centre (no echo)")
    new = dataclasses.replace(base, echo_points=(*state.echo_points, (obs.position, obs.echo)))
    return _echo_next(new, state, obs, history)
