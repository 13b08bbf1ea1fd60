"""The alignment monitor: streaming energy on every frame, misalignment events, restorations."""

from __future__ import annotations

import dataclasses
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .. import __version__
from .._errors import ConfigError, DeviceError, StopRequested
from .._types import FrameBatch, Pose, ProbeMove
from ..control import RestoreConfig, axis_position, measure_settings, restore
from ..energy import StreamingEnergy, measure
from ..session import Acquisition
from ._detector import DetectorSettings, MisalignmentDetector

__all__ = ["FrameUpdate", "Monitor", "MonitorEvent", "MonitorResult", "MonitorSettings", "SimDrift"]

#: What :attr:`Monitor.status` can be.
STATUSES = ("starting", "referencing", "monitoring", "misaligned", "restoring", "stopped", "ended")


@dataclass(frozen=True)
class MonitorSettings:
    """How the monitor takes its reference, detects a misalignment and reacts.

    Parameters
    ----------
    detector : DetectorSettings
        Fraction of the reference and hold time (with hysteresis) of a misalignment.
    reference_s : float
        Once the streaming window is full (at the start, after a calibration or a
        restoration), the reference is the median E_avg over this many seconds.
    auto : bool
        Start a restoration by itself on a misalignment event.
    max_failed_restorations : int
        Consecutive restorations that end without converging before ``auto`` pauses
        (the operator's Restore button still works; a converged one resets the count).
    chunk_frames : int
        Frames asked of the source per read (1 = the energy and the page update on
        every frame; more is cheaper in simulation).
    record_every : int or None
        Frames between two monitoring records in the session file (default: the
        window, so every frame is stored once); events force a record at once.
    pace : bool
        Deliver frames no faster than the source's ``fs`` in wall time (simulation:
        makes a live demo run at the real frame rate).
    heatmap_every : int
        Frames between two heatmaps handed to observers (the page's overlay).  The
        heatmap describes the last ``window`` frames (2 s), so a new one every few
        frames looks the same and saves the per-pixel work on the other frames.
    """

    detector: DetectorSettings = field(default_factory=DetectorSettings)
    reference_s: float = 1.0
    auto: bool = False
    max_failed_restorations: int = 3
    chunk_frames: int = 1
    record_every: int | None = None
    pace: bool = False
    heatmap_every: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.detector, DetectorSettings):
            raise ConfigError("MonitorSettings.detector must be a DetectorSettings")
        if not (math.isfinite(self.reference_s) and 0 <= self.reference_s <= 60):
            raise ConfigError(f"reference_s must be in [0, 60] seconds, got {self.reference_s}")
        for name, lo in (("max_failed_restorations", 1), ("chunk_frames", 1), ("heatmap_every", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"{name} must be an integer >= {lo}, got {v!r}")
        if self.record_every is not None and (
            isinstance(self.record_every, bool)
            or not isinstance(self.record_every, int)
            or self.record_every < 2
        ):
            raise ConfigError(
                f"record_every must be an integer >= 2 frames, got {self.record_every!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class MonitorEvent:
    """Something the monitor did or saw: ``kind`` at time ``t`` (monitor clock), frame ``frame``."""

    kind: str
    t: float
    frame: int
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "t": self.t, "frame": self.frame, **self.detail}


@dataclass
class FrameUpdate:
    """What observers get for every frame (and every restoration window).

    Attributes
    ----------
    index : int
        Frames seen by the monitor so far (restoration windows count their frames).
    t : float
        Monitor clock (s).
    wall : float
        ``time.time()`` when the frame came out of the source (for latency).
    frame : (H, W) ndarray
        The newest frame.
    heatmap : (H, W) ndarray or None
        The streaming heatmap (None while the window fills, when nobody asked for it,
        and between two of every ``heatmap_every`` frames: keep the last one).
    metric, reference, threshold : float or None
    status : str
        One of :data:`STATUSES`.
    restoration : dict or None
        While restoring: the controller's phase, position, energy and moves so far.
    needle : ((x0, y0), (x1, y1)) or None
        Needle estimate in pixels, when the monitor has an estimator.
    """

    index: int
    t: float
    wall: float
    frame: np.ndarray
    heatmap: np.ndarray | None
    metric: float | None
    reference: float | None
    threshold: float | None
    status: str
    restoration: dict[str, Any] | None = None
    needle: Any = None


@dataclass
class MonitorResult:
    """How a monitoring run ended: ``status``, ``message``, events, restorations."""

    status: str
    message: str
    frames: int
    events: list[MonitorEvent]
    restorations: list[Any]  # one Session per restoration

    def summary(self) -> dict[str, Any]:
        kinds = [e.kind for e in self.events]
        return {
            "status": self.status,
            "message": self.message,
            "frames": self.frames,
            "misalignments": kinds.count("misaligned"),
            "restorations": [
                {"status": s.status, "message": s.message, "positions": len(s)}
                for s in self.restorations
            ],
            "events": [e.to_dict() for e in self.events],
        }


class SimDrift:
    """A scripted misalignment of the simulated probe (the patient or the tissue moves).

    Each step ``(t_s, offset_mm, rotation_deg, duration_s)`` shifts the probe, starting
    ``t_s`` seconds after the monitor started, by ``offset_mm`` along the elevation axis
    and ``rotation_deg`` about the probe axis, spread evenly over ``duration_s`` (0 = at
    once).  Nobody commands it: the probe drifts as when it slips in its holder or is
    nudged, and the monitor only sees the energy drop.

    Parameters
    ----------
    steps : iterable of (4,) tuple of float
    """

    def __init__(self, steps: Iterable[tuple[float, float, float, float]]) -> None:
        self.steps = []
        for s in steps:
            try:
                t, off, rot, dur = (float(v) for v in s)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"drift step {s!r}: expected (t_s, offset_mm, rotation_deg, duration_s)"
                ) from None
            if not all(math.isfinite(v) for v in (t, off, rot, dur)) or t < 0 or dur < 0:
                raise ConfigError(f"drift step {s!r}: times must be >= 0 and values finite")
            self.steps.append((t, off, rot, dur))
        self._applied = [0.0] * len(self.steps)  # fraction of each step applied so far

    @classmethod
    def parse(cls, text: str) -> SimDrift:
        """``"T:MM[:DEG[:DUR]]"`` items separated by commas, e.g. ``"5:2.5:0:1"``."""
        steps = []
        for item in (p for p in text.split(",") if p.strip()):
            parts = item.split(":")
            if not 2 <= len(parts) <= 4:
                raise ConfigError(f"--drift {item!r}: expected T:MM[:DEG[:DUR]], e.g. 5:2.5")
            try:
                vals = [float(p) for p in parts] + [0.0] * (4 - len(parts))
            except ValueError:
                raise ConfigError(f"--drift {item!r}: expected numbers, e.g. 5:2.5:0:1") from None
            steps.append(tuple(vals))
        return cls(steps)

    def apply(self, sim, t: float) -> None:
        """Move ``sim``'s probe by what the script has done between the last call and ``t``."""
        for i, (t0, off, rot, dur) in enumerate(self.steps):
            done = 1.0 if t >= t0 + dur else max(0.0, (t - t0) / dur) if dur > 0 else 0.0
            if t < t0:
                done = 0.0
            delta = done - self._applied[i]
            if delta <= 0:
                continue
            self._applied[i] = done
            move = ProbeMove(
                translation_mm=(0.0, off * delta, 0.0), rotation_deg=(0.0, 0.0, rot * delta)
            )
            sim.set_pose(sim.pose.moved(move, pivot_mm=sim.robot_config.pivot_mm))


class _Guard:
    """Wraps a device so that nothing moves once the operator pressed Stop."""

    def __init__(self, device, stopped: threading.Event, halted: threading.Event):
        self._device, self._stopped, self._halted = device, stopped, halted

    def _check(self) -> None:
        if self._stopped.is_set():
            raise StopRequested("stopped by the operator")
        if self._halted.is_set():
            raise StopRequested("the monitor is shutting down")

    def move(self, move):
        self._check()
        return self._device.move(move)

    def acquire(self, n_frames):
        self._check()
        return self._device.acquire(n_frames)

    def __getattr__(self, name):
        return getattr(self._device, name)


class _SegmentSink:
    """Forwards one restoration's acquisitions into the monitor's session sinks.

    ``restore`` begins and ends its own session; here that becomes one segment of the
    monitoring session: acquisitions are renumbered and tagged, begin/end become events.
    """

    def __init__(self, monitor: Monitor, number: int):
        self.monitor, self.number = monitor, number

    def begin(self, meta, config) -> None:
        pass

    def add(self, acq: Acquisition) -> None:
        self.monitor._write(
            dataclasses.replace(
                acq, extra={**acq.extra, "kind": "restore", "restoration": self.number}
            )
        )

    def end(self, status, message) -> None:
        pass


class Monitor:
    """Watches the alignment during an insertion and restores it when it is lost.

    On every frame the streaming energy (:class:`~vibalign.energy.StreamingEnergy`,
    window ``config.window_frames``) is updated.  A reference E is taken when aligned
    (at the start, and after each converged restoration); a
    :class:`MisalignmentDetector` turns a sustained drop below ``fraction`` of it into
    a ``misaligned`` event; with ``settings.auto`` (or on :meth:`request_restore`)
    :func:`vibalign.control.restore` runs on the same devices, then monitoring resumes.
    Every event and every restoration window goes to the session sinks.

    Parameters
    ----------
    world : vibalign.control World
        ``robot``, ``source``, ``vibrator``, ``clock``, ``sleep``, ``truth`` and (in
        simulation) ``sim``; e.g. from the device factory ``open_world``.
    config : RestoreConfig
        The restoration's configuration; its window, band, ROI and trim define E.
    settings : MonitorSettings, optional
    sinks : sequence of SessionSink
        E.g. an :class:`~vibalign.session.H5SessionWriter`; one session for the whole run.
    drift : SimDrift, optional
        Simulation only: a scripted misalignment.
    needle : callable, optional
        ``needle(heatmap) -> ((x0, y0), (x1, y1))`` or None: a needle estimate drawn on
        the page.
    meta : dict, optional
        Extra session metadata.

    Notes
    -----
    Thread model: :meth:`run` (or :meth:`start`, which runs it in a thread) is the only
    code that reads the source, moves the robot or writes the session.  :meth:`stop`,
    :meth:`request_restore`, :meth:`snapshot` and :meth:`shutdown` may be called from
    any thread (the web server's).
    """

    def __init__(
        self,
        world,
        config: RestoreConfig,
        *,
        settings: MonitorSettings | None = None,
        sinks: Iterable[Any] = (),
        drift: SimDrift | None = None,
        needle: Callable[[np.ndarray], Any] | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(config, RestoreConfig):
            raise ConfigError("Monitor: config must be a RestoreConfig")
        self.settings = settings if settings is not None else MonitorSettings()
        if not isinstance(self.settings, MonitorSettings):
            raise ConfigError("Monitor: settings must be a MonitorSettings")
        if drift is not None and getattr(world, "sim", None) is None:
            raise ConfigError("a scripted drift needs the simulator (--world sim)")
        self.world = world
        self.config = config
        self.sinks = list(sinks)
        self.drift = drift
        self.needle = needle
        self.meta = dict(meta or {})
        self.detector = MisalignmentDetector(self.settings.detector)
        self.events: list[MonitorEvent] = []
        self.restorations: list[Any] = []
        self.status = "starting"
        self.frames = 0
        self.metric: float | None = None
        self.reference: float | None = None
        self.restoration: dict[str, Any] | None = None
        self.failed_restorations = 0
        self._stopped = threading.Event()  # operator Stop: no motion until Restore
        self._halt = threading.Event()  # end the run
        self._restore_wanted = threading.Event()
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()  # events from other threads
        self._observers: list[Callable[[FrameUpdate], None]] = []
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._result: MonitorResult | None = None
        self._error: BaseException | None = None
        self._pending: list[dict[str, Any]] = []
        self._record_index = 0
        self._robot = _Guard(world.robot, self._stopped, self._halt)
        self._source = _Guard(world.source, self._stopped, self._halt)
        self._wants_heatmap = False

    # -- observers and control (any thread) -----------------------------------------------
    def subscribe(self, callback: Callable[[FrameUpdate], None], *, heatmap: bool = True) -> None:
        """Call ``callback(update)`` on every frame (from the monitor's thread: keep it short)."""
        with self._lock:
            self._observers.append(callback)
            self._wants_heatmap = self._wants_heatmap or heatmap

    @property
    def clock(self) -> Callable[[], float]:
        return self.world.clock

    def snapshot(self) -> dict[str, Any]:
        """The state as plain JSON-able values (what ``GET /api/state`` returns)."""
        with self._lock:
            thr = self.detector.threshold(self.reference)
            return {
                "frames": int(self.frames),
                "metric": _finite_or_none(self.metric),
                "reference": _finite_or_none(self.reference),
                "threshold": _finite_or_none(thr),
                "status": self.status,
                "auto": bool(self.settings.auto),
                "restoration": dict(self.restoration) if self.restoration else None,
                "restorations": len(self.restorations),
                "failed_restorations": self.failed_restorations,
                "events": [e.to_dict() for e in self.events[-20:]],
                "vibrating": _safe_bool(lambda: self.world.vibrator.running),
            }

    def stop(self, reason: str = "operator") -> dict[str, Any]:
        """Stop the robot and the vibrator now; no motion until :meth:`request_restore`.

        Safe from any thread and at any time.  Returns what was stopped (and any
        failure to stop, which is also an event).
        """
        self._stopped.set()
        self._restore_wanted.clear()
        out: dict[str, Any] = {"robot": "stopped", "vibrator": "stopped"}
        for name, dev in (("robot", self.world.robot), ("vibrator", self.world.vibrator)):
            try:
                dev.stop()
            except Exception as exc:  # report, and still stop the other one
                out[name] = f"stop failed: {exc}"
        with self._lock:
            if self.status != "ended":
                self.status = "stopped"
        self._inbox.put(("stop", {"reason": reason, **out}))
        return out

    def request_restore(self) -> None:
        """Start a restoration at the next frame (also after :meth:`stop`)."""
        if self._halt.is_set():
            raise DeviceError("the monitor has ended: start a new one")
        self._restore_wanted.set()
        self._inbox.put(("restore_requested", {}))

    def shutdown(self) -> None:
        """End the run (the robot is stopped, the vibrator too if the monitor started it)."""
        self._halt.set()

    def start(self, **run_kwargs) -> Monitor:
        """Run :meth:`run` in a background thread."""
        if self._thread is not None:
            raise ConfigError("Monitor.start: already started")
        self._thread = threading.Thread(
            target=self._run_thread, kwargs=run_kwargs, name="vibalign-monitor", daemon=True
        )
        self._thread.start()
        return self

    def _run_thread(self, **kwargs) -> None:
        try:
            self.run(**kwargs)
        except BaseException as exc:  # kept for join()
            self._error = exc

    def join(self, timeout: float | None = None) -> MonitorResult | None:
        """Wait for the background run; re-raise its exception; return its result."""
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                return None
        if self._error is not None:
            raise self._error
        return self._result

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- the loop (one thread) ------------------------------------------------------------
    def run(
        self, *, duration_s: float | None = None, max_frames: int | None = None
    ) -> MonitorResult:
        """Monitor until :meth:`shutdown`, ``duration_s`` (monitor clock) or ``max_frames``.

        Returns
        -------
        MonitorResult
            ``status`` "ended" (asked to end), or the fault that ended it
            ("frame_timeout", "robot_fault", "vibrator_fault", "device_error").
        """
        from .._errors import FrameTimeoutError, RobotFaultError, VibratorFaultError

        cfg, w = self.config, self.world
        source = w.source
        meta = {
            "kind": "monitor",
            "axis": cfg.axis.value,
            "unit": cfg.axis.unit,
            "strategy": cfg.strategy,
            "vibalign_version": __version__,
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "monitor": self.settings.to_dict(),
            **self.meta,
        }
        for sink in self.sinks:
            sink.begin(dict(meta), cfg.to_dict())
        status, message = "ended", ""
        started_vibrator = False
        try:
            if not w.vibrator.running:
                w.vibrator.start(
                    frequency_hz=cfg.vibration_hz, amplitude_deg=cfg.vibration_amplitude_deg
                )
                started_vibrator = True
            self._start_pose = w.robot.pose()
            self._t0 = w.clock()
            self._wall0, self._pace_from = time.monotonic(), 0
            self._energy = StreamingEnergy(
                source.frame_shape,
                fs=source.fs,
                window=cfg.window_frames,
                band=cfg.band,
                taper="hann" if cfg.metric == "tapered" else None,
            )
            self._ring: deque = deque(maxlen=cfg.window_frames)
            self._since_record = 0
            self._ref_values: list[float] = []
            self._ref_start: float | None = None
            self._event("started", {"auto": self.settings.auto})
            while not self._halt.is_set():
                t = w.clock() - self._t0
                if duration_s is not None and t >= duration_s:
                    message = f"monitored for {t:.1f} s"
                    break
                if max_frames is not None and self.frames >= max_frames:
                    message = f"monitored {self.frames} frames"
                    break
                self._drain_inbox()
                if self._restore_wanted.is_set():
                    self._restore_wanted.clear()
                    self._restoration("operator")
                    continue
                self._step()
            else:
                message = f"ended after {self.frames} frames"
        except StopRequested:
            message = f"ended after {self.frames} frames"
        except (FrameTimeoutError, RobotFaultError, VibratorFaultError, DeviceError) as exc:
            status = {
                FrameTimeoutError: "frame_timeout",
                RobotFaultError: "robot_fault",
                VibratorFaultError: "vibrator_fault",
            }.get(type(exc), "device_error")
            message = f"{status.replace('_', ' ')}: {exc}"
            _quiet(w.robot.stop)
        except BaseException as exc:
            _quiet(w.robot.stop)
            if started_vibrator:
                _quiet(w.vibrator.stop)
            self._event("error", {"message": f"{type(exc).__name__}: {exc}"})
            _quiet(self._flush_events)
            why = f"{type(exc).__name__}: {exc}".splitlines()[0]
            for sink in self.sinks:
                _quiet(lambda s=sink, why=why: s.end("error", why))
            with self._lock:
                self.status = "ended"
            raise
        if started_vibrator:
            _quiet(w.vibrator.stop)
        self._drain_inbox()
        self._event("ended", {"status": status, "message": message})
        self._flush_events()
        for sink in self.sinks:
            sink.end(status, message)
        with self._lock:
            self.status = "ended"
        self._result = MonitorResult(
            status, message, self.frames, list(self.events), list(self.restorations)
        )
        return self._result

    def _step(self) -> None:
        """Read frames, update E, the reference and the detector; record; publish."""
        w, s = self.world, self.settings
        if self.drift is not None:
            self.drift.apply(w.sim, w.clock() - self._t0)
        batch = w.source.acquire(s.chunk_frames)
        wall = time.time()
        ts = batch.timestamps
        for i, frame in enumerate(batch.frames):
            self._energy.push(frame)
            self._ring.append((frame, float(ts[i]) if ts is not None else math.nan))
        self.frames += len(batch)
        self._since_record += len(batch)
        t = w.clock() - self._t0
        metric = self._energy.metric if self._energy.ready else None
        event = None
        with self._lock:
            self.metric = metric
            status = self.status
        if metric is not None and status in ("starting", "referencing"):
            self._take_reference(t, metric)
        elif metric is not None and status in ("monitoring", "misaligned"):
            event = self.detector.update(t, metric, self.reference)
            if event == "misaligned":
                self._set_status("misaligned")
                self._event("misaligned", {"metric": metric, "reference": self.reference})
            elif event == "realigned":
                self._set_status("monitoring")
                self._event("realigned", {"metric": metric, "reference": self.reference})
        every = s.record_every or self.config.window_frames
        if self._since_record >= every or (self._pending and self._energy.ready):
            self._record(batch.fs)
        self._publish(batch.frames[-1], wall, t)
        if (
            event == "misaligned"
            and s.auto
            and not self._stopped.is_set()
            and self.failed_restorations < s.max_failed_restorations
        ):
            self._restoration("auto")
        if s.pace:
            ahead = (self.frames - self._pace_from) / batch.fs - (time.monotonic() - self._wall0)
            if ahead > 0:
                time.sleep(ahead)

    def _take_reference(self, t: float, metric: float) -> None:
        if self._ref_start is None:
            self._ref_start = t
            self._set_status("referencing")
        self._ref_values.append(metric)
        if t - self._ref_start >= self.settings.reference_s:
            ref = float(np.median(self._ref_values))
            with self._lock:
                self.reference = ref
            self.detector.reset()
            self._ref_values, self._ref_start = [], None
            self._set_status("monitoring")
            self._event("reference", {"reference": ref})

    def _restoration(self, reason: str) -> None:
        """Run :func:`restore` on the devices, then take a new reference."""
        w, cfg = self.world, self.config
        number = len(self.restorations) + 1
        self._stopped.clear()
        self._set_status("restoring")
        self._event("restoration_started", {"restoration": number, "reason": reason})
        self._flush_events()
        if not w.vibrator.running:  # after a Stop: restore must not stop it when done
            w.vibrator.start(
                frequency_hz=cfg.vibration_hz, amplitude_deg=cfg.vibration_amplitude_deg
            )
        moves: list[float] = []

        def progress(acq: Acquisition, command) -> None:
            if command is not None:
                moves.append(float(acq.move_made))
            info = {
                "number": number,
                "phase": acq.state,
                "position": float(acq.position),
                "energy": float(acq.energy),
                "moves": list(moves),
                "note": acq.extra.get("note", "final check" if command is None else ""),
            }
            with self._lock:
                self.restoration = info
            self.frames += len(acq.frames) if acq.frames is not None else 0
            if acq.frames is not None:
                self._publish(
                    acq.frames.frames[-1],
                    time.time(),
                    w.clock() - self._t0,
                    heatmap=acq.heatmap,
                    metric=float(acq.energy),
                )

        session = restore(
            self._robot,
            self._source,
            w.vibrator,
            cfg,
            sinks=[_SegmentSink(self, number)],
            progress=progress,
            meta={"restoration": number},
            **w.restore_kwargs(),
        )
        self.restorations.append(session)
        converged = session.status == "converged"
        self.failed_restorations = 0 if converged else self.failed_restorations + 1
        detail = {
            "restoration": number,
            "status": session.status,
            "message": session.message,
            "positions": len(session),
        }
        if w.truth is not None:
            detail["truth"] = dict(w.truth())
        self._event("restoration_ended", detail)
        with self._lock:
            self.restoration = {**(self.restoration or {}), "status": session.status}
        # the probe has moved: the window restarts, and a reference follows when aligned
        self._wall0, self._pace_from = time.monotonic(), self.frames  # pace from here on
        self._energy.reset()
        self._ring.clear()
        self._since_record = 0
        self.detector.reset()
        self._ref_values, self._ref_start = [], None
        if session.status == "stopped" or self._stopped.is_set():
            self._set_status("stopped")
        elif converged:
            self._set_status("starting")
        else:
            self._set_status("misaligned")
            if self.failed_restorations >= self.settings.max_failed_restorations:
                self._event("auto_paused", {"failed": self.failed_restorations})
            # misaligned with the old reference: the detector may call for another try
            self.detector.state = dataclasses.replace(self.detector.state, misaligned=False)
        self._flush_events()
        if session.status in ("frame_timeout", "robot_fault", "vibrator_fault", "device_error"):
            # a device fault inside the restoration ends the monitoring too
            from .._errors import FrameTimeoutError, RobotFaultError, VibratorFaultError

            faults = {
                "frame_timeout": FrameTimeoutError,
                "robot_fault": RobotFaultError,
                "vibrator_fault": VibratorFaultError,
            }
            cls = faults.get(session.status, DeviceError)
            raise cls(f"during restoration {number}: {session.message}")

    # -- helpers --------------------------------------------------------------------------
    def _set_status(self, status: str) -> None:
        with self._lock:
            if self._stopped.is_set() and status not in ("restoring", "ended"):
                status = "stopped"
            self.status = status

    def _event(self, kind: str, detail: dict[str, Any]) -> None:
        ev = MonitorEvent(
            kind, float(self.world.clock() - getattr(self, "_t0", 0.0)), self.frames, detail
        )
        with self._lock:
            self.events.append(ev)
        self._pending.append(ev.to_dict())

    def _drain_inbox(self) -> None:
        while True:
            try:
                kind, detail = self._inbox.get_nowait()
            except queue.Empty:
                return
            self._event(kind, detail)

    def _flush_events(self) -> None:
        """Write pending events now (with the last window when there is one)."""
        if not self.sinks:
            self._pending.clear()
        if not self._pending:
            return
        if hasattr(self, "_ring") and len(self._ring) >= 2 and self._energy.ready:
            self._record(self.world.source.fs)
        else:
            # no full window to attach them to: an event-only record
            self._write(
                Acquisition(
                    index=0,
                    pose=self._pose(),
                    position=self._position(),
                    energy=math.nan,
                    state=self.status,
                    timestamp=float(self.world.clock()),
                    extra={"kind": "event", "events": list(self._pending)},
                )
            )
            self._pending.clear()

    def _pose(self) -> Pose:
        try:
            return self.world.robot.pose()
        except Exception:  # a faulted robot must not stop the record of the fault
            return Pose()

    def _position(self) -> float:
        try:
            return axis_position(self.world.robot.pose(), self._start_pose, self.config.axis)
        except Exception:
            return math.nan

    def _record(self, fs: float) -> None:
        """One monitoring record: the last window, its exact energy, state and events."""
        self._since_record = 0
        if not self.sinks:
            self._pending.clear()
            return
        cfg = self.config
        frames = np.stack([f for f, _ in self._ring])
        ts = np.array([t for _, t in self._ring])
        batch = FrameBatch(frames, fs, None if np.isnan(ts).all() else ts, {"source": "monitor"})
        # the same measurement as restore and replay (exact, not the sliding DFT)
        reference = None
        if cfg.metric == "lockin" and batch.timestamps is not None:
            reference = self.world.vibrator.readback(float(batch.timestamps[0]) - 1.0 / fs)
        m = measure(batch, measure_settings(cfg), reference=reference)
        heat, energy = m.heatmap, m.energy
        pose = self._pose()
        extra = {
            "kind": "monitor",
            "streaming_metric": self.metric,
            "reference": self.reference,
            "threshold": self.detector.threshold(self.reference),
            "events": list(self._pending),
            "fs": float(fs),
        }
        self._pending.clear()
        truth = self.world.truth() if self.world.truth is not None else None
        self._write(
            Acquisition(
                index=0,
                pose=pose,
                position=self._position(),
                energy=energy,
                heatmap=heat,
                frames=batch,
                state=self.status,
                timestamp=float(self.world.clock()),
                truth=dict(truth) if truth else None,
                noise_floor=m.noise_floor,
                n_frames=m.n_frames,
                extra=extra,
                reference=reference,
            )
        )

    def _write(self, acq: Acquisition) -> None:
        acq = dataclasses.replace(acq, index=self._record_index)
        self._record_index += 1
        for sink in self.sinks:
            sink.add(acq)

    def _publish(self, frame, wall, t, *, heatmap=None, metric=None) -> None:
        with self._lock:
            observers = list(self._observers)
            want_heat = self._wants_heatmap
            status, reference = self.status, self.reference
            restoration = dict(self.restoration) if self.restoration else None
            if metric is None:
                metric = self.metric
        if not observers:
            return
        if (
            heatmap is None
            and want_heat
            and self._energy.ready
            and self.frames % self.settings.heatmap_every < self.settings.chunk_frames
        ):
            heatmap = self._energy.heatmap
        needle = None
        if self.needle is not None and heatmap is not None:
            try:
                needle = self.needle(heatmap)
            except Exception:  # an estimate must never stop the monitor
                needle = None
        update = FrameUpdate(
            index=self.frames,
            t=float(t),
            wall=float(wall),
            frame=frame,
            heatmap=heatmap,
            metric=_finite_or_none(metric),
            reference=_finite_or_none(reference),
            threshold=_finite_or_none(self.detector.threshold(reference)),
            status=status,
            restoration=restoration,
            needle=needle,
        )
        for cb in observers:
            try:
                cb(update)
            except Exception:  # a broken observer must not stop the monitor
                pass


def _finite_or_none(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _safe_bool(fn) -> bool | None:
    try:
        return bool(fn())
    except Exception:
        return None


def _quiet(fn) -> None:
    try:
        fn()
    except Exception:
        pass
