"""An INSERT that follows an insertion path: the path's poses over the horizon, paced by how
closely the held object keeps up, and the path residual that pulls it along."""

import numpy as np
import pytest

from packitin_core.paths import InsertionPath
from packitin_mpc.costs import TaskCost, TaskTarget, TrajectoryQuantities, load_weights
from packitin_mpc.task import INSERT, PRE_PACK, PackingTask, StageThresholds

PACK = np.array([0.5, 0.0, 0.05])
DT = 0.006


def tilted_descent() -> InsertionPath:
    """From the pre-pack pose down to the pack pose over 1.2 s, tilting 0.3 rad on the way."""
    times = np.linspace(0.0, 1.2, 5)
    start = PACK + [0.0, 0.0, StageThresholds().clearance]
    positions = start + np.linspace(0.0, 1.0, 5)[:, None] * (PACK - start)
    tilt = np.array([0.0, 0.3, 0.3, 0.1, 0.0])
    zaxes = np.column_stack([np.sin(tilt), np.zeros(5), np.cos(tilt)])
    return InsertionPath(times, positions, zaxes)


@pytest.mark.parametrize("times, positions", [
    ([0.0], [[0, 0, 0]]),                        # one pose is no path
    ([0.0, 0.0], [[0, 0, 0], [0, 0, 1]]),        # times must increase
    ([0.0, 1.0], [[0, 0, 0], [0, 0, np.nan]]),   # finite
    ([0.0, 1.0], [[0, 0, 0]]),                   # one position per time
])
def test_a_malformed_path_is_refused(times, positions):
    with pytest.raises(ValueError):
        InsertionPath(times, positions, np.tile([0.0, 0.0, 1.0], (len(positions), 1)))


def test_the_path_interpolates_and_holds_its_ends():
    path = tilted_descent()
    positions, zaxis_xy = path.at([-1.0, 0.15, 5.0])
    assert np.allclose(positions[0], path.positions[0])
    assert np.allclose(positions[2], PACK)
    assert positions[1][2] == pytest.approx(0.5 * (path.positions[0, 2] + path.positions[1, 2]))
    assert zaxis_xy.shape == (3, 2) and zaxis_xy[1, 0] == pytest.approx(0.5 * np.sin(0.3))


def test_the_path_time_runs_only_while_the_held_object_keeps_up():
    path = tilted_descent()
    task = PackingTask(PACK, (), timestep=DT, path=path)
    assert task.update(path.positions[0]) == INSERT and task.path_time == 0.0
    task.update(path.positions[0], elapsed_steps=50)  # on the path's start: it runs on
    assert task.path_time == pytest.approx(50 * DT)
    ahead = task.path_time
    task.update(path.positions[0] + [0.05, 0.0, -0.001], elapsed_steps=50)  # 5 cm off: waits
    assert task.path_time == ahead
    target = task.target(horizon=10)
    assert target.path_positions.shape == (11, 3) and target.path_zaxis_xy.shape == (11, 2)
    assert np.allclose(target.path_positions[0], path.at([ahead])[0][0])
    assert task.target().path_positions is None  # no horizon, no path poses


def test_only_an_insert_with_a_path_carries_one():
    assert PackingTask(PACK, (), timestep=DT).target(10).path_positions is None
    task = PackingTask(PACK, (), timestep=DT, path=tilted_descent())
    assert task.stage == PRE_PACK and task.target(10).path_positions is None


def test_the_path_residual_costs_the_distance_to_the_path_in_insert_only():
    weights = load_weights()
    assert weights.stages["INSERT"].running["path"].all()
    assert not weights.stages["PRE_PACK"].running["path"].any()
    cost = TaskCost(weights, np.zeros(3), nx=14)
    n = 4
    held = np.tile(PACK, (n, 1))
    quantities = TrajectoryQuantities(held, np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3)),
                                      np.zeros((n, 7)), np.zeros((n, 7)), np.zeros((n, 0, 2)),
                                      np.zeros((n - 1, 7)))
    on_path = TaskTarget(INSERT, PACK, path_positions=held.copy(), path_zaxis_xy=np.zeros((n, 2)))
    off_path = TaskTarget(INSERT, PACK, path_positions=held + [0.02, 0.0, 0.0],
                          path_zaxis_xy=np.zeros((n, 2)))
    assert cost.breakdown(quantities, TaskTarget(INSERT, PACK))["path"] == 0.0
    assert cost.breakdown(quantities, on_path)["path"] == 0.0
    assert cost.breakdown(quantities, off_path)["path"] > 0.0
