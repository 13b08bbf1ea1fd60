"""B-mode frames from ROS logs: ROS 1 ``.bag``, ROS 2 bag folders and ``.mcap`` files.

``sensor_msgs/msg/Image`` (mono8, mono16, bgr8, rgb8, bgra8, rgba8, 8UC1, 16UC1) and
``sensor_msgs/msg/CompressedImage`` (any format OpenCV decodes) topics are read with the
``rosbags`` library (pure Python, no ROS installation); a plain ``.mcap`` file that
``rosbags`` cannot read falls back to ``mcap`` + ``mcap-ros2-support``.  Timestamps are
the messages' ``header.stamp`` (the log time where a publisher left the stamp at zero).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import InputError
from .._types import FrameBatch

__all__ = ["is_bag", "read_bag"]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
_IMAGE_TYPES = (IMAGE, COMPRESSED)
_BGR_WEIGHTS = np.array([0.114, 0.587, 0.299])  # ITU-R BT.601 luma, B G R order


def is_bag(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a ROS log this module reads."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file() or any(p.glob("*.db3")) or any(p.glob("*.mcap"))
    return p.suffix.lower() in (".bag", ".mcap", ".db3")


def _need_rosbags():
    try:
        import rosbags.highlevel  # noqa: F401
    except ImportError:
        raise InputError('reading ROS bags needs rosbags: pip install "vibalign[bags]"') from None


def _grey_from_channels(img: np.ndarray, order: str) -> np.ndarray:
    """BT.601 grey of an (H, W, C) uint8 image with channels in ``order``."""
    idx = {c: order.index(c) for c in "bgr"}
    bgr = img[..., [idx["b"], idx["g"], idx["r"]]].astype(np.float64)
    return np.clip(np.rint(bgr @ _BGR_WEIGHTS), 0, 255).astype(np.uint8)


def decode_image(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` message as a grey (H, W) uint8 or uint16 array."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(
        bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, dtype=np.uint8
    )
    channels = {
        "mono8": 1,
        "8uc1": 1,
        "mono16": 2,
        "16uc1": 2,
        "bgr8": 3,
        "rgb8": 3,
        "bgra8": 4,
        "rgba8": 4,
    }
    if enc not in channels:
        raise InputError(
            f"image encoding {msg.encoding!r} not supported: use mono8, mono16, bgr8, rgb8, "
            "bgra8 or rgba8 (or a CompressedImage topic)"
        )
    bpp = channels[enc]
    if data.size < h * step or step < w * bpp:
        raise InputError(f"corrupt Image message: {data.size} bytes for {h}x{w} step {step}")
    rows = data[: h * step].reshape(h, step)[:, : w * bpp]
    if bpp == 2:
        dt = ">u2" if int(getattr(msg, "is_bigendian", 0)) else "<u2"
        return rows.copy().view(dt).reshape(h, w).astype(np.uint16)
    if bpp == 1:
        return rows.reshape(h, w).copy()
    img = rows.reshape(h, w, bpp)
    order = enc[:3] if enc.startswith(("bgr", "rgb")) else enc
    return _grey_from_channels(img[..., :3], order)


def decode_compressed(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (jpeg, png...) as a grey (H, W) array."""
    try:
        import cv2
    except ImportError:
        raise InputError(
            'CompressedImage topics need OpenCV: pip install "vibalign[video]"'
        ) from None
    buf = np.frombuffer(
        bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, dtype=np.uint8
    )
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"cannot decode CompressedImage (format {msg.format!r})")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    return img


def _stamp(msg: Any, log_ns: int) -> float:
    header = getattr(msg, "header", None)
    st = getattr(header, "stamp", None)
    if st is not None:
        sec = int(getattr(st, "sec", getattr(st, "secs", 0)))
        nsec = int(getattr(st, "nanosec", getattr(st, "nsecs", 0)))
        if sec or nsec:
            return sec + nsec * 1e-9
    return log_ns * 1e-9


def _pick_topic(topics: dict[str, str], topic: str | None, path: Path) -> str:
    images = {t: ty for t, ty in topics.items() if ty in _IMAGE_TYPES}
    if topic is not None:
        if topic not in topics:
            known = ", ".join(sorted(images)) or "none"
            raise InputError(f"topic {topic!r} not in {path}; image topics: {known}")
        if topics[topic] not in _IMAGE_TYPES:
            raise InputError(
                f"topic {topic!r} carries {topics[topic]}, not sensor_msgs/Image or CompressedImage"
            )
        return topic
    if not images:
        raise InputError(f"{path} has no sensor_msgs/Image or CompressedImage topic")
    if len(images) > 1:
        raise InputError(
            f"{path} has several image topics ({', '.join(sorted(images))}): choose one "
            "with topic= (--topic)"
        )
    return next(iter(images))


def _read_rosbags(path: Path, topic: str | None):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        name = _pick_topic(topics, topic, path)
        conns = [c for c in reader.connections if c.topic == name]
        msgtype = conns[0].msgtype
        for conn, log_ns, raw in reader.messages(connections=conns):
            yield name, msgtype, reader.deserialize(raw, conn.msgtype), log_ns


def _read_mcap(path: Path, topic: str | None):
    try:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError:
        raise InputError('reading MCAP files needs mcap: pip install "vibalign[bags]"') from None
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {}
        if summary is not None:
            for ch in summary.channels.values():
                schema = summary.schemas.get(ch.schema_id)
                topics[ch.topic] = _norm_type(schema.name if schema else "")
        name = _pick_topic(topics, topic, path)
        for _schema, _channel, message, decoded in reader.iter_decoded_messages(topics=[name]):
            yield name, topics[name], decoded, int(message.log_time)


def _norm_type(name: str) -> str:
    # "sensor_msgs/Image" (ROS 1 style) -> "sensor_msgs/msg/Image"
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def read_bag(
    path: str | os.PathLike,
    *,
    topic: str | None = None,
    fps: float | None = None,
    roi: tuple[int, int, int, int] | None = None,
) -> FrameBatch:
    """Read an image topic of a ROS 1 bag, a ROS 2 bag (sqlite3 or mcap) or an MCAP file.

    Parameters
    ----------
    path : str or Path
        ``.bag`` file, rosbag2 folder (with ``metadata.yaml``), ``.db3`` or ``.mcap`` file.
    topic : str, optional
        The image topic; may be left out when the log has exactly one.
    fps : float, optional
        Nominal frame rate (Hz); default ``1 / median`` of the timestamp differences.
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)`` pixels to keep.

    Returns
    -------
    FrameBatch
        Grey frames (uint8, or uint16 for mono16), ``timestamps`` from the header
        stamps in seconds, ``meta`` with the path, topic, message type and encoding.

    Raises
    ------
    InputError
        No or several image topics, an unknown topic, an unsupported encoding, frames
        of changing size, or fewer than 2 frames without ``fps``.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "no such bag", str(path))
    _need_rosbags()
    use_mcap_lib = False
    frames: list[np.ndarray] = []
    stamps: list[float] = []
    info: dict[str, Any] = {}

    def collect(gen) -> None:
        for name, msgtype, msg, log_ns in gen:
            img = decode_compressed(msg) if msgtype == COMPRESSED else decode_image(msg)
            if frames and img.shape != frames[0].shape:
                raise InputError(
                    f"{path}: image size changes from {frames[0].shape} to {img.shape} on "
                    f"{name}; split the log"
                )
            frames.append(img)
            stamps.append(_stamp(msg, log_ns))
            if not info:
                info.update(
                    topic=name,
                    msgtype=msgtype,
                    encoding=str(getattr(msg, "encoding", getattr(msg, "format", ""))),
                )

    try:
        collect(_read_rosbags(path, topic))
    except InputError:
        raise
    except Exception as exc:
        if path.suffix.lower() != ".mcap" or frames:
            raise InputError(f"cannot read {path} as a ROS bag ({exc})".splitlines()[0]) from None
        use_mcap_lib = True
    if use_mcap_lib:
        collect(_read_mcap(path, topic))
    if not frames:
        raise InputError(f"{path}: topic {info.get('topic', topic)!r} holds no messages")
    ts = np.asarray(stamps, dtype=float)
    order = np.argsort(ts, kind="stable")
    arr = np.stack([frames[i] for i in order])
    ts = ts[order]
    if fps is None:
        d = np.diff(ts)
        d = d[d > 0]
        if d.size == 0:
            raise InputError(f"{path}: cannot infer the frame rate from the stamps: pass fps=")
        fps = 1.0 / float(np.median(d))
    if roi is not None:
        x, y, w, h = (int(v) for v in roi)
        hh, ww = arr.shape[1:]
        if x < 0 or y < 0 or w <= 0 or h <= 0 or x + w > ww or y + h > hh:
            raise InputError(f"roi {tuple(roi)} is outside the {ww}x{hh} (width x height) frames")
        arr = np.ascontiguousarray(arr[:, y : y + h, x : x + w])
    meta = {
        "path": str(path),
        "source": "rosbag",
        "reader": "mcap" if use_mcap_lib else "rosbags",
        **info,
        "t0": float(ts[0]),
        "roi": list(roi) if roi else None,
    }
    return FrameBatch(arr, float(fps), ts, meta)
