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


def test_colcon_finds_every_package_with_its_build_type():
    venv_bin = Path(sys.executable).parent
    result = subprocess.run([str(venv_bin / "colcon"), "--log-base", os.devnull, "list",
                             "--base-paths", str(REPO)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    found = dict(line.split("\t")[::2] for line in result.stdout.splitlines())
    assert found == {p: "(ros.ament_cmake)" if p == "packitin_msgs" else "(ros.ament_python)"
                     for p in PACKAGES}


@pytest.mark.slow
def test_colcon_builds_the_workspace_on_the_bootstrapped_interfaces(tmp_path):
    """colcon builds the Python packages against the interfaces the bootstrap built and
    installed into the venv (the same CMake build colcon would run for packitin_msgs, checked
    on every bootstrap; rebuilt here it took two of the suite's minutes)."""
    venv_bin = Path(sys.executable).parent
    env = dict(os.environ)
    env["PATH"] = f"{venv_bin}{os.pathsep}{env['PATH']}"
    env["CMAKE_PREFIX_PATH"] = sys.prefix
    result = subprocess.run(
        [str(venv_bin / "colcon"), "--log-base", str(tmp_path / "log"), "build",
         "--base-paths", str(REPO), "--build-base", str(tmp_path / "build"),
         "--install-base", str(tmp_path / "install"), "--packages-ignore", "packitin_msgs"],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=600)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    python_packages = [p for p in PACKAGES if p != "packitin_msgs"]
    assert f"Summary: {len(python_packages)} packages finished" in result.stdout
    for package in python_packages:
        marker = tmp_path / "install" / package / "share/ament_index/resource_index/packages"
        assert (marker / package).exists(), f"{package} is not in the colcon install's ament index"
    interfaces = Path(sys.prefix) / "share/ament_index/resource_index/packages/packitin_msgs"
    assert interfaces.exists(), "the bootstrap did not install packitin_msgs into the venv"
