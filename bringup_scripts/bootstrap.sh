#!/usr/bin/env bash
# Create or update the project environment in .venv: a Python 3.12 venv with the pinned
# dependencies, the packitin_msgs interfaces built and installed into it, and our Python packages
# installed editable (so their console scripts exist). Idempotent: each step runs only when its
# inputs changed since the last successful run (hashes kept in .venv/.packitin-stamps).
#
# Usage: bash bringup_scripts/bootstrap.sh [--with ray]   (PYTHON=/path/to/python3.12 to choose one)
#   --with ray: also the optional extra in requirements-ray.lock (run_benchmark.py --executor ray)
# Sourced by run_demo.sh and run_tests.sh; prints nothing when everything is up to date.
set -euo pipefail

extras=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --with) [[ "${2:-}" == "ray" ]] || { echo "bootstrap: --with takes: ray" >&2; exit 2; }
            extras+=("$2"); shift 2 ;;
    *) echo "bootstrap: unknown argument $1 (usage: bootstrap.sh [--with ray])" >&2; exit 2 ;;
  esac
done

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$repo/.venv"
stamps="$venv/.packitin-stamps"
python_packages=(packitin_core packitin_sim packitin_planner packitin_mpc packitin_estimator packitin_franka_bridge)

die() { echo "bootstrap: $*" >&2; exit 1; }

# One bootstrap at a time (parallel test runs, a demo started while tests run).
exec 9>"$repo/.bootstrap.lock"
flock 9

# A Python 3.12 that really runs: pyenv shims exist for versions that are not selected.
is_python312() { [[ -n "$1" ]] && "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' >/dev/null 2>&1; }

find_python312() {
  local candidate
  # PYTHON= first, then PATH, then pyenv's versions (its shims fail for unselected versions).
  for candidate in "${PYTHON:-}" "$(command -v python3.12 || true)" \
      "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python "$(command -v python3 || true)"; do
    if is_python312 "$candidate"; then echo "$candidate"; return 0; fi
  done
  return 1
}

# Hash of a list of files (by content), so a step reruns exactly when one of them changed.
hash_files() { (cd "$repo" && sha256sum "$@" | sha256sum | cut -d' ' -f1); }
stamp_ok() { [[ -f "$stamps/$1" && "$(cat "$stamps/$1")" == "$2" ]]; }
stamp_set() { mkdir -p "$stamps"; echo "$2" > "$stamps/$1"; }

# The ROS wheels re-exec Python with their own library path; a parent's settings must not leak in.
unset _ROS_WHEELS_BOOTSTRAP_COMPLETE PYTHONHOME
export AMENT_PREFIX_PATH="$venv"

# 1. The venv itself.
if ! is_python312 "$venv/bin/python"; then
  python312="$(find_python312)" || die "no Python 3.12 found (rclpy's pip wheels need CPython 3.12): install it (e.g. pyenv install 3.12) or set PYTHON=/path/to/python3.12"
  rm -rf "$venv"
  echo "bootstrap: creating $venv with $python312"
  "$python312" -m venv "$venv"
fi
# pip, with its output shown only when it fails.
quiet_pip() {
  local log="$venv/pip.log"
  if ! "$venv/bin/python" -m pip --disable-pip-version-check -q "$@" >"$log" 2>&1; then
    grep -v "is ignored: it is neither" "$log" | tail -n 30 >&2
    return 1
  fi
}

# 2. Pinned dependencies.
deps_hash="$(hash_files requirements.lock)"
if ! stamp_ok deps "$deps_hash"; then
  echo "bootstrap: installing pinned dependencies (requirements.lock)"
  quiet_pip install --no-deps -r "$repo/requirements.lock" || die "pip could not install requirements.lock"
  stamp_set deps "$deps_hash"
fi

# 2b. Optional extras, each pinned in requirements-<extra>.lock.
for extra in "${extras[@]}"; do
  extra_hash="$(hash_files "requirements-$extra.lock" requirements.lock)"
  if ! stamp_ok "extra-$extra" "$extra_hash"; then
    echo "bootstrap: installing the optional extra '$extra' (requirements-$extra.lock)"
    quiet_pip install --no-deps -r "$repo/requirements-$extra.lock" || die "pip could not install requirements-$extra.lock"
    stamp_set "extra-$extra" "$extra_hash"
  fi
done

# 3. The interfaces, built with the venv's CMake against the venv's ROS wheels, installed into it.
msgs_hash="$(hash_files $(cd "$repo" && find packitin_msgs -type f | sort) requirements.lock)"
if ! stamp_ok msgs "$msgs_hash"; then
  echo "bootstrap: building packitin_msgs"
  build="$repo/build/packitin_msgs"
  rm -rf "$build"
  mkdir -p "$build"
  log="$build/build.log"
  if ! { "$venv/bin/cmake" -S "$repo/packitin_msgs" -B "$build" -G Ninja \
          -DCMAKE_MAKE_PROGRAM="$venv/bin/ninja" \
          -DCMAKE_PREFIX_PATH="$venv" -DCMAKE_INSTALL_PREFIX="$venv" \
          -DPython3_EXECUTABLE="$venv/bin/python" -DBUILD_TESTING=OFF \
        && "$venv/bin/cmake" --build "$build" -j "$(nproc)" \
        && "$venv/bin/cmake" --install "$build"; } >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    die "building packitin_msgs failed (full log: $log)"
  fi
  stamp_set msgs "$msgs_hash"
fi

# 4. Our Python packages, editable: code changes need no reinstall, metadata changes do.
pkgs_hash="$(hash_files $(for p in "${python_packages[@]}"; do echo "$p/setup.py" "$p/setup.cfg" "$p/package.xml"; done) requirements.lock)"
if ! stamp_ok pkgs "$pkgs_hash"; then
  echo "bootstrap: installing the PackItIn Python packages (editable)"
  editable=()
  for p in "${python_packages[@]}"; do editable+=(-e "$repo/$p"); done
  # compat mode puts each package folder on sys.path, so the repo root's same-named folders
  # cannot shadow the modules as namespace packages.
  quiet_pip install --no-deps --no-build-isolation --config-settings editable_mode=compat "${editable[@]}" || die "pip could not install the PackItIn packages"
  # Editable installs skip data_files: register each package in the ament index and link its
  # share folder to the source (as colcon --symlink-install does), so config/ edits are live.
  for p in "${python_packages[@]}"; do
    mkdir -p "$venv/share/ament_index/resource_index/packages"
    touch "$venv/share/ament_index/resource_index/packages/$p"
    ln -sfn "$repo/$p" "$venv/share/$p"
  done
  stamp_set pkgs "$pkgs_hash"
fi
touch "$venv/COLCON_IGNORE"  # colcon must not crawl the venv's linked share folders
