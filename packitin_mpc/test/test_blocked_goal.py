"""A blocked goal (the planner expects the object to stay up at its pose): with a rigid hold,
the INSERTs that retry after a stall plan without the container's objects; everything else
plans with them, except the INSERTs that follow an insertion path (path_blind)."""

import mujoco
import numpy as np
import pytest

from packitin_core.catalogue import load_catalogue
from packitin_core.paths import InsertionPath
from packitin_core.scene import upright_scene
from packitin_mpc.controller import MeasuredState, MPCOptions, PackingMPC
from packitin_mpc.task import INSERT, PRE_PACK

PACK = np.array([0.55, 0.0, 0.0625])
SCENE = upright_scene([(load_catalogue().get("tomato_can"), (0.55, 0.0))])


def measured(mpc: PackingMPC) -> MeasuredState:
    w = mpc.world
    objects = {p.name: (np.array(p.pos), np.array(p.quat)) for p in SCENE.placed_objects}
    return MeasuredState(0.0, w.home_qpos[w.arm_qpos].copy(), np.zeros(7), objects)


def cycle(mpc: PackingMPC, stage: str, retries: int):
    """One MPC cycle with the task put in `stage` after `retries` stalls."""
    mpc.task.stage, mpc.task.retries = stage, retries
    return mpc.plan(measured(mpc))


def test_a_blocked_goals_retry_inserts_without_the_objects_and_lifts_with_them():
    mpc = PackingMPC(SCENE, MPCOptions(held_mode="rigid", threads=2))
    mpc.set_goal(PACK, ["tomato_can"], blocked=True)
    assert mpc.blocked
    assert cycle(mpc, INSERT, 0).stage == INSERT and not mpc.planning_blind  # the first INSERT
    plan = cycle(mpc, INSERT, 1)
    assert plan.stage == INSERT and mpc.planning_blind
    assert np.all(np.isfinite(plan.positions)) and np.all(np.isfinite(plan.efforts))
    blind_world = mpc._blind[0]
    assert blind_world.object_names == [] and "tomato_can" in mpc.world.object_names
    assert cycle(mpc, PRE_PACK, 1).stage == PRE_PACK and not mpc.planning_blind  # lifting back
    mpc.set_goal(PACK, ["tomato_can"])  # a new goal, not blocked
    assert cycle(mpc, INSERT, 1).stage == INSERT and not mpc.planning_blind
    mpc.close()  # both optimisers' threads
    assert mpc.optimizer._pool._shutdown and mpc._blind[1]._pool._shutdown


@pytest.mark.parametrize("held_mode", ["suction", "rigid"])
def test_only_a_rigid_hold_takes_a_blocked_goal_blind(held_mode):
    """Without objects the model predicts no end-effector force to keep low: a suction cup
    pushed so was force-stopped."""
    mpc = PackingMPC(SCENE, MPCOptions(held_mode=held_mode, threads=1))
    mpc.set_goal(PACK, ["tomato_can"], blocked=True)
    assert mpc.blocked == (held_mode == "rigid")
    cycle(mpc, INSERT, 1)
    assert mpc.planning_blind == (held_mode == "rigid")
    mpc.close()


def test_the_uninformed_physics_baseline_has_no_second_model():
    mpc = PackingMPC(SCENE, MPCOptions(held_mode="rigid", threads=1, uninformed_physics=True))
    mpc.set_goal(PACK, ["tomato_can"], blocked=True)
    cycle(mpc, INSERT, 1)
    assert not mpc.planning_blind and mpc._blind is None
    mpc.close()


@pytest.mark.parametrize("path_blind", [True, False])
def test_an_insert_that_follows_a_path_plans_without_the_objects_when_path_blind(path_blind):
    """The path came from the objects' physics (free bodies) that this model cannot
    reproduce: with path_blind the INSERT follows it in the model without them."""
    path = InsertionPath(np.array([0.0, 1.0]), np.array([PACK + [0, 0, 0.12], PACK]),
                         np.array([[0.0, 0.0, 1.0]] * 2))
    mpc = PackingMPC(SCENE, MPCOptions(held_mode="rigid", threads=1, path_blind=path_blind))
    mpc.set_goal(PACK, ["tomato_can"], path=path)
    assert cycle(mpc, PRE_PACK, 0).stage == PRE_PACK and not mpc.planning_blind
    plan = cycle(mpc, INSERT, 0)
    assert plan.stage == INSERT and mpc.planning_blind == path_blind
    assert np.all(np.isfinite(plan.positions))
    mpc.set_goal(PACK, ["tomato_can"])  # no path: the objects' model
    assert cycle(mpc, INSERT, 0).stage == INSERT and not mpc.planning_blind
    mpc.close()


def test_the_paths_push_is_added_to_an_inserts_efforts_as_jacobian_transpose_force():
    """path_feedforward: J_tip^T F along the plan, F the search's push at each step's time."""
    push = np.array([0.0, 5.0, -20.0])
    path = InsertionPath(np.array([0.0, 1.0]), np.array([PACK + [0, 0, 0.12], PACK]),
                         np.tile([0.0, 0.0, 1.0], (2, 1)), np.tile(push, (2, 1)))
    efforts = {}
    for gain in (0.0, 1.0):
        mpc = PackingMPC(SCENE, MPCOptions(held_mode="rigid", threads=1, path_feedforward=gain))
        mpc.set_goal(PACK, [], path=path)
        plan = cycle(mpc, INSERT, 0)
        efforts[gain] = plan.efforts
        if gain:
            expected = mpc._path_push(plan.positions)
            w, d = mpc.world, mujoco.MjData(mpc.world.model)  # J^T F at the first step
            d.qpos[w.arm_qpos] = plan.positions[0]
            mujoco.mj_kinematics(w.model, d)
            mujoco.mj_comPos(w.model, d)
            jacp = np.zeros((3, w.model.nv))
            mujoco.mj_jacSite(w.model, d, jacp, None, w.tip_site)
            first = jacp[:, w.arm_dof].T @ push
        mpc.close()
    added = efforts[1.0] - efforts[0.0]
    assert np.allclose(added, expected, atol=1e-9) and np.abs(expected).max() > 1.0
    assert np.allclose(added[0], first, atol=1e-9)
