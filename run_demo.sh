#!/usr/bin/env bash
# The main job: bootstraps .venv on first use, then runs the graph (arguments pass through).
# Until the packing demo lands this starts the hardware node on a generated scene and renders it.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bringup_scripts/env.sh"
exec "$repo/.venv/bin/python" "$repo/bringup_scripts/show_scene.py" "$@"
