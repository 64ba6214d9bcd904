"""The MPC node over real DDS, against the MuJoCo hardware node in the same process: a
free-space goal to FINE-TUNE, a tin pushed aside on the way to the base, status and
diagnostics, and bad input (no state, a goal outside the container, NaN object states,
cancel, preemption, timeout, detachment, force stop), the Uninformed Physics baseline and
the console script with its YAML."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trial
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import Point, PoseStamped, Vector3
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

import ros_isolation
from packitin_core import panda
from packitin_core.catalogue import load_catalogue
from packitin_core.messages import insertion_path_from_msg, scene_description
from packitin_core.ros_util import (
    LATCHED,
    ThreadSafeActionClient,
    from_time,
    set_pose,
    set_stamp,
)
from packitin_core.scene import PlacedObject, upright_scene
from packitin_mpc.controller import MPCOptions
from packitin_mpc.mpc_node import MpcNode, pack_target
from packitin_msgs.action import PackObject
from packitin_msgs.msg import (
    InsertionPath,
    MpcDiagnostics,
    ObjectState,
    ObjectStateArray,
    PumpState,
    RobotStatus,
    SceneDescription,
    TaskStatus,
)
from packitin_sim.hardware_node import HardwareNode

# One tuna can in the crate's far corner; the carton goes to the opposite side: free space.
SCENE = upright_scene([(load_catalogue().get("tuna_can"), (0.62, 0.08))], scene_id="one_can")
PACK = (0.5, -0.05, 0.01 + 0.105 / 2)  # the carton standing on the floor


class Client:
    """The test's node: the action client, and everything the MPC publishes."""

    LATE_FRAME = 0.03  # s of wall time

    def __init__(self, graph, object_topic: str | None = None):
        self.graph = graph
        self.node = graph.create_node("mpc_test_client")
        self.action = ThreadSafeActionClient(self.node, PackObject, "/pack_object")
        self.trajectories: list[JointTrajectory] = []
        self.statuses: list[TaskStatus] = []
        self.diagnostics: list[MpcDiagnostics] = []
        self.feedback: list = []
        self.joint_stamp = 0.0
        n = self.node
        n.create_subscription(JointTrajectory, "/joint_trajectory", self.trajectories.append, 50)
        n.create_subscription(TaskStatus, "/mpc/status", self.statuses.append, LATCHED)
        n.create_subscription(MpcDiagnostics, "/mpc/diagnostics", self.diagnostics.append, 50)
        self.scene_pub = n.create_publisher(SceneDescription, "/scene", LATCHED)
        self.pump_pub = n.create_publisher(PumpState, "/pump/state", 10)
        self.status_pub = n.create_publisher(RobotStatus, "/robot_status", 10)
        # Object states published by the test itself, stamped with the latest joint state.
        # None (publish nothing), "good", "nan", or "late_frame": each joint stamp's estimates
        # lack that moment's mocap frame for their first LATE_FRAME s (as when the estimator
        # publishes on the joint state before the frame comes).
        self.objects_mode: str | None = None
        self._stamp_first_seen = (math.nan, 0.0)  # (joint stamp, time.monotonic())
        if object_topic:  # (a 500 Hz subscription slows everything in the process down)
            n.create_subscription(JointState, "/joint_states", self._on_joints, 10)
            self.objects_pub = n.create_publisher(ObjectStateArray, object_topic, 10)
            n.create_timer(0.02, self._publish_objects)

    def _on_joints(self, msg: JointState) -> None:
        self.joint_stamp = from_time(msg.header.stamp)

    def _publish_objects(self) -> None:
        if self.objects_mode is None:
            return
        msg = ObjectStateArray()
        set_stamp(msg.header.stamp, self.joint_stamp)
        now = time.monotonic()
        if self.joint_stamp != self._stamp_first_seen[0]:
            self._stamp_first_seen = (self.joint_stamp, now)
        unframed = self.objects_mode == "late_frame" and \
            now - self._stamp_first_seen[1] < self.LATE_FRAME
        for placed in SCENE.placed_objects:
            state = ObjectState(name=placed.name, time_since_seen=0.008 if unframed else 0.0)
            pos = (math.nan, *placed.pos[1:]) if self.objects_mode == "nan" else placed.pos
            set_pose(state.pose, pos, placed.quat)
            msg.objects.append(state)
        self.objects_pub.publish(msg)

    def plans(self) -> list[JointTrajectory]:
        return [t for t in self.trajectories if len(t.points) > 1]

    def holds(self) -> list[JointTrajectory]:
        return [t for t in self.trajectories if len(t.points) == 1]

    def send(self, position=PACK, time_limit: float = 0.0, scene_id: str = "",
             collision_objects: tuple[str, ...] = (), plan_cost: float = 0.0,
             insertion_path: InsertionPath | None = None, blocked: bool = False):
        """Send a goal; returns its goal handle (accepted or not)."""
        assert self.action.wait_for_server(timeout_sec=20.0), "no /pack_object server"
        goal = PackObject.Goal(pack_pose=PoseStamped(), time_limit=float(time_limit),
                               scene_id=scene_id, collision_objects=list(collision_objects),
                               plan_cost=float(plan_cost), blocked=bool(blocked),
                               insertion_path=insertion_path or InsertionPath())
        goal.pack_pose.header.frame_id = "world"
        p = goal.pack_pose.pose.position
        p.x, p.y, p.z = (float(v) for v in position)
        goal.pack_pose.pose.orientation.w = 1.0
        future = self.action.send_goal_async(goal, feedback_callback=self.feedback.append)
        self.graph.wait_for(future.done, 20.0, "the goal response")
        return future.result()

    def result(self, handle, timeout: float):
        future = handle.get_result_async()
        self.graph.wait_for(future.done, timeout, "the goal's result")
        return future.result()

    def wait_for_hold(self) -> None:
        """The hold that follows the end of a goal (it may arrive after the result)."""
        self.graph.wait_for(lambda: self.trajectories and len(self.trajectories[-1].points) == 1,
                            5.0, "a hold trajectory")

    def last_status_says(self, text: str) -> bool:
        return bool(self.statuses) and text in self.statuses[-1].message


def start_hardware(graph, tmp_path, scene=SCENE, **parameters):
    """The emulated robot, by default in real time (free-space reaching succeeded in tries at
    8 Hz replanning as well as at the usual 15-25 Hz, so machine load does not decide the
    test)."""
    path = scene.save(tmp_path / "scene.yaml")
    parameters = {"mode": "realtime", "speed_factor": 1.0, **parameters}
    return graph.add(HardwareNode(context=graph.context, parameter_overrides=[
        Parameter("scene_file", value=str(path)), Parameter("held_mode", value="rigid"),
        *(Parameter(name, value=value) for name, value in parameters.items())]))


def start_mpc(graph, object_topic: str = "/ground_truth/objects", **parameters) -> MpcNode:
    return graph.add(MpcNode(context=graph.context, parameter_overrides=[
        Parameter("object_state_topic", value=object_topic),
        *(Parameter(name, value=value) for name, value in parameters.items())]))


def wait_ready(graph, mpc: MpcNode) -> None:
    graph.wait_for(lambda: mpc.mpc is not None and mpc._joints.get() is not None
                   and mpc._objects.get() is not None, 30.0, "the MPC's scene and states")


def test_a_free_space_goal_reaches_fine_tune_and_succeeds(in_process_graph, tmp_path):
    graph = in_process_graph
    # At half speed: the real-time MPC then replans as often per second of sim time on a busy
    # 2-core CI host as at full speed on a quiet one (at full speed there, once 11 cm off the
    # pack pose at the base).
    start_hardware(graph, tmp_path, speed_factor=0.5)
    mpc = start_mpc(graph)
    client = Client(graph)
    wait_ready(graph, mpc)

    outside = client.send((0.9, 0.0, 0.06))
    assert not outside.accepted
    graph.wait_for(lambda: client.last_status_says("outside the container"), 10.0,
                   "the rejection on /mpc/status")
    assert not trial.is_catching_up(client.statuses[-1].message)  # not sent again
    assert not client.trajectories
    # A goal planned in another scene (the model's /scene is "one_can").
    assert not client.send(scene_id="scene_000003").accepted
    graph.wait_for(lambda: client.last_status_says("the model is of 'one_can'"), 10.0,
                   "the rejection on /mpc/status")
    assert trial.is_catching_up(client.statuses[-1].message)
    assert not client.send(plan_cost=math.nan).accepted
    graph.wait_for(lambda: client.last_status_says("plan_cost must be >= 0"), 10.0,
                   "the rejection on /mpc/status")

    handle = client.send(scene_id="one_can")
    assert handle.accepted
    started = time.monotonic()
    response = client.result(handle, timeout=90.0)
    wall = time.monotonic() - started
    result = response.result
    assert response.status == GoalStatus.STATUS_SUCCEEDED, result.message
    assert result.outcome == TaskStatus.OUTCOME_SUCCESS, result.message
    assert "(FINE-TUNE)" in result.message  # possibly DONE in the same cycle
    assert 0.0 < result.execution_time < 20.0, result.execution_time
    # At FINE-TUNE the carton is within the base tolerance (1.5 cm) of the pack height; INSERT
    # does not bound x and y (the paper's: reaching the base comes first, FINE-TUNE refines),
    # so this is a sanity bound: 0.7-1.9 cm on a quiet machine at full speed, 6.0 and 11.2 cm
    # on a loaded CI host, where the real-time MPC replans less often per second of sim time.
    assert result.final_distance < 0.08, result.final_distance
    assert math.isfinite(result.mean_ee_force) and result.mean_ee_force >= 0.0
    print(f"FINE-TUNE after {result.execution_time:.2f} s of sim time, {wall:.1f} s wall, "
          f"{mpc.cycles} cycles, final distance {result.final_distance:.3f} m, iteration "
          f"{np.mean([d.iteration_time for d in client.diagnostics]):.3f} s, "
          f"replan {np.mean([d.replan_rate for d in client.diagnostics]):.1f} Hz")

    graph.wait_for(lambda: client.statuses[-1].outcome == TaskStatus.OUTCOME_SUCCESS, 5.0,
                   "the final status")
    # The three rejections, before any goal.
    assert [s.stage for s in client.statuses[:3]] == [TaskStatus.STAGE_IDLE] * 3
    stages = [s.stage for s in client.statuses[3:] if s.outcome == TaskStatus.OUTCOME_RUNNING]
    assert stages[0] == TaskStatus.STAGE_PRE_PACK
    assert TaskStatus.STAGE_INSERT in stages and sorted(stages) == stages  # never back
    final = client.statuses[-1]
    assert final.stage in (TaskStatus.STAGE_FINE_TUNE, TaskStatus.STAGE_DONE)
    assert final.distance_to_goal == pytest.approx(result.final_distance)
    assert final.pack_pose.position.x == pytest.approx(PACK[0])

    diagnostics = client.diagnostics
    assert len(diagnostics) >= 10
    cycles = [d.cycle for d in diagnostics]
    assert cycles == sorted(cycles) and len(set(cycles)) == len(cycles)
    for d in diagnostics:
        assert 0.0 < d.iteration_time < 2.0
        assert d.derivative_time + d.backward_pass_time + d.rollout_time <= d.iteration_time
        assert math.isfinite(d.cost) and math.isfinite(d.cost_reduction)
        assert 0.0 <= d.step_size <= 1.0 and d.regularization > 0.0
        assert d.derivative_interval == MPCOptions().derivative_interval
    assert 2.0 < diagnostics[-1].replan_rate < 100.0
    assert client.feedback and client.feedback[-1].feedback.execution_time > 0.0

    plans = client.plans()
    assert len(plans) >= 10
    first = plans[0]
    assert list(first.joint_names) == list(panda.JOINT_NAMES)
    assert len(first.points) == 101 and len(first.points[0].effort) == 7
    stamps = [from_time(t.header.stamp) for t in plans]
    assert stamps == sorted(stamps) and stamps[0] > 0.0
    # After the end: one hold at the current position, no more plans.
    graph.wait_for(lambda: len(client.holds()) == 1, 5.0, "the hold after the goal")
    hold = client.trajectories[-1]
    assert len(hold.points) == 1 and not any(hold.points[0].velocities)
    count = len(client.trajectories)
    time.sleep(0.3)
    assert len(client.trajectories) == count


def tin_across_the_spot():
    """A soup tin lying along x under the edge of the spot PUSH_PACK, which is 4 mm from
    the +y wall (1.3 cm of the carton's 90 mm side over the tin): with no room to dodge, the
    carton must roll the tin away to reach the floor."""
    tin = load_catalogue().get("soup_can")
    scene = upright_scene([(tin, (0.55, 0.021))], scene_id="tin_across_the_spot")
    floor = scene.container.pos[2]
    half = math.sqrt(0.5)  # a quarter turn about y: the tin's axis along x
    scene.placed_objects[0] = PlacedObject(tin.name, (0.55, 0.021, floor + tin.radius),
                                           (half, 0.0, half, 0.0))
    return scene


PUSH_PACK = (0.55, 0.086, 0.01 + 0.105 / 2)


def test_in_lockstep_the_carton_rolls_a_tin_aside_and_reaches_the_base_within_20_s(
        in_process_graph, tmp_path):
    """The end-to-end push: the hardware node and the MPC node over DDS, with the
    benchmark's timing (one plan per 40 ms of sim time, acting 40 ms after its state). The
    tin in G lies where the carton goes down; the MPC pushes it out of the way and gets the
    carton to the container base (FINE-TUNE) within the paper's 20 s. In the ROS-free loop
    with plans every 35-45 ms, acting late or at once, the carton reached the base after
    3.9-4.9 s and the tin rolled 2.4-6.7 cm aside every time; through the graph 3.4-4.3 s
    and 2.7-5.9 cm in 12 runs."""
    graph = in_process_graph
    scene = tin_across_the_spot()
    start_hardware(graph, tmp_path, scene=scene, mode="lockstep", lockstep_lead=0.04,
                   **{"controller.command_delay": 0.04})
    mpc = start_mpc(graph, min_state_advance=0.0375)
    client = Client(graph)
    tin = []  # (stamp, position) of the tin, from the simulator's ground truth
    client.node.create_subscription(
        ObjectStateArray, "/ground_truth/objects",
        lambda m: tin.extend((from_time(m.header.stamp), np.array(
            [o.pose.position.x, o.pose.position.y, o.pose.position.z]))
            for o in m.objects if o.name == "soup_can"), 10)
    wait_ready(graph, mpc)
    graph.wait_for(lambda: bool(tin), 10.0, "the tin's ground truth")
    before = tin[-1][1]

    handle = client.send(PUSH_PACK, scene_id=scene.scene_id, collision_objects=("soup_can",))
    assert handle.accepted
    response = client.result(handle, timeout=300.0)
    result = response.result
    assert result.outcome == TaskStatus.OUTCOME_SUCCESS, result.message
    assert "(FINE-TUNE)" in result.message
    assert 0.0 < result.execution_time < 20.0, result.execution_time
    assert result.final_distance < 0.06, result.final_distance
    ended = from_time(client.statuses[-1].header.stamp)
    graph.wait_for(lambda: tin[-1][0] >= ended, 10.0, "the tin's pose at the end")
    after = tin[-1][1]
    moved = after - before
    # Away from the spot, along the floor: pushed, not lifted over or pressed through.
    assert moved[1] < -0.01, moved
    assert abs(moved[2]) < 0.005, moved
    assert result.mean_ee_force > 0.0
    print(f"FINE-TUNE after {result.execution_time:.2f} s, distance "
          f"{result.final_distance:.3f} m, the tin moved {np.round(moved * 100, 1).tolist()} cm")


def test_in_lockstep_with_min_state_advance_one_plan_per_lead_from_the_waiting_state(
        in_process_graph, tmp_path):
    """Under a lockstep simulator the MPC plans once per lockstep_lead of sim time, from the
    state the hardware waits at (planning from every newer state, a third of the plans came
    from the state of the plan before)."""
    graph = in_process_graph
    start_hardware(graph, tmp_path, mode="lockstep", lockstep_lead=0.04)
    mpc = start_mpc(graph, min_state_advance=0.0375)
    client = Client(graph)
    wait_ready(graph, mpc)
    response = client.result(client.send(), timeout=120.0)
    assert response.result.outcome == TaskStatus.OUTCOME_SUCCESS, response.result.message
    stamps = np.array([from_time(t.header.stamp) for t in client.plans()])
    gaps = np.diff(stamps)
    assert len(gaps) >= 20
    # A plan comes sooner only when the simulator did not get there within ADVANCE_WAIT of
    # wall time (a loaded host): the MPC counts those.
    short = gaps[gaps < 0.0375 - 1e-9]
    assert len(short) <= mpc.advance_waits_expired <= len(gaps) // 5, \
        (short, mpc.advance_waits_expired)
    assert np.median(gaps) <= 0.042, np.median(gaps)  # not slower than the lead either
    # The object states planned from are those of the joint state's time.
    lagging = [lag for lag in mpc.object_lags if lag > 1e-6]
    assert len(lagging) <= mpc.advance_waits_expired, lagging
    print(f"{len(stamps)} plans, gaps {gaps.min() * 1e3:.1f}-{gaps.max() * 1e3:.1f} ms, "
          f"median {np.median(gaps) * 1e3:.1f} ms, {response.result.execution_time:.2f} s")


def test_in_lockstep_the_mpc_plans_from_the_estimate_with_the_waiting_moments_frame(
        in_process_graph, tmp_path):
    """An estimate of the moment the hardware waits at can come before that moment's mocap
    frame is in it (its newest frame 8 ms older here, for 30 ms of wall time): the MPC waits
    for the one with the frame instead of planning from poses a push has moved on from."""
    graph = in_process_graph
    start_hardware(graph, tmp_path, mode="lockstep", lockstep_lead=0.04)
    mpc = start_mpc(graph, object_topic="/test/objects", min_state_advance=0.0375)
    client = Client(graph, object_topic="/test/objects")
    client.objects_mode = "late_frame"
    wait_ready(graph, mpc)
    client.result(client.send(time_limit=2.0), timeout=120.0)  # 50 plans, packed or not
    lags = np.array(mpc.frame_lags)
    assert len(lags) >= 20
    unframed = lags[lags > 1e-6]
    # Planned without the frame only once FRAME_WAIT had passed (a loaded host): counted.
    assert len(unframed) <= mpc.frame_waits_expired <= len(lags) // 5, \
        (len(unframed), mpc.frame_waits_expired, len(lags))


def test_without_a_scene_or_state_goals_are_rejected_and_nothing_is_published(
        in_process_graph):
    graph = in_process_graph
    mpc = start_mpc(graph)
    client = Client(graph)
    assert not client.send().accepted
    graph.wait_for(lambda: client.last_status_says("no scene yet"), 10.0, "the reason")
    assert trial.is_catching_up(client.statuses[-1].message)  # the trial runner sends again
    client.scene_pub.publish(scene_description(SCENE))
    graph.wait_for(lambda: mpc.mpc is not None, 10.0, "the model from /scene")
    assert not client.send().accepted
    graph.wait_for(lambda: client.last_status_says("no joint state"), 10.0, "the reason")
    assert trial.is_catching_up(client.statuses[-1].message)
    time.sleep(0.3)
    assert not client.trajectories and mpc.trajectories_published == 0


def test_nan_states_are_skipped_with_holds_and_every_other_way_a_goal_ends(
        in_process_graph, tmp_path):
    """NaN object states, then cancel, preemption, timeout, detachment and force stop."""
    graph = in_process_graph
    start_hardware(graph, tmp_path)
    mpc = start_mpc(graph, "/test/objects")
    client = Client(graph, "/test/objects")
    client.objects_mode = "nan"
    wait_ready(graph, mpc)

    handle = client.send()
    assert handle.accepted  # states exist; a NaN one is skipped cycle by cycle
    graph.wait_for(lambda: mpc.skipped_cycles >= 5 and client.holds(), 10.0,
                   "skipped cycles and a hold")
    assert not client.plans() and mpc.cycles == 0 and not client.diagnostics
    np.testing.assert_allclose(client.holds()[0].points[0].positions, panda.HOME_QPOS,
                               atol=0.01)
    client.objects_mode = "good"
    graph.wait_for(lambda: len(client.plans()) >= 2, 20.0, "plans from good states")
    cancel = handle.cancel_goal_async()
    graph.wait_for(cancel.done, 10.0, "the cancel response")
    response = client.result(handle, timeout=10.0)
    assert response.status == GoalStatus.STATUS_CANCELED
    assert response.result.outcome == TaskStatus.OUTCOME_ABORTED
    client.wait_for_hold()

    plans = len(client.plans())
    first = client.send()
    graph.wait_for(lambda: len(client.plans()) > plans, 20.0, "a plan")
    second = client.send(time_limit=0.3)
    assert second.accepted
    response = client.result(first, timeout=10.0)
    assert response.status == GoalStatus.STATUS_ABORTED
    assert response.result.outcome == TaskStatus.OUTCOME_ABORTED
    assert response.result.message == "preempted by a new goal"
    response = client.result(second, timeout=20.0)
    assert response.status == GoalStatus.STATUS_ABORTED
    assert response.result.outcome == TaskStatus.OUTCOME_TIMEOUT, response.result.message
    assert response.result.execution_time == pytest.approx(0.3, abs=0.15)

    for publish, outcome, text in (
            (lambda: client.pump_pub.publish(PumpState(state=PumpState.STATE_DETACHED,
                                                       error="pulled off")),
             TaskStatus.OUTCOME_OBJECT_DETACHED, "pulled off"),
            (lambda: client.status_pub.publish(RobotStatus(mode=RobotStatus.MODE_FORCE_STOP,
                                                           fault="too hard")),
             TaskStatus.OUTCOME_FORCE_FAILURE, "too hard")):
        plans = len(client.plans())
        handle = client.send()
        assert handle.accepted
        graph.wait_for(lambda n=plans: len(client.plans()) > n, 20.0, "a plan")
        publish()
        response = client.result(handle, timeout=10.0)
        assert response.status == GoalStatus.STATUS_ABORTED
        assert response.result.outcome == outcome and response.result.message == text
        client.wait_for_hold()


def test_bad_states_at_a_new_goal_hold_the_arm_where_it_is_not_where_the_last_goal_left_it(
        in_process_graph, tmp_path):
    """The hold for bad states is at the goal's own last good position: after a reset (the
    arm back at home) a goal whose first states are bad holds at home, where the arm is, and
    not where the previous goal left it (that hold once sent the arm across the scene)."""
    from packitin_core.ros_util import call_service
    from packitin_msgs.srv import ResetScene

    graph = in_process_graph
    hardware = start_hardware(graph, tmp_path)
    mpc = start_mpc(graph, "/test/objects")
    client = Client(graph, "/test/objects")
    client.objects_mode = "good"
    wait_ready(graph, mpc)
    handle = client.send()
    assert handle.accepted
    moved = lambda: np.abs(hardware.emulator.joint_state()[0] - panda.HOME_QPOS).max() > 0.2
    graph.wait_for(moved, 30.0, "the arm to move away from home")
    handle.cancel_goal_async()
    assert client.result(handle, timeout=10.0).result.outcome == TaskStatus.OUTCOME_ABORTED
    client.wait_for_hold()
    left_at = np.array(client.holds()[-1].points[0].positions)

    reset = graph.create_node("reset_client").create_client(ResetScene, "/hardware/reset")
    model = mpc.mpc
    response = call_service(reset, ResetScene.Request(scene_file=str(tmp_path / "scene.yaml")))
    assert response.success, response.message
    graph.wait_for(lambda: np.abs(hardware.emulator.joint_state()[0]
                                  - panda.HOME_QPOS).max() < 0.01, 10.0, "the arm at home")
    client.objects_mode = "nan"
    holds = len(client.holds())
    graph.wait_for(lambda: mpc.mpc is not model, 10.0, "the MPC's model of the reset scene")
    handle = client.send()
    assert handle.accepted
    graph.wait_for(lambda: len(client.holds()) > holds, 10.0, "a hold for the NaN states")
    held = np.array(client.holds()[-1].points[0].positions)
    np.testing.assert_allclose(held, panda.HOME_QPOS, atol=0.01)
    assert np.abs(held - left_at).max() > 0.2
    handle.cancel_goal_async()
    client.result(handle, timeout=10.0)


def test_uninformed_physics_plans_without_objects_or_their_states(in_process_graph, tmp_path):
    graph = in_process_graph
    start_hardware(graph, tmp_path)
    mpc = start_mpc(graph, "/nobody/publishes/this", uninformed_physics=True)
    client = Client(graph)
    graph.wait_for(lambda: mpc.mpc is not None and mpc._joints.get() is not None, 30.0,
                   "the MPC's scene and joint state")
    assert mpc.mpc.world.object_names == [] and mpc._objects.get() is None
    handle = client.send()
    assert handle.accepted
    graph.wait_for(lambda: len(client.plans()) >= 2, 20.0, "plans")
    handle.cancel_goal_async()
    assert client.result(handle, timeout=10.0).status == GoalStatus.STATUS_CANCELED


@pytest.mark.parametrize("held_mode", ["rigid", "suction"])
def test_a_goal_the_planner_marked_blocked_is_blocked_with_a_rigid_hold_only(in_process_graph,
                                                                             tmp_path, held_mode):
    """The plan's blocked fact travels with the goal, whatever its cost."""
    graph = in_process_graph
    start_hardware(graph, tmp_path)
    mpc = start_mpc(graph, held_mode=held_mode)
    client = Client(graph)
    wait_ready(graph, mpc)
    for plan_cost, blocked in ((0.4, False), (0.0, True), (5.0, False)):
        handle = client.send(plan_cost=plan_cost, blocked=blocked)
        assert handle.accepted
        assert mpc.mpc.blocked == (blocked and held_mode == "rigid"), (plan_cost, blocked)
        handle.cancel_goal_async()
        assert client.result(handle, timeout=10.0).status == GoalStatus.STATUS_CANCELED


def straight_path(top: float, n: int = 5) -> InsertionPath:
    """A path from `top` m above PACK straight down to it, over 2 s."""
    return InsertionPath(
        times=[float(t) for t in np.linspace(0.0, 2.0, n)],
        positions=[Point(x=float(PACK[0]), y=float(PACK[1]), z=float(PACK[2] + top * (1 - f)))
                   for f in np.linspace(0.0, 1.0, n)],
        z_axes=[Vector3(x=0.0, y=0.0, z=1.0) for _ in range(n)])


def test_a_goal_follows_its_insertion_path_and_a_broken_one_is_rejected(in_process_graph,
                                                                      tmp_path):
    graph = in_process_graph
    start_hardware(graph, tmp_path)
    mpc = start_mpc(graph, held_mode="rigid")
    client = Client(graph)
    wait_ready(graph, mpc)
    handle = client.send(insertion_path=straight_path(0.1))
    assert handle.accepted
    assert mpc.mpc.task.path is not None and mpc.mpc.task.path.duration == pytest.approx(2.0)
    handle.cancel_goal_async()
    assert client.result(handle, timeout=10.0).status == GoalStatus.STATUS_CANCELED
    broken = straight_path(0.1)
    broken.z_axes.pop()  # one z axis short
    assert not client.send(insertion_path=broken).accepted
    backwards = straight_path(0.1)
    backwards.times.reverse()
    assert not client.send(insertion_path=backwards).accepted
    assert client.send().accepted and mpc.mpc.task.path is None  # none: no path


def test_an_empty_insertion_path_is_none_and_a_full_one_keeps_its_points():
    assert insertion_path_from_msg(InsertionPath()) is None
    path = insertion_path_from_msg(straight_path(0.1, n=3))
    np.testing.assert_allclose(path.times, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(path.positions[:, 2], PACK[2] + np.array([0.1, 0.05, 0.0]))
    np.testing.assert_allclose(path.zaxes, [[0, 0, 1]] * 3)


MPC_EXE = str(Path(sys.executable).parent / "packitin_mpc")
MPC_YAML = str(Path(__file__).resolve().parent.parent / "packitin_mpc/config/mpc.yaml")


def test_the_console_script_reads_the_yaml_and_stops_on_a_bad_file_with_one_line(tmp_path):
    """Every value of mpc.yaml has its parameter's type (or rclpy would fail with a
    traceback); a weights file that is not there is one line and exit code 2."""
    result = subprocess.run([MPC_EXE, "--ros-args", "--params-file", MPC_YAML, "-p",
                             f"weights_file:={tmp_path / 'missing.yaml'}"],
                            capture_output=True, text=True, timeout=60,
                            env=ros_isolation.isolated_ros_env())
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stdout.startswith("packitin mpc: ") and "missing.yaml" in result.stdout


def test_goals_ending_differently_one_after_the_other_each_publish_their_outcome(
        in_process_graph, tmp_path):
    """A timeout then a success in one node: the final status of each is published (the
    'goal ended' log once switched severity at one call site, which rclpy refuses with a
    ValueError, and the success's status was lost)."""
    from packitin_mpc.goal import GoalSettings, Outcome, PackingGoal, Placement
    from packitin_mpc.mpc_node import Episode

    start_hardware(in_process_graph, tmp_path)
    node = start_mpc(in_process_graph)
    outcomes = []
    listener = in_process_graph.create_node("status_listener")
    listener.create_subscription(TaskStatus, "/mpc/status", lambda m: outcomes.append(m.outcome),
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    in_process_graph.wait_for(lambda: node.pub_status.get_subscription_count() > 0, 10,
                              "discovery")
    in_process_graph.wait_for(lambda: node.mpc is not None, 20, "the MPC's model")
    pack = np.array([0.55, 0.0, 0.0625])
    for outcome in (Outcome.TIMEOUT, Outcome.SUCCESS, Outcome.TIMEOUT):
        episode = Episode(request=None)
        episode.goal = PackingGoal(node.mpc, Placement(pack, None, ()), GoalSettings(1.0),
                                   on_end=lambda _goal, end, e=episode: node._on_end(e, end))
        assert episode.goal.end(outcome, "test")
        assert not episode.goal.end(Outcome.ABORTED, "twice")  # one end per goal
        assert episode.done.is_set()
    in_process_graph.wait_for(lambda: len(outcomes) >= 3, 10, "three final statuses")
    assert outcomes[-3:] == [TaskStatus.OUTCOME_TIMEOUT, TaskStatus.OUTCOME_SUCCESS,
                             TaskStatus.OUTCOME_TIMEOUT]


# Below where the carton can stand (its centre would be 1.5 cm above the floor): the INSERT
# stalls for sure, whatever the machine's speed.
TOO_LOW = (0.5, -0.05, 0.01 + 0.015)


def progress(statuses) -> str:
    """Stage and distance to the pack pose once a second of execution, for failure messages."""
    marks, next_mark = [], 0.0
    for s in statuses:
        if s.execution_time >= next_mark:
            marks.append(f"{s.execution_time:.0f}s stage {s.stage} {s.distance_to_goal:.3f} m")
            next_mark = np.floor(s.execution_time) + 1.0
    return "; ".join(marks)


def test_a_stalled_insert_gets_a_new_placement_from_the_planner(in_process_graph, tmp_path):
    """new_placements.max 1: without a planner the stalled goal keeps its pose and times out;
    with one, the MPC asks it after the stall, goes on to the new pose and succeeds there,
    and the result carries that pose, its G and its distance."""
    from packitin_planner.planner_node import PlannerNode

    graph = in_process_graph
    start_hardware(graph, tmp_path, mode="lockstep", lockstep_lead=0.04)
    mpc = start_mpc(graph, min_state_advance=0.0375, **{
        "new_placements.max": 1, "thresholds.stall_time": 0.5})
    client = Client(graph)
    wait_ready(graph, mpc)

    response = client.result(client.send(TOO_LOW, time_limit=4.0), timeout=120.0)
    result = response.result
    assert result.outcome == TaskStatus.OUTCOME_TIMEOUT, result.message
    assert result.new_placements == 0
    assert result.pack_pose.pose.position.z == pytest.approx(TOO_LOW[2])

    graph.add(PlannerNode(context=graph.context, parameter_overrides=[
        Parameter("state_source", value="ground_truth"), Parameter("num_samples", value=60)]))
    graph.wait_for(lambda: mpc.placement_client.service_is_ready(), 20.0, "/plan_placement")
    count = len(client.statuses)
    response = client.result(client.send(TOO_LOW, time_limit=20.0), timeout=300.0)
    result = response.result
    # Once on CI this goal stayed in PRE-PACK after the new placement until the time limit (not
    # seen again in 23 runs here, loaded or with the planner's answer up to 1.6 s late): the
    # message says where the carton was each second, and which yaw the task aimed for.
    assert result.outcome == TaskStatus.OUTCOME_SUCCESS, (
        f"{result.message}; yaw axis {mpc.mpc.task.yaw_axis}; "
        + progress(client.statuses[count:]))
    assert result.new_placements == 1
    new = np.array([getattr(result.pack_pose.pose.position, a) for a in "xyz"])
    assert result.pack_pose.header.frame_id == "world"
    assert new[2] > TOO_LOW[2] + 0.02, new  # the planner's pose stands on the floor
    assert mpc.mpc.task.pack_position == pytest.approx(new)
    # Measured to the new pose: FINE-TUNE is within the base tolerance of its height.
    assert result.final_distance < 0.08, result.final_distance
    poses = [s.pack_pose.position.z for s in client.statuses[count:]
             if s.outcome == TaskStatus.OUTCOME_RUNNING]
    assert poses[0] == pytest.approx(TOO_LOW[2]) and poses[-1] == pytest.approx(new[2])
    assert list(client.statuses[-1].collision_objects) == list(result.collision_objects)
    print(f"new placement {np.round(new, 3).tolist()}, G {list(result.collision_objects)}: "
          f"success after {result.execution_time:.2f} s, distance {result.final_distance:.3f} m")


def test_a_goal_and_a_new_placement_read_their_pack_pose_alike():
    """Both go through pack_target: a yaw as given, none for an all-zero quaternion, and a
    clear error for a non-finite one (a goal is rejected with it, a new placement not used)."""
    pose = PoseStamped().pose
    pose.position.x, pose.orientation.z, pose.orientation.w = 0.55, math.sin(0.3), math.cos(0.3)
    position, quat = pack_target(pose)
    assert position[0] == 0.55
    np.testing.assert_allclose(quat, [math.cos(0.3), 0.0, 0.0, math.sin(0.3)])  # wxyz
    pose.orientation.z = pose.orientation.w = 0.0
    assert pack_target(pose)[1] is None
    pose.orientation.x = math.nan
    with pytest.raises(ValueError, match="not finite"):
        pack_target(pose)
