#!/usr/bin/env bash
# Mutation testing of the math modules (cosmic-ray): each module against its fast test file.
#
#   bash tools/mutation.sh [NAME ...]     NAME from the table below; default: all of them
#
# Not part of the default test suite: one mutant is one run of its test file, so a module takes
# from minutes (stats, relabel) to an hour (sampler) on 2 CPU cores. Each module is mutated in a
# copy of the tracked tree under $MUTATION_DIR (default /tmp/ppguide_mutation), never in this
# checkout. Results: $MUTATION_DIR/<NAME>/session.sqlite, report.txt (cr-report, surviving mutants
# with their diffs) and score.txt; docs/testing.md has the measured scores.
#
# Environment: MUTATION_LOCK=PATH runs every test command under `flock PATH` (machines where JAX
# jobs take turns); MUTATION_TIMEOUT (s, default 900) is the limit of one test run, lock wait
# included. The operator set is the one-swap-per-operator subset below (the full cosmic-ray set
# replaces every `+` ten ways, mostly by bit operators that only crash).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${MUTATION_DIR:-/tmp/ppguide_mutation}"
TIMEOUT="${MUTATION_TIMEOUT:-900}"
LOCK="${MUTATION_LOCK:+flock $MUTATION_LOCK }"

# NAME|module|test command (from the tree's root)|line ranges to mutate ("" = the whole file)
MODULES=(
  "schedule|ppguide_jax/diffusion/schedule.py|tests/test_schedule.py|"
  "relabel|ppguide_jax/mil/relabel.py|tests/test_relabel.py|"
  "stats|ppguide_jax/analysis/stats.py|tests/test_stats_oracles.py tests/test_report.py|"
  "controls|ppguide_jax/guidance/controls.py|tests/test_fork.py -k random|"
  "steer|ppguide_jax/guidance/steer.py|tests/test_steer.py|"
  "sampler|ppguide_jax/diffusion/sampler.py|tests/test_sampler.py|"
  "ema|ppguide_jax/diffusion/train.py|tests/test_train.py -k ema|92-96,140-141"
  "mil_model|ppguide_jax/mil/model.py|tests/test_mil.py|"
  "branch_stats|ppguide_jax/analysis/branch_stats.py|tests/test_stats_oracles.py tests/test_report.py tests/test_branch.py::test_within_state_auc_perfect_reversed_random tests/test_branch.py::test_action_relevance_equal_vs_different_candidates tests/test_branch.py::test_action_relevance_null_share_and_global_test tests/test_branch.py::test_gradient_anatomy_hand_worked tests/test_branch.py::test_undecided_states_and_their_statistics|"
)

# Kept operators (every other cosmic-ray operator is filtered out before the run).
KEEP='ReplaceBinaryOperator_(Add_Sub|Sub_Add|Mul_Div|Div_Mul|Pow_Mul|FloorDiv_Mul|Mod_FloorDiv)'
KEEP+='|ReplaceComparisonOperator_(Lt_LtE|LtE_Lt|Gt_GtE|GtE_Gt|Lt_Gt|Gt_Lt|LtE_GtE|GtE_LtE|Eq_NotEq|NotEq_Eq|Is_IsNot|IsNot_Is)'
KEEP+='|ReplaceUnaryOperator_(USub_UAdd|Delete_Not)|ReplaceTrueWithFalse|ReplaceFalseWithTrue'
KEEP+='|ReplaceAndWithOr|ReplaceOrWithAnd|AddNot|ZeroIterationForLoop|ExceptionReplacer'
# Every numeric literal +-1 (about half of all mutants, mostly in constants the oracle tests pin):
# MUTATION_NUMBERS=1 adds them.
[ -z "${MUTATION_NUMBERS:-}" ] || KEEP+='|NumberReplacer'

# The score over the mutants that ran (the filtered ones are left out); each survivor's place.
SCORE='
import collections, json, sys
jobs = [json.loads(line) for line in sys.stdin]
ran = [(w, r) for w, r in jobs if r and r["worker_outcome"] != "skipped"]
out = collections.Counter(r["test_outcome"] if r["worker_outcome"] == "normal" else r["worker_outcome"] for _, r in ran)
pending = sum(1 for _, r in jobs if not r)
killed, survived = out["killed"] + out["timeout"], out["survived"]
print("mutants run: %d, killed: %d, survived: %d, outcomes: %s, pending: %d, score: %.1f%%"
      % (len(ran), killed, survived, dict(out), pending, 100.0 * killed / max(len(ran), 1)))
for w, r in ran:
  if r["test_outcome"] == "survived":
    m = w["mutations"][0]
    print("  survived: line %d %s in %s" % (m["start_pos"][0], m["operator_name"], m["definition_name"]))
'

run_one() {
  local name="$1" module="$2" tests="$3" lines="$4"
  local dir="$OUT/$name"
  rm -rf "$dir" && mkdir -p "$dir/tree"
  (cd "$ROOT" && git ls-files -z | xargs -0 cp --parents -t "$dir/tree")
  cat > "$dir/config.toml" <<TOML
[cosmic-ray]
module-path = "$module"
timeout = $TIMEOUT
excluded-modules = []
test-command = "${LOCK}python -m pytest -x -q -n 0 -p no:cacheprovider $tests"

[cosmic-ray.distributor]
name = "local"

[cosmic-ray.filters.operators-filter]
exclude-operators = ["core/(?!($KEEP)\$)"]
TOML
  if [ -n "$lines" ]; then
    # One TOML string per range: "82-86,130-131" -> ["82-86", "130-131"] (a single string with a
    # comma is no range, and the filter then skips every mutant).
    printf '\n[cosmic-ray.filters.line-filter.lines]\n"%s" = ["%s"]\n' "$module" "${lines//,/\", \"}" >> "$dir/config.toml"
  fi
  cd "$dir/tree"
  # The copy is the package on the path; the shared compilation cache lets unmutated code skip compiles.
  export PYTHONPATH="$dir/tree" JAX_COMPILATION_CACHE_DIR="$OUT/jax_cache" JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0.5
  # The unmutated tree must pass, else every mutant would count as killed.
  cosmic-ray baseline ../config.toml > ../baseline.txt 2>&1 || { echo "$name: the tests fail unmutated (../baseline.txt)"; return 1; }
  cosmic-ray init ../config.toml ../session.sqlite
  cr-filter-operators ../session.sqlite ../config.toml
  [ -z "$lines" ] || cr-filter-lines --config ../config.toml ../session.sqlite
  local start=$SECONDS
  cosmic-ray exec ../config.toml ../session.sqlite
  cr-report --show-pending ../session.sqlite > ../report.txt
  { echo "$name: $module against: $tests"; cosmic-ray dump ../session.sqlite | python -c "$SCORE"
    echo "wall: $((SECONDS - start)) s"; } > ../score.txt
  cat ../score.txt
  cd "$ROOT"
}

main() {
  local wanted=("$@") row name module tests lines
  for row in "${MODULES[@]}"; do
    IFS='|' read -r name module tests lines <<< "$row"
    if [ ${#wanted[@]} -eq 0 ] || [[ " ${wanted[*]} " == *" $name "* ]]; then
      run_one "$name" "$module" "$tests" "$lines"
    fi
  done
}

# One call read whole: bash reads a script as it runs, so an edit during a long run would be read.
main "$@"; exit
