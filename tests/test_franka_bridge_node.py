"""The franka bridge over real DDS against a fake Franka peer that speaks franka_ros2's topics
and standard messages: state in, checked commands out, the pump, mocap, dry run."""

from __future__ import annotations

import math
import time
from pathlib import Path

import mujoco
import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from fake_trajectory_controller import FakeTrajectoryController
from geometry_msgs.msg import PoseStamped, WrenchStamped
from rclpy._rclpy_pybind11 import RCLError
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from packitin_core import panda
from packitin_core.ros_util import LATCHED, from_time, set_pose, to_time
from packitin_estimator.estimator_node import EstimatorNode
from packitin_franka_bridge.bridge_node import FrankaBridgeNode
from packitin_franka_bridge.mocap_relay import Transform
from packitin_msgs.msg import (
    MocapFrame,
    ObjectState,
    ObjectStateArray,
    PumpState,
    RobotStatus,
    SceneDescription,
)
from packitin_msgs.srv import SetPump
from packitin_sim.pushing_episodes import standing_scene

OURS = list(panda.JOINT_NAMES)
FR3 = [f"fr3_joint{i}" for i in range(1, 8)]
HOME = panda.HOME_QPOS
BODIES = ("tuna_can", "soup_can")
UNIT = (1.0, 0.0, 0.0, 0.0)
YAW_90 = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
BRIDGE_YAML = str(Path(__file__).resolve().parent.parent
                  / "packitin_franka_bridge/config/franka_bridge.yaml")
FF = np.array([2.0, -3.0, 1.5, 4.0, -0.5, 0.25, 0.1])  # feed-forward without gravity, Nm


def model_gravity(q) -> np.ndarray:
    """Gravity torques of the Panda model, computed here independently of the bridge."""
    model = panda.panda_spec().compile()
    data = mujoco.MjData(model)
    data.qpos[panda.arm_qpos_adr(model)] = q
    mujoco.mj_forward(model, data)
    return data.qfrc_bias[panda.arm_dof_adr(model)].copy()


class FakeFranka:
    """franka_ros2 as the bridge sees it: joint states (fr3 names and fingers, torques with
    gravity), the broadcaster's wrench, the trajectory controller's topic, vacuum services
    and natnet_ros2-style poses."""

    def __init__(self, graph, rules: str = "jazzy", moves: bool = False):
        """rules: the joint_trajectory_controller whose acceptance rules apply (its refusals
        in self.controller.refused); moves: the joints follow what it accepts (else they stay
        at HOME, as tests of the bridge's own checks expect)."""
        self.node = n = graph.create_node("fake_franka")
        self.q = HOME.copy()
        self.controller = FakeTrajectoryController(FR3, HOME, rules)
        self.moves = moves
        self.tau_measured = model_gravity(self.q) + 0.5
        self.wrench = np.zeros(6)          # franka's sign: what the robot exerts
        self.send_wrench = True            # False: the broadcaster's wrench stream stops
        self.poses: dict[str, tuple] = {}  # body -> (pos, quat) published every tick
        self.trajectories: list[JointTrajectory] = []
        self.pump_calls: list[str] = []
        self.vacuum_ok = True
        self.pub_joints = n.create_publisher(JointState, "/franka/joint_states", 10)
        self.pub_wrench = n.create_publisher(
            WrenchStamped, "/franka_robot_state_broadcaster/external_wrench_in_base_frame", 10)
        self.pub_poses = {b: n.create_publisher(PoseStamped, f"/{b}/pose", 10)
                          for b in (*BODIES, "crate")}
        n.create_subscription(JointTrajectory, "/joint_trajectory_controller/joint_trajectory",
                              self._on_trajectory, 10)
        for name in ("vacuum", "dropoff", "stop"):
            n.create_service(Trigger, f"/vacuum_gripper/{name}", self._pump(name))
        n.create_timer(0.01, self._tick)

    def _pump(self, name):
        def serve(request, response):
            self.pump_calls.append(name)
            response.success = self.vacuum_ok or name != "vacuum"
            response.message = "done" if response.success else "vacuum not reached (no part)"
            return response
        return serve

    def _now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        self.trajectories.append(msg)
        self.controller.receive(msg, self._now())

    def _tick(self) -> None:
        if self.moves:
            self.controller.advance(self._now(), 0.01)
            self.q = self.controller.q.copy()
        try:
            self._publish()
        except RCLError:
            if self.node.context.ok():
                raise  # else the test's context is shutting down

    def _publish(self) -> None:
        stamp = self.node.get_clock().now().to_msg()
        msg = JointState(name=["fr3_finger_joint1", *reversed(FR3)],
                         position=[0.04, *reversed(self.q.tolist())],
                         velocity=[0.0, *reversed(self.controller.qd.tolist())] if self.moves
                         else [0.0] * 8,
                         effort=[0.0, *reversed(self.tau_measured.tolist())])
        msg.header.stamp = stamp
        msg.header.frame_id = ""
        self.pub_joints.publish(msg)
        if not self.send_wrench:
            return
        wrench = WrenchStamped()
        wrench.header.stamp, wrench.header.frame_id = stamp, "fr3_link0"
        f, t = wrench.wrench.force, wrench.wrench.torque
        f.x, f.y, f.z, t.x, t.y, t.z = (float(v) for v in self.wrench)
        self.pub_wrench.publish(wrench)
        for body, pose in list(self.poses.items()):
            out = PoseStamped()
            out.header.stamp, out.header.frame_id = stamp, "world"
            set_pose(out.pose, *pose)
            self.pub_poses[body].publish(out)


class Graph:
    """Our graph's side: what the planner, MPC and estimator see of the bridge."""

    def __init__(self, graph):
        self.graph = graph
        self.node = n = graph.create_node("our_graph")
        self.latest = {}
        for topic, kind in (("/joint_states", JointState), ("/external_wrench", WrenchStamped),
                            ("/mocap/frames", MocapFrame), ("/pump/state", PumpState),
                            ("/robot_status", RobotStatus)):
            n.create_subscription(kind, topic, lambda m, t=topic: self.latest.__setitem__(t, m),
                                  10)
        self.pub_trajectory = n.create_publisher(JointTrajectory, "/joint_trajectory", 10)
        self.pump = n.create_client(SetPump, "/pump/set")
        self.robot_clock = None  # () -> s: what plans are stamped with (see send)

    def wait(self, topic, predicate=lambda m: True, timeout=10.0):
        self.graph.wait_for(lambda: topic in self.latest and predicate(self.latest[topic]),
                            timeout, f"a matching message on {topic}")
        return self.latest[topic]

    def send(self, points, names=OURS, stamp=None):
        """A plan stamped `stamp`, by default with the robot's time as the bridge reckons it
        (`robot_clock`, set by the test). (Under CI load this side's latest joint state lagged
        the robot's by 0.4-0.65 s, two executor hops away, which the bridge rightly refused as
        stale; stamped with the wall clock, plans led the bridge's reckoning by its own receive
        lag and were refused as future.)"""
        assert stamp is not None or self.robot_clock is not None, "set robot_clock first"
        self.graph.wait_for(lambda: self.pub_trajectory.get_subscription_count() > 0, 10.0,
                            "the bridge to subscribe to /joint_trajectory")
        msg = JointTrajectory(joint_names=list(names))
        msg.header.stamp = to_time(self.robot_clock() if stamp is None else stamp)
        for t, q, qd, tau in points:
            msg.points.append(JointTrajectoryPoint(
                positions=[float(v) for v in q], velocities=[float(v) for v in qd],
                effort=[float(v) for v in tau],
                time_from_start=Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9)))))
        self.pub_trajectory.publish(msg)


def plan(n=5, dt=0.25, velocity=0.2):
    """A slow motion of joint 1 from HOME with feed-forward FF (+ gravity, as a producer whose
    torques include it). A second long at least: a plan that has ended on arrival is stale."""
    points = []
    for i in range(n):
        q = HOME.copy()
        q[0] += velocity * i * dt
        qd = np.zeros(7)
        qd[0] = velocity
        points.append((i * dt, q, qd, FF + model_gravity(q)))
    return points


def start_bridge(graph, **overrides):
    # Plan age and lead bounds wide enough for this process's executor under CI load (plans
    # were seen arriving 0.6 s after they were sent; the bounds themselves are unit-tested in
    # test_franka_bridge_commands.py), a state timeout above the executor's stalls (after one,
    # a plan was handled before the wrench of the same tick: refused as stale_wrench), and a
    # command timeout longer than the 1 s plans, so that only the test that waits for it sees
    # its stop.
    settings = {"dry_run": False, "joint_prefix": "fr3_", "commands.effort_includes_gravity": True,
                "commands.max_plan_age": 2.0, "commands.max_future": 0.5,
                "commands.state_timeout": 1.0, "commands.timeout": 2.0,
                "pose_topics.bodies": list(BODIES), "safety.force_limit": 20.0,
                "pump.held_object": "passata", **overrides}
    return graph.add(FrankaBridgeNode(context=graph.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in settings.items()]))


@pytest.fixture
def setup(in_process_graph):
    franka = FakeFranka(in_process_graph)
    ours = Graph(in_process_graph)
    return in_process_graph, franka, ours


def wait_ready(graph, bridge, ours) -> None:
    """Joint states and a fresh wrench reached the bridge: a plan sent before its first wrench
    is refused as stale (the force limit is on), and the tests that send one mean it to pass."""
    ours.wait("/joint_states")
    graph.wait_for(lambda: not bridge._wrench_stale(), 10.0, "the bridge's first wrench")


def wait_trajectories(graph, franka, count, what):
    graph.wait_for(lambda: len(franka.trajectories) >= count, 10.0, what)
    return franka.trajectories[count - 1]


def is_stop(msg: JointTrajectory, q=HOME) -> bool:
    point = msg.points[0]
    return (len(msg.points) == 1 and from_time(msg.header.stamp) == 0.0
            and np.allclose(point.positions, q) and not any(point.velocities)
            and not any(point.effort))


def test_state_in_with_names_mapped_and_the_emulators_interface(setup):
    graph, franka, ours = setup
    bridge = start_bridge(graph)
    franka.wrench = np.array([1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    joints = ours.wait("/joint_states")
    assert list(joints.name) == OURS
    np.testing.assert_allclose(joints.position, HOME)
    # Measured torques without the model's gravity, as the emulator publishes efforts.
    np.testing.assert_allclose(joints.effort, 0.5, atol=1e-9)
    wrench = ours.wait("/external_wrench", lambda m: m.wrench.force.x != 0.0)
    assert wrench.header.frame_id == "world"
    f, t = wrench.wrench.force, wrench.wrench.torque
    np.testing.assert_allclose([f.x, f.y, f.z, t.x, t.y, t.z], -franka.wrench)
    status = ours.wait("/robot_status", lambda m: m.external_force > 0)
    assert status.mode == RobotStatus.MODE_HOLDING and status.fault == ""
    assert status.external_force == pytest.approx(math.sqrt(14.0))
    # What the planner, MPC and estimator use of the emulator, same names and types.
    published = dict(bridge.get_publisher_names_and_types_by_node("franka_bridge", "/"))
    for topic, kind in (("/joint_states", "sensor_msgs/msg/JointState"),
                        ("/external_wrench", "geometry_msgs/msg/WrenchStamped"),
                        ("/mocap/frames", "packitin_msgs/msg/MocapFrame"),
                        ("/pump/state", "packitin_msgs/msg/PumpState"),
                        ("/robot_status", "packitin_msgs/msg/RobotStatus")):
        assert published.get(topic) == [kind], topic
    subscribed = dict(bridge.get_subscriber_names_and_types_by_node("franka_bridge", "/"))
    assert subscribed["/joint_trajectory"] == ["trajectory_msgs/msg/JointTrajectory"]
    services = dict(bridge.get_service_names_and_types_by_node("franka_bridge", "/"))
    assert services["/pump/set"] == ["packitin_msgs/srv/SetPump"]


def test_commands_are_forwarded_checked_and_stopped(setup):
    graph, franka, ours = setup
    bridge = start_bridge(graph)
    ours.robot_clock = bridge._robot_now
    wait_ready(graph, bridge, ours)
    points = plan()
    ours.send(points)
    sent = wait_trajectories(graph, franka, 1, "the forwarded plan")
    assert list(sent.joint_names) == FR3
    assert from_time(sent.header.stamp) > 0  # the plan's own start time
    for i, (point, (t, q, qd, _)) in enumerate(zip(sent.points, points, strict=True)):
        assert from_time(point.time_from_start) == pytest.approx(t)
        np.testing.assert_allclose(point.positions, q)
        # the last point at rest, as the controller's default allows
        np.testing.assert_allclose(point.velocities, qd if i < len(points) - 1 else 0.0)
        np.testing.assert_allclose(point.effort, FF, atol=1e-9)  # gravity removed
    ours.wait("/robot_status", lambda m: m.mode == RobotStatus.MODE_TRACKING)

    nan = [(t, q.copy(), qd, tau) for t, q, qd, tau in points]
    nan[2][1][3] = math.nan
    beyond_joint = [(t, q.copy(), qd, tau) for t, q, qd, tau in points]
    beyond_joint[3][1][1] = 1.9  # joint 2's limit is 1.7628
    extra = np.array([0.0] * 5 + [15.0, 0.0])  # joint 6's limit is 12 Nm
    beyond_torque = [(t, q, qd, tau + extra) for t, q, qd, tau in points]
    now = from_time(ours.wait("/joint_states").header.stamp)
    for count, (bad, stamp) in enumerate(((nan, None), (beyond_joint, None),
                                          (beyond_torque, None), (points, now - 10.0)), 2):
        ours.send(bad, stamp=stamp)
        stop = wait_trajectories(graph, franka, count, f"the stop for refusal {count - 1}")
        assert list(stop.joint_names) == FR3 and is_stop(stop), stop
    assert bridge.rejected == {"nan": 1, "limits": 1, "torque_limits": 1, "stale": 1}
    assert bridge.sent == {"plan": 1, "stop": 4}

    # A good plan goes through again; left without a successor it is stopped after the
    # command timeout, before it ends.
    ours.send(plan(n=20, velocity=0.05))  # 5 s, within the workspace
    assert not is_stop(wait_trajectories(graph, franka, 6, "the next plan")), bridge.rejected
    stop = wait_trajectories(graph, franka, 7, "the command-timeout stop")
    assert is_stop(stop, q=HOME)

    # A force beyond safety.force_limit latches a force stop until ~/clear_fault.
    franka.wrench = np.array([0.0, 0.0, -25.0, 0.0, 0.0, 0.0])
    ours.wait("/robot_status", lambda m: m.mode == RobotStatus.MODE_FORCE_STOP)
    franka.wrench = np.zeros(6)
    count = len(franka.trajectories)
    ours.send(plan())
    graph.wait_for(lambda: bridge.rejected.get("force_stop") == 1, 10.0, "the refusal")
    graph.wait_for(lambda: len(franka.trajectories) > count, 10.0, "a stop")
    assert all(is_stop(m) for m in franka.trajectories[count - 1:])
    # Cleared only once the bridge reads the force back down: a 25 N reading still queued
    # behind the clear would rightly latch it again.
    graph.wait_for(lambda: bridge._force < 1.0, 10.0, "the force back down")
    graph.call(bridge.create_client(Trigger, "/franka_bridge/clear_fault"), Trigger.Request())
    ours.wait("/robot_status", lambda m: m.mode != RobotStatus.MODE_FORCE_STOP)
    count = len(franka.trajectories)
    ours.send(plan())
    assert not is_stop(wait_trajectories(graph, franka, count + 1, "a plan after clearing"))


def _settled(graph, franka, what: str, timeout: float = 10.0) -> np.ndarray:
    """The fake arm's joints once they have stopped moving."""
    graph.wait_for(lambda: franka.controller.accepted and not np.any(franka.controller.qd)
                   and franka.controller._active is not None
                   and franka.node.get_clock().now().nanoseconds * 1e-9
                   > franka.controller.accepted[-1][1]
                   + from_time(franka.controller.accepted[-1][0].points[-1].time_from_start),
                   timeout, what)
    return franka.controller.q.copy()


@pytest.mark.parametrize("rules,send_effort", [("jazzy", True), ("humble", False)])
def test_the_controller_accepts_every_command_and_the_arm_follows_the_plan(
        in_process_graph, rules, send_effort):
    graph = in_process_graph
    franka, ours = FakeFranka(graph, rules=rules, moves=True), Graph(graph)
    bridge = start_bridge(graph, **{"commands.send_effort": send_effort,
                                    "commands.timeout": 0.5})
    ours.robot_clock = bridge._robot_now
    wait_ready(graph, bridge, ours)
    points = plan(n=9, dt=0.25, velocity=0.2)  # joint 1 on by 0.4 rad in 2 s
    ours.send(points)
    sent = wait_trajectories(graph, franka, 1, "the forwarded plan")
    assert bool(sent.points[0].effort) == send_effort
    # No successor comes: the bridge stops it after commands.timeout (unless it arrived so
    # late that it ended first, held at its last point), and the arm settles.
    q = _settled(graph, franka, "the arm at rest")
    assert franka.controller.refused == [], franka.controller.refused
    for stop in franka.trajectories[1:]:
        assert not stop.points[0].effort and not any(stop.points[-1].velocities)
    assert q[0] - HOME[0] > 0.02  # it followed the plan
    np.testing.assert_allclose(q[1:], HOME[1:], atol=1e-9)


def test_a_plan_the_controller_refuses_leaves_the_arm_and_the_stop_after_it_settles_it(
        in_process_graph):
    graph = in_process_graph
    franka = FakeFranka(graph, rules="humble", moves=True)  # refuses efforts
    ours = Graph(graph)
    bridge = start_bridge(graph)  # sends them (commands.send_effort: true)
    ours.robot_clock = bridge._robot_now
    wait_ready(graph, bridge, ours)
    ours.send(plan())
    wait_trajectories(graph, franka, 1, "the forwarded plan")
    graph.wait_for(lambda: franka.controller.refused, 5.0, "the controller's refusal")
    assert "effort" in franka.controller.refused[0] and not franka.controller.accepted
    bad = plan()
    bad[1][1][0] = math.nan  # refused by the bridge, which stops the robot
    ours.send(bad)
    stop = wait_trajectories(graph, franka, 2, "the bridge's stop")
    assert is_stop(stop)
    q = _settled(graph, franka, "the arm at rest after the stop")
    assert len(franka.controller.refused) == 1 and len(franka.controller.accepted) == 1
    np.testing.assert_allclose(q, HOME, atol=1e-9)


def test_without_a_fresh_wrench_a_running_plan_is_stopped_and_plans_are_refused(setup):
    """The force limit is only as good as the wrench it reads: a stopped stream must not freeze
    the last force while the arm pushes on."""
    graph, franka, ours = setup
    bridge = start_bridge(graph, **{"commands.timeout": 5.0})
    ours.robot_clock = bridge._robot_now
    ours.wait("/joint_states")
    ours.send(plan(n=20, velocity=0.05))
    assert not is_stop(wait_trajectories(graph, franka, 1, "the plan"))
    franka.send_wrench = False
    stop = wait_trajectories(graph, franka, 2, "the watchdog's stop")
    assert is_stop(stop)
    status = ours.wait("/robot_status", lambda m: m.mode == RobotStatus.MODE_ERROR)
    assert "external wrench" in status.fault
    ours.send(plan())
    graph.wait_for(lambda: bridge.rejected.get("stale_wrench") == 1, 10.0, "the refusal")
    franka.send_wrench = True
    ours.wait("/robot_status", lambda m: m.mode != RobotStatus.MODE_ERROR)
    count = len(franka.trajectories)
    ours.send(plan())
    assert not is_stop(wait_trajectories(graph, franka, count + 1, "a plan once it is back"))


def test_mocap_bodies_go_invalid_when_their_poses_stop(setup):
    graph, franka, ours = setup
    start_bridge(graph, **{"mocap.timeout": 0.1})
    franka.poses = {"tuna_can": ((0.58, 0.0, 0.03), UNIT), "soup_can": ((0.5, 0.09, 0.04), UNIT)}

    def valid(msg):
        return {b.name: b.valid for b in msg.bodies}

    frame = ours.wait("/mocap/frames", lambda m: all(valid(m).values()))
    assert frame.header.frame_id == "world"
    tuna = next(b for b in frame.bodies if b.name == "tuna_can")
    assert (tuna.pose.position.x, tuna.pose.position.z) == pytest.approx((0.58, 0.03))
    del franka.poses["tuna_can"]
    # A stall of the test's executor beyond mocap.timeout (seen under CI load) rightly marks
    # every body invalid for a frame: wait for the tuna can gone and the soup can still seen.
    frame = ours.wait("/mocap/frames", lambda m: not valid(m)["tuna_can"]
                      and valid(m)["soup_can"])
    tuna = next(b for b in frame.bodies if b.name == "tuna_can")
    assert tuna.pose.position.x == pytest.approx(0.58)  # the last pose, marked invalid


def test_pump_commands_reach_the_backend_and_errors_show_in_the_state(setup):
    graph, franka, ours = setup
    start_bridge(graph)
    answer = graph.call(ours.pump, SetPump.Request(command=SetPump.Request.COMMAND_VACUUM))
    assert answer.success and franka.pump_calls == ["vacuum"]
    assert answer.state.state == PumpState.STATE_HOLDING
    ours.wait("/pump/state", lambda m: m.state == PumpState.STATE_HOLDING
              and m.attached_object == "passata")
    answer = graph.call(ours.pump, SetPump.Request(command=SetPump.Request.COMMAND_DROP_OFF))
    assert answer.success and franka.pump_calls[-1] == "dropoff"
    franka.vacuum_ok = False
    answer = graph.call(ours.pump, SetPump.Request(command=SetPump.Request.COMMAND_VACUUM))
    assert not answer.success and "no part" in answer.message
    state = ours.wait("/pump/state", lambda m: m.state == PumpState.STATE_ERROR)
    assert "no part" in state.error
    answer = graph.call(ours.pump, SetPump.Request(command=SetPump.Request.COMMAND_VACUUM,
                                                   object_name="tuna_can"))
    assert not answer.success and len(franka.pump_calls) == 3  # refused before the backend


def test_dry_run_sends_nothing(setup):
    graph, franka, ours = setup
    bridge = start_bridge(graph, dry_run=True)
    ours.robot_clock = bridge._robot_now
    wait_ready(graph, bridge, ours)
    ours.send(plan())
    bad = [(t, q, qd, tau + 100.0) for t, q, qd, tau in plan()]
    ours.send(bad)
    graph.wait_for(lambda: bridge.would_send == {"plan": 1, "stop": 1}, 10.0,
                   "the dry run's plan and stop")
    answer = graph.call(ours.pump, SetPump.Request(command=SetPump.Request.COMMAND_VACUUM))
    assert not answer.success and answer.message.startswith("dry run")
    time.sleep(0.3)
    assert franka.trajectories == [] and franka.pump_calls == []
    assert bridge.sent == {"plan": 0, "stop": 0}


def test_mocap_through_the_container_and_the_scene_file(setup, tmp_path):
    graph, franka, ours = setup
    scene = standing_scene({"tuna_can": (0.6, 0.05)}, scene_id="bridge_scene")
    path = scene.save(tmp_path / "scene.yaml")
    start_bridge(graph, **{"scene_file": str(path), "mocap.container_body": "crate",
                           "pose_topics.bodies": ["crate", "tuna_can"],
                           "pump.held_object": ""})
    received = []
    ours.node.create_subscription(SceneDescription, "/scene", received.append, LATCHED)
    graph.wait_for(lambda: received, 10.0, "the latched scene")
    assert received[0].scene_id == "bridge_scene"
    # The cameras' frame is turned and shifted against the robot's; the crate's pose in the
    # world comes from the scene, so the can lands where it stands relative to the crate.
    world_from_mocap = Transform.from_list([2.0, -1.0, 0.3, *YAW_90]).inverse()
    crate = world_from_mocap * Transform.from_list([*scene.container.pos, *UNIT])
    tuna_world = Transform.from_list([0.6, 0.05, 0.04, *UNIT])
    tuna = world_from_mocap * tuna_world
    franka.poses = {"crate": (crate.pos, crate.quat), "tuna_can": (tuna.pos, tuna.quat)}
    frame = ours.wait("/mocap/frames", lambda m: m.bodies[0].valid)
    assert [b.name for b in frame.bodies] == ["tuna_can"]  # the crate is not an object
    p = frame.bodies[0].pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], tuna_world.pos, atol=1e-9)
    # The held object's name came from the scene.
    answer = graph.call(ours.pump, SetPump.Request(command=SetPump.Request.COMMAND_VACUUM))
    assert answer.state.attached_object == scene.object_to_pack


def test_bad_input_is_dropped_and_the_node_keeps_working(setup):
    graph, franka, ours = setup
    bridge = start_bridge(graph)
    ours.robot_clock = bridge._robot_now
    ours.wait("/joint_states")
    n = ours.node
    joints = n.create_publisher(JointState, "/franka/joint_states", 10)
    pose = n.create_publisher(PoseStamped, "/tuna_can/pose", 10)
    graph.wait_for(lambda: joints.get_subscription_count() and pose.get_subscription_count(),
                   10.0, "the bridge to subscribe")  # else the first messages may be lost
    bad_pose = PoseStamped()
    bad_pose.pose.orientation.w = 0.5

    def publish_bad_sensor_input():
        joints.publish(JointState(name=FR3[:6], position=[0.0] * 6))
        joints.publish(JointState(name=FR3, position=[math.nan] * 7))
        pose.publish(bad_pose)

    ragged = JointTrajectory(joint_names=OURS, points=[JointTrajectoryPoint(
        positions=[0.0] * 3, time_from_start=Duration())])
    graph.wait_for(lambda: ours.pub_trajectory.get_subscription_count() > 0, 10.0,
                   "the bridge to subscribe to /joint_trajectory")
    ours.pub_trajectory.publish(ragged)
    # The bridge takes sensor topics best effort, beside the fake robot's 100 Hz stream: a
    # single bad sample may be lost, so it is sent again until dropped.
    next_send = [0.0]

    def all_dropped():
        if time.monotonic() >= next_send[0]:
            publish_bad_sensor_input()
            next_send[0] = time.monotonic() + 0.5
        return {"joint_names", "joint_nan", "quaternion_norm"} <= set(bridge.dropped) \
            and bridge.rejected.get("trajectory") == 1
    graph.wait_for(all_dropped, 30.0, "the drops")
    # The refusal stops the arm; that stop reaches the Franka side asynchronously, so wait
    # for it before counting, or it is taken for the answer to the good plan below.
    graph.wait_for(lambda: any(is_stop(t) for t in franka.trajectories), 10.0,
                   "the stop after the refusal")
    count = len(franka.trajectories)
    ours.send(plan())
    assert not is_stop(wait_trajectories(graph, franka, count + 1, "a good plan after"))


def test_started_without_parameters_the_bridge_is_a_dry_run_with_a_force_limit(in_process_graph):
    """A real arm moves on what it sends: the node's own defaults are the safe ones."""
    node = in_process_graph.add(FrankaBridgeNode(context=in_process_graph.context))
    assert node.dry_run and node.params["force_limit"] == 30.0


def test_the_yaml_file_configures_a_dry_run_and_loops_are_refused(in_process_graph):
    node = in_process_graph.add(FrankaBridgeNode(
        context=in_process_graph.context, cli_args=["--ros-args", "--params-file", BRIDGE_YAML]))
    assert node.dry_run and node.names.franka[0] == "panda_joint1"
    assert node.relay.container_body == "crate" and "passata" in node.relay.bodies
    assert node.params["force_limit"] == 30.0
    with pytest.raises(ValueError, match="resolves to our own /joint_states"):
        FrankaBridgeNode(context=in_process_graph.context, parameter_overrides=[
            Parameter("franka.joint_states", value="joint_states")])
    with pytest.raises(ValueError, match="prefix"):
        FrankaBridgeNode(context=in_process_graph.context, parameter_overrides=[
            Parameter("joint_prefix", value="fr3")])


def test_the_estimator_runs_unchanged_on_the_bridge(setup, tmp_path):
    graph, franka, ours = setup
    scene = standing_scene({"tuna_can": (0.6, 0.05)}, scene_id="bridge_scene")
    start_bridge(graph, **{"scene_file": str(scene.save(tmp_path / "scene.yaml")),
                           "pose_topics.bodies": ["tuna_can"]})
    estimator = graph.add(EstimatorNode(context=graph.context))
    tuna = (np.array([0.601, 0.049, 0.04]), np.array(UNIT))
    franka.poses = {"tuna_can": tuna}
    estimates = []
    ours.node.create_subscription(ObjectStateArray, "/estimator/objects", estimates.append, 10)
    graph.wait_for(lambda: estimates and any(
        o.name == "tuna_can" and o.source == ObjectState.SOURCE_OBSERVED
        for o in estimates[-1].objects), 20.0, "an observed tuna can")
    state = next(o for o in estimates[-1].objects if o.name == "tuna_can")
    p = state.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], tuna[0], atol=1e-6)
    assert estimator.dropped.get("joint_names", 0) == 0


def test_the_joint_limits_are_the_datasheet_of_the_robot_type_unless_given(in_process_graph):
    from packitin_franka_bridge.commands import FR3_DATASHEET

    graph = in_process_graph
    fr3 = start_bridge(graph)  # joint_prefix fr3_
    np.testing.assert_allclose(fr3.limits.lower, FR3_DATASHEET[0])
    np.testing.assert_allclose(fr3.limits.velocity, FR3_DATASHEET[2])
    assert fr3.limits.upper[5] > panda.JOINT_UPPER[5]  # the FR3's joint 6 reaches further
    panda_bridge = graph.add(FrankaBridgeNode(context=graph.context, parameter_overrides=[
        Parameter("joint_prefix", value="panda_"),
        Parameter("limits.velocity", value=[1.0] * 7)]))
    np.testing.assert_allclose(panda_bridge.limits.lower, panda.JOINT_LOWER)
    np.testing.assert_allclose(panda_bridge.limits.velocity, 1.0)  # given: taken
