"""ROS 2 integration: the ``vibalign`` node and topic-based device adapters.

Importing this package needs no ROS; :func:`create_node`, :func:`main` and the device
adapters import ``rclpy`` and the message packages when called
(``pip install "vibalign[ros]"`` in a separate environment, see docs/hardware.md).
"""

from ._convert import (
    ENCODINGS,
    array_to_image,
    image_to_array,
    msg_to_pose,
    pose_to_msg,
    stamp_seconds,
)
from ._devices import ExternalVibrator, RosFrameSource, RosProbeRobot
from ._executor import create_executor
from ._node import PARAMETERS, connect_ros, create_node, main
from ._require import require_rclpy

__all__ = [
    "ENCODINGS",
    "PARAMETERS",
    "ExternalVibrator",
    "RosFrameSource",
    "RosProbeRobot",
    "array_to_image",
    "connect_ros",
    "create_executor",
    "create_node",
    "image_to_array",
    "main",
    "msg_to_pose",
    "pose_to_msg",
    "require_rclpy",
    "stamp_seconds",
]
