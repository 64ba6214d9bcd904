#!/usr/bin/env python3
"""MPC packing trials without ROS: generated scene -> placement planner -> MPC closed loop.

For each scene seed: generate the scene, plan the pack pose and G with the placement planner
(S = 300, M = 30), then run the MPC (PackingMPC) against the ROS-free emulator in lockstep
(ClosedLoop: results do not depend on the machine's speed) until FINE-TUNE (the paper's
success), a force stop, detachment or the time limit. Prints one line per scene (outcome, time
to the base, max and mean EE force, final distance to the pack pose) and ends with one JSON
line. Usage:

  mpc_trials.py [--seeds 0-3,7 | --scenes N] [--jobs 2] [--time-limit 20] [--held-mode rigid]
                [--set thresholds.clearance=0.08 --set iterations_per_cycle=2] [--trace DIR]
                [--cycle 0.04] [--replans 1 [--replan-as-retry]]
                [--plan-delay cycle|none] [--objects truth|estimator]
                [--free-space reduced|reachable|none|any]
                [--insertion-path [--insertion-set samples=48]]

--cycle is the sim time per MPC cycle (one iLQR iteration each, a plan reaching the robot a
cycle after its state): 0.04 s by default, as the graph's lockstep_lead; in real time on two
cores about 0.14 s.

--plan-delay none: each plan acts at once, from the state it was made from (the graph's
lockstep hardware without its controller.command_delay). --objects estimator: the MPC gets
the object states from mocap frames through the physics estimator, as in the graph.

--free-space: the scenes' kind (packitin_sim.scene_generator.GeneratorSettings); reduced by
default, as the loop's earlier figures were measured; run_benchmark.py runs `any` scenes by
default.

--insertion-path: before the goal, search a force-limited insertion into the planned pose
(packitin_planner.insertion, from the poses the planner saw) and have each INSERT follow the
held object's path it found (packitin_core.paths.InsertionPath, the weights' path residual).

--replans N: after an INSERT stalls, plan the placement again from where the objects are now
and go for that goal instead (at most N times a scene; the MPC node's new_placements.max).
--replan-as-retry: the new goal starts as the stalled one's retry (lifting to its pre-pack pose
first, as the MPC node does); without it, afresh (in PRE-PACK, where a carton already low over
the spot goes straight on to INSERT).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import sys
import time
from pathlib import Path

# ros_isolation and trial are in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
import ros_isolation  # noqa: E402

ros_isolation.isolate_this_process()

import numpy as np  # noqa: E402
from trial import TrialRunner  # noqa: E402  (ROS-free to import)

from packitin_core.world import World, WorldOptions  # noqa: E402
from packitin_estimator.physics_estimator import PhysicsEstimator  # noqa: E402
from packitin_mpc.closed_loop import ClosedLoop  # noqa: E402
from packitin_mpc.controller import MPCOptions, PackingMPC  # noqa: E402
from packitin_mpc.costs import load_weights  # noqa: E402
from packitin_mpc.goal import GoalSettings, PackingGoal, Placement, PlacementAnswer  # noqa: E402
from packitin_planner.insertion import InsertionSearch, InsertionSettings  # noqa: E402
from packitin_planner.placement import PlacementPlanner, PlannerSettings  # noqa: E402
from packitin_sim.emulator import ControllerConfig, Emulator, Rate  # noqa: E402
from packitin_sim.scene_generator import GeneratorSettings, generate_scene  # noqa: E402

try:
    from tqdm import tqdm  # noqa: E402
except ImportError:  # plain prints instead
    tqdm = None


def parse_seeds(text: str) -> list[int]:
    seeds = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            low, high = part.split("-")
            seeds.extend(range(int(low), int(high) + 1))
        elif part:
            seeds.append(int(part))
    return seeds


def mpc_options(overrides: list[str], threads: int, held_mode: str) -> MPCOptions:
    """MPCOptions (holding as the emulator's pump does) with `name=value` /
    `thresholds.name=value` overrides."""
    options = MPCOptions(threads=threads, held_mode=held_mode)
    thresholds = options.thresholds
    for item in overrides:
        key, _, value = item.partition("=")
        target = thresholds if key.startswith("thresholds.") else options
        name = key.removeprefix("thresholds.")
        if not hasattr(target, name):
            raise SystemExit(f"mpc_trials: unknown option {key!r}")
        kind = type(getattr(target, name))
        parsed = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
        if target is thresholds:
            thresholds = dataclasses.replace(thresholds, **{name: parsed})
        else:
            options = dataclasses.replace(options, **{name: parsed})
    return dataclasses.replace(options, thresholds=thresholds)


def planner_settings(overrides: list[str]) -> PlannerSettings:
    """PlannerSettings with `name=value` overrides (numbers)."""
    settings = PlannerSettings()
    for item in overrides:
        key, _, value = item.partition("=")
        if not hasattr(settings, key):
            raise SystemExit(f"mpc_trials: unknown planner setting {key!r}")
        kind = type(getattr(settings, key))
        settings = dataclasses.replace(settings, **{key: kind(value)})
    return settings


def insertion_settings(overrides: list[str], threads: int, seed: int) -> InsertionSettings:
    """InsertionSettings with `name=value` overrides (numbers), rollout threads and seed."""
    values = {}
    for item in overrides:
        key, _, value = item.partition("=")
        if key not in InsertionSettings.__dataclass_fields__ or not value:
            raise SystemExit(f"mpc_trials: unknown insertion setting {item!r}")
        values[key] = json.loads(value)
    try:
        return InsertionSettings(**{**values, "threads": threads, "seed": seed})
    except (TypeError, ValueError) as error:
        raise SystemExit(f"mpc_trials: --insertion-set: {error}") from None


def yaw_error(task, world) -> float:
    """The held object's yaw error to the goal's, rad (0 when the goal has no yaw)."""
    if not hasattr(task, "yaw_error"):  # earlier controller versions: no yaw goals
        return 0.0
    return task.yaw_error(world.data.xmat[world.held_body].reshape(3, 3)[:, 0])


class MocapThroughEstimator:
    """Object states as the graph's MPC gets them: the emulator's bodies read at the mocap's
    frame rate (exact, every one seen: the `ideal` profile) and the joints at the joint-state
    rate, into the physics estimator, which is asked at each cycle. An observed object's pose
    is then its latest frame and its velocity a fit over the last frames, not the truth."""

    def __init__(self, scene, mocap_rate: float = 120.0, joint_rate: float = 500.0):
        self.estimator = PhysicsEstimator(scene)
        self.mocap, self.joints = Rate(mocap_rate), Rate(joint_rate)

    def observe(self, e) -> None:
        if self.joints.due(e.time):
            self._send_joints(e)
        if self.mocap.due(e.time):
            self._send_frame(e)

    def _send_joints(self, e) -> None:
        q, qd, _ = e.joint_state()
        self.estimator.add_joint_state(e.time, q, qd)

    def _send_frame(self, e) -> None:
        for name in self.estimator.names:
            self.estimator.add_measurement(e.time, name, *e.world.object_pose(name))

    def measure(self, e):
        # The lockstep hardware sends the state of the moment it waits at besides its schedule
        # (a stamp the estimator already has is ignored).
        self._send_joints(e)
        self._send_frame(e)
        objects, velocities = {}, {}
        for estimate in self.estimator.update(e.time):
            objects[estimate.name] = (estimate.pos, estimate.quat)
            velocities[estimate.name] = np.concatenate([estimate.angular, estimate.linear])
        return objects, velocities


def run_scene(job: dict) -> dict:
    seed = job["seed"]
    wall = time.perf_counter()
    scene = generate_scene(seed, settings=GeneratorSettings(free_space=job["free_space"]))
    plan_seed = seed if job["plan_seed"] == "scene" else int(job["plan_seed"])
    with PlacementPlanner(scene, planner_settings(job["planner_set"])) as planner:
        world = World(scene, WorldOptions(held_mode=job["held_mode"]))
        limit = job["force_limit"] if job["force_limit"] > 0 else math.inf
        emulator = Emulator(world, ControllerConfig(force_limit=limit))
        poses = None  # the generated scene's
        if job["plan_from"] == "settled":  # as the benchmark's trials: after the settling burst
            emulator.step(TrialRunner.SETTLE_STEPS)
            poses = {o.name: world.object_pose(o.name) for o in scene.placed_objects}
        placement = planner.plan(poses, seed=plan_seed)
        weights = load_weights(job["weights"]) if job["weights"] else None
        mpc = PackingMPC(scene, mpc_options(job["set"], job["threads"], job["held_mode"]), weights)

        path, searched = None, {}
        if job["insertion_path"]:  # search how to get down, from the poses the planner saw
            with InsertionSearch(scene, insertion_settings(job["insertion_set"], job["threads"],
                                                           seed)) as search:
                motion = search.search(poses, placement.pack_pos, placement.pack_quat)
            path = motion.path()
            searched = {"path_reached": motion.reached_base,
                        "path_search_s": round(motion.search_time, 1)}

        def placement_of(result, path=None) -> Placement:
            return Placement(result.pack_pos, None if job["no_yaw"] else result.pack_quat,
                             tuple(result.collision_objects), float(result.cost),
                             bool(result.blocked), path)

        replans = []  # (time, pack, G) of each new placement planned after a stall

        class PlannerPlacements:
            """New placements from the planner, in-process: planned at once from where the
            objects are now (the MPC node asks /plan_placement)."""

            unavailable = ""

            def ask(self, index: int) -> bool:
                poses = {o.name: world.object_pose(o.name) for o in scene.placed_objects}
                again = planner.plan(poses, seed=plan_seed + index)
                self._answer = PlacementAnswer(placement_of(again))
                replans.append((round(emulator.time, 3), np.round(again.pack_pos, 4).tolist(),
                                list(again.collision_objects)))
                return True

            def answer(self) -> PlacementAnswer:
                return self._answer

        settings = GoalSettings(time_limit=job["time_limit"],
                                max_new_placements=job["replans"],
                                placement_as_retry=job["replan_as_retry"])
        goal = PackingGoal(mpc, placement_of(placement, path), settings, PlannerPlacements())
        trace = []

        def on_cycle(plan, e):
            if job["trace"]:
                trace.append({"t": round(e.time, 3), "stage": plan.stage,
                              "path_time": round(mpc.task.path_time, 3),
                              "held": np.round(plan.held_position, 4).tolist(),
                              "force": np.round(e.external_force, 2).tolist(),
                              "cost": round(float(plan.stats.cost), 3),
                              "yaw_err": round(yaw_error(mpc.task, world), 3),
                              "q": np.round(world.arm_state()[0], 3).tolist(),
                              "alpha": plan.stats.step_size,
                              "reg": float(plan.stats.regularization),
                              "costs": {n: round(c, 4) for n, c in mpc.optimizer.cost_breakdown(
                                  mpc.task.target(mpc.options.horizon)).items() if c > 0.0},
                              "objects": {n: np.round(world.object_pose(n)[0], 4).tolist()
                                          for n in goal.placement.collision_objects}})

        sensor = MocapThroughEstimator(scene) if job["objects"] == "estimator" else None
        loop = ClosedLoop(emulator, mpc, cycle=job["cycle"], delayed=job["delayed"],
                          sensor=sensor)
        result = loop.run(on_cycle=on_cycle, goal=goal)
        held = mpc.held_position(mpc.full_state(loop.measure()))
        pack, G = goal.placement.position, list(goal.placement.collision_objects)
        mpc.close()
    out = {"seed": seed, "outcome": result.outcome, "stage": result.stage,
           "time_to_base": None if result.reached_fine_tune_at is None
           else round(result.reached_fine_tune_at, 3),
           "max_ee_force": round(getattr(result, "max_ee_force", math.nan), 2),  # nan: not kept
           "mean_ee_force": round(result.mean_ee_force, 3),
           "final_distance": round(result.final_distance, 4),
           "height_above_pack": round(float(held[2] - pack[2]), 4),
           "pack": np.round(pack, 4).tolist(), "G": G, "cycles": result.cycles,
           "retries": mpc.task.retries, "replans": replans,
           "iteration_ms": round(result.mean_iteration_time * 1e3, 1),
           "wall_s": round(time.perf_counter() - wall, 1), **searched}
    if job["trace"]:
        path = Path(job["trace"]) / f"seed_{seed:03d}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({**out, "trace": trace}))
    return out


def line(r: dict) -> str:
    base = f"{r['time_to_base']:5.2f} s" if r["time_to_base"] is not None else "   -   "
    return (f"seed {r['seed']:3d}: {r['outcome']:8s} stage {r['stage']:9s} base {base}  "
            f"max F {r['max_ee_force']:6.1f} N  mean F {r['mean_ee_force']:5.2f} N  "
            f"dist {100 * r['final_distance']:5.1f} cm  dz {100 * r['height_above_pack']:5.1f} "
            f"cm  |G| {len(r['G'])}  retries {r['retries']}  {r['iteration_ms']:.0f} ms/it  "
            f"({r['wall_s']:.0f} s)"
            + "".join(f"\n    replanned at {t:.2f} s: pack {p}, G {g}" for t, p, g in r["replans"]))


def main() -> None:
    parser = argparse.ArgumentParser(description="MPC packing trials on generated scenes.")
    parser.add_argument("--seeds", default="", help="scene seeds, e.g. 0-3,7")
    parser.add_argument("--scenes", type=int, default=4, help="seeds 0..N-1 (without --seeds)")
    parser.add_argument("--plan-seed", default="0",
                        help="placement planner seed, or 'scene': the scene's seed (as "
                             "run_benchmark.py's trials plan)")
    parser.add_argument("--plan-from", choices=["scene", "settled"], default="scene",
                        help="plan from the generated poses, or from the poses after the "
                             "benchmark's settling burst (0.5 s, the arm holding)")
    parser.add_argument("--free-space", choices=("reduced", "reachable", "none", "any"),
                        default="reduced", help="the scenes' kind (run_benchmark.py's default "
                        "is any; scenes of a seed that makes none are errors)")
    parser.add_argument("--time-limit", type=float, default=20.0, help="s of sim time")
    parser.add_argument("--held-mode", default="rigid", choices=["rigid", "suction"])
    parser.add_argument("--force-limit", type=float, default=0.0,
                        help="N of EE force that stops the robot (0 = off, the paper's sim)")
    parser.add_argument("--jobs", type=int, default=1, help="scenes run in parallel")
    parser.add_argument("--threads", type=int, default=0,
                        help="MPC threads per scene (0: 2 // jobs, at least 1)")
    parser.add_argument("--weights", default="", help="weights YAML (default: packaged)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="MPCOptions / thresholds.* override (repeatable)")
    parser.add_argument("--planner-set", action="append", default=[], metavar="KEY=VALUE",
                        help="PlannerSettings override, e.g. object_padding=0.006 (repeatable)")
    parser.add_argument("--cycle", type=float, default=0.04,
                        help="s of sim time per MPC cycle (each plan reaches the robot a "
                             "cycle after its state)")
    parser.add_argument("--plan-delay", choices=["cycle", "none"], default="cycle",
                        help="cycle: a plan reaches the robot a cycle after its state (real "
                             "time); none: at once (the graph's lockstep hardware waits)")
    parser.add_argument("--objects", choices=["truth", "estimator"], default="truth",
                        help="the MPC's object states: the emulator's, or mocap frames "
                             "through the physics estimator (as in the graph)")
    parser.add_argument("--trace", default="", help="write per-cycle traces to this folder")
    parser.add_argument("--no-yaw", action="store_true",
                        help="goal without the planner's yaw (position only)")
    parser.add_argument("--replans", type=int, default=0,
                        help="placements planned again from the current scene after an INSERT "
                             "stalls, at most this many per scene")
    parser.add_argument("--insertion-path", action="store_true",
                        help="search an insertion path for the planned pose first "
                             "(packitin_planner.insertion) and have each INSERT follow it")
    parser.add_argument("--insertion-set", action="append", default=[], metavar="KEY=VALUE",
                        help="InsertionSettings override, e.g. samples=48 (repeatable)")
    parser.add_argument("--replan-as-retry", action="store_true",
                        help="a re-planned goal starts as the stalled goal's retry")
    args = parser.parse_args()
    seeds = parse_seeds(args.seeds) if args.seeds else list(range(args.scenes))
    if not seeds or args.jobs < 1 or not 0.001 <= args.cycle <= 1.0:
        raise SystemExit("mpc_trials: no seeds, --jobs < 1, or --cycle outside [0.001, 1] s")
    if args.plan_seed != "scene" and not args.plan_seed.lstrip("-").isdigit():
        raise SystemExit(f"mpc_trials: --plan-seed must be an integer or 'scene', "
                         f"got {args.plan_seed!r}")
    mpc_options(args.set, 1, args.held_mode)  # bad overrides fail before any work
    planner_settings(args.planner_set)
    insertion_settings(args.insertion_set, 1, 0)
    threads = args.threads or max(1, 2 // args.jobs)
    jobs = [dict(seed=s, plan_seed=args.plan_seed, time_limit=args.time_limit,
                 held_mode=args.held_mode, force_limit=args.force_limit, threads=threads,
                 weights=args.weights, set=args.set, planner_set=args.planner_set,
                 trace=args.trace, no_yaw=args.no_yaw, cycle=args.cycle,
                 replans=args.replans, replan_as_retry=args.replan_as_retry,
                 delayed=args.plan_delay == "cycle", objects=args.objects,
                 plan_from=args.plan_from, free_space=args.free_space,
                 insertion_path=args.insertion_path, insertion_set=args.insertion_set)
            for s in seeds]
    print(f"{len(seeds)} scene(s), {args.jobs} job(s) x {threads} thread(s), "
          f"{args.held_mode} pump, limit {args.time_limit:g} s, overrides {args.set or 'none'}",
          flush=True)
    results = []
    if args.jobs == 1:
        iterator = map(run_scene, jobs)
        pool = None
    else:
        pool = multiprocessing.get_context("spawn").Pool(args.jobs)
        iterator = pool.imap(run_scene, jobs)
    bar = tqdm(total=len(jobs), unit="scene") if tqdm else None
    for r in iterator:
        results.append(r)
        (bar.write if bar else print)(line(r))
        if bar:
            bar.update()
        else:
            print(f"  [{len(results)}/{len(jobs)}]", flush=True)
    if bar:
        bar.close()
    if pool is not None:
        pool.close()
        pool.join()
    ok = [r for r in results if r["outcome"] == "success"]
    times = [r["time_to_base"] for r in ok]
    summary = {"benchmark": "mpc_trials", "scenes": len(results), "success": len(ok),
               "outcomes": {o: sum(r["outcome"] == o for r in results)
                            for o in sorted({r["outcome"] for r in results})},
               "time_to_base_mean": round(float(np.mean(times)), 2) if times else None,
               "time_to_base_std": round(float(np.std(times)), 2) if times else None,
               "final_distance_cm_mean": round(100 * float(np.mean(
                   [r["final_distance"] for r in results])), 2),
               "mean_ee_force": round(float(np.mean([r["mean_ee_force"] for r in results])), 3),
               "max_ee_force": round(max(r["max_ee_force"] for r in results), 2),
               "overrides": args.set, "planner_overrides": args.planner_set,
               "weights": args.weights or "default",
               "goal_yaw": not args.no_yaw, "replans": args.replans,
               "replan_as_retry": args.replan_as_retry, "plan_delay": args.plan_delay,
               "objects": args.objects, "plan_seed": args.plan_seed, "plan_from": args.plan_from,
               "free_space": args.free_space,
               "insertion_path": args.insertion_path, "insertion_set": args.insertion_set,
               "held_mode": args.held_mode, "time_limit": args.time_limit,
               "per_scene": [{k: r[k] for k in ("seed", "outcome", "time_to_base",
                                                "max_ee_force", "final_distance")}
                             for r in results]}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
