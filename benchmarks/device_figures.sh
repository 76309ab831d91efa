#!/usr/bin/env bash
# One device call for the issue-6 figures not yet measured on the GPU: conv_impl (1c) and the
# policy in the loop at 256 and 4096 parallel episodes (3b, 5). Installs the carried wheels
# (.whl) into workdir_site/ once; every benchmark runs under its own time limit and writes its
# JSON and log to $OUT.   bash benchmarks/device_figures.sh
set -u
source benchmarks/device_site.sh
export JAX_COMPILATION_CACHE_DIR=$PWD/workdir_site/.jax_cache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
mkdir -p "$OUT"
bench() {  # name limit_s args...
  local name=$1 limit=$2; shift 2
  echo "== $name: python3 -m benchmarks.$* (limit ${limit} s)"
  timeout "$limit" python3 -m benchmarks."$@" --out="$OUT/$name.json" 2>&1 | grep -v -i "warp" | tee "$OUT/$name.log" \
    | grep -v -E '^flags:'
}
bench sampler_conv 150 sampler --parts=conv --repeats=3
bench rollout_policy_256 170 rollout --parts=policy --policy_batches=256 --repeats=3 --max_group_s=60
# 4096 episodes with 100-step episodes (13 policy calls): env steps/s does not
# depend on the horizon (fixed-length scan), and a 400-step batch would take ~90 s a call.
bench rollout_policy_4096 260 rollout --parts=policy --policy_batches=4096 --horizon=100 --repeats=3 --max_group_s=100
