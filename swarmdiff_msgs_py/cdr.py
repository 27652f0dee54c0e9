"""CDR encoding (little-endian, XCDR1: what rmw_fastrtps puts on the wire and rosbag2
stores) of the two messages the planner publishes in bulk, nav_msgs/Path and
geometry_msgs/PoseArray: writers for `Publisher.publish(bytes)` and readers for
`create_subscription(..., raw=True)`.

rclpy builds a nav_msgs/Path of 400 poses field by field in Python and converts it again
to publish it (~70 ms, holding the interpreter); a reference per robot for 500 robots would
stop the node for half a minute, and receiving one costs as much. Here numpy writes and
reads the same bytes (each pose record has a fixed layout once the stream is 8-aligned) in
well under a millisecond; tests compare them with `rclpy.serialization`. The readers take
any such message (a Path whose poses carry frame_ids of different lengths is read record by
record) and raise ValueError on malformed data. ROS-free.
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


def _pose_stamped_record(text_size: int) -> np.dtype:
    """The layout of a geometry_msgs/PoseStamped that starts 8-aligned and whose frame_id
    takes `text_size` bytes with its terminating NUL."""
    pose_at = 12 + text_size + (-(12 + text_size) % 8)
    return np.dtype({"names": ["sec", "nanosec", "length", "text", "pose"],
                     "formats": ["<i4", "<u4", "<u4", f"S{text_size}", ("<f8", (7,))],
                     "offsets": [0, 4, 8, 12, pose_at], "itemsize": pose_at + 56})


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
    rest = np.zeros(len(stamps) - 1, dtype=_pose_stamped_record(len(text)))
    rest["sec"], rest["nanosec"] = np.divmod(stamps[1:], NS_PER_S)
    rest["length"] = len(text)
    rest["text"] = text
    rest["pose"] = rows[1:]
    w.block(rest)
    return w.bytes()


# ---------------------------------------------------------------------------- reading


class _Reader:
    """A CDR stream being read; alignment counts from the end of the encapsulation header."""

    def __init__(self, data: bytes) -> None:
        if len(data) < 4 or bytes(data[:2]) != _ENCAPSULATION[:2]:
            raise ValueError("not a little-endian CDR message (encapsulation "
                             f"{bytes(data[:4]).hex() or 'missing'})")
        self.buf = memoryview(data)[4:]
        self.pos = 0

    def align(self, size: int) -> None:
        self.pos += -self.pos % size

    def unpack(self, fmt: str, align: int) -> tuple:
        self.align(align)
        fmt = "<" + fmt
        try:
            values = struct.unpack_from(fmt, self.buf, self.pos)
        except struct.error as exc:
            raise ValueError(f"CDR message truncated at byte {self.pos}") from exc
        self.pos += struct.calcsize(fmt)
        return values

    def header(self) -> tuple[int, str]:
        """std_msgs/Header -> (stamp [ns], frame_id)."""
        sec, nanosec, length = self.unpack("iII", align=4)
        if length == 0 or self.pos + length > len(self.buf):
            raise ValueError(f"CDR string of {length} bytes at byte {self.pos} does not fit")
        text = bytes(self.buf[self.pos:self.pos + length - 1]).decode()
        self.pos += length
        return sec * NS_PER_S + nanosec, text

    def doubles(self, count: int) -> np.ndarray:
        self.align(8)
        end = self.pos + 8 * count
        if end > len(self.buf):
            raise ValueError(f"CDR message truncated at byte {self.pos}")
        out = np.frombuffer(self.buf[self.pos:end], dtype="<f8").astype(np.float64)
        self.pos = end
        return out

    def count(self, item_bytes: int) -> int:
        """A sequence's length, checked against the bytes left at `item_bytes` at least an
        item (a corrupt length must not allocate gigabytes)."""
        (n,) = self.unpack("I", align=4)
        if n * item_bytes > len(self.buf) - self.pos:
            raise ValueError(f"CDR sequence of {n} items does not fit in the "
                             f"{len(self.buf) - self.pos} bytes left")
        return n


def _planar(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose rows (N, 7) -> positions (N, 2) [m] and orientations (N, 4) `[x, y, z, w]`."""
    return rows[:, :2], rows[:, 3:]


def read_pose_array(data: bytes) -> tuple[int, str, np.ndarray, np.ndarray]:
    """geometry_msgs/PoseArray bytes -> (stamp [ns], frame_id, positions (N, 2) [m], orientations
    (N, 4) `[x, y, z, w]`); z is dropped."""
    r = _Reader(data)
    stamp, frame_id = r.header()
    n = r.count(item_bytes=56)  # a Pose: 7 doubles
    rows = r.doubles(7 * n).reshape(n, 7) if n else np.zeros((0, 7))
    return (stamp, frame_id, *_planar(rows))


def read_path(data: bytes) -> tuple[int, str, np.ndarray, np.ndarray, np.ndarray]:
    """nav_msgs/Path bytes -> (stamp [ns], frame_id, pose stamps (H,) int64 [ns], positions
    (H, 2) [m], orientations (H, 4) `[x, y, z, w]`); z and the poses' frame_ids are dropped."""
    r = _Reader(data)
    stamp, frame_id = r.header()
    n = r.count(item_bytes=69)  # a PoseStamped: header of 13 bytes at least, 7 doubles
    stamps, rows = np.zeros(n, dtype=np.int64), np.zeros((n, 7))
    if n == 0:
        return stamp, frame_id, stamps, *_planar(rows)
    stamps[0], first_frame = r.header()
    rows[0] = r.doubles(7)
    # The later records share one layout when their frame_ids are as long as the first's
    # (every publisher of one frame): read them as one structured array.
    text_size = len(first_frame.encode()) + 1
    record = _pose_stamped_record(text_size)
    rest = None
    if 0 <= len(r.buf) - r.pos - record.itemsize * (n - 1) < 8:  # at most end padding left
        rest = np.frombuffer(r.buf[r.pos:], dtype=record, count=n - 1)
        if not np.all(rest["length"] == text_size):
            rest = None
    if rest is not None:
        stamps[1:] = rest["sec"].astype(np.int64) * NS_PER_S + rest["nanosec"]
        rows[1:] = rest["pose"]
    else:
        for i in range(1, n):
            stamps[i], _ = r.header()
            rows[i] = r.doubles(7)
        if len(r.buf) - r.pos >= 8:
            raise ValueError(f"{len(r.buf) - r.pos} bytes left after the last pose")
    return stamp, frame_id, stamps, *_planar(rows)
