"""The diffusion policy: normaliser + ConditionalUnet1D + noise schedule -> action chunks.

Observation history T_o, prediction horizon T_p, executed T_a. As in Diffusion Policy, the
executed actions are ``chunk[T_o - 1 : T_o - 1 + T_a]``: the first T_o - 1 predicted actions
belong to the observed past.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ppguide_jax import settings
from ppguide_jax.diffusion import sampler as sampler_lib
from ppguide_jax.diffusion import schedule as sched_lib
from ppguide_jax.diffusion.unet import COMPUTE_DTYPES, CONV_IMPLS, ConditionalUnet1D


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
  """Static description of a diffusion policy (hashable: closed over by jitted factories); the
  run config's ``policy`` section (Diffusion Policy's low-dim CNN defaults).

  Attributes:
    obs_dim, act_dim: observation and action sizes; None in the run config's section (the
      pipeline sets them from the task env), required to build a policy.
    obs_horizon: T_o, observations the policy conditions on.
    pred_horizon: T_p, actions predicted per call.
    action_horizon: T_a, actions executed per call.
    down_dims, diffusion_step_embed_dim, kernel_size, n_groups, cond_predict_scale: U-Net.
    num_train_steps: diffusion steps N.
    schedule: noise schedule name ("squaredcos_cap_v2" or "linear").
    sampler: "ddpm" or "ddim".
    num_inference_steps: denoising steps at inference (None = N; DDIM typically 10-16).
    conv_impl: "im2col" or "xla".
    inference_dtype: computation dtype of the U-Net when sampling (rollouts, evaluation),
      "float32" or "bfloat16" (matmuls and activations in bf16; GroupNorm statistics, the
      sampler's update and the returned eps in float32). Training always computes in float32,
      so this field does not re-train the policy.
  """
  obs_dim: Optional[int] = settings.derived()
  act_dim: Optional[int] = settings.derived()
  obs_horizon: int = 2
  pred_horizon: int = 16
  action_horizon: int = 8
  down_dims: Sequence[int] = (256, 512, 1024)
  diffusion_step_embed_dim: int = 256
  kernel_size: int = 5
  n_groups: int = 8
  cond_predict_scale: bool = settings.fixed(True)
  num_train_steps: int = 100
  schedule: str = "squaredcos_cap_v2"
  sampler: str = "ddpm"
  num_inference_steps: Optional[int] = settings.optional(int)
  conv_impl: str = "im2col"
  inference_dtype: str = settings.added("float32", as_before="float32")

  def __post_init__(self):
    object.__setattr__(self, "down_dims", tuple(int(d) for d in self.down_dims))
    check = functools.partial(settings.check, owner=self)
    for name in ("obs_dim", "act_dim", "obs_horizon", "pred_horizon", "action_horizon",
                 "num_train_steps", "kernel_size", "n_groups", "diffusion_step_embed_dim"):
      value = getattr(self, name)
      if value is None and name in ("obs_dim", "act_dim"):
        continue  # the run config's section: set from the env
      check(isinstance(value, (int, np.integer)) and value >= 1, field=name,
            msg=f"must be a positive integer, got {value!r}")
    check(self.action_horizon <= self.pred_horizon, field="action_horizon",
          msg=f"(T_a={self.action_horizon}) must be <= pred_horizon (T_p={self.pred_horizon})")
    check(self.obs_horizon - 1 + self.action_horizon <= self.pred_horizon, field="action_horizon",
          msg=f"with obs_horizon: executed actions chunk[T_o-1 : T_o-1+T_a] = "
              f"[{self.obs_horizon - 1}:{self.obs_horizon - 1 + self.action_horizon}] "
              f"exceed pred_horizon T_p={self.pred_horizon}")
    check(self.schedule in sched_lib.SCHEDULE_KINDS, field="schedule",
          msg=f"{self.schedule!r} unknown; expected one of {sched_lib.SCHEDULE_KINDS}")
    check(self.sampler in sampler_lib.SAMPLER_METHODS, field="sampler",
          msg=f"{self.sampler!r} unknown; expected one of {sampler_lib.SAMPLER_METHODS}")
    check(self.conv_impl in CONV_IMPLS, field="conv_impl",
          msg=f"{self.conv_impl!r} unknown; expected one of {CONV_IMPLS}")
    check(self.inference_dtype in COMPUTE_DTYPES, field="inference_dtype",
          msg=f"{self.inference_dtype!r} unknown; expected one of {tuple(COMPUTE_DTYPES)}")
    check(bool(self.down_dims) and not any(d % self.n_groups for d in self.down_dims), field="down_dims",
          msg=f"{self.down_dims} must be non-empty and divisible by n_groups={self.n_groups}")
    check(not self.pred_horizon % (2 ** (len(self.down_dims) - 1)), field="pred_horizon",
          msg=f"={self.pred_horizon} must be divisible by 2**(len(down_dims)-1)={2 ** (len(self.down_dims) - 1)}")
    check(self.num_inference_steps is None or 1 <= self.num_inference_steps <= self.num_train_steps,
          field="num_inference_steps",
          msg=f"={self.num_inference_steps} must be in [1, num_train_steps={self.num_train_steps}]")

  @property
  def cond_dim(self) -> int:
    return self.obs_horizon * self.obs_dim

  @property
  def num_sampling_steps(self) -> int:
    return self.num_train_steps if self.num_inference_steps is None else self.num_inference_steps


@struct.dataclass
class Normalizer:
  """Affine min-max map of observations and actions to [-1, 1]: y = x * scale + offset.

  Attributes:
    obs_scale, obs_offset: (obs_dim,).
    act_scale, act_offset: (act_dim,).
  """
  obs_scale: jax.Array
  obs_offset: jax.Array
  act_scale: jax.Array
  act_offset: jax.Array

  def normalize_obs(self, obs: jax.Array) -> jax.Array:
    return obs * self.obs_scale + self.obs_offset

  def normalize_act(self, act: jax.Array) -> jax.Array:
    return act * self.act_scale + self.act_offset

  def unnormalize_act(self, act: jax.Array) -> jax.Array:
    return (act - self.act_offset) / self.act_scale


def _minmax(x: np.ndarray, range_eps: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
  x = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
  lo, hi = x.min(0), x.max(0)
  rng = hi - lo
  # Constant dimensions map to 0, as Diffusion Policy's LinearNormalizer does (range_eps).
  flat = rng < range_eps
  rng = np.where(flat, 2.0, rng)
  scale = 2.0 / rng
  offset = np.where(flat, -lo, -1.0 - scale * lo)
  return scale.astype(np.float32), offset.astype(np.float32)


def fit_normalizer(obs: np.ndarray, actions: np.ndarray) -> Normalizer:
  """Fits min-max normalisation on training data.

  Args:
    obs: (..., obs_dim) every observation of the training set.
    actions: (..., act_dim) every action.
  """
  if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(actions))):
    raise ValueError("fit_normalizer: training observations or actions contain NaN or inf")
  obs_scale, obs_offset = _minmax(np.asarray(obs))
  act_scale, act_offset = _minmax(np.asarray(actions))
  return Normalizer(jnp.asarray(obs_scale), jnp.asarray(obs_offset), jnp.asarray(act_scale),
                    jnp.asarray(act_offset))


def cast_net_params(net_params, dtype):
  """Casts the U-Net's floating parameters to ``dtype``, except GroupNorm's (kept float32)."""
  if jnp.dtype(dtype) == jnp.float32:
    return net_params

  def cast(path, x):
    in_norm = any("GroupNorm" in str(getattr(k, "key", k)) for k in path)
    return x if in_norm or not jnp.issubdtype(x.dtype, jnp.floating) else x.astype(dtype)

  return jax.tree_util.tree_map_with_path(cast, net_params)


@struct.dataclass
class PolicyParams:
  """Everything a trained policy needs at inference: network weights and the normaliser."""
  net: dict
  normalizer: Normalizer


@dataclasses.dataclass(frozen=True)
class DiffusionPolicy:
  """A policy = config + network + schedule. Its methods are pure functions of their arguments."""
  config: PolicyConfig

  @property
  def network(self) -> ConditionalUnet1D:
    """The float32 network: initialisation, training and ``eps``."""
    return self._network(jnp.float32)

  @property
  def inference_network(self) -> ConditionalUnet1D:
    """The network as the sampler runs it: computation in ``config.inference_dtype``."""
    return self._network(COMPUTE_DTYPES[self.config.inference_dtype])

  def _network(self, dtype) -> ConditionalUnet1D:
    c = self.config
    return ConditionalUnet1D(input_dim=c.act_dim, down_dims=c.down_dims,
                             diffusion_step_embed_dim=c.diffusion_step_embed_dim,
                             kernel_size=c.kernel_size, n_groups=c.n_groups,
                             cond_predict_scale=c.cond_predict_scale, conv_impl=c.conv_impl, dtype=dtype)

  def inference_params(self, net_params):
    """``net_params`` as the sampler reads them: float32, or for bfloat16 every dense and conv
    kernel and bias cast once per call (not once per denoising step); GroupNorm's scale and
    bias stay float32."""
    return cast_net_params(net_params, COMPUTE_DTYPES[self.config.inference_dtype])

  @property
  def schedule(self) -> sched_lib.NoiseSchedule:
    return sched_lib.make_schedule(self.config.schedule, self.config.num_train_steps)

  def init(self, key: jax.Array) -> dict:
    """Network parameters (the normaliser is fitted separately)."""
    c = self.config
    return self.network.init(key, jnp.zeros((1, c.pred_horizon, c.act_dim)),
                             jnp.zeros((1,), jnp.int32), jnp.zeros((1, c.cond_dim)))

  def eps(self, net_params, x: jax.Array, t: jax.Array, cond: jax.Array) -> jax.Array:
    """x (B, T_p, act_dim), t (B,), cond (B, T_o*obs_dim) -> eps (B, T_p, act_dim)."""
    return self.network.apply(net_params, x, t, cond)

  def cond_from_obs(self, params: PolicyParams, obs_history: jax.Array) -> jax.Array:
    """(B, T_o, obs_dim) raw observations -> (B, T_o*obs_dim) normalised flat condition."""
    c = self.config
    if obs_history.shape[-2:] != (c.obs_horizon, c.obs_dim):
      raise ValueError(f"obs_history must be (B, {c.obs_horizon}, {c.obs_dim}), got {obs_history.shape}")
    obs = params.normalizer.normalize_obs(obs_history)
    return obs.reshape(obs.shape[:-2] + (c.cond_dim,))

  def sample_chunk(self, params: PolicyParams, cond: jax.Array, key: jax.Array, *,
                   guidance=None, guide_mask=None, stochastic_steps: int = 1,
                   eta: float | jax.Array = 0.0) -> jax.Array:
    """Normalised action chunks (B, T_p, act_dim) for normalised conditions (B, cond_dim)."""
    c = self.config
    return sampler_lib.sample(
        self.inference_network.apply, self.inference_params(params.net), cond, key, self.schedule,
        action_shape=(c.pred_horizon, c.act_dim), method=c.sampler,
        num_inference_steps=c.num_inference_steps, eta=eta, stochastic_steps=stochastic_steps,
        guidance=guidance, guide_mask=guide_mask)

  def executed(self, params: PolicyParams, chunk: jax.Array) -> jax.Array:
    """(…, T_p, act_dim) normalised chunk -> (…, T_a, act_dim) raw actions to execute."""
    c = self.config
    start = c.obs_horizon - 1
    return params.normalizer.unnormalize_act(chunk[..., start:start + c.action_horizon, :])

  def act_batch(self, params: PolicyParams, obs_history: jax.Array, key: jax.Array, **kwargs) -> jax.Array:
    """Batched act: obs_history (B, T_o, obs_dim) raw -> actions (B, T_a, act_dim) raw."""
    if obs_history.ndim != 3:
      raise ValueError(f"obs_history must be (B, T_o, obs_dim), got {obs_history.shape}")
    chunk = self.sample_chunk(params, self.cond_from_obs(params, obs_history), key, **kwargs)
    return self.executed(params, chunk)

  def act(self, params: PolicyParams, obs_history: jax.Array, key: jax.Array, **kwargs) -> jax.Array:
    """obs_history (T_o, obs_dim) raw -> actions (T_a, act_dim) raw."""
    return self.act_batch(params, obs_history[None], key, **kwargs)[0]
