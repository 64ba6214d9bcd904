#!/usr/bin/env python3
"""Soak test: packing trials back to back on the graph of processes for a given time, watching
each node's memory and the MPC's replan rate over time.

    soak.py [--minutes 30] [--profile ideal] [--method packitin] [--time-limit 10]
            [--sample-period 10] [--warmup 0.1] [--lockstep] [--out out/soak]

Every --sample-period s of wall time it records each node's resident memory (its process
group's RSS) and the mean replan rate of the /mpc/diagnostics received since the last sample;
the samples go to OUT/samples.jsonl and a line per trial (with its mean replan rate) to
OUT/trials.jsonl. After the first --warmup fraction of the run (at least one sample window),
memory and replan rate are compared between the first and the last tenth of the rest, and the
replan rate also scene by scene: each scene's last trial against its first after warm-up (the
rate depends on the scene's contacts, so windows of wall time holding different scenes differ
by more than a drift would). The goal: no node's memory grows by more than 10 % and the
same-scene replan rate does not drop by more than 10 %. Ends with one JSON
line; exit code 0 when the goal is met, 1 when not, 2 on bad arguments or a graph that does
not come up.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections import Counter
from pathlib import Path

# ros_isolation, graph and trial are in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
import ros_isolation  # noqa: E402

MEMORY_GROWTH_GOAL = 0.10
REPLAN_DROP_GOAL = 0.10
PAGE = os.sysconf("SC_PAGE_SIZE")


def group_rss_mb(pgid: int) -> float:
    """Resident memory of every process in a process group, MB (from /proc)."""
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            if int(fields[2]) != pgid:  # fields[2] is the process group
                continue
            total += int(Path(f"/proc/{entry}/statm").read_text().split()[1]) * PAGE
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
    return total / 1e6


def window_means(samples: list[dict], key, start: float, end: float) -> float | None:
    values = [key(s) for s in samples if start <= s["t"] <= end and key(s) is not None]
    return sum(values) / len(values) if values else None


def summarise(samples: list[dict], trials: list[dict], warmup: float, duration: float,
              nodes: list[str]) -> dict:
    """Compare the first and the last tenth of the run after warm-up."""
    t_warm = max(warmup * duration, samples[0]["t"] if samples else 0.0)
    span = max(duration - t_warm, 1e-9)
    first = (t_warm, t_warm + max(0.1 * span, 1.0))
    last = (duration - max(0.1 * span, 1.0), duration + 1.0)
    memory = {}
    for name in nodes:
        a = window_means(samples, lambda s, n=name: s["rss_mb"].get(n), *first)
        b = window_means(samples, lambda s, n=name: s["rss_mb"].get(n), *last)
        memory[name] = {"after_warmup_mb": a, "end_mb": b,
                        "growth": (b - a) / a if a and b is not None else None}
    a = window_means(samples, lambda s: s["replan_rate"], *first)
    b = window_means(samples, lambda s: s["replan_rate"], *last)
    replan = {"after_warmup": a, "end": b, "change": (b - a) / a if a and b is not None else None}
    by_scene = same_scene_change(trials, t_warm)
    growths = [m["growth"] for m in memory.values() if m["growth"] is not None]
    memory_ok = bool(growths) and len(growths) == len(nodes) \
        and max(growths) <= MEMORY_GROWTH_GOAL
    replan_ok = by_scene["change"] is not None and by_scene["change"] >= -REPLAN_DROP_GOAL
    return {
        "minutes": round(duration / 60.0, 2), "trials": len(trials),
        "outcomes": dict(Counter(t["outcome"] for t in trials)),
        "samples": len(samples), "warmup_s": round(t_warm, 1), "memory": memory,
        "replan_rate": replan, "replan_rate_same_scenes": by_scene,
        "memory_growth_goal": MEMORY_GROWTH_GOAL,
        "replan_drop_goal": REPLAN_DROP_GOAL, "memory_ok": memory_ok, "replan_ok": replan_ok,
        "met": memory_ok and replan_ok,
    }


def same_scene_change(trials: list[dict], t_warm: float) -> dict:
    """The replan rate of the last pass over the scenes against the first pass after warm-up,
    scene by scene: how fast the MPC replans depends on the scene (its contacts), so windows of
    wall time that hold different scenes differ by more than any drift. None without two
    passes."""
    rated = [t for t in trials if t["t"] >= t_warm and t.get("replan_rate")]
    first, last = {}, {}
    for t in rated:
        first.setdefault(t["seed"], t["replan_rate"])
        last[t["seed"]] = t["replan_rate"]
    paired = [s for s, n in Counter(t["seed"] for t in rated).items() if n >= 2]
    if not paired:
        return {"scenes": 0, "first_pass": None, "last_pass": None, "change": None}
    ratios = [last[s] / first[s] for s in paired]
    return {"scenes": len(paired),
            "first_pass": sum(first[s] for s in paired) / len(paired),
            "last_pass": sum(last[s] for s in paired) / len(paired),
            "change": sum(ratios) / len(ratios) - 1.0}


class Diagnostics:
    """Replan rates from /mpc/diagnostics, drained by the sampler (per window of wall time)
    and by the trial loop (per trial)."""

    def __init__(self, node):
        from packitin_msgs.msg import MpcDiagnostics

        self._lock = threading.Lock()
        self._rates: dict[str, list[float]] = {"sample": [], "trial": []}
        node.create_subscription(MpcDiagnostics, "/mpc/diagnostics", self._on, 50)

    def _on(self, msg) -> None:
        with self._lock:
            for rates in self._rates.values():
                rates.append(float(msg.replan_rate))

    def drain(self, which: str = "sample") -> float | None:
        with self._lock:
            rates, self._rates[which] = self._rates[which], []
        rates = [r for r in rates if r > 0]  # 0 = the window of a goal just begun
        return sum(rates) / len(rates) if rates else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--profile", default="ideal")
    parser.add_argument("--method", default="packitin")
    parser.add_argument("--time-limit", type=float, default=10.0, help="s of sim time a trial")
    parser.add_argument("--sample-period", type=float, default=10.0, help="s of wall time")
    parser.add_argument("--warmup", type=float, default=0.1, help="fraction of the run")
    parser.add_argument("--seeds", type=int, default=10, help="scenes 0..N-1, in turn")
    parser.add_argument("--lockstep", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("out/soak"))
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.sample_period <= 0 or not 0 <= args.warmup < 1 \
            or args.seeds < 1:
        print("soak: --minutes, --sample-period and --seeds must be > 0, --warmup in [0, 1)",
              file=sys.stderr)
        return 2
    import trial

    try:
        overrides = trial.graph_overrides(args.profile, args.method, args.lockstep)
    except ValueError as error:
        print(f"soak: {error}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    domain = ros_isolation.isolate_this_process()
    env = ros_isolation.isolated_ros_env(domain_id=domain)
    import graph
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    from packitin_core.ros_util import quiet_interrupts

    quiet_interrupts()  # Ctrl-C under load: no traceback from a finaliser
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    watch = rclpy.create_node("soak_watch")
    diagnostics = Diagnostics(watch)
    executor = SingleThreadedExecutor()
    executor.add_node(watch)
    spinner = threading.Thread(target=lambda: _spin(executor), daemon=True)
    spinner.start()
    samples: list[dict] = []
    trials: list[dict] = []
    dead: list[str] = []
    runner = None
    try:
        with ros_isolation.NodeProcesses(env, args.out / "logs") as processes:
            graph.start_processes(processes, overrides)
            try:
                graph.wait_until_up(watch.context, timeout=180.0,
                                    estimates=not args.lockstep)
            except TimeoutError as error:
                print(f"soak: {error} (logs in {args.out / 'logs'})", file=sys.stderr)
                return 2
            pids = processes.running()
            runner = trial.TrialRunner(watch.context, lockstep=args.lockstep)
            start = time.monotonic()
            duration = args.minutes * 60.0
            sampler = threading.Thread(target=_sample, daemon=True, args=(
                samples, pids, diagnostics, start, args.sample_period, stop,
                args.out / "samples.jsonl"))
            sampler.start()
            with open(args.out / "trials.jsonl", "w") as log:
                index = 0
                while not stop.is_set() and time.monotonic() - start < duration:
                    seed = index % args.seeds
                    began = time.monotonic() - start
                    diagnostics.drain("trial")
                    try:
                        result = runner.run(seed, args.method, time_limit=args.time_limit,
                                            timeout=max(120.0, 20 * args.time_limit))
                        record = {"outcome": result.outcome, "seed": seed,
                                  "execution_time": result.execution_time,
                                  "wall_time": result.wall_time}
                    except trial.TrialError as error:
                        record = {"outcome": "error", "seed": seed, "error": str(error)}
                    record["t"] = round(began, 1)
                    record["replan_rate"] = diagnostics.drain("trial")
                    trials.append(record)
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                    print(f"soak: {began / 60:5.1f} min, trial {index}: scene {seed}, "
                          f"{record['outcome']}", flush=True)
                    dead = [name for name, proc in processes._procs.items()
                            if proc.poll() is not None]
                    if dead:
                        print(f"soak: {dead} died; stopping", file=sys.stderr)
                        break
                    index += 1
            stop.set()
            sampler.join(timeout=args.sample_period + 5.0)
            elapsed = time.monotonic() - start
    finally:
        stop.set()
        if runner is not None:
            runner.close()
        executor.shutdown(timeout_sec=2.0)
        watch.destroy_node()
        rclpy.try_shutdown()
    summary = summarise(samples, trials, args.warmup, elapsed, [s.name for s in graph.NODES])
    summary["dead_nodes"] = dead
    summary["met"] = summary["met"] and not dead
    print(json.dumps(summary))
    return 0 if summary["met"] else 1


def _spin(executor) -> None:
    from rclpy.executors import ExternalShutdownException

    try:
        executor.spin()
    except (ExternalShutdownException, Exception):  # noqa: BLE001 - shutting down
        pass


def _sample(samples, pids, diagnostics, start, period, stop, path: Path) -> None:
    with open(path, "w") as log:
        while not stop.wait(period):
            sample = {"t": round(time.monotonic() - start, 1),
                      "rss_mb": {name: round(group_rss_mb(pid), 1)
                                 for name, pid in pids.items()},
                      "replan_rate": diagnostics.drain()}
            samples.append(sample)
            log.write(json.dumps(sample) + "\n")
            log.flush()


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    raise SystemExit(main())
