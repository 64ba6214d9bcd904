"""The joint trajectory checks and the PD + FF law (pure numpy)."""

import math

import numpy as np
import pytest

from packitin_core import panda
from packitin_core.tracking import (
    TrajectoryError,
    hold_trajectory,
    make_trajectory,
    pd_ff_torque,
)

NAMES = list(panda.JOINT_NAMES)


def build(names=NAMES, points=None, start=0.0):
    points = points if points is not None else [
        dict(time=0.0, positions=list(panda.HOME_QPOS)),
        dict(time=1.0, positions=list(panda.HOME_QPOS + 0.1), velocities=[0.1] * 7,
             efforts=[1.0] * 7)]
    return make_trajectory(names, points, start, panda.JOINT_NAMES, panda.JOINT_LOWER,
                           panda.JOINT_UPPER, panda.VELOCITY_LIMITS, panda.TORQUE_LIMITS)


def test_reference_interpolates_by_time_from_start():
    trajectory = build(start=10.0)
    q, qd, tau = trajectory.reference(10.5)
    np.testing.assert_allclose(q, panda.HOME_QPOS + 0.05)
    np.testing.assert_allclose(qd, 0.05)
    np.testing.assert_allclose(tau, 0.5)


def test_after_the_last_point_the_robot_holds_without_extrapolating():
    q, qd, tau = build(start=10.0).reference(12.0)
    np.testing.assert_allclose(q, panda.HOME_QPOS + 0.1)
    assert not qd.any() and not tau.any()


def test_joint_order_of_the_message_is_mapped_to_the_robots():
    reversed_names = NAMES[::-1]
    points = [dict(time=0.5, positions=list(panda.HOME_QPOS[::-1]))]
    q, _, _ = build(reversed_names, points).reference(0.0)
    np.testing.assert_allclose(q, panda.HOME_QPOS)


@pytest.mark.parametrize("names, points, why", [
    (NAMES[:6] + ["joint7"], None, "joint names"),
    (NAMES[:6], None, "joint names"),
    (NAMES[:6] + [NAMES[0]], None, "joint names"),
    (NAMES, [], "no points"),
    (NAMES, [dict(time=0.1, positions=[0.0] * 6)], "6 values"),
    (NAMES, [dict(time=0.1, positions=[math.nan] + list(panda.HOME_QPOS[1:]))], "NaN"),
    (NAMES, [dict(time=0.1, positions=list(panda.HOME_QPOS), velocities=[math.inf] * 7)], "NaN"),
    (NAMES, [dict(time=0.1, positions=[5.0] + list(panda.HOME_QPOS[1:]))], "joint limits"),
    (NAMES, [dict(time=0.1, positions=list(panda.HOME_QPOS), efforts=[100.0] * 7)], "torque"),
    (NAMES, [dict(time=0.1, positions=list(panda.HOME_QPOS), velocities=[9.0] * 7)], "velocit"),
    (NAMES, [dict(time=0.2, positions=list(panda.HOME_QPOS)),
             dict(time=0.1, positions=list(panda.HOME_QPOS))], "increasing"),
])
def test_malformed_trajectories_are_refused_with_the_reason(names, points, why):
    with pytest.raises(TrajectoryError, match=why):
        build(names, points)


def test_torques_never_exceed_the_limits():
    q = np.zeros(7)
    tau = pd_ff_torque(q, q, q + 10.0, q, np.full(7, 50.0), np.full(7, 100.0), np.zeros(7),
                       panda.TORQUE_LIMITS)
    np.testing.assert_array_equal(tau, panda.TORQUE_LIMITS)


def test_hold_keeps_the_given_position():
    q, qd, tau = hold_trajectory(panda.HOME_QPOS, 3.0).reference(100.0)
    np.testing.assert_array_equal(q, panda.HOME_QPOS)
    assert not qd.any() and not tau.any()
