#!/usr/bin/env python3
"""Where the time goes in the running graph: samples every node process with py-spy.

    profile_graph.py [--seed 6] [--start 15] [--duration 12] [--rate 20] [--out out/profile]
                     [--py-spy PATH] [-- demo.py arguments]

Starts `bringup_scripts/demo.py --realtime --no-video` (the whole graph in real time, recorder
on), waits --start s of wall time (the plan comes, the arm moves off), then samples each node's
process with `py-spy record --nonblocking --format raw` for --duration s, all at once. Writes
DIR/<node>.txt (collapsed stacks) and DIR/profile.json, and prints the MPC's plans per second
in that window (from the demo's bag) and, per node, the share of each function in its samples
(self and total) and `cpu_percent`: its samples in % of --rate x --duration, its threads
together. py-spy counts a thread as active by its Python frame, so a thread waiting in C (a
GIL, an executor's wait set) can count: read it as load, not as CPU. Sampling slows the nodes:
at --rate 100 the MPC planned about half as often as at 20.

py-spy is a profiling tool, not a dependency of the project: install it anywhere
(`python3 -m venv /tmp/pyspy && /tmp/pyspy/bin/pip install py-spy`) and pass --py-spy, or
have it on PATH. It needs ptrace rights over the node processes (root, or
kernel.yama.ptrace_scope = 0).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bringup_scripts"))
import graph  # noqa: E402

import ros_isolation  # noqa: E402

# What names each process on its command line: the graph's console scripts, and the recorder.
NODES = {**{spec.name: spec.executable for spec in graph.NODES}, "recorder": "recorder.py"}


def node_processes(parent: int) -> dict[str, int]:
    """Descendants of `parent` whose command line names a node: {node: pid}."""
    children = collections.defaultdict(list)
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children[ppid].append(int(proc.name))
    found, stack = {}, [parent]
    while stack:
        pid = stack.pop()
        stack += children.get(pid, [])
        try:
            argv = (Path("/proc") / str(pid) / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        for name, marker in NODES.items():
            if marker in argv and "py-spy" not in argv and name not in found:
                found[name] = pid
    return found


def summarise(raw: Path, rate: int, duration: float, top: int = 10) -> dict:
    """A py-spy raw (collapsed) profile of active samples only: its samples in % of rate x
    duration (`cpu_percent`, all threads; load rather than CPU, see the module's notes) and
    each function's share of them, self and total."""
    total = 0
    own, inclusive = collections.Counter(), collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [f.split(" (")[0] for f in stack.split(";")]
        own[frames[-1]] += n
        for f in set(frames):
            inclusive[f] += n
    share = lambda c: {k: round(100.0 * v / max(total, 1), 1) for k, v in c.most_common(top)}
    return {"cpu_percent": round(100.0 * total / (rate * duration), 1),
            "self_percent": share(own), "total_percent": share(inclusive)}


def plan_rate(bag: Path, start: float, end: float) -> float | None:
    """/joint_trajectory messages per second the recorder received between start and end
    (s, time.time()), or None without a readable bag."""
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([bag]) as reader:
            connections = [c for c in reader.connections if c.topic == "/joint_trajectory"]
            times = [t * 1e-9 for _, t, _ in reader.messages(connections=connections)]
    except Exception:  # noqa: BLE001 - a torn or missing bag: no figure
        return None
    inside = [t for t in times if start <= t <= end]
    return round(len(inside) / (end - start), 2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--start", type=float, default=15.0, help="s before sampling starts")
    parser.add_argument("--duration", type=float, default=12.0, help="s of sampling")
    parser.add_argument("--rate", type=int, default=20, help="samples per second")
    parser.add_argument("--out", type=Path, default=Path("out/profile"))
    parser.add_argument("--py-spy", default=shutil.which("py-spy") or "/tmp/pyspy/bin/py-spy")
    parser.add_argument("demo_args", nargs="*", help="more demo.py arguments (after --)")
    args = parser.parse_args(argv)
    if not (args.start >= 0 and args.duration > 0 and args.rate > 0):
        print("profile_graph: --start >= 0, --duration > 0 and --rate > 0", file=sys.stderr)
        return 2
    if not Path(args.py_spy).exists():
        print(f"profile_graph: no py-spy at {args.py_spy} (pip install py-spy; --py-spy PATH)",
              file=sys.stderr)
        return 2
    seconds = max(1, round(args.duration))  # py-spy records whole seconds
    args.out.mkdir(parents=True, exist_ok=True)
    demo = subprocess.Popen(
        [sys.executable, str(REPO / "bringup_scripts" / "demo.py"), "--realtime", "--no-video",
         "--seed", str(args.seed), "--out", str(args.out / "demo"), *args.demo_args],
        env=ros_isolation.isolated_ros_env(), stdout=subprocess.DEVNULL,
        stderr=open(args.out / "demo.log", "w"), start_new_session=True)
    window, report = None, {}
    try:
        deadline = time.monotonic() + 120.0
        found: dict[str, int] = {}
        while time.monotonic() < deadline and len(found) < len(NODES) and demo.poll() is None:
            found = node_processes(demo.pid)
            time.sleep(0.5)
        time.sleep(args.start)
        start = time.time()
        window = (start, start + seconds)
        samplers = {name: subprocess.Popen(
            [args.py_spy, "record", "--nonblocking", "--format", "raw",
             "--rate", str(args.rate), "--duration", str(seconds),
             "--pid", str(pid), "--output", str(args.out / f"{name}.txt")],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for name, pid in found.items()}
        for name, proc in samplers.items():
            _, err = proc.communicate(timeout=seconds + 60)
            path = args.out / f"{name}.txt"
            report[name] = (summarise(path, args.rate, seconds) if path.exists()
                            else {"error": err.decode()[-300:]})
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGINT)
            try:
                demo.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(demo.pid, signal.SIGKILL)
    report["plans_per_s"] = window and plan_rate(args.out / "demo" / "bag", *window)
    (args.out / "profile.json").write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
