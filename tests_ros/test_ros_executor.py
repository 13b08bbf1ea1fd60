"""create_executor: each callback goes to the thread pool once (no resubmission spin)."""

from __future__ import annotations

import threading
import time

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node

from vibalign.hardware.ros import create_executor


def test_queued_callbacks_are_submitted_once_and_all_run(ros_context):
    executor = create_executor(num_threads=2)
    submitted = []
    real_submit = executor._executor.submit

    def counting_submit(fn, *args, **kwargs):
        submitted.append(fn)
        return real_submit(fn, *args, **kwargs)

    executor._executor.submit = counting_submit
    node = Node("executor_probe")
    ran = {"slow": 0, "fast": 0}

    def slow():  # keeps a pool thread busy, as a restoration does
        ran["slow"] += 1
        time.sleep(0.05)

    def fast():
        ran["fast"] += 1

    node.create_timer(0.02, slow, callback_group=MutuallyExclusiveCallbackGroup())
    node.create_timer(0.005, fast, callback_group=MutuallyExclusiveCallbackGroup())
    executor.add_node(node)
    halt = threading.Event()

    def spin():
        while not halt.is_set():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    time.sleep(1.0)
    halt.set()
    thread.join(5)
    executor.shutdown(timeout_sec=5)
    node.destroy_node()
    assert ran["slow"] >= 5 and ran["fast"] >= 20, ran
    # each submission is one run (rclpy 9's own executor submits queued ones again and again)
    assert len(submitted) <= sum(ran.values()) + 2, (len(submitted), ran)
