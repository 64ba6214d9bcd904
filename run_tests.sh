#!/usr/bin/env bash
# Run the whole test suite: bootstraps .venv on first use, then pytest (arguments pass through).
set -euo pipefail
export PACKITIN_EXTRAS=ray  # the tests run the benchmark on Ray too
source "$(dirname "${BASH_SOURCE[0]}")/bringup_scripts/env.sh"
exec "$repo/.venv/bin/python" -m pytest "$@"
