"""How much could choosing among the policy's own chunks help? The headroom of a branches stage.

  python -m experiments.headroom
  python -m experiments.headroom --branches_npz=workdir/square_full/branches/branches.npz

Reads a branches stage's branches.npz (`success`: (S, N, R), each of N candidate chunks at S states
under R continuation seeds; `position`: (S,), each state's position in its episode; default: the
full-preset H100 run of 2026-12-17, results/square/h100_2026-12-17/workdir_files/) and prints
`ppguide_jax.analysis.branch_stats.selection_headroom` of it:
- a variance decomposition of the branch outcome: between states, between the candidates of a
  state, and continuation noise, with the between-candidate variance that noise alone gives;
- a split-half oracle: pick each state's best candidate on half of the continuation seeds and score
  it on the other half (averaged over the splits), with its bootstrap 95% interval over states: a
  lower bound of what a perfect ranker of N policy samples adds per decision (its picks rest on
  half the seeds), beside the same oracle picking and scoring on all seeds, an upper bound;
- `branch_stats.action_relevance`: the share of states whose candidates differ (within-state
  permutation test at 5%) against the share the same outcomes give after a within-state shuffle
  (no action effect), and one permutation test over all states;
and, per position, the share of states whose outcomes are not all the same. Writes nothing.
"""
import os

import jax
import numpy as np
from absl import flags

from ppguide_jax.analysis import branch_stats
from ppguide_jax.pipeline.errors import run_app

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_BRANCHES = os.path.join(_REPO, "results", "square", "h100_2026-12-17", "workdir_files", "branches",
                                "branches.npz")
_BRANCHES = flags.DEFINE_string("branches_npz", DEFAULT_BRANCHES, "A branches stage's branches.npz.")
flags.DEFINE_bool("traceback", False, "On an error, print the traceback too.")


def _variance_lines(s: np.ndarray, h) -> list[str]:
  S, N, R = s.shape
  lines = [f"{S} states x {N} candidates x {R} continuations; branch success {s.mean():.3f}",
           f"variance of the outcome {h.var_total:.4f}: between states {h.var_states:.4f} "
           f"({h.var_states / h.var_total:.0%}), between candidates {h.var_candidates:.4f}, "
           f"continuation noise {h.var_noise:.4f}",
           f"between-candidate variance from continuation noise alone (no effect of the action): "
           f"{h.var_candidates_null:.4f}",
           f"split-half oracle (lower bound): {100 * h.gain:+.1f} points over the mean candidate "
           f"[95% CI {100 * h.lo:+.1f}, {100 * h.hi:+.1f}]; same seeds (upper bound): {100 * h.gain_same_seeds:+.1f}"]
  flat = s.reshape(S, -1)
  undecided = flat.min(1) != flat.max(1)
  if undecided.any():
    hu = branch_stats.selection_headroom(s[undecided], jax.random.key(0))
    lines.append(f"  on the {undecided.sum()} states whose outcomes are not all equal: split-half "
                 f"{100 * hu.gain:+.1f}, same seeds {100 * hu.gain_same_seeds:+.1f} points")
  return lines


def _relevance_line(s: np.ndarray) -> str:
  rel = branch_stats.action_relevance(s, jax.random.key(1), num_permutations=1000, num_shuffles=20)
  return (f"action-relevant states (p < 0.05): {100 * float(rel.share):.1f}%; the same outcomes shuffled within "
          f"states give {100 * float(rel.null_share):.1f}% (max {100 * float(rel.null_share_max):.1f}% over 20 "
          f"shuffles); one test over all states p = {float(rel.global_p):.4f} (1000 permutations); "
          f"mean spread {float(rel.spread.mean()):.3f}")


def _position_lines(s: np.ndarray, position: np.ndarray, h) -> list[str]:
  lines = []
  for q in np.unique(position):
    m = np.isclose(position, q)
    flat = s[m].reshape(m.sum(), -1)
    mixed = (flat.min(1) != flat.max(1)).mean()
    lines.append(f"  position {q:g}: {m.sum()} states, success {s[m].mean():.3f}, states with mixed outcomes "
                 f"{mixed:.0%}, oracle gain {100 * h.state_gain[m].mean():+.1f} points")
  return lines


def headroom_lines(success, position) -> list[str]:
  """The analysis of (S, N, R) branch outcomes and their (S,) positions, one printed line each."""
  s = np.asarray(success).astype(bool)
  h = branch_stats.selection_headroom(s, jax.random.key(0))
  return _variance_lines(s, h) + [_relevance_line(s)] + _position_lines(s, np.asarray(position), h)


def report(path: str) -> str:
  """The printed analysis of the branches.npz at ``path``."""
  if not os.path.exists(path):
    raise FileNotFoundError(f"--branches_npz {path}: no such file (a branches stage's branches.npz)")
  with np.load(path) as b:
    return "\n".join(headroom_lines(b["success"], b["position"]))


def main(argv):
  del argv
  print(report(_BRANCHES.value))


if __name__ == "__main__":
  run_app(main)  # one line per error, flag parsing included
