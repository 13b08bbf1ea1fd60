"""ROS 1 / ROS 2 bags and MCAP files written here with rosbags / mcap, read back."""

from __future__ import annotations

import numpy as np
import pytest

from vibalign import InputError
from vibalign.io._bags import is_bag, read_bag

pytest.importorskip("rosbags")
from rosbags.typesys import Stores, get_typestore

H, W, N, FS = 6, 8, 12, 20.0
T0 = 1_700_000_000


def _frames(dtype=np.uint8):
    rng = np.random.default_rng(1)
    hi = 255 if dtype == np.uint8 else 4000
    return rng.integers(0, hi, size=(N, H, W)).astype(dtype)


def _stamp(ts, i):
    Time = ts.types["builtin_interfaces/msg/Time"]
    ns = round(i / FS * 1e9)
    return Time(sec=T0 + ns // 10**9, nanosec=ns % 10**9)


def _header(ts, i, ros1=False):
    Header = ts.types["std_msgs/msg/Header"]
    if ros1:
        return Header(seq=i, stamp=_stamp(ts, i), frame_id="probe")
    return Header(stamp=_stamp(ts, i), frame_id="probe")


def _image(ts, i, img, encoding, ros1=False):
    Image = ts.types["sensor_msgs/msg/Image"]
    if encoding in ("bgr8", "rgb8"):
        data = np.repeat(img[..., None], 3, axis=2)
        step = W * 3
    elif encoding == "mono16":
        data = img.astype("<u2").view(np.uint8)
        step = W * 2
    else:
        data = img
        step = W
    return Image(
        header=_header(ts, i, ros1),
        height=H,
        width=W,
        encoding=encoding,
        is_bigendian=0,
        step=step,
        data=np.ascontiguousarray(data).reshape(-1).view(np.uint8),
    )


def _write_ros2(path, frames, encoding="mono8", storage="sqlite3", extra_topic=False):
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conn = w.add_connection("/us/image", "sensor_msgs/msg/Image", typestore=ts)
        if extra_topic:
            c2 = w.add_connection("/us/image2", "sensor_msgs/msg/Image", typestore=ts)
        for i, img in enumerate(frames):
            msg = _image(ts, i, img, encoding)
            log = (T0 + 100) * 10**9 + i  # log times unlike the stamps
            w.write(conn, log, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
            if extra_topic:
                w.write(c2, log, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    return path


@pytest.mark.parametrize("encoding", ["mono8", "mono16", "bgr8"])
def test_ros2_sqlite_bag(tmp_path, encoding):
    frames = _frames(np.uint16 if encoding == "mono16" else np.uint8)
    p = _write_ros2(tmp_path / "bag2", frames, encoding)
    assert is_bag(p)
    b = read_bag(p)
    np.testing.assert_array_equal(b.frames, frames)  # grey of equal channels is exact
    assert b.frames.dtype == frames.dtype
    np.testing.assert_allclose(b.timestamps - T0, np.arange(N) / FS, atol=1e-6)
    assert b.fs == pytest.approx(FS)
    assert b.meta["topic"] == "/us/image" and b.meta["encoding"] == encoding


def test_ros2_mcap_folder_and_plain_mcap_file(tmp_path):
    frames = _frames()
    p = _write_ros2(tmp_path / "bagm", frames, storage="mcap")
    b = read_bag(p, roi=(2, 1, 4, 3))
    np.testing.assert_array_equal(b.frames, frames[:, 1:4, 2:6])
    mcap_file = next(p.glob("*.mcap"))
    b2 = read_bag(mcap_file, fps=25.0)
    np.testing.assert_array_equal(b2.frames, frames)
    assert b2.fs == 25.0


def test_ros1_bag_rgb8(tmp_path):
    from rosbags.rosbag1 import Writer

    ts = get_typestore(Stores.ROS1_NOETIC)
    frames = _frames()
    p = tmp_path / "log.bag"
    with Writer(p) as w:
        conn = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        for i, img in enumerate(frames):
            msg = _image(ts, i, img, "rgb8", ros1=True)
            w.write(conn, (T0 + 5) * 10**9 + i, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    b = read_bag(p)
    np.testing.assert_array_equal(b.frames, frames)
    np.testing.assert_allclose(b.timestamps - T0, np.arange(N) / FS, atol=1e-6)


def test_colour_conversion_uses_bt601():
    from types import SimpleNamespace

    from vibalign.io._bags import decode_image

    px = np.array([[[10, 200, 90]]], np.uint8)  # R G B
    msg = SimpleNamespace(encoding="rgb8", height=1, width=1, step=3, data=px.reshape(-1))
    assert decode_image(msg)[0, 0] == round(0.299 * 10 + 0.587 * 200 + 0.114 * 90)
    msg = SimpleNamespace(
        encoding="bgra8", height=1, width=1, step=4, data=np.array([90, 200, 10, 255], np.uint8)
    )
    assert decode_image(msg)[0, 0] == round(0.299 * 10 + 0.587 * 200 + 0.114 * 90)
    bad = SimpleNamespace(encoding="yuv422", height=1, width=1, step=2, data=np.zeros(2, np.uint8))
    with pytest.raises(InputError, match=r"yuv422.*not supported"):
        decode_image(bad)


def test_compressed_images_in_mcap_written_with_mcap_lib(tmp_path):
    cv2 = pytest.importorskip("cv2")
    pytest.importorskip("mcap_ros2")
    from mcap_ros2.writer import Writer as McapWriter

    frames = _frames()
    schema_text = (
        "std_msgs/Header header\nstring format\nuint8[] data\n"
        + "=" * 80
        + (
            "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
            + "=" * 80
            + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
        )
    )
    p = tmp_path / "plain.mcap"
    with open(p, "wb") as fh:
        w = McapWriter(fh)
        schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", schema_text)
        for i, img in enumerate(frames):
            ok, png = cv2.imencode(".png", img)
            assert ok
            ns = round(i / FS * 1e9)
            msg = {
                "header": {
                    "stamp": {"sec": T0 + ns // 10**9, "nanosec": ns % 10**9},
                    "frame_id": "probe",
                },
                "format": "png",
                "data": png.tobytes(),
            }
            w.write_message("/us/compressed", schema, msg, log_time=ns, publish_time=ns)
        w.finish()
    b = read_bag(p)
    np.testing.assert_array_equal(b.frames, frames)  # png is lossless
    assert b.meta["msgtype"] == "sensor_msgs/msg/CompressedImage"
    # the mcap + mcap-ros2-support reader (the fallback for plain MCAP) decodes it too
    from vibalign.io._bags import _read_mcap as read_mcap
    from vibalign.io._bags import decode_compressed

    msgs = list(read_mcap(p, None))
    assert [m[0] for m in msgs] == ["/us/compressed"] * N
    np.testing.assert_array_equal(decode_compressed(msgs[3][2]), frames[3])
    np.testing.assert_allclose(b.timestamps - T0, np.arange(N) / FS, atol=1e-6)


def test_topic_selection_errors(tmp_path):
    p = _write_ros2(tmp_path / "two", _frames(), extra_topic=True)
    with pytest.raises(InputError, match=r"several image topics.*--topic"):
        read_bag(p)
    assert len(read_bag(p, topic="/us/image2")) == N
    with pytest.raises(InputError, match="'/nope' not in"):
        read_bag(p, topic="/nope")
    with pytest.raises(InputError, match="outside the 8x6"):
        read_bag(p, topic="/us/image", roi=(0, 0, 9, 2))
