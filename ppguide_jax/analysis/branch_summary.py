"""Branch outcomes as JSON-ready summaries: within-state AUCs, action relevance by group, the
replay's fidelity and the selection headroom by call position (the branches stage's diagnostics)."""
from __future__ import annotations

import numpy as np

from ppguide_jax.analysis.branch_stats import action_relevance, selection_headroom, within_state_auc


def auc_summary(scores, success, key) -> dict:
  r = within_state_auc(scores, success, key)
  return {"auc": float(r.auc), "lo": float(r.lo), "hi": float(r.hi), "states": int(r.num_states),
          "pairs": int(r.num_pairs)}


REPLAY_TOL = 1e-3  # normalised units: a replayed state this close to the rollout's counts as the same


def position_groups(positions) -> list:
  """[(label, mask over states)] for each distinct call position, in increasing order."""
  return [(f"{q:g}", np.isclose(positions, q)) for q in np.unique(positions)]


def replay_summary(state_err, positions, success, bag_success) -> dict:
  """How closely the replayed states match the rollouts' (per-state max abs difference of the
  normalised observation history), by position, and the branch success of the states whose
  replay matched or diverged, split by their bag's outcome."""
  close = state_err <= REPLAY_TOL
  rate = success.reshape(success.shape[0], -1).mean(1)

  def mean_or_nan(m):
    return float(rate[m].mean()) if m.any() else float("nan")

  return {"tol": REPLAY_TOL, "median": float(np.median(state_err)), "states_beyond_tol": int((~close).sum()),
          "by_position": {q: {"states": int(m.sum()), "beyond_tol": int((~close & m).sum()),
                              "median": float(np.median(state_err[m]))} for q, m in position_groups(positions)},
          "branch_success": {f"{bag} bags, replay {kind}": {"states": int((m & sel).sum()),
                                                            "success": mean_or_nan(m & sel)}
                             for bag, m in (("successful", bag_success), ("failed", ~bag_success))
                             for kind, sel in (("matched", close), ("diverged", ~close))}}


def undecided(success) -> np.ndarray:
  """(S,) bool: states whose outcome varies over their candidates and continuations (the rest were
  already decided: every branch succeeded or every branch failed, and no choice there can matter)."""
  flat = np.asarray(success, bool).reshape(np.shape(success)[0], -1)
  return flat.any(1) & ~flat.all(1)


def headroom_summary(success, positions, key) -> dict | None:
  """selection_headroom as JSON, with the gain by call position; None when R < 2."""
  if success.shape[-1] < 2:
    return None
  h = selection_headroom(success, key)
  u = undecided(success)
  m_cand = np.asarray(success, np.float64).mean(-1)
  same = m_cand.max(1) - m_cand.mean(1)  # per state, the same-seeds (upper-bound) oracle's gain
  return {"gain": float(h.gain), "lo": float(h.lo), "hi": float(h.hi), "gain_same_seeds": float(h.gain_same_seeds),
          "var_total": float(h.var_total), "var_states": float(h.var_states),
          "var_candidates": float(h.var_candidates), "var_noise": float(h.var_noise),
          "var_candidates_null": float(h.var_candidates_null),
          "by_position": {q: {"states": int(m.sum()), "gain": float(h.state_gain[m].mean())}
                          for q, m in position_groups(positions)},
          "undecided": {"states": int(u.sum()), "gain": float(h.state_gain[u].mean()) if u.any() else float("nan"),
                        "gain_same_seeds": float(same[u].mean()) if u.any() else float("nan")}}




def relevance_summary(success, positions, bag_success, key) -> tuple:
  """(``action_relevance`` of (S, N, R) outcomes, its JSON summary overall, by call position and by
  the bag's outcome)."""
  rel = action_relevance(success, key)
  p_val = np.asarray(rel.p_value)

  def by(groups):
    return {str(g): {"states": int(m.sum()), "share": float(np.mean(p_val[m] < 0.05)),
                     "spread": float(np.mean(np.asarray(rel.spread)[m]))} for g, m in groups if m.any()}

  return rel, {"share": float(rel.share), "null_share": float(rel.null_share),
               "null_share_max": float(rel.null_share_max), "global_p": float(rel.global_p),
               "spread_mean": float(np.mean(rel.spread)), "excess_variance_mean": float(np.mean(rel.excess_variance)),
               "by_position": by(position_groups(positions)),
               "by_bag": by((("successful", bag_success), ("failed", ~bag_success))),
               "by_outcome": by((("undecided", undecided(success)), ("decided", ~undecided(success))))}
