"""Stage branches: counterfactual branch rollouts and what they say about the guide.

From ``branches.num_states`` states along the rollouts of checkpoint ``branches.epoch`` (rebuilt
by replaying each episode's prefix from its reset key and its recorded chunks, ``ppguide_jax.branch``), N candidate chunks of
the policy are executed and continued with the unguided policy under R seeds. From the outcomes:

- action relevance: the share of states where the candidates' success differs beyond the
  continuation noise (a within-state permutation test), by call position and by bag outcome;
- does the guide rank actions: the pooled within-state AUC (bootstrap 95% interval over states)
  of each z classifier's log P(SR) - log P(FR) at k = 0, of the MIL's instance attention, of a
  random scorer (the control), and of the action-value guide trained on the branch outcomes
  (out of fold: trained on one half of the states, scored on the other);
- gradient anatomy: RMS of grad log P(SR) and grad log P(FR) w.r.t. the action and the
  observation on SR / FR / IR instances, and an observation-only classifier (actions zeroed)
  next to the full one.

Writes ``branches.npz`` (outcomes, candidates, states, scores), ``diagnostics.json`` and
``value_guide.msgpack`` (the action-value guide on all states, read by the Value-* methods).
"""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import branch as branch_lib
from ppguide_jax import branch_stats
from ppguide_jax import checkpoint
from ppguide_jax.data.bags import Bags, flatten_instances
from ppguide_jax.guidance.classifier import train_guide_classifiers, train_value_guide
from ppguide_jax.mil.relabel import CLASS_NAMES, FR, SR
from ppguide_jax.mil.train import mil_predict
from ppguide_jax.pipeline.adapters import guide_config, log, mil_config, value_guide_config
from ppguide_jax.pipeline.classifiers import guide_params_like
from ppguide_jax.pipeline.policy import load_policy_series
from ppguide_jax.pipeline.rollouts import load_bags

_KEY_STATES, _KEY_BRANCH, _KEY_STATS, _KEY_VALUE, _KEY_OBS_ONLY = 0, 1, 2, 3, 4


def _score_classifiers(apply, params, obs, cands):
  """(Z, S, N) log P(SR) - log P(FR) at k = 0 of every candidate under every z classifier."""
  s, n = cands.shape[:2]
  o = jnp.repeat(jnp.asarray(obs)[:, None], n, 1).reshape((s * n,) + obs.shape[1:])
  a = jnp.asarray(cands).reshape((s * n,) + cands.shape[2:])
  logits = jax.vmap(lambda p: apply(p, o, a, jnp.zeros((s * n,), jnp.int32)))(params)
  logp = jax.nn.log_softmax(logits, -1)
  return np.asarray(logp[..., SR] - logp[..., FR]).reshape(-1, s, n)


def _auc(scores, success, key) -> dict:
  r = branch_stats.within_state_auc(scores, success, key)
  return {"auc": float(r.auc), "lo": float(r.lo), "hi": float(r.hi), "states": int(r.num_states),
          "pairs": int(r.num_pairs)}


def _value_rows(obs, cands, rate):
  s, n = cands.shape[:2]
  return (np.repeat(obs[:, None], n, 1).reshape((s * n,) + obs.shape[1:]),
          cands.reshape((s * n,) + cands.shape[2:]), rate.reshape(-1))


REPLAY_TOL = 1e-3  # normalised units: a replayed state this close to the rollout's counts as the same


def _position_groups(positions) -> list:
  """[(label, mask over states)] for each distinct call position, in increasing order."""
  return [(f"{q:g}", np.isclose(positions, q)) for q in np.unique(positions)]


def _replay_summary(state_err, positions, success, bag_success) -> dict:
  """How closely the replayed states match the rollouts' (per-state max abs difference of the
  normalised observation history), by position, and the branch success of the states whose
  replay matched or diverged, split by their bag's outcome."""
  close = state_err <= REPLAY_TOL
  rate = success.reshape(success.shape[0], -1).mean(1)

  def mean_or_nan(m):
    return float(rate[m].mean()) if m.any() else float("nan")

  return {"tol": REPLAY_TOL, "median": float(np.median(state_err)), "states_beyond_tol": int((~close).sum()),
          "by_position": {q: {"states": int(m.sum()), "beyond_tol": int((~close & m).sum()),
                              "median": float(np.median(state_err[m]))} for q, m in _position_groups(positions)},
          "branch_success": {f"{bag} bags, replay {kind}": {"states": int((m & sel).sum()),
                                                            "success": mean_or_nan(m & sel)}
                             for bag, m in (("successful", bag_success), ("failed", ~bag_success))
                             for kind, sel in (("matched", close), ("diverged", ~close))}}


def _headroom_summary(success, positions, key) -> dict | None:
  """branch_stats.selection_headroom as JSON, with the gain by call position; None when R < 2."""
  if success.shape[-1] < 2:
    return None
  h = branch_stats.selection_headroom(success, key)
  return {"gain": float(h.gain), "lo": float(h.lo), "hi": float(h.hi), "gain_same_seeds": float(h.gain_same_seeds),
          "var_total": float(h.var_total), "var_states": float(h.var_states),
          "var_candidates": float(h.var_candidates), "var_noise": float(h.var_noise),
          "var_candidates_null": float(h.var_candidates_null),
          "by_position": {q: {"states": int(m.sum()), "gain": float(h.state_gain[m].mean())}
                          for q, m in _position_groups(positions)}}


def stage_branches(cfg, env, policy, rollouts_dir: str, policy_dir: str, mil_dir: str, relabel_dir: str,
                   classifiers_dir: str, out: str) -> dict:
  b = cfg.branches
  key = jax.random.fold_in(jax.random.key(cfg.seed), 6)
  a = checkpoint.load_arrays(os.path.join(rollouts_dir, "bags.npz"))
  epochs = tuple(int(e) for e in cfg.rollouts.epochs)
  n_per = int(cfg.rollouts.episodes_per_checkpoint)
  rows = np.flatnonzero(a["epoch"] == int(b.epoch))  # bag j of the checkpoint is rollout episode j
  mask, success = a["mask"][rows].astype(bool), a["success"][rows].astype(bool)
  sel = branch_lib.select_states(success, mask, int(b.num_states), jax.random.fold_in(key, _KEY_STATES),
                                 positions=tuple(float(p) for p in b.positions))
  rollout_key = jax.random.fold_in(jax.random.key(cfg.seed), 2)  # as the rollouts stage
  ep_keys = np.asarray(jax.random.key_data(jax.random.split(rollout_key, n_per)))[sel.bag]
  params = jax.tree.map(lambda x: x[0], load_policy_series(policy, policy_dir, [int(b.epoch)]))
  fn = branch_lib.make_branch_fn(env, policy, horizon=env.episode_length, num_candidates=int(b.num_candidates),
                                 num_continuations=int(b.num_continuations))
  s, n, r = len(sel.call), int(b.num_candidates), int(b.num_continuations)
  log(f"[branches] {s} states of epoch {b.epoch} ({int(sel.success.sum())} from successful bags) x {n} "
      f"candidates x {r} continuations = {s * n * r} branch episodes")
  # The prefix executes the bag's recorded chunks (no sampling before the branch point): the state
  # is the rollout's own, up to the physics' last bits in another compiled program.
  res = branch_lib.run_branches(fn, params, ep_keys, sel.call, jax.random.fold_in(key, _KEY_BRANCH),
                                prefix_chunks=a["act_chunks"][rows][sel.bag], valid_length=mask.sum(1)[sel.bag],
                                chunk=int(b.chunk), desc="branches")
  stored_obs = a["obs_chunks"][rows][sel.bag, sel.call]
  # Per state: how far the replayed condition is from the rollout's. Contact (a grasp) can amplify
  # the physics' last-bit differences into a different state; its candidates still all start from
  # the same replayed state, so the within-state comparisons hold either way.
  state_err = np.max(np.abs(np.asarray(res.obs) - stored_obs), axis=(1, 2))
  replay_err = float(np.max(state_err))
  succ = np.asarray(res.success, bool)
  obs, cands = np.asarray(res.obs, np.float32), np.asarray(res.cand_chunks, np.float32)
  key_stats = jax.random.fold_in(key, _KEY_STATS)

  rel = branch_stats.action_relevance(succ, key_stats)
  p_val = np.asarray(rel.p_value)

  def relevance_by(groups):
    return {str(g): {"states": int(m.sum()), "share": float(np.mean(p_val[m] < 0.05)),
                     "spread": float(np.mean(np.asarray(rel.spread)[m]))} for g, m in groups if m.any()}

  positions = np.asarray(sel.position)
  diag = {"num_states": s, "num_candidates": n, "num_continuations": r, "epoch": int(b.epoch),
          "replay_max_abs_diff": replay_err, "base_success": float(succ.mean()),
          "replay": _replay_summary(state_err, positions, succ, np.asarray(sel.success)),
          "relevance": {"share": float(rel.share), "null_share": float(rel.null_share),
                        "null_share_max": float(rel.null_share_max), "global_p": float(rel.global_p),
                        "spread_mean": float(np.mean(rel.spread)),
                        "excess_variance_mean": float(np.mean(rel.excess_variance)),
                        "by_position": relevance_by(_position_groups(positions)),
                        "by_bag": relevance_by((("successful", sel.success), ("failed", ~sel.success)))},
          "headroom": _headroom_summary(succ, positions, jax.random.fold_in(key_stats, 4))}

  # Does the guide rank actions?
  gc = guide_config(cfg)
  cls_params = checkpoint.load_tree(os.path.join(classifiers_dir, "params.msgpack"), guide_params_like(cfg, policy))
  cls_scores = _score_classifiers(gc.model().apply, cls_params, obs, cands)
  auc = {}
  for zi, z in enumerate(cfg.z_grid):
    auc[f"classifier z={float(z):g}"] = _auc(cls_scores[zi], succ, jax.random.fold_in(key_stats, 10 + zi))
  mc = mil_config(cfg)
  mil_params = checkpoint.load_tree(os.path.join(mil_dir, "params.msgpack"), _mil_like(cfg, policy, mc))
  cand_bags = Bags(obs_chunks=np.repeat(obs[:, None], n, 1), act_chunks=cands, mask=np.ones((s, n), bool),
                   success=np.zeros((s,), bool))
  _, mil_att = mil_predict(mil_params, cand_bags, mc)
  mil_att = np.asarray(mil_att)
  auc["MIL attention"] = _auc(mil_att, succ, jax.random.fold_in(key_stats, 1))
  rand = np.asarray(jax.random.normal(jax.random.fold_in(key_stats, 2), (s, n)))
  auc["random (control)"] = _auc(rand, succ, jax.random.fold_in(key_stats, 3))

  # The action-value guide: out of fold for its AUC, then on all states for the Value-* methods.
  vc = value_guide_config(cfg)
  rate = succ.mean(-1)
  abar = policy.schedule.alphas_cumprod
  key_value = jax.random.fold_in(key, _KEY_VALUE)
  fold = np.asarray(jax.random.permutation(jax.random.fold_in(key_value, 0), s)) % 2
  value_oof = np.zeros((s, n), np.float32)
  if s >= 2:
    for f in (0, 1):
      train, test = fold != f, fold == f
      vp, _ = train_value_guide(jax.random.fold_in(key_value, 1 + f), *_value_rows(obs[train], cands[train], rate[train]),
                                vc, alphas_cumprod=abar, learning_rate=cfg.classifier.learning_rate)
      value_oof[test] = _score_classifiers(vc.model().apply, jax.tree.map(lambda x: x[None], vp),
                                           obs[test], cands[test])[0]
    auc["value guide (out of fold)"] = _auc(value_oof, succ, jax.random.fold_in(key_stats, 4))
  value_params, value_losses = train_value_guide(jax.random.fold_in(key_value, 9), *_value_rows(obs, cands, rate), vc,
                                                 alphas_cumprod=abar, learning_rate=cfg.classifier.learning_rate)
  diag["auc"] = auc

  # Gradient anatomy on the classifiers' own training instances, and an observation-only classifier.
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  labels = checkpoint.load_arrays(os.path.join(relabel_dir, "labels.npz"))["labels"]
  inst_obs, inst_act, _ = flatten_instances(bags)
  labels = labels.reshape(labels.shape[0], -1)
  anatomy = {}
  for zi, z in enumerate(cfg.z_grid):
    p = jax.tree.map(lambda x: x[zi], cls_params)
    logit_fn = lambda o, ac, p=p: gc.model().apply(p, o, ac, jnp.zeros((o.shape[0],), jnp.int32))
    anatomy[f"{float(z):g}"] = branch_stats.gradient_anatomy(logit_fn, inst_obs, inst_act, labels[zi])
  diag["gradient_anatomy"] = anatomy
  zero_act = np.zeros_like(inst_act)
  obs_only, _ = train_guide_classifiers(jax.random.fold_in(jax.random.key(cfg.seed), 4), inst_obs, zero_act, labels, gc,
                                        alphas_cumprod=abar, learning_rate=cfg.classifier.learning_rate)
  recall = {}
  for name, pp, act in (("full", cls_params, inst_act), ("observation only", obs_only, zero_act)):
    pred = np.asarray(jnp.argmax(jax.vmap(lambda q: gc.model().apply(q, jnp.asarray(inst_obs), jnp.asarray(act), None))(pp), -1))
    recall[name] = {f"{float(z):g}": [float(np.mean(pred[i][labels[i] == c] == c)) if np.any(labels[i] == c)
                                     else float("nan") for c in range(3)] for i, z in enumerate(cfg.z_grid)}
  diag["recall_SR_FR_IR"] = recall

  checkpoint.save_arrays(os.path.join(out, "branches.npz"),
                         {"success": succ, "success_step": np.asarray(res.success_step), "cand_chunks": cands, "obs": obs,
                          "bag": rows[sel.bag], "call": np.asarray(sel.call), "position": positions,
                          "replay_err": state_err.astype(np.float32),
                          "bag_success": np.asarray(sel.success), "p_value": p_val, "classifier_scores": cls_scores,
                          "mil_attention": mil_att, "value_oof": value_oof, "value_loss": np.asarray(value_losses)})
  checkpoint.save_tree(os.path.join(out, "value_guide.msgpack"), value_params)
  checkpoint.save_text(os.path.join(out, "diagnostics.json"), json.dumps(diag, indent=1, default=float))
  zmid = f"classifier z={float(cfg.z_grid[int(np.argmin(np.abs(np.asarray(cfg.z_grid) - 2.0)))]):g}"
  return {"states": s, "branch_episodes": int(succ.size), "base_success": float(succ.mean()),
          "relevance_share": float(rel.share), "replay_max_abs_diff": replay_err,
          "auc": {k: v["auc"] for k, v in auc.items()}, "auc_ci_" + zmid.split()[1]: [auc[zmid]["lo"], auc[zmid]["hi"]]}


def _mil_like(cfg, policy, mc):
  c = policy.config
  return _zeros_like(jax.eval_shape(lambda: mc.model().init(
      jax.random.key(0), jnp.zeros((1, 2, c.obs_horizon, c.obs_dim)), jnp.zeros((1, 2, c.pred_horizon, c.act_dim)),
      jnp.ones((1, 2), bool))))


def _zeros_like(shapes):
  return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def value_params_like(cfg, policy):
  vc = value_guide_config(cfg)
  c = policy.config
  return _zeros_like(jax.eval_shape(lambda: vc.model().init(
      jax.random.key(0), jnp.zeros((1, c.obs_horizon, c.obs_dim)), jnp.zeros((1, c.pred_horizon, c.act_dim)),
      jnp.zeros((1,), jnp.int32))))


def load_value_guide(cfg, policy, branches_dir: str):
  """The action-value guide with a leading axis of 1 (the evaluator's guide stack)."""
  if branches_dir is None:
    raise ValueError("the Value-* methods need the branches stage (config.branches.enabled)")
  params = checkpoint.load_tree(os.path.join(branches_dir, "value_guide.msgpack"), value_params_like(cfg, policy))
  return jax.tree.map(lambda x: jnp.asarray(x)[None], params)


def load_diagnostics(branches_dir: str) -> dict:
  with open(os.path.join(branches_dir, "diagnostics.json")) as f:
    return json.load(f)
