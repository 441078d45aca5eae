#!/usr/bin/env bash
# Publish a finished run of the chain's final stage as the walking result (issue 8):
#   deploy/walking/publish.sh RUN_DIR [OUT_DIR]     (OUT_DIR default results/walking)
# writes OUT_DIR/controls.npy (the 810 controls of the run's x), config.toml and result.json
# (the run's, copied), simulate.json (`gaitopt simulate --controls controls.npy --json`: the
# numbers the README reports, from the committed controls and the current model) and report/
# (`gaitopt report`: Figs. 4-9, Table 1, terminal constraints, walk check), and ledger.txt /
# ledger.json (`gaitopt ledger` of the chain's base dir, RUN_DIR's parent: what each run in it
# cost, so keep one chain per base dir).
set -euo pipefail
cd "$(dirname "$0")/../.."
./deploy/setup.sh
run="${1:?usage: deploy/walking/publish.sh RUN_DIR [OUT_DIR]}"
out="${2:-results/walking}"
[ -f "$run/result.json" ] || { echo "publish.sh: $run/result.json missing (run not finished)" >&2; exit 2; }
mkdir -p "$out"
cp "$run/config.toml" "$out/config.toml"
cp "$run/result.json" "$out/result.json"
.venv/bin/python - "$run/result.json" "$out/controls.npy" <<'PY'
import json, sys
import numpy as np
r = json.load(open(sys.argv[1]))
x = np.asarray(r["x"], dtype=np.float64)
if x.size < 810:
    sys.exit(f"publish.sh: {sys.argv[1]}: x has {x.size} values, fewer than the 810 controls")
np.save(sys.argv[2], x[:810])  # a multiple-shooting x holds the controls at its head
print(f"controls: {sys.argv[2]} (success {r.get('success')}, cost {r.get('cost')})")
PY
.venv/bin/gaitopt simulate --controls "$out/controls.npy" --json > "$out/simulate.json"
# a run served by `gaitopt coordinator` (not `solve`) has no recording yet
[ -f "$run/best.mcap" ] || .venv/bin/gaitopt record "$run"
.venv/bin/gaitopt report "$run" --out "$out/report"
base="$(dirname "$run")"
.venv/bin/gaitopt ledger "$base" > "$out/ledger.txt"
.venv/bin/gaitopt ledger "$base" --json > "$out/ledger.json"
echo "published $run -> $out"
