"""How much could choosing among the policy's own chunks help at these states?

Reads workdir_files/branches/branches.npz (the branches stage of this run: success of each of 8
candidate chunks at 200 states under 4 continuation seeds) and prints, with bootstrap 95%
intervals over states:
- a variance decomposition of the branch outcome: between states, between the candidates of a
  state, and continuation noise, with the between-candidate variance that noise alone gives;
- a split-half oracle: pick each state's best candidate on 2 of the 4 continuation seeds and score
  it on the other 2 (averaged over the 6 splits): what a perfect ranker of 8 policy samples would
  add to the mean candidate's success, without the optimism of picking and scoring on the same
  seeds.
  python results/square/h100_2026-12-17/headroom.py
"""
import itertools
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def split_half_gain(s):
  """s: (S, N, R) 0/1. Per state: success of the candidate best on half the seeds, scored on the
  other half, minus the mean candidate's success on that half; averaged over the splits."""
  R = s.shape[2]
  gains = []
  for pick_seeds in itertools.combinations(range(R), R // 2):
    eval_seeds = [r for r in range(R) if r not in pick_seeds]
    picked = s[:, :, list(pick_seeds)].mean(-1)
    best = picked == picked.max(1, keepdims=True)  # ties: the mean over the tied candidates
    ev = s[:, :, eval_seeds].mean(-1)
    gains.append((ev * best).sum(1) / best.sum(1) - ev.mean(1))
  return np.mean(gains, 0)  # (S,)


def main():
  b = np.load(os.path.join(HERE, "workdir_files", "branches", "branches.npz"))
  s = b["success"].astype(float)
  S, N, R = s.shape
  rng = np.random.default_rng(0)
  m_s, m_sn = s.mean((1, 2)), s.mean(2)
  between_states, between_cands = m_s.var(), (m_sn - m_s[:, None]).var()
  noise = (s - m_sn[..., None]).var()
  print(f"{S} states x {N} candidates x {R} continuations; branch success {s.mean():.3f}")
  print(f"variance of the outcome {s.var():.4f}: between states {between_states:.4f} "
        f"({between_states / s.var():.0%}), between candidates {between_cands:.4f}, continuation noise {noise:.4f}")
  print(f"between-candidate variance from continuation noise alone (no effect of the action): {noise / (R - 1):.4f}")
  gain = split_half_gain(s)
  boot = np.array([gain[rng.integers(0, S, S)].mean() for _ in range(4000)])
  lo, hi = np.percentile(boot, [2.5, 97.5])
  print(f"split-half oracle (same as ppguide_jax.branch_stats.selection_headroom): +{100 * gain.mean():.1f} points over the mean candidate [95% CI {100 * lo:+.1f}, {100 * hi:+.1f}]")
  pos = b["position"]
  for q in np.unique(pos):
    m = np.isclose(pos, q)
    flat = s[m].reshape(m.sum(), -1)
    mixed = (flat.min(1) != flat.max(1)).mean()
    print(f"  position {q:g}: {m.sum()} states, success {s[m].mean():.3f}, states with mixed outcomes {mixed:.0%}, "
          f"oracle gain {100 * gain[m].mean():+.1f} points")


if __name__ == "__main__":
  main()
