"""Each stage's outputs, loaded in one place: every stage and tool that reads another stage's
files goes through these loaders (one each), so a file's layout is known to its writer and here."""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyParams
from ppguide_jax.diffusion.train import policy_params_like
from ppguide_jax.pipeline.adapters import guide_config, value_guide_config
from ppguide_jax.mil.bags import Bags
from ppguide_jax.rollout import initial_carry


def load_policy_series(policy: DiffusionPolicy, policy_dir: str, epochs) -> PolicyParams:
  """The policy stage's checkpoints at ``epochs``, stacked on a leading axis (C, ...)."""
  return checkpoint.restore_stacked(os.path.join(policy_dir, "series"), list(epochs), policy_params_like(policy))


def load_bags(rollouts_dir: str, skip_calls: int = 0) -> Bags:
  """The rollouts' bags; with ``skip_calls`` > 0 the first calls of each bag are masked out.

  Why skip: on square the MIL put ~0.9 of every successful bag's attention on call 0, whose
  observation history is the initial observation repeated T_o times, so every SR label marked an
  initial state (results/square/h100_2026-12-14_partial). A bag keeps at least its last call.
  """
  a = checkpoint.load_arrays(os.path.join(rollouts_dir, "bags.npz"))
  mask = a["mask"].astype(bool)
  if skip_calls > 0:
    length = mask.sum(axis=1, keepdims=True)
    calls = np.arange(mask.shape[1])[None, :]
    mask = mask & (calls >= np.minimum(skip_calls, length - 1))
  return Bags(obs_chunks=a["obs_chunks"], act_chunks=a["act_chunks"], mask=mask,
              success=a["success"].astype(bool))


def _zeros_like(shapes):
  return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)


def _classifier_shapes(gc, policy: DiffusionPolicy):
  c = policy.config
  return jax.eval_shape(lambda: gc.model().init(jax.random.key(0), jnp.zeros((1, c.obs_horizon, c.obs_dim)),
                                                jnp.zeros((1, c.pred_horizon, c.act_dim)), jnp.zeros((1,), jnp.int32)))


def guide_params_like(cfg, policy: DiffusionPolicy):
  """Zeros shaped like the classifiers stage's N_z stacked guide classifiers (leading axis N_z)."""
  z = len(cfg.z_grid)
  return jax.tree.map(lambda s: jnp.zeros((z,) + s.shape, s.dtype), _classifier_shapes(guide_config(cfg), policy))


def value_params_like(cfg, policy: DiffusionPolicy):
  """Zeros shaped like the branches stage's action-value guide (no leading axis)."""
  return _zeros_like(_classifier_shapes(value_guide_config(cfg), policy))


def mil_params_like(policy: DiffusionPolicy, mil_cfg):
  """Zeros shaped like the MIL stage's network for a ``MILConfig``."""
  c = policy.config
  return _zeros_like(jax.eval_shape(lambda: mil_cfg.model().init(
      jax.random.key(0), jnp.zeros((1, 2, c.obs_horizon, c.obs_dim)), jnp.zeros((1, 2, c.pred_horizon, c.act_dim)),
      jnp.ones((1, 2), bool))))


def load_classifiers(cfg, policy: DiffusionPolicy, classifiers_dir: str):
  """The classifiers stage's N_z guide classifiers (leading axis N_z)."""
  return checkpoint.load_tree(os.path.join(classifiers_dir, "params.msgpack"), guide_params_like(cfg, policy))


def load_value_guide(cfg, policy: DiffusionPolicy, branches_dir: str | None):
  """The action-value guide with a leading axis of 1 (the evaluator's guide stack)."""
  if branches_dir is None:
    raise ValueError("the Value-* methods need the branches stage (config.branches.enabled)")
  params = checkpoint.load_tree(os.path.join(branches_dir, "value_guide.msgpack"), value_params_like(cfg, policy))
  return jax.tree.map(lambda x: jnp.asarray(x)[None], params)


def load_guides(cfg, policy: DiffusionPolicy, classifiers_dir: str, branches_dir: str | None,
                methods=(), truth_dir: str | None = None, branch_labels_dir: str | None = None) -> dict:
  """{"mil": the z classifiers[, "value": the action-value guide][, "truth": the fork's ground-truth
  guide][, "branch": the branch-label guide]}: each of the last three only when one of ``methods``
  (``evaluate.Method``) uses it."""
  guides = {"mil": load_classifiers(cfg, policy, classifiers_dir)}
  if any(m.guide == "value" for m in methods):
    guides["value"] = load_value_guide(cfg, policy, branches_dir)
  if any(m.guide == "truth" for m in methods):
    if truth_dir is None:
      raise ValueError("the PPGuide-truth methods need the truth stage (the fork's ground-truth guide)")
    one = jax.tree.map(lambda x: x[:1], guide_params_like(cfg, policy))  # a stack of one classifier
    guides["truth"] = checkpoint.load_tree(os.path.join(truth_dir, "truth.msgpack"), one)
  if any(m.guide == "branch" for m in methods):
    if branch_labels_dir is None:
      raise ValueError("the PPGuide-branch methods need the branch_labels stage (the branch-label guide)")
    one = jax.tree.map(lambda x: x[:1], guide_params_like(cfg, policy))
    guides["branch"] = checkpoint.load_tree(os.path.join(branch_labels_dir, "branch_guide.msgpack"), one)
  return guides


def load_diagnostics(branches_dir: str) -> dict:
  """The branches stage's diagnostics.json."""
  with open(os.path.join(branches_dir, "diagnostics.json")) as f:
    return json.load(f)


def save_states(path: str, calls, states) -> None:
  """The rollouts' recorded carries: ``states`` a StepCarry with leaves (B, K, ...) (bag, recorded
  call), ``calls`` the K call indices; leaves saved in tree order with their paths."""
  flat = jax.tree_util.tree_flatten_with_path(states)[0]
  arrays = {f"leaf_{i:03d}": np.asarray(x) for i, (_, x) in enumerate(flat)}
  arrays.update(calls=np.asarray(calls, np.int32), paths=np.asarray([jax.tree_util.keystr(p) for p, _ in flat]))
  checkpoint.save_arrays(path, arrays)


def saved_state_calls(rollouts_dir: str) -> tuple[int, ...]:
  """The call indices whose carries the rollouts recorded (none when they recorded no states)."""
  path = os.path.join(rollouts_dir, "states.npz")
  if not os.path.exists(path):
    return ()
  with np.load(path) as f:
    return tuple(int(c) for c in f["calls"])


def load_states(rollouts_dir: str, env, policy: DiffusionPolicy, bags, calls):
  """The recorded carries of bag rows ``bags`` (S,) before calls ``calls`` (S,): a StepCarry with
  leaves (S, ...), or None when some call was not recorded (the branches then replay the prefix)."""
  path = os.path.join(rollouts_dir, "states.npz")
  if not os.path.exists(path):
    return None
  a = checkpoint.load_arrays(path)
  if not set(np.asarray(calls).tolist()) <= set(a["calls"].tolist()):
    return None
  c = policy.config
  like = jax.eval_shape(lambda k: initial_carry(env, k, obs_horizon=c.obs_horizon, horizon=env.episode_length),
                        jax.random.key(0))
  flat, treedef = jax.tree_util.tree_flatten_with_path(like)
  paths = [jax.tree_util.keystr(p) for p, _ in flat]
  if paths != a["paths"].tolist():
    raise ValueError(f"{rollouts_dir}/states.npz holds another env's states ({len(a['paths'])} leaves, "
                     f"{len(paths)} expected): delete the rollouts folder to record them again")
  k = np.searchsorted(a["calls"], np.asarray(calls))
  rows = np.asarray(bags)
  leaves = [a[f"leaf_{i:03d}"][rows, k] for i in range(len(paths))]
  return jax.tree_util.tree_unflatten(treedef, leaves)
