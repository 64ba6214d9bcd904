"""A goal's life cycle without ROS (goal.PackingGoal): how it ends, once, and new placements."""

import math

import numpy as np
import pytest

from packitin_core.catalogue import load_catalogue
from packitin_core.scene import upright_scene
from packitin_mpc.controller import MeasuredState, MPCOptions, PackingMPC
from packitin_mpc.goal import (
    GoalSettings,
    Outcome,
    PackingGoal,
    Placement,
    PlacementAnswer,
)
from packitin_mpc.task import FINE_TUNE, INSERT, PRE_PACK

PACK = np.array([0.55, 0.0, 0.0625])
ELSEWHERE = np.array([0.50, -0.05, 0.0625])
SCENE = upright_scene([(load_catalogue().get("tomato_can"), (0.62, 0.05))])


@pytest.fixture(scope="module")
def mpc():
    mpc = PackingMPC(SCENE, MPCOptions(held_mode="rigid", threads=1, horizon=10))
    yield mpc
    mpc.close()


def measured(mpc: PackingMPC, t: float = 0.0) -> MeasuredState:
    w = mpc.world
    objects = {p.name: (np.array(p.pos), np.array(p.quat)) for p in SCENE.placed_objects}
    return MeasuredState(t, w.home_qpos[w.arm_qpos].copy(), np.zeros(7), objects)


class Recorder:
    def __init__(self):
        self.ends = []

    def __call__(self, goal, end):
        self.ends.append((end.outcome, end.message, end.hold))


class InProcessPlacements:
    """A placement source answering at once (as the trials' planner), or never."""

    unavailable = "no planner here"

    def __init__(self, answers, pending=False):
        self.answers, self.pending, self.asked = list(answers), pending, []

    def ask(self, seed: int) -> bool:
        self.asked.append(seed)
        return True

    def answer(self):
        if self.pending:
            return None
        return self.answers.pop(0)


def test_the_time_limit_ends_a_goal_with_timeout_or_success_after_fine_tune(mpc):
    ends = Recorder()
    goal = PackingGoal(mpc, Placement(PACK, None, ()), GoalSettings(time_limit=1.0),
                       on_end=ends)
    assert not goal.check(5.0) and goal.start_time == 5.0  # the first state starts its clock
    assert not goal.check(5.9)
    assert goal.check(6.0) and goal.outcome == Outcome.TIMEOUT
    assert ends.ends == [(Outcome.TIMEOUT, "time limit of 1 s reached (stage PRE_PACK)", True)]
    assert goal.check(7.0) and len(ends.ends) == 1  # ended once

    goal = PackingGoal(mpc, Placement(PACK, None, ()),
                       GoalSettings(time_limit=1.0, continue_to_done=True))
    goal.check(0.0)
    goal.reached_fine_tune = True
    assert goal.check(1.0) and goal.outcome == Outcome.SUCCESS
    assert "after reaching FINE-TUNE" in goal.message


def test_reports_from_other_threads_end_the_goal_at_its_next_check(mpc):
    goal = PackingGoal(mpc, Placement(PACK, None, ()))
    goal.check(0.0)
    goal.add_force(4.0)
    goal.add_force(math.nan)  # not a sample
    goal.add_force(6.0)
    assert goal.mean_force() == pytest.approx(5.0)
    goal.detached("")
    goal.force_stopped("34 N over the limit")
    assert not goal.finished  # until the driver checks
    assert goal.check(0.1) and goal.outcome == Outcome.FORCE_FAILURE
    assert goal.message == "34 N over the limit" and goal.outcome.label == "force_failure"
    goal.cancel()
    assert goal.check(0.2) and goal.outcome == Outcome.FORCE_FAILURE  # the first end stands


def test_a_plan_that_reaches_fine_tune_ends_the_goal_with_success(mpc):
    ends = Recorder()
    goal = PackingGoal(mpc, Placement(PACK, None, ()), on_end=ends)
    goal.check(0.0)
    plan = goal.plan(measured(mpc))
    assert plan is not None and plan.stage == PRE_PACK and not goal.finished
    mpc.task.stage = FINE_TUNE
    plan = goal.plan(measured(mpc, 0.04))
    assert goal.outcome == Outcome.SUCCESS and goal.reached_fine_tune
    assert ends.ends[0][0] == Outcome.SUCCESS and np.all(np.isfinite(goal.held_position))


def test_a_bad_placement_is_refused_and_the_mpc_keeps_its_goal(mpc):
    mpc.set_goal(PACK, [])
    task = mpc.task
    with pytest.raises(ValueError, match="outside the container"):
        PackingGoal(mpc, Placement(np.array([9.0, 0.0, 0.06]), None, ()))
    with pytest.raises(ValueError, match="plan_cost"):
        PackingGoal(mpc, Placement(PACK, None, (), cost=math.nan))
    assert mpc.task is task


def stall(goal: PackingGoal, mpc: PackingMPC, t: float):
    mpc.task.stage, mpc.task.stalls = INSERT, mpc.task.stalls + 1
    return goal.plan(measured(mpc, t))


def test_a_stalled_insert_gets_new_placements_up_to_the_maximum(mpc):
    new = Placement(ELSEWHERE, None, ("tomato_can",), cost=0.2, blocked=True)
    source = InProcessPlacements([PlacementAnswer(new), PlacementAnswer(new)])
    goal = PackingGoal(mpc, Placement(PACK, None, ()), GoalSettings(max_new_placements=2),
                       placements=source)
    goal.check(0.0)
    assert stall(goal, mpc, 0.0) is not None
    assert source.asked == [1] and goal.new_placements == 1
    assert goal.placement is new and goal.task is mpc.task and mpc.blocked
    assert np.allclose(mpc.task.pack_position, ELSEWHERE)
    stall(goal, mpc, 0.04)
    stall(goal, mpc, 0.08)
    assert source.asked == [1, 2] and goal.new_placements == 2  # no more than the maximum


def test_a_refused_placement_keeps_the_pose_and_is_asked_once_per_stalled_task(mpc):
    source = InProcessPlacements([PlacementAnswer(None, "refused: no")])
    goal = PackingGoal(mpc, Placement(PACK, None, ()), GoalSettings(max_new_placements=3),
                       placements=source)
    goal.check(0.0)
    task = mpc.task
    stall(goal, mpc, 0.0)
    stall(goal, mpc, 0.04)
    assert source.asked == [1] and goal.new_placements == 0 and mpc.task is task
    assert np.allclose(goal.placement.position, PACK)


def test_a_lockstep_goal_plans_nothing_while_its_new_placement_is_pending(mpc):
    source = InProcessPlacements([], pending=True)
    goal = PackingGoal(mpc, Placement(PACK, None, ()),
                       GoalSettings(max_new_placements=1, wait_for_placement=True),
                       placements=source)
    goal.check(0.0)
    assert stall(goal, mpc, 0.0) is not None  # the stalled cycle's plan, then the ask
    assert goal.waiting and goal.plan(measured(mpc, 0.04)) is None
    source.pending = False
    source.answers = [PlacementAnswer(Placement(ELSEWHERE, None, ()))]
    assert goal.plan(measured(mpc, 0.08)) is not None and not goal.waiting
    assert goal.new_placements == 1
