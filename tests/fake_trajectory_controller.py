"""A stand-in for ros2_controllers' joint_trajectory_controller on franka_ros2's effort
interface, for the bridge's tests: it accepts or refuses a trajectory_msgs/JointTrajectory by
the real controller's rules (validate_trajectory_msg, in its order) and moves its joints along
what it accepts.

Rules, as read from ros2_controllers' sources:
- `jazzy`: 4.22.0 and later (4.x, ROS 2 Jazzy), effort command interface. Efforts are
  feed-forward (#1200); allow_nonzero_velocity_at_trajectory_end is false by default (#834).
- `humble`: 2.24.0 and later (2.x). Any trajectory with efforts is refused (#699); a last
  point's velocity is allowed (the parameter's default is true there).
Neither checks for NaN, duplicate names or the effort vector's size.
"""

from __future__ import annotations

import math

import numpy as np

RULES = ("jazzy", "humble")


def _seconds(duration) -> float:
    return duration.sec + duration.nanosec * 1e-9


class FakeTrajectoryController:
    def __init__(self, joints: list[str], q: np.ndarray, rules: str = "jazzy",
                 allow_nonzero_velocity_at_trajectory_end: bool | None = None):
        assert rules in RULES, rules
        self.joints, self.rules = list(joints), rules
        self.allow_end_velocity = (rules == "humble") \
            if allow_nonzero_velocity_at_trajectory_end is None \
            else allow_nonzero_velocity_at_trajectory_end
        self.q = np.asarray(q, float).copy()
        self.qd = np.zeros(len(joints))
        self.accepted: list = []            # (message, start time)
        self.refused: list[str] = []        # the controller's reasons, in order
        self._active = None                 # (start, times, positions) being followed

    # ---- validate_trajectory_msg --------------------------------------------------------
    def refusal(self, msg, now: float) -> str:
        """The reason the controller would log dropping `msg` at time `now`; '' if accepted."""
        names, n = list(msg.joint_names), len(self.joints)
        if len(names) != n:  # allow_partial_joints_goal: false
            return "Joints on incoming trajectory don't match the controller joints."
        if not names:
            return "Empty joint names on incoming trajectory."
        if not msg.points:
            return "Empty trajectory received."
        for name in names:
            if name not in self.joints:
                return f"Incoming joint {name} doesn't match the controller's joints."
        last = msg.points[-1]
        if not self.allow_end_velocity:
            for name, v in zip(names, last.velocities, strict=False):
                if abs(v) > np.finfo(float).eps:
                    return f"Velocity of last trajectory point of joint {name} is not zero"
        stamp = _seconds(msg.header.stamp)
        if stamp != 0.0 and stamp + _seconds(last.time_from_start) < now:
            return "Received trajectory with non-zero start time that ends in the past"
        for i, point in enumerate(msg.points):
            if i > 0 and _seconds(point.time_from_start) <= _seconds(
                    msg.points[i - 1].time_from_start):
                return f"Time between points {i - 1} and {i} is not strictly increasing"
            if len(point.positions) != n:
                return f"Mismatch between joint_names size and positions at point #{i}."
            for field in ("velocities", "accelerations"):
                if len(getattr(point, field)) not in (0, n):
                    return f"Mismatch between joint_names size and {field} at point #{i}."
            if point.effort and self.rules == "humble":
                return "Trajectories with effort fields are currently not supported."
        return ""

    def receive(self, msg, now: float) -> bool:
        why = self.refusal(msg, now)
        if why:
            self.refused.append(why)
            return False
        start = _seconds(msg.header.stamp) or now  # 0: start now
        order = [list(msg.joint_names).index(j) for j in self.joints]
        times = np.array([_seconds(p.time_from_start) for p in msg.points])
        positions = np.array([[p.positions[k] for k in order] for p in msg.points])
        self._active = (start, self.q.copy(), now, times, positions)
        self.accepted.append((msg, start))
        return True

    # ---- the joints -----------------------------------------------------------------------
    def advance(self, now: float, dt: float) -> None:
        """The joints at time `now`: on the trajectory being followed (a straight blend from
        where they were to the first point before it starts, the points' positions linearly
        between them), or held at its end."""
        if self._active is None:
            self.qd[:] = 0.0
            return
        start, q_from, received, times, positions = self._active
        t = now - start
        if t < times[0]:
            span = max(start + times[0] - received, 1e-9)
            alpha = min(max((now - received) / span, 0.0), 1.0)
            q = q_from + alpha * (positions[0] - q_from)
        elif t >= times[-1]:
            q = positions[-1]
        else:
            q = np.array([np.interp(t, times, positions[:, k]) for k in range(len(self.joints))])
        self.qd = (q - self.q) / dt if dt > 0 and math.isfinite(dt) else np.zeros_like(q)
        self.q = np.asarray(q, float).copy()
