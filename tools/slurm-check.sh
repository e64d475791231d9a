#!/bin/bash
# Check `ether sweep --slurm` against a real one-node Slurm cluster on this
# machine (no mock): install Debian's slurm-wlm and munge if needed, start
# munged (as the munge user) and slurmctld + slurmd (as root) with a
# slurm.conf, state and spool folders under a temporary folder, submit the
# two-task array of smoke runs written by
#   ether sweep --slurm --agents r2d2 --preset repro --seeds 10,20 \
#     --config configs/smoke.toml --budget 480 --out $T/sweep --cpus 1
# wait for it, check both runs finished (their metrics.jsonl reach the budget,
# and `ether sweep --dry-run` of the same plan calls both finished), then stop
# the daemons it started and remove the temporary folder.
#
# Usage (root, from the repository): tools/slurm-check.sh
#   ETHER=path/to/ether   binary to use (default: `cargo build --release`, target/release/ether)
#   KEEP=1                keep the temporary folder (logs, slurm.conf, run folders)
#   REQUEUE=0             skip the second part: a longer run requeued (`scontrol
#                         requeue`, as a preemption) once it has a checkpoint must
#                         resume its own folder (log says restart 1, --resume) and finish
# Loopback only: the node and the controller listen on 127.0.0.1.
set -euo pipefail
cd "$(dirname "$0")/.."
start_time=$(date +%s)
say() { echo "slurm-check: $*"; }

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi

if [ -z "${ETHER:-}" ]; then
  ETHER=target/release/ether
  say "building $ETHER"
  cargo build --release --bin ether
fi
ETHER=$(realpath "$ETHER")
say "install and build took $(($(date +%s) - start_time)) s"
start_time=$(date +%s)

T=$(mktemp -d /tmp/ether-slurm-check.XXXXXX)
chmod 755 "$T"
pids=()
cleanup() {
  set +e
  for p in "${pids[@]}"; do
    kill "$p" 2>/dev/null
  done
  for p in "${pids[@]}"; do
    for _ in $(seq 50); do kill -0 "$p" 2>/dev/null || break; sleep 0.1; done
    kill -9 "$p" 2>/dev/null
  done
  if [ "${KEEP:-0}" = 1 ]; then say "kept $T"; else rm -rf "$T"; fi
}
trap cleanup EXIT

host=$(hostname -s)
mkdir -p "$T/munge" "$T/state" "$T/spool" "$T/log"
chown munge:munge "$T/munge"
key=/etc/munge/munge.key
if [ ! -s "$key" ]; then
  say "creating $key"
  mungekey --create --keyfile="$key" 2>/dev/null || create-munge-key -f
  chown munge:munge "$key"; chmod 600 "$key"
fi
runuser -u munge -- /usr/sbin/munged --socket="$T/munge/munge.sock" \
  --pid-file="$T/munge/munged.pid" --log-file="$T/munge/munged.log" \
  --seed-file="$T/munge/munged.seed" --key-file="$key"
for _ in $(seq 50); do [ -s "$T/munge/munged.pid" ] && break; sleep 0.1; done
pids+=("$(cat "$T/munge/munged.pid")")

export SLURM_CONF=$T/slurm.conf
cat >"$SLURM_CONF" <<EOF
ClusterName=ethercheck
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=16817
SlurmdPort=16818
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$T/munge/munge.sock
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
StateSaveLocation=$T/state
SlurmdSpoolDir=$T/spool
SlurmctldPidFile=$T/slurmctld.pid
SlurmdPidFile=$T/slurmd.pid
SlurmctldLogFile=$T/log/slurmctld.log
SlurmdLogFile=$T/log/slurmd.log
NodeName=$host NodeAddr=127.0.0.1 CPUs=2 State=UNKNOWN
PartitionName=check Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF

/usr/sbin/slurmctld -f "$SLURM_CONF"
for _ in $(seq 100); do [ -s "$T/slurmctld.pid" ] && break; sleep 0.1; done
pids+=("$(cat "$T/slurmctld.pid")")
/usr/sbin/slurmd -f "$SLURM_CONF"
for _ in $(seq 100); do [ -s "$T/slurmd.pid" ] && break; sleep 0.1; done
pids+=("$(cat "$T/slurmd.pid")")

state=""
for _ in $(seq 120); do
  state=$(sinfo -h -n "$host" -o %t 2>/dev/null || true)
  [ "$state" = idle ] && break
  sleep 0.5
done
if [ "$state" != idle ]; then
  say "node $host not idle (state '$state'); slurmctld log:"
  tail -20 "$T/log/slurmctld.log"; tail -20 "$T/log/slurmd.log"
  exit 1
fi
say "cluster up after $(($(date +%s) - start_time)) s: $(sinfo -h -o '%P %D %t %c')"

plan=(--agents r2d2 --preset repro --seeds 10,20 --config configs/smoke.toml
  --budget 480 --out "$T/sweep")
"$ETHER" sweep --slurm "${plan[@]}" --cpus 1 --time 00:10:00 | tee "$T/sweep.out"
script=$(awk '/^sbatch /{print $2}' "$T/sweep.out")
[ -n "$script" ] || { say "ether sweep --slurm printed no sbatch line"; exit 1; }
grep -q '^#SBATCH --array=0-1$' "$script" || { say "expected a two-task array"; exit 1; }
submitted=$(date +%s)
job=$(sbatch --parsable "$script")
say "submitted array job $job"
while squeue -h -j "$job" 2>/dev/null | grep -q .; do
  if [ $(($(date +%s) - submitted)) -gt 600 ]; then
    say "array job $job still queued or running after 600 s"; squeue -j "$job"; exit 1
  fi
  sleep 1
done
say "array job $job left the queue after $(($(date +%s) - submitted)) s"

ok=1
for seed in 10 20; do
  dir=$(ls -d "$T/sweep/r2d2-repro-s$seed"* | head -1)
  name=$(basename "$dir")
  step=$(tail -1 "$dir/metrics.jsonl" 2>/dev/null | sed -n 's/.*"step":\([0-9]*\).*/\1/p')
  say "$name: last metrics row at ${step:-none} observations (budget 480)"
  if [ "${step:-0}" -lt 480 ]; then
    ok=0; say "log of $name:"; cat "$T/sweep/logs/$name.log" || true
  fi
done
"$ETHER" sweep --dry-run "${plan[@]}" | tee "$T/dry.out"
[ "$(grep -c 'finished (' "$T/dry.out")" = 2 ] || ok=0
[ "$ok" = 1 ] || { say "FAILED"; exit 1; }
say "both runs finished after $(($(date +%s) - start_time)) s"

# A requeued task resumes its own folder: one longer run, requeued (as a
# preemption would) once it has a checkpoint.
if [ "${REQUEUE:-1}" = 1 ]; then
  plan2=(--agents r2d2 --preset repro --seeds 30 --config configs/smoke.toml
    --budget 4800 --out "$T/sweep2")
  "$ETHER" sweep --slurm "${plan2[@]}" --cpus 2 >"$T/sweep2.out"
  script2=$(awk '/^sbatch /{print $2}' "$T/sweep2.out")
  job=$(sbatch --parsable "$script2")
  dir=$(dirname "$(dirname "$script2")")/$(cut -f1 "$(dirname "$script2")/plan.tsv")
  submitted=$(date +%s)
  until [ -f "$dir/checkpoint/state.json" ]; do
    [ $(($(date +%s) - submitted)) -gt 300 ] && { say "no checkpoint in $dir after 300 s"; exit 1; }
    sleep 0.2
  done
  say "job $job has a checkpoint at $(tail -1 "$dir/metrics.jsonl" | sed -n 's/.*"step":\([0-9]*\).*/\1/p') observations; scontrol requeue $job"
  scontrol requeue "$job"
  # Slurm holds a requeued job back (BeginTime) for a while; start it now
  for _ in $(seq 100); do
    squeue -h -j "$job" -o %T 2>/dev/null | grep -q PENDING && break
    sleep 0.2
  done
  scontrol update JobId="$job" StartTime=now || true
  while squeue -h -j "$job" 2>/dev/null | grep -q .; do
    if [ $(($(date +%s) - submitted)) -gt 900 ]; then
      say "job $job still queued or running after 900 s"; squeue -j "$job"; exit 1
    fi
    sleep 1
  done
  log=$T/sweep2/logs/$(basename "$dir").log
  step=$(tail -1 "$dir/metrics.jsonl" | sed -n 's/.*"step":\([0-9]*\).*/\1/p')
  say "requeued job $job left the queue after $(($(date +%s) - submitted)) s at ${step:-none} observations (budget 4800); its log:"
  sed 's/^/  | /' "$log"
  grep -q '(restart 1)' "$log" && grep -q 'sweep: ether train --resume' "$log" && [ "${step:-0}" -ge 4800 ] \
    || { say "FAILED: the requeued task did not resume its folder to the budget"; exit 1; }
  [ ! -e "$dir.partial-1" ] || { say "FAILED: the requeued task moved its folder aside"; exit 1; }
fi
say "PASSED; total $(($(date +%s) - start_time)) s"
