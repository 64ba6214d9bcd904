"""A packing goal driven against the ROS-free emulator in lockstep, for tests and benchmarks.

Each cycle the emulator runs `cycle` seconds with the previous plan while the next one is
'computed' from the state at the cycle's start, as the asynchronous MPC does on the real
system. The goal's life cycle (time limit, force stop, detachment, success, new placements) is
the node's: goal.PackingGoal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from packitin_core import panda
from packitin_core.world import PUMP_DETACHED
from packitin_mpc.controller import MeasuredState, PackingMPC, Plan, plan_points
from packitin_mpc.goal import GoalSettings, PackingGoal


@dataclass
class EpisodeResult:
    outcome: str               # Outcome.label: "success" (reached FINE_TUNE), "timeout", ...
    stage: str
    execution_time: float      # s of sim time
    final_distance: float      # m, held object to the pack pose
    reached_fine_tune_at: float | None
    mean_ee_force: float
    cycles: int
    mean_iteration_time: float
    max_ee_force: float = 0.0  # N, largest external end-effector force of any step


class ClosedLoop:
    def __init__(self, emulator, mpc: PackingMPC, cycle: float = 0.04, delayed: bool = True,
                 sensor=None):
        """delayed: a plan reaches the robot a cycle after the state it was made from (the
        asynchronous MPC in real time); False: at once (the graph's lockstep hardware waits
        for it). sensor: the object states come from `sensor.measure(emulator)` instead of
        the ground truth, and `sensor.observe(emulator)` sees every physics step (mocap
        through the estimator, say)."""
        self.emulator, self.mpc, self.cycle = emulator, mpc, cycle
        self.delayed, self.sensor = delayed, sensor

    def measure(self) -> MeasuredState:
        e, w = self.emulator, self.emulator.world
        q, qd = w.arm_state()
        if self.sensor is not None:
            objects, velocities = self.sensor.measure(e)
            return MeasuredState(e.time, q, qd, objects, velocities)
        objects, velocities = {}, {}
        for name, body in zip(w.object_names, w.object_bodies, strict=True):
            objects[name] = w.object_pose(name)
            v = np.zeros(6)
            mujoco.mj_objectVelocity(w.model, w.data, mujoco.mjtObj.mjOBJ_BODY, int(body), v, 0)
            velocities[name] = v
        return MeasuredState(e.time, q, qd, objects, velocities)

    def run(self, time_limit: float = 20.0, stop_at_fine_tune: bool = False, on_cycle=None,
            goal: PackingGoal | None = None) -> EpisodeResult:
        """Run `goal` (default: the task set on the MPC, with this time limit, ending at
        FINE-TUNE when stop_at_fine_tune) to its end."""
        e = self.emulator
        if goal is None:
            goal = PackingGoal.adopt(self.mpc, GoalSettings(
                time_limit=time_limit, continue_to_done=not stop_at_fine_tune))
        start = e.time
        forces, iteration_times, cycles = [], [], 0
        reached = None
        while not goal.check(e.time):
            new_plan = goal.plan(self.measure())
            if new_plan is None:  # ended, or a new placement pending (never in-process)
                break
            iteration_times.append(new_plan.stats.total_time)
            if not self.delayed:
                self._command(new_plan)
            for _ in range(int(round(self.cycle / e.model.opt.timestep))):
                e.step()
                if self.sensor is not None:
                    self.sensor.observe(e)
                force = float(np.linalg.norm(e.external_force))
                forces.append(force)
                goal.add_force(force)
                if e.force_stopped:
                    goal.force_stopped(e.fault)
                    break
                if e.pump.state == PUMP_DETACHED:
                    goal.detached(e.fault)
                    break
            if self.delayed:  # the new plan reaches the robot a cycle after its state
                self._command(new_plan)
            cycles += 1
            if on_cycle is not None:
                on_cycle(new_plan, e)
            if goal.reached_fine_tune and reached is None:
                reached = e.time - start
            if goal.finished:
                break
        goal.check(e.time)  # a stop or detachment in the last cycle ends it
        held = self.mpc.held_position(self.mpc.full_state(self.measure()))
        return EpisodeResult(goal.outcome.label, self.mpc.task.stage, e.time - start,
                             self.mpc.task.distance(held), reached,
                             float(np.mean(forces)) if forces else 0.0, cycles,
                             float(np.mean(iteration_times)) if iteration_times else math.nan,
                             float(np.max(forces)) if forces else 0.0)

    def _command(self, plan: Plan) -> None:
        e = self.emulator
        points = plan_points(plan, self.mpc.options.joint_margin)
        e.command(e.validate(list(panda.JOINT_NAMES), points, plan.start_time))
