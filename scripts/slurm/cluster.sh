#!/usr/bin/env bash
# A one-node Slurm cluster in a folder, for tests: its own munged, slurmctld and slurmd, all
# state, sockets, PID files and logs under DIR, nothing under /etc, /run or /var.
#
#   scripts/slurm/cluster.sh start  DIR   # write the config, start the daemons, wait for an idle node
#   scripts/slurm/cluster.sh stop   DIR   # cancel jobs, stop the daemons by their PID files
#   scripts/slurm/cluster.sh status DIR   # sinfo (and the daemons' PIDs)
#   source scripts/slurm/env.sh DIR       # clients (sbatch, squeue, sinfo) then use this cluster
#
# Needs Debian's slurm-wlm and munge (see README.md) and root: SlurmUser=root, SlurmdUser=root.
# Environment: SLURM_TEST_CTLD_PORT (default 6817) and SLURM_TEST_SLURMD_PORT (default 6818) for a
# second cluster at the same time; SLURM_TEST_TIMEOUT (seconds, default 60) for start.
#
# `start` on a DIR whose daemons all run and whose node answers does nothing; any other leftover
# (a test that failed halfway: stale PID files, sockets, state) is stopped and cleared first.
set -euo pipefail

usage() {
  echo "usage: $0 start|stop|status DIR" >&2
  exit 2
}

[ $# -eq 2 ] || usage
cmd=$1
if [ ! -d "$2" ]; then
  case $cmd in
    start) mkdir -p "$2" ;;
    stop) echo "cluster.sh: no folder $2, nothing to stop"; exit 0 ;;
    status) echo "cluster.sh: no folder $2"; exit 1 ;;
    *) usage ;;
  esac
fi
dir=$(cd "$2" && pwd -P)
conf="$dir/slurm.conf"
export SLURM_CONF="$conf"
timeout_s=${SLURM_TEST_TIMEOUT:-60}
ctld_port=${SLURM_TEST_CTLD_PORT:-6817}
slurmd_port=${SLURM_TEST_SLURMD_PORT:-6818}

pidfile() { echo "$dir/run/$1.pid"; }

# Process name of PID $1 (/proc/PID/comm), read without forking; empty when it is gone.
comm_of() {
  local c=""
  { read -r c <"/proc/$1/comm"; } 2>/dev/null || true
  printf '%s' "$c"
}

# PIDs of the processes named $1.
pids_named() {
  local p
  for p in /proc/[0-9]*; do
    [ "$(comm_of "${p#/proc/}")" = "$1" ] && echo "${p#/proc/}"
  done
  return 0
}

# The PID of daemon $1 when its PID file names a live process of that name, else nothing.
live_pid() {
  local f pid
  f=$(pidfile "$1")
  [ -s "$f" ] || return 0
  pid=$(tr -dc '0-9' 2>/dev/null <"$f" || true)
  [ -n "$pid" ] || return 0
  [ "$(comm_of "$pid")" = "$1" ] && echo "$pid"
  return 0
}

show_logs() {
  local f
  for f in "$dir"/log/*; do
    [ -f "$f" ] || continue
    echo "----- $f (last 40 lines)" >&2
    tail -n 40 "$f" >&2 || true
  done
}

fail() {
  echo "cluster.sh: $*" >&2
  show_logs
  exit 1
}

# slurmstepd processes of this cluster: started by our slurmd, so they carry SLURM_CONF=$conf.
stepd_pids() {
  local p
  for p in $(pids_named slurmstepd); do
    if tr '\0' '\n' 2>/dev/null <"/proc/$p/environ" | grep -qxF "SLURM_CONF=$conf"; then
      echo "$p"
    fi
  done
}

# PIDs $@ and all their descendants (by parent PID, from /proc/PID/stat, read without forking).
with_descendants() {
  local f line rest fields pid
  local -A children=()
  for f in /proc/[0-9]*/stat; do
    { read -r line <"$f"; } 2>/dev/null || continue
    rest=${line##*) }
    read -ra fields <<<"$rest"
    pid=${f#/proc/}
    pid=${pid%/stat}
    children[${fields[1]}]+=" $pid"
  done
  local queue=("$@") out=()
  while [ ${#queue[@]} -gt 0 ]; do
    pid=${queue[0]}
    queue=("${queue[@]:1}")
    out+=("$pid")
    # shellcheck disable=SC2206 # word splitting of the PID list is wanted
    [ -z "${children[$pid]:-}" ] || queue+=(${children[$pid]})
  done
  printf '%s\n' "${out[@]}"
}

# Wait up to $2 seconds for PID $1 to exit.
wait_gone() {
  local pid=$1 n=$(($2 * 10))
  while [ "$n" -gt 0 ] && kill -0 "$pid" 2>/dev/null; do
    sleep 0.1
    n=$((n - 1))
  done
  ! kill -0 "$pid" 2>/dev/null
}

# Node state as sinfo prints it ("idle", "down*", ...), or nothing when slurmctld does not answer.
node_state() {
  timeout 3 sinfo -h -N -n "$node" -o '%t' 2>/dev/null | head -n 1 || true
}

# PIDs of daemon $1 belonging to this cluster: the one its PID file names, and any process of
# that name whose command line names this cluster's files (its PID file lost or overwritten).
own_pids() {
  local p mark
  live_pid "$1"
  case $1 in
    munged) mark="--socket=$dir/run/munge.socket" ;;
    *) mark="$conf" ;;
  esac
  for p in $(pids_named "$1"); do
    if tr '\0' '\n' 2>/dev/null <"/proc/$p/cmdline" | grep -qxF -- "$mark"; then
      echo "$p"
    fi
  done
}

# SIGTERM to the named daemons, wait for all of them to exit (SIGKILL after 20 s), remove
# their PID files.
term_wait() {
  local d pid pids=()
  for d in "$@"; do
    for pid in $(own_pids "$d" | sort -u); do
      kill -TERM "$pid" 2>/dev/null || true
      pids+=("$d:$pid")
    done
  done
  for d in ${pids[@]+"${pids[@]}"}; do
    pid=${d#*:}
    if ! wait_gone "$pid" 20; then
      echo "cluster.sh: ${d%%:*} ($pid) ignored SIGTERM for 20 s, sending SIGKILL" >&2
      kill -KILL "$pid" 2>/dev/null || true
      wait_gone "$pid" 5 || echo "cluster.sh: ${d%%:*} ($pid) is still running" >&2
    fi
  done
  for d in "$@"; do
    rm -f "$(pidfile "$d")"
  done
}

do_stop() {
  local p steps
  # Jobs first, while slurmctld can still tell slurmd to kill them.
  if [ -n "$(live_pid slurmctld)" ] && [ -n "$(live_pid slurmd)" ]; then
    timeout 10 scancel --user="$(id -un)" >/dev/null 2>&1 || true
    for _ in $(seq 50); do
      [ -z "$(timeout 5 squeue -h -t running,completing -o %i 2>/dev/null || true)" ] && break
      sleep 0.2
    done
  fi
  # All three at once: each takes one to two seconds to exit, and none needs another to do so.
  term_wait slurmd slurmctld munged
  # Leftover job steps of this cluster, with the jobs' processes under them (slurmd gone before
  # it could end them, e.g. after slurmctld died and scancel could not run).
  steps=$(stepd_pids)
  if [ -n "$steps" ]; then
    # shellcheck disable=SC2086 # one PID a word
    for p in $(with_descendants $steps); do
      kill -KILL "$p" 2>/dev/null || true
    done
  fi
  rm -f "$dir"/run/munge.socket* "$dir"/run/*.lock
}

write_conf() {
  local mem_kb real_mem cpus
  mem_kb=$(awk '/^MemTotal:/ {print $2}' /proc/meminfo)
  # Below the machine's memory, else slurmd's node is drained for "Low RealMemory".
  real_mem=$((mem_kb * 9 / 10 / 1024))
  cpus=$(nproc)
  cat >"$conf" <<EOF
# Written by scripts/slurm/cluster.sh: a one-node test cluster living in $dir.
ClusterName=gravityfttest
SlurmctldHost=$node(127.0.0.1)
SlurmctldPort=$ctld_port
SlurmdPort=$slurmd_port
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$dir/run/munge.socket
SlurmUser=root
SlurmdUser=root
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/run/slurmctld.pid
SlurmdPidFile=$dir/run/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
SwitchType=switch/none
MpiDefault=none
MailProg=/bin/true
ReturnToService=2
SlurmdTimeout=60
MinJobAge=10
KillWait=5
# Schedule a finished task's successor at once instead of after the default 3 s.
SchedulerParameters=batch_sched_delay=0
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$real_mem State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
}

do_start() {
  local d n state port deadline

  for d in munged slurmctld slurmd sinfo sbatch; do
    command -v "$d" >/dev/null || fail "$d not found: apt-get install -y --no-install-recommends slurm-wlm munge"
  done
  [ "$(id -u)" -eq 0 ] || fail "must run as root (SlurmUser=root, SlurmdUser=root)"
  case $dir in
    *[[:space:]]* | *[=,\#]*) fail "DIR must not contain spaces, '=', ',' or '#' (slurm.conf): $dir" ;;
  esac
  # The socket path must fit a sockaddr_un (108 bytes).
  [ ${#dir} -le 80 ] || fail "DIR path too long for munge's socket (${#dir} > 80 characters): $dir"

  # Already up and answering: nothing to do.
  if [ -f "$conf" ] && [ -n "$(live_pid munged)" ] && [ -n "$(live_pid slurmctld)" ] &&
    [ -n "$(live_pid slurmd)" ] && [ "$(node_state)" = idle ]; then
    echo "cluster.sh: already running in $dir"
    return 0
  fi
  do_stop
  # Fresh state; the last run's logs are kept as log.prev (a failed test's restart keeps them).
  rm -rf "$dir/state" "$dir/spool" "$dir/log.prev"
  [ ! -d "$dir/log" ] || mv "$dir/log" "$dir/log.prev"
  mkdir -p "$dir/run" "$dir/state" "$dir/spool" "$dir/log" "$dir/munge"
  chmod 0755 "$dir/run"
  chmod 0700 "$dir/munge" "$dir/log"

  # The ports must be free: another cluster (another DIR) or a system slurm may hold them.
  for port in "$ctld_port" "$slurmd_port"; do
    if ss -Hltn "sport = :$port" 2>/dev/null | grep -q .; then
      fail "TCP port $port is in use ($(ss -Hltnp "sport = :$port" | sed 's/.*users://' | head -n 1)):" \
        "stop that cluster (cluster.sh stop ITS_DIR) or set SLURM_TEST_CTLD_PORT/SLURM_TEST_SLURMD_PORT"
    fi
  done

  write_conf

  # munge: a fresh key, its own socket, PID, log and seed files.
  rm -f "$dir/munge/munge.key"
  mungekey --create --keyfile="$dir/munge/munge.key" >/dev/null 2>&1 ||
    dd if=/dev/urandom of="$dir/munge/munge.key" bs=1024 count=1 status=none
  chmod 0400 "$dir/munge/munge.key"
  # --force: without it munged exits when the socket is not reachable by every user (DIR from
  # mktemp -d is 0700: "Socket is inaccessible: execute permissions for all required") or a
  # folder on its paths is group/world-writable without the sticky bit; with it, those are
  # warnings in munged.log. Only root uses this cluster.
  munged --force \
    --socket="$dir/run/munge.socket" \
    --key-file="$dir/munge/munge.key" \
    --pid-file="$dir/run/munged.pid" \
    --log-file="$dir/log/munged.log" \
    --seed-file="$dir/munge/munged.seed" \
    </dev/null >"$dir/log/munged.stderr" 2>&1 || fail "munged did not start"
  n=$((timeout_s * 10))
  until [ -n "$(live_pid munged)" ] && [ -S "$dir/run/munge.socket" ]; do
    n=$((n - 1))
    [ "$n" -gt 0 ] || fail "munged did not create its socket in ${timeout_s} s"
    sleep 0.1
  done
  munge -n -S "$dir/run/munge.socket" | unmunge -S "$dir/run/munge.socket" >/dev/null ||
    fail "munge/unmunge round trip through $dir/run/munge.socket failed"

  # slurmctld (-c: no state from an earlier run) and slurmd, each daemonizing itself. Their
  # standard streams go to files: a test that captures this script's output must not wait for
  # the daemons to close its pipes.
  slurmctld -c -f "$conf" </dev/null >"$dir/log/slurmctld.stderr" 2>&1 ||
    fail "slurmctld did not start"
  slurmd -f "$conf" </dev/null >"$dir/log/slurmd.stderr" 2>&1 || fail "slurmd did not start"

  # The daemons write their PID files after they fork; a missing one is an exit only if it
  # stays missing.
  deadline=$((SECONDS + timeout_s))
  while :; do
    state=$(node_state)
    [ "$state" = idle ] && break
    for d in slurmctld slurmd; do
      [ -n "$(live_pid "$d")" ] || { sleep 1; [ -n "$(live_pid "$d")" ] || fail "$d exited"; }
    done
    [ "$SECONDS" -lt "$deadline" ] ||
      fail "node $node not idle after ${timeout_s} s (sinfo state: '${state:-no answer}')"
    sleep 0.2
  done
  echo "cluster.sh: node $node idle; export SLURM_CONF=$conf"
}

do_status() {
  local d pid
  for d in munged slurmctld slurmd; do
    pid=$(live_pid "$d")
    printf '%-10s %s\n' "$d" "${pid:-not running}"
  done
  if [ -n "$(live_pid slurmctld)" ]; then
    timeout 10 sinfo -N -l
  else
    echo "slurmctld not running"
    return 1
  fi
}

node=$(hostname -s)
case "$cmd" in
  start) do_start ;;
  stop) do_stop; echo "cluster.sh: stopped ($dir)" ;;
  status) do_status ;;
  *) usage ;;
esac
