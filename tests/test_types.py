import numpy as np
import pytest

from vibalign import Axis, FrameBatch, Pose, ProbeMove


def test_probe_move_along_axis_roundtrip():
    m = ProbeMove.along("translation", 1.5)
    assert m.translation_mm == (0.0, 1.5, 0.0)
    assert m.amount(Axis.TRANSLATION) == 1.5
    r = ProbeMove.along(Axis.ROTATION, -4.0)
    assert r.rotation_deg == (0.0, 0.0, -4.0)
    assert r.amount("rotation") == -4.0


def test_pose_rotation_about_pivot_keeps_pivot_fixed():
    start = Pose.from_rotvec([10.0, 5.0, 0.0], [0.0, 0.0, 30.0])
    pivot = (3.0, 0.0, 20.0)
    moved = start.moved(ProbeMove.along("rotation", 12.5), pivot_mm=pivot)
    before = start.position_mm + start.rotation @ np.array(pivot)
    after = moved.position_mm + moved.rotation @ np.array(pivot)
    np.testing.assert_allclose(after, before, atol=1e-12)
    np.testing.assert_allclose(moved.relative_to(start)[5], 12.5, atol=1e-9)


def test_pose_translation_is_in_probe_frame():
    start = Pose.from_rotvec([0.0, 0.0, 0.0], [0.0, 0.0, 90.0])
    moved = start.moved(ProbeMove.along("translation", 2.0))
    # probe y axis points along world -x after a +90 deg turn about z
    np.testing.assert_allclose(moved.position_mm, [-2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(moved.relative_to(start), [0, 2.0, 0, 0, 0, 0], atol=1e-12)


def test_frame_batch_validates():
    with pytest.raises(ValueError, match="frames must be"):
        FrameBatch(np.zeros((4, 4)), fs=30.0)
    with pytest.raises(ValueError, match="timestamps"):
        FrameBatch(np.zeros((3, 4, 4)), fs=30.0, timestamps=np.zeros(2))
    b = FrameBatch(np.zeros((3, 4, 5)), fs=30.0)
    assert len(b) == 3 and b.shape == (4, 5)
