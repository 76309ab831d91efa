#!/usr/bin/env bash
# The full square sweep on a GPU machine: installs the wheels of .whl/ once into workdir_site/
# (git-ignored, reused by later commands on the same machine), runs or resumes the sweep under a
# time limit, and copies the small results to $OUT (the folder the results are written to). A run
# cut by the limit is resumed by running the script again on the same machine (the pipeline
# resumes from the finished stages in its work directory, $WD, default workdir/square_full).
#   bash benchmarks/device_sweep.sh <limit_s> [extra sweep flags...]
# The sweep gets SIGTERM at <limit_s> and SIGKILL 30 s later; packing takes about 20 s more, so
# under an outer time limit (e.g. a batch scheduler's) allow at least <limit_s> + 90 s (an H100
# sweep took 41 s to stop after SIGTERM; a run killed before the packing leaves nothing in $OUT).
# RESTORE=<dir> (another machine, e.g. RESTORE=results/square/h100_2026-12-17/workdir_files):
# rebuild the stages up to `branches`, check them against <dir>/digests.json and, if they match,
# resume the evaluation from <dir>/evaluation.partial (benchmarks/restore_eval.py). When <dir> holds
# the branches stage whole (branches/stage.json and its files), the rebuild stops at classifiers
# and the branches stage is taken from <dir> after its files and the rebuilt stages check out; when
# it holds a branches stage cut short (branches.partial/: fingerprint and chunks/), the rebuild stops
# at classifiers too and the stage resumes after its last returned batch.
set -u
limit=${1:-540}; shift || true
wd=${WD:-workdir/square_full}
config=${CONFIG:-configs/square.py}  # e.g. CONFIG=configs/square.py:hetero WD=workdir/square_hetero
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
mkdir -p "$wd"
start=$(date +%s)
if [ -n "${RESTORE:-}" ] && [ ! -d "$wd/evaluation" ] && [ ! -d "$wd/evaluation.partial" ]; then
  until=branches
  [ -f "$RESTORE/branches/stage.json" ] || [ -f "$RESTORE/branches.partial/fingerprint" ] && until=classifiers
  timeout --kill-after=30 "$limit" python3 -m experiments.sweep --config="$config" --workdir="$wd" "$@" \
    --until=$until >>"$wd/sweep.log" 2>&1 && python3 -m benchmarks.restore_eval restore --workdir="$wd" --source="$RESTORE"
fi
left=$(( limit - ($(date +%s) - start) )); [ "$left" -gt 10 ] || left=10
timeout --kill-after=30 "$left" python3 -m experiments.sweep --config="$config" --workdir="$wd" "$@" \
  >>"$wd/sweep.log" 2>&1
echo "sweep rc=$? after $(( $(date +%s) - start )) s"
tr '\r' '\n' <"$wd/sweep.log" | grep -v -E '^\s*$|it/s\]|s/it\]|chunk/s\]|s/chunk\]' | tail -n 60
# A sweep cut by the limit: a report from the finished stages and methods (the real one comes when
# a later run finishes the evaluation).
[ -f "$wd/report/report.md" ] || python3 -m experiments.sweep --config="$config" --workdir="$wd" "$@" \
  --partial_report 2>&1 | tail -n 3
mkdir -p "$OUT"
tr '\r' '\n' <"$wd/sweep.log" | grep -v -E 'it/s\]|s/it\]|chunk/s\]|s/chunk\]' >"$OUT/sweep.log"
python3 -m benchmarks.stages_json "$wd" "$OUT/stages.json"
python3 -m benchmarks.sweep --workdir="$wd" --out="$OUT/sweep_figure.json" 2>&1 | grep -v -i warp  # figure 4's table
# The small results in one archive: the report, every stage's stage.json, the evaluation's
# per-method files (another machine resumes from them with RESTORE) and the branches stage's
# outcomes and diagnostics, and digests.json (below).
pack=$(mktemp -d)/sweep
mkdir -p "$pack"
[ -d "$wd/report" ] && cp -r "$wd/report" "$pack/"
[ -d "$wd/report" ] || { [ -d "$wd/report_partial" ] && cp -r "$wd/report_partial" "$pack/"; }
for d in "$wd"/*/ "$wd"/*.partial/; do
  [ -d "$d" ] || continue
  n=$(basename "$d")
  case "$n" in policy*|demos*|rollouts*|.jax_cache) continue ;; esac
  mkdir -p "$pack/$n"
  find "$d" -maxdepth 1 -type f \( -name '*.json' -o -name '*.npz' -o -name '*.msgpack' -o -name 'fingerprint' \) \
    -size -8M -exec cp {} "$pack/$n/" \;
done
# A branches stage cut short: its finished batches too (a fresh machine resumes after the last).
if [ -d "$wd/branches.partial/chunks" ]; then
  mkdir -p "$pack/branches.partial/chunks" && cp "$wd"/branches.partial/chunks/*.npz "$pack/branches.partial/chunks/" 2>/dev/null
fi
for n in demos policy rollouts; do
  [ -f "$wd/$n/stage.json" ] && mkdir -p "$pack/$n" && cp "$wd/$n/stage.json" "$pack/$n/"
done
cp "$wd/config.json" "$pack/" 2>/dev/null
# The content digests of the stages the evaluation reads: a later RESTORE=<this pack, unpacked>
# checks a fresh machine's rebuilt stages against them before it takes the evaluation's files.
python3 -m benchmarks.restore_eval digest --workdir="$wd" --out="$pack/digests.json" 2>&1 | grep -v -i warp
tar czf "$OUT/sweep.tgz" -C "$(dirname "$pack")" sweep
ls -la "$OUT"
