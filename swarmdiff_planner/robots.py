"""Robot models: the physical limits every planner and controller reads from `params/robots/`.

A model file is plain YAML (not ros__parameters form, it is shared by several nodes):

    name: wheeltec_r550
    kind: ackermann            # or "point" (holonomic/unicycle simulation robot)
    radius: 0.25               # m, footprint circle radius
    wheelbase: 0.36            # m (ackermann only)
    max_speed: 1.0             # m/s
    max_accel: 1.0             # m/s^2
    max_steer: 0.5             # rad (ackermann only)
    max_steer_rate: 2.0        # rad/s (ackermann only)
    max_yaw_rate: 2.0          # rad/s (point only)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import yaml

from swarmdiff_planner.paths import ROBOTS_DIR


class RobotModelError(ValueError):
    """A robot model file is missing, malformed or physically impossible."""


@dataclass(frozen=True)
class RobotSpec:
    """Limits of one robot type. SI units: metres, seconds, radians."""

    name: str
    kind: str
    radius: float
    max_speed: float
    max_accel: float
    wheelbase: float = 0.0
    max_steer: float = 0.0
    max_steer_rate: float = 0.0
    max_yaw_rate: float = 0.0

    @property
    def min_turn_radius(self) -> float:
        """Smallest turning radius in metres (0 for a robot that turns in place)."""
        if self.kind != "ackermann":
            return 0.0
        return self.wheelbase / math.tan(self.max_steer)


_REQUIRED = {
    "point": ("radius", "max_speed", "max_accel", "max_yaw_rate"),
    "ackermann": ("radius", "max_speed", "max_accel", "wheelbase", "max_steer", "max_steer_rate"),
}


def robot_spec_from_dict(data: dict, name: str = "robot") -> RobotSpec:
    """Build and validate a RobotSpec; raises RobotModelError naming the bad field."""
    if not isinstance(data, dict):
        raise RobotModelError(f"{name}: expected a mapping of robot parameters")
    kind = data.get("kind")
    if kind not in _REQUIRED:
        raise RobotModelError(f"{name}: kind: must be one of {sorted(_REQUIRED)}, got {kind!r}")
    known = {f.name for f in fields(RobotSpec)}
    values: dict = {"name": str(data.get("name", name)), "kind": kind}
    for key, value in data.items():
        if key in ("name", "kind", "notes"):
            continue
        if key not in known:
            raise RobotModelError(f"{name}: {key}: unknown parameter")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise RobotModelError(f"{name}: {key}: must be a number, got {value!r}")
        values[key] = float(value)
    for key in _REQUIRED[kind]:
        if key not in values:
            raise RobotModelError(f"{name}: {key}: missing (required for kind {kind})")
        if not values[key] > 0.0:
            raise RobotModelError(f"{name}: {key}: must be positive, got {values[key]}")
    if kind == "ackermann" and values["max_steer"] >= math.pi / 2:
        raise RobotModelError(f"{name}: max_steer: must be below pi/2 rad")
    return RobotSpec(**values)


def load_robot_spec(model: str | Path) -> RobotSpec:
    """Load a robot model by name (`point`, `wheeltec_r550`: files in params/robots/) or path."""
    path = Path(model)
    if path.suffix not in (".yaml", ".yml"):
        path = ROBOTS_DIR / f"{model}.yaml"
    if not path.is_file():
        raise RobotModelError(f"robot model {model!r}: no such file {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise RobotModelError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
    return robot_spec_from_dict(data, name=path.stem)
