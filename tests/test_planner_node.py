"""The placement planner node over real DDS: /plan_placement from another node, its markers,
and every kind of bad input answered with success=false while the node keeps serving."""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trial
from planner_answers import uniform_samples
from rclpy.parameter import Parameter
from visualization_msgs.msg import Marker, MarkerArray

from packitin_core.messages import scene_description
from packitin_core.ros_util import LATCHED, from_pose, set_pose
from packitin_msgs.msg import ObjectState, ObjectStateArray, SceneDescription
from packitin_msgs.srv import PlanPlacement
from packitin_planner.planner_node import PlannerNode
from packitin_sim.scene_generator import GeneratorSettings, generate_scene

# A full container (no collision-free placement): G is never empty.
SCENE = generate_scene(0, settings=GeneratorSettings(free_space="none"))
PARAMS_FILE = Path(__file__).resolve().parent.parent / "packitin_planner/config/planner.yaml"
Request = PlanPlacement.Request


def state_message(scene=SCENE, version: int = 1, nan_in: str | None = None,
                  leave_out: str | None = None) -> ObjectStateArray:
    """Poses of the scene's objects as a state estimate, plus the held object above the crate.
    header.stamp.sec carries `version`, so the test can see which message the node has."""
    msg = ObjectStateArray()
    msg.header.frame_id = "world"
    msg.header.stamp.sec = version
    for placed in scene.placed_objects:
        if placed.name == leave_out:
            continue
        state = ObjectState(name=placed.name, source=ObjectState.SOURCE_OBSERVED)
        pos = (math.nan, placed.pos[1], placed.pos[2]) if placed.name == nan_in else placed.pos
        set_pose(state.pose, pos, placed.quat)
        msg.objects.append(state)
    held = ObjectState(name=scene.object_to_pack, source=ObjectState.SOURCE_PREDICTED)
    set_pose(held.pose, (0.55, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0))
    msg.objects.append(held)
    return msg


class Client:
    """The test's node: publishes the scene and the states as the simulator and the estimator
    would (states at 20 Hz), calls /plan_placement and keeps the latest markers."""

    def __init__(self, graph, state_topic: str = "/estimator/objects"):
        self.graph = graph
        self.node = graph.create_node("planner_test_client")
        self.scene_pub = self.node.create_publisher(SceneDescription, "/scene", LATCHED)
        self.state_pub = self.node.create_publisher(ObjectStateArray, state_topic, 10)
        self.client = self.node.create_client(PlanPlacement, "/plan_placement")
        self.markers: MarkerArray | None = None
        self.state: ObjectStateArray | None = None
        self.node.create_timer(0.05, self._publish_state)

    def _publish_state(self) -> None:
        if self.state is not None:
            self.state_pub.publish(self.state)

    def publish_scene(self, scene=SCENE) -> None:
        msg = scene_description(scene)
        msg.header.frame_id = "world"
        self.scene_pub.publish(msg)

    def listen_to_markers(self) -> None:
        self.node.create_subscription(MarkerArray, "/plan_placement/markers",
                                      lambda m: setattr(self, "markers", m), LATCHED)

    def call(self, **fields) -> PlanPlacement.Response:
        return self.graph.call(self.client, Request(**fields), timeout=60.0)


def start_planner(graph, **parameters) -> PlannerNode:
    overrides = [Parameter(name, value=value) for name, value in parameters.items()]
    return graph.add(PlannerNode(context=graph.context, parameter_overrides=overrides))


def wait_until_planner_has(graph, planner: PlannerNode, version: int | None = None) -> None:
    graph.wait_for(lambda: planner._scene is not None, 20.0, "the planner to receive /scene")
    if version is not None:
        graph.wait_for(lambda: (state := planner.latest_state()) is not None
                       and state.header.stamp.sec == version, 20.0,
                       f"the planner to receive state version {version}")


def inside_container(pose) -> bool:
    pos, _ = from_pose(pose)
    local = SCENE.container.world_to_container(pos)
    return (abs(local[0]) < 0.5 * SCENE.container.width
            and abs(local[1]) < 0.5 * SCENE.container.length and 0.0 < local[2] < 0.2)


def test_plans_from_the_estimated_state_and_publishes_latched_markers(in_process_graph):
    planner = start_planner(in_process_graph)
    client = Client(in_process_graph)
    client.publish_scene()
    client.state = state_message()
    wait_until_planner_has(in_process_graph, planner, version=1)

    response = client.call()  # "{}": the scene's object, S = 300, M = 30, physics informed
    assert response.success, response.message
    assert uniform_samples(response) == 300
    assert response.pack_pose.header.frame_id == "world"
    assert inside_container(response.pack_pose.pose)
    assert set(response.collision_objects) <= set(SCENE.object_names)
    assert response.collision_objects  # no free placement in this scene: G is not empty
    assert 0.0 <= response.cost < 1000.0  # no lasting penetration at the best sample
    assert 0.0 < response.planning_time < 60.0
    assert "physics_informed" in response.message and "passata" in response.message

    # Latched: a subscriber that comes after the plan still gets it.
    client.listen_to_markers()
    in_process_graph.wait_for(lambda: client.markers is not None, 20.0, "the plan's markers")
    markers = {(m.ns, m.id): m for m in client.markers.markers}
    assert client.markers.markers[0].action == Marker.DELETEALL
    candidates = markers[("candidates", 0)]
    assert candidates.type == Marker.SPHERE_LIST
    assert len(candidates.points) == len(candidates.colors) == response.samples_evaluated
    greens = [c.g for c in candidates.colors]
    assert max(greens) == pytest.approx(1.0) and min(greens) == pytest.approx(0.0)  # by cost
    chosen = markers[("pack_pose", 0)]
    assert chosen.type == Marker.CUBE and chosen.header.frame_id == "world"
    np.testing.assert_allclose(from_pose(chosen.pose)[0], from_pose(response.pack_pose.pose)[0])
    outlined = [key for key in markers if key[0] == "collision_objects"]
    assert len(outlined) == len(response.collision_objects)  # each object of G, in orange
    assert "G=[" in markers[("label", 0)].text

    # Same request, same seed: the same answer.
    again = client.call()
    assert (again.pack_pose.pose, again.collision_objects, again.cost) == (
        response.pack_pose.pose, response.collision_objects, response.cost)


def test_the_random_strategy_returns_one_pose_with_its_collision_list(in_process_graph):
    planner = start_planner(in_process_graph)
    client = Client(in_process_graph)
    client.publish_scene()
    client.state = state_message()
    wait_until_planner_has(in_process_graph, planner, version=1)
    response = client.call(strategy=Request.STRATEGY_RANDOM, seed=11)
    assert response.success, response.message
    assert response.samples_evaluated == 1
    assert inside_container(response.pack_pose.pose)
    assert set(response.collision_objects) <= set(SCENE.object_names)
    assert "random" in response.message


def test_bad_input_is_answered_with_what_to_fix_and_the_node_keeps_serving(in_process_graph):
    planner = start_planner(in_process_graph, max_samples=40)
    client = Client(in_process_graph)

    def refused(expected: str, catching_up: bool = False, **fields) -> None:
        response = client.call(**fields)
        assert not response.success, f"expected a refusal mentioning {expected!r}"
        assert expected in response.message, response.message
        # The trial runner asks again exactly when the planner is catching up.
        assert trial.is_catching_up(response.message) == catching_up, response.message

    def served(**fields) -> PlanPlacement.Response:
        response = client.call(num_samples=10, **fields)
        assert response.success, response.message
        return response

    # Nothing received yet.
    refused("no scene received on /scene yet", catching_up=True)
    client.publish_scene()
    wait_until_planner_has(in_process_graph, planner)
    refused("no object states received on /estimator/objects yet", catching_up=True)
    refused("state_source:=ground_truth", catching_up=True)

    client.state = state_message(version=1)
    wait_until_planner_has(in_process_graph, planner, version=1)
    served()

    # Objects that cannot be packed.
    refused("unknown object 'banana'", object_name="banana")
    refused("or use one of ['passata', 'sweetcorn_can']", object_name="banana")
    served()
    refused("'tea_box' is already in the container", object_name="tea_box")
    assert served(object_name="sweetcorn_can").success  # another catalogue object is fine

    # Absurd counts are capped, and the answer says so.
    capped = client.call(num_samples=4_000_000_000, settle_steps=10)
    assert capped.success, capped.message
    assert uniform_samples(capped) == 40
    assert "num_samples 4000000000 capped to 40" in capped.message
    # Negative counts never reach the node: the fields are unsigned, and rclpy refuses them
    # on the client (when checking fields, or else when serialising the request).
    with pytest.raises(AssertionError):
        Request(num_samples=-1, check_fields=True)
    with pytest.raises((SystemError, OverflowError, ValueError)):
        client.client.call_async(Request(num_samples=-1))
    refused("unknown strategy 7", strategy=7)
    served()
    # A request for another scene than the latest /scene (one still on its way, say).
    refused(f"but the latest /scene is {SCENE.scene_id!r}: a newer /scene may be on its way",
            catching_up=True, scene_id="scene_999999")
    assert served(scene_id=SCENE.scene_id).scene_id == SCENE.scene_id
    # A new scene of the same geometry keeps the planner's model; the answer still names the
    # scene it was planned in (it had named the first, and the MPC refused such new
    # placements as planned in another scene).
    client.publish_scene(dataclasses.replace(SCENE, scene_id="same_geometry"))
    in_process_graph.wait_for(lambda: planner._scene.scene_id == "same_geometry", 20.0,
                              "the planner to take in the renamed scene")
    assert served().scene_id == "same_geometry"
    assert served(scene_id="same_geometry").scene_id == "same_geometry"
    client.publish_scene()
    in_process_graph.wait_for(lambda: planner._scene.scene_id == SCENE.scene_id, 20.0,
                              "the planner to take in the scene again")

    # A broken state: NaN in a pose, an object missing.
    client.state = state_message(version=2, nan_in="tea_box")
    wait_until_planner_has(in_process_graph, planner, version=2)
    refused("pose of tea_box is not finite")
    client.state = state_message(version=3, leave_out="soup_can")
    wait_until_planner_has(in_process_graph, planner, version=3)
    refused("the state has no pose for ['soup_can']")

    # A good state again: served as before.
    client.state = state_message(version=4)
    wait_until_planner_has(in_process_graph, planner, version=4)
    good = served(seed=3)
    assert uniform_samples(good) == 10 and inside_container(good.pack_pose.pose)


def test_plans_from_ground_truth_when_configured(in_process_graph):
    planner = start_planner(in_process_graph, state_source="ground_truth")
    estimator = Client(in_process_graph)  # publishes on /estimator/objects: not listened to
    estimator.publish_scene()
    estimator.state = state_message(version=1)
    wait_until_planner_has(in_process_graph, planner)
    refused = estimator.call(num_samples=5)
    assert not refused.success and "/ground_truth/objects" in refused.message
    truth = in_process_graph.create_node("ground_truth_publisher")
    publisher = truth.create_publisher(ObjectStateArray, "/ground_truth/objects", 10)
    truth.create_timer(0.05, lambda: publisher.publish(state_message(version=9)))
    wait_until_planner_has(in_process_graph, planner, version=9)
    response = estimator.call(num_samples=20)
    assert response.success, response.message
    assert uniform_samples(response) == 20


def test_geometry_from_a_scene_file_instead_of_the_topic(in_process_graph, tmp_path):
    path = SCENE.save(tmp_path / "scene.yaml")
    planner = start_planner(in_process_graph, scene_file=str(path))
    client = Client(in_process_graph)  # publishes no /scene
    client.state = state_message(version=5)
    wait_until_planner_has(in_process_graph, planner, version=5)
    response = client.call(num_samples=8)
    assert response.success, response.message
    assert inside_container(response.pack_pose.pose)


def test_an_insertion_path_comes_with_the_plan_when_asked_for(in_process_graph):
    planner = start_planner(in_process_graph, num_samples=40, **{
        "insertion.samples": 12, "insertion.iterations": 2})
    client = Client(in_process_graph)
    client.publish_scene()
    client.state = state_message()
    wait_until_planner_has(in_process_graph, planner, version=1)
    plain = client.call(seed=3)
    assert plain.success and not plain.insertion_path.times  # not asked for: none
    response = client.call(seed=3, insertion_path=True)
    assert response.success, response.message
    path = response.insertion_path
    assert response.pack_pose.pose == plain.pack_pose.pose  # the same plan, with a path
    assert len(path.times) == len(path.positions) == len(path.z_axes) == len(path.forces) >= 2
    pushes = [math.hypot(f.x, f.y, f.z) for f in path.forces]
    assert max(pushes) <= path.max_push + 1e-6 and all(map(math.isfinite, pushes))
    assert np.all(np.diff(path.times) > 0) and path.search_time > 0.0
    start, end = (np.array([p.x, p.y, p.z]) for p in (path.positions[0], path.positions[-1]))
    pack, _ = from_pose(response.pack_pose.pose)
    # From above the pose (the pre-pack clearance) down towards it, however far it got.
    assert start[2] > pack[2] + 0.08 and end[2] < start[2] - 0.02
    assert np.linalg.norm(start[:2] - pack[:2]) < 0.01
    for axis in path.z_axes:
        assert math.isclose(math.hypot(axis.x, axis.y, axis.z), 1.0, abs_tol=1e-6)
    assert "insertion path of" in response.message
    bad = planner.set_parameters([Parameter("insertion.samples", value=0)])[0]
    assert not bad.successful  # validated as it is set


def test_cost_parameters_are_validated_when_set(in_process_graph):
    planner = start_planner(in_process_graph)
    assert planner.set_parameters([Parameter("weights", value=[1.0, 2.0])])[0].successful is False
    assert planner.set_parameters([Parameter("beta", value=-3.0)])[0].successful is False
    result = planner.set_parameters([Parameter("weights", value=[1.0, 1.0, 20.0])])[0]
    assert result.successful and planner.settings.weights == (1.0, 1.0, 20.0)
    read_only = planner.set_parameters([Parameter("timestep", value=0.002)])[0]
    assert not read_only.successful



def test_the_console_script_runs_with_its_parameter_file(process_graph, tmp_path):
    """`packitin_planner --ros-args --params-file config/planner.yaml`, as its own process."""
    scene_file = SCENE.save(tmp_path / "scene.yaml")
    executable = Path(sys.executable).parent / "packitin_planner"
    process = process_graph.start("planner", [
        str(executable), "--ros-args", "--params-file", str(PARAMS_FILE),
        "-p", f"scene_file:={scene_file}"])
    client = Client(process_graph.local)
    client.state = state_message()
    deadline = time.monotonic() + 20.0
    while True:  # the first calls may come before the planner has discovered the state topic
        response = client.call(num_samples=6)
        if response.success or "no object states" not in response.message:
            break
        assert time.monotonic() < deadline, response.message
        time.sleep(0.2)
    assert process.poll() is None, "the planner process died"
    assert response.success, response.message
    assert uniform_samples(response) == 6 and inside_container(response.pack_pose.pose)
