"""Safety faults at the hardware: commands beyond the limits never reach the joints, stale plans
are refused, the mocap blackout switch, and an external force above the limit that stops the
robot and ends the MPC's goal as a force failure (hardware and MPC as their own processes)."""

from __future__ import annotations

import math
import time

import graph
import mujoco
import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from fault_injection import Watch, make_pack_pose
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from packitin_core import panda
from packitin_core.catalogue import ObjectSpec, load_catalogue
from packitin_core.ros_util import to_time
from packitin_core.scene import upright_scene
from packitin_core.world import World, WorldOptions
from packitin_msgs.msg import RobotStatus, TaskStatus
from packitin_msgs.srv import PlanPlacement, ResetScene
from packitin_sim.hardware_node import HardwareNode

NAMES = list(panda.JOINT_NAMES)
HOME = panda.HOME_QPOS
FORCE_LIMIT = 15.0


def trajectory(points, names=NAMES, stamp: float = 0.0, velocities=None, efforts=None):
    """points: [(time_from_start, positions)]; velocities/efforts per point, or None."""
    msg = JointTrajectory(joint_names=list(names))
    msg.header.stamp = to_time(stamp)
    for i, (t, positions) in enumerate(points):
        point = JointTrajectoryPoint(positions=[float(v) for v in positions],
                                     time_from_start=Duration(sec=int(t),
                                                              nanosec=int((t % 1) * 1e9)))
        if velocities is not None:
            point.velocities = [float(v) for v in velocities[i]]
        if efforts is not None:
            point.effort = [float(v) for v in efforts[i]]
        msg.points.append(point)
    return msg


def beyond(joint: int, side: str) -> np.ndarray:
    q = HOME.copy()
    q[joint] = panda.JOINT_UPPER[joint] + 0.01 if side == "upper" else \
        panda.JOINT_LOWER[joint] - 0.01
    return q


def bad_commands() -> dict[str, JointTrajectory]:
    """Commands the hardware must refuse; each would move the arm if it were followed."""
    away = HOME + np.array([0.2, 0.1, 0.0, 0.1, 0.0, -0.1, 0.3])
    v_over = np.zeros(7)
    v_over[2] = panda.VELOCITY_LIMITS[2] * 1.01
    cases = {f"q{j + 1}_{side}": trajectory([(0.5, beyond(j, side))])
             for j in range(7) for side in ("lower", "upper")}
    for j in (0, 6):  # a big joint and a wrist joint
        effort = np.zeros(7)
        effort[j] = panda.TORQUE_LIMITS[j] + 0.5
        cases[f"tau{j + 1}_over"] = trajectory([(0.5, away)], efforts=[effort])
        cases[f"tau{j + 1}_under"] = trajectory([(0.5, away)], efforts=[-effort])
    cases["velocity_over"] = trajectory([(0.5, away)], velocities=[v_over])
    cases["effort_nan"] = trajectory([(0.5, away)], efforts=[[math.nan] * 7])
    cases["velocity_inf"] = trajectory([(0.5, away)], velocities=[[math.inf] + [0.0] * 6])
    cases["position_inf"] = trajectory([(0.5, np.r_[-math.inf, away[1:]])])
    cases["time_backwards"] = trajectory([(0.5, away), (0.2, HOME)])
    cases["no_points"] = trajectory([])
    cases["too_many_points"] = trajectory([(0.001 * (i + 1), away) for i in range(10001)])
    cases["duplicate_name"] = trajectory([(0.5, away)], names=NAMES[:6] + [NAMES[0]])
    cases["extra_joint"] = trajectory([(0.5, [*away, 0.0])], names=[*NAMES, "finger"])
    cases["no_names"] = trajectory([(0.5, away)], names=[])
    return cases


@pytest.fixture
def hardware(in_process_graph):
    node = in_process_graph.add(HardwareNode(context=in_process_graph.context,
                                             parameter_overrides=[
                                                 Parameter("scene_seed", value=3),
                                                 Parameter("mocap.occlusion", value=False)]))
    watch = Watch(in_process_graph)
    publisher = watch.node.create_publisher(JointTrajectory, "/joint_trajectory", 10)
    in_process_graph.wait_for(lambda: len(watch.joints) > 10, 30.0, "joint states")
    return node, watch, publisher


def test_commands_beyond_the_limits_never_reach_the_joints(hardware):
    node, watch, publisher = hardware
    t0 = watch.sim_time
    cases = bad_commands()
    for msg in cases.values():
        publisher.publish(msg)
        time.sleep(0.02)
    watch.local.wait_for(lambda: node._rejections >= len(cases), 30.0,
                         f"{len(cases)} rejections (got {node._rejections})")
    t1 = watch.wait_sim(0.5)
    q = np.array([j[1] for j in watch.joints_between(t0, t1)])
    assert np.abs(q - HOME).max() < 2e-3, "a refused command moved the arm"
    assert node._rejections == len(cases)

    # A valid command that asks for more torque than a joint has: clipped at the joint.
    step = HOME.copy()
    step[6] += 1.0  # 60 Nm/rad x 1 rad through the PD, the wrist has 12 Nm
    deadline = time.monotonic() + 30.0
    while abs(watch.joints[-1][1][6] - step[6]) > 0.02:  # resent within the command timeout
        assert time.monotonic() < deadline, "the wrist did not reach the step"
        publisher.publish(trajectory([(0.01, step)]))
        time.sleep(0.05)
    effort = np.array([j[3] for j in watch.joints_between(t1, math.inf)])
    q = np.array([j[1] for j in watch.joints_between(t0, math.inf)])
    assert np.all(np.abs(effort) <= panda.TORQUE_LIMITS + 1e-9)
    assert np.abs(effort[:, 6]).max() == pytest.approx(panda.TORQUE_LIMITS[6])  # saturated
    assert np.all(q >= panda.JOINT_LOWER) and np.all(q <= panda.JOINT_UPPER)


def test_a_plan_stamped_longer_ago_than_the_command_timeout_is_refused(hardware):
    node, watch, publisher = hardware
    target = HOME + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    watch.local.wait_for(lambda: watch.sim_time > 1.0, 30.0, "1 s of sim time")
    # Stamped from the node's own clock: the test's view of /clock lags it.
    publisher.publish(trajectory([(0.0, HOME), (2.0, target)], stamp=node.emulator.time - 0.6))
    watch.local.wait_for(lambda: node._rejections == 1, 30.0, "the stale plan's rejection")
    t1 = watch.wait_sim(0.5)
    assert np.abs(watch.joints[-1][1] - HOME).max() < 2e-3
    # Within the timeout it is a plan (the MPC stamps plans with the state they start from).
    # (Followed for one command timeout after it arrived, then held where the arm got to.)
    publisher.publish(trajectory([(0.0, HOME), (0.2, target)], stamp=node.emulator.time - 0.1))
    watch.local.wait_for(lambda: watch.joints[-1][1][6] - HOME[6] > 0.05, 30.0,
                         "the fresh plan to be tracked")
    assert node._rejections == 1 and watch.sim_time > t1


def test_a_plan_stamped_before_a_scene_reset_does_not_move_the_arm_in_the_new_scene(hardware):
    node, watch, publisher = hardware
    target = HOME + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    watch.local.wait_for(lambda: watch.sim_time > 0.5, 30.0, "0.5 s of sim time")
    reset = watch.node.create_client(ResetScene, "/hardware/reset")
    response = watch.local.call(reset, ResetScene.Request(seed=1), 30.0)
    assert response.success, response.message
    began = node.scene_start
    # Within the command timeout of the new scene's time, but made for the scene before it.
    publisher.publish(trajectory([(0.0, HOME), (0.2, target)], stamp=began - 0.01))
    watch.local.wait_for(lambda: node._rejections == 1, 30.0, "the earlier scene's plan refused")
    watch.wait_sim(0.3)
    assert np.abs(watch.joints[-1][1] - HOME).max() < 2e-3
    # Stamped in the new scene, the same plan is followed.
    publisher.publish(trajectory([(0.0, HOME), (0.2, target)], stamp=node.emulator.time))
    watch.local.wait_for(lambda: watch.joints[-1][1][6] - HOME[6] > 0.05, 30.0,
                         "the new scene's plan to be tracked")
    assert node._rejections == 1


def test_the_mocap_blackout_switch_invalidates_every_body_until_switched_off(hardware):
    node, watch, _ = hardware
    watch.local.wait_for(lambda: watch.frames and all(watch.frames[-1][1]), 30.0,
                         "frames with every body valid")
    watch.set_blackout(True)
    # The hardware's own time once the switch answered, not the watch's: the watch's /clock can
    # lag by more than a frame on a loaded host, and frames before the switch are valid.
    t_on = node.emulator.time
    poses = [(b.pose.position.x, b.pose.position.y) for b in node._mocap_msg.bodies]
    watch.wait_sim(0.5)
    # 60 frames in 0.5 s of sim time, on a best-effort topic: loaded hosts delivered 4 and 12
    # of them, so wait for 5 rather than for a time.
    watch.local.wait_for(lambda: sum(t > t_on for t, _ in list(watch.frames)) >= 5, 30.0,
                         "5 frames of the blackout")
    dark = [valid for t, valid in list(watch.frames) if t > t_on]
    assert not any(any(valid) for valid in dark)
    # The poses stay the last reported ones, as a lost body's do.
    assert [(b.pose.position.x, b.pose.position.y) for b in node._mocap_msg.bodies] == poses
    watch.set_blackout(False)
    t_back = node.emulator.time
    watch.local.wait_for(lambda: any(t > t_back and all(valid)
                                     for t, valid in list(watch.frames)), 30.0,
                         "every body valid again")


# ---- the external force limit, end to end --------------------------------------------------
def pedestal_scene():
    """A tall box right under the held carton: lowering the arm presses the carton onto it."""
    pedestal = ObjectSpec("pedestal", "box", (0.12, 0.12, 0.3), 5.0, 0.8)
    return upright_scene([(pedestal, (0.5, 0.0))], scene_id="pedestal")


def press_down(scene) -> list[tuple[float, np.ndarray]]:
    """HOME, then 10 cm straight down in 1 s (through the tip's Jacobian), held for 3 s."""
    world = World(scene, WorldOptions())
    jac = np.zeros((3, world.model.nv))
    mujoco.mj_jacSite(world.model, world.data, jac, None, world.tip_site)
    down = np.linalg.pinv(jac[:, world.arm_dof]) @ np.array([0.0, 0.0, -0.1])
    return [(0.0, HOME), (1.0, HOME + down), (4.0, HOME + down)]


def test_an_external_force_above_the_limit_stops_the_robot_and_is_a_force_failure(
        process_graph, tmp_path):
    scene = pedestal_scene()
    path = scene.save(tmp_path / "pedestal.yaml")
    specs = {spec.name: spec for spec in graph.NODES}
    process_graph.start("hardware", graph.node_argv(specs["hardware"], {
        "scene_file": str(path), "safety.force_limit": FORCE_LIMIT,
        "controller.command_timeout": 5.0, "held_mode": "rigid"}))
    process_graph.start("mpc", graph.node_argv(specs["mpc"], {
        "object_state_topic": "/ground_truth/objects"}))
    local = process_graph.local
    watch = Watch(local)
    publisher = watch.node.create_publisher(JointTrajectory, "/joint_trajectory", 10)
    clear = watch.node.create_client(Trigger, "/hardware/clear_fault")
    local.wait_for(lambda: len(watch.joints) > 10 and publisher.get_subscription_count() > 0,
                   60.0, "joint states, and the hardware listening to commands")
    assert watch.action.wait_for_server(timeout_sec=60.0)

    publisher.publish(trajectory(press_down(scene)))
    stopped = lambda: [s for s in list(watch.statuses) if s[1] == RobotStatus.MODE_FORCE_STOP]
    local.wait_for(stopped, 60.0, "the force stop")
    t_stop, _, fault = stopped()[0]
    assert f"exceeded the limit {FORCE_LIMIT:.1f} N" in fault
    # Stopped: it holds where it stopped, and a new command does not move it.
    publisher.publish(trajectory([(0.5, HOME)]))
    t1 = watch.wait_sim(1.0)
    q = np.array([j[1] for j in watch.joints_between(t_stop + 0.3, t1)])
    assert np.abs(q - q[0]).max() < 2e-3, "the robot moved after its force stop"
    assert watch.statuses[-1][1] == RobotStatus.MODE_FORCE_STOP

    # The MPC reports it as the goal's outcome, with the hardware's reason.
    container = load_catalogue().container
    pack = make_pack_pose(float(container.pos[0]) - 0.05, 0.05,
                          float(container.pos[2]) + 0.0525)
    handle = watch.send_goal(PlanPlacement.Response(pack_pose=pack, collision_objects=[]), 10.0)
    response = watch.result(handle, timeout=60.0)
    assert response.result.outcome == TaskStatus.OUTCOME_FORCE_FAILURE, response.result.message
    assert f"exceeded the limit {FORCE_LIMIT:.1f} N" in response.result.message

    # Acknowledged, it obeys commands again.
    assert local.call(clear, Trigger.Request(), 20.0).success
    publisher.publish(trajectory([(1.0, HOME)]))
    local.wait_for(lambda: np.abs(watch.joints[-1][1] - HOME).max() < 0.02, 60.0,
                   "the arm back at HOME after clearing the fault")
    assert watch.statuses[-1][1] != RobotStatus.MODE_FORCE_STOP
