#!/usr/bin/env bash
# Sample running `ether train` processes once a minute, for side-by-side cost
# measurements (docs/experiments/ether-cost-2026-12-24.md): per run, the
# process's CPU seconds (utime + stime), the observations of the run log's
# last progress line, the load average and summary.json's counters, one JSON
# line each into OUT (default cost-samples.jsonl).
#   tools/cost-sampler.sh RUNS_DIR NAME [NAME ...]
# expects RUNS_DIR/NAME.pid (the process id), RUNS_DIR/NAME.log* (its output)
# and RUNS_DIR/NAME/summary.json. Stop it with Ctrl-C.
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: $0 RUNS_DIR NAME [NAME ...]" >&2; exit 2; }
dir=$1; shift
out=${OUT:-cost-samples.jsonl}
tck=$(getconf CLK_TCK)
while true; do
  for r in "$@"; do
    pid=$(cat "$dir/$r.pid" 2>/dev/null || true)
    [ -n "$pid" ] && [ -d "/proc/$pid" ] || continue
    cpu=$(awk -v t="$tck" '{print ($14 + $15) / t}' "/proc/$pid/stat")
    log=$(ls -t "$dir/$r".log* | head -n 1)
    obs=$(grep -o '^obs [0-9]*' "$log" | tail -n 1 | cut -d' ' -f2 || true)
    sm=$(python3 -c "import json,sys; s=json.load(open(sys.argv[1])); print(json.dumps({'obs': s['observations'], 'updates': s['updates'], 'wall': s['wall_seconds']}))" "$dir/$r/summary.json" 2>/dev/null || echo null)
    echo "{\"t\":$(date +%s),\"run\":\"$r\",\"cpu_s\":$cpu,\"log_obs\":${obs:-0},\"load1\":$(cut -d' ' -f1 /proc/loadavg),\"summary\":$sm}"
  done >> "$out"
  sleep 60
done
