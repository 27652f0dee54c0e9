"""Topic names, types and QoS profiles of the ground station (design.md section 4): the one
place they are written down. Nodes, the recorder, the launcher and the tests take them from
here; `Qos.profile()` builds the rclpy profile (rclpy is imported only then).

Per-robot names are patterns with a `{robot}` field, e.g. `REFERENCE.name.format(robot="r1")`
or `REFERENCE.topic("r1")`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Qos:
    """A QoS profile without ROS: reliability "reliable" | "best_effort", durability
    "volatile" | "transient_local", history keep last `depth`."""

    reliability: str
    durability: str
    depth: int

    def profile(self, depth: int | None = None) -> Any:
        """The rclpy QoSProfile (optionally with another history depth)."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self.depth if depth is None else depth,
            reliability={"reliable": ReliabilityPolicy.RELIABLE,
                         "best_effort": ReliabilityPolicy.BEST_EFFORT}[self.reliability],
            durability={"volatile": DurabilityPolicy.VOLATILE,
                        "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}[self.durability])


SENSOR = Qos("best_effort", "volatile", 1)       # mocap poses: newest only, never wait
LATCHED = Qos("reliable", "transient_local", 1)  # map, goal, plan, e-stop: late joiners get it
LATEST = Qos("reliable", "volatile", 1)          # cmd_vel, swarm poses: the newest only
RELIABLE = Qos("reliable", "volatile", 10)       # markers, diagnostics, clock


@dataclass(frozen=True)
class Topic:
    """A topic of the table: name (may hold `{robot}`), ROS type `pkg/msg/Type`, QoS."""

    name: str
    type: str
    qos: Qos

    def topic(self, robot: str = "") -> str:
        """The concrete name (for per-robot topics, of `robot`)."""
        return self.name.format(robot=robot)

    @property
    def per_robot(self) -> bool:
        return "{robot}" in self.name

    def message_class(self) -> type:
        """The rclpy message class (imports the message package)."""
        return message_class(self.type)


MOCAP_POSE = Topic("/vrpn_mocap/{robot}/pose", "geometry_msgs/msg/PoseStamped", SENSOR)
MAP = Topic("/map", "nav_msgs/msg/OccupancyGrid", LATCHED)
GOAL = Topic("/swarm/goal", "geometry_msgs/msg/PoseArray", LATCHED)
GMM_TRAJECTORY = Topic("/swarm/gmm_trajectory", "sensor_msgs/msg/PointCloud2", LATCHED)
REFERENCE = Topic("/{robot}/reference", "nav_msgs/msg/Path", LATCHED)
CMD_VEL = Topic("/{robot}/cmd_vel", "geometry_msgs/msg/Twist", LATEST)
MARKERS = Topic("/swarm/markers", "visualization_msgs/msg/MarkerArray", RELIABLE)
ESTOP = Topic("/swarm/estop", "std_msgs/msg/Bool", LATCHED)
DIAGNOSTICS = Topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", RELIABLE)
CLOCK = Topic("/clock", "rosgraph_msgs/msg/Clock", RELIABLE)
SWARM_POSES = Topic("/swarm/poses", "geometry_msgs/msg/PoseArray", LATEST)

# The table of design.md section 4, plus the neighbour aggregate of its message-load note.
TOPICS = (MOCAP_POSE, MAP, GOAL, GMM_TRAJECTORY, REFERENCE, CMD_VEL, MARKERS, ESTOP,
          DIAGNOSTICS, CLOCK, SWARM_POSES)

PLAN_SERVICE = "/planner/plan"
PLAN_SERVICE_TYPE = "std_srvs/srv/Trigger"


def topic_names(robots: list[str], mocap_pattern: str = MOCAP_POSE.name) -> dict[str, Topic]:
    """Every concrete topic of the table for these robots -> its Topic."""
    out: dict[str, Topic] = {}
    for t in TOPICS:
        pattern = mocap_pattern if t is MOCAP_POSE else t.name
        for name in ([pattern.format(robot=r) for r in robots] if t.per_robot else [t.name]):
            out[name] = t
    return out


def message_class(type_name: str) -> type:
    """`pkg/msg/Type` (or `pkg/Type`, `pkg/srv/Type`) -> the rclpy class."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a ROS type name: {type_name!r}")
    module = importlib.import_module(f"{parts[0]}.{parts[1]}")
    return getattr(module, parts[2])
