"""OpenIGTLink in and out: frames from PLUS (or any sender), results to 3D Slicer.

:class:`IgtlFrameSource` receives IMAGE messages from an OpenIGTLink server (PLUS Server's
``vtkPlusOpenIGTLinkServer``, a scanner's own server, or any pyigtl sender) and delivers
them as a :class:`~vibalign.hardware.FrameSource`.  :class:`IgtlPublisher` is an
OpenIGTLink server that 3D Slicer's OpenIGTLinkIF module connects to: it sends the
heatmap (IMAGE), E_avg and the controller state (STRING), the probe pose (TRANSFORM) and
points (POINT).

The messages are packed and parsed by pyigtl (``vibalign[igt]``).  The sockets are ours,
for three reasons found in pyigtl 0.3's ``comm`` module: its client keeps only the latest
message per device (frames would be lost whenever the consumer is slower than the
stream, and the energy needs every frame in order); its server replaces the process's
SIGINT/SIGTERM handlers (so it can only be created on the main thread), serves one client
at a time, and binds a non-loopback address through an interface lookup that fails on
Linux.  Here every received message goes into an unbounded FIFO in arrival order, and the
server serves any number of clients with the latest item of each kind.
"""

from __future__ import annotations

import contextlib
import queue
import select
import socket
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from .._errors import DeviceError, FrameTimeoutError, InputError
from .._types import FrameBatch, Pose
from ._roi import RoiFrames, parse_roi
from .base import FrameSource
from .capture import count_dropped

__all__ = [
    "DEFAULT_IGTL_PORT",
    "IgtlFrameSource",
    "IgtlPublisher",
    "IgtlSessionSink",
    "heatmap_geometry",
    "is_igtl_url",
    "parse_host_port",
    "parse_igtl_url",
]

DEFAULT_IGTL_PORT = 18944  # the port PLUS Server and Slicer's OpenIGTLinkIF use by default
_HEADER_SIZE = 58
_RATE_FRAMES = 6  # frames used to estimate the rate from the timestamps when fps is not given
_END = object()


def _pyigtl():
    try:
        import pyigtl
    except ImportError:
        raise InputError('OpenIGTLink needs pyigtl: pip install "vibalign[igt]"') from None
    return pyigtl


def is_igtl_url(text) -> bool:
    """True for ``igtl://...`` device strings."""
    return isinstance(text, str) and text.lower().startswith("igtl://")


def _port(text: str, what: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise InputError(f"{what}: port must be a number 0-65535, got {text!r}")
    return int(text)


def parse_igtl_url(url: str) -> tuple[str, int, str | None]:
    """``igtl://HOST[:PORT][/DEVICE]`` -> ``(host, port, device or None)``.

    The port defaults to 18944 (PLUS and Slicer's default); without a device the first
    IMAGE device the server sends is used.
    """
    text = str(url)
    if not is_igtl_url(text):
        raise InputError(f"expected igtl://HOST:PORT[/DEVICE], got {text!r}")
    rest = text[len("igtl://") :]
    address, _, device = rest.partition("/")
    host, sep, port = address.rpartition(":")
    if not sep:
        host, port = address, str(DEFAULT_IGTL_PORT)
    if not host:
        raise InputError(f"{text!r}: no host; use e.g. igtl://127.0.0.1:18944/Image_Reference")
    return host.strip("[]"), _port(port, text), (device or None)


def parse_host_port(text: str, *, option: str = "--igtl-out") -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``PORT`` -> ``(host, port)``; the host defaults to loopback."""
    value = str(text).strip()
    if value.lower().startswith("igtl://"):
        value = value[len("igtl://") :].rstrip("/")
    host, sep, port = value.rpartition(":")
    if not sep:
        host, port = "", value
    return (host.strip("[]") or "127.0.0.1"), _port(port, option)


# -- receiving -----------------------------------------------------------------------------
def _native(a: np.ndarray) -> np.ndarray:
    return a.astype(a.dtype.newbyteorder("="), copy=False) if not a.dtype.isnative else a


def _grey(img: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, C) IGTL pixels -> (H, W) grey, as read_frames converts colour."""
    from ..energy import to_grey

    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    elif img.ndim == 3 and img.shape[2] in (3, 4):  # OpenIGTLink colour is RGB(A)
        y = to_grey(img[..., :3])
        if np.issubdtype(img.dtype, np.integer):
            info = np.iinfo(img.dtype)
            y = np.clip(np.rint(y), info.min, info.max).astype(img.dtype)
        img = y
    elif img.ndim != 2:
        raise DeviceError(f"IMAGE with {img.shape[-1]} components: send grey, RGB or RGBA")
    return np.ascontiguousarray(img)


class IgtlFrameSource(RoiFrames, FrameSource):
    """B-mode frames from OpenIGTLink IMAGE messages (a PLUS Server, a scanner, any sender).

    Every IMAGE message of the chosen device is delivered, in the order it arrived (a
    receive thread queues each one).  Timestamps are the messages' own (the sender's
    clock, seconds).  Frames are grey: 8/16-bit grey as sent, colour (RGB/RGBA)
    converted with the BT.601 luma rule and rounded back to the sent dtype, as
    :func:`~vibalign.io.read_frames` does.  TRANSFORM messages from other devices (e.g.
    PLUS's ``ProbeToTracker``) are kept: :attr:`transforms` holds the latest of each.

    Parameters
    ----------
    host : str
        Address of the OpenIGTLink server (or an ``igtl://HOST:PORT[/DEVICE]`` URL).
    port : int
    device : str, optional
        Device name of the image stream (PLUS: the ``OutputChannel``'s image, e.g.
        ``Image_Reference``); default: the first device that sends an IMAGE.
    fps : float, optional
        Nominal frame rate (Hz).  Default: estimated from the first frames' timestamps
        (median interval, rounded to 0.01 Hz).
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)`` pixels of the image to keep.
    timeout_s : float
        Longest wait for a frame before :class:`~vibalign.FrameTimeoutError` (a stalled
        stream), and for the first frame at :meth:`connect`.
    connect_timeout_s : float
        Longest wait for the TCP connection.
    fresh : bool
        False (default): every frame, in order, also those that arrived between two
        :meth:`acquire` calls (live energy, recording: a continuous stream).  True: each
        :meth:`acquire` starts with the first frame that arrives after the call, as the
        ROS source does; frames queued before it were taken while the caller was away
        (e.g. while the robot moved the probe) and are skipped, counted in
        ``stats["stale"]``.  Restoration and calibration (``open_world``) use True.

    Attributes
    ----------
    stats : dict
        Cumulative ``frames``, ``dropped`` (gaps in the timestamps, as
        :func:`~vibalign.hardware.capture.count_dropped`), ``late`` (messages whose
        timestamp is not after the previous frame's: re-sent or out of order; skipped),
        ``effective_fs``.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_IGTL_PORT,
        *,
        device: str | None = None,
        fps: float | None = None,
        roi: tuple[int, int, int, int] | None = None,
        timeout_s: float = 2.0,
        connect_timeout_s: float = 5.0,
        fresh: bool = False,
    ) -> None:
        if is_igtl_url(host):
            host, port, url_device = parse_igtl_url(host)
            device = device or url_device
        if not (np.isfinite(timeout_s) and timeout_s > 0):
            raise InputError(f"timeout_s must be a positive number of seconds, got {timeout_s}")
        if fps is not None and not (np.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be a positive frame rate in Hz, got {fps}")
        self.host = str(host)
        self.port = int(port)
        self.device = device
        self.requested_fps = None if fps is None else float(fps)
        self.roi = parse_roi(roi)
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.fresh = bool(fresh)
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._queue: queue.Queue = queue.Queue()
        self._pending: deque = deque()
        self._lock = threading.Lock()
        self._seen: dict[str, str] = {}
        self._transforms: dict[str, np.ndarray] = {}
        self._link_error: str | None = None
        self._fs = 0.0
        self._full_shape = (0, 0)
        self._dtype = None
        self._ijk_to_world = np.eye(4)
        self._coordinates = "lps"
        self._reset_counters()

    @property
    def url(self) -> str:
        return f"igtl://{self.host}:{self.port}" + (f"/{self.device}" if self.device else "")

    def _reset_counters(self) -> None:
        self._frames = 0
        self._dropped = 0
        self._late = 0
        self._stale = 0
        self._first_ts: float | None = None
        self._last_ts: float | None = None

    # -- Device ----------------------------------------------------------------------------
    def connect(self) -> None:
        if self._sock is not None:
            return
        _pyigtl()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            why = exc.strerror or str(exc) or type(exc).__name__
            raise DeviceError(
                f"cannot connect to the OpenIGTLink server at {self.host}:{self.port} ({why}): "
                "start PLUS Server (or the sender) and check HOST:PORT"
            ) from None
        sock.settimeout(0.1)
        self._sock = sock
        self._stop.clear()
        self._queue = queue.Queue()
        self._pending.clear()
        self._seen.clear()
        self._link_error = None
        self._thread = threading.Thread(
            target=self._receive_loop, name="vibalign-igtl-receive", daemon=True
        )
        self._thread.start()
        try:
            first = self._next_image(first=True)
            self._pending.append(first)
            raw = self._raw(first[0])
            self._full_shape = (int(raw.shape[0]), int(raw.shape[1]))
            self._dtype = raw.dtype
            self._check_roi_fits(f"image of {self.url}", f"vibalign roi {self.url}")
            self._fs = self.requested_fps or self._estimate_rate()
            self._reset_counters()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        self._stop.set()
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if sock is not None:
            sock.close()
        self._pending.clear()

    @property
    def is_connected(self) -> bool:
        return self._sock is not None

    # -- FrameSource -----------------------------------------------------------------------
    @property
    def fs(self) -> float:
        """Nominal frame rate (Hz): given, or estimated from the first timestamps."""
        return self._fs

    @property
    def ijk_to_world(self) -> np.ndarray:
        """(4, 4) pixel (column i, row j, slice k) to world (mm) matrix of the delivered
        frames, from the latest IMAGE message (the ROI's offset included)."""
        m = self._ijk_to_world.copy()
        if self.roi is not None:
            m[:3, 3] += m[:3, 0] * self.roi[0] + m[:3, 1] * self.roi[1]
        return m

    @property
    def spacing_mm(self) -> tuple[float, float]:
        """``(column, row)`` pixel spacing (mm) of the image, from its IJK-to-world matrix."""
        m = self._ijk_to_world
        return (float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1])))

    @property
    def world_coordinate_system(self) -> str:
        """``"lps"`` or ``"ras"``, as the sender declared it."""
        return self._coordinates

    @property
    def transforms(self) -> dict[str, np.ndarray]:
        """Latest (4, 4) matrix of every TRANSFORM device seen (e.g. ``ProbeToTracker``)."""
        with self._lock:
            return {k: v.copy() for k, v in self._transforms.items()}

    @property
    def stats(self) -> dict[str, Any]:
        span = (
            self._last_ts - self._first_ts
            if self._last_ts is not None and self._first_ts is not None
            else 0.0
        )
        eff = (self._frames - 1) / span if span > 0 and self._frames > 1 else None
        return {
            "frames": self._frames,
            "dropped": self._dropped,
            "late": self._late,
            "stale": self._stale,
            "duplicated": 0,
            "effective_fs": eff,
            "fs": self._fs,
            "timestamps": "message",
            "device": self.device,
        }

    def snapshot(self) -> np.ndarray:
        """One full image (before the ROI, colour kept) for picking the region."""
        self._need()
        if not self._pending:
            self._pending.append(self._next_image())
        return self._raw(self._pending[0][0]).copy()

    def acquire(self, n_frames: int) -> FrameBatch:
        """Block until ``n_frames`` consecutive frames are in.

        Raises
        ------
        FrameTimeoutError
            No IMAGE message within ``timeout_s`` (a stalled stream).
        DeviceError
            The connection was lost or the image size changed.
        """
        self._need()
        n = int(n_frames)
        if n != n_frames or n < 1:
            raise InputError(f"n_frames must be a positive integer, got {n_frames!r}")
        frames: list[np.ndarray] = []
        stamps: list[float] = []
        dropped0, late0, stale0 = self._dropped, self._late, self._stale
        called = time.monotonic()
        while len(frames) < n:
            msg, arrival = self._pending.popleft() if self._pending else self._next_image()
            ts = float(msg.timestamp)
            if self._last_ts is not None and ts <= self._last_ts:
                self._late += 1
                continue
            if self.fresh and not frames and arrival < called:
                self._stale += 1
                self._last_ts = ts  # a skipped frame, not one lost on the way
                continue
            frame = self._process(self._raw(msg))
            if frame.shape != self.frame_shape or frame.dtype != self._dtype:
                raise DeviceError(
                    f"{self.url}: image changed from {self.frame_shape} {self._dtype} to "
                    f"{frame.shape} {frame.dtype} during the run; restart the acquisition"
                )
            if self._last_ts is None:
                self._first_ts = ts
            else:
                self._dropped += count_dropped([ts], self._fs, previous=self._last_ts)
            self._last_ts = ts
            self._frames += 1
            self._ijk_to_world = np.asarray(msg.ijk_to_world_matrix, dtype=float)
            self._coordinates = msg.world_coordinate_system
            frames.append(frame)
            stamps.append(ts)
        meta = {
            "source": "igtl",
            "device": self.url,
            "dropped": self._dropped - dropped0,
            "late": self._late - late0,
            "stale": self._stale - stale0,
            "total_frames": self._frames,
            "total_dropped": self._dropped,
            "total_late": self._late,
            "effective_fs": self.stats["effective_fs"],
            "timestamps": "message",
            "roi": list(self.roi) if self.roi else None,
            "spacing_mm": list(self.spacing_mm),
            "transforms": {k: v.tolist() for k, v in self.transforms.items()},
        }
        return FrameBatch(np.stack(frames), self._fs, np.asarray(stamps), meta)

    # -- internals -------------------------------------------------------------------------
    def _need(self) -> None:
        if self._sock is None:
            raise InputError("IgtlFrameSource: call connect() (or use 'with source:') first")

    def _receive_loop(self) -> None:
        pyigtl = _pyigtl()
        sock = self._sock
        buf = bytearray()
        try:
            while not self._stop.is_set():
                try:
                    chunk = sock.recv(1 << 20)
                except TimeoutError:
                    continue
                except OSError as exc:
                    if not self._stop.is_set():
                        self._link_error = f"connection lost ({exc.strerror or exc})"
                    return
                if not chunk:
                    self._link_error = "the server closed the connection"
                    return
                buf += chunk
                while len(buf) >= _HEADER_SIZE:
                    header = pyigtl.MessageBase.parse_header(bytes(buf[:_HEADER_SIZE]))
                    end = _HEADER_SIZE + int(header["body_size"])
                    if len(buf) < end:
                        break
                    body = bytes(buf[_HEADER_SIZE:end])
                    del buf[:end]
                    self._dispatch(pyigtl, header, body)
        except Exception as exc:  # a corrupt message: report it to acquire(), stop reading
            self._link_error = f"unreadable OpenIGTLink message ({type(exc).__name__}: {exc})"
        finally:
            self._queue.put(_END)

    def _dispatch(self, pyigtl, header: dict, body: bytes) -> None:
        kind, name = header["message_type"], header["device_name"]
        with self._lock:
            self._seen[name] = kind
            if self.device is None and kind == "IMAGE":
                self.device = name  # lock onto the first image stream, here, in order
        if kind == "TRANSFORM":
            msg = pyigtl.TransformMessage()
            msg.unpack(header, body)
            with self._lock:
                self._transforms[name] = np.asarray(msg.matrix, dtype=float)
        if self.device is not None and name != self.device:
            return
        if kind != "IMAGE":
            if self.device is not None:
                self._queue.put(("wrong_type", name, kind))
            return
        msg = pyigtl.ImageMessage()
        msg.unpack(header, body)
        self._queue.put((msg, time.monotonic()))

    def _seen_text(self) -> str:
        with self._lock:
            seen = dict(self._seen)
        return ", ".join(f"{k or '(no name)'} ({v})" for k, v in sorted(seen.items())) or "nothing"

    def _next_image(self, *, first: bool = False):
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                item = self._queue.get(timeout=max(remaining, 0.0)) if remaining > 0 else None
            except queue.Empty:
                item = None
            if item is None:
                raise self._timeout_error(first)
            if item is _END:  # the stream is over: like a capture card that stops delivering
                self._queue.put(_END)  # every later call fails the same way
                raise FrameTimeoutError(
                    f"{self.url}: {self._link_error or 'connection closed'}, no more frames: "
                    "check the server (PLUS Server)"
                )
            if item[0] == "wrong_type":
                _, name, kind = item
                raise DeviceError(
                    f"{self.url}: device {name!r} sends {kind} messages, not IMAGE: pick the "
                    f"image device (the server sends: {self._seen_text()})"
                )
            return item

    def _timeout_error(self, first: bool) -> DeviceError:
        with self._lock:
            images = sorted(k for k, v in self._seen.items() if v == "IMAGE")
        if first and self.device is not None and images and self.device not in images:
            return DeviceError(
                f"{self.host}:{self.port} sends no IMAGE named {self.device!r} (it sends: "
                f"{self._seen_text()}): use igtl://{self.host}:{self.port}/{images[0]}"
            )
        if first and self._seen and not images:
            return DeviceError(
                f"{self.host}:{self.port} sends no IMAGE messages within {self.timeout_s:g} s "
                f"(it sends: {self._seen_text()}): stream the B-mode image (PLUS: an "
                "OutputChannel with the video device)"
            )
        return FrameTimeoutError(
            f"no IMAGE from {self.url} within {self.timeout_s:g} s: check that the sender "
            "(PLUS Server) is streaming"
        )

    def _raw(self, msg) -> np.ndarray:
        img = _native(np.asarray(msg.image))  # (k, j, i) or (k, j, i, components)
        if img.ndim < 3 or img.shape[0] != 1:
            raise DeviceError(
                f"{self.url}: IMAGE of shape {img.shape} is not one 2-D frame; send 2-D B-mode"
            )
        return img[0]

    def _process(self, raw: np.ndarray) -> np.ndarray:
        return _grey(self._crop(raw))

    def _estimate_rate(self) -> float:
        """Rate from the first frames' timestamps (kept in the pending queue, not lost)."""
        while len(self._pending) < _RATE_FRAMES:
            self._pending.append(self._next_image())
        ts = np.array([float(m.timestamp) for m, _ in self._pending])
        steps = np.diff(ts)
        steps = steps[steps > 0]
        if steps.size == 0:
            raise DeviceError(
                f"{self.url}: the IMAGE timestamps do not advance, so the frame rate is "
                "unknown: pass fps= (CLI: --fps)"
            )
        return round(1.0 / float(np.median(steps)), 2)


# -- sending -------------------------------------------------------------------------------
class _Client:
    def __init__(self, conn: socket.socket, max_queue: int) -> None:
        self.conn = conn
        self.queue: queue.Queue = queue.Queue(maxsize=max_queue)


class IgtlPublisher:
    """An OpenIGTLink server for 3D Slicer (OpenIGTLinkIF, client mode) or any client.

    Each ``send_*`` method packs one message (pyigtl) and queues it for every connected
    client; a client that falls behind loses its oldest queued messages (the latest
    heatmap and state matter, not old ones), counted in :attr:`dropped`.  A client that
    connects later first gets the latest message of every device.

    Parameters
    ----------
    host : str
        Address to bind: loopback by default.  Bind a LAN address only on a closed lab
        network (the messages are not authenticated).
    port : int
        0 picks a free port (see :attr:`address`).
    heatmap_name, energy_name, state_name, pose_name : str
        Device names of the heatmap IMAGE, the E_avg STRING, the controller-state
        STRING and the probe-pose TRANSFORM.
    max_queue : int
        Messages queued per client before the oldest are dropped.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_IGTL_PORT,
        *,
        heatmap_name: str = "VibalignHeatmap",
        energy_name: str = "VibalignEnergy",
        state_name: str = "VibalignState",
        pose_name: str = "ProbeToReference",
        max_queue: int = 32,
    ) -> None:
        self._pyigtl = _pyigtl()
        self.names = {
            "heatmap": heatmap_name,
            "energy": energy_name,
            "state": state_name,
            "pose": pose_name,
        }
        for label, name in self.names.items():
            if not name or len(name.encode("utf-8")) > 20:
                raise InputError(f"{label} device name must be 1-20 bytes, got {name!r}")
        self.max_queue = int(max_queue)
        self.dropped = 0
        self.sent = 0
        self._clients: list[_Client] = []
        self._latest: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        try:
            self._listener = socket.create_server((host, int(port)))
        except OSError as exc:
            raise DeviceError(
                f"cannot serve OpenIGTLink on {host}:{port} ({exc.strerror or exc}): pick a free "
                "port (--igtl-out HOST:PORT) or stop the program that uses it"
            ) from None
        self._listener.settimeout(0.1)
        self._threads = [threading.Thread(target=self._accept_loop, daemon=True,
                                          name="vibalign-igtl-accept")]  # fmt: skip
        self._threads[0].start()

    @property
    def address(self) -> tuple[str, int]:
        """``(host, port)`` actually bound."""
        host, port = self._listener.getsockname()[:2]
        return str(host), int(port)

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    # -- the items ---------------------------------------------------------------------------
    def send_heatmap(
        self,
        heatmap,
        *,
        ijk_to_world=None,
        spacing_mm: tuple[float, float] | None = None,
        world_coordinate_system: str = "lps",
        timestamp: float | None = None,
    ) -> None:
        """The per-pixel energy as a float32 IMAGE.

        Parameters
        ----------
        heatmap : (H, W) ndarray
        ijk_to_world : (4, 4) array_like, optional
            The B-mode's pixel-to-world matrix (e.g. :attr:`IgtlFrameSource.ijk_to_world`),
            so that Slicer overlays the heatmap on the live image.
        spacing_mm : (2,) tuple of float, optional
            ``(column, row)`` spacing when no matrix is known.
        """
        h = np.asarray(heatmap, dtype=np.float32)
        if h.ndim != 2:
            raise InputError(f"heatmap must be (H, W), got shape {h.shape}")
        if ijk_to_world is not None:
            m = np.asarray(ijk_to_world, dtype=float).reshape(4, 4)
        else:
            m = np.eye(4)
            if spacing_mm is not None:
                m[0, 0], m[1, 1] = (float(v) for v in spacing_mm)
        msg = self._pyigtl.ImageMessage(
            h[None], ijk_to_world_matrix=m, world_coordinate_system=world_coordinate_system,
            timestamp=timestamp, device_name=self.names["heatmap"],
        )  # fmt: skip
        self._publish(msg)

    def send_energy(self, energy: float, *, timestamp: float | None = None) -> None:
        """E_avg as a STRING (``repr`` precision, so a client recovers the float exactly)."""
        self.send_string(self.names["energy"], repr(float(energy)), timestamp=timestamp)

    def send_state(self, state: str, *, timestamp: float | None = None) -> None:
        """The controller state (or the session status at the end) as a STRING."""
        self.send_string(self.names["state"], str(state), timestamp=timestamp)

    def send_pose(self, pose, *, timestamp: float | None = None) -> None:
        """The probe pose (a :class:`~vibalign.Pose` or a (4, 4) matrix, mm) as TRANSFORM."""
        self.send_transform(self.names["pose"], _matrix(pose), timestamp=timestamp)

    def send_point(self, name: str, xyz_mm, *, timestamp: float | None = None) -> None:
        """One or more points (mm) as POINT, e.g. a needle estimate."""
        pts = np.asarray(xyz_mm, dtype=float).reshape(-1, 3)
        msg = self._pyigtl.PointMessage(
            positions=pts, names=[f"{name}-{i}" for i in range(len(pts))], timestamp=timestamp,
            device_name=name,
        )  # fmt: skip
        self._publish(msg)

    def send_string(self, name: str, text: str, *, timestamp: float | None = None) -> None:
        self._publish(self._pyigtl.StringMessage(str(text), timestamp=timestamp, device_name=name))

    def send_transform(self, name: str, matrix, *, timestamp: float | None = None) -> None:
        m = np.asarray(matrix, dtype=float).reshape(4, 4)
        self._publish(self._pyigtl.TransformMessage(m, timestamp=timestamp, device_name=name))

    def sink(self, *, source=None, spacing_mm=None) -> IgtlSessionSink:
        """A :class:`~vibalign.session.SessionSink` that publishes every acquisition."""
        return IgtlSessionSink(self, source=source, spacing_mm=spacing_mm)

    # -- lifetime ----------------------------------------------------------------------------
    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._listener.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            with contextlib.suppress(OSError):
                c.conn.close()

    def __enter__(self) -> IgtlPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------
    def _publish(self, msg) -> None:
        packed = msg.pack()
        with self._lock:
            self._latest[msg.device_name] = packed
            clients = list(self._clients)
        for c in clients:
            self._enqueue(c, packed)
        self.sent += 1

    def _enqueue(self, c: _Client, packed: bytes) -> None:
        while True:
            try:
                c.queue.put_nowait(packed)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    c.queue.get_nowait()
                    self.dropped += 1

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _addr = self._listener.accept()
            except (TimeoutError, BlockingIOError):
                continue
            except OSError:
                return
            c = _Client(conn, self.max_queue)
            with self._lock:
                latest = list(self._latest.values())
                self._clients.append(c)
            for packed in latest:
                self._enqueue(c, packed)
            t = threading.Thread(target=self._serve, args=(c,), daemon=True,
                                 name="vibalign-igtl-client")  # fmt: skip
            t.start()
            self._threads.append(t)

    def _serve(self, c: _Client) -> None:
        conn = c.conn
        try:
            while True:
                # read and drop what the client sends (Slicer may send STATUS or GET_ queries)
                readable, _, _ = select.select([conn], [], [], 0)
                if readable and not conn.recv(65536):
                    return  # the client left
                try:
                    packed = c.queue.get(timeout=0.05)
                except queue.Empty:
                    if self._stop.is_set():
                        return  # closing: everything queued has gone out
                    continue
                conn.sendall(packed)
        except OSError:
            return
        finally:
            with self._lock:
                if c in self._clients:
                    self._clients.remove(c)
            with contextlib.suppress(OSError):
                conn.close()


def _matrix(pose) -> np.ndarray:
    if isinstance(pose, Pose):
        m = np.eye(4)
        m[:3, :3] = pose.rotation
        m[:3, 3] = pose.position_mm
        return m
    return np.asarray(pose, dtype=float).reshape(4, 4)


class IgtlSessionSink:
    """Publishes each acquisition of a run (``restore``/``record`` ``sinks=[...]``).

    Per acquisition: the heatmap (IMAGE), E_avg and the controller state (STRING), the
    measured probe pose (TRANSFORM); at the end the session status as the state.

    Parameters
    ----------
    publisher : IgtlPublisher
    source : FrameSource, optional
        Where the frames come from: when it knows its pixel geometry (``ijk_to_world``,
        as :class:`IgtlFrameSource` does), each heatmap goes out with the B-mode's
        current matrix.
    spacing_mm : (2,) tuple of float, optional
        ``(column, row)`` spacing when the source has no matrix (e.g. the simulator's).
    """

    def __init__(self, publisher: IgtlPublisher, *, source=None, spacing_mm=None) -> None:
        self.publisher = publisher
        self.source = source
        self.spacing_mm = spacing_mm

    def geometry(self) -> dict[str, Any]:
        return heatmap_geometry(self.source, spacing_mm=self.spacing_mm)

    def begin(self, meta: dict[str, Any], config: dict[str, Any]) -> None:
        self.publisher.send_state("starting")

    def add(self, acquisition) -> None:
        p = self.publisher
        if acquisition.heatmap is not None:
            p.send_heatmap(acquisition.heatmap, **self.geometry())
        p.send_energy(acquisition.energy)
        p.send_state(acquisition.state or "recording")
        if acquisition.pose is not None:
            p.send_pose(acquisition.pose)

    def end(self, status: str, message: str) -> None:
        self.publisher.send_state(f"{status}: {message}" if message else status)


def heatmap_geometry(source=None, *, spacing_mm=None) -> dict[str, Any]:
    """``send_heatmap`` keywords for frames from ``source``: its pixel-to-world matrix
    when it has one (:class:`IgtlFrameSource`), else ``spacing_mm`` (or none)."""
    m = getattr(source, "ijk_to_world", None)
    if m is not None:
        return {
            "ijk_to_world": np.asarray(m, dtype=float),
            "world_coordinate_system": getattr(source, "world_coordinate_system", "lps"),
        }
    return {"spacing_mm": spacing_mm}
