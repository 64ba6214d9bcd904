"""Bad input fuzzing of the running graph (every node its own process): a few hundred generated
malformed /plan_placement requests and /pack_object goals, and malformed messages on every
topic a node subscribes to (NaN, inf, wrong lengths, unknown names, empty and huge arrays,
out-of-order stamps). Every call is answered, every node stays up, and valid requests
afterwards are answered as before."""

from __future__ import annotations

import copy
import math
import random
import re
import time

import numpy as np
import pytest
import rclpy
from fault_injection import (
    GOAL_DONE,
    LATCHED,
    SCENE_SEED,
    fault_graph_fixture,
    make_pack_pose,
)
from planner_answers import uniform_samples
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from packitin_core import panda
from packitin_core.messages import scene_description
from packitin_core.ros_util import call_service, to_time
from packitin_msgs.msg import (
    MocapBody,
    MocapFrame,
    ObjectDescription,
    ObjectState,
    ObjectStateArray,
    PumpState,
    RobotStatus,
    SceneDescription,
)
from packitin_msgs.srv import PlanPlacement, ResetScene
from packitin_sim.scene_generator import generate_scene

NAMES = list(panda.JOINT_NAMES)
SCENE = generate_scene(SCENE_SEED)
OBJECTS = [*SCENE.object_names, SCENE.object_to_pack]
BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e308)


@pytest.fixture(scope="module")
def faults(request, tmp_path_factory):
    yield from fault_graph_fixture(request, tmp_path_factory)


def reference_plan(g) -> PlanPlacement.Response:
    """A valid request's answer. The random strategy's pose is the seed's, settled: the same
    before and after a fault, whereas the best of 16 physics-informed samples can flip with a
    millimetre of creep in the scene."""
    informed = g.watch.plan(num_samples=16, settle_steps=16, seed=5)
    assert informed.success and uniform_samples(informed) == 16, informed.message
    p = informed.pack_pose.pose.position
    assert abs(p.x - 0.55) < 0.12 and abs(p.y) < 0.14 and 0.0 < p.z < 0.2  # in the crate
    response = g.watch.plan(strategy=PlanPlacement.Request.STRATEGY_RANDOM, seed=5)
    assert response.success, response.message
    return response


def assert_same_plan(a, b) -> None:
    pa, pb = a.pack_pose.pose.position, b.pack_pose.pose.position
    assert np.allclose([pa.x, pa.y, pa.z], [pb.x, pb.y, pb.z], atol=5e-3)
    assert a.samples_evaluated == b.samples_evaluated


# ---- /plan_placement -------------------------------------------------------------------------
def malformed_requests(rng: random.Random, count: int) -> list[PlanPlacement.Request]:
    names = ["", *OBJECTS, "sweetcorn_can", "banana", "ü" * 3, "x" * 20000, " passata",
             "PASSATA", "../../etc/passwd", "tea_box\n"]
    counts = [0, 1, 2, 24, 25, 1000, 2**31, 2**32 - 1]
    requests = []
    for _ in range(count):
        requests.append(PlanPlacement.Request(
            object_name=rng.choice(names), num_samples=rng.choice(counts),
            settle_steps=rng.choice(counts), strategy=rng.choice([0, 1, 2, 7, 255]),
            seed=rng.choice([0, 1, -1, 2**63 - 1, -2**63, rng.randrange(-2**40, 2**40)])))
    return requests


def test_a_few_hundred_malformed_plan_requests_are_all_answered(faults):
    g = faults
    before = reference_plan(g)
    requests = malformed_requests(random.Random(0), 300)
    answered, succeeded = 0, 0
    # Queued 8 at a time: the planner serves them in turn. (Its service queue is the default
    # depth of 10: requests beyond that, while it plans, are dropped by DDS unanswered.)
    for start in range(0, len(requests), 8):
        futures = [g.watch.planner.call_async(r) for r in requests[start:start + 8]]
        g.local.wait_for(lambda fs=futures: all(f.done() for f in fs), 120.0,
                         "answers to every queued request")
        for request, future in zip(requests[start:start + 8], futures, strict=True):
            response = future.result()
            answered += 1
            assert response.message, request
            if response.success:
                succeeded += 1
                p = response.pack_pose.pose.position
                assert all(math.isfinite(v) for v in (p.x, p.y, p.z)), request
                assert uniform_samples(response) <= 24, request  # capped
    assert answered == len(requests) and 0 < succeeded < answered
    g.assert_all_alive()
    assert_same_plan(reference_plan(g), before)


# ---- malformed messages on every subscribed topic ----------------------------------------------
def _floats(rng, n):
    return [rng.choice(BAD_FLOATS + (0.0, 0.1)) for _ in range(n)]


def joint_states(rng, now: float) -> list[JointState]:
    out = []
    for kind in ("nan", "inf", "short", "long", "unknown", "empty", "huge", "old", "future",
                 "duplicate", "no_velocity_short"):
        msg = JointState(name=list(NAMES), position=list(panda.HOME_QPOS),
                         velocity=[0.0] * 7)
        stamp = now
        if kind == "nan":
            msg.position = _floats(rng, 7)
        elif kind == "inf":
            msg.velocity = [math.inf] * 7
        elif kind == "short":
            msg.position = msg.position[:3]
        elif kind == "long":
            msg.velocity = [0.0] * 12
        elif kind == "unknown":
            msg.name = [f"fr3_joint{i}" for i in range(1, 8)]
        elif kind == "empty":
            msg.name, msg.position, msg.velocity = [], [], []
        elif kind == "huge":
            msg.name = [f"j{i}" for i in range(20000)]
            msg.position = [0.0] * 20000
        elif kind == "old":
            stamp = now - 0.5
        elif kind == "future":
            stamp = now + 1e6
        elif kind == "duplicate":
            msg.name = NAMES[:6] + [NAMES[0]]
        elif kind == "no_velocity_short":
            msg.velocity, msg.position = [], [0.0] * 6
        msg.header.stamp = to_time(max(stamp, 0.0))
        out.append(msg)
    return out


def mocap_frames(rng, now: float) -> list[MocapFrame]:
    out = []
    for kind in ("nan", "inf", "unknown", "empty", "huge", "old", "zero_quat", "future"):
        msg = MocapFrame(frame_number=rng.randrange(2**40))
        stamp = now
        bodies = []
        for name in OBJECTS:
            body = MocapBody(name=name, valid=True)
            body.pose.orientation.w = 1.0
            body.pose.position.x, body.pose.position.z = 0.55, 0.05
            bodies.append(body)
        if kind == "nan":
            bodies[0].pose.position.x = math.nan
        elif kind == "inf":
            bodies[1].pose.orientation.z = math.inf
        elif kind == "unknown":
            bodies = [MocapBody(name=f"ghost{i}", valid=True) for i in range(5)]
        elif kind == "empty":
            bodies = []
        elif kind == "huge":
            bodies = [MocapBody(name=f"b{i}", valid=True) for i in range(5000)]
        elif kind == "old":
            stamp = now - 0.5
        elif kind == "zero_quat":
            bodies[2].pose.orientation.w = 0.0
        elif kind == "future":
            stamp = now + 1e6
        msg.bodies = bodies
        msg.header.stamp = to_time(max(stamp, 0.0))
        msg.header.frame_id = "world"
        out.append(msg)
    return out


def object_states(rng, now: float) -> list[ObjectStateArray]:
    out = []
    for kind in ("nan", "inf", "unknown", "empty", "huge", "old", "zero_quat", "missing"):
        msg = ObjectStateArray()
        stamp = now
        states = [ObjectState(name=name) for name in OBJECTS]
        for s in states:
            s.pose.orientation.w, s.pose.position.x = 1.0, 0.55
        if kind == "nan":
            states[0].pose.position.y = math.nan
        elif kind == "inf":
            states[1].twist.linear.x = math.inf
        elif kind == "unknown":
            states = [ObjectState(name=f"ghost{i}") for i in range(4)]
        elif kind == "empty":
            states = []
        elif kind == "huge":
            states = [ObjectState(name=f"o{i}") for i in range(5000)]
        elif kind == "old":
            stamp = now - 0.5
        elif kind == "zero_quat":
            states[2].pose.orientation.w = 0.0
        elif kind == "missing":
            states = states[1:]
        msg.objects = states
        msg.header.stamp = to_time(max(stamp, 0.0))
        msg.header.frame_id = "world"
        out.append(msg)
    return out


def pump_states(rng) -> list[PumpState]:
    return [PumpState(state=state, attached_object=name, pull_force=force)
            for state, name, force in ((7, "passata", 0.0), (255, "", math.nan),
                                       (PumpState.STATE_HOLDING, "ghost", math.inf),
                                       (PumpState.STATE_HOLDING, "x" * 10000, -1e308))]


def robot_statuses(rng) -> list[RobotStatus]:
    return [RobotStatus(mode=mode, external_force=force, fault="")
            for mode, force in ((9, 0.0), (255, math.nan), (RobotStatus.MODE_TRACKING, math.inf),
                                (RobotStatus.MODE_HOLDING, -1e308))]


def trajectories(rng, now: float) -> list[JointTrajectory]:
    out = []
    for kind in ("nan", "short", "unknown", "empty", "huge", "old", "beyond"):
        msg = JointTrajectory(joint_names=list(NAMES))
        point = JointTrajectoryPoint(positions=list(panda.HOME_QPOS + 0.2))
        point.time_from_start.nanosec = 200_000_000
        points = [point]
        if kind == "nan":
            point.positions = _floats(rng, 7)
        elif kind == "short":
            point.positions = point.positions[:5]
        elif kind == "unknown":
            msg.joint_names = [f"fr3_joint{i}" for i in range(1, 8)]
        elif kind == "empty":
            points = []
        elif kind == "huge":
            points = [copy.deepcopy(point) for _ in range(12000)]
        elif kind == "old":
            msg.header.stamp = to_time(max(now - 5.0, 1e-3))
        elif kind == "beyond":
            point.positions = list(panda.JOINT_UPPER + 0.1)
        msg.points = points
        out.append(msg)
    return out


def test_malformed_messages_on_every_subscribed_topic_leave_every_node_up(faults):
    g = faults
    w = g.watch
    before = reference_plan(g)
    q_before = w.joints[-1][1]
    rng = random.Random(1)
    node = w.node
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    publishers = {topic: node.create_publisher(kind, topic, qos) for topic, kind, qos in (
        ("/joint_states", JointState, 10), ("/mocap/frames", MocapFrame, 10),
        ("/estimator/objects", ObjectStateArray, 10), ("/pump/state", PumpState, 10),
        ("/robot_status", RobotStatus, best_effort), ("/joint_trajectory", JointTrajectory, 10))}
    g.local.wait_for(lambda: all(p.get_subscription_count() > 0 for p in publishers.values()),
                     30.0, "the graph's subscriptions to every fuzzed topic")
    sent = 0
    for _ in range(6):  # rounds, each of every kind on every topic
        now = w.sim_time
        batches = {"/joint_states": joint_states(rng, now), "/mocap/frames": mocap_frames(
            rng, now), "/estimator/objects": object_states(rng, now),
            "/pump/state": pump_states(rng), "/robot_status": robot_statuses(rng),
            "/joint_trajectory": trajectories(rng, now)}
        for topic, messages in batches.items():
            for msg in messages:
                publishers[topic].publish(msg)
                sent += 1
                time.sleep(0.003)
    # Then one of each kind until the node says it dropped it: best-effort sensor queues
    # (depth 10, shared with the hardware's own streams) may have lost a kind in the rush.
    def frame(now, name, x=0.55):
        body = MocapBody(name=name, valid=True)
        body.pose.position.x, body.pose.orientation.w = x, 1.0
        msg = MocapFrame(bodies=[body])
        msg.header.stamp = to_time(now)
        return msg

    def joints(now, names, positions):
        msg = JointState(name=names, position=positions)
        msg.header.stamp = to_time(now)
        return msg

    unknown_joints = [f"fr3_joint{i}" for i in range(1, 8)]
    kinds = {
        ("estimator", "pose_nan"): lambda t: ("/mocap/frames", frame(t, OBJECTS[0], math.nan)),
        ("estimator", "unknown_body"): lambda t: ("/mocap/frames", frame(t, "ghost")),
        ("estimator", "mocap_out_of_order"): lambda t: ("/mocap/frames",
                                                        frame(t - 0.5, OBJECTS[0])),
        ("estimator", "joint_names"): lambda t: ("/joint_states",
                                                 joints(t, unknown_joints, [0.0] * 7)),
        ("estimator", "joint_size"): lambda t: ("/joint_states", joints(t, NAMES, [0.0] * 3)),
        ("estimator", "pump_state"): lambda t: ("/pump/state", PumpState(state=200)),
        ("mpc", "joint state dropped"): lambda t: ("/joint_states",
                                                   joints(t, unknown_joints, [0.0] * 7)),
    }
    for (name, kind), make in kinds.items():
        text = f"[estimator.{kind}]: dropped" if name == "estimator" else kind
        deadline = time.monotonic() + 20.0
        while text not in g.processes.log_text(name):
            assert time.monotonic() < deadline, f"{name} never said {text!r}"
            topic, msg = make(w.sim_time)
            publishers[topic].publish(msg)
            time.sleep(0.05)
    print(f"{sent} malformed messages sent")
    time.sleep(1.0)
    g.assert_all_alive()
    # The hardware refused every command (the arm did not move) and the rest recovered.
    assert np.abs(w.joints[-1][1] - q_before).max() < 5e-3
    assert "trajectory rejected" in g.processes.log_text("hardware")
    t = w.wait_sim(0.5)
    w.local.wait_for(lambda: any(s > t and all(o[0] == ObjectState.SOURCE_OBSERVED
                                               for o in states.values())
                                 for s, states in list(w.estimates)), 30.0,
                     "every object observed again")
    assert_same_plan(reference_plan(g), before)


def malformed_goals() -> list[tuple[str, object]]:
    from packitin_msgs.action import PackObject

    def goal(x=0.55, y=0.0, z=0.0625, frame="world", limit=1.0, names=(), quat=None, cost=0.0):
        pose = make_pack_pose(x, y, z)
        pose.header.frame_id = frame
        if quat is not None:
            o = pose.pose.orientation
            o.w, o.x, o.y, o.z = quat
        return PackObject.Goal(pack_pose=pose, collision_objects=list(names),
                               time_limit=float(limit), plan_cost=float(cost))

    return [("nan", goal(x=math.nan)), ("inf", goal(z=math.inf)), ("map frame", goal(
        frame="map")), ("outside", goal(x=2.0)), ("below floor", goal(z=-1.0)),
        ("negative limit", goal(limit=-1.0)), ("nan limit", goal(limit=math.nan)),
        ("inf limit", goal(limit=math.inf)), ("nan plan cost", goal(cost=math.nan)),
        ("negative plan cost", goal(cost=-1.0)), ("nan quat", goal(quat=(math.nan, 0, 0, 0))),
        ("zero quat", goal(quat=(0.0, 0.0, 0.0, 0.0))), ("unknown G", goal(names=["ghost"])),
        ("huge G", goal(names=[f"o{i}" for i in range(5000)])), ("empty frame", goal(frame=""))]


def test_malformed_pack_goals_are_all_answered_and_a_valid_one_runs(faults):
    g = faults
    w = g.watch
    assert w.action.wait_for_server(timeout_sec=30.0)
    answers = {}
    for what, goal in malformed_goals():
        future = w.action.send_goal_async(goal)
        g.local.wait_for(future.done, 30.0, f"the answer to the {what!r} goal")
        handle = future.result()
        answers[what] = handle.accepted
        if handle.accepted:  # accepted (e.g. an unknown name in G is ignored): it must end
            handle.cancel_goal_async()
            assert w.result(handle, 60.0).status in GOAL_DONE
    print(f"accepted: {[k for k, v in answers.items() if v]}")
    for what in ("nan", "inf", "map frame", "outside", "below floor", "negative limit",
                 "nan limit", "nan plan cost", "negative plan cost"):
        assert not answers[what], what
    g.assert_all_alive()
    t0 = w.sim_time
    handle = w.send_goal(reference_plan(g), time_limit=2.0)
    w.local.wait_for(lambda: len(w.plans_since(t0)) >= 3, 60.0, "plans of the valid goal")
    handle.cancel_goal_async()
    assert w.result(handle, 60.0).status in GOAL_DONE


def test_a_goal_with_a_nan_orientation_is_rejected(faults):
    goal = dict(malformed_goals())["nan quat"]
    future = faults.watch.action.send_goal_async(goal)
    faults.local.wait_for(future.done, 30.0, "the answer to the goal")
    handle = future.result()
    if handle.accepted:
        handle.cancel_goal_async()
        faults.watch.result(handle, 60.0)
    assert not handle.accepted


# ---- /scene --------------------------------------------------------------------------------------
def malformed_scenes() -> list[tuple[str, SceneDescription]]:
    base = scene_description(SCENE)
    base.header.frame_id = "world"

    def variant(change) -> SceneDescription:
        msg = copy.deepcopy(base)
        change(msg)
        msg.scene_id = "fuzzed"
        return msg

    def obj(index, **fields):
        def change(msg):
            for key, value in fields.items():
                target = msg.objects[index] if index >= 0 else msg.object_to_pack
                if key == "size":
                    target.size = value
                elif key in ("x", "z"):
                    setattr(target.pose.position, key, value)
                elif key == "w":
                    target.pose.orientation.w = value
                else:
                    setattr(target, key, value)
        return change

    def container_size(values):
        return lambda m: setattr(m, "container_size", values)

    return [
        ("nan container", variant(container_size([math.nan, 0.27, 0.15]))),
        ("negative container", variant(container_size([0.23, -0.27, 0.15]))),
        ("inf h_max", variant(lambda m: setattr(m, "h_max", math.inf))),
        ("nan container pose", variant(lambda m: setattr(m.container_pose.position, "x",
                                                         math.nan))),
        ("zero container quaternion", variant(lambda m: setattr(m.container_pose.orientation,
                                                                "w", 0.0))),
        ("nan mass", variant(obj(0, mass=math.nan))), ("zero mass", variant(obj(1, mass=0.0))),
        ("inf friction", variant(obj(0, friction=math.inf))),
        ("unknown shape", variant(obj(0, shape=7))),
        ("nan size", variant(obj(0, size=[math.nan, 0.1, 0.1]))),
        ("negative size", variant(obj(1, size=[0.05, 0.05, -0.1]))),
        ("empty name", variant(obj(0, name=""))),
        ("repeated name", variant(lambda m: m.objects.append(copy.deepcopy(m.objects[0])))),
        ("held object's name", variant(obj(0, name=SCENE.object_to_pack))),
        ("nan object pose", variant(obj(0, z=math.nan))),
        ("held object without name", variant(lambda m: setattr(m, "object_to_pack",
                                                               ObjectDescription()))),
        ("held object of unknown shape", variant(obj(-1, shape=9))),
    ]


def _refusals(g) -> dict[str, int]:
    logs = {n: g.processes.log_text(n) for n in ("estimator", "mpc", "planner")}
    return {"estimator": len(re.findall(r"scene 'fuzzed' refused", logs["estimator"])),
            "mpc": len(re.findall(r"scene 'fuzzed' refused", logs["mpc"])),
            "planner": len(re.findall(r"/scene message was rejected", logs["planner"]))}


def _scene_publisher(g):
    """A latched publisher in a context of its own, so that it can be destroyed (and its latched
    message with it) without touching the executor that spins the watcher."""
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=g.graph.domain_id)
    node = rclpy.create_node("scene_fuzzer", context=context)
    return context, node.create_publisher(SceneDescription, "/scene", LATCHED)


def test_malformed_scenes_are_refused_and_every_node_keeps_its_model(faults):
    g = faults
    before = reference_plan(g)
    context, publisher = _scene_publisher(g)
    try:
        g.local.wait_for(lambda: publisher.get_subscription_count() >= 3, 30.0,
                         "the nodes' /scene subscriptions")
        for i, (what, msg) in enumerate(malformed_scenes()):
            publisher.publish(msg)
            g.local.wait_for(lambda n=i + 1: min(_refusals(g).values()) >= n, 30.0,
                             f"every node to refuse the {what!r} scene ({_refusals(g)})")
    finally:
        context.try_shutdown()
    g.assert_all_alive()
    assert_same_plan(reference_plan(g), before)
    t0 = g.watch.sim_time
    handle = g.watch.send_goal(before, time_limit=2.0)  # the MPC kept its model too
    g.local.wait_for(lambda: len(g.watch.plans_since(t0)) >= 2, 60.0, "plans")
    handle.cancel_goal_async()
    g.watch.result(handle, 60.0)


def test_a_scene_of_many_overlapping_objects_is_refused_without_a_crash(faults):
    g = faults
    msg = scene_description(SCENE)
    msg.scene_id = "fuzzed"
    template = msg.objects[0]
    msg.objects = []
    for i in range(60):  # all at one spot: a valid message no model can step
        o = copy.deepcopy(template)
        o.name = f"can_{i}"
        msg.objects.append(o)
    context, publisher = _scene_publisher(g)
    try:
        g.local.wait_for(lambda: publisher.get_subscription_count() >= 3, 30.0,
                         "the nodes' /scene subscriptions")
        refused = _refusals(g)
        publisher.publish(msg)
        g.local.wait_for(lambda: _refusals(g)["estimator"] > refused["estimator"]
                         or not all(g.alive().values()), 30.0, "the estimator's refusal")
        time.sleep(2.0)
        died = {name: g.processes.log_text(name)[-600:]
                for name, up in g.alive().items() if not up}
    finally:
        context.try_shutdown()
        # The planner accepts the geometry (it builds models only to plan): give the graph its
        # scene back, and restart whoever died, for the tests after this one.
        for name, up in g.alive().items():
            if not up:
                g.kill(name)
                g.start(name)
        reset = g.watch.node.create_client(ResetScene, "/hardware/reset")
        # Generating a scene: 3 s on an idle machine, over 30 s on a loaded CI host.
        call_service(reset, ResetScene.Request(seed=SCENE_SEED), 90.0)
    assert not died, died
