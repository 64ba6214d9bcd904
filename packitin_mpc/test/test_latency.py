"""Latency: with predict_delay the MPC plans from the state predicted for the moment its plan
takes effect (the running plan's controls meanwhile), and starts the plan then."""

import numpy as np
import pytest

from packitin_core.catalogue import load_catalogue
from packitin_core.scene import upright_scene
from packitin_mpc.controller import MeasuredState, MPCOptions, PackingMPC

PACK = np.array([0.55, 0.0, 0.0625])
SCENE = upright_scene([(load_catalogue().get("tomato_can"), (0.62, 0.06))])


def measured(mpc: PackingMPC, t: float, q=None) -> MeasuredState:
    w = mpc.world
    objects = {p.name: (np.array(p.pos), np.array(p.quat)) for p in SCENE.placed_objects}
    q = w.home_qpos[w.arm_qpos].copy() if q is None else q
    return MeasuredState(t, q, np.zeros(7), objects)


def test_a_predicted_plan_starts_later_from_where_the_running_plan_takes_the_arm():
    mpc = PackingMPC(SCENE, MPCOptions(threads=1, predict_delay=0.12))
    mpc.set_goal(PACK, [])
    first = mpc.plan(measured(mpc, 1.0))
    assert first.start_time == pytest.approx(1.12)  # 20 steps of 6 ms after its state
    # The first plan had no controls to predict with (a cold start): it starts where the arm is.
    np.testing.assert_allclose(first.positions[0], mpc.world.home_qpos[mpc.world.arm_qpos],
                               atol=1e-9)
    for t in (1.04, 1.08, 1.12):  # a few cycles, so the warm start moves the arm
        plan = mpc.plan(measured(mpc, t))
    x0 = mpc.full_state(measured(mpc, 1.16))
    predicted = mpc.optimizer.predict(x0, 20)
    assert not np.allclose(predicted, x0)  # the running plan moves the arm meanwhile
    plan = mpc.plan(measured(mpc, 1.16))
    assert plan.start_time == pytest.approx(1.28)
    assert np.abs(plan.positions[0] - measured(mpc, 1.16).q).max() > 1e-4
    assert mpc.optimizer.predict(x0, 0) is x0
    mpc.close()


def test_without_a_delay_the_plan_starts_at_its_state():
    mpc = PackingMPC(SCENE, MPCOptions(threads=1))
    mpc.set_goal(PACK, [])
    plan = mpc.plan(measured(mpc, 2.0))
    assert plan.start_time == 2.0
    np.testing.assert_allclose(plan.positions[0], measured(mpc, 2.0).q, atol=1e-9)
    mpc.close()


def test_while_the_arm_tracks_its_plan_the_next_starts_from_the_running_plans_state():
    mpc = PackingMPC(SCENE, MPCOptions(threads=1, predict_delay=0.12))
    mpc.set_goal(PACK, [])
    w, opt = mpc.world, mpc.optimizer
    arm = np.arange(opt.X.shape[1])[opt._qpos][w.arm_qpos]
    plan = mpc.plan(measured(mpc, 1.0))
    for t in (1.12, 1.24):  # cycles as long as the delay: each plan acts from its start
        q_now = opt.X[0, opt._qpos][w.arm_qpos].copy()  # the running plan's start: the arm now
        expected = opt.X[20, arm].copy()                 # where it is the delay later
        plan = mpc.plan(measured(mpc, t, q=q_now))
        assert plan.start_time == pytest.approx(t + 0.12)
        np.testing.assert_allclose(plan.positions[0], expected, atol=1e-9)
    # Off its plan by more than reference_tolerance: predicted from the measured joints.
    off = opt.X[0, opt._qpos][w.arm_qpos] + 0.2
    reference = opt.X[20, arm].copy()
    plan = mpc.plan(measured(mpc, 1.36, q=off))
    assert np.abs(plan.positions[0] - reference).max() > 0.1
    mpc.close()
