"""The closed loop over DDS: sim_bridge + the six graph nodes as processes, run episode by episode.

:class:`ClosedLoop` starts graph_launcher's ``sim`` plan as child processes on a private
ROS_DOMAIN_ID and watches the topics as RViz would (:class:`GraphMonitor`, one :class:`StepRecord`
per step, keyed by the step's cloud stamp). :meth:`ClosedLoop.run_episode` runs one (task, seed):

1. publish ``/sim/reset``; the sim answers on ``/sim/task_instruction`` and re-sends ``/tf_static``
   stamped with the sim time its new world starts at (sim time never goes back: the episode's steps
   are those stamped after it);
2. once a cloud of the new world is on ``/activevla/points``, publish the instruction on
   ``/activevla/instruction``. A different text preempts the running step; the same text (the task
   again) needs nothing, as the localizer starts a step on every cloud newer than the controller's
   last motion. An old step cannot act in the new world: sim_bridge drops trajectories stamped
   before its reset, and a motion the controller still runs for the old world is ended on
   ``/activevla/stop`` (whose halt also moves ``motion_end`` past the reset);
3. record the new world's steps until ``/sim/success`` turns true, ``max_steps`` steps have
   finished, or ``episode_timeout_s`` (wall) has passed.

A node process that exits raises :class:`GraphError` naming it, with the tail of its log.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from activevla_core.model.checkpoint import read_metrics
from activevla_ros import interfaces as m
from activevla_ros.conversions import (
    camera_from_camera_info,
    from_image,
    matrices_from_pose_array,
    matrix_from_pose,
    matrix_from_transform,
    point_from_msg,
)
from activevla_ros.graph_launcher import ProcessLauncher, launch_plan
from activevla_ros.nodes.graph import CLOUD, LATCHED_READER, NODE_NAMES
from activevla_ros.nodes.messages import BUSY, CANCELLED, IDLE, parse_action_flags, parse_controller_state, parse_step
from activevla_ros.runtime import Node, create_runtime, qos, time_to_ns

from .config import STATIC_CAMERAS
from .tasks import task_class

NODES = ("sim_bridge", *NODE_NAMES)
# Stage of each node's OK diagnostic ``stage_ms`` (the latency table's rows, in pipeline order).
STAGE_OF = {"pointcloud_fusion": "fusion", "coarse_localizer": "coarse", "viewpoint_planner": "planner",
            "zoom_renderer": "zoom", "action_inference": "inference", "arm_controller": "controller"}
STAGES = (*STAGE_OF.values(), "step")
FRONT = "front"


def parse_stamp(text) -> int:
    """Nanoseconds of a diagnostic ``stamp`` value: ``sec.nanosec`` (fmt_stamp) or integer ns; 0 if neither."""
    sec, dot, frac = str(text).strip().partition(".")
    if not sec.isdigit() or (dot and not frac.isdigit()):
        return 0
    return int(sec) * 1_000_000_000 + int(frac.ljust(9, "0")[:9]) if dot else int(sec)


@dataclass
class StepRecord:
    """One step of the graph: what each topic said with the step's stamp (the cloud's, sim ns)."""

    stamp: int
    instruction: str = ""  # from the step announcement ('' until it arrived)
    result: str = ""  # the controller's: done / refused / timeout / stopped / preempted; or 'cancelled'
    reason: str = ""
    critical_point: np.ndarray | None = None  # (3,) world
    view_poses: np.ndarray | None = None  # (K, 4, 4) world_T_cam of the fine views, best first
    target: np.ndarray | None = None  # (4, 4) world_T_tcp
    gripper_open: bool | None = None
    avoid_collision: bool | None = None
    coarse_preview: np.ndarray | None = None  # (H, W, 3) uint8 from /activevla/coarse/preview
    fine_preview: np.ndarray | None = None  # (H, W', 3) uint8 from /activevla/fine/preview
    view_markers: object = None  # visualization_msgs/MarkerArray of /activevla/view_markers
    target_markers: object = None  # ... of /activevla/target_markers
    front: tuple | None = None  # (rgb (H, W, 3) uint8, Camera with world_T_cam) at the stamp
    trajectory: bool = False  # a JointTrajectory with this stamp (and points) reached the arm's topic
    joints_at_end: tuple | None = None  # (names, positions) of /joint_states when the controller reported
    stage_ms: dict = field(default_factory=dict)  # STAGES -> milliseconds
    wall: dict = field(default_factory=dict)  # event -> time.monotonic() at the monitor


def _rgb8(msg):
    if msg.encoding != "rgb8":
        raise ValueError(f"preview: expected rgb8, got {msg.encoding!r}")
    return np.array(from_image(msg))


class GraphMonitor:
    """What the runner sees of the graph: one subscription per topic on ``node``, step parts kept
    by stamp (callbacks run in the spinning thread, one at a time)."""

    # topic -> (type, StepRecord attribute, conversion); the message (or its first marker) has the stamp
    PARTS = {"/activevla/critical_point": (m.PointStamped, "critical_point", point_from_msg),
             "/activevla/views": (m.PoseArray, "view_poses", matrices_from_pose_array),
             "/activevla/target_pose": (m.PoseStamped, "target", matrix_from_pose),
             "/activevla/action_flags": (m.JointState, "flags", parse_action_flags),
             "/activevla/coarse/preview": (m.Image, "coarse_preview", _rgb8),
             "/activevla/fine/preview": (m.Image, "fine_preview", _rgb8),
             "/activevla/view_markers": (m.MarkerArray, "view_markers", None),
             "/activevla/target_markers": (m.MarkerArray, "target_markers", None),
             "/arm_controller/joint_trajectory": (m.JointTrajectory, "trajectory", lambda msg: bool(msg.points))}

    def __init__(self, node):
        self.reporting: set[str] = set()
        self.errors: dict[str, str] = {}  # node -> its last WARN / ERROR message
        self.instructions: list[str] = []
        self.success: list[bool] = []
        self.world_starts: list[int] = []  # the stamp of each /tf_static sample: the sim's resets
        self.cloud_stamp = 0
        self.controller = None  # the last ControllerState
        self.joints: tuple[list[str], np.ndarray] | None = None
        self.sim_ns = 0  # sim time of the last joint state
        self.steps: dict[int, StepRecord] = {}
        self.floor = 0  # nothing older than this (the current world's start) is recorded
        self._stages: dict[int, dict[str, float]] = {}
        self._images: dict[int, tuple[np.ndarray, float]] = {}
        self._front_info = self._front_T = None
        for topic, (cls, attr, convert) in self.PARTS.items():
            node.create_subscription(cls, topic, self._part(attr, convert), qos.RELIABLE)
        state = LATCHED_READER.with_depth(50)
        latched = qos.LATCHED.with_depth(10)
        for topic, cls, profile, callback in (
                ("/activevla/step", m.DiagnosticArray, state, self.on_step),
                ("/activevla/controller/state", m.DiagnosticArray, state, self.on_controller_state),
                ("/activevla/points", m.PointCloud2, CLOUD, self.on_points),
                ("/diagnostics", m.DiagnosticArray, qos.RELIABLE.with_depth(200), self.on_diagnostics),
                ("/joint_states", m.JointState, qos.RELIABLE, self.on_joint_states),
                (f"/{FRONT}/color/image_raw", m.Image, qos.RELIABLE.with_depth(5), self.on_front_image),
                (f"/{FRONT}/color/camera_info", m.CameraInfo, qos.RELIABLE.with_depth(5), self.on_front_info),
                ("/tf_static", m.TFMessage, qos.TF_STATIC.with_depth(10), self.on_tf_static),
                ("/sim/task_instruction", m.String, latched, lambda msg: self.instructions.append(msg.data)),
                ("/sim/success", m.Bool, latched, lambda msg: self.success.append(bool(msg.data)))):
            node.create_subscription(cls, topic, callback, profile)

    # ---------------------------------------------------------------- steps
    def _step(self, msg) -> StepRecord | None:
        stamp = time_to_ns(msg.header.stamp)
        if stamp < max(self.floor, 1):
            return None
        return self.steps.setdefault(stamp, StepRecord(stamp))

    def _part(self, attr: str, convert):
        def on_part(msg) -> None:
            head = msg.markers[0] if attr.endswith("markers") and msg.markers else msg
            rec = self._step(head) if hasattr(head, "header") else None
            if rec is not None:
                value = msg if convert is None else convert(msg)
                if attr == "flags":
                    rec.gripper_open, rec.avoid_collision = value
                elif value is False:  # an empty trajectory (a halt): no step's motion
                    return
                else:
                    setattr(rec, attr, value)
                rec.wall.setdefault(attr, time.monotonic())
        return on_part

    def forget_before(self, stamp: int) -> None:
        """A new world starts at ``stamp``: nothing older is recorded from now on."""
        self.floor = stamp
        for table in (self.steps, self._stages, self._images):
            for s in [s for s in table if s < stamp]:
                del table[s]

    def steps_since(self, stamp: int) -> list[StepRecord]:
        return [self.steps[s] for s in sorted(self.steps) if s >= stamp]

    def finalize(self, rec: StepRecord) -> StepRecord:
        """Attach what is keyed by the step's stamp elsewhere (stage times, the front image) and the
        latencies measured here."""
        rec.stage_ms.update(self._stages.get(rec.stamp, {}))
        self._attach_front(rec)
        w = rec.wall
        if "controller" not in rec.stage_ms and "trajectory" in w and "target" in w:
            rec.stage_ms["controller"] = 1e3 * (w["trajectory"] - w["target"])  # pose in -> trajectory out
        done = w.get("trajectory", w.get("end"))
        if "image" in w and done is not None:
            rec.stage_ms["step"] = 1e3 * (done - w["image"])  # camera image -> trajectory (or refusal)
        return rec

    def _attach_front(self, rec: StepRecord) -> None:
        if rec.front is None and rec.stamp in self._images and self._front_info is not None \
                and self._front_T is not None:
            rgb, wall = self._images[rec.stamp]
            rec.front = (rgb, camera_from_camera_info(self._front_info, self._front_T))
            rec.wall["image"] = wall

    def on_step(self, msg) -> None:
        ann, rec = parse_step(msg), self._step(msg)
        if rec is None:
            return
        if ann.state == CANCELLED:
            rec.result = rec.result or CANCELLED
        elif not rec.instruction:
            rec.instruction = ann.instruction
            rec.wall["started"] = time.monotonic()
            self._attach_front(rec)

    def on_controller_state(self, msg) -> None:
        self.controller = state = parse_controller_state(msg)
        rec = self.steps.get(state.step)
        if rec is not None and state.state == IDLE and state.result and not rec.result:
            rec.result, rec.reason, rec.joints_at_end = state.result, state.reason, self.joints
            rec.wall["end"] = time.monotonic()

    # ---------------------------------------------------------------- state
    def on_points(self, msg) -> None:
        self.cloud_stamp = max(self.cloud_stamp, time_to_ns(msg.header.stamp))

    def on_diagnostics(self, msg) -> None:
        for status in msg.status:
            self.reporting.add(status.name)
            if status.level != b"\x00":
                self.errors[status.name] = status.message
                continue
            values = {kv.key: kv.value for kv in status.values}
            stage, stamp = STAGE_OF.get(status.name), parse_stamp(values.get("stamp", ""))
            if stage and stamp >= max(self.floor, 1) and "stage_ms" in values:
                try:
                    self._stages.setdefault(stamp, {})[stage] = float(values["stage_ms"])
                except ValueError:
                    pass  # not a number: no latency sample
        while len(self._stages) > 500:  # fusion reports every cloud: keep the recent ones
            del self._stages[min(self._stages)]

    def on_joint_states(self, msg) -> None:
        self.joints = (list(msg.name), np.asarray(msg.position, dtype=np.float64))
        self.sim_ns = time_to_ns(msg.header.stamp)

    def on_front_image(self, msg) -> None:
        stamp = time_to_ns(msg.header.stamp)
        if msg.encoding == "rgb8" and stamp >= self.floor:
            self._images[stamp] = (np.array(from_image(msg)), time.monotonic())
            while len(self._images) > 64:
                del self._images[min(self._images)]

    def on_front_info(self, msg) -> None:
        self._front_info = msg

    def on_tf_static(self, msg) -> None:
        for t in msg.transforms:
            if t.child_frame_id == f"{FRONT}_color_optical_frame":
                self._front_T = matrix_from_transform(t)
        stamp = max((time_to_ns(t.header.stamp) for t in msg.transforms), default=0)
        if stamp and (not self.world_starts or stamp > self.world_starts[-1]):
            self.world_starts.append(stamp)


class GraphError(RuntimeError):
    """A node process died, or the graph did not come up or answer in time."""


def checkpoint_rig(checkpoint: str | Path) -> tuple[int, int, tuple[str, ...]]:
    """(width, height, cameras) of the rig the checkpoint was trained on (its ``metrics.json``), or
    128 x 128 with the four static cameras when it does not say."""
    rig = (read_metrics(checkpoint).get("data") or {}).get("rig") or {}
    return int(rig.get("width") or 128), int(rig.get("height") or 128), tuple(rig.get("cameras") or STATIC_CAMERAS)


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How the graph starts and how long an episode may take. The rig (``width``, ``height``,
    ``cameras``; 0 / () = the checkpoint's training rig) and ``real_time_factor`` (sim s per wall s)
    go to sim_bridge; ``overrides`` are extra ``-p name:=value`` for every node."""

    checkpoint: str
    width: int = 0
    height: int = 0
    cameras: tuple[str, ...] = ()
    real_time_factor: float = 1.0
    camera_hz: float = 5.0
    max_steps: int = 10
    episode_timeout_s: float = 120.0
    startup_timeout_s: float = 240.0
    reset_timeout_s: float = 30.0
    domain_id: int = 0  # 0: one derived from the process id (so parallel runs do not meet)
    overrides: dict = field(default_factory=dict)

    def __post_init__(self):
        if not Path(self.checkpoint).is_dir():
            raise ValueError(f"checkpoint {self.checkpoint}: no such folder")
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps: expected a positive integer, got {self.max_steps!r}")
        for name in ("real_time_factor", "camera_hz", "episode_timeout_s", "startup_timeout_s", "reset_timeout_s"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"domain_id: expected 0 (automatic) or a ROS_DOMAIN_ID 1..232, got {self.domain_id}")

    def rig(self) -> tuple[int, int, tuple[str, ...]]:
        w, h, cams = checkpoint_rig(self.checkpoint)
        return self.width or w, self.height or h, tuple(self.cameras) or cams

    def domain(self) -> int:
        return self.domain_id or 1 + (os.getpid() * 31 + zlib.crc32(b"closed_loop")) % 229


@dataclass
class EpisodeResult:
    task: str
    seed: int
    instruction: str
    success: bool
    reason: str  # why it failed ('' on success)
    wall_s: float
    world_start: int  # sim time (ns) the episode's world started at
    sim_s: float = 0.0  # sim time the episode lasted (wall_s / sim_s: how far behind real time the sim ran)
    steps: list[StepRecord] = field(default_factory=list)


class ClosedLoop:
    """sim_bridge + the six nodes as DDS processes, and a monitor node in this process.

    ::

        with ClosedLoop(ClosedLoopConfig("checkpoints/activevla-sim")) as loop:
            result = loop.run_episode("press_button", seed=10_000)
    """

    def __init__(self, config: ClosedLoopConfig, log=None):
        self.config = config
        self.log = log  # a text stream for the nodes' output (None: discarded, only kept for errors)
        self.launcher = None
        self.runtime = None
        self.monitor: GraphMonitor | None = None
        self.instruction = ""
        self._thread: threading.Thread | None = None
        self._closing = False

    # ---------------------------------------------------------------- processes
    def plan(self) -> list:
        """The launch plan: the ``sim`` plan with this rig, rate and checkpoint."""
        w, h, cams = self.config.rig()
        shared = {"cameras": "[" + ",".join(cams) + "]", **{k: str(v) for k, v in self.config.overrides.items()}}
        plan = launch_plan("sim", checkpoint=self.config.checkpoint, overrides=shared)
        sim = {"width": str(w), "height": str(h), "camera_hz": str(self.config.camera_hz),
               "real_time_factor": str(self.config.real_time_factor)}
        return [dataclasses.replace(n, overrides={**n.overrides, **sim}) if n.name == "sim_bridge" else n
                for n in plan]

    def start(self) -> ClosedLoop:
        """Start every process and wait until each node reports on /diagnostics (GraphError if not)."""
        domain = self.config.domain()
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), OMP_NUM_THREADS="1")
        self.launcher = ProcessLauncher(self.plan(), env=env, out=self.log or open(os.devnull, "w"))  # noqa: SIM115
        self._thread = threading.Thread(target=self.launcher.run, name="graph-launcher", daemon=True)
        self._thread.start()
        self.runtime = create_runtime([], domain_id=domain)
        node = self.node = Node("closed_loop_monitor", self.runtime)
        self.monitor = GraphMonitor(node)
        self.reset_pub = node.create_publisher(m.String, "/sim/reset", qos.RELIABLE)
        self.instruction_pub = node.create_publisher(m.String, "/activevla/instruction", qos.LATCHED)
        self.stop_pub = node.create_publisher(m.Empty, "/activevla/stop", qos.RELIABLE)
        mon = self.monitor

        def ready():
            return (set(NODES) <= mon.reporting and mon.cloud_stamp > 0 and self.reset_pub.get_subscription_count()
                    and self.instruction_pub.get_subscription_count() and self.stop_pub.get_subscription_count())

        self._wait(ready, self.config.startup_timeout_s,
                   lambda: f"the graph did not come up within {self.config.startup_timeout_s:.0f} s "
                           f"(reporting: {sorted(mon.reporting)}, missing: {sorted(set(NODES) - mon.reporting)})")
        return self

    def __enter__(self) -> ClosedLoop:
        try:
            return self.start() if self.launcher is None else self
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_alive(self) -> None:
        if self.launcher is None or self._closing:
            return
        exited = {n: p.poll() for n, p in list(self.launcher.procs.items()) if p.poll() is not None}
        if exited:  # the launcher stops the rest when one exits: name the one that failed first
            name = min(exited, key=lambda n: exited[n] in (0, -signal.SIGINT))
            raise GraphError(f"node {name} exited with status {exited[name]} (exited: {exited}); its last "
                             f"output:\n{self.launcher.tail(name)}")

    def _spin(self, seconds: float) -> None:
        self.runtime.spin(seconds)
        self._check_alive()

    def _wait(self, predicate, timeout_s: float, what) -> None:
        end = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > end:
                raise GraphError(what() if callable(what) else what)
            self._spin(0.05)

    def close(self) -> dict[str, int]:
        """Stop every process (SIGINT, then SIGKILL after 10 s); their exit codes."""
        self._closing = True
        codes: dict[str, int] = {}
        if self.launcher is not None:
            self.launcher.request_stop()
            if self._thread is not None:
                self._thread.join(60.0)
            codes = {n: p.returncode for n, p in self.launcher.procs.items()}
        if self.runtime is not None:
            self.runtime.shutdown()
            self.runtime = None
        return codes

    # ---------------------------------------------------------------- episodes
    def run_episode(self, task: str, seed: int, variation: int | None = None,
                    max_steps: int | None = None) -> EpisodeResult:
        """One episode of ``task`` on sim seed ``seed``, at most ``max_steps`` steps (default: the
        config's); see the module docstring for the rules."""
        task_class(task)  # an unknown name fails here, listing the valid ones
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        if self.monitor is None:
            raise ValueError("run_episode: start() the closed loop first")
        mon, cfg = self.monitor, self.config
        limit = cfg.max_steps if max_steps is None else max_steps
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise ValueError(f"max_steps: expected a positive integer, got {limit!r}")
        t0 = time.monotonic()
        n_instructions, n_worlds = len(mon.instructions), len(mon.world_starts)
        request = {"task": task, "seed": int(seed), **({} if variation is None else {"variation": int(variation)})}
        self.reset_pub.publish(m.String(data=json.dumps(request)))
        self._wait(lambda: len(mon.instructions) > n_instructions and len(mon.world_starts) > n_worlds,
                   cfg.reset_timeout_s, lambda: f"sim_bridge did not reset to {request} within "
                   f"{cfg.reset_timeout_s:.0f} s (its last error: {mon.errors.get('sim_bridge', 'none')})")
        start, instruction = mon.world_starts[-1], mon.instructions[-1]
        mon.forget_before(start)
        self._wait(lambda: mon.cloud_stamp >= start, cfg.reset_timeout_s,
                   "no cloud of the new scene on /activevla/points (is pointcloud_fusion dropping the images? "
                   f"its last error: {mon.errors.get('pointcloud_fusion', 'none')})")
        if instruction != self.instruction:
            self.instruction_pub.publish(m.String(data=instruction))
            self.instruction = instruction
        stopped: set[int] = set()
        end, limit_at = t0 + cfg.episode_timeout_s, None
        success, reason = False, ""
        while True:
            self._spin(0.05)
            c = mon.controller
            if c is not None and c.state == BUSY and 0 < c.step < start and c.step not in stopped:
                self.stop_pub.publish(m.Empty())  # a motion planned in the previous world
                stopped.add(c.step)
            # The reset's own /sim/success sample came before the new world's cloud: this is the new world's.
            if mon.success and mon.success[-1]:
                success = True
                break
            finished = [s for s in mon.steps_since(start) if s.result and s.instruction == instruction]
            if len(finished) >= limit:
                limit_at = limit_at or time.monotonic()
                if time.monotonic() - limit_at > 0.5:  # room for a success sample on its way
                    reason = f"no success after {limit} steps"
                    break
            if time.monotonic() > end:
                reason = f"no success within {cfg.episode_timeout_s:.0f} s ({len(finished)} steps finished)"
                break
        # The episode's steps: announced with its instruction (a step started just before a new
        # instruction reached the localizer is the old task's), up to the step limit.
        last = finished[limit - 1].stamp if len(finished) >= limit and not success else None
        steps = [mon.finalize(s) for s in mon.steps_since(start)
                 if s.instruction == instruction and (last is None or s.stamp <= last)]
        return EpisodeResult(task, int(seed), instruction, success, reason, time.monotonic() - t0, start,
                             max(0, mon.sim_ns - start) * 1e-9, steps)
