"""Checks on the real devices: skipped unless pytest runs with --hardware.

Environment: ``VIBALIGN_VESC_PORT`` (e.g. /dev/ttyACM0), ``VIBALIGN_UR_HOST`` (the
controller's IP), and ``VIBALIGN_UR_ALLOW_MOTION=1`` for the test that moves the arm
0.5 mm and back.  Keep a hand on the e-stop.
"""

from __future__ import annotations

import os
import time

import pytest

from vibalign import ProbeMove

pytestmark = pytest.mark.hardware


def _env(name):
    value = os.environ.get(name)
    if not value:
        pytest.skip(f"set {name} to run this hardware test")
    return value


def test_vesc_vibrates_and_answers():
    from vibalign.hardware.vesc import VescVibrator

    with VescVibrator(_env("VIBALIGN_VESC_PORT")) as vib:
        vib.start(frequency_hz=2.0, amplitude_deg=10.0)
        time.sleep(2.0)
        assert vib.running, vib.fault
        assert vib.values is not None, "the VESC never answered COMM_GET_VALUES"
        assert vib.values.fault_code == 0, vib.values.fault_name
    assert not vib.running


def test_ur_reads_pose_without_moving():
    from vibalign.hardware.ur import connect_ur

    robot = connect_ur(_env("VIBALIGN_UR_HOST"), dry_run=True)
    try:
        st = robot.state()
        assert st["safety_mode"] in ("NORMAL", "REDUCED")
    finally:
        robot.close()


def test_ur_small_move_and_back():
    from vibalign.hardware.ur import connect_ur

    host = _env("VIBALIGN_UR_HOST")
    _env("VIBALIGN_UR_ALLOW_MOTION")
    robot = connect_ur(host)
    try:
        start = robot.pose()
        made = robot.move(ProbeMove.along("translation", 0.5))
        assert made.amount("translation") == pytest.approx(0.5, abs=0.2)
        robot.move(ProbeMove.along("translation", -0.5))
        assert abs(robot.pose().relative_to(start)[1]) < 0.2
    finally:
        robot.close()
