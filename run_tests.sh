#!/usr/bin/env bash
# Run the whole test suite: bootstraps .venv on first use, then pytest (arguments pass through).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
bash "$repo/bringup_scripts/bootstrap.sh"
# DDS stays on this machine, in a domain of its own (conftest.py enforces the same).
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
ROS_DOMAIN_ID="$(( (RANDOM % 101) + 1 ))"
export ROS_DOMAIN_ID
export AMENT_PREFIX_PATH="$repo/.venv" MUJOCO_GL="${MUJOCO_GL:-egl}"
cd "$repo"
exec "$repo/.venv/bin/python" -m pytest "$@"
