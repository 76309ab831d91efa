#!/usr/bin/env bash
# One stint of one sweep of the tables (configs/table.py) on a GPU machine: the task's sweep with
# the table's settings, under a time limit, resumable on a fresh machine of the same card.
#   SWEEP=<task>[:II] [RESTORE=<dir>] bash benchmarks/device_table.sh <limit_s>
# The sweep's command line comes from the table config (`experiments.table --print_sweep`), so the
# work directory (workdir/table/<task>_<preset>/, or under $TABLE_WD) is the one
# `experiments.table --assemble_only` reads. Running and packing are benchmarks/device_sweep.sh's:
# $OUT/sweep.tgz holds the report (or a partial one), every stage's stage.json, the evaluation's
# finished per-method files and chunks, and digests.json. To go on in a later stint on a fresh
# machine, unpack it (e.g. into results/table/<card>_<date>/<task>_<preset>/) and pass that folder
# as RESTORE: the stages before the evaluation are rebuilt (deterministic kernels: the same
# files on the same card), checked against digests.json, and only then are the evaluation's files
# put back. Allow <limit_s> + 90 s under an outer time limit.
set -u
limit=${1:-480}
sweep=${SWEEP:?set SWEEP=<task> (Table I) or <task>:II (Table II)}
parent=${TABLE_WD:-workdir/table}
source benchmarks/device_site.sh
mapfile -t argv < <(python3 -m experiments.table --config=configs/table.py --workdir="$parent" \
  --print_sweep="$sweep" 2>/dev/null | grep -v "^Failed to import")
[ "${#argv[@]}" -ge 4 ] || { echo "device_table: no sweep $sweep in configs/table.py"; exit 1; }
# argv: -m experiments.sweep --config=<path>:<preset> --workdir=<dir> <the table's overrides...>
CONFIG=${argv[2]#--config=} WD=${argv[3]#--workdir=} bash benchmarks/device_sweep.sh "$limit" "${argv[@]:4}"
