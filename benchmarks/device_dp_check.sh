#!/usr/bin/env bash
# DP in range, task by task, on a GPU machine: each task's full preset up to the rollouts, with the
# rollouts stage run on the rollout epochs and the evaluation epochs (500, 550), 100 episodes each,
# so the evaluation checkpoints' DP success is measured before a table run spends its time on them.
# The demos and policy stages are the full preset's own (same fingerprints); the branches stage is
# off (it would make the rollouts record every call's state).
#   TASKS="stack_d1 coffee_d2" bash benchmarks/device_dp_check.sh <limit_s> [<per-task limit_s> [sweep flags...]]
# Extra sweep flags try a preset change before it is written into configs/<task>.py, e.g.
#   TASKS=stack_d1 CHECK_WD=workdir/dp_check_400 bash benchmarks/device_dp_check.sh 480 480 \
#     --config.demos.num_episodes=400
# (use another CHECK_WD for each change: a work directory holds one config's stages).
# Work directories: $CHECK_WD/<task>/ (default workdir/dp_check); a task cut by its limit resumes
# when the script runs again on the same machine (the policy resumes from its last 50 epochs).
# Writes $OUT/dp_check.md (the table of benchmarks/dp_check.py), $OUT/dp_check.json and
# $OUT/dp_check.log after every task. Allow <limit_s> + 90 s under an outer time limit.
set -u
limit=${1:-500}; per_task=${2:-$limit}; shift 2 2>/dev/null || shift $#
tasks=${TASKS:-"stack_d1 coffee_d2 stack_three_d1 mug_cleanup_d1 coffee_prep_d1 kitchen_d1 transport"}
wd=${CHECK_WD:-workdir/dp_check}
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
export JAX_COMPILATION_CACHE_DIR=$PWD/workdir/jax_cache
mkdir -p "$wd" "$OUT"
start=$(date +%s)
for t in $tasks; do
  left=$(( limit - ($(date +%s) - start) ))
  [ "$left" -gt 30 ] || { echo "[dp_check] no time left for $t"; break; }
  [ "$left" -lt "$per_task" ] || left=$per_task
  t0=$(date +%s)
  timeout --kill-after=20 "$left" python3 -m experiments.sweep --config="configs/$t.py" --workdir="$wd/$t" \
    --until=rollouts --config.branches.enabled=False "--config.eval.methods=('DP','PPGuide')" \
    "--config.rollouts.epochs=(250,300,350,400,450,500,550)" "$@" >>"$wd/$t.log" 2>&1
  echo "[dp_check] $t rc=$? in $(( $(date +%s) - t0 )) s"
  tr '\r' '\n' <"$wd/$t.log" | grep -v -E '^\s*$|it/s\]|s/it\]|episode/s\]|s/episode\]' | tail -n 4
  python3 -m benchmarks.dp_check "$wd" --out="$OUT/dp_check.json" >"$OUT/dp_check.md"
  for f in "$wd"/*.log; do echo "== $f"; tr '\r' '\n' <"$f" | grep -v -E '^\s*$|it/s\]|s/it\]'; done >"$OUT/dp_check.log"
done
cat "$OUT/dp_check.md"
echo "[dp_check] done after $(( $(date +%s) - start )) s"
