"""Offline replay: recompute every energy and controller decision of a recorded session.

It reruns the controller, so it lives in the control layer; the frames come through the
session reader and are measured by :func:`vibalign.energy.measure` under the settings the
session stored, as the run loop measured them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._errors import InputError
from .._json import json_safe
from .._types import Axis
from ..energy import MeasureSettings, measure
from ..session import open_session
from ._combined import CombinedObservation, combined_step, initial_combined_state
from ._config import RestoreConfig
from ._controller import Observation, initial_state, step

__all__ = ["ReplayReport", "replay_session"]


@dataclass
class ReplayReport:
    """What ``replay_session`` recomputed and how it compares with the recording.

    Attributes
    ----------
    energies_recorded, energies_replayed : (N,) ndarray
        ``energies_replayed`` is NaN where an acquisition has no frames.
    energy_differences : list of dict
        ``{"index", "recorded", "replayed", "difference"}`` for every acquisition whose
        recomputed energy is not bit-for-bit equal to the recorded one.
    heatmap_differences : list of int
        Acquisitions whose recomputed heatmap differs from the stored one.
    decisions : list of dict
        Per controlled acquisition: recorded and replayed state and requested move.
    decision_differences : list of dict
        The decisions that differ.
    energies_match, decisions_match : bool or None
        None when nothing could be compared (no frames / no controller in the session).
    config_override : bool
        True when decisions were rerun under a configuration given by the caller.
    """

    path: str
    n_acquisitions: int
    band: tuple[float, float]
    roi: tuple[int, int, int, int] | None
    energies_recorded: np.ndarray
    energies_replayed: np.ndarray
    energy_differences: list[dict[str, Any]] = field(default_factory=list)
    heatmap_differences: list[int] = field(default_factory=list)
    decisions: list[dict[str, Any]] = field(default_factory=list)
    decision_differences: list[dict[str, Any]] = field(default_factory=list)
    energies_match: bool | None = None
    decisions_match: bool | None = None
    config_override: bool = False
    notes: list[str] = field(default_factory=list)
    settings: MeasureSettings | None = None

    @property
    def ok(self) -> bool:
        """Energies reproduced and (unless rerun under another config) decisions too."""
        if self.energies_match is False:
            return False
        return self.config_override or self.decisions_match is not False

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready data (non-finite numbers as None)."""
        return json_safe(
            {
                "path": self.path,
                "acquisitions": self.n_acquisitions,
                "band": list(self.band),
                "roi": list(self.roi) if self.roi else None,
                "settings": self.settings.to_config() if self.settings else None,
                "energies_match": self.energies_match,
                "decisions_match": self.decisions_match,
                "config_override": self.config_override,
                "ok": self.ok,
                "energies_recorded": [float(v) for v in self.energies_recorded],
                "energies_replayed": [float(v) for v in self.energies_replayed],
                "energy_differences": self.energy_differences,
                "heatmap_differences": self.heatmap_differences,
                "decisions": self.decisions,
                "decision_differences": self.decision_differences,
                "notes": self.notes,
            }
        )


def _load_config(config) -> RestoreConfig:
    if isinstance(config, RestoreConfig):
        return config
    if isinstance(config, dict):
        return RestoreConfig.from_dict(config)
    if isinstance(config, (str, os.PathLike)):
        return RestoreConfig.from_toml(config)
    raise InputError("config must be a RestoreConfig, a dict or the path of a TOML file")


def replay_session(path: str | os.PathLike, *, config=None) -> ReplayReport:
    """Recompute every energy and controller decision of a recorded session.

    Energies are recomputed from the stored frames with :func:`vibalign.energy.measure`
    under the stored frame rate and the stored measurement settings (band, ROI, trim:
    :meth:`~vibalign.energy.MeasureSettings.from_config`), the one measurement the run
    loops use; on the platform that recorded them they must be equal bit for bit.
    Decisions are recomputed by feeding the recomputed energies and the recorded
    positions to :func:`vibalign.control.step`, from
    :func:`~vibalign.control.initial_state`, and compared with the recorded requested
    moves.

    Parameters
    ----------
    path : str or Path
        A session file.
    config : RestoreConfig, dict or path, optional
        Rerun the decisions under this configuration instead of the recorded one
        ("what would Kp = x have done here?").  The positions stay the recorded ones, so
        only the decisions up to the first one that differs describe what the robot
        would have done.

    Returns
    -------
    ReplayReport
    """
    with open_session(path) as sf:
        settings = MeasureSettings.from_config(sf.config)
        band, roi = settings.band, settings.roi
        n = sf.n_acquisitions
        rec_e = sf.energies
        rep_e = np.full(n, np.nan)
        report = ReplayReport(
            path=str(path),
            n_acquisitions=n,
            band=band,
            roi=roi,
            energies_recorded=rec_e,
            energies_replayed=rep_e,
            settings=settings,
        )
        if not sf.complete:
            report.notes.append(
                f"session not closed normally (status {sf.status!r}): replaying its {n} "
                "completed acquisitions"
            )
        compared = 0
        rep_line = np.full(n, np.nan)  # the shaft line's confidence, recomputed
        for i in range(n):
            batch = sf.frames(i)
            if batch is None:
                continue
            m = measure(batch, settings, reference=sf.reference(i))
            heat = m.heatmap
            rep_e[i] = m.energy
            rep_line[i] = m.line_confidence
            compared += 1
            if rep_e[i] != rec_e[i]:
                report.energy_differences.append(
                    {
                        "index": i,
                        "recorded": float(rec_e[i]),
                        "replayed": float(rep_e[i]),
                        "difference": float(rep_e[i] - rec_e[i]),
                    }
                )
            stored = sf.heatmap(i)
            if stored is not None and not np.array_equal(stored, heat):
                report.heatmap_differences.append(i)
        if compared:
            report.energies_match = not report.energy_differences and not (
                report.heatmap_differences
            )
        else:
            report.notes.append("no frames stored (keep_frames=False): energies not recomputed")
        states = sf.states
        positions = sf.positions
        commands = sf.commands
        controlled = any(states)
        stored_config = sf.config
        # a monitoring session (vibalign monitor) holds several restorations between its
        # monitoring records: the controller is replayed on each restoration separately
        monitor = (sf.meta or {}).get("kind") == "monitor"
        records = [sf.acquisition(i, frames=False) for i in range(n)]
        segments = [r.extra.get("restoration") if monitor else 0 for r in records]
        # the controller's other inputs, as recorded (older files lack spread and time)
        observed = [
            {
                "noise_floor": r.noise_floor,
                "spread": (r.extra or {}).get("spread"),
                "elapsed_s": (r.extra or {}).get("elapsed_s"),
                "stderr": (r.extra or {}).get("stderr"),
                # echo_refine: the located segment and the needle's echo, as recorded
                **{k: (r.extra or {}).get(k) for k in ("line_px", "echo", "echo_contrast")},
                # recomputed where the frames are, else as recorded (region "shaft" only;
                # sessions recorded before the controller read it have none)
                "line_confidence": (
                    None
                    if "line_confidence" not in (r.extra or {})
                    else float(rep_line[i])
                    if np.isfinite(rep_line[i])
                    else r.extra["line_confidence"]
                ),
            }
            for i, r in enumerate(records)
        ]
    if config is None and not controlled:
        report.notes.append("no controller decisions recorded (raw recording)")
        return report
    cfg = _load_config(config if config is not None else stored_config)
    report.config_override = config is not None
    # energies fed to the controller: recomputed where possible, else the recorded ones
    energies = np.where(np.isnan(rep_e), rec_e, rep_e)
    if cfg.axis is Axis.BOTH:
        _replay_combined(report, cfg, energies, positions, states, records)
        return report
    state = initial_state(cfg)
    done = False
    segment = 0
    for i in range(n):
        if segments[i] is None:
            continue  # a monitoring record: no controller decision
        if segments[i] != segment:
            segment, state, done = segments[i], initial_state(cfg), False
        if done:
            report.notes.append(f"acquisition {i}: final check after the run ended, no decision")
            continue
        phase = state.phase.value
        state, command = step(state, _observation(energies[i], positions[i], observed[i]))
        d = {
            "index": i,
            "state_recorded": states[i],
            "state_replayed": phase,
            "move_recorded": float(commands[i, 0]),
            "move_replayed": float(command.move),
            "done": bool(command.done),
            "status": command.status,
        }
        _compare(report, d)
        done = bool(command.done)
    report.decisions_match = not report.decision_differences
    return report


def _compare(report: ReplayReport, d: dict) -> None:
    """Keep one replayed decision; a difference when the move (or a recorded state) differs."""
    report.decisions.append(d)
    if d["move_recorded"] != d["move_replayed"] or (
        d["state_recorded"] and d["state_recorded"] != d["state_replayed"]
    ):
        report.decision_differences.append(d)


def _replay_combined(report: ReplayReport, cfg, energies, positions, states, records) -> None:
    """Axis "both": rerun :func:`combined_step` on the recorded windows (both
    coordinates, the shaft seen, floor, spread, elapsed time) and compare both
    components of every requested move."""

    def num(v):
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    state = initial_combined_state(cfg)
    done = False
    for i, rec in enumerate(records):
        ex = rec.extra or {}
        if done:
            report.notes.append(f"acquisition {i}: final check after the run ended, no decision")
            continue
        if "position_deg" not in ex:
            report.notes.append(f"acquisition {i}: no rotation coordinate recorded, no decision")
            continue
        shaft = ex.get("shaft_mm")
        prof = ex.get("profile")
        phase = state.phase
        state, command = combined_step(
            state,
            CombinedObservation(
                energy=float(energies[i]),
                position_mm=float(positions[i]),
                position_deg=float(ex["position_deg"]),
                noise_floor=num(rec.noise_floor),
                spread=num(ex.get("spread")),
                elapsed_s=num(ex.get("elapsed_s")),
                shaft_mm=None if shaft is None else (float(shaft[0]), float(shaft[1])),
                profile=None if not prof else tuple((float(x), float(e)) for x, e in prof),
                line_px=ex.get("line_px"),
                echo=num(ex.get("echo")),
                echo_contrast=num(ex.get("echo_contrast")),
                echo_sd=num(ex.get("echo_sd")),
            ),
        )
        recorded = [float(v) for v in ex.get("move_requested", (np.nan, np.nan))]
        d = {
            "index": i,
            "state_recorded": states[i],
            "state_replayed": phase,
            "move_recorded": recorded,
            "move_replayed": [float(command.move_mm), float(command.move_deg)],
            "done": bool(command.done),
            "status": command.status,
        }
        _compare(report, d)
        done = bool(command.done)
    report.decisions_match = not report.decision_differences


def _observation(energy, position, extra) -> Observation:
    """The controller's observation of a recorded window: floor, spread and elapsed
    time from the record when it has them (``None`` otherwise)."""

    def num(key):
        v = extra.get(key)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    return Observation(
        energy=float(energy),
        position=float(position),
        noise_floor=num("noise_floor"),
        spread=num("spread"),
        elapsed_s=num("elapsed_s"),
        stderr=num("stderr"),
        line_confidence=num("line_confidence"),
        line_px=extra.get("line_px"),
        echo=num("echo"),
        echo_contrast=num("echo_contrast"),
    )
