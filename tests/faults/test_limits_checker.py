"""The fault suite's trajectory-limit checker against analytic trajectories: minimum-jerk (quintic)
moves whose velocity / acceleration / jerk peaks are known in closed form, and Ruckig plans.

Quintic q = q0 + D (10 s^3 - 15 s^4 + 6 s^5), s = t / T: peaks |v| = 1.875 D / T, |a| = 10 / sqrt(3) D / T^2,
|jerk| = 60 D / T^3 (at the ends); it starts and ends at rest."""

import numpy as np
import pytest

from activevla_core.control import plan_motion
from activevla_ros.conversions import make_header, to_joint_trajectory

from .limits import ArmLimits, TrajectoryLimitChecker, violations

SCALE = 0.5  # the controller's default speed_scale


def quintic(model, joint, distance, duration, dt, q0=None):
    """Times (N,), positions / velocities / accelerations (N, dof) of a quintic move of one joint."""
    t = np.append(np.arange(0.0, duration, dt), duration)
    s = t / duration
    q = np.tile(np.asarray(model.home_q if q0 is None else q0, float), (t.size, 1))
    v, a = np.zeros_like(q), np.zeros_like(q)
    q[:, joint] += distance * (10 * s**3 - 15 * s**4 + 6 * s**5)
    v[:, joint] = distance / duration * (30 * s**2 - 60 * s**3 + 30 * s**4)
    a[:, joint] = distance / duration**2 * (60 * s - 180 * s**2 + 120 * s**3)
    return t, q, v, a


def message(model, t, q, v=None, a=None, names=None):
    return to_joint_trajectory(names or model.arm_joint_names, t, q, v, a, make_header("", 1))


@pytest.fixture(scope="module")
def limits(panda):
    return ArmLimits.of(panda, SCALE)


def kinds(found):
    return {f.split(":")[0] for f in found}


def test_limits_are_the_datasheet_ones_times_the_speed_scale(panda, limits):
    # Franka's FCI page: joint 1 dq_max 2.175 rad/s, ddq_max 15 rad/s^2, dddq_max 7500 rad/s^3
    assert limits.velocity[0] == pytest.approx(2.175 * SCALE)
    assert limits.acceleration[1] == pytest.approx(7.5 * SCALE)
    assert limits.jerk[0] == pytest.approx(7500 * SCALE)


@pytest.mark.parametrize("joint, distance, duration, dt, expected", [
    (0, 0.5, 1.0, 0.01, set()),  # peaks 0.94 rad/s, 2.9 rad/s^2, 30 rad/s^3: inside
    (0, 0.5, 0.8, 0.01, {"point velocity", "finite-difference velocity"}),  # 1.17 > 1.0875 rad/s
    (1, 0.5, 0.87, 0.005, {"point acceleration", "finite-difference acceleration"}),  # 3.81 > 3.75 rad/s^2
    (1, 2e-4, 0.018, 1e-4, {"finite-difference jerk"}),  # 2058 > 1875 rad/s^3, v and a inside
])
def test_quintic_moves_are_judged_by_their_analytic_peaks(panda, limits, joint, distance, duration, dt, expected):
    t, q, v, a = quintic(panda, joint, distance, duration, dt)
    peaks = 1.875 * distance / duration, 10 / np.sqrt(3) * distance / duration**2, 60 * distance / duration**3
    within = [p <= lim for p, lim in zip(peaks, (limits.velocity[joint], limits.acceleration[joint],
                                                  limits.jerk[joint]))]
    assert within == [not any(k.endswith(w) for k in expected) for w in ("velocity", "acceleration", "jerk")]
    found = violations(message(panda, t, q, v, a), limits)
    assert kinds(found) == expected, found
    assert all(panda.arm_joint_names[joint] in f for f in found)


def test_inconsistent_out_of_range_and_malformed_trajectories_are_caught(panda, limits):
    t, q, v, a = quintic(panda, 0, 0.5, 1.0, 0.01)
    assert "positions and velocities disagree" in kinds(violations(message(panda, t, q, 0 * v, a), limits))
    # zero accelerations under changing velocities: detectable once dv exceeds the bound J dt^2 / 4
    # (Panda's jerk limits are high: at dt = 2 ms, 2.9 rad/s^2 * dt = 5.8e-3 > 3.75e-3 rad/s)
    tf, qf, vf, af = quintic(panda, 0, 0.5, 1.0, 0.002)
    assert "velocities and accelerations disagree" in kinds(violations(message(panda, tf, qf, vf, 0 * af), limits))
    half = t.size // 2  # stopped half way: moving at the last point
    assert "does not end at rest" in kinds(violations(message(panda, t[:half], q[:half], v[:half], a[:half]), limits))
    start = np.array(panda.home_q, float)
    start[3] = panda.upper[3] - 0.1  # 0.5 rad up from 0.1 below the limit
    t2, q2, v2, a2 = quintic(panda, 3, 0.5, 1.0, 0.01, q0=start)
    assert kinds(violations(message(panda, t2, q2, v2, a2), limits)) == {"position"}
    nan = message(panda, t, q, v, a)  # to_joint_trajectory refuses NaN: corrupt the message itself
    nan.points[3].positions[2] = float("nan")
    assert violations(nan, limits) == ["positions: NaN or inf"]
    assert "joint names" in violations(message(panda, t, q, v, a, names=[f"j{i}" for i in range(7)]), limits)[0]
    msg = message(panda, t, q, v, a)
    msg.points[5].time_from_start = msg.points[4].time_from_start
    assert "strictly increase" in violations(msg, limits)[0]
    msg.points = []
    assert violations(msg, limits) == ["no points"]
    # positions only (as a plain ros2 trajectory may come): finite differences still judge it
    t3, q3, _, _ = quintic(panda, 0, 0.5, 0.8, 0.01)
    assert kinds(violations(message(panda, t3, q3), limits)) == {"finite-difference velocity"}


def test_ruckig_plans_pass_at_their_limits_and_fail_at_tighter_ones(panda, limits):
    scaled = panda.limits.scaled(SCALE)
    goal = np.array(panda.home_q) + np.array([1.2, 0.4, -0.5, 0.6, 0.3, -0.4, 0.9])
    traj = plan_motion(panda, panda.home_q, goal, scaled, dt=0.01)
    msg = message(panda, traj.times, traj.positions, traj.velocities, traj.accelerations)
    checker = TrajectoryLimitChecker(limits)
    checker(msg)
    assert checker.checked == 1 and checker.failures == [], checker.summary()
    # a long move reaches the velocity limit of its slowest joint: 10 % tighter limits catch it
    tighter = ArmLimits.of(panda, SCALE * 0.9)
    assert any(k.endswith("velocity") for k in kinds(violations(msg, tighter)))
