"""The bridge's command path without ROS: names, gravity, the checks before sending."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from packitin_core import panda
from packitin_franka_bridge.commands import (
    OUR_JOINTS,
    BridgeInputError,
    CheckConfig,
    GravityModel,
    JointNameMap,
    Limits,
    RobotClock,
    arm_state,
    check_command,
    describe,
    stop_command,
)

HOME = panda.HOME_QPOS
LIMITS = Limits()
DEFAULT_CHECKS = CheckConfig()
PANDA = GravityModel()  # the kinematics the workspace check needs


def plan_points(q0=HOME, n=5, dt=0.05, velocity=0.1, effort=1.0):
    """A slow plan from q0: joint 1 moving at `velocity`, every effort `effort`."""
    points = []
    for i in range(n):
        q = np.array(q0, dtype=float)
        q[0] += velocity * i * dt
        qd = np.zeros(7)
        qd[0] = velocity
        points.append(dict(time=i * dt, positions=q.tolist(), velocities=qd.tolist(),
                           efforts=[effort] * 7))
    return points


def check(points=None, names=OUR_JOINTS, stamp=10.0, now=10.05, q=HOME, config=DEFAULT_CHECKS,
          gravity=PANDA):
    return check_command(list(names), plan_points() if points is None else points, stamp, now,
                         np.asarray(q), LIMITS, config, gravity)


def test_joint_names_map_both_ways_and_ignore_other_joints():
    fr3 = JointNameMap("fr3_")
    assert fr3.franka == tuple(f"fr3_joint{i}" for i in range(1, 8))
    assert fr3.to_franka(["panda_joint3", "panda_joint1"]) == ["fr3_joint3", "fr3_joint1"]
    assert fr3.to_ours(["fr3_joint7"]) == ["panda_joint7"]
    with pytest.raises(KeyError):
        fr3.to_ours(["panda_joint1"])
    # Franka's merged joint_states: any order, finger joints too.
    names = ["fr3_finger_joint1", *reversed(fr3.franka), "fr3_finger_joint2"]
    positions = [0.04, *reversed(HOME.tolist()), 0.04]
    state = arm_state(fr3, names, positions, [0.0] * 9, list(range(9)))
    np.testing.assert_allclose(state.q, HOME)
    np.testing.assert_allclose(state.effort, list(reversed(range(1, 8))))
    assert JointNameMap("panda_").franka == OUR_JOINTS
    for bad in ("", "fr3", "1x_", "a b_"):
        with pytest.raises(ValueError):
            JointNameMap(bad)


@pytest.mark.parametrize("names, positions, velocities, reason", [
    ([f"fr3_joint{i}" for i in range(1, 7)], [0.0] * 6, [], "joint_names"),
    ([f"fr3_joint{i}" for i in range(1, 8)], [0.0] * 6, [], "joint_size"),
    ([f"fr3_joint{i}" for i in range(1, 8)], [0.0] * 7, [0.0] * 3, "joint_size"),
    ([f"fr3_joint{i}" for i in range(1, 8)], [math.nan] + [0.0] * 6, [], "joint_nan"),
])
def test_bad_joint_states_are_refused(names, positions, velocities, reason):
    with pytest.raises(BridgeInputError) as error:
        arm_state(JointNameMap("fr3_"), names, positions, velocities, [])
    assert error.value.reason == reason


def test_gravity_is_the_models_bias_force_at_rest():
    gravity = GravityModel()
    model = panda.panda_spec().compile()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for q in [HOME, *rng.uniform(panda.JOINT_LOWER, panda.JOINT_UPPER, (3, 7))]:
        data.qpos[panda.arm_qpos_adr(model)] = q
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        expected = data.qfrc_bias[panda.arm_dof_adr(model)]
        np.testing.assert_allclose(gravity.torques(q), expected, atol=1e-9)
    assert abs(gravity.torques(HOME)[1]) > 5.0  # the shoulder carries the arm


def test_a_good_plan_passes_and_gravity_is_removed_when_included():
    plan = check()
    assert plan.start_time == 10.0 and plan.efforts.shape == (5, 7)
    np.testing.assert_allclose(plan.efforts, 1.0)
    gravity = GravityModel()
    points = plan_points()
    for point in points:  # efforts with gravity added, as a full inverse-dynamics producer
        point["efforts"] = (np.asarray(point["efforts"])
                            + gravity.torques(point["positions"])).tolist()
    removed = check(points, config=CheckConfig(includes_gravity=True), gravity=gravity)
    np.testing.assert_allclose(removed.efforts, 1.0, atol=1e-9)
    # Stamp 0 means "start now", as the joint_trajectory_controller reads it.
    assert check(stamp=0.0).start_time == 10.05


def test_plan_in_other_joint_order_is_reordered():
    points = plan_points()
    order = [6, 5, 4, 3, 2, 1, 0]
    shuffled = [dict(time=p["time"], positions=[p["positions"][i] for i in order],
                     velocities=[p["velocities"][i] for i in order],
                     efforts=[float(i) for i in order]) for p in points]
    plan = check(shuffled, names=[OUR_JOINTS[i] for i in order])
    np.testing.assert_allclose(plan.positions[0], HOME)
    np.testing.assert_allclose(plan.efforts[0], range(7))


def _with(points, key, joint, value, index=2):
    points[index][key][joint] = value
    return points


@pytest.mark.parametrize("points, kwargs, reason", [
    (_with(plan_points(), "positions", 3, math.nan), {}, "nan"),
    (_with(plan_points(), "efforts", 0, math.inf), {}, "nan"),
    (_with(plan_points(), "positions", 1, 1.8), {}, "limits"),       # beyond 1.7628
    (_with(plan_points(), "velocities", 4, 3.0), {}, "limits"),      # beyond 2.61
    (_with(plan_points(), "efforts", 5, 12.5), {}, "torque_limits"),  # beyond 12
    (plan_points(), dict(names=[f"fr3_joint{i}" for i in range(1, 8)]), "joint_names"),
    ([], {}, "trajectory"),
    (plan_points(), dict(stamp=9.0), "stale"),                       # 1.05 s old
    (plan_points(n=2, dt=0.01), dict(stamp=10.0, now=10.1,
                                     config=CheckConfig(max_plan_age=1.0)), "stale"),  # over
    (plan_points(), dict(stamp=11.0), "future"),
    (plan_points(), dict(q=HOME + 0.3), "start_error"),
    (_with(plan_points(), "positions", 0, HOME[0] + 0.5, index=4), {}, "velocity_limits"),
])
def test_a_failed_check_names_its_reason(points, kwargs, reason):
    with pytest.raises(BridgeInputError) as error:
        check(points, **kwargs)
    assert error.value.reason == reason, str(error.value)


def test_a_hold_far_from_the_joints_and_a_plan_far_from_the_running_one_are_refused():
    """Jumps: a one-point plan is a step taken at once, and a new plan takes over where the
    running one is now, within the commands' jump bounds."""
    hold = lambda dq: [dict(time=0.0, positions=(HOME + dq).tolist(), velocities=[0.0] * 7,
                            efforts=[0.0] * 7)]
    assert len(check(hold(0.04), stamp=10.05).times) == 1  # within 0.05 rad
    with pytest.raises(BridgeInputError) as error:
        check(hold(0.19), stamp=10.05)  # 0.19 rad in no time: below max_start_error (0.2)
    assert error.value.reason == "hold_jump"
    running = check()
    moved = plan_points(q0=HOME + np.r_[0.0, 0.15, 0, 0, 0, 0, 0])
    with pytest.raises(BridgeInputError) as error:
        check_command(list(OUR_JOINTS), moved, 10.0, 10.05, HOME + np.r_[0, 0.1, 0, 0, 0, 0, 0],
                      LIMITS, DEFAULT_CHECKS, PANDA, running)
    assert error.value.reason == "plan_jump" and "running plan" in str(error.value)
    follow = plan_points(q0=HOME + np.r_[0.0, 0.05, 0, 0, 0, 0, 0])
    assert check_command(list(OUR_JOINTS), follow, 10.0, 10.05, HOME, LIMITS, DEFAULT_CHECKS,
                         PANDA, running).start_time == 10.0


@pytest.mark.parametrize("dq, where", [
    ([0.0, 0.9, 0, 0, 0, 0, 0], "below"),     # the tip down to z 0.014: into the table
    ([0.0, 0.0, 0, 0.8, 0, 0, 0], "above"),   # up to z 0.86
    ([1.2, 0.0, 0, 0, 0, 0, 0], "beside"),    # swung to y 0.47
])
def test_a_plan_that_takes_the_tool_out_of_the_workspace_is_refused(dq, where):
    """The tip stays in the box of the container and the way to it (workspace.*)."""
    points = plan_points()
    points[-1]["positions"] = (HOME + np.array(dq)).tolist()
    slow = CheckConfig(step_velocity_tolerance=100.0)  # only the workspace to fail on
    with pytest.raises(BridgeInputError) as error:
        check(points, config=slow)
    assert error.value.reason == "workspace" and "point 4" in str(error.value), where
    assert len(check(plan_points(), config=slow).times) == 5  # HOME's tip (0.5, 0, 0.45) is in
    unchecked = CheckConfig(step_velocity_tolerance=100.0, workspace_low=None,
                            workspace_high=None)
    assert len(check(points, config=unchecked, gravity=None).times) == 5


def test_torque_limits_apply_after_gravity_removal():
    gravity = GravityModel()
    g = gravity.torques(HOME)
    assert abs(g[1]) > 12.0
    points = plan_points(velocity=0.0, n=2)
    for point in points:  # joint 2's effort is beyond 87 Nm with gravity, fine without
        point["efforts"] = (gravity.torques(point["positions"])
                            + np.sign(g) * [86.0, 86.0, 0, 0, 0, 0, 0]).tolist()
    plan = check(points, config=CheckConfig(includes_gravity=True), gravity=gravity)
    assert np.max(np.abs(plan.efforts)) <= 86.0 + 1e-9


def test_position_margin_keeps_plans_off_the_limits():
    q = HOME.copy()
    q[6] = panda.JOINT_UPPER[6] - 0.01
    points = plan_points(q0=q, velocity=0.0)
    check(points, q=q)
    with pytest.raises(BridgeInputError, match="joint limits"):
        check(points, q=q, config=CheckConfig(position_margin=0.02))


def test_a_stop_of_a_moving_arm_slows_every_joint_to_rest_then_holds():
    qd = np.array([1.0, -0.5, 0.0, 0.2, 0.0, 0.0, 2.0])
    stop = stop_command(HOME, LIMITS, qd, deceleration=5.0)
    assert stop.times[-1] == pytest.approx(0.4)  # the fastest joint, 2 rad/s at 5 rad/s^2
    np.testing.assert_allclose(stop.velocities[0], qd)
    np.testing.assert_allclose(stop.velocities[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(stop.positions[-1], HOME + 0.5 * qd * 0.4)  # braking distance
    assert np.all(np.abs(np.diff(stop.velocities, axis=0)) <= 5.0 * np.diff(stop.times)[:, None]
                  + 1e-9)
    assert len(stop_command(HOME, LIMITS, np.zeros(7), 5.0).times) == 1  # at rest: hold


def test_stop_holds_inside_the_limits_now():
    q = HOME.copy()
    q[3] = 0.5  # beyond joint 4's upper limit (-0.0698): held at the limit
    stop = stop_command(q, LIMITS)
    assert stop.start_time == 0.0 and stop.times.tolist() == [0.0]
    assert stop.positions[0][3] == pytest.approx(panda.JOINT_UPPER[3])
    assert not np.any(stop.velocities) and not np.any(stop.efforts)
    assert describe(stop).startswith("hold at")
    assert "5 points" in describe(check())


def test_limits_are_validated():
    with pytest.raises(ValueError):
        Limits(lower=np.zeros(6))
    with pytest.raises(ValueError):
        Limits(torque=-np.ones(7))


def test_the_robot_clock_follows_the_least_delayed_state_and_a_restart():
    clock = RobotClock(window=1.0)
    assert clock.now(5.0) is None
    # The robot's clock runs 100 s ahead of ours; states come 1-5 ms late, then two come
    # together after a stall of the receiving executor.
    for i, received in enumerate([0.002, 0.101, 0.205, 0.7, 0.7]):
        clock.add(100.0 + 0.1 * i, received)
    assert clock.now(0.75) == pytest.approx(100.749)  # the 1 ms state's offset, not 0.4 s back
    # Past the window the least delayed state left in it counts.
    clock.add(101.5, 1.503)
    assert clock.now(1.6) == pytest.approx(101.597)
    # A stamp before the last: the robot restarted, its clock starts afresh.
    clock.add(3.0, 1.7)
    assert clock.now(1.8) == pytest.approx(3.1)
