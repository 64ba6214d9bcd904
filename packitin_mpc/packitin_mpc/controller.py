"""The MPC controller without ROS: state in, one optimiser iteration, a joint trajectory out.

`PackingMPC` owns the nominal model (rigid pump, the container's objects unless configured as
the Uninformed Physics baseline), the optimiser and the task stages. `plan(state)` takes the
measured arm state and object states, advances the stage, warm-starts from the shifted previous
solution, runs one iLQR iteration and returns the trajectory for the hardware's PD + FF loop.
A goal's life cycle around it is goal.PackingGoal; closed_loop.ClosedLoop runs it against the
ROS-free emulator in lockstep, for tests and benchmarks.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import mujoco
import numpy as np

from packitin_core import panda
from packitin_core.paths import InsertionPath
from packitin_core.scene import Scene
from packitin_core.world import World, nominal_options
from packitin_mpc.costs import Weights, load_weights
from packitin_mpc.ilqr import ILQR, IterationStats
from packitin_mpc.task import (
    INSERT,
    PackingTask,
    StageThresholds,
)

HELD_MODES = ("suction", "rigid")


@dataclass
class MPCOptions:
    horizon: int = 100                 # T
    timestep: float = 0.006            # dt of the model
    # Derivatives every k-th step: 20 packs as many as 10 in 1/1.27 of the time (experiments.md).
    derivative_interval: int = 20
    threads: int = 2
    uninformed_physics: bool = False   # baseline: the container's objects removed from the model
    # How the tool holds the object: "suction" (it lets go under a pull or a moment) or "rigid".
    # Only a rigid hold takes the weights' insert_retry_factors: a suction cup let go under them.
    held_mode: str = "suction"
    iterations_per_cycle: int = 1
    thresholds: StageThresholds = field(default_factory=StageThresholds)
    # "slide": the container's objects only translate in the model; "free": they also rotate
    # (simulated; the optimiser state keeps their positions only).
    object_joints: str = "slide"
    # Contact dimensionality in the model: 3, no torsional friction (the objects only translate
    # here): a cheaper step, and the loop packs as many. 0: the catalogue's condim 4.
    contact_condim: int = 3
    # An INSERT that follows an insertion path plans it without the container's objects: the
    # path already came from their physics (the search's free bodies), which this model's
    # cannot reproduce, so it would only argue with it.
    path_blind: bool = True
    # An INSERT that follows an insertion path with its search's pushes adds this times the
    # push (J_tip^T F, F the drive's force at the path's time) to the plan's efforts: the
    # model without the objects predicts no resistance, so its plan alone pushes with only the
    # tracking error's stiffness. 0 = off.
    path_feedforward: float = 0.0
    # Latency: plan from the state predicted this far (s) after the measured one (the running
    # plan's controls meanwhile), for the moment the plan takes effect, and start it then. 0 =
    # plan from the measured state (lockstep, where the hardware waits).
    predict_delay: float = 0.0
    # ... with the arm taken from the running plan's states while the measured joints are within
    # this (rad) of them.
    reference_tolerance: float = 0.05
    # rad: plans are sent this far inside the joint limits, beyond the robot-side margin (the
    # franka bridge's commands.position_margin) so that what is sent is never refused for it
    # (0: onto the limits; 0.03 beside a 0.02 margin is not the default yet, experiments.md).
    joint_margin: float = 0.0


@dataclass
class MeasuredState:
    time: float                        # s
    q: np.ndarray                      # (7,)
    qd: np.ndarray                     # (7,)
    objects: dict[str, tuple[np.ndarray, np.ndarray]]  # name -> (pos, quat wxyz)
    object_velocities: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (6,)


@dataclass
class Plan:
    start_time: float                  # s: the time of the state the plan starts from
    times: np.ndarray                  # (T+1,) s from start_time
    positions: np.ndarray              # (T+1, 7)
    velocities: np.ndarray             # (T+1, 7)
    efforts: np.ndarray                # (T+1, 7) feed-forward, excluding gravity
    stage: str
    stats: IterationStats
    held_position: np.ndarray          # (3,) at the plan's start


class StepClock:
    """Whole model steps elapsed between the states the MPC plans from. The remainder carries
    over: states a fraction of a step apart (the graph's lockstep hardware often moves 2-10 ms
    per cycle) must add up, or the warm start and the OR decay would stand still."""

    def __init__(self, timestep: float):
        self.timestep = timestep
        self.time: float | None = None  # the time the steps so far have reached

    def reset(self) -> None:
        self.time = None

    def advance(self, t: float) -> int:
        """Steps from the last call's time to t (0 at the first call or when t went back)."""
        if self.time is None or t < self.time - self.timestep:  # first state, or a reset
            self.time = t
            return 0
        steps = max(0, int(round((t - self.time) / self.timestep)))
        self.time += steps * self.timestep
        return steps


class PackingMPC:
    def __init__(self, scene: Scene, options: MPCOptions | None = None,
                 weights: Weights | None = None):
        options = options or MPCOptions()
        if options.held_mode not in HELD_MODES:
            raise ValueError(f"held_mode must be one of {HELD_MODES}, got {options.held_mode!r}")
        self.options = options
        weights = weights or load_weights()
        if options.held_mode != "rigid":
            weights = dataclasses.replace(weights, insert_retry_factors={})
        self.scene, self.weights = scene, weights
        self.world = self._world(not options.uninformed_physics)
        self.optimizer = ILQR(self.world, weights, options.horizon,
                              options.derivative_interval, options.threads)
        self.task: PackingTask | None = None
        self._steps_clock = StepClock(options.timestep)
        self._data = mujoco.MjData(self.world.model)
        # The model without the container's objects, for the INSERTs of a goal set `blocked`
        # (built on first use): world, optimiser, data.
        self._blind = None
        self.blocked = False
        self._blind_active = False  # whether the last cycle planned without the objects
        self._jac_data: mujoco.MjData | None = None  # for the path's pushes
        self._predicted_steps = 0  # steps ahead of its state the last plan started

    def _world(self, include_objects: bool) -> World:
        o = self.options
        return World(self.scene, nominal_options(o.timestep, include_objects, task_sensors=True,
                                                 object_joints=o.object_joints,
                                                 contact_condim=o.contact_condim))

    def set_goal(self, pack_position: np.ndarray, collision_objects: list[str],
                 pack_quat: np.ndarray | None = None, retries: int = 0,
                 blocked: bool = False, path: InsertionPath | None = None) -> None:
        """A new packing goal: G by name; objects not in the model (Uninformed Physics) are
        ignored; pack_quat (wxyz), when given, is the yaw to pack at; retries > 0: it replaces
        a goal that stalled so many times and starts as their retry (PackingTask). blocked:
        the planner expects the object to stay up at this pose (no descent of its reached the
        floor), so a retry's INSERT plans without the container's objects: the model that
        predicts the stall would only stall again, and pushing down regardless is what is
        left. Only with a rigid hold: that model predicts no end-effector force to keep low,
        and a suction cup pushed so was force-stopped instead of timing out. path: an
        insertion path for each INSERT to follow (the weights' path residual). Raises
        ValueError for a goal outside the container."""
        pack_position = np.asarray(pack_position, float)
        if pack_position.shape != (3,) or not np.all(np.isfinite(pack_position)):
            raise ValueError("the pack position must be 3 finite numbers")
        yaw_axis = None
        if pack_quat is not None:
            quat = np.asarray(pack_quat, float)
            if quat.shape != (4,) or not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-6:
                raise ValueError("the pack orientation must be a non-zero quaternion (wxyz)")
            rotation = np.zeros(9)
            mujoco.mju_quat2Mat(rotation, quat / np.linalg.norm(quat))
            x_axis = rotation.reshape(3, 3)[:2, 0]
            if np.linalg.norm(x_axis) > 1e-3:  # no yaw for an x axis pointing up or down
                yaw_axis = x_axis / np.linalg.norm(x_axis)
        container = self.world.scene.container
        local = container.world_to_container(pack_position)
        half = 0.5 * np.array(container.size[:2])
        if np.any(np.abs(local[:2]) > half) or not (0.0 <= local[2] <= container.h_max):
            raise ValueError(f"pack position {np.round(pack_position, 3).tolist()} is outside "
                             f"the container (inner {container.size[0]:.2f} x "
                             f"{container.size[1]:.2f} m, h_max {container.h_max:.2f} m)")
        names = self.world.object_names
        repulsed = tuple(names.index(n) for n in collision_objects if n in names)
        inside = lambda p: bool(np.all(np.abs(container.world_to_container(p)[:2]) <= half))
        self.task = PackingTask(pack_position, repulsed, self.options.thresholds, inside,
                                yaw_axis, self.options.timestep, retries, path)
        self.optimizer.reset_controls()
        self._steps_clock.reset()
        self._predicted_steps = 0
        self.blocked = bool(blocked) and self.options.held_mode == "rigid"
        self._blind_active = False

    def close(self) -> None:
        """Stop the optimisers' threads (the blind model's too, when it was built)."""
        self.optimizer.close()
        if self._blind is not None:
            self._blind[1].close()

    @property
    def planning_blind(self) -> bool:
        """Whether the last cycle planned without the container's objects (the INSERT of a
        blocked goal's retry)."""
        return self._blind_active

    def full_state(self, measured: MeasuredState) -> np.ndarray:
        """The nominal model's state from measurements (objects missing from them keep the
        scene's poses; the model has no objects in the Uninformed Physics baseline)."""
        return self._full_state(measured, self.world, self.optimizer, self._data)

    def _full_state(self, measured: MeasuredState, w: World, optimizer: ILQR,
                    d: mujoco.MjData) -> np.ndarray:
        d.time = measured.time
        d.qpos[:] = w.home_qpos
        d.qvel[:] = 0.0
        d.qpos[w.arm_qpos] = measured.q
        d.qvel[w.arm_dof] = measured.qd
        for name, qadr, dadr in zip(w.object_names, w.object_qpos, w.object_dof, strict=True):
            free = w.options.object_joints == "free"
            if name in measured.objects:
                pos, quat = measured.objects[name]
                d.qpos[qadr:qadr + 3] = pos
                if free:
                    d.qpos[qadr + 3:qadr + 7] = quat
                else:  # the model's objects only translate: they keep the measured orientation
                    w.set_object_orientation(name, quat)
            if name in measured.object_velocities:
                velocity = measured.object_velocities[name]  # angular, linear; world
                d.qvel[dadr:dadr + 3] = velocity[3:]
                if free and name in measured.objects:  # a free joint's angular part is local
                    rotation = np.zeros(9)
                    mujoco.mju_quat2Mat(rotation, np.asarray(measured.objects[name][1], float))
                    d.qvel[dadr + 3:dadr + 6] = rotation.reshape(3, 3).T @ velocity[:3]
        return optimizer.full_state(d)

    def held_position(self, x: np.ndarray) -> np.ndarray:
        d = self._data
        mujoco.mj_setState(self.world.model, d, x, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_kinematics(self.world.model, d)
        return d.xpos[self.world.held_body].copy()

    def _path_push(self, q: np.ndarray) -> np.ndarray:
        """Joint torques (len(q), 7) that push the tool tip with the path's drive force at
        each planned step's path time (the arm's Jacobian at the planned joints)."""
        w, task = self.world, self.task
        if self._jac_data is None:
            self._jac_data = mujoco.MjData(w.model)
        d = self._jac_data
        forces = task.path.force_at(task.path_time + self.options.timestep * np.arange(len(q)))
        jacp = np.zeros((3, w.model.nv))
        torques = np.zeros((len(q), 7))
        for k in range(len(q)):
            if not np.any(forces[k]):
                continue
            d.qpos[w.arm_qpos] = q[k]
            mujoco.mj_kinematics(w.model, d)
            mujoco.mj_comPos(w.model, d)
            mujoco.mj_jacSite(w.model, d, jacp, None, w.tip_site)
            torques[k] = jacp[:, w.arm_dof].T @ forces[k]
        return torques

    def plan(self, measured: MeasuredState) -> Plan:
        if self.task is None:
            raise RuntimeError("no goal: call set_goal first")
        x0 = self.full_state(measured)
        dt = self.options.timestep
        elapsed = self._steps_clock.advance(measured.time)
        held = self.held_position(x0)
        held_xaxis = self._data.xmat[self.world.held_body].reshape(3, 3)[:, 0].copy()
        self.task.choose_yaw_axis(held_xaxis, float(measured.q[6]))
        stage = self.task.update(held, elapsed, held_xaxis)
        target = self.task.target(self.options.horizon)
        optimizer = self.optimizer
        blind = (self.blocked and self.task.retries > 0
                 or self.options.path_blind and self.task.path is not None) \
            and stage == INSERT and not self.options.uninformed_physics
        if blind:
            if self._blind is None:
                world = self._world(False)
                self._blind = (world, ILQR(world, self.weights, self.options.horizon,
                                           self.options.derivative_interval,
                                           self.options.threads), mujoco.MjData(world.model))
            world, optimizer, data = self._blind
            x0 = self._full_state(measured, world, optimizer, data)
            target = dataclasses.replace(target, repulsed=())
        switched = blind != self._blind_active
        if switched:  # the other model takes over the controls planned
            optimizer.U[:] = (self._blind[1] if self._blind_active else self.optimizer).U
            self._blind_active = blind
        ahead = int(round(self.options.predict_delay / dt)) if self.options.predict_delay > 0 \
            else 0
        # The warm start began at the last plan's (predicted) start: `now` steps before this
        # state (negative when the cycle was shorter than the delay).
        now = elapsed - self._predicted_steps
        optimizer.shift(now)
        if ahead:
            # The arm from the running plan's own states (the hardware's PD holds it to them),
            # while it tracks them; the objects (and an arm off its plan) from the measured
            # state under the running plan's controls.
            index = np.arange(x0.size)
            qpos = index[optimizer._qpos][optimizer.world.arm_qpos]
            qvel = index[optimizer._qvel][optimizer.world.arm_dof]
            reference = None
            if not switched and self._predicted_steps and 0 <= now + ahead <= self.options.horizon:
                tracked = optimizer.X[max(now, 0), qpos]
                if np.max(np.abs(tracked - measured.q)) < self.options.reference_tolerance:
                    reference = optimizer.X[now + ahead].copy()
            x0 = optimizer.predict(x0, ahead)
            if reference is not None:
                x0[qpos], x0[qvel] = reference[qpos], reference[qvel]
            optimizer.shift(ahead + min(now, 0))
        self._predicted_steps = ahead
        stats = None
        for _ in range(max(1, self.options.iterations_per_cycle)):
            stats = optimizer.iterate(x0, target)
        q, qd = optimizer.planned_arm()
        efforts = np.vstack([optimizer.U, np.zeros((1, 7))])
        if stage == INSERT and self.task.path is not None and self.options.path_feedforward:
            efforts += self.options.path_feedforward * self._path_push(q)
        times = np.arange(self.options.horizon + 1) * dt
        return Plan(measured.time + ahead * dt, times, q, qd, efforts, stage, stats, held)


def inside_joint_limits(q: np.ndarray, joint_margin: float = 0.0) -> np.ndarray:
    """Joint positions clipped to joint_margin (rad) inside the joint limits."""
    return np.clip(q, panda.JOINT_LOWER + joint_margin, panda.JOINT_UPPER - joint_margin)


def plan_points(plan: Plan, joint_margin: float = 0.0) -> list[dict]:
    """The plan as trajectory points, joint_margin (rad) inside the joint limits and inside the
    velocity and torque limits."""
    positions = inside_joint_limits(plan.positions, joint_margin)
    velocities = np.clip(plan.velocities, -panda.VELOCITY_LIMITS, panda.VELOCITY_LIMITS)
    efforts = np.clip(plan.efforts, -panda.TORQUE_LIMITS, panda.TORQUE_LIMITS)
    return [dict(time=float(t), positions=positions[i].tolist(),
                 velocities=velocities[i].tolist(), efforts=efforts[i].tolist())
            for i, t in enumerate(plan.times)]
