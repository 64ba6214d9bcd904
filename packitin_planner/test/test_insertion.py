"""The ROS-free insertion search: a force-limited drive takes the carton down, through contact."""

from __future__ import annotations

import numpy as np
import pytest
from test_placement import AROUND_THE_WALLS, CAN_IN_THE_GAP, CATALOGUE, CONTAINER, hand_built_scene

from packitin_planner.insertion import InsertionSearch, InsertionSettings

# The middle of the free region of AROUND_THE_WALLS, where CAN_IN_THE_GAP stands.
GAP_XY = CAN_IN_THE_GAP[1]
SMALL = dict(samples=8, iterations=1, elites=2, duration=1.5, hold=0.4, threads=1)


def pack_pose():
    height = CATALOGUE.object_to_pack.height
    pos = CONTAINER.container_to_world(np.array([*GAP_XY, 0.5 * height]))
    return pos, np.asarray(CONTAINER.quat, float)


@pytest.mark.parametrize("bad", [dict(samples=0), dict(elites=20, samples=10),
                                 dict(force_limit=-1.0), dict(timestep=float("nan")),
                                 dict(knots=True)])
def test_bad_settings_are_refused(bad):
    with pytest.raises(ValueError):
        InsertionSettings(**bad)


def test_a_straight_descent_reaches_a_free_gap_and_a_force_limit_stops_it_on_a_can():
    pos, quat = pack_pose()
    free = hand_built_scene(AROUND_THE_WALLS, "free_gap")
    with InsertionSearch(free, InsertionSettings(**SMALL)) as search:
        motion = search.search(None, pos, quat, seed=1)
    assert motion.straight_descent["reached"] and motion.reached_base
    assert motion.rollouts == 8 and len(motion.object_positions) == len(motion.times)
    assert abs(motion.object_positions[-1, 2] - pos[2]) < 0.015

    blocked = hand_built_scene(AROUND_THE_WALLS + [CAN_IN_THE_GAP], "can_in_the_gap")
    with InsertionSearch(blocked, InsertionSettings(**SMALL)) as search:
        motion = search.search(None, pos, quat, seed=1)
    # Straight down onto a can at 25 N per axis: it stays up on the can's top.
    assert not motion.straight_descent["reached"]
    assert motion.straight_descent["height"] > 0.05
    assert motion.max_push <= np.sqrt(3) * 25.0 + 1e-6


def test_replay_is_deterministic_and_agrees_with_the_search():
    pos, quat = pack_pose()
    scene = hand_built_scene(AROUND_THE_WALLS + [CAN_IN_THE_GAP], "can_in_the_gap")
    with InsertionSearch(scene, InsertionSettings(**SMALL)) as search:
        motion = search.search(None, pos, quat, seed=3)
        first = search.replay(None, motion.knots, motion.knot_times, pos)
        second = search.replay(None, motion.knots, motion.knot_times, pos)
    assert first == second
    assert first["reached"] == motion.reached_base
    assert first["cost"] == pytest.approx(motion.cost, rel=1e-9)


def test_only_a_box_can_be_searched():
    scene = hand_built_scene(AROUND_THE_WALLS, "free_gap")
    can = CATALOGUE.get("tuna_can")
    specs = {**scene.object_specs, can.name: can}
    from dataclasses import replace
    with pytest.raises(ValueError, match="box"):
        InsertionSearch(replace(scene, object_specs=specs, object_to_pack=can.name))
