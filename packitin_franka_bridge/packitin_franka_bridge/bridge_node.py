"""The franka bridge node: our graph's hardware interface on top of franka_ros2.

It presents to the planner, MPC and estimator the topics and services the hardware emulator
presents (same names and types) and maps them onto franka_ros2's standard-message interfaces:

- robot state in: franka's JointState (arm joints picked and renamed, fingers ignored) and the
  robot state broadcaster's external wrench, republished as /joint_states and /external_wrench;
- commands out: /joint_trajectory checked (joint, velocity and torque limits, NaN, stale or
  far-off plans, a latched force stop) and forwarded to the joint_trajectory_controller with
  franka's joint names; a command that fails a check is not sent, a stop (hold the measured
  position now) is;
- the pump: /pump/set onto a vacuum backend (std_srvs services in the style of Franka's vacuum
  gripper actions), its errors and a lost part in /pump/state;
- mocap in: per-body PoseStamped topics or one PoseArray, to /mocap/frames in the world frame
  with validity from staleness;
- /robot_status, and /scene (latched) from a scene file when one is given.

dry_run does all of it but publish commands or call the pump: what would be sent is logged.
Every name is a parameter; franka-side defaults are relative, so `-r __ns:=/<ns>` follows a
namespaced franka_ros2 while our graph's absolute names stay. See the README's "Running on
a real Panda".

Run: packitin_franka_bridge --ros-args --params-file <share>/config/franka_bridge.yaml
"""

from __future__ import annotations

import math
import sys
import threading

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PoseArray, PoseStamped, WrenchStamped
from rclpy._rclpy_pybind11 import RCLError
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from packitin_core.messages import scene_description
from packitin_core.poses import PoseError
from packitin_core.ros_util import (
    LATCHED,
    SENSOR,
    declare,
    declare_pose_topics,
    from_pose,
    from_time,
    run_node,
    set_pose,
    set_stamp,
    set_xyz,
    to_time,
)
from packitin_franka_bridge.commands import (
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
from packitin_franka_bridge.mocap_relay import MocapRelay, Transform
from packitin_franka_bridge.pump import COMMAND_NAMES, DROP_OFF, STOP, VACUUM, PumpTracker
from packitin_msgs.msg import MocapBody, MocapFrame, PumpState, RobotStatus, SceneDescription
from packitin_msgs.srv import SetPump

BACKENDS = ("trigger", "set_bool", "none")
# Exceptions a malformed message can raise in conversion; anything else is a bug.
BAD_INPUT = (ValueError, TypeError, IndexError, KeyError, OverflowError, AttributeError)


def _duration(seconds: float) -> Duration:
    ns = int(round(seconds * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class FrankaBridgeNode(Node):
    def __init__(self, **kwargs):
        super().__init__("franka_bridge", **kwargs)
        ro = lambda *a, **k: declare(self, *a, read_only=True, **k)
        robot = lambda: Limits.datasheet(self.get_parameter("joint_prefix").value)  # noqa: E731
        self.params = prm = dict(
            dry_run=ro("dry_run", True, "do everything but publish commands or call the pump; "
                       "log what would be sent"),
            prefix=ro("joint_prefix", "panda_", "franka's joint names are <prefix>joint1..7: "
                      "panda_ or fr3_ (by robot type)"),
            franka_joints=ro("franka.joint_states", "franka/joint_states", "franka's "
                             "sensor_msgs/JointState (or the merged joint_states)"),
            franka_wrench=ro("franka.external_wrench",
                             "franka_robot_state_broadcaster/external_wrench_in_base_frame",
                             "franka's geometry_msgs/WrenchStamped in the base frame"),
            franka_trajectory=ro("franka.trajectory", "joint_trajectory_controller/"
                                 "joint_trajectory", "the joint_trajectory_controller's "
                                 "command topic (effort interface)"),
            out_joints=ro("graph.joint_states", "/joint_states", "our joint states"),
            out_wrench=ro("graph.external_wrench", "/external_wrench", "our external wrench"),
            in_trajectory=ro("graph.trajectory", "/joint_trajectory", "our MPC's trajectories"),
            out_mocap=ro("graph.mocap_frames", "/mocap/frames", "our mocap frames"),
            out_pump=ro("graph.pump_state", "/pump/state", "our pump state"),
            pump_service=ro("graph.pump_set", "/pump/set", "our pump service"),
            out_status=ro("graph.robot_status", "/robot_status", "our robot status"),
            scene_topic=ro("graph.scene", "/scene", "the latched scene (container pose)"),
            world_frame=ro("world_frame", "world", "frame_id of what we publish: franka's "
                           "base frame is our world"),
            scene_file=ro("scene_file", "", "a scene YAML (Scene.save) published latched on "
                          "graph.scene; empty = another node publishes the scene"),
            effort_without_gravity=ro("joint_states.effort_without_gravity", True, "publish "
                                      "measured torques minus the model's gravity, as the "
                                      "emulator's efforts exclude gravity"),
            negate_wrench=ro("wrench.negate", True, "franka's estimate is the wrench the "
                             "robot exerts; ours is the one acting on the tool"),
            includes_gravity=ro("commands.effort_includes_gravity", CheckConfig.includes_gravity,
                                "our trajectories' "
                                "efforts include gravity: remove it (the Panda model's)"),
            max_plan_age=ro("commands.max_plan_age", CheckConfig.max_plan_age,
                            "s a plan's stamp may lag the "
                            "robot's time", low=0.001, high=10.0),
            max_future=ro("commands.max_future", CheckConfig.max_future,
                          "s a plan's stamp may lead the robot's "
                          "time", low=0.0, high=10.0),
            workspace_low=ro("workspace.low", list(CheckConfig.workspace_low), "m, base frame: "
                             "the lowest x, y, z of the box the tool tip stays in"),
            workspace_high=ro("workspace.high", list(CheckConfig.workspace_high), "m: its "
                              "highest x, y, z (a plan leaving it is refused)"),
            # What the robot's joint_trajectory_controller (ros2_controllers) accepts:
            send_effort=ro("commands.send_effort", True, "send plans' efforts, as feed-forward "
                           "on the controller's effort interface: ros2_controllers >= 4.22.0 "
                           "(Jazzy); false for Humble and Jazzy before 4.22.0, whose controller "
                           "refuses trajectories with efforts (stops and holds carry none)"),
            zero_final_velocity=ro("commands.zero_final_velocity", True, "send a plan's last "
                                   "point at rest: the controller's "
                                   "allow_nonzero_velocity_at_trajectory_end is false by "
                                   "default on Jazzy, refusing anything else"),
            stop_deceleration=ro("commands.stop_deceleration", 5.0, "rad/s^2 a stop slows the "
                                 "fastest joint at (the others in step) before holding",
                                 low=0.01, high=100.0),
            max_hold_jump=ro("commands.max_hold_jump", CheckConfig.max_hold_jump, "rad a "
                             "one-point plan (a hold) may be from the measured joints",
                             low=0.0, high=6.3),
            max_plan_jump=ro("commands.max_plan_jump", CheckConfig.max_plan_jump, "rad a new "
                             "plan may be from the running plan now", low=0.0, high=6.3),
            max_start_error=ro("commands.max_start_error", CheckConfig.max_start_error,
                               "rad between the plan now and "
                               "the measured joints", low=0.001, high=6.3),
            position_margin=ro("commands.position_margin", CheckConfig.position_margin,
                               "rad kept clear of the joint "
                               "limits", low=0.0, high=0.5),
            step_velocity_tolerance=ro("commands.step_velocity_tolerance",
                                       CheckConfig.step_velocity_tolerance,
                                       "x the velocity "
                                       "limit that successive points may imply", low=1.0,
                                       high=10.0),
            command_timeout=ro("commands.timeout", 0.25, "s without a new plan while one runs "
                               "before a stop is sent", low=0.01, high=10.0),
            state_timeout=ro("commands.state_timeout", 0.1, "s without franka joint states "
                             "after which commands are refused", low=0.001, high=10.0),
            # default: the datasheet of the robot type joint_prefix names (declared above)
            lower=ro("limits.lower", robot().lower.tolist(), "rad (default: joint_prefix's "
                     "robot's datasheet, Panda or FR3)"),
            upper=ro("limits.upper", robot().upper.tolist(), "rad (default: its datasheet)"),
            velocity=ro("limits.velocity", robot().velocity.tolist(), "rad/s (its datasheet)"),
            torque=ro("limits.torque", robot().torque.tolist(), "Nm (its datasheet)"),
            force_limit=ro("safety.force_limit", 30.0, "N of external force that latches a "
                           "force stop until ~/clear_fault; 0 = off", low=0.0, high=1e4),
            backend=ro("pump.backend", "trigger", "trigger: vacuum / dropoff / stop "
                       "std_srvs/Trigger services; set_bool: one std_srvs/SetBool (true = "
                       "vacuum); none", choices=BACKENDS),
            vacuum_service=ro("pump.vacuum_service", "vacuum_gripper/vacuum", "Trigger"),
            dropoff_service=ro("pump.dropoff_service", "vacuum_gripper/dropoff", "Trigger"),
            stop_service=ro("pump.stop_service", "vacuum_gripper/stop", "Trigger"),
            set_bool_service=ro("pump.set_bool_service", "vacuum_gripper/set_vacuum",
                                "SetBool"),
            part_present_topic=ro("pump.part_present_topic", "", "std_msgs/Bool from the "
                                  "backend; empty = none (vacuum success means holding)"),
            vacuum_topic=ro("pump.vacuum_topic", "", "std_msgs/Float64, vacuum in mbar; "
                            "empty = none"),
            min_vacuum=ro("pump.min_vacuum", 0.0, "mbar below which a held part counts as "
                          "lost (with pump.vacuum_topic); 0 = off", low=0.0, high=1000.0),
            pump_timeout=ro("pump.timeout", 3.0, "s to wait for the backend", low=0.01,
                            high=60.0),
            held_object=ro("pump.held_object", "", "name of the held object; empty = the "
                           "scene's object to pack"),
            mocap_array=ro("mocap.array_topic", "", "geometry_msgs/PoseArray of "
                           "pose_topics.bodies in order (NaN or zero quaternion = lost) "
                           "instead of per-body topics; empty = per-body"),
            mocap_rate=ro("mocap.rate", 120.0, "Hz of /mocap/frames", low=1.0, high=1000.0),
            mocap_timeout=ro("mocap.timeout", 0.1, "s without a fresh pose: invalid",
                             low=0.001, high=10.0),
            container_body=ro("mocap.container_body", "", "the container's rigid body: poses "
                              "are registered through it (the scene's container pose); empty "
                              "= use mocap.transform"),
            mocap_transform=ro("mocap.transform", [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                               "pose of the mocap frame in the world: x y z qw qx qy qz"),
            quaternion_tolerance=ro("mocap.quaternion_tolerance", 0.01, "| |q| - 1 | beyond "
                                    "which a pose is dropped", low=1e-6, high=0.5),
            status_rate=ro("rates.status", 50.0, "Hz of /robot_status and /pump/state",
                           low=1.0, high=1000.0),
            log_throttle=ro("log_throttle", 2.0, "s between two warnings of the same kind",
                            low=0.0, high=3600.0),
        )
        prm["pose_format"], prm["pose_bodies"] = declare_pose_topics(
            self, "mocap bodies: our object names, the held one and mocap.container_body; "
            "[''] = no mocap")
        # Python's default 5 ms switch interval starves the other executor threads of a
        # shared process (in-process graphs): see the estimator node.
        if sys.getswitchinterval() > 2e-4:
            sys.setswitchinterval(1e-4)

        self.names = JointNameMap(prm["prefix"])
        self.limits = Limits(*(np.asarray(prm[k], float) for k in
                               ("lower", "upper", "velocity", "torque")))
        workspace = (tuple(float(v) for v in prm["workspace_low"]),
                     tuple(float(v) for v in prm["workspace_high"]))
        if len(workspace[0]) != 3 or len(workspace[1]) != 3 or not all(
                math.isfinite(a) and math.isfinite(b) and a < b
                for a, b in zip(*workspace, strict=True)):
            raise ValueError(f"workspace.low and workspace.high must be 3 finite numbers each, "
                             f"low < high: got {workspace}")
        self.checks = CheckConfig(
            max_plan_age=float(prm["max_plan_age"]), max_future=float(prm["max_future"]),
            max_start_error=float(prm["max_start_error"]),
            max_hold_jump=float(prm["max_hold_jump"]),
            max_plan_jump=float(prm["max_plan_jump"]),
            workspace_low=workspace[0], workspace_high=workspace[1],
            position_margin=float(prm["position_margin"]),
            step_velocity_tolerance=float(prm["step_velocity_tolerance"]),
            includes_gravity=bool(prm["includes_gravity"]))
        self.gravity = GravityModel()
        self.dry_run = bool(prm["dry_run"])
        fmt, bodies = prm["pose_format"], prm["pose_bodies"]
        try:
            topics = {b: fmt.format(body=b) for b in bodies}
        except (KeyError, IndexError, ValueError) as error:
            raise ValueError(f"pose_topics.format {fmt!r}: {error!r}") from None
        if len(set(topics.values())) < len(topics) and not prm["mocap_array"]:
            raise ValueError(f"pose_topics.format {fmt!r} needs {{body}} for several bodies")
        scene = self._load_scene(prm["scene_file"]) if prm["scene_file"] else None
        self.relay = MocapRelay(bodies, float(prm["mocap_timeout"]),
                                container_body=prm["container_body"],
                                mocap_in_world=Transform.from_list(prm["mocap_transform"]),
                                quaternion_tolerance=float(prm["quaternion_tolerance"]))
        if prm["container_body"] and prm["container_body"] not in bodies:
            raise ValueError("mocap.container_body must be one of pose_topics.bodies")
        self._check_names()

        self._pump_lock = threading.Lock()
        self.pump = PumpTracker(held_object=prm["held_object"],
                                part_sensor=bool(prm["part_present_topic"]),
                                min_vacuum=float(prm["min_vacuum"]))
        self._arm = None                  # latest ArmState, our order
        self._arm_received = -math.inf    # when it came (the node's clock)
        self.robot_clock = RobotClock()
        self._force = 0.0
        self._wrench_received = -math.inf  # when the last finite wrench came (node clock)
        self._running_plan = None          # the last plan sent (running until _plan_end)
        self.force_stop = ""              # why, while latched
        self._stop_q: np.ndarray | None = None  # held by the latest stop, until a good plan
        self._plan_received = None        # node time of the latest forwarded plan
        self._plan_end = -math.inf        # node time at which it ends
        self.sent = {"plan": 0, "stop": 0}
        self.would_send = {"plan": 0, "stop": 0}
        self.rejected: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self._loggers = {}

        self.pub_joints = self.create_publisher(JointState, prm["out_joints"], 10)
        self.pub_wrench = self.create_publisher(WrenchStamped, prm["out_wrench"], 10)
        self.pub_mocap = self.create_publisher(MocapFrame, prm["out_mocap"], 10)
        self.pub_pump = self.create_publisher(PumpState, prm["out_pump"], 10)
        self.pub_status = self.create_publisher(RobotStatus, prm["out_status"], 10)
        self.pub_franka = self.create_publisher(JointTrajectory, prm["franka_trajectory"], 10)
        self.create_subscription(JointState, prm["franka_joints"], self._on_joints, SENSOR)
        self.create_subscription(WrenchStamped, prm["franka_wrench"], self._on_wrench, SENSOR)
        self.create_subscription(JointTrajectory, prm["in_trajectory"], self._on_trajectory, 10)
        self.create_subscription(SceneDescription, prm["scene_topic"], self._on_scene, LATCHED)
        if prm["mocap_array"]:
            self.create_subscription(PoseArray, prm["mocap_array"], self._on_pose_array, SENSOR)
        else:
            for body in self.relay.tracked:
                self.create_subscription(PoseStamped, topics[body],
                                         lambda msg, b=body: self._on_pose(b, msg), SENSOR)
        if prm["part_present_topic"]:
            self.create_subscription(Bool, prm["part_present_topic"], self._on_part, 10)
        if prm["vacuum_topic"]:
            self.create_subscription(Float64, prm["vacuum_topic"], self._on_vacuum, 10)

        # The pump service waits for the backend's answer, which another group delivers.
        self._pump_group = ReentrantCallbackGroup()
        self._backend_group = MutuallyExclusiveCallbackGroup()
        self._backend = self._make_backend()
        self.create_service(SetPump, prm["pump_service"], self._on_pump_set,
                            callback_group=self._pump_group)
        self.create_service(Trigger, "~/clear_fault", self._on_clear_fault)
        # The watchdog (stops a plan left without inputs or successor) in a group of its own:
        # a burst of commands or inputs must not hold it up (the executor has two threads).
        self.create_timer(1.0 / float(prm["status_rate"]), self._on_status_timer,
                          callback_group=MutuallyExclusiveCallbackGroup())
        if self.relay.bodies:
            self._mocap_msg = MocapFrame(bodies=[MocapBody(name=n) for n in self.relay.bodies])
            self._mocap_msg.header.frame_id = prm["world_frame"]
            self.frame_number = 0
            self.create_timer(1.0 / float(prm["mocap_rate"]), self._on_mocap_timer)
        self._joint_msg = JointState(name=list(self.names.ours))
        self._wrench_msg = WrenchStamped()
        self._wrench_msg.header.frame_id = prm["world_frame"]
        if scene is not None:
            self._publish_scene(scene, prm["scene_file"])
        self.get_logger().info(
            f"{'DRY RUN: nothing is sent; ' if self.dry_run else ''}franka joints "
            f"{self.names.franka[0]}..7 on {prm['franka_joints']}, commands to "
            f"{prm['franka_trajectory']}, pump backend {prm['backend']}, mocap bodies "
            f"{self.relay.bodies or 'none'}")

    # ---- set-up ----------------------------------------------------------------------------
    def _check_names(self) -> None:
        """Refuse a configuration whose franka side is our own topic (a loop)."""
        prm = self.params
        resolve = getattr(self, "resolve_topic_name", lambda name: name)
        pairs = (("franka.joint_states", "franka_joints", "out_joints"),
                 ("franka.external_wrench", "franka_wrench", "out_wrench"),
                 ("franka.trajectory", "franka_trajectory", "in_trajectory"))
        for label, franka, ours in pairs:
            if resolve(prm[franka]) == resolve(prm[ours]):
                raise ValueError(f"{label} resolves to our own {resolve(prm[ours])}: run "
                                 "franka_ros2 in a namespace or remap it")

    @staticmethod
    def _load_scene(path: str):
        """A bad file is a start-up error (run_node: one line, exit 2)."""
        from packitin_core.scene import Scene

        try:
            return Scene.load(path)
        except OSError:
            raise
        except Exception as error:  # YAML, missing keys, wrong types: all one message
            raise ValueError(f"scene_file {path}: {' '.join(str(error).split())}") from None

    def _publish_scene(self, scene, path: str) -> None:
        msg = scene_description(scene, path)
        msg.header.frame_id = self.params["world_frame"]
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_scene = self.create_publisher(SceneDescription, self.params["scene_topic"],
                                               LATCHED)
        self.pub_scene.publish(msg)

    def _make_backend(self) -> dict:
        """Command -> (client, request factory, service name) of the pump backend."""
        prm = self.params
        kind = prm["backend"]
        group = self._backend_group
        if kind == "trigger":
            out = {}
            for command, key in ((VACUUM, "vacuum_service"), (DROP_OFF, "dropoff_service"),
                                 (STOP, "stop_service")):
                client = self.create_client(Trigger, prm[key], callback_group=group)
                out[command] = (client, Trigger.Request, prm[key])
            return out
        if kind == "set_bool":
            client = self.create_client(SetBool, prm["set_bool_service"], callback_group=group)
            name = prm["set_bool_service"]
            return {VACUUM: (client, lambda: SetBool.Request(data=True), name),
                    DROP_OFF: (client, lambda: SetBool.Request(data=False), name),
                    STOP: (client, lambda: SetBool.Request(data=False), name)}
        return {}

    # ---- logging ---------------------------------------------------------------------------
    def _kind_logger(self, kind: str):
        logger = self._loggers.get(kind)
        if logger is None:
            logger = self._loggers[kind] = self.get_logger().get_child(kind)
        return logger

    def _drop(self, reason: str, text: str) -> None:
        """Bad input: counted, logged (rate-limited per kind) and dropped."""
        count = self.dropped[reason] = self.dropped.get(reason, 0) + 1
        self._kind_logger(reason).warn(f"dropped ({count} so far): {text}",
                                       throttle_duration_sec=float(self.params["log_throttle"]))

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _robot_now(self) -> float:
        """The robot's clock now, reckoned from the least delayed recent joint state."""
        now = self._now()
        robot = self.robot_clock.now(now)
        return now if robot is None else robot

    def _state_age(self) -> float:
        return self._now() - self._arm_received

    def _wrench_stale(self) -> str:
        """Why the force limit cannot be watched (no fresh wrench), or ""."""
        if float(self.params["force_limit"]) <= 0.0:
            return ""
        age = self._now() - self._wrench_received
        if age <= float(self.params["state_timeout"]):
            return ""
        where = self.params["franka_wrench"]
        return (f"no fresh external wrench on {where} (latest {age:.2f} s ago): the force "
                f"limit cannot be watched" if math.isfinite(age)
                else f"no external wrench yet on {where}: the force limit cannot be watched")

    # ---- robot state in --------------------------------------------------------------------
    def _on_joints(self, msg: JointState) -> None:
        try:
            arm = arm_state(self.names, msg.name, msg.position, msg.velocity, msg.effort)
            stamp = from_time(msg.header.stamp)
        except BridgeInputError as error:
            self._drop(error.reason, str(error))
            return
        except BAD_INPUT as error:
            self._drop("joint_state", f"malformed joint state: {error}")
            return
        self._arm, self._arm_received = arm, self._now()
        if stamp > 0:  # an unstamped state says nothing of the robot's clock
            self.robot_clock.add(stamp, self._arm_received)
        out = self._joint_msg
        out.header.stamp = msg.header.stamp
        out.position, out.velocity = arm.q.tolist(), arm.qd.tolist()
        effort = arm.effort - self.gravity.torques(arm.q) \
            if self.params["effort_without_gravity"] and len(msg.effort) else arm.effort
        out.effort = effort.tolist()
        self._publish(self.pub_joints, out)

    def _on_wrench(self, msg: WrenchStamped) -> None:
        f, t = msg.wrench.force, msg.wrench.torque
        values = np.array([f.x, f.y, f.z, t.x, t.y, t.z], dtype=float)
        if not np.all(np.isfinite(values)):
            self._drop("wrench_nan", "external wrench contains NaN or inf")
            return
        self._wrench_received = self._now()
        if self.params["negate_wrench"]:
            values = -values
        out = self._wrench_msg
        out.header.stamp = msg.header.stamp
        set_xyz(out.wrench.force, values[:3])
        set_xyz(out.wrench.torque, values[3:])
        self._publish(self.pub_wrench, out)
        self._force = float(np.linalg.norm(values[:3]))
        limit = float(self.params["force_limit"])
        if 0 < limit < self._force and not self.force_stop:
            self.force_stop = f"external force {self._force:.1f} N beyond the limit {limit:g} N"
            self.get_logger().error(f"force stop: {self.force_stop}; commands refused until "
                                    "~/clear_fault")
            self._send_stop()

    # ---- commands out ----------------------------------------------------------------------
    def _on_trajectory(self, msg: JointTrajectory) -> None:
        if self.force_stop:
            self._reject("force_stop", f"force stop ({self.force_stop}); call ~/clear_fault")
            return
        if self._arm is None or self._state_age() > float(self.params["state_timeout"]):
            self._reject("no_state", f"no fresh joint states on {self.params['franka_joints']}"
                         f" (latest {self._state_age():.2f} s ago)" if self._arm is not None
                         else f"no joint states yet on {self.params['franka_joints']}")
            return
        stale_wrench = self._wrench_stale()
        if stale_wrench:
            self._reject("stale_wrench", stale_wrench)
            return
        try:
            points = [dict(time=from_time(pt.time_from_start), positions=list(pt.positions),
                           velocities=list(pt.velocities), efforts=list(pt.effort))
                      for pt in msg.points]
            running = self._running_plan if self._plan_received is not None \
                and self._now() < self._plan_end else None
            plan = check_command(list(msg.joint_names), points, from_time(msg.header.stamp),
                                 self._robot_now(), self._arm.q, self.limits, self.checks,
                                 self.gravity, running)
        except BridgeInputError as error:
            self._reject(error.reason, str(error))
            return
        except BAD_INPUT as error:
            self._reject("trajectory", f"malformed trajectory: {error}")
            return
        self._stop_q = None
        self._send(plan, msg.header.stamp, "plan")
        now = self._now()
        self._plan_received = now
        self._running_plan = plan
        self._plan_end = now + plan.end_time - self._robot_now()

    def _reject(self, reason: str, text: str) -> None:
        """A command that failed a check: not sent; a stop is."""
        count = self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self._kind_logger(reason).warn(f"command refused ({count} so far), stopping: {text}",
                                       throttle_duration_sec=float(self.params["log_throttle"]))
        self._send_stop()

    def _send_stop(self) -> None:
        """Slow the robot to rest from where it is and how it moves, at
        commands.stop_deceleration, then hold (or hold where the previous stop came to rest)."""
        self._plan_received, self._plan_end = None, -math.inf
        if self._stop_q is not None:
            stop = stop_command(self._stop_q, self.limits)
        elif self._arm is not None:
            stop = stop_command(self._arm.q, self.limits, self._arm.qd,
                                float(self.params["stop_deceleration"]))
        else:
            self._kind_logger("no_stop").warn("cannot stop: no joint state yet (the "
                                              "controller holds on its own)",
                                              throttle_duration_sec=2.0)
            return
        self._stop_q = stop.positions[-1]
        self._send(stop, None, "stop")

    def _send(self, plan, stamp, kind: str) -> None:
        msg = JointTrajectory(joint_names=list(self.names.franka))
        if stamp is not None:
            msg.header.stamp = stamp
        efforts = kind == "plan" and self.params["send_effort"]  # a stop's are zeros
        last = len(plan.times) - 1 if self.params["zero_final_velocity"] else -1
        msg.points = [JointTrajectoryPoint(positions=plan.positions[i].tolist(),
                                           velocities=[0.0] * 7 if i == last
                                           else plan.velocities[i].tolist(),
                                           effort=plan.efforts[i].tolist() if efforts else [],
                                           time_from_start=_duration(float(t)))
                      for i, t in enumerate(plan.times)]
        if self.dry_run:
            self.would_send[kind] += 1
            self._kind_logger(f"dry_run_{kind}").info(
                f"dry run: would send {kind} #{self.would_send[kind]} to "
                f"{self.params['franka_trajectory']}: {describe(plan)}",
                throttle_duration_sec=1.0)
            return
        self._publish(self.pub_franka, msg)
        self.sent[kind] += 1

    def _on_clear_fault(self, request, response):
        was, self.force_stop = self.force_stop, ""
        response.success, response.message = True, f"cleared: {was}" if was else "no fault"
        return response

    # ---- the pump --------------------------------------------------------------------------
    def _on_pump_set(self, request, response):
        command = int(request.command)
        held = self.pump.held_object
        if command not in COMMAND_NAMES:
            response.success, response.message = False, f"unknown pump command {command}"
        elif command == VACUUM and request.object_name and held and \
                request.object_name != held:
            response.success = False
            response.message = f"the pump can hold only {held!r}, not {request.object_name!r}"
        elif command not in self._backend:
            response.success = False
            response.message = "no pump backend configured (pump.backend: none)"
            with self._pump_lock:
                self.pump.commanded(command, False, response.message)
        elif self.dry_run:
            service = self._backend[command][2]
            response.success = False
            response.message = f"dry run: would call {service} ({COMMAND_NAMES[command]})"
            self.get_logger().info(response.message)
        else:
            client, make_request, service = self._backend[command]
            ok, text = self._call_backend(client, make_request(), service)
            with self._pump_lock:
                self.pump.commanded(command, ok, text, request.object_name)
            response.success, response.message = ok, text
            if not ok:
                self.get_logger().error(f"pump {COMMAND_NAMES[command]} failed: {text}")
        with self._pump_lock:
            response.state = self.pump.message()
        self._publish_pump()
        return response

    def _call_backend(self, client, request, service: str) -> tuple[bool, str]:
        if not client.service_is_ready():
            return False, f"pump backend {service} is not available"
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _: done.set())
        if not done.wait(float(self.params["pump_timeout"])):
            client.remove_pending_request(future)
            return False, f"pump backend {service} did not answer within " \
                          f"{self.params['pump_timeout']:g} s"
        result = future.result()
        if result is None:
            return False, f"pump backend {service} failed: {future.exception()}"
        ok = bool(result.success)
        return ok, result.message or (f"{service}: done" if ok else f"{service}: failed")

    def _on_part(self, msg: Bool) -> None:
        with self._pump_lock:
            self.pump.on_part_present(bool(msg.data))

    def _on_vacuum(self, msg: Float64) -> None:
        if not math.isfinite(msg.data):
            self._drop("vacuum_nan", "vacuum level is NaN or inf")
            return
        with self._pump_lock:
            self.pump.on_vacuum(msg.data)

    def _publish_pump(self) -> None:
        with self._pump_lock:
            msg = self.pump.message()
        msg.header.stamp = self.get_clock().now().to_msg()
        self._publish(self.pub_pump, msg)

    # ---- mocap in --------------------------------------------------------------------------
    def _on_scene(self, msg: SceneDescription) -> None:
        try:
            pos, quat = from_pose(msg.container_pose)
            self.relay.set_container_in_world(Transform.from_list([*pos, *quat]))
        except ValueError as error:
            self._drop("scene", f"scene container pose refused: {error}")
            return
        if not self.params["held_object"] and msg.object_to_pack.name:
            with self._pump_lock:
                self.pump.held_object = msg.object_to_pack.name

    def _on_pose(self, body: str, msg: PoseStamped) -> None:
        self._measure(body, msg.pose, self._now())

    def _on_pose_array(self, msg: PoseArray) -> None:
        bodies = self.params["pose_bodies"]
        if len(msg.poses) != len(bodies):
            self._drop("array_size", f"pose array has {len(msg.poses)} poses for "
                       f"{len(bodies)} bodies {bodies}")
            return
        now = self._now()
        for body, pose in zip(bodies, msg.poses, strict=True):
            pos, quat = from_pose(pose)
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
                self.relay.mark_lost(body)  # drivers send NaN for a lost body
                continue
            self._measure(body, pose, now)

    def _measure(self, body: str, pose, now: float) -> None:
        try:
            pos, quat = from_pose(pose)
            self.relay.add(body, pos, quat, now)
        except PoseError as error:
            self._drop(error.reason, str(error))

    def _on_mocap_timer(self) -> None:
        msg = self._mocap_msg
        now = self._now()
        self.frame_number += 1
        msg.frame_number = self.frame_number
        set_stamp(msg.header.stamp, now)
        for body, reading in zip(msg.bodies, self.relay.frame(now), strict=True):
            set_pose(body.pose, reading.pos, reading.quat)
            body.valid = bool(reading.valid)
        self._publish(self.pub_mocap, msg)

    # ---- status ----------------------------------------------------------------------------
    def _on_status_timer(self) -> None:
        now = self._now()
        stale = self._arm is None or self._state_age() > float(self.params["state_timeout"])
        stale_wrench = self._wrench_stale()
        running = self._plan_received is not None and now < self._plan_end
        if running and (stale or stale_wrench
                        or now - self._plan_received > self.params["command_timeout"]):
            why = "no joint states" if stale else "no fresh external wrench" if stale_wrench \
                else "no new plan within commands.timeout"
            self._kind_logger("command_timeout").warn(f"{why} while a plan runs: stopping",
                                                      throttle_duration_sec=2.0)
            self._send_stop()
            running = False
        status = RobotStatus(external_force=self._force,
                             force_limit=float(self.params["force_limit"]))
        if self.force_stop:
            status.mode, status.fault = RobotStatus.MODE_FORCE_STOP, self.force_stop
        elif stale:
            status.mode = RobotStatus.MODE_ERROR
            status.fault = (f"no joint states on {self.params['franka_joints']} for "
                            f"{self._state_age():.1f} s" if self._arm is not None else
                            f"no joint states yet on {self.params['franka_joints']}")
        elif stale_wrench:
            status.mode, status.fault = RobotStatus.MODE_ERROR, stale_wrench
        elif running and not self.dry_run and \
                now - self._plan_received <= self.params["command_timeout"]:
            status.mode = RobotStatus.MODE_TRACKING
        else:
            status.mode = RobotStatus.MODE_HOLDING
        status.header.stamp = to_time(now)
        self._publish(self.pub_status, status)
        self._publish_pump()

    def _publish(self, publisher, msg) -> None:
        try:
            publisher.publish(msg)
        except RCLError:
            if self.context.ok():
                raise  # the context is shutting down under a timer otherwise


def main(args=None):
    run_node(FrankaBridgeNode, "franka_bridge", executor_threads=2, args=args)


if __name__ == "__main__":
    main()
