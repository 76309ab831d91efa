#!/usr/bin/env bash
# After a finished device_sweep.sh on the same machine (it reads the sweep's work directory, $WD,
# default workdir/square_full): is the GPU sweep reproducible, and
# what do deterministic kernels cost? Reruns the sweep's DP test episodes (DDPM only) in a fresh
# process twice: with --xla_gpu_deterministic_ops=true (the sweep's default; must equal the
# sweep's DP.npz) and with XLA's default kernels. One archive, repro.tgz, to $OUT (JSON + logs;
# $OUT: the folder the results are written to).
#   bash benchmarks/device_repro.sh [limit_s per run, default 120]
set -u
limit=${1:-120}
wd=${WD:-workdir/square_full}
source benchmarks/device_site.sh
mkdir -p workdir/repro "$OUT"
for det in true false; do
  echo "== deterministic=$det"
  timeout "$limit" python3 -m benchmarks.ddim --parts=success --workdir="$wd" --ddim_steps= \
    --deterministic=$det --out=workdir/repro/ddpm_det_$det.json 2>&1 | grep -v -i warp \
    | tee workdir/repro/ddpm_det_$det.log | grep -v -E '^flags:' | tail -n 20
done
tar czf "$OUT/repro.tgz" -C workdir repro
