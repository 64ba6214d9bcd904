"""run_benchmark.py's workers as Ray tasks (--executor ray), on a local Ray instance or a cluster.

Each worker's batch of trials is one task asking Ray for `cpus` CPUs: it runs the same Worker
as the local executor (trial_worker.py), in the ROS domain the driver gave it, with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST on the node that runs it, and streams each trial's
record back as it ends, with the trial's images and bag as bytes (a cluster node's disk is not
the driver's). The driver writes them into the run's folder and hands the record on, so
trials.jsonl, results.json, results.md and the plots are the local executor's.

Ctrl-C stops every task after its current trial (kept, as with the local executor); a second
Ctrl-C kills the tasks' processes at once, and their graphs with them (each node process dies
with the process that started it).

Every node runs the repo at the driver's path with its venv (bringup_scripts/bootstrap.sh
--with ray): the tasks import this folder and bringup_scripts/ from there, and start the
graph with the venv's Python.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import shutil
import signal
import sys
import tempfile
import threading
from pathlib import Path

from trial_worker import Trial, Worker, WorkerSettings

import ros_isolation

REPO = Path(__file__).resolve().parent.parent


def run_workers(batches: list[list[Trial]], settings: WorkerSettings, on_done,
                address: str = "", cpus: float = 2.0) -> list[str]:
    """Run each batch as a Ray task (a local Ray instance when address is ''); on_done(trial,
    result) for each finished trial, in this process. The workers' errors, as text."""
    import ray

    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # Ray sends no usage reports anywhere
    env_vars = {
        "PYTHONPATH": os.pathsep.join([str(REPO / "benchmarks"), str(REPO / "bringup_scripts"),
                                       os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
        "AMENT_PREFIX_PATH": os.environ.get("AMENT_PREFIX_PATH", sys.prefix),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    ray.init(address=address or None, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING, runtime_env={"env_vars": env_vars},
             **({} if address else {"num_cpus": os.cpu_count()}))
    try:
        return _run(ray, batches, settings, on_done, cpus)
    finally:
        ray.shutdown()


def _run(ray, batches, settings, on_done, cpus) -> list[str]:
    stop_flag = ray.remote(num_cpus=0)(StopFlag).remote()
    task = ray.remote(_worker_task).options(num_cpus=cpus)
    domains = ros_isolation.distinct_domain_ids(len(batches))
    scenes = {t.scene_file.name: t.scene_file.read_text() for batch in batches for t in batch}
    by_index = {t.index: t for batch in batches for t in batch}
    generators = [task.remote(k, settings, batch, domains[k], scenes, stop_flag)
                  for k, batch in enumerate(batches) if batch]
    errors: list[str] = []
    lock = threading.Lock()

    def drain(generator) -> None:
        try:
            for ref in generator:
                item = ray.get(ref)
                _write_files(settings.out, item.get("files", {}))
                if "result" in item:
                    on_done(by_index[item["trial"]], item["result"])
                if "error" in item:
                    with lock:
                        errors.append(item["error"])
        except (ray.exceptions.TaskCancelledError, ray.exceptions.WorkerCrashedError):
            pass  # killed after a second Ctrl-C: the trials it finished are kept
        except ray.exceptions.RayError as error:
            with lock:
                errors.append(str(error).strip().splitlines()[-1])

    readers = [threading.Thread(target=drain, args=(g,), daemon=True) for g in generators]
    interrupts = []
    previous = signal.signal(signal.SIGINT, lambda *_: interrupts.append(True))
    try:
        for reader in readers:
            reader.start()
        stopped = forced = False
        while any(r.is_alive() for r in readers):
            if interrupts and not stopped:
                stop_flag.set.remote()  # every task ends after its current trial
                stopped = True
            if len(interrupts) > 1 and not forced:
                for generator in generators:
                    ray.cancel(generator, force=True)
                forced = True
            for reader in readers:
                reader.join(0.1)
    finally:
        signal.signal(signal.SIGINT, previous)
    return errors


class StopFlag:
    """Set once by the driver (Ctrl-C); each task asks it between waits."""

    def __init__(self):
        self.stopped = False

    def set(self) -> None:
        self.stopped = True

    def is_set(self) -> bool:
        return self.stopped


def _worker_task(number: int, settings: WorkerSettings, batch: list[Trial], domain: int,
                 scenes: dict[str, str], stop_flag):
    """One worker's trials on this node: yields {"trial", "result", "files"} per trial, then
    {"files"} of the graph's logs, and {"error"} if the worker failed."""
    import ray

    scratch = Path(tempfile.mkdtemp(prefix="packitin_benchmark_"))
    try:
        folder = scratch / "scenes"
        folder.mkdir()
        for name in {t.scene_file.name for t in batch}:
            (folder / name).write_text(scenes[name])
        trials = [dataclasses.replace(t, scene_file=folder / t.scene_file.name) for t in batch]
        finished: queue.Queue = queue.Queue()
        worker = Worker(number, dataclasses.replace(settings, out=scratch),
                        lambda t, result: finished.put((t, result)), domain)
        thread = threading.Thread(target=worker.run, args=(trials,), name="worker")
        thread.start()
        asked = None
        while thread.is_alive() or not finished.empty():
            try:
                t, result = finished.get(timeout=0.2)
            except queue.Empty:
                if not worker.stop.is_set():
                    if asked is None:
                        asked = stop_flag.is_set.remote()
                    ready, _ = ray.wait([asked], timeout=0)
                    if ready:
                        if ray.get(asked):
                            worker.stop.set()
                        asked = None
                continue
            except KeyboardInterrupt:  # SIGINT to this process too (a terminal's Ctrl-C)
                worker.stop.set()
                continue
            yield {"trial": t.index, "result": result, "files": _trial_files(scratch, result)}
        thread.join()
        yield {"files": _files_under(scratch, scratch / "logs")}
        if worker.error is not None:
            yield {"error": f"worker {number}: {worker.error}"}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _trial_files(root: Path, result: dict) -> dict[str, bytes]:
    """A trial's images and bag, relative to the run's folder."""
    files = {}
    for image in result.get("images", {}).values():
        if (root / image).is_file():
            files[image] = (root / image).read_bytes()
    if result.get("bag"):
        files.update(_files_under(root, root / result["bag"]))
    return files


def _files_under(root: Path, folder: Path) -> dict[str, bytes]:
    if not folder.is_dir():
        return {}
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _write_files(out: Path, files: dict[str, bytes]) -> None:
    for relative, data in files.items():
        path = (out / relative).resolve()
        if out not in path.parents:  # only into the run's folder
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
