"""PRE-PACK's way in: the held object stays above the walls until it is over its pre-pack pose."""

import numpy as np

from packitin_core.scene import upright_scene
from packitin_core.world import World, WorldOptions
from packitin_mpc.costs import DEFAULT_WEIGHTS, ApproachHeight, TaskTarget, load_weights
from packitin_mpc.ilqr import APPROACH_MARGIN, approach_height
from packitin_mpc.task import INSERT, PRE_PACK, PackingTask

TARGET = np.array([0.55, 0.05, 0.1825])


def test_the_residual_is_the_depth_below_the_floor_once_off_the_target_sideways():
    a = ApproachHeight(floor=0.22)
    mid = 0.5 * (a.inner + a.outer)
    points = np.array([
        [0.55, 0.05, 0.10],               # over the target, low: free to go down
        [0.55 + 0.9 * a.inner, 0.05, 0.10],
        [0.60, 0.05, 0.25],               # off, but above the floor
        [0.60, 0.05, 0.20],               # off, 2 cm below it
        [0.55, 0.05 - mid, 0.20],         # half way through the gate
    ])
    r, _ = a.residual_and_jacobian(points, TARGET, jacobian=False)
    assert r.shape == (5, 1)
    assert np.allclose(r[:, 0], [0.0, 0.0, 0.0, 0.02, 0.5 * 0.02])


def test_the_residual_jacobian_matches_finite_differences():
    a = ApproachHeight(floor=0.22)
    rng = np.random.default_rng(3)
    for _ in range(30):
        angle = rng.uniform(-np.pi, np.pi)
        distance = rng.uniform(0.0, 2.0 * a.outer)
        pos = TARGET + [distance * np.cos(angle), distance * np.sin(angle), 0.0]
        pos[2] = a.floor + rng.uniform(-0.05, 0.01)
        r, dr = a.residual_and_jacobian(pos[None], TARGET)
        eps = 1e-7
        for k in range(3):
            moved = pos + eps * np.eye(3)[k]
            numeric = (a.residual_and_jacobian(moved[None], TARGET, jacobian=False)[0] - r)[0]
            assert np.allclose(numeric / eps, dr[0, :, k], atol=1e-4), (pos, k)


def test_only_the_first_pre_pack_comes_in_from_above():
    pack = np.array([0.55, 0.0, 0.0625])
    task = PackingTask(pack, (), timestep=0.006)
    assert task.target().approach
    task.update(task.pre_pack_position)
    assert task.stage == INSERT and not task.target().approach
    retry = PackingTask(pack, (), timestep=0.006, retries=1)
    assert retry.stage == PRE_PACK and not retry.target().approach  # it lifts among the objects


def test_the_optimisers_floor_has_the_carton_a_margin_over_the_walls():
    scene = upright_scene([])
    a = approach_height(World(scene, WorldOptions(held_mode="rigid", task_sensors=True)))
    c = scene.container
    assert np.isclose(a.floor, c.pos[2] + c.wall_height + 0.5 * scene.object_to_pack_spec.height
                      + APPROACH_MARGIN)


def test_weights_without_an_approach_entry_give_it_no_weight(tmp_path):
    assert load_weights().stages["PRE_PACK"].running["approach_height"].all()
    assert not load_weights().stages["INSERT"].running["approach_height"].any()
    lines = [ln for ln in DEFAULT_WEIGHTS.read_text().splitlines()
             if not ln.strip().startswith("approach_height:")]
    path = tmp_path / "weights.yaml"
    path.write_text("\n".join(lines) + "\n")
    weights = load_weights(path)
    assert all(not s.running["approach_height"].any() for s in weights.stages.values())


def test_a_target_without_the_approach_costs_nothing_below_the_floor():
    assert not TaskTarget(PRE_PACK, TARGET).approach  # the default: the MPC's other users


def test_a_first_pre_pack_that_stops_getting_closer_may_come_down_beside_the_pose():
    """Held above the walls 1.8 cm beside the pre-pack pose (the arm's joint-limit cost
    against the pull of the pose): after stall_time without stall_progress closer, the approach
    is dropped, and the carton may come down to go on within pre_pack_tolerance."""
    task = PackingTask(np.array([0.5, 0.075, 0.0625]), (), timestep=0.006)
    th = task.thresholds
    hovering = task.pre_pack_position + [0.0, -0.018, 0.04]
    steps = int(round(0.1 / task.timestep))
    for _ in range(int(th.stall_time / 0.1)):
        assert task.update(hovering, steps) == PRE_PACK and task.target().approach
    task.update(hovering, 2 * steps)
    assert not task.target().approach
    closing = PackingTask(np.array([0.5, 0.075, 0.0625]), (), timestep=0.006)
    for k in range(2 * int(th.stall_time / 0.1)):  # 1 cm closer every 0.1 s: still coming
        closing.update(closing.pre_pack_position + [0.0, -0.3 + 0.01 * k, 0.05], steps)
    assert closing.target().approach
