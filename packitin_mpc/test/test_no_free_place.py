"""A scene with no free place at all, packed by the ROS-free loop: the planner's pose, the
insertion path it searches into that pose, and the MPC following it against the emulator.
Without the path the same scene times out in INSERT (mpc_trials.py --seeds 1000 --free-space
none --plan-seed scene --plan-from settled --held-mode rigid)."""

import pytest

from packitin_core.footprint import has_collision_free_placement
from packitin_core.world import World, WorldOptions
from packitin_mpc.closed_loop import ClosedLoop
from packitin_mpc.controller import MPCOptions, PackingMPC
from packitin_planner.insertion import InsertionSearch, InsertionSettings
from packitin_planner.placement import PlacementPlanner
from packitin_sim.emulator import Emulator
from packitin_sim.scene_generator import GeneratorSettings, generate_scene

SEED = 1000
SETTLE_STEPS = 500  # the benchmark's settling burst: 0.5 s with the arm holding


@pytest.mark.slow
def test_a_scene_without_a_free_place_is_packed_by_following_the_insertion_path():
    scene = generate_scene(SEED, settings=GeneratorSettings(free_space="none"))
    assert not has_collision_free_placement(scene)  # the carton must make its own room
    world = World(scene, WorldOptions(held_mode="rigid"))
    emulator = Emulator(world)
    emulator.step(SETTLE_STEPS)
    poses = {o.name: world.object_pose(o.name) for o in scene.placed_objects}
    with PlacementPlanner(scene) as planner:
        placement = planner.plan(poses, seed=SEED)
    assert placement.collision_objects  # the pose overlaps objects that must be pushed
    # A smaller search than the default (96 x 6), still one that finds this way in.
    with InsertionSearch(scene, InsertionSettings(samples=48, iterations=4, seed=SEED)) as search:
        motion = search.search(poses, placement.pack_pos, placement.pack_quat)
    path = motion.path()
    mpc = PackingMPC(scene, MPCOptions(held_mode="rigid"))
    mpc.set_goal(placement.pack_pos, list(placement.collision_objects), placement.pack_quat,
                 path=path)
    loop = ClosedLoop(emulator, mpc)
    result = loop.run(time_limit=20.0, stop_at_fine_tune=True)
    held = mpc.held_position(mpc.full_state(loop.measure()))
    mpc.close()
    assert result.outcome == "success", result
    assert mpc.task.inside(held)  # at the base over the floor, not on a rim or outside
