#!/usr/bin/env bash
# The main job: set up, then a short solve of the gait problem on the embedded default
# (coordinator with its own Zenoh endpoint plus local workers, no router).
set -euo pipefail
cd "$(dirname "$0")/.."
./deploy/setup.sh
exec .venv/bin/gaitopt solve --config deploy/quick.toml --run-dir runs/quick "$@"
