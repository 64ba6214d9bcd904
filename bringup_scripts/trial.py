"""Packing trials against a running graph: reset the scene, plan, pack, measure.

TrialRunner is one rclpy node with its own executor thread. It talks to the graph only through
its public interfaces (/hardware/reset, /plan_placement, the /pack_object action), and measures
the paper's metrics while a goal runs from /ground_truth/objects and /estimator/objects. Used by
demo.py and by benchmarks/run_benchmark.py and benchmarks/soak.py (benchmarks/mpc_trials.py and
benchmarks/insertion_oracle.py take its settling steps).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import yaml
from trial_metrics import OUTCOMES, FailureMetrics

PROFILES_FILE = Path(__file__).resolve().parent / "config" / "profiles.yaml"
METHODS = ("packitin", "uninformed_physics", "uninformed_pose")


# Refusals of a node that has not taken in the new /scene, or not yet heard a topic (a graph
# just started: under load, discovery took seconds, and the first trials of a benchmark graph
# were refused for want of /scene or of object states): the request is sent again.
CATCHING_UP = ("newer /scene may be on its way", "no scene received on /scene yet",
               "no object states received on", "no scene yet", "no joint state yet",
               "no object states yet")


def is_catching_up(message: str) -> bool:
    return any(text in message for text in CATCHING_UP)


class TrialError(RuntimeError):
    """The graph did not do its part (no answer, a refused plan or goal): one readable line."""


def load_profiles(path: Path = PROFILES_FILE) -> dict:
    return yaml.safe_load(Path(path).read_text())


HARDWARE_YAML = Path(__file__).resolve().parent.parent / "packitin_sim" / "config" / "hardware.yaml"


def default_lockstep_lead(path: Path = HARDWARE_YAML) -> float:
    """The hardware node's lockstep_lead as its YAML gives it (s)."""
    return float(yaml.safe_load(Path(path).read_text())["hardware"]["ros__parameters"]
                 ["lockstep_lead"])


def graph_overrides(profile: str, method: str, lockstep: bool, extra: dict | None = None,
                    profiles: dict | None = None) -> dict:
    """{node: {parameter: value}} for a profile and a method, over the nodes' own YAML."""
    profiles = profiles or load_profiles()
    if profile not in profiles:
        raise ValueError(f"unknown profile {profile!r}; known: {sorted(profiles)}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {list(METHODS)}")
    overrides = {node: dict(values) for node, values in profiles[profile].items()}
    if method == "uninformed_physics":
        overrides.setdefault("mpc", {})["uninformed_physics"] = True
    if method == "uninformed_pose":  # its new placements after a stall are random too
        overrides.setdefault("mpc", {})["new_placements.strategy"] = "random"
    for node, values in (extra or {}).items():
        overrides.setdefault(node, {}).update(values)
    held_mode = overrides.get("hardware", {}).get("held_mode")
    if held_mode is not None:  # the MPC is told how the emulated tool holds the object
        overrides.setdefault("mpc", {}).setdefault("held_mode", held_mode)
    if lockstep:
        overrides.setdefault("hardware", {}).setdefault("mode", "lockstep")
        # One plan per lockstep_lead of sim time, from the state the hardware waits at: the
        # MPC as if it replanned at 25 Hz in real time (planning from every newer state, it
        # replanned ~48 times per sim second, a third of them from the same state).
        lead = float(overrides["hardware"].get("lockstep_lead", default_lockstep_lead()))
        overrides.setdefault("mpc", {}).setdefault("min_state_advance", lead - 0.0025)
        # Each plan acts a cycle after the state it was made from, as in real time (acting
        # at once, the ROS-free loop packed 26 of 40 scenes against 30).
        overrides["hardware"].setdefault("controller.command_delay", lead)
    return overrides


def insertion_summary(path) -> dict:
    """TrialResult's fields of a plan's packitin_msgs/InsertionPath."""
    if not path.times:
        return {}
    return {"insertion_path_points": len(path.times),
            "insertion_path_reached": bool(path.reached_base),
            "insertion_search_time": float(path.search_time)}


def plan_strategy(method: str) -> int:
    from packitin_msgs.srv import PlanPlacement

    return (PlanPlacement.Request.STRATEGY_RANDOM if method == "uninformed_pose"
            else PlanPlacement.Request.STRATEGY_PHYSICS_INFORMED)


@dataclass
class TrialResult:
    seed: int
    method: str
    outcome: str                  # success, timeout, force_failure, object_detached, aborted, ...
    message: str
    execution_time: float         # s of sim time
    final_distance: float         # m, held object to the pack pose at the end (the final one)
    mean_ee_force: float          # N
    m_pos: float | None
    m_rot: float | None
    m_per: float | None
    plan_cost: float
    collision_objects: list[str]
    planning_time: float          # s, wall
    wall_time: float              # s, the goal from send to result
    pack_pose: list[float] = field(default_factory=list)  # x, y, z, qw, qx, qy, qz (planned)
    new_placements: int = 0       # times the MPC replaced the pack pose after a stall ...
    final_pack_pose: list[float] = field(default_factory=list)  # ... ending with this one
    final_collision_objects: list[str] = field(default_factory=list)
    # The planner's insertion path (TrialRunner(insertion_path=True), PackItIn only): its
    # points (0: none), whether its searched motion reached the base, the search's wall time.
    insertion_path_points: int = 0
    insertion_path_reached: bool | None = None
    insertion_search_time: float | None = None
    # Settling bursts the lockstep reset ran before the plan (1 unless no estimate of the
    # settled scene came and it settled again: then the planner saw a scene settled longer).
    settling_bursts: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


class TrialRunner:
    """lockstep: the hardware runs in lockstep mode, where physics only advances with the MPC's
    commands; after a reset the runner then steps it itself (SETTLE_STEPS) so that the scene
    settles and the estimator, on sim time, publishes its first states."""

    SETTLE_STEPS = 500  # 0.5 s at the hardware's 1 ms step

    def __init__(self, context=None, name: str = "packitin_trial", lockstep: bool = False,
                 insertion_path: bool = False):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from std_srvs.srv import SetBool

        from packitin_core.ros_util import LATCHED
        from packitin_core.ros_util import ThreadSafeActionClient as ActionClient
        from packitin_msgs.action import PackObject
        from packitin_msgs.msg import ObjectStateArray, SceneDescription, TaskStatus
        from packitin_msgs.srv import PlanPlacement, RenderImage, ResetScene, StepSimulation

        self.node = rclpy.create_node(name, context=context)
        self.executor = SingleThreadedExecutor(context=self.node.context)
        self.executor.add_node(self.node)
        self._lock = threading.Lock()
        self.scene = None
        self._metrics: FailureMetrics | None = None
        n = self.node
        n.create_subscription(SceneDescription, "/scene", self._on_scene, LATCHED)
        n.create_subscription(ObjectStateArray, "/ground_truth/objects", self._on_truth, 10)
        n.create_subscription(ObjectStateArray, "/estimator/objects", self._on_estimate, 10)
        self._rejections: list[str] = []  # "goal rejected: ..." statuses of the MPC, in order
        n.create_subscription(TaskStatus, "/mpc/status", self._on_status, 10)
        self.planner = n.create_client(PlanPlacement, "/plan_placement")
        self.reset_client = n.create_client(ResetScene, "/hardware/reset")
        self.lockstep = lockstep
        # PackItIn's plans also get an insertion path, which its goals follow.
        self.insertion_path = insertion_path
        self.pause_client = n.create_client(SetBool, "/hardware/pause")
        self.step_client = n.create_client(StepSimulation, "/hardware/step")
        self.render_client = n.create_client(RenderImage, "/hardware/render")
        self.action = ActionClient(n, PackObject, "/pack_object")
        self._estimates_since_reset = 0
        self.settling_bursts = 0  # of the last reset (lockstep)
        self._estimate_stamp = -math.inf  # s (sim time) of the newest estimate
        self._estimate_frame = -math.inf  # s of the newest mocap frame in it
        self._thread = threading.Thread(target=self._spin, name="trial_spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except (ExternalShutdownException, Exception):  # noqa: BLE001 - shutting down
            pass

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self._thread.join(timeout=3.0)
        self.node.destroy_node()

    # ---- inputs ----------------------------------------------------------------------------
    @staticmethod
    def _poses(msg):
        from packitin_core.messages import poses_from_states

        return poses_from_states(msg)

    def _on_scene(self, msg) -> None:
        with self._lock:
            self.scene = msg

    def _on_truth(self, msg) -> None:
        with self._lock:
            if self._metrics is not None:
                stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                self._metrics.add_truth(stamp, self._poses(msg))

    def _on_status(self, msg) -> None:
        if msg.message.startswith("goal rejected:"):
            with self._lock:
                self._rejections.append(msg.message)

    def _rejection(self, sent_at: int, timeout: float = 2.0) -> str:
        """The MPC's reason (on /mpc/status) for the goal it rejected after `sent_at`
        rejections had been heard."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if len(self._rejections) > sent_at:
                    return self._rejections[sent_at]
            time.sleep(0.02)
        return "no reason on /mpc/status"

    def _on_estimate(self, msg) -> None:
        with self._lock:
            self._estimates_since_reset += 1
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            self._estimate_stamp = stamp
            # The newest mocap frame in it: its joint states may come before that frame.
            self._estimate_frame = stamp - min((s.time_since_seen for s in msg.objects),
                                               default=math.inf)
            if self._metrics is not None:
                predicted = {s.name for s in msg.objects if s.source == s.SOURCE_PREDICTED}
                self._metrics.add_estimate(stamp, self._poses(msg), predicted)

    # ---- steps -----------------------------------------------------------------------------
    def _wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise TrialError(f"no {what} within {timeout:.0f} s")
            time.sleep(0.02)

    def _call(self, client, request, timeout: float):
        from packitin_core.ros_util import call_service

        try:
            return call_service(client, request, timeout)
        except TimeoutError as error:
            raise TrialError(str(error)) from None

    def render(self, path: str, camera: str = "overhead", width: int = 480,
               height: int = 360, timeout: float = 30.0) -> str:
        """A PNG of the hardware's scene now; path is relative to its render.output_dir."""
        from packitin_msgs.srv import RenderImage

        response = self._call(self.render_client, RenderImage.Request(
            camera=camera, path=path, width=width, height=height), timeout)
        if not response.success:
            raise TrialError(response.message)
        return response.path

    def reset(self, seed: int, timeout: float = 60.0):
        """The hardware on generated scene `seed`, and the estimator tracking it."""
        from packitin_msgs.srv import ResetScene

        return self._reset(ResetScene.Request(seed=int(seed)),
                           lambda m: m.seed == seed and not m.source_file, timeout)

    def reset_to_file(self, path: Path | str, timeout: float = 60.0):
        """The hardware on a saved scene, and the estimator tracking it."""
        from packitin_msgs.srv import ResetScene

        path = str(path)
        return self._reset(ResetScene.Request(scene_file=path),
                           lambda m: m.source_file == path, timeout)

    def _reset(self, request, is_new_scene, timeout: float):
        self.settling_bursts = 0
        with self._lock:
            self.scene = None
        response = self._call(self.reset_client, request, timeout)
        if not response.success:
            raise TrialError(f"scene reset refused: {response.message}")
        self._wait(lambda: self.scene is not None and is_new_scene(self.scene), timeout,
                   "/scene of the new scene")
        with self._lock:
            self._estimates_since_reset = 0
        if not self.lockstep:
            self._wait(lambda: self._estimates_since_reset >= 3, timeout, "object estimates")
            return self.scene
        # Physics advances only now: the sim-time nodes must already hear /clock, or their
        # timers never see the settling time pass.
        self._wait(lambda: {"estimator", "mpc", "planner"} <= {
            i.node_name for i in self.node.get_subscriptions_info_by_topic("/clock")},
            timeout, "the graph's subscriptions to /clock")
        # The planner plans from the estimate of the burst's last moment (its mocap frame), the
        # same in every run, not from whichever estimate of a scene still settling by microns
        # happens to be the newest when it is asked. (The lockstep hardware does not move on
        # from there until the MPC commands it.)
        for _ in range(3):  # discovery may still be under way: settle again if nothing came
            settled = self.step(self.SETTLE_STEPS, timeout)
            self.settling_bursts += 1
            settled_estimate = lambda t=settled: (self._estimates_since_reset >= 3  # noqa: E731
                                                  and self._estimate_stamp >= t - 1e-6)
            try:
                self._wait(settled_estimate, 10.0, "object estimates of the settled scene")
            except TrialError:
                if self._estimates_since_reset == 0:
                    continue  # nothing heard at all: settle again
                try:  # estimates come, only slowly: settling again would change the scene
                    self._wait(settled_estimate, 20.0, "object estimates of the settled scene")
                except TrialError:
                    continue
            try:  # ... and of its last mocap frame (none if every body is hidden)
                self._wait(lambda t=settled: self._estimate_frame >= t - 1e-6, 2.0,
                           "an estimate of the settled scene's last mocap frame")
            except TrialError:
                pass
            return self.scene
        raise TrialError("no object estimates after settling the new scene three times")

    def step(self, steps: int, timeout: float = 60.0) -> float:
        """Advance the hardware's physics by `steps` steps (paused meanwhile); the sim time it
        reached."""
        from std_srvs.srv import SetBool

        from packitin_msgs.srv import StepSimulation

        reached = math.nan
        for request, client in ((SetBool.Request(data=True), self.pause_client),
                                (StepSimulation.Request(steps=int(steps)), self.step_client),
                                (SetBool.Request(data=False), self.pause_client)):
            response = self._call(client, request, timeout)
            if not response.success:
                raise TrialError(f"{client.srv_name} refused: {response.message}")
            if isinstance(response, StepSimulation.Response):
                reached = response.sim_time.sec + response.sim_time.nanosec * 1e-9
        return reached

    # s: how long a node may take to catch up (take in a new /scene, receive its first joint
    # and object states) before its refusal counts
    SCENE_CATCH_UP = 20.0
    # In lockstep, physics waiting for a command sends no new estimates (the estimator runs on
    # sim time): a node that subscribed after the settling burst hears none until physics
    # moves, so each retry first advances the settled scene this many steps (20 ms).
    CATCH_UP_STEPS = 20

    def _while_catching_up(self, attempt, refused: str):
        """attempt() -> (answer, None) or (None, the node's reason): made again while the
        reason says the node is catching up (CATCHING_UP), for up to SCENE_CATCH_UP s."""
        deadline = time.monotonic() + self.SCENE_CATCH_UP
        while True:
            answer, why = attempt()
            if why is None:
                return answer
            if not is_catching_up(why) or time.monotonic() > deadline:
                raise TrialError(f"{refused}: {why}")
            if self.lockstep:
                self.step(self.CATCH_UP_STEPS)
            time.sleep(0.1)

    def plan(self, method: str, seed: int, timeout: float = 120.0):
        """The planner's answer in the current scene (asked again while it is catching up)."""
        from packitin_msgs.srv import PlanPlacement

        request = PlanPlacement.Request(strategy=plan_strategy(method), seed=int(seed),
                                        scene_id=self.scene.scene_id if self.scene else "",
                                        insertion_path=self.insertion_path
                                        and method == "packitin")

        if request.insertion_path:  # the search takes a minute or more on a loaded machine
            timeout = max(timeout, 600.0)

        def ask():
            response = self._call(self.planner, request, timeout)
            return (response, None) if response.success else (None, response.message)

        return self._while_catching_up(ask, "/plan_placement refused")

    def pack(self, plan, time_limit: float = 20.0, timeout: float = 600.0, feedback=None):
        """Run the /pack_object goal for a plan; (result, metrics summary, wall seconds)."""
        from packitin_msgs.action import PackObject

        if not self.action.wait_for_server(timeout_sec=timeout):
            raise TrialError("no /pack_object action server")
        scene = self.scene
        # For this scene only: the MPC refuses it while its model is still of the previous one
        # (it builds the new model when /scene reaches it), and it is sent again while the MPC
        # is catching up (CATCHING_UP).
        goal = PackObject.Goal(pack_pose=plan.pack_pose,
                               collision_objects=list(plan.collision_objects),
                               time_limit=float(time_limit), scene_id=scene.scene_id,
                               plan_cost=float(plan.cost), blocked=bool(plan.blocked),
                               insertion_path=plan.insertion_path)
        with self._lock:
            self._metrics = FailureMetrics(held=scene.object_to_pack.name,
                                           objects=[o.name for o in scene.objects])
        started = time.monotonic()

        def send():
            with self._lock:
                rejections = len(self._rejections)
            sent = self.action.send_goal_async(
                goal, feedback_callback=(lambda m: feedback(m.feedback)) if feedback else None)
            self._wait(sent.done, 30.0, "answer to the /pack_object goal")
            handle = sent.result()
            return (handle, None) if handle.accepted else (None, self._rejection(rejections))

        try:
            handle = self._while_catching_up(send, "the /pack_object goal was rejected")
            result_future = handle.get_result_async()
            deadline = time.monotonic() + timeout
            while not result_future.done():
                if time.monotonic() > deadline:
                    handle.cancel_goal_async()
                    raise TrialError(f"no /pack_object result within {timeout:.0f} s of wall "
                                     "time")
                time.sleep(0.05)
            result = result_future.result().result
        finally:
            with self._lock:
                metrics, self._metrics = self._metrics, None
        return result, metrics.summary(), time.monotonic() - started

    def run(self, seed: int, method: str, reset: bool = True, time_limit: float = 20.0,
            timeout: float = 600.0, feedback=None, plan=None) -> TrialResult:
        """One trial on scene `seed` (reset to it first unless reset=False); plan given: used."""
        if reset:
            self.reset(seed)
        plan = plan or self.plan(method, seed)
        result, metrics, wall = self.pack(plan, time_limit, timeout, feedback)
        pose = lambda s: [s.position.x, s.position.y, s.position.z,  # noqa: E731
                          s.orientation.w, s.orientation.x, s.orientation.y, s.orientation.z]
        finite = lambda v: float(v) if math.isfinite(v) else None  # noqa: E731
        return TrialResult(
            seed=int(seed), method=method, outcome=OUTCOMES.get(result.outcome, "unknown"),
            message=result.message, execution_time=float(result.execution_time),
            final_distance=float(result.final_distance), mean_ee_force=finite(
                result.mean_ee_force), m_pos=metrics["m_pos"], m_rot=metrics["m_rot"],
            m_per=metrics["m_per"], plan_cost=float(plan.cost),
            collision_objects=list(plan.collision_objects),
            planning_time=float(plan.planning_time), wall_time=wall,
            pack_pose=pose(plan.pack_pose.pose), new_placements=int(result.new_placements),
            final_pack_pose=pose(result.pack_pose.pose),
            final_collision_objects=list(result.collision_objects),
            settling_bursts=self.settling_bursts, **insertion_summary(plan.insertion_path))
