#!/usr/bin/env bash
# Set up (idempotent) and run the whole test suite. Extra arguments go to pytest.
# Tests needing ../shared skip without it; with VDNA_PR_REQUIRE_SHARED=1 they fail instead.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export FASTDDS_BUILTIN_TRANSPORTS=SHM ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# idle OpenMP threads (faiss, torch) must not spin on a shared 2-core machine
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@"
