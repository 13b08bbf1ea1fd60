"""ROS 2 test set-up: loopback-only discovery, one rclpy context, a spinning executor.

Run by ``.ci/ros_tests.sh`` in the separate ``.venv-ros`` environment; never collected
by the core suite (``testpaths = ["tests"]``).
"""

from __future__ import annotations

import os
import random
import sys
import threading
import warnings
from pathlib import Path

import pytest

# before rclpy starts: this machine only, and a domain of our own
os.environ.setdefault("ROS_LOCALHOST_ONLY", "1")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 100)))

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

rclpy = pytest.importorskip("rclpy")

# The ROS Python packages import modules that warn at import (lark imports the
# deprecated sre_parse); with filterwarnings=error, import them once here, quietly.
with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    for _mod in ("lark", "rosidl_generator_py", "rosidl_parser.parser"):
        try:
            __import__(_mod)
        except ImportError:
            pass

from vibalign.hardware.ros import create_executor  # noqa: E402


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.ros)


@pytest.fixture(scope="session")
def ros_context():
    rclpy.init()
    yield
    rclpy.shutdown()


class Spinner:
    """Spins nodes in a background multi-threaded executor (the one ``vibalign ros`` uses)."""

    def __init__(self):
        self.executor = create_executor(num_threads=6)
        self.nodes = []
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self._stop = threading.Event()
        self.thread.start()

    def _spin(self):
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def close(self):
        self._stop.set()
        self.thread.join(5)
        # let callbacks in flight finish before their nodes go away
        for n in self.nodes:
            self.executor.remove_node(n)
        self.executor.shutdown(timeout_sec=5)
        for n in self.nodes:
            n.destroy_node()


@pytest.fixture
def spinner(ros_context):
    s = Spinner()
    yield s
    s.close()


@pytest.fixture
def topic_prefix(request):
    """A topic namespace of the test's own, so tests never hear each other."""
    return "/t_" + request.node.name.replace("[", "_").replace("]", "").replace("-", "_")
