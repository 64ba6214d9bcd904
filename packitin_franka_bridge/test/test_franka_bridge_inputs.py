"""The bridge's mocap relay and pump state without ROS."""

from __future__ import annotations

import math

import numpy as np
import pytest

from packitin_core.poses import PoseError
from packitin_franka_bridge.mocap_relay import MocapRelay, Transform
from packitin_franka_bridge.pump import DROP_OFF, STOP, VACUUM, PumpTracker
from packitin_msgs.msg import PumpState

UNIT = [1.0, 0.0, 0.0, 0.0]
YAW_90 = [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]  # +90 deg about z


def by_name(readings):
    return {r.name: r for r in readings}


def test_transforms_compose_and_invert():
    a = Transform.from_list([1.0, 2.0, 3.0, *YAW_90])
    b = Transform(np.array([1.0, 0.0, 0.0]), np.array(UNIT))
    c = a * b
    np.testing.assert_allclose(c.pos, [1.0, 3.0, 3.0], atol=1e-12)  # x rotated onto y
    identity = a * a.inverse()
    np.testing.assert_allclose(identity.pos, 0.0, atol=1e-12)
    np.testing.assert_allclose(abs(identity.quat[0]), 1.0, atol=1e-12)
    for bad in ([0.0] * 6, [0, 0, 0, 2.0, 0, 0, 0], [math.nan, 0, 0, 1, 0, 0, 0]):
        with pytest.raises(ValueError):
            Transform.from_list(bad)


def test_bodies_are_valid_while_fresh_and_invalid_when_stale():
    relay = MocapRelay(["tuna_can", "soup_can"], timeout=0.1)
    frame = by_name(relay.frame(0.0))
    assert not frame["tuna_can"].valid and not frame["soup_can"].valid  # never seen
    np.testing.assert_allclose(frame["tuna_can"].quat, UNIT)
    relay.add("tuna_can", [0.5, 0.0, 0.03], UNIT, received=1.0)
    relay.add("soup_can", [0.6, 0.1, 0.04], UNIT, received=1.0)
    frame = by_name(relay.frame(1.05))
    assert frame["tuna_can"].valid and frame["soup_can"].valid
    relay.add("soup_can", [0.6, 0.1, 0.05], UNIT, received=1.08)
    frame = by_name(relay.frame(1.15))  # the tuna can went silent for 0.15 s
    assert not frame["tuna_can"].valid and frame["soup_can"].valid
    np.testing.assert_allclose(frame["tuna_can"].pos, [0.5, 0.0, 0.03])  # its last pose
    relay.add("tuna_can", [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], received=1.16)  # "lost"
    assert not by_name(relay.frame(1.16))["tuna_can"].valid


def test_bad_poses_are_refused_and_keep_the_last_good_one():
    relay = MocapRelay(["tuna_can"], timeout=0.1)
    relay.add("tuna_can", [0.5, 0.0, 0.03], UNIT, received=1.0)
    for pos, quat, reason in (([math.nan, 0, 0], UNIT, "pose_nan"),
                              ([0.5, 0, 0], [0.7, 0, 0, 0], "quaternion_norm")):
        with pytest.raises(PoseError) as error:
            relay.add("tuna_can", pos, quat, received=1.01)
        assert error.value.reason == reason
    with pytest.raises(PoseError) as error:
        relay.add("crate", [0, 0, 0], UNIT, received=1.0)
    assert error.value.reason == "unknown_body"
    reading = relay.frame(1.02)[0]
    assert reading.valid and reading.pos[0] == 0.5


def test_fixed_transform_moves_poses_into_the_world():
    relay = MocapRelay(["tuna_can"], timeout=0.1,
                       mocap_in_world=Transform.from_list([1.0, 0.0, 0.0, *YAW_90]))
    relay.add("tuna_can", [0.2, 0.0, 0.1], UNIT, received=0.0)
    reading = relay.frame(0.0)[0]
    np.testing.assert_allclose(reading.pos, [1.0, 0.2, 0.1], atol=1e-12)
    np.testing.assert_allclose(reading.quat, YAW_90, atol=1e-12)


def test_poses_are_registered_through_the_container():
    relay = MocapRelay(["crate", "tuna_can"], timeout=0.1, container_body="crate")
    assert relay.bodies == ["tuna_can"] and set(relay.tracked) == {"crate", "tuna_can"}
    # The mocap frame is rotated by 90 deg and shifted; the crate sits at (0.55, 0, 0.01).
    mocap_in_world = Transform.from_list([2.0, -1.0, 0.0, *YAW_90])
    world_from_mocap = mocap_in_world.inverse()
    crate_world = Transform.from_list([0.55, 0.0, 0.01, *UNIT])
    can_world = Transform.from_list([0.6, 0.05, 0.04, *UNIT])
    crate_mocap, can_mocap = world_from_mocap * crate_world, world_from_mocap * can_world
    relay.add("tuna_can", can_mocap.pos, can_mocap.quat, received=0.0)
    assert not relay.frame(0.0)[0].valid  # neither the scene nor the crate yet
    relay.set_container_in_world(crate_world)
    assert not relay.frame(0.0)[0].valid
    relay.add("crate", crate_mocap.pos, crate_mocap.quat, received=0.0)
    reading = relay.frame(0.05)[0]
    assert reading.valid
    np.testing.assert_allclose(reading.pos, can_world.pos, atol=1e-9)
    np.testing.assert_allclose(np.abs(reading.quat), UNIT, atol=1e-9)
    # The crate hidden later: the registration stays (it does not move).
    relay.add("tuna_can", can_mocap.pos, can_mocap.quat, received=1.0)
    assert relay.frame(1.05)[0].valid


def test_pump_follows_commands_and_surfaces_errors():
    pump = PumpTracker(held_object="passata")
    pump.commanded(VACUUM, True, "ok")
    assert pump.state == PumpState.STATE_HOLDING and pump.attached_object == "passata"
    pump.commanded(DROP_OFF, True, "ok")
    assert pump.state == PumpState.STATE_OFF and pump.attached_object == ""
    pump.commanded(VACUUM, False, "vacuum not reached: no part")
    msg = pump.message()
    assert msg.state == PumpState.STATE_ERROR and msg.error == "vacuum not reached: no part"
    pump.commanded(STOP, True, "")
    assert pump.state == PumpState.STATE_OFF and pump.error == ""


def test_pump_part_sensor_and_vacuum_level_detect_a_lost_object():
    pump = PumpTracker(held_object="passata", part_sensor=True, min_vacuum=300.0)
    pump.commanded(VACUUM, True, "")
    assert pump.state == PumpState.STATE_VACUUM_NO_OBJECT
    pump.on_part_present(True)
    assert pump.state == PumpState.STATE_HOLDING
    pump.on_vacuum(600.0)
    assert pump.state == PumpState.STATE_HOLDING and pump.vacuum_level == 600.0
    pump.on_part_present(False)
    assert pump.state == PumpState.STATE_DETACHED and "no longer present" in pump.error
    pump.commanded(VACUUM, True, "")
    pump.on_part_present(True)
    pump.on_vacuum(120.0)
    assert pump.state == PumpState.STATE_DETACHED and "120 mbar" in pump.error
