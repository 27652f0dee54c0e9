"""Fault test: 20 % mocap dropout (the fake mocap drops each pose with probability 0.2) on
maze_10 through the whole graph (`swarmdiff sim --mocap-dropout 0.2`) still gives zero
collisions, robot-robot and robot-obstacle, by `compute_metrics` on the recorded mocap poses
(linear between the poses that were sent)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.timeout(600)]

SCENARIO = Path(__file__).resolve().parents[2] / "params" / "scenarios" / "maze_10.yaml"
RATE = 0.5  # as tests/ros/test_sim.py
DROPOUT = 0.2


def test_mocap_dropout_keeps_robots_apart(tmp_path: Path, record_property) -> None:
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    proc = subprocess.run(
        [sys.executable, "-m", "swarmdiff_planner.cli", "sim", str(SCENARIO), "--rate", str(RATE),
         "--mocap-dropout", str(DROPOUT), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=540)
    path = tmp_path / "summary.json"
    assert path.is_file(), f"no summary; stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    summary = json.loads(path.read_text())
    assert not summary["failure"], proc.stdout
    assert summary["mocap_dropout"] == DROPOUT
    # The poses that reached the recorder: about 80 % of 100 Hz.
    assert summary["mocap_rate_hz_sim"] == pytest.approx(100.0 * (1 - DROPOUT), rel=0.05)
    record_property("arrived", summary["arrived"])
    record_property("min_robot_distance_m", summary["min_robot_distance_m"])
    record_property("min_obstacle_distance_m", summary["min_obstacle_distance_m"])
    assert summary["robot_robot_collisions"] == 0, proc.stdout
    assert summary["robot_obstacle_collisions"] == 0, proc.stdout
