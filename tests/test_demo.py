"""The demo end to end (a short time limit): processes up, a plan, a goal, a bag, pictures; and
the bag's offline analysis agrees with what the demo measured live."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import ros_isolation

SCRIPTS = Path(__file__).resolve().parent.parent / "bringup_scripts"


def _run(args, timeout=240):
    return subprocess.run([sys.executable, *args], env=ros_isolation.isolated_ros_env(),
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    params = out / "graph.yaml"
    params.write_text("planner:\n  num_samples: 40\n")
    proc = _run([str(SCRIPTS / "demo.py"), "--out", str(out), "--seed", "3", "--time-limit",
                 "1.5", "--params", str(params), "--no-video"])
    return out, proc


def test_the_demo_runs_the_graph_and_writes_its_files(demo_run):
    out, proc = demo_run
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr
    result = json.loads((out / "result.json").read_text())
    # 1.5 s is too short to pack: the goal ends on its time limit, and the demo says so.
    assert result["outcome"] == "timeout" and proc.returncode == 1
    assert 1.5 <= result["execution_time"] < 3.0  # checked once per MPC cycle
    assert result["seed"] == 3 and len(result["pack_pose"]) == 7
    assert result["m_pos"] is not None and result["m_pos"] < 0.01  # ideal: exact mocap
    assert "outcome: TIMEOUT" in proc.stdout and "files: bag" in proc.stdout
    for name in ("before.png", "after.png", "bag/metadata.yaml", "logs/planner.log"):
        assert (out / name).exists(), name
    assert "planning from" in (out / "logs/planner.log").read_text()


def test_the_bag_alone_gives_the_same_outcome_and_a_video(demo_run, tmp_path):
    out, _ = demo_run
    result = json.loads((out / "result.json").read_text())
    offline = _run([str(SCRIPTS / "replay.py"), str(out / "bag"), "--offline"], timeout=120)
    assert offline.returncode == 0, offline.stderr
    line = next(line for line in offline.stdout.splitlines() if line.startswith("run: "))
    run = json.loads(line[len("run: "):])
    assert run["outcome"] == result["outcome"]
    assert run["execution_time"] == pytest.approx(result["execution_time"], abs=0.05)
    assert run["m_pos"] == pytest.approx(result["m_pos"], abs=2e-3)

    sys.path.insert(0, str(SCRIPTS))
    import bag_analysis
    import imageio_ffmpeg

    files = bag_analysis.render_run(out / "bag", tmp_path, fps=4.0, width=160, height=120)
    reader = imageio_ffmpeg.read_frames(files["video"])
    meta = next(reader)
    frames = sum(1 for _ in reader)
    timeline = bag_analysis.read_timeline(out / "bag")
    assert meta["size"] == (160, 120)
    assert frames == pytest.approx((timeline.end - timeline.start) * 4.0, abs=2)


@pytest.mark.parametrize("limit", ["nan", "0", "-3"])
def test_a_bad_time_limit_exits_with_one_line_and_starts_nothing(tmp_path, limit):
    out = tmp_path / "demo"
    proc = _run([str(SCRIPTS / "demo.py"), "--out", str(out), "--time-limit", limit], timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "--time-limit" in proc.stderr
    assert not out.exists()


def test_a_bag_folder_that_is_not_a_demos_is_kept_and_the_demo_stops_with_one_line(tmp_path):
    out = tmp_path / "demo"
    (out / "bag").mkdir(parents=True)
    keep = out / "bag" / "notes.txt"
    keep.write_text("mine")
    proc = _run([str(SCRIPTS / "demo.py"), "--out", str(out)], timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "not a bag of an earlier demo" in proc.stderr
    assert keep.read_text() == "mine"
