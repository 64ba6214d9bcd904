"""A node process that answers /plan_placement from the request alone.

It exists to prove that PlanPlacement requests and responses cross OS processes intact: every
response field is a documented function of the request (see test_interfaces_across_processes).
"""

import os

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import ExternalShutdownException

from packitin_msgs.srv import PlanPlacement


def respond(request: PlanPlacement.Request, response: PlanPlacement.Response):
    response.success = True
    response.message = f"pid {os.getpid()} planned for {request.object_name or '<default>'}"
    response.pack_pose = PoseStamped()
    response.pack_pose.header.frame_id = "world"
    response.pack_pose.pose.position.x = float(request.seed)
    response.pack_pose.pose.position.y = float(request.num_samples)
    response.pack_pose.pose.position.z = float(request.settle_steps)
    response.collision_objects = [f"object_{i}" for i in range(request.strategy + 1)]
    response.cost = 0.5 * request.seed
    response.samples_evaluated = request.num_samples
    response.planning_time = 0.25
    return response


def main():
    rclpy.init()
    node = rclpy.create_node("plan_placement_responder")
    node.create_service(PlanPlacement, "plan_placement", respond)
    node.get_logger().info("ready")
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
