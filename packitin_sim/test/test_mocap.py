"""Emulated OptiTrack: bodies hidden by the robot or the held object are reported invalid."""

import numpy as np

from packitin_core.world import World, WorldOptions
from packitin_sim.mocap import MocapSystem, default_camera_positions

from sim_scenes import catalogue_object, hand_built_scene


def mocap_of(world, cameras, **kwargs):
    tracked = [*world.object_names, world.held_name]
    occluders = [*world.robot_body_names, world.held_name]
    return MocapSystem(world.model, tracked, occluders, cameras, **kwargs)


def world_with_can_under_the_held_object():
    # At HOME the held carton hangs above (0.5, 0); the tuna can stands right under it, the
    # soup can in the open.
    scene = hand_built_scene([(catalogue_object("tuna_can"), (0.5, 0.0)),
                              (catalogue_object("soup_can"), (0.62, 0.09))])
    return World(scene, WorldOptions())


def test_a_body_hidden_behind_the_held_object_from_every_camera_is_invalid():
    world = world_with_can_under_the_held_object()
    # Three cameras high above the work area: every line of sight to the tuna can passes
    # through the carton held above it.
    overhead = np.array([[0.49, 0.0, 2.5], [0.51, 0.01, 2.5], [0.5, -0.01, 2.5]])
    readings = {r.name: r for r in mocap_of(world, overhead).read(world.data)}
    assert not readings["tuna_can"].valid
    assert readings["soup_can"].valid
    assert not readings["passata"].valid  # the arm and pump above it hide the carton too
    np.testing.assert_allclose(readings["soup_can"].pos, world.object_pose("soup_can")[0])


def test_a_body_seen_by_any_one_camera_is_valid():
    world = world_with_can_under_the_held_object()
    overhead = np.array([[0.5, 0.0, 2.5]])
    # A camera low at the side sees the tuna can under the carton.
    side = np.array([[0.5, -1.5, 0.3]])
    assert not mocap_of(world, overhead).read(world.data)[0].valid
    assert mocap_of(world, np.vstack([overhead, side])).read(world.data)[0].valid
    # The default ring of cameras sees everything at HOME.
    ring = default_camera_positions(np.array(world.scene.container.pos))
    assert all(r.valid for r in mocap_of(world, ring).read(world.data))


def test_an_invalid_body_keeps_its_last_seen_pose():
    world = world_with_can_under_the_held_object()
    overhead = np.array([[0.5, 0.0, 2.5]])
    mocap = mocap_of(world, overhead, occlusion=False)
    seen = mocap.read(world.data)[0]
    mocap.occlusion = True
    world.data.qpos[world.object_qpos[0]] += 0.01  # it moves while hidden
    hidden = mocap.read(world.data)[0]
    assert seen.valid and not hidden.valid
    np.testing.assert_array_equal(hidden.pos, seen.pos)


def test_noise_is_seeded_and_of_the_configured_size():
    world = world_with_can_under_the_held_object()
    ring = default_camera_positions(np.array(world.scene.container.pos))
    reads = []
    for _ in range(2):
        mocap = mocap_of(world, ring, position_noise=0.002, seed=3)
        reads.append(np.array([mocap.read(world.data)[1].pos for _ in range(400)]))
    np.testing.assert_array_equal(reads[0], reads[1])
    error = reads[0] - world.object_pose("soup_can")[0]
    assert 0.0015 < error.std() < 0.0025


def test_a_body_is_found_with_min_rays_start_cameras_and_kept_with_min_rays_continue():
    import mujoco
    import pytest

    world = world_with_can_under_the_held_object()
    # Three cameras overhead, whose rays to the tuna can pass through the held carton, and two
    # low at the sides that see under it.
    cameras = np.array([[0.49, 0.0, 2.5], [0.51, 0.01, 2.5], [0.5, -0.01, 2.5],
                        [0.5, -1.5, 0.3], [0.5, 1.5, 0.3]])
    tuna = world.object_names.index("tuna_can")
    adr = world.object_qpos[tuna]
    under_the_carton = world.data.qpos[adr:adr + 3].copy()

    def move_tuna(xy):
        world.data.qpos[adr:adr + 2] = xy
        mujoco.mj_forward(world.model, world.data)

    # Under the carton two cameras see it: enough to keep it, not to find it.
    assert mocap_of(world, cameras, min_rays_start=2).read(world.data)[tuna].valid
    lost = mocap_of(world, cameras, min_rays_start=3, min_rays_continue=2)
    assert not lost.read(world.data)[tuna].valid
    move_tuna((0.62, -0.09))  # in the open: all five see it
    tracked = mocap_of(world, cameras, min_rays_start=3, min_rays_continue=2)
    assert tracked.read(world.data)[tuna].valid and lost.read(world.data)[tuna].valid
    move_tuna(under_the_carton[:2])
    assert tracked.read(world.data)[tuna].valid  # kept with two
    assert not mocap_of(world, cameras, min_rays_start=3, min_rays_continue=3).read(
        world.data)[tuna].valid
    with pytest.raises(ValueError, match="min_rays_start must be from 1 to the 5 cameras"):
        mocap_of(world, cameras, min_rays_start=6)


def test_opaque_container_walls_hide_what_a_low_camera_sees_through_them():
    # The tuna can stands 4.5 cm inside the container's -y wall (15 cm high); a camera low
    # beyond that wall looks at it through the wall, one overhead over it.
    world = World(hand_built_scene([(catalogue_object("tuna_can"), (0.55, -0.09))]),
                  WorldOptions())
    low, overhead = np.array([[0.55, -1.5, 0.5]]), np.array([[0.55, -0.09, 2.5]])
    tuna = world.object_names.index("tuna_can")
    assert mocap_of(world, low).read(world.data)[tuna].valid  # walls seen through
    assert not mocap_of(world, low, opaque_static=True).read(world.data)[tuna].valid
    assert mocap_of(world, overhead, opaque_static=True).read(world.data)[tuna].valid


def test_markers_on_top_are_looked_at_on_the_top_face():
    from packitin_sim.mocap import _top_height

    world = world_with_can_under_the_held_object()
    for name in ("tuna_can", "soup_can"):
        height = catalogue_object(name).size[1]  # a cylinder's (radius, height)
        body = world.model.body(name).id
        assert abs(_top_height(world.model, body) - (0.5 * height - 1e-3)) < 1e-6
    # The soup can (10 cm high) just inside the -y wall (15 cm), a camera beyond the wall
    # high enough to see the can's top face over it, not its centre.
    world = World(hand_built_scene([(catalogue_object("soup_can"), (0.55, -0.085))]),
                  WorldOptions())
    beyond = np.array([[0.55, -1.5, 2.0]])
    soup = world.object_names.index("soup_can")
    assert not mocap_of(world, beyond, opaque_static=True).read(world.data)[soup].valid
    assert mocap_of(world, beyond, opaque_static=True, markers_on_top=True).read(
        world.data)[soup].valid
