"""The PPGuide pipeline as resumable stages cached in a work directory.

demos -> policy -> rollouts -> mil -> relabel -> classifiers -> evaluation -> report

Each stage is a function of the config and the outputs of earlier stages. It works in
``<workdir>/<stage>.partial/`` and, when complete, renames that folder to ``<workdir>/<stage>/``
with a ``stage.json`` holding its fingerprint (a hash of the config fields it reads and the
fingerprints of the stages it reads), its wall time and a summary. A rerun skips every stage
whose fingerprint matches; a changed config field re-runs the stages that read it and those
after them. A process killed at any moment loses at most the stage in progress, and less for
the long ones: training resumes from its last orbax save and evaluation from its last finished
method.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from ppguide_jax import checkpoint
from ppguide_jax import config as config_lib
from ppguide_jax import envs
from ppguide_jax import report
from ppguide_jax.data import demos as demos_lib
from ppguide_jax.data.bags import Bags, flatten_instances
from ppguide_jax.data.windows import make_windows
from ppguide_jax.diffusion.policy import DiffusionPolicy, PolicyConfig, PolicyParams
from ppguide_jax.diffusion.train import TrainConfig, policy_params_like, train_policy
from ppguide_jax.guidance.classifier import GuideTrainConfig, train_guide_classifiers
from ppguide_jax.guidance.steer import make_guidance
from ppguide_jax.methods import get_method
from ppguide_jax.mil.relabel import class_counts, relabel
from ppguide_jax.mil.train import MILConfig, bag_loss, fit_mil, mil_predict
from ppguide_jax.rollout import even_batches, make_episode, rollout

STAGES = ("demos", "policy", "rollouts", "mil", "relabel", "classifiers", "evaluation", "report")
# The config fields each stage reads (besides the stages it depends on). "section.-a,b" is the
# section without fields a and b. How the policy samples (DDPM/DDIM, step count) does not change
# its training, so a DDIM sweep reuses the trained checkpoints and re-runs from the rollouts on.
_INFERENCE_FIELDS = ("sampler", "num_inference_steps")
_STAGE_FIELDS = {
    "demos": ("task", "env", "seed", "demos"),
    "policy": ("policy.-" + ",".join(_INFERENCE_FIELDS), "train"),
    "rollouts": ("rollouts",) + tuple("policy." + f for f in _INFERENCE_FIELDS),
    "mil": ("mil",),
    "relabel": ("z_grid",),
    "classifiers": ("classifier",),
    "evaluation": ("eval",),
    "report": (),
}


def log(msg: str) -> None:
  from tqdm.auto import tqdm
  tqdm.write(msg)  # a line of its own even while (or just after) a progress bar draws


# --- configuration -> library objects -------------------------------------------------------------

def policy_config(cfg: ml_collections.ConfigDict, env) -> PolicyConfig:
  p = cfg.policy
  return PolicyConfig(obs_dim=env.observation_size, act_dim=env.action_size, obs_horizon=p.obs_horizon,
                      pred_horizon=p.pred_horizon, action_horizon=p.action_horizon,
                      down_dims=tuple(p.down_dims), diffusion_step_embed_dim=p.diffusion_step_embed_dim,
                      kernel_size=p.kernel_size, n_groups=p.n_groups, num_train_steps=p.num_train_steps,
                      schedule=p.schedule, sampler=p.sampler, num_inference_steps=p.num_inference_steps,
                      conv_impl=p.conv_impl)


def train_config(cfg: ml_collections.ConfigDict) -> TrainConfig:
  t = cfg.train
  return TrainConfig(num_epochs=t.num_epochs, checkpoint_epochs=tuple(t.checkpoint_epochs),
                     batch_size=t.batch_size, learning_rate=t.learning_rate, weight_decay=t.weight_decay,
                     warmup_steps=t.warmup_steps, resume_every=t.resume_every)


def mil_config(cfg) -> MILConfig:
  return MILConfig(encoder_dims=tuple(cfg.mil.encoder_dims), attention_dim=cfg.mil.attention_dim,
                   steps=cfg.mil.num_steps)


def guide_config(cfg) -> GuideTrainConfig:
  c = cfg.classifier
  return GuideTrainConfig(hidden_dims=tuple(c.hidden_dims), step_embed_dim=32 if c.noise_actions else 0,
                          steps=c.num_steps, batch_size=c.batch_size, imbalance=c.imbalance,
                          noise_actions=c.noise_actions)


def make_task_env(cfg):
  return envs.make_env(cfg.task, **dict(cfg.env))


# --- stage bookkeeping ---------------------------------------------------------------------------

def _canonical(value: Any) -> Any:
  if isinstance(value, ml_collections.ConfigDict):
    return {k: _canonical(value[k]) for k in sorted(value.keys())}
  if isinstance(value, (list, tuple)):
    return [_canonical(v) for v in value]
  return value


def _field(cfg: ml_collections.ConfigDict, name: str) -> Any:
  """``cfg[name]`` canonicalised; "a.b" is a field of section a, "a.-b,c" section a without b, c."""
  if "." not in name:
    return _canonical(cfg[name])
  section, field = name.split(".", 1)
  if field.startswith("-"):
    dropped = set(field[1:].split(","))
    return {k: v for k, v in _canonical(cfg[section]).items() if k not in dropped}
  return _canonical(cfg[section][field])


def fingerprints(cfg: ml_collections.ConfigDict) -> dict[str, str]:
  """Stage -> hash of the config fields it reads, chained through the stages before it."""
  out, previous = {}, ""
  for stage in STAGES:
    fields = {f: _field(cfg, f) for f in _STAGE_FIELDS[stage]}
    blob = json.dumps({"previous": previous, "fields": fields}, sort_keys=True, default=str)
    previous = out[stage] = hashlib.sha256(blob.encode()).hexdigest()[:16]
  return out


class Workdir:
  """Paths and completion markers of the stages."""

  def __init__(self, root: str, fps: dict[str, str]):
    self.root = os.path.abspath(root)
    self.fps = fps
    os.makedirs(self.root, exist_ok=True)

  def done_dir(self, stage: str) -> str:
    return os.path.join(self.root, stage)

  def partial_dir(self, stage: str) -> str:
    return os.path.join(self.root, stage + ".partial")

  def record(self, stage: str) -> dict | None:
    path = os.path.join(self.done_dir(stage), "stage.json")
    if not os.path.exists(path):
      return None
    try:
      with open(path) as f:
        rec = json.load(f)
    except (OSError, json.JSONDecodeError):
      return None
    return rec if rec.get("fingerprint") == self.fps[stage] else None

  def partial_is_current(self, stage: str) -> bool:
    """Whether the stage's partial folder (an interrupted run) was begun with the current fingerprint."""
    marker = os.path.join(self.partial_dir(stage), "fingerprint")
    if not os.path.exists(marker):
      return False
    with open(marker) as f:
      return f.read().strip() == self.fps[stage]

  def begin(self, stage: str) -> str:
    """The partial folder to work in; kept from an interrupted run of the same fingerprint."""
    part = self.partial_dir(stage)
    if os.path.isdir(part) and not self.partial_is_current(stage):
      shutil.rmtree(part)
    os.makedirs(part, exist_ok=True)
    with open(os.path.join(part, "fingerprint"), "w") as f:
      f.write(self.fps[stage])
    return part

  def commit(self, stage: str, wall_s: float, summary: dict) -> None:
    part, done = self.partial_dir(stage), self.done_dir(stage)
    with open(os.path.join(part, "stage.json"), "w") as f:
      json.dump({"fingerprint": self.fps[stage], "wall_s": wall_s, "summary": summary}, f, indent=1,
                default=float)
    if os.path.isdir(done):
      shutil.rmtree(done)
    os.replace(part, done)


def save_config(root: str, cfg: ml_collections.ConfigDict) -> None:
  """Writes ``<root>/config.json``, the config a sweep ran with (read back by ``open_workdir``)."""
  checkpoint.save_text(os.path.join(root, "config.json"), json.dumps(_canonical(cfg), indent=1, default=str))


def open_workdir(root: str) -> tuple[ml_collections.ConfigDict, Workdir]:
  """The config a sweep wrote to ``root`` and its Workdir (fingerprints of that config).

  Raises checkpoint.CheckpointError naming the problem if config.json is missing or unreadable.
  """
  path = os.path.join(root, "config.json")
  if not os.path.exists(path):
    raise checkpoint.CheckpointError(f"{root}: no config.json (not a sweep work directory, or the sweep never started)")
  try:
    with open(path) as f:
      cfg = config_lib.config_from_dict(json.load(f))
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise checkpoint.CheckpointError(f"{root}: cannot read config.json: {e}") from e
  return cfg, Workdir(root, fingerprints(cfg))


def _run_stage(wd: Workdir, stage: str, fn: Callable[[str], dict], timings: dict) -> str:
  rec = wd.record(stage)
  if rec is not None:
    timings[stage] = rec["wall_s"]
    log(f"[{stage}] cached ({rec['wall_s']:.1f} s when run): {_short(rec['summary'])}")
    return wd.done_dir(stage)
  # A stage re-runs: every later stage is stale even if its own fields are unchanged.
  start = time.time()
  part = wd.begin(stage)
  summary = fn(part)
  wall = time.time() - start
  wd.commit(stage, wall, summary)
  timings[stage] = wall
  log(f"[{stage}] done in {wall:.1f} s: {_short(summary)}")
  return wd.done_dir(stage)


def _short(summary: dict) -> str:
  """One line: scalars as k=v (floats to 4 significant digits), dicts one level deep, no lists."""
  def fmt(v):
    if isinstance(v, float):
      return f"{v:.4g}"
    if isinstance(v, dict):
      inner = [f"{k}: {fmt(x)}" for k, x in v.items() if not isinstance(x, (list, dict))]
      inner += [f"{k}: {'/'.join(fmt(y) for y in x)}" for k, x in v.items()
                if isinstance(x, list) and len(x) <= 4]
      return "{" + ", ".join(inner) + "}"
    return str(v)
  return ", ".join(f"{k}={fmt(v)}" for k, v in summary.items() if not isinstance(v, list))


# --- stages ------------------------------------------------------------------------------------

def stage_demos(cfg, env, out: str) -> dict:
  expert = envs.get_expert(cfg.task)
  key = jax.random.fold_in(jax.random.key(cfg.seed), 0)
  key_gen, key_subset = jax.random.split(key)
  demos = demos_lib.generate_demos(env, expert, key_gen, cfg.demos.num_episodes, cfg.demos.noise_std,
                                   batch_size=cfg.demos.batch_size)
  ok = demos_lib.keep_successful(demos)
  if ok.obs.shape[0] == 0:
    raise RuntimeError(f"the {cfg.task} expert succeeded in 0 of {cfg.demos.num_episodes} demos at "
                       f"noise_std={cfg.demos.noise_std}; lower config.demos.noise_std")
  train = demos_lib.subset(ok, cfg.demos.fraction, key_subset)
  demos_lib.save_demos(os.path.join(out, "all.npz"), demos)
  demos_lib.save_demos(os.path.join(out, "train.npz"), train)
  return {"expert_success": float(np.mean(np.asarray(demos.success))), "num_successful": int(ok.obs.shape[0]),
          "num_train_demos": int(train.obs.shape[0]), "mean_length": float(np.mean(np.asarray(train.length)))}


def stage_policy(cfg, policy: DiffusionPolicy, demos_dir: str, out: str) -> dict:
  train = demos_lib.load_demos(os.path.join(demos_dir, "train.npz"))
  c = policy.config
  windows = make_windows(train.obs, train.actions, train.length, c.obs_horizon, c.pred_horizon, c.action_horizon)
  losses = []
  key = jax.random.fold_in(jax.random.key(cfg.seed), 1)
  epochs = train_policy(policy, windows, train_config(cfg), out, key, log_fn=lambda e, l: losses.append(l))
  checkpoint.save_arrays(os.path.join(out, "losses.npz"), {"loss": np.asarray(losses, np.float32)})
  return {"epochs": epochs, "num_windows": int(windows.size),
          "final_loss": float(losses[-1]) if losses else float("nan")}


def load_policy_series(policy: DiffusionPolicy, policy_dir: str, epochs) -> PolicyParams:
  return checkpoint.restore_stacked(os.path.join(policy_dir, "series"), list(epochs), policy_params_like(policy))


def stage_rollouts(cfg, env, policy, policy_dir: str, out: str) -> dict:
  epochs = tuple(cfg.rollouts.epochs)
  params = load_policy_series(policy, policy_dir, epochs)
  n = cfg.rollouts.episodes_per_checkpoint
  key = jax.random.fold_in(jax.random.key(cfg.seed), 2)
  fn = jax.jit(lambda p, k: rollout(env, policy, p, k, n, stacked_params=True))
  log(f"[rollouts] {len(epochs)} checkpoints x {n} episodes x {env.episode_length} steps")
  res = jax.device_get(fn(params, key))
  bags = res.bags
  flat = lambda x: np.asarray(x).reshape((-1,) + x.shape[2:])
  arrays = {"obs_chunks": flat(bags.obs_chunks), "act_chunks": flat(bags.act_chunks), "mask": flat(bags.mask),
            "success": flat(bags.success), "epoch": np.repeat(np.asarray(epochs), n),
            "success_step": flat(res.success_step)}
  for name in ("obs_chunks", "act_chunks"):
    if not np.all(np.isfinite(arrays[name])):
      raise FloatingPointError(f"rollouts produced NaN/inf in {name}")
  checkpoint.save_arrays(os.path.join(out, "bags.npz"), arrays)
  rates = np.asarray(res.success).mean(axis=1)
  return {"success_rate": float(rates.mean()), "success_by_epoch": dict(zip(map(str, epochs), rates.tolist())),
          "num_bags": int(arrays["mask"].shape[0])}


def load_bags(rollouts_dir: str, skip_calls: int = 0) -> Bags:
  """The rollouts' bags; with ``skip_calls`` > 0 the first calls of each bag are masked out.

  Why skip: on square the MIL put ~0.9 of every successful bag's attention on call 0, whose
  observation history is the initial observation repeated T_o times, so every SR label marked an
  initial state (results/square/h100_partial_2026-12-14). A bag keeps at least its last call.
  """
  a = checkpoint.load_arrays(os.path.join(rollouts_dir, "bags.npz"))
  mask = a["mask"].astype(bool)
  if skip_calls > 0:
    length = mask.sum(axis=1, keepdims=True)
    calls = np.arange(mask.shape[1])[None, :]
    mask = mask & (calls >= np.minimum(skip_calls, length - 1))
  return Bags(obs_chunks=a["obs_chunks"], act_chunks=a["act_chunks"], mask=mask,
              success=a["success"].astype(bool))


def mil_split(num_bags: int, val_fraction: float, key: jax.Array) -> tuple[np.ndarray, np.ndarray]:
  """A seeded split of bag indices into (train, held-out), each sorted.

  ``round(val_fraction * num_bags)`` bags are held out, but never all of them (at least one bag
  trains) and none when ``val_fraction`` is 0.
  """
  n_val = min(int(round(val_fraction * num_bags)), num_bags - 1) if val_fraction > 0 else 0
  perm = np.asarray(jax.random.permutation(key, num_bags))
  return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def stage_mil(cfg, rollouts_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  if bags.success.all() or not bags.success.any():
    log(f"[mil] warning: all {bags.num_bags} rollout bags have the same label "
        f"(success={bool(bags.success[0])}); the MIL has nothing to contrast")
  mc = mil_config(cfg)
  key = jax.random.fold_in(jax.random.key(cfg.seed), 3)
  key_train, key_split = jax.random.split(key)
  train_idx, val_idx = mil_split(bags.num_bags, float(cfg.mil.val_fraction), key_split)
  select = str(cfg.mil.select)
  train_bags = jax.tree.map(lambda a: a[train_idx], bags)
  val_bags = jax.tree.map(lambda a: a[val_idx], bags) if val_idx.size else None
  params, history = fit_mil(key_train, train_bags, mc, val_bags=val_bags, select=select,
                            learning_rate=cfg.mil.learning_rate, weight_decay=cfg.mil.weight_decay)
  losses, val_curve = np.asarray(history.train_loss), np.asarray(history.val_loss)
  logits, attention = mil_predict(params, bags, mc)
  logits, success = np.asarray(logits), np.asarray(bags.success, bool)
  correct = (logits > 0) == success
  summary = {"final_loss": float(losses[-1]), "train_bag_accuracy": float(correct[train_idx].mean()),
             "num_val_bags": int(val_idx.size), "select": select,
             "selected_step": int(history.selected_step)}
  if val_idx.size:
    val_loss = float(bag_loss(jnp.asarray(logits[val_idx]), jnp.asarray(success[val_idx]), jnp.asarray(bags.mask[val_idx])))
    majority = float(max(success[val_idx].mean(), 1.0 - success[val_idx].mean()))
    best = int(history.best_step)
    # The held-out BCE curve's minimum: far below the selected parameters' loss (with select
    # "last") means the MIL trained past the point where it generalised best.
    summary.update(val_bag_accuracy=float(correct[val_idx].mean()), val_loss=val_loss,
                   val_majority_accuracy=majority, val_loss_min=float(val_curve[best]),
                   val_loss_min_step=best + 1)
    if summary["val_bag_accuracy"] <= majority + 0.05 and summary["train_bag_accuracy"] >= 0.95:
      log(f"[mil] warning: train bag accuracy {summary['train_bag_accuracy']:.2f} but held-out "
          f"{summary['val_bag_accuracy']:.2f} (majority class {majority:.2f}): the MIL memorised its bags")
  checkpoint.save_tree(os.path.join(out, "params.msgpack"), params)
  checkpoint.save_arrays(os.path.join(out, "attention.npz"),
                         {"attention": attention, "logits": logits, "loss": losses, "val_loss": val_curve,
                          "val_index": val_idx})
  return summary


def stage_relabel(cfg, rollouts_dir: str, mil_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  attention = checkpoint.load_arrays(os.path.join(mil_dir, "attention.npz"))["attention"]
  z = jnp.asarray(cfg.z_grid, jnp.float32)
  labels = np.asarray(relabel(jnp.asarray(attention), jnp.asarray(bags.mask), jnp.asarray(bags.success), z))
  counts = np.asarray(class_counts(jnp.asarray(labels), jnp.asarray(bags.mask)))
  checkpoint.save_arrays(os.path.join(out, "labels.npz"), {"labels": labels, "counts": counts, "z": np.asarray(z)})
  return {"counts_SR_FR_IR": {str(zz): counts[i].tolist() for i, zz in enumerate(cfg.z_grid)}}


def stage_classifiers(cfg, policy: DiffusionPolicy, rollouts_dir: str, relabel_dir: str, out: str) -> dict:
  bags = load_bags(rollouts_dir, cfg.mil.skip_calls)
  labels = checkpoint.load_arrays(os.path.join(relabel_dir, "labels.npz"))["labels"]
  obs, act, _ = flatten_instances(bags)
  labels = labels.reshape(labels.shape[0], -1)
  gc = guide_config(cfg)
  key = jax.random.fold_in(jax.random.key(cfg.seed), 4)
  params, losses = train_guide_classifiers(key, obs, act, labels, gc,
                                           alphas_cumprod=policy.schedule.alphas_cumprod,
                                           learning_rate=cfg.classifier.learning_rate)
  checkpoint.save_tree(os.path.join(out, "params.msgpack"), params)
  # Recall per class on the (clean) training instances, per z.
  logits = jax.vmap(lambda p: gc.model().apply(p, jnp.asarray(obs), jnp.asarray(act), None))(params)
  pred = np.asarray(jnp.argmax(logits, -1))
  recall = {}
  for i, zz in enumerate(cfg.z_grid):
    recall[str(zz)] = [float(np.mean(pred[i][labels[i] == c] == c)) if np.any(labels[i] == c) else float("nan")
                       for c in range(3)]
  checkpoint.save_arrays(os.path.join(out, "losses.npz"), {"loss": losses})
  return {"final_loss": float(np.asarray(losses)[:, -1].mean()), "train_recall_SR_FR_IR": recall}


def guide_params_like(cfg, policy: DiffusionPolicy):
  gc = guide_config(cfg)
  c = policy.config
  one = jax.eval_shape(lambda: gc.model().init(jax.random.key(0), jnp.zeros((1, c.obs_horizon, c.obs_dim)),
                                               jnp.zeros((1, c.pred_horizon, c.act_dim)), jnp.zeros((1,), jnp.int32)))
  z = len(cfg.z_grid)
  return jax.tree.map(lambda s: jnp.zeros((z,) + s.shape, s.dtype), one)


def make_evaluator(cfg, env, policy: DiffusionPolicy, stochastic_steps: int) -> Callable:
  """A jitted ``fn(params (C,...), guide_params (N_z,...), keys (B,), z_idx (B,), w_sr (B,), w_fr (B,), mask (S,))
  -> success (C, B)``: one rollout per item and checkpoint. Every z classifier is evaluated and
  the item's one selected (all are tiny next to the U-Net), so classifier weights are never
  gathered per item."""
  gc = guide_config(cfg)
  c = policy.config
  apply_one = gc.model().apply
  abar = policy.schedule.alphas_cumprod

  def builder(args):
    guide_params, z_idx, w_sr, w_fr = args
    apply_z = lambda p, o, a, k: jax.vmap(apply_one, in_axes=(0, None, None, None))(p, o, a, k)[z_idx]
    return make_guidance(apply_z, guide_params, w_sr, w_fr, alphas_cumprod=abar,
                         obs_shape=(c.obs_horizon, c.obs_dim), scale_by_sigma=cfg.eval.scale_by_sigma)

  episode = make_episode(env, policy, horizon=env.episode_length, stochastic_steps=stochastic_steps,
                         guidance_builder=builder)

  def one(params, guide_params, key_data, z_idx, w_sr, w_fr, mask):
    key = jax.random.wrap_key_data(key_data)
    return episode(params, key, mask, (guide_params, z_idx, w_sr, w_fr)).success

  items = jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0, None))
  return jax.jit(jax.vmap(items, in_axes=(0, None, None, None, None, None, None)))


def _mesh_sharding():
  devices = jax.local_devices()
  mesh = jax.sharding.Mesh(np.asarray(devices), ("items",))
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("items")), len(devices)


def run_items(fn, params, guide_params, mask, keys, z_idx, w_sr, w_fr, chunk: int, desc: str) -> np.ndarray:
  """Runs items in equal chunks of at most ``chunk`` (one compile), sharded over local devices.

  keys: (n, 2) uint32 raw episode keys; z_idx, w_sr, w_fr: (n,). Returns (C, n) bool.
  The n items are split into ceil(n / chunk) equal chunks (rounded up to a multiple of the
  device count), so 1200 items with chunk 1024 run as 2 x 600, not 2 x 1024 with 848 padded;
  a set smaller than ``chunk`` runs at its own size (one more compiled shape, cached by jit).
  The last chunk is padded with copies of the first item, whose results are dropped.
  """
  sharding, ndev = _mesh_sharding()
  n = keys.shape[0]
  chunk, n_pad = even_batches(n, chunk, ndev)
  pad = lambda x: np.concatenate([x, np.repeat(x[:1], n_pad - n, axis=0)]) if n_pad > n else x
  keys, z_idx, w_sr, w_fr = map(pad, (keys, z_idx, w_sr, w_fr))
  from tqdm.auto import tqdm
  outs = []
  for s in tqdm(range(0, n_pad, chunk), desc=desc, unit="chunk", leave=False):
    args = [jax.device_put(x[s:s + chunk], sharding) for x in (keys, z_idx, w_sr, w_fr)]
    outs.append(np.asarray(fn(params, guide_params, *args, mask)))
  return np.concatenate(outs, axis=1)[:, :n]


def run_cell(fn, params, guide_params, mask, keys, z_i: int, w_sr: float, w_fr: float, chunk: int,
             desc: str) -> np.ndarray:
  """One grid cell (z index, w_sr, w_fr) on every episode key, as the test split runs it.

  keys: (n, 2) uint32 raw episode keys. Returns (C, n) bool success.
  """
  n = keys.shape[0]
  full = lambda v, dt: np.full((n,), v, dt)
  return run_items(fn, params, guide_params, mask, keys, full(z_i, np.int32), full(w_sr, np.float32),
                   full(w_fr, np.float32), chunk, desc)


def episode_keys(cfg, split: int, n: int) -> np.ndarray:
  """(n, 2) uint32 raw keys; episode i of a split gets the same key in every method and cell."""
  base = jax.random.fold_in(jax.random.fold_in(jax.random.key(cfg.seed), 5), split)
  return np.asarray(jax.random.key_data(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))))


def stage_evaluation(cfg, env, policy, policy_dir: str, classifiers_dir: str, out: str) -> dict:
  """Grid search on validation seeds, then the chosen cell of each method on fresh test seeds.

  Writes ``<method>.npz`` per method (resumable): ``val`` (C, G, E_val) success over the grid
  cells (z, w_sr, w_fr) (guided methods only), ``test`` (C, E_test) success, and the chosen cell.
  """
  epochs = tuple(cfg.eval.epochs)
  params = load_policy_series(policy, policy_dir, epochs)
  guide_params = checkpoint.load_tree(os.path.join(classifiers_dir, "params.msgpack"), guide_params_like(cfg, policy))
  z_grid, w_sr_grid, w_fr_grid = map(lambda g: np.asarray(g, np.float32), (cfg.z_grid, cfg.eval.w_sr_grid, cfg.eval.w_fr_grid))
  zi, si, fi = np.meshgrid(np.arange(len(z_grid)), np.arange(len(w_sr_grid)), np.arange(len(w_fr_grid)), indexing="ij")
  cells = np.stack([zi.ravel(), si.ravel(), fi.ravel()], 1)  # (G, 3) indices
  n_val, n_test = cfg.eval.val_episodes, cfg.eval.test_episodes
  val_keys, test_keys = episode_keys(cfg, 0, n_val), episode_keys(cfg, 1, n_test)
  evaluators = {}
  summary, timing = {}, {}
  for name in cfg.eval.methods:
    path = os.path.join(out, f"{name}.npz")
    if os.path.exists(path):
      log(f"[evaluation] {name}: cached")
      continue
    method = get_method(name)
    m_steps = method.stochastic_steps(cfg.eval.ss_steps)
    if m_steps not in evaluators:
      evaluators[m_steps] = make_evaluator(cfg, env, policy, m_steps)
    fn = evaluators[m_steps]
    mask = jnp.asarray(method.guide_mask(policy.config.num_train_steps, policy.config.num_inference_steps))
    start = time.time()
    result = {}
    if method.guided:
      g = cells.shape[0]
      keys = np.concatenate([val_keys] * g)  # item = cell * n_val + episode
      z_items = np.repeat(cells[:, 0], n_val).astype(np.int32)
      w_sr_items, w_fr_items = np.repeat(w_sr_grid[cells[:, 1]], n_val), np.repeat(w_fr_grid[cells[:, 2]], n_val)
      val = run_items(fn, params, guide_params, mask, keys, z_items, w_sr_items, w_fr_items, cfg.eval.chunk,
                      f"{name} val").reshape(len(epochs), g, n_val)
      best = int(np.argmax(val.mean(axis=(0, 2))))  # first maximum: ties go to the earlier cell
      cell = cells[best]
      result.update(val=val, cells=cells, best=np.int32(best))
    else:
      cell = np.zeros(3, np.int64)
    z_i = int(cell[0])
    w_sr, w_fr = (float(w_sr_grid[cell[1]]), float(w_fr_grid[cell[2]])) if method.guided else (0.0, 0.0)
    test = run_cell(fn, params, guide_params, mask, test_keys, z_i, w_sr, w_fr, cfg.eval.chunk, f"{name} test")
    n_items = test.size + (result["val"].size if "val" in result else 0)
    wall = time.time() - start
    result.update(test=test, z=np.float32(z_grid[z_i]) if method.guided else np.float32(np.nan),
                  w_sr=np.float32(w_sr), w_fr=np.float32(w_fr), wall_s=np.float32(wall),
                  episodes=np.int64(n_items))
    checkpoint.save_arrays(path, result)
    log(f"[evaluation] {name}: test success {test.mean():.3f} over {test.size} episodes "
        f"({n_items / wall:.1f} episodes/s incl. compile)")
  for name in cfg.eval.methods:
    r = checkpoint.load_arrays(os.path.join(out, f"{name}.npz"))
    summary[name] = float(r["test"].mean())
    timing[name] = float(r["wall_s"])
  return {"test_success": summary, "wall_s_by_method": timing}


def run(cfg: ml_collections.ConfigDict, workdir: str, until: str | None = None) -> dict:
  """Runs (or resumes) the pipeline; returns the stage timings and the stage folders.

  ``until`` names the last stage to run (e.g. "classifiers" for a probe of the guidance); None
  runs all of STAGES and writes the report.
  """
  if until is not None and until not in STAGES:
    raise ValueError(f"until must be one of {STAGES}, got {until!r}")
  config_lib.validate_config(cfg)
  _enable_compilation_cache(workdir)
  fps = fingerprints(cfg)
  wd = Workdir(workdir, fps)
  save_config(wd.root, cfg)
  env = make_task_env(cfg)
  policy = DiffusionPolicy(policy_config(cfg, env))
  timings: dict[str, float] = {}
  d = {}
  steps = {
      "demos": lambda out: stage_demos(cfg, env, out),
      "policy": lambda out: stage_policy(cfg, policy, d["demos"], out),
      "rollouts": lambda out: stage_rollouts(cfg, env, policy, d["policy"], out),
      "mil": lambda out: stage_mil(cfg, d["rollouts"], out),
      "relabel": lambda out: stage_relabel(cfg, d["rollouts"], d["mil"], out),
      "classifiers": lambda out: stage_classifiers(cfg, policy, d["rollouts"], d["relabel"], out),
      "evaluation": lambda out: stage_evaluation(cfg, env, policy, d["policy"], d["classifiers"], out),
      "report": lambda out: report.write_report(cfg, wd.root, d, timings, out),
  }
  for stage in STAGES:
    d[stage] = _run_stage(wd, stage, steps[stage], timings)
    if stage == until:
      break
  log("summary:")
  for stage in d:
    rec = wd.record(stage) or {}
    log(f"  {stage:<12} {timings[stage]:8.1f} s  {_short(rec.get('summary', {}))}")
  if "report" in d:
    log(f"report: {os.path.join(d['report'], 'report.md')}")
  else:
    log(f"stopped after '{until}' (--until); rerun without it to finish")
  return {"timings": timings, "dirs": d}


def _enable_compilation_cache(workdir: str) -> None:
  # Reruns (resume after a kill, a changed late-stage field) then skip XLA compilation.
  cache = os.environ.get("PPGUIDE_JAX_CACHE", os.path.join(os.path.abspath(workdir), ".jax_cache"))
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
