"""Scenes and states from messages: the inverse of packitin_core.ros_util's conversions."""

import math

import numpy as np
import pytest

from packitin_core.catalogue import load_catalogue
from packitin_core.messages import poses_from_states, scene_description, scene_from_description
from packitin_core.ros_util import set_pose
from packitin_msgs.msg import ObjectDescription, ObjectState, ObjectStateArray
from packitin_sim.scene_generator import generate_scene


def test_a_scene_survives_the_round_trip_through_its_message():
    catalogue = load_catalogue()
    scene = generate_scene(1, catalogue)
    back = scene_from_description(scene_description(scene), catalogue)
    assert back.container == scene.container  # walls, friction, colour from the catalogue
    assert back.object_specs == scene.object_specs
    assert back.object_to_pack == scene.object_to_pack
    for placed, original in zip(back.placed_objects, scene.placed_objects, strict=True):
        assert placed.name == original.name
        assert placed.pos == original.pos
        # quaternions are normalised on the way in
        assert placed.quat == pytest.approx(original.quat, abs=1e-12)
    assert (back.scene_id, back.seed) == (scene.scene_id, scene.seed)


def test_a_malformed_scene_message_is_refused_with_the_reason():
    catalogue = load_catalogue()
    msg = scene_description(generate_scene(1, catalogue))
    msg.objects[0].mass = -1.0
    with pytest.raises(ValueError, match="mass must be a positive finite number"):
        scene_from_description(msg, catalogue)
    msg = scene_description(generate_scene(1, catalogue))
    msg.objects[1].shape = 7
    with pytest.raises(ValueError, match="unknown shape 7"):
        scene_from_description(msg, catalogue)
    msg = scene_description(generate_scene(1, catalogue))
    msg.container_pose.orientation.w = math.nan
    with pytest.raises(ValueError, match="container pose"):
        scene_from_description(msg, catalogue)


def test_cylinders_keep_radius_and_height():
    description = ObjectDescription(name="tomato_can", shape=ObjectDescription.SHAPE_CYLINDER,
                                    size=[0.0365, 0.0365, 0.11], mass=0.45, friction=0.3)
    msg = scene_description(generate_scene(1))
    msg.object_to_pack = description
    msg.objects = [o for o in msg.objects if o.name != "tomato_can"]
    scene = scene_from_description(msg, load_catalogue())
    assert scene.object_to_pack_spec.size == (0.0365, 0.11)


def test_poses_from_states():
    msg = ObjectStateArray(objects=[ObjectState(name="a"), ObjectState(name="b")])
    set_pose(msg.objects[1].pose, (1.0, 2.0, 3.0), (0.0, 1.0, 0.0, 0.0))
    poses = poses_from_states(msg)
    assert list(poses) == ["a", "b"]
    assert poses["b"][0].tolist() == [1.0, 2.0, 3.0]
    assert poses["b"][1].tolist() == [0.0, 1.0, 0.0, 0.0]


def test_repeated_names_and_zero_quaternions_are_refused():
    msg = scene_description(generate_scene(2))
    msg.objects[1].name = msg.objects[0].name
    with pytest.raises(ValueError, match="repeats"):
        scene_from_description(msg)
    msg = scene_description(generate_scene(2))
    orientation = msg.objects[0].pose.orientation
    orientation.w = orientation.x = orientation.y = orientation.z = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        scene_from_description(msg)


def test_an_insertion_path_survives_its_message_with_or_without_pushes():
    from packitin_core.messages import insertion_path_from_msg, insertion_path_to_msg
    from packitin_core.paths import InsertionPath

    times = np.array([0.0, 0.5, 1.0])
    positions = np.array([[0.5, 0.0, 0.2], [0.5, 0.01, 0.15], [0.5, 0.02, 0.07]])
    zaxes = np.tile([0.0, 0.0, 1.0], (3, 1))
    forces = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, -8.0], [0.0, 0.0, -25.0]])
    for pushes in (forces, None):
        path = InsertionPath(times, positions, zaxes, pushes)
        msg = insertion_path_to_msg(path, reached_base=True, max_push=25.0)
        back = insertion_path_from_msg(msg)
        assert np.allclose(back.positions, positions) and np.allclose(back.times, times)
        if pushes is None:
            assert back.forces is None and not np.any(back.force_at([0.7]))
        else:
            assert np.allclose(back.forces, forces)
            assert np.allclose(back.force_at([0.75]), [[0.5, -1.0, -16.5]])
    msg = insertion_path_to_msg(InsertionPath(times, positions, zaxes, forces))
    msg.forces = msg.forces[:2]
    with pytest.raises(ValueError, match="2 forces"):
        insertion_path_from_msg(msg)
    with pytest.raises(ValueError, match="forces"):
        InsertionPath(times, positions, zaxes, forces[:, :2])
