"""Shared by the fault-injection tests (tests/test_faults_*.py): the whole graph as processes,
a watcher node that records what the graph does, and ways to break it (kill, freeze, restart).

Timings are never asserted on: everything waits for behaviour, with generous timeouts, and
compares sim-time stamps where the hardware's own timeouts are concerned.
"""

from __future__ import annotations

import functools
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections import deque
from pathlib import Path

import graph
import numpy as np
import pytest
from action_msgs.msg import GoalStatus
from geometry_msgs.msg import PoseStamped
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory

from packitin_core.ros_util import LATCHED, ThreadSafeActionClient, from_time
from packitin_msgs.action import PackObject
from packitin_msgs.msg import MocapFrame, ObjectStateArray, RobotStatus, TaskStatus
from packitin_msgs.srv import PlanPlacement, ResetScene
from packitin_sim.scene_generator import generate_scene

from conftest import ProcessGraph

SENSOR = QoSProfile(depth=50, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.BEST_EFFORT)
SCENE_SEED = 4
# The paper's simulation (rigid pump, every body seen, no force stop): the faults injected are
# then the only ones. Small planner caps keep a few hundred fuzzed requests cheap.
OVERRIDES = {
    "hardware": {"scene_seed": SCENE_SEED, "held_mode": "rigid", "mocap.occlusion": False,
                 "safety.force_limit": 0.0},
    "planner": {"num_samples": 24, "settle_steps": 24, "max_samples": 24,
                "max_settle_steps": 24},
}
# Where a node waits forever once a process was SIGKILLed while it held a lock of Fast DDS's
# shared-memory transport: the writers that push to its port try to regenerate the port and
# wait on that lock (eProsima/Fast-DDS#1144, ros2/rmw_fastrtps#695). rclpy publishes with the
# GIL held, so the whole node stands still. Measured here: 1 in about 75 kills of a subscriber
# of the hardware's topics froze the hardware. Jazzy's rmw_fastrtps always adds that transport
# with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (FASTDDS_BUILTIN_TRANSPORTS=UDPv4 is ignored).
SHM_DEADLOCK = "SharedMemManager::Port::regenerate_port"
TERMINAL = {TaskStatus.OUTCOME_SUCCESS, TaskStatus.OUTCOME_TIMEOUT,
            TaskStatus.OUTCOME_FORCE_FAILURE, TaskStatus.OUTCOME_OBJECT_DETACHED,
            TaskStatus.OUTCOME_ABORTED}
GOAL_DONE = {GoalStatus.STATUS_SUCCEEDED, GoalStatus.STATUS_ABORTED,
             GoalStatus.STATUS_CANCELED}


class Watch:
    """The test's node in the graph's domain: records what the nodes publish, sends goals."""

    def __init__(self, local, scene_file: Path | None = None):
        self.local = local
        self.scene_file = scene_file  # the module's scene, saved at the first reset_scene
        self.node = local.create_node("fault_watch")
        self._lock = threading.Lock()
        self.joints: deque = deque(maxlen=20000)   # (stamp, q, qd, effort)
        self.statuses: deque = deque(maxlen=5000)  # (stamp, mode, fault)
        self.trajectories: deque = deque(maxlen=5000)  # (sim time at arrival, msg)
        self.estimates: deque = deque(maxlen=5000)  # (stamp, {name: (source, pos, seen)})
        self.frames: deque = deque(maxlen=2000)    # (stamp, [valid...])
        self.task: deque = deque(maxlen=5000)      # TaskStatus
        self.sim_time = 0.0
        n = self.node
        n.create_subscription(Clock, "/clock", self._on_clock, SENSOR)
        n.create_subscription(JointState, "/joint_states", self._on_joints, SENSOR)
        n.create_subscription(RobotStatus, "/robot_status", self._on_status, 50)
        n.create_subscription(JointTrajectory, "/joint_trajectory", self._on_trajectory, 50)
        n.create_subscription(ObjectStateArray, "/estimator/objects", self._on_estimate, 50)
        n.create_subscription(MocapFrame, "/mocap/frames", self._on_frame, SENSOR)
        n.create_subscription(TaskStatus, "/mpc/status", lambda m: self.task.append(m), LATCHED)
        self.planner = n.create_client(PlanPlacement, "/plan_placement")
        self.blackout = n.create_client(SetBool, "/hardware/mocap_blackout")
        self.reset = n.create_client(ResetScene, "/hardware/reset")
        self.action = ThreadSafeActionClient(n, PackObject, "/pack_object")

    # ---- recording ---------------------------------------------------------------------------
    def _on_clock(self, msg: Clock) -> None:
        # (Not from the joint states: the fuzzing tests publish some stamped far ahead.)
        self.sim_time = max(self.sim_time, from_time(msg.clock))

    def _on_joints(self, msg: JointState) -> None:
        if len(msg.name) == 7 and len(msg.position) == 7:
            self.joints.append((from_time(msg.header.stamp), np.array(msg.position),
                                np.array(msg.velocity), np.array(msg.effort)))

    def _on_status(self, msg: RobotStatus) -> None:
        self.statuses.append((from_time(msg.header.stamp), msg.mode, msg.fault))

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        self.trajectories.append((self.sim_time, msg))

    def _on_estimate(self, msg: ObjectStateArray) -> None:
        states = {}
        for s in msg.objects:
            p = s.pose.position
            states[s.name] = (s.source, np.array([p.x, p.y, p.z]), s.time_since_seen)
        self.estimates.append((from_time(msg.header.stamp), states))

    def _on_frame(self, msg: MocapFrame) -> None:
        self.frames.append((from_time(msg.header.stamp), [b.valid for b in msg.bodies]))

    def forget(self) -> None:
        """Drop everything recorded (for a graph started anew, whose sim time starts at 0)."""
        for records in (self.joints, self.statuses, self.trajectories, self.estimates,
                        self.frames, self.task):
            records.clear()
        self.sim_time = 0.0

    # ---- queries -----------------------------------------------------------------------------
    def plans_since(self, sim_time: float) -> list[JointTrajectory]:
        """Multi-point trajectories (plans, not holds) that arrived after sim_time."""
        return [m for t, m in list(self.trajectories) if t > sim_time and len(m.points) > 1]

    def holds_since(self, sim_time: float) -> list[JointTrajectory]:
        return [m for t, m in list(self.trajectories) if t > sim_time and len(m.points) == 1]

    def statuses_since(self, sim_time: float) -> list[tuple]:
        return [s for s in list(self.statuses) if s[0] > sim_time]

    def joints_between(self, t0: float, t1: float = math.inf) -> list[tuple]:
        return [j for j in list(self.joints) if t0 <= j[0] <= t1]

    def stage(self) -> int | None:
        return self.task[-1].stage if self.task else None

    # ---- actions -----------------------------------------------------------------------------
    def plan(self, timeout: float = 60.0, **fields) -> PlanPlacement.Response:
        fields = {"num_samples": 16, "settle_steps": 16, "seed": 1, **fields}
        return self.local.call(self.planner, PlanPlacement.Request(**fields), timeout)

    def wait_for_planner(self, timeout: float = 90.0) -> None:
        """Until /plan_placement plans: the watcher's first estimates can come before the
        planner's (once in CI the first test's request came 0.3 s after the planner's scene
        and 2 s before its first object states)."""
        deadline = time.monotonic() + timeout
        why = "no answer"
        while time.monotonic() < deadline:
            if not self.planner.wait_for_service(timeout_sec=5.0):
                continue
            response = self.local.call(self.planner, PlanPlacement.Request(
                num_samples=1, settle_steps=1, seed=1), 30.0)
            if response.success:
                return
            why = response.message
            time.sleep(0.25)
        pytest.fail(f"the planner did not plan within {timeout:.0f} s: {why}")

    def reset_scene(self, settle: float = 0.5, timeout: float = 60.0) -> float:
        """The hardware back at the module's scene (robot at home, the held object in the
        gripper): a run that packed leaves the held object on the base, where the next goal
        would succeed before its first plans. Returns the sim time once the estimator has
        published `settle` s of the new scene."""
        assert self.scene_file is not None, "a watch made without a scene file cannot reset"
        if not self.scene_file.exists():  # generating takes seconds: 4x that in the hardware
            generate_scene(SCENE_SEED).save(self.scene_file)
        request = ResetScene.Request(scene_file=str(self.scene_file))
        response = self.local.call(self.reset, request, timeout)
        assert response.success, response.message
        settled = self.sim_time + settle
        self.local.wait_for(
            lambda: sum(stamp > settled for stamp, _ in list(self.estimates)) >= 3, timeout,
            "estimates of the reset scene")
        return self.sim_time

    def send_goal(self, plan: PlanPlacement.Response, time_limit: float,
                  timeout: float = 90.0):
        """Send a goal and return its handle once accepted. Retried: a request sent before a
        restarted server is up is lost, and one that comes before the server has its scene
        and states is rejected."""
        goal = PackObject.Goal(pack_pose=plan.pack_pose,
                               collision_objects=list(plan.collision_objects),
                               time_limit=float(time_limit))
        deadline = time.monotonic() + timeout
        why = "no answer"
        while time.monotonic() < deadline:
            if not self.action.wait_for_server(timeout_sec=5.0):
                continue
            future = self.action.send_goal_async(goal)
            answered = time.monotonic() + 5.0
            while not future.done() and time.monotonic() < answered:
                time.sleep(0.02)
            if future.done():
                handle = future.result()
                if handle.accepted:
                    return handle
                why = self.task[-1].message if self.task else "rejected"
            time.sleep(0.5)
        pytest.fail(f"the /pack_object goal was not accepted within {timeout:.0f} s: {why}")

    def result(self, handle, timeout: float = 120.0):
        future = handle.get_result_async()
        self.local.wait_for(future.done, timeout, "the /pack_object result")
        return future.result()

    def set_blackout(self, on: bool) -> None:
        response = self.local.call(self.blackout, SetBool.Request(data=on), 20.0)
        assert response.success, response.message

    def wait_sim(self, seconds: float, timeout: float = 60.0) -> float:
        """Wait for `seconds` of sim time to pass; returns the sim time then."""
        target = self.sim_time + seconds
        self.local.wait_for(lambda: self.sim_time >= target, timeout,
                            f"{seconds:g} s of sim time")
        return self.sim_time


class FaultGraph:
    """The graph's four nodes as processes, each of which can be killed, frozen and restarted."""

    def __init__(self, log_dir, overrides: dict | None = None):
        # Processes are killed and started again here: those started after a kill get DDS
        # participant ids of their own (see NodeProcesses).
        self.graph = ProcessGraph(log_dir, own_participant_ids=True)
        self.overrides = overrides or OVERRIDES
        self.specs = {spec.name: spec for spec in graph.NODES}
        self.restarts: dict[str, int] = {}
        try:
            graph.start_processes(self.graph.processes, self.overrides)
            graph.wait_until_up(self.graph.local.context, timeout=180.0)
            self.watch = Watch(self.graph.local, Path(log_dir) / "scene.json")
            self.local = self.graph.local
            self.local.wait_for(lambda: self.watch.joints and self.watch.estimates, 60.0,
                                "joint states and estimates at the watcher")
            self.watch.wait_for_planner()
        except BaseException:
            print(self.graph.close())  # never leave the processes behind
            raise

    @property
    def processes(self):
        return self.graph.processes

    def pid(self, name: str) -> int:
        return self.processes.running()[name]

    def alive(self) -> dict[str, bool]:
        """name -> whether the process still runs (of those started and not stopped)."""
        procs = self.processes._procs  # the Popen objects: poll() reaps without racing them
        return {name: proc.poll() is None for name, proc in procs.items()}

    def assert_all_alive(self) -> None:
        dead = [name for name, up in self.alive().items() if not up]
        assert not dead, f"dead: {dead}\n" + "\n".join(
            self.processes.log_text(n)[-3000:] for n in dead)

    def hardware_stalled(self, seconds: float = 3.0) -> bool:
        """Whether sim time stood still for `seconds` of wall time (the fault tests never
        pause the hardware, which runs in real time)."""
        before = self.watch.sim_time
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.watch.sim_time > before:
                return False
            time.sleep(0.05)
        return True

    def native_stacks(self, name: str) -> str:
        """Every thread's native stack of a node's process (gdb), for a node that hangs."""
        gdb = shutil.which("gdb")
        if gdb is None:
            return "(no gdb on this machine: no stacks)"
        try:
            out = subprocess.run([gdb, "-p", str(self.pid(name)), "-batch", "-nx",
                                  "-ex", "thread apply all bt 25"], capture_output=True,
                                 text=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as error:
            return f"(gdb failed: {error})"
        return out.stdout + out.stderr

    def dds_deadlocked(self) -> dict[str, str]:
        """The nodes stuck in Fast DDS's shared-memory deadlock (see SHM_DEADLOCK), each with
        its stacks: a thread in that frame in two looks a second apart."""
        suspects = [name for name in self.processes.running()
                    if SHM_DEADLOCK in self.native_stacks(name)]
        if not suspects:
            return {}
        time.sleep(1.0)
        again = {name: self.native_stacks(name) for name in suspects}
        return {name: stacks for name, stacks in again.items() if SHM_DEADLOCK in stacks}

    def restart_all(self) -> None:
        """Every node killed and started anew, the watcher's records dropped (the new
        hardware's sim time starts at 0)."""
        for name in self.processes.running():
            self.processes.stop(name, signal.SIGKILL)
        self.watch.forget()
        for spec in graph.NODES:
            self.start(spec.name)
        self.local.wait_for(lambda: self.watch.estimates and self.watch.sim_time > 0, 60.0,
                            "the graph after its restart")
        self.watch.wait_for_planner()

    def restore(self) -> list[str]:
        """Restart every node that is not running, and the whole graph if the hardware
        stopped advancing sim time (its stacks saved beside the logs first): a test that
        failed before its restart must not take the tests after it down with it. Returns the
        names of those restarted, a stalled hardware as "hardware (stalled)"."""
        alive = self.alive()
        dead = [spec.name for spec in graph.NODES if not alive.get(spec.name, False)]
        if "hardware" not in dead and self.hardware_stalled():
            stacks = self.native_stacks("hardware")
            path = self.processes.log_dir / f"hardware_stalled_{time.time():.0f}.stacks.txt"
            path.write_text(stacks)
            sys.__stderr__.write(f"\n---- the hardware stopped advancing sim time; its "
                                 f"threads ({path}) ----\n{stacks[-20000:]}\n")
            self.restart_all()
            return [*dead, "hardware (stalled)"]
        for name in dead:
            if name in alive:
                self.processes.stop(name, signal.SIGKILL)
            self.start(name)
        if dead:
            self.local.wait_for(lambda: self.watch.estimates and self.watch.sim_time > 0, 60.0,
                                "the graph after restarting " + ", ".join(dead))
        return dead

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        self.processes.stop(name, sig, timeout=10.0)

    def freeze(self, name: str, seconds: float) -> None:
        """SIGSTOP the node's process group for `seconds` of wall time, then SIGCONT."""
        pid = self.pid(name)
        os.killpg(pid, signal.SIGSTOP)
        try:
            time.sleep(seconds)
        finally:
            os.killpg(pid, signal.SIGCONT)

    def start(self, name: str) -> None:
        """(Re)start a node with the graph's parameters; the old log is kept beside."""
        count = self.restarts[name] = self.restarts.get(name, 0) + 1
        log = self.processes.log_dir / f"{name}.log"
        if log.exists():
            shutil.move(log, log.with_name(f"{name}.before_restart_{count}.log"))
        self.processes.start(name, graph.node_argv(self.specs[name],
                                                   self.overrides.get(name)))

    def close(self) -> str:
        return self.graph.close()


def rerun_after_a_dds_deadlock(test):
    """Run a fault test (its one argument the FaultGraph, `g`) again, once, on a graph started
    anew, when it failed while a node was stuck in Fast DDS's shared-memory deadlock (see
    SHM_DEADLOCK): that is upstream's, not the behaviour under test. A second failure, or any
    failure without that deadlock, fails the test."""

    @functools.wraps(test)
    def run(g, **fixtures):
        try:
            return test(g, **fixtures)
        except Exception as error:
            stuck = g.dds_deadlocked()
            if not stuck:
                raise
            for name, stacks in stuck.items():
                (g.processes.log_dir / f"{name}_dds_deadlock_{time.time():.0f}.stacks.txt"
                 ).write_text(stacks)
            warnings.warn(f"{test.__name__}: run again on a new graph after it failed "
                          f"({type(error).__name__}: {str(error)[:200]}) while {sorted(stuck)} "
                          f"waited in Fast DDS's {SHM_DEADLOCK}", stacklevel=1)
            g.restart_all()
            if "tmp_path" in fixtures:  # the first run's files stay as they were
                fixtures["tmp_path"] = fixtures["tmp_path"] / "rerun"
                fixtures["tmp_path"].mkdir()
            return test(g, **fixtures)

    return run


def fault_graph_fixture(request, tmp_path_factory, overrides: dict | None = None):
    """Body of a module-scoped fixture: the graph, its logs printed if a test failed."""
    failed_before = request.session.testsfailed
    fault_graph = FaultGraph(tmp_path_factory.mktemp("fault_graph_logs"), overrides)
    try:
        yield fault_graph
    finally:
        logs = fault_graph.close()
        if request.session.testsfailed > failed_before:
            # Past pytest's capture: a module fixture's teardown output is shown only when the
            # module's last test fails, and the failure may have been an earlier one.
            sys.__stderr__.write(f"\n---- node logs of {request.module.__name__} (a test "
                                 f"failed) ----\n{logs[-30000:]}\n---- end of node logs ----\n")


def make_pack_pose(x: float, y: float, z: float) -> PoseStamped:
    pose = PoseStamped()
    pose.header.frame_id = "world"
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = x, y, z
    pose.pose.orientation.w = 1.0
    return pose

