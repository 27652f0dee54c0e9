"""CDR encoding (little-endian, XCDR1: what rmw_fastrtps puts on the wire and rosbag2
stores) of the two messages the planner publishes in bulk, for `Publisher.publish(bytes)`.

rclpy builds a nav_msgs/Path of 400 poses field by field in Python and converts it again
to publish it (~70 ms, holding the interpreter); a reference per robot for 500 robots would
stop the node for half a minute. Here numpy writes the same bytes (each pose record has a
fixed layout once the stream is 8-aligned) in well under a millisecond; tests compare them
with `rclpy.serialization.serialize_message`. ROS-free.
"""

from __future__ import annotations

import struct

import numpy as np

NS_PER_S = 1_000_000_000
_ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR, little-endian, no options


class _Writer:
    """A CDR stream; alignment counts from the end of the encapsulation header."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def align(self, size: int) -> None:
        self.buf += b"\0" * (-len(self.buf) % size)

    def pack(self, fmt: str, *values: float | int, align: int) -> None:
        self.align(align)
        self.buf += struct.pack("<" + fmt, *values)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """std_msgs/Header: builtin_interfaces/Time (int32 sec, uint32 nanosec), string."""
        sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
        text = frame_id.encode() + b"\0"
        self.pack("iII", sec, nanosec, len(text), align=4)
        self.buf += text

    def block(self, data: np.ndarray) -> None:
        self.buf += data.tobytes()

    def bytes(self) -> bytes:
        return _ENCAPSULATION + bytes(self.buf)


def _poses(positions: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """(H, 7) float64 geometry_msgs/Pose rows: x, y, z = 0, quaternion `[x, y, z, w]`."""
    out = np.zeros((len(positions), 7))
    out[:, :2] = positions
    out[:, 3:] = quaternions
    return out


def pose_array(stamp_ns: int, frame_id: str, positions: np.ndarray,
               quaternions: np.ndarray) -> bytes:
    """geometry_msgs/PoseArray of planar poses: positions (N, 2) metres, orientations
    (N, 4) `[x, y, z, w]`."""
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.pack("I", len(positions), align=4)
    if len(positions):
        w.align(8)
        w.block(_poses(positions, quaternions))
    return w.bytes()


def path(stamp_ns: int, frame_id: str, stamps_ns: np.ndarray, positions: np.ndarray,
         quaternions: np.ndarray) -> bytes:
    """nav_msgs/Path of planar poses, each a PoseStamped in `frame_id` stamped stamps_ns
    (H,) int64; positions (H, 2) metres, orientations (H, 4) `[x, y, z, w]`."""
    w = _Writer()
    w.header(stamp_ns, frame_id)
    w.pack("I", len(stamps_ns), align=4)
    if len(stamps_ns) == 0:
        return w.bytes()
    rows = _poses(positions, quaternions)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    # The first record starts where the header left off; every later one starts 8-aligned
    # (a record ends with the Pose's doubles), so they share one layout.
    w.header(int(stamps[0]), frame_id)
    w.align(8)
    w.block(rows[0])
    text = frame_id.encode() + b"\0"
    pose_at = 12 + len(text) + (-(12 + len(text)) % 8)
    record = np.dtype({"names": ["sec", "nanosec", "length", "text", "pose"],
                       "formats": ["<i4", "<u4", "<u4", f"S{len(text)}", ("<f8", (7,))],
                       "offsets": [0, 4, 8, 12, pose_at], "itemsize": pose_at + 56})
    rest = np.zeros(len(stamps) - 1, dtype=record)
    rest["sec"], rest["nanosec"] = np.divmod(stamps[1:], NS_PER_S)
    rest["length"] = len(text)
    rest["text"] = text
    rest["pose"] = rows[1:]
    w.block(rest)
    return w.bytes()
