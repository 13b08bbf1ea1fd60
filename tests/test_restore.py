"""The restore() run loop against analytic test doubles: records, faults, limits."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from doubles import AnalyticWorld, gaussian
from hypothesis import given, settings
from hypothesis import strategies as st

from vibalign import Axis, ConfigError, DeviceError, VibratorFaultError
from vibalign.control import RestoreConfig, SafetyLimits, noise_floor, restore
from vibalign.session import Session

GAUSS = gaussian(1.5, floor=0.01)


def run(world, config, **kw):
    return restore(
        world.robot,
        world.source,
        world.vibrator,
        config,
        sleep=lambda s: None,
        clock=lambda: world.clock,
        truth=world.truth,
        **kw,
    )


class RecordingSink:
    def __init__(self):
        self.calls = []

    def begin(self, meta, config):
        self.calls.append(("begin", meta, config))

    def add(self, acq):
        self.calls.append(("add", acq.index))

    def end(self, status, message):
        self.calls.append(("end", status, message))


@pytest.mark.parametrize("offset", [3.0, -3.0, 1.5])
def test_restore_translation_and_records_everything(offset):
    world = AnalyticWorld(GAUSS, offset=offset, seed=1)
    sink = RecordingSink()
    cfg = RestoreConfig(e_max=1.01, echo_refine=False)  # an energy landscape: no B-mode
    session = run(world, cfg, sinks=[sink], meta={"world": "analytic"})
    assert isinstance(session, Session)
    assert session.status == "converged", session.message
    assert abs(world.misalignment) < 0.2
    n = len(session)
    assert n >= 3
    # the sink saw begin, every acquisition in order, then end
    assert sink.calls[0][0] == "begin" and sink.calls[0][1]["world"] == "analytic"
    assert sink.calls[0][2] == cfg.to_dict()
    assert [c[1] for c in sink.calls[1:-1]] == list(range(n))
    assert sink.calls[-1][:2] == ("end", "converged")
    acqs = session.acquisitions
    assert acqs[0].state == "measure_start" and acqs[1].state == "probe_step"
    assert acqs[0].command_requested == cfg.probe_step
    for a in acqs:
        assert a.heatmap.shape == world.shape and len(a.frames) == cfg.window_frames
        assert a.truth is not None and a.energy > 0
        assert abs(a.command_sent) <= 2.0 + 1e-12
    # measured positions follow the moves actually made
    made = np.cumsum([a.move_made for a in acqs])[:-1]
    np.testing.assert_allclose(session.positions[1:], made, atol=1e-9)
    # truth moves with the probe: offset + position
    np.testing.assert_allclose(
        [a.truth["offset_mm"] for a in acqs], offset + session.positions, atol=1e-9
    )
    assert world.robot.stops == 0


def test_restore_rotation_at_least_9_of_10_within_half_a_degree():
    # offsets of 5-12.5 deg (both signs) and noise seeds from a fixed-seed generator
    rng = np.random.default_rng(2024)
    sizes, seeds = rng.uniform(5.0, 12.5, 10), rng.integers(0, 2**31 - 1, 10)
    finals = []
    for i, (size, seed) in enumerate(zip(sizes, seeds, strict=True)):
        offset = float(size) * (-1) ** i
        world = AnalyticWorld(gaussian(6.0), axis=Axis.ROTATION, offset=offset, seed=int(seed))
        session = run(world, RestoreConfig(axis="rotation", e_max=1.0))
        assert session.meta["unit"] == "deg"
        assert np.all(np.abs(session.commands[:, 1]) <= 5.0 + 1e-9)
        finals.append(world.misalignment if session.status == "converged" else np.inf)
    hits = sum(abs(f) < 0.5 for f in finals)
    assert hits >= 9, f"{hits} of 10 within 0.5 deg: {np.round(finals, 3)}"


def test_robot_fault_stops_motion_and_ends_session():
    world = AnalyticWorld(GAUSS, offset=3.0, fault_on_move=3)
    session = run(world, RestoreConfig(e_max=1.0))
    assert session.status == "robot_fault"
    assert "protective stop" in session.message
    assert world.robot.stops >= 1 and not world.robot.moving
    assert len(world.robot.moves) == 2


def test_frame_timeout_stops_motion():
    world = AnalyticWorld(GAUSS, offset=3.0, timeout_on=3)
    session = run(world, RestoreConfig(e_max=1.0))
    assert session.status == "frame_timeout"
    assert world.robot.stops == 1
    assert len(session) == 2


def test_vibrator_fault_and_generic_device_errors():
    world = AnalyticWorld(GAUSS, offset=1.0, vibrator_running=False)

    def boom(**kw):
        raise VibratorFaultError("no answer from the VESC")

    world.vibrator.start = boom
    session = run(world, RestoreConfig())
    assert session.status == "vibrator_fault" and world.robot.stops == 1

    world = AnalyticWorld(GAUSS, offset=1.0)

    def lost():
        raise DeviceError("connection lost")

    world.robot.pose = lost
    session = run(world, RestoreConfig())
    assert session.status == "device_error" and world.robot.stops == 1


def test_no_vibration_signal_stops_without_wandering():
    world = AnalyticWorld(GAUSS, offset=0.0, vibrating=False, seed=3)
    session = run(world, RestoreConfig(e_max=1.0))
    assert session.status == "no_signal"
    assert "no vibration signal" in session.message
    # start, probe step and the other side of the start, then stop
    assert len(session) == 3
    assert session.positions[2] == pytest.approx(-RestoreConfig().probe_step)
    assert len(world.robot.moves) == 2
    assert world.robot.stops == 1


def test_weak_but_present_signal_is_followed():
    # far out on the tail the signal is weak, but above the off-band floor
    world = AnalyticWorld(gaussian(2.0), offset=4.0, pixel_noise=0.01, seed=4)
    session = run(world, RestoreConfig(e_max=1.0))
    assert session.status == "converged"
    assert abs(world.misalignment) < 0.3


def test_noise_floor_matches_white_noise_level():
    rng = np.random.default_rng(0)
    frames = 0.3 * rng.standard_normal((40, 32, 32))
    # per-bin energy of white noise is 2 sigma^2; the 1.5-2.5 Hz band at 20 Hz / 40
    # frames holds one bin
    assert noise_floor(frames, fs=20.0) == pytest.approx(2 * 0.09, rel=0.15)
    # at 8 Hz the band holds 5 bins (0.2 Hz apart): the floor scales with them
    assert noise_floor(frames, fs=8.0) == pytest.approx(5 * 2 * 0.09, rel=0.15)
    assert np.isnan(noise_floor(frames, fs=6.0))  # no bin between 3 Hz and Nyquist


def test_vibrator_started_and_stopped_only_if_restore_started_it():
    world = AnalyticWorld(GAUSS, offset=1.0, vibrator_running=False)
    run(world, RestoreConfig(e_max=1.0))
    assert world.vibrator.starts == 1 and world.vibrator.stops == 1
    world = AnalyticWorld(GAUSS, offset=1.0, vibrator_running=True)
    run(world, RestoreConfig(e_max=1.0))
    assert world.vibrator.starts == 0 and world.vibrator.stops == 0
    assert world.vibrator.running


@pytest.mark.parametrize("strategy", ["flank", "model"])
def test_travel_limit_ends_the_run(strategy):
    def ramp(x):  # rises towards -x for ever: the peak is outside the 10 mm travel
        return 0.5 - 0.04 * x

    world = AnalyticWorld(ramp, offset=0.0, pixel_noise=0.001, energy_noise=0.0)
    session = run(world, RestoreConfig(e_max=1.0, max_iterations=30, strategy=strategy))
    assert session.status == "travel_limit"
    assert np.all(np.abs(session.positions) <= 10.0 + 1e-9)
    if strategy == "flank":  # asks beyond the limit: the clipped move ends the run
        assert world.robot.stops == 1
        assert any(a.clipped for a in session.acquisitions)
    else:  # "model" never asks beyond the travel: it ends at the limit by itself
        assert session.positions[-1] == pytest.approx(-10.0)


def test_max_wall_time():
    world = AnalyticWorld(GAUSS, offset=3.0)
    session = run(world, RestoreConfig(e_max=1.0, max_wall_s=3.0))
    assert session.status == "max_wall_time"
    assert world.robot.stops == 1


def test_unexpected_error_stops_robot_and_is_reraised():
    world = AnalyticWorld(GAUSS, offset=3.0)
    sink = RecordingSink()

    def progress(acq, cmd):
        if acq.index == 2:
            raise KeyError("display crashed")

    with pytest.raises(KeyError):
        run(world, RestoreConfig(), sinks=[sink], progress=progress)
    assert world.robot.stops == 1
    assert sink.calls[-1][:2] == ("end", "error")


def test_restore_rejects_a_non_config():
    world = AnalyticWorld(GAUSS)
    with pytest.raises(ValueError, match="RestoreConfig"):
        run(world, {"kp": 1})


def test_limits_config_from_dict():
    cfg = RestoreConfig.from_dict({"limits": {"max_step_mm": 1.0}, "max_step": 1.0})
    assert cfg.limits == SafetyLimits(max_step_mm=1.0)
    with pytest.raises(ConfigError, match="limits"):
        RestoreConfig.from_dict({"limits": {"max_speed": 1.0}})


# -- property tests: adversarial energies ------------------------------------------------

energies = st.lists(
    st.one_of(
        st.floats(0.0, 1e6, allow_nan=False),
        st.sampled_from([0.0, 1e-12, 1.0, 1e9]),
    ),
    min_size=3,
    max_size=40,
)


@settings(max_examples=40, deadline=None)
@given(
    es=energies,
    axis=st.sampled_from(["translation", "rotation"]),
    strategy=st.sampled_from(["model", "paper", "refine", "flank"]),
    normalize=st.booleans(),
    kp=st.floats(0.01, 1e4),
    e_max=st.one_of(st.none(), st.floats(1e-6, 1e6)),
    step_mm=st.floats(0.2, 2.0),
    travel_mm=st.floats(1.0, 10.0),
)
def test_no_commanded_move_exceeds_limits(
    es, axis, strategy, normalize, kp, e_max, step_mm, travel_mm
):
    limits = SafetyLimits(
        max_step_mm=step_mm, max_step_deg=2.5 * step_mm, max_travel_mm=travel_mm,
        max_travel_deg=2 * travel_mm,
    )  # fmt: skip
    cap = limits.max_step(axis)
    cfg = RestoreConfig(
        axis=axis,
        strategy=strategy,
        normalize=normalize,
        kp=kp,
        e_max=e_max,
        probe_step=min(cap, 1.0),
        min_step=min(cap, 0.1),
        max_step=cap,
        limits=limits,
        max_iterations=50,
    )
    feed = itertools.chain(es, itertools.repeat(es[-1]))
    world = AnalyticWorld(lambda x: next(feed), axis=axis, energy_noise=0.0, pixel_noise=0.0)
    session = run(world, cfg, keep_frames=False)
    travel = limits.max_travel(axis)
    for a in session.acquisitions:
        assert abs(a.command_requested) <= cap + 1e-9  # the controller asks for one step
        assert abs(a.command_sent) <= cap + 1e-9
        assert abs(a.position + a.command_sent) <= travel + 1e-9
        assert a.clipped == (abs(a.command_sent - a.command_requested) > 1e-12)
    assert np.all(np.abs(session.positions) <= travel + 1e-9)
    assert session.status in {"converged", "budget", "max_iterations", "travel_limit", "no_signal"}


@settings(max_examples=25, deadline=None)
@given(
    fault_on=st.integers(1, 6),
    kind=st.sampled_from(["robot", "frames"]),
    offset=st.floats(-3.0, 3.0),
)
def test_faults_always_stop_motion(fault_on, kind, offset):
    kw = {"fault_on_move": fault_on} if kind == "robot" else {"timeout_on": fault_on}
    world = AnalyticWorld(GAUSS, offset=offset, **kw)
    session = run(world, RestoreConfig(e_max=1.0), keep_frames=False)
    if session.status in ("robot_fault", "frame_timeout"):
        assert world.robot.stops >= 1
        assert not world.robot.moving
    else:  # converged before the fault could happen
        assert session.status == "converged"
