#!/usr/bin/env bash
# The bf16 and evaluation-throughput GPU figures in one command, each benchmark under its own
# time limit ($OUT: the folder the results are written to):
#   gate      DP with a bf16 U-Net against the sweep's float32 DP outcomes on its test seeds
#             (benchmarks/bf16_gate.py; needs the sweep in $WD trained, and its DP evaluated)
#   bf16      the sampler in bfloat16 vs float32 at batch 256 / 1024 / 4096 (benchmarks/bf16.py)
#   eval      evaluation episodes/s (a) fixed, (b) lane refill, (c) refill + bf16, random weights
#             with synthetic success, square's horizon 200, 1024 episodes on 512 lanes
# Everything lands in $OUT/bench.tgz (JSON + logs) and $OUT/bench.md (the printed tables),
# rewritten after every benchmark so a run cut off by an outer time limit keeps what finished.
#   bash benchmarks/device_bench.sh [parts...]   parts: gate bf16 eval (default: all three)
#   limits: BENCH_LIMITS="gate_s bf16_s eval_s" (default "150 240 260"; on an H100 each bf16 batch
#   size takes about 40 s of compiles, float32 and bfloat16 once each, before its rounds)
#   BF16_BATCHES: the bf16 part's batch sizes (default 256,1024,4096)
set -u
parts=" ${*:-gate bf16 eval} "
read -r lim_gate lim_bf16 lim_eval <<<"${BENCH_LIMITS:-150 240 260}"
wd=${WD:-workdir/square_full}
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
d=workdir/bench
mkdir -p "$d" "$OUT"
source benchmarks/device_bench_lib.sh  # bench, save
[[ $parts == *" gate "* ]] && bench bf16_gate "$lim_gate" bf16_gate --workdir="$wd"
[[ $parts == *" bf16 "* ]] && bench bf16 "$lim_bf16" bf16 --repeats=3 --warmup=1 --batches="${BF16_BATCHES:-256,1024,4096}"
[[ $parts == *" eval "* ]] && bench evaluation "$lim_eval" evaluation --episodes=1024 --lanes=512 --chunk=1024 \
  --horizon=200 --repeats=2 --warmup=1
ls -la "$OUT"
