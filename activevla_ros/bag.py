"""``activevla bag record | play | info``: rosbag2 bags through rosbags, without a ROS install.

Bags are what ``ros2 bag`` (Jazzy) writes and reads: a folder with ``metadata.yaml`` (version 9,
``offered_qos_profiles`` as a list per topic) and MCAP storage by default (sqlite3 on request);
messages are stored as the CDR bytes that travel on the wire (with their 4-byte encapsulation
header), so a bag recorded here plays with ``ros2 bag play`` and the other way round.

- record: finds publishers through DDS discovery (like ``ros2 bag record``: ``-a`` or named
  topics, types and offered QoS from the discovery data, topics that appear later are picked up),
  subscribes with the QoS ros2 bag would pick (reliable / transient local only when every
  publisher offers it) and stores each message with its receive time.
- play: publishes every message at its recorded time (``rate`` scales), each topic with the QoS
  its publishers offered (latched topics stay latched), optionally with ``/clock``.
- info: what ``ros2 bag info`` prints.

The DDS backend is needed for record and play (``ros2 bag`` is the tool on a ROS 2 machine).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from activevla_ros.runtime import qos as q
from activevla_ros.runtime.backend import selected_middleware

ROS2_BAG_VERSION = 9  # metadata version of ros2 bag in Jazzy
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_INFINITE = QosTime(sec=9223372036, nsec=854775807)  # rmw's "infinite", as Jazzy writes it
_UNSET = QosTime(sec=0, nsec=0)
_HIDDEN = {"/rosout", "/parameter_events"}  # infrastructure, not recorded by -a (ros2 bag skips rosout too)


# ------------------------------------------------------------------ QoS <-> metadata
def to_bag_qos(profile: q.QoSProfile) -> Qos:
    """A rosbags Qos (as metadata.yaml stores it) of one of our profiles."""
    def span(seconds):
        if seconds is None:
            return _INFINITE
        ns = int(round(seconds * 1e9))
        return QosTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    return Qos(history=QosHistory.KEEP_LAST if profile.history == q.History.KEEP_LAST else QosHistory.KEEP_ALL,
               depth=profile.depth,
               reliability=(QosReliability.RELIABLE if profile.reliability == q.Reliability.RELIABLE
                            else QosReliability.BEST_EFFORT),
               durability=(QosDurability.TRANSIENT_LOCAL if profile.durability == q.Durability.TRANSIENT_LOCAL
                           else QosDurability.VOLATILE),
               deadline=span(profile.deadline_s), lifespan=span(profile.lifespan_s),
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=_INFINITE,
               avoid_ros_namespace_conventions=False)


def from_bag_qos(profile: Qos | None) -> q.QoSProfile:
    """Our profile for a stored offered QoS (None: rclpy's default, reliable volatile depth 10)."""
    if profile is None:
        return q.RELIABLE
    reliable = profile.reliability != QosReliability.BEST_EFFORT
    latched = profile.durability == QosDurability.TRANSIENT_LOCAL
    keep_all = profile.history == QosHistory.KEEP_ALL
    depth = int(profile.depth) if profile.depth and int(profile.depth) > 0 else 10
    return q.QoSProfile(q.Reliability.RELIABLE if reliable else q.Reliability.BEST_EFFORT,
                        q.Durability.TRANSIENT_LOCAL if latched else q.Durability.VOLATILE,
                        q.History.KEEP_ALL if keep_all else q.History.KEEP_LAST, depth)


def adapted_subscription_qos(offered: list[q.QoSProfile]) -> q.QoSProfile:
    """ros2 bag record's choice: reliable / transient local only when every publisher offers it, so
    the subscription matches them all; deep enough not to lose a burst."""
    reliable = bool(offered) and all(p.reliability == q.Reliability.RELIABLE for p in offered)
    latched = bool(offered) and all(p.durability == q.Durability.TRANSIENT_LOCAL for p in offered)
    depth = max([100, *(p.depth for p in offered)])
    return q.QoSProfile(q.Reliability.RELIABLE if reliable else q.Reliability.BEST_EFFORT,
                        q.Durability.TRANSIENT_LOCAL if latched else q.Durability.VOLATILE, depth=depth)


def _require_dds(what: str) -> None:
    if selected_middleware() != "dds":
        raise ValueError(f"activevla bag {what} runs on the DDS backend; under ROS 2 use `ros2 bag {what}`")


# ------------------------------------------------------------------ discovery
@dataclass
class DiscoveredTopic:
    name: str
    msg_type: str
    offered: list[q.QoSProfile] = field(default_factory=list)


def _profile_of(dds_qos) -> q.QoSProfile:
    from cyclonedds.qos import Policy

    rel = dds_qos[Policy.Reliability] if Policy.Reliability in dds_qos else None
    dur = dds_qos[Policy.Durability] if Policy.Durability in dds_qos else None
    hist = dds_qos[Policy.History] if Policy.History in dds_qos else None
    reliable = isinstance(rel, Policy.Reliability.Reliable)
    latched = dur == Policy.Durability.TransientLocal
    depth = int(getattr(hist, "depth", 0) or 0)
    return q.QoSProfile(q.Reliability.RELIABLE if reliable else q.Reliability.BEST_EFFORT,
                        q.Durability.TRANSIENT_LOCAL if latched else q.Durability.VOLATILE,
                        q.History.KEEP_LAST if depth > 0 else q.History.KEEP_ALL, depth if depth > 0 else 10)


class Discovery:
    """ROS topics with their types and offered QoS, from DDS's builtin publication topic."""

    def __init__(self, participant):
        from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

        self._reader = BuiltinDataReader(participant, BuiltinTopicDcpsPublication)
        self._own = participant.guid
        self.topics: dict[str, DiscoveredTopic] = {}
        self._seen: set = set()

    def poll(self) -> dict[str, DiscoveredTopic]:
        for ep in self._reader.take(N=256):
            name = getattr(ep, "topic_name", None)
            if not name or not name.startswith("rt/") or ep.key in self._seen:
                continue
            if ep.participant_key == self._own:
                continue  # our own writers (play, /rosout of this process)
            self._seen.add(ep.key)
            pkg, _, rest = ep.type_name.partition("::msg::dds_::")
            if not rest.endswith("_"):
                continue
            topic = "/" + name[3:]
            entry = self.topics.setdefault(topic, DiscoveredTopic(topic, f"{pkg}/msg/{rest[:-1]}"))
            entry.offered.append(_profile_of(ep.qos))
        return self.topics


# ------------------------------------------------------------------ record
@dataclass
class RecordSummary:
    path: Path
    counts: dict[str, int]
    types: dict[str, str]


def record(output: str | Path, topics: list[str] | None = None, *, duration_s: float | None = None,
           storage: str = "mcap", stop: threading.Event | None = None, runtime=None,
           ready: threading.Event | None = None, expect: list[str] | None = None) -> RecordSummary:
    """Record ``topics`` (None: all but /rosout) into the bag folder ``output`` until ``duration_s``
    passed or ``stop`` is set. ``expect``: topics to have subscribed to before ``ready`` is set."""
    _require_dds("record")
    from activevla_ros.runtime import Node, create_runtime, get_message

    out = Path(output)
    if out.exists():
        raise ValueError(f"{out} exists already; choose a new bag folder")
    if storage not in STORAGES:
        raise ValueError(f"storage: expected one of {sorted(STORAGES)}, got {storage!r}")
    wanted = None if topics is None else {t if t.startswith("/") else "/" + t for t in topics}
    own_runtime = runtime is None
    rt = create_runtime([]) if own_runtime else runtime
    node = Node("activevla_bag_recorder", rt)
    writer = Writer(out, version=ROS2_BAG_VERSION, storage_plugin=STORAGES[storage])
    writer.open()
    from activevla_ros.runtime.dds.messages import typestore

    store = typestore()
    discovery = Discovery(rt.participant)
    conns, counts, types = {}, {}, {}
    lock = threading.Lock()

    def on_message(topic, msg):
        data = msg.serialize()  # the wire CDR, with its encapsulation header: what rosbag2 stores
        with lock:
            if topic in conns:
                writer.write(conns[topic], time.time_ns(), data)
                counts[topic] += 1

    def subscribe_new():
        for name, entry in discovery.poll().items():
            if name in conns or (wanted is not None and name not in wanted) or (wanted is None and name in _HIDDEN):
                continue
            try:
                cls = get_message(entry.msg_type)
            except ValueError:
                continue  # a type outside the Jazzy set: cannot be decoded here
            with lock:
                conns[name] = writer.add_connection(name, entry.msg_type, typestore=store,
                                                    offered_qos_profiles=[to_bag_qos(p) for p in entry.offered[:1]])
                counts[name], types[name] = 0, entry.msg_type
            node.create_subscription(cls, name, lambda msg, name=name: on_message(name, msg),
                                     adapted_subscription_qos(entry.offered))

    end = None if duration_s is None else time.monotonic() + duration_s
    stop = stop or threading.Event()
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            subscribe_new()
            if ready is not None and not ready.is_set() and set(expect or ()) <= set(conns):
                ready.set()
            rt.spin_once(0.05)
        # Stopped (Ctrl-C, SIGTERM, duration): what the readers already hold was delivered before
        # the stop; write it rather than lose the tail of the recording.
        drain_end = time.monotonic() + 1.0
        while rt.spin_once(0.02) and time.monotonic() < drain_end:
            pass
    finally:
        node.destroy_node()
        with lock:
            writer.close()
        if own_runtime:
            rt.shutdown()
    return RecordSummary(out, counts, types)


# ------------------------------------------------------------------ play
def play(bag: str | Path, *, rate: float = 1.0, topics: list[str] | None = None, clock: bool = False,
         delay_s: float = 1.0, runtime=None, ack_timeout_s: float = 5.0) -> dict[str, int]:
    """Publish the bag's messages at their recorded pace (``rate`` x); returns counts per topic."""
    _require_dds("play")
    from activevla_ros.runtime import Node, create_runtime, get_message
    from activevla_ros.runtime.clock import Time

    if not rate > 0:
        raise ValueError(f"rate: expected > 0, got {rate}")
    reader = _open(bag)
    own_runtime = runtime is None
    rt = create_runtime([]) if own_runtime else runtime
    node = Node("activevla_bag_player", rt)
    try:
        chosen = [c for c in reader.connections if topics is None or c.topic in topics]
        pubs, classes = {}, {}
        for c in chosen:
            if c.topic in pubs:
                continue
            classes[c.topic] = get_message(c.msgtype)
            offered = getattr(c.ext, "offered_qos_profiles", None) or [None]
            pubs[c.topic] = node.create_publisher(classes[c.topic], c.topic, from_bag_qos(offered[0]))
        clock_pub = node.create_publisher(get_message("rosgraph_msgs/msg/Clock"), "/clock", q.CLOCK) if clock \
            else None
        time.sleep(max(0.0, delay_s))  # discovery: let subscribers match before the first message
        counts = {t: 0 for t in pubs}
        t0_bag, t0_wall = None, time.monotonic()
        for conn, stamp, raw in reader.messages(connections=chosen):
            if t0_bag is None:
                t0_bag = stamp
            due = t0_wall + (stamp - t0_bag) * 1e-9 / rate
            while (wait := due - time.monotonic()) > 0:
                time.sleep(min(wait, 0.05))
            if clock_pub is not None:
                clock_pub.publish(clock_pub.msg_type(clock=Time(nanoseconds=stamp).to_msg()))
            pubs[conn.topic].publish(classes[conn.topic].deserialize(bytes(raw)))
            counts[conn.topic] += 1
        for pub in pubs.values():  # reliable subscribers get everything before we go
            if hasattr(pub, "writer"):
                pub.writer.wait_for_acks(_duration(ack_timeout_s))
        return counts
    finally:
        reader.close()
        node.destroy_node()
        if own_runtime:
            rt.shutdown()


def _duration(seconds: float):
    from cyclonedds.util import duration

    return duration(seconds=seconds)


# ------------------------------------------------------------------ info
def _open(bag: str | Path) -> Reader:
    path = Path(bag)
    if not (path / "metadata.yaml").exists():
        raise ValueError(f"{path}: not a rosbag2 folder (no metadata.yaml)")
    reader = Reader(path)
    try:
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own types for corrupt bags
        raise ValueError(f"{path}: cannot open the bag ({type(exc).__name__}: {exc})") from None
    return reader


def info(bag: str | Path) -> dict:
    """Duration, start / end (ns), message count, storage, and per topic type / count / QoS."""
    reader = _open(bag)
    try:
        topics = {}
        for c in reader.connections:
            offered = getattr(c.ext, "offered_qos_profiles", None) or []
            entry = topics.setdefault(c.topic, {"type": c.msgtype, "count": 0,
                                                "serialization": c.ext.serialization_format,
                                                "qos": [_describe(from_bag_qos(p)) for p in offered]})
            entry["count"] += c.msgcount
        import yaml

        meta = yaml.safe_load((Path(bag) / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return {"path": str(Path(bag)), "files": list(meta.get("relative_file_paths", [])),
                "storage": meta.get("storage_identifier", ""), "duration_ns": reader.duration,
                "start_ns": reader.start_time, "end_ns": reader.end_time, "messages": reader.message_count,
                "topics": topics}
    finally:
        reader.close()


def _describe(p: q.QoSProfile) -> str:
    return f"{p.reliability.value}, {p.durability.value}, {p.history.value} {p.depth}"


def format_info(d: dict) -> str:
    """``ros2 bag info``-style text."""
    lines = [f"Files:             {', '.join(d['files'])}", f"Storage id:        {d['storage']}",
             f"Duration:          {d['duration_ns'] * 1e-9:.6f}s",
             f"Start:             {d['start_ns'] * 1e-9:.9f}", f"End:               {d['end_ns'] * 1e-9:.9f}",
             f"Messages:          {d['messages']}", "Topic information:"]
    for name, t in sorted(d["topics"].items()):
        lines.append(f"  Topic: {name} | Type: {t['type']} | Count: {t['count']} | Serialization Format: "
                     f"{t['serialization']} | QoS: {'; '.join(t['qos']) or 'none'}")
    return "\n".join(lines)
