"""The ``vibalign`` ROS 2 node: live energy heatmap, metric, and restoration service.

Topics (names are parameters)::

    sub  image_topic      sensor_msgs/Image        (/us/image; mono8, mono16, bgr8, rgb8)
    pub  heatmap_topic    sensor_msgs/Image        (/vibalign/heatmap; 32FC1 energy per pixel)
    pub  energy_topic     std_msgs/Float64         (/vibalign/energy; E_avg over the ROI)
    pub  target_topic     geometry_msgs/PoseStamped (/vibalign/probe_target; restoration)
    sub  reached_topic    geometry_msgs/PoseStamped (/vibalign/probe_pose; robot bridge)
    srv  restore_service  std_srvs/Trigger          (/vibalign/restore)

Heatmap and energy are published for every frame once ``window`` frames are in.  The
restoration service runs :func:`vibalign.control.restore` with a :class:`RosProbeRobot`,
a :class:`RosFrameSource` on the same image topic, and the vibrator named by the
``vibrator`` parameter (``external``, or ``tcp://HOST:PORT`` for ``vibalign vibrator
serve``); it answers ``success`` = converged and ``message`` = ``"status: message"``.
"""

from __future__ import annotations

import math
import threading
from typing import Any

from ..._errors import ConfigError
from ..._safety import SafetyLimits
from ._require import require_rclpy

__all__ = ["PARAMETERS", "connect_ros", "create_node", "main"]

#: Parameters and their defaults (ROS parameter types follow the Python types).
PARAMETERS: dict[str, Any] = {
    "image_topic": "/us/image",
    "heatmap_topic": "/vibalign/heatmap",
    "energy_topic": "/vibalign/energy",
    "target_topic": "/vibalign/probe_target",
    "reached_topic": "/vibalign/probe_pose",
    "restore_service": "/vibalign/restore",
    "frame_id": "base_link",
    "fs": 20.0,
    "band": [1.5, 2.5],
    "metric": "paper",
    "window": 40,
    "roi": [0, 0, 0, 0],
    "heatmap_encoding": "32FC1",
    "axis": "translation",
    "config_file": "",
    **SafetyLimits().to_dict(),  # max_step_mm, max_step_deg, max_travel_mm/_deg
    "pivot_mm": [0.0, 0.0, 0.0],
    "move_timeout_s": 10.0,
    "pose_tolerance_mm": 0.5,
    "pose_tolerance_deg": 0.5,
    "frame_timeout_s": 5.0,
    "settle_s": 0.1,
    "drop_stale_frames": True,
    "vibrator": "external",
    "image_reliable": False,
}


def _vibrator_from(spec: str):
    from ._devices import ExternalVibrator

    if spec in ("", "external"):
        return ExternalVibrator()
    if spec.startswith("tcp://"):
        from ..remote import RemoteVibrator

        host, _, port = spec[len("tcp://") :].rpartition(":")
        try:
            return RemoteVibrator(host or "127.0.0.1", int(port))
        except ValueError:
            pass
    raise ConfigError(f"vibrator must be 'external' or 'tcp://HOST:PORT', got {spec!r}")


def create_node(
    name: str = "vibalign", *, parameter_overrides: dict[str, Any] | None = None, vibrator=None
):
    """Create the vibalign node (rclpy must be initialised); spin it with a
    ``MultiThreadedExecutor`` so that the restoration service can wait on the topics."""
    require_rclpy()
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64
    from std_srvs.srv import Trigger

    from ...control import RestoreConfig, restore
    from ...energy import StreamingEnergy
    from ._convert import array_to_image
    from ._devices import RosFrameSource, RosProbeRobot

    class VibalignNode(Node):
        def __init__(self) -> None:
            overrides = [Parameter(k, value=v) for k, v in (parameter_overrides or {}).items()]
            super().__init__(name, parameter_overrides=overrides)
            for key, default in PARAMETERS.items():
                self.declare_parameter(key, default)
            p = self.params = {k: self.get_parameter(k).value for k in PARAMETERS}
            self.band = (float(p["band"][0]), float(p["band"][1]))
            self.window = int(p["window"])
            roi = [int(v) for v in p["roi"]]
            self.roi = tuple(roi) if len(roi) == 4 and roi[2] > 0 and roi[3] > 0 else None
            self.fs = float(p["fs"])
            self.limits = SafetyLimits(**{k: p[k] for k in SafetyLimits.model_fields})
            self.metric = str(p["metric"])
            if self.metric not in ("paper", "tracked", "tapered"):
                raise ConfigError(
                    "metric must be 'paper', 'tracked' or 'tapered' in the ROS node, got "
                    f"{self.metric!r} (lockin needs a vibrator readback, which the ROS "
                    "vibrator does not give)"
                )
            # fail at start-up, not at the first frame, on a band the window cannot resolve
            _stream((1, 1), self.fs, self.window, self.band, self.metric)
            self.config = self._config()
            # One group each: images run one at a time, in the order they arrived (a
            # reentrant group lets two callbacks feed a window out of order), while the
            # restoration, blocked in its service callback, still hears reached poses.
            self.image_group = MutuallyExclusiveCallbackGroup()
            self.pose_group = MutuallyExclusiveCallbackGroup()
            self.energy: StreamingEnergy | None = None
            self._energy_lock = threading.Lock()
            self.frames_in = 0
            # windows skip images stamped before they were asked for (queued during a
            # move); judged on this node's clock, which a scanner driver stamps with
            self.source = RosFrameSource(
                fs=self.fs,
                timeout_s=float(p["frame_timeout_s"]),
                clock=self._now_s if p["drop_stale_frames"] else None,
            )
            self.robot = RosProbeRobot(
                self,
                target_topic=p["target_topic"],
                reached_topic=p["reached_topic"],
                frame_id=p["frame_id"],
                pivot_mm=[float(v) for v in p["pivot_mm"]],
                limits=self.limits,
                move_timeout_s=float(p["move_timeout_s"]),
                pose_tolerance_mm=float(p["pose_tolerance_mm"]),
                pose_tolerance_deg=float(p["pose_tolerance_deg"]),
                callback_group=self.pose_group,
            )
            self.vibrator = vibrator if vibrator is not None else _vibrator_from(p["vibrator"])
            self.heat_pub = self.create_publisher(Image, p["heatmap_topic"], 10)
            self.energy_pub = self.create_publisher(Float64, p["energy_topic"], 10)
            # best effort (the usual QoS of camera drivers) also hears reliable publishers;
            # image_reliable:=true asks for every frame when the publisher offers it
            image_qos = QoSProfile(
                depth=50,
                history=HistoryPolicy.KEEP_LAST,
                reliability=ReliabilityPolicy.RELIABLE
                if p["image_reliable"]
                else ReliabilityPolicy.BEST_EFFORT,
            )
            self.create_subscription(
                Image,
                p["image_topic"],
                self._on_image,
                image_qos,
                callback_group=self.image_group,
            )
            self.create_service(
                Trigger,
                p["restore_service"],
                self._on_restore,
                callback_group=MutuallyExclusiveCallbackGroup(),
            )
            self.last_session = None
            self.get_logger().info(
                f"vibalign: {p['image_topic']} -> {p['energy_topic']}, {p['heatmap_topic']}; "
                f"band {self.band} Hz, window {self.window} frames at {self.fs:g} Hz; "
                f"restore on {p['restore_service']}"
            )

        def _now_s(self) -> float:
            return self.get_clock().now().nanoseconds * 1e-9

        def _config(self) -> RestoreConfig:
            p = self.params
            base = RestoreConfig.from_toml(p["config_file"]) if p["config_file"] else None
            changes = {
                "axis": p["axis"],
                "band": self.band,
                "window_frames": self.window,
                "roi": self.roi,
                "limits": self.limits,
                "settle_s": float(p["settle_s"]),
            }
            if base is None:
                return RestoreConfig(**changes)
            return base.replace(**changes)

        # -- live energy ---------------------------------------------------------------
        def _on_image(self, msg) -> None:
            try:
                frame = self.source.feed_msg(msg)
            except Exception as exc:
                self.get_logger().error(f"image dropped: {exc}", throttle_duration_sec=5.0)
                return
            with self._energy_lock:
                self.frames_in += 1
                try:
                    if self.energy is None or self.energy.shape != frame.shape:
                        self.energy = _stream(
                            frame.shape, self.fs, self.window, self.band, self.metric
                        )
                    self.energy.push(frame)
                    if not self.energy.ready:
                        return
                    heat = self.energy.heatmap
                except Exception as exc:
                    self.get_logger().error(f"energy: {exc}", throttle_duration_sec=5.0)
                    return
            e = _metric(heat, self.roi)
            self.heat_pub.publish(
                array_to_image(
                    heat,
                    Image(),
                    encoding=self.params["heatmap_encoding"],
                    stamp=msg.header.stamp,
                    frame_id=msg.header.frame_id,
                )
            )
            self.energy_pub.publish(Float64(data=e))

        # -- restoration ---------------------------------------------------------------
        def _on_restore(self, request, response):
            try:
                if not self.robot.is_connected:
                    self.robot.connect()
                if not self.vibrator.is_connected:
                    self.vibrator.connect()
                session = restore(
                    self.robot, self.source, self.vibrator, self.config, meta={"via": "ros"}
                )
            except Exception as exc:
                self.robot.stop()
                response.success = False
                response.message = f"error: {type(exc).__name__}: {exc}"
                self.get_logger().error(response.message)
                return response
            self.last_session = session
            response.success = session.status == "converged"
            response.message = f"{session.status}: {session.message}"
            self.get_logger().info(f"restore: {response.message}")
            return response

    return VibalignNode()


def _stream(shape, fs, window, band, metric):
    """The streaming energy of the node's ``metric`` parameter."""
    from ...energy import StreamingEnergy, StreamingVibrationEnergy

    if metric == "tracked":
        return StreamingVibrationEnergy(shape, fs=fs, window=window, band=band)
    taper = "hann" if metric == "tapered" else None
    return StreamingEnergy(shape, fs=fs, window=window, band=band, taper=taper)


def _metric(heat, roi) -> float:
    from ...energy import energy_metric

    e = energy_metric(heat, roi=roi)
    return float(e) if math.isfinite(e) else 0.0


def main(args: list[str] | None = None) -> None:
    """Run the node until Ctrl-C (``vibalign ros [--ros-args ...]``)."""
    rclpy = require_rclpy()
    from rclpy.executors import ExternalShutdownException

    from ._executor import create_executor

    rclpy.init(args=args)
    node = None
    try:
        node = create_node()
        executor = create_executor(num_threads=4)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.robot.stop()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


def connect_ros(*, parameter_overrides: dict[str, Any] | None = None, vibrator=None, args=None):
    """Start the node in a background executor and return ``(robot, source, vibrator, node)``.

    For :func:`vibalign.control.restore` outside the service (``vibalign restore --world
    ros``).  rclpy is initialised if it is not yet; the robot is connected (it waits for
    the first reached pose).
    """
    rclpy = require_rclpy()
    from ._executor import create_executor

    if not rclpy.ok():
        rclpy.init(args=args)
    node = create_node(parameter_overrides=parameter_overrides, vibrator=vibrator)
    executor = create_executor(num_threads=4)
    executor.add_node(node)
    threading.Thread(target=executor.spin, name="vibalign-ros", daemon=True).start()
    node.robot.connect()
    if not node.vibrator.is_connected:
        node.vibrator.connect()
    return node.robot, node.source, node.vibrator, node
