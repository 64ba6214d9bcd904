#!/usr/bin/env bash
# The main job: bootstraps .venv on first use, then runs the packing demo
# (bringup_scripts/demo.py; arguments pass through, e.g. --seed 3 --out out/demo).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bringup_scripts/env.sh"
exec "$repo/.venv/bin/python" "$repo/bringup_scripts/demo.py" "$@"
