"""The pack pose's yaw: residual and its Jacobian, the choice between the box's two symmetric
headings, PRE-PACK waiting for it, and a closed loop that turns the carton to it."""

import mujoco
import numpy as np

from packitin_core.scene import upright_scene
from packitin_core.world import World, WorldOptions
from packitin_mpc.closed_loop import ClosedLoop
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_mpc.costs import (
    DEFAULT_WEIGHTS,
    TaskCost,
    TaskTarget,
    TrajectoryQuantities,
    load_weights,
)
from packitin_mpc.task import INSERT, PRE_PACK, PackingTask
from packitin_sim.emulator import Emulator


def quantities(xaxis: np.ndarray) -> TrajectoryQuantities:
    n = xaxis.shape[0]
    return TrajectoryQuantities(np.zeros((n, 3)), None, None, None, None, None,
                                np.zeros((n - 1, 7)), xaxis)


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def test_the_yaw_residual_is_the_angle_and_its_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(6, 3))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    target = TaskTarget(PRE_PACK, np.zeros(3), yaw_axis=np.array([np.cos(0.3), np.sin(0.3)]))
    r, grad = TaskCost._yaw(quantities(x), target)
    expected = (0.3 - np.arctan2(x[:, 1], x[:, 0]) + np.pi) % (2 * np.pi) - np.pi
    assert np.allclose(r[:, 0], expected)
    for k in range(3):
        shifted = x.copy()
        shifted[:, k] += 1e-7
        numeric = (TaskCost._yaw(quantities(shifted), target)[0] - r)[:, 0] / 1e-7
        assert np.allclose(numeric, grad[:, k], atol=1e-4)


def test_weights_without_a_yaw_entry_give_it_no_weight(tmp_path):
    assert load_weights().stages["PRE_PACK"].terminal["yaw"][0] > 0  # the packaged file's
    lines = [ln for ln in DEFAULT_WEIGHTS.read_text().splitlines()
             if not ln.strip().startswith("yaw:")]
    path = tmp_path / "weights.yaml"
    path.write_text("\n".join(lines) + "\n")
    weights = load_weights(path)
    assert all(weights.stages[s].running["yaw"][0] == 0.0 for s in weights.stages)


def test_the_heading_chosen_keeps_joint_7_away_from_its_limit():
    pack = np.array([0.55, 0.0, 0.0625])
    # 90.5 degrees off: the shorter turn (-90.5 in yaw, q7 + 1.58) would take q7 from 1.5 to
    # 3.08, beyond its limit; the other heading turns 89.5 degrees the other way.
    task = PackingTask(pack, (), yaw_axis=np.array([np.cos(np.radians(-90.5)),
                                                    np.sin(np.radians(-90.5))]))
    task.choose_yaw_axis(np.array([1.0, 0.0, 0.0]), q7=1.5)
    assert task.yaw_axis[1] > 0.99  # aims at +y (yaw +89.5), q7 goes to about -0.06
    task.choose_yaw_axis(np.array([0.0, -1.0, 0.0]), q7=0.0)  # decided once
    assert task.yaw_axis[1] > 0.99


def test_the_heading_chosen_keeps_joint_7_within_what_the_joint_limit_cost_allows():
    """The shorter turn (70 degrees) would take q7 from HOME's 0.785 to 2.0 rad, where the
    MPC's cosh joint-limit cost held a carton 3.7 cm off its pre-pack pose: the 110 degree
    turn the other way, to q7 = -1.1, is chosen."""
    yaw = -np.radians(69.8)
    task = PackingTask(np.array([0.5, 0.085, 0.0625]), (),
                       yaw_axis=np.array([np.cos(yaw), np.sin(yaw)]))
    task.choose_yaw_axis(np.array([1.0, 0.0, 0.0]), q7=0.785)
    assert np.allclose(task.yaw_axis, [-np.cos(yaw), -np.sin(yaw)])
    near = PackingTask(np.array([0.5, 0.085, 0.0625]), (),
                       yaw_axis=np.array([np.cos(-0.5), np.sin(-0.5)]))
    near.choose_yaw_axis(np.array([1.0, 0.0, 0.0]), q7=0.785)  # to q7 = 1.3: the short turn
    assert np.allclose(near.yaw_axis, [np.cos(-0.5), np.sin(-0.5)])


def test_pre_pack_ends_only_at_the_pack_yaw():
    pack = np.array([0.55, 0.0, 0.0625])
    task = PackingTask(pack, (), yaw_axis=np.array([0.0, 1.0]))
    at_pre_pack = task.pre_pack_position
    assert task.update(at_pre_pack, 0, np.array([1.0, 0.0, 0.0])) == PRE_PACK
    assert task.update(at_pre_pack, 0, np.array([0.05, -1.0, 0.0])) == INSERT  # half turn: ok


def test_closed_loop_turns_the_carton_to_the_pack_yaw_in_free_space():
    scene = upright_scene([])
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions(uninformed_physics=True))
    pack = np.array([0.55, 0.03, 0.01 + 0.105 / 2])
    mpc.set_goal(pack, [], yaw_quat(np.radians(70.0)))
    result = ClosedLoop(emulator, mpc).run(time_limit=10.0, stop_at_fine_tune=True)
    assert result.outcome == "success", result
    w = emulator.world
    xaxis = w.data.xmat[w.held_body].reshape(3, 3)[:, 0]
    assert mpc.task.yaw_error(xaxis) < 0.2
    assert mujoco.mj_name2id(mpc.world.model, mujoco.mjtObj.mjOBJ_SENSOR, "held_xaxis") >= 0


def test_pre_pack_ends_below_the_pre_pack_pose_over_the_same_spot_but_not_beside_it():
    pack = np.array([0.55, 0.0, 0.0625])
    task = PackingTask(pack, ())
    tolerance = task.thresholds.pre_pack_tolerance
    above = task.pre_pack_position + [0.0, 0.0, 1.5 * tolerance]
    assert task.update(above) == PRE_PACK  # too high
    beside = pack + [1.5 * tolerance, 0.0, 0.0]
    assert task.update(beside) == PRE_PACK  # low, but not over the spot
    assert task.update(pack + [0.0, 0.5 * tolerance, 0.03]) == INSERT  # sank on the way
