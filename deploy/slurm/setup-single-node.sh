#!/usr/bin/env bash
# A single-node Slurm "cluster" on this machine, from Debian's packages: munged, slurmctld
# and slurmd, all on 127.0.0.1, one partition `local` with this machine's CPUs. For trying
# deploy/slurm/gaitopt.sbatch (and deploy/slurm/demo.sh) where no cluster is at hand; a
# real cluster's admin already has all this. Run as root.
#
#   deploy/slurm/setup-single-node.sh          # install (apt) if needed, configure, start
#   deploy/slurm/setup-single-node.sh --stop   # stop the three daemons this script started
#
# It writes /etc/slurm/slurm.conf (only when absent or written by this script before) and
# does not use systemd (the daemons are started directly, so it also works in containers).
set -euo pipefail
marker="# written by gaitopt deploy/slurm/setup-single-node.sh"
conf=/etc/slurm/slurm.conf
die() { echo "setup-single-node.sh: $*" >&2; exit 1; }
[ "$(id -u)" -eq 0 ] || die "run as root"

stop() {
    for d in slurmd slurmctld; do
        pid=$(cat "/run/slurm-gaitopt/$d.pid" 2>/dev/null || true)
        [ -n "$pid" ] && kill "$pid" 2>/dev/null && echo "stopped $d ($pid)" >&2
    done
    pid=$(cat /run/munge/munged.pid 2>/dev/null || true)
    [ -f /run/slurm-gaitopt/munged.ours ] && [ -n "$pid" ] && kill "$pid" 2>/dev/null && echo "stopped munged ($pid)" >&2
    rm -f /run/slurm-gaitopt/munged.ours
    return 0
}
if [ "${1:-}" = "--stop" ]; then stop; exit 0; fi

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v sbatch >/dev/null \
        || ! command -v munged >/dev/null; then
    echo "installing slurmctld slurmd slurm-client munge (apt-get) ..." >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurmctld slurmd slurm-client munge >/dev/null
fi

if [ -f "$conf" ] && ! grep -qF "$marker" "$conf"; then
    die "$conf exists and was not written by this script: not touching a real cluster's config"
fi
cpus=$(nproc)
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 * 3 / 4 ))
mkdir -p /var/lib/slurm/slurmctld /var/lib/slurm/slurmd /var/log/slurm /run/slurm-gaitopt
chown slurm:slurm /var/lib/slurm/slurmctld /var/log/slurm
cat > "$conf" <<EOF
$marker
ClusterName=gaitopt-local
SlurmctldHost=localhost(127.0.0.1)
SlurmUser=slurm
AuthType=auth/munge
# a requeued job waits cred_expire seconds before it starts again (default 120)
AuthInfo=cred_expire=10
SlurmctldPort=6817
SlurmdPort=6818
StateSaveLocation=/var/lib/slurm/slurmctld
SlurmdSpoolDir=/var/lib/slurm/slurmd
SlurmctldPidFile=/run/slurm-gaitopt/slurmctld.pid
SlurmdPidFile=/run/slurm-gaitopt/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
# no cgroups in containers: plain process tracking, no task binding
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
JobRequeue=1
ReturnToService=2
KillWait=30
MpiDefault=none
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=local Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF

if ! pgrep -x munged >/dev/null; then
    mkdir -p /run/munge && chown munge:munge /run/munge
    runuser -u munge -- /usr/sbin/munged
    touch /run/slurm-gaitopt/munged.ours
fi
munge -n | unmunge >/dev/null || die "munge does not work (see /var/log/munge/munged.log)"
if pgrep -x slurmctld >/dev/null; then scontrol reconfigure; else slurmctld; fi
pgrep -x slurmd >/dev/null || slurmd -N localhost
for _ in $(seq 60); do
    if sinfo -h -N -o '%t' 2>/dev/null | grep -qE '^(idle|mix|alloc)'; then
        sinfo
        exit 0
    fi
    sleep 1
done
tail -n 20 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log >&2 || true
die "the node did not come up idle in 60 s"
