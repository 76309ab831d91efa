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

from ppguide_jax import settings
from ppguide_jax.mil.bags import Bags, check_bags
from ppguide_jax.mil.model import GatedAttentionMIL

SELECT_MODES = ("last", "best_val")


@dataclasses.dataclass(frozen=True)
class MILConfig:
  """Static settings of the MIL model and its training loop; the run config's ``mil`` section
  (gated-attention MIL; the z-score relabelling grid is the run config's top-level ``z_grid``).

  Attributes:
    encoder_dims: instance-encoder widths; the last is the embedding size (reference 500).
    attention_dim: gated-attention hidden size (reference 128).
    num_steps: number of Adam steps.
    learning_rate: Adam step size (Ilse et al. use 5e-4); ``fit_mil`` takes it traced.
    weight_decay: coupled L2, as the reference's torch Adam(weight_decay=1e-4).
    val_fraction: share of the bags the pipeline's mil stage holds out of MIL training (a seeded
      random split) to measure how well its success prediction generalises: train accuracy 1.0
      next to a held-out one near the majority share means the MIL memorised its bags and its
      attention is not to be trusted. Held-out bags still get attention and labels. 0 trains on
      every bag and measures nothing.
    select: which parameters label the instances: "last" (after num_steps updates, the paper's
      fixed schedule) or "best_val" (those of the step with the lowest held-out BCE: early
      stopping, needs val_fraction > 0). The stage summary gives the held-out curve's minimum
      either way.
    skip_calls: the pipeline masks the first calls of every bag out of the MIL, relabelling and
      classifier training (0 = the paper's bags; see pipeline.artifacts.load_bags).
    relabel_rule: how the relabel stage turns attention into labels (``mil.relabel.RULES``):
      "paper" (z-score above each z of the grid) or "reachable" (each bag's threshold capped at
      ``reachable_fraction`` of the largest z-score its length allows, so that short bags can be
      labelled). Read by the relabel stage only (the MIL's training ignores it).
    reachable_fraction: see relabel_rule, in (0, 1).
    batch_size: bags per step; None (default) trains full-batch, otherwise each step draws
      ``batch_size`` distinct bags at random (not a run setting).
  """
  encoder_dims: tuple[int, ...] = (256,)
  attention_dim: int = 128
  num_steps: int = 2000
  learning_rate: float = 1e-3
  weight_decay: float = 1e-4
  val_fraction: float = 0.2
  select: str = "last"
  skip_calls: int = 0
  relabel_rule: str = settings.added("paper", as_before="paper")
  reachable_fraction: float = settings.added(0.9, as_before=0.9)
  batch_size: Optional[int] = settings.fixed(None)

  def __post_init__(self):
    object.__setattr__(self, "encoder_dims", tuple(self.encoder_dims))
    check = functools.partial(settings.check, owner=self)
    check(isinstance(self.num_steps, (int, np.integer)) and self.num_steps >= 1, field="num_steps",
          msg=f"must be a positive integer, got {self.num_steps!r}")
    check(self.batch_size is None or (isinstance(self.batch_size, (int, np.integer)) and self.batch_size >= 1),
          field="batch_size", msg=f"must be None or a positive integer, got {self.batch_size!r}")
    check(self.attention_dim >= 1 and all(d >= 1 for d in self.encoder_dims), field="encoder_dims",
          msg=f"sizes must be positive, got encoder_dims={self.encoder_dims}, attention_dim={self.attention_dim}")
    check(self.learning_rate > 0, field="learning_rate", msg=f"must be > 0, got {self.learning_rate}")
    check(self.weight_decay >= 0, field="weight_decay", msg=f"must be >= 0, got {self.weight_decay}")
    check(0.0 <= self.val_fraction < 1.0, field="val_fraction", msg=f"must be in [0, 1), got {self.val_fraction}")
    check(self.select in SELECT_MODES, field="select", msg=f"must be 'last' or 'best_val', got {self.select!r}")
    check(self.select != "best_val" or self.val_fraction > 0, field="select",
          msg="'best_val' needs held-out bags: mil.val_fraction > 0")
    check(self.skip_calls >= 0, field="skip_calls", msg=f"must be >= 0, got {self.skip_calls}")
    check(self.relabel_rule in ("paper", "reachable"), field="relabel_rule",
          msg=f"must be 'paper' or 'reachable', got {self.relabel_rule!r}")
    check(0.0 < self.reachable_fraction < 1.0, field="reachable_fraction",
          msg=f"must be in (0, 1), got {self.reachable_fraction}")

  def model(self) -> GatedAttentionMIL:
    return GatedAttentionMIL(encoder_dims=tuple(self.encoder_dims), attention_dim=self.attention_dim)

  def validate(self) -> None:
    """Raises ValueError naming the field that is out of range (as construction does)."""
    self.__post_init__()

  def compiled(self) -> "MILConfig":
    """The fields the compiled loop closes over: the rates (traced) and the stage's split
    settings at their defaults, so a sweep over them compiles once."""
    return dataclasses.replace(self, learning_rate=MILConfig.learning_rate, weight_decay=MILConfig.weight_decay,
                               val_fraction=MILConfig.val_fraction, select=MILConfig.select,
                               skip_calls=MILConfig.skip_calls)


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


@struct.dataclass
class MILHistory:
  """Loss curves of one MIL training run.

  Attributes:
    train_loss: (steps,) training-batch BCE at each step, before that step's update.
    val_loss: (steps,) held-out BCE of the parameters after each step's update (NaN without
      held-out bags).
    best_step: () int32, index into ``val_loss`` of its minimum (0 without held-out bags); the
      parameters after ``best_step + 1`` updates.
    selected_step: () int32, number of updates behind the returned parameters.
  """
  train_loss: jax.Array
  val_loss: jax.Array
  best_step: jax.Array
  selected_step: jax.Array



@functools.partial(jax.jit, static_argnames=("cfg", "select"))
def _train_mil(key: jax.Array, bags: Bags, val_bags: Optional[Bags], learning_rate: jax.Array,
               weight_decay: jax.Array, cfg: MILConfig, select: str) -> tuple[Any, MILHistory]:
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

  def step(carry, _):
    state, best = carry
    key, key_batch = jax.random.split(state.key)
    if cfg.batch_size is None or cfg.batch_size >= num_bags:
      batch = bags
    else:
      idx = jax.random.choice(key_batch, num_bags, (cfg.batch_size,), replace=False)
      batch = jax.tree.map(lambda a: a[idx], bags)
    loss, grads = jax.value_and_grad(loss_fn)(state.params, batch)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    state = MILTrainState(params=params, opt_state=opt_state, key=key, step=state.step + 1)
    if val_bags is None:
      val_loss = jnp.full((), jnp.nan, loss.dtype)
    else:
      val_loss = loss_fn(params, val_bags)
      if select == "best_val":
        better = val_loss < best[0]
        best = (jnp.where(better, val_loss, best[0]), jnp.where(better, state.step, best[1]),
                jax.tree.map(lambda new, old: jnp.where(better, new, old), params, best[2]))
    return (state, best), (loss, val_loss)

  # The best-so-far carry holds parameters only when they are selected by held-out loss.
  best = (jnp.full((), jnp.inf, jnp.float32), jnp.zeros((), jnp.int32),
          params if select == "best_val" and val_bags is not None else None)
  (state, best), (losses, val_losses) = jax.lax.scan(step, (state, best), None, length=cfg.num_steps)
  best_step = jnp.where(jnp.all(jnp.isnan(val_losses)), 0, jnp.nanargmin(val_losses)).astype(jnp.int32)
  if best[2] is None:
    params, selected = state.params, state.step
  else:
    params, selected = best[2], best[1]
  return params, MILHistory(train_loss=losses, val_loss=val_losses, best_step=best_step,
                            selected_step=selected)


def _check_training_bags(name: str, bags: Bags) -> Bags:
  check_bags(bags)
  if bags.num_bags < 1:
    raise ValueError(f"{name} holds no bag (num_bags == 0)")
  if _is_concrete(bags.obs_chunks) and _is_concrete(bags.mask):
    _check_finite_valid(f"{name}.obs_chunks", bags.obs_chunks, bags.mask)
  if _is_concrete(bags.act_chunks) and _is_concrete(bags.mask):
    _check_finite_valid(f"{name}.act_chunks", bags.act_chunks, bags.mask)
  return bags.replace(mask=jnp.asarray(bags.mask, bool), success=jnp.asarray(bags.success, bool))


def fit_mil(key: jax.Array, bags: Bags, cfg: MILConfig = MILConfig(), *,
            val_bags: Optional[Bags] = None, select: Optional[str] = None,
            learning_rate: Optional[float | jax.Array] = None,
            weight_decay: Optional[float | jax.Array] = None) -> tuple[Any, MILHistory]:
  """Trains a GatedAttentionMIL on ``bags``, tracking the BCE of held-out ``val_bags``.

  Args:
    key: PRNG key (parameter init and minibatch draws).
    bags: training Bags with obs_chunks (N, L, T_o, obs_dim), act_chunks (N, L, T_p, act_dim),
      mask (N, L), success (N,).
    cfg: MILConfig (sizes, steps, batch size; the defaults of the three arguments below).
    val_bags: optional held-out Bags (M, L, ...), same instance shapes; never trained on.
    select: None (``cfg.select``); "last" returns the parameters after ``cfg.num_steps``
      updates (the paper's fixed schedule); "best_val" those of the step with the lowest
      held-out BCE (early stopping; needs ``val_bags``).
    learning_rate: Adam step size (None: ``cfg.learning_rate``); may be traced.
    weight_decay: L2 coefficient added to the gradient (None: ``cfg.weight_decay``); may be traced.

  Returns:
    params: parameters of ``cfg.model()``.
    history: MILHistory (training and held-out loss curves, best and selected step).

  Raises:
    ValueError: inconsistent bag shapes, NaN/inf in valid instances, a non-positive
      step count or learning rate, a negative weight decay, an unknown ``select`` or
      "best_val" without held-out bags.
  """
  cfg.validate()
  select = cfg.select if select is None else select
  learning_rate = cfg.learning_rate if learning_rate is None else learning_rate
  weight_decay = cfg.weight_decay if weight_decay is None else weight_decay
  if select not in SELECT_MODES:
    raise ValueError(f"select must be one of {SELECT_MODES}, got {select!r}")
  if select == "best_val" and val_bags is None:
    raise ValueError('select="best_val" needs held-out val_bags')
  bags = _check_training_bags("bags", bags)
  if val_bags is not None:
    val_bags = _check_training_bags("val_bags", val_bags)
    if val_bags.obs_chunks.shape[1:] != bags.obs_chunks.shape[1:] or \
        val_bags.act_chunks.shape[1:] != bags.act_chunks.shape[1:]:
      raise ValueError(f"val_bags instances {val_bags.obs_chunks.shape[1:]}, {val_bags.act_chunks.shape[1:]} "
                       f"differ from the training bags' {bags.obs_chunks.shape[1:]}, {bags.act_chunks.shape[1:]}")
  _check_positive("learning_rate", learning_rate)
  if _is_concrete(weight_decay) and not np.asarray(weight_decay) >= 0:
    raise ValueError(f"weight_decay must be >= 0, got {weight_decay!r}")
  return _train_mil(key, bags, val_bags, jnp.asarray(learning_rate, jnp.float32),
                    jnp.asarray(weight_decay, jnp.float32), cfg=cfg.compiled(), select=select)


def train_mil(key: jax.Array, bags: Bags, cfg: MILConfig = MILConfig(), *,
              learning_rate: Optional[float | jax.Array] = None,
              weight_decay: Optional[float | jax.Array] = None) -> tuple[Any, jax.Array]:
  """Trains a GatedAttentionMIL on bags with BCE on the bag success label.

  Args:
    key: PRNG key (parameter init and minibatch draws).
    bags: Bags with obs_chunks (N, L, T_o, obs_dim), act_chunks (N, L, T_p, act_dim),
      mask (N, L), success (N,).
    cfg: MILConfig (sizes, steps, batch size).
    learning_rate: Adam step size (None: ``cfg.learning_rate``); may be traced.
    weight_decay: L2 coefficient added to the gradient (None: ``cfg.weight_decay``); may be traced.

  Returns:
    params: trained parameters of ``cfg.model()``.
    losses: (cfg.num_steps,) training loss at each step (before that step's update).

  Raises:
    ValueError: inconsistent bag shapes, NaN/inf in valid instances, a non-positive
      step count or learning rate, or a negative weight decay.
  """
  params, history = fit_mil(key, bags, cfg, select="last", learning_rate=learning_rate, weight_decay=weight_decay)
  return params, history.train_loss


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
