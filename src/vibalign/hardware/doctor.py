"""``vibalign doctor``: which optional extras and devices are usable on this machine."""

from __future__ import annotations

import glob
import importlib
import importlib.metadata
import os
import sys
from typing import Any

__all__ = ["EXTRAS", "check_extras", "diagnose", "find_serial_ports"]

#: extra -> (what it enables, [(import name, distribution name), ...])
EXTRAS: dict[str, tuple[str, list[tuple[str, str]]]] = {
    "vesc": ("VESC needle vibrator over serial", [("serial", "pyserial")]),
    "ur": ("UR robot via RTDE", [("rtde_control", "ur_rtde"), ("rtde_receive", "ur_rtde")]),
    "ros": (
        "ROS 2 node (separate environment)",
        [
            ("rclpy", "ros-rclpy"),
            ("sensor_msgs.msg", "ros-sensor-msgs"),
            ("std_msgs.msg", "ros-std-msgs"),
            ("geometry_msgs.msg", "ros-geometry-msgs"),
            ("std_srvs.srv", "ros-std-srvs"),
        ],
    ),
    "video": ("video files and capture cards", [("cv2", "opencv-python-headless"), ("av", "av")]),
    "dicom": ("DICOM cine loops", [("pydicom", "pydicom")]),
    "bags": ("ROS bags without ROS", [("rosbags", "rosbags"), ("mcap", "mcap")]),
    "physics": ("PyMUST physics simulation", [("pymust", "pymust")]),
    "igt": (
        "OpenIGTLink (PLUS, 3D Slicer), PLUS sequence files",
        [("pyigtl", "pyigtl"), ("nrrd", "pynrrd")],
    ),
    "web": (
        "live dashboard of vibalign monitor --serve",
        [("fastapi", "fastapi"), ("uvicorn", "uvicorn")],
    ),
    "dask": (
        "benchmarks, sweeps and studies on Dask (--scheduler)",
        [("distributed", "distributed")],
    ),
    "fast": ("compiled simulator kernels (--sim-kernels numba)", [("numba", "numba")]),
}


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def check_extras(names=None) -> dict[str, dict[str, Any]]:
    """For each extra: ``{"ok", "purpose", "modules": {name: version or error}}``.

    Importing is the test (a module that is installed but fails to import is reported
    with its error).
    """
    out = {}
    for extra, (purpose, mods) in EXTRAS.items():
        if names is not None and extra not in names:
            continue
        report, ok = {}, True
        for mod, dist in mods:
            try:
                importlib.import_module(mod)
                report[mod] = _version(dist) or "installed"
            except ModuleNotFoundError:
                ok = False
                report[mod] = "missing"
            except Exception as exc:  # installed but broken (a native library, a hook...)
                ok = False
                report[mod] = f"broken ({type(exc).__name__}: {str(exc).splitlines()[0][:80]})"
        out[extra] = {"ok": ok, "purpose": purpose, "modules": report}
    return out


def find_serial_ports() -> list[dict[str, str]]:
    """Serial ports that could be a VESC (USB CDC / USB serial adapters)."""
    ports = []
    try:
        from serial.tools import list_ports

        for p in list_ports.comports():
            if not p.hwid or p.hwid == "n/a":  # legacy on-board UARTs (ttyS*)
                continue
            ports.append(
                {"device": p.device, "description": p.description or "", "hwid": p.hwid or ""}
            )
    except ImportError:
        for dev in sorted(glob.glob("/dev/ttyACM*") + glob.glob("/dev/ttyUSB*")):
            ports.append({"device": dev, "description": "", "hwid": ""})
    return ports


def diagnose(*, ur_host: str | None = None, vibrator: str | None = None) -> dict[str, Any]:
    """Everything ``vibalign doctor`` reports, as plain data.

    ``ur_host`` and ``vibrator`` (``tcp://host:port``) are contacted only when given;
    nothing is ever moved (the UR check opens the receive interface only).
    """
    from .. import __version__

    report: dict[str, Any] = {
        "vibalign": __version__,
        "python": sys.version.split()[0],
        "extras": check_extras(),
        "serial_ports": find_serial_ports(),
        "ros_env": {
            k: os.environ[k]
            for k in (
                "ROS_DISTRO",
                "ROS_DOMAIN_ID",
                "ROS_LOCALHOST_ONLY",
                "ROS_AUTOMATIC_DISCOVERY_RANGE",
                "RMW_IMPLEMENTATION",
            )
            if k in os.environ
        },
        "devices": {},
    }
    if ur_host:
        report["devices"]["ur"] = _check_ur(ur_host)
    if vibrator:
        report["devices"]["vibrator"] = _check_vibrator(vibrator)
    return report


def _check_ur(host: str) -> dict[str, Any]:
    from .ur import URProbeRobot

    robot = URProbeRobot(host, dry_run=True, echo=lambda s: None)
    try:
        robot.connect()
        st = robot.state()
        return {"ok": True, **st}
    except Exception as exc:
        return {"ok": False, "error": str(exc).splitlines()[0]}
    finally:
        robot.close()


def _check_vibrator(spec: str) -> dict[str, Any]:
    from .remote import RemoteVibrator

    if not spec.startswith("tcp://"):
        return {"ok": False, "error": "only tcp://host:port servers are checked"}
    host, _, port = spec[len("tcp://") :].rpartition(":")
    try:
        vib = RemoteVibrator(host, int(port), heartbeat_s=None)
        vib.connect()
    except Exception as exc:
        return {"ok": False, "error": str(exc).splitlines()[0]}
    try:
        return {"ok": True, "server": vib.server_info, "state": vib.status()}
    finally:
        vib.close(stop=False)  # a health check leaves the motor as it is
