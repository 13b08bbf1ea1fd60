"""ROS message conversions on duck-typed messages (no ROS needed; tests_ros/ uses the real ones)."""

from __future__ import annotations

from types import SimpleNamespace as NS

import numpy as np
import pytest

from vibalign import InputError, Pose
from vibalign.hardware.ros import array_to_image, image_to_array, msg_to_pose, pose_to_msg


def _img(a, encoding, *, bigendian=False, pad=0):
    a = np.asarray(a)
    row = a[0].tobytes()
    return NS(
        height=a.shape[0],
        width=a.shape[1],
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=len(row) + pad,
        data=b"".join(r.tobytes() + b"\x07" * pad for r in a),
        header=NS(stamp=None, frame_id=""),
    )


def test_mono_and_colour_encodings():
    rng = np.random.default_rng(1)
    g16 = rng.integers(0, 65535, (3, 4), dtype=np.uint16)
    assert np.array_equal(image_to_array(_img(g16.astype(">u2"), "mono16", bigendian=True)), g16)
    assert np.array_equal(image_to_array(_img(g16.astype("<u2"), "mono16", pad=2)), g16)
    rgb = rng.integers(0, 255, (3, 4, 3), dtype=np.uint8)
    np.testing.assert_allclose(
        image_to_array(_img(rgb, "rgb8")), rgb.astype(float) @ [0.299, 0.587, 0.114]
    )
    np.testing.assert_allclose(
        image_to_array(_img(rgb[..., ::-1].copy(), "bgr8")), image_to_array(_img(rgb, "rgb8"))
    )


def test_inconsistent_images_are_refused():
    good = _img(np.zeros((3, 4), np.uint8), "mono8")
    with pytest.raises(InputError, match="step"):
        image_to_array(NS(**{**vars(good), "step": 2}))
    with pytest.raises(InputError, match="bytes"):
        image_to_array(NS(**{**vars(good), "data": b"\x00" * 5}))
    with pytest.raises(InputError, match="not supported"):
        image_to_array(NS(**{**vars(good), "encoding": "bayer_rggb8"}))


def test_heatmap_image_and_pose_roundtrip():
    heat = np.arange(12.0).reshape(3, 4)
    msg = array_to_image(heat, _img(np.zeros((1, 1), np.uint8), "mono8"), encoding="mono8")
    assert msg.encoding == "mono8" and image_to_array(msg).max() == 255
    vec = lambda: NS(x=0.0, y=0.0, z=0.0)  # noqa: E731
    ps = NS(pose=NS(position=vec(), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0)),
            header=NS(stamp=None, frame_id=""))  # fmt: skip
    p = Pose.from_rotvec([10.0, 20.0, 30.0], [0.0, 90.0, 0.0])
    back = msg_to_pose(pose_to_msg(p, ps, frame_id="base"))
    np.testing.assert_allclose(back.position_mm, p.position_mm)
    np.testing.assert_allclose(back.rotation, p.rotation, atol=1e-12)
    ps.pose.orientation.w = 0.0
    ps.pose.orientation.x = ps.pose.orientation.y = ps.pose.orientation.z = 0.0
    with pytest.raises(InputError, match="quaternion"):
        msg_to_pose(ps)
