"""swarmdiff_msgs_py: views <-> standard messages, topic table, MCAP schema text.

The conversions need the ROS message packages (skipped without them); the rest is ROS-free.
"""

from __future__ import annotations

import copy
import subprocess
import sys

import numpy as np
import pytest

from swarmdiff_msgs_py import messages as m
from swarmdiff_msgs_py import schema, topics


def test_package_imports_without_ros() -> None:
    code = ("import sys; sys.modules['rclpy'] = None; sys.modules['geometry_msgs'] = None\n"
            "import swarmdiff_msgs_py.messages, swarmdiff_msgs_py.topics, "
            "swarmdiff_msgs_py.schema, swarmdiff_planner.ros_cli, swarmdiff_planner.launcher, "
            "swarmdiff_planner.recording")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_yaw_quaternion_round_trip_and_headings() -> None:
    yaw = np.linspace(-3.1, 3.1, 41)
    assert np.allclose(m.quaternion_to_yaw(m.yaw_to_quaternion(yaw)), yaw, atol=1e-15)
    path = np.array([[0, 0], [0, 0], [1, 0], [1, 1], [1, 1]], dtype=float)
    assert np.allclose(m.headings(path), [0, 0, np.pi / 2, np.pi / 2, np.pi / 2])
    assert np.allclose(m.headings(np.zeros((3, 2))), 0.0)
    # A zeroed quaternion is no rotation: its yaw is NaN (a controller stops on it).
    assert np.isnan(m.quaternion_to_yaw(np.zeros(4)))
    assert m.quaternion_to_yaw(np.array([0.0, 0.0, 0.0, 2.0])) == 0.0  # any other norm


def test_map_occupied_rectangles() -> None:
    data = np.zeros((4, 5), dtype=np.int8)
    data[1:3, 1:4] = 100  # one 3 x 2 block
    data[3, 0] = -1       # unknown counts as occupied
    grid = m.MapView(0.5, 5, 4, data.ravel(), origin_x=-1.0, origin_y=2.0)
    boxes = sorted(grid.occupied_rectangles(), key=lambda b: b[0, 1])
    assert len(boxes) == 2
    assert np.allclose(boxes[0], [[-0.5, 2.5], [1.0, 2.5], [1.0, 3.5], [-0.5, 3.5]])
    assert np.allclose(boxes[1], [[-1.0, 3.5], [-0.5, 3.5], [-0.5, 4.0], [-1.0, 4.0]])
    assert grid.bounds == (-1.0, 1.5, 2.0, 4.0)


def test_topic_table_matches_design() -> None:
    names = topics.topic_names(["r1", "r2"])
    assert names["/vrpn_mocap/r1/pose"].qos == topics.SENSOR
    assert names["/r2/reference"].type == "nav_msgs/msg/Path"
    assert names["/swarm/estop"].qos.durability == "transient_local"
    assert {"/map", "/swarm/goal", "/swarm/gmm_trajectory", "/swarm/markers", "/diagnostics",
            "/clock", "/swarm/poses", "/r1/cmd_vel"} <= set(names)
    custom = topics.topic_names(["a"], mocap_pattern="/mocap/{robot}")
    assert "/mocap/a" in custom and "/vrpn_mocap/a/pose" not in custom


def test_schema_text_like_rosbag2() -> None:
    try:
        text = schema.schema_text("geometry_msgs/msg/PoseStamped")
    except schema.SchemaNotFound as exc:
        pytest.skip(f"no installed message definitions: {exc}")
    headers = [line for line in text.splitlines() if line.startswith("MSG: ")]
    assert headers == ["MSG: geometry_msgs/Pose", "MSG: geometry_msgs/Point",
                       "MSG: geometry_msgs/Quaternion", "MSG: std_msgs/Header",
                       "MSG: builtin_interfaces/Time"]
    assert text.startswith(schema.definition_path("geometry_msgs/PoseStamped").read_text())
    assert f"\n{'=' * 80}\nMSG: std_msgs/Header\n" in text
    with pytest.raises(schema.SchemaNotFound):
        schema.schema_text("nosuch_msgs/msg/Nothing")


@pytest.fixture(scope="module")
def ros_messages() -> None:
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) not installed")
    pytest.importorskip("geometry_msgs.msg", reason="ROS 2 message packages not installed")


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def test_gmm_trajectory_round_trip(ros_messages: None) -> None:
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2

    rng = np.random.default_rng(0)
    states = _f32(rng.normal(size=(3, 256, 5)))
    view = m.GmmTrajectoryView(1_700_000_000_123_456_789, "world", states,
                               _f32([0.5, 0.3, 0.2]), _f32(np.linspace(0, 20, 256)))
    msg = view.to_msg()
    assert [f.name for f in msg.fields] == [n for n, _ in m.GMM_FIELDS]
    assert msg.width == 3 * 256 and msg.point_step == 36
    back = m.GmmTrajectoryView.from_msg(deserialize_message(serialize_message(msg), PointCloud2))
    assert back.stamp_ns == view.stamp_ns and back.frame_id == "world"
    for name in ("states", "weights", "times"):
        assert np.array_equal(getattr(back, name), getattr(view, name)), name
    # Field by field: CDR alignment padding is not zeroed, so equal messages may
    # serialise to different bytes (seen when other tests ran first).
    assert back.to_msg() == msg
    # Malformed clouds are errors, not garbage or NaN states.
    wrong_type = copy.deepcopy(msg)
    wrong_type.fields[4].datatype = 8  # FLOAT64
    twice = copy.deepcopy(msg)
    rows = np.frombuffer(bytes(msg.data), dtype=m.GMM_DTYPE).copy()
    rows["step"][1] = 0  # (traj 0, step 0) twice, (0, 1) missing
    twice.data = rows.tobytes()
    for bad, match in ((wrong_type, "datatype"), (twice, "once each")):
        with pytest.raises(ValueError, match=match):
            m.GmmTrajectoryView.from_msg(bad)


def test_reference_and_poses_round_trip(ros_messages: None) -> None:
    t = np.linspace(0.0, 12.5, 256)
    pos = np.column_stack([np.cos(t), np.sin(t)]) * 3.0
    ref = m.ReferenceView.from_times(5 * m.NS_PER_S, 6 * m.NS_PER_S + 7, t, pos)
    back = m.ReferenceView.from_msg(ref.to_msg())
    assert np.array_equal(back.stamps_ns, ref.stamps_ns) and back.stamp_ns == ref.stamp_ns
    assert np.array_equal(back.positions, pos)
    assert np.allclose(back.yaw, ref.yaw, atol=1e-15)
    assert np.allclose(back.times_from(6 * m.NS_PER_S + 7), t, atol=1e-9)

    poses = np.array([[1.0, 2.0, 0.3], [np.nan, np.nan, np.nan], [-4.0, 0.5, -2.9]])
    swarm = m.SwarmPosesView.from_msg(m.SwarmPosesView(42, "world", poses).to_msg())
    assert np.allclose(swarm.poses, poses, atol=1e-15, equal_nan=True)

    pose = m.PoseView(7, "world", np.array([1.5, -2.25, 0.125]), np.array([0.1, -0.2, 0.3, 0.9]))
    back_pose = m.PoseView.from_msg(pose.to_msg())
    assert np.array_equal(back_pose.position, pose.position)
    assert np.array_equal(back_pose.orientation, pose.orientation)
    assert m.PoseView.planar(0, 1.0, 2.0, 0.7).yaw == pytest.approx(0.7, abs=1e-15)


@pytest.mark.parametrize("frame_id", ["w", "world", "mocap", "map_frame", ""])
@pytest.mark.parametrize("count", [0, 1, 3, 256])
def test_cdr_bytes_decode_to_the_message(ros_messages: None, frame_id: str,
                                         count: int) -> None:
    """to_cdr() is the serialized to_msg(), for any frame_id length (every alignment of the
    poses after the header) and any number of poses."""
    from geometry_msgs.msg import PoseArray
    from nav_msgs.msg import Path
    from rclpy.serialization import deserialize_message

    rng = np.random.default_rng(count)
    t = np.cumsum(rng.uniform(0.01, 0.2, count))
    ref = m.ReferenceView.from_times(3 * m.NS_PER_S + 11, 4 * m.NS_PER_S + 999_999_999, t,
                                     rng.normal(size=(count, 2)) * 50.0, frame_id)
    assert deserialize_message(ref.to_cdr(), Path) == ref.to_msg()
    poses = np.column_stack([rng.normal(size=(count, 2)), rng.uniform(-3, 3, count)])
    swarm = m.SwarmPosesView(2**40, frame_id, poses)
    assert deserialize_message(swarm.to_cdr(), PoseArray) == swarm.to_msg()
    if count:
        poses[0] = np.nan  # a stale robot
        back = m.SwarmPosesView.from_msg(deserialize_message(
            m.SwarmPosesView(0, frame_id, poses).to_cdr(), PoseArray))
        assert np.allclose(back.poses, poses, atol=1e-15, equal_nan=True)


@pytest.mark.parametrize("frame_id", ["w", "world", "mocap", "map_frame", ""])
@pytest.mark.parametrize("count", [0, 1, 3, 256])
def test_cdr_readers_give_the_views_of_the_messages(ros_messages: None, frame_id: str,
                                                    count: int) -> None:
    """from_cdr(serialize_message(msg)) == from_msg(msg), for messages made by rclpy: any
    frame_id length, pose frame_ids of other lengths (read record by record), z != 0."""
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(count + 7)
    t = np.cumsum(rng.uniform(0.01, 0.2, count))
    path = m.ReferenceView.from_times(3 * m.NS_PER_S + 11, 4 * m.NS_PER_S + 999_999_999, t,
                                      rng.normal(size=(count, 2)) * 50.0, frame_id).to_msg()
    swarm = m.SwarmPosesView(2**40, frame_id, np.column_stack([
        rng.normal(size=(count, 2)), rng.uniform(-3, 3, count)])).to_msg()
    mixed = copy.deepcopy(path)
    for i, (pose, other) in enumerate(zip(path.poses, mixed.poses, strict=True)):
        pose.pose.position.z = other.pose.position.z = 1.5
        if i % 3 == 2:
            other.header.frame_id = "other_frame"[:i % 11]
    for pose in swarm.poses:
        pose.position.z = -2.0
    for view, msg in ((m.ReferenceView, path), (m.ReferenceView, mixed),
                      (m.SwarmPosesView, swarm)):
        got, want = view.from_cdr(serialize_message(msg)), view.from_msg(msg)
        assert (got.stamp_ns, got.frame_id) == (want.stamp_ns, want.frame_id)
        for name in ("stamps_ns", "positions", "yaw", "poses"):
            if hasattr(want, name):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    data = serialize_message(path)
    # A corrupt pose count: an error, not a gigabyte allocation (the count follows the
    # header: 8 bytes of stamp, the frame_id's length and text, padded to 4).
    at = 4 + 12 + -(-(len(frame_id) + 1) // 4) * 4
    huge = data[:at] + (2**31).to_bytes(4, "little") + data[at + 4:]
    for bad in (data[:-9], b"\x00\x00\x00\x00" + data[4:], b"", data[:7], huge):
        if bad == data[:-9] and count == 0:
            continue
        with pytest.raises(ValueError):
            m.ReferenceView.from_cdr(bad)


def test_map_markers_diagnostics_round_trip(ros_messages: None) -> None:
    data = np.where(np.arange(12) % 3 == 0, 100, 0).astype(np.int8)
    data[5] = -1
    grid = m.MapView(float(np.float32(0.05)), 4, 3, data, -1.0, 2.0, 0.0, 99, "world")
    back = m.MapView.from_msg(grid.to_msg())
    assert np.array_equal(back.data, data)
    assert (back.resolution, back.width, back.height, back.origin_x, back.origin_y,
            back.stamp_ns) == (grid.resolution, 4, 3, -1.0, 2.0, 99)
    for field, value in (("resolution", 0.0), ("resolution", float("nan"))):
        msg = grid.to_msg()
        setattr(msg.info, field, value)
        with pytest.raises(ValueError, match="resolution"):
            m.MapView.from_msg(msg)
    msg = grid.to_msg()
    msg.info.origin.position.x = float("inf")
    with pytest.raises(ValueError, match="origin"):
        m.MapView.from_msg(msg)
    msg = grid.to_msg()
    msg.info.origin.orientation.w = 0.0
    with pytest.raises(ValueError, match="orientation"):
        m.MapView.from_msg(msg)

    marker = m.MarkerView("refs", 3, "line_strip", np.array([[0.0, 1.0, 0.0], [2.0, 3.0, 0.0]]),
                          np.array([0.02, 0.0, 0.0]), _f32([0.1, 0.2, 0.3, 0.9]), stamp_ns=5)
    views = m.markers_from_msg(m.markers_to_msg([m.MarkerView.delete_all(5), marker]))
    assert views[0].action == "deleteall"
    got = views[1]
    assert (got.ns, got.id, got.kind, got.stamp_ns) == ("refs", 3, "line_strip", 5)
    assert np.array_equal(got.points, marker.points) and np.array_equal(got.color, marker.color)

    diag = m.DiagnosticsView(11, [m.DiagnosticStatusView(m.ERROR, "planner", "bad goal", "gs",
                                                         {"robots": "10"})])
    got_diag = m.DiagnosticsView.from_msg(diag.to_msg())
    s = got_diag.statuses[0]
    assert (s.level, s.name, s.message, s.hardware_id, s.values) == (
        m.ERROR, "planner", "bad goal", "gs", {"robots": "10"})
    assert m.twist_from_msg(m.twist_to_msg(0.5, -0.25)) == (0.5, -0.25)
    assert m.clock_to_msg(3 * m.NS_PER_S + 4).clock.nanosec == 4


def test_qos_profiles_build(ros_messages: None) -> None:
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    p = topics.MOCAP_POSE.qos.profile()
    assert p.reliability == ReliabilityPolicy.BEST_EFFORT and p.depth == 1
    assert topics.GOAL.qos.profile().durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert topics.message_class(topics.MAP.type).__name__ == "OccupancyGrid"
