"""The alignment monitor: the pure detector, and closed-loop monitoring in the simulator."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from vibalign import ConfigError
from vibalign.control import RestoreConfig
from vibalign.hardware._worlds import sim_world
from vibalign.monitor import (
    DetectorSettings,
    DetectorState,
    MisalignmentDetector,
    Monitor,
    MonitorSettings,
    SimDrift,
    detect,
)

S = DetectorSettings(fraction=0.5, hold_s=1.0, release_fraction=0.7, release_hold_s=0.5)


def _feed(values, *, dt=0.1, reference=100.0, settings=S):
    """Events of a detector fed ``values`` at ``dt`` intervals: [(t, event), ...]."""
    state, out = DetectorState(), []
    for i, v in enumerate(values):
        state, ev = detect(state, t=i * dt, metric=v, reference=reference, settings=settings)
        if ev:
            out.append((round(i * dt, 6), ev))
    return out, state


# -- the pure detector -----------------------------------------------------------------------
def test_detector_raises_only_after_the_hold_time_below_the_fraction():
    events, state = _feed([100.0] * 5 + [40.0] * 20)
    # below from t=0.5; held 1.0 s at t=1.5
    assert events == [(1.5, "misaligned")]
    assert state.misaligned


def test_detector_ignores_a_dip_shorter_than_the_hold_time():
    events, state = _feed([100.0] * 5 + [40.0] * 9 + [100.0] + [40.0] * 9)
    assert events == []
    assert not state.misaligned


def test_detector_hysteresis_needs_the_release_fraction_for_the_release_time():
    values = [40.0] * 12 + [60.0] * 20 + [75.0] * 4 + [40.0] + [75.0] * 10
    events, state = _feed(values)
    # 60 % is above the 50 % trigger but below the 70 % release: stays misaligned
    assert events[0] == (1.0, "misaligned")
    # 75 % for 0.4 s, interrupted, then 0.5 s more: realigned 0.5 s after the restart
    assert events[1:] == [(4.2, "realigned")]
    assert not state.misaligned


def test_detector_holds_its_state_without_a_metric_or_reference():
    state = DetectorState(misaligned=False, since=2.0)
    for metric, ref in ((None, 100.0), (float("nan"), 100.0), (10.0, None), (10.0, 0.0)):
        new, ev = detect(state, t=10.0, metric=metric, reference=ref, settings=S)
        assert ev is None and new == DetectorState(False, None)


def test_detector_with_zero_hold_fires_at_once_and_class_wrapper_matches():
    zero = DetectorSettings(fraction=0.5, hold_s=0.0, release_fraction=0.5, release_hold_s=0.0)
    det = MisalignmentDetector(zero)
    assert det.update(0.0, 49.0, 100.0) == "misaligned"
    assert det.misaligned and det.threshold(100.0) == 50.0
    assert det.update(0.1, 50.0, 100.0) == "realigned"
    det.update(0.2, 10.0, 100.0)
    det.reset()
    assert not det.misaligned


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fraction": 0.0}, "fraction"),
        ({"fraction": 0.8, "release_fraction": 0.7}, "release_fraction"),
        ({"hold_s": -1.0}, "hold_s"),
        ({"release_hold_s": float("inf")}, "release_hold_s"),
    ],
)
def test_detector_settings_are_validated(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        DetectorSettings(**kwargs)


def test_monitor_settings_and_drift_are_validated():
    with pytest.raises(ConfigError, match="chunk_frames"):
        MonitorSettings(chunk_frames=0)
    with pytest.raises(ConfigError, match="record_every"):
        MonitorSettings(record_every=1)
    with pytest.raises(ConfigError, match="T:MM"):
        SimDrift.parse("5")
    with pytest.raises(ConfigError, match="numbers"):
        SimDrift.parse("a:b")
    assert SimDrift.parse("5:2.5,9:-1:0:2").steps == [(5.0, 2.5, 0.0, 0.0), (9.0, -1.0, 0.0, 2.0)]


def test_sim_drift_moves_the_probe_by_the_script():
    w = sim_world(seed=0, preset="small")
    drift = SimDrift([(1.0, 2.0, 0.0, 2.0)])
    drift.apply(w.sim, 0.5)
    assert w.truth()["offset_mm"] == pytest.approx(0.0, abs=1e-9)
    drift.apply(w.sim, 2.0)
    assert w.truth()["offset_mm"] == pytest.approx(1.0)
    drift.apply(w.sim, 10.0)
    drift.apply(w.sim, 11.0)
    assert w.truth()["offset_mm"] == pytest.approx(2.0)
    assert w.robot.moves == []  # nobody commanded it


# -- closed loop in the simulator ------------------------------------------------------------
def _monitor(seed, *, auto, drift_mm=2.5, sinks=(), duration=40.0):
    w = sim_world(seed=seed, preset="small")
    m = Monitor(
        w,
        RestoreConfig(),  # not calibrated on these worlds
        settings=MonitorSettings(auto=auto, chunk_frames=10),
        drift=SimDrift([(6.0, drift_mm, 0.0, 0.5)]),
        sinks=sinks,
    )
    return w, m, m.run(duration_s=duration)


@pytest.mark.slow
def test_monitor_detects_a_drift_restores_and_returns_to_monitoring():
    seeds = np.random.default_rng(1212).integers(0, 10_000, size=3)
    ok = 0
    for seed in seeds:
        sign = 1.0 if seed % 2 else -1.0
        w, _, res = _monitor(int(seed), auto=True, drift_mm=2.5 * sign)
        kinds = [e.kind for e in res.events]
        assert kinds[:2] == ["started", "reference"]
        assert "misaligned" in kinds
        t_mis = next(e.t for e in res.events if e.kind == "misaligned")
        assert 6.0 + 1.0 <= t_mis < 6.0 + 6.0  # after the drift and the hold time
        assert res.status == "ended"
        assert w.vibrator.running  # running before the monitor: left running
        done = [e for e in res.events if e.kind == "restoration_ended"]
        if (
            done
            and done[0].detail["status"] == "converged"
            and abs(done[0].detail["truth"]["offset_mm"]) < 0.75
            and kinds[-2] == "reference"  # a new reference, then monitoring until the end
        ):
            ok += 1
    assert ok >= 2, f"only {ok} of 3 drifts restored to within 0.75 mm"


@pytest.mark.slow
def test_monitor_without_auto_reports_and_does_not_move():
    w, _, res = _monitor(5, auto=False, duration=14.0)
    kinds = [e.kind for e in res.events]
    assert "misaligned" in kinds and "restoration_started" not in kinds
    assert w.robot.moves == []
    assert abs(w.truth()["offset_mm"]) == pytest.approx(2.5)


@pytest.mark.slow
def test_monitor_session_file_holds_events_and_restorations_and_replays(tmp_path):
    from vibalign.control import replay_session
    from vibalign.session import H5SessionWriter, open_session

    path = tmp_path / "monitor.h5"
    _, _, res = _monitor(7, auto=True, sinks=[H5SessionWriter(path)], duration=28.0)
    with open_session(path) as sf:
        assert sf.complete and sf.status == "ended"
        assert sf.meta["kind"] == "monitor"
        recs = [sf.acquisition(i, frames=False) for i in range(sf.n_acquisitions)]
        summary = sf.summary()
    kinds = [r.extra.get("kind") for r in recs]
    assert "monitor" in kinds and "restore" in kinds
    events = [e["kind"] for r in recs for e in r.extra.get("events", [])]
    assert events == [e.kind for e in res.events]  # every event written, in order
    restore_recs = [r for r in recs if r.extra.get("kind") == "restore"]
    assert len(restore_recs) == sum(len(s) for s in res.restorations)
    assert summary["acquisitions"] == len(recs)
    report = replay_session(path)
    assert report.energies_match is True
    assert report.decisions_match is True
    assert len(report.decisions) == sum(len(s) for s in res.restorations) - 1  # final check


@pytest.mark.slow
def test_stop_during_a_restoration_stops_robot_and_vibrator_and_nothing_moves_after():
    w = sim_world(seed=11, preset="small")
    m = Monitor(
        w,
        RestoreConfig(),
        settings=MonitorSettings(auto=True, chunk_frames=10),
        drift=SimDrift([(4.0, 2.5, 0.0, 0.0)]),
    )
    stopped = threading.Event()
    moves_at_stop = []

    def watch(update):
        if update.status == "restoring" and update.restoration and not stopped.is_set():
            stopped.set()
            m.stop()
            moves_at_stop.append(len(w.robot.moves))

    m.subscribe(watch, heatmap=False)
    res = m.run(duration_s=20.0)
    assert stopped.is_set()
    assert w.robot.stops >= 1 and w.vibrator.running is False
    assert len(w.robot.moves) == moves_at_stop[0]  # no move after Stop
    assert res.restorations[0].status == "stopped"
    assert m.status == "ended"
    kinds = [e.kind for e in res.events]
    assert "stop" in kinds and kinds.count("restoration_started") == 1  # auto did not restart


def test_a_frame_timeout_ends_the_monitor_with_its_status_and_the_file_says_so(tmp_path):
    from vibalign.session import H5SessionWriter, open_session

    w = sim_world(seed=2, preset="small")
    path = tmp_path / "fault.h5"
    m = Monitor(
        w,
        RestoreConfig(),
        settings=MonitorSettings(chunk_frames=10),
        sinks=[H5SessionWriter(path)],
    )
    m.subscribe(lambda u: u.index >= 80 and w.source.inject_timeout(), heatmap=False)
    res = m.run(duration_s=60.0)
    assert res.status == "frame_timeout" and "no frame within" in res.message
    assert w.robot.stops >= 1
    with open_session(path) as sf:
        assert sf.status == "frame_timeout" and sf.complete
        events = [e["kind"] for i in range(sf.n_acquisitions)
                  for e in sf.acquisition(i, frames=False).extra.get("events", [])]  # fmt: skip
    assert events[0] == "started" and events[-1] == "ended"


@pytest.mark.slow
def test_restore_after_a_stop_restarts_the_vibrator_and_monitoring_resumes():
    w = sim_world(seed=4, preset="small")
    m = Monitor(w, RestoreConfig(), settings=MonitorSettings(chunk_frames=10))
    acted = []

    def operator(update):
        if update.status == "monitoring" and not acted:
            acted.append("stop")
            m.stop()
        elif update.status == "stopped" and acted == ["stop"] and update.index >= 150:
            assert not w.vibrator.running  # stopped, and the monitor left it stopped
            acted.append("restore")
            m.request_restore()

    m.subscribe(operator, heatmap=False)
    res = m.run(duration_s=40.0)  # the restoration, its echo windows, a new reference
    assert acted == ["stop", "restore"]
    kinds = [e.kind for e in res.events]
    assert (
        kinds.index("stop") < kinds.index("restore_requested") < kinds.index("restoration_started")
    )
    assert res.restorations and res.restorations[0].status == "converged"
    assert w.vibrator.running  # restarted for the restoration and kept for monitoring
    assert kinds[-2] == "reference"  # a new reference, then monitoring until the end
