"""The workspace: the bootstrap is idempotent, and colcon builds the same tree."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ["packitin_msgs", "packitin_core", "packitin_sim", "packitin_planner", "packitin_mpc",
            "packitin_estimator", "packitin_franka_bridge"]


def test_bootstrap_does_nothing_when_the_environment_is_current():
    result = subprocess.run(["bash", str(REPO / "bringup_scripts" / "bootstrap.sh")],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout == "" and result.stderr == "", result.stdout + result.stderr


def test_bootstrap_names_the_missing_python_in_one_line(tmp_path):
    """With no Python 3.12 to be found, the bootstrap of a fresh checkout says so and stops."""
    checkout = tmp_path / "checkout"
    (checkout / "bringup_scripts").mkdir(parents=True)
    shutil.copy(REPO / "bringup_scripts" / "bootstrap.sh", checkout / "bringup_scripts")
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    for tool in ("bash", "dirname", "sha256sum", "cut", "cat", "rm", "mkdir", "flock"):
        os.symlink(shutil.which(tool), fake_bin / tool)
    env = {"PATH": str(fake_bin), "HOME": str(tmp_path), "PYTHON": "/nonexistent/python3.12"}
    bootstrap = checkout / "bringup_scripts" / "bootstrap.sh"
    result = subprocess.run([str(fake_bin / "bash"), str(bootstrap)],
                            capture_output=True, text=True, env=env)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Python 3.12 found" in lines[0], result.stderr
    assert not (checkout / ".venv").exists()


@pytest.mark.slow
def test_colcon_builds_the_whole_workspace(tmp_path):
    venv_bin = Path(sys.executable).parent
    env = dict(os.environ)
    env["PATH"] = f"{venv_bin}{os.pathsep}{env['PATH']}"
    env["CMAKE_PREFIX_PATH"] = sys.prefix
    result = subprocess.run(
        [str(venv_bin / "colcon"), "--log-base", str(tmp_path / "log"), "build",
         "--base-paths", str(REPO), "--build-base", str(tmp_path / "build"),
         "--install-base", str(tmp_path / "install"),
         "--cmake-args", "-G", "Ninja", "-DBUILD_TESTING=OFF",
         f"-DPython3_EXECUTABLE={sys.executable}"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert f"Summary: {len(PACKAGES)} packages finished" in result.stdout
    for package in PACKAGES:
        marker = tmp_path / "install" / package / "share/ament_index/resource_index/packages"
        assert (marker / package).exists(), f"{package} is not in the colcon install's ament index"
