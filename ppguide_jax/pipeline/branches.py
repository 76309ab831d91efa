"""Stage branches: counterfactual branch rollouts and what they say about the guide.

From ``branches.num_states`` states along the episodes of checkpoint ``branches.epoch`` (the
rollouts' when it is one of ``rollouts.epochs``, with their recorded carries ``states.npz``; else
the stage's own rollout of it on fresh seeds, recorded the same way; ``branches.npz``'s ``bag`` is
then the index of that rollout's episode, and diagnostics ``episodes_from`` says which),
N candidate chunks of the policy are executed and continued with the unguided policy under R
seeds. States of rollouts that recorded none are rebuilt by replaying each episode's prefix from
its reset key and its recorded chunks (``ppguide_jax.rollout.branch``). From the outcomes:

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

import dataclasses
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.analysis import branch_stats
from ppguide_jax.evaluate import get_method
from ppguide_jax.analysis.branch_summary import (auc_summary, headroom_summary, relevance_summary, replay_summary,
                                                 undecided)
from ppguide_jax.guidance.classifier import train_guide_classifiers, train_value_guide
from ppguide_jax.mil.relabel import FR, REFERENCE_Z, SR, nearest_z_index
from ppguide_jax.mil.train import mil_predict
from ppguide_jax.pipeline import artifacts, batches
from ppguide_jax.pipeline.adapters import guide_config, log, mil_config, stage_key, value_guide_config
from ppguide_jax.pipeline import rollouts as rollouts_stage
from ppguide_jax.rollout import branch as branch_lib
from ppguide_jax.rollout import rollout
from ppguide_jax.mil.bags import Bags, flatten_instances
from ppguide_jax.sections import RunConfig

_KEY_STATES, _KEY_BRANCH, _KEY_STATS, _KEY_VALUE, _KEY_OBS_ONLY, _KEY_EPISODES = 0, 1, 2, 3, 4, 5


def score_classifiers(apply, params, obs, cands):
  """(Z, S, N) log P(SR) - log P(FR) at k = 0 of every candidate under every z classifier.

  ``apply(params, obs (B, T_o, obs_dim), actions (B, T_p, act_dim), k (B,))``, ``params`` stacked
  over Z classifiers; ``obs`` (S, T_o, obs_dim) the states, ``cands`` (S, N, T_p, act_dim)."""
  s, n = cands.shape[:2]
  o = jnp.repeat(jnp.asarray(obs)[:, None], n, 1).reshape((s * n,) + obs.shape[1:])
  a = jnp.asarray(cands).reshape((s * n,) + cands.shape[2:])
  logits = jax.vmap(lambda p: apply(p, o, a, jnp.zeros((s * n,), jnp.int32)))(params)
  logp = jax.nn.log_softmax(logits, -1)
  return np.asarray(logp[..., SR] - logp[..., FR]).reshape(-1, s, n)


def value_rows(obs, cands, rate):
  """One training row per candidate: (obs (S * N, T_o, obs_dim), cands (S * N, T_p, act_dim),
  rate (S * N,)) from obs (S, T_o, obs_dim), cands (S, N, T_p, act_dim) and rate (S, N)."""
  s, n = cands.shape[:2]
  return (np.repeat(obs[:, None], n, 1).reshape((s * n,) + obs.shape[1:]),
          cands.reshape((s * n,) + cands.shape[2:]), rate.reshape(-1))



def _episodes(cfg, env, policy, rollouts_dir: str, params, key) -> tuple:
  """The episodes of checkpoint ``branches.epoch`` that the states are chosen from: the rollouts
  stage's when it rolled that checkpoint out, else this stage's own rollout of it on fresh seeds
  (``key``: neither the episodes nor their initial states are among the MIL's and classifiers'
  training bags), recording every state the branches may start from.

  Returns (rows (E,) their ``bag`` ids, the episodes' key, arrays: mask, success, obs_chunks,
  act_chunks (E, ...), states(bags, calls) -> the recorded carries or None)."""
  b = cfg.branches
  n_per = int(cfg.rollouts.episodes_per_checkpoint)
  if rollouts_stage.branches_a_rollouts_checkpoint(cfg):
    a = checkpoint.load_arrays(os.path.join(rollouts_dir, "bags.npz"))
    rows = np.flatnonzero(a["epoch"] == int(b.epoch))  # bag j of the checkpoint is rollout episode j
    arrays = {k: a[k][rows] for k in ("mask", "success", "obs_chunks", "act_chunks")}
    return (rows, stage_key(cfg, "rollouts"), arrays,
            lambda bags, calls: artifacts.load_states(rollouts_dir, env, policy, rows[bags], calls))
  record = rollouts_stage.branch_calls(cfg, env, policy)
  n_per = int(b.num_episodes) or n_per
  log(f"[branches] epoch {b.epoch} is not a rollouts checkpoint: rolling out {n_per} episodes of it on fresh seeds "
      "first")
  res = jax.device_get(jax.jit(lambda p, k: rollout(env, policy, p, k, n_per, record_calls=record))(params, key))
  arrays = {"mask": np.asarray(res.bags.mask), "success": np.asarray(res.bags.success),
            "obs_chunks": np.asarray(res.bags.obs_chunks), "act_chunks": np.asarray(res.bags.act_chunks)}
  index = {c: i for i, c in enumerate(record)}

  def states(bags, calls):
    k = np.asarray([index[int(c)] for c in calls])
    return jax.tree.map(lambda x: np.asarray(x)[np.asarray(bags), k], res.states)
  return np.arange(n_per), key, arrays, states


_BATCHES = "chunks"  # finished batches of branch states while the stage runs (removed when it ends;
# the folder keeps its name so that a stage cut short by an earlier version resumes)


def batch_store(out: str) -> branch_lib.BatchStore:
  """The finished batches of branch states kept in ``<out>/chunks/``: a run of the stage cut short
  (its folder is kept while the fingerprint is the same) resumes after its last finished batch."""
  folder = os.path.join(out, _BATCHES)

  def path(i: int) -> str:
    return os.path.join(folder, f"{i:04d}.npz")

  def save(i: int, digest: str, arrays: dict) -> None:
    os.makedirs(folder, exist_ok=True)
    checkpoint.save_arrays(path(i), dict(arrays, digest=np.asarray(digest)))
  return branch_lib.BatchStore(load=lambda i, digest: batches.load_batch(path(i), digest, "branches"), save=save)


def _branch_states(cfg, env, policy, rollouts_dir: str, policy_dir: str, key, store=None) -> tuple:
  """Selects the states, takes each one's recorded carry (or replays its bag's prefix) and runs the
  branches (``store``: a BatchStore to resume from): (rows, sel, res, state_err, "recorded" or
  "replayed")."""
  b = cfg.branches
  params = jax.tree.map(lambda x: x[0], artifacts.load_policy_series(policy, policy_dir, [int(b.epoch)]))
  rows, key_episodes, a, recorded = _episodes(cfg, env, policy, rollouts_dir, params,
                                              jax.random.fold_in(key, _KEY_EPISODES))
  n_per = len(rows)  # the checkpoint's episodes: the rollouts stage's, or this stage's own
  mask, success = a["mask"].astype(bool), a["success"].astype(bool)
  sel = branch_lib.select_states(success, mask, int(b.num_states), jax.random.fold_in(key, _KEY_STATES),
                                 positions=tuple(float(p) for p in b.positions),
                                 calls=tuple(int(c) for c in b.calls))
  ep_keys = np.asarray(jax.random.key_data(jax.random.split(key_episodes, n_per)))[sel.bag]
  fn = branch_lib.make_branch_fn(env, policy, horizon=env.episode_length, num_candidates=int(b.num_candidates),
                                 num_continuations=int(b.num_continuations))
  s, n, r = len(sel.call), int(b.num_candidates), int(b.num_continuations)
  states = recorded(sel.bag, sel.call)
  source = "recorded" if states is not None else "replayed"
  log(f"[branches] {s} states of epoch {b.epoch} ({int(sel.success.sum())} from successful bags) x {n} "
      f"candidates x {r} continuations = {s * n * r} branch episodes, from the {source} states")
  key_branch = jax.random.fold_in(key, _KEY_BRANCH)
  if states is not None:  # the rollouts' own carries: each branch starts from its bag's exact state
    res = branch_lib.run_branches_at(fn, params, states, sel.call, key_branch, batch=int(b.chunk), desc="branches",
                                     store=store, lanes=int(b.lanes))
  else:
    # The prefix executes the bag's recorded chunks (no sampling before the branch point): the
    # state is the rollout's own, up to the physics' last bits in another compiled program.
    res = branch_lib.run_branches(fn, params, ep_keys, sel.call, key_branch, prefix_chunks=a["act_chunks"][sel.bag],
                                  valid_length=mask.sum(1)[sel.bag], batch=int(b.chunk), desc="branches",
                                  store=store)
  stored_obs = a["obs_chunks"][sel.bag, sel.call]
  # Per state: how far the branched condition is from the rollout's (0 from recorded states). In a
  # replay, contact (a grasp) can amplify the physics' last-bit differences into a different
  # state; its candidates still all start from the same replayed state, so the within-state
  # comparisons hold either way.
  state_err = np.max(np.abs(np.asarray(res.obs) - stored_obs), axis=(1, 2))
  return rows, sel, res, state_err, source


def _guide_aucs(cfg, policy, mil_dir, cls_params, obs, cands, succ, key_stats) -> tuple:
  """Does the guide rank actions: (auc dict, classifier scores (Z, S, N), MIL attention (S, N))."""
  s, n = cands.shape[:2]
  cls_scores = score_classifiers(guide_config(cfg).model().apply, cls_params, obs, cands)
  auc = {}
  for zi, z in enumerate(cfg.z_grid):
    auc[f"classifier z={float(z):g}"] = auc_summary(cls_scores[zi], succ, jax.random.fold_in(key_stats, 10 + zi))
  mc = mil_config(cfg)
  mil_params = checkpoint.load_tree(os.path.join(mil_dir, "params.msgpack"), artifacts.mil_params_like(policy, mc))
  cand_bags = Bags(obs_chunks=np.repeat(obs[:, None], n, 1), act_chunks=cands, mask=np.ones((s, n), bool),
                   success=np.zeros((s,), bool))
  _, mil_att = mil_predict(mil_params, cand_bags, mc)
  mil_att = np.asarray(mil_att)
  auc["MIL attention"] = auc_summary(mil_att, succ, jax.random.fold_in(key_stats, 1))
  rand = np.asarray(jax.random.normal(jax.random.fold_in(key_stats, 2), (s, n)))
  auc["random (control)"] = auc_summary(rand, succ, jax.random.fold_in(key_stats, 3))
  return auc, cls_scores, mil_att


def _entropy(rate) -> float:
  """Mean binary entropy of success rates: the soft cross-entropy of a guide that predicts them exactly."""
  p = np.clip(np.asarray(rate, np.float64), 1e-12, 1 - 1e-12)
  return float(np.mean(-(p * np.log(p) + (1 - p) * np.log(1 - p))))


def value_folds(bag, s: int, key) -> np.ndarray:
  """(S,) fold 0/1 of each state, by episode: the states of one bag (its calls at several positions)
  share their history, so a state scored out of fold must not have a sibling in the training fold."""
  by_bag = np.unique(bag).size >= 2
  ids = np.unique(bag) if by_bag else np.arange(s)
  group = np.searchsorted(ids, bag) if by_bag else np.arange(s)
  return (np.asarray(jax.random.permutation(key, ids.size)) % 2)[group]


def _value_guide(cfg, policy, obs, cands, succ, bag, key, key_stats, auc: dict) -> tuple:
  """The action-value guide: out of fold for its AUC (added to ``auc``; the folds split the episodes
  ``bag`` (S,), not the states), then on all states for the Value-* methods.

  With ``branches.value_select == "held_out"`` the number of Adam steps is chosen on the folds: each
  fold's guide trains on one half with the other half's loss recorded after every step, and the
  step with the lowest mean held-out loss is the one used for the out-of-fold scores and for the
  deployed guide (one scalar chosen on the same halves it is scored on: the out-of-fold AUC is
  optimistic by that choice only). "last": ``branches.value_steps`` steps, no selection.

  Returns (params, losses, out-of-fold scores (S, N), selection summary)."""
  s, n = cands.shape[:2]
  vc = value_guide_config(cfg)
  rate = succ.mean(-1)
  abar = policy.schedule.alphas_cumprod
  key_value = jax.random.fold_in(key, _KEY_VALUE)
  fold = value_folds(bag, s, jax.random.fold_in(key_value, 0))
  select = cfg.branches.value_select
  train_kw = dict(alphas_cumprod=abar, learning_rate=cfg.classifier.learning_rate)
  summary = {"select": select, "steps": int(vc.steps)}
  value_oof = np.zeros((s, n), np.float32)
  if s >= 2 and select == "held_out" and len(set(fold.tolist())) == 2:
    curves = []
    for f in (0, 1):
      train, test = fold != f, fold == f
      _, (_, held) = train_value_guide(jax.random.fold_in(key_value, 1 + f), *value_rows(obs[train], cands[train],
                                       rate[train]), vc, val=value_rows(obs[test], cands[test], rate[test]), **train_kw)
      curves.append(np.asarray(held))
    curve = np.mean(curves, 0)
    best = int(np.argmin(curve)) + 1
    summary.update(steps=best, held_out_loss=float(curve[best - 1]), held_out_loss_last=float(curve[-1]),
                   entropy_floor=_entropy(rate), max_steps=int(vc.steps))
    vc = dataclasses.replace(vc, steps=best)
  if s >= 2:
    for f in (0, 1):
      train, test = fold != f, fold == f
      if not test.any() or not train.any():
        continue
      vp, _ = train_value_guide(jax.random.fold_in(key_value, 1 + f), *value_rows(obs[train], cands[train], rate[train]),
                                vc, **train_kw)
      value_oof[test] = score_classifiers(vc.model().apply, jax.tree.map(lambda x: x[None], vp),
                                           obs[test], cands[test])[0]
    auc["value guide (out of fold)"] = auc_summary(value_oof, succ, jax.random.fold_in(key_stats, 4))
  value_params, value_losses = train_value_guide(jax.random.fold_in(key_value, 9), *value_rows(obs, cands, rate), vc,
                                                 **train_kw)
  return value_params, value_losses, value_oof, summary


def _gradient_anatomy(cfg, policy, rollouts_dir, relabel_dir, cls_params) -> tuple:
  """Gradient anatomy on the classifiers' own training instances, and an observation-only
  classifier next to the full one: (anatomy, recall) for the diagnostics."""
  gc = guide_config(cfg)
  bags = artifacts.load_bags(rollouts_dir, cfg.mil.skip_calls)
  labels = checkpoint.load_arrays(os.path.join(relabel_dir, "labels.npz"))["labels"]
  inst_obs, inst_act, _ = flatten_instances(bags)
  labels = labels.reshape(labels.shape[0], -1)
  anatomy = {}
  for zi, z in enumerate(cfg.z_grid):
    p = jax.tree.map(lambda x: x[zi], cls_params)
    logit_fn = lambda o, ac, p=p: gc.model().apply(p, o, ac, jnp.zeros((o.shape[0],), jnp.int32))
    anatomy[f"{float(z):g}"] = branch_stats.gradient_anatomy(logit_fn, inst_obs, inst_act, labels[zi])
  zero_act = np.zeros_like(inst_act)
  obs_only, _ = train_guide_classifiers(stage_key(cfg, "classifiers"), inst_obs, zero_act, labels, gc,
                                        alphas_cumprod=policy.schedule.alphas_cumprod,
                                        learning_rate=cfg.classifier.learning_rate)
  recall = {}
  for name, pp, act in (("full", cls_params, inst_act), ("observation only", obs_only, zero_act)):
    pred = np.asarray(jnp.argmax(jax.vmap(lambda q: gc.model().apply(q, jnp.asarray(inst_obs), jnp.asarray(act), None))(pp), -1))
    recall[name] = {f"{float(z):g}": [float(np.mean(pred[i][labels[i] == c] == c)) if np.any(labels[i] == c)
                                     else float("nan") for c in range(3)] for i, z in enumerate(cfg.z_grid)}
  return anatomy, recall


def stage_branches(cfg: RunConfig, env, policy, rollouts_dir: str, policy_dir: str, mil_dir: str, relabel_dir: str,
                   classifiers_dir: str, out: str) -> dict:
  b = cfg.branches
  key = stage_key(cfg, "branches")
  rows, sel, res, state_err, source = _branch_states(cfg, env, policy, rollouts_dir, policy_dir, key,
                                                     batch_store(out))
  s, n, r = len(sel.call), int(b.num_candidates), int(b.num_continuations)
  replay_err = float(np.max(state_err))
  succ = np.asarray(res.success, bool)
  obs, cands = np.asarray(res.obs, np.float32), np.asarray(res.cand_chunks, np.float32)
  key_stats = jax.random.fold_in(key, _KEY_STATS)
  positions = np.asarray(sel.position)
  rel, relevance = relevance_summary(succ, positions, np.asarray(sel.success), key_stats)
  diag = {"num_states": s, "num_candidates": n, "num_continuations": r, "epoch": int(b.epoch),
          "state_index": "call" if b.calls else "position", "state_source": source,
          "episodes_from": "rollouts" if rollouts_stage.branches_a_rollouts_checkpoint(cfg) else "branches",
          "undecided_states": int(undecided(succ).sum()),
          "replay_max_abs_diff": replay_err, "base_success": float(succ.mean()),
          "replay": replay_summary(state_err, positions, succ, np.asarray(sel.success)), "relevance": relevance,
          "headroom": headroom_summary(succ, positions, jax.random.fold_in(key_stats, 4))}
  cls_params = artifacts.load_classifiers(cfg, policy, classifiers_dir)
  auc, cls_scores, mil_att = _guide_aucs(cfg, policy, mil_dir, cls_params, obs, cands, succ, key_stats)
  value_params, value_losses, value_oof, diag["value_guide"] = _value_guide(cfg, policy, obs, cands, succ,
                                                                          np.asarray(sel.bag), key, key_stats, auc)
  diag["auc"] = auc
  diag["gradient_anatomy"], diag["recall_SR_FR_IR"] = _gradient_anatomy(cfg, policy, rollouts_dir, relabel_dir,
                                                                         cls_params)
  checkpoint.save_arrays(os.path.join(out, "branches.npz"),
                         {"success": succ, "success_step": np.asarray(res.success_step), "cand_chunks": cands, "obs": obs,
                          "bag": rows[sel.bag], "call": np.asarray(sel.call), "position": positions,
                          "replay_err": state_err.astype(np.float32),
                          "bag_success": np.asarray(sel.success), "p_value": np.asarray(rel.p_value),
                          "classifier_scores": cls_scores, "mil_attention": mil_att, "value_oof": value_oof,
                          "value_loss": np.asarray(value_losses)})
  checkpoint.save_tree(os.path.join(out, "value_guide.msgpack"), value_params)
  checkpoint.save_text(os.path.join(out, "diagnostics.json"), json.dumps(diag, indent=1, default=float))
  shutil.rmtree(os.path.join(out, _BATCHES))  # in branches.npz now
  zmid = f"classifier z={float(cfg.z_grid[nearest_z_index(cfg.z_grid, REFERENCE_Z)]):g}"
  return {"states": s, "branch_episodes": int(succ.size), "base_success": float(succ.mean()),
          "relevance_share": float(rel.share), "replay_max_abs_diff": replay_err,
          "auc": {k: v["auc"] for k, v in auc.items()}, "auc_ci_" + zmid.split()[1]: [auc[zmid]["lo"], auc[zmid]["hi"]]}


def trained_guides(cfg: RunConfig, policy, wd) -> dict:
  """{label: (apply, params with a leading axis of 1)} of every guide a finished work directory has:
  each z classifier ("classifier z=..."), the fork's ground-truth guide (stage truth), the
  branch-label guide (stage branch_labels) and the action-value guide (stage branches)."""
  apply = guide_config(cfg).model().apply
  one = lambda tree, i=0: jax.tree.map(lambda x: x[i:i + 1], tree)
  mil = artifacts.load_classifiers(cfg, policy, wd.done_dir("classifiers"))
  out = {f"classifier z={float(z):g}": (apply, one(mil, i)) for i, z in enumerate(cfg.z_grid)}
  done = lambda stage: wd.record(stage) is not None
  methods = [get_method(m) for m, stage in (("PPGuide-truth", "truth"), ("PPGuide-branch", "branch_labels"))
             if done(stage)]
  extra = artifacts.load_guides(cfg, policy, wd.done_dir("classifiers"), None, methods,
                                truth_dir=wd.done_dir("truth") if done("truth") else None,
                                branch_labels_dir=wd.done_dir("branch_labels") if done("branch_labels") else None)
  for name, label in (("truth", "ground-truth guide"), ("branch", "branch-label guide")):
    if name in extra:
      out[label] = (apply, extra[name])
  if done("branches"):
    out["value guide"] = (value_guide_config(cfg).model().apply,
                          artifacts.load_value_guide(cfg, policy, wd.done_dir("branches")))
  return out


def fresh_state_aucs(cfg: RunConfig, env, policy, rollouts_dir: str, policy_dir: str, guides: dict, *, epoch: int,
                     num_states: int, calls: tuple = (), key) -> dict:
  """Does each guide rank the policy's own candidates at states no guide trained on.

  Episodes of checkpoint ``epoch`` (not a rollouts checkpoint: its episodes are rolled out here, on
  fresh seeds from ``key``) give ``num_states`` states (at ``calls``, else at ``branches.positions``);
  from each, the branches stage's N candidates x R continuations. Every guide of ``guides``
  (``trained_guides``) scores the candidates by log P(SR) - log P(FR) at k = 0 (the value guide: its
  log P(success) - log P(failure)); its pooled within-state AUC against the candidates' continuation
  success has a bootstrap 95% interval over states (``analysis.branch_stats.within_state_auc``),
  beside a random scorer's.

  Returns {"epoch", "states", "calls", "base_success", "undecided_states", "auc": {label: summary}}.
  """
  if int(epoch) in tuple(int(e) for e in cfg.rollouts.epochs):
    raise ValueError(f"epoch {epoch} is a rollouts checkpoint (the guides trained on its episodes); "
                     "take another saved checkpoint")
  cfg = cfg.copy_and_resolve_references()
  cfg.branches.epoch, cfg.branches.num_states, cfg.branches.calls = int(epoch), int(num_states), tuple(calls)
  _, sel, res, _, _ = _branch_states(cfg, env, policy, rollouts_dir, policy_dir, key)
  succ = np.asarray(res.success, bool)
  obs, cands = np.asarray(res.obs, np.float32), np.asarray(res.cand_chunks, np.float32)
  key_stats = jax.random.fold_in(key, _KEY_STATS)
  auc = {}
  for i, (label, (apply, params)) in enumerate(guides.items()):
    auc[label] = auc_summary(score_classifiers(apply, params, obs, cands)[0], succ, jax.random.fold_in(key_stats, i))
  rand = np.asarray(jax.random.normal(jax.random.fold_in(key_stats, 1000), succ.shape[:2]))
  auc["random (control)"] = auc_summary(rand, succ, jax.random.fold_in(key_stats, 1001))
  return {"epoch": int(epoch), "states": int(succ.shape[0]), "calls": sorted({int(c) for c in np.asarray(sel.call)}),
          "base_success": float(succ.mean()), "undecided_states": int(undecided(succ).sum()), "auc": auc}
