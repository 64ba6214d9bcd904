"""The emulated hardware, free of ROS: the Panda's 1 kHz joint controller, its safety stop and
the vacuum pump, stepping a World.

Each step: the reference (q_d, qd_d, tau_ff) of the latest trajectory at the current time (or a
hold, when there is no fresh command or after a safety stop) goes through the PD + FF law; the
held object's weight is compensated like a configured load; MuJoCo steps; then the suction cup
lets go if it is overloaded, and the robot stops if the external force exceeds the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from packitin_core import panda
from packitin_core.tracking import (
    PAPER_KD,
    PAPER_KP,
    JointTrajectory,
    hold_trajectory,
    make_trajectory,
    pd_ff_torque,
)
from packitin_core.world import (
    PUMP_DETACHED,
    PUMP_HOLDING,
    PUMP_OFF,
    PUMP_VACUUM_NO_OBJECT,
    World,
    cross,
    held_load_torque,
)

# As a plain int: comparing an array with the pybind enum is ~50 us.
_EQUALITY = int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)

# How far the held object's top face may be from the tip for the vacuum to grip it.
GRIP_DISTANCE = 0.01


@dataclass
class ControllerConfig:
    kp: np.ndarray = field(default_factory=lambda: PAPER_KP.copy())
    kd: np.ndarray = field(default_factory=lambda: PAPER_KD.copy())
    command_timeout: float = 0.25  # s of sim time without a fresh command: hold position
    force_limit: float = math.inf  # N of external force at the end effector: safety stop
    # s of sim time after its start (the state it was planned from) that a trajectory takes
    # effect: the time a plan takes to be made and sent, which a lockstep run would otherwise
    # not have. Later than that, it takes effect on arrival.
    command_delay: float = 0.0


@dataclass
class PumpReading:
    state: int
    attached_object: str
    pull_force: float  # N along the tool axis, positive pulling the object off the cup
    moment: float      # Nm about the tip


class Rate:
    """Fires at a fixed rate of sim time (the hardware's publishing schedule)."""

    def __init__(self, hz: float):
        self.period = 1.0 / hz if hz > 0 else math.inf
        self.next = 0.0

    def due(self, t: float) -> bool:
        if t + 1e-9 < self.next:
            return False
        # After a stall (a pause, a slow step) fire once, not a burst of missed ticks.
        self.next = max(self.next + self.period, t + 0.5 * self.period)
        return True


class Emulator:
    def __init__(self, world: World, config: ControllerConfig | None = None):
        self.world = world
        self.model, self.data = world.model, world.data
        self.config = config or ControllerConfig()
        self.reset()

    # ---- state -----------------------------------------------------------------------------
    def reset(self) -> None:
        self.world.reset()
        self.trajectory: JointTrajectory | None = None
        self._pending: list[JointTrajectory] = []  # commanded, waiting for command_delay
        self.last_command_time = -math.inf
        self._hold: JointTrajectory | None = None
        self.force_stopped = False
        self.fault = ""
        self.torque = np.zeros(7)
        self.external_force = np.zeros(3)
        self.external_torque = np.zeros(3)
        holding = self.world.held_name is not None
        self.pump = PumpReading(PUMP_HOLDING if holding else PUMP_OFF,
                                self.world.held_name or "", 0.0, 0.0)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measured positions, velocities and the commanded torques (excluding gravity)."""
        q, qd = self.world.arm_state()
        return q, qd, self.torque.copy()

    # ---- commands ----------------------------------------------------------------------------
    def validate(self, joint_names: list[str], points: list[dict],
                 start_time: float) -> JointTrajectory:
        """A JointTrajectory from a command, or TrajectoryError saying why it is refused."""
        return make_trajectory(joint_names, points, start_time, panda.JOINT_NAMES,
                               panda.JOINT_LOWER, panda.JOINT_UPPER, panda.VELOCITY_LIMITS,
                               panda.TORQUE_LIMITS)

    def command(self, trajectory: JointTrajectory) -> None:
        """Track this trajectory from its start (+ command_delay) on, or from now if that has
        passed; until then the current one goes on (ignored after a safety stop, until
        reset)."""
        self._pending.append(trajectory)
        self._take_due_commands()

    def _take_due_commands(self) -> None:
        delay = self.config.command_delay
        now = self.time + 1e-9
        due, waiting = [], []
        for trajectory in self._pending:
            (due if trajectory.start_time + max(delay, 0.0) <= now else waiting).append(
                trajectory)
        if not due:
            return
        self._pending = waiting
        self.trajectory = due[-1]  # the latest to arrive of those due
        self.last_command_time = self.time
        self._hold = None

    def clear_fault(self) -> None:
        """Acknowledge a safety stop, as after Franka's error recovery; the robot keeps holding."""
        self.force_stopped = False
        self.fault = ""

    def _reference(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = self.time
        fresh = (self.trajectory is not None and not self.force_stopped
                 and t - self.last_command_time <= self.config.command_timeout)
        if fresh:
            return self.trajectory.reference(t)
        if self._hold is None:  # hold where the robot is when the hold begins
            self._hold = hold_trajectory(self.data.qpos[self.world.arm_qpos], t)
        return self._hold.reference(t)

    # ---- stepping ----------------------------------------------------------------------------
    def step(self, steps: int = 1) -> None:
        w, m, d = self.world, self.model, self.data
        for _ in range(steps):
            if self._pending:
                self._take_due_commands()
            q, qd = d.qpos[w.arm_qpos], d.qvel[w.arm_dof]
            q_d, qd_d, tau_ff = self._reference()
            self.torque = pd_ff_torque(q, qd, q_d, qd_d, tau_ff, self.config.kp, self.config.kd,
                                       panda.TORQUE_LIMITS)
            d.ctrl[w.actuators] = self.torque
            d.qfrc_applied[w.arm_dof] = self._load_torque()
            mujoco.mj_step(m, d)
            self._update_pump()
            self._check_force()

    def _load_torque(self) -> np.ndarray:
        if self.pump.state != PUMP_HOLDING or self.world.pump_weld < 0:
            return np.zeros(7)
        return held_load_torque(self.world, self.data)

    def _check_force(self) -> None:
        force, torque = self.world.ee_contact_wrench()
        self.external_force, self.external_torque = force, torque
        magnitude = float(np.linalg.norm(force))
        if magnitude > self.config.force_limit and not self.force_stopped:
            self.force_stopped = True
            self.fault = (f"external force {magnitude:.1f} N exceeded the limit "
                          f"{self.config.force_limit:.1f} N: robot stopped")
            self._hold = None

    # ---- the pump ----------------------------------------------------------------------------
    def _update_pump(self) -> None:
        w = self.world
        if w.pump_weld < 0 or self.pump.state != PUMP_HOLDING:
            return
        pull, moment = suction_load(w, self.data)
        self.pump.pull_force, self.pump.moment = pull, moment
        limits = w.options.suction
        if pull > limits.max_pull_force or moment > limits.max_moment:
            self.data.eq_active[w.pump_weld] = 0
            self.pump = PumpReading(PUMP_DETACHED, "", pull, moment)
            self.fault = (f"object detached: pull-off {pull:.1f} N (limit "
                          f"{limits.max_pull_force:.1f}), moment {moment:.2f} Nm (limit "
                          f"{limits.max_moment:.2f})")

    def vacuum(self) -> str:
        """Switch the vacuum on; grips the object to pack if its top face is at the tip.
        Returns a message for the caller."""
        w, d = self.world, self.data
        if w.pump_weld < 0:
            self.pump = PumpReading(PUMP_HOLDING if w.held_name else PUMP_OFF,
                                    w.held_name or "", 0.0, 0.0)
            return "the held object is rigidly attached in this model"
        if self.pump.state == PUMP_HOLDING:
            return f"already holding {w.held_name}"
        tip = d.site_xpos[w.tip_site]
        top_face = d.xpos[w.held_body] + d.xmat[w.held_body].reshape(3, 3)[:, 2] * (
            0.5 * w.scene.object_to_pack_spec.height)
        if np.linalg.norm(top_face - tip) > GRIP_DISTANCE:
            self.pump = PumpReading(PUMP_VACUUM_NO_OBJECT, "", 0.0, 0.0)
            return "vacuum on, but no object at the tip"
        _set_weld_to_current_pose(self.model, d, w.pump_weld, w.nozzle_body, w.held_body)
        d.eq_active[w.pump_weld] = 1
        self.pump = PumpReading(PUMP_HOLDING, w.held_name, 0.0, 0.0)
        return f"holding {w.held_name}"

    def drop_off(self) -> str:
        w = self.world
        if w.pump_weld < 0:
            return "the held object is rigidly attached in this model: it cannot be dropped"
        self.data.eq_active[w.pump_weld] = 0
        self.pump = PumpReading(PUMP_OFF, "", 0.0, 0.0)
        return "vacuum off: object released"


def suction_load(world: World, data: mujoco.MjData) -> tuple[float, float]:
    """(pull-off force N, moment Nm about the tip) that the suction weld carries now."""
    # MuJoCo puts equality rows first; the weld is usually the only equality: rows 0-5.
    types, ids = data.efc_type[:6], data.efc_id[:6]
    if types.size == 6 and (types == _EQUALITY).all() and (ids == world.pump_weld).all():
        rows = slice(0, 6)
    else:
        rows = np.flatnonzero((data.efc_type == _EQUALITY) & (data.efc_id == world.pump_weld))
        if rows.size == 0:
            return 0.0, 0.0
    dof = world.held_dof
    jacobian = data.efc_J.reshape(data.nefc, world.model.nv)[rows, dof:dof + 6]
    generalized = jacobian.T @ data.efc_force[rows]
    force = generalized[:3]  # world frame, at the object's centre of mass
    torque_com = data.xmat[world.held_body].reshape(3, 3) @ generalized[3:]
    tip = data.site_xpos[world.tip_site]
    tool_axis = data.site_xmat[world.tip_site].reshape(3, 3)[:, 2]
    moment = torque_com + cross(data.xipos[world.held_body] - tip, force)
    pull = float(force @ -tool_axis)  # the cup pulls the object towards the tool
    return pull, float(np.linalg.norm(moment))


def _set_weld_to_current_pose(model, data, weld: int, body1: int, body2: int) -> None:
    """Make the weld hold body2 where it is now relative to body1 (a cup grips in place)."""
    rot1 = data.xmat[body1].reshape(3, 3)
    rel_pos = rot1.T @ (data.xpos[body2] - data.xpos[body1])
    q1_inv = np.zeros(4)
    mujoco.mju_negQuat(q1_inv, data.xquat[body1])
    rel_quat = np.zeros(4)
    mujoco.mju_mulQuat(rel_quat, q1_inv, data.xquat[body2])
    model.eq_data[weld, 3:6] = rel_pos
    model.eq_data[weld, 6:10] = rel_quat
