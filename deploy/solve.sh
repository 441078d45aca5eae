#!/usr/bin/env bash
# The main job: set up, then a short solve of the gait problem on the embedded default
# (coordinator with its own Zenoh endpoint plus local workers, no router).
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
# Each run gets its own directory (a finished run dir is never overwritten; resume one with
# `.venv/bin/gaitopt solve --config deploy/quick.toml --run-dir DIR --resume`).
run_dir="runs/quick-$(date -u +%Y%m%d-%H%M%S)"
echo "run directory: $run_dir" >&2
exec .venv/bin/gaitopt solve --config deploy/quick.toml --run-dir "$run_dir" "$@"
