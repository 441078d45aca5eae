#!/usr/bin/env bash
# One gaitopt run as a Slurm job: the coordinator on the first allocated node (this batch
# shell's node), one worker per allocated task (srun) on all nodes.
#
#   sbatch --ntasks=32 deploy/slurm/gaitopt.sbatch RUN_DIR CONFIG.toml
#   sbatch --nodes=4 --ntasks-per-node=16 --time=08:00:00 deploy/slurm/gaitopt.sbatch runs/paper deploy/paper.toml
#
# RUN_DIR must be on a file system the first node can write and that outlives the job (the
# checkpoints are there). The first job creates the run; a requeued job (`scontrol requeue`,
# a node failure, preemption) or a new `sbatch` with the same RUN_DIR resumes it from its
# last checkpoint and ends with the same x_sha256 as an uninterrupted run.
# Time limit: Slurm sends SIGTERM to this shell 120 s before it (--signal below); the script
# stops the coordinator (its checkpoint is already on disk) and the workers, and, with
# GAITOPT_REQUEUE_ON_TIMEOUT=1, requeues itself to carry on. scancel: the same clean stop.
#
# Environment (all optional):
#   GAITOPT          the gaitopt command (default: $SLURM_SUBMIT_DIR/.venv/bin/gaitopt)
#   GAITOPT_PORT     coordinator port (default 7447 + job id mod 1000, so jobs sharing a
#                    node do not collide)
#   GAITOPT_SITE     a site directory (`gaitopt site init`, on a file system every node reads,
#                    its certificates naming the nodes): TLS with mutual certificates and
#                    access control for the coordinator, the workers and `gaitopt status`.
#                    The secure choice for any job that spans nodes.
#   GAITOPT_INSECURE=1  without a site: plain TCP between the nodes (no encryption, no
#                    authentication; a trusted private network only). Without a site and
#                    without this, only loopback endpoints (a one-node job) are accepted.
#   GAITOPT_LISTEN   coordinator listen endpoint (default tls/0.0.0.0:$GAITOPT_PORT with a site,
#                    else tcp/0.0.0.0:$GAITOPT_PORT)
#   GAITOPT_REQUEUE_ON_TIMEOUT=1   requeue the job when the time-limit signal arrives
#   GAITOPT_COORDINATOR_EXTRA      extra coordinator arguments (e.g. --eval-delay 0.2 for hs071)
#SBATCH --job-name=gaitopt
#SBATCH --requeue
#SBATCH --signal=B:TERM@120
#SBATCH --open-mode=append
#SBATCH --output=gaitopt-%j.out
set -uo pipefail

die() { echo "gaitopt.sbatch: $*" >&2; exit 2; }
[ $# -eq 2 ] || die "usage: sbatch [options] gaitopt.sbatch RUN_DIR CONFIG.toml"
run_dir=$1 config=$2
[ -f "$config" ] || die "run config $config not found"
[ -n "${SLURM_JOB_ID:-}" ] || die "not inside a Slurm job (submit it with sbatch)"
gaitopt=${GAITOPT:-${SLURM_SUBMIT_DIR:-.}/.venv/bin/gaitopt}
[ -x "$gaitopt" ] || die "$gaitopt is not executable (set GAITOPT, or run deploy/setup.sh in the submit dir)"
port=${GAITOPT_PORT:-$((7447 + SLURM_JOB_ID % 1000))}
proto=tcp insecure=""
if [ -n "${GAITOPT_SITE:-}" ]; then
    proto=tls  # the coordinator and the workers read $GAITOPT_SITE themselves
    export GAITOPT_SITE
elif [ "${GAITOPT_INSECURE:-0}" = 1 ]; then
    insecure=--insecure
fi
listen=${GAITOPT_LISTEN:-$proto/0.0.0.0:$port}
head_node=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
connect="$proto/$head_node:$port"
export RUST_LOG=${RUST_LOG:-error}

echo "[gaitopt.sbatch] job $SLURM_JOB_ID (restart ${SLURM_RESTART_COUNT:-0}) on $SLURM_JOB_NODELIST:" \
     "coordinator on $head_node ($listen), ${SLURM_NTASKS:-1} workers -> $connect, run $run_dir"

coord_pid="" workers_pid="" stopping=0
stop_workers() {
    # SIGTERM to the workers' step: each hands back its job and exits 0 (a SIGTERM to srun
    # itself would make it SIGKILL them)
    local steps
    steps=$(squeue -h -s -j "$SLURM_JOB_ID" -o %i 2>/dev/null | grep -E "^$SLURM_JOB_ID\.[0-9]+$" || true)
    # shellcheck disable=SC2086
    if [ -z "$steps" ] || ! scancel --signal=TERM $steps 2>/dev/null; then
        [ -n "$workers_pid" ] && kill -TERM "$workers_pid" 2>/dev/null
    fi
}
stop_all() {  # SIGTERM: time limit (--signal) or scancel
    stopping=1
    echo "[gaitopt.sbatch] SIGTERM: stopping the coordinator (checkpoint on disk) and the workers"
    [ -n "$coord_pid" ] && kill -TERM "$coord_pid" 2>/dev/null
    stop_workers
}
trap stop_all TERM INT

# shellcheck disable=SC2086  # GAITOPT_COORDINATOR_EXTRA is a list of words, $insecure 0 or 1
"$gaitopt" coordinator --start-or-resume --config "$config" --run-dir "$run_dir" \
    --listen "$listen" $insecure ${GAITOPT_COORDINATOR_EXTRA:-} &
coord_pid=$!

# One worker per task; each task names itself <node>-<task rank>. --kill-on-bad-exit=0: a
# lost worker does not end the job (the coordinator requeues its jobs).
srun --kill-on-bad-exit=0 --cpus-per-task="${SLURM_CPUS_PER_TASK:-1}" bash -c \
    'exec "$0" worker --connect "$1" --id "${SLURMD_NODENAME:-node}-${SLURM_PROCID}" ${2:+"$2"}' \
    "$gaitopt" "$connect" "$insecure" &
workers_pid=$!

# wait returns early when a trapped signal arrives: wait again until the coordinator is gone
wait "$coord_pid"; rc=$?
while kill -0 "$coord_pid" 2>/dev/null; do
    wait "$coord_pid"; rc=$?
done
stop_workers
wait "$workers_pid" 2>/dev/null

if [ -f "$run_dir/result.json" ]; then
    echo "[gaitopt.sbatch] run finished: $(grep -o '"x_sha256": *"[0-9a-f]*"' "$run_dir/result.json")"
    exit 0
fi
if [ "$stopping" -eq 1 ] && [ "${GAITOPT_REQUEUE_ON_TIMEOUT:-0}" = 1 ]; then
    echo "[gaitopt.sbatch] requeueing job $SLURM_JOB_ID to resume the run"
    scontrol requeue "$SLURM_JOB_ID"
fi
echo "[gaitopt.sbatch] coordinator exited $rc without a result; resubmit (same RUN_DIR) to resume"
exit "$rc"
