"""rosbag2 episodes -> streams: joint states, gripper state, TF, instruction, camera frames.

Read through rosbags' ``AnyReader`` with the Jazzy typestore (for bags that carry no message
definitions), so a bag from ``activevla collect`` and one a robot records with ``ros2 bag record``
read the same way. Topics (``BagTopics``; names are settings):

- ``/joint_states`` sensor_msgs/JointState; velocities by finite differences when a bag has none;
- ``/activevla/gripper_open`` std_msgs/Bool; without it the gripper state comes from the finger
  joints (see :func:`gripper_from_fingers`);
- ``/activevla/avoid_collision`` std_msgs/Bool, if the bag has it (the sim's recorder does not yet);
- ``/tf`` and ``/tf_static`` (tf2_msgs/TFMessage) into a :class:`~.tf.TransformTree`;
- per camera ``<cam>``: ``/<cam>/color/image_raw`` (rgb8, bgr8, rgba8, bgra8),
  ``/<cam>/aligned_depth_to_color/image_raw`` (16UC1 / mono16 millimetres, or 32FC1 metres) and
  ``/<cam>/color/camera_info`` (realsense-ros names). Colour, depth and info of one capture carry
  the same header stamp: they are paired by exact stamp. The camera pose is the TF of the colour
  image's ``frame_id`` in ``world`` at that stamp. Distortion coefficients are ignored (the
  RealSense colour stream is rectified, and the sim's has none).

Stamps are header stamps in nanoseconds (the bag's receive times are not used).

Corrupt bags fail with a ValueError naming the bag: at opening, while reading (a damaged chunk or
message), and, for episodes from ``sim_bridge`` (whose ``episode_info.json`` lists the SHA-256 of
the storage files, ``storage_sha256``), before reading when a file no longer matches its digest:
MCAP as rosbags writes it carries no CRCs, so a flipped byte inside an image would otherwise load
as different pixels.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from ..cameras import Camera
from ..fusion import RGBDFrame
from .tf import TransformError, TransformTree, transform_from

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True)
class BagTopics:
    """Topic names; ``{camera}`` in the three camera templates is the camera's namespace."""

    joint_states: str = "/joint_states"
    gripper_open: str = "/activevla/gripper_open"
    avoid_collision: str = "/activevla/avoid_collision"
    instruction: str = "/activevla/instruction"
    episode_info: str = "/activevla/episode_info"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    color: str = "/{camera}/color/image_raw"
    depth: str = "/{camera}/aligned_depth_to_color/image_raw"
    info: str = "/{camera}/color/camera_info"

    def __post_init__(self):
        for name in ("color", "depth", "info"):
            if "{camera}" not in getattr(self, name):
                raise ValueError(f"topics.{name}: the template needs a '{{camera}}' placeholder")


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass
class Stream:
    """Values sampled at stamps: stamps (T,) int64 ns, increasing; values (T, ...)."""

    stamps: np.ndarray
    values: np.ndarray

    def at(self, t_ns: int):
        """The latest value at or before ``t_ns`` (sample and hold); the first one before it starts."""
        i = int(np.searchsorted(self.stamps, t_ns, side="right")) - 1
        return self.values[max(i, 0)]


@dataclass
class BagStreams:
    """Everything of one episode bag except the images (those are read for the stamps needed)."""

    path: Path
    joint_names: list[str]
    joint_stamps: np.ndarray  # (T,) int64 ns
    joint_positions: np.ndarray  # (T, J)
    joint_velocities: np.ndarray | None  # (T, J), None when the messages carry none
    gripper: Stream | None  # bool
    avoid_collision: Stream | None  # bool
    tf: TransformTree
    instruction: str | None
    info: dict
    camera_stamps: dict[str, list[int]] = field(default_factory=dict)  # camera -> sorted capture stamps
    camera_info: dict[str, dict[int, object]] = field(default_factory=dict)  # camera -> stamp -> CameraInfo


SIDECAR = "episode_info.json"
DIGESTS_KEY = "storage_sha256"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def storage_digests(bag: str | Path) -> dict[str, str]:
    """SHA-256 of every file of a bag folder but the sidecar itself (what the recorder stores)."""
    bag = Path(bag)
    return {f.name: file_sha256(f) for f in sorted(bag.iterdir()) if f.is_file() and f.name != SIDECAR}


def verify_storage(path: Path) -> None:
    """ValueError if the sidecar lists digests and a listed file is missing or differs."""
    sidecar = path / SIDECAR
    if not sidecar.is_file():
        return
    try:
        info = json.loads(sidecar.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: {SIDECAR} is not valid JSON ({exc})") from None
    digests = info.get(DIGESTS_KEY) if isinstance(info, dict) else None
    for name, digest in (digests or {}).items():
        f = path / name
        if not f.is_file():
            raise ValueError(f"{path}: {name} is missing (listed in {SIDECAR})")
        if file_sha256(f) != digest:
            raise ValueError(f"{path}: {name} does not match the SHA-256 recorded with the episode: the file is "
                             "corrupt or was modified")


def _messages(reader, conns, path: Path):
    """``reader.messages(connections=conns)``, a damaged bag reported as a ValueError naming it."""
    it = iter(reader.messages(connections=conns))
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as exc:  # noqa: BLE001 - rosbags / mcap / zstd raise their own types
            raise ValueError(f"{path}: corrupt bag, reading failed ({type(exc).__name__}: {exc})") from None
        yield item


def _decode(reader, conn, raw):
    try:
        return reader.deserialize(raw, conn.msgtype)
    except Exception as exc:  # noqa: BLE001 - a damaged payload fails deep in the CDR decoder
        raise ValueError(f"corrupt message on {conn.topic} ({type(exc).__name__}: {exc})") from None


def camera_names(topic_names, topics: BagTopics) -> list[str]:
    """Cameras whose colour, depth and info topics are all in the bag, in topic order."""
    pattern = re.compile("^" + re.escape(topics.color).replace(re.escape("{camera}"), "(.+)") + "$")
    names = []
    for t in topic_names:
        m = pattern.match(t)
        if m:
            cam = m.group(1)
            if topics.depth.format(camera=cam) in topic_names and topics.info.format(camera=cam) in topic_names:
                names.append(cam)
    return names


def open_reader(path: str | Path) -> AnyReader:
    path = Path(path)
    if not (path / "metadata.yaml").is_file():
        raise ValueError(f"{path}: not a rosbag2 folder (no metadata.yaml)")
    verify_storage(path)
    try:
        reader = AnyReader([path], default_typestore=TYPESTORE)
        reader.open()
    except Exception as exc:  # rosbags raises its own error types for corrupt bags
        raise ValueError(f"{path}: cannot open the bag ({type(exc).__name__}: {exc})") from None
    return reader


def read_streams(reader: AnyReader, path: Path, topics: BagTopics, cameras: tuple[str, ...] | None
                 ) -> BagStreams:
    """One pass over every non-image topic (camera infos included)."""
    by_topic = {c.topic: c for c in reader.connections}
    if topics.joint_states not in by_topic:
        raise ValueError(f"{path}: no {topics.joint_states} topic; keyframes are found on the joint states")
    found = camera_names(list(by_topic), topics)
    cams = list(found if cameras is None else cameras)
    missing = [c for c in cams if c not in found]
    if missing:
        raise ValueError(f"{path}: camera(s) {missing} not in the bag (it has {found})")
    if not cams:
        raise ValueError(f"{path}: no camera with colour, depth and info topics (templates "
                         f"{topics.color}, {topics.depth}, {topics.info})")
    info_topics = {topics.info.format(camera=c): c for c in cams}
    wanted = [topics.joint_states, topics.gripper_open, topics.avoid_collision, topics.instruction,
              topics.episode_info, topics.tf, topics.tf_static, *info_topics]
    conns = [by_topic[t] for t in wanted if t in by_topic]

    tree = TransformTree()
    js_t, js_q, js_v, names = [], [], [], None
    grip, avoid = ([], []), ([], [])
    instruction, info = None, {}
    cam_info: dict[str, dict[int, object]] = {c: {} for c in cams}
    for conn, t_log, raw in _messages(reader, conns, path):
        topic = conn.topic
        try:
            msg = _decode(reader, conn, raw)
            if topic == topics.joint_states:
                if names is None:
                    names = list(msg.name)
                elif list(msg.name) != names:
                    raise ValueError(f"{path}: {topic} changes its joint names mid-episode")
                js_t.append(stamp_ns(msg.header) or t_log)
                js_q.append(np.asarray(msg.position, dtype=np.float64))
                js_v.append(np.asarray(msg.velocity, dtype=np.float64))
            elif topic in (topics.gripper_open, topics.avoid_collision):
                target = grip if topic == topics.gripper_open else avoid
                target[0].append(t_log)  # std_msgs/Bool has no header: the log time is its stamp
                target[1].append(bool(msg.data))
            elif topic == topics.instruction:
                instruction = str(msg.data)
            elif topic == topics.episode_info:
                try:
                    info = json.loads(msg.data)
                except json.JSONDecodeError:
                    info = {}
            elif topic in (topics.tf, topics.tf_static):
                for tr in msg.transforms:
                    t, r = tr.transform.translation, tr.transform.rotation
                    T = transform_from([t.x, t.y, t.z], [r.x, r.y, r.z, r.w])
                    if topic == topics.tf_static:
                        tree.set_static(tr.header.frame_id, tr.child_frame_id, T)
                    else:
                        tree.add(tr.header.frame_id, tr.child_frame_id, stamp_ns(tr.header), T)
            else:
                cam_info[info_topics[topic]][stamp_ns(msg.header)] = msg
        except ValueError as exc:  # a damaged value (a zero quaternion, a reshape): say where
            raise _named(exc, path, topic) from None
    if not js_t:
        raise ValueError(f"{path}: {topics.joint_states} holds no messages")
    order = np.argsort(js_t, kind="stable")
    q = np.stack([js_q[i] for i in order])
    v = None
    if all(len(x) == q.shape[1] for x in js_v):
        v = np.stack([js_v[i] for i in order])
    return BagStreams(path=path, joint_names=names, joint_stamps=np.asarray(js_t, np.int64)[order],
                      joint_positions=q, joint_velocities=v, gripper=_bool_stream(*grip),
                      avoid_collision=_bool_stream(*avoid), tf=tree, instruction=instruction, info=info,
                      camera_stamps={c: sorted(cam_info[c]) for c in cams}, camera_info=cam_info)


def _bool_stream(stamps: list[int], values: list[bool]) -> Stream | None:
    if not stamps:
        return None
    order = np.argsort(np.asarray(stamps, np.int64), kind="stable")
    return Stream(np.asarray(stamps, np.int64)[order], np.asarray(values, bool)[order])


def frame_at(stamps: list[int], t_ns: int, max_age_ns: int) -> int | None:
    """The capture a keyframe at ``t_ns`` observes: the latest at or before it, not older than
    ``max_age_ns``; failing that, the first one after it within ``max_age_ns`` (the episode start
    is often a hair before the first image; the arm is at rest around a keyframe). None: no capture."""
    i = bisect.bisect_right(stamps, t_ns) - 1
    if i >= 0 and t_ns - stamps[i] <= max_age_ns:
        return stamps[i]
    if i + 1 < len(stamps) and stamps[i + 1] - t_ns <= max_age_ns:
        return stamps[i + 1]
    return None


def _rgb(msg) -> np.ndarray:
    enc = msg.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}.get(enc)
    if channels is None:
        raise ValueError(f"colour image: encoding {msg.encoding!r} not supported (rgb8, bgr8, rgba8, bgra8)")
    rows = np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
    img = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if enc.startswith("bgr") else img)


def _depth(msg) -> tuple[np.ndarray, float]:
    """(H, W) depth and its scale in metres per unit."""
    enc = msg.encoding.lower()
    if enc in ("16uc1", "mono16"):
        dtype, scale = np.dtype(">u2" if msg.is_bigendian else "<u2"), 0.001
    elif enc == "32fc1":
        dtype, scale = np.dtype(">f4" if msg.is_bigendian else "<f4"), 1.0
    else:
        raise ValueError(f"depth image: encoding {msg.encoding!r} not supported (16UC1 mm or 32FC1 m)")
    rows = np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
    img = rows[:, : msg.width * dtype.itemsize].copy().view(dtype).reshape(msg.height, msg.width)
    return img.astype(np.uint16 if dtype.kind == "u" else np.float32), scale


def read_frames(reader: AnyReader, streams: BagStreams, topics: BagTopics, stamps: dict[str, set[int]],
                world_frame: str) -> dict[tuple[str, int], RGBDFrame]:
    """The RGB-D frames of the wanted (camera, stamp) captures, posed in ``world_frame``."""
    by_topic = {c.topic: c for c in reader.connections}
    role = {}
    for cam in stamps:
        role[topics.color.format(camera=cam)] = (cam, "color")
        role[topics.depth.format(camera=cam)] = (cam, "depth")
    conns = [by_topic[t] for t in role]
    parts: dict[tuple[str, int], dict] = {}
    for conn, _, raw in _messages(reader, conns, streams.path):
        cam, kind = role[conn.topic]
        try:
            msg = _decode(reader, conn, raw)
        except ValueError as exc:
            raise _named(exc, streams.path, conn.topic) from None
        t = stamp_ns(msg.header)
        if t in stamps[cam]:
            parts.setdefault((cam, t), {})[kind] = msg
    frames = {}
    for cam, wanted in stamps.items():
        for t in wanted:
            got = parts.get((cam, t), {})
            if "color" not in got or "depth" not in got:
                raise ValueError(f"{streams.path}: camera {cam!r} at {t * 1e-9:.6f} s lacks its "
                                 f"{'colour' if 'color' not in got else 'depth'} image with the same stamp")
            try:
                frames[(cam, t)] = _frame(streams, cam, t, got["color"], got["depth"], world_frame)
            except ValueError as exc:
                raise _named(exc, streams.path, f"camera {cam!r} at {t * 1e-9:.6f} s") from None
    return frames


def _frame(streams: BagStreams, cam: str, t: int, color, depth_msg, world_frame: str) -> RGBDFrame:
    info = streams.camera_info[cam][t]
    rgb = _rgb(color)
    depth, scale = _depth(depth_msg)
    if rgb.shape[:2] != depth.shape:
        raise ValueError(f"{streams.path}: camera {cam!r}: colour {rgb.shape[1]}x{rgb.shape[0]} and "
                         f"depth {depth.shape[1]}x{depth.shape[0]} differ (depth must be aligned)")
    try:
        world_T_cam = streams.tf.lookup(world_frame, color.header.frame_id, t)
    except TransformError as exc:
        raise ValueError(f"{streams.path}: camera {cam!r} pose: {exc}") from None
    K = np.asarray(info.k, dtype=np.float64).reshape(3, 3)
    camera = Camera.from_K(K, int(info.width), int(info.height), world_T_cam)
    return RGBDFrame(rgb, depth, camera, depth_scale=scale)


def _named(exc: ValueError, path: Path, where: str) -> ValueError:
    """``exc`` with the bag (and where in it) in its message, unless it names the bag already."""
    return exc if str(path) in str(exc) else ValueError(f"{path}: {where}: {exc}")
