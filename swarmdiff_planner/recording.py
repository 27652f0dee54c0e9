"""Recording and replaying the ROS 2 graph as MCAP files (`swarmdiff record`, `swarmdiff replay`).

Files are what `ros2 bag record -s mcap` writes, so `ros2 bag play`, Foxglove and the `mcap`
tools read them: profile `ros2`, schemas `ros2msg` from the installed message definitions
(`swarmdiff_msgs_py.schema`), CDR payloads exactly as they came off the wire (raw
subscriptions: nothing is decoded), zstd-compressed chunks, and per channel the rosbag2
metadata `offered_qos_profiles` (YAML, as rosbag2 writes it) and `topic_type_hash`.
Log times are the recorder's clock (simulated time under `use_sim_time`), publish times
the publishers' source timestamps.

The recorder subscribes to every topic it discovers (or the given ones) with the QoS the
publishers offer, like rosbag2 (transient local when all publishers latch, so it gets the
map and the plan whenever it starts), and closes the file cleanly on SIGINT and SIGTERM.
Replay republishes every message with its recorded timing (scaled by a rate factor), with
the recorded QoS, optionally driving `/clock` from the recording's time.
"""

from __future__ import annotations

import fnmatch
import re
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from swarmdiff_msgs_py import schema
from swarmdiff_msgs_py.topics import CLOCK, message_class

DEFAULT_EXCLUDE = r"^/(rosout|parameter_events)$"
CHUNK_SIZE = 1 << 20  # bytes of messages per compressed chunk
_NS = 1_000_000_000
NODE_NAME = "recorder"  # `swarmdiff sim` waits for its subscriptions before the goal

# ---------------------------------------------------------------------------- QoS metadata


def _duration(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), _NS)
    return {"sec": sec, "nsec": nsec}


def qos_to_dict(qos: Any) -> dict[str, Any]:
    """One rclpy QoSProfile as rosbag2 (Jazzy) writes it in `offered_qos_profiles`."""
    def name(policy: Any) -> str:
        return policy.name.lower()

    return {
        "history": name(qos.history), "depth": int(qos.depth),
        "reliability": name(qos.reliability), "durability": name(qos.durability),
        "deadline": _duration(qos.deadline.nanoseconds),
        "lifespan": _duration(qos.lifespan.nanoseconds),
        "liveliness": name(qos.liveliness),
        "liveliness_lease_duration": _duration(qos.liveliness_lease_duration.nanoseconds),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def offered_qos_yaml(profiles: list[Any]) -> str:
    """The `offered_qos_profiles` channel metadata for the publishers' profiles."""
    return yaml.safe_dump([qos_to_dict(q) for q in profiles], sort_keys=False)


def subscription_qos(offered: list[dict[str, Any]], depth: int = 100) -> Any:
    """The QoS to record (or replay) a topic with, adapted to its offers as rosbag2 does:
    reliable if every offer is, transient local if every offer is (then depth 1 per offer)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    reliable = bool(offered) and all(o.get("reliability") == "reliable" for o in offered)
    latched = bool(offered) and all(o.get("durability") == "transient_local" for o in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=max(len(offered), 1) if latched else depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# ---------------------------------------------------------------------------- writer


class McapRecorder:
    """An MCAP file in the ros2 profile; one channel per topic, one schema per type."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._file = path.open("wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=CHUNK_SIZE)
        self._writer.start(profile="ros2", library="swarmdiff")
        self._schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add_channel(self, topic: str, type_name: str, offered_qos: str,
                    type_hash: str = "") -> None:
        """Register a topic (once) with its type `pkg/msg/Type` and offered QoS YAML."""
        with self._lock:
            if topic in self.channels:
                return
            if type_name not in self._schemas:
                self._schemas[type_name] = self._writer.register_schema(
                    name=schema.schema_name(type_name), encoding=schema.SCHEMA_ENCODING,
                    data=schema.schema_text(type_name).encode())
            metadata = {"offered_qos_profiles": offered_qos}
            if type_hash:
                metadata["topic_type_hash"] = type_hash
            self.channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
                metadata=metadata)
            self.counts[topic] = 0

    def write(self, topic: str, data: bytes, log_ns: int, publish_ns: int) -> None:
        """One serialized (CDR) message."""
        with self._lock:
            self._writer.add_message(channel_id=self.channels[topic], log_time=log_ns,
                                     data=data, publish_time=publish_ns,
                                     sequence=self.counts[topic])
            self.counts[topic] += 1

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        with self._lock:
            if not self._file.closed:
                self._writer.finish()
                self._file.close()


def record(output: Path, topics: list[str], exclude: str = DEFAULT_EXCLUDE,
           argv: list[str] | None = None) -> int:
    """Run a recorder node until SIGINT/SIGTERM. `topics`: names or glob patterns to record
    (empty: every discovered topic not matching `exclude`). Returns the exit status."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=argv)
    node = rclpy.create_node(NODE_NAME)
    recorder = McapRecorder(output)
    skip = re.compile(exclude) if exclude else None
    subscriptions: dict[str, Any] = {}

    def wanted(name: str) -> bool:
        if topics:
            return any(fnmatch.fnmatchcase(name, t) for t in topics)
        return not (skip and skip.search(name))

    def discover() -> None:
        for name, types in node.get_topic_names_and_types():
            if name in subscriptions or not wanted(name) or len(types) != 1:
                continue
            infos = node.get_publishers_info_by_topic(name)
            if not infos:
                continue
            try:
                cls = message_class(types[0])
                recorder.add_channel(name, types[0],
                                     offered_qos_yaml([i.qos_profile for i in infos]),
                                     str(infos[0].topic_type_hash))
            except (ImportError, AttributeError, ValueError, schema.SchemaNotFound) as exc:
                node.get_logger().warning(f"not recording {name}: {exc}")
                subscriptions[name] = None
                continue
            offered = [qos_to_dict(i.qos_profile) for i in infos]
            subscriptions[name] = node.create_subscription(
                cls, name, lambda data, info, t=name: recorder.write(
                    t, data, node.get_clock().now().nanoseconds, info["source_timestamp"]),
                subscription_qos(offered), raw=True)
            node.get_logger().info(f"recording {name} ({types[0]})")

    node.create_timer(0.5, discover)
    discover()
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        recorder.close()
        total = sum(recorder.counts.values())
        print(f"recorder: {total} messages on {len(recorder.channels)} topics -> {output}",
              flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ---------------------------------------------------------------------------- reader


def read_channels(bag: Path) -> dict[str, tuple[str, str]]:
    """topic -> (type `pkg/msg/Type`, offered_qos_profiles YAML) of a recording."""
    with bag.open("rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        raise ValueError(f"{bag}: no MCAP summary (file not closed cleanly?)")
    return {c.topic: (summary.schemas[c.schema_id].name, c.metadata.get(
        "offered_qos_profiles", "")) for c in summary.channels.values()}


def iter_raw(bag: Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time ns, CDR bytes) in log-time order."""
    with bag.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(
                topics=topics, log_time_order=True):
            yield channel.topic, message.log_time, message.data


def iter_messages(bag: Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """(topic, log time ns, decoded rclpy message) in log-time order."""
    from rclpy.serialization import deserialize_message

    classes = {t: message_class(type_name) for t, (type_name, _) in read_channels(bag).items()}
    for topic, log_ns, data in iter_raw(bag, topics):
        yield topic, log_ns, deserialize_message(data, classes[topic])


# ---------------------------------------------------------------------------- replay


def _wait_for_subscribers(pubs: dict[str, Any], wall_s: float, poll_s: float = 0.02) -> None:
    """Block until every publisher in `pubs` (topic -> rclpy publisher) has a matched
    subscription or `wall_s` seconds have passed; name the topics still unheard on stderr."""
    import rclpy

    deadline = time.monotonic() + wall_s
    waiting = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
    while waiting and time.monotonic() < deadline and rclpy.ok():
        time.sleep(poll_s)
        waiting = [t for t in waiting if pubs[t].get_subscription_count() == 0]
    if waiting and wall_s > 0:
        print(f"replay: no subscriber after {wall_s:g} s on {', '.join(waiting)}; "
              "replaying anyway", file=sys.stderr, flush=True)


def replay(bag: Path, rate: float = 1.0, topics: list[str] | None = None, clock: bool = False,
           clock_hz: float = 100.0, wait_subscribers_s: float = 0.0,
           argv: list[str] | None = None) -> int:
    """Republish a recording with its timing scaled by `rate` (2.0: twice as fast). `topics`:
    names or glob patterns (default all); `clock`: publish `/clock` from the recording's log
    times (the recorded `/clock` is then not replayed); `wait_subscribers_s`: wait up to this
    long [s] for every replayed topic to have a subscriber before the first message (DDS
    discovery takes seconds: without it a fast replay can be over before anyone listens).
    Stops at the end or on SIGINT."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from swarmdiff_msgs_py.messages import clock_to_msg

    if rate <= 0:
        raise ValueError(f"--rate must be positive, got {rate}")
    if wait_subscribers_s < 0:
        raise ValueError(f"--wait-subscribers must be >= 0, got {wait_subscribers_s}")
    channels = read_channels(bag)
    chosen = [t for t in channels
              if (not topics or any(fnmatch.fnmatchcase(t, p) for p in topics))
              and not (clock and t == CLOCK.name)]
    if not chosen:
        raise ValueError(f"{bag}: no recorded topic matches {topics}")
    rclpy.init(args=argv)
    node = rclpy.create_node("replay")
    pubs = {}
    for t in chosen:
        type_name, offered = channels[t]
        pubs[t] = node.create_publisher(message_class(type_name), t, subscription_qos(
            yaml.safe_load(offered) or [], depth=10))
    clock_pub = node.create_publisher(message_class(CLOCK.type), CLOCK.name,
                                      CLOCK.qos.profile()) if clock else None
    # Publishing needs no executor; a spinning thread still inside rcl_wait at exit has
    # aborted the process ("terminate called without an active exception").
    count, first, wall0, ticked = 0, None, time.monotonic(), 0.0
    try:
        _wait_for_subscribers(pubs, wait_subscribers_s)
        for topic, log_ns, data in iter_raw(bag, chosen):
            if first is None:
                first, wall0 = log_ns, time.monotonic()
            due = wall0 + (log_ns - first) / _NS / rate
            while rclpy.ok():
                now = time.monotonic()
                left = due - now
                if clock_pub is not None and now - ticked >= 1.0 / clock_hz:
                    ticked = now
                    elapsed_ns = min((now - wall0) * rate * _NS, log_ns - first)
                    clock_pub.publish(clock_to_msg(first + int(elapsed_ns)))
                if left <= 0:
                    break
                time.sleep(min(left, 1.0 / clock_hz))
            if not rclpy.ok():
                break
            pubs[topic].publish(data)
            count += 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        print(f"replay: {count} messages from {bag}", flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
