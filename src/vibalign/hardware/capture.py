"""Live frames from a capture card, a webcam or a video file through OpenCV.

:class:`CaptureFrameSource` wraps ``cv2.VideoCapture``: a V4L2 frame grabber such as
the paper's (scanner video out -> grabber -> PC), a webcam, or a video file read through
the very same code path (which is how the tests exercise it).
"""

from __future__ import annotations

import concurrent.futures as _cf
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import DeviceError, FrameTimeoutError, InputError, SourceEndedError
from .._types import FrameBatch
from ._roi import RoiFrames, parse_roi
from .base import FrameSource

__all__ = ["CaptureFrameSource", "count_dropped"]

_TIMESTAMPS = ("auto", "driver", "clock")


def _cv2():
    try:
        import cv2
    except ImportError:
        raise InputError('live capture needs OpenCV: pip install "vibalign[video]"') from None
    return cv2


def count_dropped(timestamps, fs: float, *, previous: float | None = None) -> int:
    """Frames missing from a run of timestamps at nominal rate ``fs``.

    A gap of ``dt`` seconds between consecutive frames counts ``round(dt * fs) - 1``
    missing frames when it exceeds 1.5 frame periods.

    Parameters
    ----------
    timestamps : (T,) array_like
        Seconds, increasing.
    fs : float
        Nominal frame rate in Hz.
    previous : float, optional
        Timestamp of the frame before the first one (continues an earlier run).

    Returns
    -------
    int
    """
    ts = np.asarray(timestamps, dtype=float)
    if previous is not None:
        ts = np.concatenate([[float(previous)], ts])
    if ts.size < 2:
        return 0
    gaps = np.diff(ts) * float(fs)
    big = gaps > 1.5
    return int(np.sum(np.rint(gaps[big]) - 1))


def _parse_device(device) -> int | str:
    if isinstance(device, (int, np.integer)):
        return int(device)
    text = str(device)
    if text.isdigit():
        return int(text)
    return text


class CaptureFrameSource(RoiFrames, FrameSource):
    """Frames from ``cv2.VideoCapture``: device index, ``/dev/videoN`` path or video file.

    Frames are always delivered as grey levels (colour converted with OpenCV's BT.601
    rule, ``cv2.COLOR_BGR2GRAY``), the dtype the device gives (uint8, or uint16 for 16-bit
    grey devices); :meth:`snapshot` returns the full colour frame.

    Dropped frames are counted from gaps in the timestamps (:func:`count_dropped`);
    duplicated frames (a grabber repeating its last frame, which lowers the effective
    frame rate) by comparing each delivered frame with the previous one.

    Parameters
    ----------
    device : int or str
        Device index (``0``), device path (``/dev/video2``) or a video file.
    size : (2,) tuple of int, optional
        Requested ``(width, height)`` in pixels (capture devices only; the size the driver
        actually delivers is what :attr:`frame_shape` reports).
    fps : float, optional
        Requested frame rate (Hz).  Also the nominal rate used for the energy and for
        drop detection; default: what the device or file reports.
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)`` pixels of the full frame to keep: the ultrasound image inside the
        scanner's screen.  :attr:`frame_shape` is then ``(h, w)``.
    timestamps : {"auto", "driver", "clock"}
        ``"driver"``: ``CAP_PROP_POS_MSEC`` (the driver's buffer time for V4L2, the
        presentation time for files); ``"clock"``: ``time.monotonic()`` when the frame
        arrives; ``"auto"``: the driver's for files and for devices that report one, the
        clock otherwise.
    timeout_s : float
        Longest wait for one frame before :class:`~vibalign.FrameTimeoutError`.
    duplicate_tol : float
        A frame whose mean absolute difference from the previous one is at most this
        (grey levels) counts as a duplicate (0: identical frames only).
    drop_duplicates : bool
        Skip duplicated frames instead of delivering them.
    backend : int, optional
        An OpenCV ``cv2.CAP_*`` backend (e.g. ``cv2.CAP_V4L2``).
    capture_factory : callable, optional
        ``factory(device, backend) -> VideoCapture-like`` (tests, custom drivers).

    Attributes
    ----------
    stats : dict
        Cumulative ``frames``, ``dropped``, ``duplicated`` and ``effective_fs``.
    """

    def __init__(
        self,
        device,
        *,
        size: tuple[int, int] | None = None,
        fps: float | None = None,
        roi: tuple[int, int, int, int] | None = None,
        timestamps: str = "auto",
        timeout_s: float = 2.0,
        duplicate_tol: float = 0.0,
        drop_duplicates: bool = False,
        backend: int | None = None,
        capture_factory=None,
    ) -> None:
        self.device = _parse_device(device)
        self.is_file = isinstance(self.device, str) and Path(self.device).is_file()
        if (
            isinstance(self.device, str)
            and not self.is_file
            and not self.device.startswith("/dev/")
            and "://" not in self.device
            and not os.path.exists(self.device)
        ):
            raise DeviceError(
                f"capture source {self.device!r} not found: give a device index (0), "
                "a /dev/videoN path or an existing video file"
            )
        if timestamps not in _TIMESTAMPS:
            raise InputError(f"timestamps must be one of {_TIMESTAMPS}, got {timestamps!r}")
        if not (np.isfinite(timeout_s) and timeout_s > 0):
            raise InputError(f"timeout_s must be a positive number of seconds, got {timeout_s}")
        if fps is not None and not (np.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be a positive frame rate in Hz, got {fps}")
        if size is not None:
            size = tuple(int(v) for v in size)
            if len(size) != 2 or min(size) <= 0:
                raise InputError(f"size must be (width, height) in pixels, got {size!r}")
        self.size = size
        self.requested_fps = None if fps is None else float(fps)
        self.roi = parse_roi(roi)
        self.timestamps = timestamps
        self.timeout_s = float(timeout_s)
        self.duplicate_tol = float(duplicate_tol)
        self.drop_duplicates = bool(drop_duplicates)
        self.backend = backend
        self._factory = capture_factory
        self._cap = None
        self._pool: _cf.ThreadPoolExecutor | None = None
        self._pending = None
        self._fs = 0.0
        self._full_shape = (0, 0)
        self._ts_mode = "clock"
        self._reset_counters()

    def _reset_counters(self) -> None:
        self._frames = 0
        self._dropped = 0
        self._duplicated = 0
        self._last_ts: float | None = None
        self._first_ts: float | None = None
        self._last_frame: np.ndarray | None = None
        self._unique = 0

    # -- Device ----------------------------------------------------------------------------
    def connect(self) -> None:
        if self._cap is not None:
            return
        cv2 = _cv2()
        if self._factory is not None:
            cap = self._factory(self.device, self.backend)
        elif self.backend is not None:
            cap = cv2.VideoCapture(self.device, self.backend)
        else:
            cap = cv2.VideoCapture(self.device)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            what = "video file" if self.is_file else "capture device"
            raise DeviceError(
                f"cannot open {what} {self.device!r}: check that it exists, is not in use "
                "by another program and that you may read it (video group for /dev/video*)"
            )
        self._cap = cap
        self._pool = _cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="vibalign-capture")
        try:
            if not self.is_file:
                if self.size is not None:
                    cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
                    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
                if self.requested_fps is not None:
                    cap.set(cv2.CAP_PROP_FPS, self.requested_fps)
            fs = self.requested_fps or float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            if not (np.isfinite(fs) and fs > 0):
                raise DeviceError(
                    f"{self.device!r} does not report its frame rate: pass fps= (--fps)"
                )
            self._fs = float(fs)
            self._reset_counters()
            # the first frame tells the real size and whether the driver stamps frames
            raw, ts_driver = self._read_raw()
            self._full_shape = tuple(int(v) for v in raw.shape[:2])
            if self.timestamps == "auto":
                self._ts_mode = "driver" if (self.is_file or ts_driver > 0) else "clock"
            else:
                self._ts_mode = self.timestamps
            self._check_roi_fits("frame", "vibalign roi DEVICE prints the size")
            self._pending = (raw, ts_driver, time.monotonic())
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._cap is not None:
            try:
                self._cap.release()
            finally:
                self._cap = None
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self._pending = None

    @property
    def is_connected(self) -> bool:
        return self._cap is not None

    # -- FrameSource -----------------------------------------------------------------------
    @property
    def fs(self) -> float:
        """Nominal frame rate (Hz): requested, or reported by the device/file."""
        return self._fs

    @property
    def stats(self) -> dict[str, Any]:
        span = (
            (self._last_ts - self._first_ts)
            if self._last_ts is not None and self._first_ts is not None
            else 0.0
        )
        eff = (self._unique - 1) / span if span > 0 and self._unique > 1 else None
        return {
            "frames": self._frames,
            "dropped": self._dropped,
            "duplicated": self._duplicated,
            "effective_fs": eff,
            "fs": self._fs,
            "timestamps": self._ts_mode,
        }

    def snapshot(self) -> np.ndarray:
        """One full frame (before the ROI, colour kept) for picking the region."""
        self._need()
        if self._pending is not None:
            raw = self._pending[0]
        else:
            raw, ts_driver = self._read_raw()
            self._pending = (raw, ts_driver, time.monotonic())
        return raw.copy()

    def acquire(self, n_frames: int) -> FrameBatch:
        """Block until ``n_frames`` consecutive frames are in.

        Raises
        ------
        FrameTimeoutError
            No frame within ``timeout_s``, or the video file ended.
        """
        self._need()
        n = int(n_frames)
        if n != n_frames or n < 1:
            raise InputError(f"n_frames must be a positive integer, got {n_frames!r}")
        frames: list[np.ndarray] = []
        stamps: list[float] = []
        dropped0, dup0 = self._dropped, self._duplicated
        while len(frames) < n:
            if self._pending is not None:
                raw, ts_driver, ts_clock = self._pending
                self._pending = None
            else:
                raw, ts_driver = self._read_raw()
                ts_clock = time.monotonic()
            ts = ts_driver if self._ts_mode == "driver" else ts_clock
            frame = self._process(raw)
            self._frames += 1
            if self._last_ts is not None:
                self._dropped += count_dropped([ts], self._fs, previous=self._last_ts)
            else:
                self._first_ts = ts
            self._last_ts = ts
            dup = self._last_frame is not None and self._is_duplicate(frame, self._last_frame)
            self._last_frame = frame
            if dup:
                self._duplicated += 1
                if self.drop_duplicates:
                    continue
            else:
                self._unique += 1
            frames.append(frame)
            stamps.append(ts)
        meta = {
            "source": "capture",
            "device": self.device,
            "dropped": self._dropped - dropped0,
            "duplicated": self._duplicated - dup0,
            **{f"total_{k}": v for k, v in self.stats.items() if k in ("frames", "dropped")},
            "total_duplicated": self._duplicated,
            "effective_fs": self.stats["effective_fs"],
            "timestamps": self._ts_mode,
            "roi": list(self.roi) if self.roi else None,
        }
        return FrameBatch(np.stack(frames), self._fs, np.asarray(stamps), meta)

    # -- internals -------------------------------------------------------------------------
    def _need(self) -> None:
        if self._cap is None:
            raise InputError("CaptureFrameSource: call connect() (or use 'with source:') first")

    def _read_raw(self) -> tuple[np.ndarray, float]:
        cv2 = _cv2()
        cap = self._cap

        def read():
            ok, img = cap.read()
            return ok, img, float(cap.get(cv2.CAP_PROP_POS_MSEC) or 0.0) / 1000.0

        future = self._pool.submit(read)
        try:
            ok, img, ts = future.result(timeout=self.timeout_s)
        except _cf.TimeoutError:
            raise FrameTimeoutError(
                f"no frame from {self.device!r} within {self.timeout_s:g} s: check the "
                "cable and that the scanner's video output is on"
            ) from None
        if not ok or img is None:
            if self.is_file:
                raise SourceEndedError(
                    f"video file {self.device!r} ended after {self._frames} frames"
                )
            raise FrameTimeoutError(f"capture device {self.device!r} stopped delivering frames")
        return np.asarray(img), ts

    def _process(self, raw: np.ndarray) -> np.ndarray:
        img = self._crop(raw)
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[..., 0]
        elif img.ndim == 3:
            cv2 = _cv2()
            code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
            img = cv2.cvtColor(np.ascontiguousarray(img), code)
        return np.ascontiguousarray(img)

    def _is_duplicate(self, a: np.ndarray, b: np.ndarray) -> bool:
        if a.shape != b.shape:
            return False
        if self.duplicate_tol <= 0:
            return bool(np.array_equal(a, b))
        diff = np.abs(a.astype(np.int32) - b.astype(np.int32)).mean()
        return bool(diff <= self.duplicate_tol)
