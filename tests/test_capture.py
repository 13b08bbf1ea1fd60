"""CaptureFrameSource on video files written by the tests through OpenCV (and PyAV)."""

from __future__ import annotations

import fractions
import threading

import numpy as np
import pytest

from vibalign import DeviceError, FrameTimeoutError, InputError
from vibalign.hardware import FrameSource
from vibalign.hardware.capture import CaptureFrameSource, count_dropped

cv2 = pytest.importorskip("cv2")

W, H, FS = 64, 48, 20.0


def _frame(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = 40 + 5 * i  # the "screen"
    img[8:40, 16:56] = (100 + 3 * i, 120 + 3 * i, 140 + 3 * i)  # the "ultrasound image"
    return img


def _write_avi(path, n=30, repeat=()):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FS, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(_frame(i))
        if i in repeat:
            w.write(_frame(i))  # the grabber repeats this frame
    w.release()
    return path


def test_reads_file_through_capture_path_with_roi(tmp_path):
    p = _write_avi(tmp_path / "screen.avi")
    src = CaptureFrameSource(p, roi=(16, 8, 40, 32))
    assert isinstance(src, FrameSource)
    with src:
        assert src.fs == FS and src.full_shape == (H, W) and src.frame_shape == (32, 40)
        b = src.acquire(10)
        assert b.frames.shape == (10, 32, 40) and b.frames.dtype == np.uint8
        np.testing.assert_allclose(b.timestamps, np.arange(10) / FS, atol=1e-6)
        # grey of the BGR (100+3i, 120+3i, 140+3i) patch, within MJPG loss
        expect = cv2.cvtColor(_frame(3)[8:40, 16:56], cv2.COLOR_BGR2GRAY)
        assert np.abs(b.frames[3].astype(int) - expect).mean() < 3
        b2 = src.acquire(20)
        np.testing.assert_allclose(b2.timestamps, np.arange(10, 30) / FS, atol=1e-6)
        assert src.stats["frames"] == 30 and src.stats["dropped"] == 0
        with pytest.raises(FrameTimeoutError, match="ended after 30 frames"):
            src.acquire(1)
    assert not src.is_connected


def test_snapshot_keeps_colour_and_first_frame(tmp_path):
    p = _write_avi(tmp_path / "c.avi", n=3)
    with CaptureFrameSource(p) as src:
        snap = src.snapshot()
        assert snap.shape == (H, W, 3)
        b = src.acquire(3)  # the snapshot frame is not lost
        assert b.frames.shape == (3, H, W)
        np.testing.assert_allclose(b.timestamps, [0.0, 0.05, 0.1], atol=1e-6)


def test_counts_duplicated_frames(tmp_path):
    p = _write_avi(tmp_path / "dup.avi", n=30, repeat=(4, 11, 12))
    with CaptureFrameSource(p) as src:
        b = src.acquire(33)
        assert b.meta["duplicated"] == 3 and src.stats["duplicated"] == 3
        assert src.stats["effective_fs"] < FS
    with CaptureFrameSource(p, drop_duplicates=True) as src:
        b = src.acquire(30)
        assert b.meta["duplicated"] == 3
        diffs = np.abs(np.diff(b.frames.astype(int), axis=0)).reshape(29, -1).max(axis=1)
        assert (diffs > 0).all()


def test_counts_dropped_frames_from_timestamps(tmp_path):
    av = pytest.importorskip("av")
    p = tmp_path / "gaps.mp4"
    tb = fractions.Fraction(1, int(FS))
    with av.open(str(p), "w") as c:
        s = c.add_stream("mpeg4", rate=int(FS))
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.codec_context.time_base = tb
        for i in range(30):
            if i in (10, 11, 20):  # frames the grabber lost
                continue
            fr = av.VideoFrame.from_ndarray(_frame(i)[..., ::-1].copy(), format="rgb24")
            fr.pts, fr.time_base = i, tb
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    with CaptureFrameSource(p, fps=FS) as src:
        b1 = src.acquire(15)
        b2 = src.acquire(12)
    assert b1.meta["dropped"] + b2.meta["dropped"] == 3
    assert src.stats["dropped"] == 3


def test_count_dropped_function():
    ts = np.array([0.0, 0.05, 0.10, 0.25, 0.30])  # two missing between 0.10 and 0.25
    assert count_dropped(ts, 20.0) == 2
    assert count_dropped(ts + 0.004 * np.array([0, 1, -1, 1, 0]), 20.0) == 2  # jitter
    assert count_dropped([0.5], 20.0, previous=0.3) == 3
    assert count_dropped([], 20.0) == 0


def test_open_failures(tmp_path):
    with pytest.raises(DeviceError, match="not found"):
        CaptureFrameSource(tmp_path / "nope.avi")
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video")
    with pytest.raises(DeviceError, match="cannot open video file"):
        CaptureFrameSource(bad).connect()
    p = _write_avi(tmp_path / "ok.avi", n=2)
    with pytest.raises(InputError, match="outside the 64x48"):
        CaptureFrameSource(p, roi=(40, 0, 40, 10)).connect()
    with pytest.raises(InputError, match="roi must be"):
        CaptureFrameSource(p, roi=(0, 0, 0, 10))
    with pytest.raises(InputError, match="fps must be"):
        CaptureFrameSource(p, fps=-1)


class _StalledCapture:
    """A capture device that delivers two frames and then hangs."""

    def __init__(self):
        self.n = 0
        self.release_event = threading.Event()

    def isOpened(self):
        return True

    def set(self, *a):
        return True

    def get(self, prop):
        return FS if prop == cv2.CAP_PROP_FPS else 0.0

    def read(self):
        self.n += 1
        if self.n > 2:
            self.release_event.wait(5)
            return False, None
        return True, _frame(self.n)

    def release(self):
        self.release_event.set()


def test_timeout_when_device_stops_delivering():
    cap = _StalledCapture()
    src = CaptureFrameSource(0, timeout_s=0.2, capture_factory=lambda d, b: cap)
    with src:
        assert src.stats["timestamps"] == "clock"  # no driver stamps on this device
        assert src.acquire(2).frames.shape == (2, H, W)
        with pytest.raises(FrameTimeoutError, match=r"no frame from 0 within 0\.2 s"):
            src.acquire(1)


def test_device_that_cannot_be_opened():
    class Closed(_StalledCapture):
        def isOpened(self):
            return False

    with pytest.raises(DeviceError, match="cannot open capture device 7"):
        CaptureFrameSource(7, capture_factory=lambda d, b: Closed()).connect()
