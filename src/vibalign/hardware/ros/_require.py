"""The one import of rclpy that explains how to get it."""

from __future__ import annotations

from ..._errors import DeviceError

__all__ = ["require_rclpy"]


def require_rclpy():
    """Import rclpy or raise a one-line install hint."""
    try:
        import rclpy
    except ImportError as exc:
        raise DeviceError(
            'the ROS 2 node needs rclpy: pip install "vibalign[ros]" in a separate '
            "environment (see docs/hardware.md), or source a ROS 2 installation"
        ) from exc
    return rclpy
