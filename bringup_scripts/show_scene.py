#!/usr/bin/env python3
"""Start the hardware node on a generated scene and render it, through the running graph.

The most complete run of the graph until the packing demo lands: it starts the MuJoCo hardware
node as its own process, waits for it, saves the scene file, asks the node for overhead and
perspective renders, and reads back its state and the mocap validity of every object.

Usage: show_scene.py [--seed N] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ros_isolation  # noqa: E402

ros_isolation.isolate_this_process()

import rclpy  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from packitin_msgs.msg import MocapFrame, SceneDescription  # noqa: E402
from packitin_msgs.srv import RenderImage  # noqa: E402


def fail(message: str) -> None:
    print(f"show_scene: {message}", file=sys.stderr)
    raise SystemExit(1)


def main() -> None:
    parser = argparse.ArgumentParser(description="Render a generated scene via the graph.")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--out", type=Path, default=Path("out/scene"), help="output folder")
    args = parser.parse_args()
    if args.seed < 0:
        fail("--seed must be >= 0")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)

    env = ros_isolation.isolated_ros_env(domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    hardware = [str(Path(sys.executable).parent / "packitin_hardware"), "--ros-args",
                "-p", f"scene_seed:={args.seed}", "-p", f"render.output_dir:={out}",
                "--log-level", "warn"]
    started = time.monotonic()
    rclpy.init()
    try:
        with ros_isolation.NodeProcesses(env, out / "logs") as processes:
            proc = processes.start("hardware", hardware)
            node = rclpy.create_node("show_scene")
            got = {}
            latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            node.create_subscription(SceneDescription, "/scene",
                                     lambda m: got.setdefault("scene", m), latched)
            node.create_subscription(MocapFrame, "/mocap/frames",
                                     lambda m: got.__setitem__("mocap", m), 10)
            node.create_subscription(Float64, "/hardware/real_time_factor",
                                     lambda m: got.__setitem__("rtf", m.data), 10)
            render = node.create_client(RenderImage, "/hardware/render")
            deadline = time.monotonic() + 60.0
            while not ({"scene", "mocap", "rtf"} <= got.keys()):
                rclpy.spin_once(node, timeout_sec=0.1)
                if proc.poll() is not None:
                    fail(f"the hardware node exited: {processes.log_text('hardware')[-500:]}")
                if time.monotonic() > deadline:
                    fail("the hardware node did not come up within 60 s")
            renders = []
            for camera in ("overhead", "perspective"):
                future = render.call_async(RenderImage.Request(
                    camera=camera, path=str(out / f"{camera}.png"), width=960, height=720))
                rclpy.spin_until_future_complete(node, future, timeout_sec=30.0)
                response = future.result()
                if response is None or not response.success:
                    fail(f"render {camera} failed: {response.message if response else 'timeout'}")
                renders.append(response.path)
            node.destroy_node()
    finally:
        rclpy.try_shutdown()

    scene, mocap = got["scene"], got["mocap"]
    print(f"scene {scene.scene_id} (seed {scene.seed}): container "
          f"{' x '.join(f'{s:.2f}' for s in scene.container_size)} m, h_max {scene.h_max:.2f} m")
    print(f"  object to pack: {scene.object_to_pack.name} "
          f"({' x '.join(f'{s * 100:.1f}' for s in scene.object_to_pack.size)} cm, "
          f"{scene.object_to_pack.mass:.2f} kg)")
    for body in scene.objects:
        seen = next((b.valid for b in mocap.bodies if b.name == body.name), False)
        p = body.pose.position
        print(f"  {body.name:14s} at ({p.x:.3f}, {p.y:.3f}, {p.z:.3f})  mocap "
              f"{'seen' if seen else 'hidden'}")
    print(f"hardware node real-time factor {got['rtf']:.2f}; whole run "
          f"{time.monotonic() - started:.1f} s")
    print("renders: " + ", ".join(renders))


if __name__ == "__main__":
    main()
