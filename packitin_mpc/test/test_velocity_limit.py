"""The joint velocity limit residual: free below its band, a hinge beyond, and a closed loop whose
plans reach the robot late (an asynchronous MPC on a loaded machine) turning the carton without
throwing the arm about."""

import numpy as np
import pytest

from packitin_core import panda
from packitin_core.scene import upright_scene
from packitin_core.world import World, WorldOptions
from packitin_mpc.closed_loop import ClosedLoop
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_mpc.costs import (
    DEFAULT_WEIGHTS,
    JOINT_MID,
    VELOCITY_LIMIT_FRACTION,
    TaskCost,
    TaskTarget,
    TrajectoryQuantities,
    load_weights,
)
from packitin_sim.emulator import Emulator


def at_rest_except(qd: np.ndarray) -> TrajectoryQuantities:
    """A trajectory (len(qd) states) at the joints' midpoints with these joint velocities."""
    n = qd.shape[0]
    zaxis = np.tile([0.0, 0.0, 1.0], (n, 1))
    return TrajectoryQuantities(np.zeros((n, 3)), zaxis, np.zeros((n, 3)),
                                np.tile(JOINT_MID, (n, 1)), qd, np.zeros((n, 0, 2)),
                                np.zeros((n - 1, 7)))


def test_the_velocity_limit_costs_nothing_inside_its_band_and_grows_as_a_hinge_beyond():
    weights = load_weights()
    cost = TaskCost(weights, np.zeros(3), nx=14)
    band = VELOCITY_LIMIT_FRACTION * panda.VELOCITY_LIMITS
    target = TaskTarget("PRE_PACK", np.zeros(3))
    inside = at_rest_except(np.tile(0.99 * band, (3, 1)) * [[1], [-1], [1]])
    assert cost.breakdown(inside, target)["velocity_limit"] == 0.0
    excess = np.zeros(7)
    excess[6] = 0.5  # rad/s past joint 7's band, either way
    beyond = at_rest_except(np.vstack([band + excess, -(band + excess), band]))
    w = weights.stages["PRE_PACK"]
    scale = weights.scales["velocity_limit"]
    expected = 0.5 * (w.running["velocity_limit"][6] + w.running["velocity_limit"][6]) * (
        0.5 / scale) ** 2  # the last state is terminal and inside the band
    assert cost.breakdown(beyond, target)["velocity_limit"] == pytest.approx(expected)


def test_weights_without_a_velocity_limit_entry_give_it_no_weight(tmp_path):
    assert load_weights().stages["PRE_PACK"].running["velocity_limit"][0] > 0  # packaged
    lines = [ln for ln in DEFAULT_WEIGHTS.read_text().splitlines()
             if not ln.strip().startswith("velocity_limit:")]
    path = tmp_path / "weights.yaml"
    path.write_text("\n".join(lines) + "\n")
    weights = load_weights(path)
    assert all(not weights.stages[s].running["velocity_limit"].any() for s in weights.stages)


@pytest.mark.parametrize("yaw_degrees", [90.0, 135.0])
def test_a_turn_with_plans_a_tenth_of_a_second_late_stays_within_the_velocity_limits(
        yaw_degrees):
    """Each plan reaches the robot 0.1 s after the state it was made from, as the graph's in
    real time with every node on two loaded cores. Without the limit the first plans of a
    90-degree turn spun joint 7 at 7 rad/s, the robot jumped 0.1 s into each, and the arm was
    thrown about at four times the Panda's limits (the carton 0.7 m off)."""
    scene = upright_scene([])
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions(uninformed_physics=True))
    pack = np.array([0.55, 0.03, 0.01 + 0.105 / 2])
    yaw = np.radians(yaw_degrees)
    mpc.set_goal(pack, [], np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
    peak = np.zeros(7)

    def on_cycle(plan, e):
        peak[:] = np.maximum(peak, np.abs(e.world.arm_state()[1]))

    result = ClosedLoop(emulator, mpc, cycle=0.1).run(time_limit=8.0, stop_at_fine_tune=True,
                                                      on_cycle=on_cycle)
    assert result.outcome == "success", result
    assert np.all(peak < panda.VELOCITY_LIMITS), peak / panda.VELOCITY_LIMITS


def test_plans_are_sent_joint_margin_inside_the_joint_limits():
    from packitin_mpc.controller import Plan, plan_points

    q = np.tile(JOINT_MID, (3, 1))
    q[1] = panda.JOINT_UPPER + 0.5   # beyond every upper limit
    q[2] = panda.JOINT_LOWER - 0.01  # just below every lower one
    plan = Plan(0.0, np.array([0.0, 0.006, 0.012]), q, np.zeros((3, 7)), np.zeros((3, 7)),
                "INSERT", None, np.zeros(3))
    margin = 0.03
    points = plan_points(plan, margin)
    np.testing.assert_allclose(points[0]["positions"], JOINT_MID)  # inside: as planned
    np.testing.assert_allclose(points[1]["positions"], panda.JOINT_UPPER - margin)
    np.testing.assert_allclose(points[2]["positions"], panda.JOINT_LOWER + margin)
    assert plan_points(plan)[1]["positions"] == pytest.approx(panda.JOINT_UPPER)  # 0: onto
