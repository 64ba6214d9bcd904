"""The estimator node: object states from mocap when seen, from physics when hidden.

Subscribes to the scene (latched), the joint states, the motion-capture frames (and optionally
per-body PoseStamped topics, as natnet_ros2 or vrpn_mocap publish them) and the pump state;
publishes every object's estimated state on /estimator/objects at `rate` Hz, each marked
observed or predicted with the time since it was last seen. The physics is in
physics_estimator.PhysicsEstimator (ROS-free); this node converts messages, drops bad input with
rate-limited warnings, and rebuilds the model whenever a scene arrives.

Time is the message stamps' (sim time under the simulator): the estimate is advanced to the
latest input stamp, and the published header carries that time. The publishing timer runs on
the node's clock (use_sim_time: /clock). Nothing is published before the first scene and the
first input; before the first joint state the model's arm is at HOME.

| topic | type | |
|---|---|---|
| /scene (in, latched) | packitin_msgs/SceneDescription | builds the model; a new one rebuilds it |
| /joint_states (in) | sensor_msgs/JointState | exactly `joint_names` (any order) |
| /mocap/frames (in) | packitin_msgs/MocapFrame | per-body validity flag |
| pose_topics.format (in) | geometry_msgs/PoseStamped | per body of pose_topics.bodies |
| /pump/state (in) | packitin_msgs/PumpState | released: the held object stops colliding |
| /estimator/objects | packitin_msgs/ObjectStateArray | every object and the held one |
| ~/update_time | std_msgs/Float64 | ms of wall time per update, mean of the last second |

Sensor inputs are subscribed best effort (compatible with reliable publishers too). Input
stamps more than `time_jump_reset` s older than the latest (a simulator reset, a looped bag)
restart the estimate from the scene.

Run: packitin_estimator --ros-args --params-file <share>/config/estimator.yaml -p use_sim_time:=true
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque

import mujoco
import numpy as np
from geometry_msgs.msg import PoseStamped
from rclpy._rclpy_pybind11 import RCLError
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from packitin_core import panda
from packitin_core.catalogue import load_catalogue
from packitin_core.messages import scene_from_description
from packitin_core.ros_util import (
    SENSOR,
    LatchedSubscription,
    declare,
    declare_pose_topics,
    from_time,
    run_node,
    set_pose,
    set_stamp,
    set_xyz,
)
from packitin_estimator.physics_estimator import (
    OBSERVED,
    EstimatorConfig,
    InputError,
    PhysicsEstimator,
)
from packitin_msgs.msg import (
    MocapFrame,
    ObjectState,
    ObjectStateArray,
    PumpState,
    SceneDescription,
)

# Sensor streams: best effort is compatible with reliable and best-effort publishers alike
WORLD_FRAME = "world"


class EstimatorNode(Node):
    def __init__(self, **kwargs):
        super().__init__("estimator", **kwargs)
        p = lambda *a, **k: declare(self, *a, **k)
        defaults = EstimatorConfig()  # config/estimator.yaml restates them for users
        self.params = dict(
            rate=p("rate", 60.0, "Hz (node clock) at which estimates are published", low=0.1,
                   high=1000.0, read_only=True),
            timestep=p("timestep", defaults.timestep, "s, physics step of the estimator's model",
                       low=0.0005, high=0.01, read_only=True),
            lost_timeout=p("lost_timeout", defaults.lost_timeout,
                           "s without a fresh valid mocap measurement "
                           "after which a body counts as lost (predicted)", low=0.001,
                           high=10.0),
            max_extrapolation=p("max_extrapolation", defaults.max_extrapolation,
                                "s the arm is extrapolated past "
                                "its latest joint state", low=0.0, high=1.0),
            max_gap=p("max_gap", defaults.max_gap,
                      "s; a longer jump in input time is not integrated",
                      low=0.01, high=100.0),
            velocity_window=p("velocity_window", defaults.velocity_window,
                              "s of measurements to which an "
                              "observed object's velocity is fitted", low=0.001, high=1.0),
            rest_speed=p("rest.speed", defaults.rest_speed,
                         "m/s; slower observed objects are at rest",
                         low=0.0, high=1.0),
            rest_deadband=p("rest.deadband", defaults.rest_deadband,
                            "m an object at rest may seem to move "
                            "(mocap noise) before the model follows", low=0.0, high=0.05),
            rest_angle_deadband=p("rest.angle_deadband", defaults.rest_angle_deadband,
                                  "rad, the same for its "
                                  "orientation", low=0.0, high=0.5),
            settle_time=p("settle_time", defaults.settle_time,
                          "s a hidden object stays simulated after the "
                          "robot or a moving object touched it", low=0.0, high=10.0),
            quaternion_tolerance=p("quaternion_tolerance", defaults.quaternion_tolerance,
                                   "| |q| - 1 | beyond which a "
                                   "measured orientation is dropped", low=1e-6, high=0.5),
            reacquire_blend=p("reacquire.blend_time", defaults.reacquire_blend,
                              "s of soft contacts for an object "
                              "just seen again", low=0.0, high=5.0),
            reacquire_timeconst=p("reacquire.timeconst", defaults.reacquire_timeconst,
                                  "s, contact time constant "
                                  "(solref) during the blend", low=0.002, high=5.0),
            max_linear_speed=p("max_linear_speed", defaults.max_linear_speed,
                               "m/s cap on predicted objects",
                               low=0.01, high=100.0),
            max_angular_speed=p("max_angular_speed", defaults.max_angular_speed,
                                "rad/s cap on predicted objects",
                                low=0.1, high=1000.0),
            joint_names=p("joint_names", list(panda.JOINT_NAMES), "the 7 arm joints, in "
                          "order (franka: panda_joint1..7 or fr3_joint1..7)"),
            use_pump_state=p("use_pump_state", True, "follow /pump/state: a released held "
                             "object stops colliding and is estimated from mocap alone"),
            time_jump_reset=p("time_jump_reset", 1.0, "s; input stamps this far back "
                              "(a simulator reset, a looped bag) restart the estimate",
                              low=0.01, high=1e6),
            catalogue_file=p("catalogue_file", "", "catalogue of the container's wall "
                             "thickness and friction (not in SceneDescription); empty = "
                             "packaged"),
            log_throttle=p("log_throttle", 2.0, "s between two warnings of the same kind",
                           low=0.0, high=3600.0),
        )
        self.params["pose_topic_format"], self.params["pose_bodies"] = declare_pose_topics(
            self, "bodies that also come as PoseStamped on pose_topics.format (no validity "
            "flag: only staleness marks them lost); [''] = none")
        # All callbacks share the node's one mutually exclusive group (no locks needed). In a
        # MultiThreadedExecutor (in-process graphs, component containers) rclpy's other threads
        # then busy-wait on the group while a callback runs; with Python's default 5 ms switch
        # interval they starved everything else in the process (5 s for 0.5 s of inputs in the
        # tests). 0.1 ms, as the hardware node sets, keeps it fed. SingleThreadedExecutor (main)
        # does not need it.
        if sys.getswitchinterval() > 2e-4:
            sys.setswitchinterval(1e-4)
        names = list(self.params["joint_names"])
        if len(names) != 7 or len(set(names)) != 7:
            raise ValueError(f"joint_names must be 7 distinct names, got {names}")
        self.config = self._config()
        self._catalogue = load_catalogue(self.params["catalogue_file"] or None)
        self.estimator: PhysicsEstimator | None = None
        self.dropped: dict[str, int] = {}
        self._loggers = {}
        self._joint_order_cache: tuple[tuple, list[int]] | None = None
        self._attached = True
        self.update_costs: deque = deque(maxlen=2000)  # s of wall time per update
        self.published = 0

        self.pub = self.create_publisher(ObjectStateArray, "/estimator/objects", 10)
        self.pub_cost = self.create_publisher(Float64, "~/update_time", 10)
        self._cost_window: list[float] = []
        self.scene_subscription = LatchedSubscription(self, SceneDescription, "/scene",
                                                      self._on_scene)
        self.create_subscription(JointState, "/joint_states", self._on_joint_state, SENSOR)
        self.create_subscription(MocapFrame, "/mocap/frames", self._on_mocap, SENSOR)
        if self.params["use_pump_state"]:
            self.create_subscription(PumpState, "/pump/state", self._on_pump, 10)
        fmt = self.params["pose_topic_format"]
        for body in self.params["pose_bodies"]:
            self.create_subscription(PoseStamped, fmt.format(body=body),
                                     lambda msg, b=body: self._on_pose(b, msg), SENSOR)
        self._period = period = 1.0 / float(self.params["rate"])
        self.create_timer(period, self._on_timer)  # on /clock under use_sim_time
        # A paused or lockstep simulator stops /clock, and that timer with it, while inputs of
        # the moment it waits at still come: those are published on the wall clock (planned
        # from without them, a lockstep MPC took object states up to one period old).
        self._published_inputs, self._published_at = (None, -1), -math.inf
        self._clock_at_wall_tick = -1  # ns of the node's clock at the last wall-clock tick
        self.create_timer(period, self._on_wall_timer,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"waiting for /scene; publishing /estimator/objects at "
                               f"{self.params['rate']:g} Hz")

    def _config(self) -> EstimatorConfig:
        prm = self.params
        return EstimatorConfig(
            timestep=float(prm["timestep"]), lost_timeout=float(prm["lost_timeout"]),
            max_extrapolation=float(prm["max_extrapolation"]), max_gap=float(prm["max_gap"]),
            velocity_window=float(prm["velocity_window"]),
            quaternion_tolerance=float(prm["quaternion_tolerance"]),
            reacquire_blend=float(prm["reacquire_blend"]),
            reacquire_timeconst=float(prm["reacquire_timeconst"]),
            rest_speed=float(prm["rest_speed"]), rest_deadband=float(prm["rest_deadband"]),
            rest_angle_deadband=float(prm["rest_angle_deadband"]),
            settle_time=float(prm["settle_time"]),
            max_linear_speed=float(prm["max_linear_speed"]),
            max_angular_speed=float(prm["max_angular_speed"]))

    # ---- bad input ---------------------------------------------------------------------------
    def _drop(self, reason: str, text: str) -> None:
        """Count and log (rate-limited per kind) an input that was dropped."""
        count = self.dropped[reason] = self.dropped.get(reason, 0) + 1
        logger = self._loggers.get(reason)
        if logger is None:
            logger = self._loggers[reason] = self.get_logger().get_child(reason)
        logger.warn(f"dropped ({count} so far): {text}",
                    throttle_duration_sec=float(self.params["log_throttle"]))

    # ---- scene -------------------------------------------------------------------------------
    def _on_scene(self, msg: SceneDescription) -> None:
        try:
            scene = scene_from_description(msg, self._catalogue)
            estimator = PhysicsEstimator(scene, self.config)
        # ValueError: among others, objects that overlap deeply (World refuses them); FatalError:
        # any other scene that overflows MuJoCo's memory.
        except (ValueError, KeyError, mujoco.FatalError) as error:
            self.get_logger().error(f"scene {msg.scene_id!r} refused, keeping the previous "
                                    f"model: {error}")
            return
        self._install(estimator)
        self.get_logger().info(f"scene {scene.scene_id}: tracking {estimator.names}, "
                               f"model step {estimator.dt:g} s")

    def _install(self, estimator: PhysicsEstimator) -> None:
        estimator.set_held_attached(self._attached)
        self.estimator = estimator
        self._msg = ObjectStateArray(objects=[ObjectState(name=n) for n in estimator.names])
        self._msg.header.frame_id = WORLD_FRAME

    def _restart_if_time_jumped(self, stamp: float) -> None:
        est = self.estimator
        if math.isfinite(est.data_time) and \
                stamp < est.data_time - float(self.params["time_jump_reset"]):
            self.get_logger().warn(f"input time jumped back from {est.data_time:.3f} s to "
                                   f"{stamp:.3f} s: restarting the estimate from the scene")
            self._install(PhysicsEstimator(est.scene, self.config))

    # ---- inputs ------------------------------------------------------------------------------
    def _on_joint_state(self, msg: JointState) -> None:
        if self.estimator is None:
            self._drop("no_scene", "joint state before the first /scene")
            return
        names = tuple(msg.name)
        cache = self._joint_order_cache
        if cache is None or cache[0] != names:
            expected = self.params["joint_names"]
            missing = sorted(set(expected) - set(names))
            extra = sorted(set(names) - set(expected))
            if missing or extra or len(names) != len(expected):
                self._drop("joint_names", f"joint state names must be exactly {expected} "
                           f"(missing: {missing}, extra: {extra})")
                return
            cache = self._joint_order_cache = (names, [names.index(n) for n in expected])
        order = cache[1]
        if len(msg.position) != len(names) or len(msg.velocity) not in (0, len(names)):
            self._drop("joint_size", f"joint state has {len(names)} names, "
                       f"{len(msg.position)} positions, {len(msg.velocity)} velocities")
            return
        stamp = from_time(msg.header.stamp)
        positions = np.asarray(msg.position, dtype=float)[order]
        velocities = np.asarray(msg.velocity, dtype=float)[order] if len(msg.velocity) \
            else None
        self._restart_if_time_jumped(stamp)
        try:
            self.estimator.add_joint_state(stamp, positions, velocities)
        except InputError as error:
            self._drop(error.reason, str(error))

    def _on_mocap(self, msg: MocapFrame) -> None:
        if self.estimator is None:
            self._drop("no_scene", "mocap frame before the first /scene")
            return
        stamp = from_time(msg.header.stamp)
        self._restart_if_time_jumped(stamp)
        for body in msg.bodies:
            self._measure(stamp, body.name, body.pose, bool(body.valid))

    def _on_pose(self, body: str, msg: PoseStamped) -> None:
        if self.estimator is None:
            self._drop("no_scene", f"/{body} pose before the first /scene")
            return
        stamp = from_time(msg.header.stamp)
        self._restart_if_time_jumped(stamp)
        self._measure(stamp, body, msg.pose, True)

    def _measure(self, stamp: float, name: str, pose, valid: bool) -> None:
        p, o = pose.position, pose.orientation
        try:
            self.estimator.add_measurement(stamp, name, (p.x, p.y, p.z),
                                           (o.w, o.x, o.y, o.z), valid)
        except InputError as error:
            self._drop(error.reason, str(error))

    def _on_pump(self, msg: PumpState) -> None:
        if msg.state > PumpState.STATE_ERROR:  # not a state: it must not release the object
            self._drop("pump_state", f"unknown pump state {msg.state}")
            return
        held = self.estimator.held_name if self.estimator else None
        attached = msg.state == PumpState.STATE_HOLDING and (
            not held or not msg.attached_object or msg.attached_object == held)
        if attached != self._attached:
            self.get_logger().info(f"held object {'attached' if attached else 'released'} "
                                   f"(pump state {msg.state})")
        self._attached = attached
        if self.estimator is not None:
            self.estimator.set_held_attached(attached)

    # ---- output ------------------------------------------------------------------------------
    def _on_wall_timer(self) -> None:
        est = self.estimator
        # Only while /clock stands still (unchanged since the last wall tick): a slow
        # simulator's moving clock keeps the sim-time timer publishing, and publishing here too
        # whenever that timer is late would double the work exactly when the host is busy.
        clock = self.get_clock().now().nanoseconds
        still, self._clock_at_wall_tick = clock == self._clock_at_wall_tick, clock
        # New inputs, not a newer stamp: a stamp's frame can come after its joint state.
        if est is not None and still and (est, est.inputs_taken) != self._published_inputs \
                and time.monotonic() - self._published_at >= self._period:
            self._on_timer()

    def _on_timer(self) -> None:
        est = self.estimator
        if est is None or not math.isfinite(est.data_time):
            return
        self._published_inputs, self._published_at = (est, est.inputs_taken), time.monotonic()
        start = time.perf_counter()
        estimates = est.update()
        cost = time.perf_counter() - start
        self.update_costs.append(cost)
        self._cost_window.append(cost)
        msg = self._msg
        set_stamp(msg.header.stamp, max(est.data_time, 0.0))
        for state, e in zip(msg.objects, estimates, strict=True):
            set_pose(state.pose, e.pos, e.quat)
            set_xyz(state.twist.linear, e.linear)
            set_xyz(state.twist.angular, e.angular)
            state.source = (ObjectState.SOURCE_OBSERVED if e.source == OBSERVED
                            else ObjectState.SOURCE_PREDICTED)
            state.time_since_seen = float(e.time_since_seen)
        try:
            self.pub.publish(msg)
        except RCLError:
            if self.context.ok():
                raise
            return  # the context is shutting down under the timer: the node is going away
        self.published += 1
        if len(self._cost_window) >= self.params["rate"]:
            mean = sum(self._cost_window) / len(self._cost_window)
            self._cost_window.clear()
            self.pub_cost.publish(Float64(data=mean * 1e3))


def main(args=None):
    run_node(EstimatorNode, "estimator", args=args)


if __name__ == "__main__":
    main()
