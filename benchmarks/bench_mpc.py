#!/usr/bin/env python3
"""Benchmark: MPC replans per second at T = 100 with five objects in the container.

Runs the MPC in closed loop against the ROS-free emulator on a generated scene (PRE-PACK
towards the container's centre, so trajectories move) and times one iLQR iteration per cycle,
with the default derivative skipping and, in the same run, with derivatives at every step.
Then packs the object into the same scene (planned pack pose and G, to FINE-TUNE or 12 s) and
reports the iterations whose horizon touches an object apart from those in free motion (the
derivatives of free-motion knots come from the robot alone, contact knots from the whole
scene). Reports median iteration times, their phases and the replans per second. Ends with
one JSON line. Usage: bench_mpc.py [--cycles 60] [--seed 0] [--interval 20]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

# ros_isolation is in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
import ros_isolation  # noqa: E402

ros_isolation.isolate_this_process()

import numpy as np  # noqa: E402

from packitin_core.world import World, WorldOptions  # noqa: E402
from packitin_mpc.closed_loop import ClosedLoop  # noqa: E402
from packitin_mpc.controller import MPCOptions, PackingMPC  # noqa: E402
from packitin_planner.placement import PlacementPlanner  # noqa: E402
from packitin_sim.emulator import Emulator  # noqa: E402
from packitin_sim.scene_generator import generate_scene  # noqa: E402

GOAL = 25.0  # replans per second, on this 2-core machine


def measure(scene, interval: int, cycles: int) -> dict:
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions(derivative_interval=interval))
    centre = np.array(scene.container.pos) + [0.0, 0.0, 0.5 * scene.object_to_pack_spec.height]
    mpc.set_goal(centre, [])
    stats = []
    loop = ClosedLoop(emulator, mpc)
    loop.run(time_limit=cycles * loop.cycle, on_cycle=lambda plan, _: stats.append(plan.stats))
    mpc.close()
    stats = stats[2:]  # the first cycles include allocation and warm-up
    return {"interval": interval, **summary(stats)}


def summary(stats: list) -> dict:
    median = lambda key: statistics.median(getattr(s, key) for s in stats)
    total = median("total_time")
    return {"cycles": len(stats), "iteration_ms": round(total * 1e3, 2),
            "derivatives_ms": round(median("derivative_time") * 1e3, 2),
            "backward_ms": round(median("backward_time") * 1e3, 2),
            "rollouts_ms": round(median("rollout_time") * 1e3, 2),
            "replans_per_s": round(1.0 / total, 1)}


def measure_packing(scene, interval: int, time_limit: float = 12.0) -> dict:
    """A whole packing run: iterations with a contact knot and without, apart."""
    with PlacementPlanner(scene) as planner:
        placement = planner.plan(seed=0)
    emulator = Emulator(World(scene, WorldOptions(held_mode="rigid")))
    mpc = PackingMPC(scene, MPCOptions(derivative_interval=interval))
    mpc.set_goal(placement.pack_pos, list(placement.collision_objects), placement.pack_quat)
    stats = []
    result = ClosedLoop(emulator, mpc).run(time_limit=time_limit, stop_at_fine_tune=True,
                                           on_cycle=lambda plan, _: stats.append(plan.stats))
    mpc.close()
    stats = stats[2:]
    contact = [s for s in stats if s.contact_knots > 0]
    free = [s for s in stats if s.contact_knots == 0]
    return {"outcome": result.outcome, "G": list(placement.collision_objects),
            "free": summary(free) if free else None,
            "contact": summary(contact) if contact else None}


def main() -> None:
    parser = argparse.ArgumentParser(description="MPC replans per second, T = 100.")
    parser.add_argument("--cycles", type=int, default=60, help="MPC cycles per setting")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--interval", type=int, default=MPCOptions().derivative_interval,
                        help="derivative interval to measure (default: the MPC's)")
    args = parser.parse_args()
    if args.cycles < 5 or args.interval < 1:
        raise SystemExit("bench_mpc: --cycles must be >= 5 and --interval >= 1")
    scene = generate_scene(args.seed)
    print(f"scene seed {args.seed}: {len(scene.placed_objects)} objects, T = 100, dt = 0.006")
    results = [measure(scene, args.interval, args.cycles), measure(scene, 1, args.cycles)]
    for r in results:
        print(f"derivatives every {r['interval']:2d} step(s): {r['iteration_ms']:6.1f} ms per "
              f"iteration (rollout + FD {r['derivatives_ms']:.1f}, backward "
              f"{r['backward_ms']:.1f}, line search {r['rollouts_ms']:.1f}) -> "
              f"{r['replans_per_s']:.1f} replans/s")
    default, every_step = results
    speedup = every_step["iteration_ms"] / default["iteration_ms"]
    print(f"skipping speed-up: {speedup:.2f}x")
    packing = measure_packing(scene, args.interval)
    print(f"packing run ({packing['outcome']}, G = {packing['G']}):")
    for kind in ("free", "contact"):
        r = packing[kind]
        if r is None:
            print(f"  {kind:7s}: no iterations")
            continue
        print(f"  {kind:7s}: {r['cycles']:4d} iterations, median {r['iteration_ms']:6.1f} ms "
              f"(rollout + FD {r['derivatives_ms']:.1f}, backward {r['backward_ms']:.1f}, "
              f"line search {r['rollouts_ms']:.1f}) -> {r['replans_per_s']:.1f} replans/s")
    # The goal holds for the whole task: free motion (PRE-PACK) and iterations in contact.
    free_met = default["replans_per_s"] >= GOAL
    contact_met = packing["contact"] is not None and packing["contact"]["replans_per_s"] >= GOAL
    print(f"goal {GOAL:g} replans/s: free motion {'met' if free_met else 'missed'}, in contact "
          f"{'met' if contact_met else 'missed'}")
    print(json.dumps({"benchmark": "mpc", "scene_seed": args.seed, "objects":
                      len(scene.placed_objects), "default": default, "every_step": every_step,
                      "speedup_vs_every_step": round(speedup, 2), "packing": packing,
                      "goal_replans_per_s": GOAL,
                      "goal_met_free_motion": free_met, "goal_met_in_contact": contact_met,
                      "goal_met": free_met and contact_met}))


if __name__ == "__main__":
    main()
