#!/usr/bin/env python3
"""The paper's simulation experiment through the real node graph: PackItIn and its baselines.

    run_benchmark.py [--scenes 100] [--seed 0] [--methods packitin uninformed_physics
                     uninformed_pose] [--profile ideal|realistic|realistic_occluded]
                     [--workers 1] [--out DIR]
                     [--bags] [--free-space any|reachable|reduced|none] [--mode lockstep|realtime]
                     [--time-limit 20] [--params YAML [YAML ...]] [--insertion-path]
                     [--executor local|ray [--ray-address HOST:PORT] [--ray-cpus 2]]

The scenes are generated once, up front, from --seed on (a seed whose scene cannot be made is
skipped) and saved into DIR/scenes_<free space>, so every method packs exactly the same scenes.
Each scene's free place (whether the carton fits upright anywhere without touching, and where
the tool can set it down: packitin_sim.scene_generator.free_place_flags) goes into its trials'
results, and results.md splits each method's success by it.
Each worker runs the whole graph as processes in a ROS domain of its own, one graph per method
(the Uninformed Physics MPC is chosen at start-up), and resets the hardware to each of its
scenes in turn; trial i goes to worker i mod --workers, in a fixed order, so that a seed and a
worker count give the same trials. Exit conditions are the paper's: success when the carton
reaches the container base (stage FINE-TUNE), timeout after --time-limit s of execution, force
failure, object detached.

Writes DIR/results.json (per trial, and per method under methods.<name>), DIR/results.md (our
table beside the paper's), DIR/failure_metrics.png (box plots of M_pos, M_rot and M_per for
successful and failed trials, like the paper's failure-mode figure), for each failed trial an
overhead render before and after in DIR/images and, per method, a contact sheet of them
(DIR/failures_<method>.png), and with --bags a bag per trial in DIR/bags; DIR/trials.jsonl gets
a line per trial as it ends. Ends with one JSON line: the success count of each method.

--params: overlays {node: {parameter: value}} on the profile's. Several files, or a file with a
grid ({grid: {"node.parameter": [values]}}), make variants: every trial runs once per variant, and
the tables have a row per variant and method (load_variants).

--executor ray: each worker's trials run as a Ray task (ray_executor.py), on a local Ray instance
or the cluster at --ray-address, each task asking for --ray-cpus CPUs; the files written are the
local executor's.

--resume keeps the finished trials of DIR/trials.jsonl (a run interrupted with Ctrl-C, or one
too long for a sitting) and runs only the others: the same scenes, methods and settings, which
DIR/run.json records and a resume must match. Trials that ended in an error are run again. Each
trial records the commit it ran at; results.json lists them all under config.commits and
each method's under methods.<name>.commits, which results.md names when they are not the run's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

# ros_isolation, graph, trial and trial_metrics: in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
from trial_worker import (  # noqa: E402
    Trial,
    Variant,
    Worker,
    WorkerSettings,
    safe_name,
    trial_key,
)

import ros_isolation  # noqa: E402

FAILURES = ("timeout", "force_failure", "object_detached", "aborted", "error")
METRICS = ("execution_time", "final_distance", "mean_ee_force", "m_pos", "m_rot", "m_per",
           "planning_time")
LABELS = {"packitin": "PackItIn", "uninformed_physics": "Uninf. Physics",
          "uninformed_pose": "Uninf. Pose"}
# The paper's results: success, exec time (s), distance (cm), force (N), as mean and std.
PAPER_SIMULATION = {  # Table II, 100 simulated scenes
    "packitin": ("93 / 100", (8.1, 5.0), (2.0, 1.3), (0.35, 0.08)),
    "uninformed_physics": ("78 / 100", (10.2, 6.4), (3.8, 3.9), (0.24, 0.09)),
    "uninformed_pose": ("60 / 100", (15.7, 5.6), (4.2, 3.0), (0.34, 0.20)),
}
PAPER_HARDWARE = {  # Table I, 40 real scenes (success, force failure, detached, ...)
    "packitin": ("28 / 40", (10.74, 6.14), (5.0, 3.7), (5.36, 1.40)),
    "uninformed_physics": ("8 / 40", (16.44, 5.68), (6.7, 5.7), (7.52, 2.31)),
    "uninformed_pose": ("7 / 40", (17.85, 4.18), (7.7, 4.1), (4.97, 1.95)),
}


class BenchmarkError(RuntimeError):
    pass


def make_scenes(first_seed: int, count: int, folder: Path, progress: bool = True,
                free_space: str = "any") -> list:
    """(seed, file) of the first `count` seeds from first_seed whose scenes can be made, with
    the generator's free_space setting (packitin_sim.scene_generator.GeneratorSettings)."""
    from tqdm import tqdm

    from packitin_sim.scene_generator import GeneratorSettings, SceneGenerationError, generate_scene

    settings = GeneratorSettings(free_space=free_space)

    folder.mkdir(parents=True, exist_ok=True)
    scenes, seed = [], first_seed
    with tqdm(total=count, desc="scenes", unit="scene", disable=None if progress else True,
              leave=False) as bar:
        while len(scenes) < count:
            if seed > first_seed + 10 * count + 100:
                raise BenchmarkError(f"could not make {count} scenes from seed {first_seed}")
            path = folder / f"scene_{seed:06d}.yaml"
            try:
                if not path.exists():
                    generate_scene(seed, settings=settings).save(path)
                scenes.append((seed, path))
                bar.update()
            except SceneGenerationError:
                pass
            seed += 1
    return scenes


FREE_PLACE_FILE = "free_place.json"


def free_places(scenes, folder: Path) -> dict[int, dict]:
    """seed -> free_place_flags of each scene, kept in folder/free_place.json by file name
    (the scenes are fixed by their seed, so a later run reuses them)."""
    from packitin_core.scene import Scene
    from packitin_sim.scene_generator import free_place_flags

    path = folder / FREE_PLACE_FILE
    try:
        known = json.loads(path.read_text()) if path.exists() else {}
    except ValueError:
        known = {}
    flags = {}
    for seed, scene_file in scenes:
        if scene_file.name not in known:
            known[scene_file.name] = free_place_flags(Scene.load(scene_file))
        flags[seed] = known[scene_file.name]
    path.write_text(json.dumps(known, indent=1, sort_keys=True) + "\n")
    return flags


def free_place_kind(flags: dict | None) -> str:
    """The room a scene leaves: 'reachable' (a free place the tool can set the carton in),
    'wall' (free places only where the tool cannot reach), 'none' (no free place at all)."""
    if not flags:
        return "unknown"
    if flags.get("reachable"):
        return "reachable"
    return "wall" if flags.get("collision_free") else "none"


FREE_PLACE_KINDS = ("reachable", "wall", "none")


def load_variants(paths: list[Path]) -> list[Variant]:
    """The variants of --params: each YAML file is one overlay {node: {parameter: value}}, or
    a grid, {grid: {"node.parameter": [values, ...]}, node: {...}}: one variant per
    combination of the listed values, on top of the file's other entries. One variant in all
    is unnamed (''); several are named by their file's stem, or by their grid values."""
    import copy
    import itertools

    import yaml

    variants = []
    for path in paths:
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as error:
            raise BenchmarkError(f"cannot read {path}: {error}") from None
        if not isinstance(data, dict):
            raise BenchmarkError(f"{path}: expected a mapping {{node: {{parameter: value}}}}")
        grid = data.pop("grid", None)
        for node, params in data.items():
            if not isinstance(params, dict):
                raise BenchmarkError(f"{path}: {node!r} must map parameters to values")
        if grid is None:
            variants.append(Variant(path.stem, data))
            continue
        if not isinstance(grid, dict) or not grid or not all(
                isinstance(k, str) and "." in k and isinstance(v, list) and v
                for k, v in grid.items()):
            raise BenchmarkError(f"{path}: grid must map 'node.parameter' to a list of values")
        for values in itertools.product(*grid.values()):
            overlay = copy.deepcopy(data)
            for key, value in zip(grid, values, strict=True):
                node, parameter = key.split(".", 1)
                overlay.setdefault(node, {})[parameter] = value
            variants.append(Variant(",".join(f"{k}={v}" for k, v in zip(grid, values,
                                                                        strict=True)), overlay))
    if not variants:
        return [Variant("", {})]
    if len(variants) == 1:
        return [Variant("", variants[0].overrides)]
    names = [v.name for v in variants]
    if len(set(names)) < len(names):
        raise BenchmarkError(f"two --params variants share a name: {names}")
    return variants


def run_settings(args) -> dict:
    """What decides a trial's outcome besides its scene and method: a resume must match it."""
    if len(args.variants) == 1:
        overlays = {"overrides": args.variants[0].overrides}
    else:
        overlays = {"variants": [[v.name, v.overrides] for v in args.variants]}
    return {"seed": args.seed, "profile": args.profile, "free_space": args.free_space,
            "mode": args.mode, "time_limit": args.time_limit, **overlays,
            **({"insertion_path": True} if args.insertion_path else {})}


def finished_trials(out: Path, settings: dict, trials: list[Trial]) -> dict:
    """trial key -> result of the trials in out/trials.jsonl that a resume keeps: those of the
    planned trials that did not end in an error. Raises BenchmarkError when out holds trials
    of other settings."""
    recorded, path = out / "run.json", out / "trials.jsonl"
    if not recorded.exists():
        if path.exists() and path.read_text().strip():
            raise BenchmarkError(f"{out} has trials but no run.json saying what they ran with: "
                                 f"use another --out")
        return {}
    try:
        before = json.loads(recorded.read_text())
    except (OSError, ValueError) as error:
        raise BenchmarkError(f"cannot read {recorded}: {error}") from None
    settings = json.loads(json.dumps(settings))  # as run.json holds them (tuples as lists)
    if before != settings:
        changed = sorted(k for k in set(before) | set(settings)
                         if before.get(k) != settings.get(k))
        raise BenchmarkError(f"{out} holds trials run with other settings ({', '.join(changed)}"
                             f"): resume with the same ones, or use another --out")
    planned = {t.key for t in trials}
    kept = {}
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            result = json.loads(line)
            key = trial_key(result["method"], result["seed"], result["scene_file"],
                            result.get("variant", ""))
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short when the run was killed
        if key in planned and result.get("outcome") != "error":
            kept[key] = result
    return kept


def plan_trials(scenes, methods, variants: list[Variant] | None = None) -> list[Trial]:
    trials = []
    for variant in variants or [Variant("", {})]:
        for method in methods:
            for seed, path in scenes:
                trials.append(Trial(len(trials), method, seed, path, variant.name))
    return trials


def summarise(results: list[dict], methods, variants: list[str] | None = None) -> dict:
    """Per method (per 'variant/method' when there are several variants): successes,
    failures, metrics and the split by free place."""
    from trial_metrics import mean_std

    summary = {}
    for variant, method in ((v, m) for v in variants or [""] for m in methods):
        rows = [r for r in results if r["method"] == method and r.get("variant", "") == variant]
        ok = [r for r in rows if r["outcome"] == "success"]
        failures = {kind: sum(r["outcome"] == kind for r in rows) for kind in FAILURES}
        # As in the paper, execution time leaves out trials that ended early on a fault.
        timed = [r for r in rows if r["outcome"] in ("success", "timeout")]
        metrics = {name: mean_std(r.get(name) for r in (timed if name == "execution_time"
                                                        else rows)) for name in METRICS}
        replaced = [r for r in rows if r.get("new_placements", 0) > 0]
        summary[f"{variant}/{method}" if variant else method] = {
                           "method": method, "variant": variant,
                           "success": len(ok), "trials": len(rows), "failures": failures,
                           "metrics": metrics,
                           # success / trials by the room each scene leaves (free_place_kind)
                           "by_free_place": {kind: {
                               "success": sum(r["outcome"] == "success" for r in rows
                                              if free_place_kind(r.get("free_place")) == kind),
                               "trials": sum(free_place_kind(r.get("free_place")) == kind
                                             for r in rows)} for kind in FREE_PLACE_KINDS},
                           "commits": sorted({r.get("commit", "unknown") for r in rows}),
                           # trials whose MPC replaced the pack pose after a stall, and of
                           # those the successes
                           "new_placements": {"trials": len(replaced), "success": sum(
                               r["outcome"] == "success" for r in replaced)}}
    return summary


def _cell(stats: dict, scale: float = 1.0, digits: int = 1) -> str:
    if stats["mean"] is None:
        return "n/a"
    return f"{stats['mean'] * scale:.{digits}f} ± {stats['std'] * scale:.{digits}f}"


def _trial_commits(summary: dict, config: dict) -> list[str]:
    """A line naming the commits each method's trials ran at, when a resume kept trials of
    other commits than the run's (none otherwise)."""
    if all(s["commits"] == [config.get("commit")] for s in summary.values()):
        return []
    return ["Trials ran at: " + "; ".join(
        f"{_label(m, s)} {', '.join(s['commits'])}" for m, s in summary.items()), ""]


def _label(key: str, s: dict) -> str:
    """A table row's name: the method's, and its variant's when there are several."""
    method = s.get("method", key)
    return LABELS.get(method, method) + (f" · {s['variant']}" if s.get("variant") else "")


def _variant_lines(config: dict) -> list[str]:
    variants = config.get("variants") or []
    if len(variants) < 2:
        return []
    return ["Variants (parameter overlays on the profile's):", "",
            *(f"- `{name}`: `{json.dumps(overrides, sort_keys=True)}`"
              for name, overrides in variants), ""]


def results_markdown(summary: dict, config: dict) -> str:
    paper = PAPER_SIMULATION if config["profile"] == "ideal" else PAPER_HARDWARE
    source = ("Table II, simulation, 100 scenes" if config["profile"] == "ideal"
              else "Table I, real hardware, 40 scenes")
    lines = [f"# Benchmark: profile `{config['profile']}`, {config['scenes']} scenes from seed "
             f"{config['seed']} (free space {config.get('free_space', 'reduced')}), "
             f"{config['mode']} mode", "",
             f"Command: `{config['command']}`, at commit {config.get('commit', 'unknown')}", "",
             *_trial_commits(summary, config), *_variant_lines(config),
             "| Method | Success | Force Failure | Object Detached | Exec Time (s) | Dist (cm) "
             "| Force (N) |", "|---|---|---|---|---|---|---|"]
    for method, s in summary.items():
        m = s["metrics"]
        lines.append(
            f"| {_label(method, s)} | {s['success']} / {s['trials']} | "
            f"{s['failures']['force_failure']} / {s['trials']} | "
            f"{s['failures']['object_detached']} / {s['trials']} | "
            f"{_cell(m['execution_time'])} | {_cell(m['final_distance'], 100)} | "
            f"{_cell(m['mean_ee_force'], 1, 2)} |")
    replaced = {method: s["new_placements"] for method, s in summary.items()
                if s.get("new_placements", {}).get("trials")}
    if replaced:
        lines += ["", "New placements after a stalled INSERT (trials that used one, of them "
                  "successful): " + ", ".join(
                      f"{_label(m, summary[m])} {n['trials']} ({n['success']})"
                      for m, n in replaced.items())]
    lines += ["", "Success by the room the scene leaves: a free upright place the tool can reach "
              "/ free places only against a wall, where the tool cannot set it down / no free "
              "place at all (the carton must make its own room):", "",
              "| Method | Free, reachable | Free, at a wall only | No free place |",
              "|---|---|---|---|"]
    for method, s in summary.items():
        cells = [f"{c['success']} / {c['trials']}" for c in
                 (s["by_free_place"][kind] for kind in FREE_PLACE_KINDS)]
        lines.append(f"| {_label(method, s)} | " + " | ".join(cells) + " |")
    lines += ["", f"The paper ({source}):", "",
              "| Method | Success | Exec Time (s) | Dist (cm) | Force (N) |",
              "|---|---|---|---|---|"]
    for method in dict.fromkeys(s.get("method", k) for k, s in summary.items()):
        if method in paper:
            success, t, d, f = paper[method]
            lines.append(f"| {LABELS[method]} | {success} | {t[0]} ± {t[1]} | {d[0]} ± {d[1]} "
                         f"| {f[0]} ± {f[1]} |")
    lines += ["", "Failure metrics (mean ± std over trials): M_pos (mm), M_rot (deg), M_per "
              "(objects predicted per frame)", "", "| Method | M_pos (mm) | M_rot (deg) | M_per |"
              " Other failures |", "|---|---|---|---|---|"]
    for method, s in summary.items():
        m = s["metrics"]
        other = ", ".join(f"{k} {v}" for k, v in s["failures"].items()
                          if v and k not in ("force_failure", "object_detached"))
        lines.append(f"| {_label(method, s)} | {_cell(m['m_pos'], 1000, 2)} | "
                     f"{_cell(m['m_rot'], 57.29578, 2)} | {_cell(m['m_per'], 1, 2)} | "
                     f"{other or '-'} |")
    return "\n".join(lines) + "\n"


def _group(r: dict) -> str:
    """A trial's method, and its variant when the run has several: 'method@variant'."""
    return r["method"] + (f"@{r['variant']}" if r.get("variant") else "")


def _group_label(group: str) -> str:
    method, _, variant = group.partition("@")
    return LABELS.get(method, method) + (f" · {variant}" if variant else "")


def failure_box_plots(results: list[dict], path: Path) -> Path:
    """M_pos, M_rot, M_per of PackItIn-like trials, successful against failed (the paper's
    failure-mode figure): one panel per metric, one box per group and method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("m_pos", "M_pos (mm)", 1000.0), ("m_rot", "M_rot (deg)", 57.29578),
              ("m_per", "M_per (objects / frame)", 1.0))
    methods = list(dict.fromkeys(_group(r) for r in results))
    fig, axes = plt.subplots(1, 3, figsize=(12, 4))
    for ax, (key, label, scale) in zip(axes, panels, strict=True):
        data, names = [], []
        for method in methods:
            for ok in (True, False):
                values = [r[key] * scale for r in results if _group(r) == method
                          and (r["outcome"] == "success") == ok and r.get(key) is not None]
                data.append(values or [float("nan")])
                names.append(f"{_group_label(method)}\n{'success' if ok else 'failed'}")
        ax.boxplot(data, showmeans=True, whis=1.5,
                   medianprops={"color": "maroon"},
                   meanprops={"marker": "^", "markerfacecolor": "tab:blue",
                              "markeredgecolor": "tab:blue"})
        ax.set_xticks(range(1, len(names) + 1), names, fontsize=7)
        ax.set_title(label)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def failure_contact_sheets(results: list[dict], out: Path, columns: int = 4,
                           most: int = 48) -> list[Path]:
    """One PNG per method with failures: each failed trial's overhead view before and after
    (side by side) under its seed, outcome and final distance, so one look shows how it fails."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    sheets = []
    for method in dict.fromkeys(_group(r) for r in results):
        failed = [r for r in results if _group(r) == method and r["outcome"] != "success"
                  and r.get("images", {}).get("after")
                  and (out / r["images"]["after"]).exists()
                  and (out / r["images"]["before"]).exists()][:most]
        if not failed:
            continue
        rows = -(-len(failed) // columns)
        fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 1.75 * rows + 0.5),
                                 squeeze=False)
        for ax in axes.flat:
            ax.axis("off")
        for ax, r in zip(axes.flat, failed, strict=False):
            before, after = (np.asarray(Image.open(out / r["images"][k]).convert("RGB"))
                             for k in ("before", "after"))
            gap = np.full((before.shape[0], 6, 3), 255, dtype=np.uint8)
            ax.imshow(np.hstack([before, gap, after]))
            distance = r.get("final_distance")
            where = f", {distance * 100:.1f} cm" if distance is not None else ""
            ax.set_title(f"seed {r['seed']}: {r['outcome']}{where}", fontsize=8)
        total = sum(1 for r in results if _group(r) == method and r["outcome"] != "success")
        fig.suptitle(f"{_group_label(method)}: {len(failed)} of {total} failures, "
                     "before | after (overhead)", fontsize=10)
        fig.tight_layout()
        path = out / f"failures_{safe_name(method)}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        sheets.append(path)
    return sheets


def parse_args(argv):
    import trial as trial_lib

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--methods", nargs="+", default=list(trial_lib.METHODS))
    parser.add_argument("--profile", default="ideal")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("out/benchmark"))
    parser.add_argument("--bags", action="store_true", help="record a bag of every trial")
    parser.add_argument("--free-space", choices=("any", "reachable", "reduced", "none"),
                        default="any",
                        help="scenes: each seed's first settled fill, whatever room it leaves "
                             "(any, default, the paper's random scenes); or only fills where "
                             "the carton fits snugly where the tool can set it down "
                             "(reachable), anywhere, flush against a wall too (reduced), or "
                             "nowhere without touching (none)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--time-limit", type=float, default=20.0, help="s of execution")
    parser.add_argument("--trial-timeout", type=float, default=600.0, help="s of wall time")
    parser.add_argument("--params", type=Path, nargs="+", default=[], metavar="YAML",
                        help="parameter overlays {node: {parameter: value}} on the profile's; "
                             "several files (or a file with a grid: {\"node.parameter\": "
                             "[values]}) run every trial once per variant, tabulated per "
                             "variant")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="local: the workers as threads of this process (default); ray: "
                             "each worker's trials as a Ray task (pip extra: ray)")
    parser.add_argument("--ray-address", default="",
                        help="the Ray cluster to run on (e.g. HEAD:6379; default: start a "
                             "local Ray instance for the run)")
    parser.add_argument("--ray-cpus", type=float, default=2.0,
                        help="CPUs a worker's task asks Ray for (its graph's processes)")
    parser.add_argument("--insertion-path", action="store_true",
                        help="PackItIn's plans also search an insertion path (the planner's "
                             "insertion.* parameters) that its goals follow")
    parser.add_argument("--resume", action="store_true",
                        help="keep the finished trials in --out and run only the others")
    args = parser.parse_args(argv)
    if args.scenes < 1 or args.workers < 1 or args.seed < 0 \
            or not math.isfinite(args.time_limit) or args.time_limit <= 0 \
            or not math.isfinite(args.trial_timeout) or args.trial_timeout <= 0:
        raise BenchmarkError("--scenes and --workers must be >= 1, --seed >= 0, --time-limit "
                             "and --trial-timeout finite and > 0")
    unknown = [m for m in args.methods if m not in trial_lib.METHODS]
    if unknown:
        raise BenchmarkError(f"unknown methods {unknown}; known: {list(trial_lib.METHODS)}")
    profiles = trial_lib.load_profiles()
    if args.profile not in profiles:
        raise BenchmarkError(f"unknown profile {args.profile!r}; known: {sorted(profiles)}")
    args.variants = load_variants(args.params)
    if args.executor == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise BenchmarkError("--executor ray needs Ray, an optional extra: install it "
                                 "with `bash bringup_scripts/bootstrap.sh --with ray`") from None
        if not (math.isfinite(args.ray_cpus) and args.ray_cpus > 0):
            raise BenchmarkError("--ray-cpus must be finite and > 0")
    args.out = args.out.resolve()
    return args, profiles


def run_local_workers(batches: list[list[Trial]], settings: WorkerSettings, on_done) -> list:
    """Each batch on a Worker in a thread of this process, each in a ROS domain of its own;
    Ctrl-C stops them after their current trial. The workers' errors."""
    domains = ros_isolation.distinct_domain_ids(len(batches))
    workers = [Worker(k, settings, on_done, domains[k]) for k in range(len(batches))]
    threads = [threading.Thread(target=w.run, args=(batch,), daemon=True)
               for w, batch in zip(workers, batches, strict=True)]
    signal.signal(signal.SIGINT, lambda *_: [w.stop.set() for w in workers])
    for thread in threads:
        thread.start()
    for thread in threads:
        while thread.is_alive():
            thread.join(0.2)
    return [w.error for w in workers if w.error is not None]


def source_version() -> str:
    """The commit the code ran at ("+changes" when the tree differed from it), or "unknown"."""
    import subprocess

    repo = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=repo, text=True,
                                capture_output=True, check=True, timeout=10).stdout.strip()
        changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                 cwd=repo, text=True, capture_output=True, check=True,
                                 timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+changes" if changed else "")


def main(argv: list[str] | None = None) -> int:
    try:
        args, profiles = parse_args(argv)
    except BenchmarkError as error:
        print(f"run_benchmark: {error}", file=sys.stderr)
        return 2
    ros_isolation.isolate_this_process()
    from tqdm import tqdm

    args.out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    version = source_version()  # at the start: what the trials ran
    try:
        scene_folder = args.out / f"scenes_{args.free_space}"
        scenes = make_scenes(args.seed, args.scenes, scene_folder, free_space=args.free_space)
    except BenchmarkError as error:
        print(f"run_benchmark: {error}", file=sys.stderr)
        return 1
    flags = free_places(scenes, scene_folder)
    trials = plan_trials(scenes, args.methods, args.variants)
    settings = run_settings(args)
    try:
        kept = finished_trials(args.out, settings, trials) if args.resume else {}
    except BenchmarkError as error:
        print(f"run_benchmark: {error}", file=sys.stderr)
        return 2
    results: list[dict] = []
    for t in trials:
        earlier = kept.get(t.key)
        if earlier is not None:
            results.append({**earlier, "trial": t.index, "free_place": flags[t.seed]})
    remaining = [t for t in trials if t.key not in kept]
    lock = threading.Lock()
    bar = tqdm(total=len(trials), initial=len(results), desc="trials", unit="trial",
               disable=None)

    partial = args.out / "trials.jsonl"  # one line per finished trial: an interrupted run
    if not args.resume:                   # keeps what it measured
        partial.write_text("")
    elif partial.exists() and partial.read_text()[-1:] not in ("", "\n"):
        with partial.open("a") as f:      # end a line cut short by a kill: the next
            f.write("\n")                 # trial's line must not join it
    (args.out / "run.json").write_text(json.dumps(settings) + "\n")
    if args.resume:
        print(f"resuming: {len(results)} finished trial(s) kept, {len(remaining)} to run",
              file=sys.stderr)

    def on_done(t: Trial, result: dict) -> None:
        result["commit"] = version
        result["free_place"] = flags[t.seed]
        with lock:
            results.append(result)
            with partial.open("a") as f:
                f.write(json.dumps(result) + "\n")
            bar.update()
            done = [r for r in results if r["outcome"] == "success"]
            bar.set_postfix_str(f"{len(done)} packed")

    worker_settings = WorkerSettings(
        out=args.out, profile=args.profile, mode=args.mode, time_limit=args.time_limit,
        trial_timeout=args.trial_timeout, profiles=profiles,
        variants={v.name: v.overrides for v in args.variants},
        insertion_path=args.insertion_path, bags=args.bags)
    # Trial i goes to worker i mod --workers, whichever executor runs the workers.
    batches = [remaining[k::args.workers] for k in range(args.workers)]
    if args.executor == "ray":
        import ray_executor

        errors = ray_executor.run_workers(batches, worker_settings, on_done,
                                          address=args.ray_address, cpus=args.ray_cpus)
    else:
        errors = run_local_workers(batches, worker_settings, on_done)
    bar.close()
    if errors:
        print(f"run_benchmark: a worker failed: {errors[0]} (logs in {args.out / 'logs'})",
              file=sys.stderr)
        return 1
    results.sort(key=lambda r: r["trial"])
    command = "benchmarks/run_benchmark.py " + " ".join(argv if argv is not None
                                                        else sys.argv[1:])
    config = {"scenes": len(scenes), "seed": args.seed, "seeds": [s for s, _ in scenes],
              "methods": args.methods, "profile": args.profile, "workers": args.workers,
              "free_space": args.free_space, "mode": args.mode, "time_limit": args.time_limit,
              "insertion_path": args.insertion_path, "executor": args.executor,
              "overrides": args.variants[0].overrides if len(args.variants) == 1 else {},
              "variants": [[v.name, v.overrides] for v in args.variants if v.name],
              "command": command, "commit": version,
              "commits": sorted({r.get("commit", "unknown") for r in results}),
              "resumed_trials": len(kept), "wall_time": time.monotonic() - started}
    summary = summarise(results, args.methods, [v.name for v in args.variants])
    (args.out / "results.json").write_text(json.dumps(
        {"config": config, "methods": summary, "trials": results}, indent=2) + "\n")
    (args.out / "results.md").write_text(results_markdown(summary, config))
    failure_box_plots(results, args.out / "failure_metrics.png")
    sheets = failure_contact_sheets(results, args.out)
    print(f"results in {args.out} (results.json, results.md, failure_metrics.png"
          f"{''.join(', ' + p.name for p in sheets)}); "
          f"{config['wall_time']:.0f} s")
    print(json.dumps({method: s["success"] for method, s in summary.items()}))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    raise SystemExit(main())
