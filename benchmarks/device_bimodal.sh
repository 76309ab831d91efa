#!/usr/bin/env bash
# square_bimodal's GPU report in one resumable command: the full preset's pipeline up to the
# decision-state branches, the dose-response of PPGuide against its random-direction control, the
# ceiling (DP trained on mode-A demos only, `configs/square_bimodal.py:full,ceiling`), then Rerank and
# Value-rerank. Every step resumes from what its work directory already holds, so running the
# script again on the same machine goes on after the last finished stage or cell.
#   bash benchmarks/device_bimodal.sh <limit_s, default 540>
# PARTS (default "main ceiling rerank") picks the parts, in that order: main (pipeline to the
# branches, DP and PPGuide / random cells), ceiling (its pipeline to the classifiers and DP), rerank
# (DP, Rerank and Value-rerank N=8 on main's test seeds, so they pair with main's cells; runs main's
# pipeline first when it is not there; RERANK_W_FR, default none, adds PPGuide cells to its table).
# WD (default workdir/square_bimodal_full) is the main run's folder, $WD_ceiling the ceiling's;
# CONFIG (default configs/square_bimodal.py) another task's config for the main and rerank parts
# (e.g. CONFIG=configs/square.py WD=workdir/square_full PARTS=rerank: square's decision-state
# branches, DP, Rerank and Value-rerank). The branches are those of the config's branches.epoch
# (the full preset: the first evaluation checkpoint, epoch 500; the committed runs of 12-21 and
# 12-22 branched epoch 450, a rollouts checkpoint).
# Results: OUT (default $WD/out) gets main.tar.gz and ceiling.tar.gz (control.md, control.json,
# outcomes.npz, success_vs_shift.png, stages.json and the logs of each run). Under an outer time
# limit allow at least <limit_s> + 60 s.
set -u
limit=${1:-540}
wd=${WD:-workdir/square_bimodal_full}; ceil=${wd}_ceiling
OUT=${OUT:-$wd/out}
config=${CONFIG:-configs/square_bimodal.py}
dose=(--episodes=500 --sr_ratio=0.12 --z=2.0 --shift=)
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
mkdir -p "$wd" "$ceil" "$OUT"
start=$(date +%s)
left() { echo $(( limit - ($(date +%s) - start) )); }

step() {  # step <name> <work dir> <log> <command...>: runs when more than 30 s are left
  local name=$1 dir=$2 log=$3; shift 3
  local t; t=$(left)
  if [ "$t" -le 30 ]; then echo "$name: skipped ($t s left)"; return 1; fi
  timeout --kill-after=20 "$t" "$@" 2>&1 | tr '\r' '\n' | grep -v -E 'warp|it/s\]|s/it\]|chunk/s\]|s/chunk\]' \
    >>"$dir/$log"
  local rc=${PIPESTATUS[0]}
  echo "$name rc=$rc after $(( $(date +%s) - start )) s"
  grep -E '^\[' "$dir/$log" | tail -n 8
  [ "$rc" -eq 0 ] || tail -n 3 "$dir/$log"
  return "$rc"
}

parts=" ${PARTS:-main ceiling rerank} "
main_sweep() { step main-sweep "$wd" sweep.log python3 -m experiments.sweep --config="$config" --workdir="$wd" \
  --until=branches; }
[[ $parts == *" main "* ]] && main_sweep && step main-dose "$wd" control.log python3 -m experiments.control \
  --workdir="$wd" "${dose[@]}" --w_fr=0.03,0.1,0.25 --candidates=0
[[ $parts == *" ceiling "* ]] && step ceiling-sweep "$ceil" sweep.log python3 -m experiments.sweep --config="$config:full,ceiling" --workdir="$ceil" \
    --until=classifiers \
  && step ceiling-dp "$ceil" control.log python3 -m experiments.control --workdir="$ceil" "${dose[@]}" --w_fr= \
       --candidates=0
[[ $parts == *" rerank "* ]] && main_sweep && step main-rerank "$wd" control.log python3 -m experiments.control --workdir="$wd" \
    "${dose[@]}" --w_fr="${RERANK_W_FR-}" --candidates=8

for run in main ceiling; do
  dir=$wd; [ "$run" = ceiling ] && dir=$ceil
  python3 -m benchmarks.stages_json "$dir" "$dir/stages.json"
  (cd "$dir" && tar czf - sweep.log control.log stages.json control/control.md control/control.json \
    control/outcomes.npz control/success_vs_shift.png branches/diagnostics.json branches/stage.json \
    branches/branches.npz 2>/dev/null) >"$OUT/$run.tar.gz"
done
ls -la "$OUT"
