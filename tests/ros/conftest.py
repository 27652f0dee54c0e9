"""ROS 2 tests: their own DDS domain per run, localhost discovery, one rclpy context.

Skipped with a reason where rclpy is not importable (no ROS 2 Jazzy: neither the `ros` extra
nor a sourced system ROS).
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections.abc import Callable, Iterator

import pytest

# Before any rclpy context exists, and inherited by every node a test starts.
os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def _wait_until(condition: Callable[[], bool], timeout: float, poll: float = 0.01) -> bool:
    """Poll `condition` until it holds (True) or `timeout` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll)
    return condition()


@pytest.fixture(scope="session")
def wait_until() -> Callable[[Callable[[], bool], float], bool]:
    """`wait_until(condition, timeout_s)`: wait on a condition, never on a fixed sleep."""
    return _wait_until


@pytest.fixture(scope="session")
def rclpy_context() -> Iterator[object]:
    """rclpy initialised once; a single-threaded executor (the nodes' own) spinning in a
    background thread. rclpy's MultiThreadedExecutor busy-waits while a mutually exclusive
    group runs a callback and so starves timers (ros2/rclpy#1223)."""
    rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    executor = SingleThreadedExecutor()
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield executor
    executor.shutdown(timeout_sec=2.0)
    rclpy.try_shutdown()
    thread.join(timeout=2.0)
