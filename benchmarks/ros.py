"""ROS 2 layer speed: PointCloud2 serialisation and loopback latency (DDS backend).

Rows (each timed against its peer in the same run, interleaved):

- 100k-point cloud as PCL records: numpy -> PointCloud2 -> CDR bytes -> numpy, against one plain
  memcpy of the same 1.6 MB (the limit); goal: at least 50 % of memcpy throughput (ratio <= 2);
- the same with separate xyz / rgb float arrays (to_pointcloud2 / from_pointcloud2, colour packing
  included), against the same memcpy (no goal: the per-point conversions dominate);
- serialising that message with our compiled codec, against rosbags' serialize_cdr and against
  cyclonedds' own serialisation machines (the 116 ms path the adapter replaces);
- publish-to-callback latency of the 1.6 MB cloud between two processes on loopback (a publisher
  subprocess stamps CLOCK_MONOTONIC into the header; the subscriber's callback reads it), p50, p99;
- one policy step through the node graph (coarse_localizer, viewpoint_planner, zoom_renderer,
  action_inference as DDS processes on loopback: the cloud published -> the target pose received)
  against ``ActiveVLAPolicy.step`` on the same cloud in this process, in alternating blocks of
  steps, each after the same idle pause (as between a robot's motions); goal: at most 1.2x. The
  cloud is the synthetic table scene seen by the RLBench-like rig at 128 x 128 and fused as
  pointcloud_fusion does; the model is the shipped checkpoint when it is there, else an untrained
  one of the default size. Both sides use one torch thread; the nodes' RViz
  previews and markers are off (``visualize: false``), so both do the same work.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .common import Report, Row, interleaved_medians

N_POINTS = 100_000

_PUBLISHER = r'''
import sys, time
import numpy as np
from activevla_ros.conversions import make_header, records_to_pointcloud2
from activevla_ros.runtime import Node, create_runtime, qos

count, period = int(sys.argv[1]), float(sys.argv[2])
rt = create_runtime([])
node = Node("bench_cloud_publisher", rt)
pub = node.create_publisher(records_to_pointcloud2(np.zeros((1, 4), np.float32)).__class__, "/bench/cloud",
                            qos.RELIABLE)
records = np.random.default_rng(0).random((N_POINTS, 4), dtype=np.float32)
if not pub.wait_for_subscribers(1, 20.0):
    sys.exit("no subscriber")
time.sleep(0.5)
for i in range(count):
    msg = records_to_pointcloud2(records, make_header("world", time.monotonic_ns()))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(time.monotonic_ns(), 1_000_000_000)
    pub.publish(msg)
    time.sleep(period)
time.sleep(0.5)
rt.shutdown()
'''.replace("N_POINTS", str(N_POINTS))


def _clouds():
    from activevla_ros import conversions as cv

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(N_POINTS, 3)).astype(np.float32)
    rgb = rng.random((N_POINTS, 3), dtype=np.float32)
    records = np.empty((N_POINTS, 4), np.float32)
    records[:, :3] = xyz
    records[:, 3].view(np.uint32)[:] = rng.integers(0, 1 << 24, N_POINTS, dtype=np.uint32)
    return cv, xyz, rgb, records


def _serialisation_rows(report: Report, repeats: int) -> None:
    from cyclonedds.idl._main import IDL
    from rosbags.typesys import Stores, get_typestore

    cv, xyz, rgb, records = _clouds()
    cls = type(cv.records_to_pointcloud2(records[:1]))
    dst = np.empty_like(records)

    def records_path():
        msg = cv.records_to_pointcloud2(records)
        return cv.pointcloud2_records(cls.deserialize(msg.serialize()))

    def arrays_path():
        return cv.from_pointcloud2(cls.deserialize(cv.to_pointcloud2(xyz, rgb).serialize()))

    def memcpy():
        np.copyto(dst, records)

    t = interleaved_medians({"records": records_path, "arrays": arrays_path, "memcpy": memcpy}, repeats)
    mb = records.nbytes / 1e6
    report.add(Row("PointCloud2 100k records: numpy->msg->bytes->numpy vs memcpy (goal >=50% of memcpy "
                   "throughput, ratio <= 2)", t["records"], "memcpy 1.6 MB", t["memcpy"], goal_ratio=2.0,
                   extra={"MB": round(mb, 2), "ours_GB_s": round(mb / 1e3 / t["records"], 2)}))
    report.add(Row("PointCloud2 100k xyz+rgb arrays: to_pointcloud2->bytes->from_pointcloud2 vs memcpy",
                   t["arrays"], "memcpy 1.6 MB", t["memcpy"],
                   extra={"note": "includes colour packing/unpacking per point"}))

    # Serialising one message: our codec vs rosbags vs cyclonedds' stock machines.
    msg = cv.records_to_pointcloud2(records)
    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    ref = T["sensor_msgs/msg/PointCloud2"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                        frame_id="world"),
        height=1, width=N_POINTS,
        fields=[T["sensor_msgs/msg/PointField"](name=f.name, offset=f.offset, datatype=f.datatype, count=1)
                for f in msg.fields],
        is_bigendian=False, point_step=16, row_step=16 * N_POINTS, data=records.view(np.uint8).reshape(-1),
        is_dense=True)
    t = interleaved_medians({"ours": msg.serialize,
                             "rosbags": lambda: store.serialize_cdr(ref, "sensor_msgs/msg/PointCloud2")},
                            repeats)
    report.add(Row("serialise 1.6 MB PointCloud2: compiled codec vs rosbags serialize_cdr", t["ours"],
                   "rosbags", t["rosbags"]))
    stock_msg = cls(**{f: getattr(msg, f) for f in cls.__ros_fields__})
    stock_msg.data = bytes(msg.data)  # the stock machine iterates the payload: 1.6 M Python ints
    idl = cls.__idl__
    stock = interleaved_medians({"ours": msg.serialize,
                                 "stock": lambda: IDL.serialize(idl, stock_msg, use_version_2=False)},
                                max(2, repeats // 10), warmup=1)
    report.add(Row("serialise 1.6 MB PointCloud2: compiled codec vs cyclonedds' own machines", stock["ours"],
                   "cyclonedds stock", stock["stock"]))


def _latency_rows(report: Report, count: int) -> None:
    from activevla_ros.conversions import stamp_to_ns
    from activevla_ros.interfaces import PointCloud2
    from activevla_ros.runtime import Node, create_runtime, qos

    domain = 200 + os.getpid() % 30
    env = dict(os.environ, ACTIVEVLA_MIDDLEWARE="dds", ROS_DOMAIN_ID=str(domain))
    latencies: list[float] = []
    rt = create_runtime([], domain_id=domain)
    try:
        node = Node("bench_cloud_subscriber", rt)
        def on_cloud(msg):
            latencies.append((time.monotonic_ns() - stamp_to_ns(msg.header.stamp)) * 1e-9)

        node.create_subscription(PointCloud2, "/bench/cloud", on_cloud, qos.RELIABLE)
        proc = subprocess.Popen([sys.executable, "-c", _PUBLISHER, str(count), "0.05"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        rt.spin_until(lambda: len(latencies) >= count or proc.poll() is not None, 30 + count * 0.2)
        rt.spin(0.2)
        proc.wait(timeout=30)
    finally:
        rt.shutdown()
    if not latencies:
        report.notes.append("latency: no sample arrived (publisher process failed)")
        return
    lat = sorted(latencies)
    p50 = statistics.median(lat)
    p99 = lat[min(len(lat) - 1, int(round(0.99 * (len(lat) - 1))))]
    extra = {"samples": len(lat), "p99_ms": round(p99 * 1e3, 2), "max_ms": round(lat[-1] * 1e3, 2)}
    report.add(Row("loopback publish->callback latency, 1.6 MB PointCloud2, two processes, p50", p50,
                   extra=extra))
    report.add(Row("loopback publish->callback latency, 1.6 MB PointCloud2, two processes, p99", p99))


GRAPH_STEP_NODES = ("coarse_localizer", "viewpoint_planner", "zoom_renderer", "action_inference")
GRAPH_STEP_GOAL = 1.2
BLOCK = 4  # timed steps per block (graph block, then in-process block)
INSTRUCTION = "put the red block on the green block"


def _step_checkpoint(tmp: Path) -> tuple[Path, str]:
    shipped = Path(__file__).resolve().parents[1] / "checkpoints" / "activevla-sim"
    if (shipped / "model.safetensors").is_file():
        return shipped, "shipped checkpoint"
    import torch

    from activevla_core.model import ActiveVLAModel, ModelConfig
    from activevla_core.policy import PolicyConfig, write_policy_config

    torch.manual_seed(0)
    ActiveVLAModel(ModelConfig()).save_pretrained(tmp)
    write_policy_config(tmp, PolicyConfig())
    return tmp, "untrained model of the default size"


def _rig_cloud(config):
    """The synthetic table scene rendered by the RLBench-like rig (128 x 128 RGB-D, millimetre depth)
    and fused over the workspace as pointcloud_fusion does."""
    from activevla_core.cameras import Camera
    from activevla_core.fusion import RGBDFrame, fuse_rgbd
    from activevla_core.render import render
    from activevla_core.synthetic import table_scene

    rig = {"front": ((1.45, 0.0, 0.75), (0.45, 0.0, 0.05), (0, 0, 1)),
           "left_shoulder": ((0.1, 0.7, 0.9), (0.55, 0.0, 0.0), (0, 0, 1)),
           "right_shoulder": ((0.1, -0.7, 0.9), (0.55, 0.0, 0.0), (0, 0, 1)),
           "overhead": ((0.5, 0.0, 1.35), (0.5, 0.0, 0.0), (1, 0, 0))}
    cams = [Camera.look_at(e, t, u, fov_deg=60.0, width=128, height=128) for e, t, u in rig.values()]
    views = render(table_scene(60_000, seed=1).cloud, cams, radius_m=0.004).numpy()
    frames = [RGBDFrame(np.clip(np.round(v[:3].transpose(1, 2, 0) * 255), 0, 255).astype(np.uint8),
                        np.where(v[3] > 0, np.round(v[3] * 1000), 0).astype(np.uint16), c, depth_scale=0.001)
              for c, v in zip(cams, views)]
    return fuse_rgbd(frames, config.bounds_array, config.voxel_size)


def _graph_step_rows(report: Report, repeats: int) -> None:
    import tempfile
    import threading

    import torch

    from activevla_core.policy import ActiveVLAPolicy
    from activevla_ros import interfaces as m
    from activevla_ros.conversions import cloud_to_pointcloud2, make_header
    from activevla_ros.graph_launcher import ProcessLauncher, launch_plan
    from activevla_ros.runtime import Node, create_runtime, qos, time_to_ns

    with tempfile.TemporaryDirectory() as tmp:
        checkpoint, which = _step_checkpoint(Path(tmp))
        torch.set_num_threads(1)  # as the nodes (torch_threads: 1)
        policy = ActiveVLAPolicy.from_pretrained(checkpoint)
        cloud = _rig_cloud(policy.config)
        domain = 170 + os.getpid() % 30
        plan = launch_plan("robot", checkpoint=str(checkpoint), nodes=list(GRAPH_STEP_NODES),
                           overrides={"gate_on_controller": "false", "visualize": "false"})
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), OMP_NUM_THREADS="1")
        with open(os.devnull, "w") as sink:
            launcher = ProcessLauncher(plan, env=env, out=sink)
            thread = threading.Thread(target=launcher.run, daemon=True)
            thread.start()
            rt = create_runtime([], domain_id=domain)
            try:
                node = Node("bench_graph_step", rt)
                cloud_pub = node.create_publisher(m.PointCloud2, "/activevla/points", qos.RELIABLE.with_depth(5))
                node.create_publisher(m.String, "/activevla/instruction", qos.LATCHED).publish(
                    m.String(data=INSTRUCTION))
                targets: dict[int, float] = {}
                graph_times: list[float] = []
                inproc_times: list[float] = []
                reporting: set[str] = set()
                node.create_subscription(m.PoseStamped, "/activevla/target_pose",
                                         lambda msg: targets.setdefault(time_to_ns(msg.header.stamp),
                                                                        time.perf_counter()), qos.RELIABLE)
                node.create_subscription(m.DiagnosticArray, "/diagnostics",
                                         lambda msg: reporting.update(s.name for s in msg.status), qos.RELIABLE)
                if not rt.spin_until(lambda: set(GRAPH_STEP_NODES) <= reporting
                                     and cloud_pub.get_subscription_count() >= 3, 180):
                    report.notes.append(f"graph step: the nodes did not come up (reporting: {sorted(reporting)})")
                    return
                rt.spin(1.0)  # the latched instruction reaches both localizer readers
                stamp = [time.time_ns()]

                def graph_step() -> float:
                    stamp[0] += 100_000_000
                    s = stamp[0]
                    msg = cloud_to_pointcloud2(cloud, make_header("world", s))
                    t0 = time.perf_counter()
                    cloud_pub.publish(msg)
                    if not rt.spin_until(lambda: s in targets, 60):
                        raise RuntimeError(f"graph step: no target pose for cloud {s} within 60 s")
                    return targets[s] - t0

                def inproc_step() -> float:
                    t0 = time.perf_counter()
                    policy.step(cloud, INSTRUCTION)
                    return time.perf_counter() - t0

                # Blocks of steps, graph then in-process, each step after the same idle pause: each
                # side runs as it would alone (its caches its own, as between a robot's motions), and
                # machine noise reaches both. A block's first step is a warm-up.
                for _ in range(max(2, repeats // BLOCK)):
                    for step, times in ((graph_step, graph_times), (inproc_step, inproc_times)):
                        for k in range(BLOCK + 1):
                            rt.spin(0.2)  # nodes idle again (diagnostics, timers), as between motions
                            elapsed = step()
                            if k:
                                times.append(elapsed)
            finally:
                launcher.request_stop()
                thread.join(60)
                rt.shutdown()
    report.add(Row("one policy step through the node graph (4 nodes, DDS loopback: cloud published -> target "
                   "pose received) vs ActiveVLAPolicy.step in-process (goal <= 1.2x)", statistics.median(graph_times),
                   "ActiveVLAPolicy.step, same cloud", statistics.median(inproc_times), goal_ratio=GRAPH_STEP_GOAL,
                   extra={"points": len(cloud), "model": which, "steps": len(graph_times),
                          "graph_p90_ms": round(float(np.percentile(graph_times, 90)) * 1e3, 1),
                          "inproc_p90_ms": round(float(np.percentile(inproc_times, 90)) * 1e3, 1)}))


def run(args) -> Report:
    report = Report("ros")
    quick = bool(getattr(args, "quick", False))
    repeats = max(3, int(getattr(args, "repeats", 20)) // (4 if quick else 1))
    _serialisation_rows(report, repeats)
    _latency_rows(report, 20 if quick else 100)
    _graph_step_rows(report, max(3, repeats // 2))
    report.notes.append(f"DDS backend (Cyclone DDS {_cyclonedds_version()}); latency: publisher subprocess "
                        "-> subscriber in this process, same host, loopback; timestamps are CLOCK_MONOTONIC")
    return report


def _cyclonedds_version() -> str:
    from importlib.metadata import version

    return version("cyclonedds")
