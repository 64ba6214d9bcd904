#!/usr/bin/env python3
"""The PackItIn demo: pack the carton into a generated, partly full crate, in simulation.

    demo.py [--out DIR] [--seed N] [--profile ideal|realistic|realistic_occluded]
            [--method packitin] [--free-space reduced|reachable|none|any]
            [--params graph.yaml] [--realtime] [--no-video] [--insertion-path]

Starts the whole graph as processes (MuJoCo hardware, estimator, planner, MPC, recorder) on
generated scene N (with --free-space, the generator's kind of scene of that seed, saved as
DIR/scene.yaml: none leaves the carton no free place at all), waits for it, asks
/plan_placement for a pose, runs the /pack_object goal and stops everything. Then, from the
recorded bag alone, writes DIR/before.png and DIR/after.png (overhead, like the paper's scene
figure) and DIR/run.mp4, and prints the outcome, the paper's metrics, the timings and where
the files are. Exit code 0 when the carton reached
the container base (FINE-TUNE, the paper's success), 1 otherwise, 2 on bad arguments.

Physics runs in lockstep with the MPC by default (it waits for each plan, so the outcome does
not depend on how fast the machine is); --realtime paces it by the wall clock instead, where
the MPC replans as often as the machine lets it (about 7 times a second on two cores, with the
whole graph running: too few for some scenes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ros_isolation  # noqa: E402


def fail(message: str, code: int = 1) -> None:
    print(f"demo: {message}", file=sys.stderr)
    raise SystemExit(code)


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument("--seed", type=int, default=6,
                        help="generated scene (6: one the system packs; see README, Benchmarks)")
    parser.add_argument("--profile", default="ideal",
                        help="ideal | realistic | realistic_occluded (profiles.yaml)")
    parser.add_argument("--method", default="packitin",
                        help="packitin | uninformed_physics | uninformed_pose")
    parser.add_argument("--free-space", choices=("reduced", "reachable", "none", "any"),
                        help="the kind of scene of --seed (packitin_sim.scene_generator."
                             "GeneratorSettings; default: the hardware's own, reduced)")
    parser.add_argument("--params", type=Path, help="YAML {node: {parameter: value}} on top")
    parser.add_argument("--realtime", action="store_true",
                        help="physics paced by the wall clock, not waiting for the MPC (the "
                             "default, lockstep, makes the outcome independent of the "
                             "machine's speed)")
    parser.add_argument("--time-limit", type=float, default=20.0, help="s of execution")
    parser.add_argument("--no-video", action="store_true")
    parser.add_argument("--insertion-path", action="store_true",
                        help="PackItIn's plan also searches an insertion path (seconds more) "
                             "that the goal follows")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import trial

    extra = {}
    if args.params:
        import yaml

        try:
            extra = yaml.safe_load(args.params.read_text()) or {}
        except (OSError, yaml.YAMLError) as error:
            fail(f"cannot read {args.params}: {error}", 2)
    try:
        overrides = trial.graph_overrides(args.profile, args.method, not args.realtime, extra)
    except ValueError as error:
        fail(str(error), 2)
    overrides.setdefault("hardware", {})["scene_seed"] = args.seed
    if args.seed < 0:
        fail("--seed must be >= 0", 2)
    if not (math.isfinite(args.time_limit) and args.time_limit > 0):
        fail(f"--time-limit must be a finite number of seconds > 0, got {args.time_limit}", 2)

    out = args.out.resolve()
    bag = out / "bag"
    if bag.exists():
        import shutil

        # Only a previous demo's bag (its metadata and MCAP files) is replaced, and it is said.
        ours = bag.is_dir() and (bag / "metadata.yaml").is_file() and all(
            p.name == "metadata.yaml" or p.suffix == ".mcap" for p in bag.iterdir())
        if not ours:
            fail(f"{bag} exists and is not a bag of an earlier demo: move it or give --out "
                 f"another folder", 2)
        print(f"demo: replacing the earlier run's bag in {bag}", flush=True)
        shutil.rmtree(bag)
    out.mkdir(parents=True, exist_ok=True)
    scene_file = None
    if args.free_space:
        from packitin_sim.scene_generator import (
            GeneratorSettings,
            SceneGenerationError,
            generate_scene,
        )

        try:
            scene_file = generate_scene(args.seed, settings=GeneratorSettings(
                free_space=args.free_space)).save(out / "scene.yaml")
        except SceneGenerationError as error:
            fail(f"{error}: try another --seed", 2)
        overrides["hardware"]["scene_file"] = str(scene_file)
    domain = ros_isolation.isolate_this_process()
    env = ros_isolation.isolated_ros_env(domain_id=domain)
    import graph
    import rclpy

    stop = []
    signal.signal(signal.SIGINT, lambda *_: stop.append(True))
    started = time.monotonic()
    rclpy.init()
    from packitin_core.ros_util import quiet_interrupts

    quiet_interrupts()  # Ctrl-C under load: no traceback from a finaliser
    runner = None
    custom = {"run_id": f"demo_{args.seed}_{int(time.time())}", "scene": f"seed {args.seed}",
              "seed": str(args.seed), "method": args.method, "profile": args.profile}
    try:
        with ros_isolation.NodeProcesses(env, out / "logs") as processes:
            graph.start_processes(processes, overrides, record=bag, custom_data=custom)
            try:
                graph.wait_until_up(timeout=120.0, cancelled=lambda: bool(stop),
                                    estimates=args.realtime)
            except TimeoutError as error:
                fail(f"{error} (logs in {out / 'logs'})")
            except KeyboardInterrupt:
                fail("interrupted", 130)
            up = time.monotonic() - started
            print(f"graph up in {up:.1f} s (ROS_DOMAIN_ID={domain}, LOCALHOST); "
                  f"scene seed {args.seed}, profile {args.profile}, method {args.method}")
            runner = trial.TrialRunner(lockstep=not args.realtime,
                                       insertion_path=args.insertion_path)
            try:
                runner._wait(lambda: runner.scene is not None, 30.0, "/scene")
                if not args.realtime:  # sim time stands still: settle the scene by stepping
                    if scene_file is None:
                        runner.reset(args.seed)
                    else:
                        runner.reset_to_file(scene_file)
                plan = runner.plan(args.method, args.seed)
                p = plan.pack_pose.pose.position
                print(f"plan: pack at ({p.x:.3f}, {p.y:.3f}, {p.z:.3f}), pushing "
                      f"{list(plan.collision_objects) or 'nothing'}; J={plan.cost:.4f} over "
                      f"{plan.samples_evaluated} samples in {plan.planning_time * 1e3:.0f} ms")
                if plan.insertion_path.times:
                    path = plan.insertion_path
                    print(f"insertion path: {path.times[-1]:.1f} s, "
                          f"{'reaches' if path.reached_base else 'does not reach'} the base "
                          f"in the search, pushes up to {path.max_push:.0f} N "
                          f"(searched in {path.search_time:.1f} s)")
                result = _pack(runner, args, plan, stop)
            except trial.TrialError as error:
                fail(f"{error} (logs in {out / 'logs'})")
            finally:
                runner.close()
                runner = None
            # The goal's last status and hold trajectory were published with its result; give
            # the recorder time to take them in (it lagged under load, and a bag without
            # them says the run never ended). Then SIGINT: the recorder closes the bag.
            time.sleep(RECORDER_DRAIN)
            processes.stop_all(timeout=10.0)
    finally:
        rclpy.try_shutdown()
    run_time = time.monotonic() - started

    files = {}
    render_started = time.monotonic()
    try:
        import bag_analysis

        files = bag_analysis.render_run(bag, out, video=not args.no_video, progress=True)
    except (OSError, ValueError, RuntimeError) as error:
        print(f"demo: could not render the run: {error}", file=sys.stderr)
    render_time = time.monotonic() - render_started
    success = result.outcome == "success"
    print(f"outcome: {result.outcome.upper()} ({result.message})")
    print(f"  execution {result.execution_time:.2f} s sim time, {result.wall_time:.1f} s wall; "
          f"final distance {result.final_distance * 100:.1f} cm; mean EE force "
          f"{result.mean_ee_force or 0.0:.2f} N")
    metric = lambda v, fmt: "n/a" if v is None else format(v, fmt)  # noqa: E731
    print(f"  M_pos {metric(result.m_pos, '.4f')} m, M_rot {metric(result.m_rot, '.4f')} rad, "
          f"M_per {metric(result.m_per, '.2f')} objects predicted per frame")
    print(f"timings: graph up {up:.1f} s, plan {result.planning_time:.2f} s, whole run "
          f"{run_time:.1f} s, renders {render_time:.1f} s")
    print(f"files: bag {bag}" + "".join(f", {k} {v}" for k, v in files.items())
          + f", logs {out / 'logs'}")
    (out / "result.json").write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    return 0 if success else 1


RECORDER_DRAIN = 1.0  # s


def _pack(runner, args, plan, stop):
    from tqdm import tqdm

    time_limit = args.time_limit
    stages = {0: "IDLE", 1: "PRE-PACK", 2: "INSERT", 3: "FINE-TUNE", 4: "DONE"}
    bar = tqdm(total=time_limit, unit="s", desc="packing", disable=None, mininterval=0.2,
               bar_format="{desc}: {n:.1f}/{total:.0f} s sim time {bar} {postfix}")

    def on_feedback(feedback):
        if stop:
            raise KeyboardInterrupt
        bar.n = min(time_limit, feedback.execution_time)
        bar.set_postfix_str(f"{stages.get(feedback.stage, '?')}, "
                            f"{feedback.distance_to_goal * 100:.1f} cm to go", refresh=True)

    try:
        return runner.run(args.seed, args.method, reset=False, time_limit=time_limit,
                          feedback=on_feedback, plan=plan)
    finally:
        bar.close()


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    raise SystemExit(main())
