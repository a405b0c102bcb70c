#!/usr/bin/env bash
# Start a single-node Slurm (slurmctld + slurmd on localhost) for the sweep tests.
#
#   bash scripts/ci/start_slurm.sh [--install] [--stop]
#
# --install  apt-get install Debian's slurm packages first when `slurmctld` is missing (needs root).
# --stop     stop the daemons this script started and exit.
#
# The config, state and logs live in $PEGRAD_SLURM_DIR (default /tmp/pegrad-slurm); point the
# clients at it with `export SLURM_CONF=$PEGRAD_SLURM_DIR/slurm.conf`. Authentication is
# auth/none (one machine, no munge needed). Idempotent: exits 0 at once when the cluster answers.
# Exit status: 0 = cluster up and the node idle, 1 = Slurm could not start (message on stderr).
set -uo pipefail

dir="${PEGRAD_SLURM_DIR:-/tmp/pegrad-slurm}"
install=0 stop=0
for a in "$@"; do
  case "$a" in
    --install) install=1 ;;
    --stop) stop=1 ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) echo "start_slurm.sh: unknown argument '$a' (valid: --install, --stop)" >&2; exit 2 ;;
  esac
done
export SLURM_CONF="$dir/slurm.conf"

fail() { echo "start_slurm.sh: Slurm cannot start: $*" >&2; exit 1; }

# stop_daemon NAME: end the daemon whose pid file this script's config names, if it is that daemon
stop_daemon() {
  local pid
  pid="$(cat "$dir/$1.pid" 2>/dev/null)" || return 0
  if [[ "$pid" =~ ^[0-9]+$ && "$(cat "/proc/$pid/comm" 2>/dev/null)" == "$1" ]]; then
    kill "$pid" 2>/dev/null
    for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  fi
  rm -f "$dir/$1.pid"
}

if (( stop )); then
  stop_daemon slurmd
  stop_daemon slurmctld
  exit 0
fi

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v sbatch >/dev/null; then
  if (( install )) && command -v apt-get >/dev/null && [[ $(id -u) == 0 ]]; then
    export DEBIAN_FRONTEND=noninteractive
    { apt-get install -y -q --no-install-recommends slurmctld slurmd slurm-client ||
      { apt-get update -q && apt-get install -y -q --no-install-recommends slurmctld slurmd slurm-client; }; } \
      >"${TMPDIR:-/tmp}/pegrad-slurm-apt.log" 2>&1 || fail "apt-get install failed (log: ${TMPDIR:-/tmp}/pegrad-slurm-apt.log)"
  else
    fail "slurmctld/slurmd/sbatch not installed (Debian: apt-get install slurmctld slurmd slurm-client, or run with --install)"
  fi
fi

# Already up (this script's cluster)? Then nothing to do.
if [[ -f "$SLURM_CONF" ]] && timeout 5 scontrol ping 2>/dev/null | grep -q "is UP" &&
   timeout 5 sinfo -h -o %t 2>/dev/null | grep -qE "^(idle|mix|alloc)"; then
  exit 0
fi

mkdir -p "$dir"/{state,spool,log} || fail "cannot create $dir"
node="$(hostname -s)"
cpus="$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)"  # nproc obeys OMP_NUM_THREADS, which test runs set to 1
mem_mb="$(awk '/MemTotal/ {print int($2/1024*0.9)}' /proc/meminfo)"
cat >"$SLURM_CONF" <<CONF
# Minimal single-node Slurm for PEGrad's tests (written by scripts/ci/start_slurm.sh).
ClusterName=pegrad
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=${PEGRAD_SLURMCTLD_PORT:-6917}
SlurmdPort=${PEGRAD_SLURMD_PORT:-6918}
AuthType=auth/none
CredType=cred/none
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
ProctrackType=proctrack/pgid
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SlurmdTimeout=30
SchedulerParameters=sched_interval=2
JobRequeue=1
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
CONF
: >"$dir/cgroup.conf"   # not used (no cgroup plugins), but some versions look for it

# Daemons from an earlier start of this script that no longer answer.
stop_daemon slurmd
stop_daemon slurmctld

slurmctld -c -f "$SLURM_CONF" >>"$dir/log/slurmctld.out" 2>&1 || fail "slurmctld did not start (see $dir/log/slurmctld.log)"
slurmd -f "$SLURM_CONF" -N "$node" >>"$dir/log/slurmd.out" 2>&1 || fail "slurmd did not start (see $dir/log/slurmd.log)"

for _ in $(seq 1 60); do
  state="$(timeout 5 sinfo -h -n "$node" -o %t 2>/dev/null)"
  case "$state" in
    idle*|mix*|alloc*) echo "start_slurm.sh: Slurm up (node $node, $cpus CPUs); export SLURM_CONF=$SLURM_CONF"; exit 0 ;;
    down*|drain*|fail*) scontrol update nodename="$node" state=resume >/dev/null 2>&1 ;;
  esac
  sleep 0.5
done
fail "node $node did not become idle (state '${state:-none}'; logs in $dir/log)"
