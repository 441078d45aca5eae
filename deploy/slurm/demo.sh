#!/usr/bin/env bash
# Shows gaitopt.sbatch on a (single-node) Slurm cluster: a short hs071 run is submitted,
# cancelled mid-run (scancel), submitted again (it resumes), and requeued mid-run once more
# (scontrol requeue: it resumes again); its x_sha256 must equal an uninterrupted run's.
# Everything stays on 127.0.0.1, over TLS with a site made for the demo (GAITOPT_SITE: what a
# real multi-node job should use). Needs a running cluster whose nodes can run this checkout's
# .venv (deploy/slurm/setup-single-node.sh makes one here).
#
#   deploy/slurm/demo.sh [WORK_DIR]      # exit 0 = same x_sha256; prints what it did (~1 min)
#   deploy/slurm/demo.sh --time-limit [WORK_DIR]
#       instead: one job with a 1-minute time limit (--signal=B:TERM@50) and
#       GAITOPT_REQUEUE_ON_TIMEOUT=1 on a run that needs more than one minute: it is stopped
#       by the time-limit signal, requeues itself and resumes until the run is done (~3 min;
#       slurmctld sends the signal at its next periodic check, up to ~30 s late)
set -euo pipefail
time_limit=0
if [ "${1:-}" = "--time-limit" ]; then time_limit=1; shift; fi
repo="$(cd "$(dirname "$0")/../.." && pwd)"
work="${1:-$(mktemp -d /tmp/gaitopt-slurm-demo.XXXXXX)}"
mkdir -p "$work"
work="$(cd "$work" && pwd)"
gaitopt="$repo/.venv/bin/gaitopt"
[ -x "$gaitopt" ] || { echo "demo.sh: run deploy/setup.sh first" >&2; exit 2; }
command -v sbatch >/dev/null || { echo "demo.sh: no sbatch (deploy/slurm/setup-single-node.sh)" >&2; exit 2; }
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
say() { echo "[demo $(date -u +%H:%M:%S)] $*"; }

cat > "$work/run.toml" <<EOF
problem = "hs071"
[server]
lease_timeout_s = 30.0
batch_size = 1
EOF

t0=$(date +%s)
say "reference: uninterrupted gaitopt solve, 2 local workers"
"$gaitopt" solve --config "$work/run.toml" --workers 2 --run-dir "$work/reference" --quiet
ref=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["x_sha256"])' "$work/reference/result.json")
say "reference x_sha256 $ref"

[ -d "$work/site" ] || "$gaitopt" site init "$work/site" > /dev/null
export GAITOPT="$gaitopt" GAITOPT_SITE="$work/site" GAITOPT_LISTEN="tls/127.0.0.1:$port" GAITOPT_PORT="$port"
export GAITOPT_COORDINATOR_EXTRA="--eval-delay 0.5"   # hs071 is instant: stretch it to interrupt it
submit() {
    sbatch --parsable --ntasks=2 --chdir="$work" --output="$work/slurm-%j.out" \
        "$repo/deploy/slurm/gaitopt.sbatch" "$work/run" "$work/run.toml"
}
iteration() {  # the run's current iteration from `gaitopt status`, or -1
    "$gaitopt" status --site "$work/site" --connect "tls/127.0.0.1:$port" --json --timeout 2 2>/dev/null \
        | python3 -c 'import json,sys; print(json.load(sys.stdin)["iteration"])' 2>/dev/null || echo -1
}
wait_iteration() {  # wait_iteration N: until the run reports iteration >= N (120 s at most)
    for _ in $(seq 240); do
        [ "$(iteration)" -ge "$1" ] && return 0
        sleep 0.5
    done
    echo "demo.sh: the run never reached iteration $1" >&2; cat "$work"/slurm-*.out >&2; exit 1
}
job_state() { sacct -n -X -j "$1" -o State 2>/dev/null | head -n 1 | tr -d ' ' || true; }
wait_gone() {  # until job $1 has left the queue
    for _ in $(seq 240); do
        [ -z "$(squeue -h -j "$1" 2>/dev/null)" ] && return 0
        sleep 0.5
    done
    echo "demo.sh: job $1 still queued after 120 s" >&2; exit 1
}

if [ $time_limit -eq 1 ]; then
    export GAITOPT_REQUEUE_ON_TIMEOUT=1 GAITOPT_COORDINATOR_EXTRA="--eval-delay 1.5"
    job=$(sbatch --parsable --ntasks=2 --time=1 --signal=B:TERM@50 --chdir="$work" \
          --output="$work/slurm-%j.out" "$repo/deploy/slurm/gaitopt.sbatch" "$work/run" "$work/run.toml")
    say "sbatch --time=1 --signal=B:TERM@50 (GAITOPT_REQUEUE_ON_TIMEOUT=1): job $job"
    for _ in $(seq 1200); do [ -f "$work/run/result.json" ] && break; sleep 0.5; done
    wait_gone "$job"
    out="$work/slurm-$job.out"
    [ -f "$work/run/result.json" ] || { echo "demo.sh: no result in 10 min" >&2; cat "$out" >&2; exit 1; }
    got=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["x_sha256"])' "$work/run/result.json")
    stops=$(grep -c "SIGTERM: stopping" "$out" || true)
    requeues=$(grep -c "requeueing job" "$out" || true)
    say "time-limit stops: $stops, self-requeues: $requeues, resumes: $(grep -c 'resuming from' "$out" || true)"
    say "slurm run x_sha256 $got; took $(( $(date +%s) - t0 )) s; outputs in $work"
    if [ "$got" != "$ref" ] || [ "$requeues" -lt 1 ]; then
        echo "demo.sh: FAILED (x_sha256 differs, or the job never requeued itself)" >&2; cat "$out" >&2; exit 1
    fi
    say "same x_sha256 as the uninterrupted run"
    exit 0
fi

job=$(submit)
say "sbatch: job $job"
wait_iteration 2
say "job $job at iteration $(iteration): scancel"
scancel "$job"
wait_gone "$job"
[ ! -f "$work/run/result.json" ] || { echo "demo.sh: the run finished before scancel: too short" >&2; exit 1; }
say "job $job gone from the queue; run dir has $(ls "$work/run/checkpoints" | wc -l) checkpoint(s), no result"

job2=$(submit)
say "sbatch again, same run dir: job $job2"
wait_iteration 4
say "job $job2 at iteration $(iteration): scontrol requeue"
scontrol requeue "$job2"
for _ in $(seq 240); do [ -f "$work/run/result.json" ] && break; sleep 0.5; done
wait_gone "$job2"
[ -f "$work/run/result.json" ] || { echo "demo.sh: no result after the requeue" >&2; cat "$work"/slurm-*.out >&2; exit 1; }
got=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["x_sha256"])' "$work/run/result.json")
resumes=$(cat "$work"/slurm-*.out | grep -c "resuming from" || true)
say "resumed $resumes time(s) (job $job2's output: $(grep -c 'restart 1' "$work/slurm-$job2.out" || true) requeued start)"
say "slurm run x_sha256 $got"
say "took $(( $(date +%s) - t0 )) s; outputs in $work"
if [ "$got" != "$ref" ] || [ "$resumes" -lt 2 ]; then
    echo "demo.sh: FAILED (x_sha256 differs, or fewer than 2 resumes)" >&2
    cat "$work"/slurm-*.out >&2
    exit 1
fi
say "same x_sha256 as the uninterrupted run"
