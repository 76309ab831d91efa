"""How much could choosing among the policy's own chunks help at these states?

Reads workdir_files/branches/branches.npz (the branches stage of this run: success of each of 8
candidate chunks at 200 states under 4 continuation seeds) and prints
`ppguide_jax.analysis.branch_stats.selection_headroom` of it (this run's report predates it):
- a variance decomposition of the branch outcome: between states, between the candidates of a
  state, and continuation noise, with the between-candidate variance that noise alone gives;
- a split-half oracle: pick each state's best candidate on 2 of the 4 continuation seeds and score
  it on the other 2 (averaged over the 6 splits), with its bootstrap 95% interval over states: a
  lower bound of what a perfect ranker of 8 policy samples adds per decision (its picks rest on 2
  noisy seeds), beside the same oracle picking and scoring on all 4 seeds, an upper bound;
- `branch_stats.action_relevance`: the share of states whose candidates differ (within-state
  permutation test at 5%) against the share the same outcomes give after a within-state shuffle
  (no action effect), and one permutation test over all states;
and, per call position, the share of states whose outcomes are not all the same.
  python results/square/h100_2026-12-17/headroom.py
"""
import os

import jax
import numpy as np

from ppguide_jax.analysis import branch_stats

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
  b = np.load(os.path.join(HERE, "workdir_files", "branches", "branches.npz"))
  s = b["success"].astype(bool)
  S, N, R = s.shape
  h = branch_stats.selection_headroom(s, jax.random.key(0))
  print(f"{S} states x {N} candidates x {R} continuations; branch success {s.mean():.3f}")
  print(f"variance of the outcome {h.var_total:.4f}: between states {h.var_states:.4f} "
        f"({h.var_states / h.var_total:.0%}), between candidates {h.var_candidates:.4f}, "
        f"continuation noise {h.var_noise:.4f}")
  print(f"between-candidate variance from continuation noise alone (no effect of the action): "
        f"{h.var_candidates_null:.4f}")
  print(f"split-half oracle (lower bound): {100 * h.gain:+.1f} points over the mean candidate "
        f"[95% CI {100 * h.lo:+.1f}, {100 * h.hi:+.1f}]; same seeds (upper bound): {100 * h.gain_same_seeds:+.1f}")
  flat = s.reshape(S, -1)
  undecided = flat.min(1) != flat.max(1)
  if undecided.any():
    hu = branch_stats.selection_headroom(s[undecided], jax.random.key(0))
    print(f"  on the {undecided.sum()} states whose outcomes are not all equal: split-half {100 * hu.gain:+.1f}, "
          f"same seeds {100 * hu.gain_same_seeds:+.1f} points")
  rel = branch_stats.action_relevance(s, jax.random.key(1), num_permutations=1000, num_shuffles=20)
  print(f"action-relevant states (p < 0.05): {100 * float(rel.share):.1f}%; the same outcomes shuffled within "
        f"states give {100 * float(rel.null_share):.1f}% (max {100 * float(rel.null_share_max):.1f}% over 20 "
        f"shuffles); one test over all states p = {float(rel.global_p):.4f} (1000 permutations); "
        f"mean spread {float(rel.spread.mean()):.3f}")
  pos = b["position"]
  for q in np.unique(pos):
    m = np.isclose(pos, q)
    flat = s[m].reshape(m.sum(), -1)
    mixed = (flat.min(1) != flat.max(1)).mean()
    print(f"  position {q:g}: {m.sum()} states, success {s[m].mean():.3f}, states with mixed outcomes {mixed:.0%}, "
          f"oracle gain {100 * h.state_gain[m].mean():+.1f} points")


if __name__ == "__main__":
  main()
