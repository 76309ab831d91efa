"""Training of the diffusion policy: epsilon-prediction MSE, AdamW + cosine warm-up, EMA.

Matches the Diffusion Policy reference recipe: AdamW (lr 1e-4, betas (0.95, 0.999), weight decay
1e-6), cosine schedule with 500 linear warm-up steps, batch 256, and an EMA of the weights with
decay ``1 - (1 + step / inv_gamma) ** -power`` clamped to [min, max] (power 0.75, max 0.9999).
One epoch is one jitted ``lax.scan`` over its minibatches.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import os
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ppguide_jax import checkpoint, settings
from ppguide_jax.diffusion.windows import Windows
from ppguide_jax.diffusion import schedule as sched_lib
from ppguide_jax.diffusion.policy import DiffusionPolicy, Normalizer, PolicyParams, fit_normalizer


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Training of the base policy: its epochs, the saved checkpoints and the optimiser; the run
  config's ``train`` section (defaults are the Diffusion Policy reference's).

  Attributes:
    num_epochs: passes over the training windows.
    checkpoint_epochs: epochs whose EMA parameters are saved (kept sorted).
    batch_size: windows per step.
    learning_rate, weight_decay, warmup_steps: AdamW with linear warm-up and cosine decay.
    adam_b1, adam_b2, ema_*: the reference's optimiser and EMA (not run settings).
    resume_every: also save the resumable state every this many epochs.
  """
  num_epochs: int = 550
  checkpoint_epochs: Sequence[int] = (250, 300, 350, 400, 450, 500, 550)
  batch_size: int = 256
  learning_rate: float = 1e-4
  adam_b1: float = settings.fixed(0.95)
  adam_b2: float = settings.fixed(0.999)
  weight_decay: float = 1e-6
  warmup_steps: int = 500
  ema_power: float = settings.fixed(0.75)
  ema_inv_gamma: float = settings.fixed(1.0)
  ema_min: float = settings.fixed(0.0)
  ema_max: float = settings.fixed(0.9999)
  resume_every: int = 50

  def __post_init__(self):
    object.__setattr__(self, "checkpoint_epochs", tuple(sorted(int(e) for e in self.checkpoint_epochs)))
    check = functools.partial(settings.check, owner=self)
    check(self.learning_rate > 0, field="learning_rate", msg=f"must be > 0, got {self.learning_rate}")
    for name in ("num_epochs", "batch_size", "resume_every"):
      check(getattr(self, name) >= 1, field=name, msg=f"must be >= 1, got {getattr(self, name)}")
    check(self.warmup_steps >= 0, field="warmup_steps", msg=f"must be >= 0, got {self.warmup_steps}")
    check(self.weight_decay >= 0, field="weight_decay", msg=f"must be >= 0, got {self.weight_decay}")
    if not 0.0 <= self.ema_min <= self.ema_max < 1.0 or self.ema_power <= 0 or self.ema_inv_gamma <= 0:
      raise ValueError(f"TrainConfig EMA settings invalid: need 0 <= ema_min <= ema_max < 1, power > 0, "
                       f"inv_gamma > 0 (got {self.ema_min}, {self.ema_max}, {self.ema_power}, {self.ema_inv_gamma})")
    bad = [e for e in self.checkpoint_epochs if not 1 <= e <= self.num_epochs]
    check(not bad and bool(self.checkpoint_epochs), field="checkpoint_epochs",
          msg=f"must be non-empty and within [1, num_epochs={self.num_epochs}] (epochs beyond "
              f"train.num_epochs), got {self.checkpoint_epochs}")


@struct.dataclass
class TrainState:
  """Everything the training loop carries.

  Attributes:
    step: () int32 optimiser steps taken.
    epoch: () int32 finished epochs.
    params: network parameters being optimised.
    ema_params: exponential moving average of ``params`` (what is saved and evaluated).
    opt_state: optax state.
    key: (2,) uint32 raw PRNG key data (raw so that orbax can store it).
  """
  step: jax.Array
  epoch: jax.Array
  params: dict
  ema_params: dict
  opt_state: optax.OptState
  key: jax.Array


def ema_decay(step: jax.Array, cfg: TrainConfig) -> jax.Array:
  """Decay for the EMA update number ``step`` (0-based), as Diffusion Policy's EMAModel."""
  n = jnp.maximum(step - 1, 0).astype(jnp.float32)
  value = 1.0 - (1.0 + n / cfg.ema_inv_gamma) ** (-cfg.ema_power)
  return jnp.where(n <= 0, 0.0, jnp.clip(value, cfg.ema_min, cfg.ema_max))


def make_optimizer(cfg: TrainConfig, total_steps: int) -> optax.GradientTransformation:
  lr = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, cfg.warmup_steps,
                                          max(total_steps, cfg.warmup_steps + 1), 0.0)
  return optax.adamw(lr, b1=cfg.adam_b1, b2=cfg.adam_b2, weight_decay=cfg.weight_decay)


def diffusion_loss(policy: DiffusionPolicy, net_params, schedule: sched_lib.NoiseSchedule,
                   cond: jax.Array, actions: jax.Array, key: jax.Array) -> jax.Array:
  """Epsilon-prediction MSE.

  Args:
    cond: (B, T_o*obs_dim) normalised conditions.
    actions: (B, T_p, act_dim) normalised clean action chunks.
  """
  key_t, key_eps = jax.random.split(key)
  t = jax.random.randint(key_t, (actions.shape[0],), 0, schedule.num_steps)
  noise = jax.random.normal(key_eps, actions.shape)
  x_t = sched_lib.add_noise(schedule, actions, noise, t)
  return jnp.mean((policy.eps(net_params, x_t, t, cond) - noise) ** 2)


def make_train_epoch(policy: DiffusionPolicy, cfg: TrainConfig, num_samples: int) -> tuple[
    Callable, optax.GradientTransformation, int]:
  """Builds a jitted ``epoch(state, cond, actions) -> (state, losses (steps,))``.

  ``cond`` (M, T_o*obs_dim) and ``actions`` (M, T_p, act_dim) are the whole normalised training
  set, kept on device; each epoch visits a fresh permutation in ceil(M / batch) minibatches (the
  last one topped up from the start of the permutation).
  """
  steps_per_epoch = max(1, math.ceil(num_samples / cfg.batch_size))
  batch = min(cfg.batch_size, num_samples)
  optimizer = make_optimizer(cfg, steps_per_epoch * cfg.num_epochs)
  schedule = policy.schedule

  def train_step(state: TrainState, batch_idx, cond, actions):
    key = jax.random.wrap_key_data(state.key)
    key, key_loss = jax.random.split(key)
    loss, grads = jax.value_and_grad(
        lambda p: diffusion_loss(policy, p, schedule, cond[batch_idx], actions[batch_idx], key_loss))(state.params)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    decay = ema_decay(state.step, cfg)
    ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
    return state.replace(step=state.step + 1, params=params, ema_params=ema, opt_state=opt_state,
                         key=jax.random.key_data(key)), loss

  @jax.jit
  def epoch(state: TrainState, cond, actions):
    key = jax.random.wrap_key_data(state.key)
    key, key_perm = jax.random.split(key)
    perm = jax.random.permutation(key_perm, num_samples)
    perm = jnp.resize(perm, (steps_per_epoch * batch,)).reshape(steps_per_epoch, batch)
    state = state.replace(key=jax.random.key_data(key))
    state, losses = jax.lax.scan(lambda s, idx: train_step(s, idx, cond, actions), state, perm)
    return state.replace(epoch=state.epoch + 1), losses

  return epoch, optimizer, steps_per_epoch


def init_train_state(policy: DiffusionPolicy, optimizer: optax.GradientTransformation,
                     key: jax.Array) -> TrainState:
  key, key_init = jax.random.split(key)
  params = policy.init(key_init)
  return TrainState(step=jnp.zeros((), jnp.int32), epoch=jnp.zeros((), jnp.int32), params=params,
                    ema_params=params, opt_state=optimizer.init(params), key=jax.random.key_data(key))


def train_policy(policy: DiffusionPolicy, windows: Windows, cfg: TrainConfig, ckpt_dir: str,
                 key: jax.Array, *, progress: bool = True,
                 log_fn: Optional[Callable[[int, float], None]] = None) -> list[int]:
  """Trains the policy and saves the EMA policy at ``cfg.checkpoint_epochs``.

  Resumes from the latest resumable state in ``ckpt_dir`` (finished epochs are not redone).
  The normaliser is fitted on the training windows and saved with every checkpoint.

  Args:
    policy: the DiffusionPolicy to train.
    windows: raw training windows, obs (M, T_o, obs_dim) and actions (M, T_p, act_dim).
    cfg: TrainConfig.
    ckpt_dir: folder for ``series/`` and ``resume/``.
    key: PRNG key (used only when starting from scratch).
    progress: show a tqdm bar on the host.
    log_fn: optional ``log_fn(epoch, mean_loss)`` called after each epoch.

  Returns:
    The saved checkpoint epochs, sorted.
  """
  pc = policy.config
  if windows.obs.shape[1:] != (pc.obs_horizon, pc.obs_dim) or windows.actions.shape[1:] != (pc.pred_horizon, pc.act_dim):
    raise ValueError(f"windows have obs {windows.obs.shape} / actions {windows.actions.shape}; the policy "
                     f"expects (M, {pc.obs_horizon}, {pc.obs_dim}) / (M, {pc.pred_horizon}, {pc.act_dim})")
  if not (np.all(np.isfinite(windows.obs)) and np.all(np.isfinite(windows.actions))):
    raise ValueError("training windows contain NaN or inf")
  normalizer = fit_normalizer(windows.obs, windows.actions)
  cond = normalizer.normalize_obs(jnp.asarray(windows.obs)).reshape(windows.size, pc.cond_dim)
  actions = normalizer.normalize_act(jnp.asarray(windows.actions))

  epoch_fn, optimizer, _ = make_train_epoch(policy, cfg, windows.size)
  series_dir, resume_dir = os.path.join(ckpt_dir, "series"), os.path.join(ckpt_dir, "resume")
  state = init_train_state(policy, optimizer, key)
  resumable = checkpoint.saved_steps(resume_dir)
  if resumable:
    state = checkpoint.restore(resume_dir, resumable[-1], state)
  start = int(state.epoch)
  pbar = None
  if progress and start < cfg.num_epochs:
    from tqdm.auto import tqdm
    pbar = tqdm(total=cfg.num_epochs, initial=start, desc="train policy", unit="epoch")
  for epoch in range(start + 1, cfg.num_epochs + 1):
    state, losses = epoch_fn(state, cond, actions)
    loss = float(jnp.mean(losses))
    if not math.isfinite(loss):
      raise FloatingPointError(f"training loss became {loss} at epoch {epoch}")
    if log_fn is not None:
      log_fn(epoch, loss)
    if pbar is not None:
      pbar.update(1)
      pbar.set_postfix(loss=f"{loss:.4f}")
    if epoch in cfg.checkpoint_epochs:
      checkpoint.save(series_dir, epoch, PolicyParams(net=state.ema_params, normalizer=normalizer))
    if epoch in cfg.checkpoint_epochs or epoch % cfg.resume_every == 0 or epoch == cfg.num_epochs:
      checkpoint.save(resume_dir, epoch, state, max_to_keep=1)
  if pbar is not None:
    pbar.close()
  return checkpoint.saved_steps(series_dir)


def policy_params_like(policy: DiffusionPolicy) -> PolicyParams:
  """An abstract PolicyParams (shapes and dtypes only) for restoring checkpoints."""
  c = policy.config
  net = jax.eval_shape(policy.init, jax.random.key(0))
  zeros = lambda n: jax.ShapeDtypeStruct((n,), jnp.float32)
  return PolicyParams(net=net, normalizer=Normalizer(zeros(c.obs_dim), zeros(c.obs_dim),
                                                     zeros(c.act_dim), zeros(c.act_dim)))
