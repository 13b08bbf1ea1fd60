"""The vibalign ROS 2 node with real rclpy publishers/subscribers on loopback."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from vibalign import Pose
from vibalign.energy import bandpass_energy, energy_metric, tapered_band_energy
from vibalign.hardware.ros import (
    array_to_image,
    create_node,
    image_to_array,
    msg_to_pose,
    pose_to_msg,
)


def wait_until(cond, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def node_params(prefix: str, **params):
    """The node's parameters with every topic and the service under ``prefix``."""
    topics = {
        "image_topic": "/image",
        "heatmap_topic": "/heatmap",
        "energy_topic": "/energy",
        "target_topic": "/probe_target",
        "reached_topic": "/probe_pose",
        "restore_service": "/restore",
    }
    return {**{k: prefix + v for k, v in topics.items()}, **params}


def stamp(t: float):
    from builtin_interfaces.msg import Time

    sec = math.floor(t)
    return Time(sec=sec, nanosec=round((t - sec) * 1e9) % 1_000_000_000)


# -- converters on the real message classes ----------------------------------------------
def _img(arr, encoding, *, bigendian=False, pad=0):
    a = np.asarray(arr)
    msg = Image()
    msg.height, msg.width = a.shape[:2]
    msg.encoding = encoding
    msg.is_bigendian = int(bigendian)
    row = a[0].tobytes()
    msg.step = len(row) + pad
    msg.data = b"".join(r.tobytes() + b"\x00" * pad for r in a)
    return msg


def test_image_encodings_convert(ros_context):
    rng = np.random.default_rng(0)
    g8 = rng.integers(0, 255, (5, 7), dtype=np.uint8)
    assert np.array_equal(image_to_array(_img(g8, "mono8", pad=3)), g8)
    g16 = rng.integers(0, 65535, (5, 7), dtype=np.uint16)
    assert np.array_equal(image_to_array(_img(g16.astype("<u2"), "mono16")), g16)
    out = image_to_array(_img(g16.astype(">u2"), "mono16", bigendian=True))
    assert np.array_equal(out, g16) and out.dtype.isnative
    rgb = rng.integers(0, 255, (5, 7, 3), dtype=np.uint8)
    grey = rgb.astype(float) @ [0.299, 0.587, 0.114]
    np.testing.assert_allclose(image_to_array(_img(rgb, "rgb8")), grey)
    np.testing.assert_allclose(image_to_array(_img(rgb[..., ::-1].copy(), "bgr8", pad=1)), grey)
    heat = rng.random((4, 6))
    back = image_to_array(array_to_image(heat, Image()))
    np.testing.assert_allclose(back, heat.astype(np.float32))
    from vibalign import InputError

    with pytest.raises(InputError, match="yuv422"):
        image_to_array(_img(g8, "yuv422"))


def test_pose_message_roundtrip(ros_context):
    p = Pose.from_rotvec([400.0, -100.0, 250.0], [10.0, 170.0, -5.0])
    msg = pose_to_msg(p, PoseStamped(), frame_id="base")
    assert msg.pose.position.x == pytest.approx(0.4) and msg.header.frame_id == "base"
    q = msg_to_pose(msg)
    np.testing.assert_allclose(q.position_mm, p.position_mm)
    np.testing.assert_allclose(q.rotation, p.rotation, atol=1e-12)


# -- live energy and heatmap topics --------------------------------------------------------
@pytest.mark.parametrize(("metric", "window", "n"), [("paper", 20, 32), ("tapered", 40, 52)])
def test_energy_and_heatmap_topics_carry_the_right_values(spinner, topic_prefix, metric, window, n):
    fs = 20.0
    energy = bandpass_energy if metric == "paper" else tapered_band_energy
    node = spinner.add(
        create_node(
            "vibalign_energy_test",
            parameter_overrides=node_params(
                topic_prefix,
                fs=fs,
                window=window,
                band=[1.5, 2.5],
                roi=[1, 2, 6, 5],
                image_reliable=True,
                metric=metric,
            ),
        )
    )
    peer = spinner.add(Node("frames_and_listener"))
    energies, heatmaps = [], []
    peer.create_subscription(
        Float64, topic_prefix + "/energy", lambda m: energies.append(m.data), 100
    )
    peer.create_subscription(Image, topic_prefix + "/heatmap", heatmaps.append, 100)
    pub = peer.create_publisher(Image, topic_prefix + "/image", 100)
    wait_until(
        lambda: (
            pub.get_subscription_count() > 0
            and node.energy_pub.get_subscription_count() > 0
            and node.heat_pub.get_subscription_count() > 0
        ),
        what="discovery",
    )
    rng = np.random.default_rng(3)
    t = np.arange(n) / fs
    frames = rng.integers(60, 80, (n, 10, 12)).astype(np.uint8)
    frames[:, :4, :] += (40 + 30 * np.sin(2 * np.pi * 2.0 * t))[:, None, None].astype(np.uint8)
    for k in range(n):
        msg = _img(frames[k], "mono8")
        msg.header.stamp = stamp(100.0 + t[k])
        pub.publish(msg)
        time.sleep(0.005)
    wait_until(lambda: len(energies) >= n - window + 1, what="energy messages")
    time.sleep(0.2)
    assert len(energies) == n - window + 1  # one per frame from the window-th on
    x = frames.astype(np.float64)
    expected = [
        energy_metric(energy(x[i - window + 1 : i + 1], fs=fs, band=(1.5, 2.5)), roi=(1, 2, 6, 5))
        for i in range(window - 1, n)
    ]
    np.testing.assert_allclose(energies, expected, rtol=1e-9)
    last = heatmaps[-1]
    assert (last.height, last.width, last.encoding) == (10, 12, "32FC1")
    np.testing.assert_allclose(
        image_to_array(last), energy(x[-window:], fs=fs, band=(1.5, 2.5)), rtol=1e-6
    )
    assert last.header.stamp.sec == 100 + (n - 1) // int(fs)  # the stamp of the frame it ends with


# -- restoration through the ROS robot adapter ----------------------------------------------
class SimRig:
    """A simulated robot bridge and scanner: a probe whose needle vibration amplitude
    falls off (Gaussian) with its elevation misalignment from the needle plane."""

    def __init__(self, node, prefix, *, offset_mm=3.0, sigma_mm=1.5, fs=20.0, seed=0):
        self.node, self.fs = node, fs
        self.offset_mm, self.sigma_mm = offset_mm, sigma_mm
        self.pose = Pose()
        self.targets = 0
        self.rng = np.random.default_rng(seed)
        self.lock = threading.Lock()
        self.img_pub = node.create_publisher(Image, prefix + "/image", 50)
        self.pose_pub = node.create_publisher(PoseStamped, prefix + "/probe_pose", 10)
        node.create_subscription(PoseStamped, prefix + "/probe_target", self._on_target, 10)
        node.create_timer(0.1, self._publish_pose)
        self._halt = threading.Event()
        self.thread = threading.Thread(target=self._frames, daemon=True)

    @property
    def misalignment(self):
        with self.lock:
            return self.offset_mm + float(self.pose.position_mm[1])

    def _on_target(self, msg):
        with self.lock:
            self.pose = msg_to_pose(msg)  # the arm gets there at once
            self.targets += 1
        self._publish_pose()

    def _publish_pose(self):
        with self.lock:
            pose = self.pose
        self.pose_pub.publish(pose_to_msg(pose, PoseStamped(), frame_id="base_link"))

    def _frames(self):
        # A scanner driver: images stamped on the ROS clock when captured, paced at four
        # times the simulated rate (the vibration's phase follows the frame count).
        k = 0
        mask = np.zeros((12, 12), bool)
        mask[:3] = True
        period = 1.0 / (4.0 * self.fs)
        next_t = time.monotonic()
        while not self._halt.is_set():
            t = k / self.fs
            captured = self.node.get_clock().now().to_msg()
            a = 400.0 * math.exp(-0.5 * (self.misalignment / self.sigma_mm) ** 2)
            img = 1000.0 + 3.0 * self.rng.standard_normal((12, 12))
            img[mask] += a * math.sin(2 * math.pi * 2.0 * t)
            msg = _img(img.astype("<u2"), "mono16")
            msg.header.stamp = captured
            self.img_pub.publish(msg)
            k += 1
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def start(self):
        self.thread.start()

    def stop(self):
        self._halt.set()
        self.thread.join(5)


def test_restore_service_converges_through_ros(spinner, topic_prefix):
    rig_node = spinner.add(Node("sim_rig"))
    rig = SimRig(rig_node, topic_prefix, offset_mm=3.0)
    node = spinner.add(
        create_node(
            "vibalign_restore_test",
            parameter_overrides=node_params(
                topic_prefix,
                image_reliable=True,  # no frame lost under CI load: a phase jump is noise
                fs=20.0,
                window=20,
                settle_s=0.05,
                move_timeout_s=5.0,
            ),
        )
    )
    client_node = spinner.add(Node("restore_client"))
    client = client_node.create_client(Trigger, topic_prefix + "/restore")
    rig.start()
    try:
        assert client.wait_for_service(timeout_sec=10.0)
        wait_until(lambda: node.source.frames_seen > 0, what="frames at the node")
        future = client.call_async(Trigger.Request())
        wait_until(future.done, timeout=120.0, what="the restore service")
        resp = future.result()
    finally:
        rig.stop()
    assert resp.success, resp.message
    assert resp.message.startswith("converged")
    assert abs(rig.misalignment) < 0.5
    assert rig.targets >= 2  # it really moved through the topics
    session = node.last_session
    assert session.status == "converged" and len(session) >= 3
    assert all(abs(a.command_sent) <= 2.0 + 1e-9 for a in session.acquisitions)
    # every window judged its frames' stamps (frames queued during a move were skipped)
    assert {a.frames.meta["stale_filter"] for a in session.acquisitions} == {"on"}


def test_restore_without_robot_bridge_fails_cleanly(spinner, topic_prefix):
    node = spinner.add(
        create_node(
            "vibalign_no_robot",
            parameter_overrides={
                "reached_topic": topic_prefix + "/nobody",
                "restore_service": topic_prefix + "/restore",
                "image_topic": topic_prefix + "/image",
            },
        )
    )
    node.robot.connect_timeout_s = 0.5
    client_node = spinner.add(Node("restore_client2"))
    client = client_node.create_client(Trigger, topic_prefix + "/restore")
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(Trigger.Request())
    wait_until(future.done, timeout=30.0, what="the restore service")
    resp = future.result()
    assert not resp.success and "no probe pose" in resp.message
    from vibalign.hardware import FrameSource, ProbeRobot, Vibrator

    assert isinstance(node.robot, ProbeRobot) and isinstance(node.source, FrameSource)
    assert isinstance(node.vibrator, Vibrator) and node.source.frame_shape == (0, 0)


# -- the command line starts the node ---------------------------------------------------
def test_vibalign_ros_command_runs_the_node(spinner, topic_prefix):
    exe = Path(sys.executable).with_name("vibalign")
    proc = subprocess.Popen(
        [
            str(exe), "ros", "--ros-args",
            "-p", f"image_topic:={topic_prefix}/image",
            "-p", f"energy_topic:={topic_prefix}/energy",
            "-p", "window:=20",
        ],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=dict(os.environ),
    )  # fmt: skip
    try:
        peer = spinner.add(Node("cli_peer"))
        got = []
        peer.create_subscription(
            Float64, topic_prefix + "/energy", lambda m: got.append(m.data), 10
        )
        pub = peer.create_publisher(Image, topic_prefix + "/image", 10)
        deadline = time.monotonic() + 60
        k = 0
        while not got and time.monotonic() < deadline and proc.poll() is None:
            frame = np.full((6, 6), 100 + int(50 * math.sin(2 * math.pi * 2 * k / 20)), np.uint8)
            pub.publish(_img(frame, "mono8"))
            k += 1
            time.sleep(0.02)
        assert got, f"no energy from the vibalign ros process (exit {proc.poll()})"
        assert all(math.isfinite(v) and v >= 0 for v in got)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert proc.returncode in (0, -signal.SIGINT), out.decode(errors="replace")[-2000:]


def test_connect_ros_devices_drive_restore(spinner, topic_prefix):
    from vibalign.control import RestoreConfig, restore
    from vibalign.hardware.ros import connect_ros

    rig_node = spinner.add(Node("sim_rig_b"))
    rig = SimRig(rig_node, topic_prefix, offset_mm=-2.5, seed=4)
    rig.start()
    try:
        robot, source, vib, node = None, None, None, None
        robot, source, vib, node = connect_ros(
            parameter_overrides=node_params(
                topic_prefix,
                window=20,
                image_reliable=True,
            )
        )
        session = restore(robot, source, vib, RestoreConfig(window_frames=20, settle_s=0.05))
    finally:
        rig.stop()
        if node is not None:
            node.executor.shutdown(timeout_sec=5)
            node.destroy_node()
    assert session.status == "converged", session.message
    assert abs(rig.misalignment) < 0.5
    lost = [a.frames.meta["frames_lost"] for a in session.acquisitions]
    assert all(x >= 0 for x in lost)
    assert {a.frames.meta["stale_filter"] for a in session.acquisitions} == {"on"}


def test_vibalign_ros_bad_parameter_is_one_line():
    exe = Path(sys.executable).with_name("vibalign")
    proc = subprocess.run(
        [str(exe), "ros", "--ros-args", "-p", "window:=8"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "no frequency bin inside band" in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("vibalign: error:")


class SimWorldRig:
    """The package's simulator behind ROS: a robot bridge node and a B-mode publisher."""

    def __init__(self, node, prefix, world):
        from vibalign.hardware._limits import move_between

        self.world, self.node = world, node
        self._move_between = move_between
        self.lock = threading.Lock()
        self.img_pub = node.create_publisher(Image, prefix + "/image", 50)
        self.pose_pub = node.create_publisher(PoseStamped, prefix + "/probe_pose", 10)
        node.create_subscription(PoseStamped, prefix + "/probe_target", self._on_target, 10)
        node.create_timer(0.1, self._publish_pose)
        self._halt = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._frames, daemon=True)

    def _on_target(self, msg):
        target = msg_to_pose(msg)
        with self.lock:
            robot = self.world.robot
            robot.move(self._move_between(robot.pose(), target))
        self._publish_pose()

    def _publish_pose(self):
        with self.lock:
            pose = self.world.robot.pose()
        self.pose_pub.publish(pose_to_msg(pose, PoseStamped(), frame_id="base_link"))

    def _frames(self):
        # Paced like a scanner (twice the simulated frame rate, in wall time): an unpaced
        # publisher floods the node's reliable image queue.
        period = 1.0 / (2.0 * float(self.world.source.fs))
        next_t = time.monotonic()
        try:
            while not self._halt.is_set():
                with self.lock:
                    captured = self.node.get_clock().now().to_msg()
                    batch = self.world.source.acquire(1)
                msg = _img(batch.frames[0], "mono8")
                msg.header.stamp = captured  # a scanner driver stamps on the ROS clock
                self.img_pub.publish(msg)
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
        except BaseException as exc:  # surfaced by stop(), not lost with the thread
            self.error = exc

    def start(self):
        self.thread.start()

    def stop(self):
        self._halt.set()
        self.thread.join(5)
        if self.error is not None:
            raise AssertionError(f"the rig's frame thread failed: {self.error!r}")


@pytest.mark.slow
def test_restore_with_the_simulator_behind_ros(spinner, topic_prefix):
    sim = pytest.importorskip("vibalign.sim")
    world = sim.SimWorld.create(seed=0, offset_mm=2.5, preset="small")
    rig = SimWorldRig(spinner.add(Node("simworld_rig")), topic_prefix, world)
    node = spinner.add(
        create_node(
            "vibalign_simworld",
            parameter_overrides=node_params(
                topic_prefix,
                fs=float(world.source.fs),
                image_reliable=True,
                window=30,
                settle_s=0.1,
            ),
        )
    )
    client = spinner.add(Node("simworld_client")).create_client(Trigger, topic_prefix + "/restore")
    rig.start()
    try:
        assert client.wait_for_service(timeout_sec=10.0)
        wait_until(lambda: node.source.frames_seen > 0, what="frames at the node")
        future = client.call_async(Trigger.Request())
        wait_until(future.done, timeout=180.0, what="the restore service")
        resp = future.result()
    finally:
        rig.stop()
    assert resp.success, resp.message
    # -0.112 mm in each of 3 runs once the executor stopped starving the rig's frame
    # thread (before: 0.1-1.6 mm, windows holding frames from two poses)
    assert abs(world.truth()["offset_mm"]) < 0.5, world.truth()
    assert {a.frames.meta["stale_filter"] for a in node.last_session.acquisitions} == {"on"}
