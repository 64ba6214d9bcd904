"""A PlanPlacement request and its response cross two OS processes over real DDS."""

import os
from pathlib import Path

from packitin_msgs.srv import PlanPlacement

RESPONDER = Path(__file__).parent / "processes" / "plan_placement_responder.py"


def test_plan_placement_round_trip_between_processes(process_graph):
    server = process_graph.start_python("responder", RESPONDER)
    client_node = process_graph.local.create_node("plan_placement_client")
    client = client_node.create_client(PlanPlacement, "plan_placement")

    request = PlanPlacement.Request(object_name="passata", num_samples=300, settle_steps=30,
                                    strategy=PlanPlacement.Request.STRATEGY_RANDOM, seed=42)
    response = process_graph.local.call(client, request, timeout=20.0)

    assert server.poll() is None, "the responder process died"
    assert response.success
    assert response.message == f"pid {server.pid} planned for passata"
    assert server.pid != os.getpid()
    assert response.pack_pose.header.frame_id == "world"
    position = response.pack_pose.pose.position
    assert (position.x, position.y, position.z) == (42.0, 300.0, 30.0)
    assert response.collision_objects == ["object_0", "object_1"]
    assert response.cost == 21.0 and response.samples_evaluated == 300


def test_processes_in_other_domains_are_not_seen(process_graph, tmp_path):
    """The responder runs in the graph's domain; a client in another domain must not find it."""
    import rclpy

    process_graph.start_python("responder", RESPONDER)
    seen = process_graph.local.create_node("probe").create_client(PlanPlacement, "plan_placement")
    assert seen.wait_for_service(timeout_sec=20.0)

    other_domain = (process_graph.domain_id % 101) + 1
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=other_domain)
    try:
        node = rclpy.create_node("outsider", context=context)
        outsider = node.create_client(PlanPlacement, "plan_placement")
        assert not outsider.wait_for_service(timeout_sec=2.0)
        node.destroy_node()
    finally:
        context.try_shutdown()
