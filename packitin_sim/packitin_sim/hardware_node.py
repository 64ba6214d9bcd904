"""The MuJoCo "hardware" node: an emulated Panda, its vacuum pump and an OptiTrack system.

Physics runs in its own thread at the model's 1 kHz step, with the Panda's PD + feed-forward
joint controller tracking the latest trajectory. Everything published is stamped with sim time,
which the node also publishes on /clock. See the README's node graph for the full interface.

Run: ros2 run packitin_sim packitin_hardware --ros-args --params-file <share>/config/hardware.yaml
(in the venv: `packitin_hardware --ros-args ...`).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from pathlib import Path

import mujoco
import numpy as np
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy._rclpy_pybind11 import RCLError
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from packitin_core import panda
from packitin_core.catalogue import load_catalogue
from packitin_core.messages import scene_description
from packitin_core.ros_util import (
    LATCHED,
    declare,
    from_time,
    release_freed_memory,
    run_node,
    set_pose,
    set_stamp,
    set_xyz,
    to_time,
)
from packitin_core.scene import Scene
from packitin_core.tracking import TrajectoryError
from packitin_core.world import Mismatch, SuctionLimits, World, WorldOptions
from packitin_msgs.msg import (
    MocapBody,
    MocapFrame,
    ObjectState,
    ObjectStateArray,
    PumpState,
    RobotStatus,
)
from packitin_msgs.srv import RenderImage, ResetScene, SetPump, SetSpeedFactor, StepSimulation
from packitin_sim.emulator import ControllerConfig, Emulator, Rate
from packitin_sim.mocap import MocapSystem, default_camera_positions
from packitin_sim.render import render_png
from packitin_sim.scene_generator import generate_scene

WORLD_FRAME = "world"


# s (wall clock) the realtime pacing may fall behind and still catch up
MAX_REALTIME_LAG = 0.05
# s (wall clock) between republications of the state while physics waits. At 50 Hz, the
# republishing (and every subscriber waking for it) took more CPU in a lockstep benchmark
# than the physics did.
REPUBLISH_PERIOD = 0.1


class HardwareNode(Node):
    def __init__(self, **kwargs):
        super().__init__("hardware", **kwargs)
        p = lambda *a, **k: declare(self, *a, **k)
        self.params = dict(
            scene_seed=p("scene_seed", 0, "seed of the generated scene (when scene_file is empty)",
                         low=0, high=2**31 - 1),
            scene_file=p("scene_file", "", "scene file to load instead of generating one"),
            catalogue_file=p("catalogue_file", "", "object catalogue YAML; empty = packaged"),
            timestep=p("timestep", 0.001, "physics and controller step, s", read_only=True,
                       low=0.0002, high=0.005),
            held_mode=p("held_mode", "suction", "how the pump holds the object",
                        choices=("suction", "rigid")),
            max_pull_force=p("suction.max_pull_force", 40.0, "N pulling the object off the cup "
                             "before it lets go", low=0.0, high=1e4),
            max_moment=p("suction.max_moment", 2.0, "Nm about the tip before the cup lets go",
                         low=0.0, high=1e3),
            suction_time_constant=p("suction.time_constant", 0.005, "s, stiffness of the hold",
                                    low=0.001, high=1.0),
            mismatch=p("mismatch.enabled", False, "scale the emulated objects' masses and "
                       "frictions away from the catalogue's (the models keep the nominal ones)"),
            mismatch_seed=p("mismatch.seed", 0, "seed of the mismatch", low=0, high=2**31 - 1),
            mass_range=p("mismatch.mass_range", 0.2, "relative mass error bound", low=0.0,
                         high=0.9),
            friction_range=p("mismatch.friction_range", 0.2, "relative friction error bound",
                             low=0.0, high=0.9),
            kp=p("controller.kp", [float(v) for v in ControllerConfig().kp],
                 "PD position gains per joint, Nm/rad (the paper's)"),
            kd=p("controller.kd", [float(v) for v in ControllerConfig().kd],
                 "PD velocity gains per joint, Nms/rad (the paper's)"),
            command_timeout=p("controller.command_timeout", 0.25, "s of sim time without a new "
                              "trajectory before the robot holds position", low=0.001, high=10.0),
            max_future=p("controller.max_future", 0.1, "s a trajectory's stamp may be ahead "
                         "of the clock (later ones are refused)", low=0.0, high=10.0),
            command_delay=p("controller.command_delay", 0.0, "s of sim time after its stamp "
                            "that a trajectory takes effect (on arrival if later): in lockstep, "
                            "lockstep_lead makes each plan act a cycle after the state it was "
                            "planned from, as the time to plan does in real time",
                            low=0.0, high=10.0),
            force_limit=p("safety.force_limit", 0.0, "N of external end-effector force that "
                          "stops the robot; 0 disables the stop", low=0.0, high=1e4),
            mode=p("mode", "realtime", "realtime: paced by the wall clock (speed_factor); "
                   "lockstep: physics runs only up to lockstep_lead past the latest command's "
                   "stamp, so results do not depend on the machine's speed",
                   choices=("realtime", "lockstep")),
            speed_factor=p("speed_factor", 1.0, "multiple of real time; 0 = as fast as possible",
                           low=0.0, high=1000.0),
            lockstep_lead=p("lockstep_lead", 0.04, "s of sim time physics may run past the "
                            "latest command's stamp in lockstep mode", low=0.001, high=10.0),
            start_paused=p("start_paused", False, "start with physics paused"),
            joint_state_rate=p("rates.joint_states", 500.0, "Hz (sim time)", low=0.0, high=1e4),
            clock_rate=p("rates.clock", 500.0, "Hz (sim time)", low=0.0, high=1e4),
            wrench_rate=p("rates.wrench", 250.0, "Hz (sim time)", low=0.0, high=1e4),
            mocap_rate=p("rates.mocap", 120.0, "Hz (sim time), the OptiTrack frame rate",
                         low=0.0, high=1e4),
            ground_truth_rate=p("rates.ground_truth", 120.0, "Hz (sim time)", low=0.0, high=1e4),
            status_rate=p("rates.status", 50.0, "Hz (sim time): pump state, robot status",
                          low=0.0, high=1e4),
            cameras=p("mocap.cameras", [0.0], "camera positions x,y,z,x,y,z,... in the world; "
                      "[0.0] = six on a ring above the container"),
            occlusion=p("mocap.occlusion", True, "mark bodies that no camera sees invalid"),
            min_rays_start=p("mocap.min_rays_start", 1, "cameras that must see a lost body for "
                             "it to be found (OptiTrack Motive's minimum rays to start)",
                             low=1, high=64),
            min_rays_continue=p("mocap.min_rays_continue", 1, "cameras that must see a "
                                "tracked body for it to stay tracked (minimum rays to "
                                "continue)", low=1, high=64),
            markers_on_top=p("mocap.markers_on_top", False, "cameras look at the centre of "
                             "each body's top face (where its markers sit), not its centre"),
            opaque_static=p("mocap.opaque_static", False, "the container's walls and the "
                            "floor block the cameras' view (false: seen through)"),
            position_noise=p("mocap.position_noise", 0.0, "m, std of position noise", low=0.0,
                             high=0.1),
            rotation_noise=p("mocap.rotation_noise", 0.0, "rad, std of rotation noise",
                             low=0.0, high=0.5),
            mocap_seed=p("mocap.seed", 0, "seed of the mocap noise", low=0, high=2**31 - 1),
            output_dir=p("render.output_dir", "out/renders",
                         "folder that renders go to: a request's path is relative to it, or an "
                         "absolute path inside it"),
        )
        # The physics thread releases the GIL in every mj_step and publish; with Python's default
        # 5 ms switch interval, busy executor threads in the same process (in-process graphs)
        # then starve it to a few percent of real time. 0.1 ms keeps the 1 kHz loop fed.
        if sys.getswitchinterval() > 2e-4:
            sys.setswitchinterval(1e-4)
        self._lock = threading.RLock()
        self._wake = threading.Event()
        self.paused = bool(self.params["start_paused"])
        self.pending_steps = 0
        self.speed_factor = float(self.params["speed_factor"])
        self.last_command_stamp = 0.0
        self._rejections = 0
        self.mocap_blackout = False  # fault injection: every body invalid (~/mocap_blackout)
        self._load_scene(self._initial_scene())

        sensor_qos = 10
        self.pub_clock = self.create_publisher(Clock, "/clock", sensor_qos)
        self.pub_joints = self.create_publisher(JointState, "/joint_states", sensor_qos)
        self.pub_wrench = self.create_publisher(WrenchStamped, "/external_wrench", sensor_qos)
        self.pub_mocap = self.create_publisher(MocapFrame, "/mocap/frames", sensor_qos)
        self.pub_truth = self.create_publisher(ObjectStateArray, "/ground_truth/objects",
                                               sensor_qos)
        self.pub_pump = self.create_publisher(PumpState, "/pump/state", sensor_qos)
        self.pub_status = self.create_publisher(RobotStatus, "/robot_status", sensor_qos)
        self.pub_rtf = self.create_publisher(Float64, "~/real_time_factor", sensor_qos)
        self.pub_scene = self.create_publisher(type(scene_description(self.scene)), "/scene",
                                               LATCHED)
        self.create_subscription(JointTrajectory, "/joint_trajectory", self._on_trajectory, 10)
        self.create_service(ResetScene, "~/reset", self._on_reset)
        self.create_service(SetBool, "~/pause", self._on_pause)
        self.create_service(StepSimulation, "~/step", self._on_step)
        self.create_service(SetSpeedFactor, "~/set_speed_factor", self._on_speed_factor)
        self.create_service(RenderImage, "~/render", self._on_render)
        self.create_service(Trigger, "~/clear_fault", self._on_clear_fault)
        self.create_service(SetBool, "~/mocap_blackout", self._on_mocap_blackout)
        self.create_service(SetPump, "/pump/set", self._on_pump)
        self._publish_scene()

        self._running = True
        self._thread = threading.Thread(target=self._physics_loop, name="physics", daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"scene {self.scene.scene_id}: {len(self.scene.placed_objects)} objects, "
            f"{self.params['mode']} mode, speed factor {self.speed_factor:g}"
            + (", paused" if self.paused else ""))

    # ---- scene -------------------------------------------------------------------------------
    def _initial_scene(self) -> Scene:
        if self.params["scene_file"]:
            return Scene.load(self.params["scene_file"])
        return generate_scene(int(self.params["scene_seed"]), self._catalogue())

    def _catalogue(self):
        return load_catalogue(self.params["catalogue_file"] or None)

    def _world_options(self) -> WorldOptions:
        prm = self.params
        mismatch = (Mismatch(int(prm["mismatch_seed"]), float(prm["mass_range"]),
                             float(prm["friction_range"])) if prm["mismatch"] else None)
        return WorldOptions(
            timestep=float(prm["timestep"]), held_mode=prm["held_mode"], mismatch=mismatch,
            suction=SuctionLimits(float(prm["max_pull_force"]), float(prm["max_moment"]),
                                  float(prm["suction_time_constant"])))

    def _load_scene(self, scene: Scene, source_file: str = "") -> None:
        """Build the world of a scene and everything that depends on it (under the lock)."""
        prm = self.params
        world = World(scene, self._world_options())
        kp, kd = np.asarray(prm["kp"], float), np.asarray(prm["kd"], float)
        if kp.shape != (7,) or kd.shape != (7,):
            raise ValueError("controller.kp and controller.kd need 7 values each")
        if not (np.all(np.isfinite(kp)) and np.all(np.isfinite(kd)) and np.all(kp > 0)
                and np.all(kd >= 0)):  # a negative or NaN gain throws the arm about
            raise ValueError(f"controller.kp must be 7 finite numbers > 0 and controller.kd 7 "
                             f"finite numbers >= 0, got kp {kp.tolist()}, kd {kd.tolist()}")
        limit = float(prm["force_limit"])
        config = ControllerConfig(kp=kp, kd=kd, command_timeout=float(prm["command_timeout"]),
                                  command_delay=float(prm["command_delay"]),
                                  force_limit=limit if limit > 0 else math.inf)
        cameras = np.asarray(prm["cameras"], float)
        if cameras.size < 3:
            cameras = default_camera_positions(np.asarray(scene.container.pos))
        tracked = [*world.object_names, world.held_name]
        occluders = [*world.robot_body_names, world.held_name]
        # Sim time goes on across scenes: /clock never jumps back, which would stall every
        # sim-time timer in the graph until time caught up again.
        previous_time = self.emulator.time if getattr(self, "emulator", None) else 0.0
        self.scene, self.scene_source = scene, source_file
        self.world, self.emulator = world, Emulator(world, config)
        world.data.time = previous_time
        self.mocap = MocapSystem(world.model, tracked, occluders, cameras.reshape(-1, 3),
                                 float(prm["position_noise"]), float(prm["rotation_noise"]),
                                 bool(prm["occlusion"]), int(prm["mocap_seed"]),
                                 min_rays_start=int(prm["min_rays_start"]),
                                 min_rays_continue=int(prm["min_rays_continue"]),
                                 markers_on_top=bool(prm["markers_on_top"]),
                                 opaque_static=bool(prm["opaque_static"]))
        self.rates = {k: Rate(float(prm[k])) for k in (
            "joint_state_rate", "clock_rate", "wrench_rate", "mocap_rate", "ground_truth_rate",
            "status_rate")}
        self.frame_number = 0
        self.last_command_stamp = previous_time
        self.scene_start = previous_time  # s: commands stamped up to it were for another scene
        self._prepare_messages()
        release_freed_memory()  # the previous scene's world and emulator are gone

    def _publish_scene(self) -> None:
        msg = scene_description(self.scene, self.scene_source)
        msg.header.stamp = to_time(self.emulator.time)
        msg.header.frame_id = WORLD_FRAME
        self.pub_scene.publish(msg)

    # ---- physics thread ------------------------------------------------------------------------
    def _physics_loop(self) -> None:
        try:
            self._run_physics()
        except RCLError:
            if rclpy.ok(context=self.context):
                raise
            # The context was shut down while publishing: the node is going away.

    def _run_physics(self) -> None:
        wall_start, sim_start = time.monotonic(), None
        rtf_wall, rtf_sim = time.monotonic(), 0.0
        last_republish, stepped = -math.inf, True
        while self._running and rclpy.ok(context=self.context):
            with self._lock:
                emulator = self.emulator
                t = emulator.time
                blocked = self.paused and self.pending_steps == 0
                if self.params["mode"] == "lockstep" and not self.paused:
                    # (1e-9: the lead's steps summed may fall short of it by a rounding)
                    blocked = t >= self.last_command_stamp + float(
                        self.params["lockstep_lead"]) - 1e-9
                if not blocked:
                    emulator.step()
                    if self.pending_steps > 0:
                        self.pending_steps -= 1
                    self._publish_due(emulator.time)
                    speed, stepped = self.speed_factor, True
            now = time.monotonic()
            if blocked:
                # Waiting for a command (lockstep) or paused: the state of the moment it waits
                # at goes out at once (a lockstep MPC plans from it, with its mocap frame), then
                # now and then for late subscribers, without advancing time.
                if stepped or now - last_republish > REPUBLISH_PERIOD:
                    with self._lock:
                        self._publish_all(self.emulator.time)
                    last_republish, stepped = now, False
                sim_start = None
                self._wake.wait(0.001)
                self._wake.clear()
                continue
            if sim_start is None:
                wall_start, sim_start = now, t
            if now - rtf_wall >= 1.0:
                self.pub_rtf.publish(Float64(data=(emulator.time - rtf_sim) / (now - rtf_wall)
                                             if rtf_sim <= emulator.time else 0.0))
                rtf_wall, rtf_sim = now, emulator.time
            if speed > 0 and self.params["mode"] == "realtime":
                ahead = (emulator.time - sim_start) / speed - (now - wall_start)
                if ahead > 0.002:
                    time.sleep(ahead)
                elif ahead < -MAX_REALTIME_LAG:
                    # Fallen behind (a busy host): go on from here at speed_factor rather than
                    # race to catch up, as a real robot's time would. Caught up at full speed,
                    # 2 s of sim time once passed in 1 s of wall time, and plans computed
                    # meanwhile arrived seconds stale.
                    wall_start, sim_start = now, emulator.time

    def _publish_due(self, t: float) -> None:
        r = self.rates
        if r["clock_rate"].due(t):
            self.pub_clock.publish(Clock(clock=to_time(t)))
        if r["joint_state_rate"].due(t):
            self._publish_joint_state(t)
        if r["wrench_rate"].due(t):
            self._publish_wrench(t)
        if r["mocap_rate"].due(t):
            self._publish_mocap(t)
        if r["ground_truth_rate"].due(t):
            self._publish_ground_truth(t)
        if r["status_rate"].due(t):
            self._publish_status(t)

    def _publish_all(self, t: float) -> None:
        self.pub_clock.publish(Clock(clock=to_time(t)))
        self._publish_joint_state(t)
        self._publish_wrench(t)
        self._publish_mocap(t)
        self._publish_ground_truth(t)
        self._publish_status(t)

    def _prepare_messages(self) -> None:
        """Messages published at high rates are built once and updated in place: building
        rclpy messages costs more than publishing them."""
        self._joint_msg = JointState(name=list(panda.JOINT_NAMES))
        self._wrench_msg = WrenchStamped()
        self._wrench_msg.header.frame_id = WORLD_FRAME
        self._mocap_msg = MocapFrame(bodies=[MocapBody(name=n) for n in self.mocap.names])
        self._mocap_msg.header.frame_id = WORLD_FRAME
        self._mocap_moment: tuple[float, bool] | None = None  # (time, blackout) of that frame
        self._truth_msg = ObjectStateArray(objects=[
            ObjectState(name=n, source=ObjectState.SOURCE_OBSERVED) for n in self.mocap.names])
        self._truth_msg.header.frame_id = WORLD_FRAME
        self._velocity = np.zeros(6)

    def _publish_joint_state(self, t: float) -> None:
        q, qd, tau = self.emulator.joint_state()
        msg = self._joint_msg
        set_stamp(msg.header.stamp, t)
        msg.position, msg.velocity, msg.effort = q.tolist(), qd.tolist(), tau.tolist()
        self.pub_joints.publish(msg)

    def _publish_wrench(self, t: float) -> None:
        msg = self._wrench_msg
        set_stamp(msg.header.stamp, t)
        set_xyz(msg.wrench.force, self.emulator.external_force)
        set_xyz(msg.wrench.torque, self.emulator.external_torque)
        self.pub_wrench.publish(msg)

    def _publish_mocap(self, t: float) -> None:
        msg = self._mocap_msg
        moment = (t, self.mocap_blackout)
        if moment == self._mocap_moment:
            # Republished while waiting: the same frame again. A new reading would draw new
            # noise, and the noise of every later frame would depend on how long it waited.
            self.pub_mocap.publish(msg)
            return
        self._mocap_moment = moment
        self.frame_number += 1
        msg.frame_number = self.frame_number
        set_stamp(msg.header.stamp, t)
        if self.mocap_blackout:  # the poses stay the last reported, as a lost body's do
            for body in msg.bodies:
                body.valid = False
        else:
            for body, reading in zip(msg.bodies, self.mocap.read(self.world.data), strict=True):
                set_pose(body.pose, reading.pos, reading.quat)
                body.valid = bool(reading.valid)
        self.pub_mocap.publish(msg)

    def _publish_ground_truth(self, t: float) -> None:
        model, d = self.world.model, self.world.data
        msg = self._truth_msg
        set_stamp(msg.header.stamp, t)
        velocity = self._velocity
        for state, body in zip(msg.objects, self.mocap.body_ids, strict=True):
            body = int(body)
            set_pose(state.pose, d.xpos[body], d.xquat[body])
            # world-frame velocity: (angular, linear), as MuJoCo returns it
            mujoco.mj_objectVelocity(model, d, mujoco.mjtObj.mjOBJ_BODY, body, velocity, 0)
            set_xyz(state.twist.angular, velocity[:3])
            set_xyz(state.twist.linear, velocity[3:])
        self.pub_truth.publish(msg)

    def _publish_status(self, t: float) -> None:
        e = self.emulator
        pump = PumpState(state=e.pump.state, attached_object=e.pump.attached_object,
                         pull_force=float(e.pump.pull_force), moment=float(e.pump.moment),
                         vacuum_level=0.0 if e.pump.state == 0 else 600.0)
        if e.pump.state == PumpState.STATE_DETACHED:
            pump.error = e.fault
        pump.header.stamp = to_time(t)
        self.pub_pump.publish(pump)
        if e.force_stopped:
            mode = RobotStatus.MODE_FORCE_STOP
        elif e.trajectory is not None and t - e.last_command_time <= e.config.command_timeout:
            mode = RobotStatus.MODE_TRACKING
        else:
            mode = RobotStatus.MODE_HOLDING
        limit = e.config.force_limit
        status = RobotStatus(mode=mode, fault=e.fault if e.force_stopped else "",
                             external_force=float(np.linalg.norm(e.external_force)),
                             force_limit=0.0 if math.isinf(limit) else float(limit))
        status.header.stamp = to_time(t)
        self.pub_status.publish(status)

    # ---- commands ------------------------------------------------------------------------------
    def _on_trajectory(self, msg: JointTrajectory) -> None:
        points = [dict(time=from_time(pt.time_from_start), positions=list(pt.positions),
                       velocities=list(pt.velocities), efforts=list(pt.effort))
                  for pt in msg.points]
        stamp = from_time(msg.header.stamp)
        with self._lock:
            now = self.emulator.time
            start = stamp if stamp > 0 else now  # stamp 0: start now (as ros2_control does)
            try:
                trajectory = self.emulator.validate(list(msg.joint_names), points, start)
                if stamp > 0 and start <= self.scene_start + 1e-6:
                    # Made from a state of the previous scene (up to the moment of the reset)
                    # and still in flight then: it would move the arm while the new one settles.
                    raise TrajectoryError(
                        f"stamped {start:.3f} s, not after the current scene began at "
                        f"{self.scene_start:.3f} s")
                # A plan stamped longer ago than the command timeout (an overrunning planner)
                # was made for a state the robot has left: following it would jump ahead.
                age = now - start
                if age > self.emulator.config.command_timeout:
                    raise TrajectoryError(
                        f"stale: stamped {age:.3f} s ago, more than controller.command_timeout")
                # One stamped ahead of the clock was not planned from any state the robot had,
                # and in lockstep it would let physics run on unwatched until that time.
                if -age > float(self.params["max_future"]):
                    raise TrajectoryError(
                        f"stamped {-age:.3f} s ahead of the clock ({now:.3f} s), more than "
                        f"controller.max_future")
            except TrajectoryError as error:
                self._rejections += 1
                self.get_logger().warn(
                    f"trajectory rejected, keeping the last valid command: {error}",
                    throttle_duration_sec=1.0)
                return
            self.emulator.command(trajectory)
            self.last_command_stamp = max(self.last_command_stamp, start)
        self._wake.set()

    # ---- services ------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        try:
            if request.scene_file:
                scene = Scene.load(request.scene_file)
            else:
                scene = generate_scene(int(request.seed), self._catalogue())
            with self._lock:
                self._load_scene(scene, request.scene_file)
                if self.params["mode"] == "lockstep" and not self.paused:
                    # The lead a new scene may run before its first command, run here in one
                    # go: left to the physics thread, it ran as many of those steps as it
                    # managed before a caller's pause, and the settled scene differed by
                    # microns from run to run.
                    steps = int(round(float(self.params["lockstep_lead"])
                                      / self.world.model.opt.timestep))
                    self.emulator.step(steps)
                self._publish_scene()
        # TypeError: a value of the wrong kind; FatalError: a scene that overflows MuJoCo.
        except (OSError, ValueError, KeyError, TypeError, RuntimeError,
                mujoco.FatalError) as error:
            response.success = False
            response.message = f"reset failed, scene unchanged: {error}"
            return response
        response.success = True
        response.message = f"scene {scene.scene_id} loaded"
        self.get_logger().info(f"reset to scene {scene.scene_id} at t={self.scene_start:.3f} s")
        response.scene = scene_description(scene, request.scene_file)
        return response

    def _on_pause(self, request, response):
        with self._lock:
            self.paused = bool(request.data)
        response.success, response.message = True, "paused" if request.data else "running"
        self._wake.set()
        return response

    def _on_step(self, request, response):
        with self._lock:
            if not self.paused:
                response.success = False
                response.message = "step needs a paused simulation (call ~/pause first)"
                return response
            steps = max(1, int(request.steps))
            target = self.emulator.time + steps * self.world.model.opt.timestep
            self.pending_steps += steps
        self._wake.set()
        deadline = time.monotonic() + 30.0 + steps * 1e-3
        while time.monotonic() < deadline:
            with self._lock:
                if self.pending_steps == 0:
                    break
            time.sleep(0.001)
        with self._lock:
            response.success = self.pending_steps == 0
            response.message = f"stepped to {self.emulator.time:.4f} s" if response.success \
                else "stepping did not finish in time"
            response.sim_time = to_time(self.emulator.time if response.success else target)
        return response

    def _on_speed_factor(self, request, response):
        factor = float(request.speed_factor)
        if not math.isfinite(factor) or factor < 0:
            response.success = False
            response.message = f"speed factor must be finite and >= 0, got {factor}"
            return response
        with self._lock:
            self.speed_factor = factor
        response.success = True
        response.message = f"speed factor {factor:g}" + (" (as fast as possible)"
                                                         if factor == 0 else "")
        return response

    def _on_pump(self, request, response):
        with self._lock:
            if request.command == SetPump.Request.COMMAND_VACUUM:
                wanted = request.object_name
                if wanted and wanted != self.world.held_name:
                    response.success = False
                    response.message = (f"the pump can hold only {self.world.held_name!r}, "
                                        f"not {wanted!r}")
                else:
                    response.message = self.emulator.vacuum()
                    response.success = self.emulator.pump.state == PumpState.STATE_HOLDING
            elif request.command in (SetPump.Request.COMMAND_DROP_OFF,
                                     SetPump.Request.COMMAND_STOP):
                response.message = self.emulator.drop_off()
                response.success = self.world.pump_weld >= 0
            else:
                response.success = False
                response.message = f"unknown pump command {request.command}"
            e = self.emulator
            response.state = PumpState(state=e.pump.state, attached_object=e.pump.attached_object)
        return response

    def _on_mocap_blackout(self, request, response):
        """Fault injection: every mocap body invalid (all cameras lost) until switched off."""
        with self._lock:
            self.mocap_blackout = bool(request.data)
        self.get_logger().warn("mocap blackout: every body invalid" if request.data
                               else "mocap blackout over")
        response.success = True
        response.message = "mocap blackout on" if request.data else "mocap blackout off"
        return response

    def _on_clear_fault(self, request, response):
        with self._lock:
            was = self.emulator.fault
            self.emulator.clear_fault()
        response.success, response.message = True, f"cleared: {was}" if was else "no fault"
        return response

    def _on_render(self, request, response):
        camera = request.camera or "overhead"
        path, refusal = self._render_path(request.path, camera)
        if refusal:
            response.success, response.message = False, f"render refused: {refusal}"
            return response
        try:
            with self._lock:
                render_png(self.world.model, self.world.data, path, camera,
                           int(request.width) or 640, int(request.height) or 480)
        except (ValueError, OSError, RuntimeError) as error:
            response.success, response.message = False, f"render failed: {error}"
            return response
        response.success, response.message, response.path = True, "rendered", str(path)
        return response

    def _render_path(self, requested: str, camera: str) -> tuple[Path | None, str]:
        """The file a render goes to, inside render.output_dir (a service must not write
        anywhere it is asked to), or the reason it is refused."""
        folder = Path(self.params["output_dir"]).resolve()
        if not requested:
            return folder / f"{camera}_{self.emulator.time:08.3f}.png", ""
        path = (folder / requested).resolve()  # an absolute request replaces the folder
        if not path.is_relative_to(folder):
            return None, f"{requested!r} is outside render.output_dir ({folder})"
        if path.suffix.lower() != ".png":
            return None, f"{requested!r} is not a .png file"
        return path, ""

    def destroy_node(self):
        self._running = False
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        return super().destroy_node()


def main(args=None):
    run_node(HardwareNode, "hardware", executor_threads=2, args=args)


if __name__ == "__main__":
    main()
