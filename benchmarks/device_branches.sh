#!/usr/bin/env bash
# Branch episodes/s against the evaluation's on a GPU machine (benchmarks/branches.py).
#   bash benchmarks/device_branches.sh [benchmark flags...]                 # random weights, synthetic success
#   CONFIG=configs/square.py WD=workdir/square_full bash benchmarks/device_branches.sh [flags...]
# With CONFIG the config's policy stage is built (or taken) first (`experiments.sweep --until=policy`,
# about 100 s on an H100 for square's full preset) and the benchmark runs its branches.epoch.
# Writes $OUT/branches.json and $OUT/branches.md (the printed report).
set -u
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p "$OUT"
extra=()
if [ -n "${CONFIG:-}" ]; then
  wd=${WD:?set WD=<workdir> with CONFIG}
  python3 -m experiments.sweep --config="$CONFIG" --workdir="$wd" --until=policy >"$OUT/policy.log" 2>&1 \
    || { tail -n 5 "$OUT/policy.log"; exit 1; }
  extra=(--workdir="$wd")
fi
python3 -m benchmarks.branches "${extra[@]}" "$@" --out="$OUT/branches.json" 2>&1 | grep -v -i warp | tee "$OUT/branches.md"
