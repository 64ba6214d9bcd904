"""The MuJoCo hardware node over real DDS: state out, commands in, services, bad input."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

import ros_isolation
from packitin_core import panda
from packitin_core.ros_util import to_time
from packitin_msgs.msg import MocapFrame, ObjectStateArray, PumpState, RobotStatus, SceneDescription
from packitin_msgs.srv import RenderImage, ResetScene, SetPump, SetSpeedFactor, StepSimulation
from packitin_sim.hardware_node import HardwareNode

NAMES = list(panda.JOINT_NAMES)


class Probe:
    """Latest message of each hardware topic, and clients of its services."""

    def __init__(self, graph):
        self.graph = graph
        self.node = graph.create_node("probe")
        self.latest = {}
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for topic, kind, qos in (("/joint_states", JointState, 10), ("/clock", Clock, 10),
                                 ("/mocap/frames", MocapFrame, 10),
                                 ("/ground_truth/objects", ObjectStateArray, 10),
                                 ("/pump/state", PumpState, 10),
                                 ("/robot_status", RobotStatus, 10),
                                 ("/scene", SceneDescription, latched)):
            self.node.create_subscription(kind, topic, self._store(topic), qos)
        self.trajectory = self.node.create_publisher(JointTrajectory, "/joint_trajectory", 10)

    def _store(self, topic):
        return lambda msg: self.latest.__setitem__(topic, msg)

    def wait(self, topic, predicate=lambda m: True, timeout=20.0):
        self.graph.wait_for(lambda: topic in self.latest and predicate(self.latest[topic]),
                            timeout, f"a message on {topic}")
        return self.latest[topic]

    def q(self) -> np.ndarray:
        return np.array(self.wait("/joint_states").position)

    def sim_time(self) -> float:
        stamp = self.wait("/clock").clock
        return stamp.sec + stamp.nanosec * 1e-9

    def call(self, kind, name, request, timeout=20.0):
        client = self.node.create_client(kind, name)
        return self.graph.call(client, request, timeout=timeout)

    def send(self, names, positions_list, times, stamp_now=True, stamp=0.0):
        msg = JointTrajectory(joint_names=list(names))
        msg.header.stamp = to_time(stamp)
        for positions, t in zip(positions_list, times, strict=True):
            msg.points.append(JointTrajectoryPoint(
                positions=[float(v) for v in positions],
                time_from_start=Duration(sec=int(t), nanosec=int((t % 1) * 1e9))))
        self.trajectory.publish(msg)


@pytest.fixture
def hardware(in_process_graph, tmp_path):
    node = in_process_graph.add(HardwareNode(
        context=in_process_graph.context,
        parameter_overrides=[Parameter("scene_seed", value=3),
                             Parameter("controller.command_timeout", value=5.0),
                             Parameter("render.output_dir", value=str(tmp_path))]))
    probe = Probe(in_process_graph)
    probe.wait("/joint_states")
    return node, probe


def test_publishes_state_with_franka_names_and_sim_time(hardware):
    node, probe = hardware
    joints = probe.wait("/joint_states")
    assert list(joints.name) == NAMES
    np.testing.assert_allclose(joints.position, panda.HOME_QPOS, atol=1e-3)
    t0 = probe.sim_time()
    probe.wait("/clock", lambda m: m.clock.sec + m.clock.nanosec * 1e-9 > t0 + 0.2)
    frame = probe.wait("/mocap/frames")
    assert {b.name for b in frame.bodies} == {*node.world.object_names, "passata"}
    truth = probe.wait("/ground_truth/objects")
    assert len(truth.objects) == len(frame.bodies)
    scene = probe.wait("/scene")
    assert scene.seed == 3 and len(scene.objects) == len(node.world.object_names)
    assert probe.wait("/pump/state").state == PumpState.STATE_HOLDING


def test_tracks_a_trajectory(hardware):
    _, probe = hardware
    target = panda.HOME_QPOS + np.array([0.2, 0.1, 0.0, 0.1, 0.0, -0.1, 0.3])
    probe.send(NAMES, [panda.HOME_QPOS, target], [0.0, 1.0])
    probe.wait("/robot_status", lambda m: m.mode == RobotStatus.MODE_TRACKING)
    # Within 20 mrad: joint friction (up to 1.2 Nm) against the PD gains leaves a small offset.
    probe.graph.wait_for(lambda: np.abs(probe.q() - target).max() < 0.02, 30,
                         "the arm to reach the target")


@pytest.mark.parametrize("names, positions, why", [
    (NAMES[:6] + ["fr3_joint7"], panda.HOME_QPOS + 0.3, "unknown joint name"),
    (NAMES, (panda.HOME_QPOS + 0.3)[:6], "wrong length"),
    (NAMES, np.r_[math.nan, panda.HOME_QPOS[1:]], "NaN"),
    (NAMES, np.r_[4.0, panda.HOME_QPOS[1:]], "beyond the joint limit"),
])
def test_malformed_trajectories_are_rejected_and_the_robot_holds(hardware, names, positions,
                                                                 why):
    node, probe = hardware
    q0 = probe.q()
    probe.send(names, [positions], [0.5])
    time.sleep(1.0)
    assert np.abs(probe.q() - q0).max() < 1e-3, why
    assert node._rejections >= 1, why
    assert probe.wait("/robot_status").mode == RobotStatus.MODE_HOLDING
    # Still alive and obeying good commands.
    target = panda.HOME_QPOS + 0.05
    probe.send(NAMES, [target], [0.5])
    probe.graph.wait_for(lambda: np.abs(probe.q() - target).max() < 0.02, 30,
                         "a valid command after the rejected one")


def test_a_trajectory_stamped_far_ahead_of_the_clock_is_refused(hardware):
    """(In lockstep it would let physics run unwatched until its stamp.)"""
    node, probe = hardware
    q0 = probe.q()
    before = node._rejections
    probe.send(NAMES, [panda.HOME_QPOS + 0.3], [0.5], stamp=probe.sim_time() + 1e6)
    probe.graph.wait_for(lambda: node._rejections > before, 10, "the refusal")
    time.sleep(0.5)
    assert np.abs(probe.q() - q0).max() < 1e-3
    assert node.last_command_stamp < probe.sim_time() + 1.0


def test_pause_and_step(hardware):
    _, probe = hardware
    assert probe.call(SetBool, "/hardware/pause", SetBool.Request(data=True)).success
    refused = probe.call(SetSpeedFactor, "/hardware/set_speed_factor",
                         SetSpeedFactor.Request(speed_factor=-1.0))
    assert not refused.success and ">= 0" in refused.message
    # /clock messages published before the pause may still be on their way: wait for time to
    # settle (it never does unless paused), then check that it stands still.
    deadline = time.monotonic() + 10.0
    t0 = probe.sim_time()
    while True:
        time.sleep(0.2)
        if probe.sim_time() == t0:
            break
        assert time.monotonic() < deadline, "sim time kept advancing after the pause"
        t0 = probe.sim_time()
    time.sleep(0.5)
    assert probe.sim_time() - t0 < 1e-6  # paused: time stands still
    stepped = probe.call(StepSimulation, "/hardware/step", StepSimulation.Request(steps=250))
    assert stepped.success
    t1 = stepped.sim_time.sec + stepped.sim_time.nanosec * 1e-9
    assert t1 - t0 == pytest.approx(0.25, abs=2e-3)
    assert probe.call(SetBool, "/hardware/pause", SetBool.Request(data=False)).success
    probe.wait("/clock", lambda m: m.clock.sec + m.clock.nanosec * 1e-9 > t1 + 0.1)


def test_after_a_stall_realtime_goes_on_at_real_time_without_racing_to_catch_up(hardware):
    """A busy host stalls the physics loop (here: its lock held for 1 s); time then goes on at
    the speed factor, never faster, so that plans computed meanwhile are not left stale. (At a
    quarter of real time, which this process keeps up with: flat out it runs at ~0.65x.)"""
    node, probe = hardware
    assert probe.call(SetSpeedFactor, "/hardware/set_speed_factor",
                      SetSpeedFactor.Request(speed_factor=0.25)).success
    time.sleep(0.3)
    with node._lock:
        time.sleep(1.0)
        before = node.emulator.time
    time.sleep(0.4)
    with node._lock:
        advanced = node.emulator.time - before
    # Paced: 0.4 s x 0.25 plus at most the 0.05 s of lag it may catch up (x 0.25) = 0.11 s;
    # racing to catch up the stall's 0.25 s, it ran flat out (~0.26 s here).
    assert advanced < 0.16, f"{advanced:.3f} s of sim time in 0.4 s of wall time after a stall"


def test_reset_to_another_scene_and_refusal_of_a_bad_file(hardware, tmp_path):
    node, probe = hardware
    # Generating a scene settles its objects in MuJoCo: 3 s alone, 5 s beside the physics
    # loop, 20 s in this process, which also takes /clock and /joint_states at 500 Hz.
    response = probe.call(ResetScene, "/hardware/reset", ResetScene.Request(seed=5),
                          timeout=90.0)
    assert response.success and response.scene.seed == 5
    probe.wait("/scene", lambda m: m.seed == 5)
    bad = tmp_path / "bad.yaml"
    bad.write_text("format: nonsense\n")
    response = probe.call(ResetScene, "/hardware/reset",
                          ResetScene.Request(scene_file=str(bad)))
    assert not response.success and "scene unchanged" in response.message
    assert node.scene.seed == 5
    saved = node.scene.save(tmp_path / "scene.yaml")
    response = probe.call(ResetScene, "/hardware/reset", ResetScene.Request(scene_file=str(saved)))
    assert response.success and response.scene.source_file == str(saved)


def test_a_reset_to_a_file_that_is_no_scene_is_refused_and_the_clock_goes_on(hardware,
                                                                            tmp_path):
    """A FIFO or a device is not read (it would block the node), a malformed or NaN scene is
    refused with the reason, and the hardware keeps running the scene it had."""
    import os

    node, probe = hardware
    scene_id = node.scene.scene_id
    good = node.scene.save(tmp_path / "good.yaml").read_text()
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    cases = {
        str(fifo): "not a regular file",
        "/dev/zero": "not a regular file",
        str(tmp_path / "missing.yaml"): "no such file",
    }
    import yaml

    data = yaml.safe_load(good)
    wrong_type = {**data, "objects": 5}
    nan_pose = {**data, "objects": [dict(data["objects"][0], pos=[math.nan, 0.0, 0.1])]}
    four = {**data, "objects": [dict(data["objects"][0], pos=[0.5, 0.0, 0.1, 0.2])]}
    for name, text, says in (
            ("broken.yaml", "format: [packitin_scene/1\n", "not valid YAML"),
            ("objects5.yaml", yaml.safe_dump(wrong_type), "objects must be a list"),
            ("nan.yaml", yaml.safe_dump(nan_pose), "NaN"),
            ("four.yaml", yaml.safe_dump(four), "expected 3 numbers"),
            ("huge.yaml", "# " + "x" * 2_000_000 + "\n", "larger than")):
        (tmp_path / name).write_text(text)
        cases[str(tmp_path / name)] = says
    for path, says in cases.items():
        t0 = probe.sim_time()
        response = probe.call(ResetScene, "/hardware/reset", ResetScene.Request(scene_file=path),
                              timeout=20.0)
        assert not response.success and says in response.message, (path, response.message)
        assert "scene unchanged" in response.message and node.scene.scene_id == scene_id
        probe.wait("/clock", lambda m, t0=t0: m.clock.sec + m.clock.nanosec * 1e-9 > t0 + 0.05)


def test_pump_drop_off_and_a_wrong_object(hardware):
    _, probe = hardware
    wrong = probe.call(SetPump, "/pump/set", SetPump.Request(
        command=SetPump.Request.COMMAND_VACUUM, object_name="tea_box"))
    assert not wrong.success and "only 'passata'" in wrong.message
    dropped = probe.call(SetPump, "/pump/set", SetPump.Request(
        command=SetPump.Request.COMMAND_DROP_OFF))
    assert dropped.success and dropped.state.state == PumpState.STATE_OFF
    probe.wait("/pump/state", lambda m: m.state == PumpState.STATE_OFF)


def test_render_writes_a_png(hardware, tmp_path):
    _, probe = hardware
    path = tmp_path / "overhead.png"
    response = probe.call(RenderImage, "/hardware/render",
                          RenderImage.Request(path=str(path), width=320, height=240))
    assert response.success, response.message
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    unknown = probe.call(RenderImage, "/hardware/render", RenderImage.Request(camera="nope"))
    assert not unknown.success and "no camera named 'nope'" in unknown.message
    relative = probe.call(RenderImage, "/hardware/render",
                          RenderImage.Request(path="sub/top.png", width=64, height=48))
    assert relative.success and Path(relative.path) == tmp_path / "sub" / "top.png"


def test_render_refuses_paths_outside_its_folder(hardware, tmp_path):
    _, probe = hardware
    for path in ("/tmp/elsewhere.png", "../escape.png", str(tmp_path / "image.txt")):
        response = probe.call(RenderImage, "/hardware/render",
                              RenderImage.Request(path=path, width=64, height=48))
        assert not response.success and "render refused" in response.message, path
    assert not (tmp_path.parent / "escape.png").exists()
    assert not list(tmp_path.glob("*.txt"))
    still = probe.call(RenderImage, "/hardware/render", RenderImage.Request(width=64, height=48))
    assert still.success and Path(still.path).parent == tmp_path


def test_lockstep_waits_for_commands(in_process_graph):
    in_process_graph.add(HardwareNode(
        context=in_process_graph.context,
        parameter_overrides=[Parameter("mode", value="lockstep"),
                             Parameter("lockstep_lead", value=0.05)]))
    probe = Probe(in_process_graph)
    probe.wait("/clock")
    time.sleep(1.0)
    assert probe.sim_time() == pytest.approx(0.05, abs=2e-3)  # no command: no progress
    # A command stamped at the current time lets physics run lockstep_lead further.
    msg = JointTrajectory(joint_names=NAMES)
    msg.header.stamp = probe.wait("/clock").clock
    msg.points.append(JointTrajectoryPoint(positions=list(panda.HOME_QPOS),
                                           time_from_start=Duration(nanosec=100_000_000)))
    probe.trajectory.publish(msg)
    probe.wait("/clock", lambda m: m.clock.nanosec >= 99_000_000)
    time.sleep(0.5)
    assert probe.sim_time() == pytest.approx(0.1, abs=2e-3)


def test_a_hardware_waiting_in_lockstep_republishes_the_same_noisy_mocap_frame(in_process_graph):
    """Republishing a new reading while waiting would draw new noise, and the noise of every
    later frame would depend on how long the hardware waited (wall time)."""
    in_process_graph.add(HardwareNode(
        context=in_process_graph.context,
        parameter_overrides=[Parameter("mode", value="lockstep"),
                             Parameter("lockstep_lead", value=0.05),
                             Parameter("mocap.occlusion", value=False),
                             Parameter("mocap.position_noise", value=0.002)]))
    frames = []
    node = in_process_graph.create_node("frame_probe")
    node.create_subscription(MocapFrame, "/mocap/frames", frames.append, 50)
    in_process_graph.wait_for(
        lambda: sum(f.header.stamp.nanosec >= 49_000_000 for f in frames) >= 4, 20.0,
        "four frames of the wait point (republished at 10 Hz)")
    waiting = [f for f in list(frames) if f.header.stamp.nanosec >= 49_000_000]
    assert len({(f.header.stamp.sec, f.header.stamp.nanosec) for f in waiting}) == 1
    assert len({f.frame_number for f in waiting}) == 1
    poses = {tuple((b.pose.position.x, b.pose.position.y, b.pose.position.z) for b in f.bodies)
             for f in waiting}
    assert len(poses) == 1, "a republished frame drew new noise"


def test_in_lockstep_a_reset_scene_runs_exactly_its_lead_until_commanded(in_process_graph):
    node = in_process_graph.add(HardwareNode(
        context=in_process_graph.context,
        parameter_overrides=[Parameter("mode", value="lockstep"),
                             Parameter("lockstep_lead", value=0.05)]))
    probe = Probe(in_process_graph)
    probe.wait("/clock")
    time.sleep(0.5)  # the start-up scene runs its lead
    response = probe.call(ResetScene, "/hardware/reset", ResetScene.Request(seed=5))
    assert response.success, response.message
    began = node.scene_start
    # The lead, run within the reset (not as far as the physics thread got before a pause).
    assert node.emulator.time == pytest.approx(began + 0.05, abs=1e-9)
    time.sleep(1.0)
    assert node.emulator.time == pytest.approx(began + 0.05, abs=1e-9)  # no command: no more
    stepped = probe.call(StepSimulation, "/hardware/step", StepSimulation.Request(steps=10))
    assert not stepped.success  # not paused: stepping is refused, nothing moved
    assert node.emulator.time == pytest.approx(began + 0.05, abs=1e-9)


def test_with_a_command_delay_each_command_acts_a_lead_after_its_stamp(in_process_graph):
    in_process_graph.add(HardwareNode(
        context=in_process_graph.context,
        parameter_overrides=[Parameter("mode", value="lockstep"),
                             Parameter("lockstep_lead", value=0.05),
                             Parameter("controller.command_delay", value=0.05)]))
    probe = Probe(in_process_graph)
    probe.wait("/clock")
    time.sleep(0.5)
    home = probe.q()

    def command_and_wait(target_time):
        """Send joint 1 to +0.3 rad off HOME, stamped now; return q once physics waits."""
        msg = JointTrajectory(joint_names=NAMES)
        msg.header.stamp = probe.wait("/clock").clock
        target = panda.HOME_QPOS + np.array([0.3, 0, 0, 0, 0, 0, 0])
        msg.points.append(JointTrajectoryPoint(positions=list(target), time_from_start=Duration()))
        probe.trajectory.publish(msg)
        probe.wait("/clock", lambda m: m.clock.sec + m.clock.nanosec * 1e-9 >= target_time - 1e-3)
        time.sleep(0.5)
        assert probe.sim_time() == pytest.approx(target_time, abs=2e-3)
        return probe.q()

    # The first command's 0.05 s of physics ran before it acted: the robot held HOME.
    q = command_and_wait(0.1)
    assert abs(q[0] - home[0]) < 1e-3
    # The next command lets physics on; the first one acts meanwhile.
    q = command_and_wait(0.15)
    assert q[0] - home[0] > 5e-3


HARDWARE_EXE = str(Path(sys.executable).parent / "packitin_hardware")
HARDWARE_YAML = str(Path(__file__).resolve().parent.parent / "packitin_sim/config/hardware.yaml")


def test_the_console_script_runs_with_the_yaml_parameters(process_graph):
    process_graph.start("hardware", [HARDWARE_EXE, "--ros-args", "--params-file", HARDWARE_YAML,
                                     "-p", "scene_seed:=2"])
    probe = Probe(process_graph.local)
    scene = probe.wait("/scene", timeout=30.0)
    assert scene.seed == 2 and scene.object_to_pack.name == "passata"
    probe.wait("/joint_states")


@pytest.mark.parametrize("parameter, says", [
    ("held_mode:=glue", "held_mode='glue' must be one of ['suction', 'rigid']"),
    ("timestep:=5.0", "Parameter timestep out of range"),
    ("scene_file:=/nonexistent/scene.yaml", "/nonexistent/scene.yaml: no such file"),
    ("controller.kp:=[600.0,600.0,600.0,600.0,250.0,150.0,-50.0]", "controller.kp must be 7 "
     "finite numbers > 0"),
    ("controller.kd:=[50.0,50.0,50.0,50.0,30.0,25.0,.nan]", "controller.kd 7 finite numbers"),
])
def test_a_bad_parameter_stops_the_node_with_one_readable_line(parameter, says):
    result = subprocess.run([HARDWARE_EXE, "--ros-args", "-p", parameter],
                            capture_output=True, text=True, timeout=60,
                            env=ros_isolation.isolated_ros_env())
    assert result.returncode == 2
    assert says in result.stdout
    assert "Traceback" not in result.stdout + result.stderr
