"""INSERT's weights on a retry: a stalled INSERT lifts back and tries again, each time with the
weights of insert_retry_factors multiplied by factor ** retries (pushing harder), and only then,
and only when the tool holds the object rigidly."""

import numpy as np
import pytest

from packitin_core.scene import upright_scene
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_mpc.costs import (
    DEFAULT_WEIGHTS,
    TaskCost,
    TaskTarget,
    TrajectoryQuantities,
    load_weights,
)
from packitin_mpc.task import INSERT, PackingTask, StageThresholds


def pressing(force: float, n: int = 4) -> TrajectoryQuantities:
    """A trajectory of n states with the tool tip pressed by force N along its z axis."""
    zaxis = np.tile([0.0, 0.0, 1.0], (n, 1))
    tip_force = np.tile([0.0, 0.0, force], (n, 1))
    return TrajectoryQuantities(np.zeros((n, 3)), zaxis, tip_force, np.zeros((n, 7)),
                                np.zeros((n, 7)), np.zeros((n, 0, 2)), np.zeros((n - 1, 7)))


def weights_with(tmp_path, factors: str):
    text = "\n".join(ln for ln in DEFAULT_WEIGHTS.read_text().splitlines()
                     if not ln.startswith(("insert_retry_factors", "  ee_force: ")))
    path = tmp_path / "weights.yaml"
    path.write_text(text + "\n" + factors)
    return load_weights(path)


def test_each_retry_scales_inserts_force_cost_by_its_factor_and_no_other_stage(tmp_path):
    cost = TaskCost(weights_with(tmp_path, "insert_retry_factors:\n  ee_force: 0.1\n"),
                    np.zeros(3), nx=14)
    quantities = pressing(30.0)
    force = {(stage, k): cost.breakdown(quantities, TaskTarget(stage, np.zeros(3), retries=k))
             ["ee_force"] for stage in ("INSERT", "PRE_PACK") for k in (0, 1, 2)}
    assert force[("INSERT", 0)] > 0
    assert force[("INSERT", 1)] == pytest.approx(0.1 * force[("INSERT", 0)])
    assert force[("INSERT", 2)] == pytest.approx(0.01 * force[("INSERT", 0)])
    assert force[("PRE_PACK", 2)] == force[("PRE_PACK", 0)]
    # The position cost is the same on every retry: only the listed residuals change.
    position = [cost.breakdown(quantities, TaskTarget("INSERT", np.ones(3), retries=k))["pos_z"]
                for k in (0, 2)]
    assert position[0] == position[1] > 0


def test_without_factors_a_retry_inserts_with_the_first_inserts_weights(tmp_path):
    cost = TaskCost(weights_with(tmp_path, ""), np.zeros(3), nx=14)
    first, retry = (cost.breakdown(pressing(30.0), TaskTarget("INSERT", np.zeros(3), retries=k))
                    ["ee_force"] for k in (0, 3))
    assert first == retry > 0


@pytest.mark.parametrize("factors", ["insert_retry_factors:\n  ee_force: 2.0\n",
                                     "insert_retry_factors:\n  ee_force: -0.1\n",
                                     "insert_retry_factors:\n  pushing: 0.5\n",
                                     "insert_retry_factors: [ee_force]\n"])
def test_factors_outside_zero_to_one_or_for_unknown_residuals_are_refused(tmp_path, factors):
    with pytest.raises(ValueError, match="insert_retry_factors"):
        weights_with(tmp_path, factors)


def test_the_task_tells_the_cost_how_many_inserts_stalled():
    pack = np.array([0.55, 0.0, 0.0625])
    task = PackingTask(pack, (), StageThresholds(), timestep=0.006)
    assert task.update(task.pre_pack_position) == INSERT
    assert task.target().retries == 0
    stuck = pack + [0.0, 0.0, 0.05]
    while task.stage == INSERT:  # no lower for stall_time: lifts back
        task.update(stuck, elapsed_steps=7)
    assert task.update(task.pre_pack_position, elapsed_steps=7) == INSERT
    assert task.retries == 1 and task.target().retries == 1


def test_the_packaged_weights_push_harder_on_a_retry():
    assert 0.0 <= load_weights().insert_retry_factors["ee_force"] < 1.0


def test_only_a_rigid_hold_pushes_without_the_force_cost_on_a_retry():
    """A suction cup lets go under the moment such a push makes (2 Nm about the tip)."""
    scene = upright_scene([])
    rigid = PackingMPC(scene, MPCOptions(held_mode="rigid", threads=1))
    suction = PackingMPC(scene, MPCOptions(threads=1))  # the default, as the hardware's
    assert rigid.optimizer.cost.weights.insert_retry_factors == load_weights().insert_retry_factors
    assert suction.optimizer.cost.weights.insert_retry_factors == {}
    with pytest.raises(ValueError, match="held_mode"):
        PackingMPC(scene, MPCOptions(held_mode="magnetic", threads=1))
