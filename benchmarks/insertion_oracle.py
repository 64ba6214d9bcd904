#!/usr/bin/env python3
"""What the physics allows: an offline search of insertion motions, with no real-time limit.

    insertion_oracle.py [--seeds 1000-1019] [--free-space none] [--poses 3]
                        [--samples 96] [--iterations 6] [--jobs 2] [--out out/oracle]
                        [--set force_limit=25 --set timestep=0.004]

For each seed: generate the scene, settle it as a trial does (the emulator, arm included),
plan the pack pose with the placement planner, then search for a force-limited insertion of
the carton into that pose (packitin_planner.insertion: the carton and the suction tool on a
compliant 6-DoF drive, cross-entropy over the knots of its path, the emulator's objects and
contacts), and the same for the next --poses - 1 poses the planner brought down. The best
motion of each pose is then replayed in changed models (half the timestep, MuJoCo's libccd
instead of its native collision, one contact point per convex pair instead of several, 30 %
less friction) to tell a robust motion from one lucky rollout.

A scene counts as packed by the oracle when some pose's best motion reaches the base (centre
within 1.5 cm of the pack height, tilt under 0.15 rad, 3 cm in x-y) in the nominal model, and
robustly when the same motion also reaches it in every changed model. Each best motion is also
replayed with the drive made more like the arm that has to follow it (`arm_variants`: the
Panda's reflected inertia at the tip; a wrist as stiff as its joint PD), which the robust count
leaves out. The straight descent
(the search's first candidate) is reported beside it: what a push from above does.

Prints a line per scene and a JSON summary; writes DIR/oracle.json (every scene, pose and
variant, the best motions' knots as a reference of what a good push looks like) and
DIR/oracle_paths.png (height and tilt of the carton over time, per scene).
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

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

VARIANTS = ("half_timestep", "libccd", "single_point", "low_friction")
# The drive changed towards the arm that must follow the motion: its reflected inertia the
# Panda's operational-space inertia at the tip over the container (6-12 kg, 0.36-0.63 kg m^2
# about the tilt axes), or its wrist as stiff as the joint PD's (100 Nm/rad, 12 Nm torques).
ARM_VARIANTS = {"arm_inertia": {"arm_mass": 8.0, "arm_inertia": 0.45},
                "stiff_wrist": {"angular_stiffness": 100.0, "torque_limit": 12.0}}


class OracleError(RuntimeError):
    pass


def parse_seeds(text: str) -> list[int]:
    seeds = []
    for part in text.split(","):
        try:
            if "-" in part:
                first, last = (int(v) for v in part.split("-"))
                seeds += list(range(first, last + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise OracleError(f"--seeds: cannot read {part!r} (e.g. 1000-1019,1030)") from None
    if not seeds or min(seeds) < 0:
        raise OracleError("--seeds must name seeds >= 0")
    return seeds


def parse_settings(pairs: list[str]) -> dict:
    from packitin_planner.insertion import InsertionSettings

    fields = {f.name: f for f in dataclasses.fields(InsertionSettings)}
    values = {}
    for pair in pairs:
        name, _, text = pair.partition("=")
        if name not in fields or not text:
            raise OracleError(f"--set {pair!r}: expected name=value, name one of "
                              f"{sorted(fields)}")
        try:
            values[name] = json.loads(text)
        except ValueError:
            raise OracleError(f"--set {pair!r}: the value is not a number") from None
        if isinstance(values[name], list):
            values[name] = tuple(values[name])
    try:
        InsertionSettings(**values)
    except (TypeError, ValueError) as error:
        raise OracleError(f"--set: {error}") from None
    return values


def settled_scene(seed: int, free_space: str):
    """The generated scene and its objects' poses after a trial's settling burst."""
    from trial import TrialRunner

    from packitin_core.world import World, WorldOptions
    from packitin_sim.emulator import ControllerConfig, Emulator
    from packitin_sim.scene_generator import GeneratorSettings, generate_scene

    scene = generate_scene(seed, settings=GeneratorSettings(free_space=free_space))
    world = World(scene, WorldOptions(held_mode="rigid"))
    Emulator(world, ControllerConfig()).step(TrialRunner.SETTLE_STEPS)
    return scene, {o.name: world.object_pose(o.name) for o in scene.placed_objects}


def candidate_poses(scene, placement, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The planner's pose, then the next best it brought down, each at least 2 cm or 0.3 rad
    from those before."""
    poses = [(np.asarray(placement.pack_pos), np.asarray(placement.pack_quat))]
    order = sorted(placement.descended, key=lambda i: placement.costs[i])
    for index in order:
        if len(poses) >= count:
            break
        pos = np.array(placement.candidate_positions[index], float)
        pos[2] = placement.pack_pos[2]
        yaw = float(placement.candidate_yaws[index])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, np.asarray(scene.container.quat, float),
                           np.array([math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]))
        if all(np.linalg.norm(pos[:2] - p[:2]) > 0.02 or abs(_yaw(quat) - _yaw(q)) > 0.3
               for p, q in poses):
            poses.append((pos, quat))
    return poses


def _yaw(quat) -> float:
    w, x, y, z = quat
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def variant_search(scene, settings, name: str):
    from packitin_planner.insertion import InsertionSearch, InsertionSettings

    base = InsertionSettings(**{**settings, "threads": 1})
    if name in ARM_VARIANTS:
        return InsertionSearch(scene, dataclasses.replace(base, **ARM_VARIANTS[name]))
    if name == "half_timestep":
        return InsertionSearch(scene, dataclasses.replace(base, timestep=0.5 * base.timestep))
    search = InsertionSearch(scene, base)
    opt = search.model.opt
    if name == "libccd":
        opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_NATIVECCD
    elif name == "single_point":  # one contact point per convex pair, not MuJoCo's several
        opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
    elif name == "low_friction":
        search.model.geom_friction[:, 0] *= 0.7
    return search


def run_scene(job: dict) -> dict:
    from packitin_planner.insertion import InsertionSearch, InsertionSettings
    from packitin_planner.placement import PlacementPlanner

    seed, wall = job["seed"], time.perf_counter()
    scene, poses = settled_scene(seed, job["free_space"])
    with PlacementPlanner(scene) as planner:
        placement = planner.plan(poses, seed=seed)
    settings = InsertionSettings(**{**job["settings"], "threads": job["threads"]})
    results = []
    with InsertionSearch(scene, settings) as search:
        for k, (pack_pos, pack_quat) in enumerate(candidate_poses(scene, placement,
                                                                  job["poses"])):
            motion = search.search(poses, pack_pos, pack_quat, seed=seed * 100 + k)
            results.append({"pose": k, "pack_pos": np.round(pack_pos, 4).tolist(),
                            "pack_yaw": round(_yaw(pack_quat), 3), "motion": motion})
    rows = []
    for r in results:
        motion = r.pop("motion")
        variants, arm = {}, {}
        if motion.reached_base:
            for name in (*VARIANTS, *ARM_VARIANTS):
                with variant_search(scene, job["settings"], name) as other:
                    reached = other.replay(poses, motion.knots, motion.knot_times,
                                           r["pack_pos"])["reached"]
                (arm if name in ARM_VARIANTS else variants)[name] = reached
        rows.append({**r, "reached": motion.reached_base, "robust": motion.reached_base
                     and all(variants.values()), "variants": variants, "arm_variants": arm,
                     "straight_reached": motion.straight_descent["reached"],
                     "straight_height": round(motion.straight_descent["height"], 4),
                     "height": round(motion.height_above_pack, 4),
                     "xy": round(motion.xy_error, 4), "tilt": round(motion.tilt, 3),
                     "disturbance": round(motion.disturbance, 4),
                     "max_push": round(motion.max_push, 1), "rollouts": motion.rollouts,
                     "search_s": round(motion.search_time, 1),
                     "knots": np.round(motion.knots, 4).tolist(),
                     "knot_times": np.round(motion.knot_times, 4).tolist(),
                     "path": {"t": np.round(motion.times[::10], 3).tolist(),
                              "z": np.round(motion.object_positions[::10, 2]
                                            - np.asarray(r["pack_pos"])[2], 4).tolist(),
                              "tilt": np.round(np.arccos(np.clip(
                                  1 - 2 * (motion.object_quats[::10, 1] ** 2
                                           + motion.object_quats[::10, 2] ** 2), -1, 1)),
                                  3).tolist()}})
    return {"seed": seed, "planner_cost": round(float(placement.cost), 4),
            "reached": any(r["reached"] for r in rows),
            "robust": any(r["robust"] for r in rows),
            "planner_pose_reached": rows[0]["reached"],
            "arm_variants": {name: any(p["arm_variants"].get(name, False) for p in rows)
                             for name in ARM_VARIANTS},
            "straight_reached": any(r["straight_reached"] for r in rows),
            "poses": rows, "wall_s": round(time.perf_counter() - wall, 1)}


def line(r: dict) -> str:
    cells = []
    for p in r["poses"]:
        mark = "robust" if p["robust"] else ("reached" if p["reached"] else "up")
        cells.append(f"pose {p['pose']}: {mark:7s} dz {100 * p['height']:5.1f} cm tilt "
                     f"{p['tilt']:4.2f} push {p['max_push']:4.0f} N "
                     f"arm-like {''.join('+' if v else '-' for v in p['arm_variants'].values())} "
                     f"(straight dz {100 * p['straight_height']:4.1f})")
    return f"seed {r['seed']}: " + " | ".join(cells) + f"  ({r['wall_s']:.0f} s)"


def paths_figure(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    cols = min(5, n)
    fig, axes = plt.subplots(math.ceil(n / cols), cols, figsize=(3.2 * cols,
                             2.4 * math.ceil(n / cols)), squeeze=False)
    for ax, r in zip(axes.flat, rows, strict=False):
        for p in r["poses"]:
            style = "-" if p["reached"] else ":"
            ax.plot(p["path"]["t"], np.array(p["path"]["z"]) * 100, style,
                    label=f"pose {p['pose']}{' (robust)' if p['robust'] else ''}")
        ax.axhline(1.5, color="grey", lw=0.5)
        ax.set_title(f"seed {r['seed']}", fontsize=8)
        ax.set_ylim(-2, 14)
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=5)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.supxlabel("time (s)", fontsize=8)
    fig.supylabel("carton height above its pack pose (cm)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1000-1019")
    parser.add_argument("--free-space", choices=("none", "reduced", "reachable", "any"),
                        default="none")
    parser.add_argument("--poses", type=int, default=3, help="poses searched per scene")
    parser.add_argument("--jobs", type=int, default=2, help="scenes searched side by side")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="packitin_planner.insertion.InsertionSettings field")
    parser.add_argument("--out", type=Path, default=Path("out/oracle"))
    args = parser.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
        settings = parse_settings(args.set)
        if args.poses < 1 or args.jobs < 1:
            raise OracleError("--poses and --jobs must be >= 1")
    except OracleError as error:
        print(f"insertion_oracle: {error}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    threads = max(1, 2 // args.jobs)
    jobs = [{"seed": s, "free_space": args.free_space, "poses": args.poses,
             "settings": settings, "threads": threads} for s in seeds]
    started = time.perf_counter()
    rows = []
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        for r in tqdm(pool.imap(run_scene, jobs), total=len(jobs), unit="scene", disable=None):
            rows.append(r)
            tqdm.write(line(r))
    summary = {"scenes": len(rows), "free_space": args.free_space,
               "reached": sum(r["reached"] for r in rows),
               "robust": sum(r["robust"] for r in rows),
               "planner_pose_reached": sum(r["planner_pose_reached"] for r in rows),
               "straight_reached": sum(r["straight_reached"] for r in rows),
               "arm_variants": {name: sum(r["arm_variants"][name] for r in rows)
                                for name in ARM_VARIANTS},
               "settings": settings, "poses": args.poses,
               "wall_s": round(time.perf_counter() - started, 1)}
    (args.out / "oracle.json").write_text(json.dumps({"summary": summary, "scenes": rows},
                                                     indent=1) + "\n")
    paths_figure(rows, args.out / "oracle_paths.png")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
