"""A Scene from a SceneDescription: the inverse of packitin_sim.ros_util.scene_description."""

import numpy as np
import pytest

from packitin_estimator.scene_from_msg import scene_from_description
from packitin_sim.ros_util import scene_description
from packitin_sim.scene import generate_scene


def test_a_generated_scene_survives_the_round_trip():
    scene = generate_scene(2)
    back = scene_from_description(scene_description(scene))
    assert back.scene_id == scene.scene_id and back.seed == 2
    assert back.object_to_pack == scene.object_to_pack
    assert back.object_names == scene.object_names
    for name, spec in scene.object_specs.items():
        got = back.spec(name)
        assert (got.shape, got.mass, got.friction) == (spec.shape, spec.mass, spec.friction)
        np.testing.assert_allclose(got.size, spec.size)
    for placed in scene.placed_objects:
        np.testing.assert_allclose(back.placed(placed.name).pos, placed.pos)
        np.testing.assert_allclose(back.placed(placed.name).quat, placed.quat)
    # Not on the wire: taken from the catalogue's container, which generated scenes use.
    assert back.container == scene.container


def test_a_malformed_description_is_refused():
    msg = scene_description(generate_scene(2))
    msg.objects[1].name = msg.objects[0].name
    with pytest.raises(ValueError, match="repeats"):
        scene_from_description(msg)
    msg = scene_description(generate_scene(2))
    msg.objects[0].pose.orientation.w = 0.0
    msg.objects[0].pose.orientation.x = msg.objects[0].pose.orientation.y = 0.0
    msg.objects[0].pose.orientation.z = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        scene_from_description(msg)
    msg = scene_description(generate_scene(2))
    msg.objects[0].mass = -1.0
    with pytest.raises(ValueError, match="mass"):
        scene_from_description(msg)
