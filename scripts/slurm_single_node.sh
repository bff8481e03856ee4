#!/usr/bin/env bash
# A throw-away single-node SLURM (munged + slurmctld + slurmd, no accounting) for testing the
# profile in profiles/slurm against a real scheduler. Everything it writes lives in DIR, but
# for a link /etc/slurm/slurm.conf -> DIR/slurm.conf while it runs (refused where a real one
# is); it touches no system service and no default port.
#   scripts/slurm_single_node.sh install     Debian packages slurmctld slurmd slurm-client munge (root)
#   scripts/slurm_single_node.sh start DIR   write DIR/slurm.conf, start the daemons, wait until the
#                                            node is idle; prints `export SLURM_CONF=DIR/slurm.conf`
#   scripts/slurm_single_node.sh stop DIR    stop the daemons started in DIR, by their PIDs
# `start` exits 3 where a real /etc/slurm/slurm.conf is (see link_default_conf), 1 on failure.
# Environment: HIFIHEAD_SLURM_PORT (slurmctld port, slurmd uses the next one; default 16817),
# HIFIHEAD_SLURM_PARTITION (default hifihead-test).
set -euo pipefail

log() { printf '[slurm_single_node] %s\n' "$*" >&2; }
die() { log "$*"; exit 1; }

PACKAGES=(slurmctld slurmd slurm-client munge)

install() {
  local need=() pkg
  for pkg in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
  done
  [ ${#need[@]} -eq 0 ] && return
  command -v apt-get >/dev/null || die "no apt-get: install ${need[*]} by hand"
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then sudo="sudo -n"; fi
  log "installing ${need[*]}"
  # another apt run may hold the lock: wait for it rather than fail
  $sudo apt-get -o DPkg::Lock::Timeout=300 update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get -o DPkg::Lock::Timeout=300 install -y -qq \
    --no-install-recommends "${need[@]}" >/dev/null
}

# Starts "$@" in the background with its output in $log_file and records its PID in $pid_file.
spawn() {
  local pid_file=$1 log_file=$2; shift 2
  "$@" </dev/null >"$log_file" 2>&1 &
  echo $! >"$pid_file"
}

alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

start() {
  local dir=$1
  mkdir -p "$dir"
  dir=$(cd "$dir" && pwd)
  local port=${HIFIHEAD_SLURM_PORT:-16817} partition=${HIFIHEAD_SLURM_PARTITION:-hifihead-test}
  local node cpus mem
  node=$(hostname -s)
  # the largest rule asks for 2 threads; config_overrides below lets a 1-core runner take it
  cpus=$(nproc); [ "$cpus" -ge 2 ] || cpus=2
  mem=$(awk '/^MemTotal:/ {print int($2 / 1024)}' /proc/meminfo)
  for p in "$port" $((port + 1)); do
    if (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then die "port $p is in use: set HIFIHEAD_SLURM_PORT"; fi
  done
  mkdir -p "$dir/munge" "$dir/state" "$dir/spool" "$dir/run"
  chmod 700 "$dir/munge"

  [ -f "$dir/munge/munge.key" ] || mungekey --create --keyfile="$dir/munge/munge.key"
  chmod 400 "$dir/munge/munge.key"
  cat >"$dir/slurm.conf" <<EOF
# single-node test cluster written by scripts/slurm_single_node.sh: no accounting (no slurmdbd)
ClusterName=hifihead-test
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=$port
SlurmdPort=$((port + 1))
SlurmUser=$(id -un)
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/munge/munge.socket
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/run/slurmctld.pid
SlurmdPidFile=$dir/run/slurmd.pid
SlurmctldLogFile=$dir/slurmctld.log
SlurmdLogFile=$dir/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SwitchType=switch/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SlurmdParameters=config_overrides
ReturnToService=2
MinJobAge=300
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=$partition Nodes=$node Default=NO MaxTime=INFINITE State=UP
EOF
  export SLURM_CONF=$dir/slurm.conf
  link_default_conf "$dir"

  # the daemons run in the foreground (-F/-D) as our children: DIR/<daemon>.pid records their
  # PIDs for `stop` (their own pid files go to DIR/run)
  alive "$dir/munged.pid" || spawn "$dir/munged.pid" "$dir/munged.out" \
    munged --foreground --force --socket="$dir/munge/munge.socket" --key-file="$dir/munge/munge.key" \
    --log-file="$dir/munge/munged.log" --seed-file="$dir/munge/munged.seed" \
    --pid-file="$dir/run/munged.pid"
  wait_for 20 "munged" test -S "$dir/munge/munge.socket"
  alive "$dir/slurmctld.pid" || spawn "$dir/slurmctld.pid" "$dir/slurmctld.out" slurmctld -D -i -f "$SLURM_CONF"
  wait_for 30 "slurmctld" scontrol ping
  alive "$dir/slurmd.pid" || spawn "$dir/slurmd.pid" "$dir/slurmd.out" slurmd -D -N "$node" -f "$SLURM_CONF"
  wait_for 60 "node $node idle" node_idle "$node"
  echo "export SLURM_CONF=$SLURM_CONF"
}

# The executor plugin's job step drops SLURM_CONF before its nested srun, which then looks in
# the default place: point that at our slurm.conf while the cluster runs, unless a real one is
# there (a dangling link from an earlier test cluster is replaced).
DEFAULT_CONF=/etc/slurm/slurm.conf
link_default_conf() {
  local dir=$1
  if [ -e "$DEFAULT_CONF" ] && [ "$(readlink "$DEFAULT_CONF")" != "$dir/slurm.conf" ]; then
    log "$DEFAULT_CONF exists: this script does not replace a real SLURM configuration"
    exit 3
  fi
  if [ -L "$DEFAULT_CONF" ] || [ ! -e "$DEFAULT_CONF" ]; then
    mkdir -p "$(dirname "$DEFAULT_CONF")"
    ln -sfn "$dir/slurm.conf" "$DEFAULT_CONF"
  fi
}

node_idle() { [ "$(sinfo -h -n "$1" -o %T 2>/dev/null)" = idle ]; }

# wait_for SECONDS WHAT COMMAND...: polls COMMAND every 0.5 s
wait_for() {
  local limit=$1 what=$2; shift 2
  local end=$((SECONDS + limit))
  until "$@" >/dev/null 2>&1; do
    [ $SECONDS -lt $end ] || die "gave up waiting for $what after ${limit}s (logs in $(dirname "$SLURM_CONF"))"
    sleep 0.5
  done
}

stop() {
  local dir=$1 name pid
  dir=$(cd "$dir" && pwd)
  if [ -f "$dir/slurmctld.pid" ] && alive "$dir/slurmctld.pid"; then
    # jobs left by an interrupted run would outlive slurmd
    SLURM_CONF=$dir/slurm.conf scancel --quiet --user "$(id -un)" 2>/dev/null || true
  fi
  for name in slurmd slurmctld munged; do
    [ -f "$dir/$name.pid" ] || continue
    pid=$(cat "$dir/$name.pid")
    if kill -TERM "$pid" 2>/dev/null; then
      for _ in $(seq 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.25; done
      kill -0 "$pid" 2>/dev/null && { log "$name ($pid) ignored SIGTERM: SIGKILL"; kill -KILL "$pid" 2>/dev/null || true; }
    fi
    rm -f "$dir/$name.pid"
  done
  if [ "$(readlink "$DEFAULT_CONF" 2>/dev/null)" = "$dir/slurm.conf" ]; then rm -f "$DEFAULT_CONF"; fi
}

case "${1:-}" in
  install) install ;;
  start) [ $# -eq 2 ] || die "usage: $0 start DIR"; start "$2" ;;
  stop)  [ $# -eq 2 ] || die "usage: $0 stop DIR"; stop "$2" ;;
  *) echo "usage: $0 install | start DIR | stop DIR" >&2; exit 2 ;;
esac
