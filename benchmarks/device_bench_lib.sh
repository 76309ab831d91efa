#!/usr/bin/env bash
# Sourced by the GPU scripts that run several benchmarks in one command (device_figures.sh,
# device_bench.sh). With $d a folder under workdir/ (its name N): `bench name limit_s module args...`
# runs `python3 -m benchmarks.<module> args --out=$d/<name>.json` under `timeout limit_s`, keeps its
# log, appends the tail to $d/N.md and calls `save`, which writes $d/N.md and N.tgz (the whole
# folder) to $OUT (the folder the results are written to) after every benchmark, so a run cut off
# by an outer time limit keeps what finished.
bench() {  # name limit_s module args...
  local name=$1 limit=$2 md="$d/$(basename "$d").md"; shift 2
  echo "== $name: python3 -m benchmarks.$* (limit ${limit} s)" | tee -a "$md"
  timeout "$limit" python3 -m benchmarks."$@" --out="$d/$name.json" 2>&1 | grep -v -i "warp" >"$d/$name.log"
  echo "rc=${PIPESTATUS[0]}" >>"$d/$name.log"
  grep -v -E '^flags:' "$d/$name.log" | tail -n 30 | tee -a "$md"
  save
}
save() {
  local n
  n=$(basename "$d")
  cp "$d/$n.md" "$OUT/"
  tar czf "$OUT/$n.tgz" -C "$(dirname "$d")" "$n"
}
