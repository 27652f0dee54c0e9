#!/usr/bin/env bash
# Regenerates bags/maze_10_sim.mcap: one `swarmdiff sim` of maze_10 (fake mocap, planner,
# ten controllers, recorder; simulated time at half real time). Run from the repository root:
#   bags/regenerate.sh            # then check the size (<= 5 MB) and run tests/ros/test_replay.py
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
"$PY" -m swarmdiff_planner.cli sim params/scenarios/maze_10.yaml --rate 0.5 \
    --record bags/maze_10_sim.mcap --out out/bags/maze_10 || true  # arrivals do not matter here
ls -l bags/maze_10_sim.mcap
