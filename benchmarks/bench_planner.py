#!/usr/bin/env python3
"""Benchmark: one placement plan (S samples x M steps) against the raw rollout it is made of.

Measures, in the same run and on the same generated scene, alternating so that other load on
the machine hits both alike:
  raw_rollout   `mujoco.rollout` of the same S x M steps from the same initial states, on the
                same physics (the planner's model without its contact sensors), persistent
                thread pool, preallocated outputs, the planner's chunk size: the floor nothing
                can beat with this physics;
  no_solver     the same rollout with the constraint solver doing no iterations (contacts are
                found, not resolved): what collision detection and constraint set-up alone
                cost, near the floor of any solver setting;
  plan          PlacementPlanner.plan(): pre-settle, sampling, the rollout (M steps), the probe
                step for the lasting penetrations, the descent of the cheapest samples, costs,
                G;
  paper_j       the same plan without the descent (descent_candidates 0): the paper's J;
  service       (unless --no-node) /plan_placement of the planner node run as its own process,
                as a client sees it.
The machine's load average is printed with the figures: other processes on the same cores slow
all three alike, so compare ratios. Ends with one JSON line.
Usage: bench_planner.py [--seed 0] [--samples 300] [--steps 30]
"""

from __future__ import annotations

import argparse
import dataclasses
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
import mujoco.rollout  # noqa: E402
import numpy as np  # noqa: E402
import rclpy  # noqa: E402

from packitin_core.catalogue import add_object  # noqa: E402
from packitin_core.scene import build_scene_spec  # noqa: E402
from packitin_planner.placement import (  # noqa: E402
    ROLLOUT_CHUNK_SIZE,
    PlacementPlanner,
    PlannerSettings,
)
from packitin_sim.scene_generator import generate_scene  # noqa: E402

GOAL_PLAN_S = 0.2
GOAL_RATIO = 1.2


def plain_model(planner: PlacementPlanner) -> mujoco.MjModel:
    """The planner's physics without its sensors: same bodies in the same order, same options."""
    spec = build_scene_spec(planner.scene, timestep=planner.settings.timestep,
                            include_ground=False)
    add_object(spec, planner.object_spec, planner.object_name)
    model = spec.compile()
    model.opt.jacobian = planner.model.opt.jacobian
    model.opt.tolerance = planner.model.opt.tolerance
    assert (model.nq, model.nv) == (planner.model.nq, planner.model.nv)
    return model


def service_times(scene, planner: PlacementPlanner, repeats: int, threads: int,
                  log_dir: Path) -> list[float]:
    """Round trips of /plan_placement to the node as a process, planning from a state that this
    script publishes on /estimator/objects."""
    from packitin_core.ros_util import set_pose
    from packitin_msgs.msg import ObjectState, ObjectStateArray
    from packitin_msgs.srv import PlanPlacement

    log_dir.mkdir(parents=True, exist_ok=True)
    scene_file = scene.save(log_dir / "scene.yaml")
    env = ros_isolation.isolated_ros_env(domain_id=int(os.environ["ROS_DOMAIN_ID"]))
    argv = [str(Path(sys.executable).parent / "packitin_planner"), "--ros-args",
            "-p", f"scene_file:={scene_file}", "-p", f"threads:={threads}",
            "--log-level", "warn"]
    state = ObjectStateArray()
    state.header.frame_id = "world"
    for placed in scene.placed_objects:
        entry = ObjectState(name=placed.name)
        set_pose(entry.pose, placed.pos, placed.quat)
        state.objects.append(entry)
    times: list[float] = []
    rclpy.init()
    try:
        with ros_isolation.NodeProcesses(env, log_dir) as processes:
            proc = processes.start("planner", argv)
            node = rclpy.create_node("bench_planner")
            publisher = node.create_publisher(ObjectStateArray, "/estimator/objects", 10)
            node.create_timer(0.05, lambda: publisher.publish(state))
            client = node.create_client(PlanPlacement, "/plan_placement")
            deadline = time.monotonic() + 30.0
            while not client.wait_for_service(timeout_sec=0.2):
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise SystemExit("bench_planner: the planner node did not come up:\n"
                                     + processes.log_text("planner")[-2000:])
            for attempt in range(repeats + 1):  # the first call also waits for the state
                request = PlanPlacement.Request(seed=attempt)
                start = time.perf_counter()
                future = client.call_async(request)
                while not future.done():
                    rclpy.spin_once(node, timeout_sec=0.01)
                    if time.monotonic() > deadline + 60.0:
                        raise SystemExit("bench_planner: no answer from /plan_placement")
                response = future.result()
                if not response.success:
                    if "no object states" in response.message and attempt == 0:
                        time.sleep(0.5)
                        continue
                    raise SystemExit(f"bench_planner: plan failed: {response.message}")
                if attempt > 0:
                    times.append(time.perf_counter() - start)
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--samples", type=int, default=300, help="S")
    parser.add_argument("--steps", type=int, default=30, help="M")
    parser.add_argument("--threads", type=int, default=2, help="rollout threads")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each")
    parser.add_argument("--no-node", action="store_true", help="skip the service round trip")
    parser.add_argument("--log-dir", type=Path, default=Path("out/bench_planner"))
    args = parser.parse_args()
    if min(args.samples, args.steps, args.repeats) < 1 or args.threads < 0:
        raise SystemExit("bench_planner: --samples, --steps and --repeats must be >= 1")

    scene = generate_scene(args.seed)
    settings = PlannerSettings(num_samples=args.samples, settle_steps=args.steps,
                               threads=args.threads)
    planner = PlacementPlanner(scene, settings)
    paper_planner = PlacementPlanner(scene, dataclasses.replace(settings, descent_candidates=0))
    model = plain_model(planner)
    # The raw rollout starts from exactly the states the plan's rollout starts from.
    start_state = planner.start_state(None)
    positions, quats, _ = planner.sample_poses(args.samples, np.random.default_rng(args.seed))
    initial = planner.teleported(start_state, positions, quats)
    nstate = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    states = np.empty((args.samples, args.steps, nstate))
    sensors = np.empty((args.samples, args.steps, 0))
    warmstart = np.zeros((args.samples, model.nv))
    no_solver = plain_model(planner)
    no_solver.opt.iterations = 0
    rollout = mujoco.rollout.Rollout(nthread=args.threads)
    thread_data = [mujoco.MjData(model) for _ in range(max(1, args.threads))]

    def raw(physics: mujoco.MjModel = model) -> float:
        begin = time.perf_counter()
        rollout.rollout(physics, thread_data, initial, nstep=args.steps,
                        initial_warmstart=warmstart, state=states, sensordata=sensors,
                        chunk_size=ROLLOUT_CHUNK_SIZE)
        return time.perf_counter() - begin

    def plan(which: PlacementPlanner = planner) -> float:
        begin = time.perf_counter()
        which.plan(seed=args.seed)
        return time.perf_counter() - begin

    raw(), raw(no_solver), plan(), plan(paper_planner)  # warm-up: first-touch allocations
    raw_times, plan_times, floor_times, paper_times = [], [], [], []
    load_start = os.getloadavg()[0]
    cpu_start = time.process_time()
    wall_start = time.perf_counter()
    for _ in range(args.repeats):
        raw_times.append(raw())
        plan_times.append(plan())
        floor_times.append(raw(no_solver))
        paper_times.append(plan(paper_planner))
    busy = (time.process_time() - cpu_start) / (time.perf_counter() - wall_start)
    load_end = os.getloadavg()[0]
    result = planner.plan(seed=args.seed)
    raw_s, plan_s = statistics.median(raw_times), statistics.median(plan_times)
    floor_s = statistics.median(floor_times)
    paper_s = statistics.median(paper_times)
    steps = args.samples * args.steps
    us_per_step = raw_s * 1e6 / steps * max(1, args.threads)
    print(f"scene {scene.scene_id}: {len(scene.placed_objects)} objects, nv {model.nv}, "
          f"S={args.samples} M={args.steps}, {args.threads} threads, "
          f"load average {load_start:.2f} -> {load_end:.2f} on {os.cpu_count()} cores")
    print(f"raw mujoco.rollout      {raw_s * 1e3:7.1f} ms (median of {args.repeats}, min "
          f"{min(raw_times) * 1e3:.1f}); {us_per_step:.0f} us per step per thread")
    print(f"plan                    {plan_s * 1e3:7.1f} ms (median of {args.repeats}, min "
          f"{min(plan_times) * 1e3:.1f})")
    print(f"plan / raw rollout      {plan_s / raw_s:7.3f}")
    print(f"plan, paper's J         {paper_s * 1e3:7.1f} ms (median; no descent): the descent "
          f"costs {plan_s / paper_s:.2f}x")
    print(f"rollout, no solver its  {floor_s * 1e3:7.1f} ms (median; min "
          f"{min(floor_times) * 1e3:.1f}): near the floor of any solver setting")
    print(f"this process used {busy:.2f} cores while timing (of {args.threads or 1} asked)")
    print(f"best sample: J={result.cost:.4f}, G={result.collision_objects}")
    service = []
    if not args.no_node:
        service = service_times(scene, planner, args.repeats, args.threads, args.log_dir)
        print(f"/plan_placement (node)  {statistics.median(service) * 1e3:7.1f} ms "
              f"(median of {len(service)} round trips)")
    planner.close()
    paper_planner.close()
    rollout.close()
    print(json.dumps({
        "benchmark": "planner", "scene_seed": args.seed, "samples": args.samples,
        "settle_steps": args.steps, "threads": args.threads,
        "plan_s": round(plan_s, 4), "raw_rollout_s": round(raw_s, 4),
        "plan_vs_raw_rollout": round(plan_s / raw_s, 3),
        "plan_min_s": round(min(plan_times), 4), "raw_rollout_min_s": round(min(raw_times), 4),
        "raw_us_per_step_per_thread": round(us_per_step, 1),
        "no_solver_rollout_s": round(floor_s, 4),
        "paper_j_plan_s": round(paper_s, 4), "plan_vs_paper_j": round(plan_s / paper_s, 3),
        "load_average_start": round(load_start, 2),
        "service_s": round(statistics.median(service), 4) if service else None,
        "cores_used": round(busy, 2), "load_average": round(os.getloadavg()[0], 2),
        "goal_plan_s": GOAL_PLAN_S, "goal_ratio": GOAL_RATIO,
        "goal_plan_met": plan_s < GOAL_PLAN_S, "goal_ratio_met": plan_s / raw_s <= GOAL_RATIO}))


if __name__ == "__main__":
    main()
