"""Does each guide rank the policy's own candidates at decision states none of them trained on.

  python -m experiments.guide_auc --workdir=workdir/fork_smoke [--epoch=125] [--states=200] [--calls=0]

Reads a finished sweep's work directory (stages up to classifiers; the truth, branch_labels and
branches stages' guides too where they ran), rolls out fresh episodes of checkpoint --epoch (default:
the first evaluation checkpoint that is not a rollouts checkpoint, so no guide trained on its
episodes), and from --states of their states (at the call indices --calls, default the config's
``branches.calls`` or its positions) runs the branches stage's N candidates x R continuations.
Each guide (every z classifier, the ground-truth guide, the branch-label guide, the action-value
guide) scores the candidates; its pooled within-state AUC against their continuation success, with
a bootstrap 95% interval over states, sits beside a random scorer's (0.5 in expectation).
Writes <workdir>/guide_auc/guide_auc.json and guide_auc.md (atomically).
"""
from __future__ import annotations

import json
import os

import jax
from absl import flags, logging

from ppguide_jax import checkpoint, runtime
from ppguide_jax.diffusion.policy import DiffusionPolicy
from ppguide_jax.pipeline import api
from ppguide_jax.pipeline.errors import run_app

_WORKDIR = flags.DEFINE_string("workdir", None, "A sweep's work directory (stages up to classifiers done).")
_EPOCH = flags.DEFINE_integer("epoch", None, "The checkpoint whose fresh episodes are branched.")
_STATES = flags.DEFINE_integer("states", 0, "States to branch (0: config.branches.num_states).")
_CALLS = flags.DEFINE_list("calls", None, "Call indices of the states (default: config.branches.calls, else "
                           "its positions).")
_SEED = flags.DEFINE_integer("seed", 0, "Which fresh episodes (a stream of their own, apart from every stage's).")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too.")


def fresh_epoch(cfg) -> int:
  """The first evaluation checkpoint that no rollout of the guides' training data came from."""
  rolled = {int(e) for e in cfg.rollouts.epochs}
  for e in cfg.eval.epochs:
    if int(e) not in rolled:
      return int(e)
  raise ValueError(f"every evaluation epoch {tuple(cfg.eval.epochs)} is a rollouts checkpoint; pass --epoch")


def markdown(result: dict, task: str) -> str:
  rows = [f"| {label} | {a['auc']:.3f} | [{a['lo']:.3f}, {a['hi']:.3f}] | {a['states']} | {a['pairs']} |"
          for label, a in result["auc"].items()]
  return "\n".join([
      f"# Within-state AUC of every guide at fresh states of `{task}`", "",
      f"{result['states']} states (calls {result['calls']}) of fresh episodes of checkpoint {result['epoch']}, "
      f"no guide trained on them; {result['undecided_states']} of them undecided (their outcome varies over the "
      "candidates and continuations; only those have pairs). "
      f"Base success of the branches {100 * result['base_success']:.1f}%. AUC: probability that the guide scores "
      "the better of two candidates of one state higher (pairs with different continuation success; 0.5: "
      "chance), bootstrap 95% interval over states.", "",
      "| guide | AUC | 95% CI | states with a pair | pairs |", "| --- | --- | --- | --- | --- |"] + rows) + "\n"


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:
    logging.set_verbosity(logging.WARNING)
  root = os.path.abspath(_WORKDIR.value)
  cfg, wd = api.open_workdir(root)
  if cfg.deterministic:
    runtime.request_deterministic_gpu()
  api.require_stages(wd, root, ("policy", "rollouts", "classifiers"))
  epoch = _EPOCH.value if _EPOCH.value is not None else fresh_epoch(cfg)
  calls = tuple(int(c) for c in _CALLS.value) if _CALLS.value is not None else tuple(cfg.branches.calls)
  env = api.make_task_env(cfg)
  policy = DiffusionPolicy(api.policy_config(cfg, env))
  key = jax.random.fold_in(api.stage_key(cfg, "guide_auc"), _SEED.value)
  result = api.fresh_state_aucs(cfg, env, policy, wd.done_dir("rollouts"), wd.done_dir("policy"),
                                api.trained_guides(cfg, policy, wd), epoch=epoch,
                                num_states=_STATES.value or int(cfg.branches.num_states), calls=calls, key=key)
  out = os.path.join(root, "guide_auc")
  os.makedirs(out, exist_ok=True)
  checkpoint.save_text(os.path.join(out, "guide_auc.json"), json.dumps(dict(result, seed=_SEED.value), indent=1))
  text = markdown(result, cfg.task)
  checkpoint.save_text(os.path.join(out, "guide_auc.md"), text)
  print(text, end="")


if __name__ == "__main__":
  flags.mark_flags_as_required(["workdir"])
  run_app(main)
