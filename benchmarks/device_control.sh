#!/usr/bin/env bash
# On a GPU machine, in one command: a task's pipeline up to the guide classifiers (resumed when its
# work directory has them), then experiments.control, the dose-response of PPGuide against its
# random-direction control of the same size, every cell on the same test seeds. Each finished cell is
# saved, so running the script again on the same machine resumes after the last finished cell.
# control.md, control.json, outcomes.npz, success_vs_shift.png, stages.json and the logs to $OUT (the
# folder the results are written to).
#   bash benchmarks/device_control.sh <limit_s, default 540> [experiments.control flags...]
# CONFIG (default configs/square.py) and WD (default workdir/square_full) pick the task and folder.
# Under an outer time limit allow at least <limit_s> + 60 s (start-up and copying).
set -u
limit=${1:-540}; shift || true
wd=${WD:-workdir/square_full}; config=${CONFIG:-configs/square.py}
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
mkdir -p "$wd" "$OUT"
start=$(date +%s)
timeout --kill-after=20 "$limit" python3 -m experiments.sweep --config="$config" --workdir="$wd" --until=classifiers \
  >>"$wd/sweep.log" 2>&1
echo "sweep rc=$? after $(( $(date +%s) - start )) s"
tr '\r' '\n' <"$wd/sweep.log" | grep -v -E 'it/s\]|s/it\]|chunk/s\]|s/chunk\]|epoch/s\]|s/epoch\]|warp' >"$OUT/sweep.log"
grep -E '^\[|summary' "$OUT/sweep.log" | tail -n 12
left=$(( limit - ($(date +%s) - start) ))
if [ "$left" -gt 30 ]; then
  timeout --kill-after=20 "$left" python3 -m experiments.control --workdir="$wd" "$@" 2>&1 | tr '\r' '\n' \
    | grep -v -E 'warp' >>"$wd/control.log"
  echo "control rc=${PIPESTATUS[0]} after $(( $(date +%s) - start )) s"
fi
cp "$wd/control.log" "$OUT/" 2>/dev/null
grep -E '^\[control\]' "$wd/control.log" 2>/dev/null | tail -n 30
cp "$wd"/control/control.md "$wd"/control/control.json "$wd"/control/outcomes.npz "$wd"/control/success_vs_shift.png \
  "$OUT/" 2>/dev/null
python3 -m benchmarks.stages_json "$wd" "$OUT/stages.json"
ls -la "$OUT"
