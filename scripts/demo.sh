#!/usr/bin/env bash
# The main job: set up (idempotent), then build a map from a reference traverse, replay a second
# traverse into the running vpr_node over real DDS (shared memory, this machine only), print the
# loop-closure candidates as they arrive and the live Recall@N. Extra arguments go to vdna-pr-demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export FASTDDS_BUILTIN_TRANSPORTS=SHM ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# idle OpenMP threads (faiss, torch) must not spin on a shared 2-core machine
export OMP_WAIT_POLICY=${OMP_WAIT_POLICY:-PASSIVE}
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-42}
set +u
source .venv/bin/activate
source install/setup.bash
set -u
exec install/vdna_pr_ros/lib/vdna_pr_ros/vdna-pr-demo "$@"
