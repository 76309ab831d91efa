"""Methods compared over several master seeds: per seed and pooled, from finished evaluations.

  python -m experiments.seeds_table --eval_dirs=workdir/fork_s0/evaluation,workdir/fork_s1/evaluation \
    --seeds=0,1 --methods=DP,PPGuide,PPGuide-truth --pairs=PPGuide-truth:DP,PPGuide-truth:PPGuide-truth-random-call

Prints (or writes to --out) the success of each method per seed and pooled, the paired differences
of each pair (per seed: each test seed one cluster; pooled: every run's seeds their own clusters,
``analysis.seeds``), the same for the share of route-A decisions where the evaluations stored the
route (the fork), and the held random controls' measured shifts against their guides'.
"""
from absl import flags

from ppguide_jax.analysis import seeds
from ppguide_jax.pipeline.errors import run_app

_DIRS = flags.DEFINE_list("eval_dirs", None, "The evaluation folder of each run (one per master seed).")
_SEEDS = flags.DEFINE_list("seeds", None, "The master seed of each run (labels, same order).")
_METHODS = flags.DEFINE_list("methods", None, "Methods of the success table.")
_PAIRS = flags.DEFINE_list("pairs", [], "method:base pairs of the paired differences.")
_OUT = flags.DEFINE_string("out", None, "Write the markdown here instead of printing it.")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too.")
flags.mark_flags_as_required(["eval_dirs", "seeds", "methods"])


def main(argv):
  del argv
  if len(_SEEDS.value) != len(_DIRS.value):
    raise ValueError(f"--seeds names {len(_SEEDS.value)} runs but --eval_dirs {len(_DIRS.value)}")
  pairs = [tuple(p.split(":")) for p in _PAIRS.value]
  bad = [p for p in pairs if len(p) != 2]
  if bad:
    raise ValueError(f"--pairs takes method:base, got {':'.join(bad[0])!r}")
  names = sorted(set(_METHODS.value) | {m for p in pairs for m in p})
  runs = [seeds.load_tests(d, names) for d in _DIRS.value]
  lines = (["Test success:", ""] + seeds.success_lines(runs, _METHODS.value, _SEEDS.value)
           + ["", "Paired differences, points (95% CI):", ""] + seeds.markdown(runs, pairs, _SEEDS.value))
  if seeds.has_outcome(runs, "route_a"):
    lines += (["", "Share of test episodes that took route A (the decision):", ""]
              + seeds.success_lines(runs, _METHODS.value, _SEEDS.value, "route_a")
              + ["", "Paired differences of the route-A share, points (95% CI):", ""]
              + seeds.markdown(runs, pairs, _SEEDS.value, "route_a")
              + ["", "Routes and the success on each, pooled over the runs (episodes in brackets):", ""]
              + seeds.route_lines(runs, _METHODS.value))
  lines += [""] + seeds.shift_lines(runs, _SEEDS.value)
  text = "\n".join(lines) + "\n"
  if _OUT.value:
    with open(_OUT.value, "w") as f:
      f.write(text)
  else:
    print(text, end="")


if __name__ == "__main__":
  run_app(main)
