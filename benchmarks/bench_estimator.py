#!/usr/bin/env python3
"""Benchmark: the physics-based estimator against holding the last seen pose, under occlusion.

Replays scripted pushing episodes on the ROS-free emulator (the hardware node's physics, pump
and PD controller at 1 kHz; joint states at 500 Hz; the emulated OptiTrack at 120 Hz, with
bodies invalid whenever the robot or the held object blocks every camera) on generated scenes,
with the emulated world's masses and frictions off the nominal ones (the estimator models the
nominal scene) and mocap noise. In the same run, for every object-frame in which a container
object is occluded, it measures the position error against ground truth of
  (a) the estimator (PhysicsEstimator: physics from the last known state under the measured
      arm motion), and
  (b) the last seen pose (what the mocap driver keeps sending),
over all occluded object-frames and over those in which the object has moved more than
--moved-threshold from where it was last seen (the frames the estimator exists for). It also
reports the paper's M_per (physics estimates per frame, and as a fraction of object-frames) and
the cost of an estimator update. Ends with one JSON line.

Usage: bench_estimator.py [--episodes 8] [--seed 0] [--rate 60] [--timestep 0.002]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

# ros_isolation is in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
import ros_isolation  # noqa: E402

ros_isolation.isolate_this_process()

import numpy as np  # noqa: E402

from packitin_core.world import PUMP_HOLDING  # noqa: E402
from packitin_estimator.physics_estimator import EstimatorConfig, PhysicsEstimator  # noqa: E402
from packitin_sim.mocap import default_camera_positions  # noqa: E402
from packitin_sim.pushing_episodes import PushingEpisode  # noqa: E402
from packitin_sim.scene_generator import SceneGenerationError, generate_scene  # noqa: E402


def run_episode(seed: int, args) -> dict:
    scene = generate_scene(seed)
    cameras = default_camera_positions(np.asarray(scene.container.pos), radius=args.camera_radius,
                                       height=args.camera_height, count=args.cameras)
    episode = PushingEpisode(scene, seed=seed, cameras=cameras, mismatch=not args.no_mismatch,
                             position_noise=args.position_noise,
                             rotation_noise=args.rotation_noise)
    est = PhysicsEstimator(scene, EstimatorConfig(timestep=args.timestep))
    objects = list(scene.object_names)  # the container's objects (not the held one)
    last_seen: dict[str, np.ndarray] = {}
    visible: dict[str, bool] = {}
    rows = []     # (error estimator, error hold, moved since last seen) per occluded frame
    predicted_per_frame = []
    costs = []
    steps_before = est.steps

    def on_joint_state(t, q, qd):
        est.add_joint_state(t, q, qd)

    def on_mocap(t, readings):
        for r in readings:
            est.add_measurement(t, r.name, r.pos, r.quat, r.valid)
            visible[r.name] = r.valid
            if r.valid:
                last_seen[r.name] = r.pos.copy()

    def on_tick(tick):
        est.set_held_attached(episode.emulator.pump.state == PUMP_HOLDING)
        start = time.perf_counter()
        estimates = {e.name: e for e in est.update(tick.time)}
        costs.append(time.perf_counter() - start)
        predicted = 0
        for name in objects:
            e = estimates[name]
            predicted += not e.observed
            if visible.get(name, True) or name not in last_seen:
                continue
            truth = tick.truth[name][0]
            hold = float(np.linalg.norm(last_seen[name] - truth))
            rows.append((float(np.linalg.norm(e.pos - truth)), hold,
                         hold > args.moved_threshold))
        predicted_per_frame.append(predicted)

    episode.run(on_joint_state, on_mocap, on_tick, args.rate)
    displacement = max(float(np.linalg.norm(episode.truth()[n][0] - np.asarray(
        scene.placed(n).pos))) for n in objects)
    return dict(seed=seed, rows=rows, predicted=predicted_per_frame, objects=len(objects),
                costs=costs, steps=est.steps - steps_before, duration=episode.duration,
                max_displacement=displacement,
                detached=episode.emulator.pump.state != PUMP_HOLDING)


def summary(errors: np.ndarray) -> dict:
    if errors.size == 0:
        return dict(median=None, mean=None, p95=None)
    return dict(median=float(np.median(errors)), mean=float(errors.mean()),
                p95=float(np.percentile(errors, 95)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0, help="first scene / episode seed")
    parser.add_argument("--rate", type=float, default=60.0, help="estimator update rate, Hz")
    parser.add_argument("--timestep", type=float, default=0.002, help="estimator model step")
    parser.add_argument("--cameras", type=int, default=3, help="mocap cameras on a ring")
    parser.add_argument("--camera-radius", type=float, default=0.4,
                        help="m, ring radius about the container (0.4: an overhead rig)")
    parser.add_argument("--camera-height", type=float, default=2.2)
    parser.add_argument("--no-mismatch", action="store_true",
                        help="emulate the nominal masses and frictions (no sim-to-real gap)")
    parser.add_argument("--position-noise", type=float, default=0.0003, help="m, mocap std")
    parser.add_argument("--rotation-noise", type=float, default=0.003, help="rad, mocap std")
    parser.add_argument("--moved-threshold", type=float, default=0.002,
                        help="m from the last seen pose for a frame to count as 'moved'")
    args = parser.parse_args()
    if args.episodes < 1 or args.rate <= 0:
        raise SystemExit("bench_estimator: --episodes must be >= 1 and --rate positive")

    results = []
    seed = args.seed
    while len(results) < args.episodes:
        try:
            result = run_episode(seed, args)
        except SceneGenerationError as error:
            print(f"seed {seed}: skipped ({error})")
            seed += 1
            continue
        rows = np.array(result["rows"]).reshape(-1, 3)
        moved = rows[:, 2] > 0
        med_est = np.median(rows[moved, 0]) * 1000 if moved.any() else 0.0
        med_hold = np.median(rows[moved, 1]) * 1000 if moved.any() else 0.0
        print(f"seed {seed}: {len(rows):4d} occluded object-frames ({int(moved.sum()):4d} "
              f"moved), max displacement {result['max_displacement'] * 100:4.1f} cm, "
              f"moved frames: median error estimator {med_est:5.2f} mm vs hold "
              f"{med_hold:5.2f} mm" + (", the pump let go" if result["detached"] else ""))
        results.append(result)
        seed += 1

    rows = np.concatenate([np.array(r["rows"]).reshape(-1, 3) for r in results])
    moved = rows[:, 2] > 0
    all_est, all_hold = summary(rows[:, 0]), summary(rows[:, 1])
    moved_est, moved_hold = summary(rows[moved, 0]), summary(rows[moved, 1])
    frames = sum(len(r["predicted"]) for r in results)
    predicted = sum(sum(r["predicted"]) for r in results)
    object_frames = sum(len(r["predicted"]) * r["objects"] for r in results)
    m_per_fraction = predicted / object_frames
    m_per_paper = statistics.mean(statistics.mean(r["predicted"]) for r in results)
    costs = np.concatenate([r["costs"] for r in results])
    sim_time = sum(r["duration"] for r in results)
    steps = sum(r["steps"] for r in results)

    def ratio(a, b):
        return None if a is None or not b else a / b

    ratio_moved = ratio(moved_est["median"], moved_hold["median"])
    ratio_all_mean = ratio(all_est["mean"], all_hold["mean"])
    goal_met = (ratio_moved is not None and ratio_moved <= 0.5
                and moved_est["median"] < 0.01)
    print(f"occluded object-frames  {len(rows)} ({int(moved.sum())} moved > "
          f"{args.moved_threshold * 1000:.0f} mm since last seen)")
    for label, est, hold in (("all occluded", all_est, all_hold),
                             ("moved", moved_est, moved_hold)):
        if est["median"] is None:
            continue
        print(f"{label:13s} estimator median {est['median'] * 1000:6.2f} mm, mean "
              f"{est['mean'] * 1000:6.2f}, p95 {est['p95'] * 1000:6.2f} | hold last seen median "
              f"{hold['median'] * 1000:6.2f} mm, mean {hold['mean'] * 1000:6.2f}, p95 "
              f"{hold['p95'] * 1000:6.2f}")
    print(f"M_per                   {m_per_paper:.3f} physics estimates per frame "
          f"({m_per_fraction * 100:.1f} % of {object_frames} object-frames)")
    print(f"update cost             median {np.median(costs) * 1e6:.0f} us, mean "
          f"{costs.mean() * 1e6:.0f}, p99 {np.percentile(costs, 99) * 1e6:.0f}, max "
          f"{costs.max() * 1e6:.0f} at {args.rate:g} Hz ({steps / len(costs):.1f} physics "
          f"steps each); {costs.sum() / sim_time * 100:.1f} % of one core in real time")

    def mm(value):
        return None if value is None else round(value * 1000, 3)

    print(json.dumps({
        "benchmark": "estimator", "episodes": len(results), "first_seed": args.seed,
        "rate_hz": args.rate, "timestep": args.timestep, "cameras": args.cameras,
        "camera_radius": args.camera_radius, "mismatch": not args.no_mismatch,
        "position_noise": args.position_noise, "frames": frames,
        "occluded_object_frames": int(len(rows)), "moved_object_frames": int(moved.sum()),
        "moved_median_error_estimator_mm": mm(moved_est["median"]),
        "moved_median_error_hold_mm": mm(moved_hold["median"]),
        "moved_median_ratio": None if ratio_moved is None else round(ratio_moved, 3),
        "all_median_error_estimator_mm": mm(all_est["median"]),
        "all_median_error_hold_mm": mm(all_hold["median"]),
        "all_mean_error_estimator_mm": mm(all_est["mean"]),
        "all_mean_error_hold_mm": mm(all_hold["mean"]),
        "all_mean_ratio": None if ratio_all_mean is None else round(ratio_all_mean, 3),
        "m_per_per_frame": round(m_per_paper, 4), "m_per_fraction": round(m_per_fraction, 4),
        "update_cost_median_us": round(float(np.median(costs)) * 1e6, 1),
        "update_cost_p99_us": round(float(np.percentile(costs, 99)) * 1e6, 1),
        "real_time_cpu_fraction": round(float(costs.sum()) / sim_time, 4),
        "detached_episodes": sum(r["detached"] for r in results),
        "goal": "moved frames: median error of the estimator <= 0.5 x hold and < 10 mm",
        "goal_met": bool(goal_met)}))


if __name__ == "__main__":
    main()
