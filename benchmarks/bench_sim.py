#!/usr/bin/env python3
"""Benchmark: real-time factor of the MuJoCo hardware node, headless, as fast as it can go.

Measures, in the same run and on the same generated scene:
  raw_physics   mj_step alone on the emulator's model (the floor nothing can beat),
  emulator      the ROS-free core: 1 kHz PD + FF controller, pump and force checks, mj_step,
  node          the hardware node as its own process (1 kHz controller, 120 Hz mocap with
                occlusion, joint states, clock, wrench, ground truth), as reported on
                /hardware/real_time_factor.
Ends with one JSON line. Usage: bench_sim.py [--seconds 20] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

# ros_isolation is in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
import ros_isolation  # noqa: E402

ros_isolation.isolate_this_process()

import mujoco  # noqa: E402
import rclpy  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from packitin_core.world import World, WorldOptions  # noqa: E402
from packitin_sim.emulator import Emulator  # noqa: E402
from packitin_sim.scene_generator import generate_scene  # noqa: E402


def raw_physics_rtf(world: World, seconds: float) -> float:
    world.reset()
    steps = int(seconds / world.model.opt.timestep)
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(world.model, world.data)
    return steps * world.model.opt.timestep / (time.perf_counter() - start)


def emulator_rtf(world: World, seconds: float) -> float:
    emulator = Emulator(world)
    steps = int(seconds / world.model.opt.timestep)
    start = time.perf_counter()
    emulator.step(steps)
    return steps * world.model.opt.timestep / (time.perf_counter() - start)


def node_rtf(seed: int, seconds: float, log_dir: Path, extra_args=()) -> list[float]:
    """Start the node as a process, read its real-time factor for `seconds`."""
    env = ros_isolation.isolated_ros_env(domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    node_exe = Path(sys.executable).parent / "packitin_hardware"
    argv = [str(node_exe), "--ros-args", "-p", "speed_factor:=0.0", "-p", f"scene_seed:={seed}",
            *extra_args,
            "--log-level", "warn"]
    readings: list[float] = []
    rclpy.init()
    try:
        with ros_isolation.NodeProcesses(env, log_dir) as processes:
            proc = processes.start("hardware", argv)
            node = rclpy.create_node("bench_sim")
            node.create_subscription(Float64, "/hardware/real_time_factor",
                                     lambda m: readings.append(m.data), 10)
            deadline = time.monotonic() + seconds + 15.0
            while len(readings) < seconds + 2 and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
                if proc.poll() is not None:
                    raise SystemExit(f"bench_sim: the hardware node exited:\n"
                                     f"{processes.log_text('hardware')[-2000:]}")
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return readings[2:]  # the first readings include start-up


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--seconds", type=float, default=20.0, help="wall seconds of node run")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--log-dir", type=Path, default=Path("out/bench_sim"))
    args = parser.parse_args()
    if args.seconds <= 0:
        raise SystemExit("bench_sim: --seconds must be positive")

    world = World(generate_scene(args.seed), WorldOptions())
    raw = raw_physics_rtf(world, 10.0)
    core = emulator_rtf(world, 10.0)
    print(f"raw mj_step            {raw:6.1f} x real time ({1e6 / (raw * 1000):.0f} us/step)")
    print(f"emulator core          {core:6.1f} x real time")
    readings = node_rtf(args.seed, args.seconds, args.log_dir)
    if not readings:
        raise SystemExit("bench_sim: no real-time factor readings from the node")
    node = statistics.median(readings)
    print(f"hardware node          {node:6.1f} x real time (median of {len(readings)} readings, "
          f"min {min(readings):.1f}, max {max(readings):.1f})")
    print(f"node / raw physics     {node / raw:6.2f}")
    print(json.dumps({"benchmark": "sim", "scene_seed": args.seed, "node_rtf": round(node, 2),
                      "emulator_rtf": round(core, 2), "raw_physics_rtf": round(raw, 2),
                      "node_vs_raw_physics": round(node / raw, 3),
                      "goal_node_rtf": 5.0, "goal_met": node >= 5.0}))


if __name__ == "__main__":
    main()
