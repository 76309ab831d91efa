"""Would more decision data help: the guides' held-out within-state AUC against the number of states.

  python -m experiments.learning_curve --workdir=workdir/square_bimodal_full [--sizes=100,300,1000,2000]

Reads a finished branches stage (``branches.npz``: states, candidates, continuation outcomes, the
episode of each state), splits its episodes into training, validation and test episodes, and for
each --sizes (training states, whole episodes) trains the action-value guide (early-stopped on the
validation states) and the branch-label classifier as the sweep's stages train them, scoring both
on the test states (``ppguide_jax.pipeline.learning_curve``). Sizes above the training states
available are capped. Writes <workdir>/learning_curve/curve.json and curve.md.
"""
from __future__ import annotations

import json
import os

import jax
from absl import flags, logging

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.pipeline import api
from ppguide_jax.pipeline.errors import run_app

_WORKDIR = flags.DEFINE_string("workdir", None, "A sweep's work directory with the branches stage done.")
_SIZES = flags.DEFINE_list("sizes", ["100", "300", "1000", "2000"], "Training sizes, in states.")
_GUIDES = flags.DEFINE_list("guides", ["value", "branch labels"], "Which guides' curves.")
_SEED = flags.DEFINE_integer("seed", 0, "Split, training order and training seeds.")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too.")


def markdown(curve: dict, task: str) -> str:
  sp = curve["split"]
  rows = [f"| {r['guide']} | {r['states']} ({r['episodes']}) | {r['auc']:.3f} | [{r['lo']:.3f}, {r['hi']:.3f}] | "
          f"{r.get('steps', '-')} |" for r in curve["rows"]]
  return "\n".join([
      f"# Learning curve of the guides on `{task}`'s branch outcomes", "",
      f"Episodes split once: {sp['train']['states']} training states ({sp['train']['episodes']} episodes), "
      f"{sp['val']['states']} validation ({sp['val']['episodes']}), {sp['test']['states']} test "
      f"({sp['test']['episodes']}); no episode in two parts. AUC: pooled within-state AUC on the test states "
      "(0.5: chance), bootstrap 95% interval over states; steps: the action-value guide's Adam steps chosen "
      "on the validation states.", "",
      "| guide | training states (episodes) | AUC | 95% CI | steps |", "| --- | --- | --- | --- | --- |"] + rows) + "\n"


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  root = os.path.abspath(_WORKDIR.value)
  cfg, wd = api.open_workdir(root)
  api.require_stages(wd, root, ("branches",), hint="run experiments.sweep with it enabled first")
  unknown = sorted(set(_GUIDES.value) - {"value", "branch labels"})
  if unknown:
    raise ValueError(f"--guides: {unknown[0]!r} unknown; choose from 'value', 'branch labels'")
  a = checkpoint.load_arrays(os.path.join(wd.done_dir("branches"), "branches.npz"))
  policy = DiffusionPolicy(api.policy_config(cfg, api.make_task_env(cfg)))
  curve = api.learning_curve(api.curve_setup(cfg, policy), a, [int(s) for s in _SIZES.value],
                             jax.random.fold_in(api.stage_key(cfg, "guide_auc"), 1000 + _SEED.value),
                             guides=tuple(_GUIDES.value))
  out = os.path.join(root, "learning_curve")
  os.makedirs(out, exist_ok=True)
  checkpoint.save_text(os.path.join(out, "curve.json"), json.dumps(dict(curve, seed=_SEED.value), indent=1))
  text = markdown(curve, cfg.task)
  checkpoint.save_text(os.path.join(out, "curve.md"), text)
  print(text, end="")


if __name__ == "__main__":
  flags.mark_flags_as_required(["workdir"])
  run_app(main)
