"""Conversions between ROS 2 messages and vibalign values (no ROS import needed).

The functions read and fill message *fields* only, so they work on the real
``sensor_msgs/Image`` / ``geometry_msgs/PoseStamped`` classes and on any object with the
same attributes.  ROS poses are metres and a unit quaternion (x, y, z, w); vibalign
poses are millimetres and a rotation matrix.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..._errors import InputError
from ..._types import Pose

__all__ = [
    "ENCODINGS",
    "array_to_image",
    "image_to_array",
    "msg_to_pose",
    "pose_to_msg",
    "stamp_seconds",
]

#: Image encodings :func:`image_to_array` accepts.
ENCODINGS = ("mono8", "mono16", "bgr8", "rgb8", "32FC1")

# ITU-R BT.601 luma weights, the same as OpenCV's RGB -> grey.
_LUMA = np.array([0.299, 0.587, 0.114])


def image_to_array(msg) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an ``(H, W)`` array.

    mono8 -> uint8, mono16 -> uint16 (byte order from ``is_bigendian``), bgr8/rgb8 ->
    float64 grey (BT.601 luma), 32FC1 -> float32.  Row padding (``step``) is honoured.
    """
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if enc in ("mono8", "8uc1"):
        dtype, ch = np.dtype(np.uint8), 1
    elif enc in ("mono16", "16uc1"):
        dtype, ch = np.dtype(">u2" if msg.is_bigendian else "<u2"), 1
    elif enc in ("bgr8", "rgb8"):
        dtype, ch = np.dtype(np.uint8), 3
    elif enc == "32fc1":
        dtype, ch = np.dtype(">f4" if msg.is_bigendian else "<f4"), 1
    else:
        raise InputError(
            f"image encoding {msg.encoding!r} is not supported; use one of {', '.join(ENCODINGS)}"
        )
    row = w * ch * dtype.itemsize
    if h <= 0 or w <= 0 or step < row:
        raise InputError(f"image {w}x{h} with step {step} is inconsistent ({row} bytes a row)")
    buf = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if buf.size < step * (h - 1) + row:
        raise InputError(f"image data has {buf.size} bytes, {step * h} expected")
    rows = np.lib.stride_tricks.as_strided(buf, shape=(h, row), strides=(step, 1))
    px = np.ascontiguousarray(rows).view(dtype).reshape(h, w, ch)
    if ch == 3:
        rgb = px.astype(np.float64)
        if enc == "bgr8":
            rgb = rgb[..., ::-1]
        return rgb @ _LUMA
    out = px[..., 0]
    return out.astype(out.dtype.newbyteorder("=")) if not out.dtype.isnative else out


def array_to_image(array, msg, *, encoding: str = "32FC1", stamp=None, frame_id: str = ""):
    """Fill the ``sensor_msgs/Image`` ``msg`` with a 2-D ``array`` and return it.

    ``encoding="32FC1"`` keeps the values (float32); ``"mono8"`` scales ``[0, max]`` to
    ``0..255`` for display.
    """
    a = np.asarray(array)
    if a.ndim != 2:
        raise InputError(f"an image must be (H, W), got shape {a.shape}")
    if encoding == "32FC1":
        data = np.ascontiguousarray(a, dtype="<f4")
    elif encoding == "mono8":
        top = float(np.nanmax(a)) if a.size else 0.0
        scaled = a / top * 255.0 if top > 0 else np.zeros_like(a, dtype=float)
        data = np.clip(np.nan_to_num(scaled), 0, 255).astype(np.uint8)
    else:
        raise InputError(f"heatmap encoding must be '32FC1' or 'mono8', got {encoding!r}")
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(data.shape[1] * data.itemsize)
    msg.data = data.tobytes()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def stamp_seconds(stamp) -> float:
    """``builtin_interfaces/Time`` as float seconds."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def pose_to_msg(pose: Pose, msg, *, frame_id: str = "base_link", stamp=None):
    """Fill the ``geometry_msgs/PoseStamped`` ``msg`` with ``pose`` (mm -> m) and return it."""
    x, y, z = (float(v) / 1000.0 for v in pose.position_mm)
    qx, qy, qz, qw = Rotation.from_matrix(pose.rotation).as_quat()
    p = msg.pose
    p.position.x, p.position.y, p.position.z = x, y, z
    p.orientation.x, p.orientation.y = float(qx), float(qy)
    p.orientation.z, p.orientation.w = float(qz), float(qw)
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def msg_to_pose(msg) -> Pose:
    """A ``geometry_msgs/PoseStamped`` (or ``Pose``) as a vibalign :class:`Pose` (mm)."""
    p = getattr(msg, "pose", msg)
    q = np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w], float)
    pos = np.array([p.position.x, p.position.y, p.position.z], float) * 1000.0
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(pos))) or np.linalg.norm(q) < 1e-9:
        raise InputError("pose message has a non-finite position or a zero quaternion")
    return Pose(pos, Rotation.from_quat(q / np.linalg.norm(q)).as_matrix())
