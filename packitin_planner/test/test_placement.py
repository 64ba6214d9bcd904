"""The ROS-free placement planner (Algorithm 1) on hand-built scenes."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from packitin_core.catalogue import load_catalogue
from packitin_core.footprint import containment_violations, has_collision_free_placement
from packitin_core.scene import PlacedObject, Scene
from packitin_planner.placement import (
    STRATEGY_RANDOM,
    PlacementPlanner,
    PlannerSettings,
    PlanningInputError,
)

CATALOGUE = load_catalogue()
CONTAINER = CATALOGUE.container  # inner floor x in [-0.115, 0.115], y in [-0.135, 0.135]

# Around the walls, 2 mm apart; the middle-left region (x -0.113..0.028, y -0.068..0.058) is
# free and larger than the passata carton (63 x 90 mm) at any yaw.
AROUND_THE_WALLS = [
    ("tea_box", (-0.0505, 0.0955)),
    ("biscuit_box", (-0.033, -0.1005)),
    ("tomato_can", (0.0765, 0.0965)),
    ("soup_can", (0.080, -0.100)),
    ("tuna_can", (0.0705, 0.0)),
]
# A can in the middle of that region leaves strips of at most 36 mm: no free placement.
CAN_IN_THE_GAP = ("sweetcorn_can", (-0.04, -0.005))
FREE_REGION = ((-0.113, 0.028), (-0.068, 0.058))  # container frame, x and y


def hand_built_scene(objects, scene_id: str) -> Scene:
    """The catalogue's container and object to pack, with objects upright at (x, y) in the
    container frame, resting on the floor."""
    specs = {CATALOGUE.object_to_pack.name: CATALOGUE.object_to_pack}
    placed = []
    for name, (x, y) in objects:
        spec = CATALOGUE.get(name)
        specs[name] = spec
        world = CONTAINER.container_to_world(np.array([x, y, 0.5 * spec.height]))
        placed.append(PlacedObject(name, tuple(world), CONTAINER.quat))
    return Scene(scene_id=scene_id, seed=None, container=CONTAINER, object_specs=specs,
                 object_to_pack=CATALOGUE.object_to_pack.name, placed_objects=placed)


@pytest.fixture(scope="module")
def gap_planner():
    scene = hand_built_scene(AROUND_THE_WALLS, "one_free_gap")
    assert has_collision_free_placement(scene)  # the premise
    with PlacementPlanner(scene) as planner:
        yield planner


@pytest.fixture(scope="module")
def full_planner():
    scene = hand_built_scene([*AROUND_THE_WALLS, CAN_IN_THE_GAP], "no_free_gap")
    assert not has_collision_free_placement(scene)  # certified: no placement anywhere
    # Without the fallback, which every plan here would run (no probe reaches the floor): the
    # tests of Algorithm 1 and the descent count S samples; the fallback has its own below.
    with PlacementPlanner(scene, PlannerSettings(fallback_candidates=0)) as planner:
        yield planner


@pytest.fixture(scope="module")
def full_plan(full_planner):
    return full_planner.plan(seed=0)


def container_frame(position) -> np.ndarray:
    return CONTAINER.world_to_container(np.asarray(position))


def yaw_and_tilt(quat) -> tuple[float, float]:
    """Yaw about the container's z and the angle between the object's z and the container's."""
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, np.asarray(quat, dtype=float))
    local = CONTAINER.rotation.T @ rotation.reshape(3, 3)
    return math.atan2(local[1, 0], local[0, 0]), math.acos(np.clip(local[2, 2], -1.0, 1.0))


def test_with_one_free_gap_the_planner_picks_it_and_g_is_empty(gap_planner):
    result = gap_planner.plan(seed=0)
    assert result.collision_objects == []
    assert result.lasting_penetrations == 0
    assert result.cost < 1e-3  # nothing was pushed
    x, y, z = container_frame(result.pack_pos)
    (x_low, x_high), (y_low, y_high) = FREE_REGION
    assert x_low < x < x_high and y_low < y < y_high
    # The returned pose itself is free too, and upright on the floor.
    assert gap_planner.collisions_at(None, result.pack_pos, result.pack_quat) == []
    assert z == pytest.approx(0.5 * gap_planner.object_spec.height, abs=1e-9)
    assert yaw_and_tilt(result.pack_quat)[1] < 1e-6


def test_without_a_free_gap_the_pose_pushes_objects_and_everything_stays_inside(
        full_planner, full_plan):
    assert full_plan.collision_objects  # G is not empty: the object must push to get there
    assert set(full_plan.collision_objects) <= set(full_planner.placed_names)
    assert full_plan.lasting_penetrations == 0
    settled = full_planner.settled_scene(full_plan)
    assert containment_violations(settled) == []
    for name, (pos, _) in full_plan.settled_poses.items():  # the paper's t_z < h_max, explicitly
        assert container_frame(pos)[2] < CONTAINER.h_max, name
    assert full_plan.samples_evaluated == 300 and full_plan.settle_steps == 30
    # the cheapest of the samples brought down (the others' J is a lower bound)
    assert full_plan.best_index in full_plan.descended
    assert full_plan.cost == pytest.approx(float(full_plan.costs[full_plan.descended].min()))
    assert full_plan.costs[full_plan.best_index] == full_plan.cost


def test_the_pose_returned_is_the_settled_one_made_upright(full_planner, full_plan):
    settled_yaw, _ = yaw_and_tilt(full_plan.settled_quat)
    yaw, tilt = yaw_and_tilt(full_plan.pack_quat)
    assert tilt < 1e-6
    assert math.cos(yaw - settled_yaw) == pytest.approx(1.0, abs=1e-9)
    # x and y are the settled ones, kept within the room the samples had (walls and tool)
    room_x, room_y = full_planner._room(np.array([full_planner._container_yaw(
        full_plan.settled_quat)]))
    settled = container_frame(full_plan.settled_pos)
    expected = np.clip(settled[:2], [-room_x[0], -room_y[0]], [room_x[0], room_y[0]])
    np.testing.assert_allclose(container_frame(full_plan.pack_pos)[:2], expected, atol=1e-9)
    assert container_frame(full_plan.pack_pos)[2] == pytest.approx(
        0.5 * full_planner.object_spec.height, abs=1e-9)


def test_the_chosen_cost_is_lower_than_the_median_random_pose(full_planner, full_plan):
    random_costs = []
    for seed in range(15):
        random = full_planner.plan(seed=seed, strategy=STRATEGY_RANDOM)
        assert random.samples_evaluated == 1
        # The random baseline still reports the objects it collides with at its pose.
        assert random.collision_objects == full_planner.collisions_at(
            None, random.pack_pos, random.pack_quat)
        np.testing.assert_array_equal(random.pack_pos, random.sampled_pos)
        x, y, _ = container_frame(random.pack_pos)
        assert abs(x) < 0.5 * CONTAINER.width and abs(y) < 0.5 * CONTAINER.length
        random_costs.append(random.cost)
    assert full_plan.cost < np.median(random_costs)
    # its J without the descent's rise (every sample has that J; the probed ones more)
    settings = full_planner.settings
    rise_cost = settings.weights[2] * max(0.0, full_plan.descent_rise
                                          - settings.descent_tolerance)
    assert full_plan.cost - rise_cost < np.median(full_plan.costs)


def test_the_same_seed_gives_the_same_answer(full_planner, full_plan):
    again = full_planner.plan(seed=0)
    with PlacementPlanner(full_planner.scene, full_planner.settings) as fresh:
        fresh_answer = fresh.plan(seed=0)
    for other in (again, fresh_answer):
        np.testing.assert_array_equal(other.costs, full_plan.costs)
        np.testing.assert_array_equal(other.pack_pos, full_plan.pack_pos)
        np.testing.assert_array_equal(other.pack_quat, full_plan.pack_quat)
        assert other.collision_objects == full_plan.collision_objects
    different = full_planner.plan(seed=1, num_samples=20)
    assert not np.array_equal(different.candidate_positions, full_plan.candidate_positions[:20])


def test_no_warm_start_leaks_between_samples(full_planner):
    positions, quats, _ = full_planner.sample_poses(6, np.random.default_rng(7))
    forward = full_planner.evaluate(None, positions, quats).costs
    backward = full_planner.evaluate(None, positions[::-1], quats[::-1]).costs[::-1]
    alone = full_planner.evaluate(None, positions[-1:], quats[-1:]).costs
    np.testing.assert_array_equal(forward, backward)
    assert alone[0] == forward[-1]


def test_a_penetration_that_physics_has_not_resolved_costs_beta(full_planner):
    # The carton teleported onto the middle of the tea box: after one step they still overlap.
    x, y, _ = container_frame(full_planner.scene.placed("tea_box").pos)
    height = full_planner.object_spec.height
    position = CONTAINER.container_to_world(np.array([x, y, 0.5 * height]))
    one_step = full_planner.evaluate(None, position, np.array(CONTAINER.quat), settle_steps=1)
    assert one_step.lasting_penetrations[0] >= 1
    assert one_step.costs[0] >= full_planner.settings.beta


def test_k_and_the_settled_poses_are_those_of_one_plain_rollout(full_planner):
    # The planner steps without sensors and reads K from a probe step that does no solver
    # iterations; both must give exactly what M + 1 full steps with sensors give.
    steps, count = 5, 8
    positions, quats, _ = full_planner.sample_poses(count, np.random.default_rng(11))
    initial = full_planner.teleported(full_planner.start_state(None), positions, quats)
    model = full_planner.model
    states, sensors = mujoco.rollout.rollout(model, mujoco.MjData(model), initial,
                                             nstep=steps + 1,
                                             initial_warmstart=np.zeros((count, model.nv)))
    pairs = sensors[:, steps].reshape(count, -1, 2)
    threshold = full_planner.settings.penetration_threshold
    expected = ((pairs[:, :, 0] > 0) & (pairs[:, :, 1] < -threshold)).sum(axis=1)
    evaluation = full_planner.evaluate(None, positions, quats, settle_steps=steps)
    assert expected.any()  # after 5 steps some samples still penetrate
    np.testing.assert_array_equal(evaluation.lasting_penetrations, expected)
    qpos = states[:, steps - 1, 1:1 + model.nq]
    adr = model.joint(f"{full_planner.object_name}_joint").qposadr[0]
    np.testing.assert_array_equal(evaluation.settled_positions[:, -1], qpos[:, adr:adr + 3])


def test_another_catalogue_object_can_be_packed():
    scene = hand_built_scene(AROUND_THE_WALLS, "pack_a_can")
    with PlacementPlanner(scene, object_to_pack=CATALOGUE.get("sweetcorn_can")) as planner:
        result = planner.plan(seed=0, num_samples=60)
    assert result.object_name == "sweetcorn_can"
    assert result.collision_objects == [] and result.cost < 1e-3
    with pytest.raises(PlanningInputError, match="already in the container"):
        PlacementPlanner(scene, object_to_pack=CATALOGUE.get("tea_box"))


def test_absurd_counts_are_capped_and_the_result_says_so(full_planner):
    small = PlannerSettings(max_samples=8, max_settle_steps=5, fallback_candidates=0)
    with PlacementPlanner(full_planner.scene, small) as planner:
        result = planner.plan(num_samples=10**9, settle_steps=10**6)
    assert (result.samples_evaluated, result.settle_steps) == (8, 5)
    assert "num_samples 1000000000 capped to 8" in result.notes
    assert "settle_steps 1000000 capped to 5" in result.notes


def good_poses(planner):
    return {p.name: (p.pos, p.quat) for p in planner.scene.placed_objects}


@pytest.mark.parametrize("change, expected", [
    (dict(num_samples=-5), "num_samples must be at least 1"),
    (dict(num_samples=0), "num_samples must be at least 1"),
    (dict(settle_steps=-1), "settle_steps must be at least 1"),
    (dict(num_samples=2.5), "num_samples must be an integer"),
    (dict(strategy="greedy"), "unknown strategy 'greedy'"),
    (dict(poses={"tea_box": ((math.nan, 0.0, 0.1), (1, 0, 0, 0))}), "tea_box is not finite"),
    (dict(poses={"soup_can": ((0.5, 0.0, 0.1), (0, 0, 0, 0))}), "zero quaternion"),
    (dict(poses={"tuna_can": None}), "the state has no pose for ['tuna_can']"),
])
def test_bad_input_is_refused_with_a_message_that_says_what_is_wrong(full_planner, change,
                                                                     expected):
    poses = good_poses(full_planner)
    for name, pose in change.pop("poses", {}).items():
        if pose is None:
            del poses[name]
        else:
            poses[name] = pose
    with pytest.raises(PlanningInputError) as raised:
        full_planner.plan(poses, **change)
    assert expected in str(raised.value)
    # And the planner still answers a good request.
    assert full_planner.plan(good_poses(full_planner), num_samples=4).samples_evaluated == 4


def test_poses_of_other_objects_in_the_state_are_ignored(full_planner):
    poses = good_poses(full_planner)
    poses["passata"] = ((math.nan,) * 3, (1.0, 0.0, 0.0, 0.0))  # held by the robot, say
    poses["a_stranger"] = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert full_planner.plan(poses, num_samples=4).samples_evaluated == 4


@pytest.mark.parametrize("settings, expected", [
    (dict(num_samples=0), "num_samples must be an integer >= 1"),
    (dict(weights=(1.0, 1.0)), "weights must be 3 finite numbers"),
    (dict(beta=-1.0), "beta must be finite and >= 0"),
    (dict(timestep=0.0), "timestep must be in"),
    (dict(refine_fraction=1.0), "refine_fraction must be in"),
    (dict(refine_elites=0), "refine_elites must be an integer"),
    (dict(object_padding=-0.001), "object_padding must be finite and >= 0"),
    (dict(tool_radius=float("nan")), "tool_radius must be finite and >= 0"),
    (dict(descent_candidates=-1), "descent_candidates must be an integer >= 0"),
    (dict(descent_speed=0.0), "descent_speed must be finite and > 0"),
    (dict(descent_force=-1.0), "descent_force must be finite and >= 0"),
    (dict(fallback_candidates=-1), "fallback_candidates must be an integer >= 0"),
])
def test_bad_settings_fail_at_construction(settings, expected):
    with pytest.raises(ValueError, match=expected):
        PlannerSettings(**settings)


@pytest.fixture(scope="module")
def without_descent(full_planner):
    """The full scene's planner without the descent: its costs are the settle's J."""
    with PlacementPlanner(full_planner.scene, PlannerSettings(descent_candidates=0)) as planner:
        yield planner


def test_the_refinement_round_samples_around_the_best_of_the_first(without_descent):
    """The last refine_fraction of the S samples scatter around the settled poses of the
    first round's best few, within a few spreads; S stays S."""
    full_planner = without_descent
    settings = full_planner.settings
    result = full_planner.plan(seed=3, num_samples=60)
    assert len(result.costs) == len(result.candidate_positions) == 60
    first = 60 - round(60 * settings.refine_fraction)
    rng = np.random.default_rng(3)
    positions, quats, _ = full_planner.sample_poses(first, rng)
    np.testing.assert_allclose(result.candidate_positions[:first], positions)
    evaluation = full_planner.evaluate(None, positions, quats)
    np.testing.assert_allclose(result.costs[:first], evaluation.costs)
    elites = np.argsort(evaluation.costs, kind="stable")[:settings.refine_elites]
    centres = evaluation.settled_positions[elites, -1, :2]
    refined = result.candidate_positions[first:, :2]
    distance = np.linalg.norm(refined[:, None] - centres[None], axis=2).min(axis=1)
    assert distance.max() < 5.0 * settings.refine_spread_xy


def test_without_refinement_all_samples_are_uniform(full_planner):
    uniform = PlannerSettings(refine_fraction=0.0, fallback_candidates=0)
    with PlacementPlanner(full_planner.scene, uniform) as planner:
        result = planner.plan(seed=3, num_samples=30)
    positions, _, _ = planner.sample_poses(30, np.random.default_rng(3))
    np.testing.assert_allclose(result.candidate_positions, positions)


def test_padding_makes_a_snug_gap_cost_more_than_a_roomy_one(gap_planner):
    """The padded object pushes neighbours from a pose with less room than the padding, so a
    pose with room to spare wins; unpadded, both are free and cost about nothing."""
    start = gap_planner.start_state(None)
    (x0, x1), (y0, y1) = FREE_REGION
    half_x = CATALOGUE.object_to_pack.half_extents[0]
    height = CATALOGUE.object_to_pack.height
    # 1 mm from the free region's edge (a neighbour) and at its middle
    snug = CONTAINER.container_to_world(np.array([x1 - half_x - 0.001, 0.5 * (y0 + y1),
                                                  0.5 * height]))
    roomy = CONTAINER.container_to_world(np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1),
                                                   0.5 * height]))
    quats = np.tile(np.asarray(CONTAINER.quat, float), (2, 1))
    padded = gap_planner._evaluate(start, np.array([snug, roomy]), quats, 30).costs
    with PlacementPlanner(gap_planner.scene, PlannerSettings(object_padding=0.0)) as plain:
        unpadded = plain.evaluate(None, np.array([snug, roomy]), quats).costs
    assert padded[0] > padded[1] + 0.001
    assert unpadded.max() < 0.001


def test_the_pump_housing_stays_inside_the_walls_too(full_planner):
    """The carton plus the nozzle is shorter than the walls, so the pump housing goes below
    their top at the floor: every sample, uniform or refined around a pose in a corner, keeps
    the housing's disc (tool_radius) inside; without the tool, samples come closer."""
    def room(positions):
        local = container_frame(positions)
        return np.minimum(0.5 * CONTAINER.width - np.abs(local[:, 0]),
                          0.5 * CONTAINER.length - np.abs(local[:, 1]))

    tool = full_planner.settings.tool_radius
    assert tool > CATALOGUE.object_to_pack.half_extents[0]  # the premise: wider than the carton
    uniform, _, _ = full_planner.sample_poses(2000, np.random.default_rng(0))
    corner = CONTAINER.container_to_world(np.array([0.11, -0.13, 0.05]))
    near, _, _ = full_planner.sample_poses_near(corner[None], np.zeros(1), 200,
                                                np.random.default_rng(0))
    assert room(uniform).min() >= tool - 1e-9
    assert room(near).min() >= tool - 1e-9
    # the answer too, though settling may push the chosen sample towards a wall
    assert room(full_planner.plan(seed=1, num_samples=60).pack_pos[None]).min() >= tool - 1e-9
    with PlacementPlanner(full_planner.scene, PlannerSettings(tool_radius=0.0)) as plain:
        free, _, _ = plain.sample_poses(2000, np.random.default_rng(0))
    assert room(free).min() < CATALOGUE.object_to_pack.half_extents[0] + 0.002


def test_a_carton_brought_down_onto_a_box_top_stays_on_it_and_beside_it_reaches_the_floor(
        gap_planner):
    """The upright tea box spans y 0.058..0.133: the carton held 1 cm over its edge comes down
    on its top (the teleported sample's physics would push the box aside instead); 1 cm clear
    of it, and at the tea box's bare corner, it reaches the floor."""
    tea = gap_planner.scene.placed("tea_box")
    x, y, _ = container_frame(tea.pos)
    tea_half = CATALOGUE.get("tea_box").half_extents
    carton_half = CATALOGUE.object_to_pack.half_extents
    edge = y - tea_half[1]
    height = CATALOGUE.object_to_pack.height
    on_top, clear = (CONTAINER.container_to_world(np.array(
        [x, edge - carton_half[1] + offset, 0.5 * height])) for offset in (0.01, -0.01))
    quats = np.tile(np.asarray(CONTAINER.quat, float), (2, 1))
    rises = gap_planner.descend(gap_planner.start_state(None), np.array([on_top, clear]), quats)
    assert rises[0] == pytest.approx(2.0 * tea_half[2], abs=0.003)  # on the box's top
    assert abs(rises[1]) < gap_planner.settings.descent_tolerance  # on the floor


def test_the_descent_adds_w_z_times_the_rise_to_the_probed_samples_only(full_planner,
                                                                          full_plan):
    with PlacementPlanner(full_planner.scene, PlannerSettings(descent_candidates=0,
                                                              fallback_candidates=0)) as plain:
        paper_j = plain.plan(seed=0)
    np.testing.assert_array_equal(paper_j.candidate_positions, full_plan.candidate_positions)
    assert paper_j.descended.size == 0 and math.isnan(paper_j.descent_rise)
    probed = full_plan.descended
    settings = full_planner.settings
    assert len(probed) == settings.descent_candidates
    cheapest = np.argsort(paper_j.costs, kind="stable")[:settings.descent_candidates]
    np.testing.assert_array_equal(probed, cheapest)
    rises = full_planner.descend(full_planner.start_state(None),
                                 full_plan.candidate_positions[probed],
                                 _quats_of(full_planner, full_plan, probed))
    expected = paper_j.costs.copy()
    expected[probed] += settings.weights[2] * np.maximum(0.0, rises - settings.descent_tolerance)
    np.testing.assert_allclose(full_plan.costs, expected, rtol=0, atol=1e-12)
    assert full_plan.descent_rise == rises[list(probed).index(full_plan.best_index)]


def test_when_every_probe_stays_up_the_snug_spots_are_scored_and_brought_down(gap_planner):
    """Twelve samples and two probes miss the free region (seed 4: both land on something);
    the fallback's snug spots find it, and the answer reaches the floor there."""
    scene = gap_planner.scene
    few = dict(num_samples=12, descent_candidates=2)
    with PlacementPlanner(scene, PlannerSettings(**few, fallback_candidates=0)) as plain:
        missed = plain.plan(seed=4)
    tolerance = gap_planner.settings.descent_tolerance
    assert missed.descent_rise > 0.02 and len(missed.descended) == 2  # the premise
    with PlacementPlanner(scene, PlannerSettings(**few, fallback_candidates=8)) as planner:
        found = planner.plan(seed=4)
    assert len(found.costs) == 12 + 8 and len(found.descended) == 2 + 8
    np.testing.assert_array_equal(found.costs[:12], missed.costs)
    assert found.best_index >= 12 and found.descent_rise < tolerance
    (x_low, x_high), (y_low, y_high) = FREE_REGION
    x, y, _ = container_frame(found.pack_pos)
    assert x_low < x < x_high and y_low < y < y_high
    assert found.collision_objects == []


def test_no_fallback_while_a_probe_reaches_the_floor(gap_planner):
    result = gap_planner.plan(seed=0)
    assert result.descent_rise < gap_planner.settings.descent_tolerance
    assert len(result.descended) == gap_planner.settings.descent_candidates
    assert len(result.costs) == gap_planner.settings.num_samples


def _quats_of(planner, result, indices):
    return np.array([planner._poses_at(np.zeros((1, 2)), np.array([yaw]))[1][0]
                     for yaw in result.candidate_yaws[indices]])
