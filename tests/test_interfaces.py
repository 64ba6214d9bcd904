"""The packitin_msgs interfaces: importable, with defaults that make "{}" a valid request."""

import math

from rclpy.serialization import deserialize_message, serialize_message

from packitin_msgs.action import PackObject
from packitin_msgs.msg import (
    MocapBody,
    MocapFrame,
    MpcDiagnostics,
    ObjectDescription,
    ObjectState,
    ObjectStateArray,
    PumpState,
    SceneDescription,
    TaskStatus,
)
from packitin_msgs.srv import (
    PlanPlacement,
    RenderImage,
    ResetScene,
    SetPump,
    SetSpeedFactor,
    StepSimulation,
)


def test_plan_placement_empty_request_means_defaults():
    request = PlanPlacement.Request()
    assert request.object_name == ""  # the scene's object to pack
    assert request.num_samples == 0  # the node's default S
    assert request.settle_steps == 0  # the node's default M
    assert request.strategy == PlanPlacement.Request.STRATEGY_PHYSICS_INFORMED
    assert PlanPlacement.Request.STRATEGY_RANDOM != PlanPlacement.Request.STRATEGY_PHYSICS_INFORMED


def test_plan_placement_response_carries_the_papers_outputs():
    response = PlanPlacement.Response()
    response.pack_pose.pose.position.x = 0.5
    response.collision_objects = ["soup_can", "tea_box"]
    response.cost = 12.5
    response.samples_evaluated = 300
    response.planning_time = 0.1
    back = deserialize_message(serialize_message(response), PlanPlacement.Response)
    assert back.collision_objects == ["soup_can", "tea_box"]
    assert back.pack_pose.pose.position.x == 0.5
    assert (back.cost, back.samples_evaluated) == (12.5, 300)


def test_task_status_stages_and_outcomes_are_distinct_and_ordered():
    stages = [TaskStatus.STAGE_IDLE, TaskStatus.STAGE_PRE_PACK, TaskStatus.STAGE_INSERT,
              TaskStatus.STAGE_FINE_TUNE, TaskStatus.STAGE_DONE]
    assert stages == sorted(stages) and len(set(stages)) == 5
    outcomes = {TaskStatus.OUTCOME_RUNNING, TaskStatus.OUTCOME_SUCCESS, TaskStatus.OUTCOME_TIMEOUT,
                TaskStatus.OUTCOME_FORCE_FAILURE, TaskStatus.OUTCOME_OBJECT_DETACHED,
                TaskStatus.OUTCOME_ABORTED}
    assert len(outcomes) == 6
    from packitin_mpc.goal import Outcome  # the one ROS-free outcome type, mapped by value

    assert {o.name: int(o) for o in Outcome} == {
        n.removeprefix("OUTCOME_"): getattr(TaskStatus, n) for n in dir(TaskStatus)
        if n.startswith("OUTCOME_")}


def test_mocap_frame_has_a_validity_flag_per_body():
    frame = MocapFrame()
    frame.bodies = [MocapBody(name="a", valid=True), MocapBody(name="b", valid=False)]
    back = deserialize_message(serialize_message(frame), MocapFrame)
    assert [(b.name, b.valid) for b in back.bodies] == [("a", True), ("b", False)]


def test_object_state_source_and_staleness():
    state = ObjectState(name="tuna_can", source=ObjectState.SOURCE_PREDICTED,
                        time_since_seen=math.inf)
    array = ObjectStateArray(objects=[state])
    back = deserialize_message(serialize_message(array), ObjectStateArray)
    assert back.objects[0].source == ObjectState.SOURCE_PREDICTED
    assert math.isinf(back.objects[0].time_since_seen)
    assert ObjectState.SOURCE_OBSERVED != ObjectState.SOURCE_PREDICTED


def test_scene_description_holds_container_and_objects():
    scene = SceneDescription(scene_id="s1", seed=7, h_max=0.12)
    scene.container_size = [0.3, 0.4, 0.15]
    scene.objects = [ObjectDescription(name="box", shape=ObjectDescription.SHAPE_BOX,
                                       size=[0.1, 0.2, 0.3], mass=0.4, friction=0.6)]
    back = deserialize_message(serialize_message(scene), SceneDescription)
    assert list(back.container_size) == [0.3, 0.4, 0.15]
    assert back.objects[0].name == "box" and list(back.objects[0].size) == [0.1, 0.2, 0.3]


def test_the_other_interfaces_exist_with_their_documented_fields():
    pump_fields = set(PumpState.get_fields_and_field_types())
    assert {"state", "attached_object", "pull_force", "moment"} <= pump_fields
    assert SetPump.Request.COMMAND_VACUUM != SetPump.Request.COMMAND_DROP_OFF
    assert "scene_file" in ResetScene.Request.get_fields_and_field_types()
    assert "steps" in StepSimulation.Request.get_fields_and_field_types()
    assert "speed_factor" in SetSpeedFactor.Request.get_fields_and_field_types()
    assert "path" in RenderImage.Response.get_fields_and_field_types()
    assert {"iteration_time", "cost", "replan_rate"} <= set(
        MpcDiagnostics.get_fields_and_field_types())
    goal_fields = PackObject.Goal.get_fields_and_field_types()
    assert {"pack_pose", "collision_objects", "time_limit"} <= set(goal_fields)
    assert "outcome" in PackObject.Result.get_fields_and_field_types()
