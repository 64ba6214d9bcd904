"""The command path without ROS: joint-name mapping, gravity, the checks before anything is sent.

Our graph names the arm joints panda_joint1..7; franka_ros2 names them <prefix>joint1..7
(panda_ or fr3_). Our trajectories carry feed-forward torques excluding gravity, which is what
franka_ros2's effort interface takes (the robot adds gravity itself); a producer whose torques
include gravity has it removed here with the Panda model's gravity torques.
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from packitin_core import panda
from packitin_core.tracking import JointTrajectory, TrajectoryError, make_trajectory

OUR_JOINTS: tuple[str, ...] = tuple(panda.JOINT_NAMES)


class BridgeInputError(ValueError):
    """Input the bridge refuses; `reason` is a short key for counting and rate-limited logs."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class RobotClock:
    """The robot's clock, read on ours from its joint states' stamps.

    A state's stamp minus when it came is the robot's clock minus ours, less that state's
    delivery delay. The largest of those over the last `window` s is the least delayed state's,
    so robot time = our time + that offset: one late state (an executor busy elsewhere) does not
    pull the reckoning back, as "latest stamp + time since it came" did, and good plans stamped
    from it are not refused as future or stale. A stamp earlier than the last (a restarted
    robot) starts the reckoning afresh."""

    def __init__(self, window: float = 1.0):
        self.window = float(window)
        self._offsets: deque = deque()  # (received, offset), offsets strictly decreasing
        self._last_stamp = -math.inf

    def add(self, stamp: float, received: float) -> None:
        """A joint state stamped `stamp` (robot clock) that came at `received` (ours)."""
        if stamp < self._last_stamp:
            self._offsets.clear()
        self._last_stamp = stamp
        offset = stamp - received
        while self._offsets and self._offsets[-1][1] <= offset:
            self._offsets.pop()  # a newer, less delayed state supersedes it
        self._offsets.append((received, offset))
        while self._offsets[0][0] < received - self.window:
            self._offsets.popleft()

    def now(self, ours: float) -> float | None:
        """The robot's time at our time `ours`; None before any state."""
        return ours + self._offsets[0][1] if self._offsets else None


class JointNameMap:
    """Our joint names <-> franka_ros2's, by prefix (franka: <prefix>joint1..7)."""

    def __init__(self, prefix: str):
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_/]*_", prefix):
            raise ValueError(f"joint prefix {prefix!r} must look like 'panda_' or 'fr3_'")
        self.ours = OUR_JOINTS
        self.franka = tuple(f"{prefix}joint{i}" for i in range(1, 8))
        self._to_franka = dict(zip(self.ours, self.franka, strict=True))
        self._to_ours = dict(zip(self.franka, self.ours, strict=True))
        self._order_cache: tuple[tuple[str, ...], np.ndarray] | None = None

    def to_franka(self, names: Sequence[str]) -> list[str]:
        return [self._to_franka[n] for n in names]

    def to_ours(self, names: Sequence[str]) -> list[str]:
        return [self._to_ours[n] for n in names]

    def arm_indices(self, names: Sequence[str]) -> np.ndarray:
        """Indices of franka's 7 arm joints (in our order) in a message's names; other joints
        (fingers, a second arm) are ignored. Cached: messages repeat their names."""
        key = tuple(names)
        cache = self._order_cache
        if cache is not None and cache[0] == key:
            return cache[1]
        missing = [n for n in self.franka if n not in key]
        if missing:
            raise BridgeInputError("joint_names", f"joint state lacks {missing} "
                                   f"(has {list(key)[:10]})")
        if len(set(key)) != len(key):
            raise BridgeInputError("joint_names", "joint state names repeat")
        order = np.array([key.index(n) for n in self.franka], dtype=int)
        self._order_cache = (key, order)
        return order


@dataclass(frozen=True)
class ArmState:
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray


def arm_state(names_map: JointNameMap, names, positions, velocities, efforts) -> ArmState:
    """The 7 arm joints of a franka JointState, in our order; BridgeInputError when joints are
    missing, sizes differ or values are NaN/inf. Missing velocities or efforts read as zero."""
    order = names_map.arm_indices(names)
    n = len(names)

    def pick(values, key, required):
        if len(values) == 0 and not required:
            return np.zeros(7)
        if len(values) != n:
            raise BridgeInputError("joint_size", f"joint state has {n} names but "
                                   f"{len(values)} {key}")
        array = np.asarray(values, dtype=float)[order]
        if not np.all(np.isfinite(array)):
            raise BridgeInputError("joint_nan", f"joint state {key} contain NaN or inf")
        return array

    return ArmState(pick(positions, "positions", True), pick(velocities, "velocities", False),
                    pick(efforts, "efforts", False))


class GravityModel:
    """Gravity torques of the Panda with its pump tool (packitin_core.panda): MuJoCo's bias
    force at zero velocity. The tool counts as the load configured on the robot."""

    def __init__(self):
        self.model = panda.panda_spec().compile()
        self.data = mujoco.MjData(self.model)
        self._qadr = panda.arm_qpos_adr(self.model)
        self._dadr = panda.arm_dof_adr(self.model)
        self._out = np.zeros(self.model.nv)

    def torques(self, q) -> np.ndarray:
        d = self.data
        d.qpos[self._qadr] = np.asarray(q, dtype=float)
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_rne(self.model, d, 0, self._out)  # no acceleration, no velocity: gravity
        return self._out[self._dadr].copy()

    def tip_positions(self, qs) -> np.ndarray:
        """The pump tip's positions (n, 3), base frame, at joint positions qs (n, 7)."""
        d, site = self.data, self.model.site(panda.TIP_SITE).id
        out = np.empty((len(qs), 3))
        for i, q in enumerate(qs):
            d.qpos[self._qadr] = np.asarray(q, dtype=float)
            mujoco.mj_kinematics(self.model, d)
            out[i] = d.site_xpos[site]
        return out


@dataclass(frozen=True)
class Limits:
    """The robot's limits (default: the Panda datasheet's, as the emulator uses)."""

    lower: np.ndarray = field(default_factory=lambda: panda.JOINT_LOWER.copy())
    upper: np.ndarray = field(default_factory=lambda: panda.JOINT_UPPER.copy())
    velocity: np.ndarray = field(default_factory=lambda: panda.VELOCITY_LIMITS.copy())
    torque: np.ndarray = field(default_factory=lambda: panda.TORQUE_LIMITS.copy())

    def __post_init__(self):
        for key in ("lower", "upper", "velocity", "torque"):
            value = np.asarray(getattr(self, key), dtype=float)
            if value.shape != (7,) or not np.all(np.isfinite(value)):
                raise ValueError(f"limits.{key} needs 7 finite values")
            object.__setattr__(self, key, value)
        if np.any(self.lower >= self.upper) or np.any(self.velocity <= 0) or \
                np.any(self.torque <= 0):
            raise ValueError("limits: lower < upper and positive velocity and torque limits")

    @classmethod
    def datasheet(cls, joint_prefix: str) -> Limits:
        """The limits of the robot type franka's joint names say: fr3_ an FR3's, else a
        Panda's."""
        if joint_prefix == "fr3_":
            return cls(*(np.array(v, float) for v in FR3_DATASHEET))
        return cls()


# Franka Research 3 datasheet (franka docs, "Limits for Franka Research 3"): q_min, q_max,
# qd_max, tau_max. Its joint 4 and 6 ranges differ from the Panda's, where our model plans.
FR3_DATASHEET = (
    (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159),
    (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159),
    (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26),
    (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0),
)


@dataclass(frozen=True)
class CheckConfig:
    max_plan_age: float = 0.2        # s a plan's stamp may lag the robot's time
    max_future: float = 0.05         # s a plan's stamp may lead it (clock mismatch beyond)
    max_start_error: float = 0.2     # rad between the plan now and the measured joints
    max_hold_jump: float = 0.05      # rad a one-point plan (a hold) may be from the joints
    max_plan_jump: float = 0.1       # rad between a plan now and the running plan now
    position_margin: float = 0.0     # rad kept clear of the joint limits (set the MPC's
                                     # joint_margin wider)
    step_velocity_tolerance: float = 1.2  # x the velocity limit, implied by successive points
    includes_gravity: bool = False   # the producer's efforts include gravity: remove it
    max_points: int = 10000
    # The box (base frame, m) the tool tip stays in: the container and the way to it (the
    # catalogue's container at x 0.55 with its floor at z 0.01); None = no workspace check.
    workspace_low: tuple[float, float, float] | None = (0.25, -0.40, 0.08)
    workspace_high: tuple[float, float, float] | None = (0.85, 0.40, 0.80)


def check_command(names: Sequence[str], points: list[dict], stamp: float, robot_now: float,
                  q_measured: np.ndarray, limits: Limits, config: CheckConfig,
                  gravity: GravityModel | None,
                  running: JointTrajectory | None = None) -> JointTrajectory:
    """Validate a trajectory of our graph before it goes to the robot.

    points: dicts of time, positions, velocities, efforts (as controller.make_trajectory);
    stamp: its header stamp (0 = start now); robot_now: the robot's clock now. Returns it in
    our joint order with the efforts to send (without gravity) and start_time = stamp, or
    robot_now for stamp 0. running: the plan the robot follows now, if any: the new one must
    take over where it is. Raises BridgeInputError naming the first failed check.
    """
    start = robot_now if stamp == 0 else stamp
    margin = config.position_margin
    try:
        # Efforts are checked below, after gravity is removed.
        plan = make_trajectory(list(names), points, start, OUR_JOINTS, limits.lower + margin,
                               limits.upper - margin, limits.velocity, np.full(7, math.inf),
                               config.max_points)
    except TrajectoryError as error:
        raise BridgeInputError(_reason_of(str(error)), str(error)) from None
    age = robot_now - start
    if age > config.max_plan_age or plan.end_time < robot_now:
        raise BridgeInputError("stale", f"stale plan: stamped {age:.3f} s before the robot's "
                               f"time (at most {config.max_plan_age:g} s)")
    if -age > config.max_future:
        raise BridgeInputError("future", f"plan stamped {-age:.3f} s after the robot's time: "
                               "clocks disagree")
    efforts = plan.efforts
    if config.includes_gravity:
        if gravity is None:
            raise ValueError("removing gravity needs a GravityModel")
        efforts = efforts - np.array([gravity.torques(q) for q in plan.positions])
    if not np.all(np.isfinite(efforts)) or np.any(np.abs(efforts) > limits.torque):
        joint = int(np.argmax(np.max(np.abs(efforts) - limits.torque, axis=0)))
        raise BridgeInputError("torque_limits", f"feed-forward efforts beyond the torque "
                               f"limits ({OUR_JOINTS[joint]})")
    if len(plan.times) > 1:
        step = np.abs(np.diff(plan.positions, axis=0)) / np.diff(plan.times)[:, None]
        if np.any(step > config.step_velocity_tolerance * limits.velocity):
            raise BridgeInputError("velocity_limits", "successive points imply velocities "
                                   "beyond the joint velocity limits")
    q_now, _, _ = plan.reference(robot_now)
    error = float(np.max(np.abs(q_now - np.asarray(q_measured, dtype=float))))
    if error > config.max_start_error:
        raise BridgeInputError("start_error", f"the plan is {error:.3f} rad from the measured "
                               f"joints now (at most {config.max_start_error:g})")
    # A one-point plan is a step to hold at once: no time to get there.
    if len(plan.times) == 1 and error > config.max_hold_jump:
        raise BridgeInputError("hold_jump", f"a one-point plan {error:.3f} rad from the "
                               f"measured joints (at most {config.max_hold_jump:g})")
    if config.workspace_low is not None and config.workspace_high is not None:
        if gravity is None:
            raise ValueError("the workspace check needs the Panda model (GravityModel)")
        tips = gravity.tip_positions(plan.positions)
        low, high = np.asarray(config.workspace_low), np.asarray(config.workspace_high)
        outside = np.flatnonzero(np.any((tips < low) | (tips > high), axis=1))
        if len(outside):
            tip = np.round(tips[outside[0]], 3).tolist()
            raise BridgeInputError("workspace", f"point {outside[0]} puts the tool tip at {tip}, "
                                   f"outside the workspace {list(low)} .. {list(high)}")
    if running is not None:
        jump = float(np.max(np.abs(q_now - running.reference(robot_now)[0])))
        if jump > config.max_plan_jump:
            raise BridgeInputError("plan_jump", f"the plan is {jump:.3f} rad from the running "
                                   f"plan now (at most {config.max_plan_jump:g})")
    return JointTrajectory(plan.start_time, plan.times, plan.positions, plan.velocities,
                           efforts)


def _reason_of(message: str) -> str:
    if "NaN" in message or "not finite" in message:
        return "nan"
    if "limits" in message:
        return "limits"
    if "joint names" in message:
        return "joint_names"
    return "trajectory"


def stop_command(q: np.ndarray, limits: Limits, qd: np.ndarray | None = None,
                 deceleration: float = math.inf, points: int = 10) -> JointTrajectory:
    """The stop: from q moving at qd, every joint slowed at the same time to rest at
    `deceleration` (rad/s^2, the fastest joint's), then held; no feed-forward. Without qd (or
    an infinite deceleration) it holds q now. Positions stay inside the limits."""
    q = np.asarray(q, dtype=float)
    qd = np.zeros(7) if qd is None else np.asarray(qd, dtype=float)
    duration = float(np.max(np.abs(qd))) / deceleration if math.isfinite(deceleration) else 0.0
    if duration <= 1e-4:
        q = np.clip(q, limits.lower, limits.upper).reshape(1, 7)
        return JointTrajectory(0.0, np.zeros(1), q, np.zeros((1, 7)), np.zeros((1, 7)))
    t = np.linspace(0.0, duration, points)[:, None]
    positions = np.clip(q + qd * t - 0.5 * (qd / duration) * t**2, limits.lower, limits.upper)
    velocities = qd * (1.0 - t / duration)
    return JointTrajectory(0.0, t[:, 0].copy(), positions, velocities, np.zeros((points, 7)))


def describe(plan: JointTrajectory) -> str:
    """One line about a command, for logs (what dry-run would have sent)."""
    if len(plan.times) == 1 and not np.any(plan.velocities):
        return f"hold at {np.round(plan.positions[0], 3).tolist()}"
    return (f"{len(plan.times)} points over {plan.times[-1]:.3f} s from "
            f"{np.round(plan.positions[0], 3).tolist()} to "
            f"{np.round(plan.positions[-1], 3).tolist()}, max |effort| "
            f"{float(np.max(np.abs(plan.efforts))):.2f} Nm")
