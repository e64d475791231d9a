#!/usr/bin/env bash
# Copy a run folder's small files into results/runs/<name>/ (never the
# checkpoint, replay or TensorBoard file), then regenerate results/README.md
# with `ether report` over every collected run.
#   tools/collect-run.sh RUN_DIR [RUN_DIR ...]
# ETHER=path picks the binary (default target/release/ether). metrics.jsonl
# over 5 MB is stored gzipped (metrics.jsonl.gz), which `ether report` reads
# where the plain file is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
ETHER=${ETHER:-target/release/ether}
[ $# -gt 0 ] || { echo "usage: $0 RUN_DIR [RUN_DIR ...]" >&2; exit 2; }
for run in "$@"; do
  [ -f "$run/config.toml" ] || { echo "collect-run: $run has no config.toml: not a run folder" >&2; exit 1; }
  name=$(basename "$run")
  dst=results/runs/$name
  mkdir -p "$dst"
  for f in config.toml summary.json kernels.json timing.jsonl learning_curve.svg learning_curve.png; do
    [ -f "$run/$f" ] && cp "$run/$f" "$dst/"
  done
  for f in "$run"/eval-*.json; do [ -f "$f" ] && cp "$f" "$dst/"; done
  size=$(stat -c %s "$run/metrics.jsonl" 2>/dev/null || echo 0)
  if [ "$size" -gt 5000000 ]; then
    gzip -c "$run/metrics.jsonl" > "$dst/metrics.jsonl.gz"
    echo "collect-run: $name: metrics.jsonl is $size bytes, stored gzipped" >&2
  else
    cp "$run/metrics.jsonl" "$dst/"
  fi
  echo "collect-run: $run -> $dst"
done
"$ETHER" report results/runs/* --out results/
