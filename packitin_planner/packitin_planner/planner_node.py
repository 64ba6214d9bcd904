"""The placement planner node: /plan_placement (packitin_msgs/srv/PlanPlacement).

Plans from the latest object states (/estimator/objects, or /ground_truth/objects with
state_source:=ground_truth) over the geometry of /scene (or of a scene file), with the ROS-free
core in placement.py. Publishes the chosen pose, the objects of G and every sampled candidate
coloured by its cost as a latched visualization_msgs/MarkerArray on /plan_placement/markers.
Bad requests and missing or broken state are answered with success=false and a message saying
what to fix; the service never raises.

Run: ros2 run packitin_planner packitin_planner --ros-args --params-file <share>/config/planner.yaml
(in the venv: `packitin_planner --ros-args ...`).
"""

from __future__ import annotations

import math
import threading
import time
import traceback

import mujoco.rollout
import numpy as np
import rclpy
from geometry_msgs.msg import Point
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from packitin_core.catalogue import ObjectSpec, load_catalogue
from packitin_core.messages import (
    insertion_path_to_msg,
    poses_from_states,
    scene_from_description,
)
from packitin_core.ros_util import (
    LATCHED,
    LatchedSubscription,
    PolledStream,
    declare,
    from_time,
    run_node,
    set_pose,
    to_pose,
)
from packitin_core.scene import Scene
from packitin_msgs.msg import ObjectStateArray, SceneDescription
from packitin_msgs.srv import PlanPlacement
from packitin_planner.insertion import InsertionMotion, InsertionSearch, InsertionSettings
from packitin_planner.placement import (
    STRATEGY_PHYSICS_INFORMED,
    STRATEGY_RANDOM,
    PlacementPlanner,
    PlacementResult,
    PlannerSettings,
    PlanningInputError,
)

STATE_TOPICS = {"estimator": "/estimator/objects", "ground_truth": "/ground_truth/objects"}
STRATEGY_NAMES = {PlanPlacement.Request.STRATEGY_PHYSICS_INFORMED: STRATEGY_PHYSICS_INFORMED,
                  PlanPlacement.Request.STRATEGY_RANDOM: STRATEGY_RANDOM}
DEFAULT_FRAME = "world"
PATH_POINT_EVERY = 10  # search steps per path point: 40 ms apart, finer than the MPC needs
# Parameters that change the planner's costs or sample counts: settable while running.
_COST_PARAMETERS = ("num_samples", "settle_steps", "weights", "beta", "penetration_threshold",
                    "refine_fraction", "refine_elites", "refine_spread_xy", "refine_spread_yaw",
                    "tool_radius", "descent_candidates", "descent_speed", "descent_force",
                    "descent_settle_steps", "descent_tolerance", "blocked_rise",
                    "fallback_candidates")


class PlannerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("planner", **kwargs)
        p = lambda *a, **k: declare(self, *a, **k)
        defaults = PlannerSettings()
        self.params = dict(
            num_samples=p("num_samples", defaults.num_samples, "S: poses sampled per plan when "
                          "the request says 0", low=1, high=defaults.max_samples),
            settle_steps=p("settle_steps", defaults.settle_steps, "M: physics steps each sample "
                           "settles for when the request says 0", low=1,
                           high=defaults.max_settle_steps),
            max_samples=p("max_samples", defaults.max_samples, "requests for more samples are "
                          "capped to this (and the response says so)", read_only=True, low=1,
                          high=1_000_000),
            max_settle_steps=p("max_settle_steps", defaults.max_settle_steps, "requests for "
                               "more settle steps are capped to this", read_only=True, low=1,
                               high=100_000),
            weights=p("weights", [float(w) for w in defaults.weights], "W = (w_x, w_y, w_z): "
                      "weights of the displacement of each object in the cost J"),
            beta=p("beta", defaults.beta, "weight of each lasting penetration in J", low=0.0,
                   high=1e9),
            penetration_threshold=p("penetration_threshold", defaults.penetration_threshold,
                                    "m: contacts deeper than this after M steps are lasting "
                                    "penetrations", low=0.0, high=0.1),
            refine_fraction=p("refine_fraction", defaults.refine_fraction, "share of the S "
                              "samples drawn around the best of the others (0 = the paper's "
                              "uniform sampling only)", low=0.0, high=0.99),
            refine_elites=p("refine_elites", defaults.refine_elites, "how many of the first "
                            "round's best samples the refinement scatters around", low=1,
                            high=1000),
            refine_spread_xy=p("refine_spread_xy", defaults.refine_spread_xy, "m, standard "
                               "deviation of the refinement's x and y", low=0.0, high=0.5),
            refine_spread_yaw=p("refine_spread_yaw", defaults.refine_spread_yaw, "rad, "
                                "standard deviation of the refinement's yaw", low=0.0,
                                high=3.15),
            object_padding=p("object_padding", defaults.object_padding, "m the object to pack "
                             "is grown by sideways in the planner's model (room for the MPC's "
                             "placement error)", read_only=True, low=0.0, high=0.05),
            tool_radius=p("tool_radius", defaults.tool_radius, "m: where the pump housing goes "
                          "below the walls' top, its disc of this radius must fit inside them "
                          "too (0 = ignore the tool, the paper's planner)", low=0.0, high=0.2),
            descent_candidates=p("descent_candidates", defaults.descent_candidates, "how many "
                                 "of the cheapest samples are also brought down from above, "
                                 "held upright, their rise added to J (0 = the paper's J)",
                                 low=0, high=defaults.max_samples),
            descent_speed=p("descent_speed", defaults.descent_speed, "m/s, how fast a descent "
                            "comes down", low=0.01, high=2.0),
            descent_force=p("descent_force", defaults.descent_force, "N a descent pushes down "
                            "with besides the object's weight", low=0.0, high=100.0),
            descent_settle_steps=p("descent_settle_steps", defaults.descent_settle_steps,
                                   "physics steps a descent goes on for after the time to "
                                   "come down from its start", low=0, high=1000),
            descent_tolerance=p("descent_tolerance", defaults.descent_tolerance, "m a descent "
                                "may end above the floor at no cost", low=0.0, high=0.1),
            blocked_rise=p("blocked_rise", defaults.blocked_rise, "m a descent may end above "
                           "the floor beyond descent_tolerance before the pose is blocked (the "
                           "response's blocked: the object is expected to stay up there)",
                           low=0.0, high=1.0),
            fallback_candidates=p("fallback_candidates", defaults.fallback_candidates, "when "
                                  "every descent stays up: how many snug floor poses (least "
                                  "overlap with the objects' footprints) are scored and brought "
                                  "down too (0 = off)", low=0, high=1000),
            threads=p("threads", defaults.threads, "rollout threads (pinned: results are "
                      "reproducible for a given count); 0 = the service thread", read_only=True,
                      low=0, high=256),
            timestep=p("timestep", defaults.timestep, "s, physics step of the planner's model "
                       "(the MPC's)", read_only=True, low=0.0005, high=0.05),
            state_source=p("state_source", "estimator", "object poses to plan from: the "
                           "estimator's /estimator/objects or the simulator's "
                           "/ground_truth/objects", read_only=True,
                           choices=tuple(STATE_TOPICS)),
            scene_file=p("scene_file", "", "scene file (Scene.save) giving the geometry; empty "
                         "= the latched /scene topic", read_only=True),
            catalogue_file=p("catalogue_file", "", "object catalogue YAML: container walls and "
                             "the objects that can be packed; empty = packitin_core's",
                             read_only=True),
            markers=p("markers", True, "publish /plan_placement/markers"),
            insertion_samples=p("insertion.samples", InsertionSettings.samples, "insertion "
                                "search (requests with insertion_path): rollouts per "
                                "cross-entropy iteration", low=1, high=100_000),
            insertion_iterations=p("insertion.iterations", InsertionSettings.iterations,
                                   "insertion search: cross-entropy iterations", low=1,
                                   high=1000),
            insertion_force_limit=p("insertion.force_limit", InsertionSettings.force_limit,
                                    "N per axis the searched motion may push with", low=1.0,
                                    high=200.0),
            insertion_duration=p("insertion.duration", InsertionSettings.duration, "s from "
                                 "the pre-pack pose to the pack pose along the searched "
                                 "motion", low=0.5, high=20.0),
        )
        self.settings = self._settings_from(self.params)  # raises on bad values: start-up error
        self.catalogue = load_catalogue(self.params["catalogue_file"] or None)
        self._lock = threading.Lock()  # guards the scene, the state and the planners
        self._scene: Scene | None = None
        self._scene_error = ""
        self._state: ObjectStateArray | None = None
        self._state_received = 0.0
        self._planners: dict[str, PlacementPlanner] = {}
        self._search: InsertionSearch | None = None  # of self._search_scene, built on use
        self._search_scene: Scene | None = None
        self._rollout = mujoco.rollout.Rollout(nthread=int(self.params["threads"]))

        planning = MutuallyExclusiveCallbackGroup()  # one plan at a time: planners are stateful
        inputs = MutuallyExclusiveCallbackGroup()  # a new /scene may come while a plan runs
        self.state_topic = STATE_TOPICS[self.params["state_source"]]
        # The object states (60 Hz and more) are taken when a plan is asked for, not
        # delivered: their callbacks cost this idle node a tenth of a core in a benchmark.
        self._reader = rclpy.create_node("planner_state_reader", context=self.context,
                                         start_parameter_services=False)
        self._states = PolledStream(self._reader, ObjectStateArray, self.state_topic)
        if self.params["scene_file"]:
            self._set_scene(Scene.load(self.params["scene_file"]))
        else:
            self.scene_subscription = LatchedSubscription(
                self, SceneDescription, "/scene", self._on_scene, callback_group=inputs)
        self.pub_markers = self.create_publisher(MarkerArray, "/plan_placement/markers", LATCHED)
        self.create_service(PlanPlacement, "/plan_placement", self._on_plan,
                            callback_group=planning)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f"planning from {self.state_topic} over "
            f"{self.params['scene_file'] or '/scene'}: S={self.settings.num_samples}, "
            f"M={self.settings.settle_steps}, W={list(self.settings.weights)}, "
            f"beta={self.settings.beta:g}, {self.settings.threads} threads")

    # ---- parameters ------------------------------------------------------------------------------
    @staticmethod
    def _settings_from(values: dict) -> PlannerSettings:
        weights = [float(w) for w in values["weights"]]
        if len(weights) != 3:
            raise ValueError(f"weights must be 3 numbers (w_x, w_y, w_z), got {weights}")
        return PlannerSettings(
            num_samples=int(values["num_samples"]), settle_steps=int(values["settle_steps"]),
            weights=tuple(weights), beta=float(values["beta"]),
            penetration_threshold=float(values["penetration_threshold"]),
            timestep=float(values["timestep"]), threads=int(values["threads"]),
            max_samples=int(values["max_samples"]),
            max_settle_steps=int(values["max_settle_steps"]),
            refine_fraction=float(values["refine_fraction"]),
            refine_elites=int(values["refine_elites"]),
            refine_spread_xy=float(values["refine_spread_xy"]),
            refine_spread_yaw=float(values["refine_spread_yaw"]),
            object_padding=float(values["object_padding"]),
            tool_radius=float(values["tool_radius"]),
            descent_candidates=int(values["descent_candidates"]),
            descent_speed=float(values["descent_speed"]),
            descent_force=float(values["descent_force"]),
            descent_settle_steps=int(values["descent_settle_steps"]),
            descent_tolerance=float(values["descent_tolerance"]),
            blocked_rise=float(values["blocked_rise"]),
            fallback_candidates=int(values["fallback_candidates"]))

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        values = dict(self.params)
        for parameter in parameters:
            if parameter.name in _COST_PARAMETERS or parameter.name == "markers":
                values[parameter.name] = parameter.value
            elif parameter.name.startswith("insertion."):
                values[parameter.name.replace(".", "_")] = parameter.value
        try:
            settings = self._settings_from(values)
            self._insertion_settings(values)
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        with self._lock:
            self.params, self.settings = values, settings
        return SetParametersResult(successful=True)

    # ---- inputs ----------------------------------------------------------------------------------
    def _take_state(self) -> None:
        """The newest object states, if any came since the last look (under the lock)."""
        taken = self._states.take()
        if taken is not None:
            self._state, self._state_received = taken

    def latest_state(self) -> ObjectStateArray | None:
        """The object states a plan asked for now would start from."""
        with self._lock:
            self._take_state()
            return self._state

    def _on_scene(self, msg: SceneDescription) -> None:
        try:
            scene = scene_from_description(msg, self.catalogue)
        except ValueError as error:
            with self._lock:
                self._scene_error = f"the last /scene message was rejected: {error}"
            self.get_logger().error(self._scene_error)
            return
        self._set_scene(scene)

    def _set_scene(self, scene: Scene) -> None:
        with self._lock:
            current = self._scene
            self._scene, self._scene_error = scene, ""
            if current is not None and _same_geometry(current, scene):
                return  # a republished scene: the planners' models still hold
            # Dropped, not closed: a plan may still be running on one, and they share the
            # node's rollout pool, which is all that closing would stop.
            self._planners.clear()
        self.get_logger().info(f"scene {scene.scene_id}: {len(scene.placed_objects)} objects, "
                               f"object to pack {scene.object_to_pack}")

    # ---- the service -----------------------------------------------------------------------------
    def _on_plan(self, request: PlanPlacement.Request, response: PlanPlacement.Response):
        start = time.perf_counter()
        try:
            result, planner, scene, state = self._plan(request)
        except PlanningInputError as error:
            response.success, response.message = False, str(error)
            self.get_logger().warn(f"plan refused: {error}")
            return response
        except Exception as error:  # noqa: BLE001 - the service must answer, whatever broke
            response.success = False
            response.message = f"internal planner error ({type(error).__name__}: {error})"
            self.get_logger().error(f"{response.message}\n{traceback.format_exc()}")
            return response
        response.success = True
        response.pack_pose.header.frame_id = state.header.frame_id or DEFAULT_FRAME
        response.pack_pose.header.stamp = self.get_clock().now().to_msg()
        response.pack_pose.pose = to_pose(result.pack_pos, result.pack_quat)
        response.collision_objects = list(result.collision_objects)
        response.cost = float(result.cost)
        response.blocked = bool(result.blocked)
        response.samples_evaluated = result.samples_evaluated
        if request.insertion_path:
            try:
                motion = self._search_insertion(result, request, scene, state)
            except Exception as error:  # noqa: BLE001 - a pose without a path is still a plan
                result.notes.append(f"no insertion path: {type(error).__name__}: {error}")
                self.get_logger().error(f"insertion search failed\n{traceback.format_exc()}")
            else:
                response.insertion_path = insertion_path_to_msg(
                    motion.path(every=PATH_POINT_EVERY), motion.reached_base, motion.max_push,
                    motion.search_time)
                result.notes.append(
                    f"insertion path of {motion.times[-1]:.1f} s "
                    f"({'reaches' if motion.reached_base else 'does not reach'} the base in "
                    f"the search, pushes up to {motion.max_push:.0f} N; "
                    f"{motion.rollouts} rollouts in {motion.search_time:.1f} s)")
        response.planning_time = time.perf_counter() - start
        # The scene planned in, not the planner's: a planner built for an earlier scene of the
        # same geometry is kept (its model holds), and its scene's id is that scene's.
        response.scene_id = scene.scene_id
        response.message = _summary(result)
        self.get_logger().info(f"{response.message} in {response.planning_time * 1e3:.0f} ms")
        if self.params["markers"]:
            try:
                self.pub_markers.publish(self._markers(result, planner,
                                                       response.pack_pose.header))
            except Exception as error:  # noqa: BLE001 - a plan without markers is still a plan
                self.get_logger().error(f"markers not published: {error}")
        return response

    def _plan(self, request: PlanPlacement.Request):
        """(result, the planner that made it, the scene and the object states it planned in);
        PlanningInputError on bad input."""
        strategy = STRATEGY_NAMES.get(request.strategy)
        if strategy is None:
            raise PlanningInputError(
                f"unknown strategy {request.strategy}; use "
                f"{PlanPlacement.Request.STRATEGY_PHYSICS_INFORMED} (physics informed) or "
                f"{PlanPlacement.Request.STRATEGY_RANDOM} (random, the Uninformed Pose baseline)")
        with self._lock:
            self._take_state()
            scene, scene_error, state = self._scene, self._scene_error, self._state
            settings, received = self.settings, self._state_received
        if scene is None:
            raise PlanningInputError(scene_error or (
                "no scene received on /scene yet: start the hardware node (it publishes the "
                "scene latched) or set the scene_file parameter"))
        if state is None:
            other = next(source for source in STATE_TOPICS
                         if source != self.params["state_source"])
            raise PlanningInputError(
                f"no object states received on {self.state_topic} yet: start its publisher, "
                f"or run this node with state_source:={other} ({STATE_TOPICS[other]})")
        if request.scene_id and request.scene_id != scene.scene_id:
            raise PlanningInputError(
                f"asked to plan in scene {request.scene_id!r}, but the latest /scene is "
                f"{scene.scene_id!r}: a newer /scene may be on its way, ask again")
        planner = self._planner_for(scene, request.object_name or scene.object_to_pack)
        planner.settings = settings
        result = planner.plan(
            poses_from_states(state),
            num_samples=int(request.num_samples) or None,  # 0 = the node's default
            settle_steps=int(request.settle_steps) or None, seed=int(request.seed),
            strategy=strategy)
        age = time.time() - received
        result.notes.append(f"from the object states of t={from_time(state.header.stamp):.3f} s")
        if age > 1.0:
            result.notes.append(f"planned from a state received {age:.1f} s ago")
        return result, planner, scene, state

    @staticmethod
    def _insertion_settings(values: dict) -> InsertionSettings:
        return InsertionSettings(
            samples=int(values["insertion_samples"]),
            iterations=int(values["insertion_iterations"]),
            elites=min(InsertionSettings.elites, int(values["insertion_samples"])),
            force_limit=float(values["insertion_force_limit"]),
            duration=float(values["insertion_duration"]), threads=int(values["threads"]))

    def _search_insertion(self, result: PlacementResult, request: PlanPlacement.Request,
                          scene: Scene, state: ObjectStateArray) -> InsertionMotion:
        """A force-limited insertion into the planned pose, from the poses it planned from
        (called in the planning group only: one search at a time)."""
        with self._lock:
            params = dict(self.params)
        if (request.object_name or scene.object_to_pack) != scene.object_to_pack:
            raise PlanningInputError("an insertion path is searched for the scene's object to "
                                     "pack only")
        settings = self._insertion_settings(params)
        if self._search is None or self._search_scene is not scene \
                or self._search.settings != settings:
            if self._search is not None:
                self._search.close()
            self._search, self._search_scene = InsertionSearch(scene, settings), scene
        return self._search.search(poses_from_states(state), result.pack_pos, result.pack_quat,
                                   seed=int(request.seed))

    def _planner_for(self, scene: Scene, object_name: str) -> PlacementPlanner:
        """The planner of scene and object, built (model compile, a few ms) on first use."""
        with self._lock:
            planner = self._planners.get(object_name) if self._scene is scene else None
        if planner is not None:
            return planner
        spec = self._object_spec(scene, object_name)
        planner = PlacementPlanner(scene, self.settings, object_to_pack=spec,
                                   rollout=self._rollout)
        with self._lock:
            if self._scene is scene:  # not replaced meanwhile: keep it for the next call
                self._planners[object_name] = planner
        return planner

    def _object_spec(self, scene: Scene, name: str) -> ObjectSpec:
        if name == scene.object_to_pack:
            return scene.object_to_pack_spec
        if name in scene.object_names:
            raise PlanningInputError(f"{name!r} is already in the container; the object to "
                                     f"pack is {scene.object_to_pack!r}")
        if name in self.catalogue.names:
            return self.catalogue.get(name)
        packable = [scene.object_to_pack] + [n for n in self.catalogue.names
                                             if n not in scene.object_names
                                             and n != scene.object_to_pack]
        raise PlanningInputError(f"unknown object {name!r}: leave object_name empty for the "
                                 f"scene's {scene.object_to_pack!r}, or use one of {packable}")

    # ---- markers ---------------------------------------------------------------------------------
    def _markers(self, result: PlacementResult, planner: PlacementPlanner,
                 header) -> MarkerArray:
        markers = [Marker(action=Marker.DELETEALL)]
        markers[0].header = header
        base = dict(header=header, action=Marker.ADD, frame_locked=False)

        # The sampled candidates on the floor, green (cheapest) to red (dearest). The log scale
        # keeps the differences between good samples visible next to beta-sized penalties.
        candidates = Marker(ns="candidates", id=0, type=Marker.SPHERE_LIST, **base)
        candidates.pose.orientation.w = 1.0
        candidates.scale.x = candidates.scale.y = candidates.scale.z = 0.006
        floor_lift = 0.5 * planner.object_spec.height - 0.003  # dots just above the floor
        log_costs = np.log10(result.costs + 1e-4)
        span = max(float(log_costs.max() - log_costs.min()), 1e-9)
        for position, log_cost in zip(result.candidate_positions, log_costs, strict=True):
            level = float((log_cost - log_costs.min()) / span)
            candidates.points.append(Point(x=float(position[0]), y=float(position[1]),
                                           z=float(position[2] - floor_lift)))
            candidates.colors.append(ColorRGBA(r=level, g=1.0 - level, b=0.0, a=0.9))
        markers.append(candidates)

        chosen = Marker(ns="pack_pose", id=0, **base)
        set_pose(chosen.pose, result.pack_pos, result.pack_quat)
        _shape(chosen, planner.object_spec)
        chosen.color = ColorRGBA(r=0.1, g=0.9, b=0.2, a=0.6)
        markers.append(chosen)

        label = Marker(ns="label", id=0, type=Marker.TEXT_VIEW_FACING, **base)
        label.pose.position.x, label.pose.position.y = (float(v) for v in result.pack_pos[:2])
        label.pose.position.z = float(result.pack_pos[2]) + 0.12
        label.pose.orientation.w = 1.0
        label.scale.z = 0.02
        label.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        label.text = (f"{result.object_name}: J={result.cost:.3g}, "
                      f"G=[{', '.join(result.collision_objects)}]")
        markers.append(label)

        # The objects of G where the plan saw them (before settling), in orange.
        for index, name in enumerate(result.collision_objects):
            hit = Marker(ns="collision_objects", id=index, **base)
            set_pose(hit.pose, *result.initial_poses[name])
            _shape(hit, planner.scene.spec(name), grow=0.004)
            hit.color = ColorRGBA(r=1.0, g=0.55, b=0.0, a=0.45)
            markers.append(hit)
        return MarkerArray(markers=markers)

    def destroy_node(self):
        with self._lock:
            for planner in self._planners.values():
                planner.close()
            self._planners.clear()
            if self._search is not None:
                self._search.close()
                self._search = None
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None
        self._reader.destroy_node()
        return super().destroy_node()


def _shape(marker: Marker, spec: ObjectSpec, grow: float = 0.0) -> None:
    """Marker type and scale of an object (its full extents)."""
    if spec.shape == "box":
        marker.type = Marker.CUBE
        marker.scale.x, marker.scale.y, marker.scale.z = (float(s) + grow for s in spec.size)
    else:
        marker.type = Marker.CYLINDER
        marker.scale.x = marker.scale.y = 2.0 * spec.radius + grow
        marker.scale.z = spec.height + grow


def _same_geometry(a: Scene, b: Scene) -> bool:
    """Whether two scenes give the same planner model (poses come with each request)."""
    return (a.container == b.container and a.object_specs == b.object_specs
            and a.object_names == b.object_names and a.object_to_pack == b.object_to_pack)


def _summary(result: PlacementResult) -> str:
    yaw = math.degrees(float(result.candidate_yaws[result.best_index]))
    how = ("a random pose" if result.strategy == STRATEGY_RANDOM
           else f"best of {result.samples_evaluated} samples")
    head = (f"{result.strategy}: {result.object_name} at ({result.pack_pos[0]:.3f}, "
            f"{result.pack_pos[1]:.3f}, {result.pack_pos[2]:.3f}) sampled yaw {yaw:.0f} deg, "
            f"{how} x {result.settle_steps} steps, "
            f"J={result.cost:.4g} (displacement {result.displacement_cost:.4g}, "
            f"{result.lasting_penetrations} lasting penetrations), "
            f"G={list(result.collision_objects)}")
    return head + "".join(f"; {note}" for note in result.notes)


def main(args=None):
    run_node(PlannerNode, "planner", executor_threads=2, args=args)


if __name__ == "__main__":
    main()
