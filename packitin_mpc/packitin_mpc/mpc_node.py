"""The MPC node: the /pack_object action over the ROS-free PackingMPC (controller.py).

The model is built from the latched /scene (and rebuilt on every new scene). A PackObject goal
sets the task; an optimiser thread then runs MPC cycles back to back, each from the latest
joint state and object states: one iLQR iteration, the plan published on /joint_trajectory
stamped with the state's time (sim time), TaskStatus on /mpc/status, MpcDiagnostics on
/mpc/diagnostics and the action's feedback.

The optimiser thread never waits on ROS callbacks. The two high-rate streams (/joint_states at
0.5-1 kHz, the object states) are not delivered by callbacks at all: their subscriptions (depth
1) belong to a reader node that no executor spins, and the optimiser thread takes the newest
sample of each at the start of a cycle into thread-safe holders (also every 50 ms while idle,
for goal checks). Executing a 500 Hz callback stream in the same process measured 2-3x slower
iterations (GIL and executor overhead); polling costs 0.15 ms a cycle. The low-rate inputs
(/scene, /robot_status, /pump/state) and the action are ordinary callbacks.

How a goal ends is goal.PackingGoal's (the ROS-free closed loop follows the same rules):
SUCCESS when the task reaches FINE-TUNE (the paper's success; with continue_to_done the node
keeps going until DONE or the time limit), TIMEOUT after its time limit of sim time,
FORCE_FAILURE when /robot_status reports a force stop, OBJECT_DETACHED when /pump/state reports
the object lost, ABORTED on cancel, preemption by a new goal, a new scene or an optimiser
error. After the end the node publishes one hold trajectory (the current joint positions, zero
velocity and effort). The result's mean_ee_force averages the external_force of /robot_status
(50 Hz from the hardware) over the goal.

Beyond the paper, an INSERT that stalls may get a new placement: with new_placements.max > 0
the node asks /plan_placement (asynchronously: the optimiser thread goes on with the lift back
to the pre-pack pose, or under a lockstep simulator, min_state_advance > 0, waits for the answer
without planning, so that runs repeat) for a pose planned from where the objects are now, and
goes on towards that pose and its G, at most new_placements.max times a goal. The result
carries the pose it ended with (final_distance is measured to it) and how many times it was
replaced. A refusal, no answer within new_placements.timeout or no planner at all keeps the
goal's pose (a warning).

Beyond the paper too, a goal marked blocked (/plan_placement's blocked: its descent stayed
up, the planner expects the object to stay up there, as the model with the container's objects
does) has, with a rigid hold, the INSERTs that retry after a stall plan without them (the
Uninformed Physics model) and push down regardless.

A goal with an insertion_path (from /plan_placement's insertion search) has each of its INSERTs
follow that path of the held object (the weights' path residual), tilted entries and sideways
pushes included; new placements come without one.

Bad input: a goal is rejected, with the reason logged and published on /mpc/status, when there
is no scene or state yet, when its frame is not the world frame, or when the pack position is
outside the container. A NaN, incomplete or stale state skips the cycle (throttled warning) and
commands a hold at the goal's last good joint position (before the goal's first good cycle:
where the arm is).

Run: packitin_mpc --ros-args --params-file <share>/config/mpc.yaml
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import rclpy
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Pose
from rclpy._rclpy_pybind11 import RCLError
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from packitin_core import panda
from packitin_core.catalogue import load_catalogue
from packitin_core.messages import insertion_path_from_msg, scene_from_description
from packitin_core.poses import PoseError, check_pose
from packitin_core.ros_util import (
    LATCHED,
    SENSOR,
    LatchedSubscription,
    PolledStream,
    declare,
    from_pose,
    from_time,
    release_freed_memory,
    run_node,
    set_stamp,
    to_pose,
)
from packitin_mpc import costs
from packitin_mpc.controller import (
    HELD_MODES,
    MeasuredState,
    MPCOptions,
    PackingMPC,
    Plan,
    inside_joint_limits,
    plan_points,
)
from packitin_mpc.costs import load_weights
from packitin_mpc.goal import (
    GoalEnd,
    GoalSettings,
    Outcome,
    PackingGoal,
    Placement,
    PlacementAnswer,
)
from packitin_mpc.task import DONE, FINE_TUNE, INSERT, PRE_PACK, StageThresholds
from packitin_msgs.action import PackObject
from packitin_msgs.msg import (
    MpcDiagnostics,
    ObjectState,
    ObjectStateArray,
    PumpState,
    RobotStatus,
    SceneDescription,
    TaskStatus,
)
from packitin_msgs.srv import PlanPlacement

WORLD_FRAMES = ("", "world")
STAGES = {PRE_PACK: TaskStatus.STAGE_PRE_PACK, INSERT: TaskStatus.STAGE_INSERT,
          FINE_TUNE: TaskStatus.STAGE_FINE_TUNE, DONE: TaskStatus.STAGE_DONE}
IDLE_POLL = 0.05             # s of wall time between input polls while no goal runs
REPLAN_WINDOW = 2.0          # s of wall time over which the replan rate is averaged
HOLD_PERIOD = 0.1            # s of wall time between two holds while states are bad
BAD_STATE_RETRY = 0.02       # s of wall time before retrying after a skipped cycle
RESUBSCRIBE_AFTER = 3.0      # s of wall time without a sample of a polled stream that had
                             # samples, after which its subscription is made anew
ADVANCE_POLL = 0.0005        # s of wall time between looks for a state min_state_advance on
PLACEMENT_STRATEGIES = {"physics_informed": PlanPlacement.Request.STRATEGY_PHYSICS_INFORMED,
                        "random": PlanPlacement.Request.STRATEGY_RANDOM}
FRAME_WAIT = 0.25            # s of wall time an estimate of the waiting moment may wait for
                             # that moment's mocap frame (min_state_advance > 0)
ADVANCE_WAIT = 2.0           # s of wall time after which the MPC plans anyway (a simulator
                             # that refused the last plan waits for a newer one: no deadlock).
                             # At 0.5 s, a benchmark's two graphs on two cores planned up to
                             # 40 % of a trial's cycles from states before the waiting point.


# ---- thread-safe inputs ----------------------------------------------------------------------
@dataclass(frozen=True)
class JointSample:
    stamp: float          # s (sim time)
    q: np.ndarray
    qd: np.ndarray
    received: float       # s, time.time() at arrival


@dataclass(frozen=True)
class ObjectsSample:
    stamp: float
    poses: dict           # name -> (pos, quat wxyz)
    velocities: dict      # name -> (6,) world (angular, linear)
    frame_stamp: float = -math.inf  # s: its newest mocap frame (stamp when none is observed)
    received: float = 0.0           # s, time.monotonic() at arrival


class Latest:
    """The latest value of an input, written by a callback and read by the optimiser thread."""

    def __init__(self):
        self._lock = threading.Lock()
        self._value = None

    def set(self, value) -> None:
        with self._lock:
            self._value = value

    def get(self):
        with self._lock:
            return self._value


@dataclass
class Episode:
    """One accepted goal in the node: its life cycle (PackingGoal) and the node's own
    bookkeeping of inputs and the action, from acceptance to its result."""

    request: object                       # PackObject.Goal (the one the goal handle carries)
    goal: PackingGoal | None = None
    goal_handle: object = None
    planned_from: float | None = None     # s (sim): the stamp of the last state planned from
    planned_at: float = field(default_factory=time.monotonic)  # s (wall) of that cycle
    frame_waits: int = 0                  # plans that waited for their moment's mocap frame
    frame_waited_for: float = math.nan    # s (sim): the joint stamp last counted there
    # The joints of the last cycle with good states: where bad states hold the arm. Kept per
    # goal: the last goal's (of a scene since reset, the arm elsewhere) would send it there.
    last_good_q: np.ndarray | None = None
    done: threading.Event = field(default_factory=threading.Event)

    @property
    def finished(self) -> bool:
        return self.goal is None or self.goal.finished


class ServicePlacements:
    """New placements asked of /plan_placement (goal.PlacementSource), without waiting: a
    refusal, a bad answer or none within the timeout is a problem that keeps the pose."""

    def __init__(self, client, service: str, strategy: int, timeout: float, scene_id: str):
        self.client, self.service, self.strategy = client, service, strategy
        self.timeout, self.scene_id = timeout, scene_id
        self.unavailable = f"no {service} service to ask for a new placement"
        self._future, self._asked_at = None, 0.0

    def ask(self, seed: int) -> bool:
        if not self.client.service_is_ready():
            return False
        self._future = self.client.call_async(PlanPlacement.Request(
            strategy=self.strategy, seed=seed, scene_id=self.scene_id))
        self._asked_at = time.monotonic()
        return True

    def answer(self) -> PlacementAnswer | None:
        future = self._future
        if future is None:
            return PlacementAnswer(None, "nothing was asked for")
        if not future.done():
            waited = time.monotonic() - self._asked_at
            if waited <= self.timeout:
                return None
            self._future = None
            future.cancel()
            return PlacementAnswer(None, f"no new placement within {waited:.0f} s")
        self._future = None
        response = future.result() if future.exception() is None else None
        if response is None:
            return PlacementAnswer(None, f"the call failed ({future.exception()})")
        if not response.success:
            return PlacementAnswer(None, f"refused: {response.message}")
        if response.pack_pose.header.frame_id not in WORLD_FRAMES:
            return PlacementAnswer(None, f"its pose is in frame "
                                         f"{response.pack_pose.header.frame_id!r}")
        if response.scene_id != self.scene_id:
            return PlacementAnswer(None, f"planned in scene {response.scene_id!r}, the model "
                                         f"is of {self.scene_id!r}")
        try:
            position, orientation = pack_target(response.pack_pose.pose)
        except ValueError as error:
            return PlacementAnswer(None, str(error))
        return PlacementAnswer(Placement(position, orientation,
                                         tuple(response.collision_objects),
                                         float(response.cost), bool(response.blocked)))


def to_duration(seconds: float) -> Duration:
    sec = math.floor(seconds)
    return Duration(sec=int(sec), nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


def pack_target(pose: Pose) -> tuple[np.ndarray, np.ndarray | None]:
    """Position and orientation (wxyz) of a pack pose, from a goal or a new placement alike.
    The orientation's yaw is the planner's (G collides at it); an all-zero quaternion asks for
    no yaw. Raises ValueError for a non-finite orientation."""
    position, orientation = from_pose(pose)
    if not np.all(np.isfinite(orientation)):
        raise ValueError(f"the pack pose's orientation is not finite: {orientation.tolist()}")
    return position, orientation if np.linalg.norm(orientation) > 1e-6 else None


def pack_pose(placement: Placement) -> Pose:
    """The Pose of a placement (an all-zero orientation for one without a yaw)."""
    quat = placement.quat if placement.quat is not None else np.zeros(4)
    return to_pose(placement.position, quat)


def default_weights_file() -> str:
    """The packaged weights: next to the sources (editable installs) or in share/."""
    if Path(costs.DEFAULT_WEIGHTS).is_file():
        return str(costs.DEFAULT_WEIGHTS)
    from ament_index_python.packages import get_package_share_directory

    return str(Path(get_package_share_directory("packitin_mpc")) / "config" / "weights.yaml")


class MpcNode(Node):
    def __init__(self, **kwargs):
        super().__init__("mpc", **kwargs)
        p = lambda *a, **k: declare(self, *a, read_only=True, **k)
        # Defaults from the dataclasses; config/mpc.yaml restates them for users.
        options, th, goal = MPCOptions(), StageThresholds(), GoalSettings()
        self.params = dict(
            horizon=p("horizon", options.horizon, "T: model steps of the optimised trajectory",
                      low=2, high=10000),
            timestep=p("timestep", options.timestep, "s, dt of the MPC's model (T dt = 0.6 s "
                       "in the paper)", low=0.0005, high=0.05),
            derivative_interval=p("derivative_interval", options.derivative_interval,
                                  "dynamics derivatives every k-th step, interpolated in "
                                  "between", low=1, high=10000),
            threads=p("threads", options.threads, "threads for derivatives and rollouts", low=1,
                      high=256),
            iterations_per_cycle=p("iterations_per_cycle", options.iterations_per_cycle,
                                   "iLQR iterations per published trajectory", low=1, high=100),
            uninformed_physics=p("uninformed_physics", options.uninformed_physics, "the "
                                 "Uninformed Physics baseline: the container's objects are "
                                 "removed from the model and not tracked"),
            held_mode=p("held_mode", options.held_mode, "how the tool holds the object, "
                        "as the hardware's held_mode: suction (it can let go, so a stalled "
                        "INSERT's retries keep INSERT's weights) or rigid (they take the "
                        "weights' insert_retry_factors)", choices=HELD_MODES),
            object_state_topic=p("object_state_topic", "/estimator/objects", "object states "
                                 "(ObjectStateArray): the estimator's, or /ground_truth/objects"),
            min_state_advance=p("min_state_advance", 0.0, "s of sim time the joint state "
                                "must advance past the last one planned from before the next "
                                "cycle, and > 0 also waits for object states of the joint "
                                "state's time; 0 = plan continuously from the newest states. "
                                "Under a lockstep simulator (lockstep_lead 0.04) 0.0375 gives "
                                "one plan per 40 ms, as a 25 Hz MPC in real time",
                                low=0.0, high=10.0),
            state_timeout=p("state_timeout", 0.25, "s: the joint state is stale when none "
                            "arrived for this long (wall time); the object states are stale "
                            "when their stamp is this far from the joint state's (sim time)",
                            low=0.001, high=100.0),
            weights_file=p("weights_file", "", "per-stage cost weights YAML; empty = packaged "
                           "config/weights.yaml"),
            catalogue_file=p("catalogue_file", "", "catalogue of the container's walls (not in "
                             "SceneDescription); empty = packitin_core's"),
            joint_names=p("joint_names", list(panda.JOINT_NAMES), "the 7 arm joints in order, "
                          "as in /joint_states and /joint_trajectory"),
            clearance=p("thresholds.clearance", th.clearance, "m, dz of the pre-pack pose above "
                        "the pack pose", low=0.0, high=1.0),
            pre_pack_tolerance=p("thresholds.pre_pack_tolerance", th.pre_pack_tolerance, "m: "
                                 "PRE-PACK ends within this of the pre-pack pose in x and y "
                                 "and at most this above it (lower counts)", low=1e-4,
                                 high=1.0),
            base_tolerance=p("thresholds.base_tolerance", th.base_tolerance, "m above the pack "
                             "height that counts as the container base (ends INSERT)", low=1e-4,
                             high=1.0),
            fine_tune_tolerance=p("thresholds.fine_tune_tolerance", th.fine_tune_tolerance,
                                  "m, 3D distance to the pack pose that ends FINE-TUNE (DONE)",
                                  low=1e-4, high=1.0),
            pre_pack_yaw_tolerance=p("thresholds.pre_pack_yaw_tolerance",
                                     th.pre_pack_yaw_tolerance, "rad, yaw error (modulo a half "
                                     "turn) to the pack pose that still ends PRE-PACK", low=1e-3,
                                     high=3.2),
            stall_time=p("thresholds.stall_time", th.stall_time, "s an INSERT may go without "
                         "getting stall_progress lower before it lifts back to the pre-pack "
                         "pose and retries", low=0.01, high=1e6),
            stall_progress=p("thresholds.stall_progress", th.stall_progress, "m lower that "
                             "counts as progress in INSERT", low=0.0, high=1.0),
            retry_tolerance=p("thresholds.retry_tolerance", th.retry_tolerance, "m, x-y "
                              "distance to the pre-pack pose that ends a retry's PRE-PACK",
                              low=1e-4, high=1.0),
            max_retries=p("thresholds.max_retries", th.max_retries, "stalled INSERTs retried "
                          "from the pre-pack pose per goal; 0 = never (the paper)", low=0,
                          high=100),
            path_lag=p("thresholds.path_lag", th.path_lag, "m: a goal's insertion path waits "
                       "while the held object is further than this from it", low=1e-4,
                       high=1.0),
            predict_delay=p("predict_delay", options.predict_delay, "s: plan from the state "
                            "predicted this far after the measured one (the running plan "
                            "meanwhile) and stamp the plan then, for the time a plan takes to "
                            "reach the robot in real time; 0 = from the measured state",
                            low=0.0, high=0.5),
            joint_margin=p("joint_margin", options.joint_margin, "rad: plans and holds are "
                           "sent this far inside the joint limits (more than the robot side's "
                           "margin, the franka bridge's commands.position_margin)", low=0.0,
                           high=0.3),
            path_feedforward=p("path_feedforward", options.path_feedforward, "an INSERT "
                               "that follows an insertion path adds this times the search's "
                               "push along it to the plan's efforts (0 = off)", low=0.0,
                               high=10.0),
            path_blind=p("path_blind", options.path_blind, "an INSERT that follows an "
                         "insertion path plans without the container's objects (the path "
                         "came from their physics)"),
            time_limit=p("time_limit", goal.time_limit, "s of sim time for a goal whose "
                         "time_limit is 0 (the paper's 20 s)", low=0.01, high=1e6),
            continue_to_done=p("continue_to_done", goal.continue_to_done, "after FINE-TUNE is "
                               "reached (success), keep optimising until DONE or the time "
                               "limit instead of finishing and holding"),
            max_new_placements=p("new_placements.max", goal.max_new_placements, "new "
                                 "placements asked of the planner per goal, each after an "
                                 "INSERT stalls (the held object goes on towards the new pose "
                                 "and its G); 0 = keep the goal's pack pose (the paper)",
                                 low=0, high=100),
            placement_service=p("new_placements.service", "/plan_placement", "the "
                                "PlanPlacement service asked for new placements"),
            placement_strategy=p("new_placements.strategy", "physics_informed", "how new "
                                 "placements are planned (random: the Uninformed Pose "
                                 "baseline's)", choices=tuple(PLACEMENT_STRATEGIES)),
            placement_timeout=p("new_placements.timeout", 60.0, "s of wall time to wait for a "
                                "new placement before keeping the pack pose", low=0.1,
                                high=3600.0),
            log_throttle=p("log_throttle", 2.0, "s between two warnings of the same kind",
                           low=0.0, high=3600.0),
        )
        names = list(self.params["joint_names"])
        if len(names) != 7 or len(set(names)) != 7:
            raise ValueError(f"joint_names must be 7 distinct names, got {names}")
        self.joint_names = names
        prm = self.params
        self.options = MPCOptions(
            horizon=int(prm["horizon"]), timestep=float(prm["timestep"]),
            derivative_interval=int(prm["derivative_interval"]), threads=int(prm["threads"]),
            uninformed_physics=bool(prm["uninformed_physics"]), held_mode=prm["held_mode"],
            iterations_per_cycle=int(prm["iterations_per_cycle"]),
            path_blind=bool(prm["path_blind"]),
            path_feedforward=float(prm["path_feedforward"]),
            predict_delay=float(prm["predict_delay"]),
            joint_margin=float(prm["joint_margin"]),
            thresholds=StageThresholds(
                float(prm["clearance"]), float(prm["pre_pack_tolerance"]),
                float(prm["base_tolerance"]), float(prm["fine_tune_tolerance"]),
                float(prm["pre_pack_yaw_tolerance"]), float(prm["stall_time"]),
                float(prm["stall_progress"]), float(prm["retry_tolerance"]),
                int(prm["max_retries"]), float(prm["path_lag"])))
        self.weights_file = prm["weights_file"] or default_weights_file()
        self.weights = load_weights(self.weights_file)  # a bad file is a start-up error
        self.catalogue = load_catalogue(prm["catalogue_file"] or None)
        self.informed = not self.options.uninformed_physics

        self._mpc_lock = threading.Lock()    # guards self.mpc (plan, set_goal, swaps)
        self._lock = threading.Lock()        # guards the episode bookkeeping
        self.mpc: PackingMPC | None = None
        self.scene_id = ""
        self._episode: Episode | None = None
        self._episodes: dict[int, Episode] = {}  # id(goal request) -> episode, until executed
        self._joints, self._objects = Latest(), Latest()
        self._joint_order: tuple[tuple, list[int]] | None = None
        self._last_hold = -math.inf  # time.monotonic() of the last hold during bad states
        self._said: set[str] = set()
        self._loggers = {}
        self._published: deque = deque()  # wall times of published trajectories
        self.cycles = 0
        self.trajectories_published = 0
        self.holds_published = 0
        self.skipped_cycles = 0
        self.advance_waits_expired = 0  # plans made before min_state_advance (ADVANCE_WAIT)
        self.object_lags: deque = deque(maxlen=10000)  # s: joint minus object stamp, per plan
        self.frame_lags: deque = deque(maxlen=10000)  # s: joint stamp minus the newest frame's
        self.frame_waits_expired = 0  # plans made from an estimate without its moment's frame
        self._wake = threading.Event()

        inputs = MutuallyExclusiveCallbackGroup()
        scene_group = MutuallyExclusiveCallbackGroup()
        # Polled by the optimiser thread, never spun (see the module docstring).
        self._reader = rclpy.create_node("mpc_state_reader", context=self.context,
                                         start_parameter_services=False)
        self.object_state_topic = prm["object_state_topic"] if self.informed else ""
        # (stream, what takes its samples: message and arrival time)
        self._polled = [(PolledStream(self._reader, JointState, "/joint_states"),
                         self._on_joint_state)]
        if self.informed:
            self._polled.append((PolledStream(self._reader, ObjectStateArray,
                                              self.object_state_topic),
                                 lambda msg, received: self._on_objects(msg)))
        self.resubscriptions = 0
        actions = ReentrantCallbackGroup()  # execute callbacks wait for their goal's end
        self.pub_trajectory = self.create_publisher(JointTrajectory, "/joint_trajectory", 10)
        self.pub_status = self.create_publisher(TaskStatus, "/mpc/status", LATCHED)
        self.pub_diagnostics = self.create_publisher(MpcDiagnostics, "/mpc/diagnostics", 10)
        self.scene_subscription = LatchedSubscription(self, SceneDescription, "/scene",
                                                      self._on_scene, callback_group=scene_group)
        self.create_subscription(RobotStatus, "/robot_status", self._on_robot_status, SENSOR,
                                 callback_group=inputs)
        self.create_subscription(PumpState, "/pump/state", self._on_pump, SENSOR,
                                 callback_group=inputs)
        self.placement_client = self.create_client(
            PlanPlacement, prm["placement_service"], callback_group=inputs)
        self.action_server = ActionServer(
            self, PackObject, "/pack_object", execute_callback=self._execute,
            goal_callback=self._on_goal, cancel_callback=self._on_cancel,
            callback_group=actions)

        self._running = True
        self._thread = threading.Thread(target=self._optimiser_loop, name="mpc_optimiser",
                                        daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"waiting for /scene; T={self.options.horizon}, dt={self.options.timestep:g} s, "
            f"derivatives every {self.options.derivative_interval} steps, "
            f"{self.options.threads} threads, objects from "
            + (self.object_state_topic if self.informed else "nowhere (Uninformed Physics)"))

    # ---- logging -------------------------------------------------------------------------------
    def _warn(self, kind: str, text: str) -> None:
        logger = self._loggers.get(kind)
        if logger is None:
            logger = self._loggers[kind] = self.get_logger().get_child(kind)
        logger.warn(text, throttle_duration_sec=float(self.params["log_throttle"]))

    def _say_once(self, kind: str, text: str) -> None:
        if kind not in self._said:
            self._said.add(kind)
            self.get_logger().warn(text)

    # ---- inputs --------------------------------------------------------------------------------
    def _on_scene(self, msg: SceneDescription) -> None:
        try:
            scene = scene_from_description(msg, self.catalogue)
            mpc = PackingMPC(scene, self.options, self.weights)
        # ValueError: among others, objects that overlap deeply (World refuses them); FatalError:
        # any other scene that overflows MuJoCo's memory.
        except (ValueError, KeyError, mujoco.FatalError) as error:
            self.get_logger().error(f"scene {msg.scene_id!r} refused, keeping the previous "
                                    f"model: {error}")
            return
        with self._mpc_lock:
            old, self.mpc, self.scene_id = self.mpc, mpc, scene.scene_id
        if old is not None:
            with self._lock:
                episode = self._episode
            if episode is not None and episode.goal is not None:
                episode.goal.end(Outcome.ABORTED, f"the scene changed (now {scene.scene_id})")
            old.close()
            del old
            release_freed_memory()
        self.get_logger().info(f"scene {scene.scene_id}: model with "
                               f"{len(mpc.world.object_names)} objects "
                               f"{list(mpc.world.object_names)}")

    def _poll_inputs(self) -> None:
        """Move the newest joint state and object states into the holders (optimiser thread)."""
        for stream, on_sample in self._polled:
            taken = stream.take()
            if taken is not None:
                on_sample(*taken)
            elif stream.silent_for() > RESUBSCRIBE_AFTER:
                # Once in a CI run, the MPC never received the states of a restarted estimator
                # that everyone else received: a subscription made anew matches it.
                stream.resubscribe()
                self.resubscriptions += 1
                self._warn("resubscribe", f"no message on {stream.topic} for "
                           f"{RESUBSCRIBE_AFTER:g} s: subscribed anew ({self.resubscriptions} "
                           f"so far)")

    def _on_joint_state(self, msg: JointState, received: float) -> None:
        names = tuple(msg.name)
        cache = self._joint_order
        if cache is None or cache[0] != names:
            missing = sorted(set(self.joint_names) - set(names))
            if missing:
                self._warn("joint_names", f"joint state dropped: it lacks {missing}")
                return
            cache = self._joint_order = (names, [names.index(n) for n in self.joint_names])
        order = cache[1]
        if len(msg.position) != len(names) or len(msg.velocity) not in (0, len(names)):
            self._warn("joint_size", f"joint state dropped: {len(names)} names, "
                       f"{len(msg.position)} positions, {len(msg.velocity)} velocities")
            return
        q = np.asarray(msg.position, dtype=float)[order]
        qd = np.asarray(msg.velocity, dtype=float)[order] if len(msg.velocity) else np.zeros(7)
        self._joints.set(JointSample(from_time(msg.header.stamp), q, qd, received))

    def _on_objects(self, msg: ObjectStateArray) -> None:
        poses, velocities = {}, {}
        newest_seen = math.inf
        for state in msg.objects:
            poses[state.name] = from_pose(state.pose)  # ROS (x, y, z, w) -> MuJoCo (w, x, y, z)
            a, v = state.twist.angular, state.twist.linear
            velocities[state.name] = np.array([a.x, a.y, a.z, v.x, v.y, v.z])
            if state.source == ObjectState.SOURCE_OBSERVED:
                newest_seen = min(newest_seen, float(state.time_since_seen))
        stamp = from_time(msg.header.stamp)
        frame = stamp - newest_seen if math.isfinite(newest_seen) else stamp
        self._objects.set(ObjectsSample(stamp, poses, velocities, frame, time.monotonic()))

    def _on_robot_status(self, msg: RobotStatus) -> None:
        with self._lock:
            episode = self._episode
        if episode is None or episode.finished:
            return
        if msg.mode == RobotStatus.MODE_FORCE_STOP:
            episode.goal.force_stopped(msg.fault)
        episode.goal.add_force(float(msg.external_force))

    def _on_pump(self, msg: PumpState) -> None:
        if msg.state == PumpState.STATE_DETACHED:
            with self._lock:
                episode = self._episode
            if episode is not None and not episode.finished:
                episode.goal.detached(msg.error)

    # ---- the action ----------------------------------------------------------------------------
    def _reject(self, text: str) -> GoalResponse:
        self.get_logger().error(f"goal rejected: {text}")
        with self._lock:
            episode = self._episode
        status = self._status_message(episode, time_stamp=None)
        status.message = f"goal rejected: {text}"
        self.pub_status.publish(status)
        return GoalResponse.REJECT

    def _on_goal(self, goal: PackObject.Goal) -> GoalResponse:
        frame = goal.pack_pose.header.frame_id
        if frame not in WORLD_FRAMES:
            return self._reject(f"pack_pose is in frame {frame!r}; give it in 'world'")
        limit = float(goal.time_limit)
        if not math.isfinite(limit) or limit < 0:
            return self._reject(f"time_limit must be >= 0 s (0 = {self.params['time_limit']:g} "
                                f"s), got {limit}")
        mpc = self.mpc
        if mpc is None:
            return self._reject("no scene yet (waiting for /scene)")
        if goal.scene_id and goal.scene_id != mpc.world.scene.scene_id:
            return self._reject(f"the goal is for scene {goal.scene_id!r}, the model is of "
                                f"{mpc.world.scene.scene_id!r}: a newer /scene may be on its "
                                f"way, send it again")
        if self._joints.get() is None:
            return self._reject("no joint state yet on /joint_states")
        if self.informed and self._objects.get() is None:
            return self._reject(f"no object states yet on {self.object_state_topic}")
        try:
            position, orientation = pack_target(goal.pack_pose.pose)
            path = insertion_path_from_msg(goal.insertion_path)
        except ValueError as error:
            return self._reject(str(error))
        placement = Placement(position, orientation, tuple(goal.collision_objects),
                              float(goal.plan_cost), bool(goal.blocked), path)
        settings = GoalSettings(
            time_limit=limit if limit > 0 else float(self.params["time_limit"]),
            continue_to_done=bool(self.params["continue_to_done"]),
            max_new_placements=int(self.params["max_new_placements"]),
            # A lockstep simulator waits for the next plan: waiting for a new placement too
            # keeps the run the same from one run to the next (in real time the robot goes on
            # lifting meanwhile).
            wait_for_placement=float(self.params["min_state_advance"]) > 0.0)
        placements = ServicePlacements(
            self.placement_client, self.params["placement_service"],
            PLACEMENT_STRATEGIES[self.params["placement_strategy"]],
            float(self.params["placement_timeout"]), mpc.world.scene.scene_id)
        episode = Episode(goal)
        with self._mpc_lock:
            if self.mpc is not mpc:
                return self._reject("the scene changed while the goal arrived: send it again")
            try:
                episode.goal = PackingGoal(
                    mpc, placement, settings, placements,
                    on_end=lambda _goal, end, e=episode: self._on_end(e, end),
                    log=self.get_logger().info)
            except ValueError as error:
                return self._reject(str(error))
        with self._lock:
            previous = self._episode
            self._episode = episode
            self._episodes[id(goal)] = episode
        if previous is not None and previous.goal is not None:
            previous.goal.end(Outcome.ABORTED, "preempted by a new goal", hold=False)
        unknown = sorted(set(goal.collision_objects) - set(mpc.world.object_names))
        self.get_logger().info(
            f"goal accepted: pack at {np.round(position, 3).tolist()}, G = "
            f"{list(goal.collision_objects)}, limit {settings.time_limit:g} s"
            + (f" (not in the model, ignored: {unknown})" if unknown else "")
            + (f"; each INSERT follows a {path.duration:.1f} s insertion path" if path else "")
            + ("; blocked: retries insert without the objects" if mpc.blocked else ""))
        self._wake.set()
        return GoalResponse.ACCEPT

    def _on_cancel(self, goal_handle) -> CancelResponse:
        with self._lock:
            episode = self._episode
            if episode is None or episode.request is not goal_handle.request \
                    or episode.finished:
                return CancelResponse.REJECT
        episode.goal.cancel()
        self._wake.set()
        return CancelResponse.ACCEPT

    def _execute(self, goal_handle) -> PackObject.Result:
        with self._lock:
            episode = self._episodes.pop(id(goal_handle.request), None)
            if episode is not None:
                episode.goal_handle = goal_handle
        if episode is None:  # cannot happen: every accepted goal has its episode
            goal_handle.abort()
            return PackObject.Result(outcome=TaskStatus.OUTCOME_ABORTED,
                                     message="internal error: unknown goal")
        while not episode.done.wait(0.1):
            if not (self._running and self.context.ok()):
                episode.goal.end(Outcome.ABORTED, "the MPC node is shutting down", hold=False)
                break
        goal = episode.goal
        try:
            if goal.outcome == Outcome.SUCCESS:
                goal_handle.succeed()
            elif goal_handle.is_cancel_requested:
                goal_handle.canceled()
            else:
                goal_handle.abort()
        except RCLError:
            if self.context.ok():
                raise  # only a shut-down context excuses a failed transition
        result = PackObject.Result(outcome=int(goal.outcome), message=goal.message,
                                   execution_time=float(goal.execution_time),
                                   final_distance=goal.distance(),
                                   mean_ee_force=float(goal.mean_force()),
                                   collision_objects=list(goal.placement.collision_objects),
                                   new_placements=goal.new_placements)
        result.pack_pose.header.frame_id = "world"
        result.pack_pose.pose = pack_pose(goal.placement)
        return result

    # ---- ending a goal -------------------------------------------------------------------------
    def _on_end(self, episode: Episode, end: GoalEnd) -> None:
        """A goal ended (once, from any thread): hold the robot if asked, log, publish the
        final status, then release the result."""
        try:
            if end.hold:  # commanded before the result is out
                self._publish_hold(self._joints.get())
            goal = episode.goal
            text = (f"goal ended: {end.outcome.label}: {end.message} (stage {goal.stage}, "
                    f"{goal.execution_time:.2f} s, distance {goal.distance():.3f} m"
                    + (f"; {episode.frame_waits} plans waited for their moment's mocap frame"
                       if episode.frame_waits else "") + ")")
            # Two call sites: rclpy refuses a logging call site whose severity changes from one
            # call to the next (ValueError), which lost the status of a success after a timeout.
            if end.outcome == Outcome.SUCCESS:
                self.get_logger().info(text)
            else:
                self.get_logger().warn(text)
            self.pub_status.publish(self._status_message(episode, time_stamp=None))
        except Exception:  # noqa: BLE001 - a context shut down: the result must still go out
            if self.context.ok():
                raise
        finally:
            episode.done.set()

    # ---- the optimiser thread ------------------------------------------------------------------
    def _optimiser_loop(self) -> None:
        while self._running and self.context.ok():
            with self._lock:
                episode = self._episode
            try:
                self._poll_inputs()
                if episode is None or episode.finished:
                    self._wake.wait(IDLE_POLL)
                    self._wake.clear()
                    continue
                ran = self._cycle(episode)
            except Exception as error:  # noqa: BLE001 - the thread must survive and report
                if not (self._running and self.context.ok()):
                    return
                self.get_logger().error(f"MPC cycle failed: {type(error).__name__}: {error}",
                                        throttle_duration_sec=1.0)
                if episode is not None and episode.goal is not None:
                    episode.goal.end(Outcome.ABORTED, f"optimiser error: {error}")
                continue
            if not ran:
                time.sleep(BAD_STATE_RETRY)

    def _check_state(self, joints: JointSample | None, objects: ObjectsSample | None,
                     model_objects) -> str | None:
        """Why the state cannot be planned from, or None when it can."""
        if joints is None:
            return "no joint state"
        if not (np.all(np.isfinite(joints.q)) and np.all(np.isfinite(joints.qd))
                and math.isfinite(joints.stamp)):
            return "the joint state contains NaN or inf"
        age = time.time() - joints.received
        timeout = float(self.params["state_timeout"])
        if age > timeout:
            return f"the joint state is stale (none for {age:.2f} s)"
        if not model_objects:
            return None
        if objects is None:
            return f"no object states on {self.object_state_topic}"
        missing = [n for n in model_objects if n not in objects.poses]
        if missing:
            return f"the object states lack {missing}"
        skew = joints.stamp - objects.stamp
        if not math.isfinite(skew) or abs(skew) > timeout:
            return (f"the object states are stale ({skew:.3f} s from the joint state, "
                    f"state_timeout {timeout:g} s)")
        for name in model_objects:
            try:
                check_pose(name, *objects.poses[name])
            except PoseError as error:
                return f"the state of {str(error)}"
            if not np.all(np.isfinite(objects.velocities[name])):
                return f"the state of {name}: velocity contains NaN or inf"
        return None

    def _cycle(self, episode: Episode) -> bool:
        """One MPC cycle; False when it was skipped (bad or missing state)."""
        goal = episode.goal
        joints, objects = self._joints.get(), self._objects.get()
        if goal.check(joints.stamp if joints is not None else math.nan):
            return True  # ended by a cancel, a force stop, a detachment or the time limit
        mpc = self.mpc
        if mpc is None or mpc is not goal.mpc or mpc.task is not goal.task:
            return False  # being replaced (a new goal or scene ends this episode)
        model_objects = mpc.world.object_names
        problem = self._check_state(joints, objects, model_objects)
        if problem is not None:
            self.skipped_cycles += 1
            if joints is None:
                self._say_once("no_joint_state", "no joint state on /joint_states yet: "
                               "publishing nothing")
            else:
                self._warn("bad_state", f"cycle skipped ({self.skipped_cycles} so far), "
                           f"holding the last good position: {problem}")
                now = time.monotonic()
                if now - self._last_hold > HOLD_PERIOD:
                    self._last_hold = now
                    self._publish_hold(joints, episode.last_good_q)
            return False
        episode.last_good_q = joints.q.copy()
        self._last_hold = -math.inf
        advance = float(self.params["min_state_advance"])
        if advance > 0.0 and not goal.waiting:
            # Plan from the state the simulator waits at: joints min_state_advance on, and the
            # object states of that moment too (they come after the joint state: planned from
            # as they came, they lagged it by up to one estimator period).
            early = episode.planned_from is not None \
                and joints.stamp < episode.planned_from + advance
            lagging = bool(model_objects) and objects.stamp < joints.stamp - 1e-6
            # ... with that moment's mocap frame: the estimator publishes on new inputs, and
            # the joint state can come first (the lockstep hardware sends a frame of the
            # moment it waits at; a few ms of a push then lacked from the objects' poses).
            unframed = bool(model_objects) and not lagging \
                and objects.frame_stamp < joints.stamp - 1e-6 \
                and time.monotonic() - objects.received < FRAME_WAIT
            if unframed and episode.frame_waited_for != joints.stamp:
                episode.frame_waits += 1
                episode.frame_waited_for = joints.stamp
            if early or lagging or unframed:
                if time.monotonic() - episode.planned_at < ADVANCE_WAIT:
                    time.sleep(ADVANCE_POLL)  # not a bad state: the simulator is not there yet
                    return True
                self.advance_waits_expired += 1
                self._warn("advance_wait", f"no joint state {advance:g} s on with object states "
                           f"of its time within {ADVANCE_WAIT:g} s: planning from the latest "
                           f"anyway ({self.advance_waits_expired} so far)")

        poses = {n: objects.poses[n] for n in model_objects}
        velocities = {n: objects.velocities[n] for n in model_objects}
        measured = MeasuredState(joints.stamp, joints.q, joints.qd, poses, velocities)
        with self._mpc_lock:
            if self.mpc is not mpc or mpc.task is not goal.task:
                return True
            plan = goal.plan(measured)
        if plan is None:  # waiting for a new placement (lockstep), or ended meanwhile
            time.sleep(ADVANCE_POLL)
            return True
        episode.planned_from, episode.planned_at = joints.stamp, time.monotonic()
        if model_objects:
            self.object_lags.append(joints.stamp - objects.stamp)
            self.frame_lags.append(joints.stamp - objects.frame_stamp)
            if advance > 0.0 and objects.frame_stamp < joints.stamp - 1e-6:
                self.frame_waits_expired += 1
        self.cycles += 1
        if not goal.finished:  # an ending plan is not sent: the end held the arm
            self._publish_plan(plan)
        self._publish_cycle(episode, plan)
        return True

    # ---- output --------------------------------------------------------------------------------
    def _trajectory(self, stamp: float) -> JointTrajectory:
        msg = JointTrajectory(joint_names=list(self.joint_names))
        set_stamp(msg.header.stamp, max(stamp, 0.0))
        msg.header.frame_id = "world"
        return msg

    def _publish_plan(self, plan: Plan) -> None:
        msg = self._trajectory(plan.start_time)
        msg.points = [JointTrajectoryPoint(positions=point["positions"],
                                           velocities=point["velocities"],
                                           effort=point["efforts"],
                                           time_from_start=to_duration(point["time"]))
                      for point in plan_points(plan, self.options.joint_margin)]
        self.pub_trajectory.publish(msg)
        self.trajectories_published += 1
        now = time.monotonic()
        self._published.append(now)
        while self._published and now - self._published[0] > REPLAN_WINDOW:
            self._published.popleft()

    def _publish_hold(self, joints: JointSample | None, q: np.ndarray | None = None) -> None:
        """Hold q (default: the current joint positions) with zero velocity and effort; with
        neither, nothing (the hardware holds by itself after its command timeout)."""
        if q is None and joints is not None and np.all(np.isfinite(joints.q)):
            q = joints.q
        if q is None:
            return
        stamp = joints.stamp if joints is not None and math.isfinite(joints.stamp) else 0.0
        msg = self._trajectory(stamp)
        msg.points = [JointTrajectoryPoint(
            positions=inside_joint_limits(q, self.options.joint_margin).tolist(),
            velocities=[0.0] * 7, effort=[0.0] * 7, time_from_start=Duration())]
        self.pub_trajectory.publish(msg)
        self.holds_published += 1

    def replan_rate(self) -> float:
        """Trajectories per second of wall time over the last REPLAN_WINDOW."""
        times = list(self._published)
        if len(times) < 2 or time.monotonic() - times[-1] > REPLAN_WINDOW:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-9)

    def _status_message(self, episode: Episode | None, time_stamp: float | None) -> TaskStatus:
        msg = TaskStatus()
        joints = self._joints.get()
        stamp = time_stamp if time_stamp is not None else (joints.stamp if joints else 0.0)
        set_stamp(msg.header.stamp, max(stamp, 0.0) if math.isfinite(stamp) else 0.0)
        msg.header.frame_id = "world"
        goal = episode.goal if episode is not None else None
        if goal is None:
            msg.stage = TaskStatus.STAGE_IDLE
            msg.outcome = TaskStatus.OUTCOME_RUNNING
            return msg
        msg.stage = STAGES[goal.stage]
        msg.outcome = int(goal.outcome)
        msg.message = goal.message
        msg.pack_pose = pack_pose(goal.placement)
        msg.collision_objects = list(goal.placement.collision_objects)
        msg.distance_to_goal = goal.distance()
        msg.execution_time = float(goal.execution_time)
        return msg

    def _publish_cycle(self, episode: Episode, plan: Plan) -> None:
        goal = episode.goal
        if goal.finished:  # its final status is out already
            return
        self.pub_status.publish(self._status_message(episode, plan.start_time))
        s = plan.stats
        diagnostics = MpcDiagnostics(
            cycle=self.cycles, stage=STAGES[plan.stage], iteration_time=float(s.total_time),
            derivative_time=float(s.derivative_time), backward_pass_time=float(s.backward_time),
            rollout_time=float(s.rollout_time), cost=float(s.cost),
            cost_reduction=float(s.cost_reduction), step_size=float(s.step_size),
            regularization=float(s.regularization), replan_rate=float(self.replan_rate()),
            derivative_interval=int(self.options.derivative_interval))
        set_stamp(diagnostics.header.stamp, max(plan.start_time, 0.0))
        self.pub_diagnostics.publish(diagnostics)
        if episode.goal_handle is not None:
            episode.goal_handle.publish_feedback(PackObject.Feedback(
                stage=STAGES[plan.stage], distance_to_goal=goal.distance(),
                execution_time=float(goal.execution_time)))

    # ---- shutdown ------------------------------------------------------------------------------
    def destroy_node(self):
        self._running = False
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        self._reader.destroy_node()
        with self._lock:
            episode = self._episode
        if episode is not None and not episode.finished:
            episode.goal.end(Outcome.ABORTED, "the MPC node is shutting down", hold=False)
        if episode is not None:
            episode.done.set()
        with self._mpc_lock:
            if self.mpc is not None:
                self.mpc.close()
        self.action_server.destroy()
        return super().destroy_node()


def main(args=None):
    run_node(MpcNode, "mpc", executor_threads=3, args=args)


if __name__ == "__main__":
    main()
