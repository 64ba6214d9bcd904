#!/usr/bin/env bash
# Run the whole test suite: bootstraps .venv on first use, then pytest (arguments pass through).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/bringup_scripts/env.sh"
exec "$repo/.venv/bin/python" -m pytest "$@"
