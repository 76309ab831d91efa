"""Training the gated-attention MIL model on trajectory bags (BCE on the success label).

``train_mil`` is one jitted function: the Adam loop is a ``lax.scan`` over steps carrying a
``MILTrainState``. Sizes, step count and batch size are static (``MILConfig``); learning rate
and weight decay are traced, so a sweep over them is a ``vmap`` that compiles once.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from ppguide_jax.data.bags import Bags, check_bags
from ppguide_jax.mil.model import GatedAttentionMIL


@dataclasses.dataclass(frozen=True)
class MILConfig:
  """Static settings of the MIL model and its training loop.

  Attributes:
    encoder_dims: instance-encoder widths; the last is the embedding size (reference 500).
    attention_dim: gated-attention hidden size (reference 128).
    steps: number of Adam steps.
    batch_size: bags per step; None (default) trains full-batch, otherwise each step draws
      ``batch_size`` distinct bags at random.
  """
  encoder_dims: tuple[int, ...] = (500,)
  attention_dim: int = 128
  steps: int = 1000
  batch_size: Optional[int] = None

  def model(self) -> GatedAttentionMIL:
    return GatedAttentionMIL(encoder_dims=tuple(self.encoder_dims), attention_dim=self.attention_dim)

  def validate(self) -> None:
    """Raises ValueError naming the field that is out of range."""
    if not isinstance(self.steps, (int, np.integer)) or self.steps < 1:
      raise ValueError(f"MILConfig.steps must be a positive integer, got {self.steps!r}")
    if self.batch_size is not None and (not isinstance(self.batch_size, (int, np.integer))
                                        or self.batch_size < 1):
      raise ValueError(f"MILConfig.batch_size must be None or a positive integer, got {self.batch_size!r}")
    if self.attention_dim < 1 or any(d < 1 for d in self.encoder_dims):
      raise ValueError(f"MILConfig sizes must be positive, got encoder_dims={self.encoder_dims}, "
                       f"attention_dim={self.attention_dim}")


@struct.dataclass
class MILTrainState:
  """Carry of the MIL training scan.

  Attributes:
    params: model parameters.
    opt_state: optax state of the optimiser.
    key: PRNG key for minibatch draws.
    step: () int32 number of steps taken.
  """
  params: Any
  opt_state: Any
  key: jax.Array
  step: jax.Array


def _is_concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


def _check_finite_valid(name: str, chunks: jax.Array, mask: jax.Array) -> None:
  # Reduced on the device: only one bool crosses to the host, not the whole bag set.
  valid = jnp.asarray(mask, bool).reshape(mask.shape + (1,) * (chunks.ndim - mask.ndim))
  if not bool(jnp.all(jnp.isfinite(chunks) | ~valid)):
    raise ValueError(f"Bags.{name} has NaN or inf values in valid instances")


def _check_positive(name: str, value) -> None:
  if _is_concrete(value):
    v = np.asarray(value)
    if v.ndim != 0 or not np.isfinite(v) or v <= 0:
      raise ValueError(f"{name} must be a positive finite scalar, got {value!r}")


def bag_loss(logits: jax.Array, success: jax.Array, mask: jax.Array) -> jax.Array:
  """Mean binary cross-entropy over bags that have at least one valid instance.

  Args:
    logits: (N,) success logits.
    success: (N,) bool labels.
    mask: (N, L) instance mask; bags without valid instances carry no information and get
      weight 0.

  Returns:
    () scalar loss.
  """
  weight = jnp.any(mask, axis=-1).astype(logits.dtype)
  bce = optax.sigmoid_binary_cross_entropy(logits, success.astype(logits.dtype))
  return jnp.sum(weight * bce) / jnp.maximum(jnp.sum(weight), 1.0)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _train_mil(key: jax.Array, bags: Bags, learning_rate: jax.Array, weight_decay: jax.Array,
               cfg: MILConfig) -> tuple[Any, jax.Array]:
  model = cfg.model()
  key, key_init = jax.random.split(key)
  params = model.init(key_init, bags.obs_chunks[:1], bags.act_chunks[:1], bags.mask[:1])
  # Coupled L2 (decay added to the gradient before Adam), as torch Adam(weight_decay=...) in
  # the reference implementation.
  tx = optax.chain(optax.add_decayed_weights(weight_decay), optax.adam(learning_rate))
  state = MILTrainState(params=params, opt_state=tx.init(params), key=key,
                        step=jnp.zeros((), jnp.int32))
  num_bags = bags.num_bags

  def loss_fn(params, batch: Bags):
    logits, _ = model.apply(params, batch.obs_chunks, batch.act_chunks, batch.mask)
    return bag_loss(logits, batch.success, batch.mask)

  def step(state: MILTrainState, _):
    key, key_batch = jax.random.split(state.key)
    if cfg.batch_size is None or cfg.batch_size >= num_bags:
      batch = bags
    else:
      idx = jax.random.choice(key_batch, num_bags, (cfg.batch_size,), replace=False)
      batch = jax.tree.map(lambda a: a[idx], bags)
    loss, grads = jax.value_and_grad(loss_fn)(state.params, batch)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return MILTrainState(params=params, opt_state=opt_state, key=key, step=state.step + 1), loss

  state, losses = jax.lax.scan(step, state, None, length=cfg.steps)
  return state.params, losses


def train_mil(key: jax.Array, bags: Bags, cfg: MILConfig = MILConfig(), *,
              learning_rate: float | jax.Array = 5e-4,
              weight_decay: float | jax.Array = 1e-4) -> tuple[Any, jax.Array]:
  """Trains a GatedAttentionMIL on bags with BCE on the bag success label.

  Args:
    key: PRNG key (parameter init and minibatch draws).
    bags: Bags with obs_chunks (N, L, T_o, obs_dim), act_chunks (N, L, T_p, act_dim),
      mask (N, L), success (N,).
    cfg: static MILConfig (sizes, steps, batch size).
    learning_rate: Adam step size (Ilse et al. use 5e-4); may be traced.
    weight_decay: L2 coefficient added to the gradient (reference 1e-4); may be traced.

  Returns:
    params: trained parameters of ``cfg.model()``.
    losses: (cfg.steps,) training loss at each step (before that step's update).

  Raises:
    ValueError: inconsistent bag shapes, NaN/inf in valid instances, a non-positive
      step count or learning rate, or a negative weight decay.
  """
  cfg.validate()
  check_bags(bags)
  if bags.num_bags < 1:
    raise ValueError("bags holds no bag (num_bags == 0)")
  if _is_concrete(bags.obs_chunks) and _is_concrete(bags.mask):
    _check_finite_valid("obs_chunks", bags.obs_chunks, bags.mask)
  if _is_concrete(bags.act_chunks) and _is_concrete(bags.mask):
    _check_finite_valid("act_chunks", bags.act_chunks, bags.mask)
  _check_positive("learning_rate", learning_rate)
  if _is_concrete(weight_decay) and not np.asarray(weight_decay) >= 0:
    raise ValueError(f"weight_decay must be >= 0, got {weight_decay!r}")
  bags = bags.replace(mask=jnp.asarray(bags.mask, bool), success=jnp.asarray(bags.success, bool))
  return _train_mil(key, bags, jnp.asarray(learning_rate, jnp.float32),
                    jnp.asarray(weight_decay, jnp.float32), cfg=cfg)


def mil_attention(params: Any, bags: Bags, cfg: MILConfig = MILConfig()) -> jax.Array:
  """Attention weights of a trained MIL model on bags.

  Args:
    params: parameters from ``train_mil`` (the model sizes must match ``cfg``).
    bags: Bags, N bags of L slots.
    cfg: the MILConfig the parameters were trained with (only its sizes are used).

  Returns:
    (N, L) attention, summing to 1 over each bag's valid instances, 0 on padding.
  """
  check_bags(bags)
  _, attention = cfg.model().apply(params, bags.obs_chunks, bags.act_chunks,
                                   jnp.asarray(bags.mask, bool))
  return attention


def mil_predict(params: Any, bags: Bags, cfg: MILConfig = MILConfig()) -> tuple[jax.Array, jax.Array]:
  """Bag success logits and attention: ((N,), (N, L)); see ``mil_attention``."""
  check_bags(bags)
  return cfg.model().apply(params, bags.obs_chunks, bags.act_chunks, jnp.asarray(bags.mask, bool))
