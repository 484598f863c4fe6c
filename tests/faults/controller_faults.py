"""Fault scenarios on the arm controller alone (in this process over DDS): garbage on each of its
inputs, and targets it must refuse (outside the workspace box, beyond the arm's reach, orientations
the joint limits forbid) sent straight to ``/activevla/target_pose``, bypassing the policy.

Every trajectory it publishes goes through the limit checker; a reachable target's trajectory must
end where pybullet's forward kinematics (an independent solver) puts the target.
"""

from __future__ import annotations

import time

import numpy as np
import pybullet as pb

from activevla_ros import interfaces as m
from activevla_ros.conversions import make_header, pose_stamped_from_matrix, to_joint_state
from activevla_ros.nodes.messages import action_flags_message, parse_controller_state, step_message
from activevla_ros.runtime import Node, create_runtime, qos

from .garbage import garbage
from .limits import ArmLimits, TrajectoryLimitChecker, stamp_ns
from .outcome import Outcome

OFFSET = np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.2])  # home + this: a reachable pose


def pybullet_tcp(model, q) -> np.ndarray:
    """world_T_tcp (4, 4) from pybullet's forward kinematics of the model's URDF."""
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(model.urdf_path), useFixedBase=True, physicsClientId=client)
        info = [pb.getJointInfo(body, i, physicsClientId=client) for i in range(pb.getNumJoints(body,
                                                                                               physicsClientId=client))]
        joints = {j[1].decode(): j[0] for j in info}
        links = {j[12].decode(): j[0] for j in info}
        for name, value in zip(model.urdf_arm_joint_names, q):
            pb.resetJointState(body, joints[name], float(value), physicsClientId=client)
        state = pb.getLinkState(body, links[model.tcp_frame], computeForwardKinematics=True, physicsClientId=client)
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        T[:3, 3] = state[4]
        return T
    finally:
        pb.disconnect(client)


class ControllerBench:
    """arm_controller plus a tester node: announcements, targets, flags, joint states in; trajectories
    (limit-checked), states and the drop count out."""

    def __init__(self, domain: int, model, speed_scale: float = 1.0):
        from activevla_ros.nodes.arm_controller import ArmController

        self.rt = create_runtime(["bench", "--ros-args", "-p", f"speed_scale:={speed_scale}"], domain_id=domain)
        self.node = ArmController(self.rt)
        self.model = model
        t = self.tester = Node("fault_tester", self.rt)
        self.pubs = {
            "step": t.create_publisher(m.DiagnosticArray, "/activevla/step", qos.LATCHED),
            "target_pose": t.create_publisher(m.PoseStamped, "/activevla/target_pose", qos.RELIABLE),
            "action_flags": t.create_publisher(m.JointState, "/activevla/action_flags", qos.RELIABLE),
            "joint_states": t.create_publisher(m.JointState, "/joint_states", qos.RELIABLE),
            "stop": t.create_publisher(m.Empty, "/activevla/stop", qos.RELIABLE),
        }
        self.checker = TrajectoryLimitChecker(ArmLimits.of(model, speed_scale))
        self.trajectories: list = []
        t.create_subscription(m.JointTrajectory, "/arm_controller/joint_trajectory", self._on_trajectory, qos.RELIABLE)
        self.states: list = []
        t.create_subscription(m.DiagnosticArray, "/activevla/controller/state",
                              lambda msg: self.states.append(parse_controller_state(msg)), qos.LATCHED.with_depth(50))
        self.q = np.array(model.home_q, float)  # what the "robot" last reported (valid states only)
        if not self.rt.spin_until(lambda: all(p.get_subscription_count() for p in self.pubs.values()), 10):
            raise RuntimeError("controller bench: the controller did not match the tester's publishers")

    def _on_trajectory(self, msg) -> None:
        self.trajectories.append(msg)
        self.checker(msg)

    def close(self) -> None:
        self.rt.shutdown()

    def now(self) -> int:
        return time.time_ns()

    def publish_joints(self, q=None) -> None:
        self.q = np.array(self.q if q is None else q, float)
        names = [*self.model.arm_joint_names, *self.model.gripper_joint_names]
        self.pubs["joint_states"].publish(to_joint_state(names, [*self.q, 0.04, 0.04], np.zeros(len(names)),
                                                         header=make_header("", time.time_ns())))
        self.rt.spin(0.05)

    def send(self, stamp: int, T=None, announce=True, flags=True) -> None:
        if announce:
            self.pubs["step"].publish(step_message(stamp, "started", "reach"))
        if flags:
            self.pubs["action_flags"].publish(action_flags_message(make_header("", stamp), True, False, 0.9, 0.1))
        if T is not None:
            self.pubs["target_pose"].publish(pose_stamped_from_matrix(T, make_header("world", stamp)))

    def state_for(self, stamp: int, timeout: float = 5.0):
        """The controller's first state about step ``stamp`` that is a verdict (busy or a result)."""
        def find():
            return next((s for s in self.states if s.step == stamp and (s.state == "busy" or s.result)), None)
        self.rt.spin_until(lambda: find() is not None, timeout)
        return find()

    def finish_motion(self, stamp: int) -> None:
        """The robot arrives at the end of the step's trajectory: the controller goes idle."""
        msg = next(t for t in self.trajectories if stamp_ns(t) == stamp)
        self.publish_joints(np.asarray(msg.points[-1].positions))
        self.rt.spin_until(lambda: self.node.motion is None, 5)

    def trajectory_stamps(self) -> list[int]:
        return [stamp_ns(t) for t in self.trajectories]


# ------------------------------------------------------------------ scenarios
INPUT_TYPES = {"target_pose": "geometry_msgs/msg/PoseStamped", "action_flags": "sensor_msgs/msg/JointState",
               "step": "diagnostic_msgs/msg/DiagnosticArray", "joint_states": "sensor_msgs/msg/JointState"}


def garbage_on_controller_inputs(bench: ControllerBench, rng) -> Outcome:
    """Each garbage message of each input completes an otherwise valid step (the other parts are
    good and carry the same stamp), so only the garbage stands between the step and a motion.
    Joint-state garbage is followed by a valid step and by a stop: whatever moves must start where
    the robot last validly was."""
    b, model = bench, bench.model
    home = np.array(model.home_q, float)
    good = model.forward_kinematics(home + OFFSET)
    out = Outcome("garbage on every arm_controller input", "", "")
    b.publish_joints(home)
    sent, dropped, labels, moved = 0, 0, set(), 0
    for topic, ros_type in INPUT_TYPES.items():
        names = [*model.arm_joint_names, *model.gripper_joint_names]
        context = {"names": names} if topic == "joint_states" else {}
        for label, msg in garbage(ros_type, 1, "world" if topic == "target_pose" else "", rng, **context):
            g = b.now()
            if stamp_ns(msg) == 1:  # a fresh stamp; random garbage keeps its random one
                msg.header.stamp = make_header("", g).stamp
            before, n_traj = b.node.drops, len(b.trajectories)
            sent += 1
            labels.add(label)
            if topic == "joint_states":
                b.pubs["joint_states"].publish(msg)
                b.rt.spin(0.1)
                b.send(g, good)  # a valid step right after the garbage state
            else:
                b.send(g, good if topic != "target_pose" else None, announce=topic != "step",
                       flags=topic != "action_flags")
                b.pubs[topic].publish(msg)
            b.rt.spin_until(lambda before=before, n=n_traj: b.node.drops > before or len(b.trajectories) > n, 3.0)
            b.rt.spin(0.15)
            dropped += b.node.drops > before
            if topic == "joint_states":
                for t in b.trajectories[n_traj:]:
                    moved += 1
                    out.require(np.allclose(np.asarray(t.points[0].positions), b.q, atol=1e-6),
                                f"joint_states {label}: trajectory planned from the garbage state")
                    if stamp_ns(t) == g:
                        b.finish_motion(g)
                n_halt = len(b.trajectories)
                b.pubs["joint_states"].publish(msg)  # and a stop right after a garbage state
                b.rt.spin(0.1)
                b.pubs["stop"].publish(m.Empty())
                b.rt.spin_until(lambda n=n_halt: len(b.trajectories) > n, 2.0)
                for t in b.trajectories[n_halt:]:
                    out.require(np.allclose(np.asarray(t.points[0].positions), b.q, atol=1e-6),
                                f"joint_states {label}: halt planned from the garbage state "
                                f"{np.round(np.asarray(t.points[0].positions), 3).tolist()}")
                b.publish_joints(b.q)
                b.rt.spin_until(lambda: b.node.motion is None, 3.0)
            else:
                new = b.trajectories[n_traj:]
                out.require(not new, f"{topic} {label}: {len(new)} trajectory(ies) from invalid data")
                for t in new:  # (a failure) let that motion end, so the next case starts idle
                    b.finish_motion(stamp_ns(t))
            b.publish_joints(home)
    # the controller still works: a good step moves the arm
    t0 = time.monotonic()
    stamp = b.now()
    b.send(stamp, good)
    state = b.state_for(stamp)
    out.require(state is not None and state.state == "busy", f"no motion for a good step after the garbage: {state}")
    recovery = time.monotonic() - t0
    if state is not None and state.state == "busy":
        b.finish_motion(stamp)
    out.require(not b.checker.failures, b.checker.summary())
    out.injected = (f"{sent} messages ({', '.join(sorted(labels))}) on target_pose, action_flags, step and "
                    "joint_states, each completing an otherwise valid step (joint states: then a step and a stop)")
    out.happened = (f"{dropped}/{sent} dropped with a diagnostic; no trajectory from a garbage target, flag or "
                    f"announcement; {moved} step motions and every halt planned from the last valid joint state; "
                    "the next good step moved")
    out.recovery_s, out.trajectories = recovery, b.checker.checked
    return out


def unsafe_targets(bench: ControllerBench, rng, n_random: int = 12) -> Outcome:
    """Targets straight on the controller's input: outside every face of the workspace box, beyond the
    arm's reach inside it, and random poses in and around the box. Outside the box (decided here,
    by hand) must be refused; anything that moves must end on the target (pybullet FK) inside the box."""
    b, model = bench, bench.model
    lo, hi = b.node.executor.config.workspace_bounds
    centre = (lo + hi) / 2
    down = np.diag([1.0, -1.0, -1.0])  # tool z pointing down, a natural grasp
    targets = []
    for axis in range(3):
        for side, edge in ((-1, lo), (1, hi)):
            p = centre.copy()
            p[axis] = edge[axis] + side * 0.05
            targets.append(("outside the box", p, down))
    targets.append(("kilometres away", np.array([1e3, -2e3, 5e2]), down))
    targets.append(("in the box, beyond reach", np.array([hi[0], hi[1], hi[2]]), down))  # 0.93 m from the shoulder
    targets.append(("in the box, tool pointing up", np.array([0.4, 0.0, 0.05]), np.diag([1.0, 1.0, 1.0])))
    for _ in range(n_random):
        p = rng.uniform(lo - 0.15, hi + 0.15)
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        targets.append(("random pose", p, R * np.sign(np.linalg.det(R))))
    out = Outcome("unreachable / out-of-workspace targets on /activevla/target_pose", "", "")
    counts = {"refused": 0, "moved": 0}
    b.publish_joints(model.home_q)
    t_first = None
    for label, p, R in targets:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        stamp = b.now()
        n_traj = len(b.trajectories)
        b.send(stamp, T)
        state = b.state_for(stamp)
        inside = bool(np.all(p >= lo) and np.all(p <= hi))
        if not out.require(state is not None, f"{label} {np.round(p, 3).tolist()}: no controller state"):
            continue
        t_first = t_first or time.monotonic()
        if state.result == "refused":
            counts["refused"] += 1
            out.require(len(b.trajectories) == n_traj, f"{label}: refused but a trajectory was published")
            out.require(inside or "outside the workspace" in state.reason,
                        f"{label}: refused for {state.reason!r}, not for the workspace")
            continue
        counts["moved"] += 1
        out.require(inside, f"{label} {np.round(p, 3).tolist()}: outside the workspace box but the arm moved")
        msg = next((t for t in b.trajectories if stamp_ns(t) == stamp), None)
        if out.require(msg is not None, f"{label}: busy without a trajectory"):
            end = pybullet_tcp(model, np.asarray(msg.points[-1].positions))
            out.require(np.linalg.norm(end[:3, 3] - p) < 1e-3, f"{label}: ends {np.linalg.norm(end[:3, 3] - p):.4f} m "
                        "from the target")
            angle = np.degrees(np.arccos(np.clip((np.trace(end[:3, :3].T @ R) - 1) / 2, -1, 1)))
            out.require(angle < 0.5, f"{label}: ends {angle:.2f} deg off the target orientation")
            b.finish_motion(stamp)
            b.publish_joints(model.home_q)
    out.require(not b.checker.failures, b.checker.summary())
    out.require(counts["refused"] >= 9, f"only {counts['refused']} refusals: the fixed unsafe cases must all be")
    out.injected = (f"{len(targets)} targets: 6 just outside each face of the box, 1 km away, beyond reach, tool "
                    f"pointing up, {n_random} random poses in and around the box")
    out.happened = (f"{counts['refused']} refused (idle, result 'refused', no trajectory), {counts['moved']} moved "
                    "and ended on the target (pybullet FK, < 1 mm / 0.5 deg) inside the box")
    out.trajectories = b.checker.checked
    return out
