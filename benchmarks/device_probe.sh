#!/usr/bin/env bash
# On a GPU machine, in one command: the full-preset square pipeline up to the guide classifiers, then
# experiments.probe_guidance (how far PPGuide moves the chunks, the classifier's P(FR) before and
# after, and success at larger w_fr on the sweep's 200 test seeds). probe.md, probe.json,
# stages.json and the log to $OUT (the folder the results are written to).
#   bash benchmarks/device_probe.sh [sweep limit_s, default 330] [probe limit_s, default 220] [probe flags...]
# SWEEP_FLAGS (env) go to both commands, e.g. SWEEP_FLAGS=--config.deterministic=false (faster).
set -u
sweep_limit=${1:-330}; probe_limit=${2:-220}; shift 2 || shift $#
wd=${WD:-workdir/square_full}
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
mkdir -p "$wd" "$OUT"
start=$(date +%s)
timeout "$sweep_limit" python3 -m experiments.sweep --config=configs/square.py --workdir="$wd" --until=classifiers ${SWEEP_FLAGS:-} \
  >>"$wd/sweep.log" 2>&1
echo "sweep rc=$? after $(( $(date +%s) - start )) s"
tr '\r' '\n' <"$wd/sweep.log" | grep -v -E 'it/s\]|s/it\]|chunk/s\]|s/chunk\]|epoch/s\]|s/epoch\]|warp' >"$OUT/sweep.log"
grep -E '^\[|summary|^  ' "$OUT/sweep.log" | tail -n 20
start=$(date +%s)
timeout "$probe_limit" python3 -m experiments.probe_guidance --config=configs/square.py --workdir="$wd" \
  --success_episodes=200 ${SWEEP_FLAGS:-} "$@" 2>&1 | tr '\r' '\n' | grep -v -E 'chunk/s\]|s/chunk\]|warp' | tee "$OUT/probe.log" | tail -n 40
echo "probe rc=${PIPESTATUS[0]} after $(( $(date +%s) - start )) s"
cp "$wd"/probe/probe.* "$OUT/" 2>/dev/null
python3 -m benchmarks.stages_json "$wd" "$OUT/stages.json"
ls -la "$OUT"
