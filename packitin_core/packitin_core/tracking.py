"""Joint-level tracking as on the Panda: PD + feed-forward torque, at 1 kHz.

tau = tau_ff + Kp (q_d - q) + Kd (qd_d - qd), clipped to the torque limits, where (q_d, qd_d,
tau_ff) are interpolated in time from the latest joint trajectory. Torques exclude gravity: the
robot (and the emulator, through gravity compensation) takes care of it.

Pure numpy: the hardware emulator and the franka bridge's checks share it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The paper's gains (Implementation details): positional and velocity gains per joint.
PAPER_KP = np.array([100.0, 100.0, 100.0, 100.0, 100.0, 60.0, 60.0])
PAPER_KD = np.array([75.0, 75.0, 75.0, 75.0, 20.0, 12.0, 12.0])


class TrajectoryError(ValueError):
    """A joint trajectory that must not be executed; the message says why."""


@dataclass(frozen=True)
class JointTrajectory:
    """A validated trajectory in the controller's joint order, times relative to start_time."""

    start_time: float          # s, the clock time at which time_from_start is zero
    times: np.ndarray          # (N,) s, strictly increasing, >= 0
    positions: np.ndarray      # (N, 7) rad
    velocities: np.ndarray     # (N, 7) rad/s
    efforts: np.ndarray        # (N, 7) Nm, feed-forward, excluding gravity

    @property
    def end_time(self) -> float:
        return self.start_time + float(self.times[-1])

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, qd_d, tau_ff) at clock time t, linearly interpolated between points.

        Before the first point the first point is used; after the last one the robot holds the
        last position with zero velocity and no feed-forward: a finished plan is never
        extrapolated.
        """
        s = t - self.start_time
        if s >= self.times[-1]:
            return self.positions[-1], np.zeros(7), np.zeros(7)
        if s <= self.times[0]:
            return self.positions[0], self.velocities[0], self.efforts[0]
        i = int(np.searchsorted(self.times, s, side="right")) - 1
        a = (s - self.times[i]) / (self.times[i + 1] - self.times[i])
        blend = lambda v: (1.0 - a) * v[i] + a * v[i + 1]
        return blend(self.positions), blend(self.velocities), blend(self.efforts)


def make_trajectory(joint_names: list[str], points: list[dict], start_time: float,
                    expected_names: tuple[str, ...], lower: np.ndarray, upper: np.ndarray,
                    velocity_limits: np.ndarray, torque_limits: np.ndarray,
                    max_points: int = 10000) -> JointTrajectory:
    """Validate a trajectory and reorder it into expected_names order.

    points: dicts with "time" (s), "positions", and optional "velocities" and "efforts" (empty
    or missing means zero). Raises TrajectoryError naming the first problem found.
    """
    names = list(joint_names)
    if sorted(names) != sorted(expected_names) or len(set(names)) != len(names):
        unknown = sorted(set(names) - set(expected_names))
        missing = sorted(set(expected_names) - set(names))
        raise TrajectoryError(f"joint names must be exactly {list(expected_names)}"
                              f" (unknown: {unknown}, missing: {missing})")
    if not points:
        raise TrajectoryError("the trajectory has no points")
    if len(points) > max_points:
        raise TrajectoryError(f"the trajectory has {len(points)} points (at most {max_points})")
    if not math.isfinite(start_time):
        raise TrajectoryError("the trajectory's start time is not finite")
    order = [names.index(n) for n in expected_names]
    n = len(names)

    def column(point, key, index, required):
        values = point.get(key) or []
        if len(values) == 0 and not required:
            return np.zeros(n)
        if len(values) != n:
            raise TrajectoryError(f"point {index}: {key} has {len(values)} values, expected {n}")
        array = np.asarray(values, dtype=float)
        if not np.all(np.isfinite(array)):
            raise TrajectoryError(f"point {index}: {key} contains NaN or inf")
        return array[order]

    times = np.array([float(p["time"]) for p in points])
    if not np.all(np.isfinite(times)) or times[0] < 0 or np.any(np.diff(times) <= 0):
        raise TrajectoryError("time_from_start must be finite, non-negative and increasing")
    positions = np.array([column(p, "positions", i, True) for i, p in enumerate(points)])
    velocities = np.array([column(p, "velocities", i, False) for i, p in enumerate(points)])
    efforts = np.array([column(p, "efforts", i, False) for i, p in enumerate(points)])
    if np.any(positions < lower) or np.any(positions > upper):
        joint = expected_names[int(np.argmax(np.any((positions < lower) | (positions > upper),
                                                     axis=0)))]
        raise TrajectoryError(f"positions outside the joint limits ({joint})")
    if np.any(np.abs(velocities) > velocity_limits):
        raise TrajectoryError("velocities beyond the joint velocity limits")
    if np.any(np.abs(efforts) > torque_limits):
        raise TrajectoryError("feed-forward efforts beyond the torque limits")
    return JointTrajectory(start_time, times, positions, velocities, efforts)


def hold_trajectory(q: np.ndarray, start_time: float) -> JointTrajectory:
    """Hold q: the command used before any plan, after a timeout and after a safety stop."""
    q = np.asarray(q, dtype=float).reshape(1, 7)
    return JointTrajectory(start_time, np.zeros(1), q.copy(), np.zeros((1, 7)), np.zeros((1, 7)))


def pd_ff_torque(q: np.ndarray, qd: np.ndarray, q_d: np.ndarray, qd_d: np.ndarray,
                 tau_ff: np.ndarray, kp: np.ndarray, kd: np.ndarray,
                 torque_limits: np.ndarray) -> np.ndarray:
    """The tracking law, clipped so a torque beyond the limits never reaches a joint."""
    tau = tau_ff + kp * (q_d - q) + kd * (qd_d - qd)
    return np.clip(tau, -torque_limits, torque_limits)
