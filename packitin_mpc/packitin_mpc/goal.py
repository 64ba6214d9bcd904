"""A packing goal's life cycle, without ROS: from acceptance to its one outcome.

`PackingGoal` owns the rules that decide how a goal ends, so that the MPC node and the ROS-free
closed loop of the tests and trials follow the same ones:

- the time limit, in the time of the states planned from: TIMEOUT, or SUCCESS when FINE-TUNE
  was reached on the way (`continue_to_done`);
- a cancel (ABORTED), a force stop reported by the robot (FORCE_FAILURE), the object lost by
  the pump (OBJECT_DETACHED), reported from any thread;
- SUCCESS on reaching FINE-TUNE (the paper's success) or, with `continue_to_done`, DONE;
- a new placement after an INSERT stalls, asked of a `PlacementSource` (the planner behind a
  ROS service, or called in-process), at most `max_new_placements` times: the goal goes on
  towards the new pose and its G.

Whoever drives it calls `check(time)` and then `plan(state)` once a cycle; `on_end` hears of
the end once (the node holds the arm and publishes the status there).
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from packitin_core.paths import InsertionPath
from packitin_mpc.controller import MeasuredState, PackingMPC, Plan
from packitin_mpc.task import DONE, FINE_TUNE, INSERT, PRE_PACK


class Outcome(enum.IntEnum):
    """How a goal ended; the values are packitin_msgs/TaskStatus's OUTCOME_* constants."""

    RUNNING = 0
    SUCCESS = 1
    TIMEOUT = 2
    FORCE_FAILURE = 3
    OBJECT_DETACHED = 4
    ABORTED = 5

    @property
    def label(self) -> str:
        return self.name.lower()  # "force_failure", as the benchmark's tables print it


@dataclass(frozen=True)
class Placement:
    """Where to pack, as the planner answers: pack position, orientation (wxyz; None: no yaw),
    G, its cost J, whether its descent stayed up (blocked), and an insertion path."""

    position: np.ndarray
    quat: np.ndarray | None
    collision_objects: tuple[str, ...]
    cost: float = 0.0
    blocked: bool = False
    path: InsertionPath | None = None


@dataclass(frozen=True)
class PlacementAnswer:
    """A placement source's answer: the placement, or why there is none."""

    placement: Placement | None
    problem: str = ""


class PlacementSource(Protocol):
    """Plans new placements from where the objects are now. `ask` starts one (False: none can
    be asked for, with the reason in `unavailable`); `answer` is None while it is pending."""

    unavailable: str

    def ask(self, seed: int) -> bool: ...

    def answer(self) -> PlacementAnswer | None: ...


@dataclass(frozen=True)
class GoalSettings:
    time_limit: float = 20.0          # s of the states' time (the paper's 20 s)
    continue_to_done: bool = False    # after FINE-TUNE, go on until DONE or the time limit
    max_new_placements: int = 0       # new placements after stalled INSERTs; 0 = the paper
    # A new placement replaces the stalled goal as its retry (lifting to its pre-pack pose
    # first) rather than afresh in PRE-PACK.
    placement_as_retry: bool = False
    # While a new placement is pending, plan nothing (a lockstep simulator waits, so runs
    # repeat); otherwise the arm goes on lifting meanwhile, as in real time.
    wait_for_placement: bool = False


@dataclass
class GoalEnd:
    outcome: Outcome
    message: str
    hold: bool                        # the arm should be held where it is


class PackingGoal:
    """One goal on a PackingMPC. Raises ValueError (nothing changed) for a placement the MPC
    refuses (outside the container, a bad orientation)."""

    def __init__(self, mpc: PackingMPC, placement: Placement,
                 settings: GoalSettings | None = None,
                 placements: PlacementSource | None = None,
                 on_end: Callable[[PackingGoal, GoalEnd], None] | None = None,
                 log: Callable[[str], None] | None = None, _adopt: bool = False):
        if not (math.isfinite(placement.cost) and placement.cost >= 0.0):
            raise ValueError(f"plan_cost must be >= 0 (0 = not given), got {placement.cost}")
        self.settings = settings or GoalSettings()
        if not (math.isfinite(self.settings.time_limit) and self.settings.time_limit > 0.0):
            raise ValueError(f"the time limit must be > 0 s, got {self.settings.time_limit}")
        self.mpc, self.placements = mpc, placements
        self._on_end, self._log = on_end, log or (lambda text: None)
        self._lock = threading.Lock()
        if not _adopt:
            self._set(placement, retries=0)
        self.placement = placement
        self.task = mpc.task
        self.start_time: float | None = None   # the first checked state's time
        self.execution_time = 0.0
        self.stage = PRE_PACK
        self.reached_fine_tune = False
        self.held_position: np.ndarray | None = None
        self.new_placements = 0
        self.force_sum, self.force_count = 0.0, 0
        self.outcome, self.message = Outcome.RUNNING, ""
        self._reports: dict[Outcome, str] = {}  # ends reported by other threads
        self._asked_for = None                   # the task a new placement was asked for
        self._pending = False

    @classmethod
    def adopt(cls, mpc: PackingMPC, settings: GoalSettings | None = None, **kwargs) -> PackingGoal:
        """A goal around the task already set on `mpc` (mpc.set_goal called by the caller)."""
        if mpc.task is None:
            raise RuntimeError("no goal: call set_goal first")
        return cls(mpc, Placement(np.asarray(mpc.task.pack_position, float), None, ()),
                   settings, _adopt=True, **kwargs)

    def _set(self, placement: Placement, retries: int) -> None:
        self.mpc.set_goal(placement.position, list(placement.collision_objects), placement.quat,
                          retries, blocked=placement.blocked, path=placement.path)

    # ---- reports from outside -------------------------------------------------------------
    @property
    def finished(self) -> bool:
        return self.outcome != Outcome.RUNNING

    def cancel(self) -> None:
        self._report(Outcome.ABORTED, "canceled")

    def force_stopped(self, fault: str) -> None:
        self._report(Outcome.FORCE_FAILURE, fault or "the robot reported a force stop")

    def detached(self, error: str) -> None:
        self._report(Outcome.OBJECT_DETACHED, error or "the pump lost the object")

    def _report(self, outcome: Outcome, message: str) -> None:
        with self._lock:
            if not self.finished:
                self._reports.setdefault(outcome, message)

    def add_force(self, force: float) -> None:
        """An end-effector force sample (N) for the goal's mean, once it has started."""
        if self.start_time is not None and math.isfinite(force):
            with self._lock:
                self.force_sum += float(force)
                self.force_count += 1

    def mean_force(self) -> float:
        return self.force_sum / self.force_count if self.force_count else 0.0

    def distance(self) -> float:
        if self.held_position is None:
            return math.nan
        return float(np.linalg.norm(self.held_position - self.placement.position))

    def end(self, outcome: Outcome, message: str, hold: bool = True) -> bool:
        """End the goal (once); True when this call ended it."""
        with self._lock:
            if self.finished:
                return False
            self.outcome, self.message = Outcome(outcome), message
        if self._on_end is not None:
            self._on_end(self, GoalEnd(self.outcome, message, hold))
        return True

    # ---- the cycle ------------------------------------------------------------------------
    def check(self, now: float) -> bool:
        """Apply what was reported and the time limit at time `now` (s, the states' clock);
        True when the goal has ended."""
        if self.finished:
            return True
        with self._lock:
            reports = dict(self._reports)
        for outcome in (Outcome.ABORTED, Outcome.FORCE_FAILURE, Outcome.OBJECT_DETACHED):
            if outcome in reports:
                self.end(outcome, reports[outcome])
                return True
        if math.isfinite(now):
            if self.start_time is None:
                self.start_time = now
            self.execution_time = max(0.0, now - self.start_time)
            limit = self.settings.time_limit
            if self.execution_time >= limit:
                reached = " after reaching FINE-TUNE" if self.reached_fine_tune else ""
                self.end(Outcome.SUCCESS if self.reached_fine_tune else Outcome.TIMEOUT,
                         f"time limit of {limit:g} s reached{reached} (stage {self.stage})")
                return True
        return False

    @property
    def waiting(self) -> bool:
        """Whether the next plan waits for a pending new placement (wait_for_placement)."""
        return self._pending and self.settings.wait_for_placement

    def plan(self, measured: MeasuredState) -> Plan | None:
        """One MPC iteration from `measured`; None while waiting for a new placement. When the
        plan reaches the goal's end (FINE-TUNE, or DONE), the goal ends with SUCCESS first and
        the plan is not to be sent."""
        if self._pending:
            self._take_placement()
            if self.waiting or self.finished:
                return None
        plan = self.mpc.plan(measured)
        if plan.stage != self.stage:
            retry = self.stage == INSERT and plan.stage == PRE_PACK
            task = self.mpc.task
            self._log(f"stage {self.stage} -> {plan.stage}" + (
                f": INSERT stalled, lifting back to retry ({task.retries} of "
                f"{task.thresholds.max_retries})" if retry else "")
                + f", held object at {np.round(plan.held_position, 3).tolist()}")
        self.stage, self.held_position = plan.stage, plan.held_position
        self.reached_fine_tune |= plan.stage in (FINE_TUNE, DONE)
        if not self.reached_fine_tune:
            self._ask_for_placement()
        if plan.stage == DONE:
            self.end(Outcome.SUCCESS, "the held object reached the container base (FINE-TUNE) "
                     "and is within the fine-tune tolerance of the pack pose (DONE)")
        elif plan.stage == FINE_TUNE and not self.settings.continue_to_done:
            self.end(Outcome.SUCCESS, "the held object reached the container base (FINE-TUNE)")
        return plan

    # ---- new placements after a stall -----------------------------------------------------
    def _ask_for_placement(self) -> None:
        task = self.mpc.task
        if task.stalls == 0 or self._asked_for is task or self._pending \
                or self.new_placements >= self.settings.max_new_placements:
            return
        self._asked_for = task  # once per stalled task, answered or not
        if self.placements is None or not self.placements.ask(self.new_placements + 1):
            why = self.placements.unavailable if self.placements is not None else "no planner"
            self._log(f"INSERT stalled, but {why}: keeping the pack pose")
            return
        self._pending = True
        self._log("INSERT stalled: asked for a new placement from where the objects are now")
        self._take_placement()  # an in-process planner answers at once

    def _take_placement(self) -> None:
        answer = self.placements.answer()
        if answer is None:
            return
        self._pending = False
        if self.reached_fine_tune:
            return  # the retry reached the base meanwhile: nothing to replace
        problem = answer.problem
        if answer.placement is not None:
            retries = self.mpc.task.retries if self.settings.placement_as_retry else 0
            try:
                self._set(answer.placement, retries)
            except ValueError as error:
                problem = str(error)
            else:
                self.placement, self.task = answer.placement, self.mpc.task
                self.new_placements += 1
                self.stage = self.mpc.task.stage
                self._log(f"new placement {self.new_placements} of "
                          f"{self.settings.max_new_placements}: pack at "
                          f"{np.round(self.placement.position, 3).tolist()}, G = "
                          f"{list(self.placement.collision_objects)}")
                return
        self._log(f"new placement not used, keeping the pack pose: {problem}")
