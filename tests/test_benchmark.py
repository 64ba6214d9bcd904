"""benchmarks/run_benchmark.py on two scenes (short trials): every file with its documented
keys, the same seed giving the same trials on the local executor and on Ray, Ctrl-C of a Ray
run, resumes and parameter variants."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import ros_isolation

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "run_benchmark.py"
METHODS = ["packitin", "uninformed_physics", "uninformed_pose"]


def _benchmark(out: Path, params: Path, *extra):
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--scenes", "2", "--seed", "5", "--time-limit", "0.6",
         "--out", str(out), "--params", str(params), *extra],
        env=ros_isolation.isolated_ros_env(), capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same benchmark twice: on the local executor (a) and on a local Ray instance (b)."""
    root = tmp_path_factory.mktemp("benchmark")
    params = root / "graph.yaml"
    params.write_text("planner:\n  num_samples: 30\n")
    runs = []
    for name, executor in (("a", "local"), ("b", "ray")):
        proc = _benchmark(root / name, params, "--executor", executor)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        runs.append((root / name, proc))
    return runs


def test_a_two_scene_benchmark_writes_every_file_with_its_keys(two_runs):
    out, proc = two_runs[0]
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sorted(last) == sorted(METHODS)
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["scenes"] == 2 and results["config"]["mode"] == "lockstep"
    assert results["config"]["free_space"] == "any"  # the default: each seed's first fill
    assert results["config"]["commit"] not in ("", "unknown")  # the code the trials ran
    assert len(results["config"]["seeds"]) == 2
    trials = results["trials"]
    assert len(trials) == 6 and [t["trial"] for t in trials] == list(range(6))
    for method in METHODS:
        summary = results["methods"][method]
        assert summary["trials"] == 2 and summary["success"] == last[method]
        assert set(summary["failures"]) >= {"timeout", "force_failure", "object_detached"}
        for metric in ("execution_time", "final_distance", "mean_ee_force", "m_pos", "m_rot",
                       "m_per"):
            assert set(summary["metrics"][metric]) >= {"mean", "std"}
        assert summary["new_placements"] == {"trials": 0, "success": 0}  # none asked (0 = off)
    for t in trials:  # 0.6 s cannot pack: every trial ends on its time limit
        assert t["outcome"] == "timeout", t
        assert t["seed"] in results["config"]["seeds"] and len(t["pack_pose"]) == 7
        # The pose the MPC ended with: the planned one (no stall replaced it).
        assert t["new_placements"] == 0 and t["final_pack_pose"] == t["pack_pose"]
        assert set(t["free_place"]) == {"collision_free", "reachable"}
        assert t["free_place"]["collision_free"] or not t["free_place"]["reachable"]
        for moment in ("before", "after"):  # a failure's pictures
            assert (out / t["images"][moment]).read_bytes()[:4] == b"\x89PNG", t["images"]
    # Every method saw the same scenes.
    assert {(t["seed"], t["scene_file"]) for t in trials if t["method"] == "packitin"} == \
        {(t["seed"], t["scene_file"]) for t in trials if t["method"] == "uninformed_pose"}
    markdown = (out / "results.md").read_text()
    assert "| PackItIn | 0 / 2 |" in markdown and "93 / 100" in markdown
    for method in METHODS:  # the split by free place counts every trial once
        split = results["methods"][method]["by_free_place"]
        assert sum(cell["trials"] for cell in split.values()) == 2
    assert "| No free place |" in markdown
    assert (out / "failure_metrics.png").stat().st_size > 10_000
    for method in METHODS:  # two failures each: one contact sheet each
        assert (out / f"failures_{method}.png").stat().st_size > 10_000
    assert len(list((out / "scenes_any").glob("scene_*.yaml"))) == 2
    assert len(json.loads((out / "scenes_any" / "free_place.json").read_text())) == 2
    lines = (out / "trials.jsonl").read_text().splitlines()
    assert sorted(json.loads(line)["trial"] for line in lines) == list(range(6))


def test_the_same_seed_gives_the_same_trials_on_ray_as_locally(two_runs):
    # The planner's choice turns on microns of its input (once 1.6 degrees of yaw, once a
    # lasting penetration apart), so this needs the settled scene bit for bit: a reset scene
    # that does not run on by itself in lockstep, and the estimate of its last mocap frame.
    (a, _), (b, _) = two_runs
    local, ray = (json.loads((run / "results.json").read_text()) for run in (a, b))
    assert local["config"]["executor"] == "local" and ray["config"]["executor"] == "ray"
    assert sorted(local) == sorted(ray) and sorted(local["config"]) == sorted(ray["config"])
    assert sorted(local["methods"]) == sorted(ray["methods"])
    first, second = local["trials"], ray["trials"]
    assert [sorted(t) for t in first] == [sorted(t) for t in second]
    assert [(t["method"], t["seed"], t["worker"]) for t in first] == \
        [(t["method"], t["seed"], t["worker"]) for t in second]
    for t in second:  # the Ray task's pictures reached the run's folder
        for image in t["images"].values():
            assert (b / image).read_bytes()[:4] == b"\x89PNG"
    assert (b / "logs" / "worker0_packitin" / "mpc.log").stat().st_size > 0
    # A reset that settled the scene again (no estimate of the settled moment came in time)
    # plans from another scene: compare the trials that settled once in both runs.
    same = [(x, y) for x, y in zip(first, second, strict=True)
            if x["settling_bursts"] == y["settling_bursts"] == 1]
    assert len(same) >= 4, [(x["settling_bursts"], y["settling_bursts"])
                            for x, y in zip(first, second, strict=True)]
    for x, y in same:
        assert (x["outcome"], x["collision_objects"]) == (y["outcome"], y["collision_objects"])
        assert x["pack_pose"] == pytest.approx(y["pack_pose"], abs=2e-3)
        assert x["plan_cost"] == pytest.approx(y["plan_cost"], rel=0.05, abs=1e-3)


SCRATCH = "packitin_benchmark_"  # ray_executor's task scratch folders, named in the nodes' argv


def _graph_processes(ignore: frozenset = frozenset()) -> set[int]:
    """Live processes (pids) started on a Ray task's scratch folder (its graph's nodes)."""
    found = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) in ignore:
            continue
        try:
            argv = (proc / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if SCRATCH in argv and "pytest" not in argv:
            found.add(int(proc.name))
    return found


def test_ctrl_c_of_a_ray_run_keeps_its_finished_trials_and_leaves_no_graph(tmp_path):
    before = frozenset(_graph_processes())  # none, unless another run is going on
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, str(SCRIPT), "--scenes", "3", "--seed", "5", "--time-limit", "0.6",
         "--methods", "packitin", "--executor", "ray", "--out", str(out)],
        env=ros_isolation.isolated_ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    try:
        deadline = time.monotonic() + 300
        lines = out / "trials.jsonl"
        while not (lines.exists() and lines.read_text().strip()):
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.2)
        assert _graph_processes(before), "the task's graph runs on its scratch folder"
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    finished = [json.loads(line) for line in lines.read_text().splitlines()]
    assert 1 <= len(finished) < 3 and all(t["outcome"] == "timeout" for t in finished)
    results = json.loads((out / "results.json").read_text())
    assert len(results["trials"]) == len(finished)
    deadline = time.monotonic() + 20  # node processes end on their parent's death, in moments
    while _graph_processes(before) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert _graph_processes(before) == set()


def test_without_ray_the_ray_executor_exits_with_one_line_saying_what_to_install(tmp_path):
    run = ("import runpy, sys; sys.modules['ray'] = None; "  # an environment without Ray
           f"sys.path.insert(0, {str(SCRIPT.parent)!r}); "  # as when run as a script
           f"sys.argv = ['run_benchmark.py', '--executor', 'ray', '--out', {str(tmp_path)!r}]; "
           f"runpy.run_path({str(SCRIPT)!r}, run_name='__main__')")
    proc = subprocess.run([sys.executable, "-c", run], env=ros_isolation.isolated_ros_env(),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0, proc.stderr
    assert "bootstrap.sh --with ray" in proc.stderr and not list(tmp_path.iterdir())


def test_a_resumed_benchmark_runs_only_the_trials_it_lacks(two_runs, tmp_path):
    source, _ = two_runs[0]
    out = tmp_path / "resumed"
    shutil.copytree(source, out, ignore=shutil.ignore_patterns("logs"))
    lines = (out / "trials.jsonl").read_text().splitlines()
    kept = [{**json.loads(line), "commit": "0a1b2c3"} for line in lines[:4]]  # an older run
    # Two trials lost, the last line cut short by a kill.
    (out / "trials.jsonl").write_text("\n".join(json.dumps(k) for k in kept) + "\n"
                                      + lines[4][:40])
    params = out.parent / "graph.yaml"
    params.write_text("planner:\n  num_samples: 30\n")
    proc = _benchmark(out, params, "--resume")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "4 finished trial(s) kept, 2 to run" in proc.stderr
    results = json.loads((out / "results.json").read_text())
    trials = results["trials"]
    assert len(trials) == 6 and [t["trial"] for t in trials] == list(range(6))
    assert results["config"]["resumed_trials"] == 4
    by_key = {(t["method"], t["seed"]): t for t in trials}
    for earlier in kept:  # kept as they were, not run again
        again = by_key[(earlier["method"], earlier["seed"])]
        assert again["trial_wall_time"] == earlier["trial_wall_time"]
    rerun = [t for t in trials if (t["method"], t["seed"]) not in
             {(k["method"], k["seed"]) for k in kept}]
    assert len(rerun) == 2 and all(t["outcome"] == "timeout" and t["commit"] for t in rerun)
    # The tables name the commits the kept trials ran at beside the run's own.
    commit = results["config"]["commit"]
    assert results["config"]["commits"] == sorted({"0a1b2c3", commit})
    assert sum(("0a1b2c3" in s["commits"]) for s in results["methods"].values()) >= 1
    ran_at = [ln for ln in (out / "results.md").read_text().splitlines()
              if ln.startswith("Trials ran at: ")]
    assert len(ran_at) == 1 and "0a1b2c3" in ran_at[0]
    assert len((out / "trials.jsonl").read_text().splitlines()) == 7  # 4 + the cut one + 2

    # Other settings in the same folder: refused, and the folder is left as it was.
    before = (out / "trials.jsonl").read_text()
    other = subprocess.run(
        [sys.executable, str(SCRIPT), "--scenes", "2", "--seed", "5", "--time-limit", "0.7",
         "--out", str(out), "--params", str(params), "--resume"],
        env=ros_isolation.isolated_ros_env(), capture_output=True, text=True, timeout=120)
    assert other.returncode == 2 and other.stderr.strip().count("\n") == 0
    assert "other settings (time_limit)" in other.stderr
    assert (out / "trials.jsonl").read_text() == before


def test_bad_arguments_exit_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--methods", "magic", "--out",
                           str(tmp_path)], env=ros_isolation.isolated_ros_env(),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "unknown methods" in proc.stderr
    for limit in ("nan", "inf", "-1"):
        proc = subprocess.run([sys.executable, str(SCRIPT), "--time-limit", limit, "--out",
                               str(tmp_path / "run")], env=ros_isolation.isolated_ros_env(),
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0, proc.stderr
        assert "--time-limit" in proc.stderr and not (tmp_path / "run").exists()


def test_the_mpc_is_told_how_each_profiles_tool_holds_the_object():
    import trial
    for profile, held in (("ideal", "rigid"), ("realistic", "suction")):
        for method in trial.METHODS:
            overrides = trial.graph_overrides(profile, method, lockstep=True)
            assert overrides["hardware"]["held_mode"] == held
            assert overrides["mpc"]["held_mode"] == held
    chosen = trial.graph_overrides("ideal", "packitin", True, {"mpc": {"held_mode": "suction"}})
    assert chosen["mpc"]["held_mode"] == "suction"  # an explicit choice stays


def test_params_files_and_grids_become_named_variants(tmp_path):
    import run_benchmark

    one = tmp_path / "slow.yaml"
    one.write_text("mpc:\n  predict_delay: 0.1\n")
    grid = tmp_path / "sweep.yaml"
    grid.write_text("planner:\n  num_samples: 30\n"
                    "grid:\n  mpc.thresholds.path_lag: [0.02, 0.05]\n  planner.seed_offset: [1]\n")
    assert run_benchmark.load_variants([]) == [run_benchmark.Variant("", {})]
    # One overlay in all: unnamed, as a run without variants.
    assert run_benchmark.load_variants([one]) == [
        run_benchmark.Variant("", {"mpc": {"predict_delay": 0.1}})]
    variants = run_benchmark.load_variants([one, grid])
    assert [v.name for v in variants] == [
        "slow", "mpc.thresholds.path_lag=0.02,planner.seed_offset=1",
        "mpc.thresholds.path_lag=0.05,planner.seed_offset=1"]
    assert variants[2].overrides == {"planner": {"num_samples": 30, "seed_offset": 1},
                                     "mpc": {"thresholds.path_lag": 0.05}}
    assert variants[1].overrides["planner"] == {"num_samples": 30, "seed_offset": 1}
    for text, why in (("- 1\n", "expected a mapping"), ("mpc: 3\n", "must map parameters"),
                      ("grid:\n  nodot: [1]\n", "grid must map"),
                      ("grid:\n  mpc.x: []\n", "grid must map"), ("mpc: [\n", "cannot read")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(run_benchmark.BenchmarkError, match=why):
            run_benchmark.load_variants([bad])
    with pytest.raises(run_benchmark.BenchmarkError, match="share a name"):
        run_benchmark.load_variants([one, one])


def test_a_sweep_runs_each_trial_per_variant_and_tabulates_them_apart(tmp_path):
    grid = tmp_path / "sweep.yaml"
    grid.write_text("grid:\n  planner.num_samples: [20, 30]\n")
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--scenes", "1", "--seed", "5", "--time-limit", "0.6",
         "--methods", "packitin", "--out", str(out), "--params", str(grid)],
        env=ros_isolation.isolated_ros_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    names = ["planner.num_samples=20", "planner.num_samples=30"]
    results = json.loads((out / "results.json").read_text())
    assert [t["variant"] for t in results["trials"]] == names
    assert sorted(results["methods"]) == [f"{n}/packitin" for n in names]
    assert [name for name, _ in results["config"]["variants"]] == names
    for name in names:
        row = results["methods"][f"{name}/packitin"]
        assert (row["method"], row["variant"], row["trials"]) == ("packitin", name, 1)
        # each variant ran its own graph, with its own overlay
        log = (out / "logs" / f"worker0_packitin_{name}" / "planner.log").read_text()
        assert f"S={name.split('=')[1]}," in log
    markdown = (out / "results.md").read_text()
    for name in names:
        assert f"| PackItIn · {name} | 0 / 1 |" in markdown and f"`{name}`" in markdown
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {f"{n}/packitin": 0
                                                               for n in names}
