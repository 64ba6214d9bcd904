"""One benchmark worker: the whole graph in a ROS domain of its own, one graph per method and
variant, running its share of the trials in order. run_benchmark.py runs its workers in threads
(the local executor) or as Ray tasks (ray_executor.py); both run this same code."""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

# ros_isolation, graph and trial: in bringup_scripts/, this folder's sibling
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bringup_scripts"))
import ros_isolation  # noqa: E402

IMAGES = "images"  # DIR/images: overhead renders of each failed trial, before and after


@dataclass(frozen=True)
class Variant:
    """One set of parameter overlays ({node: {parameter: value}}) the trials run with; the
    name is '' when a run has only one."""
    name: str
    overrides: dict


@dataclass(frozen=True)
class Trial:
    index: int
    method: str
    seed: int
    scene_file: Path
    variant: str = ""

    @property
    def key(self) -> tuple:
        """What identifies the trial across runs (a resume matches results by it)."""
        return trial_key(self.method, self.seed, self.scene_file.name, self.variant)


def trial_key(method: str, seed: int, scene_file: str, variant: str = "") -> tuple:
    return variant, method, int(seed), scene_file


@dataclass(frozen=True)
class WorkerSettings:
    """What a worker runs its trials with (the benchmark's arguments that reach a trial)."""
    out: Path                  # where images, bags and logs go
    profile: str
    mode: str                  # lockstep | realtime
    time_limit: float          # s of execution
    trial_timeout: float       # s of wall time
    profiles: dict             # trial.load_profiles()
    variants: dict = field(default_factory=dict)  # name -> overrides
    insertion_path: bool = False
    bags: bool = False


class Worker:
    """One graph (per method and variant) in its own ROS domain, running its share of the
    trials; on_done(trial, result) gets each trial's record as it ends."""

    def __init__(self, number: int, settings: WorkerSettings, on_done, domain: int):
        self.number, self.settings, self.on_done = number, settings, on_done
        self.domain = domain
        self.error: Exception | None = None
        self.stop = threading.Event()

    def run(self, trials: list[Trial]) -> None:
        try:
            for group in dict.fromkeys((t.variant, t.method) for t in trials):
                if self.stop.is_set():
                    return
                self._run_graph(*group, [t for t in trials if (t.variant, t.method) == group])
        except Exception as error:  # noqa: BLE001 - reported by whoever runs the worker
            self.error = error

    def _run_graph(self, variant: str, method: str, trials: list[Trial]) -> None:
        import graph
        import rclpy
        import trial as trial_lib

        s = self.settings
        overrides = trial_lib.graph_overrides(s.profile, method, s.mode == "lockstep",
                                              s.variants.get(variant, {}), s.profiles)
        overrides.setdefault("hardware", {})["scene_file"] = str(trials[0].scene_file)
        overrides["hardware"]["render.output_dir"] = str(s.out / IMAGES)
        env = ros_isolation.isolated_ros_env(domain_id=self.domain)
        logs = s.out / "logs" / (f"worker{self.number}_{method}"
                                 + (f"_{safe_name(variant)}" if variant else ""))
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=self.domain)
        try:
            with ros_isolation.NodeProcesses(env, logs) as processes:
                graph.start_processes(processes, overrides)
                lockstep = s.mode == "lockstep"
                # In lockstep, estimates flow only once the runner steps the hardware (reset).
                graph.wait_until_up(context, timeout=180.0, cancelled=self.stop.is_set,
                                    estimates=not lockstep)
                runner = trial_lib.TrialRunner(context=context, lockstep=lockstep,
                                               insertion_path=s.insertion_path)
                try:
                    for t in trials:
                        if self.stop.is_set():
                            return
                        self.on_done(t, self._run_trial(runner, processes, t))
                finally:
                    runner.close()
        finally:
            context.try_shutdown()

    def _run_trial(self, runner, processes, t: Trial) -> dict:
        import trial as trial_lib

        s = self.settings
        started = time.monotonic()
        bag = None
        images: dict[str, str] = {}
        name = f"{t.method}_{t.seed:06d}" + (f"_{safe_name(t.variant)}" if t.variant else "")
        try:
            runner.reset_to_file(t.scene_file)
            if before := self._render(runner, f"{name}_before.png"):
                images["before"] = before
            if s.bags:
                bag = s.out / "bags" / name
                self._start_recorder(processes, bag, t)
            result = runner.run(t.seed, t.method, reset=False, time_limit=s.time_limit,
                                timeout=s.trial_timeout).as_dict()
        except trial_lib.TrialError as error:
            result = {"seed": t.seed, "method": t.method, "outcome": "error",
                      "message": str(error)}
        finally:
            if bag is not None:
                processes.stop("recorder", timeout=10.0)
        if result["outcome"] == "success":  # pictures are for the failures
            for image in images.values():
                (s.out / image).unlink(missing_ok=True)
        elif images:
            if after := self._render(runner, f"{name}_after.png"):
                images["after"] = after
            result["images"] = images
        result.update(trial=t.index, worker=self.number, scene_file=t.scene_file.name,
                      trial_wall_time=time.monotonic() - started)
        if t.variant:
            result["variant"] = t.variant
        if bag is not None:
            result["bag"] = str(bag.relative_to(s.out))
        return result

    def _render(self, runner, name: str) -> str:
        """An overhead PNG of the hardware's scene in DIR/images ('' if it could not be made:
        a picture never fails a trial)."""
        import trial as trial_lib

        try:
            runner.render(name)
        except trial_lib.TrialError:
            return ""
        return f"{IMAGES}/{name}"

    def _start_recorder(self, processes, bag: Path, t: Trial) -> None:
        import graph

        bag.parent.mkdir(parents=True, exist_ok=True)
        custom = [f"run_id=bench_{t.method}_{t.seed}", f"scene={t.scene_file.name}",
                  f"seed={t.seed}", f"method={t.method}", f"profile={self.settings.profile}",
                  *([f"variant={t.variant}"] if t.variant else [])]
        processes.start("recorder", [sys.executable, str(graph.REPO / "bringup_scripts" /
                                                         "recorder.py"),
                                     "--out", str(bag), "--custom", *custom])
        time.sleep(1.5)  # discovery: the recorder subscribes before the goal starts


def safe_name(text: str) -> str:
    """A variant's name as part of a file name."""
    return "".join(c if c.isalnum() or c in "-_.=" else "_" for c in text)
