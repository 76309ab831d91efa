#!/usr/bin/env bash
# One device call for issue 19's GPU figures, each benchmark under its own time limit:
#   bf16      the sampler in bfloat16 vs float32 at batch 256 / 1024 / 4096 (benchmarks/bf16.py)
#   eval      evaluation episodes/s (a) fixed, (b) lane refill, (c) refill + bf16 on the trained
#             square checkpoints of $WD (the sweep's test seeds, 1000 per checkpoint), which also
#             prints the bf16 gate (paired bf16 - float32 success with its 95% interval); random
#             weights with synthetic success when $WD has no trained policy
# Everything lands in $OUT/bench.tgz (JSON + logs) and $OUT/bench.md (the printed tables),
# rewritten after every benchmark so a call cut by its limit still brings back what finished.
#   bash benchmarks/device_bench.sh [parts...]   parts: bf16 eval (default: both)
#   limits: BENCH_LIMITS="bf16_s eval_s" (default "150 330")
set -u
parts=" ${*:-bf16 eval} "
read -r lim_bf16 lim_eval <<<"${BENCH_LIMITS:-150 330}"
wd=${WD:-workdir/square_full}
source benchmarks/device_site.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
d=workdir/bench
mkdir -p "$d" "$OUT"
save() {
  cp "$d/bench.md" "$OUT/"
  tar czf "$OUT/bench.tgz" -C workdir bench
}
bench() {  # name limit_s module args...
  local name=$1 limit=$2; shift 2
  echo "== $name: python3 -m benchmarks.$* (limit ${limit} s)" | tee -a "$d/bench.md"
  timeout "$limit" python3 -m benchmarks."$@" --out="$d/$name.json" 2>&1 | grep -v -i "warp" >"$d/$name.log"
  echo "rc=${PIPESTATUS[0]}" >>"$d/$name.log"
  grep -v -E '^flags:' "$d/$name.log" | tail -n 30 | tee -a "$d/bench.md"
  save
}
[[ $parts == *" bf16 "* ]] && bench bf16 "$lim_bf16" bf16 --repeats=3 --warmup=1
if [[ $parts == *" eval "* ]]; then
  if [ -f "$wd/policy/stage.json" ]; then
    bench evaluation_trained "$lim_eval" evaluation --workdir="$wd" --episodes=1000 --lanes=512 --chunk=1000 \
      --repeats=2 --warmup=1
  else
    bench evaluation_random "$lim_eval" evaluation --episodes=1024 --lanes=512 --chunk=1024 --repeats=2 --warmup=1
  fi
fi
ls -la "$OUT"
