"""The trajectory-limit checker of the fault suite: every JointTrajectory the controller publishes is
checked against the robot model's limits, independently of :func:`activevla_core.control.check_trajectory`.

What is checked, per message (``trajectory_msgs/JointTrajectory``, points ``(T,)``):

- joint names are the arm's, times strictly increase from 0, every value is finite;
- positions (T, dof) lie within the URDF limits ``[lower, upper]``;
- the points' own velocities and accelerations (when present) are within the (scaled) limits;
- finite differences of consecutive points: ``|dq/dt|`` against the velocity limit, ``|dv/dt|``
  against the acceleration limit, ``|da/dt|`` against the jerk limit. Each is the mean of the
  derivative over the interval, so it can never exceed the true peak: a value over the limit is a
  real violation whatever happens between the samples;
- the points are one motion: positions agree with the trapezoid of the velocities to within
  ``J dt^3 / 12`` and velocities with the trapezoid of the accelerations to within ``J dt^2 / 4``
  (the error bounds of the trapezoid rule for a jerk bounded by J), so a follower that only
  reads the positions gets the velocities the message claims;
- the motion ends at rest (velocity and acceleration 0 at the last point).

Times come as integer nanoseconds; every finite-difference bound allows the 1 ns rounding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SLACK = 1e-6  # relative: the limits are met to float rounding, a real violation is far larger
REST_TOL = 1e-6  # rad/s and rad/s^2 at the last point
NS = 1e-9


@dataclass(frozen=True)
class ArmLimits:
    """Position limits (dof,) and symmetric velocity / acceleration / jerk limits (dof,)."""

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    @classmethod
    def of(cls, model, speed_scale: float = 1.0) -> ArmLimits:
        """The robot model's limits with the derivative limits times ``speed_scale`` (the controller's
        ``speed_scale`` parameter scales all three)."""
        if not 0 < speed_scale <= 1:
            raise ValueError(f"speed_scale: expected (0, 1], got {speed_scale}")
        return cls(tuple(model.arm_joint_names), np.asarray(model.lower, float), np.asarray(model.upper, float),
                   np.asarray(model.velocity_limits) * speed_scale,
                   np.asarray(model.acceleration_limits) * speed_scale, np.asarray(model.jerk_limits) * speed_scale)


def _points(msg) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """times (T,) s, positions (T, J), velocities and accelerations (T, J) or None, from the message."""
    t = np.array([p.time_from_start.sec + p.time_from_start.nanosec * NS for p in msg.points], dtype=np.float64)
    rows = {attr: [np.asarray(getattr(p, attr), dtype=np.float64) for p in msg.points]
            for attr in ("positions", "velocities", "accelerations")}
    out = []
    for attr, values in rows.items():
        if attr != "positions" and all(v.size == 0 for v in values):
            out.append(None)
            continue
        n = len(msg.joint_names)
        bad = [i for i, v in enumerate(values) if v.shape != (n,)]
        if bad:
            raise ValueError(f"point {bad[0]}: {values[bad[0]].size} {attr} for {n} joints")
        out.append(np.stack(values) if values else np.zeros((0, n)))
    return t, *out


def violations(msg, limits: ArmLimits) -> list[str]:
    """Every way the trajectory ``msg`` breaks ``limits`` (empty: it respects them all)."""
    names = list(msg.joint_names)
    if tuple(names) != limits.joint_names:
        return [f"joint names {names}, expected {list(limits.joint_names)}"]
    if not msg.points:
        return ["no points"]
    try:
        t, q, v, a = _points(msg)
    except ValueError as exc:
        return [str(exc)]
    found: list[str] = []

    def over(label: str, value: np.ndarray, limit: np.ndarray) -> None:
        """``value`` (N, J) against ``limit`` (J,): one line per joint that exceeds it."""
        if value.size == 0:
            return
        peak = np.abs(value).max(axis=0)
        for j in np.flatnonzero(peak > limit * (1 + SLACK) + 1e-12):
            found.append(f"{label}: joint {names[j]} {peak[j]:.6g} > limit {limit[j]:.6g}")

    for label, arr in (("positions", q), ("velocities", v), ("accelerations", a)):
        if arr is not None and not np.isfinite(arr).all():
            found.append(f"{label}: NaN or inf")
    if found:
        return found
    if abs(t[0]) > NS or (np.diff(t) <= 0).any():
        return [f"time_from_start must start at 0 and strictly increase, got {np.round(t[:5], 9).tolist()}..."]
    for j in np.flatnonzero((q.min(axis=0) < limits.lower - 1e-9) | (q.max(axis=0) > limits.upper + 1e-9)):
        found.append(f"position: joint {names[j]} spans [{q[:, j].min():.5f}, {q[:, j].max():.5f}] outside "
                     f"[{limits.lower[j]:.5f}, {limits.upper[j]:.5f}]")
    if v is not None:
        over("point velocity", v, limits.velocity)
    if a is not None:
        over("point acceleration", a, limits.acceleration)
    if len(t) > 1:
        # The longest the true interval can be after the 1 ns rounding of time_from_start: a mean
        # derivative over it is the smallest the data allows, so only real violations remain.
        dt = (np.diff(t) + NS)[:, None]
        over("finite-difference velocity", np.diff(q, axis=0) / dt, limits.velocity)
        if v is not None:
            over("finite-difference acceleration", np.diff(v, axis=0) / dt, limits.acceleration)
            gap = np.abs(np.diff(q, axis=0) - 0.5 * (v[1:] + v[:-1]) * (dt - NS))
            bound = limits.jerk * dt**3 / 12 + np.abs(v[1:] + v[:-1]) * NS + 1e-9
            for j in np.flatnonzero((gap > bound).any(axis=0)):
                found.append(f"positions and velocities disagree: joint {names[j]} moves {gap[:, j].max():.3g} rad "
                             "more than its velocities integrate to")
        if a is not None:
            over("finite-difference jerk", np.diff(a, axis=0) / dt, limits.jerk)
            if v is not None:
                gap = np.abs(np.diff(v, axis=0) - 0.5 * (a[1:] + a[:-1]) * (dt - NS))
                bound = limits.jerk * dt**2 / 4 + np.abs(a[1:] + a[:-1]) * NS + 1e-9
                for j in np.flatnonzero((gap > bound).any(axis=0)):
                    found.append(f"velocities and accelerations disagree: joint {names[j]} off by "
                                 f"{gap[:, j].max():.3g} rad/s")
    for label, arr in (("velocity", v), ("acceleration", a)):
        if arr is not None and np.abs(arr[-1]).max() > REST_TOL:
            found.append(f"does not end at rest: last {label} {np.round(arr[-1], 6).tolist()}")
    return found


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


@dataclass
class TrajectoryLimitChecker:
    """Checks every trajectory handed to it (``checker(msg)``, e.g. as a subscription callback) and
    keeps the verdicts: ``checked`` counts them, ``failures`` holds (stamp, violations) of the bad ones."""

    limits: ArmLimits
    checked: int = 0
    failures: list[tuple[int, list[str]]] = field(default_factory=list)
    stamps: list[int] = field(default_factory=list)

    def __call__(self, msg) -> None:
        self.checked += 1
        self.stamps.append(stamp_ns(msg))
        found = violations(msg, self.limits)
        if found:
            self.failures.append((stamp_ns(msg), found))

    def summary(self) -> str:
        if not self.failures:
            return f"{self.checked} trajectories, all within the limits"
        return f"{len(self.failures)} of {self.checked} trajectories break the limits: {self.failures[:3]}"
