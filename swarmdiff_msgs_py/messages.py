"""Typed views of the suite's messages and their lossless conversion to standard ROS 2 messages.

Each view is a dataclass over numpy arrays with `to_msg()` and `from_msg(msg)` (and, for
the two published in bulk, `to_cdr()`: the serialized message); the ROS message modules
are imported only inside those, so this module imports without ROS.
Time is carried as integer nanoseconds (`stamp_ns`), exactly as `builtin_interfaces/Time`
holds it. What "lossless" means per view:

* `PoseView` (geometry_msgs/PoseStamped), `MapView` (nav_msgs/OccupancyGrid),
  `MarkerView` (visualization_msgs/Marker, the fields used), `DiagnosticsView`
  (diagnostic_msgs/DiagnosticArray): every field, bit for bit.
* `GmmTrajectoryView` (sensor_msgs/PointCloud2): values are float32 on the wire, so a view
  whose arrays hold float32-representable numbers comes back bit for bit, and a message
  decoded and encoded again is byte-identical.
* `ReferenceView` (nav_msgs/Path) and `SwarmPosesView` (geometry_msgs/PoseArray): planar
  poses; positions and stamps exactly, yaw through its quaternion (to ~1e-16 rad), z and
  roll/pitch are zero by contract.
"""

from __future__ import annotations

import array
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmdiff_msgs_py import cdr

NS_PER_S = 1_000_000_000
WORLD_FRAME = "world"

# ---------------------------------------------------------------------------- time, angles


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (or anything with sec, nanosec) -> int nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Any:
    """int nanoseconds (>= 0) -> builtin_interfaces/Time."""
    from builtin_interfaces.msg import Time

    sec, nanosec = divmod(int(ns), NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def yaw_to_quaternion(yaw: np.ndarray | float) -> np.ndarray:
    """(..., 4) quaternions `[x, y, z, w]` of rotations by yaw [rad] about z (NaN stays NaN)."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quaternion_to_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw [rad] of quaternions (..., 4) `[x, y, z, w]` (ZYX convention, any norm); NaN for
    a quaternion of norm below 1e-6, which is no rotation at all (a zeroed message)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    yaw = np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)
    return np.where(np.einsum("...i,...i->...", q, q) < 1e-12, np.nan, yaw)


def headings(positions: np.ndarray) -> np.ndarray:
    """(H,) yaw [rad] along a path (H, 2): the direction of the latest motion (through
    pauses and at the end), the first motion's direction before it; 0 if it never moves."""
    positions = np.asarray(positions, dtype=np.float64)
    d = np.diff(positions, axis=0)
    moving = np.linalg.norm(d, axis=1) > 1e-9
    if not moving.any():
        return np.zeros(len(positions))
    idx = np.maximum.accumulate(np.where(moving, np.arange(len(d)), -1))
    idx[idx < 0] = np.argmax(moving)
    yaw = np.arctan2(d[idx, 1], d[idx, 0])
    return np.append(yaw, yaw[-1])


def _header(stamp_ns: int, frame_id: str) -> Any:
    from std_msgs.msg import Header

    return Header(stamp=ns_to_stamp(stamp_ns), frame_id=frame_id)


# ---------------------------------------------------------------------------- poses


@dataclass(eq=False)
class PoseView:
    """geometry_msgs/PoseStamped, e.g. one robot's mocap pose.

    position (3,) metres, orientation (4,) quaternion `[x, y, z, w]`, both float64.
    """

    stamp_ns: int
    frame_id: str
    position: np.ndarray
    orientation: np.ndarray

    @classmethod
    def planar(cls, stamp_ns: int, x: float, y: float, yaw: float,
               frame_id: str = WORLD_FRAME) -> PoseView:
        """A pose on the ground plane (z = 0) heading `yaw` [rad]."""
        return cls(stamp_ns, frame_id, np.array([x, y, 0.0]), yaw_to_quaternion(yaw))

    @property
    def yaw(self) -> float:
        """Heading about z [rad]."""
        return float(quaternion_to_yaw(self.orientation))

    @property
    def pose2d(self) -> np.ndarray:
        """(3,) `[x, y, yaw]` (metres, rad)."""
        return np.array([self.position[0], self.position[1], self.yaw])

    def to_msg(self) -> Any:
        from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion

        x, y, z = (float(v) for v in self.position)
        qx, qy, qz, qw = (float(v) for v in self.orientation)
        return PoseStamped(header=_header(self.stamp_ns, self.frame_id), pose=Pose(
            position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)))

    @classmethod
    def from_msg(cls, msg: Any) -> PoseView:
        p, q = msg.pose.position, msg.pose.orientation
        return cls(stamp_to_ns(msg.header.stamp), msg.header.frame_id,
                   np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


@dataclass(eq=False)
class SwarmPosesView:
    """geometry_msgs/PoseArray of planar poses: `/swarm/poses` (robots in the order of the
    `robots` parameter, a NaN row for a robot without a fresh pose) and `/swarm/goal`
    (goal points; yaw unused, 0).

    poses: (N, 3) float64 `[x, y, yaw]` (metres, rad).
    """

    stamp_ns: int
    frame_id: str
    poses: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        """(N, 2) metres."""
        return self.poses[:, :2]

    def to_msg(self) -> Any:
        from geometry_msgs.msg import Point, Pose, PoseArray, Quaternion

        quats = yaw_to_quaternion(self.poses[:, 2]).tolist()
        return PoseArray(header=_header(self.stamp_ns, self.frame_id), poses=[
            Pose(position=Point(x=x, y=y, z=0.0),
                 orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            for (x, y, _), q in zip(self.poses.tolist(), quats, strict=True)])

    def to_cdr(self) -> bytes:
        """The serialized message of `to_msg()`, for `Publisher.publish` (`cdr.py`)."""
        return cdr.pose_array(self.stamp_ns, self.frame_id, self.poses[:, :2],
                              yaw_to_quaternion(self.poses[:, 2]))

    @classmethod
    def from_cdr(cls, data: bytes) -> SwarmPosesView:
        """The view of a serialized PoseArray (a `raw=True` subscription's bytes), read
        without building the message (`cdr.py`); ValueError if malformed."""
        stamp_ns, frame_id, positions, quats = cdr.read_pose_array(data)
        return cls(stamp_ns, frame_id, np.column_stack([positions, quaternion_to_yaw(quats)]))

    @classmethod
    def from_msg(cls, msg: Any) -> SwarmPosesView:
        rows = [(p.position.x, p.position.y, p.orientation.x, p.orientation.y, p.orientation.z,
                 p.orientation.w) for p in msg.poses]
        data = np.array(rows, dtype=np.float64).reshape(-1, 6)
        poses = np.column_stack([data[:, :2], quaternion_to_yaw(data[:, 2:])])
        return cls(stamp_to_ns(msg.header.stamp), msg.header.frame_id, poses)


# ---------------------------------------------------------------------------- reference


@dataclass(eq=False)
class ReferenceView:
    """nav_msgs/Path: one robot's reference trajectory, each pose stamped with the absolute
    time it is to be reached.

    stamp_ns: when the plan was made (header). stamps_ns: (H,) int64 absolute times, strictly
    increasing. positions: (H, 2) metres. yaw: (H,) heading along the path [rad].
    """

    stamp_ns: int
    frame_id: str
    stamps_ns: np.ndarray
    positions: np.ndarray
    yaw: np.ndarray

    @classmethod
    def from_times(cls, stamp_ns: int, start_ns: int, times: np.ndarray, positions: np.ndarray,
                   frame_id: str = WORLD_FRAME) -> ReferenceView:
        """Reference starting at `start_ns` with times (H,) seconds from it; yaw from the path."""
        stamps = start_ns + np.round(np.asarray(times, dtype=np.float64) * NS_PER_S).astype(
            np.int64)
        positions = np.asarray(positions, dtype=np.float64)
        return cls(stamp_ns, frame_id, stamps, positions, headings(positions))

    def times_from(self, origin_ns: int) -> np.ndarray:
        """(H,) seconds of each pose after `origin_ns` (float64)."""
        return (self.stamps_ns - origin_ns).astype(np.float64) / NS_PER_S

    def to_msg(self) -> Any:
        from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
        from nav_msgs.msg import Path

        quats = yaw_to_quaternion(self.yaw).tolist()
        poses = [
            PoseStamped(header=_header(ns, self.frame_id), pose=Pose(
                position=Point(x=x, y=y, z=0.0),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))
            for ns, (x, y), q in zip(self.stamps_ns.tolist(), self.positions.tolist(), quats,
                                     strict=True)
        ]
        return Path(header=_header(self.stamp_ns, self.frame_id), poses=poses)

    def to_cdr(self) -> bytes:
        """The serialized message of `to_msg()`, for `Publisher.publish` (without building
        the message: `cdr.py`)."""
        return cdr.path(self.stamp_ns, self.frame_id, self.stamps_ns, self.positions,
                        yaw_to_quaternion(self.yaw))

    @classmethod
    def from_cdr(cls, data: bytes) -> ReferenceView:
        """The view of a serialized Path (a `raw=True` subscription's bytes), read without
        building the message (`cdr.py`); ValueError if malformed."""
        stamp_ns, frame_id, stamps, positions, quats = cdr.read_path(data)
        return cls(stamp_ns, frame_id, stamps, positions, quaternion_to_yaw(quats))

    @classmethod
    def from_msg(cls, msg: Any) -> ReferenceView:
        rows = [(p.pose.position.x, p.pose.position.y, p.pose.orientation.x,
                 p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w)
                for p in msg.poses]
        data = np.array(rows, dtype=np.float64).reshape(-1, 6)
        stamps = np.array([stamp_to_ns(p.header.stamp) for p in msg.poses], dtype=np.int64)
        return cls(stamp_to_ns(msg.header.stamp), msg.header.frame_id, stamps, data[:, :2],
                   quaternion_to_yaw(data[:, 2:]))


# ---------------------------------------------------------------------------- GMM trajectory

# One PointCloud2 row per (trajectory, step); design.md section 4.
GMM_FIELDS = (("traj", np.uint32), ("step", np.uint32), ("t", np.float32),
              ("weight", np.float32), ("x", np.float32), ("y", np.float32),
              ("sigma_x", np.float32), ("sigma_y", np.float32), ("rho", np.float32))
GMM_DTYPE = np.dtype([(name, np.dtype(t).newbyteorder("<")) for name, t in GMM_FIELDS])
_POINTFIELD_TYPE = {np.dtype(np.uint32): 6, np.dtype(np.float32): 7}  # PointField.UINT32/FLOAT32


@dataclass(eq=False)
class GmmTrajectoryView:
    """sensor_msgs/PointCloud2 on `/swarm/gmm_trajectory`.

    stamp_ns: the plan's start (header). states: (P, H, 5) `[x, y, sigma_x, sigma_y, rho]`
    (metres). weights: (P,) mixture weights. times: (H,) seconds from stamp_ns.
    """

    stamp_ns: int
    frame_id: str
    states: np.ndarray
    weights: np.ndarray
    times: np.ndarray

    def to_msg(self) -> Any:
        from sensor_msgs.msg import PointCloud2, PointField

        p, h = self.states.shape[:2]
        rows = np.empty(p * h, dtype=GMM_DTYPE)
        rows["traj"] = np.repeat(np.arange(p), h)
        rows["step"] = np.tile(np.arange(h), p)
        rows["t"] = np.tile(self.times, p)
        rows["weight"] = np.repeat(self.weights, h)
        for k, name in enumerate(("x", "y", "sigma_x", "sigma_y", "rho")):
            rows[name] = self.states[:, :, k].ravel()
        fields = [PointField(name=name, offset=GMM_DTYPE.fields[name][1],
                             datatype=_POINTFIELD_TYPE[GMM_DTYPE.fields[name][0].newbyteorder("=")],
                             count=1) for name, _ in GMM_FIELDS]
        return PointCloud2(
            header=_header(self.stamp_ns, self.frame_id), height=1, width=p * h,
            fields=fields, is_bigendian=False, point_step=GMM_DTYPE.itemsize,
            row_step=GMM_DTYPE.itemsize * p * h, data=rows.tobytes(), is_dense=True)

    @classmethod
    def from_msg(cls, msg: Any) -> GmmTrajectoryView:
        """Decode; raises ValueError if a field is missing or of another type, or the
        (traj, step) grid is incomplete or has a cell twice."""
        names = {f.name: (f.offset, f.datatype) for f in msg.fields}
        for name, t in GMM_FIELDS:
            if name not in names:
                raise ValueError(f"gmm_trajectory: PointCloud2 has no field {name!r}")
            if names[name][1] != _POINTFIELD_TYPE[np.dtype(t).newbyteorder("=")]:
                raise ValueError(f"gmm_trajectory: field {name!r} has PointField datatype "
                                 f"{names[name][1]}, expected {np.dtype(t).name}")
        if msg.height > 1 and msg.row_step != msg.point_step * msg.width:
            raise ValueError("gmm_trajectory: padded rows (row_step) are not supported")
        dtype = np.dtype({
            "names": [n for n, _ in GMM_FIELDS],
            "formats": [np.dtype(t).newbyteorder(">" if msg.is_bigendian else "<")
                        for _, t in GMM_FIELDS],
            "offsets": [names[n][0] for n, _ in GMM_FIELDS],
            "itemsize": msg.point_step,
        })
        rows = np.frombuffer(bytes(msg.data), dtype=dtype, count=msg.width * msg.height)
        if len(rows) == 0:
            return cls(stamp_to_ns(msg.header.stamp), msg.header.frame_id,
                       np.zeros((0, 0, 5)), np.zeros(0), np.zeros(0))
        p, h = int(rows["traj"].max()) + 1, int(rows["step"].max()) + 1
        ti, si = rows["traj"].astype(np.intp), rows["step"].astype(np.intp)
        if len(rows) != p * h or len(np.unique(ti * h + si)) != p * h:
            raise ValueError(f"gmm_trajectory: {len(rows)} rows do not fill {p} x {h} "
                             "(traj, step) cells once each")
        states = np.full((p, h, 5), np.nan)
        for k, name in enumerate(("x", "y", "sigma_x", "sigma_y", "rho")):
            states[ti, si, k] = rows[name]
        weights = np.zeros(p)
        weights[ti] = rows["weight"]
        times = np.zeros(h)
        times[si] = rows["t"]
        return cls(stamp_to_ns(msg.header.stamp), msg.header.frame_id, states, weights, times)


# ---------------------------------------------------------------------------- map


@dataclass(eq=False)
class OccupancyGrid:
    """The `nav_msgs/OccupancyGrid` layout without ROS.

    `data` is (height * width,) int8, row-major, row 0 at the origin (the lowest y), so
    cell `(row, col)` is `data[row * width + col]`; 0 free, 100 occupied, -1 unknown.
    `resolution` in metres per cell; the origin is the corner of cell (0, 0) in metres, yaw
    in radians.
    """

    resolution: float
    width: int
    height: int
    data: np.ndarray
    origin_x: float = 0.0
    origin_y: float = 0.0
    origin_yaw: float = 0.0


@dataclass(eq=False)
class MapView(OccupancyGrid):
    """nav_msgs/OccupancyGrid: the `OccupancyGrid` layout (which
    `World.from_occupancy_grid` reads) with the header's stamp and frame. resolution is
    float32 on the wire.
    """

    stamp_ns: int = 0
    frame_id: str = WORLD_FRAME

    @classmethod
    def from_grid(cls, grid: Any, stamp_ns: int = 0, frame_id: str = WORLD_FRAME) -> MapView:
        """From any object with the OccupancyGrid fields (e.g. `World.to_occupancy_grid()`)."""
        return cls(float(np.float32(grid.resolution)), int(grid.width), int(grid.height),
                   np.asarray(grid.data, dtype=np.int8), float(grid.origin_x),
                   float(grid.origin_y), float(grid.origin_yaw), stamp_ns, frame_id)

    def occupied_rectangles(self, threshold: int = 50) -> list[np.ndarray]:
        """Cells that are occupied (>= threshold) or unknown, as few axis-aligned rectangles
        (each (4, 2) corner vertices in metres, whole cells): runs of cells along each row,
        merged with identical runs of the rows above. Unrotated maps only."""
        if self.origin_yaw != 0.0:
            raise ValueError(f"rotated maps are not supported (origin yaw {self.origin_yaw})")
        grid = np.asarray(self.data).reshape(self.height, self.width)
        blocked = (grid >= threshold) | (grid < 0)
        edges = np.diff(np.pad(blocked, ((0, 0), (1, 1))).astype(np.int8), axis=1)
        open_runs: dict[tuple[int, int], int] = {}  # (first col, end col) -> first row
        boxes: list[tuple[int, int, int, int]] = []
        for row in range(self.height + 1):
            runs = set()
            if row < self.height:
                starts, ends = np.flatnonzero(edges[row] == 1), np.flatnonzero(edges[row] == -1)
                runs = set(zip(starts.tolist(), ends.tolist(), strict=True))
            for run in [r for r in open_runs if r not in runs]:
                boxes.append((open_runs.pop(run), row, *run))
            for run in runs - open_runs.keys():
                open_runs[run] = row
        res, x0, y0 = self.resolution, self.origin_x, self.origin_y
        return [np.array([[x0 + c0 * res, y0 + r0 * res], [x0 + c1 * res, y0 + r0 * res],
                          [x0 + c1 * res, y0 + r1 * res], [x0 + c0 * res, y0 + r1 * res]])
                for r0, r1, c0, c1 in boxes]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) metres covered by the grid."""
        return (self.origin_x, self.origin_x + self.width * self.resolution,
                self.origin_y, self.origin_y + self.height * self.resolution)

    def to_msg(self) -> Any:
        from geometry_msgs.msg import Point, Pose, Quaternion
        from nav_msgs.msg import MapMetaData
        from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg

        q = yaw_to_quaternion(self.origin_yaw).tolist()
        data = array.array("b")
        data.frombytes(np.ascontiguousarray(self.data, dtype=np.int8).tobytes())
        info = MapMetaData(
            map_load_time=ns_to_stamp(self.stamp_ns), resolution=float(self.resolution),
            width=self.width, height=self.height,
            origin=Pose(position=Point(x=float(self.origin_x), y=float(self.origin_y), z=0.0),
                        orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))
        return OccupancyGridMsg(header=_header(self.stamp_ns, self.frame_id), info=info,
                                data=data)

    @classmethod
    def from_msg(cls, msg: Any) -> MapView:
        info = msg.info
        o = info.origin.orientation
        data = np.frombuffer(bytes(msg.data), dtype=np.int8).copy()
        if len(data) != info.width * info.height:
            raise ValueError(f"map: {len(data)} cells for {info.width} x {info.height}")
        if not (np.isfinite(info.resolution) and info.resolution > 0.0):
            raise ValueError(f"map: resolution {info.resolution} m, must be positive")
        if not np.isfinite([info.origin.position.x, info.origin.position.y]).all():
            raise ValueError("map: non-finite origin")
        yaw = float(quaternion_to_yaw(np.array([o.x, o.y, o.z, o.w])))
        if not np.isfinite(yaw):
            raise ValueError("map: the origin's orientation is not a rotation")
        return cls(float(info.resolution), int(info.width), int(info.height), data,
                   float(info.origin.position.x), float(info.origin.position.y), yaw,
                   stamp_to_ns(msg.header.stamp), msg.header.frame_id)


# ---------------------------------------------------------------------------- markers

MARKER_TYPES = {"line_strip": 4, "line_list": 5, "sphere_list": 7, "points": 8}
MARKER_ACTIONS = {"add": 0, "delete": 2, "deleteall": 3}


@dataclass(eq=False)
class MarkerView:
    """One visualization_msgs/Marker of the kinds the planner draws (identity pose).

    kind: a key of MARKER_TYPES; action: a key of MARKER_ACTIONS. points: (K, 3) metres.
    scale: (3,) metres (line width in x for lines). color: (4,) RGBA in [0, 1] (float32).
    """

    ns: str
    id: int
    kind: str
    points: np.ndarray
    scale: np.ndarray
    color: np.ndarray
    action: str = "add"
    stamp_ns: int = 0
    frame_id: str = WORLD_FRAME

    @classmethod
    def delete_all(cls, stamp_ns: int = 0, frame_id: str = WORLD_FRAME) -> MarkerView:
        """The marker that clears everything drawn before (first in a MarkerArray)."""
        return cls("", 0, "points", np.zeros((0, 3)), np.zeros(3), np.zeros(4), "deleteall",
                   stamp_ns, frame_id)

    def to_msg(self) -> Any:
        from geometry_msgs.msg import Point, Pose, Quaternion, Vector3
        from std_msgs.msg import ColorRGBA
        from visualization_msgs.msg import Marker

        r, g, b, a = (float(v) for v in self.color)
        sx, sy, sz = (float(v) for v in self.scale)
        return Marker(
            header=_header(self.stamp_ns, self.frame_id), ns=self.ns, id=int(self.id),
            type=MARKER_TYPES[self.kind], action=MARKER_ACTIONS[self.action],
            pose=Pose(orientation=Quaternion(w=1.0)), scale=Vector3(x=sx, y=sy, z=sz),
            color=ColorRGBA(r=r, g=g, b=b, a=a),
            points=[Point(x=x, y=y, z=z) for x, y, z in self.points.tolist()])

    @classmethod
    def from_msg(cls, msg: Any) -> MarkerView:
        kinds = {v: k for k, v in MARKER_TYPES.items()}
        actions = {v: k for k, v in MARKER_ACTIONS.items()}
        if msg.type not in kinds or msg.action not in actions:
            raise ValueError(f"marker {msg.ns}/{msg.id}: type {msg.type} action {msg.action} "
                             "is not one the planner draws")
        pts = np.array([(p.x, p.y, p.z) for p in msg.points], dtype=np.float64).reshape(-1, 3)
        c = msg.color
        return cls(msg.ns, msg.id, kinds[msg.type], pts,
                   np.array([msg.scale.x, msg.scale.y, msg.scale.z]),
                   np.array([c.r, c.g, c.b, c.a], dtype=np.float32).astype(np.float64),
                   actions[msg.action], stamp_to_ns(msg.header.stamp), msg.header.frame_id)


def markers_to_msg(markers: list[MarkerView]) -> Any:
    """visualization_msgs/MarkerArray of the views, in order."""
    from visualization_msgs.msg import MarkerArray

    return MarkerArray(markers=[m.to_msg() for m in markers])


def markers_from_msg(msg: Any) -> list[MarkerView]:
    """The views of a visualization_msgs/MarkerArray."""
    return [MarkerView.from_msg(m) for m in msg.markers]


# ---------------------------------------------------------------------------- diagnostics

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = ("OK", "WARN", "ERROR", "STALE")


@dataclass(eq=False)
class DiagnosticStatusView:
    """diagnostic_msgs/DiagnosticStatus. level: OK, WARN, ERROR or STALE (0..3)."""

    level: int
    name: str
    message: str
    hardware_id: str = ""
    values: dict[str, str] = field(default_factory=dict)

    def to_msg(self) -> Any:
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        return DiagnosticStatus(
            level=bytes([self.level]), name=self.name, message=self.message,
            hardware_id=self.hardware_id,
            values=[KeyValue(key=k, value=str(v)) for k, v in self.values.items()])

    @classmethod
    def from_msg(cls, msg: Any) -> DiagnosticStatusView:
        level = msg.level[0] if isinstance(msg.level, (bytes, bytearray)) else int(msg.level)
        return cls(level, msg.name, msg.message, msg.hardware_id,
                   {kv.key: kv.value for kv in msg.values})


@dataclass(eq=False)
class DiagnosticsView:
    """diagnostic_msgs/DiagnosticArray on `/diagnostics`."""

    stamp_ns: int
    statuses: list[DiagnosticStatusView]
    frame_id: str = ""

    def to_msg(self) -> Any:
        from diagnostic_msgs.msg import DiagnosticArray

        return DiagnosticArray(header=_header(self.stamp_ns, self.frame_id),
                               status=[s.to_msg() for s in self.statuses])

    @classmethod
    def from_msg(cls, msg: Any) -> DiagnosticsView:
        return cls(stamp_to_ns(msg.header.stamp),
                   [DiagnosticStatusView.from_msg(s) for s in msg.status], msg.header.frame_id)


# ---------------------------------------------------------------------------- small messages


def twist_to_msg(v: float, w: float) -> Any:
    """geometry_msgs/Twist as the Wheeltec driver takes it: linear.x [m/s], angular.z [rad/s]."""
    from geometry_msgs.msg import Twist, Vector3

    return Twist(linear=Vector3(x=float(v)), angular=Vector3(z=float(w)))


def twist_from_msg(msg: Any) -> tuple[float, float]:
    """(v [m/s], w [rad/s]) of a geometry_msgs/Twist."""
    return float(msg.linear.x), float(msg.angular.z)


def clock_to_msg(ns: int) -> Any:
    """rosgraph_msgs/Clock at `ns` nanoseconds."""
    from rosgraph_msgs.msg import Clock

    return Clock(clock=ns_to_stamp(ns))
