"""The estimator node over real DDS: measured when seen, predicted when hidden, bad input
logged and dropped, scenes rebuilt; and with the real simulator pushing a hidden can."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import Log
from rclpy._rclpy_pybind11 import RCLError
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

import ros_isolation
from packitin_core import panda
from packitin_core.messages import scene_description
from packitin_core.ros_util import LATCHED, set_pose, to_time
from packitin_core.world import World, WorldOptions
from packitin_estimator.estimator_node import EstimatorNode
from packitin_estimator.physics_estimator import EstimatorConfig
from packitin_msgs.msg import (
    MocapBody,
    MocapFrame,
    ObjectState,
    ObjectStateArray,
    PumpState,
    SceneDescription,
)
from packitin_sim.hardware_node import HardwareNode
from packitin_sim.pushing_episodes import joint_trajectory, standing_scene

NAMES = list(panda.JOINT_NAMES)
ESTIMATOR_EXE = str(Path(sys.executable).parent / "packitin_estimator")
ESTIMATOR_YAML = str(Path(__file__).resolve().parent.parent
                     / "packitin_estimator/config/estimator.yaml")
TUNA, SOUP, HELD = "tuna_can", "soup_can", "passata"
UNIT = np.array([1.0, 0.0, 0.0, 0.0])


def two_cans(tuna=(0.58, 0.0), soup=(0.50, 0.09), scene_id="two_cans"):
    return standing_scene({TUNA: tuna, SOUP: soup}, scene_id=scene_id)


class Feeder:
    """The test's side: publishes scene, joint states, mocap frames and poses; collects the
    estimates and the estimator's log lines."""

    def __init__(self, graph, pose_bodies=()):
        self.graph = graph
        self.node = graph.create_node("feeder")
        n = self.node
        self.pub_scene = n.create_publisher(SceneDescription, "/scene", LATCHED)
        self.pub_joints = n.create_publisher(JointState, "/joint_states", 10)
        self.pub_frames = n.create_publisher(MocapFrame, "/mocap/frames", 10)
        self.pub_poses = {b: n.create_publisher(PoseStamped, f"/{b}/pose", 10)
                          for b in pose_bodies}
        self.estimates: list[ObjectStateArray] = []
        self.logs: list[Log] = []
        n.create_subscription(ObjectStateArray, "/estimator/objects", self.estimates.append, 50)
        n.create_subscription(Log, "/rosout", self._on_log, 100)
        self.frame_number = 0

    def _on_log(self, msg: Log) -> None:
        if msg.name.startswith("estimator"):
            self.logs.append(msg)

    def scene(self, scene) -> None:
        msg = scene_description(scene)
        msg.header.frame_id = "world"
        self.pub_scene.publish(msg)

    def joint_state(self, t, q=panda.HOME_QPOS, names=NAMES, velocity=True) -> None:
        msg = JointState(name=list(names), position=[float(v) for v in q])
        if velocity:
            msg.velocity = [0.0] * len(names)
        msg.header.stamp = to_time(t)
        self.pub_joints.publish(msg)

    def frame(self, t, bodies: dict) -> None:
        """bodies: name -> (pos, quat) for a valid body, or None for an invalid one."""
        self.frame_number += 1
        msg = MocapFrame(frame_number=self.frame_number)
        msg.header.stamp = to_time(t)
        msg.header.frame_id = "world"
        for name, pose in bodies.items():
            body = MocapBody(name=name, valid=pose is not None)
            if pose is not None:
                set_pose(body.pose, *pose)
            msg.bodies.append(body)
        self.pub_frames.publish(msg)

    def pose(self, t, body, pos, quat=UNIT) -> None:
        msg = PoseStamped()
        msg.header.stamp = to_time(t)
        msg.header.frame_id = "world"
        set_pose(msg.pose, pos, quat)
        self.pub_poses[body].publish(msg)

    def latest(self, stamp=None, then: int = 0, seen: str | None = None
               ) -> dict[str, ObjectState]:
        """The latest estimate (stamped `stamp`, if given) by object name, waiting for it, and
        then for `then` more estimates. Joint states and frames of one stamp come on separate
        topics: on a busy machine the estimates at a stamp may predate that stamp's frames for
        a while, so `seen` names a body whose estimate must have been measured at `stamp`
        (its frame has been taken in)."""
        def ready():
            if not self.estimates:
                return False
            last = self.estimates[-1]
            if stamp is not None and _stamp(last) < stamp - 1e-6:
                return False
            return seen is None or _measured_then(last, seen)
        self.graph.wait_for(ready, 20.0, f"an estimate stamped {stamp}"
                            + (f" with {seen} measured then" if seen else ""))
        count = len(self.estimates)
        self.graph.wait_for(lambda: len(self.estimates) >= count + then, 20.0,
                            f"{then} more estimates")
        return {o.name: o for o in self.estimates[-1].objects}

    def warnings(self, text: str) -> list[Log]:
        return [m for m in self.logs if m.level >= Log.WARN and text in m.msg]


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _measured_then(msg, name: str) -> bool:
    """Whether this estimate's `name` was measured at the estimate's own stamp."""
    return any(o.name == name and o.time_since_seen < 1e-6 for o in msg.objects)


def _pos(state: ObjectState) -> np.ndarray:
    p = state.pose.position
    return np.array([p.x, p.y, p.z])


def start_estimator(graph, *overrides):
    return graph.add(EstimatorNode(context=graph.context,
                                   parameter_overrides=[Parameter(k, value=v)
                                                        for k, v in overrides]))


@pytest.fixture
def fed(in_process_graph):
    """An estimator on a two-can scene, fed by hand at 120 Hz from t = 1 s."""
    node = start_estimator(in_process_graph, ("pose_topics.bodies", [SOUP]),
                           ("lost_timeout", 0.05))
    feeder = Feeder(in_process_graph, pose_bodies=[SOUP])
    scene = two_cans()
    feeder.scene(scene)
    in_process_graph.wait_for(lambda: node.estimator is not None, 20.0, "the scene")
    return node, feeder, scene


def measured_poses(scene, offset=0.002):
    """Poses near the scene's (offset so they are visibly the measurements, not the scene)."""
    poses = {p.name: (np.asarray(p.pos) + [offset, -offset, 0.0], np.asarray(p.quat))
             for p in scene.placed_objects}
    poses[HELD] = (np.array([0.5, 0.0, 0.30]), np.array([0.0, 1.0, 0.0, 0.0]))
    return poses


def stream(feeder, t0, seconds, bodies, rate=120.0):
    """Joint states and frames of these bodies for `seconds` of stamps, paced at `rate`."""
    t = t0
    for _ in range(int(round(seconds * rate))):
        t += 1.0 / rate
        feeder.joint_state(t)
        feeder.frame(t, bodies)
        time.sleep(1.0 / rate)
    return t


def test_with_every_body_visible_the_estimates_are_the_measurements(fed):
    node, feeder, scene = fed
    poses = measured_poses(scene)
    t = stream(feeder, 1.0, 0.3, poses)
    estimate = feeder.latest(stamp=t, seen=HELD)
    assert set(estimate) == {TUNA, SOUP, HELD}
    for name, (pos, quat) in poses.items():
        state = estimate[name]
        assert state.source == ObjectState.SOURCE_OBSERVED, name
        np.testing.assert_array_equal(_pos(state), pos)
        o = state.pose.orientation
        np.testing.assert_allclose([o.w, o.x, o.y, o.z], quat, atol=1e-12)
        assert state.time_since_seen == pytest.approx(0.0, abs=1e-6)
    assert estimate[TUNA].twist.linear.x == pytest.approx(0.0, abs=1e-9)
    assert feeder.estimates[-1].header.frame_id == "world"


def test_a_body_lost_for_longer_than_the_timeout_is_predicted(fed):
    node, feeder, scene = fed
    poses = measured_poses(scene)
    t = stream(feeder, 1.0, 0.2, poses)
    t_seen = t
    # The tuna can drops out of the frames (a driver that goes silent), the soup can comes
    # only as a PoseStamped (natnet style) and then stops too.
    partial = {SOUP: poses[SOUP], HELD: poses[HELD]}
    for k in range(1, 16):
        t = t_seen + k / 120.0
        feeder.joint_state(t)
        feeder.frame(t, {HELD: poses[HELD]})
        if k <= 3:
            feeder.pose(t, SOUP, *partial[SOUP])
        time.sleep(1 / 120)
    estimate = feeder.latest(stamp=t, seen=HELD)
    # Time since seen counts from the last sighting taken in; frames are best effort, so on a
    # loaded host the last one or two may be lost (up to 3 frames earlier is allowed).
    def since_last_sighting(state, seconds):
        return seconds - 1e-6 <= state.time_since_seen <= seconds + 3 / 120 + 1e-6
    assert estimate[TUNA].source == ObjectState.SOURCE_PREDICTED
    assert since_last_sighting(estimate[TUNA], t - t_seen), estimate[TUNA].time_since_seen
    assert estimate[TUNA].time_since_seen > node.params["lost_timeout"]
    assert estimate[SOUP].source == ObjectState.SOURCE_PREDICTED
    assert since_last_sighting(estimate[SOUP], 12 / 120), estimate[SOUP].time_since_seen
    assert estimate[HELD].source == ObjectState.SOURCE_OBSERVED
    # Nothing touches the hidden cans: they stay where they were last seen.
    np.testing.assert_allclose(_pos(estimate[TUNA]), poses[TUNA][0], atol=1e-3)
    # A body that comes back is observed again at once.
    t = stream(feeder, t, 0.05, poses)
    assert feeder.latest(stamp=t, seen=HELD)[TUNA].source == ObjectState.SOURCE_OBSERVED


BAD_INPUTS = {
    "pose_nan": lambda f, t, p: f.frame(t, {**p, TUNA: ([0.58, math.nan, 0.03], UNIT)}),
    "quaternion_norm": lambda f, t, p: f.frame(t, {**p, TUNA: (p[TUNA][0], 0.7 * UNIT)}),
    "unknown_body": lambda f, t, p: f.frame(t, {**p, "robot_base": ([0, 0, 0], UNIT)}),
    "mocap_out_of_order": lambda f, t, p: f.frame(t - 0.1, {TUNA: ([0.6, 0.0, 0.03], UNIT)}),
    "joint_out_of_order": lambda f, t, p: f.joint_state(t - 0.1),
    "joint_names_missing": lambda f, t, p: f.joint_state(t, panda.HOME_QPOS[:6], NAMES[:6]),
    "joint_names_extra": lambda f, t, p: f.joint_state(
        t, [*panda.HOME_QPOS, 0.04], [*NAMES, "panda_finger_joint1"]),
    "joint_size": lambda f, t, p: f.joint_state(t, panda.HOME_QPOS[:6]),
}
REASON = {"joint_names_missing": "joint_names", "joint_names_extra": "joint_names"}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_logged_rate_limited_and_dropped_and_estimates_continue(fed, case):
    node, feeder, scene = fed
    poses = measured_poses(scene)
    t = stream(feeder, 1.0, 0.15, poses)
    reason = REASON.get(case, case)
    began = time.monotonic()
    for _ in range(20):  # a burst of bad input between good frames
        t += 1 / 120
        BAD_INPUTS[case](feeder, t, poses)
        time.sleep(0.005)
        feeder.joint_state(t)
        feeder.frame(t, poses)
        time.sleep(0.005)
    # Sensor topics are best effort: on a busy machine a few messages may never arrive.
    feeder.graph.wait_for(lambda: node.dropped.get(reason, 0) >= 5, 10.0,
                          f"the estimator to drop {reason}")
    t = stream(feeder, t, 0.1, poses)
    estimate = feeder.latest(stamp=t, seen=HELD)
    for name, (pos, _) in poses.items():  # the good bodies are measured, the bad ones dropped
        assert estimate[name].source == ObjectState.SOURCE_OBSERVED
        np.testing.assert_array_equal(_pos(estimate[name]), pos)
    feeder.graph.wait_for(lambda: feeder.warnings("dropped"), 10.0, "a warning")
    elapsed = time.monotonic() - began
    warnings = feeder.warnings("dropped")
    # Rate-limited: one warning per log_throttle (2 s) however many were dropped.
    assert 1 <= len(warnings) <= 1 + elapsed / node.params["log_throttle"], \
        [w.msg for w in warnings]
    assert len(warnings) < node.dropped[reason]
    assert all(w.name == f"estimator.{reason}" for w in warnings)


def test_a_new_scene_rebuilds_the_model_and_a_time_jump_back_restarts(fed):
    node, feeder, scene = fed
    t = stream(feeder, 10.0, 0.1, measured_poses(scene))
    first = node.estimator
    other = standing_scene({"tea_box": (0.55, -0.05)}, scene_id="one_box")
    feeder.scene(other)
    feeder.graph.wait_for(lambda: node.estimator is not first, 10.0, "a rebuild")
    assert node.estimator.names == ["tea_box", HELD]
    t = stream(feeder, t, 0.1, measured_poses(other))
    assert set(feeder.latest(stamp=t)) == {"tea_box", HELD}
    # The inputs' clock restarts (a simulator reset, a looped bag): the estimate restarts.
    rebuilt = node.estimator
    t = stream(feeder, 0.5, 0.1, measured_poses(other))
    feeder.graph.wait_for(lambda: node.estimator is not rebuilt, 10.0, "a restart")
    # Estimates stamped 10 s and more come before the new clock's (a busy node takes in the
    # backlog first): wait for the new clock's last stamp, its frame taken in.
    def restarted_and_caught_up():
        last = feeder.estimates[-1] if feeder.estimates else None
        return last is not None and abs(_stamp(last) - t) < 1e-6 and _measured_then(last, HELD)
    feeder.graph.wait_for(restarted_and_caught_up, 20.0, f"an estimate stamped {t:.3f} s")
    assert feeder.latest()["tea_box"].source == ObjectState.SOURCE_OBSERVED
    assert feeder.warnings("time jumped back")


def test_with_the_sim_clock_stopped_the_latest_inputs_are_still_estimated(in_process_graph):
    """A paused or lockstep simulator stops /clock, and the sim-time publishing timer with it;
    the inputs of the moment it waits at are still published (on the wall clock)."""
    graph = in_process_graph
    node = start_estimator(graph, ("use_sim_time", True))
    feeder = Feeder(graph)
    clock = feeder.node.create_publisher(Clock, "/clock", 10)
    scene = two_cans()
    feeder.scene(scene)
    graph.wait_for(lambda: node.estimator is not None, 20.0, "the scene")
    def clock_at_two_seconds():  # /clock stands at 2 s (sent until the node has it)
        clock.publish(Clock(clock=to_time(2.0)))
        return node.get_clock().now().nanoseconds >= 2_000_000_000
    graph.wait_for(clock_at_two_seconds, 20.0, "the node's clock at 2 s")
    poses = measured_poses(scene)
    t = stream(feeder, 1.9, 0.1, poses)
    estimate = feeder.latest(stamp=t, seen=HELD)
    assert estimate[TUNA].source == ObjectState.SOURCE_OBSERVED
    # A stamp's frame can come after its joint state, which was already published: the frame
    # is still taken in, though it brings no newer stamp.
    t += 0.01
    feeder.joint_state(t)
    feeder.latest(stamp=t)
    feeder.frame(t, poses)
    feeder.latest(stamp=t, seen=HELD)
    count = len(feeder.estimates)
    time.sleep(0.3)  # nothing new: nothing more published
    assert len(feeder.estimates) == count


def test_a_released_held_object_is_estimated_from_the_mocap_alone(fed):
    node, feeder, scene = fed
    pump = feeder.node.create_publisher(PumpState, "/pump/state", 10)
    poses = measured_poses(scene)
    t = stream(feeder, 1.0, 0.1, poses)
    pump.publish(PumpState(state=PumpState.STATE_DETACHED))
    feeder.graph.wait_for(lambda: not node.estimator.held_attached, 10.0, "the release")
    # Dropped where the mocap last saw it, then hidden: its last measurement, predicted.
    t = stream(feeder, t, 0.2, {**poses, HELD: None})
    held = feeder.latest(stamp=t)[HELD]
    assert held.source == ObjectState.SOURCE_PREDICTED
    np.testing.assert_array_equal(_pos(held), poses[HELD][0])
    pump.publish(PumpState(state=PumpState.STATE_HOLDING, attached_object=HELD))
    feeder.graph.wait_for(lambda: node.estimator.held_attached, 10.0, "the grip")


# ---- with the simulator ------------------------------------------------------------------
class Relay:
    """Forwards the simulator's mocap frames (remapped to /mocap/raw) to /mocap/frames with
    the tuna can lost after `hide_after` s of sim time: occlusion we control exactly."""

    def __init__(self, graph, hide_after: float):
        self.node = graph.create_node("relay")
        self.pub = self.node.create_publisher(MocapFrame, "/mocap/frames", 10)
        self.hide_after = hide_after
        self.last_seen = None
        self.truth = None
        self.node.create_subscription(MocapFrame, "/mocap/raw", self._on_frame, 10)
        self.node.create_subscription(ObjectStateArray, "/ground_truth/objects",
                                      lambda m: setattr(self, "truth", m), 10)

    def _on_frame(self, msg: MocapFrame) -> None:
        hide = _stamp(msg) > self.hide_after
        for body in msg.bodies:
            if body.name == TUNA:
                if hide:
                    body.valid = False
                elif body.valid:
                    self.last_seen = _pos(body)
        if self.node.context.ok():  # not while the test's context shuts down
            try:
                self.pub.publish(msg)
            except RCLError:
                pass


def test_with_the_simulator_a_hidden_can_pushed_by_the_robot_is_tracked(in_process_graph,
                                                                        tmp_path):
    graph = in_process_graph
    scene = two_cans()
    scene_file = scene.save(tmp_path / "two_cans.yaml")
    graph.add(HardwareNode(context=graph.context,
                           parameter_overrides=[Parameter("scene_file", value=str(scene_file)),
                                                Parameter("controller.command_timeout",
                                                          value=10.0)],
                           cli_args=["--ros-args", "-r", "/mocap/frames:=/mocap/raw"]))
    # In one process with the 1 kHz simulator, frames can arrive tens of ms behind the joint
    # states: a generous timeout keeps the visible soup can observed.
    estimator = start_estimator(graph, ("use_sim_time", True), ("lost_timeout", 0.3))
    relay = Relay(graph, hide_after=1.0)
    feeder = Feeder(graph)
    graph.wait_for(lambda: estimator.estimator is not None and relay.truth is not None, 30.0,
                   "the estimator's model and the ground truth")
    # Lower the carton beside the tuna can and push it 4 cm along +x (1.5 s approach first).
    z_low = 0.01 + 0.01 + scene.object_to_pack_spec.height
    path = [(0.0, np.array([0.49, 0.0, 0.30])), (1.0, np.array([0.49, 0.0, z_low])),
            (3.0, np.array([0.55, 0.0, z_low])), (3.5, np.array([0.55, 0.0, 0.30]))]
    points = joint_trajectory(World(scene, WorldOptions()), path)
    command = JointTrajectory(joint_names=NAMES)
    for point in points:
        t = point["time"]
        command.points.append(JointTrajectoryPoint(
            positions=point["positions"], velocities=point["velocities"],
            time_from_start=Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9)))))
    graph.wait_for(lambda: relay.last_seen is not None, 10.0, "a sighting of the can")
    start = _stamp(relay.truth)
    relay.hide_after = start + 0.5
    node = feeder.node
    node.create_publisher(JointTrajectory, "/joint_trajectory", 10).publish(command)
    end = start + points[-1]["time"] + 0.5
    graph.wait_for(lambda: relay.truth is not None and _stamp(relay.truth) > end, 60.0,
                   "the end of the push")
    truth = {o.name: _pos(o) for o in relay.truth.objects}
    estimate = feeder.latest(stamp=end)
    moved = np.linalg.norm(truth[TUNA] - np.asarray(scene.placed(TUNA).pos))
    assert moved > 0.025, f"the push moved the can only {moved:.3f} m"
    assert estimate[TUNA].source == ObjectState.SOURCE_PREDICTED
    assert estimate[TUNA].time_since_seen > 2.0
    error = np.linalg.norm(_pos(estimate[TUNA]) - truth[TUNA])
    hold_error = np.linalg.norm(relay.last_seen - truth[TUNA])
    assert error < 0.005 and hold_error > 0.025, (error, hold_error)
    # The soup can stays in view: observed, once its frames catch up with the joint states
    # (0.4 s behind them on a loaded host).
    graph.wait_for(lambda: any(o.name == SOUP and o.source == ObjectState.SOURCE_OBSERVED
                               for o in feeder.estimates[-1].objects), 20.0,
                   "the visible soup can observed")


def test_the_defaults_are_the_core_config_and_the_yaml(in_process_graph):
    node = start_estimator(in_process_graph)
    assert node.config == EstimatorConfig()
    with open(ESTIMATOR_YAML) as f:
        yaml_params = yaml.safe_load(f)["estimator"]["ros__parameters"]

    def flat(tree, prefix=""):
        for key, value in tree.items():
            if isinstance(value, dict):
                yield from flat(value, f"{prefix}{key}.")
            else:
                yield f"{prefix}{key}", value

    for name, value in flat(yaml_params):
        if name == "pose_topics.bodies":  # declared by type only: unset means none
            assert value == [""] and node.params["pose_bodies"] == []
            continue
        default = node.get_parameter(name).value
        assert value == (list(default) if isinstance(default, (list, tuple)) else default), name


# ---- as its own process ------------------------------------------------------------------


def test_the_console_script_runs_with_the_yaml_parameters(process_graph):
    process_graph.start("estimator", [ESTIMATOR_EXE, "--ros-args", "--params-file",
                                      ESTIMATOR_YAML, "-p", "use_sim_time:=false"])
    feeder = Feeder(process_graph.local)
    scene = two_cans()
    feeder.scene(scene)
    poses = measured_poses(scene)
    deadline = time.monotonic() + 30.0
    t = 1.0
    while not feeder.estimates and time.monotonic() < deadline:
        t = stream(feeder, t, 0.1, poses)
    estimate = feeder.latest(stamp=t, seen=HELD)
    assert estimate[TUNA].source == ObjectState.SOURCE_OBSERVED


def test_a_bad_parameter_stops_the_node_with_one_readable_line():
    result = subprocess.run([ESTIMATOR_EXE, "--ros-args", "-p", "rate:=0.0"],
                            capture_output=True, text=True, timeout=60,
                            env=ros_isolation.isolated_ros_env())
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 1 and "rate" in lines[0], result.stdout
