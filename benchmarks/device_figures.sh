#!/usr/bin/env bash
# The GPU figures that need no trained policy, in one command: reproducibility and the
# cost of deterministic kernels (benchmarks/repro.py, one process per kernel choice), the policy
# in the loop at 256 parallel episodes (3b, 5) and conv_impl (1c), in that order of priority,
# each under its own time limit (the sum stays under 510 s). Everything lands in one archive,
# $OUT/figures.tgz (JSON + logs), plus $OUT/figures.md (the printed tables), both rewritten
# after every benchmark ($OUT: the folder the results are written to).
#   bash benchmarks/device_figures.sh [parts...]   parts: repro policy256 policy4096 conv
#   (default: repro policy256 conv; policy4096 only when named: 270 s)
set -u
parts=" ${*:-repro policy256 conv} "
for part in $parts; do
  case $part in repro|policy256|policy4096|conv) ;;
    *) echo "unknown part '$part' (expected repro, policy256, policy4096, conv)" >&2; exit 2;; esac
done
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
d=workdir/figures
mkdir -p "$d" "$OUT"
source benchmarks/device_bench_lib.sh  # bench, save
# Measured on one H100 on 2026-12-14 (results/benchmarks/h100_2026-12-14_figures/): deterministic
# kernels gave digest 1df7b25a6c1be682 in two processes; the default kernels' first call took
# more than ~50 s (longer than 80 s with start-up), and the policy at 256 episodes printed nothing
# in 100 s: hence the limits below (default kernels next to one more deterministic process).
if [[ $parts == *" repro "* ]]; then
  read -r lim_default lim_det <<<"${REPRO_LIMITS:-150 90}"  # e.g. REPRO_LIMITS="110 70" to fit what is left
  bench repro_default_1 "$lim_default" repro --deterministic=false
  bench repro_det_3 "$lim_det" repro --deterministic=true
  python3 -m benchmarks.repro --compare "$d"/repro_*.json 2>&1 | grep -v -i warp | tee -a "$d/figures.md"
  save
fi
[[ $parts == *" policy256 "* ]] && bench rollout_policy_256 180 rollout --parts=policy --policy_batches=256 --repeats=2 --max_group_s=40
# DP and PPGuide side by side at 4096 episodes of 100 steps (13 policy calls; PPGuide alone was
# measured on 2026-12-14: first call 60 s, 21 s per batch).
[[ $parts == *" policy4096 "* ]] && bench rollout_policy_4096 270 rollout --parts=policy --policy_batches=4096 \
  --horizon=100 --policy_variants=dp,ppguide --repeats=2 --max_group_s=100
# A 100 s limit printed nothing (start-up, 4 compiles, 2 warm-ups each): 220 s.
[[ $parts == *" conv "* ]] && bench sampler_conv 220 sampler --parts=conv --repeats=3
ls -la "$OUT"
